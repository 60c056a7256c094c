"""MjxEngine(impl="warp"): MuJoCo Warp against MJX's JAX pipeline (needs warp-lang)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import quadjax as qj
from quadjax import sim
from quadjax.engines import mjx as physics

needs_warp = pytest.mark.skipif(
    not physics._warp_installed(),
    reason="warp-lang is not installed (pip install '.[warp]'): MjxEngine(impl='warp') untested here")


def _closed_loop(impl: str, ground: bool, steps: int = 250) -> np.ndarray:
    """Final positions of 4 worlds, each with its own mass and start height, flying the controller."""
    engine = qj.MjxEngine(scene=qj.Scene(ground=ground), impl=impl, max_worlds=4)
    model = engine.build(qj.IRIS, 1 / 250)
    backends = (qj.NonlinearController(Ki=0.5, Kr=2.0),)

    def one(dz, mass):
        m = engine.with_vehicle(model, qj.IRIS.replace(mass=mass))
        s0 = sim.init(engine, m, backends, qj.State.create(position=jnp.array([0.0, 0.0, 0.07 + dz])))
        _, r = sim.rollout(engine, m, backends, s0, steps, record_states=True, record_statistics=False)
        return r.states.position[-1]

    out = jax.jit(jax.vmap(one))(jnp.array([0.0, 0.1, 0.3, 0.5]), jnp.array([1.3, 1.45, 1.55, 1.7]))
    return np.asarray(out)


@needs_warp
@pytest.mark.parametrize("ground", [False, True])
def test_warp_closed_loop_matches_jax_pipeline(ground):
    jax_p, warp_p = _closed_loop("jax", ground), _closed_loop("warp", ground)
    assert np.all(np.isfinite(warp_p))
    # the four masses fly apart by centimetres after 1 s: the comparison sees per-world parameters
    assert np.ptp(jax_p[:, 0]) > 1e-3
    np.testing.assert_allclose(warp_p, jax_p, atol=1e-5)


@needs_warp
def test_warp_vehicle_rests_on_and_drops_to_the_ground(capfd):
    engine = qj.MjxEngine(scene=qj.Scene(ground=True), impl="warp", max_worlds=3)
    model = engine.build(qj.IRIS, 1 / 250)

    def one(z):
        ps = engine.init(model, qj.State.create(position=jnp.array([0.0, 0.0, z])))

        def body(ps, _):
            ps = engine.step(model, ps, jnp.zeros(4))
            return ps, None

        st = engine.read_state(model, jax.lax.scan(body, ps, None, length=500)[0])
        return st.position[2], st.linear_velocity[2]

    z, vz = jax.jit(jax.vmap(one))(jnp.array([0.0, 0.5, 1.0]))
    jax.block_until_ready(z)
    # Warp's per-step "(line search) iterations limit reached" prints are off (physics.py)
    assert "limit reached" not in capfd.readouterr().out
    rest = _rest_height()
    np.testing.assert_allclose(np.asarray(z), rest, atol=1e-4)
    assert np.abs(np.asarray(vz)).max() < 1e-4


def _rest_height() -> float:
    engine = qj.MjxEngine(scene=qj.Scene(ground=True))
    model = engine.build(qj.IRIS, 1 / 250)
    ps = engine.init(model, qj.State.create())
    ps = jax.jit(lambda ps: jax.lax.fori_loop(0, 500, lambda i, p: engine.step(model, p, jnp.zeros(4)), ps))(ps)
    return float(engine.read_state(model, ps).position[2])


@needs_warp
def test_warp_gradient_raises_a_clear_error():
    engine = qj.MjxEngine(impl="warp")
    model = engine.build(qj.IRIS)

    def vz(mass):
        m = engine.with_vehicle(model, qj.IRIS.replace(mass=mass))
        ps = engine.step(m, engine.init(m, qj.State.create()), jnp.full(4, 500.0))
        return engine.read_state(m, ps).linear_velocity[2]

    assert np.isfinite(float(vz(1.5)))
    with pytest.raises(TypeError, match="impl='warp'.*cannot be differentiated.*impl='jax'"):
        jax.grad(vz)(1.5)


def test_impl_errors(monkeypatch):
    with pytest.raises(ValueError, match="unknown MJX impl 'cuda'"):
        qj.MjxEngine(impl="cuda")
    with pytest.raises(ValueError, match="solver_loop='scan' applies to impl='jax' only"):
        qj.MjxEngine(impl="warp", solver_loop="scan")
    monkeypatch.setattr(physics, "_warp_installed", lambda: True)
    with pytest.raises(ValueError, match="max_worlds must be a positive"):
        qj.MjxEngine(impl="warp", max_worlds=0)
    monkeypatch.setattr(physics, "_warp_installed", lambda: False)
    with pytest.raises(ImportError, match=r"pip install 'quadjax\[warp\]'"):
        qj.MjxEngine(impl="warp")


@needs_warp
def test_warp_two_vehicle_scene_matches_jax_pipeline():
    # one MJX model with two free bodies, different masses, in the air: 250 steps at fixed rotor speeds
    out = {}
    for impl in ("jax", "warp"):
        engine = qj.MjxEngine(scene=qj.Scene(ground=False), impl=impl, max_worlds=1)
        model = engine.build([qj.IRIS, qj.IRIS.replace(mass=1.7)])
        states = jax.tree_util.tree_map(lambda *x: jnp.stack(x), qj.State.create((0.0, 0.0, 1.0)),
                                        qj.State.create((2.0, 0.0, 1.0), qj.rotations.from_rpy(0.1, 0.0, 0.0)))
        cmd = jnp.array([[560.0, 560.0, 570.0, 570.0], [600.0, 600.0, 600.0, 600.0]])
        run = jax.jit(lambda ps: jax.lax.fori_loop(0, 250, lambda _, p: engine.step(model, p, cmd), ps))
        out[impl] = np.asarray(engine.read_state(model, run(engine.init(model, states))).position)
    assert np.ptp(out["jax"][:, 2]) > 0.03  # the two vehicles moved differently
    np.testing.assert_allclose(out["warp"], out["jax"], atol=1e-5)
