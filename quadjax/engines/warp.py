"""MuJoCo Warp as an MJX implementation: the step, its clear reverse-mode error, its buffers.

MJX 3.x bundles MuJoCo Warp, the same physics written as NVIDIA Warp kernels and called from JAX
through XLA's FFI. :class:`quadjax.MjxEngine` (``impl="warp"``) uses this module for the step,
the host-side data template (contacts for all worlds of a call at once) and its quiet options.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import io
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

# mujoco.mjx prints a notice when its optional Warp backend is not installed; it is not an error.
with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx

Array = jax.Array


@jax.custom_vjp
def warp_step(m: mjx.Model, d: mjx.Data) -> mjx.Data:
    """``mjx.step`` on MuJoCo Warp (``impl="warp"``), whose reverse mode raises a clear error.

    Warp's kernels have no JAX differentiation rules: without this wrapper ``jax.grad`` would fail
    deep inside the FFI call's transpose.
    """
    return mjx.step(m, d)


def _warp_step_fwd(m, d):
    return mjx.step(m, d), None


def _warp_step_bwd(_, cotangent):
    raise TypeError(
        "MjxEngine(impl='warp') cannot be differentiated: MuJoCo Warp's kernels have no JAX reverse "
        "mode. Use MjxEngine(impl='jax') (the default) or engine='rigid' for gradients."
    )


warp_step.defvjp(_warp_step_fwd, _warp_step_bwd)


def _warp_installed() -> bool:
    from mujoco.mjx import warp as mjx_warp  # noqa: PLC0415  (imported by mujoco.mjx already)

    return bool(mjx_warp.WARP_INSTALLED)


@functools.lru_cache(maxsize=16)
def _warp_data_template(xml: str, num_vehicles: int, max_worlds: int) -> tuple:
    """MuJoCo Warp's initial ``mjx.Data`` for one world, as numpy leaves plus the tree structure.

    Buffers: contacts for all ``max_worlds`` worlds at once (8 a vehicle where anything collides:
    a box on a plane makes 4, two boxes up to 8), constraint rows per world (4 a contact, pyramidal
    cone). Kept on the host, a leaf whose values are all equal (the contact buffer's arrays: 1.5 GB
    at 1M worlds with a ground) as its shape, dtype and value only: :meth:`MjxEngine.init` rebuilds
    those with ``jnp.full`` in the traced program, so they are neither held here nor baked into
    the compiled program as literals.
    """
    mj_model = mujoco.MjModel.from_xml_string(xml)
    collides = bool(np.any(mj_model.geom_contype) and np.any(mj_model.geom_conaffinity))
    per_world = 8 * num_vehicles if collides else 0
    naconmax, njmax = per_world * max_worlds, max(64, 4 * per_world)
    # make_data may be reached inside a trace (init under jit / vmap): its values are constants
    with contextlib.redirect_stdout(io.StringIO()), jax.ensure_compile_time_eval():
        data = mjx.make_data(mj_model, impl="warp", naconmax=naconmax, njmax=njmax)
    leaves, treedef = jax.tree_util.tree_flatten(data)
    return tuple(_compact(np.asarray(x)) for x in leaves), treedef


@dataclasses.dataclass(frozen=True)
class _Constant:
    """A template leaf whose values are all ``value``."""

    shape: tuple
    dtype: np.dtype
    value: Any


def _compact(leaf: np.ndarray) -> np.ndarray | _Constant:
    if leaf.size > 64 and np.all(leaf == leaf.reshape(-1)[0]):
        return _Constant(leaf.shape, leaf.dtype, leaf.reshape(-1)[0].item())
    return leaf


def _quiet_iteration_limits(m: mjx.Model) -> mjx.Model:
    """Turn off MuJoCo Warp's per-step "(line search) iterations limit reached" prints.

    The scene's few solver and line-search iterations are deliberate (MJX's JAX solver stops there
    silently; ``docs/mjx_options.md`` has the rest checks): at a million worlds they fill
    megabytes of output (``docs/mjx_options.md``). Warp's buffer overflow warnings (contacts, constraint rows) stay on.
    """
    from mujoco.mjx.third_party.mujoco_warp._src.types import OverflowType  # noqa: PLC0415

    opt = m.opt._impl
    quiet = int(opt.warn_overflow) & ~int(OverflowType.LS_ITERATIONS | OverflowType.ITERATIONS)
    return m.replace(opt=m.opt.replace(_impl=opt.replace(warn_overflow=quiet)))


def _materialise(leaf: np.ndarray | _Constant, traced: bool) -> Array:
    """One leaf of a host-side template as a device array."""
    if isinstance(leaf, _Constant):
        return jnp.full(leaf.shape, leaf.value, leaf.dtype)
    return jnp.asarray(leaf) if traced else jax.device_put(leaf)
