"""What ``MjxEngine(gate_contacts=True)`` saves: the MJX closed loop with a ground, gated or not.

Two flights of the geometric controller, ``--worlds`` worlds x ``--steps`` steps, one named
batch (``quadjax.engines.WORLD_AXIS``, as ``quadjax.batch.rollout`` vmaps): the ellipse, which
starts and stays 1.5 m up (every contact inactive), and the relay, which takes off from the ground
(contacts active, the gate always open). Prints steps/s without ground, with ground, with gated
ground, and the largest difference of the worlds' RMS errors between gated and ungated; writes JSON.

    python benchmarks/mjx_gate.py [--worlds 1024] [--steps 100] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import quadjax as qj
from quadjax import sim
from quadjax.engines import WORLD_AXIS

ROOT = Path(__file__).resolve().parents[1]
FLIGHTS = {"ellipse (in the air)": "ellipse.csv", "relay (take-off from the ground)": "relay_90deg.csv"}


def case(csv: Path, ground: bool, gate: bool, n: int, steps: int, repeats: int) -> tuple[float, np.ndarray]:
    traj = qj.load_csv(csv)
    engine = qj.MjxEngine(scene=qj.Scene(ground=ground), gate_contacts=gate)
    model = engine.build(qj.IRIS)
    backends = (qj.NonlinearController(trajectory=traj, model=qj.IRIS),)

    def one(dx):
        s0 = sim.init(engine, model, backends, qj.State.create(jnp.asarray(traj.p[0]) + jnp.stack([dx, 0.0, 0.0])))
        _, r = sim.rollout(engine, model, backends, s0, steps, record_states=False, record_statistics=False)
        return r.outcome.rms_position_error

    fn = jax.jit(jax.vmap(one, axis_name=WORLD_AXIS))
    dx = jnp.linspace(0.0, 0.1, n)
    out = jax.block_until_ready(fn(dx))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(dx))
        times.append(time.perf_counter() - t0)
    return n * steps / min(times), np.asarray(out)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--worlds", type=int, default=1024)
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--json", default=str(ROOT / "benchmarks" / "results" / "mjx_gate_cpu.json"))
    args = p.parse_args(argv)
    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()
    device = jax.devices()[0]
    print(f"{device.device_kind}, {len(jax.devices())} device(s); jax {jax.__version__}; commit {commit}; "
          f"{args.worlds} worlds x {args.steps} steps")
    results = {}
    for label, name in FLIGHTS.items():
        csv = ROOT / "quadjax" / "data" / "trajectories" / name
        free, _ = case(csv, False, False, args.worlds, args.steps, args.repeats)
        full, a = case(csv, True, False, args.worlds, args.steps, args.repeats)
        gated, b = case(csv, True, True, args.worlds, args.steps, args.repeats)
        diff = float(np.abs(a - b).max())
        results[label] = dict(no_ground=free, ground=full, ground_gated=gated, ground_cost=free / full,
                              gated_ground_cost=free / gated, max_rms_error_difference=diff)
        print(f"{label:34s} no ground {free:9.3g}  ground {full:9.3g} ({free / full:.2f}x)  "
              f"gated {gated:9.3g} ({free / gated:.2f}x)  |d rms| {diff:.1g} m", flush=True)
    meta = dict(device=device.device_kind, devices=len(jax.devices()), jax=jax.__version__, commit=commit,
                worlds=args.worlds, steps=args.steps, date=time.strftime("%Y-%m-%d %H:%M:%S"))
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(dict(meta=meta, results=results), indent=1))
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
