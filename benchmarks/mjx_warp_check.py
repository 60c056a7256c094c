"""MuJoCo Warp (``MjxEngine(impl="warp")``) against MJX's JAX pipeline on many worlds.

Closed loop (geometric controller every step) with a different mass and start height per world,
with and without ground, then a rest / drop case with the rotors off. Prints the largest
position difference between the two implementations and writes JSON. Needs ``pip install
".[warp]"``; meant for a GPU (Warp's CPU path is slow).

    python benchmarks/mjx_warp_check.py --worlds 1024 [--steps 500] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import quadjax as qj
from quadjax import sim

ROOT = Path(__file__).resolve().parents[1]


def closed_loop(impl: str, ground: bool, n: int, steps: int) -> np.ndarray:
    engine = qj.MjxEngine(scene=qj.Scene(ground=ground), impl=impl, max_worlds=n)
    model = engine.build(qj.IRIS, 1 / 250)
    backends = (qj.NonlinearController(Ki=0.5, Kr=2.0),)

    def one(dz, mass):
        m = engine.with_vehicle(model, qj.IRIS.replace(mass=mass))
        s0 = sim.init(engine, m, backends, qj.State.create(position=jnp.array([0.0, 0.0, 0.07]) + jnp.array([0.0, 0.0, 1.0]) * dz))
        _, r = sim.rollout(engine, m, backends, s0, steps, record_states=True, record_statistics=False)
        return r.states.position[-1]

    return np.asarray(jax.jit(jax.vmap(one))(jnp.linspace(0, 0.5, n), jnp.linspace(1.3, 1.7, n)))


def rest(impl: str, n: int, steps: int) -> list[float]:
    engine = qj.MjxEngine(scene=qj.Scene(ground=True), impl=impl, max_worlds=n)
    model = engine.build(qj.IRIS, 1 / 250)

    def one(z):
        ps = engine.init(model, qj.State.create(position=jnp.array([0.0, 0.0, 1.0]) * z))
        ps = jax.lax.fori_loop(0, steps, lambda _, p: engine.step(model, p, jnp.zeros(4)), ps)
        st = engine.read_state(model, ps)
        return st.position[2], st.linear_velocity[2]

    z, vz = jax.jit(jax.vmap(one))(jnp.linspace(0, 1, n))
    return [float(z.min()), float(z.max()), float(jnp.abs(vz).max())]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--worlds", type=int, default=1024)
    p.add_argument("--steps", type=int, default=500)
    p.add_argument("--json", default=str(ROOT / "benchmarks" / "results" / "mjx_warp_check.json"))
    args = p.parse_args(argv)
    out = {}
    for ground in (False, True):
        res = {}
        for impl in ("jax", "warp"):
            t0 = time.perf_counter()
            res[impl] = closed_loop(impl, ground, args.worlds, args.steps)
            print(f"ground={ground} {impl}: {time.perf_counter() - t0:.1f} s (compile + run)", flush=True)
        d = float(np.abs(res["jax"] - res["warp"]).max())
        print(f"ground={ground}: max |p_jax - p_warp| after {args.steps} closed-loop steps = {d:.3g} m")
        out[f"closed_loop_ground_{ground}"] = d
    for impl in ("jax", "warp"):
        out[f"rest_{impl}"] = r = rest(impl, args.worlds, args.steps)
        print(f"rest {impl}: final z in [{r[0]:.6f}, {r[1]:.6f}] m, max |vz| {r[2]:.2e} m/s")
    meta = dict(device=str(jax.devices()[0].device_kind), jax=jax.__version__, worlds=args.worlds,
                steps=args.steps, units="metres; rest_* = [min final z, max final z, max |vz| final]")
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(dict(meta=meta, results=out), indent=1))
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
