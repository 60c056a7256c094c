"""Gain tuning (quadjax.tune): loss, gradient, optimiser loop, early stopping, JSON, CLI.

Everything here flies short (1-1.6 s) pieces of the project's trajectories with 2 Monte Carlo
samples so that the default run stays well under a minute; the full tuning run is
examples/tune_gains.py (and the slow test at the end).
"""

from __future__ import annotations

import functools
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import quadjax as qj
from quadjax import cli, sim
from quadjax import tune as qt

from conftest import PROJECT_DIR

TRAJ = PROJECT_DIR / "quadjax" / "data" / "trajectories"


def _piece(name: str, seconds: float) -> qj.Trajectory:
    rows = qj.load_csv(TRAJ / name).to_numpy()
    return qj.trajectories.from_array(rows[: int(round(seconds * 100)) + 1], source=name)


@pytest.fixture(scope="module")
def pieces():
    # the ellipse starts in the air at 1.5 m; the fast back-and-forth accelerates hard at once
    return [_piece("ellipse.csv", 1.0), _piece("back_and_forth_fast.csv", 1.6)]


@pytest.fixture(scope="module")
def csvs(tmp_path_factory, pieces):
    paths = [tmp_path_factory.mktemp("tune") / "ellipse_1s.csv", tmp_path_factory.mktemp("tune") / "bf_1.6s.csv"]
    for path, piece in zip(paths, pieces):
        qj.save_csv(path, piece)
    return paths


@pytest.fixture(scope="module")
def problem(pieces):
    # the worlds tune(pieces, samples=2, settle=0, stratified=False) flies (key PRNGKey(0)); every test below uses
    # this shape so that the loss and its gradient compile once
    return qt.make_problem(pieces, jax.random.PRNGKey(0), samples=2, settle=0.0)


def _value_and_grad():
    # what tune() compiles by default on the CPU (checkpoint="auto" -> "pinned"): one compilation
    # serves these tests and the tuning fixture
    engine = qj.RigidEngine(qj.Scene(ground=True))
    checkpoint = qt._checkpoint(engine, "auto")
    assert checkpoint == "pinned"
    vg = qt._compiled("value_and_grad", engine, qt._ByValue(qj.IRIS), qt.LossWeights(), checkpoint, "row")
    return vg, engine.build(qj.IRIS, 1 / 250)


@pytest.fixture(scope="module")
def tuned(pieces):
    return qt.tune(pieces, samples=2, iterations=8, settle=0.0, learning_rate=0.1, progress=False)


# ------------------------------------------------------------------------------ input checks
def test_gain_validation():
    g = qt.as_gains(None)
    for name, value in qt.TUTORIAL_GAINS.items():
        np.testing.assert_array_equal(np.asarray(getattr(g, name)), np.full(3, value, np.float32))
    with pytest.raises(ValueError, match=r"unknown gain\(s\) \['Kq'\]"):
        qt.as_gains({"Kq": 1.0})
    with pytest.raises(ValueError, match="gain Ki .* not positive"):
        qt.as_gains({"Ki": 0.0})
    with pytest.raises(ValueError, match=r"gain Kr must be finite and >= 0 on every axis; got \[1.0, -1.0, 1.0\]"):
        qt.as_gains(qj.Gains.create(Kr=[1.0, -1.0, 1.0]))
    with pytest.raises(ValueError, match="gain Kr .* not positive"):
        qt.as_gains({"Kr": [1.0, 0.0, 1.0]})
    with pytest.raises(ValueError, match="no trajectories"):
        qt.tune([], iterations=1)
    with pytest.raises(ValueError, match="unknown optimizer 'adamm'"):
        qt.tune([TRAJ / "ellipse.csv"], optimizer="adamm")
    with pytest.raises(ValueError, match="patience"):
        qt.tune([TRAJ / "ellipse.csv"], patience=0)
    with pytest.raises(ValueError, match="loss weight attitude"):
        qt.LossWeights(attitude=-1.0)
    with pytest.raises(ValueError, match="samples"):
        qt.make_problem([TRAJ / "ellipse.csv"], jax.random.PRNGKey(0), samples=0)


def test_optimizers():
    assert isinstance(qt.make_optimizer(), optax.GradientTransformation)
    assert isinstance(qt.make_optimizer("sgd", 0.1), optax.GradientTransformation)
    chain = optax.chain(optax.clip_by_global_norm(1.0), optax.adam(1e-2))
    assert qt.make_optimizer(chain) is chain
    with pytest.raises(ValueError, match="unknown optimizer"):
        qt.make_optimizer("apply_updates")  # an optax function, not an optimiser
    with pytest.raises(ValueError, match="learning_rate"):
        qt.make_optimizer("adam", 0.0)


def test_shared_axes():
    lg = qt.to_log(qt.as_gains({"Kp": [4.0, 9.0, 2.0]}))
    p = qt.tie(lg, "xy")
    assert p.Kp.shape == (2,) and qt.tie(lg, "all").Kp.shape == (1,) and qt.tie(lg, "none").Kp.shape == (3,)
    np.testing.assert_allclose(np.exp(np.asarray(qt.untie(p, "xy").Kp)), [6.0, 6.0, 2.0], rtol=1e-6)  # geometric mean
    np.testing.assert_allclose(np.asarray(qt.untie(qt.tie(lg, "none"), "none").Kp), np.asarray(lg.Kp))
    with pytest.raises(ValueError, match="unknown share 'yz'"):
        qt.tie(lg, "yz")


def test_log_parametrisation_keeps_gains_positive():
    g = qt.as_gains({"Kp": [1e-3, 10.0, 1e3]})
    back = qt.from_log(qt.to_log(g))
    for name in qt.GAIN_NAMES:
        np.testing.assert_allclose(np.asarray(getattr(back, name)), np.asarray(getattr(g, name)), rtol=1e-6)
    # any real parameters map to positive gains, however far an optimiser steps
    wild = jax.tree_util.tree_map(lambda x: x + jnp.array([-30.0, 0.0, 30.0]), qt.to_log(g))
    assert all(bool(jnp.all(x > 0)) for x in jax.tree_util.tree_leaves(qt.from_log(wild)))


# ------------------------------------------------------------------------------------- loss
def test_metrics_match_rollout_outcome(problem, pieces):
    """The tuning's masked RMS position error equals the rollout's own Outcome accumulator
    (a separate code path in quadjax.sim) over each world's own horizon."""
    assert problem.num_steps == 400 and problem.size == 4 and list(np.asarray(problem.steps)) == [250, 250, 400, 400]
    ev = qt.evaluate(None, problem=problem)
    engine = qj.RigidEngine(qj.Scene(ground=True))
    model = engine.build(qj.IRIS, 1 / 250)
    backends = (qj.NonlinearController(trajectory=pieces[0], model=qj.IRIS),)
    gains = qt.as_gains(None)
    run = jax.jit(lambda m, s0: sim.rollout(engine, m, backends, s0, 250, record_states=False,
                                            record_statistics=False)[1].outcome)
    for i in (0, 1):  # the ellipse worlds: horizon 250 steps
        world = jax.tree_util.tree_map(lambda x: x[i], problem.worlds).replace(gains=gains)
        m, s0 = qj.batch.init_world(engine, model, backends, world)
        outcome = run(m, s0)
        np.testing.assert_allclose(ev.position[0, i], float(outcome.rms_position_error), rtol=1e-5)
        np.testing.assert_allclose(ev.max_position[0, i], float(outcome.max_position_error), rtol=1e-5)
    assert ev.position.shape == (2, 2) and not ev.diverged.any()
    # the per-world loss is the documented weighted sum
    np.testing.assert_allclose(ev.loss, ev.position + 0.1 * ev.attitude + 0.1 * ev.effort, rtol=1e-6)


def test_diverged_worlds_are_flagged_not_averaged(problem):
    """A world that goes non-finite is charged LossWeights.diverged and adds nothing to the
    gradient: with g_i world i's gradient, (w0, NaN, w2, w3) gives (g0 + g2 + g3) / 4,
    (w0, w0, w2, w3) (world 0 copied whole: vehicle and start) gives (2 g0 + g2 + g3) / 4 and (NaN, NaN, w2, w3) gives (g2 + g3) / 4, so the
    first minus the third equals the second minus the first."""
    vg, model = _value_and_grad()
    state = problem.worlds.state
    p = state.position

    def worlds(pos):
        return problem.replace(worlds=problem.worlds.replace(state=state.replace(position=pos)))

    lg = qt.to_log(qt.as_gains(None))
    (l_ok, m_ok), _ = vg(lg, problem, model)
    (l_a, m_a), g_a = vg(lg, worlds(p.at[1, 0].set(jnp.nan)), model)
    copy0 = problem.replace(worlds=jax.tree_util.tree_map(lambda x: x.at[1].set(x[0]), problem.worlds))
    (_, m_b), g_b = vg(lg, copy0, model)
    (l_c, m_c), g_c = vg(lg, worlds(p.at[0:2, 0].set(jnp.nan)), model)
    assert list(np.asarray(m_a["diverged"])) == [False, True, False, False]
    assert list(np.asarray(m_c["diverged"])) == [True, True, False, False]
    assert not np.asarray(m_ok["diverged"]).any() and float(m_a["loss"][1]) == qt.LossWeights().diverged
    loss = np.asarray(m_ok["loss"], float)
    np.testing.assert_allclose(float(l_a), (loss[0] + 10.0 + loss[2] + loss[3]) / 4, rtol=1e-6)
    np.testing.assert_allclose(float(l_c), (20.0 + loss[2] + loss[3]) / 4, rtol=1e-6)
    g0_quarter = []
    for a, b, c in zip(*(jax.tree_util.tree_leaves(g) for g in (g_a, g_b, g_c))):
        a, b, c = (np.asarray(x, float) for x in (a, b, c))
        assert np.all(np.isfinite(a)) and np.all(np.isfinite(c))
        np.testing.assert_allclose(a - c, b - a, rtol=2e-3, atol=1e-6)
        g0_quarter.append(b - a)
    assert max(float(np.max(np.abs(x))) for x in g0_quarter) > 1e-3  # a real gradient was compared


def _directional(vg, lg, problem, h, seed=0):
    """(analytic, central-difference) derivative of the loss along a random unit direction."""
    (_, m), grad = vg(lg, problem)
    assert not np.asarray(m["diverged"]).any()
    leaves, treedef = jax.tree_util.tree_flatten(lg)
    rng = np.random.default_rng(seed)
    d = [rng.normal(size=x.shape) for x in leaves]
    norm = np.sqrt(sum(float(np.sum(x * x)) for x in d))
    direction = jax.tree_util.tree_unflatten(treedef, [jnp.asarray(x / norm, l.dtype) for x, l in zip(d, leaves)])
    analytic = sum(float(jnp.vdot(a, b)) for a, b in zip(jax.tree_util.tree_leaves(grad),
                                                          jax.tree_util.tree_leaves(direction)))
    plus = jax.tree_util.tree_map(lambda x, y: x + h * y, lg, direction)
    minus = jax.tree_util.tree_map(lambda x, y: x - h * y, lg, direction)
    fd = (float(vg(plus, problem)[0][0]) - float(vg(minus, problem)[0][0])) / (2 * h)
    return analytic, fd


def test_gradient_matches_central_differences(problem):
    """d loss / d log-gains along one random direction vs central differences (float32: a step
    of 1e-2 in log-gain space: rounding and truncation errors both near 1e-3 relative)."""
    vg, model = _value_and_grad()
    lg = qt.to_log(qt.as_gains({"Kp": [10.0, 11.0, 12.0]}))
    analytic, fd = _directional(lambda g, p: vg(g, p, model), lg, problem, h=1e-2)
    assert abs(analytic) > 1e-3  # a direction the loss actually depends on
    np.testing.assert_allclose(analytic, fd, rtol=1e-2)


def test_checkpoint_modes():
    engine = qj.RigidEngine(qj.Scene(ground=True))
    assert qt._checkpoint(engine, "auto") == "pinned"
    assert qt._checkpoint(qj.MjxEngine(qj.Scene()), "auto") is False
    assert qt._checkpoint(engine, True) is True
    with pytest.raises(ValueError, match="checkpoint must be"):
        qt._checkpoint(engine, "always")


@pytest.mark.slow
def test_pinned_and_unrematerialised_gradients_agree(problem):
    vg, model = _value_and_grad()
    engine = qj.RigidEngine(qj.Scene(ground=True))
    plain = qt._compiled("value_and_grad", engine, qt._ByValue(qj.IRIS), qt.LossWeights(), False, "row")
    lg = qt.to_log(qt.as_gains({"Kp": [10.0, 11.0, 12.0]}))
    (v1, _), g1 = vg(lg, problem, model)
    (v2, _), g2 = plain(lg, problem, model)
    np.testing.assert_allclose(float(v1), float(v2), rtol=1e-6)
    for a, b in zip(jax.tree_util.tree_leaves(g1), jax.tree_util.tree_leaves(g2)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)


@pytest.mark.slow
def test_gradient_matches_central_differences_float64(pieces):
    """The same in float64, to 1e-5 (slow: a float64 compile)."""
    with jax.enable_x64(True):
        vehicle = qj.astype(qj.IRIS, jnp.float64)
        problem = qt.make_problem([pieces[1]], jax.random.PRNGKey(5), samples=2, vehicle=vehicle, settle=0.0)
        engine = qj.RigidEngine(qj.Scene(ground=True))
        model = engine.build(vehicle, 1 / 250)
        backends = (qj.NonlinearController(trajectory=pieces[1], model=vehicle),)
        vg = qt.make_value_and_grad(engine, model, backends)
        lg = qt.to_log(qt.as_gains({"Kp": [10.0, 11.0, 12.0]}, jnp.float64))
        (value, m), _ = vg(lg, problem)
        assert np.asarray(m["position"]).dtype == np.float64
        analytic, fd = _directional(vg, lg, problem, h=1e-5)
        assert abs(analytic) > 1e-3
        np.testing.assert_allclose(analytic, fd, rtol=1e-5)
        # the pure loss (make_loss, no per-world gradient masking) agrees with the value
        loss = qt.make_loss(engine, model, backends)
        np.testing.assert_allclose(float(loss(lg, problem)[0]), float(value), rtol=1e-12)


# ---------------------------------------------------------------------------- optimiser loop
def test_tuning_lowers_the_loss(tuned):
    r = tuned
    assert len(r.loss_history) == 9 and len(r.info) == 9 and not r.stopped_early
    assert r.initial_loss == pytest.approx(float(r.loss_history[0]))
    assert r.best_iteration == int(np.argmin(r.loss_history))
    assert r.best_loss < 0.85 * r.initial_loss, r.loss_history
    assert all(e["diverged"] == 0 for e in r.info)
    for name in qt.GAIN_NAMES:
        assert np.all(np.asarray(getattr(r.gains, name)) > 0)
        np.testing.assert_allclose(np.asarray(getattr(r.gains, name)), r.info[r.best_iteration]["gains"][name],
                                   rtol=1e-6)
    np.testing.assert_allclose(np.asarray(r.initial_gains.Kp), 10.0)
    for name in qt.GAIN_NAMES:  # share="xy" (default): x = y, roll = pitch
        g = np.asarray(getattr(r.gains, name))
        assert g[0] == g[1] and g[0] != g[2]


def test_evaluate_reproduces_the_tuning_loss(tuned, pieces):
    # the same worlds (same key, samples, settle; tune stratifies its samples by default) flown
    # forward only give the recorded loss
    problem = qt.make_problem(pieces, jax.random.PRNGKey(0), samples=2, settle=0.0, stratified=True)
    for i in (0, tuned.best_iteration):
        gains = qj.Gains.create(**tuned.info[i]["gains"])
        ev = qt.evaluate(gains, problem=problem)
        assert ev.loss.shape == (2, 2)
        np.testing.assert_allclose(float(ev.loss.mean()), tuned.loss_history[i], rtol=1e-5)
    assert ev.per_trajectory("position", "p95").shape == (2,)


def test_lanes_give_the_one_call_tuning(pieces):
    """Every iteration's worlds flown as three calls at once (lanes, each from its own thread; 10
    worlds as 4 + 4 + 2, the last call padded and the calls crossing the trajectories), the
    per-world losses and gradients combined after, tail term included: the same run as one call,
    validation and evaluate included (to float32 rounding)."""
    weights = qt.LossWeights(tail=2.0, tail_fraction=0.4)
    kw = dict(samples=5, iterations=2, settle=0.0, learning_rate=0.1, progress=False, validation=3, weights=weights)
    problem = qt.make_problem(pieces, jax.random.PRNGKey(0), samples=5, settle=0.0, stratified=True)
    lanes, parts = qt._calls(problem, 3)
    assert lanes == 3 and [int(p.steps.shape[0]) for p in parts] == [4, 4, 4]  # the split path is taken
    one, three = (qt.tune(pieces, lanes=k, **kw) for k in (1, 3))
    np.testing.assert_allclose(three.loss_history, one.loss_history, rtol=1e-5)
    np.testing.assert_allclose(three.validation_history, one.validation_history, rtol=1e-5)
    for a, b in zip(one.info, three.info):
        assert a["diverged"] == b["diverged"]
        np.testing.assert_allclose(b["grad_norm"], a["grad_norm"], rtol=1e-4)
    e1, e3 = (qt.evaluate(three.gains, problem=problem, lanes=k, weights=weights) for k in (1, 3))
    np.testing.assert_allclose(e3.loss, e1.loss, rtol=1e-5)
    with pytest.raises(ValueError, match="lanes must be"):
        qt.tune(pieces, lanes=0, **kw)


def test_early_stopping(pieces):
    # no improvement can reach min_delta: stops after `patience` iterations, keeps the start
    r = qt.tune(pieces, samples=2, iterations=8, settle=0.0, min_delta=1e9, patience=2, progress=False)
    assert r.stopped_early and len(r.loss_history) == 3 and r.best_iteration == 0
    np.testing.assert_allclose(np.asarray(r.gains.Kd), 8.5)
    # a runaway optimiser (plain SGD, huge steps) makes the loss worse: early stopping ends it and
    # the best gains seen (the initial ones) are returned
    r = qt.tune(pieces, samples=2, iterations=8, settle=0.0, optimizer=optax.sgd(300.0), patience=2,
                progress=False)
    assert r.stopped_early and r.best_iteration < len(r.loss_history) - 1
    assert r.best_loss == pytest.approx(float(np.min(r.loss_history)))


def _first_stop(values, patience, window):
    """The iterate at which tune's rule would stop on this criterion history, or None."""
    for i in range(1, len(values) + 1):
        if qt.should_stop(values[:i], patience, 1e-4, window):
            return i - 1
    return None


def test_early_stopping_rule_on_synthetic_histories():
    # a steadily improving criterion (-0.002 per iterate) with one lucky low iterate (10) and three
    # isolated spikes: the unsmoothed rule stops at iterate 20 (10 iterates without beating the lucky
    # value), the trailing median never stops
    i = np.arange(81)
    v = 0.5 - 0.002 * i
    v[10] -= 0.1
    v[[20, 33, 47]] += 0.5
    assert _first_stop(v, 10, 1) == 20
    assert _first_stop(v, 10, 5) is None
    # a real, lasting rise after iterate 30 is caught by both, `patience` iterates after the minimum
    w = np.where(i <= 30, 0.5 - 0.002 * i, 0.44 + 0.01 * (i - 30))
    assert _first_stop(w, 10, 1) == 40 and _first_stop(w, 10, 5) == 40
    # the same trend with Gaussian noise 5x the per-iterate improvement, 50 fixed seeds: the median
    # stops a still-improving run less often than the unsmoothed rule (measured 8 vs 14 of 50)
    stops = {1: 0, 5: 0}
    for seed in range(50):
        u = 0.5 - 0.002 * i + np.random.default_rng(seed).normal(0, 0.01, i.size)
        for window in stops:
            stops[window] += _first_stop(u, 10, window) is not None
    assert stops[5] <= 10 and stops[1] >= 12, stops
    # window 1 is the pre-smoothing rule; non-finite values never count as an improvement
    assert qt.should_stop([1.0, 0.5, np.nan, np.inf], patience=2)
    np.testing.assert_array_equal(qt.smoothed([3.0, 1.0, 2.0, 9.0], 3), [3.0, 2.0, 2.0, 2.0])
    with pytest.raises(ValueError, match="smoothing window"):
        qt.smoothed([1.0], 0)


def test_stratified_samples_cover_every_stratum():
    # Latin hypercube: each sampled quantity has one world in each of the n equal-probability strata
    n = 16
    start = qj.State.create([0.0, 0.0, 1.0])
    w = qj.montecarlo.sample(jax.random.PRNGKey(3), n, qj.IRIS, start, qt.DEFAULT_SWEEP, stratified=True)
    mass = np.asarray(w.vehicle.mass) / float(qj.IRIS.mass)  # Uniform(0.8, 1.2)
    np.testing.assert_array_equal(np.sort(np.floor((mass - 0.8) / 0.4 * n)), np.arange(n))
    # the start offset: Normal(0, 0.1) per axis, one world per stratum on each axis
    u = np.asarray(jax.scipy.stats.norm.cdf(w.state.position - start.position, scale=0.1))
    for axis in range(3):
        np.testing.assert_array_equal(np.sort(np.floor(u[:, axis] * n)), np.arange(n))
    iid = qj.montecarlo.sample(jax.random.PRNGKey(3), n, qj.IRIS, start, qt.DEFAULT_SWEEP)
    assert len(np.unique(np.floor((np.asarray(iid.vehicle.mass) / float(qj.IRIS.mass) - 0.8) / 0.4 * n))) < n


def test_tail_term_weights():
    # loss = mean over worlds + tail * mean over trajectories of the mean of its k worst worlds
    value = jnp.asarray([0.1, 0.5, 0.2, 0.3, 0.9, 0.4, 0.8, 0.6])  # 2 trajectories x 4 samples
    problem = qt.Problem(worlds=None, steps=None, trajectory_index=None, num_trajectories=2, samples=4)
    for tail, frac in ((0.0, 0.25), (1.0, 0.25), (2.0, 0.5)):
        w = qt._world_weights(value, problem, qt.LossWeights(tail=tail, tail_fraction=frac))
        per = np.asarray(value).reshape(2, 4)
        k = int(np.ceil(frac * 4))
        ref = per.mean() + tail * np.mean(np.sort(per, axis=1)[:, -k:].mean(axis=1))
        np.testing.assert_allclose(float(jnp.sum(w * value)), ref, rtol=1e-6)
    with pytest.raises(ValueError, match="tail_fraction"):
        qt.LossWeights(tail_fraction=0.0)


def test_saturation_margin_term(pieces):
    """The saturation-margin term (LossWeights.saturation): its value is the mean over the
    world's first ``steps`` steps of softplus(k log(d_t / threshold)) / k, d_t the pre-saturation
    demand NonlinearController records (StepStatistics.demand), recomputed here in numpy from a
    recorded flight; ``max_demand`` is the largest d_t; it passes the limit (d > 1) where the
    clipped rotor command stops at omega_max; and its gradient with respect to log Kp (the
    tuning's parameter), through the whole flight, is finite and non-zero there."""
    engine = qj.RigidEngine(qj.Scene(ground=True))
    model = engine.build(qj.IRIS, 1 / 250)
    piece = pieces[1]  # the fast back-and-forth: hard acceleration at once
    backends = (qj.NonlinearController(trajectory=piece, model=qj.IRIS),)
    gains = qt.as_gains({"Kp": 30.0, "Kr": 8.0})  # stiff, from 0.3 m off: the rotors saturate
    start = qj.State.create(np.asarray(piece.p[0]) + np.array([0.3, 0.0, 0.0]))
    s0 = sim.init(engine, model, backends, start)
    threshold, k, steps, n = 0.9, 20.0, 90, 100
    weights = qt.LossWeights(saturation=1.0, saturation_threshold=threshold, saturation_sharpness=k)
    metric = qj.metrics.tracking_losses(steps, jnp.full(4, 600.0), margin=weights.margin)

    def flight(log_kp):  # one compile: the recorded flight and the gradient of its term
        ctrl = s0.ctrl[0].replace(gains=gains.replace(Kp=jnp.exp(log_kp)))
        # checkpoint "pinned": the tuning's mode on the CPU, and the quickest to compile
        _, out = sim.rollout(engine, model, backends, s0.replace(ctrl=(ctrl,)), n, metrics={"t": metric},
                             record_states=False, checkpoint="pinned")
        t = out.metrics["t"]
        return t["saturation"], (t["max_demand"], out.statistics[0].demand, out.outcome.saturation_fraction)

    (value, (dmax, d, clipped)), grad = jax.jit(jax.value_and_grad(flight, has_aux=True))(jnp.log(gains.Kp))
    d = np.asarray(d, float)
    assert d.shape == (n,) and d[:steps].max() > 1.0  # past the limit...
    assert float(clipped) > 0  # ...where the command stops at the limit (some rotor at omega_max)
    ref = np.mean(np.logaddexp(k * np.log(np.maximum(d[:steps], 1e-6) / threshold), 0.0) / k)
    np.testing.assert_allclose(float(value), ref, rtol=1e-5)
    np.testing.assert_allclose(float(dmax), d[:steps].max(), rtol=1e-6)
    assert np.all(np.isfinite(grad)) and float(jnp.abs(grad).max()) > 1e-4, grad
    assert float(grad[0]) > 0  # stiffer along x (the 0.3 m offset) asks for more: a larger term
    with pytest.raises(ValueError, match="saturation_threshold"):
        qt.LossWeights(saturation=1.0, saturation_threshold=0.0)
    assert qt.LossWeights().margin is None and weights.margin == (threshold, k)


def test_validation_decides_early_stopping(pieces, problem):
    # validation worlds of the same shape as the training ones (2 per trajectory): one compile
    val = qt.make_problem(pieces, jax.random.PRNGKey(9), samples=2, settle=0.0)
    r = qt.tune(pieces, samples=2, iterations=3, settle=0.0, validation=val, validation_statistic="p95",
                progress=False)
    assert r.validation_history.shape == r.loss_history.shape == (4,)
    assert r.best_iteration == int(np.argmin(r.validation_history))
    # the recorded validation loss is evaluate()'s per-world loss, p95 per trajectory, averaged
    ev = qt.evaluate(qj.Gains.create(**r.info[2]["gains"]), problem=val)
    np.testing.assert_allclose(r.info[2]["validation_loss"], np.percentile(ev.loss, 95, axis=1).mean(), rtol=1e-5)
    assert qt._percentile("max") == 100.0
    with pytest.raises(ValueError, match="unknown validation_statistic 'p200'"):
        qt.tune(pieces, validation=2, validation_statistic="p200")


def test_feedforward_floor_reaches_the_tuned_controller(problem):
    """``evaluate`` / ``tune`` fly the law they are given: a floor above every thrust of the
    flight (5 m g: the feed-forward always faded) changes it (that 0 is the tutorial's law bit for
    bit is tests/test_controller.py's)."""
    gains = qt.as_gains(None)
    base = qt.evaluate(gains, problem=problem)
    faded = qt.evaluate(gains, problem=problem, feedforward_floor=5.0)
    assert np.all(np.isfinite(faded.position)) and np.max(np.abs(faded.position - base.position)) > 1e-4
    with pytest.raises(ValueError, match="feedforward_floor must be a finite number >= 0"):
        qt.tune(["ellipse"], feedforward_floor=-0.5)


def _kernel_and_generic(problem, weights, floor=0.0, backward="xla", lg=None):
    """``((loss, metrics), grad)`` of the same problem by the generic path and through the
    Pallas kernel (Pallas' interpreter on the CPU)."""
    engine = qj.RigidEngine(qj.Scene(ground=True))
    model = engine.build(qj.IRIS, 1 / 250)
    lg = qt.to_log(qt.as_gains({"Kp": [10.0, 11.0, 12.0]})) if lg is None else lg
    out = []
    for kernel in (None, (("backward", backward),)):
        vg = qt._compiled("value_and_grad", engine, qt._ByValue(qj.IRIS), weights, False, "row", None, floor, kernel)
        out.append(vg(lg, problem, model))
    return out


def _assert_same_tuning(got, want, rtol):
    (l_g, m_g), g_g = got
    (l_w, m_w), g_w = want
    np.testing.assert_allclose(float(l_g), float(l_w), rtol=rtol)
    assert set(m_g) == set(m_w)
    for k in m_w:
        np.testing.assert_allclose(np.asarray(m_g[k]), np.asarray(m_w[k]), rtol=rtol, atol=1e-12, err_msg=k)
    for name, a, b in zip(qt.GAIN_NAMES, jax.tree_util.tree_leaves(g_g), jax.tree_util.tree_leaves(g_w)):
        b = np.asarray(b)
        assert np.abs(b).max() > 0, name  # a real gradient is compared
        np.testing.assert_allclose(np.asarray(a), b, rtol=rtol, atol=rtol * np.abs(b).max(), err_msg=name)


def test_tuning_through_the_kernel_is_the_generic_path():
    """The value and gradient tune(kernel=True) compiles fly every world in the Pallas kernel
    (here in its interpreter): the loss, every world's metrics (the saturation margin included)
    and the gradient equal the generic path's (vmap of each world's own value_and_grad), and a
    world that diverged (a NaN start) is flagged and gives no gradient on both paths, whatever
    the other worlds do."""
    piece = _piece("back_and_forth_fast.csv", 0.2)
    problem = qt.make_problem([piece], jax.random.PRNGKey(3), samples=4, settle=0.0)
    p = problem.worlds.state.position
    problem = problem.replace(worlds=problem.worlds.replace(state=problem.worlds.state.replace(
        position=p.at[2, 0].set(jnp.nan))))
    generic, kernel = _kernel_and_generic(problem, qt.LossWeights(saturation=1.0), floor=0.5)
    _assert_same_tuning(kernel, generic, rtol=2e-5)
    assert list(np.asarray(kernel[0][1]["diverged"])) == [False, False, True, False]


@pytest.mark.slow  # two horizons and the backward kernel: three more kernels in the interpreter
def test_tuning_through_the_backward_kernel_over_two_horizons():
    """Trajectories of two durations are two kernel calls (the shorter first) whose worlds come
    back in the problem's order; the backward Pallas kernel gives the generic path's gradient
    too, with the tail term on and a diverged world masked out."""
    pieces = [_piece("back_and_forth_fast.csv", 0.3), _piece("ellipse.csv", 0.2)]
    problem = qt.make_problem(pieces, jax.random.PRNGKey(0), samples=2, settle=0.0)
    assert problem.horizons == (75, 50)
    p = problem.worlds.state.position
    problem = problem.replace(worlds=problem.worlds.replace(state=problem.worlds.state.replace(
        position=p.at[3, 1].set(jnp.nan))))
    weights = qt.LossWeights(saturation=1.0, tail=0.5, tail_fraction=0.5)
    generic, kernel = _kernel_and_generic(problem, weights, backward="kernel")
    _assert_same_tuning(kernel, generic, rtol=2e-5)
    assert list(np.asarray(kernel[0][1]["diverged"])) == [False, False, False, True]
    # the worlds are those of their own trajectory: the back-and-forth's differ from the ellipse's
    position = np.asarray(kernel[0][1]["position"])
    assert abs(position[0] - position[2]) > 1e-3


@pytest.mark.slow  # four kernels in the interpreter
def test_tune_and_evaluate_through_the_kernel():
    """tune(kernel=True) and evaluate(kernel=True), as users call them, give the generic path's
    histories (training and validation loss) and evaluation."""
    piece = _piece("back_and_forth_fast.csv", 0.2)
    kw = dict(samples=2, iterations=2, settle=0.0, validation=2, progress=False, feedforward_floor=0.5)
    fast = qt.tune([piece], kernel=True, backward="kernel", **kw)
    slow = qt.tune([piece], kernel=False, **kw)
    np.testing.assert_allclose(fast.loss_history, slow.loss_history, rtol=2e-5)
    np.testing.assert_allclose(fast.validation_history, slow.validation_history, rtol=2e-5)
    a = qt.evaluate(fast.gains, [piece], samples=2, settle=0.0, kernel=True)
    b = qt.evaluate(fast.gains, [piece], samples=2, settle=0.0, kernel=False)
    for name in ("position", "attitude", "effort", "max_position", "loss", "saturation", "max_demand"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=2e-5, err_msg=name)


def test_kernel_choice(monkeypatch):
    """kernel='auto' keeps the generic path on a CPU. On a GPU (its check monkeypatched, with a
    threshold of 2 worlds) it takes the kernel for forward passes, and for the gradient only with
    backward='kernel'; it stays generic below the threshold, on MJX, and for a problem without
    horizons. kernel=True is refused, naming the reason, where the kernel cannot fly the worlds;
    bad values are named."""
    engine = qj.RigidEngine(qj.Scene(ground=True))
    model = engine.build(qj.IRIS, 1 / 250)
    piece = _piece("ellipse.csv", 0.2)
    problem = qt.make_problem([piece], jax.random.PRNGKey(0), samples=2, settle=0.0)
    backends = qt._controller(qj.IRIS, "row")
    mjx, mjx_model = qt._setup("mjx", None, qj.IRIS, 1 / 250)
    options = functools.partial(qt._kernel_options, engine=engine, model=model, backends=backends)
    kernel, xla = (("backward", "kernel"),), (("backward", "xla"),)
    assert options("auto", "kernel", problems=(problem,)) is None  # the CPU
    monkeypatch.setattr(qj.batch, "on_gpu", lambda: True)
    monkeypatch.setattr(qj.batch, "KERNEL_MIN_WORLDS", 2)
    assert options("auto", "kernel", problems=(problem,)) == kernel
    assert options("auto", "xla", problems=(problem,)) is None  # the gradient stays on the fused loop
    assert options("auto", None, problems=(problem,)) == xla  # a forward pass takes the kernel
    assert options("auto", None, problems=(problem, None)) == xla
    assert options("auto", None, problems=(None,)) is None  # no validation set
    monkeypatch.setattr(qj.batch, "KERNEL_MIN_WORLDS", 3)
    assert options("auto", "kernel", problems=(problem,)) is None  # 2 worlds per horizon
    monkeypatch.setattr(qj.batch, "KERNEL_MIN_WORLDS", 2)
    assert qt._kernel_options("auto", "kernel", mjx, mjx_model, backends, (problem,)) is None
    bare = problem.replace(horizons=())
    assert options("auto", "kernel", problems=(bare,)) is None
    assert options(False, "kernel", problems=(problem,)) is None
    assert options(np.bool_(False), "kernel", problems=(problem,)) is None
    assert options(True, None, problems=(problem,)) == xla
    with pytest.raises(ValueError, match="kernel=True, but the Pallas kernel does not cover this: Problem.horizons"):
        options(True, "xla", problems=(bare,))
    moved = problem.replace(steps=problem.steps - 1)
    with pytest.raises(ValueError, match="agree with Problem.steps"):
        options(True, "xla", problems=(moved,))
    with pytest.raises(ValueError, match="kernel=True, but the Pallas kernel does not cover this"):
        qt._kernel_options(True, "xla", mjx, mjx_model, backends, (problem,))
    for bad in ("yes", 1, 0.0, None):
        with pytest.raises(ValueError, match="kernel must be True, False or 'auto'"):
            options(bad, "xla", problems=(problem,))
    with pytest.raises(ValueError, match="backward must be 'xla'"):
        options(True, "pallas", problems=(problem,))
    # refused before anything is sampled or compiled
    with pytest.raises(ValueError, match="backward must be 'xla'"):
        qt.tune([piece], backward="pallas")
    with pytest.raises(ValueError, match="kernel must be True, False or 'auto'"):
        qt.evaluate(None, [piece], kernel="always")
    with pytest.raises(ValueError, match=r"one set of gains per world: gains.Kp must be \(2, 3\)"):
        qt.kernel_metrics(engine, model, backends, qt.as_gains(None), problem)


def test_tracking_losses_refuse_several_vehicles():
    """The tuning loss measures one vehicle per world; a world of two is refused with that
    reason (from the metric's init, which reads the vehicle's hover speed)."""
    engine = qj.RigidEngine(qj.Scene(ground=False, vehicle_contacts=False))
    pair = engine.build([qj.IRIS, qj.IRIS], 1 / 250)
    speeds = np.asarray(qj.hover_rotor_speeds(qj.IRIS))
    backends = (qj.PerVehicle([[qj.ConstantRotorSpeeds(speeds)]] * 2),)
    starts = [qj.State.create((0.0, 0.0, 5.0)), qj.State.create((3.0, 0.0, 5.0))]
    s0 = sim.init(engine, pair, backends, jax.tree_util.tree_map(lambda *x: jnp.stack(x), *starts))
    with pytest.raises(ValueError, match="tracking_losses measures one vehicle per world"):
        sim.rollout(engine, pair, backends, s0, 5, metrics={"t": qj.metrics.tracking_losses(5)})


# ------------------------------------------------------------------------------------- JSON
def test_save_load_roundtrip(tmp_path, tuned):
    path = tuned.save(tmp_path / "gains.json", note="test")
    doc = json.loads((tmp_path / "gains.json").read_text())
    assert doc["format"] == qt.FORMAT and doc["note"] == "test" and len(doc["loss_history"]) == 9
    assert doc["controller"] == {"feedforward_floor": 0.0}  # the law the gains were tuned for
    g = qj.Gains.create(**doc["gains"])  # what the JSON is for
    back = qt.load_gains(path)
    fly = qj.Gains.create(**cli.parse_gains(doc["fly_gains"]))
    for name in qt.GAIN_NAMES:
        np.testing.assert_array_equal(np.asarray(getattr(back, name)), np.asarray(getattr(g, name)))
        np.testing.assert_allclose(np.asarray(getattr(g, name)), np.asarray(getattr(tuned.gains, name)), rtol=1e-7)
        np.testing.assert_allclose(np.asarray(getattr(fly, name)), np.asarray(getattr(g, name)), rtol=1e-5)
    (tmp_path / "plain.json").write_text('{"Kp": 12, "Kr": [1, 2, 3]}')
    assert np.asarray(qt.load_gains(tmp_path / "plain.json").Kr).tolist() == [1.0, 2.0, 3.0]
    (tmp_path / "bad.json").write_text('{"gains": {"Kq": 1}}')
    with pytest.raises(ValueError, match="no gains found"):
        qt.load_gains(tmp_path / "bad.json")


def test_cli_tune(tmp_path, csvs, capsys):
    out = tmp_path / "gains.json"
    args = ["tune", "--samples", "2", "--iterations", "2", "--settle", "0", "--out", str(out), "--no-progress",
            "--json", "--gains", "Kp=10", "--feedforward-floor", "0.5"]
    for path in csvs:
        args += ["--trajectory", str(path)]
    assert cli.main(args) == 0
    summary = json.loads(capsys.readouterr().out)
    doc = json.loads(out.read_text())
    assert summary["iterations"] == 2 and summary["tuned_loss"] <= summary["initial_loss"]
    assert doc["trajectories"] == [str(p) for p in csvs] and doc["samples"] == 2 and len(doc["info"]) == 3
    assert doc["weights"]["saturation"] == 0.0 and "saturation" not in doc["info"][0]  # off unless asked
    assert doc["controller"] == {"feedforward_floor": 0.5}  # what `fly --gains-file` applies
    qj.Gains.create(**doc["gains"])
    assert all(v > 0 for vs in doc["gains"].values() for v in vs)
    # `quadjax fly --gains-file` accepts the file
    code = cli.main(["fly", "--trajectory", str(csvs[0]), "--duration", "1", "--gains-file", str(out), "--json"])
    assert code == 0, capsys.readouterr().err
    assert json.loads(capsys.readouterr().out)["rms_position_error_m"] < 0.5


def test_cli_tune_bad_input(tmp_path, csvs, capsys):
    base = ["tune", "--trajectory", str(csvs[0]), "--out", str(tmp_path / "g.json"), "--no-progress"]
    assert cli.main(base + ["--gains", "Kq=1"]) == 2
    assert "unknown gain 'Kq'" in capsys.readouterr().err
    assert cli.main(base + ["--gains", "Ki=0"]) == 2
    err = capsys.readouterr().err
    assert "gain Ki" in err and "not positive" in err
    assert cli.main(base + ["--optimizer", "adamm"]) == 2
    assert "unknown optimizer 'adamm'" in capsys.readouterr().err
    assert cli.main(base + ["--samples", "0"]) == 2
    assert "argument --samples: expected an integer >= 1; got '0'" in capsys.readouterr().err
    assert cli.main(base + ["--saturation", "-1"]) == 2
    assert "argument --saturation: expected a finite number >= 0; got '-1'" in capsys.readouterr().err
    assert cli.main(base + ["--saturation-threshold", "0"]) == 2
    assert "argument --saturation-threshold: expected a finite number > 0" in capsys.readouterr().err
    assert cli.main(["tune", "--trajectory", str(tmp_path / "missing.csv"), "--out", str(tmp_path / "g.json")]) == 2
    assert not (tmp_path / "g.json").exists()


# ------------------------------------------------------------------------------------- slow
@pytest.mark.slow
def test_tune_on_mjx_matches_rigid(pieces):
    """engine="mjx": the same loss as the rigid engine (the ellipse piece flies clear of the ground,
    where the two engines agree to rounding) and a finite gradient; one MJX gradient compile."""
    kw = dict(samples=2, iterations=1, settle=0.0, progress=False)
    mjx = qt.tune(pieces[:1], engine="mjx", **kw)
    rigid = qt.tune(pieces[:1], engine="rigid", **kw)
    np.testing.assert_allclose(mjx.loss_history, rigid.loss_history, rtol=1e-4)
    assert np.isfinite(mjx.info[0]["grad_norm"]) and mjx.info[0]["grad_norm"] > 0
    np.testing.assert_allclose(mjx.info[0]["grad_norm"], rigid.info[0]["grad_norm"], rtol=1e-3)


@pytest.mark.slow
def test_example_script(tmp_path):
    import subprocess
    import sys

    proc = subprocess.run(
        [sys.executable, str(PROJECT_DIR / "examples" / "tune_gains.py"), "--results-dir", str(tmp_path),
         "--samples", "4", "--validation-samples", "8", "--eval-samples", "8", "--iterations", "6", "--no-mjx"],
        capture_output=True, text=True, timeout=1200,
    )
    assert proc.returncode in (0, 1), proc.stderr  # 1: a claim failed (possible with this tiny run)
    doc = json.loads((tmp_path / "tune_gains.json").read_text())
    assert set(doc["rigid"]) == {"ellipse", "relay_90deg_mirrored", "relay_90deg", "back_and_forth_slow",
                                 "back_and_forth_fast"}
    qj.Gains.create(**json.loads((tmp_path / "tuned_gains.json").read_text())["gains"])
    assert (tmp_path / "tune_gains.png").stat().st_size > 10_000


@pytest.mark.slow
def test_tune_on_the_ekf_estimate_with_sensor_noise():
    """tune(sensors=suite): every world carries the sensors (its own noise seed) and the controller
    flies on the EKF's estimate; the gradient through sensors, filter and flight lowers the loss."""
    from quadjax import sensors

    relay = Path(__file__).resolve().parents[1] / "quadjax" / "data" / "trajectories" / "relay_90deg.csv"
    r = qt.tune([relay], samples=2, iterations=2, sensors=sensors.SensorSuite.create(), progress=False,
                  settle=0.0)
    assert all(np.isfinite(r.loss_history)) and r.loss_history[-1] < r.loss_history[0]
    assert all(i["grad_norm"] > 0 and i["diverged"] == 0 for i in r.info)


@pytest.mark.slow  # the EKF chain in Pallas' interpreter
def test_validation_on_the_ekf_estimate_through_the_kernel():
    """The forward pass tune(sensors=...) compiles for its validation worlds (what kernel='auto'
    flies through the kernel on a GPU) flies the sensors and the EKF chain in the kernel: every
    world's metrics match the generic path's to the EKF's amplified rounding (docs/tuning.md:
    about 3e-4 relative). (The gradient through the kernel with the EKF is not tested: on the CPU
    XLA's compile of it runs out of memory, docs/tuning.md.)"""
    from quadjax import sensors

    suite = sensors.SensorSuite.create()
    problem = qt.make_problem([_piece("back_and_forth_fast.csv", 0.2)], jax.random.PRNGKey(0), samples=2,
                              settle=0.0, sensors=suite)
    engine = qj.RigidEngine(qj.Scene(ground=True))
    model = engine.build(qj.IRIS, 1 / 250)
    gains = qt.as_gains(None)
    out = [qt._compiled("metrics", engine, qt._ByValue(qj.IRIS), qt.LossWeights(), False, "row", qt._ByValue(suite),
                        0.0, kernel)(gains, problem, model) for kernel in (None, (("backward", "xla"),))]
    for k in ("position", "attitude", "effort", "max_position"):
        np.testing.assert_allclose(np.asarray(out[1][k]), np.asarray(out[0][k]), rtol=2e-3, err_msg=k)
    assert not np.asarray(out[1]["diverged"]).any()


@pytest.mark.slow
def test_documented_recipe_meets_its_targets():
    """The README's / docs/tuning.md's recipe (training key 0, the controller's feedforward_floor
    0.5), held-out trajectories and held-out samples (key 1, iid, 32 per trajectory), and 256
    fresh samples (key 7) of the relay and the mirrored relay: >= 40 % lower mean RMS position
    error than the controller's default gains and the tutorial's, each flown with the tutorial's
    law and with the floor, 95th percentile and worst sample no worse than any's (measured on the
    2-core CPU: -58.7 / -66.7 % on the ellipse, -72.0 / -66.3 % on the mirrored relay against the
    tutorial's law; worst of 256 relay / mirrored-relay samples 0.096 / 0.100 m against the
    tutorial's 0.299 / 0.320; 50-90 s). benchmarks/tune_saturation.py measures the other keys."""
    from quadjax.constants import DEFAULT_GAINS

    floor = 0.5
    result = qt.tune(["relay_90deg", "back_and_forth_fast"], samples=16, iterations=60,
                     weights=qt.LossWeights(tail=1.0, saturation=10.0), validation=64, validation_statistic="max",
                     feedforward_floor=floor, progress=False)
    assert result.feedforward_floor == floor
    assert all(e["diverged"] == 0 for e in result.info[:result.best_iteration + 1])
    checks = [(["ellipse", "relay_90deg_mirrored"], 1, 32),  # iid, another key than training
              (["relay_90deg", "relay_90deg_mirrored"], 7, 256)]  # where the rare failures show
    for names, key, samples in checks:
        problem = qt.make_problem(names, jax.random.PRNGKey(key), samples)
        tuned = qt.evaluate(result.gains, problem=problem, feedforward_floor=floor)
        assert not tuned.diverged.any()
        for label, gains, law in (("default", DEFAULT_GAINS, 0.0), ("tutorial", qt.TUTORIAL_GAINS, 0.0),
                                  ("default, floor", DEFAULT_GAINS, floor), ("tutorial, floor", qt.TUTORIAL_GAINS, floor)):
            base = qt.evaluate(gains, problem=problem, feedforward_floor=law)
            for i, name in enumerate(names):
                t, b = tuned.position[i], base.position[i]
                assert t.mean() <= 0.6 * b.mean(), (name, key, label, t.mean(), b.mean())
                assert np.percentile(t, 95) <= np.percentile(b, 95), (name, key, label)
                assert t.max() <= b.max(), (name, key, label, t.max(), b.max())