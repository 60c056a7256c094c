#!/usr/bin/env python
"""Closed-loop throughput: steps/s against batch size, per engine, with and without ground.

    python benchmarks/throughput.py [--batches 1 16 256 4096 16384] [--engines rigid mjx]
        [--grounds on off] [--modes forward grad] [--no-crazyflow] [--device-label "..."]
        [--json benchmarks/results/throughput_cpu.json] [--plot benchmarks/results/throughput_cpu.png]

Every step of every world runs physics + the geometric controller (NonlinearController, the
project's relay trajectory) + the allocation, exactly what ``quadjax.batch.rollout`` does; a
"step" is one physics step of one world, so steps/s = worlds * steps / wall time of a warm call
(best of ``--repeats``; compile time is reported apart). ``grad`` times ``value_and_grad`` of the
mean RMS position error with respect to every world's gains (the step rematerialised:
``--checkpoint``, default ``auto`` as in ``quadjax.gradients``) and counts the forward steps.

crazyflow (``pip install .[bench]``) runs in the same process, at the same batch: its default
``Sim`` (Mellinger state control at 100 Hz, physics at 500 Hz, no contacts) stepping a hover
command; its steps are physics steps too. crazyflow needs ``SCIPY_ARRAY_API=1`` before scipy is
imported, so this script imports it first.

The JSON has one record per (engine, ground, mode, batch) with the device, the commit and the
kernel count of the compiled step (GPU only: the number of kernels launched per scan iteration,
the figure that bounds throughput at large batch).
"""

from __future__ import annotations

import os

os.environ.setdefault("SCIPY_ARRAY_API", "1")  # crazyflow's requirement; harmless otherwise

try:  # must come before anything imports scipy (mujoco-mjx does)
    import crazyflow  # noqa: F401
    from crazyflow.sim import Sim as _CrazyflowSim

    CRAZYFLOW = crazyflow.__version__
except Exception as exc:  # not installed, or casadi missing: say why in the output
    _CrazyflowSim = None
    CRAZYFLOW = f"unavailable ({type(exc).__name__}: {exc})"

import argparse
import json
import platform
import re
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import quadjax as qj
from quadjax import batch, sim

ROOT = Path(__file__).resolve().parents[1]
TRAJECTORY = ROOT / "quadjax" / "data" / "trajectories" / "relay_90deg.csv"


def _commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                             text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT,
                               capture_output=True, text=True).stdout.strip()
        return out + ("+dirty" if dirty else "")
    except Exception:
        return "unknown"


def device_label() -> str:
    d = jax.devices()[0]
    kind = getattr(d, "device_kind", d.platform)
    if d.platform == "cpu":
        return f"CPU ({os.cpu_count()} cores, {platform.processor() or platform.machine()})"
    return f"{kind} x{len(jax.devices())}" if len(jax.devices()) > 1 else kind


def kernels_per_step(compiled_text: str) -> int | None:
    """Kernels launched per iteration of the outermost while loop (GPU HLO), or None."""
    comps = {}
    name = None
    for line in compiled_text.splitlines():
        m = re.match(r"^(?:ENTRY )?%?([\w.\-]+) .*\{\s*$", line)
        if m and not line.startswith(" "):
            name = m.group(1)
            comps[name] = []
        elif name is not None and line.startswith("  "):
            comps[name].append(line)
    bodies = [m.group(1) for lines in comps.values() for line in lines
              for m in [re.search(r"\bwhile\(.*body=%?([\w.\-]+)", line)] if m]
    if not bodies:
        return None

    def count(comp: str) -> int:
        n = 0
        for line in comps.get(comp, []):
            m = re.search(r"=\s*\S+\s+([\w\-]+)\(", line)
            op = m.group(1) if m else ""
            if op in ("fusion", "custom-call", "copy", "dynamic-update-slice", "dynamic-slice",
                      "reduce", "scatter", "gather", "dot", "convolution", "sort"):
                n += 1
            elif op == "while":
                b = re.search(r"body=%?([\w.\-]+)", line)
                n += count(b.group(1)) if b else 0
            elif op == "conditional":
                n += 1
        return n

    # the largest while body is the time loop
    return max(count(b) for b in bodies)


# ----------------------------------------------------------------------------- quadjax cases
def _worlds(n: int, dtype) -> batch.Worlds:
    key = jax.random.PRNGKey(0)
    start = qj.load_csv(TRAJECTORY).row(0).p
    offsets = 0.05 * jax.random.normal(key, (n, 3), dtype) * jnp.array([1.0, 1.0, 0.0], dtype)
    states = jax.vmap(lambda dp: qj.State.create(position=start + dp))(offsets)
    gains = batch.broadcast(qj.Gains.create(Kp=10.0, Kd=8.5, Ki=0.5, Kr=2.0, Kw=0.5), n)
    return batch.Worlds(state=states, gains=gains)


def quadjax_case(engine_name: str, ground: bool, mode: str, n: int, steps: int, repeats: int,
                 dt: float, unroll: int = 1, block: int = 32, num_warps: int = 1,
                 shard: bool = False, scene_options: dict | None = None, checkpoint="auto") -> dict:
    scene = qj.Scene(ground=ground, **(scene_options or {}))
    fused = engine_name.endswith("-fused")  # quadjax.fused: the closed loop as one scalar step
    kernel = engine_name.endswith("-kernel")  # quadjax.kernels: all steps in one Pallas kernel
    if engine_name == "mjx-warp":  # MuJoCo Warp's kernels (forward only), contacts sized for n worlds
        engine = qj.MjxEngine(scene=scene, impl="warp", max_worlds=n)
    else:
        engine = qj.get_engine(engine_name.removesuffix("-fused").removesuffix("-kernel"), scene=scene)
    model = engine.build(qj.IRIS, dt)
    backends = (qj.NonlinearController(trajectory=str(TRAJECTORY), Ki=0.5, Kr=2.0),)
    worlds = _worlds(n, jnp.float32)
    run_kernel = batch._kernel_rollout(engine, backends, steps, dict(
        record_states=False, record_statistics=False, block=block, num_warps=num_warps), None)

    if shard:  # the worlds split over every local device (batch.rollout's mesh), inputs placed there
        worlds = batch._place(worlds, batch._mesh())

    def fly(gains, worlds):
        if kernel:
            return run_kernel(model, worlds.replace(gains=gains))[1].outcome

        def one(world, g):
            m, s0 = batch.init_world(engine, model, backends, world.replace(gains=g))
            _, r = sim.rollout(engine, m, backends, s0, steps, record_states=False,
                               record_statistics=False, checkpoint=checkpoint if mode == "grad" else False,
                               unroll=unroll, fused=fused)
            return r.outcome
        return jax.vmap(one)(worlds, gains)

    if mode == "forward":
        fn = jax.jit(lambda g, w: fly(g, w).rms_position_error)
    else:
        fn = jax.jit(jax.value_and_grad(lambda g, w: jnp.mean(fly(g, w).rms_position_error)))
    t0 = time.perf_counter()
    compiled = fn.lower(worlds.gains, worlds).compile()
    compile_s = time.perf_counter() - t0
    kernels = kernels_per_step(compiled.as_text()) if jax.devices()[0].platform != "cpu" else None
    try:  # XLA's own accounting of the compiled call: temporaries + arguments + outputs
        mem = compiled.memory_analysis()
        memory_mb = (mem.temp_size_in_bytes + mem.argument_size_in_bytes + mem.output_size_in_bytes) / 2**20
    except Exception:
        memory_mb = None
    times, finite = [], True
    for _ in range(repeats + 1):
        t0 = time.perf_counter()
        out = jax.block_until_ready(compiled(worlds.gains, worlds))
        times.append(time.perf_counter() - t0)
    leaves = jax.tree_util.tree_leaves(out)
    finite = bool(all(np.isfinite(np.asarray(x)).all() for x in leaves))
    best = min(times[1:])
    return dict(peer="quadjax", engine=engine_name, ground=ground, mode=mode, batch=n, steps=steps,
                compile_s=round(compile_s, 3), best_s=best, steps_per_s=n * steps / best,
                kernels_per_step=kernels, finite=finite, unroll=unroll,
                **(dict(checkpoint=checkpoint) if mode == "grad" else {}),
                devices=len(jax.devices()) if shard else 1,
                **(dict(block=block, num_warps=num_warps) if kernel else {}),
                memory_mb=None if memory_mb is None else round(memory_mb, 1))


# --------------------------------------------------------------------------- crazyflow case
def crazyflow_case(n: int, steps: int, repeats: int) -> dict:
    device = "gpu" if jax.devices()[0].platform == "gpu" else "cpu"
    cf = _CrazyflowSim(n_worlds=n, n_drones=1, control="state", device=device)  # Mellinger state control
    cmd = np.zeros((n, 1, 16), np.float32)
    cmd[..., 2] = 1.0  # hover 1 m up
    cmd[..., 12] = 1.0  # qw of the (xyzw) quaternion
    cf.state_control(jnp.asarray(cmd))
    # two warm-up calls: the first output flips a static flag of crazyflow's data
    # (core.mjx_synced), so the second call compiles once more
    t0 = time.perf_counter()
    for _ in range(2):
        cf.step(steps)
        jax.block_until_ready(cf.data)
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        cf.step(steps)
        jax.block_until_ready(cf.data)
        times.append(time.perf_counter() - t0)
    best = min(times)
    pos = np.asarray(cf.data.states.pos)
    return dict(peer=f"crazyflow {CRAZYFLOW}", engine="crazyflow", ground=False, mode="forward",
                batch=n, steps=steps, compile_s=round(compile_s, 3), best_s=best,
                steps_per_s=n * steps / best, kernels_per_step=None,
                finite=bool(np.isfinite(pos).all()), freq_hz=cf.freq)


# ------------------------------------------------------------------------------------ main
def _steps_for(engine: str, mode: str, n: int, args) -> int:
    steps = args.steps if not engine.startswith("mjx") else args.mjx_steps
    if mode == "grad":
        steps = min(steps, args.grad_steps)
    return steps


def table(records: list[dict]) -> str:
    head = f"{'peer/engine':<22}{'ground':>7}{'mode':>9}{'batch':>9}{'steps':>7}{'compile s':>11}{'steps/s':>12}{'kern':>6}"
    rows = [head, "-" * len(head)]
    for r in records:
        label = r["engine"] if r["peer"] == "quadjax" else r["peer"]
        rows.append(f"{label:<22}{('on' if r['ground'] else 'off'):>7}{r['mode']:>9}{r['batch']:>9}"
                    f"{r['steps']:>7}{r['compile_s']:>11.2f}{r['steps_per_s']:>12.3g}"
                    f"{(r['kernels_per_step'] if r['kernels_per_step'] is not None else '-'):>6}")
    return "\n".join(rows)


def plot(records: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    keys = sorted({(r["peer"], r["engine"], r["ground"], r["mode"]) for r in records})
    for peer, engine, ground, mode in keys:
        rs = sorted((r for r in records if (r["peer"], r["engine"], r["ground"], r["mode"]) ==
                     (peer, engine, ground, mode)), key=lambda r: r["batch"])
        label = (engine if peer == "quadjax" else peer) + (", ground" if ground else "") + (
            f", {mode}" if mode != "forward" else "")
        ax.loglog([r["batch"] for r in rs], [r["steps_per_s"] for r in rs], "o-", label=label)
    ax.set_xlabel("worlds per call")
    ax.set_ylabel("closed-loop steps/s")
    ax.set_title(title, fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batches", type=int, nargs="+", default=[1, 16, 256, 4096, 16384])
    p.add_argument("--engines", nargs="+", default=["rigid-fused", "rigid", "mjx"],
                   choices=["rigid-kernel", "rigid-fused", "rigid", "mjx", "mjx-warp"],
                   help="rigid-fused: the rigid engine through quadjax.fused (sim.rollout(fused=True)); "
                        "rigid-kernel: through quadjax.kernels (one Pallas kernel; GPU only); "
                        "mjx-warp: MjxEngine(impl='warp'), MuJoCo Warp (forward only; needs warp-lang)")
    p.add_argument("--shard", action="store_true",
                   help="split the worlds over every local device, as batch.rollout does (on a CPU "
                        "with --cpu-devices, one device per core by default)")
    p.add_argument("--cpu-devices", type=int, default=None,
                   help="CPU devices to create (quadjax.use_cpu_cores; default with --shard: one per core)")
    p.add_argument("--scene", nargs="*", default=[], metavar="KEY=VALUE",
                   help="qj.Scene options for every quadjax case, e.g. contact=pairs solver=CG "
                        "solver_iterations=1")
    p.add_argument("--block", type=int, default=32, help="worlds per program, rigid-kernel")
    p.add_argument("--num-warps", type=int, default=1, help="warps per program, rigid-kernel")
    p.add_argument("--grounds", nargs="+", default=["off", "on"], choices=["on", "off"])
    p.add_argument("--modes", nargs="+", default=["forward", "grad"], choices=["forward", "grad"])
    p.add_argument("--steps", type=int, default=500, help="steps per call, rigid engine")
    p.add_argument("--mjx-steps", type=int, default=100, help="steps per call, MJX engine")
    p.add_argument("--grad-steps", type=int, default=100, help="at most this many steps for grad")
    p.add_argument("--grad-max-batch", type=int, default=16384)
    p.add_argument("--mjx-max-batch", type=int, default=None,
                   help="skip MJX above this batch (it is 20-50x slower than rigid)")
    p.add_argument("--crazyflow-steps", type=int, default=500)
    p.add_argument("--no-crazyflow", action="store_true")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--checkpoint", default="auto", choices=["auto", "pinned", "True"],
                   help="rematerialisation of the step for grad (sim.rollout's checkpoint; auto: pinned "
                        "for the rigid engine on a CPU, jax.checkpoint elsewhere)")
    p.add_argument("--unroll", type=int, default=1, help="scan unroll of the rigid engine's loop")
    p.add_argument("--dt", type=float, default=1.0 / 250.0)
    p.add_argument("--device-label", default=None)
    p.add_argument("--json", default=None)
    p.add_argument("--plot", default=None)
    args = p.parse_args(argv)
    if args.cpu_devices is not None or args.shard:  # before JAX's first computation
        qj.use_cpu_cores(args.cpu_devices)

    scene_options = {}
    for item in args.scene:
        key, _, value = item.partition("=")
        scene_options[key] = int(value) if value.isdigit() else value
    label = args.device_label or device_label()
    tag = "gpu" if jax.devices()[0].platform == "gpu" else "cpu"
    out_json = Path(args.json or ROOT / "benchmarks" / "results" / f"throughput_{tag}.json")
    out_png = Path(args.plot or out_json.with_suffix(".png"))
    out_json.parent.mkdir(parents=True, exist_ok=True)
    print(f"device: {label}; jax {jax.__version__}; quadjax commit {_commit()}; crazyflow: {CRAZYFLOW}",
          flush=True)

    records = []

    def save():
        meta = dict(device=label, jax=jax.__version__, commit=_commit(), crazyflow=CRAZYFLOW,
                    scene=scene_options,
                    dt=args.dt, date=time.strftime("%Y-%m-%d %H:%M:%S"), argv=sys.argv[1:])
        out_json.write_text(json.dumps(dict(meta=meta, records=records), indent=1))

    for n in args.batches:
        if _CrazyflowSim is not None and not args.no_crazyflow:
            try:
                records.append(crazyflow_case(n, args.crazyflow_steps, args.repeats))
            except Exception as exc:  # report, keep going
                print(f"crazyflow batch {n} failed: {type(exc).__name__}: {exc}", flush=True)
            print(table(records[-1:]).splitlines()[-1], flush=True)
        for engine in args.engines:
            if engine.startswith("mjx") and args.mjx_max_batch and n > args.mjx_max_batch:
                continue
            for ground in args.grounds:
                for mode in args.modes:
                    if mode == "grad" and (n > args.grad_max_batch or engine == "mjx-warp"):
                        continue  # MuJoCo Warp has no reverse mode
                    if (mode == "grad" and engine == "mjx" and args.shard and len(jax.devices()) > 1
                            and jax.devices()[0].platform == "cpu"):
                        print("mjx grad skipped with --shard on CPU devices: it hangs in jaxlib's LAPACK "
                              "kernels (quadjax.devices docstring)", flush=True)
                        continue
                    steps = _steps_for(engine, mode, n, args)
                    try:
                        rec = quadjax_case(engine, ground == "on", mode, n, steps, args.repeats, args.dt,
                                           unroll=args.unroll if engine.startswith("rigid") else 1,
                                           block=args.block, num_warps=args.num_warps,
                                           shard=args.shard, scene_options=scene_options,
                                           checkpoint=True if args.checkpoint == "True" else args.checkpoint)
                    except Exception as exc:
                        print(f"{engine} ground={ground} {mode} batch {n} failed: "
                              f"{type(exc).__name__}: {str(exc)[:300]}", flush=True)
                        continue
                    records.append(rec)
                    print(table([rec]).splitlines()[-1], flush=True)
                    save()
    save()
    print()
    print(table(records))
    _ratios(records)
    plot(records, out_png, f"quadjax closed loop, {label}, commit {_commit()}")
    print(f"\nwrote {out_json} and {out_png}")
    return 0


def _ratios(records: list[dict]) -> None:
    cf = {r["batch"]: r["steps_per_s"] for r in records if r["engine"] == "crazyflow"}
    if not cf:
        return
    print("\nratio to crazyflow at the same batch (forward):")
    for r in records:
        if r["peer"] == "quadjax" and r["mode"] == "forward" and r["batch"] in cf:
            print(f"  {r['engine']:<6} ground {'on ' if r['ground'] else 'off'} batch {r['batch']:>8}: "
                  f"{r['steps_per_s'] / cf[r['batch']]:8.2f}x")


if __name__ == "__main__":
    raise SystemExit(main())
