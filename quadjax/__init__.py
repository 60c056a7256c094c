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
"""

from quadjax import batch, controllers, minsnap, montecarlo, rigid, wind, physics, rotations, scene, sim, state, trajectories, vehicle
from quadjax import tune
from quadjax.tune import LossWeights, TuneResult
from quadjax._pytree import astype
from quadjax.controllers import (
    Backend,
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
from quadjax.vehicle import (
    GRAVITY,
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
    "Allocation", "Backend", "ConstantRotorSpeeds", "ControllerModel", "GRAVITY", "Gains", "HEXACOPTER", "IRIS",
    "MjxEngine", "RigidEngine", "RigidModel", "RigidState", "batch", "minsnap", "montecarlo", "rigid", "wind", "Multirotor", "MultirotorConfig", "NonlinearController", "Outcome", "ROBOTS", "Reference",
    "Rollout", "Scene", "SimState", "World", "PerVehicle", "State", "StepStatistics", "Trajectory", "TrajectoryError",
    "Vehicle", "allocate", "astype", "controllers", "force_and_torques_to_velocities",
    "geometric_control", "get_engine", "hover_rotor_speeds", "load_csv", "load_statistics",
    "physics", "rollout", "rotations", "save_csv", "save_statistics", "scene", "sim", "state",
    "trajectories", "vehicle", "tune", "LossWeights", "TuneResult",
]
