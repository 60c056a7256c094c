#!/usr/bin/env python
"""Run the README's tuning recipe and compare the tuned gains with two baselines on held-out data.

Baselines: the controller's default gains (``quadjax.constants.DEFAULT_GAINS``: Kp 10, Kd 8.5,
Ki 1.5, Kr 3.5, Kw 0.5) and the tutorial's gains (``quadjax.tune.TUTORIAL_GAINS``: Ki 0.5,
Kr 2.0), each flown with the tutorial's law (``default``, ``tutorial``: the controller as it comes)
and, when ``--feedforward-floor`` is not 0, also with the tuned gains' law (``default_floor``,
``tutorial_floor``); the targets hold against every baseline. Held out: the ellipse and the
mirrored relay (never trained on), samples from ``--eval-seed`` (a different PRNG key from the
training and validation samples).

    python benchmarks/tune_recipe.py --out benchmarks/results/tune_recipe_cpu.json      # the recipe
    python benchmarks/tune_recipe.py --saturation 0                                      # without the margin term
    python benchmarks/tune_recipe.py --samples 8 --iterations 30 --tail 0 --validation-statistic p95 \
           --saturation 0 --wide-samples 0 \
           --extra '{"stratified": false, "clip": null, "backtrack": null, "smoothing": 1}'   # the old one

Defaults: the documented recipe (docs/tuning.md): 16 samples, 60 iterations,
``LossWeights(tail=1.0, saturation=10.0)``, 64 validation samples reduced by their worst
(``max``), the controller's ``feedforward_floor=0.5`` (``--feedforward-floor``; 0: the tutorial's
law, the recipe before the option). ``--saturation W`` (``--saturation-threshold``, ``--saturation-sharpness``) sets the
saturation-margin term (``LossWeights.saturation``; 0: off, the recipe before it). Besides the
held-out check (``--eval-samples`` 32 of the ellipse and the mirrored relay), the targets are
checked on ``--wide-samples`` (256) fresh samples (``--wide-seed`` 7) of ``--wide-trajectories``
(the relay and the mirrored relay), where rare failures show (0: no such check);
``--wide-iterates`` flies earlier iterates of the same run there too. The figures and wall times
it measured are in docs/tuning.md ("The recipe, measured"); ``benchmarks/tune_saturation.py``
runs a matrix of these.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

TRAIN = ("relay_90deg", "back_and_forth_fast")
HELD_OUT = ("ellipse", "relay_90deg_mirrored")
WIDE = ("relay_90deg", "relay_90deg_mirrored")


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--samples", type=int, default=16, help="training samples per trajectory")
    p.add_argument("--iterations", type=int, default=60, help="maximum optimiser iterations")
    p.add_argument("--validation", type=int, default=64, help="validation samples per trajectory")
    p.add_argument("--validation-statistic", default="max", help="'mean', 'max' or 'pNN'")
    p.add_argument("--seed", type=int, default=0, help="PRNG seed of the training (and validation) samples")
    p.add_argument("--eval-seed", type=int, default=1, help="PRNG seed of the held-out samples")
    p.add_argument("--eval-samples", type=int, default=32, help="held-out samples per trajectory")
    p.add_argument("--extra", default="{}", help="JSON dict of further qt.tune keyword arguments")
    p.add_argument("--b2", type=float, default=None, help="Adam's b2 (default: optax's)")
    p.add_argument("--clip", type=float, default=None, help="clip the gradient's global norm to this")
    p.add_argument("--tail", type=float, default=1.0, help="LossWeights.tail")
    p.add_argument("--saturation", type=float, default=10.0, help="LossWeights.saturation (0: no margin term)")
    p.add_argument("--saturation-threshold", type=float, default=None,
                   help="LossWeights.saturation_threshold (default: LossWeights')")
    p.add_argument("--saturation-sharpness", type=float, default=None,
                   help="LossWeights.saturation_sharpness (default: LossWeights')")
    p.add_argument("--trajectories", nargs="+", default=list(TRAIN), help="training trajectories")
    p.add_argument("--wide-samples", type=int, default=256, help="fresh samples of the wide check (0: none)")
    p.add_argument("--wide-seed", type=int, default=7, help="PRNG seed of the wide check's samples")
    p.add_argument("--wide-trajectories", nargs="+", default=list(WIDE), help="trajectories of the wide check")
    p.add_argument("--wide-iterates", type=int, nargs="*", default=[],
                   help="also fly these iterates' gains (indices into the loss history) on the wide check")
    p.add_argument("--feedforward-floor", type=float, default=0.5,
                   help="the controller's feedforward_floor, for tuning and the tuned gains (0: the tutorial's law)")
    p.add_argument("--out", default=None, help="write the figures as JSON here")
    return p


def _stats(x, diverged, demand) -> dict:
    """Mean / p95 / worst RMS position error, how many worlds are above 0.3 m, diverged, and
    saturated (asked their rotors for more than the limit at some step: max demand > 1)."""
    import numpy as np

    return dict(mean=float(np.mean(x)), p95=float(np.percentile(x, 95)), max=float(np.max(x)),
                above_0_3=int(np.sum(x > 0.3)), diverged=int(diverged.sum()), saturated=int(np.sum(demand > 1)))


def _compare(problem, names, cands, label: str) -> tuple[dict, bool]:
    """Mean / p95 / worst of every candidate on ``problem``; the targets of the tuned gains
    against each baseline (>= 40 % lower mean, p95 and worst no worse)."""
    import numpy as np

    from quadjax import tune as qt

    ev = {k: qt.evaluate(g, problem=problem, feedforward_floor=floor) for k, (g, floor) in cands.items()}
    rows, ok = {}, True
    for i, name in enumerate(names):
        r = {k: _stats(ev[k].position[i], ev[k].diverged[i], ev[k].max_demand[i]) for k in cands}
        r["tuned"]["max_demand_p50_p95_max"] = [float(v) for v in
                                                np.percentile(ev["tuned"].max_demand[i], [50, 95, 100])]
        for b in (k for k in cands if k != "tuned"):
            r[f"mean_change_vs_{b}"] = r["tuned"]["mean"] / r[b]["mean"] - 1
            good = (r[f"mean_change_vs_{b}"] <= -0.40 and r["tuned"]["p95"] <= r[b]["p95"]
                    and r["tuned"]["max"] <= r[b]["max"] and r["tuned"]["diverged"] == 0)
            r[f"targets_vs_{b}"] = bool(good)
            ok &= good
        rows[name] = r
        print(f"{label} {name}: " + "; ".join(
            f"{k} {r[k]['mean']:.4f} / {r[k]['p95']:.4f} / {r[k]['max']:.3f} ({r[k]['above_0_3']} > 0.3 m, "
            f"{r[k]['saturated']} saturated)" for k in cands)
            + f"; mean vs default {100 * r['mean_change_vs_default']:.1f} %, vs tutorial "
              f"{100 * r['mean_change_vs_tutorial']:.1f} %; "
              f"targets {all(r[f'targets_vs_{b}'] for b in cands if b != 'tuned')}",
            flush=True)
    return rows, ok


def run(args: argparse.Namespace) -> dict:
    """Tune with ``args`` and evaluate; returns the JSON document (also printed as it goes)."""
    import jax

    from quadjax import tune as qt
    from quadjax.constants import DEFAULT_GAINS

    import optax

    extra = json.loads(args.extra)
    lr = extra.pop("learning_rate", 0.05)
    if args.b2 is not None or args.clip is not None:
        opt = optax.adam(lr, b2=args.b2 if args.b2 is not None else 0.999)
        extra["optimizer"] = opt if args.clip is None else optax.chain(optax.clip_by_global_norm(args.clip), opt)
    else:
        extra["learning_rate"] = lr
    sat = {}
    if args.saturation_threshold is not None:
        sat["saturation_threshold"] = args.saturation_threshold
    if args.saturation_sharpness is not None:
        sat["saturation_sharpness"] = args.saturation_sharpness
    extra["weights"] = weights = qt.LossWeights(tail=args.tail, saturation=args.saturation, **sat)
    if args.eval_seed == args.seed:
        raise ValueError("--eval-seed must differ from --seed")
    t0 = time.perf_counter()
    result = qt.tune(list(args.trajectories), key=jax.random.PRNGKey(args.seed), samples=args.samples,
                     iterations=args.iterations, validation=args.validation,
                     validation_statistic=args.validation_statistic, progress=False,
                     feedforward_floor=args.feedforward_floor, **extra)
    tune_s = time.perf_counter() - t0
    vh = result.validation_history
    print(f"weights: {weights}")
    print(f"tune: {tune_s:.0f} s, {len(result.loss_history) - 1} iterations, best {result.best_iteration}, "
          f"stopped_early {result.stopped_early}")
    print("validation:", " ".join(f"{v:.4f}" for v in vh))
    print("training:  ", " ".join(f"{v:.4f}" for v in result.loss_history))
    print("grad_norm: ", " ".join(f"{e['grad_norm']:.3g}" for e in result.info))
    print("gains:", qt.gains_string(result.gains, 4), flush=True)
    floor = args.feedforward_floor
    cands = {"default": (qt.as_gains(DEFAULT_GAINS), 0.0), "tutorial": (qt.as_gains(qt.TUTORIAL_GAINS), 0.0)}
    if floor:
        cands.update(default_floor=(qt.as_gains(DEFAULT_GAINS), floor),
                     tutorial_floor=(qt.as_gains(qt.TUTORIAL_GAINS), floor))
    cands["tuned"] = (result.gains, floor)
    problem = qt.make_problem(list(HELD_OUT), jax.random.PRNGKey(args.eval_seed), args.eval_samples)
    rows, ok = _compare(problem, HELD_OUT, cands, f"held out ({args.eval_samples}, key {args.eval_seed})")
    doc = dict(args=vars(args), weights=dataclasses.asdict(weights), tune_s=tune_s,
               best_iteration=result.best_iteration, iterations_run=len(result.loss_history) - 1,
               stopped_early=result.stopped_early, validation_history=[float(v) for v in vh],
               loss_history=[float(v) for v in result.loss_history], gains=qt.gains_dict(result.gains),
               held_out=rows, targets_met_held_out=ok)
    if args.wide_samples:
        wide = qt.make_problem(list(args.wide_trajectories), jax.random.PRNGKey(args.wide_seed), args.wide_samples)
        doc["wide"], doc["targets_met_wide"] = _compare(wide, args.wide_trajectories, cands,
                                                        f"wide ({args.wide_samples}, key {args.wide_seed})")
        ok &= doc["targets_met_wide"]
        doc["wide_iterates"] = {}
        for i in args.wide_iterates:  # what other iterates of the same run would have given
            if i >= len(result.info):
                continue
            ev = qt.evaluate(qt.Gains.create(**result.info[i]["gains"]), problem=wide, feedforward_floor=floor)
            doc["wide_iterates"][str(i)] = per = {
                name: _stats(ev.position[j], ev.diverged[j], ev.max_demand[j])
                for j, name in enumerate(args.wide_trajectories)}
            print(f"iterate {i} (validation {vh[i]:.4f}, training {result.loss_history[i]:.4f}): " + "; ".join(
                f"{name} {x['mean']:.4f} / {x['p95']:.4f} / {x['max']:.3f} ({x['above_0_3']} > 0.3 m, {x['saturated']} "
                "saturated)" for name, x in per.items()), flush=True)
    doc["targets_met"], doc["total_s"] = ok, time.perf_counter() - t0
    print("targets met:", ok, f"(total {doc['total_s']:.0f} s)", flush=True)
    return doc


def main() -> None:
    p = parser()
    args = p.parse_args()
    if args.eval_seed == args.seed:
        p.error("--eval-seed must differ from --seed")
    doc = run(args)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(doc, f, indent=1)


if __name__ == "__main__":
    main()
