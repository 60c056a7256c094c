"""The closed loop as one GPU kernel: many steps per launch, each world's state in registers.

The fused loop (:mod:`quadjax.fused`) is the one step of :func:`quadjax.sim.rollout` on scalar
components, which XLA compiles into a few loop fusions per step; each step is still a kernel
launch that reads and writes the whole batch's state from GPU memory. This module runs that same
step (:class:`quadjax.sim.Loop`'s ``body``: the stages and every metric's update) inside a Pallas
(Triton) kernel: each program takes a block of worlds, loads their carry and model once, runs
``lax.fori_loop`` over all the steps with the state in registers, and writes the final carry
once. Memory traffic is then only the trajectory rows each step reads (shared by every world, so
they stay in cache).

    final, out = batch.rollout(engine, model, backends, worlds, 2500, fused="kernel")

:func:`quadjax.batch.rollout` picks it with ``fused="auto"`` on a GPU from
:data:`quadjax.batch.KERNEL_MIN_WORLDS` worlds per device. It covers what the fused loop covers
with exactly one tabulated trajectory (a NonlinearController's: the first backend, alone or a stage
of its chain, e.g. after the EKF), backends
that take components, metrics without per-step rows and nothing recorded; wind and gusts
included (their noise is counter-based elementwise arithmetic, :mod:`quadjax.wind`):
:func:`supports` says why not. Values are those of the
fused loop to rounding (the same step; tests/test_kernels.py compares them in Pallas' interpreter).

Gradients: a Pallas kernel has no derivative, so :func:`loop` is a ``jax.custom_vjp`` whose
forward pass is the kernel. Its backward pass is, by default (``backward="xla"``), ``jax.vjp``
of the same body written as a ``lax.scan`` over the batch (:func:`reference`, checkpointed per
step), in XLA. With ``backward="kernel"`` (opt-in) the forward kernel also stores the carry
before every step (or every ``checkpoint_every``-th) in GPU memory, and the backward pass is a
second kernel that goes back over the steps with ``jax.vjp`` of the same body, traced inside the
kernel, the cotangents in registers; a differentiated trajectory table always takes the XLA
backward.

On the CPU the kernel runs only in Pallas' interpreter (``interpret=True``, chosen automatically
there): correct but slow, for tests.
"""

from __future__ import annotations

import functools
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from quadjax.trajectories import Reference

Array = jax.Array

#: Worlds per Pallas program (a power of two); one world per GPU thread at ``num_warps * 32``.
#: Small blocks keep more SMs busy at small batches; the block sweep is in ``docs/kernels.md``
#: (``benchmarks/results/kernel_sweep_h100.json``).
DEFAULT_BLOCK = 32
#: Warps per program (Triton).
DEFAULT_WARPS = 1


class _Spec(NamedTuple):
    """How a pytree of ``(B,)`` leaves was packed into a float and an int ``(rows, B)`` array."""

    treedef: Any
    dtypes: tuple
    slots: tuple  # per leaf: ("f", row) or ("i", row)


def _pack(tree: Any, dtype: Any) -> tuple[Array, Array, _Spec]:
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    floats, ints, slots = [], [], []
    for x in leaves:
        x = jnp.asarray(x)
        if jnp.issubdtype(x.dtype, jnp.floating):
            slots.append(("f", len(floats)))
            floats.append(x.astype(dtype))
        else:
            slots.append(("i", len(ints)))
            ints.append(x.astype(jnp.int32))
    size = jnp.shape(leaves[0])[0]
    f = jnp.stack(floats) if floats else jnp.zeros((1, size), dtype)
    i = jnp.stack(ints) if ints else jnp.zeros((1, size), jnp.int32)
    return f, i, _Spec(treedef, tuple(jnp.asarray(x).dtype for x in leaves), tuple(slots))


def _unpack(spec: _Spec, f_row, i_row) -> Any:
    """The pytree back from row getters ``f_row(k)`` / ``i_row(k)`` (arrays of any batch shape)."""
    leaves = []
    for (kind, k), dt in zip(spec.slots, spec.dtypes):
        x = f_row(k) if kind == "f" else i_row(k)
        leaves.append(x != 0 if dt == jnp.bool_ else x.astype(dt))
    return jax.tree_util.tree_unflatten(spec.treedef, leaves)


#: Columns of the trajectory table the kernel reads (:func:`table`), in order.
COLUMNS = ("t", "px", "py", "pz", "vx", "vy", "vz", "ax", "ay", "az", "jx", "jy", "jz",
           "cos_yaw", "sin_yaw", "yaw_rate")
WIDTH = len(COLUMNS)


def table(trajectory: Any, dtype: Any) -> Array:
    """The trajectory as one ``(..., T, 16)`` table of :data:`COLUMNS` (heading as cos / sin)."""
    tr = trajectory
    cols = [tr.t[..., None], tr.p, tr.v, tr.a, tr.j, jnp.cos(tr.yaw)[..., None],
            jnp.sin(tr.yaw)[..., None], tr.yaw_rate[..., None]]
    return jnp.concatenate([jnp.asarray(x, dtype) for x in cols], axis=-1)


class TableTrajectory:
    """A trajectory read from a flat table ``tab[world, index * 16 + column]`` (a kernel ref or
    an array): what the controller's row sampling asks of a :class:`quadjax.Trajectory`."""

    def __init__(self, tab, world, length):
        self.tab, self.world, self.length = tab, world, length

    def _at(self, index, column):
        return self.tab[self.world, index * WIDTH + column]

    def time_at(self, index):
        return self._at(index, 0)

    def row(self, index) -> Reference:
        c = [self._at(index, k) for k in range(1, WIDTH)]
        return Reference(p=tuple(c[0:3]), v=tuple(c[3:6]), a=tuple(c[6:9]), j=tuple(c[9:12]),
                         yaw=(c[12], c[13]), yaw_rate=c[14])


def _rows(ref, count, *index):
    """Rows ``0 .. count-1`` of ``ref`` (at the leading ``index``, if any): a tuple of ``(block,)``."""
    return tuple(ref[index + (k,)] for k in range(count))


def _leaf_rows(spec: _Spec, tree: Any, dtype: Any) -> tuple[tuple, tuple]:
    """``tree``'s leaves as the float rows (in ``dtype``) and int rows of :func:`_pack`'s layout
    (a zero row where :func:`_pack` put a placeholder)."""
    leaves = jax.tree_util.tree_leaves(tree)
    floats = tuple(x.astype(dtype) for (kind, _), x in zip(spec.slots, leaves) if kind == "f")
    ints = tuple(x.astype(jnp.int32) for (kind, _), x in zip(spec.slots, leaves) if kind == "i")
    zero = jnp.zeros(jnp.shape(leaves[0]), dtype)
    return floats or (zero,), ints or (zero.astype(jnp.int32),)


def _write(f_ref, i_ref, rows: tuple[tuple, tuple], *index) -> None:
    """Store float and int rows (:func:`_leaf_rows`) into ``f_ref`` / ``i_ref`` (at the leading
    ``index``, if any)."""
    floats, ints = rows
    for k, x in enumerate(floats):
        f_ref[index + (k,)] = x
    for k, x in enumerate(ints):
        i_ref[index + (k,)] = x


def _block_world(shared: bool, block: int) -> Array:
    """The trajectory table's row of each world of this program's block."""
    from jax.experimental import pallas as pl

    lanes = jax.lax.broadcasted_iota(jnp.int32, (block,), 0)
    return jnp.zeros_like(lanes) if shared else pl.program_id(0) * block + lanes


def _kernel(kf_ref, ki_ref, cf_ref, ci_ref, tab_ref, of_ref, oi_ref, *stored, body, kspec, cspec, num_steps,
            shared, block, every=None):
    """The forward kernel: ``num_steps`` steps of ``body`` for one block of worlds. With ``every``,
    it also stores the carry before steps ``0, every, 2 * every, ...`` into ``stored`` (a float and
    an int ref, ``(ceil(num_steps / every), rows, block)``) for the backward kernel."""
    from jax.experimental import pallas as pl

    model, length = _unpack(kspec, lambda k: kf_ref[k], lambda k: ki_ref[k])
    carry = _unpack(cspec, lambda k: cf_ref[k], lambda k: ci_ref[k])
    trajectory = TableTrajectory(tab_ref, _block_world(shared, block), length)

    def step(t, c):
        if every == 1:
            _write(*stored, _leaf_rows(cspec, c, of_ref.dtype), t)
        elif every is not None:
            pl.when(jax.lax.rem(t, every) == 0)(
                lambda: _write(*stored, _leaf_rows(cspec, c, of_ref.dtype), jax.lax.div(t, every)))
        return body(c, model, trajectory)

    carry = jax.lax.fori_loop(0, num_steps, step, carry)
    _write(of_ref, oi_ref, _leaf_rows(cspec, carry, of_ref.dtype))


def _backward_kernel(kf_ref, ki_ref, tab_ref, sf_ref, si_ref, gf_ref, gcf_ref, gkf_ref, *scratch, body, kspec,
                     cspec, num_steps, shared, block, every, wrt_model):
    """The backward kernel: one block of worlds' cotangents of the initial carry and the model.

    ``sf_ref`` / ``si_ref`` hold the carry before every ``every``-th step (:func:`_kernel`);
    ``gf_ref`` the final carry's float cotangent. Going back over the steps, each step's VJP is
    that of ``body`` itself (``jax.vjp`` traced here) with respect to the float rows of the carry
    and, if ``wrt_model``, of the model; the int rows (indices, counters, keys) and the trajectory
    table are closed over as primal constants. With ``every > 1`` each stretch of ``every`` steps
    is flown again from its stored carry into ``scratch`` (a float and an int ref,
    ``(every, rows, block)``) before going back over it; steps past ``num_steps`` in the last
    stretch pass the cotangent through unchanged.
    """
    dtype = gcf_ref.dtype
    nf, ni = sf_ref.shape[1], si_ref.shape[1]
    count = -(-num_steps // every)  # stored carries
    kf, ki = _rows(kf_ref, kf_ref.shape[0]), _rows(ki_ref, ki_ref.shape[0])
    length = _unpack(kspec, kf.__getitem__, ki.__getitem__)[1]
    trajectory = TableTrajectory(tab_ref, _block_world(shared, block), length)

    def forward(cf, ci, k):
        """One step from float rows ``cf`` and int rows ``ci`` of the carry, ``k`` of the model."""
        model = _unpack(kspec, k.__getitem__, ki.__getitem__)[0]
        return body(_unpack(cspec, cf.__getitem__, ci.__getitem__), model, trajectory)

    def back(t, cf, ci, state):
        """The cotangents ``(carry's, model's)`` before step ``t`` from those after it, the carry
        before it given (``cf``, ``ci``); the model's is ``()`` unless ``wrt_model``."""
        g, gk = state
        if wrt_model:
            _, vjp = jax.vjp(lambda c, k: _leaf_rows(cspec, forward(c, ci, k), dtype)[0], cf, kf)
            g_new, dk = vjp(g)
            gk_new = tuple(a + b for a, b in zip(gk, dk))
        else:
            _, vjp = jax.vjp(lambda c: _leaf_rows(cspec, forward(c, ci, kf), dtype)[0], cf)
            (g_new,), gk_new = vjp(g), gk
        if num_steps % every:  # the last stretch runs past the flight
            g_new, gk_new = ([jnp.where(t < num_steps, a, b) for a, b in zip(new, old)]
                             for new, old in ((g_new, g), (gk_new, gk)))
        return tuple(g_new), tuple(gk_new)

    def stretch(j, state):
        """Back over the steps ``s * every .. (s + 1) * every - 1``, ``s`` the ``j``-th from the end."""
        s = count - 1 - j
        cf, ci = _rows(sf_ref, nf, s), _rows(si_ref, ni, s)
        if every == 1:
            return back(s, cf, ci, state)
        f_ref, i_ref = scratch

        def again(i, c):  # store the carry before step s * every + i, then fly that step
            _write(f_ref, i_ref, c, i)
            return _leaf_rows(cspec, forward(*c, kf), dtype)

        _write(f_ref, i_ref, jax.lax.fori_loop(0, every - 1, again, (cf, ci)), every - 1)

        def inner(i, state):
            i = every - 1 - i
            return back(s * every + i, _rows(f_ref, nf, i), _rows(i_ref, ni, i), state)

        return jax.lax.fori_loop(0, every, inner, state)

    gk = tuple(jnp.zeros_like(x) for x in kf) if wrt_model else ()
    g, gk = jax.lax.fori_loop(0, count, stretch, (_rows(gf_ref, nf), gk))
    for k, x in enumerate(g):
        gcf_ref[k] = x
    for k, x in enumerate(gk if wrt_model else tuple(jnp.zeros_like(r) for r in kf)):
        gkf_ref[k] = x


def _by_world(shape: tuple, block: int):
    """The BlockSpec of an array whose last axis is the world: every leading index, one block."""
    from jax.experimental import pallas as pl

    lead = len(shape) - 1
    return pl.BlockSpec(tuple(shape[:-1]) + (block,), lambda b: (0,) * lead + (b,))


def _whole(shape: tuple):
    from jax.experimental import pallas as pl

    return pl.BlockSpec(tuple(shape), lambda b: (0,) * len(shape))


def _call(kernel, inputs: tuple, outputs: tuple, *, shared_inputs: tuple, block, num_warps, interpret, name):
    """``pallas_call`` over blocks of worlds: every array blocked along its last (world) axis but
    those at the positions ``shared_inputs`` of ``inputs`` (given whole to every program)."""
    from jax.experimental import pallas as pl
    from jax.experimental.pallas import triton as plt

    size = inputs[0].shape[-1]
    in_specs = [_whole(x.shape) if k in shared_inputs else _by_world(x.shape, block) for k, x in enumerate(inputs)]
    return pl.pallas_call(
        kernel,
        out_shape=outputs,
        grid=(size // block,),
        in_specs=in_specs,
        out_specs=tuple(_by_world(x.shape, block) for x in outputs),
        interpret=interpret,
        compiler_params=None if interpret else plt.CompilerParams(num_warps=num_warps, num_stages=1),
        name=name,
    )(*inputs)


def _pallas(kf, ki, cf, ci, tab, *, body, kspec, cspec, num_steps, shared, block, num_warps, interpret,
            every=None):
    """The forward kernel over the batch: ``(f, i)`` final carry rows, and with ``every`` also the
    stored carries ``(sf, si)``, ``(ceil(num_steps / every), rows, B)`` (:func:`_kernel`)."""
    outputs = (jax.ShapeDtypeStruct(cf.shape, cf.dtype), jax.ShapeDtypeStruct(ci.shape, ci.dtype))
    if every is not None:
        count = -(-num_steps // every)
        outputs += (jax.ShapeDtypeStruct((count,) + cf.shape, cf.dtype),
                    jax.ShapeDtypeStruct((count,) + ci.shape, ci.dtype))
    kernel = functools.partial(_kernel, body=body, kspec=kspec, cspec=cspec, num_steps=num_steps,
                               shared=shared, block=block, every=every)
    return _call(kernel, (kf, ki, cf, ci, tab), outputs, shared_inputs=(4,), block=block, num_warps=num_warps,
                 interpret=interpret, name="quadjax_closed_loop")


def _pallas_backward(kf, ki, tab, sf, si, gf, *, body, kspec, cspec, num_steps, shared, block, num_warps,
                     interpret, every, wrt_model):
    """The backward kernel over the batch: the cotangents ``(of the initial carry's float rows,
    of the model's float rows)`` from the final carry's ``gf`` (:func:`_backward_kernel`)."""
    outputs = (jax.ShapeDtypeStruct(gf.shape, gf.dtype), jax.ShapeDtypeStruct(kf.shape, kf.dtype))
    if every > 1:  # the scratch of one stretch's carries, flown again
        outputs += (jax.ShapeDtypeStruct((every,) + sf.shape[1:], sf.dtype),
                    jax.ShapeDtypeStruct((every,) + si.shape[1:], si.dtype))
    kernel = functools.partial(_backward_kernel, body=body, kspec=kspec, cspec=cspec, num_steps=num_steps,
                               shared=shared, block=block, every=every, wrt_model=wrt_model)
    out = _call(kernel, (kf, ki, tab, sf, si, gf), outputs, shared_inputs=(2,), block=block, num_warps=num_warps,
                interpret=interpret, name="quadjax_closed_loop_vjp")
    return out[0], out[1]


#: The most device memory (bytes, per device) the backward kernel's stored carries may take when
#: ``loop(checkpoint_every=None)`` chooses how often to store them (:func:`stored_bytes`).
BACKWARD_MEMORY = 8 << 30


def stored_bytes(num_steps: int, float_rows: int, int_rows: int, worlds: int, itemsize: int, every: int) -> int:
    """Device memory the backward kernel keeps: the carry (``float_rows`` floats of ``itemsize``
    bytes and ``int_rows`` int32) of every world before every ``every``-th step, plus one stretch
    of ``every`` carries flown again when ``every > 1``."""
    count = -(-num_steps // every) + (every if every > 1 else 0)
    return count * (float_rows * itemsize + int_rows * 4) * worlds


def _interval(num_steps: int, float_rows: int, int_rows: int, worlds: int, itemsize: int) -> int:
    """The smallest storage interval whose :func:`stored_bytes` fits :data:`BACKWARD_MEMORY`."""
    # the fewest bytes are near every = sqrt(num_steps); past 2 sqrt + 2 every interval costs more
    most = min(num_steps, 2 * math.isqrt(num_steps) + 2)
    sizes = {k: stored_bytes(num_steps, float_rows, int_rows, worlds, itemsize, k) for k in range(1, most + 1)}
    fits = [k for k, n in sizes.items() if n <= BACKWARD_MEMORY]
    if not fits:
        least = min(sizes.values())
        raise ValueError(
            f"the backward kernel needs at least {least / 2**30:.1f} GiB per device to store the carry of "
            f"{worlds} worlds over {num_steps} steps (kernels.BACKWARD_MEMORY is {BACKWARD_MEMORY / 2**30:.1f} "
            "GiB): fly fewer worlds per call (chunk_size), pass checkpoint_every explicitly, or "
            "backward='xla'")
    return fits[0]


def reference(kf, ki, cf, ci, tab, *, body, kspec, cspec, num_steps, shared, checkpoint=True, **_):
    """The kernel's computation as a ``lax.scan`` over the whole batch (same packing, same body)."""
    size = kf.shape[1]
    model, length = _unpack(kspec, lambda k: kf[k], lambda k: ki[k])
    carry = _unpack(cspec, lambda k: cf[k], lambda k: ci[k])
    world = jnp.zeros((size,), jnp.int32) if shared else jnp.arange(size, dtype=jnp.int32)
    trajectory = TableTrajectory(tab, world, length)

    def step(c, _):
        return body(c, model, trajectory), None

    if checkpoint:
        step = jax.checkpoint(step)
    carry, _ = jax.lax.scan(step, carry, None, length=num_steps)
    f, i, _ = _pack(carry, cf.dtype)
    return f, i


@jax.tree_util.register_static
class _Static:
    """A static value among custom_vjp residuals (flags known when tracing)."""

    def __init__(self, value):
        self.value = value

    def __hash__(self):
        return hash(self.value)

    def __eq__(self, other):
        return isinstance(other, _Static) and other.value == self.value


def _zeros_like_int(x):
    return np.zeros(x.shape, dtype=jax.dtypes.float0)


def _differentiable(body, kspec, cspec, num_steps, shared, block, num_warps, interpret, backward, every):
    """The kernel as a ``jax.custom_vjp`` of the packed inputs ``(kf, ki, cf, ci, tab)``.

    Its backward pass (``backward="kernel"``) is :func:`_backward_kernel`, fed by the forward
    kernel's stored carries (one every ``every`` steps; ``None``: :func:`_interval`). It gives the
    cotangents of the model's and the initial carry's float rows; when the trajectory table is
    perturbed, or with ``backward="xla"``, the backward pass is instead ``jax.vjp`` of
    :func:`reference` (XLA, checkpointed per step), which also differentiates the table.
    """
    static = dict(body=body, kspec=kspec, cspec=cspec, num_steps=num_steps, shared=shared)
    tuning = dict(block=block, num_warps=num_warps, interpret=interpret)

    @jax.custom_vjp
    def run(kf, ki, cf, ci, tab):
        return _pallas(kf, ki, cf, ci, tab, **tuning, **static)

    def fwd(kf, ki, cf, ci, tab):
        # symbolic zeros: the backward pass differentiates only what the caller perturbs (an
        # unperturbed trajectory table would cost a scatter-add per column per step)
        values = tuple(x.value for x in (kf, ki, cf, ci, tab))
        wanted = tuple(bool(x.perturbed) for x in (kf, cf, tab))
        if backward == "xla" or wanted[2] or not any(wanted):
            return run(*values), (values, _Static(wanted), None)
        k = every or _interval(num_steps, values[2].shape[0], values[3].shape[0], values[2].shape[1],
                               values[2].dtype.itemsize)
        f, i, sf, si = _pallas(*values, **tuning, **static, every=k)
        return (f, i), (values, _Static(wanted), (sf, si, _Static(k)))

    def bwd(res, cotangent):
        (kf, ki, cf, ci, tab), wanted, stored = res
        g_f, _ = cotangent
        if isinstance(g_f, jax.custom_derivatives.SymbolicZero):
            grads = [None, None, None]
        elif stored is None:
            grads = _reference_vjp(kf, ki, cf, ci, tab, g_f, wanted.value, static)
        else:
            sf, si, k = stored
            g_c, g_k = _pallas_backward(kf, ki, tab, sf, si, g_f, **tuning, **static, every=k.value,
                                        wrt_model=wanted.value[0])
            grads = [g_k, g_c, None]
        grads = [jnp.zeros_like(x) if g is None else g for x, g in zip((kf, cf, tab), grads)]
        return grads[0], _zeros_like_int(ki), grads[1], _zeros_like_int(ci), grads[2]

    run.defvjp(fwd, bwd, symbolic_zeros=True)
    return run


def _reference_vjp(kf, ki, cf, ci, tab, g_f, wanted, static) -> list:
    """Cotangents of ``(kf, cf, tab)`` (None where not ``wanted``) by ``jax.vjp`` of :func:`reference`."""
    inputs = (kf, cf, tab)
    picked = [k for k, w in enumerate(wanted) if w]

    def forward(*xs):
        full = list(inputs)
        for k, x in zip(picked, xs):
            full[k] = x
        return reference(full[0], ki, full[1], ci, full[2], **static)[0]

    grads = [None, None, None]
    if picked:
        _, vjp = jax.vjp(forward, *(inputs[k] for k in picked))
        for k, g in zip(picked, vjp(g_f)):
            grads[k] = g
    return grads


def _pad(x: Array, size: int) -> Array:
    """Pad the world axis (the last one) to ``size`` with copies of the last world."""
    extra = size - x.shape[-1]
    if extra == 0:
        return x
    return jnp.concatenate([x, jnp.repeat(x[..., -1:], extra, axis=-1)], axis=-1)


def loop(body: Any, model: Any, length: Array, rows: Array, carry: Any, num_steps: int, *,
         block: int = DEFAULT_BLOCK, num_warps: int = DEFAULT_WARPS,
         interpret: bool | None = None, use_kernel: bool = True, backward: str = "xla",
         checkpoint_every: int | None = None) -> Any:
    """Fly ``num_steps`` steps of ``body`` for a batch; the final carry (leaves ``(B,)``).

    ``body(carry, model, trajectory) -> carry`` is one step (:meth:`quadjax.sim.Loop.body`);
    ``model`` and ``carry`` are component-form pytrees, every leaf ``(B,)``; ``length`` ``(B,)``
    the trajectory's valid rows; ``rows`` the trajectory :func:`table`, ``(T, 16)`` shared by every
    world or ``(B, T, 16)`` one per world. ``interpret``: run the kernel in Pallas' interpreter
    (default: on the CPU). ``use_kernel=False`` runs :func:`reference` instead (the same numbers
    through XLA; for comparison).

    Reverse mode (``jax.grad``): ``backward="xla"`` (the default) is ``jax.vjp`` of
    :func:`reference` (XLA, checkpointed per step). ``backward="kernel"`` differentiates with a
    second Pallas kernel that goes back over the steps with ``body``'s own VJP, from the carries the
    forward kernel stores every ``checkpoint_every`` steps (the steps between two stored carries
    are flown again). Its memory is :func:`stored_bytes`, about ``ceil(num_steps /
    checkpoint_every) * rows * B * itemsize`` (each carry row a float or an int32; about 400 bytes
    per world and step for the rigid engine's loop); ``checkpoint_every=None`` stores every step
    where that fits :data:`BACKWARD_MEMORY` per device, else the smallest interval that fits, and
    raises where none does. It gives the gradients of the model and the initial carry; when the
    trajectory ``rows`` are differentiated too, the XLA backward is used instead. The backward
    kernel is checked against the XLA backward in Pallas' interpreter; it is opt-in until Triton
    has compiled and timed it on a GPU (``docs/kernels.md``).
    """
    if num_steps < 1:
        raise ValueError(f"num_steps must be at least 1; got {num_steps}")
    if block < 1 or block & (block - 1):
        raise ValueError(f"block must be a power of two; got {block}")
    if backward not in ("kernel", "xla"):
        raise ValueError(f"backward must be 'kernel' or 'xla'; got {backward!r}")
    if checkpoint_every is not None and not 1 <= int(checkpoint_every) <= num_steps:
        raise ValueError(f"checkpoint_every must be between 1 and num_steps ({num_steps}); got {checkpoint_every}")
    leaves = jax.tree_util.tree_leaves(carry)
    size = int(jnp.shape(leaves[0])[0])
    dtype = jnp.result_type(*[x for x in leaves if jnp.issubdtype(jnp.result_type(x), jnp.floating)])
    kf, ki, kspec = _pack((model, length), dtype)
    cf, ci, cspec = _pack(carry, dtype)
    if rows.shape[-1] != WIDTH:
        raise ValueError(f"rows must have {WIDTH} columns (kernels.table); got shape {rows.shape}")
    shared = rows.ndim == 2
    tab = jnp.reshape(rows.astype(dtype), (1, -1) if shared else (size, -1))
    if not shared and tab.shape[0] != size:
        raise ValueError(f"per-world rows for {tab.shape[0]} worlds, carry for {size}")
    if tab.size >= 2**31:
        raise ValueError(f"the trajectory table has {tab.size} entries; the kernel indexes with int32")
    if interpret is None:
        interpret = jax.devices()[0].platform == "cpu"
    static = dict(body=body, kspec=kspec, cspec=cspec, num_steps=int(num_steps), shared=shared)
    if not use_kernel:
        f, i = reference(kf, ki, cf, ci, tab, **static)
    else:
        padded = -(-size // block) * block
        kf_, ki_, cf_, ci_ = (_pad(x, padded) for x in (kf, ki, cf, ci))
        tab_ = tab if shared else jnp.concatenate([tab, jnp.repeat(tab[-1:], padded - size, 0)], 0)
        run = _differentiable(body, kspec, cspec, int(num_steps), shared, int(block), int(num_warps),
                              bool(interpret), backward, None if checkpoint_every is None else int(checkpoint_every))
        f, i = run(kf_, ki_, cf_, ci_, tab_)
        f, i = f[:, :size], i[:, :size]
    return _unpack(cspec, lambda k: f[k], lambda k: i[k])


def supports(engine: Any, model: Any, backends: Any, sim_state: Any, **options: Any) -> str | None:
    """``None`` if the kernel can fly this configuration (one world's state), else the reason."""
    from quadjax import sim
    from quadjax.controllers import NonlinearControllerState

    reason = sim.fusable(engine, model)
    if reason is not None:
        return reason
    if options.get("record_states") or options.get("record_statistics"):
        return "recording states or statistics is not done in the kernel (it keeps no per-step rows)"
    if options.get("record_every", 1) != 1:
        return "record_every is not done in the kernel"
    metrics = dict(options.get("metrics") or {})
    with_rows = sorted(k for k, m in metrics.items() if getattr(m, "rows", False))
    if with_rows:
        return f"metrics {with_rows} emit per-step rows, which the kernel does not keep"
    arrays = [b.name for b in backends if not getattr(b, "components", False)]
    if arrays:
        return (f"backends {arrays} run on arrays only (Backend.components is False): inside the kernel every "
                "value is a block of worlds")
    if getattr(sim_state, "reference", None) is not None:
        return "the loop's own reference (SimState.reference) is not sampled in the kernel"
    paths = _trajectory_paths(tuple(sim._trajectory_of(cs) for cs in sim_state.ctrl))
    holder = _at(sim_state.ctrl, paths[0], stages=True) if len(paths) == 1 else None
    if len(paths) != 1 or paths[0][0] != 0 or not isinstance(holder, NonlinearControllerState):
        return ("the kernel needs exactly one tabulated trajectory, that of a NonlinearController in the "
                "first backend (alone or a stage of its chain)")
    return None


def _trajectory_paths(trajectories: tuple, prefix: tuple = ()) -> list:
    """Where the tabulated trajectories sit in the nested tuple of backends' (and stages') ones."""
    out = []
    for i, t in enumerate(trajectories):
        if isinstance(t, tuple):
            out += _trajectory_paths(t, prefix + (i,))
        elif t is not None:
            out.append(prefix + (i,))
    return out


def _at(tree: tuple, path: tuple, stages: bool = False) -> Any:
    """The entry of nested tuples at ``path`` (through ``StagesState.stages`` if ``stages``)."""
    for i in path:
        tree = tree.stages if stages and hasattr(tree, "stages") else tree
        tree = tree[i]
    return tree


def _with_only(template: tuple, path: tuple, value: Any) -> tuple:
    """``template``'s nesting with ``value`` at ``path`` and None everywhere else."""
    def nothing(t):
        return tuple(nothing(x) for x in t) if isinstance(t, tuple) else None

    return tuple((value if len(path) == 1 else _with_only(t, path[1:], value)) if i == path[0] else nothing(t)
                 for i, t in enumerate(template))


def rollout_worlds(closed_loop: Any, engine: Any, model: Any, backends: tuple, worlds: Any, init_world: Any,
                   num_steps: int, mesh: Any = None, **tuning: Any):
    """``(final SimState, Rollout)`` of every world through the kernel (leading world axis).

    ``closed_loop``: the :class:`quadjax.sim.Loop`; ``init_world(engine, model, backends, world)`` gives
    one world's model and initial state (:func:`quadjax.batch.init_world`).
    """
    from jax.sharding import PartitionSpec

    def prep(world):
        m, s0 = init_world(engine, model, backends, world)
        reason = supports(engine, m, backends, s0)
        if reason is not None:
            raise ValueError(f"fused='kernel', but the kernel does not cover this: {reason}")
        carry, lm, trajectories = closed_loop.start(m, s0, True)
        traj = _at(trajectories, _trajectory_paths(trajectories)[0])
        return m, s0, carry, lm, table(traj, m.dt.dtype), jnp.asarray(traj.length, jnp.int32)

    first = jax.tree_util.tree_map(lambda x: x[0], worlds)
    _, s_first, _, _, shared_rows, _ = prep(first)
    models, s0, carry, lm, rows, length = jax.vmap(prep)(worlds)
    rows = shared_rows if worlds.trajectory is None else rows
    from quadjax.sim import _trajectory_of

    # supports(): one tabulated trajectory, in the first backend (or a stage of its chain)
    template = tuple(_trajectory_of(cs) for cs in s_first.ctrl)
    path = _trajectory_paths(template)[0]

    def body(c, model_c, trajectory):
        return closed_loop.body(c, model_c, _with_only(template, path, trajectory))[0]

    run = functools.partial(loop, body, num_steps=num_steps, **tuning)
    if mesh is None:
        c = run(lm, length, rows, carry)
    else:
        axis = PartitionSpec("batch")
        c = jax.shard_map(lambda a, b, r, d: run(a, b, r, d), mesh=mesh,
                          in_specs=(axis, axis, PartitionSpec() if worlds.trajectory is None else axis, axis),
                          out_specs=axis, check_vma=False)(lm, length, rows, carry)
    return jax.vmap(lambda m, s, cc: closed_loop.finish(m, s, cc, tuple(_trajectory_of(cs) for cs in s.ctrl),
                                                 num_steps))(models, s0, c)


