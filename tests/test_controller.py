"""The geometric controller against an independent float64 numpy port of the seed's update()."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import quadjax as qj
from quadjax import trajectories

import pegasus_reference as ref_impl

GAIN_SETS = [
    dict(Kp=[10.0] * 3, Kd=[8.5] * 3, Ki=[1.5] * 3, Kr=[3.5] * 3, Kw=[0.5] * 3),
    dict(Kp=[7.0, 11.0, 14.0], Kd=[6.0, 9.0, 4.0], Ki=[0.5] * 3, Kr=[2.0, 3.0, 1.0], Kw=[0.3, 0.6, 0.9]),
]


def _random_case(rng):
    p = rng.uniform(-5, 5, 3)
    q = Rotation.from_rotvec(rng.normal(size=3) * 0.6).as_quat()  # xyzw, tilts up to ~60 deg
    v = rng.normal(size=3) * 2.0
    w = rng.normal(size=3) * 1.5
    ref = (
        p + rng.normal(size=3) * 0.5,
        rng.normal(size=3),
        rng.normal(size=3) * 3.0,
        rng.normal(size=3) * 10.0,
        rng.uniform(-np.pi, np.pi),
        rng.normal(),
    )
    integral = rng.normal(size=3) * 0.1
    dt = rng.uniform(0.002, 0.01)
    return p, q, v, w, ref, integral, dt


@pytest.mark.parametrize("gains", GAIN_SETS)
def test_matches_numpy_port_float64(gains):
    rng = np.random.default_rng(0)
    with jax.enable_x64(True):
        model = qj.ControllerModel.from_vehicle(qj.astype(qj.IRIS, jnp.float64))
        g = qj.Gains.create(dtype=jnp.float64, **gains)

        @jax.jit
        def run(state, ref, integral, dt):
            out = qj.geometric_control(state, ref, integral, g, model, dt)
            return qj.allocate(model.allocation, out.thrust, out.torque), out

        worst = 0.0
        for _ in range(200):
            p, q, v, w, ref, integral, dt = _random_case(rng)
            expect_w, u1, tau, integ, e_R, e_w = ref_impl.control(p, q, v, w, ref, integral, dt, **gains)
            state = qj.State.create(p, q, v, w, dtype=jnp.float64)
            r = qj.Reference(*(jnp.asarray(x, jnp.float64) for x in ref))
            omega, out = run(state, r, jnp.asarray(integral), jnp.asarray(dt))
            assert omega.dtype == jnp.float64
            rel = np.max(np.abs(np.asarray(omega) - expect_w)) / max(np.max(np.abs(expect_w)), 1e-12)
            worst = max(worst, rel)
            np.testing.assert_allclose(out.thrust, u1, rtol=1e-10, atol=1e-10)
            np.testing.assert_allclose(out.torque, tau, rtol=1e-9, atol=1e-10)
            np.testing.assert_allclose(out.integral, integ, rtol=1e-12, atol=1e-14)
            np.testing.assert_allclose(out.statistics.er, e_R, rtol=1e-9, atol=1e-12)
            np.testing.assert_allclose(out.statistics.ew, e_w, rtol=1e-9, atol=1e-12)
        assert worst <= 1e-5, f"max relative rotor-speed difference {worst:.3e}"


def test_float32_close_to_numpy_port():
    rng = np.random.default_rng(1)
    model = qj.ControllerModel.from_vehicle(qj.IRIS)
    g = qj.Gains.create()
    run = jax.jit(lambda s, r, i, dt: qj.geometric_control(s, r, i, g, model, dt))
    for _ in range(50):
        p, q, v, w, ref, integral, dt = _random_case(rng)
        expect_w, u1, tau, *_ = ref_impl.control(p, q, v, w, ref, integral, dt, **GAIN_SETS[0])
        out = run(qj.State.create(p, q, v, w), qj.Reference(*(jnp.asarray(x, jnp.float32) for x in ref)),
                  jnp.asarray(integral, jnp.float32), jnp.float32(dt))
        omega = qj.allocate(model.allocation, out.thrust, out.torque)
        assert np.max(np.abs(np.asarray(omega) - expect_w)) / max(np.max(expect_w), 1.0) < 1e-4


def test_backend_update_follows_seed_time_index_and_integral(tmp_path):
    """Several update() calls: time advance, row rule and integral as the seed's loop."""
    rng = np.random.default_rng(2)
    n_rows = 40
    t = np.arange(n_rows) * 0.01
    rows = np.column_stack([t, rng.normal(size=(n_rows, 12)), rng.uniform(-1, 1, n_rows), rng.normal(size=n_rows)])
    path = tmp_path / "traj.csv"
    qj.save_csv(path, rows)
    with jax.enable_x64(True):
        rows = qj.load_csv(path, dtype=jnp.float64).to_numpy()  # the values as stored in the file
    dt = 0.004
    with jax.enable_x64(True):
        vehicle = qj.astype(qj.IRIS, jnp.float64)
        backend = qj.NonlinearController(trajectory=path, Ki=0.5, Kr=2.0)
        cs = backend.init(vehicle)
        update = jax.jit(backend.update)
        index_expected = ref_impl.row_schedule(t, dt, 80)
        integral = np.zeros(3)
        for k in range(80):
            p, q, v, w, *_ = _random_case(rng)
            state = qj.State.create(p, q, v, w, dtype=jnp.float64)
            omega, cs = update(state, {}, cs, jnp.float64(dt))
            row = rows[index_expected[k]]
            ref = (row[1:4], row[4:7], row[7:10], row[10:13], row[13], row[14])
            expect_w, _, _, integral, _, _ = ref_impl.control(
                p, q, v, w, ref, integral, dt, Kp=[10.0] * 3, Kd=[8.5] * 3, Ki=[0.5] * 3, Kr=[2.0] * 3, Kw=[0.5] * 3
            )
            assert int(cs.index) == index_expected[k]
            np.testing.assert_allclose(float(cs.time), (k + 1) * dt, rtol=1e-12)
            np.testing.assert_allclose(cs.integral, integral, rtol=1e-10, atol=1e-14)
            np.testing.assert_allclose(omega, expect_w, rtol=1e-6, atol=1e-9)


def test_builtin_trajectory_starts_at_minus_five():
    backend = qj.NonlinearController()
    cs = backend.init(qj.IRIS)
    assert float(cs.time) == -5.0 and cs.trajectory is None
    _, cs = backend.update(qj.State.create((0, 0, 1)), {}, cs, 0.004)
    ref = trajectories.gaussian(jnp.float32(-5.0 + 0.004))
    np.testing.assert_allclose(cs.statistics.desired_p, ref.p, rtol=1e-6)


def test_controller_model_can_differ_from_vehicle():
    heavy = qj.NonlinearController(mass=1.8)
    cs_true = qj.NonlinearController().init(qj.IRIS)
    cs_heavy = heavy.init(qj.IRIS)
    assert float(cs_true.model.mass) == pytest.approx(1.5)
    assert float(cs_heavy.model.mass) == pytest.approx(1.8)
    other = qj.NonlinearController(model=qj.HEXACOPTER).init(qj.IRIS)
    assert other.model.allocation.pinv.shape == (6, 4)


def test_gains_are_differentiable_and_vmappable():
    backend = qj.NonlinearController()
    cs0 = backend.init(qj.IRIS)
    state = qj.State.create((0.3, -0.2, 1.1), (0.05, 0.0, 0.0, 1.0))

    def thrust_sum(kp):
        cs = cs0.replace(gains=cs0.gains.replace(Kp=kp))
        omega, _ = backend.update(state, {}, cs, 0.004)
        return jnp.sum(omega)

    g = jax.grad(thrust_sum)(cs0.gains.Kp)
    assert np.all(np.isfinite(g)) and np.any(g != 0)
    batch = jax.vmap(thrust_sum)(jnp.stack([cs0.gains.Kp, 2 * cs0.gains.Kp]))
    assert batch.shape == (2,) and batch[0] != batch[1]


def test_degenerate_inputs_stay_finite():
    """Zero thrust demand (free fall reference) must not produce NaN."""
    model = qj.ControllerModel.from_vehicle(qj.IRIS)
    g = qj.Gains.create(Kp=0.0, Kd=0.0, Ki=0.0)
    ref = qj.Reference(p=jnp.zeros(3), v=jnp.zeros(3), a=jnp.array([0.0, 0.0, -9.81]),
                       j=jnp.ones(3), yaw=jnp.float32(0.0), yaw_rate=jnp.float32(0.0))
    out = qj.geometric_control(qj.State.create(), ref, jnp.zeros(3), g, model, 0.004)
    assert np.all(np.isfinite(out.torque)) and np.isfinite(out.thrust)
    omega = qj.allocate(model.allocation, out.thrust, out.torque)
    assert np.all(np.isfinite(omega))


def test_unknown_gain_and_sampling_rejected():
    with pytest.raises(ValueError, match="unknown gain"):
        qj.Gains.create(Kx=1.0)
    with pytest.raises(ValueError, match="unknown sampling"):
        qj.NonlinearController(sampling="cubic")
    with pytest.raises(ValueError, match="gain Kp must be a scalar or 3 values"):
        qj.NonlinearController(Kp=[1.0, 2.0])


def test_feedforward_floor_matches_numpy_port_float64():
    """With ``feedforward_floor`` the jerk feed-forward fades as ``(u1 / (f m g))**2`` below the
    floor and is the tutorial's above it (float64 port, both regimes hit)."""
    rng = np.random.default_rng(2)
    gains = GAIN_SETS[1]
    floor = 0.5
    with jax.enable_x64(True):
        model = qj.ControllerModel.from_vehicle(qj.astype(qj.IRIS, jnp.float64), feedforward_floor=floor)
        assert model.feedforward_floor.dtype == jnp.float64
        g = qj.Gains.create(dtype=jnp.float64, **gains)
        run = jax.jit(lambda s, r, i, dt: qj.geometric_control(s, r, i, g, model, dt))
        below = above = 0
        for _ in range(200):
            p, q, v, w, ref, integral, dt = _random_case(rng)
            ref = (ref[0], ref[1], ref[2] * 2.0, ref[3], ref[4], ref[5])  # more thrusts near 0
            _, u1, tau, _, _, e_w = ref_impl.control(p, q, v, w, ref, integral, dt, **gains, feedforward_floor=floor)
            out = run(qj.State.create(p, q, v, w, dtype=jnp.float64),
                      qj.Reference(*(jnp.asarray(x, jnp.float64) for x in ref)), jnp.asarray(integral),
                      jnp.asarray(dt))
            np.testing.assert_allclose(out.torque, tau, rtol=1e-9, atol=1e-10)
            np.testing.assert_allclose(out.statistics.ew, e_w, rtol=1e-9, atol=1e-12)
            below += abs(u1) < floor * 1.5 * 9.81
            above += abs(u1) >= floor * 1.5 * 9.81
        assert below >= 10 and above >= 10, (below, above)


def test_feedforward_floor_bounds_the_rate_demand_near_zero_thrust():
    """Near zero thrust the tutorial's feed-forward asks for huge body rates; the floor keeps the
    desired rates within ``|j| / (f g)``; above the floor the two laws agree bit for bit."""
    ref = qj.Reference(p=jnp.zeros(3), v=jnp.zeros(3), a=jnp.array([0.0, 0.0, -9.81 + 1e-3]),
                       j=jnp.array([5.0, 0.0, 0.0]), yaw=jnp.float32(0.0), yaw_rate=jnp.float32(0.0))
    g = qj.Gains.create(Kp=0.0, Kd=0.0, Ki=0.0)
    state = qj.State.create()

    def w_des(floor, r):
        model = qj.ControllerModel.from_vehicle(qj.IRIS, feedforward_floor=floor)
        out = qj.geometric_control(state, r, jnp.zeros(3), g, model, 0.004)
        return np.asarray(state.angular_velocity - out.statistics.ew)

    m, grav, f = 1.5, 9.81, 0.5
    u1 = m * 1e-3  # 1.5 mN along the body z axis, level
    assert np.max(np.abs(w_des(0.0, ref))) == pytest.approx(m / u1 * 5.0, rel=1e-3)  # 5,000 rad/s
    # faded: m / u1 * (u1 / (f m g))^2 * |j| = u1 |j| / (f^2 m g^2), 2e-4 rad/s
    assert np.max(np.abs(w_des(f, ref))) == pytest.approx(u1 * 5.0 / (f**2 * m * grav**2), rel=1e-3)
    climb = dataclasses.replace(ref, a=jnp.array([0.0, 0.0, 1.0]))  # u1 = m (g + 1) > f m g
    np.testing.assert_array_equal(w_des(0.0, climb), w_des(f, climb))  # above the floor: bit for bit


@pytest.mark.parametrize("bad", [-0.1, float("nan"), float("inf"), "0.5", True, np.array([0.5, 1.0]), 1e-6])
def test_feedforward_floor_refused(bad):
    with pytest.raises(ValueError, match="feedforward_floor must be a finite number >= 0"):
        qj.NonlinearController(feedforward_floor=bad)


def test_feedforward_floor_is_a_float_leaf():
    """An integer floor is the same float leaf as the float one (so it packs, batches and
    differentiates alike), in the vehicle's float width."""
    one, one_f = (qj.ControllerModel.from_vehicle(qj.IRIS, feedforward_floor=v).feedforward_floor for v in (1, 1.0))
    assert one.dtype == one_f.dtype == jnp.float32 and one.shape == () and float(one) == 1.0
    with jax.enable_x64(True):
        m = qj.ControllerModel.from_vehicle(qj.astype(qj.IRIS, jnp.float64), feedforward_floor=1)
        assert m.feedforward_floor.dtype == jnp.float64
