"""Wind: a constant mean plus a gust process, as explicit-key pure functions.

The gust is a first-order Gauss–Markov (Ornstein–Uhlenbeck) process per world axis with
stationary standard deviation ``gust_std`` and correlation time ``gust_time_constant``, stepped
with its exact discretisation::

    g_{k+1} = a g_k + gust_std * sqrt(1 - a^2) * n_k,    a = exp(-dt / tau),  n_k ~ N(0, I)

The wind acts through the vehicle's linear drag, which uses the air-relative velocity
``R^T (v - wind)`` (see :func:`quadjax.vehicle.body_wrench`): with the Iris' drag coefficients a
5 m/s wind pushes with about 2.5 N along body x.

Noise: counter-based, from the world's PRNG key and the step counter ``k``
(:func:`quadjax.noise.normals`, stream 0): the same numbers in the array loop, the fused loop and
the Pallas kernel; the key itself never changes and no key is split per step.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from quadjax import linalg, noise
from quadjax.noise import threefry2x32  # noqa: F401  (re-exported: the wind's generator)
from quadjax._pytree import pytree_dataclass

Array = jax.Array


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
        """Wind with the gust drawn from its stationary distribution (needs ``key`` if gusty).

        Concrete values are checked (``ValueError`` naming the field): ``mean`` and ``gust_std`` a
        number or 3, finite, ``gust_std >= 0``, ``gust_time_constant`` a finite number > 0.
        """
        _check(mean=mean, gust_std=gust_std, gust_time_constant=gust_time_constant)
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


def _check(**fields) -> None:
    """Refuse non-physical concrete wind parameters, naming the field (traced ones are skipped)."""
    for name, value in fields.items():
        if any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(value)):
            continue
        try:
            x = np.asarray(value, dtype=float)
        except (TypeError, ValueError):
            raise TypeError(f"Wind.create: {name} must be numbers; got {value!r}") from None
        shapes = [()] if name == "gust_time_constant" else [(), (3,)]
        if x.shape not in shapes:
            raise ValueError(f"Wind.create: {name} must be {'a number' if len(shapes) == 1 else 'a number or 3'}; "
                             f"got shape {x.shape}")
        if not np.all(np.isfinite(x)):
            raise ValueError(f"Wind.create: {name} must be finite; got {value!r}")
        if name == "gust_std" and np.any(x < 0):
            raise ValueError(f"Wind.create: gust_std must be >= 0 (m/s); got {value!r}")
        if name == "gust_time_constant" and not x > 0:
            raise ValueError(f"Wind.create: gust_time_constant must be > 0 (s); got {value!r}")


def normals(key, count: Array, dtype) -> tuple[Array, Array, Array]:
    """Three independent standard normals for step ``count`` of ``key`` (stream 0 of
    :func:`quadjax.noise.normals`)."""
    return noise.normals(key, count, dtype, n=3, stream=0)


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
