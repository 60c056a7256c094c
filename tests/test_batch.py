"""Batched rollouts: per-world parameters, padding, chunking, sharding; Monte Carlo sweeps."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import quadjax as qj
from quadjax import batch, calls, montecarlo as mc, sim

from conftest import PROJECT_DIR

ENGINE = qj.MjxEngine(qj.Scene(ground=False))
STEPS = 150


@pytest.fixture(scope="module")
def setup():
    model = ENGINE.build(qj.IRIS)
    traj = qj.load_csv(PROJECT_DIR / "quadjax" / "data" / "trajectories" / "ellipse.csv")
    backends = (qj.NonlinearController(trajectory=traj, model=qj.IRIS),)
    return model, traj, backends


def _single(model, backends, state, vehicle=None, gains=None, trajectory=None, wind=None):
    world = batch.Worlds(state=state, vehicle=vehicle, gains=gains, trajectory=trajectory, wind=wind)
    m, s0 = batch.init_world(ENGINE, model, backends, world)
    return jax.jit(lambda s: sim.rollout(ENGINE, m, backends, s, STEPS))(s0)


def test_batch_equals_single_runs_with_per_world_everything(setup):
    model, traj, backends = setup
    rng = np.random.default_rng(0)
    n = 3
    p0 = np.asarray(traj.p[0])
    states = [qj.State.create(p0 + rng.normal(size=3) * 0.2) for _ in range(n)]
    vehicles = [qj.IRIS.replace(mass=np.float64(m), drag=np.asarray(qj.IRIS.drag) * d)
                for m, d in zip([1.3, 1.5, 1.8], [0.5, 1.0, 2.0])]
    gains = [qj.Gains.create(Kp=k) for k in (6.0, 10.0, 14.0)]
    short = qj.trajectories.from_array(traj.to_numpy()[:120])
    trajs = [traj, short, traj]
    winds = [qj.wind.Wind.create((1.0, 0.0, 0.0), 0.3, key=jax.random.PRNGKey(i)) for i in range(n)]
    worlds = batch.Worlds(state=batch.stack(states), vehicle=batch.stack(vehicles), gains=batch.stack(gains),
                          trajectory=batch.stack_trajectories(trajs), wind=batch.stack(winds))
    final, out = batch.rollout(ENGINE, model, backends, worlds, STEPS, record_states=True, record_statistics=True)
    assert out.statistics[0].ep.shape == (n, STEPS, 3)
    for i in range(n):
        f_i, o_i = _single(model, backends, states[i], vehicles[i], gains[i], trajs[i], winds[i])
        np.testing.assert_allclose(out.states.position[i], o_i.states.position, atol=2e-5, rtol=0)
        np.testing.assert_allclose(out.outcome.rms_position_error[i], o_i.outcome.rms_position_error, rtol=1e-4)
    # the parameters really differ between worlds
    assert len({round(float(x), 6) for x in out.outcome.rms_position_error}) == n


@pytest.mark.slow  # CI's 10-minute budget (opt in with -m slow)
def test_chunking_matches_one_big_batch(setup):
    model, traj, backends = setup
    worlds = mc.sample(jax.random.PRNGKey(1), 10, qj.IRIS, qj.State.create(np.asarray(traj.p[0])),
                       mc.Sweep(mass=mc.Uniform(0.8, 1.2), position=mc.Normal(0.0, 0.2)))
    _, whole = batch.rollout(ENGINE, model, backends, worlds, STEPS, record_states=False, record_statistics=False)
    _, parts = batch.rollout(ENGINE, model, backends, worlds, STEPS, chunk_size=4, record_states=False,
                             record_statistics=False)
    assert isinstance(parts.outcome.rms_position_error, np.ndarray) and parts.outcome.rms_position_error.shape == (10,)
    np.testing.assert_allclose(parts.outcome.rms_position_error, whole.outcome.rms_position_error, rtol=1e-5)
    np.testing.assert_allclose(parts.outcome.min_altitude, whole.outcome.min_altitude, rtol=1e-6)


def test_diverged_world_is_flagged_and_excluded(setup):
    model, traj, backends = setup
    p0 = np.asarray(traj.p[0])
    states = batch.stack([qj.State.create(p0), qj.State.create(p0 + np.array([np.nan, 0.0, 0.0]))])
    _, out = batch.rollout(ENGINE, model, backends, batch.Worlds(state=states), STEPS, record_states=False)
    assert list(np.asarray(out.outcome.diverged)) == [False, True]
    outcome = {k: np.asarray(getattr(out.outcome, k)) for k in
               ("rms_position_error", "max_position_error", "final_position_error", "saturation_fraction", "diverged")}
    outcome["hit_ground"] = np.zeros(2, bool)
    s = mc.summarize(outcome)
    assert s["diverged"] == 1 and np.isfinite(s["rms_position_error"]["mean"])
    assert s["rms_position_error"]["mean"] == pytest.approx(float(outcome["rms_position_error"][0]))
    assert s["success_rate"] <= 0.5


def test_monte_carlo_run_summary_and_files(setup, tmp_path):
    model, traj, backends = setup
    sweep = mc.Sweep(mass=mc.Uniform(0.8, 1.2), thrust_coefficient=mc.Uniform(0.95, 1.05), drag=mc.Uniform(0.5, 1.5),
                     rotor_time_constant=mc.Uniform(0.0, 0.03), position=mc.Normal(0.0, 0.1), tilt=mc.Normal(0.0, 0.05),
                     wind_speed=mc.Uniform(0.0, 2.0), gust_std=0.3)
    worlds = mc.sample(jax.random.PRNGKey(2), 12, qj.IRIS, qj.State.create(np.asarray(traj.p[0])), sweep)
    masses = np.asarray(worlds.vehicle.mass)
    assert masses.min() >= 1.2 - 1e-6 and masses.max() <= 1.8 + 1e-6 and masses.std() > 0
    res = mc.run(ENGINE, model, backends, worlds, STEPS, chunk_size=8, record_every=10, progress=False)
    assert res.summary["worlds"] == 12 and res.positions.shape == (12, STEPS // 10, 3)
    assert 0.0 <= res.summary["success_rate"] <= 1.0
    path = res.save(tmp_path / "mc.npz")
    with np.load(path) as data:
        assert data["outcome_rms_position_error"].shape == (12,)
        assert float(data["summary_worlds"]) == 12
    png = mc.plot(res, tmp_path / "mc.png", reference=traj.to_numpy())
    assert os.path.getsize(png) > 10_000


def test_sample_is_reproducible_and_validated():
    s = mc.Sweep(mass=mc.Uniform(0.9, 1.1), wind_speed=1.0)
    a = mc.sample(jax.random.PRNGKey(3), 5, qj.IRIS, qj.State.create((0, 0, 1.0)), s)
    b = mc.sample(jax.random.PRNGKey(3), 5, qj.IRIS, qj.State.create((0, 0, 1.0)), s)
    np.testing.assert_array_equal(a.vehicle.mass, b.vehicle.mass)
    np.testing.assert_allclose(np.linalg.norm(np.asarray(a.wind.mean), axis=1), 1.0, rtol=1e-6)
    with pytest.raises(ValueError, match="low <= high"):
        mc.Uniform(1.0, 0.0)
    with pytest.raises(TypeError, match="distribution"):
        mc.Sweep(mass="heavy")


SHARD_SCRIPT = textwrap.dedent("""
    import json, sys
    import jax, numpy as np
    import quadjax as qj
    from quadjax import batch, montecarlo as mc
    assert len(jax.devices()) == 4, jax.devices()
    engine = qj.MjxEngine(qj.Scene(ground=False))
    model = engine.build(qj.IRIS)
    traj = qj.load_csv(sys.argv[1])
    backends = (qj.NonlinearController(trajectory=traj, model=qj.IRIS),)
    worlds = mc.sample(jax.random.PRNGKey(0), 10, qj.IRIS, qj.State.create(np.asarray(traj.p[0])),
                       mc.Sweep(mass=mc.Uniform(0.8, 1.2), position=mc.Normal(0.0, 0.2)))
    _, sharded = batch.rollout(engine, model, backends, worlds, 100, record_states=False, record_statistics=False)
    assert len(sharded.outcome.rms_position_error.sharding.device_set) == 4
    _, single = batch.rollout(engine, model, backends, worlds, 100, shard=False, record_states=False,
                              record_statistics=False)
    print(json.dumps({"sharded": np.asarray(sharded.outcome.rms_position_error).tolist(),
                      "single": np.asarray(single.outcome.rms_position_error).tolist()}))
""")


@pytest.mark.slow  # CI's 10-minute budget; opt in with -m slow
def test_sharded_over_4_cpu_devices_equals_unsharded(tmp_path):
    script = tmp_path / "shard.py"
    script.write_text(SHARD_SCRIPT)
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=4", "JAX_PLATFORMS": "cpu"}
    proc = subprocess.run([sys.executable, str(script), str(PROJECT_DIR / "quadjax" / "data" / "trajectories" / "ellipse.csv")],
                          capture_output=True, text=True, env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    np.testing.assert_allclose(result["sharded"], result["single"], rtol=1e-5)


# The rigid-engine batch that the two device tests below fly (7 worlds: a split over two devices
# pads one); their subprocess scripts run it, and the second test's reference runs it here.
SEVEN_WORLDS = textwrap.dedent("""
    import jax, numpy as np
    import quadjax as qj
    from quadjax import batch, montecarlo as mc
    engine = qj.RigidEngine(qj.Scene(ground=True))
    model = engine.build(qj.IRIS)
    traj = qj.load_csv(TRAJECTORY)
    backends = (qj.NonlinearController(trajectory=traj, model=qj.IRIS),)
    worlds = mc.sample(jax.random.PRNGKey(1), 7, qj.IRIS, qj.State.create(np.asarray(traj.p[0])),
                       mc.Sweep(mass=mc.Uniform(0.8, 1.2), position=mc.Normal(0.0, 0.2)))
""")

CORES_SCRIPT = textwrap.dedent("""
    import json, sys
    import quadjax as qj
    count = qj.use_cpu_cores(2)          # before the first computation: JAX makes 2 CPU devices
    TRAJECTORY = sys.argv[1]
""") + SEVEN_WORLDS + textwrap.dedent("""
    kw = dict(record_states=False, record_statistics=False, fused=True)
    _, sharded = batch.rollout(engine, model, backends, worlds, 200, **kw)
    _, single = batch.rollout(engine, model, backends, worlds, 200, shard=False, **kw)
    errors = {}
    for bad in (3, 0):
        try:
            qj.use_cpu_cores(bad)
        except (RuntimeError, ValueError) as exc:
            errors[bad] = f"{type(exc).__name__}: {exc}"
    print(json.dumps({"count": count, "devices": len(jax.devices()), "again": qj.use_cpu_cores(),
                      "placed": len(sharded.outcome.rms_position_error.sharding.device_set),
                      "sharded": np.asarray(sharded.outcome.rms_position_error).tolist(),
                      "single": np.asarray(single.outcome.rms_position_error).tolist(), "errors": errors}))
""")


def _cpu_cores_child(tmp_path, name: str, source: str, timeout: float = 600) -> tuple[dict, dict]:
    """Run ``source`` (a script that calls ``qj.use_cpu_cores``) in a fresh CPU-only interpreter
    on the ellipse, without the parent's XLA_FLAGS; its last stdout line as JSON, and the env."""
    script = tmp_path / name
    script.write_text(source)
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["JAX_PLATFORMS"] = "cpu"
    # this checkout's quadjax, not whatever the interpreter has installed
    env["PYTHONPATH"] = os.pathsep.join([str(PROJECT_DIR)] + [p for p in [env.get("PYTHONPATH")] if p])
    args = [sys.executable, str(script), str(PROJECT_DIR / "quadjax" / "data" / "trajectories" / "ellipse.csv")]
    proc = subprocess.run(args, capture_output=True, text=True, env=env, timeout=timeout)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1]), env


@pytest.mark.slow  # CI's 10-minute budget (opt in with -m slow)
def test_use_cpu_cores_makes_devices_that_batches_shard_over(tmp_path):
    r, env = _cpu_cores_child(tmp_path, "cores.py", CORES_SCRIPT)
    assert r["count"] == r["devices"] == r["again"] == r["placed"] == 2
    np.testing.assert_allclose(r["sharded"], r["single"], rtol=1e-5)  # 7 worlds: one padded
    assert r["errors"]["3"].startswith("RuntimeError") and "before the first JAX computation" in r["errors"]["3"]
    assert r["errors"]["0"].startswith("ValueError") and "positive" in r["errors"]["0"]
    # the user's XLA_FLAGS device count wins over the call's
    env["XLA_FLAGS"] = "--xla_force_host_platform_device_count=3"
    proc = subprocess.run([sys.executable, "-c", "import quadjax as qj, jax; print(qj.use_cpu_cores(2), "
                           "len(jax.devices()))"], capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.split()[-2:] == ["3", "3"]


SEGMENTS_SCRIPT = textwrap.dedent("""
    import json, sys
    import quadjax as qj
    qj.use_cpu_cores(2)
    TRAJECTORY = sys.argv[1]
""") + SEVEN_WORLDS + textwrap.dedent("""
    # mc.run with a progress bar flies in segments (steps_per_call): the carry between the calls must
    # stay split over the devices, also where XLA hands back a leaf that is the same in every world
    kw = dict(record_states=False, record_statistics=False, fused=True)
    _, whole = batch.rollout(engine, model, backends, worlds, 200, **kw)
    _, parts = batch.rollout(engine, model, backends, worlds, 200, steps_per_call=50, **kw)
    result = mc.run(engine, model, backends, worlds, 200, progress=True)
    # 64 worlds fill one call exactly (no padding, the worlds as given): still split over the devices
    worlds64 = mc.sample(jax.random.PRNGKey(2), 64, qj.IRIS, qj.State.create(np.asarray(traj.p[0])),
                         mc.Sweep(mass=mc.Uniform(0.8, 1.2)))
    _, exact = batch.rollout(engine, model, backends, worlds64, 20, **kw)
    print(json.dumps({"devices": len(jax.devices()),
                      "shards": [s.data.shape[0] for s in exact.outcome.rms_position_error.addressable_shards],
                      "whole": np.asarray(whole.outcome.rms_position_error).tolist(),
                      "parts": np.asarray(parts.outcome.rms_position_error).tolist(),
                      "mc": np.asarray(result.outcome["rms_position_error"]).tolist()}))
""")


def test_segmented_flight_over_two_devices(tmp_path):
    """Flights in segments (``steps_per_call``; ``mc.run``'s progress bar) over two CPU devices give
    the one-call results (a regression: the second segment refused the first's carry)."""
    r, _ = _cpu_cores_child(tmp_path, "segments.py", SEGMENTS_SCRIPT)
    assert r["devices"] == 2 and r["shards"] == [32, 32]  # split, not replicated
    # within an ulp or two: the segments are a program of their own, compiled apart from the one call
    np.testing.assert_allclose(r["parts"], r["whole"], rtol=1e-6)
    np.testing.assert_allclose(r["mc"], r["whole"], rtol=1e-6)


PER_WORLD_SCRIPT = textwrap.dedent("""
    import json, sys
    import jax, numpy as np
    import quadjax as qj
    from quadjax import montecarlo as mc
    qj.use_cpu_cores(2)
    engine = qj.RigidEngine(qj.Scene(ground=True))
    model = engine.build(qj.IRIS)
    traj = qj.load_csv(sys.argv[1])
    backends = (qj.NonlinearController(trajectory=traj),)  # each world's own vehicle as its model
    worlds = mc.sample(jax.random.PRNGKey(5), 1024, qj.IRIS, qj.State.create(np.asarray(traj.p[0])),
                       mc.Sweep(mass=mc.Uniform(0.8, 1.2), thrust_coefficient=mc.Uniform(0.9, 1.1)))
    both = mc.run(engine, model, backends, worlds, 50, progress=False)
    one = mc.run(engine, model, backends, worlds, 50, progress=False, shard=False)
    print(json.dumps({"devices": len(jax.devices()), "both": both.outcome["rms_position_error"].tolist(),
                      "one": one.outcome["rms_position_error"].tolist()}))
""")


def test_per_world_controller_models_over_two_devices(tmp_path):
    """A sweep whose controller models each world's own vehicle, over two CPU devices (a
    regression: 1,024 such worlds deadlocked in jaxlib's LAPACK SVD, each device's half waiting on
    the same thread pool; quadjax.linalg.pinv has no LAPACK call). The timeout is the test."""
    r, _ = _cpu_cores_child(tmp_path, "per_world.py", PER_WORLD_SCRIPT, timeout=180)
    assert r["devices"] == 2
    np.testing.assert_allclose(r["both"], r["one"], rtol=1e-5, atol=1e-8)  # m


HOSTS_SCRIPT = textwrap.dedent("""
    import json, sys
    import jax
    process, port = int(sys.argv[1]), sys.argv[2]
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(f"localhost:{port}", num_processes=2, process_id=process)
    TRAJECTORY = sys.argv[3]
""") + SEVEN_WORLDS + textwrap.dedent("""
    _, r = batch.rollout(engine, model, backends, worlds, 200, record_states=False, record_statistics=False)
    print(json.dumps({"processes": jax.process_count(), "devices": len(jax.devices()),
                      "rms": np.asarray(r.outcome.rms_position_error).tolist()}))
""")


@pytest.mark.slow  # CI's 10-minute budget (opt in with -m slow)
def test_two_processes_under_jax_distributed_equal_one(tmp_path):
    """The same rollout call over two hosts (two local processes, one CPU device each, gloo)."""
    import socket

    script = tmp_path / "hosts.py"
    script.write_text(HOSTS_SCRIPT)
    with socket.socket() as s:
        s.bind(("localhost", 0))
        port = str(s.getsockname()[1])
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["JAX_PLATFORMS"] = "cpu"
    traj_path = str(PROJECT_DIR / "quadjax" / "data" / "trajectories" / "ellipse.csv")
    procs = [subprocess.Popen([sys.executable, str(script), str(i), port, traj_path], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True, env=env) for i in range(2)]
    outs = [p.communicate(timeout=600) for p in procs]
    for p, (out, err) in zip(procs, outs):
        assert p.returncode == 0, err[-3000:]
    results = [json.loads(out.strip().splitlines()[-1]) for out, _ in outs]
    here = {"TRAJECTORY": traj_path}
    exec(SEVEN_WORLDS, here)  # the same worlds, flown in this process on one device
    _, ref = batch.rollout(here["engine"], here["model"], here["backends"], here["worlds"], 200, shard=False,
                           record_states=False, record_statistics=False)
    for r in results:
        assert r["processes"] == 2 and r["devices"] == 2
        np.testing.assert_allclose(r["rms"], np.asarray(ref.outcome.rms_position_error), rtol=1e-5)


def _carries_statistics(tree) -> bool:
    leaves = jax.tree_util.tree_leaves(tree, is_leaf=lambda x: isinstance(x, qj.StepStatistics))
    return any(isinstance(x, qj.StepStatistics) for x in leaves)


def _spy_on_loops(monkeypatch):
    """The ``carry_statistics`` of every loop started from now on."""
    seen, start = [], sim.Loop.start

    def spy(self, *args, **kwargs):
        seen.append(self.carry_statistics)
        return start(self, *args, **kwargs)

    monkeypatch.setattr(sim.Loop, "start", spy)
    return seen


@pytest.mark.parametrize("path", ["arrays", "fused", "segments", "kernel"])
def test_final_state_false_flies_the_same_rollout_without_carrying_statistics(path, monkeypatch):
    # what mc.run and tuning fly: no final state, so the loop's carry leaves the per-step
    # statistics out; every metric, flag and recorded statistic stays the same
    engine = qj.RigidEngine(qj.Scene())
    model = engine.build(qj.IRIS)
    traj = qj.load_csv(PROJECT_DIR / "quadjax" / "data" / "trajectories" / "relay_90deg.csv")
    # a chain: the statistics sit in a stage's state
    backends = (qj.backends.chain(qj.NonlinearController(trajectory=traj, Ki=0.5, Kr=2.0)),)
    sweep = mc.Sweep(mass=mc.Uniform(0.8, 1.2), position=mc.Normal(0.0, 0.2), wind_speed=mc.Uniform(0.0, 3.0),
                     gust_std=mc.Uniform(0.0, 1.0))
    worlds = mc.sample(jax.random.PRNGKey(4), 24, qj.IRIS, qj.State.create(np.asarray(traj.p[0])), sweep)
    steps = 100
    kw = {"arrays": dict(fused=False), "fused": dict(fused=True), "segments": dict(fused=True, steps_per_call=50),
          "kernel": dict(fused="kernel", block=16)}[path]
    if path != "kernel":
        kw.update(record_statistics=True, record_every=10)
    final, full = batch.rollout(engine, model, backends, worlds, steps, host=True, **kw)
    seen = _spy_on_loops(monkeypatch)
    none, lean = batch.rollout(engine, model, backends, worlds, steps, host=True, final_state=False, **kw)
    assert none is None and _carries_statistics(final)
    assert seen and not any(seen)  # every loop this path started left the statistics out
    flat_full, tree_full = jax.tree_util.tree_flatten(full)
    flat_lean, tree_lean = jax.tree_util.tree_flatten(lean)
    assert tree_full == tree_lean
    for a, b in zip(flat_full, flat_lean):
        np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-6)  # float32 rounding: XLA fuses the lean loop differently
    assert np.ptp(full.outcome.rms_position_error) > 0.01  # the worlds differ
    # the loop's carry: no statistics with carry_statistics=False
    m, s0 = batch.init_world(engine, model, backends, jax.tree_util.tree_map(lambda x: x[0], worlds))
    for components in (False, True):
        carry, _, _ = sim.Loop(engine, backends, carry_statistics=False).start(m, s0, components)
        assert not _carries_statistics(carry)
        assert _carries_statistics(sim.Loop(engine, backends).start(m, s0, components)[0])


def test_final_state_false_with_several_vehicles_and_observers(monkeypatch):
    # a multi-vehicle world (PerVehicle computes its statistics from each vehicle's states) whose
    # vehicles each run a controller and an observing second one
    engine = qj.RigidEngine(qj.Scene(ground=False, vehicle_contacts=False))
    model = engine.build([qj.IRIS, qj.IRIS])
    b = qj.PerVehicle([[qj.backends.observe(qj.NonlinearController(), qj.NonlinearController(Kp=4.0))],
                       [qj.NonlinearController(Kp=6.0)]])
    start = batch.stack([qj.State.create((0.0, 0.0, 5.0)), qj.State.create((3.0, 0.0, 5.0))])
    s0 = sim.init(engine, model, (b,), start)
    run = lambda final_state: jax.jit(lambda s: sim.rollout(engine, model, (b,), s, 60, final_state=final_state))(s0)
    final, full = run(True)
    seen = _spy_on_loops(monkeypatch)
    none, lean = run(False)
    assert none is None and seen == [False] and _carries_statistics(final)
    for a, c in zip(jax.tree_util.tree_leaves(full), jax.tree_util.tree_leaves(lean)):
        np.testing.assert_allclose(c, a, rtol=1e-5, atol=1e-6)
    assert full.statistics[0].ep.shape == (60, 2, 3)
    carry, _, _ = sim.Loop(engine, (b,), carry_statistics=False).start(model, s0, False)
    assert not _carries_statistics(carry)


def test_a_backend_reading_its_last_statistics_is_told_why_in_a_lean_loop():
    # the backend contract: statistics are an output of update; a loop without a final state
    # does not carry them, and a backend that reads them back is told so (not a bare None)
    engine = qj.RigidEngine(qj.Scene(ground=False))
    model = engine.build(qj.IRIS)
    nc = qj.NonlinearController()

    def update(state, sensors, cs, dt):
        last_error = cs.statistics.ep  # against the contract
        del last_error
        return nc.update(state, sensors, cs, dt)

    reader = qj.backends.Backend(init=nc.init, update=update, name="reader")
    s0 = sim.init(engine, model, (reader,), qj.State.create((0.0, 0.0, 2.0)))
    sim.rollout(engine, model, (reader,), s0, 5)  # carried: allowed
    with pytest.raises(AttributeError, match=r"statistics\.ep: this loop does not carry"):
        sim.rollout(engine, model, (reader,), s0, 5, final_state=False)


def test_batched_like_batches_a_leaf_under_vmap_and_changes_no_value():
    """_pytree.batched_like: under vmap the tree comes out batched where the reference is (what
    lets vmap batch the loop's step once: Loop.start, Loop.scan, the controller's integral),
    every value unchanged, NaN references included; outside vmap it is the identity."""
    from quadjax._pytree import batched_like

    zeros = {"a": jnp.zeros(3), "n": jnp.asarray(-1, jnp.int32), "b": jnp.asarray(False)}
    ref = jnp.asarray([1.0, jnp.nan, 3.0, jnp.inf])
    plain = jax.vmap(lambda r: zeros, out_axes=None)(ref)  # unbatched: out_axes=None is allowed
    assert jax.tree_util.tree_structure(plain) == jax.tree_util.tree_structure(zeros)
    with pytest.raises(ValueError, match="out_axes"):  # batched: out_axes=None is refused
        jax.vmap(lambda r: batched_like(zeros, r), out_axes=None)(ref)
    out = jax.vmap(lambda r: batched_like(zeros, r))(ref)
    np.testing.assert_array_equal(out["a"], np.zeros((4, 3)))
    np.testing.assert_array_equal(out["n"], np.full(4, -1))
    assert out["n"].dtype == jnp.int32 and out["b"].dtype == jnp.bool_ and not np.any(out["b"])
    values = jnp.asarray([jnp.nan, -0.0, 2.5])
    same = jax.jit(batched_like)(values, ref)
    np.testing.assert_array_equal(np.asarray(same).view(np.uint32), np.asarray(values).view(np.uint32))
    assert batched_like(zeros, {"i": jnp.asarray(1)}) is zeros  # no floating reference: nothing to do


@pytest.fixture(scope="module")
def windy_rigid():
    """60 windy worlds of the rigid engine (the fused loop): mass, drag, start, mean wind, gusts."""
    traj = qj.load_csv(PROJECT_DIR / "quadjax" / "data" / "trajectories" / "relay_90deg.csv")
    engine = qj.RigidEngine(qj.Scene())
    backends = (qj.NonlinearController(trajectory=traj, model=qj.IRIS, Ki=0.5, Kr=2.0),)
    sweep = mc.Sweep(mass=mc.Uniform(0.8, 1.2), drag=mc.Uniform(0.5, 1.5), position=mc.Normal(0.0, 0.1),
                     wind_speed=mc.Uniform(0.0, 4.0), gust_std=mc.Uniform(0.0, 1.0))
    worlds = mc.sample(jax.random.PRNGKey(3), 70, qj.IRIS, qj.State.create(np.asarray(traj.p[0])), sweep)
    return engine, engine.build(qj.IRIS), backends, worlds


def _assert_close_tree(a, b):
    """The same tree; integer and boolean leaves equal, floating ones to float32 rounding."""
    flat_a, tree_a = jax.tree_util.tree_flatten_with_path(a)
    flat_b, tree_b = jax.tree_util.tree_flatten_with_path(b)
    assert tree_a == tree_b
    for (path, x), (_, y) in zip(flat_a, flat_b):
        x, y, name = np.asarray(x), np.asarray(y), jax.tree_util.keystr(path)
        if np.issubdtype(x.dtype, np.floating):
            atol = 1e-3 if "acceleration" in name else 1e-5
            np.testing.assert_allclose(x, y, rtol=1e-5, atol=atol, err_msg=name)
        else:
            np.testing.assert_array_equal(x, y, err_msg=name)


def test_lanes_and_chunks_give_one_calls_values(windy_rigid):
    """Lanes (calls flown at once from host threads) and chunks split the batch into calls of
    other sizes: every world's results are those of one call (to rounding: a call of other shapes
    is vectorised differently at its edges), in the order of the worlds."""
    engine, model, backends, worlds = windy_rigid
    kw = dict(host=True, record_states=True, record_every=20)
    whole = batch.rollout(engine, model, backends, worlds, 200, lanes=1, **kw)
    for options in (dict(lanes=2), dict(lanes=3), dict(lanes=2, chunk_size=50), dict(lanes=1, chunk_size=15)):
        _assert_close_tree(batch.rollout(engine, model, backends, worlds, 200, **options, **kw), whole)
    one, three = (mc.run(engine, model, backends, worlds, 200, progress=False, lanes=k) for k in (1, 3))
    for key, values in one.outcome.items():
        if np.issubdtype(np.asarray(values).dtype, np.floating):
            np.testing.assert_allclose(three.outcome[key], values, rtol=1e-5, atol=1e-6, err_msg=key)
        else:
            np.testing.assert_array_equal(three.outcome[key], values, err_msg=key)


def test_lanes_fly_in_threads_and_hand_rows_over_one_call_at_a_time(windy_rigid):
    """With steps_per_call, every call's rows reach rows_sink with its first world, from the lane
    threads, never two at once; the streamed rows are those kept by one lane."""
    import threading
    import time

    engine, model, backends, worlds = windy_rigid
    kw = dict(host=True, record_states=True, record_every=20)
    _, whole = batch.rollout(engine, model, backends, worlds, 200, lanes=1, steps_per_call=100, **kw)
    got, threads, inside = {}, set(), []

    def sink(first_world, first_row, rows):
        inside.append(1)
        assert len(inside) == 1, "rows_sink entered by two lanes at once"
        threads.add(threading.current_thread().name)
        time.sleep(0.01)  # long enough for another lane to arrive
        got[(first_world, first_row)] = rows["_recording"][1].position
        inside.pop()

    _, out = batch.rollout(engine, model, backends, worlds, 200, lanes=3, steps_per_call=100, rows_sink=sink, **kw)
    assert out.states is None
    assert all(name.startswith("quadjax-lane") for name in threads) and len(threads) >= 2
    firsts = sorted({w for w, _ in got})
    assert firsts == [0, 24, 48]  # three calls of 24 worlds (70 padded to 72)
    position = np.concatenate([np.concatenate([got[(w, r)] for r in (0, 5)], axis=1) for w in firsts])
    np.testing.assert_array_equal(position, whole.states.position)


def test_lanes_are_validated_and_follow_the_cores(monkeypatch, windy_rigid):
    engine, model, backends, worlds = windy_rigid
    for bad in (0, -1, True, 1.5, "all"):
        with pytest.raises(ValueError, match="lanes must be 'auto' or a positive whole number"):
            batch.rollout(engine, model, backends, worlds, 10, lanes=bad)
    monkeypatch.setattr(calls, "available_cores", lambda: 4)
    assert calls.default_lanes(4096) == 4
    assert calls.default_lanes(300) == 2  # at least LANE_MIN_WORLDS worlds a lane
    assert calls.default_lanes(100) == 1
    assert calls.default_lanes(4096, devices=2) == 1  # several devices: sharded instead
    # calls of equal size, a multiple of the lanes, at most CPU_CALL_WORLDS, whole vectors a device
    assert calls.plan(4096, 4096, 2) == (2, 2048)
    assert calls.plan(10_000, 10_000, 2) == (2, 1696)  # 6 calls of at most CPU_CALL_WORLDS, whole vectors
    assert calls.plan(10_000, 10_000, 1, devices=2) == (1, 3392)  # 3 calls, 1,696 worlds a device
    assert calls.plan(17_000, 16_384, 2) == (2, 1728)  # 10 calls, none mostly padding
    assert calls.plan(300, 100, 2) == (2, 50)  # at most chunk_size worlds in flight
    assert calls.plan(70, 70, 3) == (3, 24)
    assert calls.plan(70, 70, 1, devices=2) == (1, 70)  # one call, 35 worlds a device
    assert calls.plan(5, 5, "auto") == (1, 5)
    monkeypatch.setattr(jax, "process_count", lambda: 2)
    with pytest.raises(ValueError, match="several processes"):
        batch.rollout(engine, model, backends, worlds, 10, lanes=2)
    monkeypatch.undo()
    with pytest.raises(TypeError, match="cannot run under jax.jit"):  # not XLA's "lowered and compiled"
        jax.jit(lambda w: batch.rollout(engine, model, backends, w, 10)[1].outcome.rms_position_error)(worlds)


def test_a_failing_lane_stops_the_others_before_the_error_is_raised(windy_rigid):
    """At the first error no further call starts and the running lanes stop at their next segment:
    once rollout raises, nothing of it is still working (rows_sink is never called again)."""
    import time

    engine, model, backends, worlds = windy_rigid
    seen = []

    def sink(first_world, first_row, rows):
        seen.append((first_world, first_row))
        if (first_world, first_row) == (24, 2):  # the middle call's third segment: the others mid-flight
            raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        batch.rollout(engine, model, backends, worlds, 200, lanes=3, steps_per_call=20, record_states=True,
                      record_every=20, rows_sink=sink, host=True)
    after = list(seen)
    time.sleep(0.5)
    assert seen == after  # nothing still running once the error is raised
    assert after[-1] == (24, 2) and len(after) < 3 * 10  # nothing reached the sink after the failed call


def test_lanes_fly_one_call_at_a_time_where_a_custom_kernel_runs(windy_rigid, monkeypatch, request):
    """A flight that calls LAPACK (here a controller model of each world's vehicle whose
    allocation is taken by ``jnp.linalg.pinv``, an SVD, as quadjax did before linalg.pinv) splits
    each batch over jaxlib's thread pool; two such calls at once deadlocked there (found by
    tests/test_health.py's planted sweep). calls.concurrent_safe reads the custom call from the
    compiled program, and rollout then flies one call at a time (here within a timeout: without
    the check this flight hangs)."""
    import threading

    from quadjax import linalg

    monkeypatch.setattr(linalg, "pinv", jnp.linalg.pinv)  # the SVD back in every world's allocation
    batch._compiled.cache_clear()  # programs compiled before the patch have no SVD...
    request.addfinalizer(batch._compiled.cache_clear)  # ...and none compiled with it outlives the test
    engine, model, _, _ = windy_rigid
    traj = qj.load_csv(PROJECT_DIR / "quadjax" / "data" / "trajectories" / "relay_90deg.csv")
    worlds = mc.sample(jax.random.PRNGKey(4), 640, qj.IRIS, qj.State.create(np.asarray(traj.p[0])),
                       mc.Sweep(mass=mc.Uniform(0.9, 1.1)))  # two lanes of 320 deadlocked
    per_world = (qj.NonlinearController(trajectory=traj),)  # the model of each world's own vehicle
    nominal = (qj.NonlinearController(trajectory=traj, model=qj.IRIS),)
    kw = tuple(sorted(dict(record_states=False, record_statistics=False, fused=True, final_state=False).items()))
    part = calls.take(worlds, 0, 32)
    lowered = {name: batch._compiled(engine, b, 50, kw, False).lower(model, part, None).compile()
               for name, b in (("per_world", per_world), ("nominal", nominal))}
    assert not calls.concurrent_safe(lowered["per_world"])
    assert calls.concurrent_safe(lowered["nominal"])
    done = []
    flight = threading.Thread(target=lambda: done.append(
        batch.rollout(engine, model, per_world, worlds, 50, lanes=2, final_state=False, host=True)), daemon=True)
    flight.start()
    flight.join(timeout=300)
    assert done, "two lanes of LAPACK calls did not finish"
    _, one = batch.rollout(engine, model, per_world, worlds, 50, lanes=1, final_state=False, host=True)
    np.testing.assert_allclose(done[0][1].outcome.rms_position_error, one.outcome.rms_position_error, rtol=1e-5,
                               atol=1e-8)


def test_per_world_controller_models_have_no_custom_kernel(windy_rigid):
    """A controller without ``model=`` builds each world's allocation from its own vehicle inside
    the flight: quadjax.linalg.pinv, no LAPACK call, so such flights run in several lanes and over
    several devices (the LAPACK SVD deadlocked there)."""
    engine, model, _, _ = windy_rigid
    traj = qj.load_csv(PROJECT_DIR / "quadjax" / "data" / "trajectories" / "relay_90deg.csv")
    worlds = mc.sample(jax.random.PRNGKey(4), 32, qj.IRIS, qj.State.create(np.asarray(traj.p[0])),
                       mc.Sweep(mass=mc.Uniform(0.9, 1.1), thrust_coefficient=mc.Uniform(0.9, 1.1)))
    per_world = (qj.NonlinearController(trajectory=traj),)
    for fused in (False, True):
        kw = tuple(sorted(dict(record_states=False, record_statistics=False, fused=fused, final_state=False).items()))
        compiled = batch._compiled(engine, per_world, 50, kw, False).lower(model, worlds, None).compile()
        assert calls.concurrent_safe(compiled), f"fused={fused}: a custom call in the flight"
