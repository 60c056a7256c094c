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

from quadjax.trig import sincos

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


def runtime_one(positive):
    """``positive / positive`` for a positive, finite ``positive``: exactly 1, but known only at run
    time (XLA cannot fold it) and a constant to differentiation; the divisor of XLA CPU fusion
    boundaries (:func:`materialize`, ``quadjax.noise``). None where no boundary applies: on other
    backends, and for a concrete ``positive`` (eager code has no fusion, and XLA would fold a
    known divisor)."""
    if jax.default_backend() != "cpu" or not isinstance(positive, jax.core.Tracer):
        return None
    return jax.lax.stop_gradient(positive / positive)


def materialize(tree, dt):
    """``tree`` unchanged, but computed once on XLA's CPU backend.

    XLA's CPU fusion recomputes a chain of cheap elementwise operations (additions, multiplications,
    selects) inside every fused loop that reads its result, instead of storing it once; a division
    it counts as expensive and does not repeat. Each floating leaf is divided by ``dt / dt``:
    exactly 1 for the positive, finite time step every loop has, and a value known only at run time,
    so XLA cannot fold it. (In a small program XLA may still rewrite the division by a scalar as a
    multiplication; in the batched loop it keeps it, which ``tests/test_fused.py`` checks on the
    compiled fused loop.) The values are unchanged to the last bit (signed zeros, infinities and
    NaNs included; subnormals flush to zero, as in all of XLA's CPU arithmetic), and so are the
    derivatives (the divisor is a constant to differentiation). Whether a boundary pays is measured,
    not assumed (storing and reloading a value costs memory traffic; recomputing a short chain can
    be cheaper): the stages call it on the controller's wrench, read by every rotor's allocation
    row, and on the engine's rotation (``docs/monte_carlo.md`` has what each saves). It does nothing
    on other backends (a GPU's XLA and the Pallas kernel handle the step differently), to
    non-floating leaves, and for a concrete ``dt`` (eager code has no fusion, and XLA would fold a known
    divisor): the boundary needs the model passed to the compiled function as an argument, as
    :func:`quadjax.batch.rollout` and :func:`quadjax.montecarlo.run` pass it.
    """
    one = runtime_one(dt)
    if one is None:
        return tree

    def leaf(x):
        if not jnp.issubdtype(jnp.result_type(x), jnp.floating):
            return x
        return x / one.astype(jnp.result_type(x))

    return jax.tree_util.tree_map(leaf, tree)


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


# ------------------------------------------------------------------------- component form
# The stages of the closed loop (controller, allocation, rotor lag, wrench, rigid step, metrics)
# are written on *components*: a 3-vector is a tuple of three scalars, a quaternion a tuple of
# four, a rotor array a tuple of n. Written so, a stage is nothing but elementwise arithmetic on
# its scalars, and the same function runs
#
# * on one world's ``(3,)`` arrays (its inputs are split with :func:`split`, its outputs joined
#   with :func:`join`), vmapped over a batch: the generic loop;
# * on a carry whose leaves are already split, vmapped, each scalar a ``(B,)`` array: the fused
#   loop, which XLA compiles into a few loop fusions per step;
# * inside a Pallas kernel, each scalar a block of worlds in registers.
#
# Same function, same operations in the same order: the three give the same values.


def split(x):
    """A small array as nested tuples of scalars along its axes (a tuple is returned as it is).

    ``(3,)`` -> 3-tuple; ``(n, 3)`` -> n 3-tuples; a scalar stays a scalar.
    """
    if isinstance(x, (tuple, list)):
        return tuple(x)
    x = jnp.asarray(x)
    if x.ndim == 0:
        return x
    return tuple(split(x[i]) for i in range(x.shape[0]))


def join(t):
    """The array of nested component tuples (the inverse of :func:`split`)."""
    if isinstance(t, (tuple, list)):
        return jnp.stack([join(x) for x in t])
    return jnp.asarray(t)


def vadd(a, b):
    return tuple(x + y for x, y in zip(a, b))


def vsub(a, b):
    return tuple(x - y for x, y in zip(a, b))


def vscale(s, a):
    return tuple(s * x for x in a)


def vdot(a, b):
    """``a . b``, summed left to right."""
    out = a[0] * b[0]
    for x, y in zip(a[1:], b[1:]):
        out = out + x * y
    return out


def vcross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def vnormalize(v, eps: float = 1e-12):
    """``v / max(|v|, eps)``: finite, with a finite gradient, at ``v = 0`` (as :func:`normalize`)."""
    inv = 1.0 / jnp.sqrt(jnp.maximum(vdot(v, v), eps * eps))
    return tuple(x * inv for x in v)


def unit(v):
    """``v / |v|`` (components); NaN for ``v = 0``, so that a degenerate quaternion is flagged as
    non-finite downstream rather than flown.

    Written ``1 / sqrt(max(|v|^2, 0))``, which XLA turns into ``rsqrt``: its CPU fusion emitter
    computes the inverse square root of a plain sum one element at a time, but vectorises it behind
    a ``maximum`` (the same values: ``|v|^2 >= 0``, and NaN stays NaN).
    """
    inv = 1.0 / jnp.sqrt(jnp.maximum(vdot(v, v), 0.0))
    return tuple(x * inv for x in v)


def vsum(a):
    out = a[0]
    for x in a[1:]:
        out = out + x
    return out


def vmax(a):
    out = a[0]
    for x in a[1:]:
        out = jnp.maximum(out, x)
    return out


def vany(a):
    out = a[0]
    for x in a[1:]:
        out = out | x
    return out


def rotation(q):
    """Rows of ``R`` (body FLU -> world ENU) of a unit quaternion ``q = (x, y, z, w)``."""
    x, y, z, w = q
    return (
        (1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)),
        (2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)),
        (2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)),
    )


def column(R, j):
    """Column ``j`` of a matrix given by its rows."""
    return (R[0][j], R[1][j], R[2][j])


def rotate(R, v):
    """``R @ v``."""
    return tuple(vdot(R[i], v) for i in range(3))


def rotate_back(R, v):
    """``R.T @ v``."""
    return tuple(vdot(column(R, i), v) for i in range(3))


def quat_multiply(a, b):
    """Hamilton product of ``(x, y, z, w)`` quaternions."""
    x1, y1, z1, r1 = a
    x2, y2, z2, r2 = b
    return (r1 * x2 + x1 * r2 + y1 * z2 - z1 * y2,
            r1 * y2 - x1 * z2 + y1 * r2 + z1 * x2,
            r1 * z2 + x1 * y2 - y1 * x2 + z1 * r2,
            r1 * r2 - x1 * x2 - y1 * y2 - z1 * z2)


def safe_sqrt(x):
    """``sqrt(max(x, 0))`` with gradient 0 (not inf or NaN) at and below zero; NaN stays NaN (a
    NaN thrust must not become a silent 0 rad/s)."""
    positive = x > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, x, 1.0)), jnp.where(jnp.isnan(x), x, 0.0))


def softplus(x, sharpness):
    """``log(1 + exp(sharpness x)) / sharpness``: a smooth ``max(x, 0)``, within ``log 2 / sharpness``."""
    return jnp.logaddexp(sharpness * x, 0.0) / sharpness


def clip(x, lo, hi):
    """``clip(x, lo, hi)`` whose gradient w.r.t. ``x`` is 1 on the closed range ``[lo, hi]``."""
    return jnp.where(x > hi, hi, jnp.where(x < lo, lo, x))


def is_components(x) -> bool:
    """Whether ``x`` is a (nested) tuple of scalars, i.e. a vector in component form."""
    return isinstance(x, tuple) and len(x) > 0 and all(
        is_components(e) if isinstance(e, tuple) else hasattr(e, "dtype") or isinstance(e, (int, float))
        for e in x)


def join_tree(tree):
    """Every component tuple of ``tree`` joined into an array (other nodes kept)."""
    return jax.tree_util.tree_map(lambda x: join(x) if isinstance(x, tuple) else x, tree, is_leaf=is_components)


def form_of(template):
    """``join`` if ``template`` is an array, identity if it is a component tuple: outputs of a
    stage in the form of its inputs."""
    if isinstance(template, tuple):
        return lambda t: t
    return join


def quat_from_rotation(R):
    """The unit quaternion ``(x, y, z, w)``, ``w >= 0``, of a rotation matrix given by its rows
    (Shepperd's method: the best-conditioned of four formulas, picked with ``where``)."""
    m00, m11, m22 = R[0][0], R[1][1], R[2][2]
    cands = (
        ((R[2][1] - R[1][2], R[0][2] - R[2][0], R[1][0] - R[0][1], 1 + m00 + m11 + m22), 1 + m00 + m11 + m22),
        ((1 + m00 - m11 - m22, R[0][1] + R[1][0], R[0][2] + R[2][0], R[2][1] - R[1][2]), 1 + m00 - m11 - m22),
        ((R[0][1] + R[1][0], 1 - m00 + m11 - m22, R[1][2] + R[2][1], R[0][2] - R[2][0]), 1 - m00 + m11 - m22),
        ((R[0][2] + R[2][0], R[1][2] + R[2][1], 1 - m00 - m11 + m22, R[1][0] - R[0][1]), 1 - m00 - m11 + m22),
    )
    best, pivot = cands[0]
    for q, p in cands[1:]:
        take = p > pivot
        best = tuple(jnp.where(take, a, b) for a, b in zip(q, best))
        pivot = jnp.where(take, p, pivot)
    q = vnormalize(best)
    sign = jnp.where(q[3] < 0, -1.0, 1.0).astype(jnp.result_type(q[3]))
    return tuple(sign * x for x in q)


def quat_integrate(q, w, dt):
    """``normalize(q * exp(dt w / 2))`` for body rates ``w`` (components, ``(x, y, z, w)``).

    MuJoCo's ``mju_quatIntegrate`` (the rigid engine's attitude step); with ``dt = 1`` it is
    ``normalize(q * Exp(w))`` for a rotation vector ``w`` (the EKF's error injection). Value and
    gradient exact at ``w = 0``.
    """
    n2 = vdot(w, w)
    nonzero = n2 > 0
    n = jnp.sqrt(jnp.where(nonzero, n2, 1.0))
    half = 0.5 * dt * n
    sin, cos = sincos(half)
    s = jnp.where(nonzero, sin / n, 0.5 * dt)  # sin(dt |w| / 2) / |w|
    c = jnp.where(nonzero, cos, 1.0)
    return unit(quat_multiply(q, (s * w[0], s * w[1], s * w[2], c)))


#: The largest side :func:`pinv` takes (written out per element, a larger matrix compiles slowly:
#: tens of seconds at 32 x 32).
PINV_MAX = 16


def _mm(a: Array, b: Array) -> Array:
    """A matrix product in full float32 (no TF32 on a GPU: the rank test reads its results)."""
    return jnp.matmul(a, b, precision=jax.lax.Precision.HIGHEST)


def _length(v: Array) -> Array:
    """``|v|`` whose gradient is 0, not NaN, at ``v = 0``."""
    return safe_sqrt(jnp.sum(v * v))


def _project_out(v: Array, qs: list) -> Array:
    """``v`` less its components along the orthonormal (or zero) ``qs``, projected twice
    (classical Gram–Schmidt with re-orthogonalisation: orthogonal to the working precision)."""
    for _ in range(2):
        for q in qs:
            v = v - jnp.sum(q * v) * q
    return v


def _unit_or_zero(v: Array, keep: Array) -> Array:
    length = _length(v)
    return jnp.where(keep, v / jnp.where(keep, length, 1.0), 0.0)


def _pivoted_qr(X: Array, rtol: Array) -> tuple[Array, Array, Array, Array]:
    """Rank-revealing Gram–Schmidt of the columns of ``X`` (k x m): ``X E = Q R``, each step taking
    the column whose remainder is largest (``E`` (m x m), column ``t`` the one-hot of the column
    taken at step ``t``). The rank ends at the first remainder of at most ``rtol`` times the
    largest column norm: ``kept`` (m,) is True for the first ``r`` steps, ``Q``'s later columns
    and ``R``'s later rows are zero."""
    m = X.shape[1]
    limit = jax.lax.stop_gradient(rtol * rtol * jnp.max(jnp.sum(X * X, axis=0)))
    qs, picks, kept = [], [], []
    taken = jnp.zeros(m, bool)
    alive = jnp.asarray(True)
    for _ in range(m):
        projected = [_project_out(X[:, j], qs) for j in range(m)]
        rest = jnp.stack([jnp.sum(p * p) for p in projected])
        j = jnp.argmax(jax.lax.stop_gradient(jnp.where(taken, -1.0, rest)))
        e = (jnp.arange(m) == j).astype(X.dtype)
        v = sum(e[i] * projected[i] for i in range(m))  # the chosen column's remainder
        alive = alive & (jnp.sum(v * v) > limit)
        qs.append(_unit_or_zero(v, alive))
        picks.append(e)
        kept.append(alive)
        taken = taken | (e > 0)
    Q, E = jnp.stack(qs, axis=1), jnp.stack(picks, axis=1)
    R = jnp.triu(_mm(Q.T, _mm(X, E)))  # below the diagonal: rounding of exact zeros
    return Q, R, E, jnp.stack(kept)


def _qr_of_kept(X: Array, kept: Array) -> tuple[Array, Array]:
    """Gram–Schmidt of the ``kept`` columns of ``X`` (m x m; the others zero): ``Q`` and upper
    triangular ``R``, zero outside the kept rows and columns."""
    m = X.shape[1]
    qs = []
    for t in range(m):
        qs.append(_unit_or_zero(_project_out(X[:, t], qs), kept[t]))
    Q = jnp.stack(qs, axis=1)
    both = kept[:, None] & kept[None, :]
    return Q, jnp.where(both, jnp.triu(_mm(Q.T, X)), 0.0)


def _inverse_upper(R: Array, kept: Array) -> Array:
    """The inverse of the upper triangular ``R`` (m x m) on its ``kept`` rows and columns, zero on
    the others (back substitution, written out for a small static ``m``)."""
    m = R.shape[0]
    diag = jnp.where(kept, jnp.diagonal(R), 1.0)
    inv = [[None] * m for _ in range(m)]
    for i in reversed(range(m)):
        for j in range(m):
            if j < i:
                inv[i][j] = jnp.zeros((), R.dtype)
                continue
            s = (1.0 if i == j else 0.0) - sum((R[i, k] * inv[k][j] for k in range(i + 1, j + 1)),
                                                jnp.zeros((), R.dtype))
            inv[i][j] = jnp.where(kept[i] & kept[j], s / diag[i], 0.0)
    return jnp.stack([jnp.stack(row) for row in inv])


def pinv(A: Array, rtol: float | None = None) -> Array:
    """The Moore–Penrose pseudo-inverse of a small matrix ``A`` (m x n, each side at most
    :data:`PINV_MAX`), without a factorisation library: no LAPACK or cuSOLVER call, so a program
    that takes one per world (a controller model of each world's vehicle) has no custom kernel.

    A complete orthogonal decomposition by Gram–Schmidt: ``A^T E = Q1 R1`` with column pivoting
    (rank-revealing: the rank ends where the largest remainder is at most ``rtol`` times the
    largest row norm of ``A``; default ``10 max(m, n) eps``), then ``R1^T = Q2 R2`` on the kept
    rows, and ``pinv(A) = Q1 R2^-1 Q2^T E^T``. Exact for any rank in exact arithmetic. Against
    numpy's float64 SVD pseudo-inverse (``tests/test_linalg.py``): to 1e-12 of its largest entry
    for every shape and rank at condition number 10 (float64); in float32 no less accurate than
    ``jnp.linalg.pinv`` on random and allocation matrices. The rank it finds is that of pivoted
    QR, which can keep a singular value somewhat below the threshold that the SVD drops (on
    Kahan's matrix by a factor of about 60): near the threshold the two can differ a lot. An
    allocation matrix's rank is clear. The matrix products run at full float32 precision.
    Gradients are finite everywhere (at a rank-deficient ``A`` too: those of the rank it has) and
    exact where the rank does not change. A non-finite entry gives NaN
    everywhere.
    """
    A = jnp.asarray(A)
    if A.ndim != 2:
        raise ValueError(f"pinv takes a matrix; got shape {A.shape}")
    if max(A.shape) > PINV_MAX:
        raise ValueError(f"pinv is for small matrices (at most {PINV_MAX} on a side); got shape {A.shape}: "
                         "use jnp.linalg.pinv")
    m, n = A.shape
    if A.size == 0:
        return jnp.zeros((n, m), A.dtype)
    if m > n:  # the pivoted pass takes m steps over the m columns of A^T: the smaller side
        return pinv(A.T, rtol).T
    tol = 10.0 * max(m, n) * jnp.finfo(A.dtype).eps if rtol is None else rtol
    big = jax.lax.stop_gradient(jnp.max(jnp.abs(A)))
    s = jnp.where(big > 0, big, 1.0)  # pinv(A / s) / s: the same, in a safe range
    Q1, R1, E, kept = _pivoted_qr(A.T / s, tol)
    Q2, R2 = _qr_of_kept(R1.T, kept)
    P = _mm(_mm(Q1, _inverse_upper(R2, kept)), _mm(Q2.T, E.T)) / s
    return jnp.where(jnp.all(jnp.isfinite(A)), P, jnp.nan)
