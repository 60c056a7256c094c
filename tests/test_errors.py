"""Bad input: one clear error that names the problem, never a traceback from inside XLA."""

from __future__ import annotations

import numpy as np
import pytest

import quadjax as qj

IRIS_KW = dict(
    mass=1.5, inertia=(0.029125, 0.029125, 0.055225),
    rotor_positions=((0.13799, -0.20672, 0.023), (-0.12511, 0.21875, 0.023),
                     (0.13800, 0.20258, 0.023), (-0.12415, -0.22235, 0.023)),
    rotor_directions=(-1, -1, 1, 1), thrust_coefficient=8.54858e-6, moment_coefficient=1e-6,
    max_rotor_speed=1100.0, drag=(0.5, 0.3, 0.0),
)


def _rows(n=20):
    t = np.arange(n) * 0.01
    return np.column_stack([t, np.zeros((n, 14))])


def _write(path, rows, fmt="%.6g"):
    np.savetxt(path, rows[::-1], delimiter=",", fmt=fmt)
    return path


def test_csv_with_14_columns(tmp_path):
    path = _write(tmp_path / "t.csv", _rows()[:, :14])
    with pytest.raises(qj.TrajectoryError, match=r"line 1: 14 columns, expected 15"):
        qj.load_csv(path)


def test_csv_one_short_line(tmp_path):
    path = tmp_path / "t.csv"
    _write(path, _rows())
    lines = path.read_text().splitlines()
    lines[4] = ",".join(lines[4].split(",")[:-1])
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(qj.TrajectoryError, match=r"line 5: 14 columns"):
        qj.load_csv(path)


def test_csv_non_monotonic_time(tmp_path):
    rows = _rows()
    rows[7, 0] = rows[3, 0]
    path = _write(tmp_path / "t.csv", rows)
    with pytest.raises(qj.TrajectoryError, match="time is not strictly monotonic"):
        qj.load_csv(path)


def test_csv_nan(tmp_path):
    rows = _rows()
    rows[5, 3] = np.nan
    path = _write(tmp_path / "t.csv", rows)
    with pytest.raises(qj.TrajectoryError, match=r"line 15: column 4 \(pz\) is nan"):
        qj.load_csv(path)


def test_csv_text_field_and_empty_and_missing(tmp_path):
    path = tmp_path / "t.csv"
    path.write_text("0," + ",".join(["x"] * 14) + "\n")
    with pytest.raises(qj.TrajectoryError, match="not all fields are numbers"):
        qj.load_csv(path)
    path.write_text("\n")
    with pytest.raises(qj.TrajectoryError, match="no trajectory rows"):
        qj.load_csv(path)
    with pytest.raises(FileNotFoundError, match="trajectory file not found"):
        qj.load_csv(tmp_path / "missing.csv")
    with pytest.raises(FileNotFoundError, match="trajectory file not found"):
        qj.NonlinearController(trajectory=str(tmp_path / "missing.csv"))


def test_negative_mass():
    with pytest.raises(ValueError, match=r"mass must be positive; got -1.5 kg"):
        qj.Vehicle.create(**{**IRIS_KW, "mass": -1.5})


def test_mismatched_rotor_arrays():
    with pytest.raises(ValueError, match=r"rotor count mismatch: rotor_positions has 4 rotors but rotor_directions has 3"):
        qj.Vehicle.create(**{**IRIS_KW, "rotor_directions": (-1, -1, 1)})
    with pytest.raises(ValueError, match=r"rotor count mismatch: rotor_positions has 4 rotors but thrust_coefficient has 6"):
        qj.Vehicle.create(**{**IRIS_KW, "thrust_coefficient": [8.5e-6] * 6})
    with pytest.raises(ValueError, match=r"rotor count mismatch: the vehicle has 4 rotors but 6 rotor speeds"):
        qj.ConstantRotorSpeeds(np.zeros(6)).init(qj.IRIS)


def test_other_vehicle_errors():
    with pytest.raises(ValueError, match="rotor_positions must have shape"):
        qj.Vehicle.create(**{**IRIS_KW, "rotor_positions": [[0.1, 0.2]] * 4})
    with pytest.raises(ValueError, match=r"rotor_directions must be \+1 or -1"):
        qj.Vehicle.create(**{**IRIS_KW, "rotor_directions": (-1, 0, 1, 1)})
    with pytest.raises(ValueError, match="inertia must be positive"):
        qj.Vehicle.create(**{**IRIS_KW, "inertia": (0.03, -0.03, 0.05)})
    with pytest.raises(ValueError, match="triangle inequality"):
        qj.Vehicle.create(**{**IRIS_KW, "inertia": (0.01, 0.01, 0.05)})
    with pytest.raises(ValueError, match="NaN or inf"):
        qj.Vehicle.create(**{**IRIS_KW, "mass": float("nan")})
    with pytest.raises(ValueError, match="drag must be 3 non-negative"):
        qj.Vehicle.create(**{**IRIS_KW, "drag": (0.5, -0.3, 0.0)})
    with pytest.raises(ValueError, match="rotor speed limits"):
        qj.Vehicle.create(**{**IRIS_KW, "max_rotor_speed": 0.0})


def test_runner_errors():
    with pytest.raises(ValueError, match="backends is empty"):
        qj.Multirotor(config=qj.MultirotorConfig(backends=[]))
    with pytest.raises(ValueError, match=r"init_orientation must be a unit quaternion \[x, y, z, w\]"):
        qj.Multirotor(init_orientation=(0, 0, 0, 2), config=qj.MultirotorConfig(backends=[qj.NonlinearController()]))
    with pytest.raises(ValueError, match="unknown engine"):
        qj.get_engine("bullet")
    with pytest.raises(ValueError, match="unknown integrator"):
        qj.Scene(integrator="leapfrog")
    with pytest.raises(ValueError, match="unknown robot"):
        qj.Multirotor(vehicle="Typhoon", config=qj.MultirotorConfig(backends=[qj.NonlinearController()]))


def test_scene_robots_and_record_paths_errors_name_the_field():
    import jax

    from quadjax import montecarlo as mc

    with pytest.raises(TypeError, match="Scene.ground must be True or False; got 'yes'"):
        qj.Scene(ground="yes")
    with pytest.raises(TypeError, match="Scene.gravity must be a finite number"):
        qj.Scene(gravity=float("nan"))
    with pytest.raises(KeyError, match="unknown robot 'iris'; available: \\['Hexacopter', 'Iris'\\]"):
        qj.ROBOTS["iris"]
    engine = qj.RigidEngine(qj.Scene())
    model = engine.build(qj.IRIS)
    worlds = mc.sample(jax.random.PRNGKey(0), 2, qj.IRIS, qj.State.create([0.0, 0.0, 1.0]), mc.Sweep())
    with pytest.raises(ValueError, match="record_paths=200 records nothing without record_every"):
        mc.run(engine, model, (qj.NonlinearController(),), worlds, 10, record_paths=200, progress=False)
