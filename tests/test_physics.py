"""MJX physics against analytic solutions: hover, free fall, pure yaw, linear drag."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import quadjax as qj
from quadjax import sim
from quadjax.vehicle import allocation_matrix

DT = 1.0 / 250.0
G = 9.81


def fly(vehicle, rotor_speeds, state, seconds, scene=qj.Scene(ground=False)):
    engine = qj.MjxEngine(scene)
    model = engine.build(vehicle, DT)
    backends = (qj.ConstantRotorSpeeds(rotor_speeds),)
    s0 = sim.init(engine, model, backends, state)
    n = int(round(seconds / DT))
    final, out = jax.jit(lambda s: sim.rollout(engine, model, backends, s, n))(s0)
    return engine.read_state(model, final.physics), out


def test_hover_holds_position_within_1mm_for_5s():
    omega = qj.hover_rotor_speeds(qj.IRIS)
    start = qj.State.create((2.3, -1.5, 3.0))
    final, out = fly(qj.IRIS, omega, start, 5.0)
    drift = np.max(np.linalg.norm(np.asarray(out.states.position) - np.array([2.3, -1.5, 3.0]), axis=1))
    assert drift < 1e-3, f"hover drift {drift * 1e3:.3f} mm"
    assert not bool(out.diverged)


def test_hover_float64_is_exact():
    with jax.enable_x64(True):
        iris = qj.astype(qj.IRIS, jnp.float64)
        final, out = fly(iris, qj.hover_rotor_speeds(iris), qj.State.create((0.0, 0.0, 2.0), dtype=jnp.float64), 5.0)
        assert out.states.position.dtype == jnp.float64
        assert np.max(np.abs(np.asarray(out.states.position) - [0, 0, 2.0])) < 1e-9


def test_free_fall():
    z0, seconds = 50.0, 2.0
    n = int(round(seconds / DT))
    final, out = fly(qj.IRIS, jnp.zeros(4), qj.State.create((0.0, 0.0, z0)), seconds)
    # MuJoCo's Euler is semi-implicit: v_k = -g k dt, z_k = z0 - g dt^2 k (k + 1) / 2 exactly
    assert float(final.position[2]) == pytest.approx(z0 - G * DT**2 * n * (n + 1) / 2, abs=2e-4)
    # and within its O(dt) bound of g t^2 / 2
    assert abs(float(final.position[2]) - (z0 - G * seconds**2 / 2)) <= G * DT * seconds / 2 + 2e-4
    assert float(final.linear_velocity[2]) == pytest.approx(-G * seconds, rel=1e-5)
    np.testing.assert_allclose(final.position[:2], 0.0, atol=1e-6)
    # the reported acceleration is gravity
    np.testing.assert_allclose(final.linear_acceleration, [0.0, 0.0, -G], atol=1e-3)


def test_free_fall_rk4_matches_continuous_solution():
    z0, seconds = 50.0, 2.0
    final, _ = fly(qj.IRIS, jnp.zeros(4), qj.State.create((0.0, 0.0, z0)), seconds,
                   qj.Scene(ground=False, integrator="RK4"))
    assert float(final.position[2]) == pytest.approx(z0 - G * seconds**2 / 2, abs=2e-4)


@pytest.mark.parametrize("tau_z", [0.05, -0.02])
def test_pure_yaw_spins_up_at_tau_over_izz(tau_z):
    with jax.enable_x64(True):
        iris = qj.astype(qj.IRIS, jnp.float64)
        omega = qj.force_and_torques_to_velocities(iris, 1.5 * G, jnp.array([0.0, 0.0, tau_z]))
        seconds = 2.0
        final, out = fly(iris, omega, qj.State.create((0.0, 0.0, 5.0), dtype=jnp.float64), seconds)
        rate = tau_z / 0.055225
        np.testing.assert_allclose(final.angular_velocity, [0.0, 0.0, rate * seconds], rtol=1e-9, atol=1e-9)
        # yaw angle: semi-implicit Euler, psi_n = rate dt^2 n (n + 1) / 2
        n = int(round(seconds / DT))
        q = np.asarray(final.attitude)
        yaw = 2 * np.arctan2(q[2], q[3])
        expect = rate * DT**2 * n * (n + 1) / 2
        assert np.angle(np.exp(1j * (yaw - expect))) == pytest.approx(0.0, abs=1e-6)
        np.testing.assert_allclose(final.position, [0.0, 0.0, 5.0], atol=1e-9)


def test_linear_drag_decelerates_exponentially():
    with jax.enable_x64(True):
        iris = qj.astype(qj.IRIS, jnp.float64)
        v0 = np.array([3.0, -2.0, 0.0])
        seconds = 1.0
        final, out = fly(iris, qj.hover_rotor_speeds(iris),
                         qj.State.create((0.0, 0.0, 5.0), linear_velocity=v0, dtype=jnp.float64), seconds)
        n = int(round(seconds / DT))
        c = np.array([0.50, 0.30, 0.0])
        discrete = v0 * (1 - c * DT / 1.5) ** n
        np.testing.assert_allclose(final.linear_velocity, discrete, rtol=1e-9, atol=1e-9)
        continuous = v0 * np.exp(-c * seconds / 1.5)
        np.testing.assert_allclose(final.linear_velocity, continuous, rtol=2e-3, atol=1e-9)
        np.testing.assert_allclose(final.linear_body_velocity, discrete, rtol=1e-9, atol=1e-9)


def test_rotor_lag_first_order():
    iris = qj.IRIS.replace(rotor_time_constant=jnp.float32(0.05))
    engine = qj.MjxEngine(qj.Scene(ground=False))
    model = engine.build(iris, DT)
    ps = engine.init(model, qj.State.create((0, 0, 5.0)))
    cmd = jnp.full(4, 800.0)
    speeds = []
    step = jax.jit(engine.step)  # one compilation, not an op-by-op MJX step 25 times
    for _ in range(25):
        ps = step(model, ps, cmd)
        speeds.append(np.asarray(ps.rotor_speed))
    k = np.arange(1, 26)
    np.testing.assert_allclose(np.array(speeds)[:, 0], 800.0 * (1 - np.exp(-k * DT / 0.05)), rtol=1e-5)


def test_ground_holds_vehicle_at_spawn():
    state = qj.State.create((2.3, -1.5, 0.07))
    final, out = fly(qj.IRIS, jnp.zeros(4), state, 1.0, qj.Scene(ground=True))
    assert abs(float(final.position[2]) - 0.07) < 5e-3
    assert np.all(np.isfinite(np.asarray(out.states.position)))


def test_hexacopter_hovers():
    final, out = fly(qj.HEXACOPTER, qj.hover_rotor_speeds(qj.HEXACOPTER), qj.State.create((0, 0, 2.0)), 2.0)
    assert np.max(np.abs(np.asarray(final.position) - [0, 0, 2.0])) < 1e-3
    assert allocation_matrix(qj.HEXACOPTER).shape == (4, 6)


# ------------------------------------------------------------ contacts only where they matter
def _gated_drop(gate, scale, steps, heights):
    """Vehicles dropped with rotors at ``scale`` x hover speed, one named batch (physics.WORLD_AXIS)."""
    engine = qj.MjxEngine(qj.Scene(ground=True), gate_contacts=gate)
    model = engine.build(qj.IRIS, DT)
    cmd = jnp.asarray(qj.hover_rotor_speeds(qj.IRIS))

    def one(z, s):
        ps = engine.init(model, qj.State.create(position=jnp.stack([0.0, 0.0, z]),
                                                attitude=qj.rotations.from_rpy(0.05, 0.0, 0.0)))
        ps = jax.lax.fori_loop(0, steps, lambda _, p: engine.step(model, p, s * cmd), ps)
        return ps.data.qpos, ps.data.qvel

    return jax.vmap(one, in_axes=(0, None), axis_name=qj.engines.WORLD_AXIS), jnp.asarray(heights), model


def test_gated_contacts_give_the_full_steps_values():
    # 0.7-0.9 m up: the first ~0.3 s skip the constraint stage (every world clear of the ground),
    # then the batch takes full steps, lands and rests; values equal the ungated engine's
    heights = [0.7, 0.8, 0.9]
    full, z, _ = _gated_drop(False, 0.6, 200, heights)
    gated, z, model = _gated_drop(True, 0.6, 200, heights)
    assert model.reach is not None and 0.1 < model.reach < 1.0
    (qa, va), (qb, vb) = jax.jit(full, static_argnums=())(z, 0.6), jax.jit(gated)(z, 0.6)
    assert np.all(np.asarray(qa)[:, 2] < 0.08)  # landed
    np.testing.assert_allclose(np.asarray(qb), np.asarray(qa), atol=1e-6)
    np.testing.assert_allclose(np.asarray(vb), np.asarray(va), atol=1e-5)


def test_gated_contacts_differentiate():
    # one world (no vmap: the cond's predicate is that world's) crossing the gate's height during
    # the run, float64: the gradient through both branches of the lax.cond against central
    # differences (one gradient compilation; the full step's own gradients are tests/test_gradients.py's)
    with jax.enable_x64(True):
        engine = qj.MjxEngine(qj.Scene(ground=True), gate_contacts=True)
        iris = qj.astype(qj.IRIS, jnp.float64)
        model = engine.build(iris, DT)
        cmd = jnp.asarray(qj.hover_rotor_speeds(iris))
        s0 = engine.init(model, qj.State.create(position=(0.0, 0.0, 0.34), dtype=jnp.float64))
        threshold = model.reach + qj.engines.mjx.GATE_CLEARANCE

        def final(s):
            return jax.lax.fori_loop(0, 12, lambda _, p: engine.step(model, p, s * cmd), s0).data.qpos[2]

        value_and_grad = jax.jit(jax.value_and_grad(final))
        z, g = value_and_grad(0.7)
        assert float(s0.data.qpos[2]) > threshold > float(z)  # it crossed the gate
        h = 1e-6
        fd = (float(value_and_grad(0.7 + h)[0]) - float(value_and_grad(0.7 - h)[0])) / (2 * h)
    assert abs(fd) > 1e-4
    assert float(g) == pytest.approx(fd, rel=1e-5)


def test_gated_contacts_refuse_walls_and_warp():
    with pytest.raises(ValueError, match="only contacts are vehicles on the ground"):
        qj.MjxEngine(qj.Scene(room=3.0), gate_contacts=True).build(qj.IRIS)
    with pytest.raises(ValueError, match="gate_contacts applies to impl='jax'"):
        qj.MjxEngine(impl="warp", gate_contacts=True)
