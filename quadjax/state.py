"""The vehicle state seen by backends, with Pegasus' fields, frames and NED/FRD views.

Frames: the world frame is ENU (x east, y north, z up) and the body frame is FLU (x front,
y left, z up), as in Pegasus. ``attitude`` is the quaternion of FLU with respect to ENU in
**scalar-last order** ``[x, y, z, w]`` (Pegasus and scipy order; MuJoCo's own ``qpos`` is
scalar-first and is converted at the engine boundary, :mod:`quadjax.engines.mjx`).

The ``*_ned`` / ``*_frd`` methods give the PX4-style views: ENU->NED maps (x, y, z) to
(y, x, -z), FLU->FRD maps (x, y, z) to (x, -y, -z) and the NED/FRD attitude is
``R_ENU->NED @ R @ R_FLU->FRD``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from quadjax import rotations
from quadjax._pytree import pytree_dataclass

Array = jax.Array

#: Rotation taking ENU coordinates to NED coordinates.
ENU_TO_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
#: Rotation taking FLU coordinates to FRD coordinates (its own inverse).
FLU_TO_FRD = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])


def _apply(M: np.ndarray, v: Array) -> Array:
    v = jnp.asarray(v)
    return jnp.asarray(M, dtype=v.dtype) @ v


@pytree_dataclass
class State:
    """Rigid-body state of one vehicle (leading batch axes allowed under ``vmap``).

    Attributes
    ----------
    position:
        Body origin in the world frame, ENU, metres, shape (3,).
    attitude:
        Quaternion of FLU w.r.t. ENU, **[x, y, z, w]**, shape (4,).
    linear_velocity:
        Velocity in the world frame, ENU, m/s.
    linear_body_velocity:
        The same velocity expressed in the body frame, FLU, m/s.
    angular_velocity:
        Angular velocity of the body w.r.t. the world, expressed in FLU, rad/s.
    linear_acceleration:
        Acceleration in the world frame, ENU, m/s^2 (velocity change over the last physics step;
        zero before the first step).
    """

    position: Array
    attitude: Array
    linear_velocity: Array
    linear_body_velocity: Array
    angular_velocity: Array
    linear_acceleration: Array

    @classmethod
    def create(
        cls,
        position=(0.0, 0.0, 0.0),
        attitude=(0.0, 0.0, 0.0, 1.0),
        linear_velocity=(0.0, 0.0, 0.0),
        angular_velocity=(0.0, 0.0, 0.0),
        dtype=None,
    ) -> "State":
        """A state from position, attitude (**[x, y, z, w]**), world velocity and body rates.

        Traceable; with concrete inputs it is assembled in numpy in the target dtype and put on
        the device once (no small XLA compilation per operation).
        """
        parts = (position, attitude, linear_velocity, angular_velocity)
        if not any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(parts)):
            return cls._create_host(*parts, dtype=dtype)
        p = jnp.asarray(position, dtype=dtype)
        dtype = p.dtype if dtype is None else dtype
        q = jnp.asarray(attitude, dtype=dtype)
        q = q / jnp.linalg.norm(q)
        v = jnp.asarray(linear_velocity, dtype=dtype)
        w = jnp.asarray(angular_velocity, dtype=dtype)
        R = rotations.quat_xyzw_to_matrix(q)
        return cls(
            position=p,
            attitude=q,
            linear_velocity=v,
            linear_body_velocity=R.T @ v,
            angular_velocity=w,
            linear_acceleration=jnp.zeros_like(p),
        )

    @classmethod
    def _create_host(cls, position, attitude, linear_velocity, angular_velocity, dtype=None) -> "State":
        p = np.asarray(position)
        if dtype is None:
            dtype = p.dtype if isinstance(position, jax.Array) else jnp.result_type(float)
            if not np.issubdtype(np.dtype(dtype), np.floating):
                dtype = jnp.result_type(float)
        dtype = np.dtype(dtype)
        p = np.asarray(position, dtype)
        q = np.asarray(attitude, dtype)
        q = q / np.sqrt(np.sum(q * q))
        v = np.asarray(linear_velocity, dtype)
        w = np.asarray(angular_velocity, dtype)
        x, y, z, s = q
        R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * s), 2 * (x * z + y * s)],
                      [2 * (x * y + z * s), 1 - 2 * (x * x + z * z), 2 * (y * z - x * s)],
                      [2 * (x * z - y * s), 2 * (y * z + x * s), 1 - 2 * (x * x + y * y)]], dtype)
        put = jax.device_put
        return cls(position=put(p), attitude=put(q), linear_velocity=put(v), linear_body_velocity=put(R.T @ v),
                   angular_velocity=put(w), linear_acceleration=put(np.zeros_like(p)))

    # ----------------------------------------------------------------------------- derived
    @property
    def rotation_matrix(self) -> Array:
        """``R`` with ``R @ v_flu = v_enu``."""
        return rotations.quat_xyzw_to_matrix(self.attitude)

    # ------------------------------------------------------------------ NED / FRD views
    def get_position_ned(self) -> Array:
        """Position in NED."""
        return _apply(ENU_TO_NED, self.position)

    def get_attitude_ned_frd(self) -> Array:
        """Quaternion **[x, y, z, w]** of FRD w.r.t. NED."""
        R = self.rotation_matrix
        R = jnp.asarray(ENU_TO_NED, R.dtype) @ R @ jnp.asarray(FLU_TO_FRD, R.dtype)
        return rotations.matrix_to_quat_xyzw(R)

    def get_linear_body_velocity_frd(self) -> Array:
        """Body velocity in FRD."""
        return _apply(FLU_TO_FRD, self.linear_body_velocity)

    def get_linear_velocity_ned(self) -> Array:
        """World velocity in NED."""
        return _apply(ENU_TO_NED, self.linear_velocity)

    def get_angular_velocity_frd(self) -> Array:
        """Body rates in FRD."""
        return _apply(FLU_TO_FRD, self.angular_velocity)

    def get_linear_acceleration_ned(self) -> Array:
        """World acceleration in NED."""
        return _apply(ENU_TO_NED, self.linear_acceleration)
