"""Quaternions and rotation matrices, with the component order explicit in every name.

quadjax's own convention, used by :class:`quadjax.State` and every public function, is the
Pegasus / scipy one: a quaternion is ``[x, y, z, w]`` (scalar last) and describes the rotation of
the body frame (FLU) with respect to the world frame (ENU), so ``R @ v_body = v_world``.
MuJoCo stores quaternions scalar first, ``[w, x, y, z]``; the only places that see that order are
:func:`xyzw_to_wxyz` / :func:`wxyz_to_xyzw` and the physics engine that calls them.

All functions are pure ``jax.numpy`` code: they jit, vmap (use ``jax.vmap`` for batches) and
differentiate.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

Array = jax.Array


def xyzw_to_wxyz(q_xyzw: Array) -> Array:
    """Reorder a scalar-last quaternion (Pegasus, scipy) to scalar-first (MuJoCo)."""
    q_xyzw = jnp.asarray(q_xyzw)
    return jnp.concatenate([q_xyzw[..., 3:4], q_xyzw[..., 0:3]], axis=-1)


def wxyz_to_xyzw(q_wxyz: Array) -> Array:
    """Reorder a scalar-first quaternion (MuJoCo) to scalar-last (Pegasus, scipy)."""
    q_wxyz = jnp.asarray(q_wxyz)
    return jnp.concatenate([q_wxyz[..., 1:4], q_wxyz[..., 0:1]], axis=-1)


def identity_xyzw(dtype=None) -> Array:
    """The identity rotation as an ``[x, y, z, w]`` quaternion."""
    return jnp.array([0.0, 0.0, 0.0, 1.0], dtype=dtype)


def quat_xyzw_to_matrix(q_xyzw: Array) -> Array:
    """Rotation matrix of a scalar-last quaternion (normalised first)."""
    q = jnp.asarray(q_xyzw)
    q = q / jnp.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])  # fuses under vmap
    x, y, z, w = q[0], q[1], q[2], q[3]
    return jnp.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quat_xyzw(R: Array) -> Array:
    """Scalar-last quaternion (with ``w >= 0``) of a rotation matrix.

    Shepperd's method: the four candidate formulas are all evaluated and the best-conditioned one
    is selected, so the function has no Python branches and stays jittable and differentiable.
    """
    R = jnp.asarray(R)
    m00, m11, m22 = R[0, 0], R[1, 1], R[2, 2]
    trace = m00 + m11 + m22
    # Candidates, each (x, y, z, w) scaled by 4*component.
    cands = jnp.array(
        [
            [R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1], 1 + trace],
            [1 + m00 - m11 - m22, R[0, 1] + R[1, 0], R[0, 2] + R[2, 0], R[2, 1] - R[1, 2]],
            [R[0, 1] + R[1, 0], 1 - m00 + m11 - m22, R[1, 2] + R[2, 1], R[0, 2] - R[2, 0]],
            [R[0, 2] + R[2, 0], R[1, 2] + R[2, 1], 1 - m00 - m11 + m22, R[1, 0] - R[0, 1]],
        ]
    )
    pivots = jnp.array([1 + trace, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22])
    best = jnp.argmax(pivots)
    q = cands[best] / (2.0 * jnp.sqrt(jnp.maximum(pivots[best], 1e-30)))
    q = q / jnp.linalg.norm(q)
    return jnp.where(q[3] < 0, -q, q)


def quat_multiply_xyzw(q1: Array, q2: Array) -> Array:
    """Hamilton product ``q1 * q2`` of scalar-last quaternions (rotation q2 first, then q1)."""
    x1, y1, z1, w1 = q1[0], q1[1], q1[2], q1[3]
    x2, y2, z2, w2 = q2[0], q2[1], q2[2], q2[3]
    return jnp.array(
        [
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        ]
    )


def from_rpy(roll: float, pitch: float, yaw: float) -> Array:
    """Scalar-last quaternion of ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)`` (angles in radians).

    Equal to ``scipy.spatial.transform.Rotation.from_euler("xyz", [roll, pitch, yaw]).as_quat()``.
    """
    cr, sr = jnp.cos(roll / 2), jnp.sin(roll / 2)
    cp, sp = jnp.cos(pitch / 2), jnp.sin(pitch / 2)
    cy, sy = jnp.cos(yaw / 2), jnp.sin(yaw / 2)
    return jnp.array(
        [
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
            cr * cp * cy + sr * sp * sy,
        ]
    )


def vee(S: Array) -> Array:
    """The vee map so(3) -> R^3 (inverse of :func:`hat`)."""
    return jnp.array([-S[1, 2], S[0, 2], -S[0, 1]])


def hat(v: Array) -> Array:
    """The skew-symmetric matrix of ``v`` (``hat(v) @ u == cross(v, u)``)."""
    return jnp.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
