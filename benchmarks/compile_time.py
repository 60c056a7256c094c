#!/usr/bin/env python
"""Compile cost of the tutorial flight for MJX scene options, with XLA's default and fast CPU options.

    python benchmarks/compile_time.py [--rounds 2] [--only base,cg] [--json results/compile_time.json]

For each configuration (one ``quadjax.Scene`` option changed from the default) and each set of
XLA compile options (defaults, ``quadjax.compile_options.FAST_CPU_COMPILE``), in one process with
``jax.clear_caches()`` before each: CPU seconds to trace + lower ``Multirotor``'s rollout of the
tutorial flight (2,787 steps, relay manoeuvre from the ground), CPU seconds of the XLA compile,
and the warm flight's wall time. Rounds are interleaved; the table shows the minimum over rounds.
CPU seconds rather than wall time because the machine is shared (they still move with the load).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

CONFIGS = {
    "base": {},
    "contact_pairs": {"contact": "pairs"},
    "cg": {"solver": "CG"},
    "elliptic": {"cone": "elliptic"},
    "iter_1_1": {"solver_iterations": 1, "ls_iterations": 1},
    "jacobian_dense": {"jacobian": "dense"},
    "ground_off": {"ground": False},
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--only", default=None, help="comma-separated configuration names")
    parser.add_argument("--steps", type=int, default=2787)
    parser.add_argument("--json", default=str(ROOT / "benchmarks" / "results" / "compile_time_cpu.json"))
    args = parser.parse_args()

    import jax

    import quadjax as qj
    from quadjax.compile_options import FAST_CPU_COMPILE

    names = args.only.split(",") if args.only else list(CONFIGS)
    traj = qj.load_csv(ROOT / "quadjax" / "data" / "trajectories" / "relay_90deg.csv")
    results: dict = {}
    for r in range(args.rounds):
        for name in names:
            kw = CONFIGS[name]
            for opts_name, opts in (("fast", FAST_CPU_COMPILE), ("defaults", {})):
                jax.clear_caches()
                ctrl = qj.NonlinearController(trajectory=traj, Ki=0.5, Kr=2.0)
                z0 = 0.07 if kw.get("ground", True) else 1.0
                drone = qj.Multirotor(init_pos=[2.3, -1.5, z0],
                                      config=qj.MultirotorConfig(backends=[ctrl], scene=qj.Scene(**kw)))
                s0 = drone.start()
                c0 = time.process_time()
                lowered = drone._rollout.trace(drone.model, s0, args.steps).lower()
                c1 = time.process_time()
                compiled = lowered.compile(compiler_options=opts)
                c2 = time.process_time()
                jax.block_until_ready(compiled(drone.model, s0))
                t0 = time.perf_counter()
                out = jax.block_until_ready(compiled(drone.model, s0))
                run = time.perf_counter() - t0
                row = {"trace_lower_cpu_s": c1 - c0, "compile_cpu_s": c2 - c1, "warm_run_s": run,
                       "rms_m": float(out[1].outcome.rms_position_error), "load_1min": os.getloadavg()[0]}
                results.setdefault(f"{name}/{opts_name}", []).append(row)
                print(f"round {r} {name:15s} {opts_name:8s} trace+lower {row['trace_lower_cpu_s']:.2f}  "
                      f"compile {row['compile_cpu_s']:.2f}  warm {run * 1e3:.0f} ms  load {row['load_1min']:.1f}",
                      flush=True)
    print("\nmin over rounds: CPU s (trace + lower, XLA compile), warm flight ms")
    for key, rows in results.items():
        print(f"{key:25s} {min(x['trace_lower_cpu_s'] for x in rows):6.2f} {min(x['compile_cpu_s'] for x in rows):6.2f} "
              f"{min(x['warm_run_s'] for x in rows) * 1e3:6.0f}  rms {rows[0]['rms_m']:.6f}")
    os.makedirs(os.path.dirname(args.json) or ".", exist_ok=True)
    with open(args.json, "w") as f:
        json.dump({"jax": jax.__version__, "cpu_count": os.cpu_count(), "steps": args.steps, "results": results}, f,
                  indent=2)
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
