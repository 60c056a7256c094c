"""float64 on request is exact: no float32 value leaks into a float64 run.

JAX caches the conversion of a numpy array per array object, whatever the x64 setting. The
presets hold long-lived float64 numpy arrays, so a float32 trace that converts one of them (its
compiled function still alive) leaves a float32 conversion behind; quadjax's JAX boundary
(``quadjax._pytree.to_jax``) copies
host values first, so later float64 uses get the exact values. Each test below fails without it
(checked: -2.1e-10 instead of 0 for the Iris' Izz).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import quadjax as qj


def _float32_trace_over_the_presets():
    engine = qj.RigidEngine(qj.Scene())
    model = engine.build(qj.IRIS)
    f = jax.jit(lambda s: engine.with_vehicle(model, qj.IRIS.replace(mass=s)).vehicle.inertia)
    f(1.0)  # the result is dropped, as in a user's script
    g = jax.jit(lambda s: qj.ControllerModel.from_vehicle(qj.IRIS, mass=s).allocation.max_rotor_speed)
    g(1.0)
    return engine, (f, g)  # the caller keeps the compiled functions alive, as a script does


def test_astype_float64_is_exact_after_a_float32_trace_closed_over_the_preset():
    engine, _alive = _float32_trace_over_the_presets()
    with jax.enable_x64(True):
        iris = qj.astype(qj.IRIS, jnp.float64)
        for name in ("mass", "inertia", "rotor_positions", "thrust_coefficient", "drag"):
            x = getattr(iris, name)
            assert x.dtype == jnp.float64, name
            np.testing.assert_array_equal(np.asarray(x), np.asarray(getattr(qj.IRIS, name), np.float64), name)
        # the engines' own boundary: a float64 model of the preset is exact too
        model = engine.build(iris)
        assert float(model.vehicle.inertia[2]) == 0.055225
        assert model.dt.dtype == jnp.float64


def test_controller_model_float64_is_exact_after_a_float32_trace():
    _, _alive = _float32_trace_over_the_presets()
    with jax.enable_x64(True):
        ctrl = qj.ControllerModel.from_vehicle(qj.astype(qj.IRIS, jnp.float64))
        assert ctrl.mass.dtype == jnp.float64 and float(ctrl.mass) == 1.5
        assert ctrl.allocation.pinv.dtype == jnp.float64
        pinv = np.linalg.pinv(np.stack([
            np.asarray(qj.IRIS.thrust_coefficient),
            np.asarray(qj.IRIS.rotor_positions)[:, 1] * np.asarray(qj.IRIS.thrust_coefficient),
            -np.asarray(qj.IRIS.rotor_positions)[:, 0] * np.asarray(qj.IRIS.thrust_coefficient),
            np.asarray(qj.IRIS.moment_coefficient) * np.asarray(qj.IRIS.rotor_directions)]))
        np.testing.assert_array_equal(np.asarray(ctrl.allocation.pinv), pinv)
