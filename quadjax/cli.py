"""Command line: ``quadjax fly`` and ``quadjax tune``.

    quadjax fly --trajectory trajectories/relay_90deg.csv --gains Ki=0.5,Kr=2 \\
                --results results/run.npz --plot results/run.png
    quadjax tune --trajectory trajectories/relay_90deg.csv --trajectory trajectories/ellipse.csv \\
                 --samples 16 --iterations 50 --out results/gains.json
    quadjax fly --trajectory trajectories/ellipse.csv --gains-file results/gains.json

A scalar gain sets all three axes; ``Kp=10/10/12`` sets them one by one.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from quadjax.constants import DT
from quadjax.controllers import DEFAULT_GAINS


def parse_gains(text: str | None) -> dict:
    """``"Kp=10,Ki=0.5,Kr=2/2/3"`` -> ``{"Kp": 10.0, "Ki": 0.5, "Kr": [2.0, 2.0, 3.0]}``."""
    gains: dict = {}
    if not text:
        return gains
    for item in text.split(","):
        item = item.strip()
        if not item:
            continue
        if "=" not in item:
            raise ValueError(f"gain {item!r} is not of the form NAME=VALUE (e.g. Kp=10)")
        name, value = (s.strip() for s in item.split("=", 1))
        if name not in DEFAULT_GAINS:
            raise ValueError(f"unknown gain {name!r}; the gains are {', '.join(DEFAULT_GAINS)}")
        try:
            parts = [float(v) for v in value.split("/")]
        except ValueError:
            raise ValueError(f"gain {name} has a non-numeric value {value!r}") from None
        if len(parts) not in (1, 3):
            raise ValueError(f"gain {name} needs 1 value (all axes) or 3 values x/y/z; got {value!r}")
        gains[name] = parts[0] if len(parts) == 1 else parts
    return gains


def _fly(args: argparse.Namespace) -> int:
    if not args.xla_defaults:
        from quadjax.compile_options import fast_cpu_compile

        fast_cpu_compile()  # a short flight on the CPU is mostly compile time (docs/cold_start.md)
    import jax

    if args.float64:
        jax.config.update("jax_enable_x64", True)
    import numpy as np

    import quadjax as qj

    gains = parse_gains(args.gains)
    if args.gains_file:
        from quadjax.tune import gains_dict, load_gains

        gains = {**gains_dict(load_gains(args.gains_file)), **gains}  # --gains overrides the file
    vehicle = qj.ROBOTS[args.vehicle]
    trajectory = qj.load_csv(args.trajectory) if args.trajectory else None
    rows = None if trajectory is None else trajectory.to_numpy()  # numpy: no eager XLA compiles
    if args.start is not None:
        start = args.start
    elif trajectory is not None:
        start = [float(x) for x in rows[0, 1:4]]
    else:
        start = [float(x) for x in np.asarray(qj.trajectories.gaussian(np.float32(-5.0)).p)]
    if args.duration is not None:
        duration = args.duration
    elif trajectory is not None:
        duration = float(rows[-1, 0]) + 1.0
    else:
        duration = 10.0
    ctrl = qj.NonlinearController(trajectory=trajectory, results_file=args.results,
                                  sampling=args.sampling, **gains)
    config = qj.MultirotorConfig(backends=[ctrl], scene=qj.Scene(ground=not args.no_ground), dt=args.dt)
    t0 = time.perf_counter()
    drone = qj.Multirotor("/World/quadrotor", vehicle, 0, start, [0.0, 0.0, 0.0, 1.0], config)
    _, result = drone.run(duration=duration)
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
        "wall_time_s": wall,
    }
    for path in drone.stop(result):
        summary["results"] = path
    if args.plot:
        from quadjax.plotting import plot_statistics

        summary["plot"] = plot_statistics(stats, args.plot, title=summary["trajectory"])
    _print_summary(summary, args.json)
    return 1 if summary["diverged"] else 0


def _tune(args: argparse.Namespace) -> int:
    import jax

    if args.float64:
        jax.config.update("jax_enable_x64", True)
    import quadjax as qj
    from quadjax import montecarlo as mc
    from quadjax import tune as qt

    if args.validation_samples < 0:
        raise ValueError(f"--validation-samples must be >= 0; got {args.validation_samples}")
    for name, value in (("--samples", args.samples), ("--patience", args.patience)):
        if value < 1:
            raise ValueError(f"{name} must be at least 1; got {value}")
    if args.iterations < 0:
        raise ValueError(f"--iterations must be >= 0; got {args.iterations}")
    for name, value in (("--mass-range", args.mass_range), ("--drag-range", args.drag_range),
                        ("--start-offset", args.start_offset)):
        if not value >= 0:
            raise ValueError(f"{name} must be >= 0; got {value}")
    if args.mass_range >= 1:
        raise ValueError(f"--mass-range must be below 1 (a fraction of the mass); got {args.mass_range}")
    gains = qt.as_gains(parse_gains(args.gains) or None)
    sweep = mc.Sweep(mass=mc.Uniform(1 - args.mass_range, 1 + args.mass_range),
                     drag=mc.Uniform(max(0.0, 1 - args.drag_range), 1 + args.drag_range),
                     position=mc.Normal(0.0, args.start_offset))
    weights = qt.LossWeights(attitude=args.attitude_weight, effort=args.effort_weight)
    result = qt.tune(
        args.trajectory, gains=gains, key=jax.random.PRNGKey(args.seed), samples=args.samples, sweep=sweep,
        engine=args.engine, scene=qj.Scene(ground=not args.no_ground), vehicle=qj.ROBOTS[args.vehicle],
        dt=args.dt, settle=args.settle, weights=weights, share=args.share, optimizer=args.optimizer,
        learning_rate=args.learning_rate, iterations=args.iterations, patience=args.patience,
        min_delta=args.min_delta, validation=args.validation_samples or None,
        validation_statistic=args.validation_statistic, progress=not args.no_progress,
    )
    last = result.info[result.best_iteration]
    summary = {
        "out": args.out,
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
        args.out, trajectories=[str(t) for t in args.trajectory], samples=args.samples, seed=args.seed,
        engine=args.engine, vehicle=args.vehicle, dt=args.dt, settle_s=args.settle,
        optimizer=args.optimizer, learning_rate=args.learning_rate, share=args.share,
        validation_samples=args.validation_samples, validation_statistic=args.validation_statistic,
        sweep={"mass_scale": [1 - args.mass_range, 1 + args.mass_range],
               "drag_scale": [max(0.0, 1 - args.drag_range), 1 + args.drag_range],
               "start_offset_std_m": args.start_offset},
        weights={"position": weights.position, "attitude": weights.attitude, "effort": weights.effort,
                 "diverged": weights.diverged},
        info=[{k: v for k, v in e.items() if k != "gains"} for e in result.info],
        wall_time_s=result.wall_time_s,
    )
    _print_summary(summary, args.json)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="quadjax", description="Batched, differentiable multirotor simulation.")
    sub = parser.add_subparsers(dest="command", required=True)
    fly = sub.add_parser("fly", help="fly one vehicle along a trajectory with the geometric controller")
    fly.add_argument("--trajectory", help="Pegasus-format CSV (15 columns); default: the built-in curve")
    fly.add_argument("--start", nargs=3, type=float, metavar=("X", "Y", "Z"),
                     help="spawn position, ENU metres (default: the trajectory's first point)")
    fly.add_argument("--duration", type=float, help="seconds to fly (default: trajectory length + 1 s)")
    fly.add_argument("--gains", help="e.g. Kp=10,Ki=0.5,Kr=2 (scalar: all axes; x/y/z: per axis)")
    fly.add_argument("--gains-file", help="gains JSON written by 'quadjax tune' (--gains overrides entries)")
    fly.add_argument("--results", help="write the statistics npz here")
    fly.add_argument("--plot", help="write a PNG plot here")
    fly.add_argument("--vehicle", default="Iris", choices=["Iris", "Hexacopter"])
    fly.add_argument("--dt", type=float, default=DT, help="physics step, s (default 1/250)")
    fly.add_argument("--sampling", default="row", choices=["row", "linear"],
                     help="trajectory sampling: the seed's row rule or linear interpolation")
    fly.add_argument("--no-ground", action="store_true", help="no ground plane (free flight only)")
    fly.add_argument("--float64", action="store_true", help="run in double precision")
    fly.add_argument("--json", action="store_true", help="print the summary as JSON")
    fly.add_argument("--xla-defaults", action="store_true",
                     help="XLA's default CPU compile options (slower compile, faster long flights) "
                          "instead of quadjax.fast_cpu_compile()")
    fly.set_defaults(func=_fly)

    tune = sub.add_parser("tune", help="tune the controller's gains by gradient descent (optax) and write them as JSON",
                          description="Tune the geometric controller's gains over trajectories and Monte Carlo "
                                      "samples (mass, drag, start offset); writes the gains and loss history as JSON.")
    tune.add_argument("--trajectory", action="append", required=True,
                      help="Pegasus-format CSV to tune on; repeat for several")
    tune.add_argument("--out", required=True, help="write the tuned gains (JSON) here")
    tune.add_argument("--gains", help="start from these gains (default: the tutorial's Kp=10,Kd=8.5,Ki=0.5,Kr=2,Kw=0.5)")
    tune.add_argument("--samples", type=int, default=16, help="Monte Carlo samples per trajectory (default 16)")
    tune.add_argument("--iterations", type=int, default=50, help="maximum optimiser iterations (default 50)")
    tune.add_argument("--engine", default="rigid", choices=["rigid", "mjx"], help="physics engine (default rigid)")
    tune.add_argument("--optimizer", default="adam", help="optax optimiser name (default adam)")
    tune.add_argument("--share", default="xy", choices=["xy", "none", "all"],
                      help="axes sharing one gain: xy (x = y, roll = pitch; default), none (15 gains), all (5)")
    tune.add_argument("--learning-rate", type=float, default=0.05, help="in log-gain units (default 0.05)")
    tune.add_argument("--patience", type=int, default=10, help="early stopping patience, iterations (default 10)")
    tune.add_argument("--min-delta", type=float, default=1e-4, help="smallest loss improvement that counts (default 1e-4)")
    tune.add_argument("--seed", type=int, default=0, help="PRNG seed of the Monte Carlo samples")
    tune.add_argument("--validation-samples", type=int, default=0,
                      help="validation samples per trajectory; early stopping and the result then use the "
                           "validation loss (default 0: the training loss)")
    tune.add_argument("--validation-statistic", default="mean",
                      help="reduction of the validation losses over samples: mean or pNN, e.g. p95 (default mean)")
    tune.add_argument("--mass-range", type=float, default=0.2, help="mass scale uniform in 1 +- this (default 0.2)")
    tune.add_argument("--drag-range", type=float, default=0.5, help="drag scale uniform in 1 +- this (default 0.5)")
    tune.add_argument("--start-offset", type=float, default=0.1, help="std of the start position offset, m (default 0.1)")
    tune.add_argument("--settle", type=float, default=1.0, help="seconds after each trajectory's end that count (default 1)")
    tune.add_argument("--attitude-weight", type=float, default=0.1, help="loss weight of the RMS attitude error")
    tune.add_argument("--effort-weight", type=float, default=0.1, help="loss weight of the RMS control effort")
    tune.add_argument("--vehicle", default="Iris", choices=["Iris", "Hexacopter"])
    tune.add_argument("--dt", type=float, default=DT, help="physics step, s (default 1/250)")
    tune.add_argument("--no-ground", action="store_true", help="no ground plane (free flight only)")
    tune.add_argument("--float64", action="store_true", help="run in double precision")
    tune.add_argument("--no-progress", action="store_true", help="no progress bar")
    tune.add_argument("--json", action="store_true", help="print the summary as JSON")
    tune.set_defaults(func=_tune)
    return parser


def _print_summary(summary: dict, as_json: bool) -> None:
    """Print a command's summary as JSON or as an aligned ``key  value`` table."""
    if as_json:
        print(json.dumps(summary, indent=2))
        return
    width = max(len(k) for k in summary)
    for k, v in summary.items():
        print(f"{k:<{width}}  {v:.4f}" if isinstance(v, float) else f"{k:<{width}}  {v}")


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, FileNotFoundError) as e:  # bad input: one clear line, no traceback
        print(f"quadjax {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
