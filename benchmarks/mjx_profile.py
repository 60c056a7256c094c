#!/usr/bin/env python
"""Where the MJX closed-loop step spends its time: a per-kernel profile grouped by MJX stage.

    python benchmarks/mjx_profile.py [--batch 1024] [--steps 10] [--grounds off on] [--json PATH]

Compiles the closed loop of ``benchmarks/throughput.py`` (MJX engine, geometric controller every
step, ``--batch`` worlds, ``--steps`` steps, nothing recorded), runs it once warm, then once under
``jax.profiler.trace``, and adds up the device time of every executed kernel (GPU: the "XLA Ops"
line of each GPU plane; CPU: the XLA thunk events of the host plane). Each kernel is attributed to
the MJX pipeline stage named in its HLO metadata (``op_name``: ``fwd_position``, ``fwd_velocity``,
``solve``, ...). Events that span others (the CPU's thunk executor, a ``while`` thunk around
its body's kernels) are left out, so that no time counts twice. Prints the stages and the 15 most
expensive kernels, and writes JSON. Run on the CPU so far; the GPU branch (the "XLA Ops" line)
has not run on a device yet.
"""

from __future__ import annotations

import argparse
import collections
import glob
import json
import re
import sys
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import quadjax as qj  # noqa: E402
from quadjax import batch, sim  # noqa: E402

import throughput as tp  # noqa: E402

STAGES = ("kinematics", "com_pos", "crb", "factor_m", "collision", "make_constraint", "transmission",
          "com_vel", "passive", "rne", "fwd_actuation", "fwd_acceleration", "solve", "euler", "_advance",
          "fwd_position", "fwd_velocity", "solve_m", "xfrc_accumulate")


def closed_loop(ground: bool, n: int, steps: int):
    engine = qj.MjxEngine(qj.Scene(ground=ground))
    model = engine.build(qj.IRIS, 1 / 250)
    backends = (qj.NonlinearController(trajectory=str(tp.TRAJECTORY), Ki=0.5, Kr=2.0),)
    worlds = tp._worlds(n, jnp.float32)

    def one(world):
        m, s0 = batch.init_world(engine, model, backends, world)
        _, r = sim.rollout(engine, m, backends, s0, steps, record_states=False, record_statistics=False)
        return r.outcome.rms_position_error

    return jax.jit(jax.vmap(one)).lower(worlds).compile(), worlds


def stage_of(op_name: str) -> str:
    parts = [p for p in op_name.split("/") if p in STAGES]
    return "/".join(parts[-2:]) if parts else "?"


def _leaves(events: list) -> list:
    """The events of one trace line that contain no other event (a ``while`` thunk or the thunk
    executor spans the kernels it runs: counting both would count that time twice)."""
    events = sorted(events, key=lambda e: (e.start_ns, -e.duration_ns))
    parent = [False] * len(events)
    stack = []  # indices of open events
    for i, e in enumerate(events):
        while stack and events[stack[-1]].start_ns + events[stack[-1]].duration_ns <= e.start_ns:
            stack.pop()
        if stack:
            parent[stack[-1]] = True
        stack.append(i)
    return [e for e, p in zip(events, parent) if not p]


def profile(compiled, args) -> dict:
    meta = {}
    for line in compiled.as_text().splitlines():
        m = re.match(r"\s*(?:ROOT )?%?([\w.\-]+) = .*?metadata=\{[^}]*op_name=\"([^\"]+)\"", line)
        if m:
            meta[m.group(1)] = m.group(2)
    trace_dir = tempfile.mkdtemp()
    jax.block_until_ready(compiled(*args))
    with jax.profiler.trace(trace_dir):
        jax.block_until_ready(compiled(*args))
    path = glob.glob(trace_dir + "/**/*.xplane.pb", recursive=True)[0]
    data = jax.profiler.ProfileData.from_file(path)
    gpu = jax.devices()[0].platform == "gpu"
    by_op, by_stage = collections.Counter(), collections.Counter()
    for plane in data.planes:
        if not plane.name.startswith("/device:GPU" if gpu else "/host:CPU"):
            continue
        lines = list(plane.lines)
        picks = [l for l in lines if l.name == "XLA Ops"] if gpu else [
            l for l in lines if l.name.startswith("tf_XLAEigen")]
        for line in picks:
            marks = [e for e in line.events if not e.name.startswith("end: ") and "ThreadPool" not in e.name]
            for event in _leaves(marks):
                stats = event.stats if isinstance(event.stats, dict) else dict(event.stats)
                op = str(stats.get("hlo_op", event.name))
                by_op[op] += event.duration_ns
                by_stage[stage_of(meta.get(op, ""))] += event.duration_ns
    total = sum(by_stage.values())
    return dict(total_ms=total / 1e6,
                stages={k: v / 1e6 for k, v in by_stage.most_common()},
                kernels=[dict(op=k, ms=v / 1e6, op_name=meta.get(k, "")) for k, v in by_op.most_common(40)])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batch", type=int, default=1024)
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--grounds", nargs="+", default=["off", "on"], choices=["off", "on"])
    p.add_argument("--json", default=None, help="output path (default: benchmarks/results/mjx_profile_<platform>.json)")
    args = p.parse_args(argv)
    out = {"device": tp.device_label(), "jax": jax.__version__, "commit": tp._commit(), "batch": args.batch,
           "steps": args.steps, "cases": {}}
    for ground in args.grounds:
        compiled, worlds = closed_loop(ground == "on", args.batch, args.steps)
        r = profile(compiled, (worlds,))
        out["cases"][f"ground_{ground}"] = r
        print(f"== ground {ground}: {args.batch} worlds x {args.steps} steps, kernel time {r['total_ms']:.2f} ms")
        for k, v in list(r["stages"].items())[:12]:
            print(f"  stage {k:32s} {v:9.3f} ms {100 * v / max(r['total_ms'], 1e-9):5.1f}%")
        for k in r["kernels"][:15]:
            print(f"  kernel {k['op']:32s} {k['ms']:9.3f} ms  {k['op_name'][-80:]}")
    path = Path(args.json or HERE / "results" / f"mjx_profile_{jax.devices()[0].platform}.json")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=1))
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
