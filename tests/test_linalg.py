"""quadjax.linalg.pinv, the pseudo-inverse without a factorisation library, against numpy's
float64 SVD pseudo-inverse (any shape and rank of a small matrix), the four Penrose conditions,
finite differences for its gradient, and the compiled program (no custom call)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadjax import calls, linalg

SHAPES = [(4, 4), (4, 6), (4, 8), (4, 3), (3, 5), (6, 4), (1, 4), (4, 1)]


def _of_rank(rng, shape, rank, cond=10.0):
    """A random matrix of ``shape`` and ``rank`` whose nonzero singular values span ``cond``."""
    m, n = shape
    u = np.linalg.qr(rng.normal(size=(m, m)))[0][:, :rank]
    v = np.linalg.qr(rng.normal(size=(n, n)))[0][:, :rank]
    s = np.geomspace(1.0, 1.0 / cond, rank) if rank > 1 else np.ones(1)
    return (u * s) @ v.T * rng.uniform(1e-6, 1e3)  # any overall scale: pinv works on A / max|A|


@pytest.mark.parametrize("shape", SHAPES)
def test_pinv_is_numpys_for_every_rank_float64(shape):
    rng = np.random.default_rng(sum(shape))
    with jax.enable_x64(True):
        for rank in range(0, min(shape) + 1):
            for _ in range(5):
                A = _of_rank(rng, shape, rank) if rank else np.zeros(shape)
                P = np.asarray(linalg.pinv(jnp.asarray(A, jnp.float64)))
                ref = np.linalg.pinv(A)
                scale = max(np.abs(ref).max(), 1e-300)
                np.testing.assert_allclose(P, ref, rtol=0, atol=1e-12 * scale, err_msg=f"rank {rank}")
                # the four Penrose conditions, in float64
                for lhs, rhs in ((A @ P @ A, A), (P @ A @ P, P), ((A @ P).T, A @ P), ((P @ A).T, P @ A)):
                    np.testing.assert_allclose(lhs, rhs, rtol=0, atol=1e-11 * max(np.abs(rhs).max(), 1e-300))


def test_pinv_float32_is_as_accurate_as_the_svd():
    """In float32 the error stays within a few ulp times cond(A), no worse than jnp.linalg.pinv's."""
    rng = np.random.default_rng(0)
    ours, svd = [], []
    for _ in range(100):
        A = rng.normal(size=(4, 6))
        ref, cond = np.linalg.pinv(A), np.linalg.cond(A)
        for out, f in ((ours, linalg.pinv), (svd, jnp.linalg.pinv)):
            out.append(np.abs(np.asarray(f(jnp.asarray(A, jnp.float32))) - ref).max() / np.abs(ref).max() / cond)
    assert max(ours) < 1e-6
    assert max(ours) <= 2.0 * max(svd)


def test_pinv_dtype_follows_its_input():
    assert linalg.pinv(jnp.ones((4, 4), jnp.float32)).dtype == jnp.float32
    with jax.enable_x64(True):
        assert linalg.pinv(jnp.ones((4, 4), jnp.float64)).dtype == jnp.float64


def test_pinv_gradient_is_the_finite_difference():
    """Where the rank holds, d/dA of a scalar of pinv(A) is its central difference (float64); at
    a rank-deficient A (a zero column, as a rotor-out allocation has) the gradient is finite."""
    rng = np.random.default_rng(1)
    W = rng.normal(size=(6, 4))
    with jax.enable_x64(True):
        f = lambda A: jnp.sum(W * linalg.pinv(A)) + jnp.sum(linalg.pinv(A) ** 2)  # noqa: E731
        A = rng.normal(size=(4, 6))
        g = np.asarray(jax.grad(f)(jnp.asarray(A)))
        h = 1e-6
        fd = np.zeros_like(A)
        for idx in np.ndindex(*A.shape):
            e = np.zeros_like(A)
            e[idx] = h
            fd[idx] = (f(jnp.asarray(A + e)) - f(jnp.asarray(A - e))) / (2 * h)
        np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-8)
        np.testing.assert_allclose(g, np.asarray(jax.grad(lambda A: jnp.sum(W * jnp.linalg.pinv(A))
                                                          + jnp.sum(jnp.linalg.pinv(A) ** 2))(jnp.asarray(A))),
                                   rtol=1e-8, atol=1e-10)
        A[:, 2] = 0.0  # rank 3 of 4 rows: the rotor-out case
        g = np.asarray(jax.grad(f)(jnp.asarray(A)))
        assert np.all(np.isfinite(g))


def test_vmapped_pinv_compiles_without_a_custom_call():
    """The point of it: per-world pseudo-inverses with no LAPACK kernel in the program (those
    deadlocked when two ran at once on a CPU: quadjax.calls.concurrent_safe)."""
    As = jnp.asarray(np.random.default_rng(2).normal(size=(64, 4, 6)), jnp.float32)
    ours = jax.jit(jax.vmap(linalg.pinv)).lower(As).compile()
    svd = jax.jit(jax.vmap(jnp.linalg.pinv)).lower(As).compile()
    if jax.devices()[0].platform == "cpu":
        assert not calls.concurrent_safe(svd)  # the check itself sees LAPACK
    assert calls.concurrent_safe(ours)


def test_pinv_refuses_what_it_is_not_for():
    with pytest.raises(ValueError, match="takes a matrix"):
        linalg.pinv(jnp.ones((2, 3, 4)))
    with pytest.raises(ValueError, match="small matrices"):
        linalg.pinv(jnp.ones((4, 100)))
