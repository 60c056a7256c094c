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
RELAY = ROOT / "trajectories" / "relay_90deg.csv"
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
