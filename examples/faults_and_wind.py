#!/usr/bin/env python
"""The relay manoeuvre in turbulence, then a rotor failure at t = 2 s: the hexacopter survives,
the Iris does not.

Four flights of the relay (the tutorial's trajectory, pitching close to 90 degrees) in the same
turbulent wind (Dryden, or ``--gusts`` for the Gauss-Markov gust), on the rigid engine:

1. the Iris, no fault (the tutorial's controller: Ki 0.5, Kr 2);
2. the hexacopter, no fault, and 3. the hexacopter with one rotor out from 2 s, both with the
   fault-tolerant controller (``NonlinearController(fault_tolerant=True)``: the rotor-out
   allocation table, the heading given up while a rotor is reported out; docs/faults.md) and the
   tutorial's gains scaled to the hexacopter's mass and inertia;
4. the Iris with the same failure: three rotors cannot hold it; it tilts over and falls, and the
   loop's health says so.

Writes one figure (paths, errors, altitude, the hexacopter's rotor speeds and heading, the wind)
and prints each flight's errors and health events.

    python examples/faults_and_wind.py
    python examples/faults_and_wind.py --rotor-out 3 2.0 --detection-delay 0.25 --dryden 15 10 --plot /tmp/faults.png

The options are spelled as ``quadjax fly``'s (``--wind``, ``--gusts``, ``--dryden``, ``--seed``,
``--rotor-out``, ``--detection-delay``), which flies one of these flights from the shell.
"""

from __future__ import annotations

import argparse
import math
import time

#: The tutorial's gains scaled to the hexacopter: Kp, Kd, Ki by its mass over the Iris' (1.6),
#: Kr, Kw by its inertia over the Iris' (about 2).
HEX_GAINS = dict(Kp=16.0, Kd=13.6, Ki=0.8, Kr=4.0, Kw=1.0)
IRIS_GAINS = dict(Ki=0.5, Kr=2.0)


def turbulence(qj, key, mean, args):
    """The wind every flight meets: the one place to change it. Dryden turbulence (MIL-F-8785C's
    low-altitude model, ``--dryden W20 ALTITUDE``: W20 m/s at 20 ft, at ALTITUDE m;
    ``quadjax.wind.Wind.dryden``) by default, or with ``--gusts STD`` the Gauss-Markov gust (m/s
    per axis, 2 s correlation time)."""
    if args.gusts is not None:
        return qj.wind.Wind.create(mean=mean, gust_std=args.gusts, gust_time_constant=2.0, key=key)
    w20, altitude = args.dryden
    return qj.wind.Wind.dryden(mean=mean, w20=w20, altitude=altitude, key=key)


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--trajectory", default="relay_90deg", help="Pegasus-format CSV or built-in trajectory name")
    parser.add_argument("--rotor-out", nargs=2, type=float, default=(0, 2.0), metavar=("ROTOR", "TIME"),
                        help="rotor ROTOR (0-based, each vehicle's order) fails at TIME s")
    parser.add_argument("--detection-delay", type=float, default=0.0, help="s until the ESC telemetry reports it")
    parser.add_argument("--wind", type=float, nargs=3, default=(2.0, 1.0, 0.0), metavar=("E", "N", "U"),
                        help="mean wind, m/s (ENU)")
    gusts = parser.add_mutually_exclusive_group()
    gusts.add_argument("--dryden", type=float, nargs=2, default=(10.0, 10.0), metavar=("W20", "ALTITUDE"),
                       help="Dryden turbulence: W20 the wind speed at 20 ft (m/s), at ALTITUDE m")
    gusts.add_argument("--gusts", type=float, default=None, metavar="STD",
                       help="fly the Gauss-Markov gust of this standard deviation per axis (m/s) instead of Dryden")
    parser.add_argument("--seed", type=int, default=0, help="the turbulence's PRNG seed (0 to 2**32 - 1)")
    parser.add_argument("--quick", action="store_true", help="fly 4 s only (for tests)")
    parser.add_argument("--plot", default="results/faults_and_wind.png", help="figure to write")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing --plot file")
    args = parser.parse_args(argv)
    rotor, args.time = args.rotor_out
    if rotor not in (0, 1, 2, 3):
        parser.error(f"--rotor-out's ROTOR must be one the Iris has too (0..3); got {rotor:g}")
    args.rotor = int(rotor)
    if not (math.isfinite(args.time) and args.time >= 0):
        parser.error(f"--rotor-out's TIME must be a finite number of seconds >= 0; got {args.time}")
    if not (math.isfinite(args.detection_delay) and args.detection_delay >= 0):
        parser.error(f"--detection-delay must be a finite number of seconds >= 0; got {args.detection_delay}")
    if not all(math.isfinite(w) for w in args.wind):
        parser.error(f"--wind must be three finite numbers (m/s); got {list(args.wind)}")
    if args.gusts is not None and not (math.isfinite(args.gusts) and args.gusts >= 0):
        parser.error(f"--gusts must be a finite number >= 0 (m/s); got {args.gusts}")
    w20, altitude = args.dryden
    if not (math.isfinite(w20) and w20 >= 0):
        parser.error(f"--dryden's W20 must be a finite number >= 0 (m/s); got {w20}")
    if not (math.isfinite(altitude) and 0 < altitude <= 304.8):
        parser.error(f"--dryden's ALTITUDE must be in (0, 304.8] m (the Dryden low-altitude model's range); got {altitude}")
    if not 0 <= args.seed <= 2**32 - 1:
        parser.error(f"--seed must be between 0 and 2**32 - 1 (a PRNG key's 32 bits); got {args.seed}")
    from quadjax.files import figure_path  # no JAX: refuse an unwritable output before any work

    try:
        args.plot = figure_path(args.plot, overwrite=args.overwrite, what="--plot", overwrite_hint="--overwrite")
    except (OSError, ValueError) as e:
        parser.error(str(e))

    import quadjax as qj

    qj.fast_cpu_compile()  # short flights on the CPU are mostly compile time (docs/cold_start.md)
    import jax
    import numpy as np

    from quadjax import batch
    from quadjax.faults import Faults

    t_start = time.perf_counter()
    reference = qj.load_csv(args.trajectory)
    dt = qj.constants.DT
    duration = 4.0 if args.quick else float(reference.t[-1]) + 2.0
    steps = int(round(duration / dt))
    engine = qj.RigidEngine(qj.Scene(ground=True))
    start = qj.State.create(np.asarray(reference.p[0]))
    wind = turbulence(qj, jax.random.PRNGKey(args.seed), tuple(args.wind), args)

    def fly(vehicle, controller, schedules):
        """Each schedule (None: no fault) flown in the same wind; states and commands recorded."""
        model = engine.build(vehicle, dt)
        n = len(schedules)
        never = Faults.create(vehicle, failure_time=math.inf)
        worlds = batch.Worlds(state=batch.broadcast(start, n), wind=batch.broadcast(wind, n),
                              faults=batch.stack([never if f is None else f for f in schedules]))
        _, out = batch.rollout(engine, model, (controller,), worlds, steps, fused=False, record_states=True,
                               record_statistics=True)
        return out

    fail = dict(time=args.time, detection_delay=args.detection_delay)
    hexa = fly(qj.HEXACOPTER, qj.NonlinearController(trajectory=reference, fault_tolerant=True, **HEX_GAINS),
               [None, Faults.rotor_out(qj.HEXACOPTER, args.rotor, **fail)])
    iris = fly(qj.IRIS, qj.NonlinearController(trajectory=reference, **IRIS_GAINS),
               [None, Faults.rotor_out(qj.IRIS, args.rotor, **fail)])
    t_fly = time.perf_counter() - t_start

    flights = {  # name -> (rollout, world)
        "Iris": (iris, 0), "hexacopter": (hexa, 0),
        f"hexacopter, rotor {args.rotor} out": (hexa, 1), f"Iris, rotor {args.rotor} out": (iris, 1)}
    time_s = np.arange(steps) * dt
    summary = {"steps": steps, "dt": dt, "fail_time": args.time, "rotor": args.rotor, "flights": {}}
    for name, (out, i) in flights.items():
        ep = np.linalg.norm(np.asarray(out.statistics[0].ep[i]), axis=-1)
        events = {e: round(int(getattr(out.health, e)[i]) * dt, 3) for e in qj.health.EVENTS
                  if int(getattr(out.health, e)[i]) >= 0}
        summary["flights"][name] = {"rms_m": float(np.sqrt(np.mean(ep**2))), "max_m": float(ep.max()),
                                    "final_z_m": float(np.asarray(out.states.position[i, -1, 2])),
                                    "events_s": events, "diverged": bool(out.outcome.diverged[i])}
        shown = ", ".join(f"{k} at {v:.2f} s" for k, v in events.items()) or "none"
        print(f"{name:<26} RMS error {summary['flights'][name]['rms_m']:.3f} m, max {ep.max():.3f} m; "
              f"health events: {shown}")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from quadjax.plotting import save_figure

    colors = {"Iris": "tab:blue", "hexacopter": "tab:green", f"hexacopter, rotor {args.rotor} out": "tab:orange",
              f"Iris, rotor {args.rotor} out": "tab:red"}
    ref_p = np.asarray(reference.p)
    ref_t = np.asarray(reference.t)
    fig, ax = plt.subplots(2, 3, figsize=(16, 9.5))
    gusts = (f"Gauss-Markov gusts {args.gusts:g} m/s" if args.gusts is not None else
             f"Dryden turbulence (W20 {args.dryden[0]:g} m/s at {args.dryden[1]:g} m)")
    title = (f"Relay in wind ({args.wind[0]:g}, {args.wind[1]:g}, {args.wind[2]:g}) m/s + {gusts}; "
             f"rotor {args.rotor} out at {args.time:g} s" + (f" (reported {args.detection_delay:g} s later)" if args.detection_delay else ""))
    fig.suptitle(title)

    a = ax[0, 0]
    a.plot(ref_p[:, 0], ref_p[:, 2], "k--", lw=1, label="reference")
    for name, (out, i) in flights.items():
        p = np.asarray(out.states.position[i])
        a.plot(p[:, 0], p[:, 2], color=colors[name], lw=1.2, label=name)
        k = int(round(args.time / dt))
        if "out" in name and k < steps:
            a.plot(p[k, 0], p[k, 2], "x", color=colors[name], ms=9)
    a.set(xlabel="x (east) [m]", ylabel="z (up) [m]", title="side view (x: the failure)")
    a.legend(fontsize=8)
    a.grid(alpha=0.3)

    a = ax[0, 1]
    for name, (out, i) in flights.items():
        a.semilogy(time_s, np.maximum(np.linalg.norm(np.asarray(out.statistics[0].ep[i]), axis=-1), 1e-4),
                   color=colors[name], lw=1.2, label=name)
    a.axhline(0.5, color="k", ls=":", lw=1, label="0.5 m")
    a.axvline(args.time, color="gray", lw=0.8)
    a.set(xlabel="time [s]", ylabel="position error [m]", title="tracking error")
    a.legend(fontsize=8)
    a.grid(alpha=0.3, which="both")

    a = ax[0, 2]
    a.plot(ref_t, ref_p[:, 2], "k--", lw=1, label="reference")
    for name, (out, i) in flights.items():
        a.plot(time_s, np.asarray(out.states.position[i, :, 2]), color=colors[name], lw=1.2, label=name)
        ground = int(out.health.ground[i])
        if ground >= 0:
            a.plot(ground * dt, float(out.states.position[i, ground, 2]), "v", color=colors[name], ms=9)
    a.axvline(args.time, color="gray", lw=0.8)
    a.set(xlabel="time [s]", ylabel="altitude z [m]", title="altitude (triangle: health's ground event)",
          xlim=(0, duration))
    a.legend(fontsize=8)
    a.grid(alpha=0.3)

    a = ax[1, 0]
    w = np.asarray(hexa.rotor_ref[1])
    opposite = (args.rotor + 3) % 6
    for r in sorted(range(w.shape[1]), key=lambda r: r == args.rotor):  # the failed one drawn last, dashed
        style = dict(color="k", ls="--", lw=1.4) if r == args.rotor else dict(lw=1.6 if r == opposite else 0.9)
        a.plot(time_s, w[:, r], **style,
               label=f"rotor {r}" + (" (failed)" if r == args.rotor else " (opposite)" if r == opposite else ""))
    a.axhline(float(qj.HEXACOPTER.max_rotor_speed[0]), color="k", ls=":", lw=1)
    a.axvline(args.time, color="gray", lw=0.8)
    a.set(xlabel="time [s]", ylabel="commanded rotor speed [rad/s]",
          title=f"hexacopter, rotor {args.rotor} out: re-allocated")
    a.legend(fontsize=7, ncol=2)
    a.grid(alpha=0.3)

    a = ax[1, 1]
    for name, (out, i) in flights.items():
        q = np.asarray(out.states.attitude[i])  # [x, y, z, w]
        tilt = np.degrees(np.arccos(np.clip(1 - 2 * (q[:, 0] ** 2 + q[:, 1] ** 2), -1, 1)))
        a.plot(time_s, tilt, color=colors[name], lw=1.0, label=name)
    a.axhline(90.0, color="k", ls=":", lw=1)
    a.axvline(args.time, color="gray", lw=0.8)
    a.set(xlabel="time [s]", ylabel="tilt of the body z axis [deg]", title="tilt (health's bound: 90 deg)")
    a.legend(fontsize=8, loc="center right")
    a.grid(alpha=0.3)
    b = a.twinx()
    wz = np.asarray(hexa.states.angular_velocity[1, :, 2])
    b.plot(time_s, wz, color=colors[f"hexacopter, rotor {args.rotor} out"], ls="--", lw=0.9)
    b.set_ylabel("hexacopter (rotor out) yaw rate [rad/s], dashed")

    a = ax[1, 2]
    # the wind every flight met, stepped again by the process the loop steps (quadjax.wind.step;
    # the same key and counter give the same gusts)
    def wind_step(w, _):
        return qj.wind.step(w, np.float32(dt)), w.velocity

    _, speeds = jax.lax.scan(wind_step, wind, None, length=steps)
    speeds = np.asarray(speeds)
    for c, label in enumerate(("east", "north", "up")):
        a.plot(time_s, speeds[:, c], lw=0.9, label=label)
    a.set(xlabel="time [s]", ylabel="wind velocity [m/s]", title=f"the wind ({gusts})")
    a.legend(fontsize=8)
    a.grid(alpha=0.3)

    fig.tight_layout()
    written = save_figure(fig, args.plot, overwrite=args.overwrite)
    plt.close(fig)
    summary["plot"] = written
    print(f"flew {len(flights)} flights of {steps} steps in {t_fly:.1f} s (compile included); figure: {written}")
    return summary


if __name__ == "__main__":
    main()
