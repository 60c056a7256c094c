"""Command line: ``quadjax fly`` and ``quadjax tune``.

    quadjax fly --trajectory relay_90deg --gains Ki=0.5,Kr=2 \\
                --results results/run.npz --plot results/run.png
    quadjax tune --trajectory relay_90deg --trajectory ellipse \\
                 --samples 16 --iterations 50 --out results/gains.json
    quadjax fly --trajectory ellipse --gains-file results/gains.json

``--trajectory`` takes a CSV path or a built-in trajectory's name (``quadjax fly --help`` lists
them). A scalar gain sets all three axes; ``Kp=10/10/12`` sets them one by one.

Every argument is checked before JAX is imported (this module imports the standard library,
numpy and quadjax's JAX-free modules only; the commands import the rest when they run): a bad
input is one line ``quadjax <command>: error: ...`` and exit status 2, within a fraction of a
second. Output files (``--results``, ``--plot``, ``--out``) are checked first too: an existing
file is refused unless ``--overwrite``, a directory is refused, ``.npz`` / ``.png`` is appended
to a name without it, and the files are written atomically (:mod:`quadjax.files`).

``quadjax fly`` records every step in memory, so it flies at most :data:`MAX_FLY_STEPS` steps.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

from quadjax import data, files, gain_io
from quadjax.constants import DEFAULT_GAINS, DT, LANDING_HEIGHT

#: The most physics steps ``quadjax fly`` flies (it keeps every step's state and statistics).
MAX_FLY_STEPS = 5_000_000
#: Bytes recorded per step in single precision (state, statistics, rotor speeds), for the estimate
#: in ``--duration``'s error; double precision records twice as much.
RECORDED_BYTES_PER_STEP = 180
#: The vehicles ``--vehicle`` names (:data:`quadjax.ROBOTS`), with their rotor counts (for
#: ``--rotor-out``, checked before JAX is imported; a test checks them against the vehicles).
ROTORS = {"Iris": 4, "Hexacopter": 6}
VEHICLES = tuple(ROTORS)
#: The highest ``--dryden`` altitude, m: the low-altitude model's range (1000 ft,
#: :data:`quadjax.wind.MAX_ALTITUDE`).
DRYDEN_MAX_ALTITUDE = 304.8
#: The largest ``--seed``: a PRNG key holds 32 bits of it (``jax.random.PRNGKey``), so larger
#: seeds would repeat smaller ones.
MAX_SEED = 2**32 - 1


def parse_gains(text: str | None, *, positive: bool = False) -> dict:
    """``"Kp=10,Ki=0.5,Kr=2/2/3"`` -> ``{"Kp": 10.0, "Ki": 0.5, "Kr": [2.0, 2.0, 3.0]}``
    (:func:`quadjax.gain_io.parse_gains`: every value finite and >= 0, or > 0 with ``positive``)."""
    return gain_io.parse_gains(text, positive=positive)


class _InputError(Exception):
    """A rejected command line: ``main`` prints ``prog: error: message`` and returns 2."""

    def __init__(self, prog: str, message: str):
        super().__init__(message)
        self.prog = prog


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (no usage block) that ``main`` turns into exit status 2."""

    def error(self, message: str):  # noqa: D401  (argparse's hook)
        raise _InputError(self.prog, message)


# ------------------------------------------------------------------------------ argument types
def _number(what: str, *, integer: bool = False, minimum: float | None = None, above: float | None = None,
            below: float | None = None, maximum: float | None = None):
    """An argparse ``type``: a finite number (``integer``: an int) within the bounds."""
    bounds = [f">= {minimum:g}" if minimum is not None else "", f"> {above:g}" if above is not None else "",
              f"< {below:g}" if below is not None else "", f"<= {maximum:d}" if maximum is not None else ""]
    expected = f"{'an integer' if integer else 'a finite number'}{' ' if any(bounds) else ''}" \
               f"{' and '.join(b for b in bounds if b)}{f' ({what})' if what else ''}"

    def convert(text: str):
        try:
            value = int(text) if integer else float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {expected}; got {text!r}") from None
        if not math.isfinite(value) or (minimum is not None and value < minimum) \
                or (above is not None and value <= above) or (below is not None and value >= below) \
                or (maximum is not None and value > maximum):
            raise argparse.ArgumentTypeError(f"expected {expected}; got {text!r}")
        return value

    convert.__name__ = "integer" if integer else "number"
    return convert


def _coordinate(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected three finite numbers X Y Z (ENU, m); got {text!r}")
    return value


def _gains_text(positive: bool):
    def convert(text: str) -> dict:
        try:
            return gain_io.parse_gains(text, positive=positive)
        except ValueError as e:
            raise argparse.ArgumentTypeError(str(e)) from None

    convert.__name__ = "gains"
    return convert


def _statistic(text: str) -> str:
    q = math.nan
    if text.startswith("p"):
        try:
            q = float(text[1:])
        except ValueError:
            pass
    if text not in ("mean", "max") and not 0 <= q <= 100:
        raise argparse.ArgumentTypeError(f"expected 'mean', 'max' or 'pNN' with 0 <= NN <= 100 (e.g. p95); got {text!r}")
    return text


# ------------------------------------------------------------------------------------ checks
def _read_trajectory(parser: argparse.ArgumentParser, text: str):
    """The trajectory's path and (N, 15) rows in increasing time, read and checked without JAX."""
    from quadjax.trajectory_csv import read_rows

    try:
        path = data.resolve_trajectory(text)
        return path, read_rows(path)
    except (OSError, ValueError) as e:
        parser.error(f"argument --trajectory: {e}")


def _output(parser: argparse.ArgumentParser, option: str, path: str | None, overwrite: bool, *,
            suffix: str | None = None, figure: bool = False) -> str | None:
    """The file an output option will write (suffix appended), refused now if it cannot be written."""
    if path is None:
        return None
    try:
        if figure:
            return files.figure_path(path, overwrite=overwrite, what=option, overwrite_hint="--overwrite")
        return files.output_path(path, suffix=suffix, overwrite=overwrite, what=option, overwrite_hint="--overwrite")
    except (OSError, ValueError) as e:
        parser.error(str(e))


def _gains_file(parser: argparse.ArgumentParser, path: str | None, *, positive: bool = False) -> dict:
    if path is None:
        return {}
    try:
        return gain_io.read_gains_file(path, positive=positive)
    except (OSError, ValueError) as e:
        parser.error(f"argument --gains-file: {e}")


def _controller_options(parser: argparse.ArgumentParser, args: argparse.Namespace) -> dict:
    """The gains file's controller options, with ``--feedforward-floor`` over them."""
    options = {}
    if args.gains_file is not None:
        try:
            options = gain_io.read_controller_options(args.gains_file)
        except (OSError, ValueError) as e:
            parser.error(f"argument --gains-file: {e}")
    if args.feedforward_floor is not None:
        options["feedforward_floor"] = args.feedforward_floor
    return options


def _check_fly(parser: argparse.ArgumentParser, args: argparse.Namespace) -> dict:
    """Everything ``fly`` needs, checked; refuses (exit 2) before any JAX import."""
    checked: dict = {"gains": {**_gains_file(parser, args.gains_file), **(args.gains or {})},  # --gains wins
                     "controller": _controller_options(parser, args)}
    rows = None
    if args.trajectory is not None:
        checked["trajectory"], rows = _read_trajectory(parser, args.trajectory)
    if args.duration is not None:
        duration, origin = args.duration, f"--duration {args.duration:g}"
    elif rows is not None:
        duration, origin = float(rows[-1, 0]) + 1.0, f"the trajectory's duration + 1 s ({float(rows[-1, 0]) + 1.0:g} s)"
    else:
        duration, origin = 10.0, "the default duration (10 s)"
    steps = round(duration / args.dt)
    if steps < 1:
        parser.error(f"{origin} is shorter than one physics step (--dt {args.dt:g} s)")
    if steps > MAX_FLY_STEPS:
        gigabytes = steps * RECORDED_BYTES_PER_STEP * (2 if args.float64 else 1) / 1e9
        parser.error(f"{origin} is {steps:,} steps of {args.dt:g} s (about {gigabytes:,.3g} GB recorded in memory); "
                     f"quadjax fly flies at most {MAX_FLY_STEPS:,} steps ({MAX_FLY_STEPS * args.dt:g} s at this --dt)")
    checked["duration"] = duration
    if args.start is not None:
        start, where = list(args.start), "--start"
    elif rows is not None:
        start, where = [float(x) for x in rows[0, 1:4]], "the trajectory's first point (the default --start)"
    else:
        start, where = None, ""  # the built-in curve starts in the air
    if start is not None and not args.no_ground and start[2] < LANDING_HEIGHT - 1e-9:
        parser.error(f"{where} {' '.join(f'{x:g}' for x in start)} is below the ground: the vehicle stands "
                     f"with its origin at z = {LANDING_HEIGHT:g} m, so z must be >= {LANDING_HEIGHT:g} "
                     "(or pass --no-ground)")
    checked["start"] = start
    if args.gusts is not None and args.dryden is not None:
        parser.error("--gusts (Gauss-Markov gusts) and --dryden (Dryden turbulence) are two gust models; give one")
    if args.dryden is not None and args.dryden[1] > DRYDEN_MAX_ALTITUDE:
        parser.error(f"argument --dryden: ALTITUDE {args.dryden[1]:g} m is above the low-altitude model's range "
                     f"(<= {DRYDEN_MAX_ALTITUDE:g} m, 1000 ft)")
    if args.seed is not None and args.gusts is None and args.dryden is None:
        parser.error("--seed seeds the noise of --gusts or --dryden; give one of them")
    checked["rotor_out"] = None
    if args.rotor_out is not None:
        rotor, when = args.rotor_out
        n = ROTORS[args.vehicle]
        try:
            index = int(rotor)
        except ValueError:
            index = -1
        if not 0 <= index < n:
            parser.error(f"argument --rotor-out: ROTOR must be a rotor of the {args.vehicle}, 0 to {n - 1}; "
                         f"got {rotor!r}")
        try:
            seconds = _number("seconds", minimum=0.0)(when)
        except argparse.ArgumentTypeError as e:
            parser.error(f"argument --rotor-out: TIME: {e}")
        if seconds >= duration:
            parser.error(f"argument --rotor-out: TIME {seconds:g} s is not within the flight ({origin})")
        checked["rotor_out"] = (index, seconds)
        if args.detection_delay and not args.fault_tolerant:
            parser.error("--detection-delay is when the ESC telemetry reports the failure to the controller; only "
                         "--fault-tolerant reads it")
    elif args.detection_delay or args.fault_tolerant:
        parser.error(f"{'--detection-delay' if args.detection_delay else '--fault-tolerant'} is about a rotor "
                     "failure; give --rotor-out")
    checked["results"] = _output(parser, "--results", args.results, args.overwrite, suffix=".npz")
    checked["plot"] = _output(parser, "--plot", args.plot, args.overwrite, figure=True)
    if checked["plot"] is not None and checked["plot"] == checked["results"]:
        parser.error(f"--results and --plot name the same file {checked['plot']!r}")
    checked["video"] = None
    if args.video is not None:
        if os.path.splitext(args.video)[1].lower() not in files.VIDEO_FORMATS:
            parser.error(f"argument --video: expected a .mp4 or .gif path; got {args.video!r}")
        checked["video"] = _output(parser, "--video", args.video, args.overwrite)
        if checked["video"] in (checked["plot"], checked["results"]):
            parser.error(f"--video names the same file as --results or --plot: {checked['video']!r}")
    return checked


def _check_tune(parser: argparse.ArgumentParser, args: argparse.Namespace) -> dict:
    """Everything ``tune`` needs, checked; refuses (exit 2) before any JAX import."""
    checked: dict = {"trajectories": [_read_trajectory(parser, t)[0] for t in args.trajectory]}
    checked["out"] = _output(parser, "--out", args.out, args.overwrite)
    if not args.optimizer.isidentifier() or args.optimizer.startswith("_"):
        parser.error(f"argument --optimizer: expected an optax optimiser's name (e.g. adam); got {args.optimizer!r}")
    if args.kernel == "on" and args.engine != "rigid":
        parser.error(f"--kernel on: the Pallas kernel flies the rigid engine only; got --engine {args.engine}")
    if args.kernel == "off" and args.backward == "kernel":
        parser.error("--backward kernel is the Pallas kernel's reverse pass; --kernel off never flies the kernel")
    return checked


# ---------------------------------------------------------------------------------- commands
def _health_text(health, dt: float) -> str:
    """One line: "ok", or each event of :class:`quadjax.health.Health` with its first time."""
    from quadjax.health import EVENTS

    events = [(name, int(getattr(health, name))) for name in EVENTS]
    seen = [f"{name.replace('_', '-')} at {step * dt:.2f} s" for name, step in events if step >= 0]
    return "; ".join(seen) if seen else "ok"


def _disturbances(qj, args: argparse.Namespace, checked: dict, vehicle) -> tuple:
    """``(wind, faults)`` of ``fly``'s ``--wind`` / ``--gusts`` / ``--dryden`` / ``--seed`` and
    ``--rotor-out`` (None where not given)."""
    import jax

    wind = None
    mean = tuple(args.wind) if args.wind is not None else (0.0, 0.0, 0.0)
    key = jax.random.PRNGKey(args.seed or 0)
    if args.dryden is not None:
        wind = qj.wind.Wind.dryden(mean, w20=args.dryden[0], altitude=args.dryden[1], key=key)
    elif args.wind is not None or args.gusts is not None:
        wind = qj.wind.Wind.create(mean, gust_std=args.gusts or 0.0, key=key)
    faults = None
    if checked["rotor_out"] is not None:
        faults = qj.faults.Faults.rotor_out(vehicle, *checked["rotor_out"], detection_delay=args.detection_delay)
    return wind, faults


def _wind_text(args: argparse.Namespace) -> str:
    parts = [f"mean {' '.join(f'{x:g}' for x in (args.wind or (0.0, 0.0, 0.0)))} m/s (ENU)"]
    if args.gusts is not None:
        parts.append(f"Gauss-Markov gusts {args.gusts:g} m/s")
    if args.dryden is not None:
        parts.append(f"Dryden W20 {args.dryden[0]:g} m/s at {args.dryden[1]:g} m")
    if args.gusts is not None or args.dryden is not None:
        parts.append(f"seed {args.seed or 0}")
    return ", ".join(parts)


def _fly(args: argparse.Namespace, checked: dict) -> int:
    if checked["video"] and not os.environ.get("DISPLAY"):
        os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering; read when mujoco is imported
    if not args.xla_defaults:
        from quadjax.compile_options import fast_cpu_compile

        fast_cpu_compile()  # a short flight on the CPU is mostly compile time (docs/cold_start.md)
    import jax

    if args.float64:
        jax.config.update("jax_enable_x64", True)
    import numpy as np

    import quadjax as qj

    vehicle = qj.ROBOTS[args.vehicle]
    trajectory = qj.load_csv(checked["trajectory"]) if args.trajectory else None
    start = checked["start"]
    if start is None:
        start = [float(x) for x in np.asarray(qj.trajectories.gaussian(np.float32(-5.0)).p)]
    duration = checked["duration"]
    ctrl = qj.NonlinearController(trajectory=trajectory, results_file=checked["results"],
                                  sampling=args.sampling, fault_tolerant=args.fault_tolerant, **checked["gains"],
                                  **checked["controller"])
    config = qj.MultirotorConfig(backends=[ctrl], scene=qj.Scene(ground=not args.no_ground), dt=args.dt)
    t0 = time.perf_counter()
    drone = qj.Multirotor("/World/quadrotor", vehicle, 0, start, [0.0, 0.0, 0.0, 1.0], config)
    wind, faults = _disturbances(qj, args, checked, vehicle)
    _, result = drone.run(drone.start(wind=wind, faults=faults), duration=duration)
    jax.block_until_ready(result)
    wall = time.perf_counter() - t0
    stats = qj.sim.statistics_dict(result.statistics[0])
    err = np.linalg.norm(stats["ep"], axis=1)
    summary = {
        "trajectory": args.trajectory or "built-in",
        "vehicle": args.vehicle,
        "steps": int(err.shape[0]),
        "duration_s": duration,
        "rms_position_error_m": float(np.sqrt(np.mean(err**2))),
        "max_position_error_m": float(np.max(err)),
        "final_position_error_m": float(err[-1]),
        "diverged": bool(result.diverged),
        "health": _health_text(result.health, args.dt),
        "wall_time_s": wall,
    }
    if wind is not None:
        summary["wind"] = _wind_text(args)
    if faults is not None:
        rotor, when = checked["rotor_out"]
        summary["fault"] = (f"rotor {rotor} out at {when:g} s, reported {args.detection_delay:g} s later"
                            f"{', fault-tolerant controller' if args.fault_tolerant else ''}")
    for path in drone.stop(result, overwrite=args.overwrite):
        summary["results"] = path
    if checked["plot"]:
        from quadjax.plotting import plot_statistics

        summary["plot"] = plot_statistics(stats, checked["plot"], title=summary["trajectory"],
                                          overwrite=args.overwrite)
    if checked["video"]:
        from quadjax import video

        frames = video.render(result.states, vehicle, dt=args.dt, reference=trajectory, camera=args.video_camera,
                              ground=not args.no_ground)
        summary["video"] = video.save(frames, checked["video"], fps=30.0, overwrite=args.overwrite)
    _print_summary(summary, args.json)
    return 1 if summary["diverged"] else 0


def _tune(args: argparse.Namespace, checked: dict) -> int:
    import jax

    if args.float64:
        jax.config.update("jax_enable_x64", True)
    import quadjax as qj
    from quadjax import montecarlo as mc
    from quadjax import tune as qt

    gains = qt.as_gains(args.gains or None)
    sweep = mc.Sweep(mass=mc.Uniform(1 - args.mass_range, 1 + args.mass_range),
                     drag=mc.Uniform(max(0.0, 1 - args.drag_range), 1 + args.drag_range),
                     position=mc.Normal(0.0, args.start_offset))
    weights = qt.LossWeights(attitude=args.attitude_weight, effort=args.effort_weight, tail=args.tail,
                             saturation=args.saturation, saturation_threshold=args.saturation_threshold)
    result = qt.tune(
        checked["trajectories"], gains=gains, key=jax.random.PRNGKey(args.seed), samples=args.samples,
        sweep=sweep, engine=args.engine, scene=qj.Scene(ground=not args.no_ground), vehicle=qj.ROBOTS[args.vehicle],
        dt=args.dt, settle=args.settle, weights=weights, share=args.share, optimizer=args.optimizer,
        learning_rate=args.learning_rate, iterations=args.iterations, patience=args.patience,
        min_delta=args.min_delta, validation=args.validation_samples or None,
        validation_statistic=args.validation_statistic, progress=not args.no_progress,
        feedforward_floor=args.feedforward_floor, kernel={"auto": "auto", "on": True, "off": False}[args.kernel],
        backward=args.backward,
    )
    last = result.info[result.best_iteration]
    summary = {
        "out": checked["out"],
        "initial_loss": result.initial_loss,
        "tuned_loss": result.best_loss,
        "initial_rms_position_error_m": result.info[0]["position"],
        "tuned_rms_position_error_m": last["position"],
        "iterations": len(result.loss_history) - 1,
        "best_iteration": result.best_iteration,
        "stopped_early": result.stopped_early,
        "validation_loss": (None if result.validation_history is None
                            else float(result.validation_history[result.best_iteration])),
        "diverged_worlds": last["diverged"],
        "wall_time_s": result.wall_time_s,
        "gains": qt.gains_string(result.gains, digits=4),
    }
    result.save(
        checked["out"], overwrite=args.overwrite, trajectories=[str(t) for t in args.trajectory],
        samples=args.samples, seed=args.seed, engine=args.engine, vehicle=args.vehicle, dt=args.dt,
        settle_s=args.settle, optimizer=args.optimizer, learning_rate=args.learning_rate, share=args.share,
        validation_samples=args.validation_samples, validation_statistic=args.validation_statistic,
        kernel=args.kernel, backward=args.backward,
        sweep={"mass_scale": [1 - args.mass_range, 1 + args.mass_range],
               "drag_scale": [max(0.0, 1 - args.drag_range), 1 + args.drag_range],
               "start_offset_std_m": args.start_offset},
        weights={"position": weights.position, "attitude": weights.attitude, "effort": weights.effort,
                 "diverged": weights.diverged, "tail": weights.tail, "saturation": weights.saturation,
                 "saturation_threshold": weights.saturation_threshold,
                 "saturation_sharpness": weights.saturation_sharpness},
        info=[{k: v for k, v in e.items() if k != "gains"} for e in result.info],
        wall_time_s=result.wall_time_s,
    )
    _print_summary(summary, args.json)
    return 0


# ------------------------------------------------------------------------------------ parser
class _Formatter(argparse.HelpFormatter):
    """Every option's default after its help (an unset option's help says what happens instead;
    a flag's default is off)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        if default is not None and default is not False and default is not argparse.SUPPRESS \
                and "%(default)" not in text:
            text += " (default: %(default)s)"
        return text


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("quadjax")
    except PackageNotFoundError:  # a source checkout that was never installed
        return "unknown (not installed)"


def build_parser() -> argparse.ArgumentParser:
    names = ", ".join(data.trajectory_names())
    parser = _Parser(prog="quadjax", description="Batched, differentiable multirotor simulation.",
                     formatter_class=_Formatter)
    parser.add_argument("--version", action="version", version=f"quadjax {_version()}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="{fly,tune}")
    fly = sub.add_parser("fly", help="fly one vehicle along a trajectory with the geometric controller",
                         description="Fly one vehicle along a trajectory with the geometric controller and "
                                     "print a summary (exit status 1 if the flight diverged).",
                         formatter_class=_Formatter)
    fly.add_argument("--trajectory", help=f"Pegasus-format CSV (15 columns) or a built-in trajectory: {names}; "
                                          "none: the seed's built-in Gaussian curve")
    fly.add_argument("--start", nargs=3, type=_coordinate, metavar=("X", "Y", "Z"),
                     help="spawn position, ENU metres; z >= the standing height "
                          f"{LANDING_HEIGHT:g} m with the ground (none: the trajectory's first point)")
    fly.add_argument("--duration", type=_number("seconds", above=0.0),
                     help=f"seconds to fly, at most {MAX_FLY_STEPS:,} steps (none: trajectory length + 1 s, "
                          "or 10 s on the built-in curve)")
    fly.add_argument("--gains", type=_gains_text(positive=False),
                     help="e.g. Kp=10,Ki=0.5,Kr=2 (scalar: all axes; x/y/z: per axis); each finite and >= 0; "
                          f"unset gains keep the defaults {','.join(f'{k}={v:g}' for k, v in DEFAULT_GAINS.items())}")
    fly.add_argument("--gains-file", help="gains JSON written by 'quadjax tune' (--gains overrides entries; its "
                                          "controller options apply too)")
    fly.add_argument("--feedforward-floor", type=_number("a fraction of the hover thrust", minimum=0.0),
                     help="fade the jerk feed-forward where the thrust is below this fraction of hover thrust "
                          "(none: the --gains-file's value, else 0, the tutorial's law; docs/tuning.md)")
    fly.add_argument("--wind", nargs=3, type=_number("m/s"), metavar=("E", "N", "U"),
                     help="mean wind, m/s, world frame (ENU) (none: calm unless --gusts or --dryden)")
    fly.add_argument("--gusts", type=_number("m/s", minimum=0.0), metavar="STD",
                     help="Gauss-Markov gusts about the mean wind: this standard deviation per axis, m/s "
                          "(time constant 2 s; quadjax.wind.Wind.create)")
    fly.add_argument("--dryden", nargs=2, type=_number("m/s, m", minimum=0.0), metavar=("W20", "ALTITUDE"),
                     help="Dryden turbulence (MIL-F-8785C, low altitude) about the mean wind: W20 the wind speed at "
                          f"6.1 m (20 ft), m/s, at ALTITUDE m above ground (<= {DRYDEN_MAX_ALTITUDE:g}; below "
                          "3.05 m the model's 3.05 m; quadjax.wind.Wind.dryden)")
    fly.add_argument("--seed", type=_number("", integer=True, minimum=0, maximum=MAX_SEED),
                     help="PRNG seed of the gusts' or the turbulence's noise (none: 0)")
    fly.add_argument("--rotor-out", nargs=2, metavar=("ROTOR", "TIME"),
                     help="rotor ROTOR (0-based) fails, thrust and drag moment 0, from TIME s on "
                          "(quadjax.faults.Faults.rotor_out; docs/faults.md)")
    fly.add_argument("--detection-delay", type=_number("seconds", minimum=0.0), default=0.0,
                     help="with --rotor-out: seconds until the ESC telemetry reports the failed rotor")
    fly.add_argument("--fault-tolerant", action="store_true",  # with --rotor-out
                     help="the controller reads the ESC telemetry and flies on the rotors left (rotor-out "
                          "allocation, heading given up; NonlinearController(fault_tolerant=True))")
    fly.add_argument("--results", help="write the statistics npz here (.npz appended if missing)")
    fly.add_argument("--plot", help="write a plot here (format by extension; .png appended if none)")
    fly.add_argument("--video", help="write a video of the flight here (.mp4 or .gif; MuJoCo's renderer, headless "
                                     "through EGL without a display)")
    fly.add_argument("--video-camera", default="chase", choices=["chase", "fixed"],
                     help="follow the vehicle, or show the whole flight from one place")
    fly.add_argument("--overwrite", action="store_true", help="replace existing --results / --plot / --video files")
    fly.add_argument("--vehicle", default="Iris", choices=VEHICLES, help="airframe")
    fly.add_argument("--dt", type=_number("seconds", above=0.0, below=1.0), default=DT, help="physics step, s")
    fly.add_argument("--sampling", default="row", choices=["row", "linear"],
                     help="trajectory sampling: the seed's row rule or linear interpolation")
    fly.add_argument("--no-ground", action="store_true", help="no ground plane (free flight only)")
    fly.add_argument("--float64", action="store_true", help="run in double precision")
    fly.add_argument("--json", action="store_true", help="print the summary as JSON")
    fly.add_argument("--xla-defaults", action="store_true",
                     help="XLA's default CPU compile options (slower compile, faster long flights) "
                          "instead of quadjax.fast_cpu_compile()")
    fly.set_defaults(func=_fly, check=_check_fly)

    tune = sub.add_parser("tune", help="tune the controller's gains by gradient descent (optax) and write them as JSON",
                          description="Tune the geometric controller's gains over trajectories and Monte Carlo "
                                      "samples (mass, drag, start offset); writes the gains and loss history as JSON.",
                          formatter_class=_Formatter)
    tune.add_argument("--trajectory", action="append", required=True,
                      help=f"Pegasus-format CSV or built-in trajectory ({names}) to tune on; repeat for several")
    tune.add_argument("--out", required=True, help="write the tuned gains (JSON) here")
    tune.add_argument("--overwrite", action="store_true", help="replace an existing --out file")
    tune.add_argument("--gains", type=_gains_text(positive=True),
                      help="start from these gains, each finite and > 0 (none: the tutorial's "
                           "Kp=10,Kd=8.5,Ki=0.5,Kr=2,Kw=0.5)")
    tune.add_argument("--samples", type=_number("", integer=True, minimum=1), default=16,
                      help="Monte Carlo samples per trajectory")
    tune.add_argument("--iterations", type=_number("", integer=True, minimum=0), default=50,
                      help="maximum optimiser iterations")
    tune.add_argument("--engine", default="rigid", choices=["rigid", "mjx"], help="physics engine")
    tune.add_argument("--optimizer", default="adam", help="optax optimiser name")
    tune.add_argument("--share", default="xy", choices=["xy", "none", "all"],
                      help="axes sharing one gain: xy (x = y, roll = pitch), none (15 gains), all (5)")
    tune.add_argument("--learning-rate", type=_number("", above=0.0), default=0.05, help="in log-gain units")
    tune.add_argument("--patience", type=_number("", integer=True, minimum=1), default=10,
                      help="early stopping patience, iterations")
    tune.add_argument("--min-delta", type=_number("", minimum=0.0), default=1e-4,
                      help="smallest loss improvement that counts")
    tune.add_argument("--seed", type=_number("", integer=True, minimum=0, maximum=MAX_SEED), default=0,
                      help="PRNG seed of the Monte Carlo samples")
    tune.add_argument("--validation-samples", type=_number("", integer=True, minimum=0), default=0,
                      help="validation samples per trajectory; early stopping and the result then use the "
                           "validation loss (0: the training loss)")
    tune.add_argument("--validation-statistic", type=_statistic, default="mean",
                      help="reduction of the validation losses over samples: mean, max or pNN, e.g. p95")
    tune.add_argument("--tail", type=_number("", minimum=0.0), default=0.0,
                      help="weight of the tail term: per trajectory the mean of its worst quarter of samples' "
                           "losses, added to the mean (docs/tuning.md)")
    tune.add_argument("--saturation", type=_number("", minimum=0.0), default=0.0,
                      help="weight of the saturation-margin term: per world the mean over steps of a smooth "
                           "max(0, log(demand / threshold)), demand the largest omega_i^2 / omega_max^2 the "
                           "allocation was asked for before saturation (docs/tuning.md)")
    tune.add_argument("--saturation-threshold", type=_number("a fraction of omega_max^2", above=0.0), default=0.9,
                      help="demand above which the saturation-margin term grows")
    tune.add_argument("--feedforward-floor", type=_number("a fraction of the hover thrust", minimum=0.0),
                      default=0.0, help="the controller's feedforward_floor to tune for (docs/tuning.md's "
                                        "recipe: 0.5); written into --out, which 'quadjax fly --gains-file' applies")
    tune.add_argument("--mass-range", type=_number("a fraction of the mass", minimum=0.0, below=1.0), default=0.2,
                      help="mass scale uniform in 1 +- this")
    tune.add_argument("--drag-range", type=_number("", minimum=0.0), default=0.5, help="drag scale uniform in 1 +- this")
    tune.add_argument("--start-offset", type=_number("m", minimum=0.0), default=0.1,
                      help="std of the start position offset, m")
    tune.add_argument("--settle", type=_number("s", minimum=0.0), default=1.0,
                      help="seconds after each trajectory's end that count")
    tune.add_argument("--attitude-weight", type=_number("", minimum=0.0), default=0.1,
                      help="loss weight of the RMS attitude error")
    tune.add_argument("--effort-weight", type=_number("", minimum=0.0), default=0.1,
                      help="loss weight of the RMS control effort")
    tune.add_argument("--vehicle", default="Iris", choices=VEHICLES, help="airframe")
    tune.add_argument("--dt", type=_number("seconds", above=0.0, below=1.0), default=DT, help="physics step, s")
    tune.add_argument("--no-ground", action="store_true", help="no ground plane (free flight only)")
    tune.add_argument("--float64", action="store_true", help="run in double precision")
    tune.add_argument("--kernel", default="auto", choices=["auto", "on", "off"],
                      help="fly the worlds in the Pallas kernel: auto (on a GPU from 4,096 worlds per trajectory "
                           "duration; the gradient with --backward kernel only), on (on a CPU: Pallas' interpreter, "
                           "slow), off (docs/tuning.md, 'Tuning through the kernel')")
    tune.add_argument("--backward", default="xla", choices=["xla", "kernel"],
                      help="the kernel's reverse pass: the XLA loop's VJP, or the backward Pallas kernel")
    tune.add_argument("--no-progress", action="store_true", help="no progress bar")
    tune.add_argument("--json", action="store_true", help="print the summary as JSON")
    tune.set_defaults(func=_tune, check=_check_tune)
    parser.commands = {"fly": fly, "tune": tune}
    return parser


def _print_summary(summary: dict, as_json: bool) -> None:
    """Print a command's summary as JSON or as an aligned ``key  value`` table."""
    if as_json:
        import json

        print(json.dumps(summary, indent=2))
        return
    width = max(len(k) for k in summary)
    for k, v in summary.items():
        print(f"{k:<{width}}  {v:.4f}" if isinstance(v, float) else f"{k:<{width}}  {v}")


def main(argv: list[str] | None = None) -> int:
    """Run ``quadjax`` with ``argv`` (default: the process' arguments); returns the exit status:
    0 done, 1 the flight diverged, 2 bad input (one line on stderr), 130 interrupted."""
    parser = build_parser()
    prog = parser.prog
    try:
        args = parser.parse_args(argv)
        prog = f"{parser.prog} {args.command}"
        checked = args.check(parser.commands[args.command], args)
        return args.func(args, checked)
    except _InputError as e:
        print(f"{e.prog}: error: {e}", file=sys.stderr)
        return 2
    except (ValueError, OSError) as e:  # bad input found while running: one clear line, no traceback
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
