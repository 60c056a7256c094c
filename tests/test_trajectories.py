"""Trajectory files, the built-in curve and the sampling rules."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import quadjax as qj
from quadjax import trajectories

import pegasus_reference as ref_impl
from conftest import pegasus_csv


def test_gaussian_derivatives_are_consistent():
    with jax.enable_x64(True):
        for reverse in (False, True):
            ts = np.linspace(-3, 3, 41)
            h = 1e-5
            f = lambda t: trajectories.gaussian(jnp.float64(t), reverse=reverse)  # noqa: E731
            for t in ts:
                r, rp, rm = f(t), f(t + h), f(t - h)
                np.testing.assert_allclose(r.v, (rp.p - rm.p) / (2 * h), atol=1e-6)
                np.testing.assert_allclose(r.a, (rp.v - rm.v) / (2 * h), atol=1e-6)
                np.testing.assert_allclose(r.j, (rp.a - rm.a) / (2 * h), atol=1e-5)


def test_gaussian_values():
    s = 0.6
    r = trajectories.gaussian(jnp.float32(0.0))
    np.testing.assert_allclose(r.p, [0.0, 1 / s, 1 / s + 1], rtol=1e-6)
    r = trajectories.gaussian(jnp.float32(0.0), reverse=True)
    np.testing.assert_allclose(r.p, [0.0, 4.5 - 1 / s, 1 / s + 1], rtol=1e-6)


def test_row_rule_matches_seed_loop():
    """The row rule on the controller's clock (``(k + 1) dt``, tolerance ``dt / 8``) picks the
    seed's rows in exact arithmetic, in float32 and float64 alike (ties every 5 steps here)."""
    t = np.arange(50) * 0.01
    dt = 0.004
    expect = ref_impl.row_schedule(t, dt, 200)
    for dtype in (jnp.float32, jnp.float64):
        with jax.enable_x64(dtype == jnp.float64):
            traj = qj.trajectories.from_arrays(t, np.zeros((50, 3)), dtype=dtype)
            step = jax.jit(lambda index, k: trajectories.advance_index(
                traj, index, (k + 1).astype(dtype) * jnp.asarray(dt, dtype), jnp.asarray(dt / 8, dtype)))
            index, got = jnp.int32(0), []
            for k in range(200):
                index = step(index, jnp.int32(k))
                got.append(int(index))
        np.testing.assert_array_equal(got, expect, err_msg=str(dtype))


def test_controller_clock_does_not_drift():
    """An hour of 250 Hz steps in float32: the clock reads ``(k + 1) dt`` to float32 rounding
    (a running sum ``t += dt`` read 3,573.94 s after 3,600 s)."""
    from quadjax.controllers import _next_time

    dt = jnp.float32(0.004)
    n = 900_000
    t = jax.jit(lambda: jax.lax.fori_loop(0, n, lambda i, t: _next_time(t, 0.0, dt), jnp.float32(0.0)))()
    assert t.dtype == jnp.float32
    assert abs(float(t) - 3600.0) <= 3e-4  # one float32 ulp at 3,600 s is 2.4e-4


def test_interpolation():
    t = np.array([0.0, 1.0, 3.0])
    p = np.array([[0.0, 0, 0], [1.0, 2, 3], [3.0, 2, 1]])
    traj = qj.trajectories.from_arrays(t, p, yaw=[0.0, 1.0, 2.0])
    r = trajectories.interpolate(traj, jnp.float32(2.0))
    np.testing.assert_allclose(r.p, [2.0, 2.0, 2.0], rtol=1e-6)
    np.testing.assert_allclose(r.yaw, 1.5, rtol=1e-6)
    np.testing.assert_allclose(trajectories.interpolate(traj, jnp.float32(-1.0)).p, p[0])
    np.testing.assert_allclose(trajectories.interpolate(traj, jnp.float32(10.0)).p, p[-1])


def test_padding_is_invisible_to_samplers():
    t = np.arange(10) * 0.01
    traj = qj.trajectories.from_arrays(t, np.column_stack([t, t, t]))
    padded = trajectories.pad(traj, 32)
    assert padded.num_rows == 32 and int(padded.length) == 10
    for time in (0.0, 0.033, 0.5):
        np.testing.assert_allclose(trajectories.interpolate(padded, jnp.float32(time)).p,
                                   trajectories.interpolate(traj, jnp.float32(time)).p)
    idx = jnp.int32(9)
    assert int(trajectories.advance_index(padded, idx, jnp.float32(5.0))) == 9


def test_csv_round_trip_and_order(tmp_path):
    rng = np.random.default_rng(0)
    t = np.arange(30) * 0.01
    rows = np.column_stack([t, rng.normal(size=(30, 14))])
    path = tmp_path / "traj.csv"
    qj.save_csv(path, rows)
    first = np.loadtxt(path, delimiter=",")[0]
    assert first[0] == pytest.approx(0.29)  # Pegasus order: last time first
    traj = qj.load_csv(path)
    np.testing.assert_allclose(traj.to_numpy(), rows, rtol=1e-6, atol=1e-7)
    fwd = tmp_path / "fwd.csv"
    qj.save_csv(fwd, rows, reverse=False)
    np.testing.assert_allclose(qj.load_csv(fwd).to_numpy(), rows, rtol=1e-6, atol=1e-7)
    with pytest.raises(qj.TrajectoryError, match="time is not strictly monotonic"):
        qj.load_csv(fwd, order="reversed")


def test_loads_pegasus_file():
    path = pegasus_csv("pitch_relay_90_deg_2.csv")
    traj = qj.load_csv(path)
    raw = np.genfromtxt(path, delimiter=",")
    np.testing.assert_allclose(traj.to_numpy(), raw[::-1], rtol=1e-6)
    assert float(traj.t[0]) == 0.0 and float(traj.duration) == pytest.approx(raw[0, 0])
    np.testing.assert_allclose(traj.p[0], [2.3, -1.5, 8.0])


def test_project_trajectories_are_valid():
    from conftest import PROJECT_DIR

    files = sorted((PROJECT_DIR / "quadjax" / "data" / "trajectories").glob("*.csv"))
    assert len(files) >= 4, "quadjax/data/trajectories/ should hold the generated CSVs"
    for f in files:
        traj = qj.load_csv(f)
        rows = traj.to_numpy()
        np.testing.assert_allclose(np.diff(rows[:, 0]), 0.01, atol=1e-6)
        np.testing.assert_allclose(rows[0, 4:13], 0.0, atol=1e-6)  # starts at rest
        np.testing.assert_allclose(rows[-1, 4:13], 0.0, atol=1e-4)  # ends at rest
