"""The GPS receiver: PX4's SITL GPS model (as Pegasus') without its defects.

At each sample (``dt_s = 1 / rate`` apart), per axis (``xy`` horizontal, ``z`` vertical)::

    noise = sigma_p sqrt(dt_s) n1                              white position noise (PX4's form)
    b'    = b + random_walk sqrt(dt_s) n2 dt_s - b dt_s / tau  random-walk bias, decaying with tau
    p_gps = p + noise + b'
    v_gps = v + sigma_v sqrt(dt_s) n3                          velocity noise

This is PX4's discrete model, its units included: ``sigma_p sqrt(dt_s)`` is a per-sample standard
deviation (6e-5 m with the defaults at 10 Hz: the fix is effectively noiseless apart from its
bias), and the bias' stationary standard deviation is ``random_walk dt_s sqrt(tau / 2)``, which
depends on the rate: 1.1 m horizontally and 2.2 m vertically at 10 Hz (PX4, whose decay lacks the
``dt_s``, gives 0.35 / 0.70 m; a continuous Gauss–Markov process with these numbers as its
densities would give 11 / 22 m). Over a 9 s flight from zero the horizontal bias grows to ~0.6 m
(rms). Set the random walks to sweep other receivers.

``p_gps`` (local ENU, m) becomes latitude, longitude and altitude about the origin
(:func:`quadjax.geodesy.enu_to_geodetic`, WGS84). Pegasus' defects, fixed here and checked in
``tests/test_sensors.py``: its velocity noise is commented out; its bias decay ``- b / tau`` lacks
the ``dt_s`` factor (inherited from PX4 SITL: the bias then decays by 1/tau per sample, whatever
the rate); ``cog`` is computed and reported as 0 (here :meth:`GpsSample.get_course`); its
``latitude_gt`` is in radians while ``latitude`` is in degrees (here both in degrees).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from quadjax import geodesy, linalg
from quadjax._pytree import pytree_dataclass, static_field

Array = jax.Array

STREAM = 3


@pytree_dataclass
class Origin:
    """Geodetic origin of the local ENU frame: latitude, longitude (degrees), altitude (m) of the
    ground point at ``z = 0`` (Pegasus' default: Lisbon). The altitude is taken as both the height
    above mean sea level (the barometer's ISA) and above the WGS84 ellipsoid (the GPS fix, the WMM):
    the geoid's ~50 m separation is not modelled."""

    latitude: Array = 38.736832
    longitude: Array = -9.137977
    altitude: Array = 90.0


@pytree_dataclass
class GpsParams:
    """GPS parameters (Pegasus' / PX4 SITL's defaults; ``rate`` 10 Hz): position noise "densities"
    and random walks, velocity noise "densities", in PX4's discrete form (see the module
    docstring: a per-sample standard deviation is ``density * sqrt(dt_s)``), the bias correlation
    time (s), and the fix fields reported as they are."""

    xy_noise_density: Array = 2e-4
    z_noise_density: Array = 4e-4
    xy_random_walk: Array = 2.0
    z_random_walk: Array = 4.0
    vxy_noise_density: Array = 0.2
    vz_noise_density: Array = 0.4
    correlation_time: Array = 60.0
    eph: Array = 1.0
    epv: Array = 1.0
    fix_type: Array = 3
    satellites_visible: Array = 10
    rate: float = static_field(default=10.0)


@pytree_dataclass
class GpsState:
    """The position bias (ENU, m)."""

    bias: Array


@pytree_dataclass
class GpsSample:
    """A GPS sample: ``latitude``, ``longitude`` (degrees), ``altitude`` (m above the origin's
    reference); ``position`` the same fix as a local ENU offset (m; what an estimator fuses) and
    ``velocity`` (ENU, m/s); ``eph``, ``epv`` (m), ``speed`` (horizontal, m/s), ``fix_type``,
    ``satellites_visible``; the true ``*_gt`` values; ``new``: sampled this step."""

    latitude: Array
    longitude: Array
    altitude: Array
    position: Array
    velocity: Array
    eph: Array
    epv: Array
    speed: Array
    fix_type: Array
    satellites_visible: Array
    latitude_gt: Array
    longitude_gt: Array
    altitude_gt: Array
    new: Array

    def get_velocity_ned(self) -> Array:
        """``(north, east, down)`` velocity, m/s."""
        v = self.velocity
        return jnp.stack([v[..., 1], v[..., 0], -v[..., 2]], -1)

    def get_course(self) -> Array:
        """Course over ground, degrees clockwise from north in [0, 360) (Pegasus reports 0)."""
        v = self.velocity
        return jnp.mod(jnp.rad2deg(jnp.arctan2(v[..., 0], v[..., 1])), 360.0)


def init(params: GpsParams, dtype) -> GpsState:
    return GpsState(bias=jnp.zeros((3,), dtype))


def measure(params: GpsParams, origin: Origin, state: GpsState, truth, sample_dt: Array, n: tuple):
    """``(sample fields, new GpsState)`` from the true state and 9 unit normals ``n``."""
    L = linalg
    p, v = L.split(truth.position), L.split(truth.linear_velocity)
    b = L.split(state.bias)
    root = jnp.sqrt(sample_dt)
    sp = (params.xy_noise_density, params.xy_noise_density, params.z_noise_density)
    rw = (params.xy_random_walk, params.xy_random_walk, params.z_random_walk)
    sv = (params.vxy_noise_density, params.vxy_noise_density, params.vz_noise_density)
    tau = jnp.maximum(params.correlation_time, 1e-9)
    bias = tuple(b[i] + rw[i] * root * n[3 + i] * sample_dt - b[i] * sample_dt / tau for i in range(3))
    pos = tuple(p[i] + sp[i] * root * n[i] + bias[i] for i in range(3))
    vel = tuple(v[i] + sv[i] * root * n[6 + i] for i in range(3))
    lat, lon, alt = geodesy.enu_to_geodetic(*pos, origin.latitude, origin.longitude, origin.altitude)
    lat_gt, lon_gt, alt_gt = geodesy.enu_to_geodetic(*p, origin.latitude, origin.longitude, origin.altitude)
    like = jnp.zeros_like(lat)
    fields = dict(latitude=lat, longitude=lon, altitude=alt, position=pos, velocity=vel,
                  eph=like + params.eph, epv=like + params.epv,
                  speed=jnp.sqrt(vel[0] * vel[0] + vel[1] * vel[1]),
                  fix_type=jnp.zeros_like(lat, jnp.int32) + jnp.asarray(params.fix_type).astype(jnp.int32),
                  satellites_visible=jnp.zeros_like(lat, jnp.int32)
                  + jnp.asarray(params.satellites_visible).astype(jnp.int32),
                  latitude_gt=lat_gt, longitude_gt=lon_gt, altitude_gt=alt_gt)
    return fields, state.replace(bias=bias)
