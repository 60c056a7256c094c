#!/usr/bin/env python
"""Tune the geometric controller's gains by gradient descent, then check them on held-out data.

Starting point: the tutorial's gains (Kp 10, Kd 8.5, Ki 0.5, Kr 2.0, Kw 0.5). Training worlds: the
relay (take-off from the ground, then ~87 degree pitch), the slow and the fast back-and-forth, each
with ``--samples`` (16) stratified Monte Carlo samples of mass (+-20 %), linear drag (0.5..1.5 x)
and a 0.1 m start offset (key ``--seed``, 0), and 64 validation samples per trajectory (another
stream of the same key) whose worst sample (``--validation-statistic max``; per trajectory, then
averaged) decides early stopping and which iterate is returned. The controller keeps the nominal
Iris model. Loss: mean over worlds of RMS position error + 0.1 RMS attitude error + 0.1 RMS
normalised rotor effort, plus (``--tail`` 1.0) each trajectory's worst quarter of samples
and (``--saturation`` 10) the saturation-margin term (docs/tuning.md); Adam (learning rate 0.05, gradients clipped to norm 0.1, backtracking) on
log-gains, x = y and roll = pitch shared, early stopping (patience 10, median-smoothed), rigid
engine, and the controller's ``feedforward_floor`` 0.5 (``--feedforward-floor``: the jerk
feed-forward fades where the thrust is below half the hover thrust): the documented recipe with a
third training trajectory. Every candidate (seed, default and tuned gains) is flown with that
same law, so the comparison is of gains alone (``benchmarks/tune_recipe.py`` also compares with
the baselines flown with the tutorial's law).

Evaluation, same machinery, forward only, on *held-out samples* (key ``--eval-seed``, 1;
``--eval-samples`` (32) per trajectory): the held-out ellipse (and the mirrored relay, a reflection of a training trajectory),
and every training trajectory; optionally also on MJX (``--no-mjx`` skips it).

    python examples/tune_gains.py                  # writes results/tuned_gains.json, results/tune_gains.{json,png}
    quadjax fly --trajectory ellipse --gains-file results/tuned_gains.json

It prints the comparison against two baselines, the seed (the tutorial's gains) and the
controller's default gains (``quadjax.constants.DEFAULT_GAINS``), and checks the claims: held-out
ellipse RMS error at least 30 % lower than the seed's; on both held-out trajectories the mean at
least 40 % lower than both baselines' and the 95th percentile and worst sample no worse; no
training trajectory worse; 95th percentile over samples lower; exit status 1 if a claim fails.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
TRAIN = ("relay_90deg", "back_and_forth_slow", "back_and_forth_fast")
HELD_OUT = ("ellipse", "relay_90deg_mirrored")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--results-dir", default="results",
                        help="folder for tuned_gains.json, tune_gains.json and tune_gains.png")
    parser.add_argument("--overwrite", action="store_true", help="replace existing output files")
    parser.add_argument("--samples", type=int, default=16, help="training samples per trajectory")
    parser.add_argument("--seed", type=int, default=0, help="PRNG seed of the training samples")
    parser.add_argument("--eval-seed", type=int, default=1, help="PRNG seed of the held-out samples")
    parser.add_argument("--eval-samples", type=int, default=32, help="held-out samples per trajectory")
    parser.add_argument("--validation-samples", type=int, default=64,
                        help="validation samples per training trajectory (early stopping); 0: none")
    parser.add_argument("--validation-statistic", default="max",
                        help="'mean', 'max' or 'pNN': reduction of the validation losses over samples")
    parser.add_argument("--tail", type=float, default=1.0,
                        help="weight of the loss's tail term (mean of each trajectory's worst quarter of samples)")
    parser.add_argument("--saturation", type=float, default=10.0,
                        help="weight of the loss's saturation-margin term (docs/tuning.md; 0: off)")
    parser.add_argument("--feedforward-floor", type=float, default=0.5,
                        help="the controller's feedforward_floor (a fraction of hover thrust; 0: the tutorial's law)")
    parser.add_argument("--iterations", type=int, default=80, help="maximum optimiser iterations")
    parser.add_argument("--learning-rate", type=float, default=0.05, help="in log-gain units")
    parser.add_argument("--patience", type=int, default=10, help="early stopping patience, iterations")
    parser.add_argument("--mjx-samples", type=int, default=8, help="held-out samples per trajectory on MJX")
    parser.add_argument("--no-mjx", action="store_true", help="skip the MJX evaluation")
    parser.add_argument("--no-plot", action="store_true", help="write no plot")
    args = parser.parse_args()
    from quadjax.files import output_path  # no JAX: refuse unwritable outputs before any work

    try:
        for name in ("tuned_gains.json", "tune_gains.json") + (() if args.no_plot else ("tune_gains.png",)):
            output_path(Path(args.results_dir) / name, overwrite=args.overwrite, overwrite_hint="--overwrite")
    except (OSError, ValueError) as e:
        parser.error(str(e))

    import jax

    import quadjax as qj
    from quadjax import tune as qt

    out = Path(args.results_dir)
    train, held_out = list(TRAIN), list(HELD_OUT)  # built-in trajectories, by name
    seed_gains = qt.as_gains(qt.TUTORIAL_GAINS)

    t0 = time.perf_counter()
    result = qt.tune(train, gains=seed_gains, key=jax.random.PRNGKey(args.seed), samples=args.samples,
                     iterations=args.iterations, learning_rate=args.learning_rate, patience=args.patience,
                     weights=qt.LossWeights(tail=args.tail, saturation=args.saturation),
                     validation=args.validation_samples or None, validation_statistic=args.validation_statistic,
                     feedforward_floor=args.feedforward_floor)
    tune_s = time.perf_counter() - t0
    gains_path = result.save(out / "tuned_gains.json", overwrite=args.overwrite, trajectories=[str(p) for p in train], samples=args.samples,
                             engine="rigid", seed_gains=qt.gains_dict(seed_gains))
    if result.validation_history is not None:
        print(f"validation loss {result.validation_history[0]:.4f} -> "
              f"{result.validation_history[result.best_iteration]:.4f}")
    print(f"tuned in {tune_s:.1f} s: training loss {result.initial_loss:.4f} -> {result.best_loss:.4f} "
          f"(iteration {result.best_iteration} of {len(result.loss_history) - 1}, "
          f"{'stopped early' if result.stopped_early else 'iteration limit'})")
    print(f"tuned gains: {qt.gains_string(result.gains, 4)}")

    # held-out samples (key 1) on every trajectory, seed vs tuned
    names = list(HELD_OUT) + list(TRAIN)
    t1 = time.perf_counter()
    if args.eval_seed == args.seed:
        parser.error("--eval-seed must differ from --seed: the evaluation uses held-out samples")
    problem = qt.make_problem(held_out + train, jax.random.PRNGKey(args.eval_seed), args.eval_samples)
    default_gains = qt.as_gains(qj.constants.DEFAULT_GAINS)  # the controller's defaults: a second baseline
    ev = {label: qt.evaluate(g, problem=problem, feedforward_floor=args.feedforward_floor)
          for label, g in (("seed", seed_gains), ("default", default_gains), ("tuned", result.gains))}
    eval_s = time.perf_counter() - t1
    rows = {}
    header = f"{'trajectory':<24}{'':>9}{'RMS seed':>10}{'RMS tuned':>10}{'change':>9}{'p95 seed':>10}{'p95 tuned':>10}{'worst s/t':>13}{'diverged':>9}"
    print(f"\nheld-out samples (key {args.eval_seed}, {args.eval_samples} per trajectory), rigid engine; "
          "RMS position error, m")
    print(header)
    print("-" * len(header))
    for i, name in enumerate(names):
        r = {}
        for label in ("seed", "default", "tuned"):
            r[f"mean_{label}"] = float(ev[label].per_trajectory("position", "mean")[i])
            r[f"p95_{label}"] = float(ev[label].per_trajectory("position", "p95")[i])
            r[f"worst_{label}"] = float(ev[label].per_trajectory("position", "p100")[i])
            r[f"diverged_{label}"] = int(ev[label].diverged[i].sum())
        r["change"] = r["mean_tuned"] / r["mean_seed"] - 1
        r["p95_change"] = r["p95_tuned"] / r["p95_seed"] - 1
        r["change_vs_default"] = r["mean_tuned"] / r["mean_default"] - 1
        r["role"] = "held out" if name in HELD_OUT else "training"
        rows[name] = r
        print(f"{name:<24}{r['role']:>9}{r['mean_seed']:>10.4f}{r['mean_tuned']:>10.4f}{100 * r['change']:>8.1f}%"
              f"{r['p95_seed']:>10.4f}{r['p95_tuned']:>10.4f}{r['worst_seed']:>7.3f}/{r['worst_tuned']:.3f}"
              f"{r['diverged_seed']:>5}/{r['diverged_tuned']}"
              f"   default gains: {r['mean_default']:.4f} / p95 {r['p95_default']:.4f} / worst {r['worst_default']:.3f}"
              f" ({100 * r['change_vs_default']:+.1f} %)")

    mjx_rows = {}
    if not args.no_mjx:
        t2 = time.perf_counter()
        mjx_problem = qt.make_problem([held_out[0]], jax.random.PRNGKey(args.eval_seed), args.mjx_samples)
        for label, g in (("seed", seed_gains), ("tuned", result.gains)):
            e = qt.evaluate(g, problem=mjx_problem, engine="mjx", feedforward_floor=args.feedforward_floor)
            mjx_rows[label] = {"mean": float(e.per_trajectory("position", "mean")[0]),
                               "p95": float(e.per_trajectory("position", "p95")[0]),
                               "diverged": int(e.diverged.sum())}
        mjx_s = time.perf_counter() - t2
        change = mjx_rows["tuned"]["mean"] / mjx_rows["seed"]["mean"] - 1
        print(f"\nMJX (ground plane), held-out ellipse, {args.mjx_samples} held-out samples: RMS "
              f"{mjx_rows['seed']['mean']:.4f} -> {mjx_rows['tuned']['mean']:.4f} m ({100 * change:+.1f} %), "
              f"p95 {mjx_rows['seed']['p95']:.4f} -> {mjx_rows['tuned']['p95']:.4f} m ({mjx_s:.1f} s)")

    # the claims
    held = rows[HELD_OUT[0]]
    claims = {
        "held-out trajectory RMS error >= 30 % lower": held["change"] <= -0.30,
        "held-out trajectories: mean >= 40 % lower than the seed and the default gains, p95 and worst no worse": all(
            rows[n]["mean_tuned"] <= 0.6 * min(rows[n]["mean_seed"], rows[n]["mean_default"])
            and rows[n]["p95_tuned"] <= min(rows[n]["p95_seed"], rows[n]["p95_default"])
            and rows[n]["worst_tuned"] <= min(rows[n]["worst_seed"], rows[n]["worst_default"]) for n in HELD_OUT),
        "no training trajectory worse (mean RMS)": all(rows[n]["mean_tuned"] <= rows[n]["mean_seed"] for n in TRAIN),
        "95th percentile over samples lower on every trajectory": all(
            rows[n]["p95_tuned"] < rows[n]["p95_seed"] for n in names),
        "no diverged world": all(rows[n]["diverged_tuned"] == 0 for n in names),
    }
    print()
    for claim, ok in claims.items():
        print(f"[{'PASS' if ok else 'FAIL'}] {claim}")
    total_s = time.perf_counter() - t0
    print(f"wall time: tuning {tune_s:.1f} s, evaluation {eval_s:.1f} s, total {total_s:.1f} s (compile included)")

    summary = {
        "seed_gains": qt.gains_dict(seed_gains), "tuned_gains": qt.gains_dict(result.gains),
        "tuned_gains_file": gains_path, "train": list(TRAIN), "held_out": list(HELD_OUT),
        "samples": args.samples, "eval_samples": args.eval_samples, "seed": args.seed, "eval_seed": args.eval_seed,
        "loss_history": [float(x) for x in result.loss_history], "best_iteration": result.best_iteration,
        "validation_history": None if result.validation_history is None else [
            float(x) for x in result.validation_history], "validation_samples": args.validation_samples,
        "validation_statistic": args.validation_statistic, "tail": args.tail, "saturation": args.saturation,
        "feedforward_floor": args.feedforward_floor, "learning_rate": args.learning_rate, "iterations": args.iterations, "patience": args.patience,
        "stopped_early": result.stopped_early, "rigid": rows, "mjx_ellipse": mjx_rows,
        "claims": claims, "wall_time_s": {"tune": tune_s, "evaluate": eval_s, "total": total_s},
        "jax": jax.__version__, "device": str(jax.devices()[0]),
    }
    from quadjax.files import write_atomic

    text = json.dumps(summary, indent=2) + "\n"
    write_atomic(out / "tune_gains.json", lambda f: f.write(text), overwrite=args.overwrite, binary=False)
    if not args.no_plot:
        _plot(result, rows, names, out / "tune_gains.png", overwrite=args.overwrite,
              result_statistic=args.validation_statistic)
    print(f"wrote {gains_path}, {out / 'tune_gains.json'}" + ("" if args.no_plot else f", {out / 'tune_gains.png'}"))
    return 0 if all(claims.values()) else 1


def _plot(result, rows, names, path, overwrite=False, result_statistic="max"):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, (a, b) = plt.subplots(1, 2, figsize=(13, 4.5))
    a.plot(result.loss_history, "o-", ms=3, label="training")
    if result.validation_history is not None:
        a.plot(result.validation_history, "s-", ms=3, label="validation")
    a.axvline(result.best_iteration, color="k", ls="--", lw=1, label=f"best (iteration {result.best_iteration})")
    a.set_xlabel("iteration")
    a.set_ylabel("loss")
    a.set_title(f"training loss (mean + tail) and validation loss ({result_statistic})")
    a.legend()
    x = np.arange(len(names))
    for k, (label, color) in enumerate((("seed", "tab:gray"), ("tuned", "tab:blue"))):
        means = [rows[n][f"mean_{label}"] for n in names]
        p95 = [rows[n][f"p95_{label}"] for n in names]
        b.bar(x + (k - 0.5) * 0.38, means, 0.38, color=color, label=f"{label}: mean")
        b.scatter(x + (k - 0.5) * 0.38, p95, color="k", marker="_", s=200, zorder=3,
                  label="95th percentile" if k else None)
    b.set_xticks(x)
    b.set_xticklabels([f"{n}\n({rows[n]['role']})" for n in names], fontsize=7)
    b.set_ylabel("RMS position error [m]")
    b.set_title("held-out samples")
    b.legend()
    fig.tight_layout()
    from quadjax.plotting import save_figure

    save_figure(fig, path, dpi=100, overwrite=overwrite)


if __name__ == "__main__":
    raise SystemExit(main())
