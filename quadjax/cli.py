"""Command line: ``quadjax fly``.

    quadjax fly --trajectory trajectories/relay_90deg.csv --gains Ki=0.5,Kr=2 \\
                --results results/run.npz --plot results/run.png

A scalar gain sets all three axes; ``Kp=10/10/12`` sets them one by one.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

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
    import jax

    if args.float64:
        jax.config.update("jax_enable_x64", True)
    import numpy as np

    import quadjax as qj

    gains = parse_gains(args.gains)
    vehicle = qj.ROBOTS[args.vehicle]
    trajectory = qj.load_csv(args.trajectory) if args.trajectory else None
    if args.start is not None:
        start = args.start
    elif trajectory is not None:
        start = [float(x) for x in np.asarray(trajectory.p[0])]
    else:
        start = [float(x) for x in np.asarray(qj.trajectories.gaussian(np.float32(-5.0)).p)]
    if args.duration is not None:
        duration = args.duration
    elif trajectory is not None:
        duration = float(trajectory.duration) + 1.0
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
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        width = max(len(k) for k in summary)
        for k, v in summary.items():
            print(f"{k:<{width}}  {v:.4f}" if isinstance(v, float) else f"{k:<{width}}  {v}")
    return 1 if summary["diverged"] else 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="quadjax", description="Batched, differentiable multirotor simulation.")
    sub = parser.add_subparsers(dest="command", required=True)
    fly = sub.add_parser("fly", help="fly one vehicle along a trajectory with the geometric controller")
    fly.add_argument("--trajectory", help="Pegasus-format CSV (15 columns); default: the built-in curve")
    fly.add_argument("--start", nargs=3, type=float, metavar=("X", "Y", "Z"),
                     help="spawn position, ENU metres (default: the trajectory's first point)")
    fly.add_argument("--duration", type=float, help="seconds to fly (default: trajectory length + 1 s)")
    fly.add_argument("--gains", help="e.g. Kp=10,Ki=0.5,Kr=2 (scalar: all axes; x/y/z: per axis)")
    fly.add_argument("--results", help="write the statistics npz here")
    fly.add_argument("--plot", help="write a PNG plot here")
    fly.add_argument("--vehicle", default="Iris", choices=["Iris", "Hexacopter"])
    fly.add_argument("--dt", type=float, default=1.0 / 250.0, help="physics step, s (default 1/250)")
    fly.add_argument("--sampling", default="row", choices=["row", "linear"],
                     help="trajectory sampling: the seed's row rule or linear interpolation")
    fly.add_argument("--no-ground", action="store_true", help="no ground plane (free flight only)")
    fly.add_argument("--float64", action="store_true", help="run in double precision")
    fly.add_argument("--json", action="store_true", help="print the summary as JSON")
    fly.set_defaults(func=_fly)
    return parser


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
