"""Monte Carlo sweeps: sample worlds, fly them in chunks, flag and summarise every world.

    sweep = Sweep(mass=Uniform(0.8, 1.2), inertia=Uniform(0.9, 1.1), drag=Uniform(0.5, 1.5),
                  thrust_coefficient=Normal(1.0, 0.03), rotor_time_constant=Uniform(0.0, 0.03),
                  position=Normal(0.0, 0.2), tilt=Normal(0.0, 0.1),
                  wind_speed=Uniform(0.0, 3.0), gust_std=0.5)
    worlds = sample(jax.random.PRNGKey(0), 10_000, IRIS, start_state, sweep)
    result = run(engine, model, backends, worlds, num_steps=2500, chunk_size=2048,
                 record_every=25, record_paths=200)
    result.summary["success_rate"], result.summary["rms_position_error"]["p95"]
    result.save("results/monte_carlo.npz"); plot(result, "results/monte_carlo.png")

What is sampled (:class:`Sweep`)
--------------------------------
Vehicle parameters are *scale factors* of the nominal vehicle (``mass=Uniform(0.8, 1.2)`` is
+-20 %), except ``rotor_time_constant``, in seconds. The initial position, velocity and angular
velocity are offsets from the start state, the attitude is the start attitude turned by a sampled
roll, pitch (``tilt``, each drawn independently) and ``yaw``. The wind is a constant mean
(``wind_speed`` in a horizontal direction ``wind_direction``, plus ``wind_vertical``) and a
Gauss-Markov gust process (:mod:`quadjax.wind`: ``gust_std`` and ``gust_time_constant``) or
Dryden turbulence (``dryden_w20`` and ``dryden_altitude``), with its own PRNG key per world.
The aerodynamic coefficients of a vehicle that has them (``vehicle.aero``) are scaled by
``parasitic_drag``, ``rotor_drag``, ``induced_drag``, ``flapping`` and ``translational_lift``.
Every field takes a number (fixed), a :class:`Fixed`, :class:`Uniform` or :class:`Normal`
(optionally truncated); the three-axis fields (``inertia``, ``drag``, ``parasitic_drag``,
``position``, ``velocity``, ``angular_velocity``, ``gust_std``) also take a sequence of three.

Rotor failures (:mod:`quadjax.faults`): with probability ``failure_probability`` a world loses
rotor ``failed_rotor`` (None: one drawn uniformly from the vehicle's rotors) at ``failure_time``
s, its efficiency then ``failure_efficiency`` (0: out), reported to the controller's telemetry
``detection_delay`` s later; ``Worlds.faults`` carries each world's schedule (the others never
fail), the result says which rotor failed and when (``parameters["failed_rotor"]``,
``["failure_time"]``) and when the fault took effect (``outcome["fault_step"]``).

Every field has its own columns of one uniform block drawn from ``key`` (mapped through the
distribution's inverse CDF), so changing one field's distribution does not change the samples of
the others, and sampling compiles in well under a second. The controller's own model is the backend's business:
``NonlinearController(model=IRIS)`` keeps a nominal controller while the vehicle varies (without
it the controller would know every sampled vehicle exactly).

Per-world outcome (:func:`run`)
-------------------------------
Accumulated at every physics step inside the compiled ``lax.scan`` (no per-step storage):

* ``rms_position_error``, ``max_position_error``, ``final_position_error`` (m, of the first backend
  that records statistics), ``min_altitude`` (m), ``saturation_fraction`` (fraction of steps with
  a rotor commanded at its maximum speed);
* ``diverged``: a non-finite state, rotor command or backend state (a NaN gain included)
  appeared; the loop froze the world there (:mod:`quadjax.health`). Its error metrics are set to
  NaN and it is left out of every error statistic: counted, never averaged in;
* ``out_of_bounds``: the world left the :class:`quadjax.health.Bounds` (speed, tilt, altitude,
  distance from the reference; ``<bound>_step`` says when first). Left out of every statistic
  like a diverged world;
* ``hit_ground``: after having been airborne (``airborne_clearance`` above the standing height
  ``Scene.landing_height``), the body came down to within ``ground_margin`` of the standing height
  while the reference was still in the air (so a planned landing is not a crash, and neither is a
  take-off that has not left yet);
* ``saturated``: ``saturation_fraction > saturation_threshold``;
* ``invalid``: the sampled world is not physical (mass, inertia, thrust coefficient or gust time
  constant not positive, inertia violating the triangle inequality, negative drag, rotor lag or
  gust std, a non-finite value) or it starts underground (below the standing height by more than
  1 mm, scenes with ground), its full thrust is more than :data:`MAX_THRUST_TO_WEIGHT` times its
  weight, or its start is already non-finite or out of bounds at the first step (``start``). Such
  worlds are flown anyway, flagged, and left out of the error statistics and of the success
  rate's denominator; :meth:`MonteCarloResult.reasons` names each one's reasons;
* ``success``: valid, not diverged, did not hit the ground, RMS error below ``success_threshold``
  (and max error below ``max_error_threshold`` if given).

Positions for spaghetti plots are recorded every ``record_every`` steps for the first
``record_paths`` worlds only (a (record_paths, num_steps // record_every, 3) array); the rest of each
chunk's recording is dropped on the host. Recording costs ``chunk_size * T / record_every * 3``
floats of device memory per chunk.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
from typing import Any, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from quadjax import batch, health, metrics, rotations
from quadjax.batch import Worlds
from quadjax._pytree import to_jax
from quadjax.compile_options import FAST_CPU_COMPILE
from quadjax.constants import GRAVITY
from quadjax.controllers import Backend
from quadjax.engines import Engine
from quadjax.state import State
from quadjax.vehicle import Vehicle
from quadjax import wind as wind_mod
from quadjax.wind import MAX_ALTITUDE, Wind

Array = jax.Array

#: Percentiles reported by :func:`summarize` for every metric.
PERCENTILES = (1, 5, 25, 50, 75, 95, 99)

#: Per-world metrics summarised with percentiles (over evaluated worlds).
METRICS = ("rms_position_error", "max_position_error", "final_position_error", "min_altitude",
           "saturation_fraction")

#: Per-world boolean flags.
FLAGS = ("diverged", "out_of_bounds", "hit_ground", "saturated", "invalid", "success")

#: A world whose full thrust exceeds this many times its weight is ``invalid`` (``thrust_to_weight``):
#: no multirotor comes near (racing quadrotors reach about 10-20), a sampled mass near zero does.
MAX_THRUST_TO_WEIGHT = 100.0

#: The bounds of :class:`quadjax.health.Bounds` a world can leave (``<name>_step`` in the outcome).
BOUND_EVENTS = ("speed", "tilt", "altitude", "distance")


# ---------------------------------------------------------------------------- distributions
def _finite_number(name: str, x: Any) -> float:
    try:
        v = float(x)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a number; got {x!r}") from None
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite; got {v}")
    return v


@dataclasses.dataclass(frozen=True)
class Fixed:
    """Always ``value``."""

    value: float = 0.0

    def __post_init__(self):
        object.__setattr__(self, "value", _finite_number("Fixed.value", self.value))

    @property
    def support(self) -> tuple[float, float]:
        return (self.value, self.value)

    def transform(self, u: Array) -> Array:
        return jnp.full_like(u, self.value)

    def sample(self, key: Array, shape: tuple, dtype=None) -> Array:
        return self.transform(_uniform01(key, shape, dtype))


@dataclasses.dataclass(frozen=True)
class Uniform:
    """Uniform on ``[low, high]``."""

    low: float
    high: float

    def __post_init__(self):
        object.__setattr__(self, "low", _finite_number("Uniform.low", self.low))
        object.__setattr__(self, "high", _finite_number("Uniform.high", self.high))
        if not self.high >= self.low:
            raise ValueError(f"Uniform needs low <= high; got [{self.low}, {self.high}]")

    @property
    def support(self) -> tuple[float, float]:
        return (self.low, self.high)

    def transform(self, u: Array) -> Array:
        return jnp.clip(self.low + (self.high - self.low) * u, self.low, self.high)

    def sample(self, key: Array, shape: tuple, dtype=None) -> Array:
        return self.transform(_uniform01(key, shape, dtype))


@dataclasses.dataclass(frozen=True)
class Normal:
    """Normal with ``mean`` and standard deviation ``std``, truncated to ``[low, high]`` if given.

    Truncation resamples (``jax.random.truncated_normal``), it does not clip: no probability mass
    piles up at the bounds. Use it for quantities that must stay positive, e.g.
    ``Normal(1.0, 0.2, low=0.5)`` for a mass scale.
    """

    mean: float = 0.0
    std: float = 1.0
    low: float | None = None
    high: float | None = None

    def __post_init__(self):
        object.__setattr__(self, "mean", _finite_number("Normal.mean", self.mean))
        object.__setattr__(self, "std", _finite_number("Normal.std", self.std))
        if self.std < 0:
            raise ValueError(f"Normal needs std >= 0; got {self.std}")
        for name in ("low", "high"):
            v = getattr(self, name)
            if v is not None:
                object.__setattr__(self, name, float(v))
                if math.isnan(float(v)):
                    raise ValueError(f"Normal.{name} is NaN")
        lo = -math.inf if self.low is None else self.low
        hi = math.inf if self.high is None else self.high
        if not lo < hi:
            raise ValueError(f"Normal needs low < high; got [{self.low}, {self.high}]")
        if self.std == 0 and not lo <= self.mean <= hi:
            raise ValueError(f"Normal with std 0 has its mean {self.mean} outside [{self.low}, {self.high}]")

    @property
    def truncated(self) -> bool:
        return self.low is not None or self.high is not None

    @property
    def support(self) -> tuple[float, float]:
        if self.std == 0:
            return (self.mean, self.mean)
        return (-math.inf if self.low is None else self.low, math.inf if self.high is None else self.high)

    def transform(self, u: Array) -> Array:
        if self.std == 0:
            return jnp.full_like(u, self.mean)
        if not self.truncated:
            return self.mean + self.std * jax.scipy.special.ndtri(u)
        def cdf(x: float) -> float:  # standard normal CDF of a Python float (not traced)
            return 0.5 * math.erfc(-x / math.sqrt(2.0))

        a = 0.0 if self.low is None else cdf((self.low - self.mean) / self.std)
        b = 1.0 if self.high is None else cdf((self.high - self.mean) / self.std)
        if not b > a:
            raise ValueError(f"{self}: the truncation interval has no probability mass in float precision")
        x = self.mean + self.std * jax.scipy.special.ndtri(a + (b - a) * u)
        # float rounding must not step outside the bounds
        return jnp.clip(x, -jnp.inf if self.low is None else self.low, jnp.inf if self.high is None else self.high)

    def sample(self, key: Array, shape: tuple, dtype=None) -> Array:
        return self.transform(_uniform01(key, shape, dtype))


def _uniform01(key: Array, shape: tuple, dtype=None) -> Array:
    """Uniform on the open interval (0, 1) (finite inverse-CDF transforms)."""
    dtype = dtype or jnp.result_type(float)
    tiny = jnp.finfo(dtype).eps
    return jax.random.uniform(key, shape, dtype, minval=tiny, maxval=1.0 - tiny)


DISTRIBUTIONS = (Fixed, Uniform, Normal)


def _dist(name: str, x: Any) -> Any:
    if isinstance(x, DISTRIBUTIONS):
        return x
    if isinstance(x, (bool, np.bool_)):
        raise TypeError(f"sweep field {name!r}: expected a number or a Fixed/Uniform/Normal distribution; got {x!r}")
    if isinstance(x, (int, float, np.integer, np.floating)):
        return Fixed(float(x))
    raise TypeError(f"sweep field {name!r}: expected a number or a Fixed/Uniform/Normal distribution; got {x!r}")


# Sweep fields: (unit, axes, lower bound of the physical values, strict bound). Axes: 1 = a scalar
# per world; "shared" = 3 axes, one draw shared by all three unless a sequence of 3 is given;
# "iid" = 3 axes drawn independently from the one distribution (or one distribution per axis).
_FIELDS: dict[str, tuple[str, Any, float | None, bool]] = {
    "mass": ("scale", 1, 0.0, True),
    "inertia": ("scale", "shared", 0.0, True),
    "thrust_coefficient": ("scale", 1, 0.0, True),
    "drag": ("scale", "shared", 0.0, False),
    "rotor_time_constant": ("s", 1, 0.0, False),
    "position": ("m", "iid", None, False),
    "velocity": ("m/s", "iid", None, False),
    "angular_velocity": ("rad/s", "iid", None, False),
    "tilt": ("rad", 1, None, False),
    "yaw": ("rad", 1, None, False),
    "wind_speed": ("m/s", 1, None, False),
    "wind_direction": ("rad", 1, None, False),
    "wind_vertical": ("m/s", 1, None, False),
    "gust_std": ("m/s", "shared", 0.0, False),
    "gust_time_constant": ("s", 1, 0.0, True),
    "dryden_w20": ("m/s", 1, 0.0, False),
    "dryden_altitude": ("m", 1, 0.0, False),
    "imu_noise": ("scale", 1, 0.0, False),
    "gps_noise": ("scale", 1, 0.0, False),
    "barometer_noise": ("scale", 1, 0.0, False),
    "magnetometer_noise": ("scale", 1, 0.0, False),
    "failure_time": ("s", 1, 0.0, False),
    "failure_efficiency": ("", 1, 0.0, False),
    "detection_delay": ("s", 1, 0.0, False),
    "parasitic_drag": ("scale", "shared", 0.0, False),
    "rotor_drag": ("scale", 1, 0.0, False),
    "induced_drag": ("scale", 1, 0.0, False),
    "flapping": ("scale", 1, 0.0, False),
    "translational_lift": ("scale", 1, 0.0, False),
}

#: The rotor-failure fields (drawn from their own uniform block, like the sensor-noise scales).
_FAULT_FIELDS = ("failure_time", "failure_efficiency", "detection_delay")
#: Sweep fields that are not distributions: the failure probability and the failed rotor.
_PLAIN_FIELDS = ("failure_probability", "failed_rotor")
#: The Dryden turbulence's sweep fields: drawn from a block of their own, so adding them left every
#: other field's draws as they were.
_DRYDEN_FIELDS = ("dryden_w20", "dryden_altitude")

#: The aerodynamic sweep fields: scale factors of the nominal vehicle's
#: :class:`quadjax.aerodynamics.Aerodynamics` coefficients of the same names, drawn from a block of
#: their own (adding them left every other field's draws as they were).
_AERO_FIELDS = ("parasitic_drag", "rotor_drag", "induced_drag", "flapping", "translational_lift")

#: The noise parameters each sensor-noise sweep field scales.
_NOISE_FIELDS = {
    "imu": ("imu_noise", ("gyro_noise_density", "gyro_random_walk", "gyro_turn_on_bias", "accel_noise_density",
                          "accel_random_walk", "accel_turn_on_bias")),
    "gps": ("gps_noise", ("xy_noise_density", "z_noise_density", "xy_random_walk", "z_random_walk",
                          "vxy_noise_density", "vz_noise_density")),
    "barometer": ("barometer_noise", ("noise_std", "drift_random_walk")),
    "magnetometer": ("magnetometer_noise", ("noise_density", "random_walk")),
}


def _fixed_at(d, value: float) -> bool:
    """A distribution (or a tuple of them) fixed at ``value``."""
    ds = d if isinstance(d, tuple) else (d,)
    return all(isinstance(x, Fixed) and x.value == value for x in ds)


def _zero(d) -> bool:
    """A distribution (or a tuple of them) fixed at zero."""
    return _fixed_at(d, 0.0)


@dataclasses.dataclass(frozen=True)
class Sweep:
    """What varies between worlds. Numbers are fixed values; vehicle entries are scale factors.

    Attributes
    ----------
    mass, thrust_coefficient: scale factors of the nominal mass / every rotor's ``k_T``.
    inertia, drag: scale factors of the nominal diagonal inertia / drag coefficients; one
        distribution scales all three axes together (the inertia stays physical), a sequence of
        three scales each axis independently.
    rotor_time_constant: first-order rotor lag, s (absolute; the nominal Iris has none).
    position: offset added to the start position, m, per axis.
    velocity, angular_velocity: added to the start's world velocity (m/s) and body rates (rad/s).
    tilt: initial roll and pitch, rad, each drawn independently; yaw: initial yaw, rad.
    wind_speed: mean horizontal wind speed, m/s, blowing towards ``wind_direction`` (rad from ENU
        x, default uniform over the circle); wind_vertical: mean vertical wind, m/s.
    gust_std: stationary standard deviation of the gust per axis, m/s;
    gust_time_constant: its correlation time, s.
    dryden_w20: Dryden turbulence instead of the Gauss-Markov gust (:meth:`quadjax.wind.Wind.dryden`):
        the wind speed at 20 ft, m/s, of MIL-F-8785C's low-altitude model (light, moderate and
        severe turbulence are 7.7, 15.4 and 23.2 m/s); 0 (the default) for no Dryden turbulence.
        Not with ``gust_std``. The airspeed of the spectra is ``max(|mean wind|, 1 m/s)`` and the
        ``u`` axis the mean wind's direction, per world.
    dryden_altitude: the altitude of the Dryden model, m above ground (fixed per world; values
        outside 3.05-304.8 m are taken at the nearer end).
    imu_noise, gps_noise, barometer_noise, magnetometer_noise: scale factors of each sensor's
        noise (white-noise densities, bias random walks, turn-on biases) about the suite given to
        :func:`sample` (``sensors=``; ignored without one). Each world also gets its own noise seed.
    failure_probability: the probability (a number in [0, 1]) that a world has a rotor failure;
        0 (default): no fault stage in any world (``Worlds.faults`` None).
    failed_rotor: which rotor fails (0-based), or None (default) for one drawn uniformly.
    failure_time: when, s (default 2 s); failure_efficiency: the failed rotor's efficiency after
        it, in [0, 1] (default 0: out); detection_delay: s from the failure until the ESC
        telemetry reports it (default 0; :func:`quadjax.faults.telemetry`).
    parasitic_drag, rotor_drag, induced_drag, flapping, translational_lift: scale factors of the
        nominal vehicle's aerodynamic coefficients of those names (:class:`quadjax.aerodynamics.Aerodynamics`:
        ``c_D``, ``k_d``, ``k_z``, ``k_flap``, ``k_h``; the vehicle must have ``aero`` unless they are
        fixed at 1); ``parasitic_drag`` as ``drag``: one distribution for the three axes or three.

    Distributions whose support is certainly unphysical (a Fixed or Uniform mass scale <= 0, a
    negative drag scale, rotor lag or gust std, a gust time constant <= 0) are rejected here;
    unbounded ones (a Normal) may still produce such samples: those worlds are flagged ``invalid``.
    """

    mass: Any = 1.0
    inertia: Any = 1.0
    thrust_coefficient: Any = 1.0
    drag: Any = 1.0
    rotor_time_constant: Any = 0.0
    position: Any = 0.0
    velocity: Any = 0.0
    angular_velocity: Any = 0.0
    tilt: Any = 0.0
    yaw: Any = 0.0
    wind_speed: Any = 0.0
    wind_direction: Any = Uniform(0.0, 2.0 * math.pi)
    wind_vertical: Any = 0.0
    gust_std: Any = 0.0
    gust_time_constant: Any = 2.0
    dryden_w20: Any = 0.0
    dryden_altitude: Any = 10.0
    imu_noise: Any = 1.0
    gps_noise: Any = 1.0
    barometer_noise: Any = 1.0
    magnetometer_noise: Any = 1.0
    failure_time: Any = 2.0
    failure_efficiency: Any = 0.0
    detection_delay: Any = 0.0
    parasitic_drag: Any = 1.0
    rotor_drag: Any = 1.0
    induced_drag: Any = 1.0
    flapping: Any = 1.0
    translational_lift: Any = 1.0
    failure_probability: float = 0.0
    failed_rotor: int | None = None

    def __post_init__(self):
        p = self.failure_probability
        if isinstance(p, (bool, np.bool_)) or not isinstance(p, (int, float, np.integer, np.floating)) or not 0 <= p <= 1:
            raise ValueError(f"sweep field 'failure_probability' must be a number in [0, 1]; got {p!r}")
        object.__setattr__(self, "failure_probability", float(p))
        r = self.failed_rotor
        if r is not None and (isinstance(r, (bool, np.bool_)) or not isinstance(r, (int, np.integer)) or r < 0):
            raise ValueError(f"sweep field 'failed_rotor' must be a rotor index >= 0 or None (drawn); got {r!r}")
        for name, (_, axes, bound, strict) in _FIELDS.items():
            value = getattr(self, name)
            if isinstance(value, (list, tuple)):
                if axes == 1 or len(value) != 3:
                    raise ValueError(
                        f"sweep field {name!r} takes one distribution" + (" or a sequence of 3" if axes != 1 else "")
                        + f"; got a sequence of {len(value)}")
                value = tuple(_dist(f"{name}[{i}]", v) for i, v in enumerate(value))
                dists = value
            else:
                value = _dist(name, value)
                dists = (value,)
            object.__setattr__(self, name, value)
            if bound is None:
                continue
            for d in dists:
                lo, hi = d.support
                bad = (lo <= bound) if strict else (lo < bound)
                # only refuse what is certain: a bounded support that reaches the unphysical side
                if bad and (not isinstance(d, Normal) or d.low is not None or d.std == 0):
                    rel = ">" if strict else ">="
                    raise ValueError(
                        f"sweep field {name!r} must stay {rel} {bound}; {d} reaches {lo}"
                        + (" (use Normal(..., low=...) to truncate)" if isinstance(d, Normal) else ""))
        lo, hi = self.failure_efficiency.support
        if hi > 1.0 and (not isinstance(self.failure_efficiency, Normal) or self.failure_efficiency.high is not None
                         or self.failure_efficiency.std == 0):
            raise ValueError(f"sweep field 'failure_efficiency' must stay <= 1 (an efficiency); "
                             f"{self.failure_efficiency} reaches {hi}")
        if self.has_dryden and not _zero(self.gust_std):
            raise ValueError("sweep fields 'gust_std' and 'dryden_w20' are two gust models; set one of them")
        d = self.dryden_altitude
        hi = d.support[1]
        if hi > MAX_ALTITUDE and (not isinstance(d, Normal) or d.high is not None or d.std == 0):
            raise ValueError(f"sweep field 'dryden_altitude' must stay <= {MAX_ALTITUDE} m (1000 ft: the Dryden "
                             f"low-altitude model's range); {d} reaches {hi}")

    @classmethod
    def from_dict(cls, fields: Mapping[str, Any]) -> "Sweep":
        """A sweep from a mapping, with a clear error for an unknown field name."""
        unknown = sorted(set(fields) - set(_FIELDS) - set(_PLAIN_FIELDS))
        if unknown:
            raise ValueError(f"unknown sweep field(s) {unknown}; known fields: {sorted(set(_FIELDS) | set(_PLAIN_FIELDS))}")
        return cls(**dict(fields))

    def replace(self, **changes: Any) -> "Sweep":
        unknown = sorted(set(changes) - set(_FIELDS) - set(_PLAIN_FIELDS))
        if unknown:
            raise ValueError(f"unknown sweep field(s) {unknown}; known fields: {sorted(set(_FIELDS) | set(_PLAIN_FIELDS))}")
        return dataclasses.replace(self, **changes)

    @property
    def has_faults(self) -> bool:
        """Whether some world may have a rotor failure (``failure_probability > 0``)."""
        return self.failure_probability > 0

    @property
    def has_wind(self) -> bool:
        """False when the mean wind, the gust and the Dryden turbulence are all fixed at zero (no
        wind process at all)."""
        return not (_zero(self.wind_speed) and _zero(self.wind_vertical) and _zero(self.gust_std)
                    and not self.has_dryden)

    @property
    def has_aero(self) -> bool:
        """True when some aerodynamic coefficient varies (a field of :data:`_AERO_FIELDS` not fixed at 1)."""
        return any(not _fixed_at(getattr(self, f), 1.0) for f in _AERO_FIELDS)

    @property
    def has_dryden(self) -> bool:
        """True when the worlds fly in Dryden turbulence (``dryden_w20`` not fixed at zero)."""
        return not _zero(self.dryden_w20)

    def describe(self) -> dict[str, str]:
        """Field -> readable distribution (for tables and saved files)."""
        return {name: repr(getattr(self, name)) for name in (*_FIELDS, *_PLAIN_FIELDS)}


def sample(key: Array, n: int, vehicle: Vehicle, start: State, sweep: Sweep, sensors: Any = None,
           stratified: bool = False) -> Worlds:
    """``n`` worlds drawn from ``sweep`` around ``vehicle`` and the ``start`` state.

    ``stratified=True`` draws a Latin hypercube instead of independent samples: for every sampled
    quantity (each axis of a per-axis one) the ``n`` worlds fall one in each of the ``n``
    equal-probability strata of its distribution (uniform within the stratum, strata paired at
    random across quantities), so that even a few samples cover each range, its ends included.
    Each world's marginal distribution is the sweep's; the worlds are no longer independent.
    The default (False) draws exactly what it did before the option existed.

    ``sensors`` (a :class:`quadjax.sensors.SensorSuite`): every world carries it, its noise scaled
    by the sweep's ``*_noise`` fields, with its own noise key (``Worlds.sensor_key``).
    Pure; compiled once per (``n``, ``sweep``) (one compiled call instead of dozens of eager ops,
    which would cost seconds of per-op compilation).
    """
    if not isinstance(n, (int, np.integer)) or isinstance(n, bool) or n < 1:
        raise ValueError(f"n must be a positive integer; got {n!r}")
    if not isinstance(sweep, Sweep):
        raise TypeError(f"sweep must be a quadjax.montecarlo.Sweep; got {type(sweep).__name__}")
    vehicle = to_jax(vehicle)
    start = to_jax(start)
    if sensors is not None:
        from quadjax.sensors import SensorSuite

        if not isinstance(sensors, SensorSuite):
            raise TypeError(f"sensors must be a quadjax.sensors.SensorSuite; got {type(sensors).__name__}")
        sensors = to_jax(sensors, jnp.asarray(vehicle.mass).dtype)
    fn = _sample_cpu if jax.default_backend() == "cpu" else _sample_jit
    return fn(key, int(n), vehicle, start, sweep, sensors, bool(stratified))


def _latin_hypercube(key: Array, u: Array) -> Array:
    """Map iid uniforms ``u`` (n, k) to a Latin hypercube: column j becomes
    ``(perm_j + u[:, j]) / n`` with an independent random permutation per column."""
    n, k = u.shape
    perms = jax.vmap(lambda kk: jax.random.permutation(kk, n))(jax.random.split(key, k)).T  # (n, k)
    v = (perms.astype(u.dtype) + u) / n
    tiny = jnp.finfo(u.dtype).eps
    return jnp.clip(v, tiny, 1.0 - tiny)


def _sample(key: Array, n: int, vehicle: Vehicle, start: State, sweep: Sweep, sensors: Any = None,
            stratified: bool = False) -> Worlds:
    nominal = jax.tree_util.tree_map(jnp.asarray, vehicle)
    dtype = jnp.asarray(nominal.mass).dtype
    noise_names = [f for f, _ in _NOISE_FIELDS.values()]
    # the sensor-noise scales, the failure fields and the Dryden fields draw apart (below): adding
    # them left every other field's draws as they were
    names = [f for f in _FIELDS if f not in noise_names and f not in _FAULT_FIELDS and f not in _DRYDEN_FIELDS
             and f not in _AERO_FIELDS]
    if sweep.has_aero and nominal.aero is None:
        varied = [f for f in _AERO_FIELDS if not _fixed_at(getattr(sweep, f), 1.0)]
        raise ValueError(f"sweep fields {varied} scale the vehicle's aerodynamic coefficients, but the vehicle has "
                         "none (vehicle.aero is None; e.g. qj.IRIS.replace(aero=qj.aerodynamics.IRIS_AERODYNAMICS))")

    # One uniform block for every field (3 columns each, in _FIELDS order, plus 4 for the second
    # tilt angle and the initial gust), each column mapped through its distribution's inverse
    # CDF: one PRNG kernel instead of one per field keeps the compile well under a second.
    cols = 3 * len(names)
    u = _uniform01(key, (n, cols + 4), dtype)
    if stratified:
        u = _latin_hypercube(jax.random.fold_in(key, 5), u)
    u_noise = _uniform01(jax.random.fold_in(key, 3), (n, len(noise_names)), dtype)  # unused without sensors
    # the Dryden fields and the five unit normals of the filters' stationary start
    u_dryden = _uniform01(jax.random.fold_in(key, 6), (n, len(_DRYDEN_FIELDS) + 5), dtype) if sweep.has_dryden else None
    if stratified and u_dryden is not None:
        u_dryden = _latin_hypercube(jax.random.fold_in(key, 7), u_dryden)
    # the aerodynamic scales: 3 columns for the parasitic drag's axes, one for each other
    u_aero = _uniform01(jax.random.fold_in(key, 8), (n, len(_AERO_FIELDS) + 2), dtype) if sweep.has_aero else None
    if stratified and u_aero is not None:
        u_aero = _latin_hypercube(jax.random.fold_in(key, 9), u_aero)

    def draw(name: str) -> Array:
        """(n,) for scalar fields, (n, 3) for three-axis fields."""
        axes = _FIELDS[name][1]
        d = getattr(sweep, name)
        if name in noise_names:  # their own block: adding them left every other draw as it was
            return d.transform(u_noise[:, noise_names.index(name)])
        if name in _DRYDEN_FIELDS:  # likewise
            return d.transform(u_dryden[:, _DRYDEN_FIELDS.index(name)])
        if name in _AERO_FIELDS:  # likewise; parasitic_drag (3 axes) in columns 0-2
            if name != "parasitic_drag":
                return d.transform(u_aero[:, 2 + _AERO_FIELDS.index(name)])
            if isinstance(d, tuple):
                return jnp.stack([di.transform(u_aero[:, i]) for i, di in enumerate(d)], axis=-1)
            return jnp.broadcast_to(d.transform(u_aero[:, 0])[:, None], (n, 3))
        c = 3 * names.index(name)
        if isinstance(d, tuple):
            return jnp.stack([di.transform(u[:, c + i]) for i, di in enumerate(d)], axis=-1)
        if axes == "iid":
            return d.transform(u[:, c:c + 3])
        x = d.transform(u[:, c])
        return jnp.broadcast_to(x[:, None], (n, 3)) if axes == "shared" else x

    mass = nominal.mass * draw("mass")
    inertia = nominal.inertia * draw("inertia")
    k_t = nominal.thrust_coefficient * draw("thrust_coefficient")[:, None]
    drag = nominal.drag * draw("drag")
    tau = draw("rotor_time_constant")
    vehicles = jax.vmap(lambda m, i, k, d, t: nominal.replace(
        mass=m, inertia=i, thrust_coefficient=k, drag=d,
        rotor_time_constant=t.astype(jnp.asarray(nominal.rotor_time_constant).dtype)))(mass, inertia, k_t, drag, tau)
    if sweep.has_aero:
        a = nominal.aero
        scaled = {f: getattr(a, f) * draw(f).astype(jnp.asarray(getattr(a, f)).dtype) for f in _AERO_FIELDS}
        vehicles = vehicles.replace(aero=batch.broadcast(a, n).replace(**scaled))

    # the same distribution for roll and pitch, independent columns
    roll, pitch = draw("tilt"), sweep.tilt.transform(u[:, cols])
    yaw = draw("yaw")
    q = jax.vmap(rotations.from_rpy)(roll, pitch, yaw)
    q0 = jnp.asarray(start.attitude, dtype)
    q = jax.vmap(lambda a: rotations.quat_multiply_xyzw(a, q0))(q)
    pos = jnp.asarray(start.position, dtype) + draw("position")
    vel = jnp.asarray(start.linear_velocity, dtype) + draw("velocity")
    w0 = jnp.asarray(start.angular_velocity, dtype) + draw("angular_velocity")
    states = jax.vmap(lambda p, qq, v, w: State.create(p, qq, v, w, dtype=dtype))(pos, q, vel, w0)

    wind = None
    if sweep.has_wind:
        speed, heading, vertical = draw("wind_speed"), draw("wind_direction"), draw("wind_vertical")
        mean = jnp.stack([speed * jnp.cos(heading), speed * jnp.sin(heading), vertical], -1)
        std = draw("gust_std")
        tc = draw("gust_time_constant")
        gust0 = std * jax.scipy.special.ndtri(u[:, cols + 1:cols + 4])  # stationary start
        wind_keys = jax.random.split(jax.random.fold_in(key, 1), n)
        if sweep.has_dryden:
            sigma, length = wind_mod.low_altitude(draw("dryden_w20"), draw("dryden_altitude"), dtype)
            z = jax.scipy.special.ndtri(u_dryden[:, len(_DRYDEN_FIELDS):])  # stationary start
            wind = jax.vmap(wind_mod._dryden_wind)(mean, sigma, length, wind_mod.default_airspeed(mean), wind_keys, z)
        else:
            wind = Wind(mean=mean, gust_std=std, gust_time_constant=tc, gust=gust0, key=wind_keys,
                        count=jnp.zeros((n,), jnp.int32))
    suite = sensor_keys = None
    if sensors is not None:
        changes = {}
        for part, (field, params) in _NOISE_FIELDS.items():
            p = getattr(sensors, part)
            if p is None:
                continue
            scale = draw(field)
            changes[part] = jax.vmap(lambda sc: p.replace(**{k: getattr(p, k) * sc for k in params}))(scale)
        suite = batch.broadcast(sensors, n).replace(**changes)
        sensor_keys = jax.random.split(jax.random.fold_in(key, 2), n)
    faults = None
    if sweep.has_faults:
        faults = _sample_faults(jax.random.fold_in(key, 4), n, nominal, sweep, dtype)
    return Worlds(state=states, vehicle=vehicles, wind=wind, sensors=suite, sensor_key=sensor_keys, faults=faults)


def _sample_faults(key: Array, n: int, nominal: Vehicle, sweep: Sweep, dtype) -> Any:
    """Each world's rotor-failure schedule (:class:`quadjax.faults.Faults`), from its own
    uniform block: whether it fails, which rotor, when, the efficiency after, the delay."""
    from quadjax.faults import Faults

    rotors = nominal.rotor_positions.shape[-2]
    if sweep.failed_rotor is not None and sweep.failed_rotor >= rotors:
        raise ValueError(f"sweep field 'failed_rotor' is {sweep.failed_rotor}, but the vehicle has {rotors} rotors "
                         f"(0..{rotors - 1})")
    u = _uniform01(key, (n, 5), dtype)
    fails = u[:, 0] < sweep.failure_probability
    which = (jnp.full((n,), sweep.failed_rotor, jnp.int32) if sweep.failed_rotor is not None
             else jnp.minimum(jnp.floor(u[:, 1] * rotors).astype(jnp.int32), rotors - 1))
    time = sweep.failure_time.transform(u[:, 2])
    efficiency = sweep.failure_efficiency.transform(u[:, 3])
    delay = sweep.detection_delay.transform(u[:, 4])
    hit = fails[:, None] & (jnp.arange(rotors)[None, :] == which[:, None])
    return Faults(failure_time=jnp.where(hit, time[:, None], jnp.inf).astype(dtype),
                  efficiency=jnp.where(hit, efficiency[:, None], 1.0).astype(dtype),
                  detection_delay=delay.astype(dtype))


_sample_jit = jax.jit(_sample, static_argnums=(1, 4, 6))
# sampling runs once per sweep: on the CPU its compile is most of its time, so it takes XLA's
# quick-compile options (quadjax.compile_options; values to float32 rounding, slower code it
# never needs)
_sample_cpu = jax.jit(_sample, static_argnums=(1, 4, 6), compiler_options=FAST_CPU_COMPILE)


def world_parameters(worlds: Worlds) -> dict[str, np.ndarray]:
    """The sampled quantities of each world as numpy arrays (for saving and for analysis)."""
    return _parameters(worlds, np)


def _wide(x: Any, xp) -> Any:
    """``x`` in float64 with numpy; with ``jax.numpy`` in its own float type (no float64 there
    unless JAX's x64 mode is on)."""
    return np.asarray(x, np.float64) if xp is np else jnp.asarray(x)


def _parameters(worlds: Worlds, xp) -> dict[str, Any]:
    """:func:`world_parameters` with the array module ``xp``: ``numpy`` (on the host) or
    ``jax.numpy`` (where the worlds are, inside a compiled function)."""
    out = {
        "position": xp.asarray(worlds.state.position),
        "attitude": xp.asarray(worlds.state.attitude),
        "velocity": xp.asarray(worlds.state.linear_velocity),
        "angular_velocity": xp.asarray(worlds.state.angular_velocity),
    }
    if worlds.vehicle is not None:
        v = worlds.vehicle
        out.update(mass=xp.asarray(v.mass), inertia=xp.asarray(v.inertia),
                   thrust_coefficient=xp.asarray(v.thrust_coefficient), drag=xp.asarray(v.drag),
                   rotor_time_constant=xp.asarray(v.rotor_time_constant))
        if v.aero is not None:  # the coefficients the sweep's aerodynamic fields scale
            out.update({f"aero_{f}": xp.asarray(getattr(v.aero, f)) for f in _AERO_FIELDS})
    if worlds.gains is not None:
        for f in dataclasses.fields(worlds.gains):
            out[f"gains_{f.name}"] = xp.asarray(getattr(worlds.gains, f.name))
    if worlds.wind is not None:
        out.update(wind_mean=xp.asarray(worlds.wind.mean), gust_std=xp.asarray(worlds.wind.gust_std),
                   gust_time_constant=xp.asarray(worlds.wind.gust_time_constant))
        if worlds.wind.turbulence is not None:  # Dryden: intensities, scale lengths, airspeed
            t = worlds.wind.turbulence
            out.update(dryden_sigma=xp.asarray(t.sigma), dryden_length=xp.asarray(t.length),
                       dryden_airspeed=xp.asarray(t.airspeed))
    if worlds.sensors is not None:  # the noise parameters the sweep's *_noise fields scale
        for part, (_, names) in _NOISE_FIELDS.items():
            params = getattr(worlds.sensors, part)
            if params is not None:
                out.update({f"{part}_{k}": xp.asarray(getattr(params, k)) for k in names})
    faults = worlds.faults
    if faults is not None and faults.failure_time is not None:
        # which rotor failed first (-1: none), when (inf: never), its efficiency after and the delay
        times = _wide(faults.failure_time, xp)
        first = xp.argmin(times, axis=1)
        failed = xp.isfinite(times).any(axis=1)
        rows = xp.arange(times.shape[0])
        out.update(failed_rotor=xp.where(failed, first, -1), failure_time=xp.where(failed, times[rows, first], xp.inf),
                   failure_efficiency=xp.where(failed, xp.asarray(faults.efficiency)[rows, first], 1.0),
                   detection_delay=xp.asarray(faults.detection_delay))
    return out


#: Parameters of :func:`world_parameters` that are infinite by design (never).
_NEVER = ("failure_time",)


def invalid_worlds(worlds: Worlds, landing_height: float | None = None) -> dict[str, np.ndarray]:
    """Per-world reasons why a sampled world is not physical (numpy booleans, one per reason).

    ``landing_height`` (the standing height of a scene with a ground) adds ``underground``: the
    world starts more than 1 mm below it (any of its vehicles, in worlds of several). Worlds held
    on an accelerator, and from :data:`DEVICE_CHECK_MIN_WORLDS` worlds on the CPU, are checked by
    one compiled call where they are (only the booleans come back); fewer with numpy, which is
    quicker than a compile there. The compiled check bounds the thrust-to-weight ratio in the
    worlds' own float type, numpy in float64: a world within rounding of the bound may be flagged
    by one and not the other.
    """
    position = worlds.state.position
    devices = getattr(position, "devices", None)
    if devices is not None and worlds.size > 0 and (
            worlds.size >= DEVICE_CHECK_MIN_WORLDS or any(d.platform != "cpu" for d in devices())):
        height = None if landing_height is None else jnp.asarray(landing_height, jnp.result_type(position))
        return jax.device_get(_invalid_on_device(worlds, height))
    return _invalid(worlds, landing_height, np)


#: From this many worlds :func:`invalid_worlds` checks them in a compiled call on the CPU too.
DEVICE_CHECK_MIN_WORLDS = 2**18


def _invalid(worlds: Worlds, landing_height: float | None, xp) -> dict[str, Any]:
    """:func:`invalid_worlds` with the array module ``xp`` (``numpy`` or ``jax.numpy``)."""
    n = worlds.size
    p = _parameters(worlds, xp)
    reasons: dict[str, Any] = {}
    finite = xp.ones(n, bool)
    for k, x in p.items():
        if k not in _NEVER:
            finite &= xp.all(xp.isfinite(x.reshape(n, -1)), axis=1)
    reasons["non_finite"] = ~finite
    if worlds.vehicle is not None:
        with np.errstate(invalid="ignore"):
            i = p["inertia"]
            reasons["mass"] = ~(p["mass"] > 0)
            reasons["inertia"] = ~(xp.all(i > 0, axis=1) & (i[:, 0] + i[:, 1] >= i[:, 2] * (1 - 1e-6))
                                   & (i[:, 1] + i[:, 2] >= i[:, 0] * (1 - 1e-6))
                                   & (i[:, 0] + i[:, 2] >= i[:, 1] * (1 - 1e-6)))
            reasons["thrust_coefficient"] = ~xp.all(p["thrust_coefficient"] > 0, axis=1)
            reasons["drag"] = ~xp.all(p["drag"] >= 0, axis=1)
            reasons["rotor_time_constant"] = ~(p["rotor_time_constant"] >= 0)
            if "aero_rotor_drag" in p:  # a Normal scale may draw a negative coefficient
                reasons["aerodynamics"] = ~xp.all(xp.stack(
                    [xp.all(p[f"aero_{f}"].reshape(n, -1) >= 0, axis=1) for f in _AERO_FIELDS]), axis=0)
            w_max = _wide(worlds.vehicle.max_rotor_speed, xp).reshape(n, -1)
            thrust = xp.sum(p["thrust_coefficient"].reshape(n, -1) * w_max**2, axis=1)
            reasons["thrust_to_weight"] = (p["mass"] > 0) & ~(thrust <= MAX_THRUST_TO_WEIGHT * p["mass"] * GRAVITY)
    gains = [k for k in p if k.startswith("gains_")]
    if gains:
        with np.errstate(invalid="ignore"):
            reasons["gains"] = ~xp.all(xp.stack([xp.all(p[k].reshape(n, -1) >= 0, axis=1) for k in gains]), axis=0)
    if worlds.wind is not None:
        with np.errstate(invalid="ignore"):
            reasons["gust_std"] = ~xp.all(p["gust_std"] >= 0, axis=1)
            reasons["gust_time_constant"] = ~(p["gust_time_constant"] > 0)
            if "dryden_sigma" in p:  # a Normal W20 may draw a negative intensity
                reasons["dryden_w20"] = ~xp.all(p["dryden_sigma"] >= 0, axis=1)
    noise = [k for k in p if any(k.startswith(part + "_") for part in _NOISE_FIELDS)]
    if noise:
        with np.errstate(invalid="ignore"):
            reasons["sensor_noise"] = ~xp.all(xp.stack([p[k].reshape(n) >= 0 for k in noise]), axis=0)
    if "failure_time" in p:
        with np.errstate(invalid="ignore"):
            times = _wide(worlds.faults.failure_time, xp).reshape(n, -1)
            eff = _wide(worlds.faults.efficiency, xp).reshape(n, -1)
            reasons["faults"] = ~(xp.all(~xp.isnan(times) & (times >= 0), axis=1) & xp.all((eff >= 0) & (eff <= 1), axis=1)
                                  & (p["detection_delay"] >= 0) & xp.isfinite(p["detection_delay"]))
    if landing_height is not None:  # any vehicle's height (position: (n, 3), or (n, vehicles, 3))
        z = p["position"].reshape(n, -1, 3)[:, :, 2]
        reasons["underground"] = ~xp.all(z >= landing_height - 1e-3, axis=1)
    return reasons


_invalid_on_device = jax.jit(lambda worlds, landing_height: _invalid(worlds, landing_height, jnp))


# ---------------------------------------------------------------------------------- results
@dataclasses.dataclass(frozen=True)
class MonteCarloResult:
    """Per-world outcomes and sampled parameters (numpy, leading world axis), the summary, and
    the recorded paths of the first worlds.

    Attributes
    ----------
    outcome: metric / flag name -> (B,) array (see the module docstring).
    summary: :func:`summarize`'s dictionary.
    parameters: sampled quantities per world (:func:`world_parameters`).
    positions: (P, T, 3) recorded positions of worlds ``path_index`` (None if not recorded), one
        row every ``record_every`` steps: the state before the last step of each block (row ``k``
        at ``((k + 1) record_every - 1) dt``).
    time: (T,) time of each recorded row, s.
    path_index: (P,) world index of each recorded path.
    info: free-form metadata (engine, steps, dt, wall time, sweep), saved as JSON.
    """

    outcome: dict
    summary: dict
    parameters: dict = dataclasses.field(default_factory=dict)
    positions: np.ndarray | None = None
    time: np.ndarray | None = None
    path_index: np.ndarray | None = None
    info: dict = dataclasses.field(default_factory=dict)

    def reasons(self) -> dict[int, list[str]]:
        """World index -> why it is not clean (:func:`reasons`); clean worlds are not listed."""
        return reasons(self.outcome)

    def save(self, path: str | os.PathLike, *, overwrite: bool = False) -> str:
        """Write everything to one ``.npz`` (``outcome_*``, ``param_*``, ``positions``, ``time``,
        ``path_index``, ``summary_json``, ``info_json``, plus flat ``summary_*`` scalars).
        Returns the path written (``.npz`` appended when missing); :func:`load` reads it back.

        An existing file is refused unless ``overwrite=True``, a directory is refused, and the
        write is atomic (:func:`quadjax.files.write_atomic`)."""
        from quadjax.files import write_atomic

        arrays = {f"outcome_{k}": np.asarray(v) for k, v in self.outcome.items()}
        arrays.update({f"param_{k}": np.asarray(v) for k, v in self.parameters.items()})
        if self.positions is not None:
            arrays.update(positions=self.positions, time=self.time, path_index=self.path_index)
        arrays.update({f"summary_{k}": np.asarray(v) for k, v in _flatten(self.summary).items()})
        arrays["summary_json"] = np.asarray(json.dumps(self.summary))
        arrays["info_json"] = np.asarray(json.dumps(self.info, default=str))
        return write_atomic(path, lambda f: np.savez(f, **arrays), overwrite=overwrite, suffix=".npz",
                            what="Monte Carlo result file")


def load(path: str | os.PathLike) -> MonteCarloResult:
    """Read a file written by :meth:`MonteCarloResult.save`."""
    with np.load(path, allow_pickle=False) as data:
        if "summary_json" not in data:
            raise ValueError(f"{path} is not a Monte Carlo result file (no summary_json)")
        outcome = {k[len("outcome_"):]: data[k] for k in data.files if k.startswith("outcome_")}
        params = {k[len("param_"):]: data[k] for k in data.files if k.startswith("param_")}
        has_paths = "positions" in data.files
        return MonteCarloResult(
            outcome=outcome, summary=json.loads(str(data["summary_json"])), parameters=params,
            positions=data["positions"] if has_paths else None, time=data["time"] if has_paths else None,
            path_index=data["path_index"] if has_paths else None,
            info=json.loads(str(data["info_json"])) if "info_json" in data.files else {})


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}_"))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _stats(x: np.ndarray) -> dict:
    x = np.asarray(x, float)
    if x.size == 0:
        return {"count": 0, "mean": float("nan"), "std": float("nan"), "min": float("nan"),
                **{f"p{p}": float("nan") for p in PERCENTILES}, "max": float("nan")}
    q = np.percentile(x, PERCENTILES)
    return {"count": int(x.size), "mean": float(x.mean()), "std": float(x.std()), "min": float(x.min()),
            **{f"p{p}": float(v) for p, v in zip(PERCENTILES, q)}, "max": float(x.max())}


def flags(outcome: Mapping[str, Any], success_threshold: float = 0.25, max_error_threshold: float | None = None,
          saturation_threshold: float = 0.05) -> dict[str, np.ndarray]:
    """The boolean per-world flags derived from the raw metrics (see the module docstring).

    ``outcome`` needs the metrics and ``diverged``; ``out_of_bounds``, ``hit_ground`` and
    ``invalid`` default to False. A world is *failed* if it diverged or left the bounds; a failed
    world is never a success, a crash or saturated: it is counted apart.
    """
    n = np.asarray(outcome["diverged"]).shape[0]
    rms = np.asarray(outcome["rms_position_error"], float)
    mx = np.asarray(outcome["max_position_error"], float)
    diverged = np.asarray(outcome["diverged"], bool)
    out = np.asarray(outcome.get("out_of_bounds", np.zeros(n, bool)), bool) & ~diverged
    failed = diverged | out
    hit = np.asarray(outcome.get("hit_ground", np.zeros(n, bool)), bool) & ~failed
    invalid = np.asarray(outcome.get("invalid", np.zeros(n, bool)), bool)
    sat_frac = np.asarray(outcome["saturation_fraction"], float)
    saturated = ~failed & (np.nan_to_num(sat_frac, nan=0.0) > saturation_threshold)
    with np.errstate(invalid="ignore"):
        good = np.where(failed, False, rms < success_threshold)
        if max_error_threshold is not None:
            good &= np.where(failed, False, mx < max_error_threshold)
    success = ~invalid & ~failed & ~hit & good
    return {"diverged": diverged, "out_of_bounds": out, "hit_ground": hit, "saturated": saturated,
            "invalid": invalid, "success": success}


def summarize(outcome: Mapping[str, Any], success_threshold: float = 0.25, max_error_threshold: float | None = None,
              saturation_threshold: float = 0.05) -> dict:
    """Counts, rates and percentile tables of the metrics over the *evaluated* worlds.

    Evaluated worlds are those that are valid, did not diverge and stayed in bounds: the others
    are counted (``invalid``, ``diverged``, ``out_of_bounds``) and excluded from every statistic,
    never averaged in. Rates (``success_rate``, ``diverged_rate``, ...) are fractions of the
    valid worlds. Percentiles are numpy's (linear interpolation), keys ``p1 p5 p25 p50 p75 p95
    p99`` plus ``mean``, ``std``, ``min``, ``max`` and ``count``.
    """
    f = flags(outcome, success_threshold, max_error_threshold, saturation_threshold)
    n = f["diverged"].size
    valid = ~f["invalid"]
    nv = int(valid.sum())
    evaluated = valid & ~f["diverged"] & ~f["out_of_bounds"]
    summary: dict = {"worlds": int(n), "valid": nv, "evaluated": int(evaluated.sum())}
    for k in ("invalid",):
        summary[k] = int(f[k].sum())
    for k in ("diverged", "out_of_bounds", "hit_ground", "saturated", "success"):
        c = int((f[k] & valid).sum())
        summary[k] = c
        summary[f"{k}_rate"] = (c / nv) if nv else float("nan")
    for key in METRICS:
        if key in outcome:
            summary[key] = _stats(np.asarray(outcome[key], float)[evaluated])
    summary["success_threshold_m"] = float(success_threshold)
    summary["max_error_threshold_m"] = None if max_error_threshold is None else float(max_error_threshold)
    summary["saturation_threshold"] = float(saturation_threshold)
    return summary


def reasons(outcome: Mapping[str, Any]) -> dict[int, list[str]]:
    """Why each world that is not clean is not: world index -> reasons, e.g.
    ``["invalid: mass", "non_finite at step 0"]`` (invalid parameters, then what the loop saw, with
    the step at which it first happened)."""
    out: dict[int, list[str]] = {}
    for key in sorted(k for k in outcome if k.startswith("invalid_")):
        for i in np.flatnonzero(np.asarray(outcome[key], bool)):
            out.setdefault(int(i), []).append(f"invalid: {key[len('invalid_'):]}")
    events = (("non_finite", "diverged_step"),) + tuple((e, f"{e}_step") for e in BOUND_EVENTS)
    for name, key in events:
        if key in outcome:
            steps = np.asarray(outcome[key])
            for i in np.flatnonzero(steps >= 0):
                out.setdefault(int(i), []).append(f"{name} at step {int(steps[i])}")
    return dict(sorted(out.items()))


def _first_statistics_of(engine: Engine, model: Any, backends: tuple, worlds: Worlds) -> bool:
    """Whether the first world's backends record StepStatistics (a reference for the errors)."""
    from quadjax import sim

    # shapes only: slicing the first world of every leaf eagerly would compile a program per leaf
    first = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(np.shape(x)[1:], jnp.result_type(x)), worlds)
    _, s0 = jax.eval_shape(_init_world(engine, backends), model, first)  # traced once per engine, backends, shapes
    return sim._first_statistics(s0.ctrl) is not None


@functools.lru_cache(maxsize=32)  # bounded, as batch's compiled flights: it holds the backends
def _init_world(engine: Engine, backends: tuple):
    return jax.jit(lambda model, world: batch.init_world(engine, model, backends, world))


def run(
    engine: Engine,
    model: Any,
    backends: Sequence[Backend],
    worlds: Worlds,
    num_steps: int,
    *,
    chunk_size: int | str | None = "auto",
    record_every: int | None = None,
    record_paths: int | None = None,
    success_threshold: float = 0.25,
    max_error_threshold: float | None = None,
    saturation_threshold: float = 0.05,
    ground_margin: float = 0.02,
    airborne_clearance: float = 0.1,
    progress: bool = True,
    shard: bool = True,
    unroll: int = 1,
    fused: bool | str = "auto",
    reference: Any = None,
    bounds: health.Bounds | None = None,
    steps_per_call: int | str | None = "auto",
    resume_dir: str | os.PathLike | None = None,
    lanes: int | str = "auto",
) -> MonteCarloResult:
    """Fly every world, flag each one and summarise.

    Parameters
    ----------
    chunk_size: the most worlds in flight at once (:func:`quadjax.batch.rollout`'s: calls of about
        equal size, the last padded, on a CPU at most :data:`quadjax.calls.CPU_CALL_WORLDS` worlds
        a device; with ``resume_dir`` also the worlds of each file); None flies all at once;
        ``"auto"`` (default): :func:`quadjax.batch.default_chunk` (on a GPU from its free memory).
    record_every, record_paths: keep the position every ``record_every`` steps for the first
        ``record_paths`` worlds (default 200; for :func:`plot`'s spaghetti plot); without
        ``record_every`` nothing is recorded (``record_paths`` alone is refused: it would record
        nothing).
    success_threshold, max_error_threshold, saturation_threshold: see :func:`summarize`.
    ground_margin, airborne_clearance: the ``hit_ground`` rule (module docstring).
    reference: what the position errors are measured against in every world
        (:func:`quadjax.sim.init`: a trajectory, a CSV path or a fixed point); needed when no
        backend records :class:`quadjax.StepStatistics` (e.g. a user's own backend), which is
        refused without it. Default: the first recording backend's desired position.
    steps_per_call: :func:`quadjax.batch.rollout`'s (each chunk flown in calls of that many
        steps, so the progress bar moves during a chunk); ``"auto"`` (default): about ten calls
        per chunk when ``progress`` is on (a divisor of ``num_steps``) on a CPU, else one (on a
        GPU the Pallas kernel flies whole flights).
    resume_dir: a directory where each chunk's results are written as soon as it is flown
        (``chunk_<first world>.npz``, atomically, with ``manifest.json`` describing the sweep);
        a run given a directory that holds some chunks of the same sweep loads them and flies
        only the rest, so a killed sweep resumes where it stopped and ends with the results of an
        uninterrupted run. A directory holding another sweep is refused.
    bounds: the :class:`quadjax.health.Bounds` outside which a world is ``out_of_bounds``
        (default ``Bounds()``; its ``ground_margin`` and ``airborne_clearance`` are the
        arguments above).
    progress: a tqdm progress bar over the worlds (compiling is its own phase, then one update per
        call, or per ``steps_per_call`` segment of a call).
    shard: split each call over all of ``jax.devices()`` (no effect with one device).
    lanes: :func:`quadjax.batch.rollout`'s (calls flown at once, one host thread each;
        ``"auto"``: one per core on a CPU with one JAX device).
    unroll: ``lax.scan`` unroll of the time loop.
    fused: :func:`quadjax.batch.rollout`'s ``fused`` (``"auto"``: the fused loop, or on a GPU the
        Pallas kernel, wherever it applies).
    """
    backends = tuple(backends)
    n = worlds.size
    if n < 1:
        raise ValueError("worlds is empty")
    if worlds.faults is not None and jnp.ndim(worlds.state.position) == 3:
        raise ValueError("mc.run summarises the faults of one vehicle per world; these worlds have several vehicles "
                         "with fault schedules: fly them with batch.rollout (its Rollout.health.fault is any "
                         "vehicle's)")
    if int(num_steps) < 1:
        raise ValueError(f"num_steps must be at least 1; got {num_steps}")
    num_steps = int(num_steps)
    if record_every is not None and not (1 <= int(record_every) <= num_steps):
        raise ValueError(f"record_every must be between 1 and num_steps ({num_steps}); got {record_every}")
    if record_paths is not None and record_every is None:
        raise ValueError(f"record_paths={record_paths} records nothing without record_every (the steps between "
                         "recorded positions, e.g. record_every=25)")
    record_paths = 200 if record_paths is None else int(record_paths)
    if record_paths < 0:
        raise ValueError(f"record_paths must be >= 0; got {record_paths}")
    if not success_threshold > 0:
        raise ValueError(f"success_threshold must be positive; got {success_threshold}")
    scene = getattr(engine, "scene", None)
    landing = float(getattr(scene, "landing_height", 0.0))
    has_ground = bool(getattr(scene, "ground", False))
    record = record_every is not None and record_paths > 0
    if record and num_steps % int(record_every):
        raise ValueError(f"record_every ({record_every}) must divide num_steps ({num_steps})")
    bounds = health.Bounds() if bounds is None else bounds
    if not isinstance(bounds, health.Bounds):
        raise TypeError(f"bounds must be a quadjax.health.Bounds; got {type(bounds).__name__}")
    bounds = dataclasses.replace(bounds, ground_margin=ground_margin, airborne_clearance=airborne_clearance)
    if reference is None and not _first_statistics_of(engine, model, backends, worlds):
        names = ", ".join(repr(getattr(b, "name", type(b).__name__)) for b in backends)
        raise ValueError(f"no backend ({names}) records StepStatistics, so there is no reference to measure position "
                         "errors against: pass reference= (a Trajectory, a CSV path or a point [x, y, z])")
    wanted = {}
    if record:
        wanted["positions"] = metrics.positions()
    rows = 3 * (num_steps // int(record_every)) if record else 0  # recorded positions per world
    chunk = batch.default_chunk(worlds, num_steps, rows) if chunk_size == "auto" else chunk_size
    chunk = n if chunk is None else min(int(chunk), n)
    every = int(record_every) if record else 1
    if steps_per_call == "auto":
        on_gpu = jax.devices()[0].platform == "gpu"  # there the Pallas kernel flies whole flights
        steps_per_call = _auto_steps_per_call(num_steps, every) if progress and not on_gpu else None

    def fly(part):
        _, out = batch.rollout(engine, model, backends, part, num_steps, chunk_size=chunk, shard=shard,
                               progress=progress, record_states=False, record_statistics=False,
                               record_every=every, unroll=int(unroll), metrics=wanted or None, host=True,
                               fused=fused, reference=reference, bounds=bounds, steps_per_call=steps_per_call,
                               final_state=False, lanes=lanes)
        paths = np.asarray(out.rows["positions"])[:record_paths] if record else None
        return out.outcome, out.health, paths

    if resume_dir is None:
        o, h, kept_paths = fly(worlds)
    else:
        o, h, kept_paths = _resumable(fly, worlds, chunk, record_paths if record else 0, resume_dir,
                                      dict(num_steps=num_steps, chunk=chunk, record_every=every,
                                           record_paths=record_paths if record else 0, bounds=dataclasses.asdict(bounds),
                                           engine=type(engine).__name__, scene=repr(scene),
                                           backends=[getattr(b, "name", type(b).__name__) for b in backends]))
    outcome = dict(rms_position_error=o.rms_position_error, max_position_error=o.max_position_error,
                   final_position_error=o.final_position_error, min_altitude=o.min_altitude,
                   saturation_fraction=o.saturation_fraction, diverged=np.asarray(o.diverged) | (h.non_finite >= 0),
                   out_of_bounds=np.any(np.stack([np.asarray(getattr(h, e)) >= 0 for e in BOUND_EVENTS]), axis=0),
                   hit_ground=h.ground >= 0, hit_ground_step=h.ground,
                   saturated_step=h.saturation, diverged_step=h.non_finite, fault_step=h.fault,
                   **{f"{e}_step": getattr(h, e) for e in BOUND_EVENTS})
    outcome = {k: np.asarray(v) for k, v in outcome.items()}
    invalid = invalid_worlds(worlds, landing if has_ground else None)
    # a world already out of bounds or non-finite at its first step was never flown: its start is invalid
    invalid["start"] = np.any(np.stack([np.asarray(getattr(h, e)) == 0 for e in health.FAILURES]), axis=0)
    outcome["invalid"] = np.any(np.stack(list(invalid.values())), axis=0)
    outcome.update({f"invalid_{k}": v for k, v in invalid.items()})
    for k in ("diverged", "out_of_bounds", "hit_ground"):
        outcome[k] = outcome[k].astype(bool)
    f = flags(outcome, success_threshold, max_error_threshold, saturation_threshold)
    outcome.update(f)
    # a failed world's metrics mean nothing: NaN, so that no average can take them in silently
    for k in METRICS:
        outcome[k] = np.where(f["diverged"] | f["out_of_bounds"], np.nan, outcome[k].astype(float))
    summary = summarize(outcome, success_threshold, max_error_threshold, saturation_threshold)
    summary["invalid_reasons"] = {k: int(v.sum()) for k, v in invalid.items() if v.any()}
    if worlds.faults is not None:  # how the worlds with a fault fared (valid ones)
        faulted = (outcome["fault_step"] >= 0) & ~outcome["invalid"]
        summary["faulted"] = int(faulted.sum())
        summary["faulted_success_rate"] = float(outcome["success"][faulted].mean()) if faulted.any() else float("nan")
    summary["out_of_bounds_reasons"] = {e: int((outcome[f"{e}_step"] >= 0).sum()) for e in BOUND_EVENTS
                                        if (outcome[f"{e}_step"] >= 0).any()}
    positions = time = path_index = None
    if record:
        positions = kept_paths
        dt = float(np.asarray(model.dt))
        time = ((np.arange(positions.shape[1]) + 1) * int(record_every) - 1) * dt  # before each block's last step
        path_index = np.arange(positions.shape[0])
    info = {"num_steps": num_steps, "dt": float(np.asarray(model.dt)), "engine": type(engine).__name__,
            "scene": repr(scene), "chunk_size": chunk, "bounds": dataclasses.asdict(bounds)}
    return MonteCarloResult(outcome=outcome, summary=summary, parameters=world_parameters(worlds),
                            positions=positions, time=time, path_index=path_index, info=info)


def _auto_steps_per_call(num_steps: int, record_every: int) -> int | None:
    """The divisor of ``num_steps`` nearest a tenth of it (and a multiple of ``record_every``),
    or None if there is none below ``num_steps``."""
    target = num_steps / 10
    best = None
    for d in range(record_every, num_steps, record_every):
        if num_steps % d == 0 and (best is None or abs(d - target) < abs(best - target)):
            best = d
    return best if best is not None and num_steps // best <= 50 else None


def _digest(worlds: Worlds) -> str:
    """A fingerprint of every input of a batch of worlds (for :func:`run`'s ``resume_dir``)."""
    import hashlib

    h = hashlib.sha256()
    for path, x in jax.tree_util.tree_flatten_with_path(worlds)[0]:
        h.update(jax.tree_util.keystr(path).encode())
        x = np.asarray(jax.random.key_data(x) if jnp.issubdtype(jnp.result_type(x), jax.dtypes.prng_key) else x)
        h.update(str((x.shape, x.dtype)).encode())
        h.update(np.ascontiguousarray(x).tobytes())
    return h.hexdigest()


def _resumable(fly, worlds: Worlds, chunk: int, record_paths: int, directory: str | os.PathLike,
               config: dict) -> tuple:
    """``fly`` chunk by chunk, each chunk's results written to ``directory`` as it is flown and
    read back instead of flown when it is already there (see :func:`run`'s ``resume_dir``)."""
    directory = os.fspath(directory)
    if os.path.exists(directory) and not os.path.isdir(directory):
        raise ValueError(f"resume_dir {directory!r} exists and is not a directory")
    os.makedirs(directory, exist_ok=True)
    manifest = {"format": 1, "worlds": worlds.size, "inputs": _digest(worlds), **config}
    manifest = json.loads(json.dumps(manifest, default=str))
    mpath = os.path.join(directory, "manifest.json")
    if os.path.exists(mpath):
        with open(mpath) as f:
            old = json.load(f)
        if old != manifest:
            diff = sorted(k for k in set(old) | set(manifest) if old.get(k) != manifest.get(k))
            raise ValueError(f"resume_dir {directory!r} holds another sweep (differs in {diff}); give a new "
                             "directory or delete that one")
    else:
        _write_atomic(mpath, lambda f: f.write(json.dumps(manifest, indent=1).encode()))
    n = worlds.size
    outcomes, healths, paths = [], [], []
    for start in range(0, n, chunk):
        path = os.path.join(directory, f"chunk_{start:09d}.npz")
        if os.path.exists(path):
            with np.load(path) as d:
                o = metrics.Outcome(**{f.name: d["outcome_" + f.name] for f in dataclasses.fields(metrics.Outcome)})
                # (a chunk written before Health had its ``fault`` event: never)
                h = health.Health(**{f.name: d["health_" + f.name] if "health_" + f.name in d.files
                                     else np.full(np.shape(d["health_non_finite"]), -1, np.int32)
                                     for f in dataclasses.fields(health.Health)})
                p = d["positions"] if "positions" in d.files else None
        else:
            part = jax.tree_util.tree_map(lambda x: x[start:start + chunk], worlds)
            o, h, p = fly(part)
            p = None if p is None or start >= record_paths else p[:record_paths - start]
            arrays = {**{"outcome_" + k: np.asarray(v) for k, v in dataclasses.asdict(o).items()},
                      **{"health_" + k: np.asarray(v) for k, v in dataclasses.asdict(h).items()}}
            if p is not None:
                arrays["positions"] = np.asarray(p)
            _write_atomic(path, lambda f: np.savez(f, **arrays))
        outcomes.append(o)
        healths.append(h)
        if p is not None and p.size:
            paths.append(p)
    cat = lambda *xs: np.concatenate([np.asarray(x) for x in xs])  # noqa: E731
    kept = np.concatenate(paths)[:record_paths] if paths else None
    return (jax.tree_util.tree_map(cat, *outcomes), jax.tree_util.tree_map(cat, *healths), kept)


def _write_atomic(path: str, write) -> None:
    """``write(file)`` into a temporary file beside ``path``, then rename it onto ``path``
    (:func:`quadjax.files.write_atomic`, replacing a chunk's earlier file): a reader (or a
    resumed run) sees the whole file or none of it."""
    from quadjax.files import write_atomic

    write_atomic(path, write, overwrite=True, what="chunk file")


def format_summary(summary: Mapping[str, Any]) -> str:
    """A plain-text table of a summary (counts, rates and the error percentiles)."""
    s = summary
    lines = [
        f"worlds {s['worlds']}  valid {s['valid']}  invalid {s['invalid']}  evaluated {s['evaluated']}",
        f"success     {s['success']:>7d}  ({100 * s['success_rate']:.2f} % of valid; RMS error < "
        f"{s['success_threshold_m']:g} m" + (f", max < {s['max_error_threshold_m']:g} m" if s.get("max_error_threshold_m") else "") + ")",
        f"diverged    {s['diverged']:>7d}  ({100 * s['diverged_rate']:.2f} %)",
        f"out of bounds {s.get('out_of_bounds', 0):>5d}  ({100 * s.get('out_of_bounds_rate', 0.0):.2f} %)",
        f"hit ground  {s['hit_ground']:>7d}  ({100 * s['hit_ground_rate']:.2f} %)",
        f"saturated   {s['saturated']:>7d}  ({100 * s['saturated_rate']:.2f} %; > {100 * s['saturation_threshold']:g} % of steps)",
    ]
    if s.get("faulted") is not None:
        lines.append(f"faulted     {s['faulted']:>7d}  ({100 * s['faulted_success_rate']:.2f} % of them a success)")
    if s.get("invalid_reasons"):
        lines.append("invalid: " + ", ".join(f"{k} {v}" for k, v in s["invalid_reasons"].items()))
    if s.get("out_of_bounds_reasons"):
        lines.append("out of bounds: " + ", ".join(f"{k} {v}" for k, v in s["out_of_bounds_reasons"].items()))
    cols = ("mean", "p5", "p25", "p50", "p75", "p95", "p99", "max")
    lines.append("")
    lines.append(f"{'metric':<24}" + "".join(f"{c:>9}" for c in cols))
    for key in METRICS:
        if key in s:
            lines.append(f"{key:<24}" + "".join(f"{s[key][c]:>9.4f}" for c in cols))
    return "\n".join(lines)


def plot(result: MonteCarloResult, path: str | os.PathLike, reference: np.ndarray | None = None,
         max_paths: int = 200, *, overwrite: bool = False) -> str:
    """Error histograms and a spaghetti plot of the recorded paths; see
    :func:`quadjax.plotting.plot_monte_carlo` (an existing file is refused unless ``overwrite=True``)."""
    from quadjax.plotting import plot_monte_carlo

    return plot_monte_carlo(result, path, reference=reference, max_paths=max_paths, overwrite=overwrite)
