"""The error-state EKF flying the relay manoeuvre, its gradients, and the Pegasus-style adapter."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import quadjax as qj
from quadjax import backends, batch, metrics, pegasus, sensors, sim
from quadjax import montecarlo as mc
from quadjax.estimators import ekf
from pathlib import Path

RELAY = Path(__file__).resolve().parents[1] / "trajectories" / "relay_90deg.csv"

ENGINE = qj.RigidEngine(qj.Scene())
MODEL = ENGINE.build(qj.IRIS)
SUITE = sensors.SensorSuite.create()
NO_GPS_WALK = sensors.SensorSuite.create(gps=sensors.GpsParams(xy_random_walk=0.0, z_random_walk=0.0))


def relay():
    ctrl = qj.NonlinearController(trajectory=RELAY, model=qj.IRIS)
    traj = ctrl.init(qj.IRIS).params.trajectory
    return ctrl, qj.State.create(np.asarray(traj.p[0])), int(round(float(traj.t[-1] - traj.t[0]) / 0.004))


CTRL = relay()[0]
#: one backend object for the whole module: batch.rollout compiles once per backend tuple (the
#: suites differ only in the GPS parameters, which ride in the worlds)
FLIER = backends.chain(ekf(SUITE), CTRL)


def fly(suite, worlds, seed=0):
    _, start, steps = relay()
    w = batch.with_sensors(batch.Worlds(state=batch.broadcast(start, worlds)), suite, jax.random.PRNGKey(seed))
    _, truth = batch.rollout(ENGINE, MODEL, (CTRL,), w, steps, host=True)
    final, out = batch.rollout(ENGINE, MODEL, (FLIER,), w, steps, host=True,
                               metrics=dict(estimation=metrics.estimation_errors()))
    return truth, out, final


def test_relay_on_the_ekf_over_100_noise_seeds():
    """With the GPS's bias random walk off, flying on the estimate is within 1.5x of flying on
    the truth (measured 1.10x). With PX4's default walk (2 m/s/sqrt(Hz) horizontally) the GPS fix
    itself wanders ~0.6 m over the 9 s flight; no filter can see that bias, and the ratio is
    about 3x (bounded here to catch a regression)."""
    truth, out, _ = fly(NO_GPS_WALK, 100)
    base = float(np.mean(truth.outcome.rms_position_error))
    ratio = float(np.mean(out.outcome.rms_position_error)) / base
    est = out.metrics["estimation"]
    assert not np.any(out.outcome.diverged)
    assert ratio < 1.5, ratio
    assert np.mean(est["rms_position"]) < 0.08 and np.max(est["max_position"]) < 0.4
    assert np.degrees(np.mean(est["rms_attitude"])) < 2.0
    truth, out, final = fly(SUITE, 100)
    ratio = float(np.mean(out.outcome.rms_position_error)) / float(np.mean(truth.outcome.rms_position_error))
    assert ratio < 3.6, ratio
    # the estimator's error is the GPS bias it cannot observe: about the bias' size at the end
    bias = np.sqrt(np.mean(np.sum(np.asarray(final.sensors.gps.bias)[:, :2] ** 2, -1)))
    assert np.mean(out.metrics["estimation"]["rms_position"]) < bias


@pytest.mark.slow
def test_ekf_at_rest_estimates_the_gyro_bias():
    imu = sensors.ImuParams(gyro_turn_on_bias=0.02, accel_turn_on_bias=0.0)
    suite = SUITE.replace(imu=imu)
    hold = qj.Backend(init=lambda v: (), update=lambda s, z, c, dt: (jnp.zeros(4), c))
    flier = backends.chain(ekf(suite), hold)
    worlds = batch.with_sensors(batch.Worlds(state=batch.broadcast(qj.State.create([0.0, 0.0, 0.07]), 16)),
                                suite, jax.random.PRNGKey(3))
    final, _ = batch.rollout(ENGINE, MODEL, (flier,), worlds, 2500, host=True)
    true_bias = np.asarray(final.sensors.imu.gyro_bias + final.sensors.imu.gyro_turn_on)
    est = np.asarray(final.ctrl[0].stages[0].memory.gyro_bias)
    err = np.abs(est - true_bias)
    assert np.mean(err) < 0.25 * np.mean(np.abs(true_bias)), (err.mean(), np.abs(true_bias).mean())


@pytest.mark.slow
def test_fused_and_array_loops_agree_with_sensors_and_ekf():
    """The same stages on arrays and on components: float64 agrees to rounding (float32 agrees
    to ~5e-5 m after 300 steps: the filter's matrix products round in another order)."""
    with jax.enable_x64(True):
        model = ENGINE.build(qj.astype(qj.IRIS, jnp.float64))
        ctrl, start, _ = relay()
        flier = backends.chain(ekf(SUITE), ctrl)
        w = batch.with_sensors(batch.Worlds(state=batch.broadcast(qj.astype(start, jnp.float64), 16)), SUITE,
                               jax.random.PRNGKey(1))
        a = batch.rollout(ENGINE, model, (flier,), w, 300, host=True, fused=False)[1].outcome.rms_position_error
        b = batch.rollout(ENGINE, model, (flier,), w, 300, host=True, fused=True)[1].outcome.rms_position_error
    assert a.dtype == np.float64
    np.testing.assert_allclose(a, b, atol=1e-11)


@pytest.mark.slow
def test_gradients_reach_gains_and_ekf_noise_parameters():
    """float64, noise keys fixed: d loss / d (Kp, EKF GPS std) through sensors, filter, controller
    and flight, against central differences (slow: the backward pass compiles in ~40 s)."""
    with jax.enable_x64(True):
        model = ENGINE.build(qj.astype(qj.IRIS, jnp.float64))
        ctrl, start, _ = relay()
        start = qj.astype(start, jnp.float64)
        suite = sensors.SensorSuite.create()
        flier = backends.chain(ekf(suite), ctrl)

        def loss(x):
            s0 = sim.init(ENGINE, model, (flier,), start, sensors=suite, key=jax.random.PRNGKey(0))
            gains = backends.get_param(s0.ctrl[0], "gains").replace(Kp=jnp.full(3, x[0]))
            cs = backends.with_params(s0.ctrl[0], gains=gains, gps_position_std=jnp.stack([x[1], 1.0]))
            _, r = sim.rollout(ENGINE, model, (flier,), s0.replace(ctrl=(cs,)), 150, record_states=False,
                               record_statistics=False)
            return r.outcome.rms_position_error

        value_and_grad = jax.jit(jax.value_and_grad(loss))  # one compile: FD reads its values
        x = jnp.array([10.0, 0.5])
        _, g = value_and_grad(x)
        assert g.dtype == jnp.float64
        for i, h in ((0, 1e-4), (1, 1e-5)):
            e = jnp.zeros(2).at[i].set(h)
            fd = (value_and_grad(x + e)[0] - value_and_grad(x - e)[0]) / (2 * h)
            assert float(g[i]) != 0.0
            np.testing.assert_allclose(float(g[i]), float(fd), rtol=1e-4)


def test_sensor_noise_is_reparametrised():
    """With the key fixed, a sample is linear in its noise density: grad = the unit normal drawn."""
    def gyro_x(density):
        imu = sensors.ImuParams(gyro_noise_density=density, gyro_random_walk=0.0, gyro_turn_on_bias=0.0)
        s0 = sensors.init(sensors.SensorSuite(imu=imu), jax.random.PRNGKey(4), qj.State.create([0.0, 0.0, 1.0]))
        out, _ = sensors.step(s0, qj.State.create([0.0, 0.0, 1.0]), jnp.float32(0.004))
        return out.imu.angular_velocity[0]

    value, grad = jax.value_and_grad(gyro_x)(jnp.float32(3e-4))
    np.testing.assert_allclose(float(grad), float(value) / 3e-4, rtol=1e-5)
    assert abs(float(grad)) > 0.1


def test_monte_carlo_draws_sensor_noise_and_seeds():
    ctrl, start, _ = relay()
    sweep = mc.Sweep(imu_noise=mc.Uniform(0.5, 2.0), gps_noise=mc.Fixed(0.0))
    worlds = mc.sample(jax.random.PRNGKey(0), 64, qj.IRIS, start, sweep, sensors=SUITE)
    scale = np.asarray(worlds.sensors.imu.gyro_noise_density) / 3.3937e-4
    assert 0.5 <= scale.min() and scale.max() <= 2.0 and scale.std() > 0.3
    assert np.all(np.asarray(worlds.sensors.gps.xy_random_walk) == 0.0)
    assert len({tuple(k) for k in np.asarray(worlds.sensor_key)}) == 64
    result = mc.run(ENGINE, MODEL, (ctrl,), worlds, 250, progress=False)
    assert result.summary["worlds"] == 64 and result.summary["diverged"] == 0
    params = mc.world_parameters(worlds)
    np.testing.assert_allclose(params["imu_gyro_noise_density"] / 3.3937e-4, scale, rtol=1e-6)
    # a negative noise scale (an unbounded Normal) is flagged, not flown as if it were noise
    odd = mc.sample(jax.random.PRNGKey(1), 64, qj.IRIS, start, mc.Sweep(gps_noise=mc.Normal(0.0, 1.0)), sensors=SUITE)
    flags = mc.invalid_worlds(odd)["sensor_noise"]
    np.testing.assert_array_equal(flags, np.asarray(odd.sensors.gps.xy_random_walk) < 0)
    assert 10 < flags.sum() < 54


def test_pegasus_adapter_calls_update_sensor_with_pegasus_keys_on_new_samples():
    seen = {"IMU": 0, "GPS": 0, "Barometer": 0, "Magnetometer": 0}

    def init(vehicle):
        return dict(counts=jnp.zeros(4, jnp.int32), accel=jnp.zeros(3), lat=jnp.zeros(()), hpa=jnp.zeros(()),
                    mag=jnp.zeros(3), orientation=jnp.zeros(4))

    def update_sensor(memory, sensor_type, data):
        i = list(seen).index(sensor_type)
        memory = dict(memory, counts=memory["counts"].at[i].add(1))
        if sensor_type == "IMU":
            memory = dict(memory, accel=data["linear_acceleration"], orientation=data["orientation"])
        elif sensor_type == "GPS":
            assert {"latitude", "longitude", "altitude", "eph", "epv", "speed", "velocity_north", "velocity_east",
                    "velocity_down", "fix_type", "cog", "sattelites_visible", "latitude_gt"} <= set(data)
            memory = dict(memory, lat=data["latitude"])
        elif sensor_type == "Barometer":
            memory = dict(memory, hpa=data["absolute_pressure"])
        else:
            memory = dict(memory, mag=data["magnetic_field"])
        return memory

    def update(memory, state, dt):
        return jnp.zeros(4), memory

    quiet = sensors.SensorSuite.create(imu=sensors.ImuParams(gyro_noise_density=0.0, gyro_random_walk=0.0,
                                                              gyro_turn_on_bias=0.0, accel_noise_density=0.0,
                                                              accel_random_walk=0.0, accel_turn_on_bias=0.0))
    b = pegasus.from_pegasus(init, update, update_sensor)
    s0 = sim.init(ENGINE, MODEL, (b,), qj.State.create([0.0, 0.0, 0.07]), sensors=quiet, key=jax.random.PRNGKey(0))
    final, _ = jax.jit(lambda s: sim.rollout(ENGINE, MODEL, (b,), s, 100))(s0)
    m = final.ctrl[0]
    np.testing.assert_array_equal(m["counts"], [100, 4, 100, 100])  # GPS at 10 Hz of 250 Hz
    np.testing.assert_allclose(m["accel"], [0.0, 0.0, -9.81], atol=1e-5)  # FRD at rest
    # level, facing east: in NED a yaw of +90 degrees
    np.testing.assert_allclose(np.abs(m["orientation"]), [0.0, 0.0, np.sqrt(0.5), np.sqrt(0.5)], atol=1e-6)
    assert 1000.0 < float(m["hpa"]) < 1013.25  # hPa, 90 m up
    assert abs(float(m["lat"]) - 38.736832) < 1e-4
    field = np.asarray(quiet.magnetometer.field)  # ENU; FRD of a level vehicle facing east
    np.testing.assert_allclose(m["mag"], [field[0], -field[1], -field[2]], atol=0.02)


def test_estimation_errors_needs_an_estimator():
    ctrl, start, _ = relay()
    s0 = sim.init(ENGINE, MODEL, (ctrl,), start)
    with pytest.raises(ValueError, match="no backend state has an 'estimate'"):
        sim.rollout(ENGINE, MODEL, (ctrl,), s0, 10, metrics=dict(e=metrics.estimation_errors()))
    with pytest.raises(ValueError, match="needs an IMU"):
        flier = backends.chain(ekf(SUITE), ctrl)
        s0 = sim.init(ENGINE, MODEL, (flier,), start)
        sim.rollout(ENGINE, MODEL, (flier,), s0, 10)
