"""The tutorial's closed loop: the geometric controller flying the Iris on MJX."""

from __future__ import annotations

import numpy as np
import pytest

import quadjax as qj

from conftest import PROJECT_DIR, pegasus_csv


def _fly(trajectory, start, seconds, **gains):
    ctrl = qj.NonlinearController(trajectory=trajectory, **gains)
    drone = qj.Multirotor("/World/quadrotor", qj.ROBOTS["Iris"], 0, start, [0, 0, 0, 1],
                          config=qj.MultirotorConfig(backends=[ctrl]))
    final, result = drone.run(duration=seconds)
    return drone, final, result


def test_pegasus_pitch_relay_from_the_air():
    path = pegasus_csv("pitch_relay_90_deg_2.csv")
    _, _, result = _fly(str(path), [2.3, -1.5, 8.0], 10.0, Ki=[0.5] * 3, Kr=[2.0] * 3)
    stats = result.statistics[0]
    ep = np.asarray(stats.ep)
    assert ep.shape == (2500, 3)
    final_err = float(np.linalg.norm(np.asarray(stats.p)[-1] - np.asarray(stats.desired_p)[-1]))
    rms = float(np.sqrt(np.mean(np.sum(ep**2, axis=1))))
    assert not bool(result.diverged)
    assert final_err < 0.05, f"final error {final_err:.4f} m"
    assert rms < 0.35, f"RMS position error {rms:.4f} m"
    # the reference did end at the file's last point
    np.testing.assert_allclose(np.asarray(stats.desired_p)[-1], [9.4, 4.5, 3.0], atol=1e-5)


def test_project_relay_from_the_ground(tmp_path):
    """The tutorial's scenario: take-off from the spawn pose on the ground, the project's relay."""
    traj = PROJECT_DIR / "quadjax" / "data" / "trajectories" / "relay_90deg.csv"
    if not traj.is_file():
        pytest.fail(f"{traj} is missing: run python tools/generate_trajectories.py")
    reference = qj.load_csv(traj)
    start = np.asarray(reference.p[0]) * [1, 1, 0] + [0, 0, 0.07]
    ctrl = qj.NonlinearController(trajectory=str(traj), results_file=str(tmp_path / "s.npz"), Ki=0.5, Kr=2.0)
    drone = qj.Multirotor(vehicle=qj.IRIS, init_pos=start, config=qj.MultirotorConfig(backends=[ctrl]))
    _, result = drone.run(duration=float(reference.duration) + 2.0)
    paths = drone.stop(result)
    stats = qj.load_statistics(paths[0])
    assert set(stats) == set(qj.sim.STATISTICS_KEYS)
    n = stats["time"].shape[0]
    assert all(stats[k].shape == (n, 3) for k in ("p", "desired_p", "ep", "ev", "er", "ew"))
    np.testing.assert_allclose(np.diff(stats["time"]), 1 / 250, rtol=1e-3)
    assert np.linalg.norm(stats["ep"][-1]) < 0.1
    assert not bool(result.diverged)


def test_builtin_trajectory_tracks():
    _, _, result = _fly(None, [-5.0, 0.0, 1.0], 10.0)
    ep = np.asarray(result.statistics[0].ep)
    assert np.linalg.norm(ep[-1]) < 0.05
    assert np.sqrt(np.mean(np.sum(ep[500:] ** 2, axis=1))) < 0.1
