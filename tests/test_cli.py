"""The command line refuses bad input before JAX is imported; files are never lost; built-in data.

No flight and no JAX compilation here: every rejected input is refused before JAX is imported
(checked in a child interpreter that never imports it), so the whole module takes seconds.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from quadjax import cli, data, files, gain_io

from conftest import PROJECT_DIR

ELLIPSE = PROJECT_DIR / "quadjax" / "data" / "trajectories" / "ellipse.csv"

# Each rejected command line and a piece of its one-line message (option, value, expectation).
REJECTED = [
    (["fly", "--duration", "inf"], "argument --duration: expected a finite number > 0 (seconds); got 'inf'"),
    (["fly", "--duration", "nan"], "argument --duration: expected a finite number > 0 (seconds); got 'nan'"),
    (["fly", "--duration", "0"], "argument --duration: expected a finite number > 0 (seconds); got '0'"),
    (["fly", "--duration", "-3"], "got '-3'"),
    (["fly", "--duration", "1e7"], "--duration 1e+07 is 2,500,000,000 steps of 0.004 s (about 450 GB"),
    (["fly", "--duration", "0.001"], "--duration 0.001 is shorter than one physics step (--dt 0.004 s)"),
    (["fly", "--dt", "0"], "argument --dt: expected a finite number > 0 and < 1 (seconds); got '0'"),
    (["fly", "--gains", "Kp=-5"], "argument --gains: gain Kp = -5.0 is negative or not finite"),
    (["fly", "--gains", "Kp=nan"], "gain Kp = nan is negative or not finite"),
    (["fly", "--gains", "Kd=inf"], "gain Kd = inf is negative or not finite"),
    (["fly", "--gains", "Kp=abc"], "argument --gains: gain Kp has a non-numeric value 'abc'"),
    (["fly", "--gains", "Kq=1"], "argument --gains: unknown gain 'Kq'; the gains are Kp, Kd, Ki, Kr, Kw"),
    (["fly", "--gains", "Kp=1/2"], "gain Kp needs 1 value (all axes) or 3 values x/y/z; got '1/2'"),
    (["fly", "--gains-file", "{x_json}"], "argument --gains-file: {x_json}: gain Kp is 'x'; expected a number"),
    (["fly", "--gains-file", "{not_json}"], "argument --gains-file: {not_json}: not a JSON file"),
    (["fly", "--gains-file", "{tmp}/missing.json"], "argument --gains-file: gains file not found: {tmp}/missing.json"),
    (["fly", "--gains-file", "{floor_json}"], "argument --gains-file: {floor_json}: controller option "
                                              "feedforward_floor = -1; expected a finite number >= 0"),
    (["fly", "--gains-file", "{option_json}"], "argument --gains-file: {option_json}: unknown controller option(s) "
                                               "['bogus']; known: feedforward_floor"),
    (["fly", "--feedforward-floor", "-1"], "argument --feedforward-floor: expected a finite number >= 0 (a fraction "
                                           "of the hover thrust); got '-1'"),
    (["fly", "--start", "0", "0", "-5"], "--start 0 0 -5 is below the ground: the vehicle stands with its origin "
                                         "at z = 0.07 m, so z must be >= 0.07"),
    (["fly", "--start", "0", "nan", "1"], "argument --start: expected three finite numbers X Y Z (ENU, m); got 'nan'"),
    (["fly", "--start", "0", "0", "inf"], "argument --start: expected three finite numbers"),
    (["fly", "--trajectory", "{tmp}/missing.csv"], "argument --trajectory: trajectory file not found: "
                                                   "{tmp}/missing.csv (or give a built-in name: back_and_forth_fast"),
    (["fly", "--trajectory", "{tmp}/bad.csv"], "argument --trajectory: {tmp}/bad.csv, line 1: 3 columns, expected 15"),
    (["fly", "--trajectory", "{underground}"], "the trajectory's first point (the default --start) 0 0 -1 is below"),
    (["fly", "--vehicle", "Bogus"], "argument --vehicle: invalid choice: 'Bogus'"),
    (["fly", "--results", "{tmp}"], "--results '{tmp}' is a directory; expected a file path"),
    (["fly", "--results", "{tmp}/old"], "--results '{tmp}/old.npz' already exists; pass --overwrite to replace it"),
    (["fly", "--plot", "{tmp}/old.png"], "--plot '{tmp}/old.png' already exists; pass --overwrite"),
    (["fly", "--plot", "{tmp}/p.xyz"], "--plot '{tmp}/p.xyz' has the unknown image format 'xyz'"),
    (["fly", "--wind", "1", "inf", "0"], "argument --wind: expected a finite number (m/s); got 'inf'"),
    (["fly", "--gusts", "-1"], "argument --gusts: expected a finite number >= 0 (m/s); got '-1'"),
    (["fly", "--gusts", "1", "--dryden", "1", "5"], "--gusts (Gauss-Markov gusts) and --dryden (Dryden turbulence) "
                                                    "are two gust models; give one"),
    (["fly", "--dryden", "-1", "5"], "argument --dryden: expected a finite number >= 0 (m/s, m); got '-1'"),
    (["fly", "--dryden", "5", "400"], "argument --dryden: ALTITUDE 400 m is above the low-altitude model's range "
                                      "(<= 304.8 m, 1000 ft)"),
    (["fly", "--seed", "-2", "--gusts", "1"], "argument --seed: expected an integer >= 0 and <= 4294967295; got '-2'"),
    (["fly", "--seed", "4294967296", "--gusts", "1"], "argument --seed: expected an integer >= 0 and <= 4294967295"),
    (["fly", "--seed", "3"], "--seed seeds the noise of --gusts or --dryden; give one of them"),
    (["fly", "--rotor-out", "4", "1"], "argument --rotor-out: ROTOR must be a rotor of the Iris, 0 to 3; got '4'"),
    (["fly", "--vehicle", "Hexacopter", "--rotor-out", "x", "1"], "ROTOR must be a rotor of the Hexacopter, 0 to 5; "
                                                                  "got 'x'"),
    (["fly", "--rotor-out", "²", "1"], "argument --rotor-out: ROTOR must be a rotor of the Iris, 0 to 3; got '²'"),
    (["fly", "--rotor-out", "1", "nan"], "argument --rotor-out: TIME: expected a finite number >= 0 (seconds); "
                                         "got 'nan'"),
    (["fly", "--rotor-out", "1", "100"], "argument --rotor-out: TIME 100 s is not within the flight (the default "
                                         "duration (10 s))"),
    (["fly", "--rotor-out", "1", "1", "--detection-delay", "0.1"], "--detection-delay is when the ESC telemetry "
                                                                   "reports the failure to the controller; only "
                                                                   "--fault-tolerant reads it"),
    (["fly", "--detection-delay", "0.1"], "--detection-delay is about a rotor failure; give --rotor-out"),
    (["fly", "--fault-tolerant"], "--fault-tolerant is about a rotor failure; give --rotor-out"),
    (["tune", "--trajectory", "ellipse", "--out", "{tmp}/old.npz"], "--out '{tmp}/old.npz' already exists"),
    (["tune", "--trajectory", "ellipse", "--out", "{tmp}/g.json", "--gains", "Ki=0"], "gain Ki = 0.0 is not positive"),
    (["tune", "--trajectory", "ellipse", "--out", "{tmp}/g.json", "--samples", "0"],
     "argument --samples: expected an integer >= 1; got '0'"),
    (["tune", "--trajectory", "ellipse", "--out", "{tmp}/g.json", "--mass-range", "1"],
     "argument --mass-range: expected a finite number >= 0 and < 1 (a fraction of the mass); got '1'"),
    (["tune", "--trajectory", "ellipse", "--out", "{tmp}/g.json", "--validation-statistic", "p200"],
     "argument --validation-statistic: expected 'mean', 'max' or 'pNN' with 0 <= NN <= 100"),
    (["tune", "--trajectory", "nope", "--out", "{tmp}/g.json"], "argument --trajectory: trajectory file not found: nope"),
    (["tune", "--trajectory", "ellipse", "--out", "{tmp}/g.json", "--kernel", "on", "--engine", "mjx"],
     "--kernel on: the Pallas kernel flies the rigid engine only; got --engine mjx"),
    (["tune", "--trajectory", "ellipse", "--out", "{tmp}/g.json", "--kernel", "off", "--backward", "kernel"],
     "--backward kernel is the Pallas kernel's reverse pass; --kernel off never flies the kernel"),
    (["tune", "--trajectory", "ellipse", "--out", "{tmp}/g.json", "--seed", "4294967296"],
     "argument --seed: expected an integer >= 0 and <= 4294967295"),
]

CHILD = r"""
import contextlib, io, json, sys, time
from quadjax import cli
out = []
for argv in json.loads(sys.argv[1]):
    err = io.StringIO()
    t0 = time.perf_counter()
    with contextlib.redirect_stderr(err):
        rc = cli.main(argv)
    out.append({"rc": rc, "err": err.getvalue(), "s": time.perf_counter() - t0})
print(json.dumps({"results": out, "jax": any(m == "jax" or m.startswith("jax.") for m in sys.modules)}))
"""


@pytest.fixture(scope="module")
def bad_inputs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("cli")
    (tmp / "x.json").write_text('{"Kp": "x"}')
    (tmp / "not.json").write_text("Kp = 10\n")
    (tmp / "floor.json").write_text('{"gains": {"Kp": 10}, "controller": {"feedforward_floor": -1}}')
    (tmp / "option.json").write_text('{"gains": {"Kp": 10}, "controller": {"bogus": 1}}')
    (tmp / "bad.csv").write_text("0,1,2\n")
    (tmp / "old.npz").write_bytes(b"old")
    (tmp / "old.png").write_bytes(b"old")
    rows = np.loadtxt(ELLIPSE, delimiter=",")
    rows[:, 1:4] = [0.0, 0.0, -1.0]
    np.savetxt(tmp / "underground.csv", rows, delimiter=",")
    names = {"tmp": str(tmp), "x_json": str(tmp / "x.json"), "not_json": str(tmp / "not.json"),
             "floor_json": str(tmp / "floor.json"), "option_json": str(tmp / "option.json"),
             "underground": str(tmp / "underground.csv")}
    argvs = [[a.format(**names) for a in argv] for argv, _ in REJECTED]
    proc = subprocess.run([sys.executable, "-c", CHILD, json.dumps(argvs)], capture_output=True, text=True,
                          cwd=PROJECT_DIR, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return names, json.loads(proc.stdout.strip().splitlines()[-1]), tmp


@pytest.mark.parametrize("case", range(len(REJECTED)), ids=[" ".join(a) for a, _ in REJECTED])
def test_rejected_input_one_line_exit_2(bad_inputs, case):
    names, out, _ = bad_inputs
    argv, expected = REJECTED[case]
    result = out["results"][case]
    prog = f"quadjax {argv[0]}: error: "
    assert result["rc"] == 2, result
    assert result["err"].startswith(prog) and result["err"].count("\n") == 1, result["err"]
    assert expected.format(**names) in result["err"], result["err"]
    assert "Traceback" not in result["err"]


def test_rejected_before_jax_is_imported(bad_inputs):
    _, out, tmp = bad_inputs
    assert out["jax"] is False  # no rejected input imported JAX
    assert not (tmp / "g.json").exists()


def test_console_entry_point_exit_status_and_no_traceback(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "quadjax", "fly", "--duration", "inf"], capture_output=True,
                          text=True, cwd=PROJECT_DIR, timeout=60)
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr == "quadjax fly: error: argument --duration: expected a finite number > 0 (seconds); got 'inf'\n"
    proc = subprocess.run([sys.executable, "-m", "quadjax", "--version"], capture_output=True, text=True,
                          cwd=PROJECT_DIR, timeout=60)
    from importlib.metadata import version

    import quadjax

    assert proc.returncode == 0 and proc.stdout.strip() == f"quadjax {version('quadjax')}"
    assert version("quadjax") == quadjax.__version__


def test_every_option_has_help_and_shows_its_default():
    parser = cli.build_parser()
    for name, sub in parser.commands.items():
        text = sub.format_help()
        for action in sub._actions:
            if action.dest == "help":
                continue
            assert action.help, f"{name} {action.option_strings} has no help"
            if action.default not in (None, False):
                assert f"(default: {action.default})" in " ".join(text.split()), (name, action.option_strings)
    assert set(cli.VEHICLES) == set(__import__("quadjax").ROBOTS)


def test_gain_values_checked_and_named():
    assert cli.parse_gains("Kp=10, Ki=0.5,Kr=1/2/3") == {"Kp": 10.0, "Ki": 0.5, "Kr": [1.0, 2.0, 3.0]}
    assert cli.parse_gains("Kp=0") == {"Kp": 0.0}
    with pytest.raises(ValueError, match="gain Kp = 0.0 is not positive"):
        cli.parse_gains("Kp=0", positive=True)
    with pytest.raises(ValueError, match="given twice"):
        cli.parse_gains("Kp=1,Kp=2")
    with pytest.raises(ValueError, match=r"gain Kr is \[1, True, 3\]; expected a number or 3 numbers"):
        gain_io.check_gain("Kr", [1, True, 3])


def test_controller_names_the_gain_it_refuses():
    import quadjax as qj

    with pytest.raises(ValueError, match="gain Kp must be a number or 3 numbers .*got 'abc'"):
        qj.NonlinearController(Kp="abc")
    with pytest.raises(ValueError, match=r"gain Kd must be finite and >= 0 on every axis; got \[-1.0, -1.0, -1.0\]"):
        qj.NonlinearController(Kd=-1)
    with pytest.raises(ValueError, match=r"gain Kw must be finite and >= 0.*nan"):
        qj.NonlinearController(Kw=[1.0, float("nan"), 1.0])


# ----------------------------------------------------------------------------------- files
def test_write_atomic_refuses_overwrite_and_directories(tmp_path):
    path = files.write_atomic(tmp_path / "sub" / "a", lambda f: f.write(b"one"), suffix=".npz")
    assert path == str(tmp_path / "sub" / "a.npz") and Path(path).read_bytes() == b"one"
    with pytest.raises(FileExistsError, match=r"a\.npz' already exists; pass overwrite=True"):
        files.write_atomic(tmp_path / "sub" / "a.npz", lambda f: f.write(b"two"))
    files.write_atomic(path, lambda f: f.write(b"two"), overwrite=True)
    assert Path(path).read_bytes() == b"two"
    for directory in (tmp_path / "sub", f"{tmp_path}/new/"):
        with pytest.raises(IsADirectoryError, match="is a directory; expected a file path"):
            files.write_atomic(directory, lambda f: f.write(b"x"), suffix=".npz", overwrite=True)
    assert sorted(os.listdir(tmp_path)) == ["sub"] and os.listdir(tmp_path / "sub") == ["a.npz"]
    assert oct(os.stat(path).st_mode & 0o777) == oct(0o666 & ~files._UMASK)


def test_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    path = tmp_path / "gains.json"
    path.write_text("old")

    def fails(f):
        f.write("partial")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        files.write_atomic(path, fails, overwrite=True, binary=False)
    assert path.read_text() == "old" and os.listdir(tmp_path) == ["gains.json"]


def test_library_writers_refuse_existing_files(tmp_path):
    import quadjax as qj
    from quadjax import montecarlo as mc

    z = np.zeros((4, 3), np.float32)
    stats = qj.StepStatistics(time=np.arange(4.0), p=z, desired_p=z, ep=z, ev=z, er=z, ew=z)
    written = qj.save_statistics(tmp_path / "run", stats)
    assert written == str(tmp_path / "run.npz")
    with pytest.raises(FileExistsError, match="statistics file"):
        qj.save_statistics(tmp_path / "run.npz", stats)
    assert qj.save_statistics(written, stats, overwrite=True) == written
    with pytest.raises(IsADirectoryError):
        qj.save_statistics(tmp_path, stats)
    np.testing.assert_array_equal(qj.load_statistics(written)["time"], np.arange(4.0))

    res = mc.MonteCarloResult(outcome={"diverged": np.zeros(2, bool)}, summary={"worlds": 2})
    assert res.save(tmp_path / "mc") == str(tmp_path / "mc.npz")
    with pytest.raises(FileExistsError, match="Monte Carlo result file"):
        res.save(tmp_path / "mc.npz")

    rows = np.loadtxt(ELLIPSE, delimiter=",")[::-1]
    assert qj.save_csv(tmp_path / "t.csv", rows) == str(tmp_path / "t.csv")
    with pytest.raises(FileExistsError, match="trajectory file"):
        qj.save_csv(tmp_path / "t.csv", rows)


def test_save_figure_format_suffix_and_overwrite(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from quadjax.plotting import save_figure

    assert save_figure(plt.figure(figsize=(1, 1)), tmp_path / "p") == str(tmp_path / "p.png")
    assert (tmp_path / "p.png").read_bytes()[:4] == b"\x89PNG"
    with pytest.raises(FileExistsError, match="plot file"):
        save_figure(plt.figure(figsize=(1, 1)), tmp_path / "p.png")
    assert save_figure(plt.figure(figsize=(1, 1)), tmp_path / "p.svg").endswith("p.svg")
    assert b"<svg" in (tmp_path / "p.svg").read_bytes()[:400]
    with pytest.raises(ValueError, match="unknown image format 'xyz'"):
        save_figure(plt.figure(figsize=(1, 1)), tmp_path / "p.xyz")
    assert plt.get_fignums() == []


# ----------------------------------------------------------------------- built-in trajectories
def test_builtin_trajectories_by_name():
    import quadjax as qj

    names = data.trajectory_names()
    assert {"ellipse", "relay_90deg", "relay_90deg_mirrored", "back_and_forth_slow", "back_and_forth_fast"} <= set(names)
    assert qj.trajectories.builtin_names() == names
    assert Path(data.trajectory_path("ellipse")).samefile(ELLIPSE)
    by_name, by_path = qj.load_csv("ellipse"), qj.load_csv(ELLIPSE)
    np.testing.assert_array_equal(by_name.to_numpy(), by_path.to_numpy())
    np.testing.assert_array_equal(qj.trajectories.builtin("ellipse").to_numpy(), by_path.to_numpy())
    with pytest.raises(ValueError, match="unknown built-in trajectory 'elipse'; the built-in trajectories are"):
        data.trajectory_path("elipse")
    with pytest.raises(FileNotFoundError, match="trajectory file not found: elipse .or give a built-in name"):
        qj.load_csv("elipse")


def test_an_existing_file_comes_before_a_builtin_name(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    Path("ellipse").write_text("0,1,2\n")
    assert data.resolve_trajectory("ellipse") == "ellipse"


def test_builtin_trajectories_are_package_data():
    tomllib = pytest.importorskip("tomllib")
    config = tomllib.loads((PROJECT_DIR / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]
    package = PROJECT_DIR / "quadjax" / "data"
    shipped = {p for pattern in config["quadjax.data"] for p in package.glob(pattern)}
    assert {Path(data.trajectory_path(n)) for n in data.trajectory_names()} <= shipped
    assert "py.typed" in config["quadjax"] and (PROJECT_DIR / "quadjax" / "py.typed").is_file()
    assert not list((PROJECT_DIR / "trajectories").glob("*.csv"))  # one copy of each CSV


def test_gains_file_carries_the_controller_options(tmp_path):
    """A tuned gains file's controller options reach ``fly``; ``--feedforward-floor`` wins."""
    import argparse

    path = tmp_path / "g.json"
    path.write_text(json.dumps({"gains": {"Kp": [12, 12, 15]}, "controller": {"feedforward_floor": 0.5}}))
    assert gain_io.read_controller_options(path) == {"feedforward_floor": 0.5}
    (tmp_path / "plain.json").write_text('{"Kp": 12}')
    assert gain_io.read_controller_options(tmp_path / "plain.json") == {}
    parser = argparse.ArgumentParser()
    given = argparse.Namespace(gains_file=str(path), feedforward_floor=None)
    assert cli._controller_options(parser, given) == {"feedforward_floor": 0.5}
    given.feedforward_floor = 0.25
    assert cli._controller_options(parser, given) == {"feedforward_floor": 0.25}


def test_fly_builds_the_controller_with_the_floor(tmp_path, monkeypatch):
    """``quadjax fly`` hands the gains file's floor (or ``--feedforward-floor``) to the controller
    it flies (stopped there: no flight)."""
    import quadjax as qj

    path = tmp_path / "g.json"
    path.write_text(json.dumps({"gains": {"Kp": 12}, "controller": {"feedforward_floor": 0.5}}))
    seen = []

    def spy(**kwargs):
        seen.append(kwargs)
        raise ValueError("stop before the flight")

    monkeypatch.setattr(qj, "NonlinearController", spy)
    base = ["fly", "--trajectory", "ellipse", "--gains-file", str(path), "--xla-defaults"]
    assert cli.main(base) == 2 and cli.main(base + ["--feedforward-floor", "0.25"]) == 2
    assert [s["feedforward_floor"] for s in seen] == [0.5, 0.25] and seen[0]["Kp"] == 12.0


def test_cli_constants_are_the_librarys():
    """The rotor counts and the Dryden altitude limit the CLI checks before importing JAX are
    those of the vehicles and of quadjax.wind."""
    import quadjax as qj

    assert set(cli.ROTORS) <= set(qj.ROBOTS)
    for name, n in cli.ROTORS.items():
        assert len(qj.ROBOTS[name].rotor_directions) == n, name
    assert cli.DRYDEN_MAX_ALTITUDE == pytest.approx(qj.wind.MAX_ALTITUDE, abs=1e-9)


def test_tune_hands_the_kernel_choice_to_tune(tmp_path, monkeypatch):
    """``quadjax tune --kernel on|off|auto --backward ...`` reaches :func:`quadjax.tune.tune`
    (stopped there: no tuning)."""
    from quadjax import tune as qt

    seen = []

    def spy(*args, **kwargs):
        seen.append((kwargs["kernel"], kwargs["backward"]))
        raise ValueError("stop before tuning")

    monkeypatch.setattr(qt, "tune", spy)
    base = ["tune", "--trajectory", "ellipse", "--out", str(tmp_path / "g.json"), "--no-progress"]
    assert cli.main(base) == 2
    assert cli.main(base + ["--kernel", "on", "--backward", "kernel"]) == 2
    assert cli.main(base + ["--kernel", "off"]) == 2
    assert seen == [("auto", "xla"), (True, "kernel"), (False, "xla")]
