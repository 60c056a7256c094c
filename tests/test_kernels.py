"""The closed loop as one Pallas kernel (quadjax.kernels), run in Pallas' interpreter on the CPU.

The kernel runs the one loop's step (sim.Loop.body), so the references are the XLA fused loop
(``batch.rollout(fused=True)``) and the kernel's own ``lax.scan`` twin; on a GPU the same code is
compiled by Triton (benchmarks/throughput.py runs it there).
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import quadjax as qj
from quadjax import batch, kernels, sim

ROOT = Path(__file__).resolve().parents[1]
RELAY = ROOT / "quadjax" / "data" / "trajectories" / "relay_90deg.csv"
ELLIPSE = ROOT / "quadjax" / "data" / "trajectories" / "ellipse.csv"
DT = 1.0 / 250.0
KW = dict(record_states=False, record_statistics=False)


def _setup(ground=True, worlds=24, per_world_trajectory=False):
    engine = qj.RigidEngine(qj.Scene(ground=ground))
    model = engine.build(qj.IRIS, DT)
    backends = (qj.NonlinearController(trajectory=str(RELAY), Ki=0.5, Kr=2.0),)
    start = qj.load_csv(RELAY).row(0).p
    key_p, key_m = jax.random.split(jax.random.PRNGKey(3))
    pos = start + 0.3 * jax.random.normal(key_p, (worlds, 3))
    scale = 1.0 + 0.2 * jax.random.uniform(key_m, (worlds,), minval=-1.0, maxval=1.0)
    vehicles = batch.stack([qj.IRIS.replace(mass=qj.IRIS.mass * float(s)) for s in scale])
    gains = batch.stack([qj.Gains.create(Kp=2.0 + 0.1 * i, Ki=0.5, Kr=2.0) for i in range(worlds)])
    trajectory = None
    if per_world_trajectory:
        a, b = qj.load_csv(RELAY), qj.load_csv(ELLIPSE) if ELLIPSE.exists() else qj.load_csv(RELAY)
        trajectory = batch.stack_trajectories([a if i % 2 else b for i in range(worlds)])
    states = batch.stack([qj.State.create(p) for p in pos])
    return engine, model, backends, batch.Worlds(state=states, vehicle=vehicles, gains=gains,
                                                 trajectory=trajectory)


def _compare(a, b, atol):
    (fa, ra), (fb, rb) = a, b
    np.testing.assert_allclose(fb.physics.position, fa.physics.position, atol=atol)
    np.testing.assert_allclose(fb.physics.quaternion, fa.physics.quaternion, atol=10 * atol)
    np.testing.assert_allclose(fb.physics.rotor_speed, fa.physics.rotor_speed, rtol=1e-5, atol=1e3 * atol)
    np.testing.assert_array_equal(fb.ctrl[0].index, fa.ctrl[0].index)
    np.testing.assert_array_equal(fb.step, fa.step)
    for k in ("rms_position_error", "max_position_error", "final_position_error", "min_altitude",
              "saturation_fraction"):
        np.testing.assert_allclose(getattr(rb.outcome, k), getattr(ra.outcome, k), rtol=1e-5, atol=atol,
                                   err_msg=k)
    np.testing.assert_array_equal(rb.outcome.diverged, ra.outcome.diverged)


@pytest.mark.parametrize("ground", [True, pytest.param(False, marks=pytest.mark.slow)])
def test_kernel_matches_the_xla_fused_loop(ground):
    # 24 worlds in blocks of 16: the last block is padded, per-world vehicles and gains
    engine, model, backends, worlds = _setup(ground)
    ref = batch.rollout(engine, model, backends, worlds, 250, fused=True, **KW)
    ker = batch.rollout(engine, model, backends, worlds, 250, fused="kernel", block=16, **KW)
    _compare(ref, ker, atol=1e-5)
    assert ker[1].outcome.rms_position_error.shape == (24,)


def test_per_world_trajectories():
    engine, model, backends, worlds = _setup(True, worlds=8, per_world_trajectory=True)
    ref = batch.rollout(engine, model, backends, worlds, 200, fused=True, **KW)
    ker = batch.rollout(engine, model, backends, worlds, 200, fused="kernel", block=8, **KW)
    _compare(ref, ker, atol=1e-5)


SHARDED_KERNEL = """
import json, sys
import jax, numpy as np
sys.path.insert(0, sys.argv[1])
import test_kernels as T
from quadjax import batch
assert len(jax.devices()) == 2, jax.devices()
engine, model, backends, worlds = T._setup(True, worlds=7)  # 7 worlds: the split pads one
_, a = batch.rollout(engine, model, backends, worlds, 100, fused="kernel", block=8, shard=False, **T.KW)
_, b = batch.rollout(engine, model, backends, worlds, 100, fused="kernel", block=8, shard=True, **T.KW)
print(json.dumps({"single": np.asarray(a.outcome.rms_position_error).tolist(),
                  "sharded": np.asarray(b.outcome.rms_position_error).tolist()}))
"""


@pytest.mark.slow  # CI's 10-minute budget (opt in with -m slow)
def test_sharded_kernel_equals_unsharded():
    """The kernel mapped over two forced host devices' shards (shard_map, one world padded)
    gives the one-device outcomes: a child interpreter, so the split really happens."""
    import json
    import os
    import subprocess
    import sys

    env = {**os.environ, "XLA_FLAGS": os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2",
           "JAX_PLATFORMS": "cpu"}
    proc = subprocess.run([sys.executable, "-c", SHARDED_KERNEL, str(Path(__file__).parent)], capture_output=True,
                          text=True, env=env, timeout=600, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert len(out["sharded"]) == 7
    np.testing.assert_allclose(out["sharded"], out["single"], rtol=1e-6)


def _loop_inputs(worlds_n=8):
    """The kernel's inputs built as batch.rollout builds them: the one loop's body and carry."""
    engine, model, backends, worlds = _setup(True, worlds=worlds_n)
    loop = sim.Loop(engine, tuple(backends))

    def prep(world):
        m, s0 = batch.init_world(engine, model, backends, world)
        carry, lm, trajectories = loop.start(m, s0, True)
        return lm, carry, kernels.table(trajectories[0], m.dt.dtype), trajectories[0].length

    lm, carry, rows, length = jax.vmap(prep)(worlds)
    return (lambda c, mdl, tr: loop.body(c, mdl, (tr,))[0]), lm, length, rows[0], carry


def _gradient_setup():
    body, lm, length, rows, carry = _loop_inputs()
    shift = jnp.zeros(rows.shape[-1]).at[3].set(1.0)  # the reference's z column

    def loss(params, use_kernel):
        kp_scale, mass_scale, dz = params
        s, accs = carry
        cs = s.ctrl[0]
        c = (s.replace(ctrl=(cs.replace(gains=cs.gains.replace(Kp=tuple(x * kp_scale for x in cs.gains.Kp))),)),
             accs)
        m = lm.replace(vehicle=lm.vehicle.replace(mass=lm.vehicle.mass * mass_scale))
        out = kernels.loop(body, m, length, rows + dz * shift, c, 60, block=8, use_kernel=use_kernel)
        return jnp.mean(out[1]["outcome"]["sq"]) / 60

    return loss, jnp.array([1.0, 1.0, 0.0])


@pytest.mark.slow  # CI's 10-minute budget (opt in with -m slow)
def test_gradient_through_the_kernel_is_the_fused_loops():
    # gains, vehicle parameters and the trajectory table, through the custom_vjp
    loss, x0 = _gradient_setup()
    # jitted: op by op, the interpreter's eager dispatch doubled the test's time
    g_kernel = jax.jit(jax.grad(lambda x: loss(x, True)))(x0)
    g_ref = jax.jit(jax.grad(lambda x: loss(x, False)))(x0)
    np.testing.assert_allclose(np.array(g_kernel), np.array(g_ref), rtol=1e-6)
    assert np.all(np.abs(np.array(g_kernel)) > 1e-5)  # every gradient is there


@pytest.mark.slow
def test_kernel_gradient_is_the_slope():
    loss, x0 = _gradient_setup()
    g = np.array(jax.grad(lambda x: loss(x, True))(x0))
    f = jax.jit(lambda x: loss(x, True))
    h = 3e-3  # a 1 % mass step moves the take-off across a step of the ground contact
    for i in range(3):
        e = jnp.zeros(3).at[i].set(h)
        fd = (f(x0 + e) - f(x0 - e)) / (2 * h)
        np.testing.assert_allclose(g[i], float(fd), rtol=2e-2, err_msg=f"parameter {i}")


def _windy_gradient_setup(num_steps=20, worlds_n=8):
    """A loss of per-world gains, vehicle masses and initial positions flown through the kernel
    (kernels.rollout_worlds, as batch.rollout flies it) with wind, gusts and the Monte Carlo
    tracking-loss metric; ``loss(params, **tuning)``."""
    from quadjax import metrics

    engine, model, backends, worlds = _setup(True, worlds=worlds_n)
    keys = jax.random.split(jax.random.PRNGKey(5), worlds_n)
    wind = jax.vmap(lambda k, s: qj.wind.Wind.create(mean=(2.0 * s, -1.0, 0.0), gust_std=0.8, key=k))(
        keys, jnp.linspace(0.0, 1.0, worlds_n))
    worlds = worlds.replace(wind=wind)
    hover = tuple(float(x) * 0.5 for x in np.asarray(qj.IRIS.max_rotor_speed))
    loop = sim.Loop(engine, tuple(backends), (("loss", metrics.tracking_losses(num_steps, hover)),))

    def loss(params, **tuning):
        kp, mass, dp = params
        w = worlds.replace(gains=worlds.gains.replace(Kp=worlds.gains.Kp * kp[:, None]),
                           vehicle=worlds.vehicle.replace(mass=worlds.vehicle.mass * mass),
                           state=worlds.state.replace(position=worlds.state.position + dp))
        _, out = kernels.rollout_worlds(loop, engine, model, tuple(backends), w, batch.init_world, num_steps,
                                        block=8, **tuning)
        terms = out.metrics["loss"]
        return jnp.mean(out.outcome.rms_position_error**2 + terms["attitude"] ** 2 + terms["effort"] ** 2)

    params = (jnp.ones(worlds_n), jnp.ones(worlds_n), jnp.zeros((worlds_n, 3)))
    return loss, params


def _assert_same_gradients(got, want):
    for name, g, r in zip(("gains", "mass", "initial position"), got, want):
        np.testing.assert_allclose(np.asarray(g), np.asarray(r), rtol=1e-6, atol=1e-6 * np.abs(r).max(),
                                   err_msg=name)
        assert np.abs(np.asarray(g)).max() > 0, name  # every gradient is there


def test_backward_kernel_is_the_xla_backward_in_the_wind():
    """The backward kernel (body's own VJP, stepped back over the carries the forward kernel
    stored) gives the XLA backward's gradients (jax.vjp of the lax.scan twin) with respect to
    per-world gains, vehicle masses and initial positions, through wind, gusts and metrics."""
    loss, params = _windy_gradient_setup()
    g_kernel = jax.jit(jax.grad(lambda p: loss(p, backward="kernel")))(params)
    g_xla = jax.jit(jax.grad(lambda p: loss(p, backward="xla")))(params)
    _assert_same_gradients(g_kernel, g_xla)


@pytest.mark.slow  # the interpreter compiles two more backward kernels
def test_backward_kernel_flies_stretches_again_and_skips_the_model():
    """Carries stored every 6 of 20 steps (the last stretch runs past the flight) give the same
    gradients as the XLA backward; so does the kernel that differentiates the initial positions
    only (no model cotangent)."""
    loss, params = _windy_gradient_setup()
    g_xla = jax.jit(jax.grad(lambda p: loss(p, backward="xla")))(params)
    g_every = jax.jit(jax.grad(lambda p: loss(p, backward="kernel", checkpoint_every=6)))(params)
    _assert_same_gradients(g_every, g_xla)
    g_position = jax.jit(jax.grad(lambda dp: loss(params[:2] + (dp,), backward="kernel")))(params[2])
    np.testing.assert_allclose(np.asarray(g_position), np.asarray(g_xla[2]), rtol=1e-6,
                               atol=1e-6 * np.abs(np.asarray(g_xla[2])).max())


def test_backward_memory_is_bounded(monkeypatch):
    # 1000 steps of 99 rows for 16,384 worlds in float32: 6.5 GB stored at every step
    assert kernels.stored_bytes(1000, 86, 13, 16384, 4, 1) == 1000 * 396 * 16384
    assert kernels._interval(1000, 86, 13, 16384, 4) == 1
    # a stretch of carries flown again costs its own scratch
    assert kernels.stored_bytes(1000, 86, 13, 16384, 4, 10) == (100 + 10) * 396 * 16384
    monkeypatch.setattr(kernels, "BACKWARD_MEMORY", 2 << 30)
    every = kernels._interval(1000, 86, 13, 16384, 4)
    assert every > 1 and kernels.stored_bytes(1000, 86, 13, 16384, 4, every) <= 2 << 30
    assert kernels.stored_bytes(1000, 86, 13, 16384, 4, every - 1) > 2 << 30
    with pytest.raises(ValueError, match="backward='xla'"):
        kernels._interval(1000, 86, 13, 1 << 22, 4)


def test_bad_input_is_named():
    body, lm, length, rows, carry = _loop_inputs()
    with pytest.raises(ValueError, match="power of two"):
        kernels.loop(body, lm, length, rows, carry, 10, block=12)
    with pytest.raises(ValueError, match="num_steps"):
        kernels.loop(body, lm, length, rows, carry, 0)
    with pytest.raises(ValueError, match="columns"):
        kernels.loop(body, lm, length, rows[:, :3], carry, 10)
    with pytest.raises(ValueError, match="backward must be"):
        kernels.loop(body, lm, length, rows, carry, 10, backward="triton")
    with pytest.raises(ValueError, match="checkpoint_every"):
        kernels.loop(body, lm, length, rows, carry, 10, checkpoint_every=11)
    engine, model, backends, worlds = _setup(True, worlds=4)
    with pytest.raises(ValueError, match="fused must be"):
        batch.rollout(engine, model, backends, worlds, 10, fused="gpu", **KW)
    with pytest.raises(ValueError, match="only"):
        batch.rollout(engine, model, backends, worlds, 10, fused=True, block=8, **KW)
    with pytest.raises(ValueError, match="does not cover"):
        batch.rollout(engine, model, backends, worlds, 10, fused="kernel", record_states=True)
    # auto never picks the interpreter on the CPU
    assert not batch._kernel_applies(engine, model, tuple(backends), worlds, KW)


def test_kernel_flies_wind_and_gusts_and_monte_carlo_metrics():
    """The gusts' counter-based noise lowers into the kernel: same gusts, same flight, same
    Monte Carlo flags as the XLA fused loop."""
    from quadjax import metrics

    engine, model, backends, worlds = _setup(True, worlds=8)
    keys = jax.random.split(jax.random.PRNGKey(5), 8)
    wind = jax.vmap(lambda k, s: qj.wind.Wind.create(mean=(2.0 * s, -1.0, 0.0), gust_std=0.8, key=k))(
        keys, jnp.linspace(0.0, 1.0, 8))
    worlds = worlds.replace(wind=wind)
    hover = tuple(float(x) * 0.5 for x in np.asarray(qj.IRIS.max_rotor_speed))  # Python numbers: no captured constants
    extra = dict(metrics={"loss": metrics.tracking_losses(150, hover)}, **KW)
    ref = batch.rollout(engine, model, backends, worlds, 200, fused=True, **extra)
    ker = batch.rollout(engine, model, backends, worlds, 200, fused="kernel", block=8, **extra)
    _compare(ref, ker, atol=1e-5)
    np.testing.assert_allclose(ker[0].wind.gust, ref[0].wind.gust, atol=1e-6)
    np.testing.assert_array_equal(ker[0].wind.count, 200)
    for k in ("ground", "saturation", "non_finite", "speed", "tilt", "altitude", "distance"):
        np.testing.assert_array_equal(getattr(ker[1].health, k), getattr(ref[1].health, k))
    for k in ("position", "attitude", "effort", "max_position"):
        np.testing.assert_allclose(ker[1].metrics["loss"][k], ref[1].metrics["loss"][k], rtol=1e-4, atol=1e-6)
    assert float(np.std(np.asarray(ker[0].wind.gust))) > 0.1  # the gusts blew


@pytest.mark.slow  # CI's 10-minute budget; opt in with -m slow
def test_kernel_flies_the_sensor_stage():
    """The four sensors' counter-based noise, schedules and biases lower into the kernel: the same
    samples and the same flight as the XLA fused loop (every value a block of worlds there, so the
    sensors' ``lax.cond`` becomes a select)."""
    from quadjax import sensors

    engine, model, backends, worlds = _setup(True, worlds=8)
    worlds = batch.with_sensors(worlds, sensors.SensorSuite.create(), jax.random.PRNGKey(2))
    # 30 steps: the 10 Hz GPS samples at steps 0 and 25
    ref = batch.rollout(engine, model, backends, worlds, 30, fused=True, **KW)
    ker = batch.rollout(engine, model, backends, worlds, 30, fused="kernel", block=8, **KW)
    _compare(ref, ker, atol=1e-5)
    for a, b in zip(jax.tree_util.tree_leaves(ref[0].sensors), jax.tree_util.tree_leaves(ker[0].sensors)):
        np.testing.assert_allclose(np.asarray(b, float), np.asarray(a, float), rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(ker[0].sensors.count, 30)


@pytest.mark.slow
def test_kernel_flies_the_ekf_chain():
    """chain(ekf, NonlinearController) in the kernel: the filter's estimates are the fused loop's."""
    from quadjax import backends as backends_mod
    from quadjax import sensors
    from quadjax.estimators import ekf

    engine, model, backends, worlds = _setup(True, worlds=8)
    suite = sensors.SensorSuite.create()
    flier = (backends_mod.chain(ekf(suite), backends[0]),)
    worlds = batch.with_sensors(worlds.replace(gains=None), suite, jax.random.PRNGKey(2))
    # 60 steps: the 10 Hz GPS updates a running filter at steps 25 and 50
    ref = batch.rollout(engine, model, flier, worlds, 60, fused=True, **KW)
    ker = batch.rollout(engine, model, flier, worlds, 60, fused="kernel", block=8, **KW)
    # float32: with XLA's default CPU pipeline the two agree bitwise; under the tests' quick-compile
    # options (conftest) the fused loop rounds differently and the GPS updates at steps 25 and 50
    # amplify it to ~2e-4 m in the estimate
    np.testing.assert_allclose(ker[0].ctrl[0].stages[0].memory.position, ref[0].ctrl[0].stages[0].memory.position,
                               atol=1e-3)
    np.testing.assert_allclose(ker[1].outcome.rms_position_error, ref[1].outcome.rms_position_error, atol=1e-4)
