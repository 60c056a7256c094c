"""quadjax: batched, differentiable multirotor simulation in JAX on MuJoCo MJX.

Modules, in pipeline order:

* :mod:`quadjax.vehicle`: airframe parameters (:class:`Vehicle`, :data:`IRIS`, :data:`HEXACOPTER`),
  thrust curve, allocation (:func:`force_and_torques_to_velocities`).
* :mod:`quadjax.state`: the :class:`State` backends see (ENU/FLU, quaternion [x, y, z, w]).
* :mod:`quadjax.scene` and :mod:`quadjax.physics`: MJCF scene and the MJX engine
  (one vehicle or several in one world); :mod:`quadjax.rigid`: the closed-form Newton–Euler engine.
* :mod:`quadjax.wind`: mean wind plus a gust process.
* :mod:`quadjax.trajectories`: Pegasus CSVs, the built-in curve, sampling rules.
* :mod:`quadjax.minsnap`: the project's own minimum-snap trajectory generator.
* :mod:`quadjax.controllers`: backends, the geometric controller (:func:`NonlinearController`).
* :mod:`quadjax.sim`: :func:`step`, :func:`rollout`, :class:`Multirotor`, :class:`World`, statistics npz.
* :mod:`quadjax.batch`: batched rollouts over many worlds (vmap, chunking, device sharding).
* :mod:`quadjax.montecarlo`: sampled sweeps, per-world outcomes and summaries.
* :mod:`quadjax.tune`: gradient-based gain tuning with optax (:func:`quadjax.tune.tune`).
* :mod:`quadjax.compile_options`: :func:`fast_cpu_compile`, quicker XLA compiles for short CPU runs.
* :mod:`quadjax.devices`: :func:`use_cpu_cores`, every CPU core as a JAX device (batches shard over them).

``import quadjax`` loads the simulation core only (jax, mujoco, MJX); :mod:`~quadjax.batch`,
:mod:`~quadjax.montecarlo`, :mod:`~quadjax.minsnap` and :mod:`~quadjax.tune` (optax) load on
first use (``qj.montecarlo``, ``from quadjax import tune``, ``qj.TuneResult``), and matplotlib
only when a plot is made. Importing runs no JAX computation.
"""

import importlib

from quadjax import backends, constants, controllers, metrics, physics, sensors, rigid, rotations, scene, sim, state, trajectories, vehicle, wind
from quadjax._pytree import astype
from quadjax.compile_options import fast_cpu_compile
from quadjax.devices import use_cpu_cores
from quadjax.backends import Backend, chain, observe, params, with_params
from quadjax.controllers import (
    ConstantRotorSpeeds,
    ControllerModel,
    Gains,
    NonlinearController,
    PerVehicle,
    StepStatistics,
    geometric_control,
)
from quadjax.physics import MjxEngine, get_engine
from quadjax.rigid import RigidEngine, RigidModel, RigidState
from quadjax.scene import Scene
from quadjax.sensors import Sensors
from quadjax.sim import (
    ROBOTS,
    Multirotor,
    MultirotorConfig,
    Outcome,
    Rollout,
    SimState,
    World,
    load_statistics,
    rollout,
    save_statistics,
)
from quadjax.state import State
from quadjax.trajectories import Reference, Trajectory, TrajectoryError, load_csv, save_csv
from quadjax.constants import DT, GRAVITY
from quadjax.vehicle import (
    HEXACOPTER,
    IRIS,
    Allocation,
    Vehicle,
    allocate,
    force_and_torques_to_velocities,
    hover_rotor_speeds,
)

__version__ = "0.1.0"

__all__ = [
    "Allocation", "Backend", "DT", "constants", "backends", "metrics", "sensors", "Sensors", "chain", "observe", "params", "with_params", "ConstantRotorSpeeds", "ControllerModel", "GRAVITY", "Gains", "HEXACOPTER", "IRIS",
    "MjxEngine", "RigidEngine", "RigidModel", "RigidState", "batch", "minsnap", "montecarlo", "rigid", "wind", "Multirotor", "MultirotorConfig", "NonlinearController", "Outcome", "ROBOTS", "Reference",
    "Rollout", "Scene", "SimState", "World", "PerVehicle", "State", "StepStatistics", "Trajectory", "TrajectoryError",
    "Vehicle", "allocate", "astype", "controllers", "force_and_torques_to_velocities",
    "geometric_control", "get_engine", "hover_rotor_speeds", "load_csv", "load_statistics",
    "physics", "rollout", "rotations", "save_csv", "save_statistics", "scene", "sim", "state",
    "trajectories", "vehicle", "tune", "LossWeights", "TuneResult", "fast_cpu_compile",
    "use_cpu_cores",
]

# Loaded on first access (module __getattr__), so that ``import quadjax`` stays the core only.
_LAZY_MODULES = ("batch", "minsnap", "montecarlo", "tune")
_LAZY_NAMES = {"LossWeights": "tune", "TuneResult": "tune"}


def __getattr__(name: str):
    if name in _LAZY_MODULES:
        value = importlib.import_module(f"quadjax.{name}")
    elif name in _LAZY_NAMES:
        value = getattr(importlib.import_module(f"quadjax.{_LAZY_NAMES[name]}"), name)
    else:
        raise AttributeError(f"module 'quadjax' has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))
