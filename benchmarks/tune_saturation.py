#!/usr/bin/env python
"""The documented tuning recipe with and without the saturation-margin term, on every check.

Each named run is ``benchmarks/tune_recipe.py`` with some arguments changed (``RUNS`` below):
it tunes, then flies the default gains, the tutorial's and the tuned ones on the held-out
checks of docs/tuning.md (ellipse and mirrored relay, 32 iid samples, key 1 or 2) and on 256
fresh samples (key 7) of the relay and the mirrored relay, where the recipe's rare failures
show. Results are kept per run name in ``--out`` (a run already there is replaced), and the
table of every run in the file is printed::

    python benchmarks/tune_saturation.py --runs sat10_k0 nomargin_k0 --out benchmarks/results/tune_saturation_cpu.json
    python benchmarks/tune_saturation.py --out benchmarks/results/tune_saturation_cpu.json   # the table only
    python benchmarks/tune_saturation.py --list                                              # the runs

Targets (issue 13, item 8): on every check, >= 40 % lower mean RMS position error than both the
default and the tutorial gains, 95th percentile and worst sample no worse than either's; with a
``feedforward_floor`` the baselines are flown both with the tutorial's law and with the floor.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import tune_recipe  # noqa: E402

#: run name -> tune_recipe.py arguments (on top of its defaults, the documented recipe:
#: saturation 10, threshold 0.9; and --wide-samples 256). Every run here was measured; the
#: results are in benchmarks/results/tune_saturation_cpu.json.
K1 = ["--seed", "1", "--eval-seed", "2"]  # training key 1: held out on key 2 (key 1 is its validation's parent)
RUNS = {
    # the recipe before the margin term (tail 1.0, validation max); k0, k1 with their earlier iterates
    "nomargin_k0": ["--saturation", "0", "--wide-iterates", "16", "20", "22", "24", "28", "32", "36"],
    "nomargin_k1": ["--saturation", "0", *K1, "--wide-iterates", "16", "20", "24", "28", "32"],
    "nomargin_k2": ["--saturation", "0", "--seed", "2"],
    "nomargin_k3": ["--saturation", "0", "--seed", "3"],
    "nomargin_k4": ["--saturation", "0", "--seed", "4"],
    # weight 1 (threshold 0.9, 0.8, 1.0) and 3
    "sat1_k0": ["--saturation", "1"],
    "sat1_k1": ["--saturation", "1", *K1],
    "sat1_k2": ["--saturation", "1", "--seed", "2"],
    "sat1_k3": ["--saturation", "1", "--seed", "3"],
    "sat1_t08_k0": ["--saturation", "1", "--saturation-threshold", "0.8"],
    "sat1_t08_k1": ["--saturation", "1", "--saturation-threshold", "0.8", *K1],
    "sat1_t1_k0": ["--saturation", "1", "--saturation-threshold", "1.0"],
    "sat3_k0": ["--saturation", "3"],
    "sat3_k1": ["--saturation", "3", *K1],
    # weight 10: the recipe
    "sat10_k0": [],
    "sat10_k1": [*K1],
    "sat10_k2": ["--seed", "2"],
    "sat10_k3": ["--seed", "3"],
    "sat10_k4": ["--seed", "4"],
    # key 4, which weight 10 does not rescue: patience 15 (all keys), threshold 0.8, 256 validation samples
    "sat10_p15_k0": ["--extra", '{"patience": 15}'],
    "sat10_p15_k1": ["--extra", '{"patience": 15}', *K1],
    "sat10_p15_k2": ["--extra", '{"patience": 15}', "--seed", "2"],
    "sat10_p15_k3": ["--extra", '{"patience": 15}', "--seed", "3"],
    "sat10_p15_k4": ["--extra", '{"patience": 15}', "--seed", "4"],
    "sat10_t08_k4": ["--saturation-threshold", "0.8", "--seed", "4"],
    "sat10_v256_k4": ["--validation", "256", "--seed", "4"],
}
# every run above was measured before the controller's feedforward_floor existed: the tutorial's law
RUNS = {name: extra + ["--feedforward-floor", "0"] for name, extra in RUNS.items()}
# the recipe since: the jerk feed-forward fades below half the hover thrust (0.5), and that floor
# without the margin term, and floors 0.25 and 1
for _k, _seed in enumerate([[], K1, ["--seed", "2"], ["--seed", "3"], ["--seed", "4"]]):
    RUNS[f"ff05_k{_k}"] = list(_seed)
    RUNS[f"ff05_nomargin_k{_k}"] = ["--saturation", "0", *_seed]
    for _floor in ("0.25", "1"):
        RUNS[f"ff{_floor.replace('.', '')}_k{_k}"] = ["--feedforward-floor", _floor, *_seed]


def _cell(s: dict) -> str:
    """mean / p95 / worst (worlds above 0.3 m, worlds whose rotors saturated)."""
    sat = s.get("saturated")
    return (f"{s['mean']:.4f} / {s['p95']:.4f} / {s['max']:.3f} ({s['above_0_3']}"
            + ("" if sat is None else f", {sat}") + ")")


def table(doc: dict) -> str:
    """One markdown row per (run, check, trajectory): tuned, default and tutorial mean / p95 /
    worst RMS position error, m (worlds above 0.3 m, worlds whose rotors saturated), the mean's
    change against both and whether the targets hold there."""
    lines = ["| run | check | trajectory | tuned | default gains | tutorial gains | mean vs default | "
             "mean vs tutorial | targets |", "| --- " * 9 + "|"]
    for name, run in doc.items():
        w = run["weights"]
        label = (f"{name} (sat {w['saturation']:g}, thr {w['saturation_threshold']:g}; "
                 f"{run['iterations_run']} it, best {run['best_iteration']})")
        key = run["args"]
        for check, rows in (("held out", run["held_out"]), ("wide", run.get("wide", {}))):
            n = key["eval_samples"] if check == "held out" else key["wide_samples"]
            seed = key["eval_seed"] if check == "held out" else key["wide_seed"]
            for traj, r in rows.items():
                ok = all(v for k, v in r.items() if k.startswith("targets_vs_"))  # floored baselines too
                lines.append(
                    f"| {label} | {check} {n}, key {seed} | {traj} | {_cell(r['tuned'])} | "
                    f"{_cell(r['default'])} | {_cell(r['tutorial'])} | {100 * r['mean_change_vs_default']:.1f} % | "
                    f"{100 * r['mean_change_vs_tutorial']:.1f} % | {'yes' if ok else '**no**'} |")
                label = ""
    paths = [(name, run) for name, run in doc.items() if run.get("wide_iterates")]
    if paths:
        lines += ["", "| run | iterate | validation | training | " + " | ".join(
            f"{t} (wide)" for t in paths[0][1]["wide_iterates"][next(iter(paths[0][1]["wide_iterates"]))]) + " |",
                  "| --- " * (4 + len(paths[0][1]["args"]["wide_trajectories"])) + "|"]
        for name, run in paths:
            for i, per in run["wide_iterates"].items():
                lines.append(f"| {name} | {i}{' (kept)' if int(i) == run['best_iteration'] else ''} | "
                             f"{run['validation_history'][int(i)]:.4f} | {run['loss_history'][int(i)]:.4f} | "
                             + " | ".join(_cell(x) for x in per.values()) + " |")
    return "\n".join(lines)


def summary(doc: dict) -> str:
    """One markdown row per run: the kept iterate, the held-out means against both baselines
    (32 samples; the mirrored relay's worst sample too), the worst of the 256 fresh relay and
    mirrored-relay samples (worlds above 0.3 m, worlds that saturated), and whether every target
    holds."""
    lines = ["| run | iterations (kept) | Kp x/z | ellipse mean vs default / tutorial | mirrored relay mean vs "
             "default / tutorial, worst | 256 relay: worst (> 0.3 m, saturated) | 256 mirrored: worst (> 0.3 m, "
             "saturated) | every target |", "| --- " * 8 + "|"]
    for name, run in doc.items():
        h, w = run["held_out"], run.get("wide")
        e, m = h["ellipse"], h["relay_90deg_mirrored"]

        def worst(r):
            t = r["tuned"]
            return f"{t['max']:.3f} ({t['above_0_3']}, {t.get('saturated', '-')})"

        lines.append(
            f"| {name} | {run['iterations_run']} ({run['best_iteration']}) | {run['gains']['Kp'][0]:.1f}/"
            f"{run['gains']['Kp'][2]:.1f} | {100 * e['mean_change_vs_default']:.1f} % / "
            f"{100 * e['mean_change_vs_tutorial']:.1f} % | {100 * m['mean_change_vs_default']:.1f} % / "
            f"{100 * m['mean_change_vs_tutorial']:.1f} %, {m['tuned']['max']:.3f} | "
            + (f"{worst(w['relay_90deg'])} | {worst(w['relay_90deg_mirrored'])} | " if w else "- | - | ")
            + ("yes" if run["targets_met"] else "**no**") + " |")
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--runs", nargs="*", default=[], help=f"runs to do, of: {', '.join(RUNS)}")
    p.add_argument("--wide-samples", type=int, default=256, help="fresh samples of the wide check")
    p.add_argument("--out", default="benchmarks/results/tune_saturation_cpu.json", help="JSON kept per run")
    p.add_argument("--list", action="store_true", help="print the runs and their arguments")
    args = p.parse_args()
    if args.list:
        for name, extra in RUNS.items():
            print(name, " ".join(extra))
        return
    unknown = [r for r in args.runs if r not in RUNS]
    if unknown:
        p.error(f"unknown run(s) {unknown}; the runs are {list(RUNS)}")
    doc = {}
    if os.path.exists(args.out):
        with open(args.out) as f:
            doc = json.load(f)
    for name in args.runs:
        print(f"== {name}: {' '.join(RUNS[name])}", flush=True)
        run_args = tune_recipe.parser().parse_args(RUNS[name] + ["--wide-samples", str(args.wide_samples)])
        doc[name] = tune_recipe.run(run_args)
        tmp = args.out + ".tmp"
        with open(tmp, "w") as f:
            json.dump(doc, f, indent=1)
        os.replace(tmp, args.out)
    print(table(doc))
    print()
    print(summary(doc))


if __name__ == "__main__":
    main()
