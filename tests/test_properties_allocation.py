"""Property-based tests (hypothesis, derandomized: tests/conftest.py) of the control allocation and
the rotor forward map for any rotor layout.

For a random airframe (1 to 8 rotors anywhere, either spin, any positive thrust and non-negative
moment coefficients, per-rotor speed limits), in float64:

* the forward map :func:`quadjax.body_wrench` is the physics written here: each rotor's thrust
  ``k_T w^2`` along body z at its hub (torque ``r x F``), its drag moment ``k_M w^2 dir`` about z,
  linear drag, speeds clipped to the rotor's range;
* :func:`quadjax.allocate` is Pegasus' documented rule written here in numpy: the minimum-norm
  ``w^2`` (``lstsq``, not the library's ``pinv``), negatives to 0, all divided by the largest
  ``w_i^2 / max_i^2`` when above 1; so a wrench that the minimum-norm solution achieves within the
  limits is reproduced exactly by allocation then forward map, and every command is in
  ``[0, max]``, with the ratios kept when saturated;
* the smooth saturation stays in ``[0, max]`` and within its documented ``~log(n) / sharpness``
  (in units of ``max^2``) of the exact rule.

Each rotor count compiles each function once (vmapped over a batch of wrenches per example).
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import assume, given, strategies as st

import quadjax as qj
from quadjax.vehicle import Allocation, allocate, body_wrench

BATCH = 16  # wrenches per example


@st.composite
def airframes(draw, min_rotors=1, max_rotors=8, min_speed=False):
    n = draw(st.integers(min_rotors, max_rotors))
    f = lambda lo, hi: st.floats(lo, hi, allow_subnormal=False)  # noqa: E731
    w_max = np.asarray(draw(st.lists(f(100.0, 3000.0), min_size=n, max_size=n)))
    w_min = np.asarray(draw(st.lists(f(0.0, 0.5), min_size=n, max_size=n))) * w_max if min_speed else 0.0
    return qj.Vehicle.create(
        mass=1.0, inertia=(0.03, 0.03, 0.05),
        rotor_positions=draw(st.lists(st.tuples(f(-0.6, 0.6), f(-0.6, 0.6), f(-0.1, 0.1)), min_size=n, max_size=n)),
        rotor_directions=draw(st.lists(st.sampled_from([-1.0, 1.0]), min_size=n, max_size=n)),
        thrust_coefficient=draw(st.lists(f(1e-7, 1e-4), min_size=n, max_size=n)),
        moment_coefficient=draw(st.lists(f(0.0, 1e-5), min_size=n, max_size=n)),
        max_rotor_speed=w_max, min_rotor_speed=w_min,
        drag=draw(st.lists(f(0.0, 1.0), min_size=3, max_size=3)),
    )


# ------------------------------------------------------------------------ numpy references
def np_matrix(v) -> np.ndarray:
    """[F, tau_x, tau_y, tau_z] per unit w^2 of each rotor, from r x (0, 0, k_T) and k_M dir."""
    r = np.asarray(v.rotor_positions)
    k_t, k_m, spin = (np.asarray(x) for x in (v.thrust_coefficient, v.moment_coefficient, v.rotor_directions))
    torque = np.cross(r, np.stack([np.zeros_like(k_t), np.zeros_like(k_t), k_t], -1))  # (n, 3)
    torque[:, 2] += k_m * spin
    return np.concatenate([k_t[None, :], torque.T], axis=0)


def np_wrench(v, omega, v_body):
    w = np.clip(omega, np.asarray(v.min_rotor_speed), np.asarray(v.max_rotor_speed))
    thrusts = np.asarray(v.thrust_coefficient) * w**2
    r = np.asarray(v.rotor_positions)
    force = np.array([0.0, 0.0, thrusts.sum()]) - np.asarray(v.drag) * v_body
    torque = sum(np.cross(r[i], [0.0, 0.0, thrusts[i]]) for i in range(len(w)))
    torque = torque + np.array([0.0, 0.0, np.sum(np.asarray(v.moment_coefficient) * np.asarray(v.rotor_directions)
                                                 * w**2)])
    return force, torque


def np_allocate(v, wrench):
    """Pegasus' rule on the minimum-norm w^2 (lstsq); returns (w, unclipped w^2)."""
    u = np.linalg.lstsq(np_matrix(v), wrench, rcond=None)[0]
    sq = np.maximum(u, 0.0)
    ratio = np.max(sq / np.asarray(v.max_rotor_speed) ** 2)
    if ratio >= 1.0:
        sq = sq / ratio
    return np.sqrt(sq), u


# ---------------------------------------------------------------- the library, per rotor count
@functools.lru_cache(maxsize=None)
def _compiled(n: int, what: str):
    del n  # one compiled function per rotor count (the shapes differ)
    if what == "allocate":
        return jax.jit(jax.vmap(allocate, in_axes=(None, 0, 0)))
    if what == "traced":  # the allocation of traced parameters: quadjax.linalg.pinv in the working precision
        return jax.jit(jax.vmap(lambda v, f, t: allocate(Allocation.from_vehicle(v), f, t), in_axes=(None, 0, 0)))
    return jax.jit(jax.vmap(body_wrench, in_axes=(None, 0, 0)))


def lib(what, v, *args, **kw):
    with jax.enable_x64(True):
        if what in ("allocate", "smooth"):
            alloc = Allocation.from_vehicle(qj.astype(v, jnp.float64), **kw)
            assert alloc.pinv.dtype == jnp.float64
            out = _compiled(v.num_rotors, "allocate")(alloc, *args)
        elif what == "traced":
            out = _compiled(v.num_rotors, what)(qj.astype(v, jnp.float64), *args)
        else:
            out = _compiled(v.num_rotors, "wrench")(qj.astype(v, jnp.float64), *args)
        return jax.tree_util.tree_map(np.asarray, out)


def _wrenches_of(v, unit_sq):
    """Wrenches of rotor commands w^2 = unit_sq * max^2 (unit_sq in [0, 1]): (B, 4)."""
    return (np_matrix(v) @ (unit_sq * np.asarray(v.max_rotor_speed) ** 2).T).T


def _cond(v):
    """Condition number over the range of A: a layout is either of full rank or exactly degenerate
    (a singular value at rounding level: all k_M = 0, rotors on a line, ...), which both rules
    handle alike; a nearly degenerate one (1e-16 < s / s_max < 1e-6) is inf (left out: there
    numpy's and JAX's pinv drop different singular values, and neither is meaningful)."""
    s = np.linalg.svd(np_matrix(v), compute_uv=False)
    rel = s / s[0]
    if np.any((rel > 1e-16) & (rel < 1e-6)):
        return np.inf
    return 1.0 / np.min(rel[rel > 1e-16])


def _rank(v):
    s = np.linalg.svd(np_matrix(v), compute_uv=False)
    return int(np.sum(s > 1e-16 * s[0]))


units = st.integers(0, 2**32 - 1).map(lambda seed: np.random.default_rng(seed))


# ---------------------------------------------------------------------------- properties
@given(v=airframes(min_speed=True), rng=units)
def test_forward_map_is_the_rotor_physics(v, rng):
    n = v.num_rotors
    omega = rng.uniform(-0.2, 1.3, (BATCH, n)) * np.asarray(v.max_rotor_speed)  # outside the range too
    v_body = rng.normal(0.0, 5.0, (BATCH, 3))
    force, torque = lib("wrench", v, omega, v_body)
    for b in range(BATCH):
        f_ref, t_ref = np_wrench(v, omega[b], v_body[b])
        scale = np.abs(np_matrix(v)).max() * np.max(np.asarray(v.max_rotor_speed)) ** 2 * n + 1.0
        np.testing.assert_allclose(force[b], f_ref, rtol=1e-12, atol=1e-13 * scale)
        np.testing.assert_allclose(torque[b], t_ref, rtol=1e-12, atol=1e-13 * scale)


@given(v=airframes(), rng=units)
def test_allocation_is_pegasus_rule_for_any_layout(v, rng):
    assume(_cond(v) < 1e7)
    n = v.num_rotors
    # commands inside the limits, at a limit, and wrenches beyond what the rotors can give
    unit_sq = rng.uniform(0.0, 1.0, (BATCH, n)) ** rng.choice([0.5, 1.0, 2.0])
    wrench = _wrenches_of(v, unit_sq)
    wrench[BATCH // 2:] *= rng.uniform(0.5, 4.0, (BATCH - BATCH // 2, 1))
    wrench[-2:, 1:] = rng.normal(0.0, 1.0, (2, 3)) * np.abs(wrench[-2:, :1])  # arbitrary torques
    omega = lib("allocate", v, wrench[:, 0], wrench[:, 1:])
    w_max = np.asarray(v.max_rotor_speed)
    assert omega.shape == (BATCH, n) and np.all(np.isfinite(omega))
    assert np.all(omega >= 0.0) and np.all(omega <= w_max * (1 + 1e-12))
    A = np_matrix(v)
    tol = 1e-9 * _cond(v)
    for b in range(BATCH):
        ref, u = np_allocate(v, wrench[b])
        np.testing.assert_allclose(omega[b] ** 2, ref**2, rtol=0, atol=tol * np.max(w_max) ** 2)
        in_range = b < BATCH - 2  # A @ w^2 for some w^2 (the last two have arbitrary torques)
        if in_range and np.all(u >= 0) and np.all(u <= w_max**2):  # the minimum-norm w^2 achieves it
            achieved = A @ omega[b] ** 2
            np.testing.assert_allclose(achieved, wrench[b], rtol=0, atol=tol * np.max(np.abs(A) @ w_max**2))
        elif np.max(np.maximum(u, 0) / w_max**2) > 1 + 1e-6:  # saturated: ratios kept, one rotor at its limit
            sq = np.maximum(u, 0.0)
            assert np.max(omega[b] / w_max) == np.float64(1.0) or abs(np.max(omega[b] / w_max) - 1) < 1e-12
            k = int(np.argmax(sq / w_max**2))
            np.testing.assert_allclose(omega[b] ** 2 * sq[k], sq * omega[b, k] ** 2, rtol=tol,
                                       atol=tol * np.max(sq) * np.max(w_max) ** 2)


@given(v=airframes(min_speed=True), rng=units)
def test_allocation_then_forward_map_reproduces_an_achievable_wrench(v, rng):
    """Wrenches of speeds inside [min, max] whose minimum-norm w^2 is inside the limits too (always,
    for four rotors of full rank): allocation, then the rotors (clipped to their range), give the
    wrench back."""
    assume(_cond(v) < 1e6)
    n = v.num_rotors
    w_min, w_max = np.asarray(v.min_rotor_speed), np.asarray(v.max_rotor_speed)
    sq = rng.uniform(w_min**2, w_max**2, (BATCH, n))
    wrench = (np_matrix(v) @ sq.T).T
    u = np.linalg.lstsq(np_matrix(v), wrench.T, rcond=None)[0].T
    ok = np.all((u >= w_min**2 * (1 + 1e-9)) & (u <= w_max**2 * (1 - 1e-9)), axis=1)
    assume(ok.any())
    omega = lib("allocate", v, wrench[:, 0], wrench[:, 1:])
    force, torque = lib("wrench", v, omega, np.zeros((BATCH, 3)))
    got = np.concatenate([force[:, 2:], torque], axis=1)
    scale = np.abs(np_matrix(v)) @ w_max**2
    np.testing.assert_allclose(force[:, :2], 0.0, atol=0)
    np.testing.assert_allclose(got[ok], wrench[ok], rtol=0, atol=1e-9 * _cond(v) * np.max(scale))
    if n == 4 and _rank(v) == 4:
        np.testing.assert_allclose(omega**2, sq, rtol=1e-8 * _cond(v))


@given(v=airframes(), rng=units)
def test_traced_parameters_allocate_as_concrete_ones(v, rng):
    """A vehicle traced through jit (quadjax.linalg.pinv, float64) allocates as the float64 numpy pinv, for
    any rotor count and layout, degenerate ones included."""
    assume(_cond(v) < 1e6)
    n = v.num_rotors
    wrench = _wrenches_of(v, rng.uniform(0.0, 1.2, (BATCH, n)))
    a = lib("allocate", v, wrench[:, 0], wrench[:, 1:])
    b = lib("traced", v, wrench[:, 0], wrench[:, 1:])
    np.testing.assert_allclose(b**2, a**2, rtol=0, atol=1e-9 * _cond(v) * np.max(np.asarray(v.max_rotor_speed)) ** 2)


@given(v=airframes(), rng=units)
def test_smooth_saturation_stays_in_range_and_near_the_exact_rule(v, rng):
    sharpness = 100.0  # the default (each sharpness compiles anew: it is static)
    assume(_cond(v) < 1e6)
    n = v.num_rotors
    wrench = _wrenches_of(v, rng.uniform(0.0, 1.0, (BATCH, n)))
    wrench[BATCH // 2:] *= rng.uniform(0.5, 3.0, (BATCH - BATCH // 2, 1))
    smooth = lib("smooth", v, wrench[:, 0], wrench[:, 1:], saturation="smooth", sharpness=sharpness)
    exact = lib("allocate", v, wrench[:, 0], wrench[:, 1:])
    w_max = np.asarray(v.max_rotor_speed)
    assert np.all(np.isfinite(smooth)) and np.all(smooth >= 0) and np.all(smooth <= w_max * (1 + 1e-12))
    # in units of max^2: within a few corner widths (log(n) + 1) / sharpness of the exact rule
    gap = np.abs(smooth**2 - exact**2) / w_max**2
    assert np.max(gap) <= 3.0 * (math.log(n) + 1.0) / sharpness, (np.max(gap), n, sharpness)
