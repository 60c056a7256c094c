"""Allocation (force_and_torques_to_velocities) and the thrust curve."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import quadjax as qj
from quadjax.vehicle import allocation_matrix, body_wrench

import pegasus_reference as ref_impl


def _wrench(vehicle, omega):
    A = np.asarray(allocation_matrix(vehicle), dtype=float)
    return A @ np.asarray(omega, dtype=float) ** 2


def test_round_trip_inside_limits_float64():
    rng = np.random.default_rng(0)
    with jax.enable_x64(True):
        iris = qj.astype(qj.IRIS, jnp.float64)
        alloc = qj.Allocation.from_vehicle(iris)
        for _ in range(100):
            omega = rng.uniform(50.0, 1050.0, 4)
            w = _wrench(iris, omega)
            back = qj.allocate(alloc, w[0], w[1:])
            np.testing.assert_allclose(back, omega, rtol=1e-10)


def test_round_trip_float32():
    rng = np.random.default_rng(1)
    alloc = qj.Allocation.from_vehicle(qj.IRIS)
    for _ in range(50):
        omega = rng.uniform(300.0, 1050.0, 4)
        w = _wrench(qj.IRIS, omega)
        back = qj.allocate(alloc, jnp.float32(w[0]), jnp.asarray(w[1:], jnp.float32))
        np.testing.assert_allclose(back, omega, rtol=2e-4)


def test_matches_pegasus_rule_including_saturation():
    rng = np.random.default_rng(2)
    with jax.enable_x64(True):
        iris = qj.astype(qj.IRIS, jnp.float64)
        for _ in range(100):
            force = rng.uniform(-5.0, 80.0)
            torque = rng.normal(size=3) * np.array([2.0, 2.0, 0.3])
            expect = ref_impl.allocation(force, torque)
            got = qj.force_and_torques_to_velocities(iris, force, torque)
            np.testing.assert_allclose(got, expect, rtol=1e-10, atol=1e-9)


def test_saturation_keeps_ratios():
    with jax.enable_x64(True):
        iris = qj.astype(qj.IRIS, jnp.float64)
        alloc = qj.Allocation.from_vehicle(iris)
        omega_sq = np.array([1.5e6, 1.3e6, 0.9e6, 1.1e6])  # first rotor above 1100^2 = 1.21e6
        w = _wrench(iris, np.sqrt(omega_sq))
        got = np.asarray(qj.allocate(alloc, w[0], w[1:]))
        assert got.max() == pytest.approx(1100.0, rel=1e-12)
        np.testing.assert_allclose(got**2 / got[0] ** 2, omega_sq / omega_sq[0], rtol=1e-10)


def test_negative_demands_clip_to_zero():
    omega = qj.force_and_torques_to_velocities(qj.IRIS, -10.0, jnp.zeros(3))
    np.testing.assert_array_equal(omega, np.zeros(4))


def test_hexacopter_allocation_reproduces_wrench():
    rng = np.random.default_rng(3)
    with jax.enable_x64(True):
        hexa = qj.astype(qj.HEXACOPTER, jnp.float64)
        assert hexa.num_rotors == 6
        alloc = qj.Allocation.from_vehicle(hexa)
        for _ in range(50):
            omega = rng.uniform(500.0, 800.0, 6)
            w = _wrench(hexa, omega)
            back = np.asarray(qj.allocate(alloc, w[0], w[1:]))
            assert back.shape == (6,)
            np.testing.assert_allclose(_wrench(hexa, back), w, rtol=1e-9, atol=1e-9)
            # the pseudo-inverse picks the minimum-norm omega^2
            assert np.linalg.norm(back**2) <= np.linalg.norm(omega**2) * (1 + 1e-12)
        expect = ref_impl.allocation(30.0, np.array([0.1, -0.2, 0.05]),
                                     xy=np.asarray(hexa.rotor_positions)[:, :2],
                                     dirs=np.asarray(hexa.rotor_directions))
        np.testing.assert_allclose(qj.allocate(alloc, 30.0, jnp.array([0.1, -0.2, 0.05])), expect, rtol=1e-10)


def test_body_wrench_is_inverse_of_allocation():
    omega = jnp.array([600.0, 700.0, 650.0, 720.0])
    force, torque = body_wrench(qj.IRIS, omega, jnp.zeros(3))
    w = _wrench(qj.IRIS, omega)
    np.testing.assert_allclose(force, [0.0, 0.0, w[0]], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(torque, w[1:], rtol=1e-4, atol=1e-7)
    # linear drag in the body frame
    force, _ = body_wrench(qj.IRIS, jnp.zeros(4), jnp.array([2.0, -1.0, 3.0]))
    np.testing.assert_allclose(force, [-1.0, 0.3, 0.0], rtol=1e-6)


def test_thrust_curve_clips_speeds():
    thrust = qj.vehicle.rotor_thrusts(qj.IRIS, jnp.array([-100.0, 0.0, 1100.0, 5000.0]))
    np.testing.assert_allclose(thrust, [0.0, 0.0, 8.54858e-6 * 1100.0**2, 8.54858e-6 * 1100.0**2], rtol=1e-6)


def test_gradient_finite_at_zero_rotor_speed():
    alloc = qj.Allocation.from_vehicle(qj.IRIS)
    g = jax.grad(lambda f: jnp.sum(qj.allocate(alloc, f, jnp.zeros(3))))(0.0)
    assert np.isfinite(g)
    g = jax.grad(lambda f: jnp.sum(qj.allocate(alloc, f, jnp.zeros(3))))(10.0)
    assert np.isfinite(g) and g > 0


def test_hover_speeds_balance_weight():
    with jax.enable_x64(True):
        iris = qj.astype(qj.IRIS, jnp.float64)
        omega = qj.hover_rotor_speeds(iris)
        force, torque = body_wrench(iris, omega, jnp.zeros(3))
        np.testing.assert_allclose(force[2], 1.5 * 9.81, rtol=1e-12)
        np.testing.assert_allclose(torque, 0.0, atol=1e-12)
