"""The closed-form rigid-body engine: RK4 order, agreement with MJX, ground, gradients, vmap (the
analytic checks every engine must meet are tests/test_engines.py)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import quadjax as qj
from quadjax import sim
from quadjax.engines.rigid import RigidEngine, RigidModel, RigidState
from quadjax.wind import Wind

DT = 1.0 / 250.0
G = 9.81
FREE = qj.Scene(ground=False)
LANDING = qj.Scene().landing_height


def fly(vehicle, rotor_speeds, state, seconds, scene=FREE, engine_cls=RigidEngine, dt=DT, wind=None):
    """Open-loop flight at constant rotor speeds; returns (final State, Rollout)."""
    engine = engine_cls(scene)
    model = engine.build(vehicle, dt)
    backends = (qj.ConstantRotorSpeeds(rotor_speeds),)
    s0 = sim.init(engine, model, backends, state, wind=wind)
    n = int(round(seconds / dt))
    final, out = jax.jit(lambda s: sim.rollout(engine, model, backends, s, n))(s0)
    return engine.read_state(model, final.physics), out


def closed_loop(engine, vehicle, start, num_steps, dtype):
    """The geometric controller on its built-in trajectory; positions (num_steps, 3)."""
    model = engine.build(vehicle, DT)
    backends = (qj.NonlinearController(),)
    s0 = sim.init(engine, model, backends, qj.State.create(start, dtype=dtype))
    _, out = jax.jit(lambda s: sim.rollout(engine, model, backends, s, num_steps))(s0)
    return np.asarray(out.states.position), np.asarray(out.states.attitude), bool(out.diverged)


# ------------------------------------------------------------------------------ analytic
def test_rk4_converges_at_fourth_order_while_tumbling():
    with jax.enable_x64(True):
        iris = qj.astype(qj.IRIS, jnp.float64)
        start = qj.State.create((0.0, 0.0, 10.0), qj.rotations.from_rpy(0.3, -0.2, 1.0), (1.0, -2.0, 0.5),
                                (2.0, -1.5, 3.0), dtype=jnp.float64)
        speeds = jnp.array([600.0, 650.0, 700.0, 620.0])
        engine = RigidEngine(qj.Scene(ground=False, integrator="RK4"))
        model = engine.build(iris, DT)

        @jax.jit
        def final_position(n):  # n steps of 1/n s, one compile for every n
            m = model.replace(dt=1.0 / n)
            ps = jax.lax.fori_loop(0, n, lambda i, s: engine.step(m, s, speeds), engine.init(m, start))
            return ps.position

        ref = final_position(1600)
        errors = [np.max(np.abs(np.asarray(final_position(n) - ref))) for n in (100, 200)]
        assert errors[0] / errors[1] > 12.0, errors  # 2^4 = 16
        assert errors[1] < 1e-6


# -------------------------------------------------------------------- agreement with MJX
@pytest.fixture(scope="module")
def closed_loop_f32():
    start, n = (-5.0, 0.0, 1.0), 2500
    return (closed_loop(qj.MjxEngine(FREE), qj.IRIS, start, n, jnp.float32),
            closed_loop(RigidEngine(FREE), qj.IRIS, start, n, jnp.float32))


@pytest.fixture(scope="module")
def closed_loop_f64():
    with jax.enable_x64(True):
        iris = qj.astype(qj.IRIS, jnp.float64)
        start, n = (-5.0, 0.0, 1.0), 2500
        return (closed_loop(qj.MjxEngine(FREE), iris, start, n, jnp.float64),
                closed_loop(RigidEngine(FREE), iris, start, n, jnp.float64))


def test_closed_loop_matches_mjx_float32(closed_loop_f32):
    (p_mjx, q_mjx, div_mjx), (p_rigid, q_rigid, div_rigid) = closed_loop_f32
    assert p_rigid.dtype == np.float32 and p_rigid.shape == (2500, 3)
    assert not div_mjx and not div_rigid
    assert np.ptp(p_rigid[:, 0]) > 5.0  # it did fly the curve
    np.testing.assert_allclose(p_rigid, p_mjx, rtol=0, atol=1e-4)
    np.testing.assert_allclose(q_rigid, q_mjx, rtol=0, atol=1e-4)


def test_closed_loop_matches_mjx_float64(closed_loop_f64):
    (p_mjx, q_mjx, _), (p_rigid, q_rigid, _) = closed_loop_f64
    assert p_rigid.dtype == np.float64
    np.testing.assert_allclose(p_rigid, p_mjx, rtol=0, atol=1e-10)
    np.testing.assert_allclose(q_rigid, q_mjx, rtol=0, atol=1e-10)


def test_tumbling_in_wind_matches_mjx_float64():
    """Open loop, unequal rotor speeds, body rates about every axis (the gyroscopic term), in a
    steady wind (drag on the air-relative velocity)."""
    with jax.enable_x64(True):
        iris = qj.astype(qj.IRIS, jnp.float64)
        start = qj.State.create((0.0, 0.0, 10.0), qj.rotations.from_rpy(0.3, -0.2, 1.0), (1.0, -2.0, 0.5),
                                (2.0, -1.5, 3.0), dtype=jnp.float64)
        speeds = np.array([600.0, 650.0, 700.0, 620.0])
        wind = Wind.create(mean=(3.0, 1.0, -0.5), dtype=jnp.float64)
        a_final, a = fly(iris, speeds, start, 2.0, engine_cls=qj.MjxEngine, wind=wind)
        b_final, b = fly(iris, speeds, start, 2.0, wind=wind)
        w = np.asarray(b.states.angular_velocity)
        assert np.all(np.max(np.abs(w), axis=0) > 1.0)
        np.testing.assert_allclose(b.states.position, a.states.position, rtol=0, atol=1e-11)
        np.testing.assert_allclose(b.states.attitude, a.states.attitude, rtol=0, atol=1e-11)
        np.testing.assert_allclose(w, a.states.angular_velocity, rtol=0, atol=1e-10)
        np.testing.assert_allclose(b.states.linear_body_velocity, a.states.linear_body_velocity,
                                   rtol=0, atol=1e-10)
        np.testing.assert_allclose(b_final.linear_acceleration, a_final.linear_acceleration, atol=1e-8)


# --------------------------------------------------------------------------------- ground
def test_resting_on_the_ground_stays_put():
    start = np.array([2.3, -1.5, LANDING])
    final, out = fly(qj.IRIS, jnp.zeros(4), qj.State.create(start), 1.0, qj.Scene())
    p = np.asarray(out.states.position)
    assert np.max(np.abs(p[:, 2] - LANDING)) <= 1e-6
    np.testing.assert_array_equal(p[:, :2], np.broadcast_to(start[:2].astype(np.float32), p[:, :2].shape))
    np.testing.assert_array_equal(final.linear_velocity, 0.0)
    np.testing.assert_array_equal(final.angular_velocity, 0.0)
    np.testing.assert_array_equal(final.attitude, [0.0, 0.0, 0.0, 1.0])


def test_sliding_on_the_ground_stops_by_friction():
    v0 = np.array([1.0, -0.5, 0.0])
    no_drag = qj.IRIS.replace(drag=np.zeros(3))
    final, _ = fly(no_drag, jnp.zeros(4), qj.State.create((0.0, 0.0, LANDING), linear_velocity=v0), 1.0,
                   qj.Scene())
    np.testing.assert_array_equal(final.linear_velocity, 0.0)
    # Coulomb friction (mu = 1, pyramidal cone) takes mu g dt off each axis every step
    k = np.arange(1, 250)[:, None]
    expect = DT * np.sum(np.sign(v0[:2]) * np.maximum(np.abs(v0[:2]) - k * G * DT, 0.0), axis=0)
    np.testing.assert_allclose(final.position[:2], expect, rtol=1e-4)
    assert abs(float(final.position[0]) - v0[0] ** 2 / (2 * G)) < v0[0] * DT  # v^2 / (2 mu g), O(dt)
    assert float(final.position[2]) == pytest.approx(LANDING, abs=1e-6)


def test_landing_without_bounce():
    final, out = fly(qj.IRIS, jnp.zeros(4), qj.State.create((0.0, 0.0, 1.0), angular_velocity=(0.2, 0.0, 0.3)),
                     1.0, qj.Scene())
    assert np.min(np.asarray(out.states.position)[:, 2]) >= LANDING - 1e-6
    assert float(final.position[2]) == pytest.approx(LANDING, abs=1e-6)
    np.testing.assert_array_equal(final.linear_velocity, 0.0)
    np.testing.assert_array_equal(final.angular_velocity, 0.0)


def test_take_off_with_more_thrust_than_weight():
    speeds = qj.hover_rotor_speeds(qj.IRIS) * np.sqrt(1.1)  # thrust 1.1 m g
    seconds = 1.0
    final, out = fly(qj.IRIS, speeds, qj.State.create((0.0, 0.0, LANDING)), seconds, qj.Scene())
    n = int(round(seconds / DT))
    # off the ground from the first step, then the free-flight semi-implicit formula with a = 0.1 g
    assert float(final.position[2]) == pytest.approx(LANDING + 0.1 * G * DT**2 * n * (n + 1) / 2, rel=1e-3)
    assert np.all(np.diff(np.asarray(out.states.position)[:, 2]) >= 0)
    np.testing.assert_allclose(final.position[:2], 0.0, atol=1e-5)  # float32 torque residue


def test_closed_loop_take_off_from_the_ground():
    engine = RigidEngine(qj.Scene())
    model = engine.build(qj.IRIS, DT)
    backends = (qj.NonlinearController(),)
    s0 = sim.init(engine, model, backends, qj.State.create((-5.0, 0.0, LANDING)))
    _, out = jax.jit(lambda s: sim.rollout(engine, model, backends, s, 2500))(s0)
    ep = np.asarray(out.statistics[0].ep)
    assert not bool(out.diverged)
    assert np.linalg.norm(ep[-1]) < 0.05
    assert np.min(np.asarray(out.states.position)[:, 2]) >= LANDING - 1e-6


def test_grad_through_take_off_matches_finite_differences():
    """d(final z)/d(thrust scale), 200 steps from the ground; lagged rotors keep it down ~40 steps."""
    with jax.enable_x64(True):
        iris = qj.astype(qj.IRIS, jnp.float64).replace(rotor_time_constant=jnp.float64(0.05))
        engine = RigidEngine(qj.Scene())
        model = engine.build(iris, DT)
        backends = (qj.ConstantRotorSpeeds(qj.hover_rotor_speeds(iris)),)
        s0 = sim.init(engine, model, backends, qj.State.create((0.0, 0.0, LANDING), dtype=jnp.float64))

        def run(scale):
            vehicle = model.vehicle.replace(thrust_coefficient=model.vehicle.thrust_coefficient * scale)
            final, out = sim.rollout(engine, model.replace(vehicle=vehicle), backends, s0, 200)
            return final.physics.position[2], out.states.position[:, 2]

        value_and_grad = jax.jit(jax.value_and_grad(run, has_aux=True))  # one compile for all
        (z, zs), g = value_and_grad(1.1)
        assert np.all(np.asarray(zs[:20]) == LANDING)  # rotors still spinning up: on the ground
        assert float(z) > LANDING + 0.05  # then it left
        g, h = float(g), 1e-6
        fd = (float(value_and_grad(1.1 + h)[0][0]) - float(value_and_grad(1.1 - h)[0][0])) / (2 * h)
        assert np.isfinite(g) and g > 0
        assert g == pytest.approx(fd, rel=1e-4)


# ----------------------------------------------------------------------- grad, vmap, API
def test_grad_wrt_mass_matches_finite_differences():
    with jax.enable_x64(True):
        iris = qj.astype(qj.IRIS, jnp.float64)
        engine = RigidEngine(FREE)
        model = engine.build(iris, DT)
        backends = (qj.ConstantRotorSpeeds(np.array([640.0, 660.0, 650.0, 655.0])),)
        start = qj.State.create((0.0, 0.0, 5.0), qj.rotations.from_rpy(0.1, -0.2, 0.3),
                                linear_velocity=(0.5, 0.2, 0.0), angular_velocity=(0.3, -0.2, 0.1),
                                dtype=jnp.float64)

        def loss(mass):
            m = model.replace(vehicle=model.vehicle.replace(mass=mass))
            s0 = sim.init(engine, m, backends, start)
            final, _ = sim.rollout(engine, m, backends, s0, 200, record_states=False)
            p = final.physics.position
            return p[0] + 2.0 * p[1] + 3.0 * p[2]

        value_and_grad = jax.jit(jax.value_and_grad(loss))
        g, h = float(value_and_grad(1.6)[1]), 1e-6
        fd = (float(value_and_grad(1.6 + h)[0]) - float(value_and_grad(1.6 - h)[0])) / (2 * h)
        assert abs(g) > 1e-3
        assert g == pytest.approx(fd, rel=1e-6)


def test_vmap_equals_single_runs():
    engine = RigidEngine(qj.Scene())
    model = engine.build(qj.IRIS, DT)
    backends = (qj.NonlinearController(),)
    rng = np.random.default_rng(0)
    starts = [qj.State.create((-5.0, 0.0, 1.0) + rng.normal(0, 0.3, 3),
                              qj.rotations.from_rpy(*rng.normal(0, 0.2, 3)),
                              rng.normal(0, 0.5, 3), rng.normal(0, 0.5, 3)) for _ in range(8)]

    def run(state):
        final, out = sim.rollout(engine, model, backends, sim.init(engine, model, backends, state), 250)
        return final.physics, out.states.position

    batch = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *starts)
    finals, positions = jax.jit(jax.vmap(run))(batch)
    single = jax.jit(run)
    assert positions.shape == (8, 250, 3)
    for i, s in enumerate(starts):
        final_i, positions_i = single(s)
        np.testing.assert_allclose(positions[i], positions_i, rtol=0, atol=2e-6)
        np.testing.assert_allclose(finals.quaternion[i], final_i.quaternion, rtol=0, atol=2e-6)


def test_get_engine_and_pytrees():
    engine = qj.get_engine("rigid", scene=qj.Scene(ground=False))
    assert isinstance(engine, RigidEngine)
    model = engine.build(qj.IRIS)
    assert isinstance(model, RigidModel) and not model.ground
    assert float(model.dt) == pytest.approx(1 / 250)
    state = engine.init(model, qj.State.create((1.0, 2.0, 3.0), qj.rotations.from_rpy(0.1, 0.2, 0.3),
                                               (0.5, 0.0, 0.0)))
    assert isinstance(state, RigidState) and state.rotor_speed.shape == (4,)
    back = engine.read_state(model, state)
    np.testing.assert_allclose(back.attitude, qj.rotations.from_rpy(0.1, 0.2, 0.3), atol=1e-6)
    np.testing.assert_allclose(back.rotation_matrix @ back.linear_body_velocity, [0.5, 0.0, 0.0], atol=1e-6)
    drone = qj.Multirotor(init_pos=(0.0, 0.0, 2.0), config=qj.MultirotorConfig(
        backends=[qj.ConstantRotorSpeeds(qj.hover_rotor_speeds(qj.IRIS))], engine="rigid"))
    final, _ = drone.run(duration=1.0)
    assert float(final.physics.position[2]) == pytest.approx(2.0, abs=1e-3)


def test_clear_errors():
    with pytest.raises(ValueError, match="no walls"):
        RigidEngine(qj.Scene(room=3.0))
    with pytest.raises(ValueError, match="no walls"):
        qj.get_engine("rigid", scene=qj.Scene(room=3.0))
    with pytest.raises(ValueError, match="unknown integrator"):
        qj.Scene(integrator="Midpoint")
    scene = qj.Scene()
    object.__setattr__(scene, "integrator", "Midpoint")  # bypass the Scene's own check
    with pytest.raises(ValueError, match="does not implement integrator 'Midpoint'"):
        RigidEngine(scene)
    with pytest.raises(ValueError, match="dt must be a positive"):
        RigidEngine().build(qj.IRIS, 0.0)
    with pytest.raises(ValueError, match="friction"):
        RigidEngine(friction=-1.0)


def test_wind_drags_a_hovering_vehicle_along():
    with jax.enable_x64(True):
        iris = qj.astype(qj.IRIS, jnp.float64)
        engine = RigidEngine(FREE)
        model = engine.build(iris, DT)
        ps = engine.init(model, qj.State.create((0.0, 0.0, 5.0), dtype=jnp.float64))
        wind = jnp.array([2.0, -1.0, 0.0])
        hover = jnp.asarray(qj.hover_rotor_speeds(iris))
        n = 250
        ps = jax.jit(lambda ps: jax.lax.fori_loop(0, n, lambda i, s: engine.step(model, s, hover, wind=wind), ps))(ps)
        c = np.array([0.50, 0.30, 0.0])
        # v_k - wind = (1 - c dt / m)^k (v_0 - wind)
        expect = np.asarray(wind) * (1 - (1 - c * DT / 1.5) ** n)
        np.testing.assert_allclose(ps.linear_velocity, expect, rtol=1e-9, atol=1e-12)


def test_with_vehicle_vmaps_over_vehicle_parameters():
    engine = RigidEngine(FREE)
    model = engine.build(qj.IRIS, DT)
    backends = (qj.NonlinearController(model=qj.IRIS),)
    start = qj.State.create((-5.0, 0.0, 1.0))
    masses = jnp.array([1.3, 1.5, 1.8])

    def run(m, mass):
        m = engine.with_vehicle(m, qj.IRIS.replace(mass=mass, drag=np.array([0.2, 0.2, 0.1])))
        final, _ = sim.rollout(engine, m, backends, sim.init(engine, m, backends, start), 200,
                               record_states=False)
        return final.physics.position

    batched = jax.jit(jax.vmap(run, in_axes=(None, 0)))(model, masses)
    single = jax.jit(lambda m: sim.rollout(engine, m, backends, sim.init(engine, m, backends, start), 200,
                                           record_states=False)[0].physics.position)
    for i, mass in enumerate([1.3, 1.5, 1.8]):
        m = engine.build(qj.IRIS.replace(mass=np.float64(mass), drag=np.array([0.2, 0.2, 0.1])), DT)
        np.testing.assert_allclose(batched[i], single(m), rtol=0, atol=2e-6)
    assert float(batched[2, 2]) < float(batched[0, 2])  # heavier sags more under the nominal controller
    with pytest.raises(ValueError, match="rotor count mismatch"):
        engine.with_vehicle(model, qj.HEXACOPTER)
