"""The IMU: a three-axis gyroscope and accelerometer, PX4's SITL model without Pegasus' defects.

Per axis, at each sample (``dt_s`` apart)::

    gyro  = w + b_g + b_g0 + (sigma_g / sqrt(dt_s)) n          b_g: Gauss–Markov (random walk, tau_g)
    accel = f + b_a + b_a0 + (sigma_a / sqrt(dt_s)) n          b_a: Gauss–Markov (random walk, tau_a)

``w`` is the true body rate (FLU), ``f = R^T (a - g)`` the true specific force in FLU, from the
acceleration the engine integrated over the last step (:attr:`quadjax.State.linear_acceleration`,
the ground's push included; not a difference of sampled velocities). At rest it reads
``(0, 0, +g)`` in FLU, ``(0, 0, -g)`` in FRD. ``b_g0``, ``b_a0`` are the turn-on biases, drawn once
per world (standard deviations ``*_turn_on_bias``). The bias steps are
:func:`quadjax.noise.gauss_markov`.

What Pegasus gets wrong and this model does not (each checked in ``tests/test_sensors.py``): its
gyroscope bias uses the accelerometer's correlation time; its accelerometer bias is driven by
uniform (always positive) samples and is never added to the measurement; the turn-on biases are
read but never applied; the acceleration is finite-differenced from sampled velocities.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from quadjax import linalg, noise, rotations
from quadjax._pytree import pytree_dataclass, static_field
from quadjax.state import ENU_TO_NED, FLU_TO_FRD

Array = jax.Array

#: noise streams (quadjax.noise) of the IMU: per-sample noise and bias steps, and turn-on biases
STREAM, TURN_ON_STREAM = 1, 2


@pytree_dataclass
class ImuParams:
    """IMU parameters (Pegasus' / PX4 SITL's defaults). Noise densities in unit/sqrt(Hz), random
    walks in unit/s/sqrt(Hz), correlation times in s, turn-on biases (standard deviations) in
    rad/s and m/s^2, ``rate`` in Hz (static: the sampling schedule is the same in every world)."""

    gyro_noise_density: Array = 3.3937e-4
    gyro_random_walk: Array = 3.8785e-5
    gyro_bias_correlation_time: Array = 1000.0
    gyro_turn_on_bias: Array = 0.00873
    accel_noise_density: Array = 0.004
    accel_random_walk: Array = 0.006
    accel_bias_correlation_time: Array = 300.0
    accel_turn_on_bias: Array = 0.196
    rate: float = static_field(default=250.0)


@pytree_dataclass
class ImuState:
    """The IMU's evolving biases and its fixed turn-on biases (FLU, per axis)."""

    gyro_bias: Array
    accel_bias: Array
    gyro_turn_on: Array
    accel_turn_on: Array


@pytree_dataclass
class ImuSample:
    """An IMU sample. ``angular_velocity`` (rad/s) and ``linear_acceleration`` (specific force,
    m/s^2) in the body frame FLU; ``attitude`` the true quaternion of FLU w.r.t. ENU, **[x, y, z,
    w]** (Pegasus' IMU reports it too); ``new``: sampled this step."""

    angular_velocity: Array
    linear_acceleration: Array
    attitude: Array
    new: Array

    def get_attitude_ned_frd(self) -> Array:
        """Quaternion **[x, y, z, w]** of FRD w.r.t. NED (Pegasus' ``orientation``)."""
        R = rotations.quat_xyzw_to_matrix(self.attitude)
        return rotations.matrix_to_quat_xyzw(jnp.asarray(ENU_TO_NED, R.dtype) @ R @ jnp.asarray(FLU_TO_FRD, R.dtype))

    def get_angular_velocity_frd(self) -> Array:
        w = self.angular_velocity
        return jnp.stack([w[..., 0], -w[..., 1], -w[..., 2]], -1)

    def get_linear_acceleration_frd(self) -> Array:
        a = self.linear_acceleration
        return jnp.stack([a[..., 0], -a[..., 1], -a[..., 2]], -1)


def init(params: ImuParams, key: Array, dtype) -> ImuState:
    """Zero Gauss–Markov biases and the turn-on biases of ``key``."""
    n = noise.normals(key, 0, dtype, n=6, stream=TURN_ON_STREAM)
    zero = jnp.zeros((3,), dtype)
    return ImuState(gyro_bias=zero, accel_bias=zero,
                    gyro_turn_on=params.gyro_turn_on_bias * jnp.stack(n[:3]),
                    accel_turn_on=params.accel_turn_on_bias * jnp.stack(n[3:]))


def measure(params: ImuParams, state: ImuState, truth, gravity: Array, sample_dt: Array, n: tuple):
    """``(sample fields, new ImuState)`` from the true :class:`quadjax.State` ``truth`` and 12 unit
    normals ``n`` (components; see :func:`quadjax.sensors.step` for the schedule)."""
    L = linalg
    R = L.rotation(L.split(truth.attitude))
    a = L.split(truth.linear_acceleration)
    f = L.rotate_back(R, (a[0], a[1], a[2] + gravity))  # specific force: a - g, g = (0, 0, -gravity)
    w = L.split(truth.angular_velocity)
    bg = tuple(noise.gauss_markov(b, params.gyro_random_walk, params.gyro_bias_correlation_time, sample_dt, z)
               for b, z in zip(L.split(state.gyro_bias), n[6:9]))
    ba = tuple(noise.gauss_markov(b, params.accel_random_walk, params.accel_bias_correlation_time, sample_dt, z)
               for b, z in zip(L.split(state.accel_bias), n[9:12]))
    sg = params.gyro_noise_density / jnp.sqrt(sample_dt)
    sa = params.accel_noise_density / jnp.sqrt(sample_dt)
    g0, a0 = L.split(state.gyro_turn_on), L.split(state.accel_turn_on)
    gyro = tuple(w[i] + bg[i] + g0[i] + sg * n[i] for i in range(3))
    accel = tuple(f[i] + ba[i] + a0[i] + sa * n[3 + i] for i in range(3))
    fields = dict(angular_velocity=gyro, linear_acceleration=accel, attitude=L.split(truth.attitude))
    return fields, state.replace(gyro_bias=bg, accel_bias=ba)
