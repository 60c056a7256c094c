"""Gradients through the closed loop: a differentiable rollout of parameters, and checks.

Every part of a flight is a pure function of pytrees (:mod:`quadjax.sim`), so ``jax.grad`` of any
loss of a rollout reaches the controller gains, the simulated vehicle's parameters and the initial
state, on both engines (``"mjx"``: see :mod:`quadjax.engines.mjx` for how the contact solver is made
reverse-differentiable; ``"rigid"``: closed form). This module packages that:

    f = gradients.rollout_fn(engine, model, backends, num_steps=500)
    params = gradients.Params(state=qj.State.create((-5.0, 0.0, 0.07)),
                              gains=qj.Gains.create(Kp=10.0), vehicle=model_vehicle)
    loss = lambda p: gradients.tracking_loss(f(p)[1])
    value, grads = jax.jit(jax.value_and_grad(loss))(params)   # grads is a Params

and :func:`check_gradients` compares such gradients with central finite differences along random
directions, one direction per parameter group (how ``tests/test_gradients.py`` checks them).

The step is rematerialised in the backward pass (``checkpoint="auto"``: :mod:`quadjax.remat`'s
"pinned" VJP for the rigid engine on the CPU, ``jax.checkpoint`` otherwise; :func:`quadjax.sim.rollout`), so
memory grows with the carried state only: the gradient of 2,500 steps at batch 1,024 fits a CPU's
memory. A rigid-engine flight with one row-sampled ``NonlinearController`` goes through the fused
loop (``fused="auto"``, :mod:`quadjax.fused`). Cost and memory: ``benchmarks/gradients.py``,
``docs/gradients.md``.
"""

from __future__ import annotations

import functools
from typing import Any, Callable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from quadjax import backends as backends_mod
from quadjax import sim
from quadjax._pytree import pytree_dataclass
from quadjax.controllers import Backend, Gains
from quadjax.engines import Engine
from quadjax.state import State
from quadjax.vehicle import Vehicle

Array = jax.Array


@pytree_dataclass
class Params:
    """What a closed-loop rollout is differentiated with respect to.

    Attributes
    ----------
    state: the initial :class:`quadjax.State` (required; its position, attitude, linear and angular
        velocity reach the engine).
    gains: :class:`quadjax.Gains` of the first backend (None: the backend's own).
    vehicle: the *simulated* vehicle (None: the model's). Whether the controller's own model
        follows it is :func:`rollout_fn`'s ``controller_follows_vehicle``.
    """

    state: State
    gains: Gains | None = None
    vehicle: Vehicle | None = None


def rollout_fn(
    engine: Engine,
    model: Any,
    backends: Sequence[Backend],
    num_steps: int,
    *,
    controller_follows_vehicle: bool = False,
    checkpoint: bool | str = "auto",
    **rollout_kwargs: Any,
) -> Callable[[Params], tuple[sim.SimState, sim.Rollout]]:
    """A pure function ``Params -> (final SimState, Rollout)`` of a closed-loop flight.

    Parameters
    ----------
    engine, model, backends:
        As for :func:`quadjax.sim.rollout`; ``model`` gives the nominal vehicle.
    num_steps:
        Physics steps (static).
    controller_follows_vehicle:
        False (default): the backends are initialised with the model's nominal vehicle, so the
        controller keeps its own mass and allocation while the simulated vehicle varies (system
        identification, robustness). True: they are initialised with ``params.vehicle``, so the
        gradient also flows through the controller's model (its allocation's pseudo-inverse is
        then computed in the working precision).
    checkpoint:
        Rematerialise each step in the backward pass (memory of the carry only), as
        :func:`quadjax.sim.rollout` says: ``"auto"`` (default; "pinned" for the rigid engine on
        the CPU, ``jax.checkpoint`` otherwise), ``True`` (``jax.checkpoint``; also forward-mode
        derivatives), ``"pinned"``, or ``False``.
    rollout_kwargs:
        ``record_states``, ``record_statistics``, ``record_every``, ``unroll`` and ``fused`` of
        :func:`quadjax.sim.rollout`; ``fused`` defaults to ``"auto"`` here (the fused loop
        wherever it applies: same values to rounding; costs in ``docs/gradients.md``).
    """
    backends = tuple(backends)
    rollout_kwargs.setdefault("fused", "auto")
    if not backends:
        raise ValueError("rollout_fn needs at least one backend")
    if int(num_steps) < 1:
        raise ValueError(f"num_steps must be at least 1; got {num_steps}")

    def run(params: Params) -> tuple[sim.SimState, sim.Rollout]:
        if not isinstance(params, Params):
            raise TypeError(f"rollout_fn's function takes a gradients.Params; got {type(params).__name__}")
        sim_model = model if params.vehicle is None else engine.with_vehicle(model, params.vehicle)
        init_model = sim_model if controller_follows_vehicle else model
        s0 = sim.init(engine, init_model, backends, params.state)
        s0 = s0.replace(physics=engine.init(sim_model, params.state))
        if params.gains is not None:
            cs = s0.ctrl[0]
            if not backends_mod.has_param(cs, "gains"):
                raise ValueError("Params.gains is set but the first backend's state has no 'gains' parameter")
            own = backends_mod.get_param(cs, "gains")
            gains = jax.tree_util.tree_map(lambda g, ref: jnp.asarray(g, ref.dtype), params.gains, own)
            s0 = s0.replace(ctrl=(backends_mod.with_params(cs, gains=gains),) + tuple(s0.ctrl[1:]))
        return sim.rollout(engine, sim_model, backends, s0, int(num_steps), checkpoint=checkpoint,
                           **rollout_kwargs)

    return run


def tracking_loss(result: sim.Rollout) -> Array:
    """Mean squared position error over the flight, m^2 (``rms_position_error**2``).

    Accumulated during the rollout, so it needs no recorded history (``record_statistics=False``
    is fine). Its gradient is finite at zero error (the norm inside is a safe square root).
    """
    return result.outcome.rms_position_error**2


# ------------------------------------------------------------------------- checking gradients
#: Parameter groups of :func:`check_gradients`: name -> field paths inside :class:`Params`.
DEFAULT_GROUPS: dict[str, tuple[str, ...]] = {
    "gains": ("gains.Kp", "gains.Kd", "gains.Ki", "gains.Kr", "gains.Kw"),
    "mass": ("vehicle.mass",),
    "inertia": ("vehicle.inertia",),
    "thrust_coefficient": ("vehicle.thrust_coefficient",),
    "drag": ("vehicle.drag",),
    "rotor_time_constant": ("vehicle.rotor_time_constant",),
    "initial_state": ("state.position", "state.attitude", "state.linear_velocity",
                      "state.angular_velocity"),
}


def _get(tree: Any, path: str) -> Any:
    for name in path.split("."):
        tree = getattr(tree, name)
    return tree


def _set(tree: Any, path: str, value: Any) -> Any:
    head, _, rest = path.partition(".")
    if not rest:
        return tree.replace(**{head: value})
    return tree.replace(**{head: _set(getattr(tree, head), rest, value)})


def directions(params: Params, key: Array, groups: Mapping[str, Sequence[str]] = DEFAULT_GROUPS
               ) -> dict[str, dict[str, np.ndarray]]:
    """One random direction per group: ``{group: {path: array}}`` (float64 numpy).

    Each entry is a standard normal scaled by the parameter's magnitude (``|x|``, or 1 where
    ``x = 0``), so a step ``h`` along it is a relative change of about ``h`` for every parameter,
    whatever its units (a thrust coefficient of 1e-5 and a gain of 10 alike); the direction is
    normalised to unit length in those relative units.
    """
    out = {}
    for g, (name, paths) in enumerate(groups.items()):
        sub = jax.random.fold_in(key, g)
        rel, scale = {}, {}
        for i, path in enumerate(paths):
            x = np.asarray(_get(params, path), dtype=np.float64)
            rel[path] = np.asarray(jax.random.normal(jax.random.fold_in(sub, i), x.shape, jnp.float32),
                                   np.float64)
            scale[path] = np.where(x == 0, 1.0, np.abs(x))
        norm = np.sqrt(sum(np.sum(r * r) for r in rel.values()))
        out[name] = {p: rel[p] * scale[p] / norm for p in paths}
    return out


def _shift(params: Params, direction: Mapping[str, np.ndarray], h: float) -> Params:
    for path, d in direction.items():
        x = _get(params, path)
        params = _set(params, path, jnp.asarray(np.asarray(x, np.float64) + h * d, jnp.asarray(x).dtype))
    return params


def directional_derivative(grads: Params, direction: Mapping[str, np.ndarray]) -> float:
    """``<grads, direction>`` over the paths of ``direction``."""
    return float(sum(np.sum(np.asarray(_get(grads, p), np.float64) * d) for p, d in direction.items()))


def finite_difference(loss: Callable[[Params], Array], params: Params,
                      dirs: Mapping[str, Mapping[str, np.ndarray]], h: float = 1e-6,
                      batched: bool = True, jit: bool = True) -> dict[str, float]:
    """Central differences ``(L(x + h d) - L(x - h d)) / 2h`` for every direction ``d``.

    With ``batched`` (default) all ``2 * len(dirs)`` evaluations are one ``vmap``-ed call of
    ``loss`` (one compilation); ``loss`` must then be vmappable. ``batched=False, jit=False``
    calls ``loss`` as given, point by point (e.g. an already compiled ``value_and_grad``'s
    value, to save a compilation). Run it in float64.
    """
    names = list(dirs)
    points = [_shift(params, dirs[n], s * h) for n in names for s in (1.0, -1.0)]
    if not jit:
        values = np.array([float(loss(p)) for p in points])
    elif batched:
        stacked = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *points)
        values = np.asarray(_compiled(loss, "vmap")(stacked), np.float64)
    else:
        f = _compiled(loss, "value")
        values = np.array([float(f(p)) for p in points])
    return {n: float((values[2 * i] - values[2 * i + 1]) / (2 * h)) for i, n in enumerate(names)}


def compare(grads: Params, dirs: Mapping[str, Mapping[str, np.ndarray]],
            fd: Mapping[str, float]) -> dict[str, dict[str, float]]:
    """``{group: {"grad": <grads, d>, "fd": fd, "rel_error": |grad - fd| / |fd|}}``.

    ``grads`` may come from another precision than the finite differences (a float32 gradient
    against the float64 reference).
    """
    out = {}
    for name, direction in dirs.items():
        g = directional_derivative(grads, direction)
        out[name] = dict(grad=g, fd=fd[name], rel_error=abs(g - fd[name]) / max(abs(fd[name]), 1e-300))
    return out


def check_gradients(
    loss: Callable[[Params], Array],
    params: Params,
    key: Array,
    *,
    groups: Mapping[str, Sequence[str]] = DEFAULT_GROUPS,
    h: float = 1e-6,
    batched: bool = True,
) -> dict[str, dict[str, float]]:
    """Reverse-mode gradient against central finite differences, one random direction per group.

    Run it in float64 (under ``jax.enable_x64``). Groups whose paths are absent from ``params``
    (a ``None`` field) are skipped. Returns :func:`compare`'s dictionary. To check a float32
    gradient, compute it with a float32 model and pass it to :func:`compare` with the float64
    ``directions`` and ``finite_difference`` (as ``tests/test_gradients.py`` does).
    """
    groups = {n: p for n, p in groups.items() if all(_has(params, q) for q in p)}
    dirs = directions(params, key, groups)
    fd = finite_difference(loss, params, dirs, h, batched=batched)
    return compare(_compiled(loss, "grad")(params), dirs, fd)


@functools.lru_cache(maxsize=32)
def _compiled(loss: Callable, kind: str) -> Callable:
    # one jitted wrapper per (loss, kind): repeated checks of one loss compile once per shape/dtype
    if kind == "vmap":
        return jax.jit(jax.vmap(loss))
    if kind == "grad":
        return jax.jit(jax.grad(loss))
    return jax.jit(loss)


def _has(params: Params, path: str) -> bool:
    try:
        return _get(params, path) is not None
    except AttributeError:
        return False
