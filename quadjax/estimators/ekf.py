"""An error-state extended Kalman filter (ESKF) fusing IMU, GPS, barometer and magnetometer.

Nominal state: position ``p`` and velocity ``v`` (ENU), attitude ``q`` (FLU w.r.t. ENU,
**[x, y, z, w]**), accelerometer and gyroscope biases ``b_a``, ``b_g`` (FLU). Error state (15):
``dx = (dp, dv, dtheta, db_a, db_g)`` with the attitude error in the body frame,
``q_true = q * Exp(dtheta)`` (Sola, "Quaternion kinematics for the error-state Kalman filter",
2017, sections 5-7, local-frame variant).

Every physics step, with the latest IMU sample (specific force ``f_m``, rate ``w_m``):

* **predict**: ``f = f_m - b_a``, ``w = w_m - b_g``, ``a = R f + g``;
  ``p += v dt + a dt^2 / 2``, ``v += a dt``, ``q = q * Exp(w dt)``;
  ``P = F P F^T + Q`` with ``F = I + dt A`` (``A``: ``dp/dv = I``, ``dv/dtheta = -R [f]x``,
  ``dv/db_a = -R``, ``dtheta/dtheta = -[w]x``, ``dtheta/db_g = -I``) and ``Q`` from the IMU's noise
  densities and bias random walks (``sigma^2 dt`` per axis);
* **update**, on each sensor's new samples, one scalar measurement at a time (``R`` diagonal):
  GPS position and velocity (local ENU, ``H`` picks ``dp`` / ``dv``), barometer height
  (``pressure_altitude - origin.altitude``; the ISA is the atmosphere, so no offset is estimated),
  magnetometer field direction (``m = R^T B``, ``H = [m]x`` on ``dtheta``; its bias is left to the
  measurement noise);
* the accumulated correction is injected into the nominal state once per step
  (``q = q * Exp(dtheta)``) and the error reset (the reset Jacobian is taken as ``I``).

The filter starts on the first step: position and velocity from the GPS, attitude from the
accelerometer's gravity direction and the magnetometer's field (TRIAD), biases zero.

Pure and jittable, on arrays (a 15x15 covariance): it runs in the array loop and, vmapped, in the
fused loop, with gradients; the Pallas kernel does not take it (a backend on arrays). Its
parameters (:class:`EkfParams`, in the backend state's ``params``) are differentiable: with the
noise keys fixed, ``grad`` reaches the filter's noise parameters.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from quadjax import rotations
from quadjax._pytree import dtype_of, pytree_dataclass, to_jax
from quadjax.backends import Backend
from quadjax.constants import GRAVITY
from quadjax.state import State

Array = jax.Array


@pytree_dataclass
class EkfParams:
    """The filter's noise model and references.

    gyro_noise, accel_noise: IMU white-noise densities (rad/s/sqrt(Hz), m/s^2/sqrt(Hz));
    gyro_bias_walk, accel_bias_walk: bias random walks (per s per sqrt(Hz));
    gps_position_std (xy, z) and gps_velocity_std (xy, z): GPS measurement standard deviations
    (m, m/s; the position's covers the receiver's slowly wandering bias); baro_std (m);
    mag_std (gauss); field: the Earth's field (ENU, gauss) the magnetometer is compared with;
    origin_altitude: the altitude of ``z = 0`` (m AMSL); gravity (m/s^2);
    initial_std: the initial standard deviations of (position, velocity, attitude, accelerometer
    bias, gyroscope bias), m, m/s, rad, m/s^2, rad/s.
    """

    field: Array
    origin_altitude: Array
    gyro_noise: Array = 3.3937e-4
    accel_noise: Array = 0.004
    gyro_bias_walk: Array = 3.8785e-5
    accel_bias_walk: Array = 0.006
    gps_position_std: Array = (0.5, 1.0)
    gps_velocity_std: Array = (0.1, 0.2)
    baro_std: Array = 0.2
    mag_std: Array = 0.01
    gravity: Array = GRAVITY
    initial_std: Array = (1.0, 0.5, 0.1, 0.3, 0.02)


@pytree_dataclass
class EkfMemory:
    """Nominal state, covariance, and whether the filter has started."""

    position: Array
    velocity: Array
    attitude: Array
    accel_bias: Array
    gyro_bias: Array
    covariance: Array
    started: Array
    angular_velocity: Array
    acceleration: Array


@pytree_dataclass
class EkfState:
    """The ESKF backend's state: :class:`EkfParams` and :class:`EkfMemory`."""

    params: EkfParams
    memory: EkfMemory

    @property
    def estimate(self) -> State:
        """The estimated :class:`quadjax.State` (what the next stage flies on)."""
        return _estimate(self.memory)


def _estimate(m: EkfMemory) -> State:
    R = rotations.quat_xyzw_to_matrix(m.attitude)
    return State(position=m.position, attitude=m.attitude, linear_velocity=m.velocity,
                 linear_body_velocity=R.T @ m.velocity, angular_velocity=m.angular_velocity,
                 linear_acceleration=m.acceleration)


def _exp(theta: Array) -> Array:
    """The unit quaternion ``Exp(theta)`` ([x, y, z, w]; exact, finite gradient at 0)."""
    n2 = jnp.sum(theta * theta)
    nonzero = n2 > 0
    n = jnp.sqrt(jnp.where(nonzero, n2, 1.0))
    s = jnp.where(nonzero, jnp.sin(0.5 * n) / n, 0.5)
    c = jnp.where(nonzero, jnp.cos(0.5 * n), 1.0)
    return jnp.concatenate([s * theta, c[None]])


def _times_exp(q: Array, theta: Array) -> Array:
    q1 = rotations.quat_multiply_xyzw(q, _exp(theta))
    return q1 / jnp.sqrt(jnp.sum(q1 * q1))


def _unit(v: Array) -> Array:
    return v / jnp.sqrt(jnp.maximum(jnp.sum(v * v), 1e-30))


def triad(accel: Array, mag: Array, field: Array) -> Array:
    """Attitude [x, y, z, w] of FLU w.r.t. ENU from a specific force (at rest: up in the body)
    and a magnetometer reading, given the Earth's field ``field`` (ENU)."""
    t1 = _unit(accel)
    t2 = _unit(jnp.cross(t1, mag))
    t3 = jnp.cross(t1, t2)
    up = jnp.array([0.0, 0.0, 1.0], accel.dtype)
    r1 = up
    r2 = _unit(jnp.cross(up, field))
    r3 = jnp.cross(r1, r2)
    R = jnp.stack([r1, r2, r3], 1) @ jnp.stack([t1, t2, t3], 1).T
    return rotations.matrix_to_quat_xyzw(R)


def _scalar_update(P, dx, h, residual, variance, new):
    """One scalar Kalman update of the accumulated correction ``dx`` (off where not ``new``)."""
    Ph = P @ h
    s = h @ Ph + variance
    k = jnp.where(new, Ph / s, 0.0)
    dx = dx + k * (residual - h @ dx)
    P = P - jnp.outer(k, Ph)
    return P, dx


def _step(params: EkfParams, m: EkfMemory, sensors: Any, dt: Array) -> EkfMemory:
    imu, gps, baro, mag = sensors.imu, sensors.gps, sensors.barometer, sensors.magnetometer
    dtype = m.position.dtype
    eye3 = jnp.eye(3, dtype=dtype)
    g = jnp.array([0.0, 0.0, -1.0], dtype) * params.gravity

    # start: position and velocity from the GPS, attitude from gravity and the field
    if gps is not None and mag is not None:
        q0 = triad(imu.linear_acceleration, mag.magnetic_field, params.field)
        p0, v0 = gps.position, gps.velocity
    else:
        q0, p0, v0 = m.attitude, m.position, m.velocity
    s = jnp.asarray(params.initial_std, dtype)
    P0 = jnp.diag(jnp.repeat(s * s, 3))
    started = m.started
    pick = lambda a, b: jnp.where(started, a, b)  # noqa: E731
    p, v, q = pick(m.position, p0), pick(m.velocity, v0), pick(m.attitude, q0)
    P = pick(m.covariance, P0)
    dt = jnp.where(started, dt, 0.0)  # the first step starts at the fix: nothing to predict

    # predict from the last step's time to this one's with this step's IMU sample (its specific
    # force is the acceleration over the last step, its rate the body rate now)
    f = imu.linear_acceleration - m.accel_bias
    w = imu.angular_velocity - m.gyro_bias
    R = rotations.quat_xyzw_to_matrix(q)
    a = R @ f + g
    p = p + v * dt + 0.5 * a * dt * dt
    v = v + a * dt
    q = _times_exp(q, w * dt)
    A = jnp.zeros((15, 15), dtype)
    A = A.at[0:3, 3:6].set(eye3)
    A = A.at[3:6, 6:9].set(-R @ rotations.hat(f))
    A = A.at[3:6, 9:12].set(-R)
    A = A.at[6:9, 6:9].set(-rotations.hat(w))
    A = A.at[6:9, 12:15].set(-eye3)
    F = jnp.eye(15, dtype=dtype) + dt * A
    q_diag = jnp.concatenate([jnp.zeros(3, dtype), jnp.full(3, params.accel_noise**2),
                              jnp.full(3, params.gyro_noise**2), jnp.full(3, params.accel_bias_walk**2),
                              jnp.full(3, params.gyro_bias_walk**2)]) * dt
    P = F @ P @ F.T + jnp.diag(q_diag)

    # updates: one scalar measurement at a time, corrections accumulated in dx
    dx = jnp.zeros(15, dtype)
    basis = jnp.eye(15, dtype=dtype)
    if gps is not None:
        sp = jnp.asarray(params.gps_position_std, dtype)
        sv = jnp.asarray(params.gps_velocity_std, dtype)
        for i in range(3):
            std = sp[0] if i < 2 else sp[1]
            P, dx = _scalar_update(P, dx, basis[i], gps.position[i] - p[i], std * std, gps.new)
        for i in range(3):
            std = sv[0] if i < 2 else sv[1]
            P, dx = _scalar_update(P, dx, basis[3 + i], gps.velocity[i] - v[i], std * std, gps.new)
    if baro is not None:
        height = baro.pressure_altitude - params.origin_altitude
        P, dx = _scalar_update(P, dx, basis[2], height - p[2], params.baro_std**2, baro.new)
    if mag is not None:
        R = rotations.quat_xyzw_to_matrix(q)
        predicted = R.T @ params.field
        H = rotations.hat(predicted)  # dm / dtheta
        for i in range(3):
            h = jnp.zeros(15, dtype).at[6:9].set(H[i])
            P, dx = _scalar_update(P, dx, h, mag.magnetic_field[i] - predicted[i], params.mag_std**2, mag.new)

    # inject the correction
    p, v = p + dx[0:3], v + dx[3:6]
    q = _times_exp(q, dx[6:9])
    ba, bg = m.accel_bias + dx[9:12], m.gyro_bias + dx[12:15]
    P = 0.5 * (P + P.T)
    R = rotations.quat_xyzw_to_matrix(q)
    return EkfMemory(position=p, velocity=v, attitude=q, accel_bias=ba, gyro_bias=bg, covariance=P,
                     started=jnp.ones((), bool), angular_velocity=imu.angular_velocity - bg,
                     acceleration=R @ (imu.linear_acceleration - ba) + g)


def ekf(suite: Any = None, name: str = "ekf", **params: Any) -> Backend:
    """The ESKF as a backend stage: ``update(state, sensors, ekf_state, dt)`` returns the
    estimated :class:`quadjax.State` (the true ``state`` is not read).

    ``suite`` (the world's :class:`quadjax.sensors.SensorSuite`) gives the Earth's field and the
    origin's altitude; ``params`` override :class:`EkfParams` fields. The sensors must include an
    IMU; the filter uses whichever of GPS, barometer and magnetometer the world carries (it starts
    from GPS and magnetometer when both are there, else from its initial memory at the origin).
    """
    if suite is not None:
        mag = suite.magnetometer
        field = np.zeros(3) if mag is None else np.asarray(mag.field, float)
        params.setdefault("field", field)
        params.setdefault("origin_altitude", float(np.asarray(suite.origin.altitude)))
        params.setdefault("gravity", float(np.asarray(suite.gravity)))
    missing = [k for k in ("field", "origin_altitude") if k not in params]
    if missing:
        raise ValueError(f"ekf needs the sensor suite (ekf(suite)) or {missing} given")
    unknown = sorted(set(params) - set(EkfParams.__dataclass_fields__))
    if unknown:
        raise ValueError(f"unknown EKF parameter(s) {unknown}; the parameters are {list(EkfParams.__dataclass_fields__)}")
    base = EkfParams(**params)

    def init(vehicle):
        dtype = dtype_of(vehicle.mass)
        p = to_jax(base, dtype)
        z3 = jnp.zeros(3, dtype)
        memory = EkfMemory(position=z3, velocity=z3, attitude=jnp.array([0.0, 0.0, 0.0, 1.0], dtype),
                           accel_bias=z3, gyro_bias=z3, covariance=jnp.eye(15, dtype=dtype),
                           started=jnp.zeros((), bool), angular_velocity=z3, acceleration=z3)
        return EkfState(params=p, memory=memory)

    def update(state, sensors, cs: EkfState, dt):
        del state  # flies on the sensors only
        if getattr(sensors, "imu", None) is None:
            raise ValueError(f"the {name} stage needs an IMU: give the world a SensorSuite with imu "
                             "(sim.init(..., sensors=SensorSuite.create(), key=...))")
        memory = _step(cs.params, cs.memory, sensors, jnp.asarray(dt, cs.memory.position.dtype))
        return _estimate(memory), cs.replace(memory=memory)

    return Backend(init=init, update=update, name=name)
