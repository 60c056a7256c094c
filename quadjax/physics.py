"""Physics engines: build a model from a vehicle, step it, read the :class:`State` back.

An engine is a small, stateless object with four pure methods::

    model  = engine.build(vehicle, dt)             # Python, once (not traced)
    pstate = engine.init(model, state)             # physics state from a quadjax State
    pstate = engine.step(model, pstate, rotor_ref) # one physics step, rotor speeds in rad/s
                                                   # (optional wind=, world-frame m/s)
    state  = engine.read_state(model, pstate)      # quadjax State (ENU / FLU, xyzw quaternion)
    model  = engine.with_vehicle(model, vehicle)   # same scene, other vehicle parameters

``model`` and ``pstate`` are pytrees, so ``step`` and ``read_state`` jit, vmap and (where the
engine allows) differentiate.

:class:`MjxEngine` runs MuJoCo MJX. Force path: each step the engine computes the body-frame
wrench of the rotors and drag with :func:`quadjax.vehicle.body_wrench` (the same function any other
engine uses, so the vehicle model exists once), rotates it into the world frame with the attitude
read from ``qpos`` and writes it into ``xfrc_applied`` at the body (whose COM is its origin).
Why this path rather than MuJoCo site actuators:

* one wrench per body instead of ``n`` actuators: any rotor count, no MJCF per vehicle variant;
* the linear drag needs the body velocity, which actuators cannot express, so a wrench is needed
  anyway; per-rotor thrust, yaw moment and drag then live in one differentiable function;
* the thrust curve and rotor lag act on rotor *speed* (as in Pegasus) instead of on ``ctrl``;
* SPEC's measurements: ``xfrc_applied`` agrees with the site-actuator path to float32 precision.

The attitude is always rebuilt from ``qpos[3:7]``: ``mjx.make_data`` leaves ``xmat`` zero and after
a step it is one step stale. MuJoCo's ``qpos`` quaternion is **[w, x, y, z]**; the free joint's
angular velocity ``qvel[3:6]`` is in the body frame (FLU), its linear velocity in the world frame.

Rotor lag: with time constant ``tau > 0`` the rotor speed follows the command through the exact
discretisation of ``d omega / dt = (omega_ref - omega) / tau``; ``tau = 0`` is instantaneous.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
from typing import Any, Protocol

import jax
import jax.numpy as jnp
import mujoco

# mujoco.mjx prints a notice when its optional Warp backend is not installed; it is not an error.
with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx

from quadjax import rotations
from quadjax._pytree import pytree_dataclass, static_field
from quadjax.scene import Scene, build_mjcf
from quadjax.state import State
from quadjax.vehicle import Vehicle, body_wrench, clip_rotor_speeds

Array = jax.Array


class Engine(Protocol):
    """What the runner needs from a physics engine."""

    def build(self, vehicle: Vehicle, dt: float) -> Any: ...

    def init(self, model: Any, state: State) -> Any: ...

    def step(self, model: Any, pstate: Any, rotor_ref: Array, wind: Array | None = None) -> Any: ...

    def with_vehicle(self, model: Any, vehicle: Vehicle) -> Any: ...

    def read_state(self, model: Any, pstate: Any) -> State: ...


def rotor_lag(vehicle: Vehicle, omega: Array, omega_ref: Array, dt: Array) -> Array:
    """Rotor speeds after ``dt`` of first-order lag towards the clipped command."""
    target = clip_rotor_speeds(vehicle, omega_ref)
    tau = vehicle.rotor_time_constant
    lagged = tau > 0
    alpha = jnp.where(lagged, jnp.exp(-dt / jnp.where(lagged, tau, 1.0)), 0.0)
    return target + alpha * (omega - target)


@pytree_dataclass
class MjxModel:
    """An MJX model together with the vehicle it was built from."""

    mjx_model: mjx.Model
    vehicle: Vehicle
    body_id: int = static_field()
    xml: str = static_field(repr=False)

    @property
    def dt(self) -> Array:
        return self.mjx_model.opt.timestep


@pytree_dataclass
class MjxState:
    """MJX data plus the rotor speeds and the last step's acceleration."""

    data: mjx.Data
    rotor_speed: Array
    linear_acceleration: Array


@dataclasses.dataclass(frozen=True)
class MjxEngine:
    """Full MuJoCo physics through MJX (ground and scene contacts included).

    ``scene`` sets the ground, walls, integrator and solver options.
    """

    scene: Scene = Scene()

    # ------------------------------------------------------------------------------ build
    def build(self, vehicle: Vehicle, dt: float = 1.0 / 250.0) -> MjxModel:
        xml = build_mjcf(vehicle, self.scene, dt)
        mj_model = mujoco.MjModel.from_xml_string(xml)
        body_id = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_BODY, "vehicle")
        return MjxModel(mjx_model=mjx.put_model(mj_model), vehicle=vehicle, body_id=body_id, xml=xml)

    def with_vehicle(self, model: MjxModel, vehicle: Vehicle) -> MjxModel:
        """The same scene with another vehicle of the same rotor count (traceable: vmap it).

        Mass and inertia are written into the MJX model (``body_mass``, ``body_inertia``,
        ``body_subtreemass``); the rotor constants, drag and lag are read from ``vehicle`` each
        step. The contact solver's precomputed inverse weights keep their nominal values, which
        only affects contact softness, not free flight.
        """
        if vehicle.rotor_positions.shape != model.vehicle.rotor_positions.shape:
            raise ValueError(
                f"rotor count mismatch: the model was built for {model.vehicle.num_rotors} rotors, "
                f"the new vehicle has {vehicle.num_rotors}"
            )
        m, i = model.mjx_model, model.body_id
        mass = jnp.asarray(vehicle.mass, m.body_mass.dtype)
        delta = mass - m.body_mass[i]
        m = m.replace(
            body_mass=m.body_mass.at[i].set(mass),
            body_inertia=m.body_inertia.at[i].set(jnp.asarray(vehicle.inertia, m.body_inertia.dtype)),
            # the vehicle hangs off the world body: its subtree and the world's change by delta
            body_subtreemass=m.body_subtreemass.at[i].add(delta).at[0].add(delta),
        )
        return model.replace(mjx_model=m, vehicle=vehicle)

    # ------------------------------------------------------------------------------- init
    def init(self, model: MjxModel, state: State) -> MjxState:
        data = mjx.make_data(model.mjx_model)
        dtype = data.qpos.dtype
        q_wxyz = rotations.xyzw_to_wxyz(jnp.asarray(state.attitude, dtype))
        qpos = jnp.concatenate([jnp.asarray(state.position, dtype), q_wxyz / jnp.linalg.norm(q_wxyz)])
        qvel = jnp.concatenate(
            [jnp.asarray(state.linear_velocity, dtype), jnp.asarray(state.angular_velocity, dtype)]
        )
        data = data.replace(qpos=qpos, qvel=qvel)
        return MjxState(
            data=data,
            rotor_speed=jnp.zeros(model.vehicle.num_rotors, dtype),
            linear_acceleration=jnp.asarray(state.linear_acceleration, dtype),
        )

    # ------------------------------------------------------------------------------- step
    def step(self, model: MjxModel, pstate: MjxState, rotor_ref: Array, wind: Array | None = None) -> MjxState:
        """One physics step; ``wind`` (world frame, m/s) makes the drag act on air-relative velocity."""
        vehicle, data = model.vehicle, pstate.data
        dt = model.mjx_model.opt.timestep
        omega = rotor_lag(vehicle, pstate.rotor_speed, rotor_ref, dt)
        R = _rotation(data)
        v_world = data.qvel[0:3]
        v_air = v_world if wind is None else v_world - wind
        force_b, torque_b = body_wrench(vehicle, omega, R.T @ v_air)
        wrench = jnp.concatenate([R @ force_b, R @ torque_b]).astype(data.xfrc_applied.dtype)
        data = data.replace(xfrc_applied=data.xfrc_applied.at[model.body_id].set(wrench))
        data = mjx.step(model.mjx_model, data)
        return MjxState(
            data=data,
            rotor_speed=omega.astype(pstate.rotor_speed.dtype),
            linear_acceleration=(data.qvel[0:3] - v_world) / dt,
        )

    # -------------------------------------------------------------------------- read state
    def read_state(self, model: MjxModel, pstate: MjxState) -> State:
        data = pstate.data
        R = _rotation(data)
        v = data.qvel[0:3]
        return State(
            position=data.qpos[0:3],
            attitude=rotations.wxyz_to_xyzw(data.qpos[3:7]),
            linear_velocity=v,
            linear_body_velocity=R.T @ v,
            angular_velocity=data.qvel[3:6],
            linear_acceleration=pstate.linear_acceleration,
        )


def _rotation(data: mjx.Data) -> Array:
    return rotations.quat_xyzw_to_matrix(rotations.wxyz_to_xyzw(data.qpos[3:7]))


def _rigid_engine(**kwargs: Any) -> Engine:
    from quadjax.rigid import RigidEngine  # lazy: quadjax.rigid imports this module

    return RigidEngine(**kwargs)


ENGINES = {"mjx": MjxEngine, "rigid": _rigid_engine}


def get_engine(engine: str | Engine = "mjx", **kwargs: Any) -> Engine:
    """An engine by name (``"mjx"`` or ``"rigid"``), or the engine object itself."""
    if not isinstance(engine, str):
        return engine
    if engine not in ENGINES:
        raise ValueError(f"unknown engine {engine!r}; available: {sorted(ENGINES)}")
    return ENGINES[engine](**kwargs)
