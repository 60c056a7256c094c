"""Wind: a constant mean plus a gust process, as explicit-key pure functions.

The gust is a first-order Gauss–Markov (Ornstein–Uhlenbeck) process per world axis with
stationary standard deviation ``gust_std`` and correlation time ``gust_time_constant``, stepped
with its exact discretisation::

    g_{k+1} = a g_k + gust_std * sqrt(1 - a^2) * n_k,    a = exp(-dt / tau),  n_k ~ N(0, I)

The wind acts through the vehicle's linear drag, which uses the air-relative velocity
``R^T (v - wind)`` (see :func:`quadjax.vehicle.body_wrench`): with the Iris' drag coefficients a
5 m/s wind pushes with about 2.5 N along body x.

Noise: counter-based, from the world's PRNG key. ``n_k`` is the Box–Muller transform of
Threefry-2x32 (20 rounds, Salmon et al. 2011; the generator behind ``jax.random``) of the key and
the step counter ``k``, written in elementwise ``uint32`` arithmetic (:func:`threefry2x32`). The
same function therefore runs in the array loop, the fused loop and inside the Pallas kernel, where
``jax.random`` does not lower, and every path draws the same numbers; the key itself never
changes and no key is split per step.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from quadjax import linalg
from quadjax._pytree import pytree_dataclass

Array = jax.Array

_ROTATIONS = ((13, 15, 26, 6), (17, 29, 16, 24))


@pytree_dataclass
class Wind:
    """Wind parameters (world frame ENU, m/s), the gust process' state, its PRNG key (a
    ``jax.random.PRNGKey``, two ``uint32`` words) and the step counter of its noise."""

    mean: Array
    gust_std: Array
    gust_time_constant: Array
    gust: Array
    key: Array
    count: Array | None = None

    @classmethod
    def create(cls, mean=(0.0, 0.0, 0.0), gust_std=(0.0, 0.0, 0.0), gust_time_constant=2.0,
               key: Array | None = None, dtype=None) -> "Wind":
        """Wind with the gust drawn from its stationary distribution (needs ``key`` if gusty)."""
        dtype = dtype or jnp.result_type(float)
        mean = jnp.broadcast_to(jnp.asarray(mean, dtype), (3,))
        std = jnp.broadcast_to(jnp.asarray(gust_std, dtype), (3,))
        tau = jnp.asarray(gust_time_constant, dtype)
        if key is None:
            key = jax.random.PRNGKey(0)
        key, sub = jax.random.split(key)
        gust = std * jax.random.normal(sub, (3,), dtype)
        return cls(mean=mean, gust_std=std, gust_time_constant=tau, gust=gust, key=key,
                   count=jnp.zeros((), jnp.int32))

    @property
    def velocity(self) -> Array:
        """Current wind velocity (world frame; components in the fused loops)."""
        form = linalg.form_of(self.gust)
        return form(linalg.vadd(linalg.split(self.mean), linalg.split(self.gust)))


def _rotl(x: Array, s: int) -> Array:
    return (x << jnp.uint32(s)) | (x >> jnp.uint32(32 - s))


def threefry2x32(k0: Array, k1: Array, x0: Array, x1: Array) -> tuple[Array, Array]:
    """Threefry-2x32 with 20 rounds of the key ``(k0, k1)`` and counter ``(x0, x1)``, elementwise
    on ``uint32`` (the block cipher of ``jax.random``'s default generator)."""
    u = jnp.uint32
    k0, k1, x0, x1 = (jnp.asarray(v).astype(u) for v in (k0, k1, x0, x1))
    ks = (k0, k1, k0 ^ k1 ^ u(0x1BD11BDA))
    x0, x1 = x0 + ks[0], x1 + ks[1]
    for r in range(5):
        for s in _ROTATIONS[r % 2]:
            x0 = x0 + x1
            x1 = _rotl(x1, s) ^ x0
        x0 = x0 + ks[(r + 1) % 3]
        x1 = x1 + ks[(r + 2) % 3] + u(r + 1)
    return x0, x1


def _uniform(bits: Array, dtype) -> Array:
    """The top 24 bits as a uniform on the open interval (0, 1)."""
    top = (bits >> jnp.uint32(8)).astype(jnp.int32)  # < 2^24: the same value as a signed integer
    return (top.astype(dtype) + 0.5) * (2.0 ** -24)


def normals(key, count: Array, dtype) -> tuple[Array, Array, Array]:
    """Three independent standard normals for step ``count`` of ``key`` (Box–Muller)."""
    if hasattr(key, "dtype") and jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key):
        key = jax.random.key_data(key)  # a typed key: its raw uint32 words
    k = linalg.split(key)
    c = jnp.asarray(count).astype(jnp.uint32)
    out = []
    for block in range(2):
        a, b = threefry2x32(k[0], k[1], c, jnp.uint32(block))
        r = jnp.sqrt(-2.0 * jnp.log(_uniform(a, dtype)))
        angle = (2.0 * math.pi) * _uniform(b, dtype)
        out += [r * jnp.cos(angle), r * jnp.sin(angle)]
    return tuple(out[:3])


def step(wind: Wind, dt: Array) -> Wind:
    """Advance the gust process by ``dt`` (pure; the noise of step ``wind.count``).

    Arrays or component tuples (:mod:`quadjax.linalg`), the result in the form of ``wind.gust``.
    """
    gust, std = linalg.split(wind.gust), linalg.split(wind.gust_std)
    count = jnp.zeros((), jnp.int32) if wind.count is None else wind.count
    a = jnp.exp(-dt / jnp.maximum(wind.gust_time_constant, 1e-6))
    noise = normals(wind.key, count, jnp.result_type(gust[0]))
    scale = jnp.sqrt(jnp.maximum(1.0 - a * a, 0.0))
    new = tuple(a * gust[i] + std[i] * scale * noise[i] for i in range(3))
    return wind.replace(gust=linalg.form_of(wind.gust)(new), count=count + 1)
