"""Determinism of sweeps: the same keys give the same bits; a world's result does not depend on its
position in the batch, the chunk size or the device count; float64 runs are float64 throughout.

One small sweep (64 worlds with sampled mass, start and gusty wind, each with its own wind key,
100 steps of the rigid engine and the geometric controller) flown through the public
``mc.sample`` / ``mc.run``. The reference for a world is the same world flown in another
arrangement: again (same compiled program), in another process (a fresh compile), permuted,
chunked, on the generic instead of the fused loop, and sharded over two forced host devices
(``--xla_force_host_platform_device_count`` must be set before JAX starts: a subprocess).
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import quadjax as qj
from quadjax import batch, montecarlo as mc, sim


N, STEPS, KEY = 64, 100, 7
FLOAT_METRICS = ("rms_position_error", "max_position_error", "final_position_error", "min_altitude",
                 "saturation_fraction")

# the sweep, as the subprocess runs it too
SETUP = textwrap.dedent("""
    import jax, numpy as np
    import quadjax as qj
    from quadjax import montecarlo as mc
    ENGINE = qj.RigidEngine(qj.Scene(ground=True))

    def setup(trajectory_csv, n, key):
        model = ENGINE.build(qj.IRIS)
        traj = qj.load_csv(trajectory_csv)
        backends = (qj.NonlinearController(trajectory=traj, model=qj.IRIS),)
        sweep = mc.Sweep(mass=mc.Uniform(0.8, 1.2), position=mc.Normal(0.0, 0.2), tilt=mc.Normal(0.0, 0.05),
                         wind_speed=mc.Uniform(0.0, 3.0), gust_std=0.5)
        worlds = mc.sample(jax.random.PRNGKey(key), n, qj.IRIS, qj.State.create(np.asarray(traj.p[0])), sweep)
        return model, backends, worlds
""")
_ns: dict = {}
exec(SETUP, _ns)  # noqa: S102  (the same code as the subprocess's)
ENGINE = _ns["ENGINE"]
ELLIPSE = "ellipse"  # a built-in trajectory, by name


def _fly(model, backends, worlds, **kw):
    kw.setdefault("chunk_size", N)
    return mc.run(ENGINE, model, backends, worlds, STEPS, progress=False, **kw).outcome


def _take(worlds, idx):
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x)[idx], worlds)


def _assert_bitwise(a: dict, b: dict, what: str):
    assert a.keys() == b.keys()
    for k in a:
        assert a[k].dtype == b[k].dtype, (what, k)
        np.testing.assert_array_equal(a[k], b[k], err_msg=f"{what}: {k}")  # NaN == NaN here


def _assert_close(a: dict, b: dict, what: str, rtol: float, bitwise_on_cpu: bool = False):
    """Equal to float tolerance (flags and steps exactly); bitwise on the CPU where the same
    elementwise program runs on each world (measured: a permuted or re-chunked batch of the fused
    loop; not the generic loop, nor a program partitioned over devices, ~1e-7 apart)."""
    for k in a:
        if k in FLOAT_METRICS:
            np.testing.assert_allclose(a[k], b[k], rtol=rtol, atol=rtol, err_msg=f"{what}: {k}")
        else:
            np.testing.assert_array_equal(a[k], b[k], err_msg=f"{what}: {k}")
    if bitwise_on_cpu and jax.default_backend() == "cpu":
        _assert_bitwise(a, b, what)


@pytest.fixture(scope="module")
def sweep():
    model, backends, worlds = _ns["setup"](ELLIPSE, N, KEY)
    return model, backends, worlds, _fly(model, backends, worlds)


def test_the_sweep_is_not_trivial(sweep):
    """The worlds differ (else the tests below could not tell worlds apart)."""
    *_, out = sweep
    assert len(np.unique(out["rms_position_error"])) == N
    assert np.all(np.isfinite(out["rms_position_error"]))


def test_same_keys_same_bits(sweep):
    model, backends, worlds, out = sweep
    again = mc.sample(jax.random.PRNGKey(KEY), N, qj.IRIS, qj.State.create(np.asarray(worlds.state.position[0])),
                      mc.Sweep())  # a different sweep in between
    del again
    _, _, worlds2 = _ns["setup"](ELLIPSE, N, KEY)
    for a, b in zip(jax.tree_util.tree_leaves(worlds), jax.tree_util.tree_leaves(worlds2)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    _assert_bitwise(out, _fly(model, backends, worlds2), "second run")
    # and another key gives other worlds
    _, _, other = _ns["setup"](ELLIPSE, N, KEY + 1)
    assert not np.array_equal(np.asarray(other.state.position), np.asarray(worlds.state.position))


def test_position_in_the_batch_does_not_matter(sweep):
    model, backends, worlds, out = sweep
    perm = np.random.default_rng(0).permutation(N)
    moved = _fly(model, backends, _take(worlds, perm))
    _assert_close({k: v[perm] for k, v in out.items()}, moved, "permuted", rtol=1e-6, bitwise_on_cpu=True)
    # one world copied into every slot of the batch: the same result in every slot
    copies = _fly(model, backends, _take(worlds, np.full(N, 5)))
    for k in FLOAT_METRICS:
        np.testing.assert_allclose(copies[k], out[k][5], rtol=1e-6, atol=1e-6, err_msg=k)


@pytest.mark.parametrize("chunk", [24, pytest.param(8, marks=pytest.mark.slow)])  # 8: one more compile
def test_chunk_size_does_not_matter(sweep, chunk):
    """24: three chunks, the last padded; 8: below batch.FUSED_MIN_WORLDS, the generic loop
    instead of the fused one (the same arithmetic in another order: float tolerance)."""
    model, backends, worlds, out = sweep
    assert (chunk >= batch.FUSED_MIN_WORLDS) == (chunk == 24)
    _assert_close(out, _fly(model, backends, worlds, chunk_size=chunk), f"chunk {chunk}", rtol=1e-5,
                  bitwise_on_cpu=chunk == 24)


DEVICES_SCRIPT = SETUP + textwrap.dedent("""
    import sys
    model, backends, worlds = setup(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]))
    assert len(jax.devices()) == 2, jax.devices()
    kw = dict(chunk_size=None, progress=False)
    one = mc.run(ENGINE, model, backends, worlds, int(sys.argv[4]), shard=False, **kw).outcome
    two = mc.run(ENGINE, model, backends, worlds, int(sys.argv[4]), shard=True, **kw).outcome
    np.savez(sys.argv[5], **{"one_" + k: v for k, v in one.items()}, **{"two_" + k: v for k, v in two.items()})
""")


@pytest.mark.slow  # ~10 s (a fresh interpreter and its compiles); the default suite shards over two devices
# in tests/test_batch.py::test_segmented_flight_over_two_devices
def test_other_process_and_two_devices(sweep, tmp_path):
    """In a fresh process (its own compile) the unsharded sweep gives the same bits; sharded over
    two forced host devices (32 worlds each) the same results to float tolerance."""
    model, backends, worlds, out = sweep
    script, result = tmp_path / "devices.py", tmp_path / "out.npz"
    script.write_text(DEVICES_SCRIPT)
    env = dict(os.environ, JAX_PLATFORMS="cpu")  # the parent's XLA_FLAGS (compile options) plus 2 devices
    # the quadjax this process imported (not another install the script's directory would find)
    root = os.path.dirname(os.path.dirname(os.path.abspath(qj.__file__)))
    env["PYTHONPATH"] = os.pathsep.join([root] + [p for p in [env.get("PYTHONPATH")] if p])
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2").strip()
    proc = subprocess.run([sys.executable, str(script), ELLIPSE, str(N), str(KEY), str(STEPS), str(result)],
                          capture_output=True, text=True, env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    got = np.load(result)
    one = {k[4:]: got[k] for k in got.files if k.startswith("one_")}
    two = {k[4:]: got[k] for k in got.files if k.startswith("two_")}
    _assert_bitwise(out, one, "another process, one device")
    _assert_close(out, two, "two devices", rtol=1e-6)


# ------------------------------------------------------------------------------- float64
def test_float64_end_to_end(sweep):
    """Under jax_enable_x64 the sampled worlds are float64, the traced loop holds no float32 value,
    every output is float64, and the float32 sweep's worlds flown in float64 agree with the float32
    run to float32 accuracy without being equal to it (the arithmetic really is float64)."""
    _, _, worlds32, out32 = sweep
    with jax.enable_x64(True):
        model, backends, sampled = _ns["setup"](ELLIPSE, N, KEY)
        for leaf in jax.tree_util.tree_leaves((sampled, model)):
            if jnp.issubdtype(jnp.asarray(leaf).dtype, jnp.floating):
                assert jnp.asarray(leaf).dtype == jnp.float64
        worlds = qj.astype(worlds32, jnp.float64)  # the same worlds

        def one(world):  # what batch.rollout vmaps (the fused loop, as chunks of >= 16 worlds fly)
            m, s0 = batch.init_world(ENGINE, model, backends, world)
            return sim.rollout(ENGINE, m, backends, s0, 3, record_states=False, record_statistics=False,
                               fused=True)

        jaxpr = str(jax.make_jaxpr(jax.vmap(one))(_take(worlds, np.arange(16))))
        assert "f32" not in jaxpr, [ln for ln in jaxpr.splitlines() if "f32" in ln][:5]
        final, rollout = batch.rollout(ENGINE, model, backends, worlds, STEPS, chunk_size=N, host=True, fused=True)
        for leaf in jax.tree_util.tree_leaves((final, rollout)):
            if np.issubdtype(np.asarray(leaf).dtype, np.floating):
                assert np.asarray(leaf).dtype == np.float64
        rms64 = np.asarray(rollout.outcome.rms_position_error)
    np.testing.assert_allclose(rms64, out32["rms_position_error"], rtol=1e-4)
    assert not np.array_equal(rms64, out32["rms_position_error"])
