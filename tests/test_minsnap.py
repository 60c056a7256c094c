"""Tests of the minimum-snap generator and the named designs (numpy only, fast)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from quadjax import minsnap
from quadjax.minsnap import PolynomialTrajectory, min_snap_trajectory

REPO = Path(__file__).resolve().parents[1]
G = 9.81


def _random_trajectory(seed: int = 0, m: int = 6, **kwargs) -> PolynomialTrajectory:
    rng = np.random.default_rng(seed)
    waypoints = rng.normal(scale=3.0, size=(m, 3))
    kwargs.setdefault("durations", rng.uniform(0.6, 2.5, size=m - 1))
    kwargs.setdefault("yaw", rng.normal(size=m))
    return min_snap_trajectory(waypoints, **kwargs)


def _hermite_segment(ends: np.ndarray) -> np.ndarray:
    """Degree-7 coefficients (tau) from [p, p', p'', p'''] at tau = 0 and tau = 1 (independent)."""
    a = np.zeros((8, 8))
    for r in range(4):
        a[r, r] = math.factorial(r)
        a[4 + r] = [math.perm(k, r) if k >= r else 0.0 for k in range(8)]
    return np.linalg.solve(a, ends)


def _from_knot_values(knots: np.ndarray, values: np.ndarray, tr: PolynomialTrajectory):
    """Trajectory whose segments are the Hermite interpolants of knot values (M, 4, 4)."""
    dur = np.diff(knots)
    coef = []
    for k, t in enumerate(dur):
        scale = (t ** np.arange(4))[:, None]
        coef.append(_hermite_segment(np.concatenate([values[k] * scale, values[k + 1] * scale])))
    return PolynomialTrajectory(knots=knots, coefficients=np.array(coef),
                                waypoints=tr.waypoints, yaw_waypoints=tr.yaw_waypoints)


def _knot_values(tr: PolynomialTrajectory) -> np.ndarray:
    return np.stack([tr.derivative(tr.knots, r) for r in range(4)], axis=1)  # (M, 4, 4)


# ------------------------------------------------------------------------------ the solver


def test_two_waypoints_is_the_analytic_rest_to_rest_polynomial():
    p0, p1, T = np.array([1.0, -2.0, 3.0]), np.array([4.5, 0.5, -1.0]), 2.7
    tr = min_snap_trajectory([p0, p1], [T])
    t = np.linspace(0.0, T, 257)
    s = t / T
    shape = [35 * s**4 - 84 * s**5 + 70 * s**6 - 20 * s**7,
             (140 * s**3 - 420 * s**4 + 420 * s**5 - 140 * s**6) / T,
             (420 * s**2 - 1680 * s**3 + 2100 * s**4 - 840 * s**5) / T**2,
             (840 * s - 5040 * s**2 + 8400 * s**3 - 4200 * s**4) / T**3]
    out = tr.evaluate(t)
    for got, ref, offset in zip(out[:4], shape, (p0, 0.0, 0.0, 0.0)):
        np.testing.assert_allclose(got, offset + (p1 - p0) * ref[:, None], rtol=0, atol=1e-9)
    np.testing.assert_allclose(out.yaw, 0.0, atol=1e-12)
    assert tr.duration == pytest.approx(T)


def test_passes_through_every_waypoint_and_yaw_waypoint():
    tr = _random_trajectory(1, m=7)
    at_knots = tr.derivative(tr.knots, 0)
    np.testing.assert_allclose(at_knots[:, :3], tr.waypoints, atol=1e-9)
    np.testing.assert_allclose(at_knots[:, 3], tr.yaw_waypoints, atol=1e-9)
    # from the left too
    np.testing.assert_allclose(tr.derivative(tr.knots[1:], 0, side="left")[:, :3],
                               tr.waypoints[1:], atol=1e-9)


def test_derivatives_continuous_up_to_the_sixth_at_interior_knots():
    tr = _random_trajectory(2, m=8)
    inner = tr.knots[1:-1]
    for order in range(7):  # position .. snap are required; 5th and 6th follow from optimality
        left = tr.derivative(inner, order, side="left")
        right = tr.derivative(inner, order, side="right")
        scale = np.abs(tr.derivative(np.linspace(0, tr.duration, 400), order)).max()
        assert np.abs(left - right).max() <= 1e-6 * scale, order
    # ...and the 7th derivative is what jumps (the multiplier of the position constraint)
    jump7 = tr.derivative(inner, 7, side="left") - tr.derivative(inner, 7, side="right")
    assert np.abs(jump7).max() > 1e-3


def test_boundary_derivatives_as_requested():
    rng = np.random.default_rng(3)
    bc = {k: rng.normal(size=3) for k in ("start_velocity", "start_acceleration", "start_jerk",
                                           "end_velocity", "end_acceleration", "end_jerk")}
    tr = min_snap_trajectory(rng.normal(size=(4, 3)), total_time=5.0, start_yaw_rate=0.3,
                             end_yaw_rate=-0.2, yaw=[0.0, 1.0, 0.5, 2.0], **bc)
    for order, name in ((1, "velocity"), (2, "acceleration"), (3, "jerk")):
        np.testing.assert_allclose(tr.derivative(0.0, order)[0, :3], bc[f"start_{name}"], atol=1e-9)
        np.testing.assert_allclose(tr.derivative(tr.duration, order)[0, :3], bc[f"end_{name}"],
                                   atol=1e-9)
    s = tr.evaluate([0.0, tr.duration])
    np.testing.assert_allclose(s.yaw_rate, [0.3, -0.2], atol=1e-9)
    np.testing.assert_allclose(tr.derivative([0.0, tr.duration], 2)[:, 3], 0.0, atol=1e-9)


def test_rest_to_rest_by_default():
    tr = _random_trajectory(4)
    s = tr.evaluate([0.0, tr.duration])
    for arr in (s.velocity, s.acceleration, s.jerk, s.yaw_rate):
        np.testing.assert_allclose(arr, 0.0, atol=1e-9)


def test_each_derivative_matches_finite_difference_of_the_one_below():
    tr = _random_trajectory(5)
    h = 1e-5
    t = np.linspace(0.05, tr.duration - 0.05, 333)
    t = t[np.min(np.abs(t[:, None] - tr.knots[None, :]), axis=1) > 2 * h]  # stay off knots
    lo, hi = tr.evaluate(t - h), tr.evaluate(t + h)
    mid = tr.evaluate(t)
    pairs = [("position", "velocity"), ("velocity", "acceleration"), ("acceleration", "jerk"),
             ("jerk", "snap"), ("yaw", "yaw_rate")]
    for below, above in pairs:
        fd = (getattr(hi, below) - getattr(lo, below)) / (2 * h)
        ref = getattr(mid, above)
        np.testing.assert_allclose(fd, ref, rtol=0, atol=1e-5 * (1 + np.abs(ref).max()))


def test_snap_cost_is_the_integral_of_squared_snap():
    tr = _random_trajectory(6, m=4)
    total = 0.0
    for a, b in zip(tr.knots[:-1], tr.knots[1:]):  # Gauss-Legendre is exact for degree 6
        x, w = np.polynomial.legendre.leggauss(8)
        t = 0.5 * (b - a) * x + 0.5 * (a + b)
        snap = tr.derivative(t, 4)[:, :3]
        total += 0.5 * (b - a) * np.sum(w[:, None] * snap**2)
    assert tr.snap_cost() == pytest.approx(total, rel=1e-10)


def test_solution_beats_perturbed_trajectories_with_the_same_constraints():
    tr = _random_trajectory(7, m=6)
    values = _knot_values(tr)
    rebuilt = _from_knot_values(tr.knots, values, tr)
    assert rebuilt.snap_cost() == pytest.approx(tr.snap_cost(), rel=1e-9)
    base = tr.snap_cost()
    rng = np.random.default_rng(0)
    for trial in range(30):
        pert = values.copy()
        eps = 10.0 ** rng.uniform(-4, 0)
        pert[1:-1, 1:, :3] += eps * rng.normal(size=pert[1:-1, 1:, :3].shape)  # free entries
        other = _from_knot_values(tr.knots, pert, tr)
        # same constraints: waypoints, boundary derivatives, C^3
        np.testing.assert_allclose(other.derivative(other.knots, 0)[:, :3], tr.waypoints,
                                   atol=1e-9)
        np.testing.assert_allclose(_knot_values(other)[[0, -1], 1:], values[[0, -1], 1:],
                                   atol=1e-9)
        assert other.snap_cost() > base, trial


def test_optimize_times_lowers_the_cost_at_fixed_total_time():
    rng = np.random.default_rng(8)
    for _ in range(3):
        w = rng.normal(scale=2.0, size=(6, 3))
        plain = min_snap_trajectory(w, total_time=7.0)
        opt = min_snap_trajectory(w, total_time=7.0, optimize_times=True)
        assert opt.duration == pytest.approx(7.0, rel=1e-12)
        assert np.all(opt.durations > 0)
        assert opt.snap_cost() <= plain.snap_cost() * (1 + 1e-12)
        # stationary: moving time between two segments (total fixed) does not lower the cost
        for i in range(opt.num_segments - 1):
            for sign in (1.0, -1.0):
                d = opt.durations.copy()
                d[i] += sign * 1e-3
                d[i + 1] -= sign * 1e-3
                assert min_snap_trajectory(w, d).snap_cost() >= opt.snap_cost() * (1 - 1e-7)


def test_time_allocation_modes():
    w = np.array([[0.0, 0, 0], [3.0, 0, 0], [3.0, 4.0, 0]])
    by_total = min_snap_trajectory(w, total_time=7.0)
    np.testing.assert_allclose(by_total.durations, [3.0, 4.0])
    by_speed = min_snap_trajectory(w, average_speed=2.0)
    np.testing.assert_allclose(by_speed.durations, [1.5, 2.0])
    given = min_snap_trajectory(w, [1.0, 2.5])
    np.testing.assert_allclose(given.knots, [0.0, 1.0, 3.5])


def test_evaluate_clamps_and_sample_grid():
    tr = min_snap_trajectory([[0, 0, 0], [1, 2, 3], [2, 2, 2]], [1.234, 0.9])
    before, after = tr.evaluate([-1.0, 0.0]), tr.evaluate([tr.duration, tr.duration + 5.0])
    np.testing.assert_allclose(before.position[0], before.position[1])
    np.testing.assert_allclose(after.position[0], after.position[1])
    s = tr.sample(0.01)
    assert set(s) == {"t", "p", "v", "a", "j", "yaw", "yaw_rate"}
    assert s["t"][0] == 0.0 and s["t"][-1] == pytest.approx(tr.duration, abs=1e-12)
    np.testing.assert_allclose(np.diff(s["t"][:-1]), 0.01, atol=1e-12)
    assert s["p"].shape == (s["t"].size, 3) and s["yaw"].shape == (s["t"].size,)
    whole = min_snap_trajectory([[0, 0, 0], [1, 0, 0]], [2.0]).sample(0.01)
    assert whole["t"].size == 201
    np.testing.assert_allclose(np.diff(whole["t"]), 0.01, atol=1e-12)


def test_result_is_immutable():
    tr = _random_trajectory(9, m=3)
    with pytest.raises(ValueError):
        tr.coefficients[0, 0, 0] = 1.0
    with pytest.raises(AttributeError):
        tr.knots = np.zeros(3)  # type: ignore[misc]


GOOD = np.array([[0.0, 0, 0], [1.0, 0, 0], [1.0, 1.0, 0]])


@pytest.mark.parametrize(
    "args, kwargs, match",
    [
        (([[0.0, 0, 0]], [1.0]), {}, "at least 2 waypoints"),
        ((np.zeros((3, 2)), [1.0, 1.0]), {}, r"waypoints must have shape \(M, 3\)"),
        ((np.zeros(3), [1.0]), {}, r"waypoints must have shape \(M, 3\)"),
        ((np.array([[0.0, 0, 0], [np.nan, 0, 0]]), [1.0]), {}, "waypoints contain NaN or inf"),
        ((np.array([[0.0, 0, 0], [np.inf, 0, 0]]), [1.0]), {}, "waypoints contain NaN or inf"),
        ((GOOD, [1.0, 0.0]), {}, "durations must be positive"),
        ((GOOD, [1.0, -2.0]), {}, "durations must be positive"),
        ((GOOD, [1.0]), {}, "durations must have one entry per segment"),
        ((GOOD, [1.0, 1.0, 1.0]), {}, "durations must have one entry per segment"),
        ((GOOD, [1.0, np.nan]), {}, "durations contain NaN or inf"),
        ((GOOD, [1.0, 1.0]), {"total_time": 2.0}, "only one of durations, total_time"),
        ((GOOD,), {"total_time": 2.0, "average_speed": 1.0}, "only one of"),
        ((GOOD,), {}, "give one of durations, total_time or average_speed"),
        ((GOOD,), {"total_time": -1.0}, "total_time must be positive"),
        ((GOOD,), {"total_time": np.nan}, "total_time must be finite"),
        ((GOOD,), {"average_speed": 0.0}, "average_speed must be positive"),
        ((GOOD,), {"total_time": 2.0, "yaw": [0.0, 1.0]}, "yaw must have one entry per waypoint"),
        ((GOOD,), {"total_time": 2.0, "yaw": [0.0, np.nan, 1.0]}, "yaw contains NaN"),
        ((GOOD,), {"total_time": 2.0, "start_velocity": [1.0, 0.0]},
         r"start_velocity must have shape \(3,\)"),
        ((GOOD,), {"total_time": 2.0, "end_jerk": [np.inf, 0.0, 0.0]}, "end_jerk contains NaN"),
        ((GOOD,), {"total_time": 2.0, "start_yaw_rate": np.nan}, "start_yaw_rate must be finite"),
        ((np.array([[0.0, 0, 0], [0.0, 0, 0], [1.0, 0, 0]]),), {"total_time": 2.0},
         "waypoints 0 and 1 coincide"),
    ],
)
def test_bad_inputs_raise_value_error_naming_the_problem(args, kwargs, match):
    with pytest.raises(ValueError, match=match):
        min_snap_trajectory(*args, **kwargs)


def test_bad_evaluate_and_sample_arguments():
    tr = min_snap_trajectory(GOOD, [1.0, 1.0])
    with pytest.raises(ValueError, match="t contains NaN"):
        tr.evaluate([0.0, np.nan])
    np.testing.assert_allclose(tr.evaluate([np.inf]).position, [GOOD[-1]], atol=1e-12)
    with pytest.raises(ValueError, match="dt must be positive"):
        tr.sample(0.0)
    with pytest.raises(ValueError, match="side must be"):
        tr.derivative(0.0, 1, side="middle")


def test_coincident_waypoints_are_fine_with_explicit_durations():
    tr = min_snap_trajectory([[0.0, 0, 0], [0.0, 0, 0], [1.0, 0, 0]], [1.0, 1.0], yaw=[0, 1, 1])
    np.testing.assert_allclose(tr.derivative(tr.knots, 0)[:, 3], [0, 1, 1], atol=1e-9)


# ------------------------------------------------------------------------------ helpers


def test_tilt_and_thrust_helpers():
    a = np.array([[0.0, 0, 0], [G, 0, 0], [0, 3.0, -G], [0, 0, -2 * G]])
    np.testing.assert_allclose(minsnap.max_tilt_deg(a), [0.0, 45.0, 90.0, 180.0], atol=1e-9)
    np.testing.assert_allclose(minsnap.required_thrust(a, mass=1.5, g=G),
                               [1.5 * G, 1.5 * G * math.sqrt(2), 4.5, 1.5 * G], atol=1e-9)
    assert minsnap.IRIS_MAX_THRUST == pytest.approx(41.37, abs=0.01)
    with pytest.raises(ValueError, match=r"shape \(\.\.\., 3\)"):
        minsnap.max_tilt_deg(np.zeros((4, 2)))


def test_write_pegasus_csv_round_trip(tmp_path):
    s = min_snap_trajectory(GOOD, [1.0, 1.5], yaw=[0.0, 0.5, 1.0]).sample(0.01)
    path = tmp_path / "traj.csv"
    minsnap.write_pegasus_csv(path, s)
    table = np.loadtxt(path, delimiter=",")
    assert table.shape == (s["t"].size, 15)
    assert table[0, 0] == pytest.approx(2.5) and table[-1, 0] == 0.0  # last time first
    back = table[::-1]
    np.testing.assert_allclose(back[:, 1:4], s["p"], rtol=1e-7, atol=1e-7)
    np.testing.assert_allclose(back[:, 13], s["yaw"], rtol=1e-7, atol=1e-7)
    with pytest.raises(ValueError, match=r"sampled\['v'\] must have shape"):
        minsnap.write_pegasus_csv(path, {**s, "v": s["v"][:-1]})


# ------------------------------------------------------------------------------ named designs


def _check_sampled(s: dict, dt: float = 0.01) -> None:
    n = s["t"].size
    assert s["t"][0] == 0.0
    np.testing.assert_allclose(np.diff(s["t"]), dt, atol=1e-9)
    for key in ("p", "v", "a", "j"):
        assert s[key].shape == (n, 3)
        assert np.all(np.isfinite(s[key]))
    for key in ("yaw", "yaw_rate"):
        assert s[key].shape == (n,)
    for key in ("v", "a", "j"):  # start and end at rest
        np.testing.assert_allclose(s[key][[0, -1]], 0.0, atol=1e-8)
    # derivatives consistent with the samples (second-order central differences)
    for below, above in (("p", "v"), ("v", "a"), ("a", "j")):
        fd = (s[below][2:] - s[below][:-2]) / (2 * dt)
        scale = 1.0 + np.abs(s[above]).max()
        assert np.abs(fd - s[above][1:-1]).max() < 2e-3 * scale, (below, above)


@pytest.fixture(scope="module")
def relay():
    return minsnap.relay_manoeuvre()


def test_relay_manoeuvre_tilts_near_90_within_the_iris_thrust(relay):
    _check_sampled(relay)
    tilt = minsnap.max_tilt_deg(relay["a"]).max()
    assert 80.0 <= tilt <= 90.0
    thrust = minsnap.required_thrust(relay["a"], mass=1.5, g=G).max()
    assert thrust <= 41.4
    assert thrust <= 24.0 * 1.5  # the design margin
    np.testing.assert_allclose(relay["p"][0], [2.3, -1.5, 8.0], atol=1e-12)
    assert 2.0 <= relay["t"][-1] <= 10.0
    assert relay["p"][:, 2].min() > 0.5  # stays well above the ground


def test_relay_mirror_is_the_reflection_in_y(relay):
    mirrored = minsnap.relay_manoeuvre(mirror=True)
    np.testing.assert_allclose(mirrored["t"], relay["t"])
    for key in ("p", "v", "a", "j"):
        expected = relay[key].copy()
        expected[:, 1] *= -1
        np.testing.assert_allclose(mirrored[key], expected, atol=1e-12)
    assert np.linalg.norm(relay["p"] - mirrored["p"], axis=1).min() >= 2.9  # vehicles stay apart


def test_ellipse_is_an_ellipse_from_rest_to_rest():
    s = minsnap.ellipse(center=(1.0, -1.0, 2.0), semi_axes=(2.0, 1.0), laps=2, lap_time=4.0,
                        ramp_time=2.0, z_amplitude=0.3)
    _check_sampled(s)
    assert s["t"][-1] == pytest.approx(10.0)
    rel = s["p"] - [1.0, -1.0, 2.0]
    np.testing.assert_allclose((rel[:, 0] / 2.0) ** 2 + rel[:, 1] ** 2, 1.0, atol=1e-12)
    assert np.abs(rel[:, 2]).max() == pytest.approx(0.3, abs=1e-3)
    np.testing.assert_allclose(s["p"][0], s["p"][-1], atol=1e-9)
    # cruise speed along the ellipse at the lap rate
    assert np.linalg.norm(s["v"], axis=1).max() == pytest.approx(2 * np.pi / 4.0 * 2.0, rel=0.05)
    with pytest.raises(ValueError, match="ramp_time"):
        minsnap.ellipse(laps=1, lap_time=1.0, ramp_time=2.0)


@pytest.mark.parametrize("speed", ["slow", "fast"])
def test_back_and_forth(speed):
    s = minsnap.back_and_forth(axis="x", distance=2.0, speed=speed, repetitions=3)
    _check_sampled(s)
    x = s["p"][:, 0]
    assert x.min() >= -1e-6 and x.max() <= 2.0 + 1e-6  # turns at the waypoints, no overshoot
    np.testing.assert_allclose(s["p"][:, 1], 0.0, atol=1e-12)
    np.testing.assert_allclose(s["p"][:, 2], 1.5, atol=1e-12)
    thrust = minsnap.required_thrust(s["a"], mass=1.5, g=G).max()
    tilt = minsnap.max_tilt_deg(s["a"]).max()
    if speed == "fast":
        assert 45.0 <= tilt <= 70.0 and thrust <= 0.75 * 41.4
    else:
        assert tilt <= 15.0
    with pytest.raises(ValueError, match="axis must be"):
        minsnap.back_and_forth(axis="w")
    with pytest.raises(ValueError, match="speed must be"):
        minsnap.back_and_forth(speed="medium")


SHIPPED = ["relay_90deg", "relay_90deg_mirrored", "ellipse", "back_and_forth_slow",
           "back_and_forth_fast"]


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_csvs_are_pegasus_format_and_feasible(name):
    table = np.loadtxt(REPO / "quadjax" / "data" / "trajectories" / f"{name}.csv", delimiter=",")
    assert table.shape[1] == 15
    t = table[::-1, 0]
    assert t[0] == 0.0
    np.testing.assert_allclose(np.diff(t), 0.01, atol=1e-6)
    a = table[:, 7:10]
    assert minsnap.required_thrust(a, mass=1.5, g=G).max() <= 41.4
    assert np.abs(table[[0, -1], 4:13]).max() < 1e-6  # at rest at both ends
    if name.startswith("relay"):
        assert 80.0 <= minsnap.max_tilt_deg(a).max() <= 90.0


def test_polynomial_trajectory_checks_its_arrays():
    with pytest.raises(ValueError, match="knots must be"):
        PolynomialTrajectory(knots=[0.0, 1.0, 0.5], coefficients=np.zeros((2, 8, 4)),
                             waypoints=np.zeros((3, 3)), yaw_waypoints=np.zeros(3))
    with pytest.raises(ValueError, match="coefficients must have shape"):
        PolynomialTrajectory(knots=[0.0, 1.0], coefficients=np.zeros((1, 7, 4)),
                             waypoints=np.zeros((2, 3)), yaw_waypoints=np.zeros(2))


def test_concatenate_and_takeoff():
    up = minsnap.takeoff((2.3, -1.5, 0.07), (2.3, -1.5, 8.0), 4.0)
    assert up["t"][-1] == pytest.approx(4.0)
    np.testing.assert_allclose(up["p"][0], [2.3, -1.5, 0.07], atol=1e-12)
    np.testing.assert_allclose(up["v"][[0, -1]], 0.0, atol=1e-12)
    relay = minsnap.relay_manoeuvre()
    joined = minsnap.concatenate(up, relay)
    assert joined["t"].size == up["t"].size + relay["t"].size - 1
    np.testing.assert_allclose(np.diff(joined["t"]), 0.01, atol=1e-9)
    np.testing.assert_allclose(joined["p"][-1], relay["p"][-1])
    with pytest.raises(ValueError, match="does not start where piece 0 ends: p jumps"):
        minsnap.concatenate(relay, up)
