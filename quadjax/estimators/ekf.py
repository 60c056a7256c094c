"""An error-state extended Kalman filter (ESKF) fusing IMU, GPS, barometer and magnetometer.

Nominal state: position ``p`` and velocity ``v`` (ENU), attitude ``q`` (FLU w.r.t. ENU,
**[x, y, z, w]**), accelerometer and gyroscope biases ``b_a``, ``b_g`` (FLU). Error state (15):
``dx = (dp, dv, dtheta, db_a, db_g)`` with the attitude error in the body frame,
``q_true = q * Exp(dtheta)`` (Sola, "Quaternion kinematics for the error-state Kalman filter",
2017, sections 5-7, local-frame variant).

Every physics step, with this step's IMU sample (specific force ``f_m``, rate ``w_m``):

* **predict** from the last step's time to this one's: ``f = f_m - b_a``, ``w = w_m - b_g``,
  ``a = R f + g``; ``p += v dt + a dt^2 / 2``, ``v += a dt``, ``q = q * Exp(w dt)``;
  ``P = F P F^T + Q`` with ``F = I + dt A`` (``A``: ``dp/dv = I``, ``dv/dtheta = -R [f]x``,
  ``dv/db_a = -R``, ``dtheta/dtheta = -[w]x``, ``dtheta/db_g = -I``) and ``Q`` from the IMU's noise
  densities and bias random walks (``sigma^2 dt`` per axis);
* **update**, on each sensor's new samples, one scalar measurement at a time (``R`` diagonal):
  GPS position and velocity (local ENU, ``H`` picks ``dp`` / ``dv``), barometer height
  (``pressure_altitude - origin.altitude``; the ISA is the atmosphere, so no offset is estimated),
  magnetometer field (``m = R^T B``, ``H = [m]x`` on ``dtheta``; its bias is left to the
  measurement noise);
* the accumulated correction is injected into the nominal state once per step
  (``q = q * Exp(dtheta)``) and the error reset (the reset Jacobian is taken as ``I``).

The filter starts on the first step: position and velocity from the GPS, attitude from the
accelerometer's gravity direction and the magnetometer's field (TRIAD; without a magnetometer, the
tilt from gravity and yaw 0), biases zero. Without a GPS it starts at the origin at rest.

Written on components (:mod:`quadjax.linalg`), as every stage of the loop: the covariance is its
120 upper-triangle scalars, and ``F P F^T`` and the updates skip ``F``'s and ``H``'s structural
zeros at trace time (about 1,000 multiply-adds for the prediction, 150-200 per scalar update), so
the filter is elementwise arithmetic: it runs in the array loop, the fused loop and the Pallas
kernel, with gradients. Its parameters (:class:`EkfParams`, in the backend state's ``params``)
are differentiable: with the noise keys fixed, ``grad`` reaches the filter's noise parameters.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from quadjax import linalg
from quadjax._pytree import dtype_of, pytree_dataclass, to_jax
from quadjax.backends import Backend
from quadjax.constants import GRAVITY
from quadjax.sensors.base import when
from quadjax.state import State

Array = jax.Array

#: size of the error state: (dp, dv, dtheta, db_a, db_g)
N = 15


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
    """Nominal state, covariance (``covariance[i]`` holds row ``i`` from the diagonal on:
    ``P[i, i:]``), whether the filter has started, and the bias-corrected rate and acceleration."""

    position: Any
    velocity: Any
    attitude: Any
    accel_bias: Any
    gyro_bias: Any
    covariance: tuple
    started: Array
    angular_velocity: Any
    acceleration: Any


@pytree_dataclass
class EkfState:
    """The ESKF backend's state: :class:`EkfParams` and :class:`EkfMemory`."""

    params: EkfParams
    memory: EkfMemory

    @property
    def estimate(self) -> State:
        """The estimated :class:`quadjax.State` (what the next stage flies on)."""
        return _estimate(self.memory)

    @property
    def covariance(self) -> Array:
        """The full ``(15, 15)`` error covariance (arrays; for analysis)."""
        return covariance_matrix(self.memory.covariance)


def covariance_matrix(rows: tuple) -> Array:
    """The symmetric ``(..., 15, 15)`` matrix of upper-triangle rows (arrays or components)."""
    rows = [jnp.stack([jnp.asarray(x) for x in r], -1) if isinstance(r, tuple) else jnp.asarray(r) for r in rows]
    full = [[None] * N for _ in range(N)]
    for i in range(N):
        for j in range(i, N):
            full[i][j] = full[j][i] = rows[i][..., j - i]
    return jnp.stack([jnp.stack(r, -1) for r in full], -2)


def _estimate(m: EkfMemory) -> State:
    L = linalg
    form = L.form_of(m.position)
    q = L.split(m.attitude)
    body = L.rotate_back(L.rotation(q), L.split(m.velocity))
    return State(position=m.position, attitude=m.attitude, linear_velocity=m.velocity,
                 linear_body_velocity=form(body), angular_velocity=m.angular_velocity,
                 linear_acceleration=m.acceleration)


# ------------------------------------------------------------------ structured algebra
def _mul(a, b):
    """``a * b`` with a Python ``1.0`` as the static identity (no multiply traced)."""
    if isinstance(a, float) and a == 1.0:
        return b
    return a * b


def _get(P: tuple, i: int, j: int):
    return P[i][j - i] if j >= i else P[j][i - j]


def _propagate(P: tuple, F: list, q_diag: list) -> tuple:
    """``F P F^T + diag(q)`` (upper triangle) for ``F`` given as rows ``{column: value}``."""
    FP = [[linalg.vsum(tuple(_mul(v, _get(P, k, j)) for k, v in F[i].items())) for j in range(N)] for i in range(N)]
    out = []
    for i in range(N):
        row = []
        for j in range(i, N):
            x = linalg.vsum(tuple(_mul(v, FP[i][k]) for k, v in F[j].items()))
            if i == j and q_diag[i] is not None:
                x = x + q_diag[i]
            row.append(x)
        out.append(tuple(row))
    return tuple(out)


def _scalar_update(P: tuple, dx: list, h: dict, residual, variance):
    """One scalar Kalman update (``H`` a row ``{column: value}``) of ``P`` and the accumulated
    correction ``dx`` (``residual`` is against the nominal state, ``H dx`` is taken off)."""
    Ph = [linalg.vsum(tuple(_mul(v, _get(P, i, c)) for c, v in h.items())) for i in range(N)]
    s = linalg.vsum(tuple(_mul(v, Ph[c]) for c, v in h.items())) + variance
    inv = 1.0 / s
    innovation = residual - linalg.vsum(tuple(_mul(v, dx[c]) for c, v in h.items()))
    k = [Ph[i] * inv for i in range(N)]
    dx = [dx[i] + k[i] * innovation for i in range(N)]
    P = tuple(tuple(_get(P, i, j) - k[i] * Ph[j] for j in range(i, N)) for i in range(N))
    return P, dx


def triad(accel, mag, field):
    """Attitude (x, y, z, w) of FLU w.r.t. ENU from a specific force (at rest: up in the body)
    and a magnetometer reading, given the Earth's field ``field`` (ENU); components."""
    L = linalg
    t1 = L.vnormalize(L.split(accel))
    t2 = L.vnormalize(L.vcross(t1, L.split(mag)))
    t3 = L.vcross(t1, t2)
    b = L.split(field)
    zero = jnp.zeros_like(t1[0])
    r1 = (zero, zero, zero + 1.0)
    r2 = L.vnormalize((-b[1] + zero, b[0] + zero, zero))
    r3 = L.vcross(r1, r2)
    R = tuple(tuple(r1[i] * t1[j] + r2[i] * t2[j] + r3[i] * t3[j] for j in range(3)) for i in range(3))
    return L.quat_from_rotation(R)


def _skew(v):
    """Rows of ``[v]x`` as ``{column: value}`` (its zeros left out)."""
    return ({1: -v[2], 2: v[1]}, {0: v[2], 2: -v[0]}, {0: -v[1], 1: v[0]})


# ------------------------------------------------------------------------------- the step
def _step(params: EkfParams, m: EkfMemory, sensors: Any, dt: Array) -> EkfMemory:
    L = linalg
    imu, gps, baro, mag = sensors.imu, sensors.gps, sensors.barometer, sensors.magnetometer
    p, v, q = L.split(m.position), L.split(m.velocity), L.split(m.attitude)
    ba, bg = L.split(m.accel_bias), L.split(m.gyro_bias)
    P = tuple(L.split(r) for r in m.covariance)
    f_m, w_m = L.split(imu.linear_acceleration), L.split(imu.angular_velocity)
    started = m.started

    # start: position and velocity from the GPS, attitude from gravity and the field (without a
    # magnetometer: the tilt from gravity, yaw 0)
    def pick(a, b):
        return tuple(jnp.where(started, x, y) for x, y in zip(a, b))

    if gps is not None:
        p, v = pick(p, L.split(gps.position)), pick(v, L.split(gps.velocity))
    if mag is not None:
        q = pick(q, triad(f_m, mag.magnetic_field, params.field))
    else:
        q = pick(q, triad(f_m, (1.0, 0.0, 0.0), (1.0, 0.0, 0.0)))
    s0 = L.split(params.initial_std)
    P = tuple(tuple(jnp.where(started, P[i][j - i], (s0[i // 3] * s0[i // 3]) if i == j else 0.0)
                    for j in range(i, N)) for i in range(N))
    dt = jnp.where(started, dt, 0.0)  # the first step starts at the fix: nothing to predict

    # predict: this step's IMU sample (its specific force is the acceleration over the last
    # step, its rate the body rate now) carries the state from the last step's time to this one's
    g = (0.0, 0.0, -params.gravity)
    f = L.vsub(f_m, ba)
    w = L.vsub(w_m, bg)
    R = L.rotation(q)
    a = tuple(L.vdot(R[i], f) + g[i] for i in range(3))
    p = tuple(p[i] + v[i] * dt + 0.5 * a[i] * dt * dt for i in range(3))
    v = tuple(v[i] + a[i] * dt for i in range(3))
    q = L.quat_integrate(q, L.vscale(dt, w), 1.0)  # q * Exp(w dt)
    fx = (L.vcross(f, (1.0, 0.0, 0.0)), L.vcross(f, (0.0, 1.0, 0.0)), L.vcross(f, (0.0, 0.0, 1.0)))
    M1 = [[-dt * L.vdot(R[r], fx[j]) for j in range(3)] for r in range(3)]  # dt * (-R [f]x)
    skew_w = _skew(w)
    F = []
    for i in range(3):
        F.append({i: 1.0, 3 + i: dt})
    for r in range(3):
        F.append({3 + r: 1.0, **{6 + j: M1[r][j] for j in range(3)}, **{9 + j: -dt * R[r][j] for j in range(3)}})
    for r in range(3):
        F.append({6 + r: 1.0, **{6 + j: -dt * x for j, x in skew_w[r].items()}, 12 + r: -dt})
    for i in range(9, N):
        F.append({i: 1.0})
    qv = (params.accel_noise ** 2 * dt, params.gyro_noise ** 2 * dt, params.accel_bias_walk ** 2 * dt,
          params.gyro_bias_walk ** 2 * dt)
    P = _propagate(P, F, [None] * 3 + [qv[(i - 3) // 3] for i in range(3, N)])

    # updates, one scalar at a time; the correction accumulates in dx
    dx = [jnp.zeros_like(p[0])] * N
    if gps is not None:
        sp, sv = L.split(params.gps_position_std), L.split(params.gps_velocity_std)

        def fuse_gps(P=P, dx=dx):
            gp, gv = L.split(gps.position), L.split(gps.velocity)
            for i in range(3):
                std = sp[0] if i < 2 else sp[1]
                P, dx = _scalar_update(P, dx, {i: 1.0}, gp[i] - p[i], std * std)
            for i in range(3):
                std = sv[0] if i < 2 else sv[1]
                P, dx = _scalar_update(P, dx, {3 + i: 1.0}, gv[i] - v[i], std * std)
            return P, dx

        P, dx = when(gps.new, fuse_gps, lambda P=P, dx=dx: (P, dx))
    if baro is not None:
        def fuse_baro(P=P, dx=dx):
            height = baro.pressure_altitude - params.origin_altitude
            return _scalar_update(P, dx, {2: 1.0}, height - p[2], params.baro_std ** 2)

        P, dx = when(baro.new, fuse_baro, lambda P=P, dx=dx: (P, dx))
    if mag is not None:
        def fuse_mag(P=P, dx=dx):
            predicted = L.rotate_back(L.rotation(q), L.split(params.field))
            m_b = L.split(mag.magnetic_field)
            for i, row in enumerate(_skew(predicted)):  # dm / dtheta = [m]x
                P, dx = _scalar_update(P, dx, {6 + c: x for c, x in row.items()}, m_b[i] - predicted[i],
                                       params.mag_std ** 2)
            return P, dx

        P, dx = when(mag.new, fuse_mag, lambda P=P, dx=dx: (P, dx))

    # inject the correction
    p = L.vadd(p, dx[0:3])
    v = L.vadd(v, dx[3:6])
    q = L.quat_integrate(q, tuple(dx[6:9]), 1.0)  # q * Exp(dtheta)
    ba, bg = L.vadd(ba, dx[9:12]), L.vadd(bg, dx[12:15])
    R = L.rotation(q)
    f = L.vsub(f_m, ba)
    acc = tuple(L.vdot(R[i], f) + g[i] for i in range(3))
    return EkfMemory(position=p, velocity=v, attitude=q, accel_bias=ba, gyro_bias=bg, covariance=P,
                     started=jnp.ones_like(started), angular_velocity=L.vsub(w_m, bg), acceleration=acc)


def _in_form(template: EkfMemory, m: EkfMemory) -> EkfMemory:
    """``m`` (components) in the form of ``template``: arrays where it holds arrays."""
    if isinstance(template.position, tuple):
        return m
    join = linalg.join
    return m.replace(position=join(m.position), velocity=join(m.velocity), attitude=join(m.attitude),
                     accel_bias=join(m.accel_bias), gyro_bias=join(m.gyro_bias),
                     covariance=tuple(join(r) for r in m.covariance),
                     angular_velocity=join(m.angular_velocity), acceleration=join(m.acceleration))


def ekf(suite: Any = None, name: str = "ekf", **params: Any) -> Backend:
    """The ESKF as a backend stage: ``update(state, sensors, ekf_state, dt)`` returns the
    estimated :class:`quadjax.State` (the true ``state`` is not read).

    ``suite`` (the world's :class:`quadjax.sensors.SensorSuite`) gives the Earth's field and the
    origin's altitude; ``params`` override :class:`EkfParams` fields. The sensors must include an
    IMU; the filter uses whichever of GPS, barometer and magnetometer the world carries.
    """
    if suite is not None:
        if np.ndim(suite.gravity) or np.ndim(suite.origin.altitude):
            raise ValueError("ekf(suite) takes one world's SensorSuite (its field and origin are the filter's "
                             "references), not a batched one: pass the nominal suite")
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
        rows = tuple(jnp.asarray(np.eye(N)[i, i:], dtype) for i in range(N))
        memory = EkfMemory(position=z3, velocity=z3, attitude=jnp.array([0.0, 0.0, 0.0, 1.0], dtype),
                           accel_bias=z3, gyro_bias=z3, covariance=rows, started=jnp.zeros((), bool),
                           angular_velocity=z3, acceleration=z3)
        return EkfState(params=p, memory=memory)

    def update(state, sensors, cs: EkfState, dt):
        del state  # flies on the sensors only
        if getattr(sensors, "imu", None) is None:
            raise ValueError(f"the {name} stage needs an IMU: give the world a SensorSuite with imu "
                             "(sim.init(..., sensors=SensorSuite.create(), key=...))")
        memory = _in_form(cs.memory, _step(cs.params, cs.memory, sensors, dt))
        return _estimate(memory), cs.replace(memory=memory)

    return Backend(init=init, update=update, name=name, components=True)
