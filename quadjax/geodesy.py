"""Local ENU <-> geodetic coordinates about an origin, on the WGS84 ellipsoid.

:func:`enu_to_geodetic` maps a local ENU offset (m) about ``(lat0, lon0, h0)`` to latitude,
longitude (degrees) and height (m) with the ellipsoid's radii of curvature at the origin::

    lat = lat0 + (n - e^2 tan(lat0) / (2 (N + h0))) / (M + h0)
    lon = lon0 + e / ((N + h0) cos lat)
    h   = h0 + u + (e^2 + n^2) / (2 sqrt(M N))        (the tangent plane rising off the ellipsoid)

``M`` and ``N`` are the meridian and prime-vertical radii; the ``e^2`` term and the cosine at the
new latitude are the second-order terms of the tangent plane's curvature. Against the exact ECEF
route (pymap3d's ``enu2geodetic``), the error is below 1e-5 m at 100 m, ~2 cm at 5 km and ~15 cm at
10 km (``tests/test_sensors.py``), so the map is meant for flights within ~10 km of the origin. (Pegasus
uses PX4's azimuthal-equidistant projection on a 6,353 km sphere, 0.2 % off in latitude.)
Elementwise: arrays or component scalars. In float32, degrees near 40 deg resolve ~4e-6 degrees
(~0.4 m); estimators should use the local ENU position the GPS sample also carries.
"""

from __future__ import annotations

import math

import jax.numpy as jnp

#: WGS84 semi-major axis (m) and first eccentricity squared.
WGS84_A = 6378137.0
WGS84_E2 = 6.69437999014e-3


def radii(lat_deg: float) -> tuple[float, float]:
    """``(M, N)``: meridian and prime-vertical radii of curvature (m) at latitude ``lat_deg``."""
    s = math.sin(math.radians(lat_deg))
    w = math.sqrt(1.0 - WGS84_E2 * s * s)
    return WGS84_A * (1.0 - WGS84_E2) / w**3, WGS84_A / w


def enu_to_geodetic(east, north, up, lat0, lon0, h0):
    """``(latitude_deg, longitude_deg, height_m)`` of the ENU offset about the origin
    (``lat0``, ``lon0`` in degrees, ``h0`` in m; traceable in the offsets and the origin)."""
    lat0r = jnp.deg2rad(lat0)
    s = jnp.sin(lat0r)
    w = jnp.sqrt(1.0 - WGS84_E2 * s * s)
    m = WGS84_A * (1.0 - WGS84_E2) / (w * w * w)
    n = WGS84_A / w
    lat = lat0 + jnp.rad2deg((north - 0.5 * east * east * jnp.tan(lat0r) / (n + h0)) / (m + h0))
    lon = lon0 + jnp.rad2deg(east / ((n + h0) * jnp.cos(jnp.deg2rad(lat))))
    h = h0 + up + (east * east + north * north) / (2.0 * jnp.sqrt(m * n))
    return lat, lon, h
