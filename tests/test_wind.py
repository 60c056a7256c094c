"""The gust process and its counter-based noise (quadjax.wind)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from quadjax import wind


def test_threefry_matches_random123_and_jax():
    # Random123's known-answer vector for Threefry-2x32-20 (kat_vectors: threefry2x32_20)
    a, b = wind.threefry2x32(jnp.uint32(0x13198A2E), jnp.uint32(0x03707344),
                             jnp.uint32(0x243F6A88), jnp.uint32(0x85A308D3))
    assert (int(a), int(b)) == (0xC4923A9C, 0x483DF7A0)
    from jax.extend.random import threefry_2x32

    rng = np.random.default_rng(0)
    key = jnp.asarray(rng.integers(0, 2**32, 2, dtype=np.uint64).astype(np.uint32))
    count = jnp.asarray(rng.integers(0, 2**32, 64, dtype=np.uint64).astype(np.uint32))
    ref = np.asarray(threefry_2x32(key, count))
    x0, x1 = wind.threefry2x32(key[0], key[1], count[:32], count[32:])
    np.testing.assert_array_equal(np.concatenate([np.asarray(x0), np.asarray(x1)]), ref)


def test_gust_noise_is_standard_normal_and_independent():
    keys = jax.random.split(jax.random.PRNGKey(4), 4000)
    z = jax.vmap(lambda k: jax.vmap(lambda c: jnp.stack(wind.normals(k, c, jnp.float32)))(jnp.arange(50)))(keys)
    z = np.asarray(z).reshape(-1, 3)  # 200,000 draws per axis
    np.testing.assert_allclose(z.mean(axis=0), 0.0, atol=0.01)
    np.testing.assert_allclose(z.std(axis=0), 1.0, atol=0.01)
    np.testing.assert_allclose(np.corrcoef(z.T) - np.eye(3), 0.0, atol=0.01)
    # successive steps of one world are uncorrelated
    per_world = np.asarray(z).reshape(4000, 50, 3)
    lag1 = np.mean(per_world[:, 1:] * per_world[:, :-1])
    assert abs(lag1) < 0.01


def test_gust_keeps_its_stationary_spread_and_correlation_time():
    """The exact discretisation keeps std and the autocorrelation exp(-lag / tau)."""
    dt, tau, std = 0.004, 0.5, 0.8
    keys = jax.random.split(jax.random.PRNGKey(1), 2000)

    def fly(k):
        w = wind.Wind.create(gust_std=std, gust_time_constant=tau, key=k)

        def body(w, _):
            return wind.step(w, jnp.float32(dt)), w.gust

        return jax.lax.scan(body, w, None, length=500)[1]

    g = np.asarray(jax.jit(jax.vmap(fly))(keys))  # (worlds, steps, 3)
    np.testing.assert_allclose(g.std(axis=(0, 2)).mean(), std, rtol=0.03)
    lag = 125  # 0.5 s = tau
    rho = np.mean(g[:, lag:] * g[:, :-lag]) / std**2
    np.testing.assert_allclose(rho, np.exp(-lag * dt / tau), atol=0.03)
