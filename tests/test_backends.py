"""Backends compose (chain, observe) and expose their parameters through one route."""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import quadjax as qj
from quadjax import backends, batch, sim

ROOT = Path(__file__).resolve().parents[1]
RELAY = ROOT / "quadjax" / "data" / "trajectories" / "relay_90deg.csv"
POINT = qj.trajectories.from_arrays([0.0, 100.0], [[0.0, 0.0, 1.5], [0.0, 0.0, 1.5]])


def _fly(backend_list, steps=1500, start=(0.3, -0.2, 1.2), fused=False, **kw):
    engine = qj.RigidEngine(qj.Scene())
    model = engine.build(qj.IRIS)
    s0 = sim.init(engine, model, backend_list, qj.State.create(start))
    return jax.jit(lambda s: sim.rollout(engine, model, backend_list, s, steps, fused=fused, **kw))(s0)


@pytest.mark.parametrize("fused", [False, True])
def test_chain_flies_the_controller_on_the_estimators_output(fused):
    """A biased position estimate, chained in front of the controller: the vehicle holds the
    point minus the bias (the controller's integral removes what it believes is its error)."""
    bias = jnp.array([0.2, -0.1, 0.3])
    estimator = backends.map_state(lambda s, sensors, mem: (s.replace(position=s.position + bias), mem))
    stack = (qj.chain(estimator, qj.NonlinearController(trajectory=POINT)),)
    final, out = _fly(stack, 6000, fused=fused, record_states=False, record_statistics=False)
    np.testing.assert_allclose(np.asarray(final.physics.position), np.array([0.0, 0.0, 1.5]) - np.asarray(bias),
                               atol=1e-2)
    # the outcome measures the true state: the error is the bias; the controller's own error
    # (against its estimate, in the chain's statistics) is near zero
    np.testing.assert_allclose(float(out.outcome.final_position_error), float(jnp.linalg.norm(bias)), atol=1e-2)
    assert float(jnp.linalg.norm(final.ctrl[0].statistics.ep)) < 1e-2


def test_observe_keeps_the_drivers_flight_and_records_the_observers():
    driver = qj.NonlinearController(trajectory=str(RELAY))
    watcher = qj.NonlinearController(trajectory=POINT)
    _, alone = _fly((driver,), 500)
    _, both = _fly((qj.observe(driver, watcher),), 500)
    np.testing.assert_allclose(np.asarray(both.states.position), np.asarray(alone.states.position), atol=1e-6)
    # the observer ran on the same states: its error is against its own (hover) reference
    final, _ = _fly((qj.observe(driver, watcher),), 500, record_states=False, record_statistics=False)
    watched = final.ctrl[0].stages[1].statistics
    np.testing.assert_allclose(np.asarray(watched.desired_p), [0.0, 0.0, 1.5])


def test_parameters_have_one_route_for_every_backend():
    ctrl = qj.NonlinearController(trajectory=POINT)
    cs = ctrl.init(qj.IRIS)
    assert qj.params(cs).gains is cs.gains
    g = qj.Gains.create(Kp=3.0)
    assert float(qj.with_params(cs, gains=g).gains.Kp[0]) == 3.0
    assert qj.with_params(cs, gains=g).integral is cs.integral  # memory untouched
    with pytest.raises(ValueError, match="Kq"):
        qj.with_params(cs, Kq=1.0)
    with pytest.raises(TypeError, match="keeps no parameters"):
        qj.with_params(qj.ConstantRotorSpeeds([500.0] * 4).init(qj.IRIS), gains=g)
    chained = qj.chain(backends.map_state(lambda s, z, m: (s, m)), ctrl).init(qj.IRIS)
    assert float(qj.with_params(chained, gains=g).stages[1].gains.Kp[0]) == 3.0
    with pytest.raises(ValueError, match="no stage"):
        qj.with_params(chained, speed=1.0)


def test_batches_set_gains_through_the_route_also_inside_a_chain():
    engine = qj.RigidEngine(qj.Scene())
    model = engine.build(qj.IRIS)
    stack = (qj.chain(backends.map_state(lambda s, z, m: (s, m)), qj.NonlinearController(trajectory=str(RELAY))),)
    start = qj.load_csv(RELAY).row(0).p
    worlds = batch.Worlds(state=batch.stack([qj.State.create(start)] * 2),
                          gains=batch.stack([qj.Gains.create(Kp=4.0), qj.Gains.create(Kp=12.0)]))
    _, out = batch.rollout(engine, model, stack, worlds, 500)
    rms = np.asarray(out.outcome.rms_position_error)
    assert rms[0] != rms[1]


def test_backends_receive_a_typed_sensors_pytree():
    seen = []

    def update(state, sensors, cs, dt):
        seen.append(type(sensors))
        return jnp.full(4, 600.0), cs

    _fly((qj.Backend(init=lambda v: (), update=update),), 2)
    assert seen and all(t is qj.Sensors for t in seen)


# --------------------------------------------------------------- the loop's edge cases (review)
def test_array_backends_keep_their_own_state_in_the_fused_loop():
    """An array backend's tuple state (an int counter and a float) and an observer returning a
    State run in the fused loop as in the array loop."""
    counter = qj.Backend(init=lambda v: (jnp.int32(0), jnp.float32(0.0)),
                         update=lambda s, z, cs, dt: (s, (cs[0] + 1, cs[1] + s.position[2])))
    stack = (qj.NonlinearController(trajectory=POINT), counter)
    runs = [_fly(stack, 50, fused=f, record_states=False, record_statistics=False)[0] for f in (False, True)]
    for final in runs:
        n, z = final.ctrl[1]
        assert int(n) == 50 and n.dtype == jnp.int32
    np.testing.assert_allclose(float(runs[1].ctrl[1][1]), float(runs[0].ctrl[1][1]), rtol=1e-5)


def test_the_kernel_refuses_what_it_cannot_fly_and_says_why():
    from quadjax import kernels, metrics

    engine = qj.RigidEngine(qj.Scene())
    model = engine.build(qj.IRIS)
    ctrl = qj.NonlinearController(trajectory=POINT)
    observer = backends.map_state(lambda s, z, m: (s, m))
    s0 = sim.init(engine, model, (ctrl, observer), qj.State.create((0.0, 0.0, 1.0)))
    assert "arrays only" in kernels.supports(engine, model, (ctrl, observer), s0)
    s1 = sim.init(engine, model, (ctrl,), qj.State.create((0.0, 0.0, 1.0)))
    assert "rows" in kernels.supports(engine, model, (ctrl,), s1, metrics={"p": metrics.positions()})
    assert kernels.supports(engine, model, (ctrl,), s1, metrics={"f": metrics.estimation_errors()}) is None


def test_float64_run_with_a_default_wind_and_a_float32_model():
    """The wind is cast to the model's dtype: no float64 value leaks into a float32 run (x64 on)."""
    with jax.enable_x64(True):
        wind = qj.wind.Wind.create(mean=(1.0, 0.0, 0.0), gust_std=0.3, key=jax.random.PRNGKey(0))
        assert wind.mean.dtype == jnp.float64
        engine = qj.RigidEngine(qj.Scene())
        model = engine.build(qj.astype(qj.IRIS, jnp.float32))
        stack = (qj.NonlinearController(trajectory=POINT),)
        s0 = sim.init(engine, model, stack, qj.State.create((0.0, 0.0, 1.0), dtype=jnp.float32), wind=wind)
        outs = [jax.jit(lambda s: sim.rollout(engine, model, stack, s, 100, fused=f))(s0) for f in (False, True)]
        for final, out in outs:
            assert out.states.position.dtype == jnp.float32
        np.testing.assert_allclose(outs[1][1].states.position, outs[0][1].states.position, atol=1e-5)


def test_a_wind_built_by_hand_and_a_typed_key():
    engine = qj.RigidEngine(qj.Scene())
    model = engine.build(qj.IRIS)
    stack = (qj.NonlinearController(trajectory=POINT),)
    z3 = jnp.zeros(3)
    for key in (jax.random.PRNGKey(3), jax.random.key(3)):
        wind = qj.wind.Wind(mean=z3, gust_std=jnp.full(3, 0.5), gust_time_constant=jnp.float32(1.0), gust=z3, key=key)
        s0 = sim.SimState(physics=engine.init(model, qj.State.create((0.0, 0.0, 1.0))),
                          ctrl=tuple(b.init(model.vehicle) for b in stack), step=jnp.int32(0), wind=wind)
        final, _ = sim.rollout(engine, model, stack, s0, 20, fused=True, record_states=False, record_statistics=False)
        assert int(final.wind.count) == 20 and float(jnp.max(jnp.abs(final.wind.gust))) > 0


def test_reserved_metric_names_and_clear_metric_errors():
    from quadjax import metrics

    engine = qj.RigidEngine(qj.Scene())
    model = engine.build(qj.IRIS)
    stack = (qj.ConstantRotorSpeeds(qj.hover_rotor_speeds(qj.IRIS)),)
    s0 = sim.init(engine, model, stack, qj.State.create((0.0, 0.0, 1.0)))
    with pytest.raises(ValueError, match="outcome"):
        sim.rollout(engine, model, stack, s0, 5, metrics={"outcome": metrics.positions()})
    with pytest.raises(ValueError, match="StepStatistics"):
        sim.rollout(engine, model, stack, s0, 5, metrics={"t": metrics.tracking_losses(5, jnp.ones(4))})


def test_a_chains_trajectory_is_kept_out_of_the_carry_and_the_results():
    stack = (qj.chain(backends.map_state(lambda s, z, m: (s, m)), qj.NonlinearController(trajectory=str(RELAY))),)
    engine = qj.RigidEngine(qj.Scene())
    model = engine.build(qj.IRIS)
    s0 = sim.init(engine, model, stack, qj.State.create(qj.load_csv(RELAY).row(0).p))
    loop = sim.Loop(engine, stack)
    carry, _, trajectories = loop.start(model, s0, False)
    assert carry[0].ctrl[0].stages[1].trajectory is None and trajectories[0][1] is not None
    final, _ = batch.rollout(engine, model, stack, batch.Worlds(state=batch.stack([s0.physics and
                             qj.State.create(qj.load_csv(RELAY).row(0).p)] * 2)), 20)
    assert final.ctrl[0].stages[1].trajectory is None
