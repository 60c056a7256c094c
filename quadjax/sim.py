"""The runner: one pure :func:`step`, a ``lax.scan`` :func:`rollout`, and Pegasus-style wrappers.

Each physics step, in Pegasus' order:

1. the engine's state is read as a :class:`State` (ENU/FLU);
2. every backend's ``update(state, sensors, ctrl_state, dt)`` runs; the **first** backend's rotor
   references drive the rotors (as in Pegasus, where the others only observe);
3. the engine advances one ``dt`` with those rotor references.

:class:`Multirotor` and :class:`MultirotorConfig` keep Pegasus' names: ``start()`` gives the
initial :class:`SimState` (Pegasus: backends' ``start``), ``run()`` flies it, ``stop(result)``
writes each backend's ``results_file`` (Pegasus: backends' ``stop``). They hold no simulation state
themselves; all of it is in the returned pytrees.
"""

from __future__ import annotations

import dataclasses
import os
import warnings
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from quadjax import linalg, remat, rotations
from quadjax import wind as wind_process
from quadjax._pytree import dtype_of, pytree_dataclass
from quadjax.constants import DT, LANDING_HEIGHT
from quadjax.controllers import Backend, StepStatistics
from quadjax.physics import Engine, get_engine
from quadjax.scene import Scene
from quadjax.state import State
from quadjax.trajectories import Trajectory
from quadjax.vehicle import IRIS, HEXACOPTER, Vehicle, safe_sqrt
from quadjax.wind import Wind

Array = jax.Array

#: Pegasus' ``ROBOTS`` dictionary, mapped onto quadjax's presets.
ROBOTS = {"Iris": IRIS, "Hexacopter": HEXACOPTER}

STATISTICS_KEYS = ("time", "p", "desired_p", "ep", "ev", "er", "ew")


@pytree_dataclass
class SimState:
    """Everything that changes during a flight: physics state, backend states, step count and
    (optionally) the wind process with its PRNG key."""

    physics: Any
    ctrl: tuple
    step: Array
    wind: Wind | None = None


@pytree_dataclass
class Outcome:
    """Per-flight summary accumulated during :func:`rollout` (no per-step storage needed).

    Position errors come from the first backend that records :class:`StepStatistics`
    (``ep``); they are NaN when no backend does.
    """

    rms_position_error: Array
    max_position_error: Array
    final_position_error: Array
    min_altitude: Array
    saturation_fraction: Array  # fraction of steps with some rotor commanded at its limit
    diverged: Array  # a non-finite state or command appeared


@pytree_dataclass
class Rollout:
    """What :func:`rollout` returns besides the final state.

    ``statistics[i]`` is backend ``i``'s :class:`StepStatistics` history (None for a backend whose
    state has no ``statistics``, or when not recorded); ``states`` the vehicle state *before* each
    recorded step (None unless recorded); ``rotor_ref`` the commanded rotor speeds (None unless
    states are recorded). Histories have a leading time axis with one row per ``record_every``
    steps. ``outcome`` summarises the whole flight; ``diverged`` is ``outcome.diverged``.
    """

    statistics: tuple
    states: State | None
    rotor_ref: Array | None
    outcome: Outcome

    @property
    def diverged(self) -> Array:
        return self.outcome.diverged


def _finite(tree: Any) -> Array:
    return linalg.all_finite(tree)


def step(
    engine: Engine, model: Any, backends: Sequence[Backend], sim_state: SimState,
    sensors: Any = None,
) -> tuple[SimState, tuple[State, Array]]:
    """Advance one physics step. Returns the new state and (state before the step, rotor_ref)."""
    if not backends:
        raise ValueError("at least one backend is needed to drive the rotors")
    dt = model.dt
    state = engine.read_state(model, sim_state.physics)
    sensors = {} if sensors is None else sensors
    ctrl, refs = [], []
    for backend, cs in zip(backends, sim_state.ctrl):
        rotor_ref, cs = backend.update(state, sensors, cs, dt)
        ctrl.append(cs)
        refs.append(rotor_ref)
    wind = sim_state.wind
    if wind is None:
        physics = engine.step(model, sim_state.physics, refs[0])
    else:
        physics = engine.step(model, sim_state.physics, refs[0], wind=wind.velocity)
        wind = wind_process.step(wind, dt)
    new = SimState(physics=physics, ctrl=tuple(ctrl), step=sim_state.step + 1, wind=wind)
    return new, (state, refs[0])


def init(engine: Engine, model: Any, backends: Sequence[Backend], state: State,
         wind: Wind | None = None) -> SimState:
    """The initial :class:`SimState` for ``state`` (every backend's ``init`` with the vehicle)."""
    vehicle = model.vehicle
    return SimState(
        physics=engine.init(model, state),
        ctrl=tuple(b.init(vehicle) for b in backends),
        step=jnp.zeros((), jnp.int32),
        wind=wind,
    )


def _trajectory_of(cs: Any) -> Any:
    traj = getattr(cs, "trajectory", None)
    return traj if isinstance(traj, Trajectory) and hasattr(cs, "replace") else None


def _with_trajectories(ctrl: tuple, trajectories: tuple) -> tuple:
    """``ctrl`` with each backend state's tabulated trajectory set (or removed, with None)."""
    out = []
    for cs, traj in zip(ctrl, trajectories):
        if hasattr(cs, "replace") and isinstance(getattr(cs, "trajectory", None), Trajectory) or (
                traj is not None):
            cs = cs.replace(trajectory=traj)
        out.append(cs)
    return tuple(out)


def _first_statistics(ctrl: tuple) -> StepStatistics | None:
    for cs in ctrl:
        stats = getattr(cs, "statistics", None)
        if isinstance(stats, StepStatistics):
            return stats
    return None


def _checkpoint_mode(engine: Engine, checkpoint: bool | str) -> bool | str:
    """``checkpoint`` of :func:`rollout` with ``"auto"`` resolved (:func:`quadjax.remat.resolve`:
    ``"pinned"`` for the rigid engine on the CPU, ``jax.checkpoint`` elsewhere)."""
    return remat.resolve(checkpoint, engine)


def rollout(
    engine: Engine,
    model: Any,
    backends: Sequence[Backend],
    sim_state: SimState,
    num_steps: int,
    *,
    record_states: bool = True,
    record_statistics: bool = True,
    record_every: int = 1,
    checkpoint: bool | str = False,
    unroll: int = 1,
    fused: bool | str = False,
) -> tuple[SimState, Rollout]:
    """Fly ``num_steps`` physics steps with ``lax.scan``; pure, jittable (``num_steps`` static).

    Parameters
    ----------
    record_states, record_statistics:
        Keep the per-step vehicle states / backend statistics. Turn them off for large batches:
        the :class:`Outcome` summary is accumulated either way.
    record_every:
        Keep one row every ``record_every`` steps (the last row of each block); ``num_steps`` must
        be a multiple of it.
    checkpoint:
        Rematerialise each step in the backward pass: the backward keeps only each step's carry
        (far less memory when differentiating long rollouts), same values. ``True``:
        ``jax.checkpoint``; ``"pinned"``: :mod:`quadjax.remat`'s custom VJP, which has the
        compiler compute each shared intermediate of the backward step once (same gradients to
        rounding; on the CPU 2.5-3x less gradient time for the rigid engine, none for MJX; no
        forward-mode derivatives); ``"auto"``: ``"pinned"`` for the rigid engine (fused or not)
        when JAX's default backend is the CPU, ``True`` otherwise. ``False``: no
        rematerialisation.
    unroll:
        Steps per iteration of the compiled loop (``lax.scan``'s ``unroll``): fewer loop
        iterations and kernel launches on a GPU at large batch, longer compile; same values.
    fused:
        ``True``: fly the closed loop with :mod:`quadjax.fused` (the rigid engine and one
        NonlinearController as a single scalar step, about 3x faster from thousands of worlds
        up, slower for a few; raises if the configuration is not covered); ``"auto"``: do so
        whenever it applies (one rigid-engine vehicle, one row-sampled NonlinearController, no
        wind, nothing recorded); ``False`` (default): the generic loop. Both give the same values
        to rounding. :func:`quadjax.batch.rollout` picks ``"auto"`` for large chunks.
    """
    if num_steps < 1:
        raise ValueError(f"num_steps must be at least 1; got {num_steps}")
    if record_every < 1 or num_steps % record_every:
        raise ValueError(
            f"record_every ({record_every}) must be a positive divisor of num_steps ({num_steps})"
        )
    if fused not in (True, False, "auto"):
        raise ValueError(f"fused must be True, False or 'auto'; got {fused!r}")
    checkpoint = _checkpoint_mode(engine, checkpoint)
    if fused:
        from quadjax import fused as fused_loop

        options = dict(record_states=record_states, record_statistics=record_statistics,
                       record_every=record_every)
        reason = fused_loop.supports(engine, model, backends, sim_state, **options)
        if reason is None:
            return fused_loop.rollout(engine, model, backends, sim_state, num_steps,
                                      checkpoint=checkpoint, unroll=unroll, **options)
        if fused is True:
            raise ValueError(f"fused=True, but the fused rollout does not cover this: {reason}")
    vehicle = model.vehicle
    limit = vehicle.max_rotor_speed * (1.0 - 1e-6)

    # Tabulated trajectories never change during a flight: keep them out of the loop carry, so
    # that jax.checkpoint does not save a copy of every trajectory at every step (with it, the
    # gradient of 4000 steps x 20 worlds needed 6.9 GiB instead of 83 MiB).
    trajectories = tuple(_trajectory_of(cs) for cs in sim_state.ctrl)
    sim_state = sim_state.replace(ctrl=_with_trajectories(sim_state.ctrl, (None,) * len(trajectories)))

    def one_step(carry, _):
        sim_state, acc = carry
        sim_state = sim_state.replace(ctrl=_with_trajectories(sim_state.ctrl, trajectories))
        new_state, (state, rotor_ref) = step(engine, model, backends, sim_state)
        new_state = new_state.replace(
            ctrl=_with_trajectories(new_state.ctrl, (None,) * len(trajectories)))
        stats = _first_statistics(new_state.ctrl)
        # worst vehicle when several share the scene (statistics then carry a vehicle axis);
        # written per component so the bookkeeping fuses with the step (quadjax.linalg)
        if stats is None:
            err = jnp.asarray(jnp.nan, dtype)
        else:
            ep = jnp.reshape(stats.ep, (-1, 3))
            err2 = linalg.amax(jnp.stack([linalg.dot(ep[i], ep[i]) for i in range(ep.shape[0])]))
            err = safe_sqrt(err2)  # |e_p|, with a finite gradient at e_p = 0
        acc = dict(
            sq=acc["sq"] + (err**2 if stats is None else err2),
            max=jnp.maximum(acc["max"], err),
            last=jnp.asarray(err, acc["last"].dtype),
            zmin=jnp.minimum(acc["zmin"], linalg.amin(state.position[..., 2])),
            sat=acc["sat"] + linalg.any_true(rotor_ref >= limit).astype(acc["sat"].dtype),
            bad=acc["bad"] | ~_finite(state) | ~_finite(rotor_ref),
        )
        out = (
            tuple(getattr(cs, "statistics", None) for cs in new_state.ctrl) if record_statistics else (),
            state if record_states else None,
            rotor_ref if record_states else None,
        )
        return (new_state, acc), out

    one_step = remat.wrap(one_step, checkpoint)

    def block(carry, _):
        if record_every == 1:
            return one_step(carry, None)
        carry, outs = jax.lax.scan(one_step, carry, None, length=record_every)
        return carry, jax.tree_util.tree_map(lambda x: x[-1], outs)

    state0 = engine.read_state(model, sim_state.physics)
    dtype = state0.position.dtype
    acc0 = dict(
        sq=jnp.zeros((), dtype), max=jnp.zeros((), dtype), last=jnp.zeros((), dtype),
        zmin=jnp.asarray(jnp.inf, dtype), sat=jnp.zeros((), dtype), bad=jnp.asarray(False),
    )
    if unroll < 1:
        raise ValueError(f"unroll must be a positive number of steps; got {unroll}")
    (final, acc), (stats, states, rotor_ref) = jax.lax.scan(
        block, (sim_state, acc0), None, length=num_steps // record_every, unroll=int(unroll)
    )
    final = final.replace(ctrl=_with_trajectories(final.ctrl, trajectories))
    diverged = acc["bad"] | ~_finite(engine.read_state(model, final.physics))
    outcome = Outcome(
        rms_position_error=jnp.sqrt(acc["sq"] / num_steps),
        max_position_error=acc["max"],
        final_position_error=acc["last"],
        min_altitude=acc["zmin"],
        saturation_fraction=acc["sat"] / num_steps,
        diverged=diverged,
    )
    if not record_statistics:
        stats = tuple(None for _ in backends)
    return final, Rollout(statistics=stats, states=states, rotor_ref=rotor_ref, outcome=outcome)


# ----------------------------------------------------------------------------- statistics
def statistics_dict(stats: StepStatistics) -> dict[str, np.ndarray]:
    """The seed's npz dictionary (``time``, ``p``, ``desired_p``, ``ep``, ``ev``, ``er``, ``ew``)."""
    return {k: np.asarray(getattr(stats, k)) for k in STATISTICS_KEYS}


def save_statistics(path: str | os.PathLike, stats: StepStatistics) -> str:
    """Write statistics as an ``.npz`` with the seed's keys (one row per physics step; batched
    statistics keep their leading batch axis). Returns the path written."""
    path = os.fspath(path)
    directory = os.path.dirname(path)
    if directory:
        os.makedirs(directory, exist_ok=True)
    np.savez(path, **statistics_dict(stats))
    return path if path.endswith(".npz") else path + ".npz"


def load_statistics(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read a statistics ``.npz`` back (checks that the seed's keys are present)."""
    with np.load(path) as data:
        missing = [k for k in STATISTICS_KEYS if k not in data]
        if missing:
            raise ValueError(f"{path} is not a statistics file: missing keys {missing}")
        return {k: data[k] for k in STATISTICS_KEYS}


# ------------------------------------------------------------------------ Pegasus-style API
@dataclasses.dataclass(frozen=True)
class MultirotorConfig:
    """Pegasus' ``MultirotorConfig``: the backends, and here also engine, scene and step size."""

    backends: Sequence[Backend] = ()
    engine: str | Engine = "mjx"
    scene: Scene = Scene()
    dt: float = DT


class Multirotor:
    """One vehicle in its own world, with Pegasus' constructor.

    ``Multirotor(stage_prefix, vehicle, vehicle_id, init_pos, init_orientation, config)`` where
    ``vehicle`` is a :class:`Vehicle` (Pegasus passes a USD file; ``ROBOTS["Iris"]`` works in both)
    and ``init_orientation`` is a quaternion **[x, y, z, w]** as in Pegasus.

    The object is a convenience that builds the model once and caches compiled functions; the
    simulation itself is the pure :func:`init` / :func:`step` / :func:`rollout`.
    """

    def __init__(
        self,
        stage_prefix: str = "/World/quadrotor",
        vehicle: Vehicle = IRIS,
        vehicle_id: int = 0,
        init_pos: Sequence[float] = (0.0, 0.0, LANDING_HEIGHT),
        init_orientation: Sequence[float] = (0.0, 0.0, 0.0, 1.0),
        config: MultirotorConfig = MultirotorConfig(),
    ):
        if isinstance(vehicle, str):
            if vehicle not in ROBOTS:
                raise ValueError(f"unknown robot {vehicle!r}; available: {sorted(ROBOTS)}")
            vehicle = ROBOTS[vehicle]
        if not config.backends:
            raise ValueError("MultirotorConfig.backends is empty: give at least one backend")
        init_pos = np.asarray(init_pos, dtype=float)
        init_orientation = np.asarray(init_orientation, dtype=float)
        if init_pos.shape != (3,):
            raise ValueError(f"init_pos must be 3 numbers (ENU, m); got shape {init_pos.shape}")
        if init_orientation.shape != (4,) or not np.isclose(np.linalg.norm(init_orientation), 1.0, atol=1e-3):
            raise ValueError(
                "init_orientation must be a unit quaternion [x, y, z, w] (scalar last, as in "
                f"Pegasus); got {init_orientation}"
            )
        self.stage_prefix = stage_prefix
        self.vehicle_id = vehicle_id
        self.vehicle = vehicle
        self.config = config
        self.backends = tuple(config.backends)
        self.engine = get_engine(config.engine, scene=config.scene) if isinstance(config.engine, str) else config.engine
        self.model = self.engine.build(vehicle, config.dt)
        self.initial_state = State.create(init_pos, init_orientation, dtype=dtype_of(vehicle.mass))
        self._rollout = jax.jit(
            lambda model, s, n: rollout(self.engine, model, self.backends, s, n),
            static_argnums=2,
        )

    @property
    def dt(self) -> float:
        return self.config.dt

    def start(self, state: State | None = None) -> SimState:
        """Initial simulation state (backends initialised, vehicle at ``init_pos``)."""
        return init(self.engine, self.model, self.backends, self.initial_state if state is None else state)

    def run(self, sim_state: SimState | None = None, duration: float = 10.0) -> tuple[SimState, Rollout]:
        """Fly for ``duration`` seconds (rounded to whole physics steps). Warns if it diverged."""
        if sim_state is None:
            sim_state = self.start()
        num_steps = int(round(duration / self.dt))
        if num_steps < 1:
            raise ValueError(f"duration {duration} s is shorter than one physics step ({self.dt} s)")
        final, result = self._rollout(self.model, sim_state, num_steps)
        if bool(result.diverged):
            warnings.warn("the simulation diverged (non-finite state); statistics contain NaN",
                          RuntimeWarning, stacklevel=2)
        return final, result

    def stop(self, result: Rollout) -> list[str]:
        """Write the statistics of every backend that has a ``results_file``; returns the paths."""
        written = []
        for backend, stats in zip(self.backends, result.statistics):
            if backend.results_file is not None and stats is not None:
                written.append(save_statistics(backend.results_file, stats))
        return written


class World:
    """Several vehicles in one MJX world (Pegasus: several ``Multirotor`` in one stage).

    ``World([drone1, drone2])`` takes the vehicles, spawn poses and backends of the given
    :class:`Multirotor` objects and builds one MJX model with a free body each (colliding with
    each other unless ``scene.vehicle_contacts`` is False). The engine, scene and ``dt`` come from
    the first vehicle's config unless given. ``run`` and ``stop`` work as for one vehicle; the
    statistics carry a vehicle axis (``(T, N, 3)``) and ``stop`` writes each vehicle's
    ``results_file`` with its own slice.
    """

    def __init__(self, multirotors: Sequence["Multirotor"], *, engine: str | Engine | None = None,
                 scene: Scene | None = None, dt: float | None = None):
        from quadjax.controllers import PerVehicle

        drones = list(multirotors)
        if not drones:
            raise ValueError("World needs at least one Multirotor")
        cfg = drones[0].config
        self.dt = cfg.dt if dt is None else dt
        scene = cfg.scene if scene is None else scene
        engine = cfg.engine if engine is None else engine
        self.engine = get_engine(engine, scene=scene) if isinstance(engine, str) else engine
        self.multirotors = drones
        self.backend = PerVehicle([d.backends for d in drones])
        self.model = self.engine.build([d.vehicle for d in drones], self.dt)
        self.initial_state = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *[d.initial_state for d in drones])
        self._rollout = jax.jit(
            lambda model, s, n: rollout(self.engine, model, (self.backend,), s, n), static_argnums=2)

    def start(self, state: State | None = None) -> SimState:
        """Initial simulation state of all vehicles (``state`` stacked over vehicles)."""
        return init(self.engine, self.model, (self.backend,), self.initial_state if state is None else state)

    def run(self, sim_state: SimState | None = None, duration: float = 10.0) -> tuple[SimState, Rollout]:
        """Fly every vehicle for ``duration`` seconds; warns if the simulation diverged."""
        if sim_state is None:
            sim_state = self.start()
        num_steps = int(round(duration / self.dt))
        if num_steps < 1:
            raise ValueError(f"duration {duration} s is shorter than one physics step ({self.dt} s)")
        final, result = self._rollout(self.model, sim_state, num_steps)
        if bool(result.diverged):
            warnings.warn("the simulation diverged (non-finite state); statistics contain NaN",
                          RuntimeWarning, stacklevel=2)
        return final, result

    def statistics(self, result: Rollout, vehicle: int) -> StepStatistics:
        """Vehicle ``vehicle``'s statistics history (from its first recording backend)."""
        stats = result.statistics[0]
        if stats is None:
            raise ValueError("no statistics were recorded")
        return jax.tree_util.tree_map(lambda x: x[:, vehicle], stats)

    def stop(self, result: Rollout) -> list[str]:
        """Write each vehicle's statistics to its first backend's ``results_file``."""
        written = []
        for i, drone in enumerate(self.multirotors):
            files = [b.results_file for b in drone.backends if b.results_file is not None]
            if files:
                written.append(save_statistics(files[0], self.statistics(result, i)))
        return written
