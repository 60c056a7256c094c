"""Long flights: the loop flown in calls of steps (same results), rows streamed to disk, durations
that cannot fit refused, and an hour of flight (slow)."""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np
import pytest

import quadjax as qj
from quadjax import batch, recording
from quadjax import montecarlo as mc

TRAJ = Path(__file__).resolve().parents[1] / "quadjax" / "data" / "trajectories"


@pytest.fixture(scope="module")
def setup():
    engine = qj.get_engine("rigid")
    model = engine.build(qj.IRIS, 1 / 250)
    relay = qj.load_csv(TRAJ / "relay_90deg.csv")
    backends = (qj.NonlinearController(trajectory=relay),)
    sweep = mc.Sweep(mass=mc.Uniform(0.9, 1.1), wind_speed=mc.Uniform(0.0, 3.0), gust_std=0.5)
    worlds = mc.sample(jax.random.key(1), 20, qj.IRIS, qj.State.create(np.asarray(relay.p[0])), sweep)
    return engine, model, backends, worlds


@pytest.mark.parametrize("fused", [False, True])
def test_calls_of_steps_give_one_calls_results(setup, fused):
    """Final state, outcome, health and recorded rows, with wind gusts on: equal to float32
    rounding (the pieces are compiled apart, so XLA may fuse a few operations differently:
    a few 1-ulp differences; the acceleration, a difference of velocities over dt, shows them
    250 times larger), integers and flags exactly."""
    engine, model, backends, worlds = setup
    kw = dict(record_states=True, record_every=10, fused=fused, host=True)
    whole = batch.rollout(engine, model, backends, worlds, 600, **kw)
    parts = batch.rollout(engine, model, backends, worlds, 600, steps_per_call=150, **kw)
    flat_a, tree_a = jax.tree_util.tree_flatten_with_path(whole)
    flat_b, tree_b = jax.tree_util.tree_flatten_with_path(parts)
    assert tree_a == tree_b
    for (path, a), (_, b) in zip(flat_a, flat_b):
        a, b = np.asarray(a), np.asarray(b)
        if np.issubdtype(a.dtype, np.floating):
            atol = 1e-3 if "acceleration" in jax.tree_util.keystr(path) else 1e-5
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=atol, err_msg=jax.tree_util.keystr(path))
        else:
            np.testing.assert_array_equal(a, b)
    assert parts[1].states.position.shape == (20, 60, 3)


def test_rows_streamed_to_disk(setup, tmp_path):
    engine, model, backends, worlds = setup
    _, whole = batch.rollout(engine, model, backends, worlds, 600, record_states=True, record_every=10, host=True,
                             chunk_size=8)
    rec = recording.NpyRecorder(tmp_path / "rec", worlds.size, 60)
    _, out = batch.rollout(engine, model, backends, worlds, 600, record_states=True, record_every=10, host=True,
                           chunk_size=8, steps_per_call=200, rows_sink=rec)
    assert out.states is None  # streamed, not kept
    got = recording.load(tmp_path / "rec")
    np.testing.assert_allclose(got["states.position"], whole.states.position, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(got["rotor_ref"], whole.rotor_ref, rtol=2e-6, atol=1e-3)
    with pytest.raises(FileExistsError, match="already holds a recording"):
        recording.NpyRecorder(tmp_path / "rec", worlds.size, 60)


def test_what_cannot_fit_is_refused(setup):
    engine, model, backends, worlds = setup
    with pytest.raises(ValueError, match=r"num_steps must be between 1 and 2,147,483,646 .*got 3,000,000,000"):
        batch.rollout(engine, model, backends, worlds, 3_000_000_000)
    with pytest.raises(ValueError, match=r"steps_per_call \(300\) must divide num_steps \(1000\)"):
        batch.rollout(engine, model, backends, worlds, 1000, steps_per_call=300)
    with pytest.raises(ValueError, match="give steps_per_call"):
        batch.rollout(engine, model, backends, worlds, 1000, rows_sink=print)
    huge = batch.broadcast(jax.tree_util.tree_map(lambda x: x[0], worlds), 4096)
    with pytest.raises(ValueError, match=r"results would take [0-9.]+ GiB, more than this host's memory"):
        batch.rollout(engine, model, backends, huge, 2_000_000, record_states=True, host=True)


@pytest.mark.slow
def test_an_hour_of_flight():
    """900,000 steps at 250 Hz of the built-in curve: the attitude stays a unit quaternion to
    1e-6, the controller's clock reads the hour, nothing is flagged, rows go to disk."""
    import resource
    import tempfile

    engine = qj.get_engine("rigid")
    model = engine.build(qj.IRIS, 1 / 250)
    worlds = batch.Worlds(state=batch.stack([qj.State.create([-5.0, 0.0, 1.0])]))
    with tempfile.TemporaryDirectory() as d:
        rec = recording.NpyRecorder(Path(d) / "rec", 1, 900_000 // 250)
        before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        final, out = batch.rollout(engine, model, (qj.NonlinearController(),), worlds, 900_000, steps_per_call=90_000,
                                   fused=True, host=True, record_states=True, record_every=250, rows_sink=rec)
        grown = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024  # MiB (Linux: KiB)
        assert recording.load(Path(d) / "rec")["states.position"].shape == (1, 3600, 3)
    q = np.asarray(final.physics.quaternion, np.float64)
    assert abs(np.linalg.norm(q) - 1.0) < 1e-6
    assert abs(float(final.ctrl[0].memory.time[0]) - 3595.0) < 3e-4  # -5 s + 900,000 x 0.004 s
    assert not bool(out.outcome.diverged[0]) and not bool(out.health.failed[0])
    assert grown < 400, f"host memory grew {grown:.0f} MiB"


def test_a_killed_sweep_resumes(setup, tmp_path, monkeypatch):
    """The sweep stops after its second chunk (an exception in the third, as a kill would); run
    again with the same resume_dir, it flies only the rest and ends equal to an uninterrupted run."""
    engine, model, backends, worlds = setup
    kw = dict(chunk_size=6, record_every=50, record_paths=8, progress=False)
    whole = mc.run(engine, model, backends, worlds, 400, **kw)
    real = batch.rollout
    calls = []

    def dies_on_the_third(*args, **kwargs):
        calls.append(args[3].size)
        if len(calls) == 3:
            raise KeyboardInterrupt("killed")
        return real(*args, **kwargs)

    monkeypatch.setattr(batch, "rollout", dies_on_the_third)
    with pytest.raises(KeyboardInterrupt):
        mc.run(engine, model, backends, worlds, 400, resume_dir=tmp_path / "sweep", **kw)
    written = sorted(p.name for p in (tmp_path / "sweep").iterdir())
    assert written == ["chunk_000000000.npz", "chunk_000000006.npz", "manifest.json"]
    calls.clear()
    resumed = mc.run(engine, model, backends, worlds, 400, resume_dir=tmp_path / "sweep", **kw)
    assert calls == [6, 2]  # the two chunks left
    for k, v in whole.outcome.items():
        np.testing.assert_array_equal(resumed.outcome[k], v, err_msg=k)
    np.testing.assert_array_equal(resumed.positions, whole.positions)
    assert resumed.summary == whole.summary
    with pytest.raises(ValueError, match=r"holds another sweep \(differs in \['num_steps'\]\)"):
        mc.run(engine, model, backends, worlds, 200, resume_dir=tmp_path / "sweep", **kw)
