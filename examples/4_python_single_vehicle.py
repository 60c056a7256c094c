#!/usr/bin/env python
"""Pegasus' "Create a Custom Controller" tutorial, in quadjax.

An Iris spawned on the ground at (2.3, -1.5, 0.07) flies the project's aggressive relay
manoeuvre (it pitches close to 90 degrees) with the geometric controller (Ki = 0.5, Kr = 2.0),
on MuJoCo MJX. Pegasus calls the backend from Isaac Sim's loop; here the whole flight is one
compiled ``lax.scan``. Writes ``results/single_statistics.npz`` (the seed's keys) and a plot.

    python examples/4_python_single_vehicle.py
    python examples/4_python_single_vehicle.py --trajectory path/to/pitch_relay_90_deg_2.csv
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
T_START = time.perf_counter()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--trajectory", default="relay_90deg",
                        help="Pegasus-format CSV or built-in trajectory name to fly")
    parser.add_argument("--results", default="results/single_statistics.npz", help="statistics npz to write")
    parser.add_argument("--plot", default="results/single_statistics.png", help="plot to write")
    parser.add_argument("--overwrite", action="store_true", help="replace existing --results / --plot files")
    parser.add_argument("--duration", type=float, default=None,
                        help="seconds to fly (none: the trajectory's length + 2 s)")
    parser.add_argument("--xla-defaults", action="store_true",
                        help="compile with XLA's default CPU options (slower compile, ~1.5x faster "
                             "warm flight) instead of quadjax.fast_cpu_compile()")
    args = parser.parse_args()
    from quadjax.files import figure_path, output_path  # no JAX: refuse unwritable outputs before any work

    try:
        args.results = output_path(args.results, suffix=".npz", overwrite=args.overwrite, what="--results",
                                   overwrite_hint="--overwrite")
        args.plot = figure_path(args.plot, overwrite=args.overwrite, what="--plot", overwrite_hint="--overwrite")
    except (OSError, ValueError) as e:
        parser.error(str(e))

    import quadjax as qj  # its modules load on first use; no JAX computation has run yet

    # A short run on the CPU is mostly compile time: ask XLA for quick CPU compiles in this process
    # (before the first JAX computation; a no-op on accelerators, see docs/cold_start.md).
    fast_compile = not args.xla_defaults and qj.fast_cpu_compile()
    import jax
    import numpy as np

    from quadjax import sim  # noqa: F401  (the simulation core: jax, mujoco and MJX)

    t_imports = time.perf_counter() - T_START

    # The custom backend, with the tutorial's gains (Ki and Kr lowered from the defaults).
    reference = qj.load_csv(args.trajectory)           # Pegasus CSV (reversed rows), validated
    controller = qj.NonlinearController(
        trajectory=reference,
        results_file=args.results,
        Ki=[0.5, 0.5, 0.5],
        Kr=[2.0, 2.0, 2.0],
    )
    config = qj.MultirotorConfig(backends=[controller])

    # Same arguments as Pegasus' Multirotor: prefix, robot, id, position (ENU), attitude [x, y, z, w]
    # (identity: Pegasus writes Rotation.from_euler("XYZ", [0, 0, 0]).as_quat()).
    drone = qj.Multirotor("/World/quadrotor1", qj.ROBOTS["Iris"], 0, [2.3, -1.5, 0.07],
                          [0.0, 0.0, 0.0, 1.0], config=config)
    duration = args.duration if args.duration is not None else float(reference.to_numpy()[-1, 0]) + 2.0

    sim_state = drone.start()                          # Pegasus: timeline.play() -> backend.start()
    t_setup = time.perf_counter() - T_START - t_imports
    t0 = time.perf_counter()
    _, result = drone.run(sim_state, duration=duration)  # compile + fly (one lax.scan)
    jax.block_until_ready(result)
    t_first = time.perf_counter() - t0
    t0 = time.perf_counter()
    _, result = drone.run(sim_state, duration=duration)  # already compiled
    jax.block_until_ready(result)
    t_warm = time.perf_counter() - t0
    t0 = time.perf_counter()
    paths = drone.stop(result, overwrite=args.overwrite)  # Pegasus: timeline.stop() -> backend.stop()

    from quadjax.plotting import plot_statistics

    stats = qj.sim.statistics_dict(result.statistics[0])
    err = np.linalg.norm(stats["ep"], axis=1)
    plot = plot_statistics(stats, args.plot, title=f"Iris, {Path(args.trajectory).name}", overwrite=args.overwrite)
    t_plot = time.perf_counter() - t0
    steps = err.shape[0]
    print(f"flew {steps} steps ({duration:.2f} s at {1 / drone.dt:.0f} Hz): "
          f"RMS position error {np.sqrt(np.mean(err**2)):.3f} m, max {err.max():.3f} m, "
          f"final {err[-1]:.3f} m, diverged: {bool(result.diverged)}")
    print(f"first run (compile + fly) {t_first:.2f} s, warm run {t_warm * 1e3:.1f} ms "
          f"({steps / t_warm:,.0f} steps/s), whole script {time.perf_counter() - T_START:.2f} s")
    print(f"phases [s]: imports {t_imports:.2f}, setup {t_setup:.2f}, first run {t_first:.2f}, "
          f"warm run {t_warm:.2f}, save + plot {t_plot:.2f}, whole script {time.perf_counter() - T_START:.2f} "
          f"(fast CPU compile: {'on' if fast_compile else 'off'})")
    print(f"statistics: {', '.join(paths)}; plot: {plot}")


if __name__ == "__main__":
    main()
