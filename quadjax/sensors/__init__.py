"""What the vehicle measures: the sensor stage of the closed loop, and the samples backends get.

:class:`Sensors` is the typed pytree passed as the ``sensors`` argument of every backend's
``update``: one sample per sensor (``None`` for a sensor the world does not carry), each with a
``new`` flag (sampled this step, else the last sample held). Frames are quadjax's: body FLU, world
ENU, quaternions **[x, y, z, w]**; each sample has ``*_frd`` / ``*_ned`` views, and
:func:`quadjax.pegasus.sensor_data` gives Pegasus' dictionaries.

A world carries sensors when its :class:`quadjax.SimState` has a :class:`SensorsState`
(``sim.init(..., sensors=SensorSuite.create())``, ``batch.Worlds(sensors=...)``, or a Monte
Carlo sweep). The stage, :func:`step`, runs first in each physics step on the true state; its
noise is counter-based (:mod:`quadjax.noise`, one stream per sensor) from the world's key, so it
runs unchanged in the array loop, the fused loop and the Pallas kernel, and the draws are
reparametrised (gradients reach every noise parameter with the sequence held fixed).

Models (defaults are Pegasus' / PX4 SITL's, each with Pegasus' defects fixed; see the modules):
:mod:`~quadjax.sensors.imu` (250 Hz), :mod:`~quadjax.sensors.gps` (10 Hz),
:mod:`~quadjax.sensors.barometer` (250 Hz), :mod:`~quadjax.sensors.magnetometer` (250 Hz).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp

from quadjax import linalg, noise
from quadjax._pytree import dtype_of, pytree_dataclass, to_jax
from quadjax.constants import GRAVITY
from quadjax.sensors import barometer as _baro
from quadjax.sensors import gps as _gps
from quadjax.sensors import imu as _imu
from quadjax.sensors import magnetometer as _mag
from quadjax.sensors.barometer import BarometerParams, BarometerSample, BarometerState
from quadjax.sensors.base import due, hold, same_form
from quadjax.sensors.gps import GpsParams, GpsSample, GpsState, Origin
from quadjax.sensors.imu import ImuParams, ImuSample, ImuState
from quadjax.sensors.magnetometer import MagnetometerParams, MagnetometerSample, MagnetometerState

Array = jax.Array

__all__ = ["Sensors", "SensorSuite", "SensorsState", "init", "step", "ImuParams", "GpsParams",
           "BarometerParams", "MagnetometerParams", "Origin", "ImuSample", "GpsSample",
           "BarometerSample", "MagnetometerSample"]


@pytree_dataclass
class Sensors:
    """The measurements of one step: one sample per sensor, ``None`` where the world has none."""

    imu: ImuSample | None = None
    gps: GpsSample | None = None
    barometer: BarometerSample | None = None
    magnetometer: MagnetometerSample | None = None


@pytree_dataclass
class SensorSuite:
    """The sensors a world carries and their parameters (a pytree: vmap it over worlds, sweep it,
    differentiate through it). ``None`` leaves a sensor out. ``gravity`` (m/s^2) is the one the
    accelerometer subtracts (match the scene's)."""

    imu: ImuParams | None = None
    gps: GpsParams | None = None
    barometer: BarometerParams | None = None
    magnetometer: MagnetometerParams | None = None
    origin: Origin = dataclasses.field(default_factory=Origin)
    gravity: Array = GRAVITY

    @classmethod
    def create(cls, imu: bool | ImuParams = True, gps: bool | GpsParams = True,
               barometer: bool | BarometerParams = True, magnetometer: bool | MagnetometerParams = True,
               origin: Origin | None = None, date: float = _mag.DEFAULT_DATE, **kwargs) -> "SensorSuite":
        """A suite with Pegasus' defaults for each sensor that is ``True`` (or the given
        parameters); the magnetometer's field is tabulated from the WMM at ``origin`` and
        ``date`` (decimal year) on the host."""
        origin = Origin() if origin is None else origin

        def pick(flag, default, name, kind):
            if flag is True:
                return default()
            if flag is False or flag is None:
                return None
            if not isinstance(flag, kind):
                raise TypeError(f"SensorSuite.create: {name} must be True, False or a {kind.__name__}; "
                                f"got {type(flag).__name__}")
            return flag

        def mag():
            field, grad = _mag.field_table(origin, date)
            return MagnetometerParams(field=field, gradient=grad)

        return cls(imu=pick(imu, ImuParams, "imu", ImuParams), gps=pick(gps, GpsParams, "gps", GpsParams),
                   barometer=pick(barometer, BarometerParams, "barometer", BarometerParams),
                   magnetometer=pick(magnetometer, mag, "magnetometer", MagnetometerParams),
                   origin=origin, **kwargs)


@pytree_dataclass
class SensorsState:
    """The sensor stage's part of the carry: parameters, the world's noise key (two ``uint32``
    words) and step counter, each sensor's evolving state, and the last samples (held between
    samples)."""

    params: SensorSuite
    key: Array
    count: Array
    imu: ImuState | None
    gps: GpsState | None
    barometer: BarometerState | None
    magnetometer: MagnetometerState | None
    last: Sensors


def init(suite: SensorSuite, key: Array, truth, dtype=None) -> SensorsState:
    """The stage's initial state for ``suite`` (cast to ``dtype``, default the truth's), with the
    noise ``key`` (``jax.random.PRNGKey`` or typed key) and the samples of the initial state
    ``truth`` as the held "last" samples (flagged not new)."""
    if not isinstance(suite, SensorSuite):
        raise TypeError(f"sensors must be a quadjax.sensors.SensorSuite; got {type(suite).__name__}")
    dtype = dtype or dtype_of(truth.position)
    suite = to_jax(suite, dtype)  # floats in dtype, integers (fix_type) kept
    key = jnp.asarray(noise.raw_key(key)).astype(jnp.uint32)
    if jnp.shape(key) != (2,):
        raise ValueError(f"sensors key must be a PRNG key (two uint32 words); got shape {jnp.shape(key)}")
    s = SensorsState(
        params=suite, key=key, count=jnp.zeros((), jnp.int32),
        imu=None if suite.imu is None else _imu.init(suite.imu, key, dtype),
        gps=None if suite.gps is None else _gps.init(suite.gps, dtype),
        barometer=None if suite.barometer is None else _baro.init(suite.barometer, dtype),
        magnetometer=None if suite.magnetometer is None else _mag.init(suite.magnetometer, dtype),
        last=Sensors())
    dt = jnp.asarray(1.0, dtype)  # any dt: only the samples' shapes and values at the start matter
    first, _ = step(s, truth, dt)
    return s.replace(last=jax.tree_util.tree_map(lambda x: jnp.asarray(x), _not_new(linalg.join_tree(first))))


def _not_new(sensors: Sensors) -> Sensors:
    def off(sample):
        return None if sample is None else sample.replace(new=jnp.zeros((), bool))
    return Sensors(imu=off(sensors.imu), gps=off(sensors.gps), barometer=off(sensors.barometer),
                   magnetometer=off(sensors.magnetometer))


def step(s: SensorsState, truth, dt: Array) -> tuple[Sensors, SensorsState]:
    """The sensor stage: ``(samples, new state)`` from the true :class:`quadjax.State` at the start
    of a physics step. A sensor samples when its rate is due (:mod:`quadjax.sensors.base`), else
    its last sample is held with ``new`` False. Arrays or components, in the form of ``truth``."""
    p = s.params
    dtype = jnp.result_type(linalg.split(truth.position)[0])
    form = (lambda tree: same_form(truth.position, tree))
    out, new_state = {}, {}
    if p.imu is not None:
        new, sdt = due(s.count, p.imu.rate, dt)
        n = noise.normals(s.key, s.count, dtype, n=12, stream=_imu.STREAM)
        fields, st = _imu.measure(p.imu, s.imu, truth, p.gravity, sdt, n)
        out["imu"] = _sample(ImuSample, fields, new, s.last.imu, form)
        new_state["imu"] = hold(new, form(st), s.imu)
    if p.gps is not None:
        new, sdt = due(s.count, p.gps.rate, dt)
        n = noise.normals(s.key, s.count, dtype, n=9, stream=_gps.STREAM)
        fields, st = _gps.measure(p.gps, p.origin, s.gps, truth, sdt, n)
        out["gps"] = _sample(GpsSample, fields, new, s.last.gps, form)
        new_state["gps"] = hold(new, form(st), s.gps)
    if p.barometer is not None:
        new, sdt = due(s.count, p.barometer.rate, dt)
        n = noise.normals(s.key, s.count, dtype, n=2, stream=_baro.STREAM)
        fields, st = _baro.measure(p.barometer, p.origin, s.barometer, truth, sdt, n)
        out["barometer"] = _sample(BarometerSample, fields, new, s.last.barometer, form)
        new_state["barometer"] = hold(new, st, s.barometer)
    if p.magnetometer is not None:
        new, sdt = due(s.count, p.magnetometer.rate, dt)
        n = noise.normals(s.key, s.count, dtype, n=6, stream=_mag.STREAM)
        fields, st = _mag.measure(p.magnetometer, s.magnetometer, truth, sdt, n)
        out["magnetometer"] = _sample(MagnetometerSample, fields, new, s.last.magnetometer, form)
        new_state["magnetometer"] = hold(new, form(st), s.magnetometer)
    samples = Sensors(**out)
    return samples, s.replace(count=s.count + 1, last=samples, **new_state)


def _sample(cls, fields: dict, new: Array, last: Any, form):
    fresh = form(cls(new=new, **fields))
    if last is None:  # the first call (init): nothing to hold yet
        return fresh
    return hold(new, fresh, last).replace(new=new)
