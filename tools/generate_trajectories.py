"""Generate the reference trajectories quadjax ships, in Pegasus' CSV format.

Run from anywhere::

    python tools/generate_trajectories.py [--overwrite]

It writes, into the package data folder ``quadjax/data/trajectories/``,

* ``relay_90deg.csv`` / ``relay_90deg_mirrored.csv``: a 4 s take-off from the tutorial's spawn
  point (2.3, -1.5, 0.07) to 8 m, then the aggressive relay manoeuvre that pitches the Iris to
  about 87 degrees; and its reflection in the plane y = 0 (for a second vehicle);
* ``ellipse.csv``: two laps of a 2 m x 1 m ellipse at 1.5 m with a 0.3 m vertical wave;
* ``back_and_forth_slow.csv`` / ``back_and_forth_fast.csv``: three out-and-back strokes of 2 m
  along x,

and prints a feasibility table for the Iris (mass 1.5 kg, maximum thrust 41.4 N). All of them are
designed by :mod:`quadjax.minsnap`; none is derived from Pegasus' data.
"""

from __future__ import annotations

import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
OUT = HERE.parent / "quadjax" / "data" / "trajectories"

try:
    from quadjax import minsnap
except ImportError:  # running from a source checkout without an install
    sys.path.insert(0, str(HERE.parent))
    from quadjax import minsnap


def build_all() -> dict[str, dict]:
    """The shipped designs, by file stem."""
    return {
        # The tutorial's scenario: take off from the spawn point on the ground (2.3, -1.5, 0.07)
        # to 8 m in 4 s, then the relay manoeuvre (the mirrored copy starts at y = +1.5).
        "relay_90deg": minsnap.concatenate(
            minsnap.takeoff((2.3, -1.5, 0.07), (2.3, -1.5, 8.0), 4.0), minsnap.relay_manoeuvre()),
        "relay_90deg_mirrored": minsnap.concatenate(
            minsnap.takeoff((2.3, 1.5, 0.07), (2.3, 1.5, 8.0), 4.0), minsnap.relay_manoeuvre(mirror=True)),
        "ellipse": minsnap.ellipse(center=(0.0, 0.0, 1.5), semi_axes=(2.0, 1.0), laps=2,
                                   lap_time=4.0, ramp_time=2.0, z_amplitude=0.3,
                                   z_cycles_per_lap=2),
        "back_and_forth_slow": minsnap.back_and_forth("x", 2.0, "slow", 3),
        "back_and_forth_fast": minsnap.back_and_forth("x", 2.0, "fast", 3),
    }


def main() -> None:
    import argparse

    parser = argparse.ArgumentParser(description="Write the built-in trajectories (Pegasus CSVs).")
    parser.add_argument("--overwrite", action="store_true", help="replace existing CSVs")
    overwrite = parser.parse_args().overwrite
    header = (f"{'file':<26}{'duration s':>11}{'max |v| m/s':>13}{'max |a| m/s2':>14}"
              f"{'max tilt deg':>14}{'max thrust N':>14}{'of max':>8}")
    print(header)
    print("-" * len(header))
    for name, sampled in build_all().items():
        path = OUT / f"{name}.csv"
        minsnap.write_pegasus_csv(path, sampled, overwrite=overwrite)
        s = minsnap.trajectory_summary(sampled, mass=minsnap.IRIS_MASS)
        share = s["max_thrust"] / minsnap.IRIS_MAX_THRUST
        print(f"{path.name:<26}{s['duration']:>11.2f}{s['max_speed']:>13.2f}"
              f"{s['max_acceleration']:>14.2f}{s['max_tilt_deg']:>14.1f}{s['max_thrust']:>14.1f}"
              f"{share:>8.0%}")
    print(f"(Iris: mass {minsnap.IRIS_MASS} kg, maximum thrust {minsnap.IRIS_MAX_THRUST:.1f} N)")


if __name__ == "__main__":
    main()
