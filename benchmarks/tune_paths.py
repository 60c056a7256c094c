#!/usr/bin/env python
"""One tuning iteration by each of its paths: the generic loop and the Pallas kernel.

    python benchmarks/tune_paths.py [--samples 16384] [--seconds 4] [--repeats 3]
        [--paths generic kernel-xla kernel] [--json benchmarks/results/tune_paths.json]

Each case compiles what :func:`quadjax.tune.tune` compiles for one iteration — the
``value_and_grad`` of the tuning loss (saturation margin on, feed-forward floor 0.5: the documented
recipe) over ``--samples`` Monte Carlo worlds of the built-in ``relay_90deg`` trajectory cut to
``--seconds`` — and times it warm (best of ``--repeats``, gradient copied to the host):

* ``generic``: ``tune(kernel=False)``, ``vmap`` of every world's own ``value_and_grad``
  through the fused XLA loop;
* ``kernel-xla``: ``tune(kernel=True, backward="xla")``, the forward Pallas kernel and
  ``jax.vjp`` of its XLA twin;
* ``kernel``: ``tune(kernel=True, backward="kernel")``, the forward and the backward Pallas
  kernels.

Closed-loop steps per second are worlds x steps over the time of one iteration (forward and
backward). Each kernel case also reports the largest difference of its loss and gradient from
the generic path's (relative to the gradient's largest entry). On the CPU the kernel runs in
Pallas' interpreter: a smoke test at tiny sizes only (``--samples 8 --seconds 0.2``). The JSON
is written after every case.
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import quadjax as qj  # noqa: E402
from quadjax import tune as qt  # noqa: E402

PATHS = {"generic": None, "kernel-xla": (("backward", "xla"),), "kernel": (("backward", "kernel"),)}


def _commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                              check=True).stdout.strip()
    except Exception:
        return "unknown"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--samples", type=int, default=16384)
    ap.add_argument("--seconds", type=float, default=4.0, help="the relay's first this many seconds")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--paths", nargs="+", default=list(PATHS), choices=list(PATHS))
    ap.add_argument("--json", default=str(ROOT / "benchmarks" / "results" / "tune_paths.json"))
    args = ap.parse_args(argv)

    relay = qj.load_csv(ROOT / "quadjax" / "data" / "trajectories" / "relay_90deg.csv")
    rows = relay.to_numpy()
    keep = int(np.searchsorted(rows[:, 0], args.seconds, side="right"))
    piece = qj.trajectories.from_array(rows[:keep], source=f"relay_90deg[:{args.seconds} s]")
    problem = qt.make_problem([piece], jax.random.PRNGKey(0), samples=args.samples, settle=0.0, stratified=True)
    weights = qt.LossWeights(saturation=1.0)
    engine = qj.RigidEngine(qj.Scene(ground=True))
    model = engine.build(qj.IRIS, qj.DT)
    lg = qt.to_log(qt.as_gains(None))
    checkpoint = qt._checkpoint(engine, "auto")
    steps = problem.num_steps
    doc = dict(benchmark="tune_paths", commit=_commit(), device=str(jax.devices()[0].device_kind),
               platform=jax.devices()[0].platform, jax=jax.__version__, host=platform.node(),
               samples=args.samples, steps=steps, command=" ".join(sys.argv), cases=[])
    out = Path(args.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    reference = None
    print(f"{'path':12s} {'compile s':>10s} {'iteration s':>12s} {'steps/s':>10s} {'loss diff':>10s} {'grad diff':>10s}")
    for name in sorted(args.paths, key=lambda n: n != "generic"):  # the reference first
        kernel = PATHS[name]
        vg = qt._compiled("value_and_grad", engine, qt._ByValue(qj.IRIS), weights, checkpoint, "row", sensors=None,
                          feedforward_floor=0.5, kernel=kernel)  # what tune() compiles
        case = dict(path=name)
        try:
            t0 = time.perf_counter()
            compiled = vg.lower(lg, problem, model).compile()
            case["compile_s"] = time.perf_counter() - t0
            best = np.inf
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                (loss, m), grad = jax.device_get(compiled(lg, problem, model))
                best = min(best, time.perf_counter() - t0)
            g = np.concatenate([np.ravel(x) for x in jax.tree_util.tree_leaves(grad)])
            case.update(iteration_s=best, steps_per_s=args.samples * steps / best, loss=float(loss),
                        diverged=int(np.sum(m["diverged"])), grad_norm=float(np.linalg.norm(g)))
            if reference is None and name == "generic":
                reference = (float(loss), g)
            elif reference is not None:
                case["loss_rel_diff"] = abs(float(loss) - reference[0]) / abs(reference[0])
                case["grad_rel_diff"] = float(np.abs(g - reference[1]).max() / np.abs(reference[1]).max())
        except Exception as exc:  # a case that fails is reported, the others still run
            case["error"] = f"{type(exc).__name__}: {str(exc)[:400]}"
        doc["cases"].append(case)
        out.write_text(json.dumps(doc, indent=2))
        if "error" in case:
            print(f"{name:12s} failed: {case['error']}", flush=True)
        else:
            print(f"{name:12s} {case['compile_s']:10.1f} {case['iteration_s']:12.4f} {case['steps_per_s']:10.2e} "
                  f"{case.get('loss_rel_diff', float('nan')):10.1e} {case.get('grad_rel_diff', float('nan')):10.1e}",
                  flush=True)
    print(f"\n{args.samples} worlds x {steps} steps, {doc['device']}, jax {jax.__version__}, commit {doc['commit']}; "
          f"written to {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
