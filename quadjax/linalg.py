"""Small fixed-size vector algebra, written out per component.

A vehicle's state is a handful of 3-vectors, a quaternion and a few rotor speeds. Under ``vmap``
(thousands of worlds) ``jnp.dot``, ``jnp.sum``, ``jnp.max`` or ``R @ v`` on such tiny axes become
batched dots and reductions, and XLA launches each as its own GPU kernel: a closed-loop step then
costs dozens of kernel launches and as many round trips of the batch through memory. The same
operations written as explicit sums of components are elementwise, so XLA fuses a whole step
(controller, allocation, physics, bookkeeping) into very few kernels. Values are the same up to
the order of the additions (a few ulp).

Use these for arrays whose reduced axis has a static size of a few elements (3-vectors, 3x3
matrices, quaternions, rotor arrays); for anything large use ``jnp``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

Array = jax.Array

#: Above this many elements the helpers fall back to ``jnp`` reductions.
MAX_UNROLL = 64


def _flat(x: Array) -> Array:
    return jnp.reshape(jnp.asarray(x), (-1,))


def total(x: Array) -> Array:
    """Sum of all elements of a small array."""
    x = _flat(x)
    if x.shape[0] == 0:
        return jnp.zeros((), x.dtype)
    if x.shape[0] > MAX_UNROLL:
        return jnp.sum(x)
    out = x[0]
    for i in range(1, x.shape[0]):
        out = out + x[i]
    return out


def amax(x: Array) -> Array:
    """Largest element of a small, non-empty array."""
    x = _flat(x)
    if x.shape[0] > MAX_UNROLL:
        return jnp.max(x)
    out = x[0]
    for i in range(1, x.shape[0]):
        out = jnp.maximum(out, x[i])
    return out


def amin(x: Array) -> Array:
    """Smallest element of a small, non-empty array."""
    return -amax(-jnp.asarray(x))


def any_true(x: Array) -> Array:
    """Whether any element of a small boolean array is true."""
    x = _flat(x)
    if x.shape[0] == 0:
        return jnp.asarray(False)
    if x.shape[0] > MAX_UNROLL:
        return jnp.any(x)
    out = x[0]
    for i in range(1, x.shape[0]):
        out = out | x[i]
    return out


def dot(a: Array, b: Array) -> Array:
    """``a . b`` of two small vectors of the same length."""
    return total(jnp.asarray(a) * jnp.asarray(b))


def norm(v: Array) -> Array:
    """Euclidean norm of a small vector (its gradient at 0 is NaN, as ``jnp.linalg.norm``'s)."""
    return jnp.sqrt(dot(v, v))


def normalize(v: Array, eps: float = 1e-12) -> Array:
    """``v / |v|``, finite with a finite gradient at ``v = 0`` (the norm is floored at ``eps``)."""
    return v / jnp.sqrt(jnp.maximum(dot(v, v), eps * eps))


def matvec(M: Array, v: Array) -> Array:
    """``M @ v`` for a small matrix ``M`` (rows x len(v))."""
    return jnp.stack([dot(M[i], v) for i in range(M.shape[0])])


def rmatvec(M: Array, v: Array) -> Array:
    """``M.T @ v`` for a small matrix ``M``."""
    return jnp.stack([dot(M[:, i], v) for i in range(M.shape[1])])


def all_finite(tree) -> Array:
    """Whether every floating-point leaf of ``tree`` is finite (one fused test, no reductions).

    A sum is finite exactly when no term is NaN or infinite, unless finite terms overflow (beyond
    ~3e38 in float32), which is as good a sign of divergence.
    """
    parts = [total(x) for x in jax.tree_util.tree_leaves(tree)
             if jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating) and jnp.size(x) > 0]
    if not parts:
        return jnp.asarray(True)
    s = parts[0]
    for p in parts[1:]:
        s = s + p.astype(s.dtype)
    return jnp.isfinite(s)
