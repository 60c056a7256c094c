"""The barometer: the ISA troposphere, Gaussian noise and an accumulated drift.

International Standard Atmosphere below 11 km (sea level 288.15 K and 101,325 Pa, lapse rate
0.0065 K/m, exponent ``g M / (R L) = 5.2561``)::

    T(h) = 288.15 - 0.0065 h,      P(h) = 101325 (T(h) / 288.15)^5.2561

with ``h`` the altitude above mean sea level, ``origin.altitude + z``. The measured pressure is
``P(h) + sigma n + d`` where the drift ``d`` accumulates: ``d' = d + drift_rate dt_s +
drift_random_walk sqrt(dt_s) n'``. ``pressure_altitude`` inverts the ISA exactly at the measured
pressure. Pegasus' defects, fixed here and checked in ``tests/test_sensors.py``: it feeds normal
samples into a Box–Muller transform that expects uniform ones (PX4-SITL_gazebo-classic's issue
817), and it adds the drift *rate* to the pressure instead of the accumulated drift.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from quadjax import linalg
from quadjax._pytree import pytree_dataclass, static_field

Array = jax.Array

STREAM = 4

SEA_LEVEL_TEMPERATURE = 288.15  # K
SEA_LEVEL_PRESSURE = 101325.0  # Pa
LAPSE_RATE = 0.0065  # K/m
EXPONENT = 5.2561  # g M / (R L)


def isa_temperature(h):
    """ISA temperature (K) at altitude ``h`` (m AMSL, troposphere)."""
    return SEA_LEVEL_TEMPERATURE - LAPSE_RATE * h


def isa_pressure(h):
    """ISA pressure (Pa) at altitude ``h`` (m AMSL, troposphere)."""
    return SEA_LEVEL_PRESSURE * (isa_temperature(h) / SEA_LEVEL_TEMPERATURE) ** EXPONENT


def pressure_altitude(p):
    """ISA altitude (m AMSL) of pressure ``p`` (Pa): the inverse of :func:`isa_pressure`."""
    return (SEA_LEVEL_TEMPERATURE / LAPSE_RATE) * (1.0 - (p / SEA_LEVEL_PRESSURE) ** (1.0 / EXPONENT))


@pytree_dataclass
class BarometerParams:
    """Noise standard deviation (Pa; PX4 SITL's 1 Pa), drift rate (Pa/s) and drift random walk
    (Pa/sqrt(s)), both 0 as in Pegasus; ``rate`` in Hz."""

    noise_std: Array = 1.0
    drift_rate: Array = 0.0
    drift_random_walk: Array = 0.0
    rate: float = static_field(default=250.0)


@pytree_dataclass
class BarometerState:
    """The accumulated drift, Pa."""

    drift: Array


@pytree_dataclass
class BarometerSample:
    """``pressure`` (Pa; Pegasus' ``absolute_pressure`` is in hPa), ``pressure_altitude`` (m AMSL),
    ``temperature`` (degrees C), ``new``."""

    pressure: Array
    pressure_altitude: Array
    temperature: Array
    new: Array


def init(params: BarometerParams, dtype) -> BarometerState:
    return BarometerState(drift=jnp.zeros((), dtype))


def measure(params: BarometerParams, origin, state: BarometerState, truth, sample_dt: Array, n: tuple):
    """``(sample fields, new BarometerState)`` from the true state and 2 unit normals ``n``."""
    h = origin.altitude + linalg.split(truth.position)[2]
    drift = state.drift + params.drift_rate * sample_dt + params.drift_random_walk * jnp.sqrt(sample_dt) * n[1]
    p = isa_pressure(h) + params.noise_std * n[0] + drift
    fields = dict(pressure=p, pressure_altitude=pressure_altitude(p), temperature=isa_temperature(h) - 273.15)
    return fields, state.replace(drift=drift)
