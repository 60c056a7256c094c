"""Gradient cost of closed-loop rollouts: gradient time over forward time, and peak memory.

For each engine (``rigid``, ``mjx``; a ground plane in the scene, the vehicle taking off from it)
this times

* ``forward``: the batch-mean tracking loss of ``--batch`` worlds flying ``--steps`` steps
  (``jit(vmap(...))``, nothing recorded), and
* ``gradient``: ``value_and_grad`` of that loss with respect to the gains, the simulated vehicle's
  parameters and the initial states of all worlds (``quadjax.gradients.rollout_fn``, each step
  rematerialised in the backward pass: ``checkpoint=True``),

each in its own subprocess so that the peak resident memory (``ru_maxrss``) belongs to it alone;
XLA's compiled ``temp`` allocation is reported too. Times are the best of ``--repeats`` runs after
the compilation (which is timed separately). Prints a table and writes
``benchmarks/results/gradients.json``.

    python benchmarks/gradients.py                      # batch 1024 x 2500 steps (10 s at 250 Hz)
    python benchmarks/gradients.py --batch 64 --steps 500 --engines rigid
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "gradients.json")


def one(engine_name: str, kind: str, batch: int, steps: int, repeats: int, checkpoint: bool) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np

    import quadjax as qj
    from quadjax import gradients

    engine = qj.get_engine(engine_name, scene=qj.Scene())
    vehicle = qj.IRIS.replace(rotor_time_constant=jnp.float32(0.02))
    model = engine.build(vehicle, 1.0 / 250.0)
    backends = (qj.NonlinearController(),)
    run = gradients.rollout_fn(engine, model, backends, steps, checkpoint=checkpoint,
                               record_states=False, record_statistics=False)
    rng = np.random.default_rng(0)
    starts = [qj.State.create((-5.0 + 0.1 * rng.normal(), 0.1 * rng.normal(), qj.Scene().landing_height))
              for _ in range(batch)]
    params = gradients.Params(
        state=qj.batch.stack(starts),
        gains=qj.batch.broadcast(qj.Gains.create(), batch),
        vehicle=qj.batch.broadcast(qj.astype(model.vehicle, jnp.float32), batch),
    )

    def loss(p):
        return jnp.mean(jax.vmap(lambda q: gradients.tracking_loss(run(q)[1]))(p))

    fn = jax.jit(loss) if kind == "forward" else jax.jit(jax.value_and_grad(loss))
    t0 = time.perf_counter()
    compiled = fn.lower(params).compile()
    compile_s = time.perf_counter() - t0
    try:
        mem = compiled.memory_analysis()
        temp = int(getattr(mem, "temp_size_in_bytes", -1))
    except Exception:  # noqa: BLE001 - not every backend reports it
        temp = -1
    times = []
    out = None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(compiled(params))
        times.append(time.perf_counter() - t0)
    value = float(out if kind == "forward" else out[0])
    finite = bool(np.all([np.all(np.isfinite(np.asarray(x))) for x in jax.tree_util.tree_leaves(out)]))
    return dict(engine=engine_name, kind=kind, batch=batch, steps=steps, checkpoint=checkpoint,
                compile_s=compile_s, run_s=min(times), loss=value, finite=finite,
                xla_temp_mib=temp / 2**20 if temp >= 0 else None,
                peak_rss_mib=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--steps", type=int, default=2500)
    ap.add_argument("--engines", nargs="+", default=["rigid", "mjx"], choices=["rigid", "mjx"])
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--no-checkpoint", action="store_true", help="differentiate without jax.checkpoint")
    ap.add_argument("--output", default=RESULTS)
    ap.add_argument("--one", nargs=2, metavar=("ENGINE", "KIND"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    checkpoint = not args.no_checkpoint
    if args.one:
        print(json.dumps(one(args.one[0], args.one[1], args.batch, args.steps, args.repeats, checkpoint)))
        return 0
    rows = []
    for engine in args.engines:
        for kind in ("forward", "gradient"):
            cmd = [sys.executable, os.path.abspath(__file__), "--one", engine, kind, "--batch", str(args.batch),
                   "--steps", str(args.steps), "--repeats", str(args.repeats)]
            if not checkpoint:
                cmd.append("--no-checkpoint")
            proc = subprocess.run(cmd, capture_output=True, text=True)
            if proc.returncode != 0:
                print(proc.stderr[-3000:], file=sys.stderr)
                rows.append(dict(engine=engine, kind=kind, error=proc.stderr.strip().splitlines()[-1:]))
                continue
            rows.append(json.loads(proc.stdout.strip().splitlines()[-1]))
            r = rows[-1]
            print(f"  {engine:5s} {kind:8s} compile {r['compile_s']:7.1f} s  run {r['run_s']:8.2f} s  "
                  f"peak RSS {r['peak_rss_mib']:8.0f} MiB", flush=True)
    summary = []
    for engine in args.engines:
        f = next((r for r in rows if r.get("engine") == engine and r.get("kind") == "forward" and "run_s" in r), None)
        g = next((r for r in rows if r.get("engine") == engine and r.get("kind") == "gradient" and "run_s" in r), None)
        if f and g:
            summary.append(dict(engine=engine, forward_s=f["run_s"], gradient_s=g["run_s"],
                                ratio=g["run_s"] / f["run_s"], forward_peak_rss_mib=f["peak_rss_mib"],
                                gradient_peak_rss_mib=g["peak_rss_mib"], gradient_xla_temp_mib=g["xla_temp_mib"],
                                gradient_finite=g["finite"]))
    import jax

    print()
    print(f"batch {args.batch} x {args.steps} steps, checkpoint={checkpoint}, {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} CPUs, jax {jax.__version__}")
    print(f"{'engine':7s} {'forward s':>10s} {'gradient s':>11s} {'ratio':>6s} {'fwd RSS MiB':>12s} "
          f"{'grad RSS MiB':>13s} {'XLA temp MiB':>13s} {'finite':>7s}")
    for s in summary:
        temp = f"{s['gradient_xla_temp_mib']:13.0f}" if s["gradient_xla_temp_mib"] is not None else f"{'n/a':>13s}"
        print(f"{s['engine']:7s} {s['forward_s']:10.2f} {s['gradient_s']:11.2f} {s['ratio']:6.2f} "
              f"{s['forward_peak_rss_mib']:12.0f} {s['gradient_peak_rss_mib']:13.0f} {temp} {str(s['gradient_finite']):>7s}")
    os.makedirs(os.path.dirname(os.path.abspath(args.output)), exist_ok=True)
    with open(args.output, "w") as fh:
        json.dump(dict(batch=args.batch, steps=args.steps, checkpoint=checkpoint, cpus=os.cpu_count(),
                       jax=jax.__version__, platform=platform.platform(), rows=rows, summary=summary), fh, indent=2)
    print(f"\nwrote {args.output}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
