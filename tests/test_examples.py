"""The example scripts and the command line run end to end (the notebooks: tests/test_notebooks.py)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

import quadjax as qj
from quadjax import cli

from conftest import PROJECT_DIR


def test_cli_fly(tmp_path, capsys):
    traj = PROJECT_DIR / "quadjax" / "data" / "trajectories" / "ellipse.csv"
    res, png, mp4 = tmp_path / "run.npz", tmp_path / "run.png", tmp_path / "run.mp4"
    code = cli.main(["fly", "--trajectory", str(traj), "--duration", "3", "--gains", "Kp=10,Ki=0.5,Kr=2/2/3",
                     "--results", str(res), "--plot", str(png), "--video", str(mp4), "--json"])
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["video"] == str(mp4) and mp4.stat().st_size > 10_000  # (GIFs: tests/test_video.py)
    stats = qj.load_statistics(res)
    assert stats["time"].shape == (750,) and png.stat().st_size > 10_000
    # --start defaults to the trajectory's first point
    np.testing.assert_allclose(stats["p"][0], qj.load_csv(traj).p[0], atol=1e-5)
    assert summary["steps"] == 750 and summary["rms_position_error_m"] < 0.2
    assert summary["health"] == "ok" and summary["diverged"] is False


def test_cli_fly_in_wind_with_a_rotor_out(capsys):
    """``quadjax fly --wind --gusts --seed --rotor-out --detection-delay --fault-tolerant`` flies
    what the Python API flies with that wind and fault schedule: the same errors, the fault in the
    health line, the disturbances in the summary."""
    argv = ["fly", "--trajectory", "ellipse", "--duration", "1.5", "--vehicle", "Hexacopter", "--wind", "2", "-1", "0",
            "--gusts", "0.8", "--seed", "3", "--rotor-out", "1", "1.0", "--detection-delay", "0.1", "--fault-tolerant",
            "--xla-defaults", "--json"]
    assert cli.main(argv) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["wind"] == "mean 2 -1 0 m/s (ENU), Gauss-Markov gusts 0.8 m/s, seed 3"
    assert summary["fault"] == "rotor 1 out at 1 s, reported 0.1 s later, fault-tolerant controller"
    assert "fault at 1.00 s" in summary["health"]
    traj = qj.load_csv(PROJECT_DIR / "quadjax" / "data" / "trajectories" / "ellipse.csv")
    ctrl = qj.NonlinearController(trajectory=traj, fault_tolerant=True)
    drone = qj.Multirotor("/World/quadrotor", qj.HEXACOPTER, 0, np.asarray(traj.p[0]), [0.0, 0.0, 0.0, 1.0],
                          qj.MultirotorConfig(backends=[ctrl]))
    wind = qj.wind.Wind.create((2.0, -1.0, 0.0), gust_std=0.8, key=jax.random.PRNGKey(3))
    faults = qj.faults.Faults.rotor_out(qj.HEXACOPTER, 1, 1.0, detection_delay=0.1)
    # the reference's start from sim.init itself (not Multirotor.start, which the CLI uses)
    s0 = qj.sim.init(drone.engine, drone.model, drone.backends, drone.initial_state, wind=wind, faults=faults)
    _, result = drone.run(s0, duration=1.5)
    err = np.linalg.norm(np.asarray(result.statistics[0].ep), axis=1)
    np.testing.assert_allclose(summary["rms_position_error_m"], np.sqrt(np.mean(err**2)), rtol=1e-5)
    np.testing.assert_allclose(summary["max_position_error_m"], err.max(), rtol=1e-5)


def test_cli_fly_in_dryden_turbulence(capsys):
    """``quadjax fly --wind --dryden W20 ALTITUDE --seed`` flies Wind.dryden of that mean, W20,
    altitude and seed (the Iris on the ellipse, started by sim.init for the reference)."""
    argv = ["fly", "--trajectory", "ellipse", "--duration", "1", "--wind", "3", "1", "0", "--dryden", "8", "5",
            "--seed", "2", "--xla-defaults", "--json"]
    assert cli.main(argv) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["wind"] == "mean 3 1 0 m/s (ENU), Dryden W20 8 m/s at 5 m, seed 2"
    traj = qj.load_csv(PROJECT_DIR / "quadjax" / "data" / "trajectories" / "ellipse.csv")
    drone = qj.Multirotor("/World/quadrotor", qj.IRIS, 0, np.asarray(traj.p[0]), [0.0, 0.0, 0.0, 1.0],
                          qj.MultirotorConfig(backends=[qj.NonlinearController(trajectory=traj)]))
    wind = qj.wind.Wind.dryden((3.0, 1.0, 0.0), w20=8.0, altitude=5.0, key=jax.random.PRNGKey(2))
    _, result = drone.run(qj.sim.init(drone.engine, drone.model, drone.backends, drone.initial_state, wind=wind),
                          duration=1.0)
    err = np.linalg.norm(np.asarray(result.statistics[0].ep), axis=1)
    np.testing.assert_allclose(summary["rms_position_error_m"], np.sqrt(np.mean(err**2)), rtol=1e-5)


def test_cli_bad_input(tmp_path, capsys):
    bad = tmp_path / "bad.csv"
    bad.write_text("0,1,2\n")
    assert cli.main(["fly", "--trajectory", str(bad)]) == 2
    assert "3 columns, expected 15" in capsys.readouterr().err
    assert cli.main(["fly", "--gains", "Kq=1"]) == 2
    assert "unknown gain 'Kq'" in capsys.readouterr().err
    assert cli.main(["fly", "--video", str(tmp_path / "clip.avi")]) == 2
    assert "expected a .mp4 or .gif path" in capsys.readouterr().err


def test_parse_gains():
    assert cli.parse_gains("Kp=10, Ki=0.5,Kr=1/2/3") == {"Kp": 10.0, "Ki": 0.5, "Kr": [1.0, 2.0, 3.0]}
    with pytest.raises(ValueError, match="1 value"):
        cli.parse_gains("Kp=1/2")
    with pytest.raises(ValueError, match="NAME=VALUE"):
        cli.parse_gains("Kp")


def test_example_script(tmp_path):
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.run(
        [sys.executable, str(PROJECT_DIR / "examples" / "4_python_single_vehicle.py"),
         "--results", str(tmp_path / "single_statistics.npz"), "--plot", str(tmp_path / "single.png")],
        capture_output=True, text=True, env=env, timeout=600,
    )
    assert proc.returncode == 0, proc.stderr
    stats = qj.load_statistics(tmp_path / "single_statistics.npz")
    assert np.linalg.norm(stats["ep"][-1]) < 0.1
    assert (tmp_path / "single.png").stat().st_size > 10_000


@pytest.mark.slow  # CI's 10-minute budget (opt in with -m slow)
def test_sensors_estimation_example(tmp_path):
    import importlib.util

    spec = importlib.util.spec_from_file_location("sensors_estimation", PROJECT_DIR / "examples" / "sensors_estimation.py")
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    # the figure: over 100 noise seeds, flying on the EKF (GPS bias walk off) is within
    # 1.5x of flying on the truth (measured 1.10x with the default gains, 1.0x here with Ki 0.5, Kr 2)
    summary = example.main(["--seeds", "100", "--no-gps-walk", "--out", str(tmp_path / "est.npz"),
                            "--plot", str(tmp_path / "est.png")])
    assert summary["seeds"] == 100 and summary["diverged"] == 0 and summary["ratio"] < 1.5
    assert summary["estimator_rms_position_m"] < 0.08 and summary["estimator_max_position_m"] < 0.4
    assert summary["estimator_rms_attitude_deg"] < 2.0
    with np.load(tmp_path / "est.npz") as data:
        assert data["estimated_position"].shape == data["true_position"].shape
        assert data["gps_new"].sum() == data["gps_new"].size // 25 + 1  # 10 Hz fixes of 250 Hz steps
    assert (tmp_path / "est.png").stat().st_size > 20_000


def _faults_and_wind_example():
    import importlib.util

    spec = importlib.util.spec_from_file_location("faults_and_wind", PROJECT_DIR / "examples" / "faults_and_wind.py")
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    return example


@pytest.mark.parametrize("argv", [["--rotor-out", "4", "2"], ["--rotor-out", "0", "-1"], ["--detection-delay", "nan"],
                                  ["--gusts", "1", "--dryden", "10", "10"], ["--dryden", "10", "400"],
                                  ["--gusts", "-1"], ["--seed", str(2**32)], ["--rotor", "1"]])
def test_faults_and_wind_example_refuses_bad_options_like_the_cli(argv, tmp_path, capsys):
    # the example spells its options as `quadjax fly` does, and refuses bad ones before any work
    with pytest.raises(SystemExit) as exc:
        _faults_and_wind_example().main(argv + ["--plot", str(tmp_path / "f.png")])
    assert exc.value.code == 2 and "error:" in capsys.readouterr().err
    assert not (tmp_path / "f.png").exists()


@pytest.mark.slow  # CI's 10-minute budget (opt in with -m slow)
def test_faults_and_wind_example(tmp_path):
    """examples/faults_and_wind.py --quick (4 s of the relay in gusts, rotor 0 out at 2 s): the
    hexacopter holds it, the Iris tilts over and hits the ground; the figure is written once."""
    example = _faults_and_wind_example()
    png = tmp_path / "faults.png"
    summary = example.main(["--quick", "--plot", str(png)])
    flights = summary["flights"]
    assert flights["hexacopter, rotor 0 out"]["max_m"] < 0.5 and flights["hexacopter, rotor 0 out"]["events_s"] == {"fault": 2.0}
    iris = flights["Iris, rotor 0 out"]["events_s"]
    assert iris["fault"] == 2.0 and 2.0 < iris["tilt"] < iris["ground"] < 4.0
    assert png.stat().st_size > 50_000
    with pytest.raises(SystemExit):  # an existing figure is kept unless --overwrite
        example.main(["--quick", "--plot", str(png)])
