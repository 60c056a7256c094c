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
PINV = jax.jit(linalg.pinv)  # for the loops: compiled once per shape and dtype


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
                P = np.asarray(PINV(jnp.asarray(A, jnp.float64)))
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
        for out, f in ((ours, PINV), (svd, jax.jit(jnp.linalg.pinv))):
            out.append(np.abs(np.asarray(f(jnp.asarray(A, jnp.float32))) - ref).max() / np.abs(ref).max() / cond)
    assert max(ours) < 1e-6
    assert max(ours) <= 2.0 * max(svd)


def test_pinv_dtype_follows_its_input():
    assert linalg.pinv(jnp.ones((4, 4), jnp.float32)).dtype == jnp.float32
    with jax.enable_x64(True):
        assert linalg.pinv(jnp.ones((4, 4), jnp.float64)).dtype == jnp.float64


def _central(f, A, dA, h=1e-6):
    return (f(jnp.asarray(A + h * dA)) - f(jnp.asarray(A - h * dA))) / (2 * h)


def test_pinv_gradient_is_the_finite_difference():
    """Where the rank holds, d/dA of a scalar of pinv(A) is its central difference (float64) and
    the SVD pseudo-inverse's gradient."""
    rng = np.random.default_rng(1)
    W = rng.normal(size=(6, 4))
    with jax.enable_x64(True):
        f = lambda A: jnp.sum(W * linalg.pinv(A)) + jnp.sum(linalg.pinv(A) ** 2)  # noqa: E731
        f_svd = lambda A: jnp.sum(W * jnp.linalg.pinv(A)) + jnp.sum(jnp.linalg.pinv(A) ** 2)  # noqa: E731
        A = rng.normal(size=(4, 6))
        g = np.asarray(jax.grad(f)(jnp.asarray(A)))
        for _ in range(3):  # directional derivatives along random directions
            d = rng.normal(size=A.shape)
            np.testing.assert_allclose(np.sum(g * d), _central(f, A, d), rtol=1e-6)
        np.testing.assert_allclose(g, np.asarray(jax.grad(f_svd)(jnp.asarray(A))), rtol=1e-8, atol=1e-10)


@pytest.mark.parametrize("case", ["rank 3 of 4x6", "zero column of 4x4", "duplicate rows", "zero matrix", "tall 6x4 rank 2"])
def test_pinv_gradient_at_a_rank_deficient_matrix(case):
    """At a rank-deficient A (a rotor-out allocation: a zero column) the gradient is finite, and
    along a direction that keeps the rank (A = U V moved by dU V + U dV) it is the central
    difference (float64)."""
    rng = np.random.default_rng(2)
    shape, rank = {"rank 3 of 4x6": ((4, 6), 3), "zero column of 4x4": ((4, 4), 3), "duplicate rows": ((4, 6), 3),
                   "zero matrix": ((4, 6), 0), "tall 6x4 rank 2": ((6, 4), 2)}[case]
    U, V = rng.normal(size=(shape[0], rank)), rng.normal(size=(rank, shape[1]))
    if case == "zero column of 4x4":
        V[:, 2] = 0.0
    if case == "duplicate rows":
        U = np.concatenate([U[:3], U[:1]])
    dU, dV = rng.normal(size=U.shape), rng.normal(size=V.shape)
    if case == "zero column of 4x4":
        dV[:, 2] = 0.0
    W = rng.normal(size=shape[::-1])
    with jax.enable_x64(True):
        f = lambda A: jnp.sum(W * linalg.pinv(A))  # noqa: E731
        A = U @ V
        g = np.asarray(jax.grad(f)(jnp.asarray(A)))
        assert np.all(np.isfinite(g))
        if rank:
            h = 1e-6
            moved = lambda t: jnp.sum(W * linalg.pinv(jnp.asarray((U + t * dU) @ (V + t * dV))))  # noqa: E731
            fd = (moved(h) - moved(-h)) / (2 * h)
            np.testing.assert_allclose(np.sum(g * (dU @ V + U @ dV)), fd, rtol=1e-6)


def test_rotor_out_table_gradient_matches_the_svds():
    """The rotor-out table of a quadrotor (three rotors left: rank 3 matrices) differentiated with
    respect to the thrust coefficient: finite, and the SVD pseudo-inverse's (float64)."""
    import quadjax as qj
    from quadjax.vehicle import allocation_matrix, fault_table

    with jax.enable_x64(True):
        v = qj.astype(qj.IRIS, jnp.float64)

        def loss(k):
            A = allocation_matrix(v.replace(thrust_coefficient=k * jnp.ones(4)))
            return sum(jnp.sum(P[:, 0]) for P in fault_table(A, jnp)[0])

        k = jnp.asarray(float(np.asarray(v.thrust_coefficient)[0]))
        ours = jax.grad(loss)(k)
        original = linalg.pinv
        try:
            linalg.pinv = jnp.linalg.pinv  # the table as it was computed with the SVD
            svd = jax.grad(loss)(k)
        finally:
            linalg.pinv = original
        assert np.isfinite(float(ours))
        np.testing.assert_allclose(float(ours), float(svd), rtol=1e-9)


def test_pinv_of_badly_scaled_rows():
    """Allocation-like rows of very different sizes (thrust 1e-5, torques 1e-6, yaw down to 1e-10):
    numpy's float64 pseudo-inverse, to within float64 rounding times the condition number."""
    rng = np.random.default_rng(3)
    with jax.enable_x64(True):
        for yaw in (1e-6, 1e-8, 1e-10):
            A = rng.normal(size=(4, 6)) * np.array([1e-5, 1e-6, 1e-6, yaw])[:, None]
            ref = np.linalg.pinv(A)
            got = np.asarray(linalg.pinv(jnp.asarray(A)))
            np.testing.assert_allclose(got, ref, rtol=0, atol=1e-14 * np.linalg.cond(A) * np.abs(ref).max())


def test_pinv_of_non_finite_input_is_nan():
    """A NaN or inf entry gives NaN everywhere (never a silent zero allocation)."""
    for bad in (np.nan, np.inf):
        A = np.ones((4, 6), np.float32)
        A[1, 2] = bad
        assert np.all(np.isnan(np.asarray(linalg.pinv(jnp.asarray(A)))))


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
        linalg.pinv(jnp.ones((4, linalg.PINV_MAX + 1)))
    assert linalg.pinv(jnp.ones((0, 4))).shape == (4, 0)  # an empty matrix: its empty transpose
