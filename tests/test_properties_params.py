"""Property-based tests (hypothesis, derandomized: tests/conftest.py) of the parameter constructors.

Valid values construct and are kept exactly (float64, scalars broadcast per rotor / per axis);
each kind of invalid value (negative, zero, NaN or infinite, wrong shape, not a number, wrong
type) is refused with a ValueError or TypeError whose message names the field. Host-level code:
no compilation.
"""

from __future__ import annotations

import math

import jax
import numpy as np
import pytest
from hypothesis import given, strategies as st

import quadjax as qj
from quadjax import montecarlo as mc
from quadjax.sensors import SensorSuite, check_rates
from quadjax.sensors.imu import ImuParams
from quadjax.vehicle import validate
from quadjax.wind import Wind

pos = st.floats(1e-3, 1e3)


@st.composite
def vehicle_kwargs(draw):
    """Keyword arguments of a valid Vehicle.create: any rotor count, scalars or per-rotor arrays."""
    n = draw(st.integers(1, 8))
    per_rotor = lambda lo, hi: draw(st.one_of(  # noqa: E731
        st.floats(lo, hi), st.lists(st.floats(lo, hi), min_size=n, max_size=n)))
    # principal moments of a real body: Ixx = Syy + Szz etc. with second moments S >= 0 (triangle)
    s = draw(st.lists(st.floats(1e-4, 1.0), min_size=3, max_size=3))
    w_max = draw(st.floats(10.0, 5000.0))
    return dict(
        mass=draw(st.floats(1e-3, 100.0)),
        inertia=[s[1] + s[2], s[0] + s[2], s[0] + s[1]],
        rotor_positions=draw(st.lists(st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3),
                                      min_size=n, max_size=n)),
        rotor_directions=draw(st.lists(st.sampled_from([-1.0, 1.0]), min_size=n, max_size=n)),
        thrust_coefficient=per_rotor(1e-8, 1e-4),
        moment_coefficient=per_rotor(0.0, 1e-5),
        max_rotor_speed=w_max,
        min_rotor_speed=draw(st.floats(0.0, 0.9 * w_max)),
        drag=draw(st.lists(st.floats(0.0, 2.0), min_size=3, max_size=3)),
        rotor_time_constant=draw(st.floats(0.0, 0.1)),
    )


@given(kw=vehicle_kwargs())
def test_valid_vehicles_construct_and_keep_their_values(kw):
    v = qj.Vehicle.create(**kw)
    n = len(kw["rotor_directions"])
    assert v.num_rotors == n
    for name, given_value in kw.items():
        got = np.asarray(getattr(v, name))
        assert got.dtype == np.float64, name
        expect = np.asarray(given_value, dtype=np.float64)
        if name in ("thrust_coefficient", "moment_coefficient", "max_rotor_speed", "min_rotor_speed"):
            expect = np.broadcast_to(expect, (n,))
        np.testing.assert_array_equal(got, expect, err_msg=name)
    assert validate(v) is v


# (field, bad value as a function of n, words the message must contain)
VEHICLE_DEFECTS = [
    ("mass", lambda n: 0.0, ["mass"]),
    ("mass", lambda n: -1.5, ["mass"]),
    ("mass", lambda n: math.nan, ["mass"]),
    ("mass", lambda n: math.inf, ["mass"]),
    ("mass", lambda n: [1.0, 2.0], ["mass"]),
    ("mass", lambda n: "heavy", ["mass"]),
    ("inertia", lambda n: [0.1, -0.1, 0.1], ["inertia"]),
    ("inertia", lambda n: [0.1, 0.1, math.nan], ["inertia"]),
    ("inertia", lambda n: [0.1, 0.1], ["inertia"]),
    ("inertia", lambda n: [0.01, 0.01, 0.5], ["inertia", "triangle"]),
    ("inertia", lambda n: ["a", "b", "c"], ["inertia"]),
    ("rotor_positions", lambda n: np.zeros((n, 2)), ["rotor_positions"]),
    ("rotor_positions", lambda n: np.full((n, 3), math.inf), ["rotor_positions"]),
    ("rotor_positions", lambda n: np.zeros((0, 3)), ["rotor_positions"]),
    ("rotor_directions", lambda n: [0.0] * n, ["rotor_directions"]),
    ("rotor_directions", lambda n: [2.0] * n, ["rotor_directions"]),
    ("rotor_directions", lambda n: [1.0] * (n + 1), ["rotor_directions"]),
    ("thrust_coefficient", lambda n: 0.0, ["thrust_coefficient"]),
    ("thrust_coefficient", lambda n: -1e-6, ["thrust_coefficient"]),
    ("thrust_coefficient", lambda n: [1e-6] * (n + 2), ["thrust_coefficient"]),
    ("thrust_coefficient", lambda n: math.nan, ["thrust_coefficient"]),
    ("moment_coefficient", lambda n: -1e-7, ["moment_coefficient"]),
    ("moment_coefficient", lambda n: "x", ["moment_coefficient"]),
    ("max_rotor_speed", lambda n: 0.0, ["max_rotor_speed"]),
    ("max_rotor_speed", lambda n: math.inf, ["max_rotor_speed"]),
    ("min_rotor_speed", lambda n: -1.0, ["min_rotor_speed"]),
    ("min_rotor_speed", lambda n: 1e5, ["min_rotor_speed", "max_rotor_speed"]),
    ("drag", lambda n: [0.1, -0.1, 0.0], ["drag"]),
    ("drag", lambda n: [0.1, 0.1], ["drag"]),
    ("drag", lambda n: [0.1, math.nan, 0.0], ["drag"]),
    ("rotor_time_constant", lambda n: -0.01, ["rotor_time_constant"]),
    ("rotor_time_constant", lambda n: [0.01, 0.02], ["rotor_time_constant"]),
    ("rotor_time_constant", lambda n: math.nan, ["rotor_time_constant"]),
    ("rotor_time_constant", lambda n: None, ["rotor_time_constant"]),
]


@given(kw=vehicle_kwargs(), defect=st.sampled_from(VEHICLE_DEFECTS))
def test_invalid_vehicle_values_are_refused_naming_the_field(kw, defect):
    field, bad, words = defect
    n = len(kw["rotor_directions"])
    kw[field] = bad(n)
    with pytest.raises((ValueError, TypeError)) as err:
        qj.Vehicle.create(**kw)
    msg = str(err.value)
    assert "\n" not in msg and all(w in msg for w in words), msg


def _numeric(x) -> bool:
    try:
        np.asarray(x, dtype=float)
    except (TypeError, ValueError):
        return False
    return x is not None


@given(kw=vehicle_kwargs(), defect=st.sampled_from([d for d in VEHICLE_DEFECTS if _numeric(d[1](4))]))
def test_validate_refuses_a_replaced_field(kw, defect):
    """validate() (public: the check of a vehicle built with replace()) names the field too."""
    field, bad, words = defect
    v = qj.Vehicle.create(**kw)
    value = np.asarray(bad(v.num_rotors), dtype=float)
    if field in ("thrust_coefficient", "moment_coefficient", "max_rotor_speed", "min_rotor_speed") \
            and value.ndim == 0:
        value = np.full((v.num_rotors,), value)
    with pytest.raises(ValueError) as err:
        validate(v.replace(**{field: value}))
    assert any(w in str(err.value) for w in words), str(err.value)


# --------------------------------------------------------------------------------- gains
gain_value = st.one_of(st.floats(0.0, 100.0), st.lists(st.floats(0.0, 100.0), min_size=3, max_size=3))


@given(gains=st.dictionaries(st.sampled_from(list(qj.controllers.DEFAULT_GAINS)), gain_value))
def test_valid_gains_construct_per_axis(gains):
    g = qj.Gains.create(dtype=np.float32, **gains)
    for name, default in qj.controllers.DEFAULT_GAINS.items():
        expect = np.broadcast_to(np.asarray(gains.get(name, default), np.float32), (3,))
        np.testing.assert_array_equal(np.asarray(getattr(g, name)), expect, err_msg=name)


@given(name=st.sampled_from(list(qj.controllers.DEFAULT_GAINS)),
       bad=st.sampled_from([[1.0, 2.0], [[1.0] * 3] * 3, [1.0] * 4]))
def test_gains_of_the_wrong_shape_are_refused_naming_the_gain(name, bad):
    with pytest.raises(ValueError, match=f"gain {name} must be a scalar or 3 values"):
        qj.Gains.create(**{name: bad})


@given(name=st.text("KpdirwxyzQ", min_size=1, max_size=4).filter(
    lambda s: s not in qj.controllers.DEFAULT_GAINS))
def test_unknown_gains_are_refused_naming_them(name):
    with pytest.raises(ValueError, match="unknown gain"):
        qj.Gains.create(**{name: 1.0})


@given(name=st.sampled_from(list(qj.controllers.DEFAULT_GAINS)),
       bad=st.sampled_from([math.nan, math.inf, -5.0, "abc", [1.0, math.nan, 1.0]]))
def test_non_finite_negative_or_non_numeric_gains_are_refused_naming_the_gain(name, bad):
    with pytest.raises((ValueError, TypeError)) as err:
        qj.Gains.create(**{name: bad})
    assert name in str(err.value)


# --------------------------------------------------------------------------------- scene
@given(
    ground=st.booleans(), contacts=st.booleans(), eulerdamp=st.booleans(),
    room=st.one_of(st.none(), st.floats(0.1, 100.0)),
    room_center=st.tuples(st.floats(-50, 50), st.floats(-50, 50)),
    room_height=st.floats(0.1, 50.0), landing_height=st.floats(1e-3, 1.0),
    gravity=st.floats(0.0, 30.0), iterations=st.integers(1, 50),
    integrator=st.sampled_from(qj.scene.INTEGRATORS), solver=st.sampled_from(qj.scene.SOLVERS),
    cone=st.sampled_from(qj.scene.CONES),
)
def test_valid_scenes_construct(ground, contacts, eulerdamp, room, room_center, room_height, landing_height,
                                gravity, iterations, integrator, solver, cone):
    s = qj.Scene(ground=ground, vehicle_contacts=contacts, eulerdamp=eulerdamp, room=room,
                 room_center=room_center, room_height=room_height, landing_height=landing_height,
                 gravity=gravity, solver_iterations=iterations, ls_iterations=iterations,
                 integrator=integrator, solver=solver, cone=cone)
    assert s.room == room and s.gravity == gravity and s.solver_iterations == iterations


SCENE_DEFECTS = [
    ("ground", "yes"), ("ground", 1), ("vehicle_contacts", None), ("eulerdamp", "False"),
    ("room", -1.0), ("room", 0.0), ("room", math.nan), ("room", math.inf), ("room", "big"), ("room", True),
    ("room_height", math.nan), ("room_height", "tall"), ("room_height", 0.0), ("room_height", -2.0),
    ("room_center", (math.nan, 0.0)), ("room_center", (0.0, math.inf)), ("room_center", (1.0, 2.0, 3.0)),
    ("room_center", "middle"),
    ("landing_height", 0.0), ("landing_height", -0.1), ("landing_height", math.inf),
    ("gravity", math.nan), ("gravity", "9.81"), ("gravity", None),
    ("integrator", "euler"), ("integrator", "RK45"), ("solver", "PGS"), ("contact", "none"),
    ("jacobian", "full"), ("cone", "round"),
    ("solver_iterations", 0), ("solver_iterations", 2.5), ("solver_iterations", True),
    ("ls_iterations", -1),
]


@given(defect=st.sampled_from(SCENE_DEFECTS), room=st.one_of(st.none(), st.floats(1.0, 10.0)))
def test_invalid_scene_values_are_refused_naming_the_field(defect, room):
    field, bad = defect
    kw = {"room": room, field: bad}
    with pytest.raises((ValueError, TypeError)) as err:
        qj.Scene(**kw)
    msg = str(err.value)
    assert field in msg and "\n" not in msg, msg


# ---------------------------------------------------------------------------------- wind
vec3 = st.lists(st.floats(-20.0, 20.0), min_size=3, max_size=3)


@given(mean=st.one_of(st.floats(-20, 20), vec3), std=st.one_of(st.floats(0, 5), vec3.map(lambda v: np.abs(v))),
       tau=st.floats(1e-2, 100.0))
def test_valid_wind_constructs(mean, std, tau):
    w = Wind.create(mean=mean, gust_std=std, gust_time_constant=tau, key=jax.random.PRNGKey(0))
    np.testing.assert_allclose(np.asarray(w.mean), np.broadcast_to(mean, (3,)), rtol=1e-6, atol=1e-30)
    np.testing.assert_allclose(np.asarray(w.gust_std), np.broadcast_to(std, (3,)), rtol=1e-6, atol=1e-30)


WIND_DEFECTS = [
    ("mean", (math.nan, 0.0, 0.0)), ("mean", math.inf), ("mean", (1.0, 2.0)),
    ("gust_std", -0.5), ("gust_std", (0.1, -0.1, 0.1)), ("gust_std", math.nan), ("gust_std", (1.0, 1.0)),
    ("gust_time_constant", 0.0), ("gust_time_constant", -1.0), ("gust_time_constant", math.nan),
    ("gust_time_constant", (1.0, 2.0, 3.0)),
]


@given(defect=st.sampled_from(WIND_DEFECTS))
def test_invalid_wind_is_refused_naming_the_field(defect):
    field, bad = defect
    with pytest.raises((ValueError, TypeError)) as err:
        Wind.create(**{field: bad})
    assert field in str(err.value), str(err.value)


# ------------------------------------------------------------------------------- sensors
@given(steps=st.integers(1, 250), sensor=st.sampled_from(["imu", "gps", "barometer"]))
def test_sensor_rates_that_divide_the_physics_rate_are_accepted(steps, sensor):
    dt = 1.0 / 250.0
    suite = SensorSuite.create(imu=True, gps=True, barometer=True, magnetometer=False)
    part = getattr(suite, sensor)
    check_rates(suite.replace(**{sensor: part.replace(rate=250.0 / steps)}), dt)


@given(rate=st.one_of(st.floats(1e-3, 1e4).filter(
    lambda r: abs(250.0 / r - round(250.0 / r)) > 1e-3 * max(250.0 / r, 1.0) or r > 250.0 * 1.001),
    st.sampled_from([0.0, -10.0, math.nan, math.inf])),
       sensor=st.sampled_from(["imu", "gps", "barometer"]))
def test_sensor_rates_that_do_not_divide_it_are_refused_naming_the_sensor(rate, sensor):
    suite = SensorSuite.create(imu=True, gps=True, barometer=True, magnetometer=False)
    part = getattr(suite, sensor)
    with pytest.raises(ValueError, match=f"sensors: {sensor}.rate"):
        check_rates(suite.replace(**{sensor: part.replace(rate=rate)}), 1.0 / 250.0)


@given(sensor=st.sampled_from(["imu", "gps", "barometer", "magnetometer"]),
       bad=st.sampled_from(["yes", 1, 0.5, ImuParams]))
def test_sensor_suite_refuses_the_wrong_kind_naming_the_sensor(sensor, bad):
    if sensor == "imu" and bad is ImuParams:
        bad = qj.sensors.gps.GpsParams()  # the wrong kind of parameters
    kw = dict(imu=False, gps=False, barometer=False, magnetometer=False)
    kw[sensor] = bad
    with pytest.raises(TypeError, match=f"{sensor} must be True, False or a"):
        SensorSuite.create(**kw)


# ------------------------------------------------------------------- sweep distributions
@given(a=st.floats(-1e6, 1e6), b=st.floats(-1e6, 1e6))
def test_uniform_support_is_its_bounds(a, b):
    lo, hi = min(a, b), max(a, b)
    assert mc.Uniform(lo, hi).support == (lo, hi)
    if lo < hi:
        with pytest.raises(ValueError, match="low <= high"):
            mc.Uniform(hi, lo)


@given(dist=st.sampled_from(["Fixed.value", "Uniform.low", "Uniform.high", "Normal.mean", "Normal.std"]),
       bad=st.sampled_from([math.nan, math.inf, -math.inf, "x", None]))
def test_distributions_refuse_non_finite_parameters_naming_them(dist, bad):
    cls, field = dist.split(".")
    kw = {"Fixed": {"value": 0.0}, "Uniform": {"low": 0.0, "high": 1.0}, "Normal": {"mean": 0.0, "std": 1.0}}[cls]
    kw[field] = bad
    with pytest.raises((ValueError, TypeError), match=dist.replace(".", r"\.")):
        getattr(mc, cls)(**kw)
