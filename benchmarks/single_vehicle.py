#!/usr/bin/env python
"""Single-vehicle cost: compile time, warm steps/s, and the tutorial example's wall time.

    python benchmarks/single_vehicle.py [--steps 2500] [--repeats 5] [--json results/single_vehicle.json]

Closed loop every step: MJX physics + geometric controller + allocation. Prints a table, writes JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def measure(ground: bool, steps: int, repeats: int) -> dict:
    import jax

    import quadjax as qj

    traj = ROOT / "quadjax" / "data" / "trajectories" / "relay_90deg.csv"
    ctrl = qj.NonlinearController(trajectory=str(traj), Ki=0.5, Kr=2.0)
    drone = qj.Multirotor(init_pos=[2.3, -1.5, 0.07 if ground else 8.0],
                          config=qj.MultirotorConfig(backends=[ctrl], scene=qj.Scene(ground=ground)))
    s0 = drone.start()
    t0 = time.perf_counter()
    lowered = drone._rollout.lower(drone.model, s0, steps)
    t_trace = time.perf_counter() - t0
    t0 = time.perf_counter()
    compiled = lowered.compile()
    t_compile = time.perf_counter() - t0
    times = []
    for _ in range(repeats + 1):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(drone.model, s0))
        times.append(time.perf_counter() - t0)
    best = min(times[1:])
    return {"ground": ground, "steps": steps, "trace_s": t_trace, "compile_s": t_compile,
            "best_run_s": best, "steps_per_s": steps / best}


def example_wall_time() -> dict:
    out = {}
    for label in ("cold", "warm"):
        # A fresh process each time; "warm" differs from "cold" only by the OS file cache.
        t0 = time.perf_counter()
        subprocess.run([sys.executable, str(ROOT / "examples" / "4_python_single_vehicle.py"),
                        "--results", "/tmp/quadjax_bench/s.npz", "--plot", "/tmp/quadjax_bench/s.png"],
                       check=True, capture_output=True)
        out[f"example_{label}_s"] = time.perf_counter() - t0
    return out


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--steps", type=int, default=2500)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--json", default="results/single_vehicle.json")
    parser.add_argument("--skip-example", action="store_true")
    args = parser.parse_args()
    t0 = time.perf_counter()
    import jax  # noqa: F401

    import quadjax  # noqa: F401

    t_import = time.perf_counter() - t0
    rows = [measure(g, args.steps, args.repeats) for g in (False, True)]
    extra = {} if args.skip_example else example_wall_time()
    device = jax.devices()[0]
    report = {"device": f"{device.platform}: {device.device_kind}", "cpu_count": os.cpu_count(),
              "python": platform.python_version(), "jax": jax.__version__, "import_s": t_import,
              "rows": rows, **extra}
    print(f"device {report['device']} ({os.cpu_count()} cores), import quadjax {t_import:.2f} s")
    print(f"{'ground':>6} {'steps':>6} {'trace s':>8} {'compile s':>9} {'run ms':>8} {'steps/s':>10}")
    for r in rows:
        print(f"{str(r['ground']):>6} {r['steps']:>6} {r['trace_s']:>8.2f} {r['compile_s']:>9.2f} "
              f"{r['best_run_s'] * 1e3:>8.1f} {r['steps_per_s']:>10,.0f}")
    for k, v in extra.items():
        print(f"{k}: {v:.2f} s")
    os.makedirs(os.path.dirname(args.json) or ".", exist_ok=True)
    with open(args.json, "w") as f:
        json.dump(report, f, indent=2)
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
