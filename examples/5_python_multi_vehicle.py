#!/usr/bin/env python
"""Two Iris in one world flying mirrored relay manoeuvres (Pegasus' multi-vehicle example).

Both take off from the ground (y = -1.5 and y = +1.5) and fly the project's relay and its mirror
image in one MJX model with two free bodies (they would collide if they met). Writes one
statistics npz per vehicle and a plot of both paths and their distance.

    python examples/5_python_multi_vehicle.py [--no-contacts]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--results-dir", default="results",
                        help="folder for statistics_1.npz, statistics_2.npz and multi_vehicle.png")
    parser.add_argument("--no-contacts", action="store_true", help="vehicles pass through each other")
    parser.add_argument("--overwrite", action="store_true", help="replace existing output files")
    args = parser.parse_args()
    from quadjax.files import output_path  # no JAX: refuse unwritable outputs before any work

    out = Path(args.results_dir)
    try:
        for name in ("statistics_1.npz", "statistics_2.npz", "multi_vehicle.png"):
            output_path(out / name, overwrite=args.overwrite, overwrite_hint="--overwrite")
    except (OSError, ValueError) as e:
        parser.error(str(e))

    import numpy as np

    import quadjax as qj
    from quadjax.plotting import plot_vehicles

    # A short run on the CPU is mostly compile time: quick XLA CPU compiles for this process
    # (before the first JAX computation; a no-op on accelerators, see docs/cold_start.md)
    qj.fast_cpu_compile()

    trajectories = ["relay_90deg", "relay_90deg_mirrored"]  # built-in trajectories, by name
    scene = qj.Scene(ground=True, vehicle_contacts=not args.no_contacts)
    drones = []
    for i, (traj, y) in enumerate(zip(trajectories, (-1.5, 1.5))):
        ctrl = qj.NonlinearController(trajectory=str(traj), results_file=str(out / f"statistics_{i + 1}.npz"),
                                      Ki=[0.5] * 3, Kr=[2.0] * 3)
        drones.append(qj.Multirotor(f"/World/quadrotor{i + 1}", qj.ROBOTS["Iris"], i, [2.3, y, 0.07],
                                    [0.0, 0.0, 0.0, 1.0], config=qj.MultirotorConfig(backends=[ctrl], scene=scene)))
    world = qj.World(drones)
    duration = float(qj.load_csv(trajectories[0]).duration) + 2.0
    t0 = time.perf_counter()
    _, result = world.run(duration=duration)
    wall = time.perf_counter() - t0
    paths = world.stop(result, overwrite=args.overwrite)
    stats = [world.statistics(result, i) for i in range(len(drones))]
    for i, s in enumerate(stats):
        err = np.linalg.norm(np.asarray(s.ep), axis=1)
        print(f"vehicle {i + 1}: RMS position error {np.sqrt(np.mean(err**2)):.3f} m, final {err[-1]:.3f} m")
    png = plot_vehicles(stats, out / "multi_vehicle.png", ["quadrotor1", "quadrotor2"],
                        title="two Iris, mirrored relay manoeuvres", overwrite=args.overwrite)
    print(f"{len(drones)} vehicles, {duration:.1f} s in {wall:.2f} s (compile included); "
          f"diverged: {bool(result.diverged)}")
    print(f"statistics: {', '.join(paths)}; plot: {png}")


if __name__ == "__main__":
    main()
