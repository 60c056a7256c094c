#!/usr/bin/env python
"""The relay manoeuvre flown on what the Iris measures: IMU, GPS, barometer and magnetometer
feed an error-state EKF, and the geometric controller flies on its estimate.

1. One flight on the estimate, beside the same flight on the true state: plots of truth,
   estimate and measurements (GPS fixes, barometric height), and of the estimator's errors.
2. A Monte Carlo over noise seeds (every world its own sensor noise): the tracking error on the
   estimate against the truth-flown one, and the estimator's errors.

    python examples/sensors_estimation.py
    python examples/sensors_estimation.py --seeds 1000 --no-gps-walk --plot /tmp/est.png
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--trajectory", default="relay_90deg", help="Pegasus-format CSV or built-in trajectory name")
    parser.add_argument("--seeds", type=int, default=100, help="noise seeds of the Monte Carlo")
    parser.add_argument("--no-gps-walk", action="store_true",
                        help="turn the GPS bias random walk off (PX4's default makes the fix wander ~0.6 m in 9 s)")
    parser.add_argument("--out", default="results/sensors_estimation.npz",
                        help="npz of the first seed's flight and every seed's errors (empty: none; .npz appended if missing)")
    parser.add_argument("--plot", default="results/sensors_estimation.png", help="plot to write (empty: none)")
    parser.add_argument("--overwrite", action="store_true", help="replace existing --out / --plot files")
    args = parser.parse_args(argv)
    if args.seeds < 1:
        parser.error(f"--seeds must be at least 1; got {args.seeds}")
    from quadjax.files import figure_path, output_path  # no JAX: refuse unwritable outputs before any work

    try:
        args.out = args.out and output_path(args.out, suffix=".npz", overwrite=args.overwrite, what="--out",
                                            overwrite_hint="--overwrite")
        args.plot = args.plot and figure_path(args.plot, overwrite=args.overwrite, what="--plot",
                                              overwrite_hint="--overwrite")
    except (OSError, ValueError) as e:
        parser.error(str(e))

    import jax
    import numpy as np

    import quadjax as qj
    from quadjax import backends, batch, metrics, sensors, sim
    from quadjax.estimators import ekf

    qj.fast_cpu_compile()
    t0 = time.perf_counter()
    engine = qj.RigidEngine(qj.Scene())
    model = engine.build(qj.IRIS)
    controller = qj.NonlinearController(trajectory=args.trajectory, model=qj.IRIS, Ki=0.5, Kr=2.0)
    traj = controller.init(qj.IRIS).params.trajectory
    start = qj.State.create(np.asarray(traj.p[0]))
    steps = int(round(float(traj.t[-1] - traj.t[0]) / float(model.dt)))
    gps = sensors.GpsParams(xy_random_walk=0.0, z_random_walk=0.0) if args.no_gps_walk else True
    suite = sensors.SensorSuite.create(gps=gps)
    flier = backends.chain(ekf(suite), controller)  # the estimator's output is the controller's input

    # 1. one flight on the estimate, recorded
    s0 = sim.init(engine, model, (flier,), start, sensors=suite, key=jax.random.PRNGKey(0))
    watch = dict(estimate=metrics.estimates(), readings=metrics.sensor_readings(),
                 errors=metrics.estimation_errors())
    fly = jax.jit(lambda s: sim.rollout(engine, model, (flier,), s, steps, metrics=watch))
    _, flown = fly(s0)
    truth_flight = jax.jit(lambda s: sim.rollout(engine, model, (controller,), s, steps))(
        sim.init(engine, model, (controller,), start))[1]
    t = np.arange(steps) * float(model.dt)
    true_p = np.asarray(flown.states.position)
    est_p = np.asarray(flown.rows["estimate"][0])
    readings = flown.rows["readings"]
    fix = np.asarray(readings.gps.new)
    gps_p = np.asarray(readings.gps.position)
    baro_h = np.asarray(readings.barometer.pressure_altitude) - float(suite.origin.altitude)
    one = {k: float(v) for k, v in flown.metrics["errors"].items()}

    # 2. Monte Carlo over noise seeds
    worlds = batch.with_sensors(batch.Worlds(state=batch.broadcast(start, args.seeds)), suite,
                                jax.random.PRNGKey(1))
    _, on_truth = batch.rollout(engine, model, (controller,), worlds, steps, host=True)
    _, on_ekf = batch.rollout(engine, model, (flier,), worlds, steps, host=True,
                              metrics=dict(errors=metrics.estimation_errors()))
    e_truth = on_truth.outcome.rms_position_error
    e_ekf = on_ekf.outcome.rms_position_error
    keep = ~on_ekf.outcome.diverged  # a diverged world is reported, never averaged in
    errs = on_ekf.metrics["errors"]
    summary = dict(
        seeds=args.seeds, diverged=int((~keep).sum()), gps_walk=not args.no_gps_walk,
        rms_on_truth_m=float(np.mean(e_truth[keep])), rms_on_ekf_m=float(np.mean(e_ekf[keep])),
        rms_on_ekf_p95_m=float(np.percentile(e_ekf[keep], 95)),
        ratio=float(np.mean(e_ekf[keep]) / np.mean(e_truth[keep])),
        estimator_rms_position_m=float(np.mean(errs["rms_position"][keep])),
        estimator_max_position_m=float(np.max(errs["max_position"][keep])),
        estimator_rms_attitude_deg=float(np.degrees(np.mean(errs["rms_attitude"][keep]))),
        wall_s=time.perf_counter() - t0)
    print(f"one flight: RMS tracking {float(flown.outcome.rms_position_error):.3f} m on the EKF, "
          f"{float(truth_flight.outcome.rms_position_error):.3f} m on the truth; estimator RMS "
          f"{one['rms_position']:.3f} m, {np.degrees(one['rms_attitude']):.2f} deg")
    print(f"{args.seeds} noise seeds ({summary['diverged']} diverged): RMS tracking "
          f"{summary['rms_on_ekf_m']:.3f} m on the EKF (p95 {summary['rms_on_ekf_p95_m']:.3f}) vs "
          f"{summary['rms_on_truth_m']:.3f} m on the truth = {summary['ratio']:.2f}x; estimator RMS "
          f"{summary['estimator_rms_position_m']:.3f} m, {summary['estimator_rms_attitude_deg']:.2f} deg")

    if args.out:
        from quadjax.files import write_atomic

        arrays = dict(time=t, true_position=true_p, estimated_position=est_p, gps_position=gps_p,
                      gps_new=fix, baro_height=baro_h, rms_on_truth=e_truth, rms_on_ekf=e_ekf,
                      estimator_rms_position=errs["rms_position"], estimator_rms_attitude=errs["rms_attitude"])
        written = write_atomic(args.out, lambda f: np.savez(f, **arrays), overwrite=args.overwrite, suffix=".npz")
        print(f"wrote {written}")
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(2, 2, figsize=(12, 7), constrained_layout=True)
        for i, (ax, name) in enumerate(zip((axes[0, 0], axes[0, 1], axes[1, 0]), "xyz")):
            ax.plot(t, true_p[:, i], "k-", lw=1.5, label="truth")
            ax.plot(t, est_p[:, i], "C0-", lw=1, label="EKF estimate")
            ax.plot(t[fix], gps_p[fix, i], "C1.", ms=4, label="GPS fix")
            if name == "z":
                ax.plot(t, baro_h, "C2-", lw=0.5, alpha=0.6, label="barometric height")
            ax.set_xlabel("time [s]")
            ax.set_ylabel(f"{name} (ENU) [m]")
            ax.legend(fontsize=8)
        ax = axes[1, 1]
        ax.plot(t, np.linalg.norm(est_p - true_p, axis=1), "C0-", label="|p_est - p| [m]")
        ax.plot(t[fix], np.linalg.norm(gps_p[fix] - true_p[fix], axis=1), "C1.", ms=4, label="|p_gps - p| [m]")
        ax.set_xlabel("time [s]")
        ax.set_ylabel("position error [m]")
        ax.set_title(f"{args.seeds} seeds: tracking {summary['rms_on_ekf_m']:.3f} m on the EKF vs "
                     f"{summary['rms_on_truth_m']:.3f} m on the truth", fontsize=9)
        ax.legend(fontsize=8)
        from quadjax.plotting import save_figure

        print(f"wrote {save_figure(fig, args.plot, dpi=110, overwrite=args.overwrite)}")
    return summary


if __name__ == "__main__":
    main()
