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

from quadjax import rotations
from quadjax._pytree import pytree_dataclass
from quadjax.controllers import Backend, StepStatistics
from quadjax.physics import Engine, get_engine
from quadjax.scene import Scene
from quadjax.state import State
from quadjax.vehicle import IRIS, HEXACOPTER, Vehicle

Array = jax.Array

#: Pegasus' ``ROBOTS`` dictionary, mapped onto quadjax's presets.
ROBOTS = {"Iris": IRIS, "Hexacopter": HEXACOPTER}

STATISTICS_KEYS = ("time", "p", "desired_p", "ep", "ev", "er", "ew")


@pytree_dataclass
class SimState:
    """Everything that changes during a flight: physics state, backend states, step count."""

    physics: Any
    ctrl: tuple
    step: Array


@pytree_dataclass
class Rollout:
    """What :func:`rollout` records, one row per physics step (leading time axis).

    ``statistics[i]`` is backend ``i``'s :class:`StepStatistics` history (None for a backend whose
    state has no ``statistics``); ``states`` the vehicle state *before* each step (None unless
    recorded); ``rotor_ref`` the commanded rotor speeds; ``diverged`` is True when a non-finite value
    appeared in the state at any step.
    """

    statistics: tuple
    states: State | None
    rotor_ref: Array
    diverged: Array


def _finite(tree: Any) -> Array:
    leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree_util.tree_leaves(tree)
              if jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating)]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.asarray(True)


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
    physics = engine.step(model, sim_state.physics, refs[0])
    return SimState(physics=physics, ctrl=tuple(ctrl), step=sim_state.step + 1), (state, refs[0])


def init(engine: Engine, model: Any, backends: Sequence[Backend], state: State) -> SimState:
    """The initial :class:`SimState` for ``state`` (every backend's ``init`` with the vehicle)."""
    vehicle = model.vehicle
    return SimState(
        physics=engine.init(model, state),
        ctrl=tuple(b.init(vehicle) for b in backends),
        step=jnp.zeros((), jnp.int32),
    )


def rollout(
    engine: Engine,
    model: Any,
    backends: Sequence[Backend],
    sim_state: SimState,
    num_steps: int,
    *,
    record_states: bool = True,
    checkpoint: bool = False,
) -> tuple[SimState, Rollout]:
    """Fly ``num_steps`` physics steps with ``lax.scan``; pure, jittable (``num_steps`` static).

    ``checkpoint=True`` rematerialises each step in the backward pass (``jax.checkpoint``), which
    trades a little compute for memory when differentiating long rollouts.
    """

    def body(carry, _):
        sim_state, diverged = carry
        new_state, (state, rotor_ref) = step(engine, model, backends, sim_state)
        diverged = diverged | ~_finite(state) | ~_finite(rotor_ref)
        stats = tuple(getattr(cs, "statistics", None) for cs in new_state.ctrl)
        out = (stats, state if record_states else None, rotor_ref)
        return (new_state, diverged), out

    if checkpoint:
        body = jax.checkpoint(body)
    (final, diverged), (stats, states, rotor_ref) = jax.lax.scan(
        body, (sim_state, jnp.asarray(False)), None, length=num_steps
    )
    diverged = diverged | ~_finite(engine.read_state(model, final.physics))
    return final, Rollout(statistics=stats, states=states, rotor_ref=rotor_ref, diverged=diverged)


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
    dt: float = 1.0 / 250.0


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
        init_pos: Sequence[float] = (0.0, 0.0, 0.07),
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
        self.initial_state = State.create(init_pos, init_orientation, dtype=jnp.asarray(vehicle.mass).dtype)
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
