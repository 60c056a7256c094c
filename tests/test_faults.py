"""Faults (quadjax.faults) and the fault-tolerant allocation, each against an independent reference.

* the hexacopter flies the relay with any one rotor out at 2 s within 0.5 m (the issue's figure);
  the Iris cannot, and the loop says so (tilt, ground, no NaN);
* a loss of efficiency, a stuck command and an external impulse against closed-form results
  (float64);
* faults off is the loop of before (bitwise), the three paths agree with faults on, bad input is
  refused naming the field.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import quadjax as qj
from quadjax import batch, faults as faults_mod, montecarlo as mc, sim
from quadjax.backends import Backend
from quadjax.faults import Faults
from quadjax.vehicle import Allocation, allocate, allocation_matrix, fault_table

RELAY = qj.load_csv("relay_90deg")
DT = 1.0 / 250.0
FAIL = 2.0  # s
#: the tutorial's gains (Kp 10, Kd 8.5, Ki 0.5, Kr 2, Kw 0.5) scaled to the hexacopter: Kp, Kd, Ki by
#: its mass over the Iris' (2.4 / 1.5 = 1.6), Kr, Kw by its inertia over the Iris' (about 2)
HEX_GAINS = dict(Kp=16.0, Kd=13.6, Ki=0.8, Kr=4.0, Kw=1.0)
RELAY_STEPS = int(round((float(RELAY.t[-1]) + 2.0) / DT))  # the trajectory and 2 s of hover


def _relay_start():
    return qj.State.create(np.asarray(RELAY.p[0]))


# ---------------------------------------------------------------------------- the figure
def test_hexacopter_survives_any_one_rotor_out_on_the_relay():
    """Every rotor out at 2 s, reported at once or 0.25 s late: position error under 0.5 m over
    the whole relay (measured max 0.30-0.33 m, RMS 0.08-0.11 m; nominal 0.30 m / 0.077 m). The
    same failure never reported (the nominal allocation flies on) crashes."""
    hexa = qj.HEXACOPTER
    engine = qj.RigidEngine(qj.Scene(ground=True))
    model = engine.build(hexa, DT)
    backends = (qj.NonlinearController(trajectory=RELAY, fault_tolerant=True, **HEX_GAINS),)
    schedules = ([Faults.create(hexa, failure_time=math.inf)]
                 + [Faults.rotor_out(hexa, k, FAIL) for k in range(6)]
                 + [Faults.rotor_out(hexa, k, FAIL, detection_delay=0.25) for k in range(6)]
                 + [Faults.rotor_out(hexa, 0, FAIL, detection_delay=100.0)])  # never reported
    n = len(schedules)
    worlds = batch.Worlds(state=batch.broadcast(_relay_start(), n), faults=batch.stack(schedules))
    _, out = batch.rollout(engine, model, backends, worlds, RELAY_STEPS, fused=True)
    rms, mx = np.asarray(out.outcome.rms_position_error), np.asarray(out.outcome.max_position_error)
    h = out.health
    assert np.all(mx[:13] < 0.5), mx
    assert np.all(rms[:13] < 0.12), rms
    np.testing.assert_array_equal(np.asarray(h.fault), [-1] + [round(FAIL / DT)] * 13)
    assert np.all(np.asarray(h.non_finite) == -1) and not np.any(np.asarray(out.outcome.diverged))
    assert np.all(np.asarray(h.ground)[:13] == -1)
    assert mx[13] > 5.0 and int(h.ground[13]) > 0  # not told of the failure: it falls


def test_iris_with_a_rotor_out_tilts_over_and_falls_without_nan():
    """A quadrotor cannot hold any 4-DOF wrench on three rotors: the tutorial flight loses it,
    tilts past 90 degrees within 0.6 s of the failure and hits the ground, and the loop reports
    it (Health: fault, tilt, ground) with every value finite."""
    iris = qj.IRIS
    engine = qj.RigidEngine(qj.Scene(ground=True))
    model = engine.build(iris, DT)
    backends = (qj.NonlinearController(trajectory=RELAY, Ki=0.5, Kr=2.0),)  # the tutorial's controller
    schedules = [Faults.rotor_out(iris, k, FAIL) for k in range(4)]
    worlds = batch.Worlds(state=batch.broadcast(_relay_start(), 4), faults=batch.stack(schedules))
    final, out = batch.rollout(engine, model, backends, worlds, 1250, fused=False)  # 5 s
    h, fail = out.health, round(FAIL / DT)
    assert np.all(np.asarray(h.fault) == fail)
    assert np.all((np.asarray(h.tilt) > fail) & (np.asarray(h.tilt) < fail + 150)), h.tilt
    assert np.all(np.asarray(h.ground) > np.asarray(h.tilt)), h.ground
    assert np.all(np.asarray(h.non_finite) == -1) and not np.any(np.asarray(out.outcome.diverged))
    for leaf in jax.tree_util.tree_leaves((final.physics, out.outcome)):
        assert np.all(np.isfinite(np.asarray(leaf, np.float64)))
    np.testing.assert_allclose(np.asarray(final.physics.position)[:, 2], qj.Scene().landing_height)


# ------------------------------------------------------------- against closed-form results
def _free(vehicle, speeds, faults, steps, x64_start=(0.0, 0.0, 10.0)):
    """``steps`` of open-loop flight at constant rotor speeds, no ground, float64."""
    engine = qj.RigidEngine(qj.Scene(ground=False))
    v = qj.astype(vehicle, jnp.float64)
    model = engine.build(v, DT)
    backends = (qj.ConstantRotorSpeeds(jnp.asarray(speeds, jnp.float64)),)
    s0 = sim.init(engine, model, backends, qj.State.create(x64_start, dtype=jnp.float64), faults=faults)
    final, out = sim.rollout(engine, model, backends, s0, steps, record_states=False, record_statistics=False)
    return final, out


def test_loss_of_efficiency_scales_thrust_and_moments_exactly():
    """Every rotor at e = 0.6 from 0.02 s: hovering speeds then give 0.6 g up, exactly; one rotor
    at 0.3: the first step's body rates are dt I^-1 (r x f, k_M omega^2) of the scaled thrusts."""
    with jax.enable_x64(True):
        iris = qj.IRIS
        hover = np.asarray(qj.hover_rotor_speeds(iris), np.float64)
        steps, start = 50, 5  # failure at 0.02 s = step 5, at a half step to stay clear of rounding
        f = Faults.create(iris, failure_time=(start - 0.5) * DT, efficiency=0.6, dtype=jnp.float64)
        final, _ = _free(iris, hover, f, steps)
        v_z = (steps - start) * DT * (0.6 - 1.0) * 9.81
        np.testing.assert_allclose(float(final.physics.linear_velocity[2]), v_z, rtol=1e-10)
        np.testing.assert_allclose(np.asarray(final.physics.angular_velocity), 0.0, atol=1e-10)

        e = np.array([1.0, 1.0, 0.3, 1.0])
        f = Faults.create(iris, failure_time={2: 0.0}, efficiency={2: 0.3}, dtype=jnp.float64)
        final, _ = _free(iris, hover, f, 1)
        k_t, k_m = 8.54858e-6, 1e-6
        r = np.asarray(qj.constants.IRIS_ROTOR_POSITIONS)
        thrust = e * k_t * hover**2
        torque = np.array([np.sum(r[:, 1] * thrust), -np.sum(r[:, 0] * thrust),
                           np.sum(e * k_m * hover**2 * np.asarray(qj.constants.IRIS_ROTOR_DIRECTIONS))])
        np.testing.assert_allclose(np.asarray(final.physics.angular_velocity),
                                   DT * torque / np.asarray(qj.constants.IRIS_INERTIA), rtol=1e-10)
        np.testing.assert_allclose(float(final.physics.linear_velocity[2]), DT * (thrust.sum() / 1.5 - 9.81),
                                   rtol=1e-10)


def _ramp(n):
    """A backend commanding 300 + 2 k + 10 i rad/s to rotor i at step k."""
    def init(vehicle):
        return jnp.zeros((), jnp.float64)

    def update(state, sensors, k, dt):
        return 300.0 + 2.0 * k + 10.0 * jnp.arange(n, dtype=jnp.float64), k + 1.0

    return Backend(init=init, update=update, name="ramp")


def test_a_stuck_rotor_holds_the_command_of_its_time():
    """Rotor 1 stuck from 0.102 s (first step at or after it: k = 26): its speed stays 300 + 52 +
    10 rad/s while the others follow the ramp; the held command is in the fault state."""
    with jax.enable_x64(True):
        iris = qj.astype(qj.IRIS, jnp.float64)
        engine = qj.RigidEngine(qj.Scene(ground=False))
        model = engine.build(iris, DT)
        backends = (_ramp(4),)
        f = Faults.stuck(iris, 1, 0.102, dtype=jnp.float64)
        s0 = sim.init(engine, model, backends, qj.State.create((0.0, 0.0, 10.0), dtype=jnp.float64), faults=f)
        final, out = sim.rollout(engine, model, backends, s0, 60, record_statistics=False)
        last = 59
        expected = 300.0 + 2.0 * last + 10.0 * np.arange(4)
        expected[1] = 300.0 + 2.0 * 26 + 10.0
        np.testing.assert_array_equal(np.asarray(final.physics.rotor_speed), expected)  # no lag: applied as held
        np.testing.assert_array_equal(np.asarray(final.fault_state.stuck), [False, True, False, False])
        assert float(final.fault_state.held[1]) == expected[1]
        assert int(out.health.fault) == 26
        np.testing.assert_array_equal(np.asarray(out.rotor_ref)[-1], 300.0 + 2.0 * last + 10.0 * np.arange(4))


def test_an_impulse_changes_the_velocity_by_its_integral():
    """Motors off, free fall, no ground, float64: F acting 0.2 s (steps 26..75) changes the
    velocity by F 0.2 / m on top of g t, and a torque about x spins up by tau 0.2 / I_xx (the
    Iris without its drag, which would slow it)."""
    with jax.enable_x64(True):
        iris = qj.IRIS.replace(drag=np.zeros(3))
        force, torque = np.array([3.0, -1.5, 6.0]), np.array([0.02, 0.0, 0.0])
        f = Faults.impulse(force=force, torque=torque, time=0.102, duration=0.2, dtype=jnp.float64)
        steps = 100
        final, out = _free(iris, np.zeros(4), f, steps)
        v = force * 0.2 / 1.5 + np.array([0.0, 0.0, -9.81 * steps * DT])
        np.testing.assert_allclose(np.asarray(final.physics.linear_velocity), v, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(np.asarray(final.physics.angular_velocity),
                                   torque * 0.2 / np.asarray(qj.constants.IRIS_INERTIA), rtol=1e-12, atol=1e-15)
        assert int(out.health.fault) == 26


# ----------------------------------------------------------------------- the allocation
def test_the_rotor_out_table_is_exact_and_limits_yaw_to_what_is_feasible():
    """For each rotor out of the alternating-spin hexacopter: thrust, roll and pitch exactly as
    asked, the opposite rotor is the one the wrench fixes (zero in hover: yaw to one side only),
    and a yaw torque of the impossible sign is cut to the boundary, not paid for in roll/pitch."""
    hexa = qj.HEXACOPTER
    A = np.asarray(allocation_matrix(hexa), np.float64)
    pinv, bound, sign = fault_table(A)
    alloc = Allocation.from_vehicle(hexa, fault_tolerant=True)
    weight = float(hexa.mass) * 9.81
    for k in range(6):
        opposite = (k + 3) % 6
        hover = np.asarray(pinv[k]) @ np.array([weight, 0.0, 0.0, 0.0])
        assert hover[k] == 0.0 and abs(hover[opposite]) < 1e-9 * hover.max()
        e = np.ones(6)
        e[k] = 0.0
        for tz in (0.1, -0.1):
            w = np.asarray(allocate(alloc, weight, jnp.array([0.05, -0.03, tz]), e), np.float64)
            made = A @ w**2
            np.testing.assert_allclose(made[:3], [weight, 0.05, -0.03], rtol=1e-5, atol=1e-6)
            assert w[k] == 0.0
            # the yaw torque made is the one asked where feasible, else the bound
            floor = bound[k] @ np.array([weight, 0.05, -0.03])
            expected = sign[k] * max(sign[k] * tz, sign[k] * floor)
            np.testing.assert_allclose(made[3], expected, rtol=1e-4, atol=1e-7)
    # a loss of efficiency is paid by that rotor alone (a right inverse of A diag(e))
    e = np.array([1.0, 0.7, 1.0, 1.0, 1.0, 1.0])
    w = np.asarray(allocate(alloc, weight, jnp.array([0.05, -0.03, 0.02]), e), np.float64)
    np.testing.assert_allclose((A * e) @ w**2, [weight, 0.05, -0.03, 0.02], rtol=1e-5, atol=1e-6)
    # traced parameters give the same table
    traced = jax.jit(lambda a: fault_table(a, jnp))(jnp.asarray(A, jnp.float32))
    np.testing.assert_allclose(np.stack(traced[0]), np.stack(pinv), rtol=1e-4, atol=1e-6 * np.abs(pinv).max())
    np.testing.assert_array_equal(np.asarray(traced[2]), sign)


def test_telemetry_reports_after_the_detection_delay():
    f = Faults.rotor_out(6, 2, 1.0, detection_delay=0.25)
    seen = lambda t: [float(x) for x in faults_mod.telemetry(f, jnp.float32(t))]  # noqa: E731
    assert seen(1.2) == [1.0] * 6
    assert seen(1.25) == [1.0, 1.0, 0.0, 1.0, 1.0, 1.0]
    assert [float(x) for x in faults_mod.rotor_efficiency(f, jnp.float32(1.0))][2] == 0.0
    assert faults_mod.describe(f) == ["rotor 2 out at 1.00 s (reported 0.25 s later)"]


# ------------------------------------------------------------------ off, paths, sweeps
def test_faults_off_is_the_loop_of_before():
    """No schedule: no stage (no fault fields in the state; the step is the one of before, which
    docs/faults.md checks bit for bit against the code before faults). A fault-tolerant controller
    told of nothing flies the plain tutorial controller's bits; a schedule that never fires flies
    its flight to rounding (its zero terms change how XLA contracts the arithmetic, not the values)."""
    engine = qj.RigidEngine(qj.Scene(ground=True))
    model = engine.build(qj.IRIS, DT)
    plain = (qj.NonlinearController(trajectory=RELAY, Ki=0.5, Kr=2.0),)
    tolerant = (qj.NonlinearController(trajectory=RELAY, Ki=0.5, Kr=2.0, fault_tolerant=True),)
    never = Faults.combine(Faults.create(qj.IRIS, failure_time=math.inf, stuck_time=math.inf),
                           Faults.impulse(force=0.0, time=0.0, duration=0.0))

    def fly(backends, faults):
        s0 = sim.init(engine, model, backends, _relay_start(), faults=faults)
        return jax.jit(lambda s: sim.rollout(engine, model, backends, s, 750, record_states=True))(s0)

    (fa, ra), (fb, rb), (_, rc) = fly(plain, None), fly(tolerant, None), fly(tolerant, never)
    assert fa.faults is None and fa.fault_state is None
    for a, b in ((fa.physics, fb.physics), (ra.states, rb.states), (ra.rotor_ref, rb.rotor_ref),
                 (ra.statistics, rb.statistics)):
        for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    np.testing.assert_allclose(rc.states.position, ra.states.position, atol=1e-6)
    np.testing.assert_allclose(rc.rotor_ref, ra.rotor_ref, rtol=1e-5)
    assert int(ra.health.fault) == int(rc.health.fault) == -1  # an impulse of no duration never acts


def test_array_and_fused_loops_agree_with_every_fault():
    """A failure and a loss of efficiency (reported 0.1 s late), a stuck rotor and an impulse on a
    fault-tolerant hexacopter: the fused loop flies the array loop's flight."""
    hexa = qj.HEXACOPTER
    engine = qj.RigidEngine(qj.Scene(ground=True))
    model = engine.build(hexa, DT)
    backends = (qj.NonlinearController(trajectory=RELAY, fault_tolerant=True, **HEX_GAINS),)
    f = Faults.combine(Faults.create(hexa, failure_time={1: 0.5, 3: 0.8}, efficiency={1: 0.0, 3: 0.7},
                                     detection_delay=0.1),
                       Faults.stuck(hexa, 4, 0.6),
                       Faults.impulse(force=(3.0, -2.0, 1.0), torque=(0.05, 0.0, -0.02), time=0.3, duration=0.2))
    s0 = sim.init(engine, model, backends, _relay_start(), faults=f)
    run = lambda fused: jax.jit(lambda s: sim.rollout(engine, model, backends, s, 400, record_states=False,  # noqa: E731
                                                      record_statistics=False, fused=fused))(s0)
    (fa, ra), (fb, rb) = run(False), run(True)
    np.testing.assert_allclose(fb.physics.position, fa.physics.position, atol=1e-4)
    np.testing.assert_allclose(fb.physics.rotor_speed, fa.physics.rotor_speed, rtol=1e-4, atol=0.5)
    np.testing.assert_array_equal(fb.fault_state.stuck, fa.fault_state.stuck)
    # rotor 4 sticks at 0.6 s, opposite the rotor out since 0.5 s, so its held command is ~0: the
    # square root of a rounding-level omega**2 (0.13 vs 0.17 rad/s seen), compared in rad/s
    np.testing.assert_allclose(fb.fault_state.held[4], fa.fault_state.held[4], rtol=1e-5, atol=0.5)
    assert int(rb.health.fault) == int(ra.health.fault) == 75  # the impulse at 0.3 s
    np.testing.assert_allclose(rb.outcome.rms_position_error, ra.outcome.rms_position_error, rtol=1e-4)


def test_both_engines_fly_the_faults():
    """MJX takes the stage's External as the rigid engine does: the same flight with every fault on
    (a rotor out, a loss of efficiency, a stuck rotor, an impulse; no ground), to float32 rounding."""
    hexa = qj.HEXACOPTER
    f = Faults.combine(Faults.create(hexa, failure_time={1: 0.2, 3: 0.3}, efficiency={1: 0.0, 3: 0.7},
                                     detection_delay=0.05),
                       Faults.stuck(hexa, 4, 0.25),
                       Faults.impulse(force=(3.0, -2.0, 1.0), torque=(0.05, 0.0, -0.02), time=0.1, duration=0.2))
    start = qj.State.create(np.asarray(RELAY.p[0]) + np.array([0.0, 0.0, 1.0]))
    paths = []
    for engine in (qj.RigidEngine(qj.Scene(ground=False)), qj.MjxEngine(qj.Scene(ground=False))):
        model = engine.build(hexa, DT)
        backends = (qj.NonlinearController(trajectory=RELAY, fault_tolerant=True, **HEX_GAINS),)
        s0 = sim.init(engine, model, backends, start, faults=f)
        _, out = jax.jit(lambda s: sim.rollout(engine, model, backends, s, 250))(s0)
        assert int(out.health.fault) == 25
        paths.append(np.asarray(out.states.position))
    np.testing.assert_allclose(paths[1], paths[0], atol=1e-5)


def test_gradients_reach_the_fault_schedule():
    """d(final height)/d(efficiency) through a rollout matches central differences (float64)."""
    with jax.enable_x64(True):
        iris = qj.astype(qj.IRIS, jnp.float64)
        engine = qj.RigidEngine(qj.Scene(ground=False))
        model = engine.build(iris, DT)
        backends = (qj.ConstantRotorSpeeds(jnp.asarray(qj.hover_rotor_speeds(qj.IRIS), jnp.float64)),)
        start = qj.State.create((0.0, 0.0, 10.0), dtype=jnp.float64)

        def height(e):
            f = Faults(failure_time=jnp.full((4,), 0.05), efficiency=e * jnp.ones(4), detection_delay=jnp.zeros(()))
            s0 = sim.init(engine, model, backends, start, faults=f)
            final, _ = sim.rollout(engine, model, backends, s0, 100, record_states=False, record_statistics=False)
            return final.physics.position[2]

        g = jax.jit(jax.grad(height))(0.8)
        h = 1e-6
        fd = (height(0.8 + h) - height(0.8 - h)) / (2 * h)
        np.testing.assert_allclose(float(g), float(fd), rtol=1e-6)
        assert float(g) > 0  # more efficiency, higher


@pytest.mark.slow
def test_the_kernel_flies_faults_too():
    """The same schedule per world in the Pallas kernel (interpreter) and the XLA fused loop."""
    hexa = qj.HEXACOPTER
    engine = qj.RigidEngine(qj.Scene(ground=True))
    model = engine.build(hexa, DT)
    backends = (qj.NonlinearController(trajectory=RELAY, fault_tolerant=True, **HEX_GAINS),)
    schedules = [Faults.combine(Faults.rotor_out(hexa, k % 6, 0.2 + 0.05 * k), Faults.stuck(hexa, (k + 2) % 6, 0.4),
                                Faults.impulse(force=(1.0, 0.0, 0.0), time=0.1, duration=0.1)) for k in range(8)]
    worlds = batch.Worlds(state=batch.broadcast(_relay_start(), 8), faults=batch.stack(schedules))
    kw = dict(record_states=False, record_statistics=False)
    fa, ra = batch.rollout(engine, model, backends, worlds, 200, fused=True, **kw)
    fb, rb = batch.rollout(engine, model, backends, worlds, 200, fused="kernel", block=8, **kw)
    np.testing.assert_allclose(fb.physics.position, fa.physics.position, atol=1e-5)
    np.testing.assert_array_equal(fb.fault_state.stuck, fa.fault_state.stuck)
    np.testing.assert_array_equal(rb.health.fault, ra.health.fault)


def test_a_sweep_draws_rotor_failures():
    sweep = mc.Sweep(failure_probability=0.5, failure_time=mc.Uniform(1.0, 3.0), failure_efficiency=mc.Uniform(0.0, 0.5),
                     detection_delay=0.1)
    worlds = mc.sample(jax.random.PRNGKey(0), 400, qj.HEXACOPTER, _relay_start(), sweep)
    p = mc.world_parameters(worlds)
    failed = p["failed_rotor"] >= 0
    assert 0.4 < failed.mean() < 0.6 and set(np.unique(p["failed_rotor"][failed])) == set(range(6))
    assert np.all((p["failure_time"][failed] >= 1.0) & (p["failure_time"][failed] <= 3.0))
    assert np.all(np.isinf(p["failure_time"][~failed]))
    assert not mc.invalid_worlds(worlds)["non_finite"].any() and not mc.invalid_worlds(worlds)["faults"].any()
    # the other fields draw what they drew without failures
    plain = mc.sample(jax.random.PRNGKey(0), 400, qj.HEXACOPTER, _relay_start(), mc.Sweep())
    np.testing.assert_array_equal(np.asarray(plain.state.position), np.asarray(worlds.state.position))
    assert plain.faults is None
    one = mc.sample(jax.random.PRNGKey(1), 8, qj.HEXACOPTER, _relay_start(), sweep.replace(failure_probability=1.0,
                                                                                             failed_rotor=4))
    assert np.all(mc.world_parameters(one)["failed_rotor"] == 4)


# ------------------------------------------------------------------------------ errors
def test_bad_input_is_refused_naming_the_field():
    cases = [
        (lambda: Faults.create(6, failure_time=-1.0), "failure_time"),
        (lambda: Faults.create(6, failure_time=[1.0] * 5), "failure_time"),
        (lambda: Faults.create(6, failure_time={6: 1.0}), "rotor 6"),
        (lambda: Faults.create(6, failure_time=1.0, efficiency=1.5), "efficiency"),
        (lambda: Faults.create(6, failure_time=1.0, detection_delay=-0.1), "detection_delay"),
        (lambda: Faults.create(6, stuck_time=float("nan")), "stuck_time"),
        (lambda: Faults.impulse(force=(1.0, float("inf"), 0.0)), "impulse_force"),
        (lambda: Faults.impulse(force=1.0, duration=-1.0), "impulse_duration"),
        (lambda: Faults.create(failure_time=1.0), "vehicle or its rotor count"),
        (lambda: Faults.create(6), "no fault"),
        (lambda: Faults.combine(Faults.stuck(6, 1, 1.0), Faults.stuck(6, 2, 1.0)), "stuck"),
        (lambda: mc.Sweep(failure_probability=1.5), "failure_probability"),
        (lambda: mc.Sweep(failure_efficiency=mc.Uniform(0.5, 1.5)), "failure_efficiency"),
        (lambda: mc.Sweep(failure_time=mc.Uniform(-1.0, 1.0)), "failure_time"),
        (lambda: mc.Sweep(failed_rotor=-1), "failed_rotor"),
    ]
    for make, field in cases:
        with pytest.raises((ValueError, TypeError), match=field):
            make()
    engine = qj.RigidEngine(qj.Scene(ground=True))
    model = engine.build(qj.IRIS, DT)
    backends = (qj.NonlinearController(),)
    with pytest.raises(ValueError, match=r"failure_time has shape \(6,\), but the vehicle has 4 rotors"):
        sim.init(engine, model, backends, _relay_start(), faults=Faults.rotor_out(qj.HEXACOPTER, 1, 2.0))
    with pytest.raises(ValueError, match="failed_rotor"):
        mc.sample(jax.random.PRNGKey(0), 4, qj.IRIS, _relay_start(), mc.Sweep(failure_probability=1.0, failed_rotor=5))


def test_several_vehicles_fail_each_by_its_own_schedule():
    # two hexacopters in one world: vehicle 0 loses rotor 1 (reported 0.1 s later, the
    # fault-tolerant controller reads its own telemetry), then rotor 3 sticks, and it is pushed;
    # vehicle 1 is pushed later only. Each flies exactly as it does alone with its schedule.
    engine = qj.RigidEngine(qj.Scene(ground=False, vehicle_contacts=False))
    hexa, steps = qj.HEXACOPTER, 250
    never = dict(failure_time=math.inf, stuck_time=math.inf)
    schedules = [
        Faults.combine(Faults.create(hexa, failure_time={1: 0.4}, efficiency={1: 0.0}, detection_delay=0.1,
                                     stuck_time={3: 0.7}),
                       Faults.impulse(force=(1.5, 0.0, 0.0), time=0.2, duration=0.1)),
        Faults.combine(Faults.create(hexa, **never), Faults.impulse(force=(0.0, -2.0, 0.0), torque=(0.0, 0.0, 0.05),
                                                                    time=0.5, duration=0.2)),
    ]
    controllers = [qj.NonlinearController(fault_tolerant=True, **HEX_GAINS),
                   qj.NonlinearController(fault_tolerant=True, **{**HEX_GAINS, "Kp": 12.0})]
    starts = [qj.State.create((0.0, 0.0, 2.0)), qj.State.create((3.0, 0.0, 2.0))]
    model = engine.build([hexa, hexa], DT)
    world = qj.PerVehicle([[controllers[0]], [controllers[1]]])
    s0 = sim.init(engine, model, (world,), batch.stack(starts), faults=batch.stack(schedules))
    _, out = jax.jit(lambda s: sim.rollout(engine, model, (world,), s, steps))(s0)
    alone_model = engine.build(hexa, DT)
    fault_steps = []
    for i in range(2):
        s_i = sim.init(engine, alone_model, (controllers[i],), starts[i], faults=schedules[i])
        _, alone = jax.jit(lambda s: sim.rollout(engine, alone_model, (controllers[i],), s, steps))(s_i)
        np.testing.assert_allclose(out.states.position[:, i], alone.states.position, atol=1e-5)
        # (a speed near 0 is the square root of a rounding: 0.5 rad/s of 1,100)
        np.testing.assert_allclose(out.rotor_ref[:, i], alone.rotor_ref, rtol=1e-5, atol=0.5)
        fault_steps.append(int(alone.health.fault))
    assert fault_steps == [50, 125]  # the first push at 0.2 s, vehicle 1's at 0.5 s
    assert int(out.health.fault) == min(fault_steps)  # the world's fault event: any vehicle's
    # vehicle 0 really lost rotor 1 (its command re-allocated) and vehicle 1 did not
    # vehicle 0's own telemetry reached its controller: rotor 1 (and its opposite) off once reported
    # at 0.5 s; vehicle 1 flies on every rotor
    ref = np.asarray(out.rotor_ref)
    assert ref[100, 0, 1] > 300.0 and np.all(ref[126:, 0, [1, 4]] < 1.0) and ref[126:, 1].min() > 100.0
    assert faults_mod.describe(jax.tree_util.tree_map(np.asarray, batch.stack(schedules)))[:2] == [
        "vehicle 0: rotor 1 out at 0.40 s (reported 0.10 s later)", "vehicle 0: rotor 3 stuck from 0.70 s"]
    with pytest.raises(ValueError, match="this world has 2 vehicles: it takes one schedule per vehicle"):
        sim.init(engine, model, (world,), batch.stack(starts), faults=schedules[0])
    with pytest.raises(ValueError, match="a world of one vehicle takes one schedule"):
        sim.init(engine, alone_model, (controllers[0],), starts[0], faults=batch.stack(schedules))


def test_several_vehicles_faults_refusals_and_words():
    hexa = qj.HEXACOPTER
    with pytest.raises(ValueError, match=r"item 1 the \['impulse'\]; give every schedule the same kinds"):
        batch.stack([Faults.rotor_out(hexa, 1, 0.4), Faults.impulse(force=(1.0, 0.0, 0.0), time=0.1, duration=0.1)])
    assert faults_mod.describe(Faults()) == []
    engine = qj.RigidEngine(qj.Scene(ground=False, vehicle_contacts=False))
    model = engine.build([hexa, hexa], DT)
    world = qj.PerVehicle([[qj.NonlinearController()], [qj.NonlinearController()]])
    starts = batch.stack([qj.State.create((0.0, 0.0, 2.0)), qj.State.create((3.0, 0.0, 2.0))])
    schedules = batch.stack([Faults.rotor_out(hexa, 1, 0.4), Faults.create(hexa, failure_time=math.inf)])
    worlds = batch.Worlds(state=batch.broadcast(starts, 3), faults=batch.broadcast(schedules, 3))
    with pytest.raises(ValueError, match="mc.run summarises the faults of one vehicle per world"):
        mc.run(engine, model, (world,), worlds, 10, progress=False)
    # sim.World takes the stacked schedule too
    w = sim.World([qj.Multirotor(f"/World/q{i}", qj.ROBOTS["Hexacopter"], i, [3.0 * i, 0.0, 2.0], [0, 0, 0, 1.0],
                                 config=qj.MultirotorConfig(backends=[qj.NonlinearController()], engine="rigid"))
                   for i in range(2)], engine=engine)
    s = w.start(faults=schedules)
    assert s.faults.failure_time.shape == (2, 6)
