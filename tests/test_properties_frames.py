"""Property-based tests (hypothesis, derandomized: tests/conftest.py) of the frame and quaternion code.

quadjax's quaternions are [x, y, z, w] (scalar last), the rotation of FLU (body) w.r.t. ENU
(world); MuJoCo's are [w, x, y, z]. The references are float64 numpy transcriptions written here
from the definitions, not from the library: the Hamilton product in vector form
``(w1 w2 - v1.v2, w1 v2 + w2 v1 + v1 x v2)``, Rodrigues' formula of an axis and angle, the product
of elementary rotations for roll-pitch-yaw, ``exp`` of a constant body rate, and scipy's
``Rotation`` as an outside check. Every library function is traced once (float64) inside one
jitted function that the examples then feed.
"""

from __future__ import annotations


import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import assume, given, strategies as st
from scipy.spatial.transform import Rotation

from quadjax import linalg as L, rotations as rot
from quadjax.state import ENU_TO_NED, FLU_TO_FRD, State

# ------------------------------------------------------------------------ numpy references
def np_hat(v):
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def np_quat_mul(q1, q2):
    """Hamilton product of [x, y, z, w] quaternions, in vector form."""
    v1, w1, v2, w2 = np.asarray(q1[:3]), q1[3], np.asarray(q2[:3]), q2[3]
    return np.concatenate([w1 * v2 + w2 * v1 + np.cross(v1, v2), [w1 * w2 - v1 @ v2]])


def np_axis_angle_quat(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return np.concatenate([np.sin(angle / 2) * axis, [np.cos(angle / 2)]])


def np_rodrigues(axis, angle):
    """Rotation matrix of ``angle`` about ``axis``: I + sin(a) K + (1 - cos(a)) K^2."""
    K = np_hat(np.asarray(axis, float) / np.linalg.norm(axis))
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def np_rotvec_matrix(r):
    """Rotation matrix of a rotation vector (identity at 0)."""
    a = np.linalg.norm(r)
    return np.eye(3) if a == 0 else np_rodrigues(r, a)


def np_quat_axis_angle(q):
    """Axis and angle of a unit [x, y, z, w] quaternion (any axis for the identity)."""
    s = np.linalg.norm(q[:3])
    if s == 0:
        return np.array([1.0, 0.0, 0.0]), 0.0
    return q[:3] / s, 2.0 * np.arctan2(s, q[3])


def np_rpy_matrix(roll, pitch, yaw):
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


# ENU -> NED and FLU -> FRD from their definitions (NED: x north = ENU y, y east = ENU x, z down;
# FRD: x front, y right = -left, z down = -up), not from quadjax.state
NP_ENU_TO_NED = np.array([[0, 1, 0], [1, 0, 0], [0, 0, -1]], float)
NP_FLU_TO_FRD = np.diag([1.0, -1.0, -1.0])


def same_rotation(q1, q2, atol):
    """q and -q are the same rotation."""
    q1, q2 = np.asarray(q1), np.asarray(q2)
    return min(np.max(np.abs(q1 - q2)), np.max(np.abs(q1 + q2))) <= atol


# ---------------------------------------------------------------------- strategies
unit = st.floats(-1.0, 1.0, allow_subnormal=False)  # XLA on the CPU flushes subnormals to 0
special_quats = st.sampled_from([
    (0.0, 0.0, 0.0, 1.0), (0.0, 0.0, 0.0, -1.0), (1.0, 0.0, 0.0, 0.0), (0.0, 1.0, 0.0, 0.0),
    (0.0, 0.0, 1.0, 0.0), (0.6, 0.8, 0.0, 0.0), (0.5, 0.5, 0.5, 0.5), (0.0, 0.0, 0.7071067811865476, 0.7071067811865476),
    (1.0, 0.0, 0.0, 1e-9), (0.0, -1.0, 1e-12, -1e-9), (0.70710678, 0.0, 0.70710678, 1e-7),
])


@st.composite
def quats(draw):
    """Unit [x, y, z, w] quaternions, with 180-degree and near-180-degree rotations (w ~ 0) often."""
    q = np.asarray(draw(st.one_of(special_quats, st.tuples(unit, unit, unit, unit))), float)
    n = np.linalg.norm(q)
    assume(n > 1e-3)
    return q / n


vec = st.tuples(*[st.floats(-100.0, 100.0, allow_subnormal=False)] * 3).map(np.asarray)
angle = st.floats(-10.0, 10.0)
axis = st.tuples(unit, unit, unit).map(np.asarray).filter(lambda a: np.linalg.norm(a) > 1e-3)


# ---------------------------------------------------------------- the library, traced once
def _everything(q1, q2, v, w, dt, rpy):
    R1 = rot.quat_xyzw_to_matrix(q1)
    Rc = L.join(L.rotation(L.split(q1)))
    s = State.create(position=v, attitude=q1, linear_velocity=v, angular_velocity=w)
    s = s.replace(linear_acceleration=v)
    return dict(
        wxyz=rot.xyzw_to_wxyz(q1), back=rot.wxyz_to_xyzw(rot.xyzw_to_wxyz(q1)), xyzw=rot.wxyz_to_xyzw(q1),
        R1=R1, R1_scaled=rot.quat_xyzw_to_matrix(-3.7 * q1), R_comp=Rc,
        q_of_R=rot.matrix_to_quat_xyzw(R1), q_of_R_comp=L.join(L.quat_from_rotation(L.split(R1))),
        prod=rot.quat_multiply_xyzw(q1, q2), prod_comp=L.join(L.quat_multiply(L.split(q1), L.split(q2))),
        R2=rot.quat_xyzw_to_matrix(q2),
        R_prod=rot.quat_xyzw_to_matrix(rot.quat_multiply_xyzw(q1, q2)),
        rotate=L.join(L.rotate(L.split(R1), L.split(v))), rotate_back=L.join(L.rotate_back(L.split(R1), L.split(v))),
        hat_v_w=rot.hat(v) @ w, vee_hat=rot.vee(rot.hat(v)),
        rpy=rot.from_rpy(rpy[0], rpy[1], rpy[2]),
        integ=L.join(L.quat_integrate(L.split(q1), L.split(w), dt)),
        integ_twice=L.join(L.quat_integrate(L.quat_integrate(L.split(q1), L.split(w), dt), L.split(w), 2.0 * dt)),
        integ_3dt=L.join(L.quat_integrate(L.split(q1), L.split(w), 3.0 * dt)),
        normalize=L.normalize(v),
        s_att=s.attitude, s_vb=s.linear_body_velocity, s_R=s.rotation_matrix,
        p_ned=s.get_position_ned(), v_ned=s.get_linear_velocity_ned(), a_ned=s.get_linear_acceleration_ned(),
        vb_frd=s.get_linear_body_velocity_frd(), w_frd=s.get_angular_velocity_frd(),
        q_ned_frd=s.get_attitude_ned_frd(),
    )


_jitted = jax.jit(_everything)


def run(q1, q2=None, v=(1.0, 2.0, 3.0), w=(0.1, -0.2, 0.3), dt=0.01, rpy=(0.0, 0.0, 0.0)):
    """The library's outputs, float64, as numpy."""
    q2 = q1 if q2 is None else q2
    with jax.enable_x64(True):
        args = [jnp.asarray(np.asarray(x, np.float64)) for x in (q1, q2, v, w, dt, rpy)]
        out = _jitted(*args)
        return {k: np.asarray(x) for k, x in out.items()}


# ---------------------------------------------------------------------------- properties
@given(q=quats())
def test_component_order_conversions(q):
    out = run(q)
    np.testing.assert_array_equal(out["wxyz"], [q[3], q[0], q[1], q[2]])
    np.testing.assert_array_equal(out["xyzw"], [q[1], q[2], q[3], q[0]])
    np.testing.assert_array_equal(out["back"], q)


@given(ax=axis, a=angle, v=vec)
def test_rotation_matrix_is_rodrigues(ax, a, v):
    q = np_axis_angle_quat(ax, a)
    out = run(q, v=v)
    R = np_rodrigues(ax, a)
    np.testing.assert_allclose(out["R1"], R, atol=1e-14)
    np.testing.assert_allclose(out["R_comp"], R, atol=1e-14)
    np.testing.assert_allclose(out["R1_scaled"], R, atol=1e-14)  # normalised first; q and -q alike
    np.testing.assert_allclose(out["R1"], Rotation.from_quat(q).as_matrix(), atol=1e-14)  # scipy: [x, y, z, w]
    np.testing.assert_allclose(out["rotate"], R @ v, atol=1e-12)
    np.testing.assert_allclose(out["rotate_back"], R.T @ v, atol=1e-12)


@given(q=quats())
def test_rotation_matrix_is_orthonormal(q):
    R = run(q)["R1"]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-14)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-14)


@given(q=quats())
def test_matrix_to_quaternion_inverts_and_is_canonical(q):
    out = run(q)
    for name in ("q_of_R", "q_of_R_comp"):
        back = out[name]
        assert np.linalg.norm(back) == pytest.approx(1.0, abs=1e-14)
        assert back[3] >= 0.0, name  # the canonical sign: w >= 0
        assert same_rotation(back, q, atol=1e-12), (name, back, q)
        if q[3] > 1e-6:
            np.testing.assert_allclose(back, q, atol=1e-12)
        elif q[3] < -1e-6:
            np.testing.assert_allclose(back, -q, atol=1e-12)


@given(q1=quats(), q2=quats())
def test_hamilton_product_composes_rotations(q1, q2):
    out = run(q1, q2)
    ref = np_quat_mul(q1, q2)
    np.testing.assert_allclose(out["prod"], ref, atol=1e-15)
    np.testing.assert_allclose(out["prod_comp"], ref, atol=1e-15)
    assert np.linalg.norm(out["prod"]) == pytest.approx(1.0, abs=1e-14)
    # rotation q2 first, then q1: R(q1 q2) = R(q1) R(q2)
    np.testing.assert_allclose(out["R_prod"], out["R1"] @ out["R2"], atol=1e-14)
    np.testing.assert_allclose(out["R_prod"], (Rotation.from_quat(q1) * Rotation.from_quat(q2)).as_matrix(),
                               atol=1e-14)


@given(roll=st.floats(-4, 4), pitch=st.floats(-4, 4), yaw=st.floats(-4, 4))
def test_roll_pitch_yaw(roll, pitch, yaw):
    q = run((0.0, 0.0, 0.0, 1.0), rpy=(roll, pitch, yaw))["rpy"]
    assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-14)
    R = np_rpy_matrix(roll, pitch, yaw)
    np.testing.assert_allclose(run(q)["R1"], R, atol=1e-14)
    assert same_rotation(q, Rotation.from_euler("xyz", [roll, pitch, yaw]).as_quat(), atol=1e-14)


@given(v=vec, w=vec)
def test_hat_and_vee(v, w):
    out = run((0.0, 0.0, 0.0, 1.0), v=v, w=w)
    np.testing.assert_allclose(out["hat_v_w"], np.cross(v, w), rtol=1e-14, atol=1e-12)
    np.testing.assert_array_equal(out["vee_hat"], v)


@given(q=quats(), w=st.one_of(vec.map(lambda x: x / 10.0), st.just(np.zeros(3)),
                              st.tuples(unit, unit, unit).map(lambda x: 1e-9 * np.asarray(x))),
       dt=st.floats(0.0, 0.1))
def test_quaternion_integration_is_the_exponential_of_the_body_rate(q, w, dt):
    out = run(q, w=w, dt=dt)
    # R(q+) = R(q) exp(hat(w) dt): a constant body rate rotates about the body axis w
    np.testing.assert_allclose(run(out["integ"])["R1"], run(q)["R1"] @ np_rotvec_matrix(w * dt), atol=1e-13)
    a = np.linalg.norm(w) * dt
    exp_half = np.concatenate([np.sinc(a / 2 / np.pi) * w * dt / 2, [np.cos(a / 2)]])  # sin(a/2)/|w| w dt
    np.testing.assert_allclose(out["integ"], np_quat_mul(q, exp_half), atol=1e-14)
    assert np.linalg.norm(out["integ"]) == pytest.approx(1.0, abs=1e-15)
    # steps about the same axis compose: dt then 2 dt equals 3 dt
    np.testing.assert_allclose(out["integ_twice"], out["integ_3dt"], atol=1e-14)


@given(v=vec.filter(lambda x: np.linalg.norm(x) > 1e-6))
def test_normalize(v):
    n = run((0.0, 0.0, 0.0, 1.0), v=v)["normalize"]
    np.testing.assert_allclose(n, v / np.linalg.norm(v), rtol=1e-15, atol=1e-16)


# ------------------------------------------------------------------- the state's frames
@given(q=quats(), v=vec, w=vec)
def test_state_frames_enu_ned_flu_frd(q, v, w):
    out = run(q, v=v, w=w)
    R = np_rodrigues(*np_quat_axis_angle(q)) if np.linalg.norm(q[:3]) > 0 else np.eye(3)
    np.testing.assert_allclose(out["s_R"], R, atol=1e-13)
    np.testing.assert_allclose(out["s_vb"], R.T @ v, atol=1e-11)  # body velocity: FLU
    # ENU -> NED: (x, y, z) -> (y, x, -z); FLU -> FRD: (x, y, z) -> (x, -y, -z)
    np.testing.assert_array_equal(out["p_ned"], [v[1], v[0], -v[2]])
    np.testing.assert_array_equal(out["v_ned"], [v[1], v[0], -v[2]])
    np.testing.assert_array_equal(out["a_ned"], [v[1], v[0], -v[2]])
    np.testing.assert_array_equal(out["w_frd"], [w[0], -w[1], -w[2]])
    np.testing.assert_allclose(out["vb_frd"], NP_FLU_TO_FRD @ (R.T @ v), atol=1e-11)
    # the NED/FRD attitude maps FRD vectors to NED: R_nf (F u) = E (R u) for any body vector u
    q_nf = out["q_ned_frd"]
    assert np.linalg.norm(q_nf) == pytest.approx(1.0, abs=1e-14) and q_nf[3] >= 0
    R_nf = run(q_nf)["R1"]
    np.testing.assert_allclose(R_nf, NP_ENU_TO_NED @ R @ NP_FLU_TO_FRD, atol=1e-12)
    np.testing.assert_allclose(R_nf @ (NP_FLU_TO_FRD @ w), NP_ENU_TO_NED @ (R @ w), atol=1e-10)
    # the module's matrices are the definitions, proper rotations, each its own inverse
    for M, ref in ((ENU_TO_NED, NP_ENU_TO_NED), (FLU_TO_FRD, NP_FLU_TO_FRD)):
        np.testing.assert_array_equal(M, ref)
        np.testing.assert_array_equal(M @ M, np.eye(3))
        assert np.linalg.det(M) == 1.0


@given(q=st.tuples(unit, unit, unit, unit).map(np.asarray).filter(lambda x: np.linalg.norm(x) > 1e-3),
       scale=st.floats(0.01, 100.0), v=vec, w=vec)
def test_state_create_normalises_and_host_equals_traced(q, scale, v, w):
    """State.create on concrete values (numpy, host) and traced (inside jit) agree; the attitude
    is normalised in both."""
    out = run(scale * q, v=v, w=w)
    with jax.enable_x64(True):
        host = State.create(position=v, attitude=scale * q, linear_velocity=v, angular_velocity=w,
                            dtype=jnp.float64)
        assert host.attitude.dtype == jnp.float64
        np.testing.assert_allclose(np.asarray(host.attitude), q / np.linalg.norm(q), atol=1e-15)
        np.testing.assert_allclose(np.asarray(host.attitude), out["s_att"], atol=1e-15)
        np.testing.assert_allclose(np.asarray(host.linear_body_velocity), out["s_vb"], atol=1e-12)
