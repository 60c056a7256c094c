"""The magnetometer: the World Magnetic Model's field, rotated into the body frame, with noise
and a Gauss–Markov bias.

The Earth's field comes from a maintained WMM implementation (``pygeomag``, WMM2025), evaluated
on the host when the sensor suite is built (:func:`field_table`): the field at the origin and its
gradient along east, north and up (central differences over +-1 km), so the jitted step
evaluates ``B(p) = B0 + J p`` at the vehicle's position (ENU, gauss). Over +-10 km the linear map
follows the WMM to ~1e-5 G (``tests/test_sensors.py`` checks two locations). The sample, per axis::

    m = R^T B(p) + b + (sigma / sqrt(dt_s)) n,     b: Gauss–Markov (random walk, tau)

in the body frame FLU, gauss. (Pegasus interpolates WMM2018's 10-degree tables bilinearly,
latitude clipped to +-60 degrees.)
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from quadjax import geodesy, linalg, noise
from quadjax._pytree import pytree_dataclass, static_field

Array = jax.Array

STREAM = 5

#: WMM epoch used when no date is given (decimal year): results do not change with the clock.
DEFAULT_DATE = 2025.0


@pytree_dataclass
class MagnetometerParams:
    """Noise density (G/sqrt(Hz)), bias random walk (G/s/sqrt(Hz)) and correlation time (s):
    Pegasus' / PX4 SITL's defaults; ``field`` (3,) and ``gradient`` (3, 3), the Earth's field at the
    origin (ENU, gauss) and its derivative ``dB_i / dp_j`` (G/m), from :func:`field_table`
    (:func:`from_wmm` builds the whole set: ``from_wmm(origin, noise_density=1e-3)``); ``rate`` in Hz.
    A suite whose origin changes needs its field tabulated again."""

    field: Array
    gradient: Array
    noise_density: Array = 0.4e-3
    random_walk: Array = 6.4e-6
    bias_correlation_time: Array = 600.0
    rate: float = static_field(default=250.0)


def from_wmm(origin=None, date: float = DEFAULT_DATE, **noise_and_rate) -> MagnetometerParams:
    """Magnetometer parameters with the WMM's field tabulated about ``origin`` (default: Pegasus'
    Lisbon origin) on ``date``; ``noise_and_rate`` override the other fields."""
    if origin is None:
        from quadjax.sensors.gps import Origin

        origin = Origin()
    field, gradient = field_table(origin, date)
    return MagnetometerParams(field=field, gradient=gradient, **noise_and_rate)


@pytree_dataclass
class MagnetometerState:
    """The bias (FLU, gauss)."""

    bias: Array


@pytree_dataclass
class MagnetometerSample:
    """``magnetic_field`` in the body frame FLU (gauss); ``new``."""

    magnetic_field: Array
    new: Array

    def get_magnetic_field_frd(self) -> Array:
        m = self.magnetic_field
        return jnp.stack([m[..., 0], -m[..., 1], -m[..., 2]], -1)


def wmm_field(latitude: float, longitude: float, altitude: float, date: float = DEFAULT_DATE) -> np.ndarray:
    """The WMM field (ENU, gauss) at a geodetic point (degrees, m), from ``pygeomag``."""
    try:
        from pygeomag import GeoMag
    except ImportError as exc:  # pragma: no cover - a declared dependency
        raise ImportError("the magnetometer needs pygeomag (pip install pygeomag)") from exc
    r = _model(GeoMag).calculate(glat=float(latitude), glon=float(longitude), alt=float(altitude) / 1000.0,
                                  time=float(date), allow_date_outside_lifespan=True)
    north, east, down = r.x, r.y, r.z  # nT
    return np.array([east, north, -down]) * 1e-5  # 1 G = 1e5 nT


@functools.cache
def _model(cls):
    """One ``GeoMag`` per class (it parses its coefficient file when built; it is immutable)."""
    return cls()


def field_table(origin, date: float = DEFAULT_DATE, step: float = 1000.0) -> tuple[np.ndarray, np.ndarray]:
    """``(field, gradient)`` of the WMM about ``origin`` (ENU, gauss; G/m): central differences
    over +-``step`` m along east, north and up."""
    lat0, lon0, h0 = (float(np.asarray(origin.latitude)), float(np.asarray(origin.longitude)),
                      float(np.asarray(origin.altitude)))
    b0 = wmm_field(lat0, lon0, h0, date)
    grad = np.zeros((3, 3))
    for j in range(3):
        d = np.zeros(3)
        d[j] = step
        pts = [geodesy.enu_to_geodetic(*(s * d), lat0, lon0, h0) for s in (1.0, -1.0)]
        plus, minus = (wmm_field(float(a), float(b), float(c), date) for a, b, c in pts)
        grad[:, j] = (plus - minus) / (2.0 * step)
    return b0, grad


def init(params: MagnetometerParams, dtype) -> MagnetometerState:
    return MagnetometerState(bias=jnp.zeros((3,), dtype))


def measure(params: MagnetometerParams, state: MagnetometerState, truth, sample_dt: Array, n: tuple):
    """``(sample fields, new MagnetometerState)`` from the true state and 6 unit normals ``n``."""
    L = linalg
    p = L.split(truth.position)
    b0, grad = L.split(params.field), L.split(params.gradient)
    field = tuple(b0[i] + L.vdot(grad[i], p) for i in range(3))
    R = L.rotation(L.split(truth.attitude))
    body = L.rotate_back(R, field)
    bias = tuple(noise.gauss_markov(b, params.random_walk, params.bias_correlation_time, sample_dt, z)
                 for b, z in zip(L.split(state.bias), n[3:6]))
    sigma = params.noise_density / jnp.sqrt(sample_dt)
    m = tuple(body[i] + bias[i] + sigma * n[i] for i in range(3))
    return dict(magnetic_field=m), state.replace(bias=bias)
