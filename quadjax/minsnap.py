"""Minimum-snap trajectories (Mellinger & Kumar 2011), generated offline in numpy float64.

This module is deliberately free of JAX: it designs reference trajectories once, ahead of a
simulation, and hands them over as sampled arrays (or Pegasus-format CSV files) that the jitted
controller then reads.

The problem
-----------
Given ``M >= 2`` waypoints ``w_0 .. w_{M-1}`` in 3-D and segment durations ``T_0 .. T_{M-2}``,
find the curve ``p(t)`` that passes through ``w_k`` at the knot times ``t_k = T_0 + .. + T_{k-1}``,
starts and ends with given velocity, acceleration and jerk (zero by default: rest to rest), and
minimises the integral of the squared snap, ``J = int_0^T |d^4 p / dt^4|^2 dt``. The three axes
decouple and are solved as independent columns of one linear system.

Why degree 7 and continuity up to the 6th derivative
---------------------------------------------------
The Euler-Lagrange equation of ``int (p'''')^2`` is ``p^(8) = 0``, so on each segment the optimum
is a polynomial of degree 7 (8 coefficients per segment and axis). For the variation to vanish at
an interior knot where only the *position* is prescribed, the integration-by-parts boundary
terms ``[p^(4) eta''' - p^(5) eta'' + p^(6) eta' - p^(7) eta]`` must cancel across the knot for
every admissible (``C^3``) perturbation ``eta`` with ``eta(t_k) = 0``; hence the 4th, 5th and 6th
derivatives of ``p`` are continuous there and only the 7th may jump. The unique optimum is
therefore the clamped *septic spline*: ``C^6`` at interior knots. Imposing continuity up to
order 6 explicitly would give the same curve; we do not impose it, it falls out of the solve.

How it is solved (exact, no iterative optimiser)
------------------------------------------------
Each segment is written in normalised time ``tau = (t - t_k) / T_k`` in ``[0, 1]`` (this is the
per-segment time scaling that keeps the matrices well conditioned) as the degree-7 Hermite
interpolant of its end values of ``p, p', p'', p'''`` (physical units, scaled by ``T_k^r``).
Sharing those values between neighbouring segments makes the curve ``C^3`` by construction, and
the snap cost becomes a quadratic form ``d^T R d`` in the stacked knot derivatives ``d``. The
fixed entries ``d_P`` (every position, the boundary velocity/acceleration/jerk) and the free ones
``d_F`` (interior velocity, acceleration, jerk) give the closed-form optimum
``R_FF d_F = -R_FP d_P`` (Richter, Bry & Roy 2013), a small symmetric positive-definite solve,
Jacobi-scaled before ``numpy.linalg.solve``.

Time allocation
---------------
Durations are given explicitly, or derived from ``total_time`` or ``average_speed`` in proportion
to the straight-line segment lengths. ``optimize_times=True`` then redistributes the fixed total
time to minimise ``J`` (Mellinger & Kumar's time refinement): the gradient ``dJ/dT_k`` is exact
(envelope theorem: the constraints do not depend on the durations, so only the explicit
dependence of ``R`` on ``T_k`` counts) and BFGS runs on ``log J`` over softmax weights, which keeps
every duration positive and the sum fixed.

Yaw
---
Optional yaw waypoints (one per position waypoint, radians, used as given: ``numpy.unwrap`` them
first if you want the short way round) are interpolated by the same 1-D minimum-snap spline on the
same knots, with zero yaw acceleration and jerk at both ends and the given end yaw rates
(default 0). The yaw rate is its exact derivative. Yaw is not part of :meth:`snap_cost` nor of
the time optimisation.

Named designs
-------------
:func:`relay_manoeuvre`, :func:`ellipse` and :func:`back_and_forth` return sampled dictionaries
(keys ``t, p, v, a, j, yaw, yaw_rate``) of the trajectories the project ships under
``quadjax/data/trajectories/``; :func:`write_pegasus_csv` writes them in Pegasus' CSV format.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "GRAVITY",
    "IRIS_MASS",
    "IRIS_MAX_THRUST",
    "PolynomialTrajectory",
    "TrajectorySample",
    "back_and_forth",
    "ellipse",
    "max_tilt_deg",
    "min_snap_trajectory",
    "relay_manoeuvre",
    "required_thrust",
    "trajectory_summary",
    "write_pegasus_csv",
]

# gravity and the Iris' mass and maximum thrust (every rotor at its 1100 rad/s clip, about 41.4 N)
from quadjax.constants import GRAVITY, IRIS_MASS, IRIS_MAX_THRUST  # noqa: E402  (numpy-only module)

_DEGREE = 7
_NCOEF = _DEGREE + 1
_NSHARED = 4  # p, p', p'', p''' shared between neighbouring segments
_SNAP = 4

FloatArray = NDArray[np.float64]


# --------------------------------------------------------------------------------------------
# Polynomial building blocks (normalised time tau in [0, 1], monomial coefficients, ascending)
# --------------------------------------------------------------------------------------------


def _falling_factorials() -> FloatArray:
    """``F[r, k] = k! / (k - r)!`` (zero for ``k < r``): the factor of d^r/dtau^r tau^k."""
    f = np.zeros((_NCOEF, _NCOEF))
    for r in range(_NCOEF):
        for k in range(r, _NCOEF):
            f[r, k] = math.perm(k, r)
    return f


def _hermite_matrix() -> FloatArray:
    """Matrix mapping end values ``[p, p', p'', p'''](0), [..](1)`` (tau units) to coefficients."""
    f = _falling_factorials()
    a = np.zeros((_NCOEF, _NCOEF))
    for r in range(_NSHARED):
        a[r, r] = f[r, r]  # tau = 0: only the tau^r term survives
        a[_NSHARED + r, :] = f[r, :]  # tau = 1: every power contributes k!/(k-r)!
    return np.linalg.inv(a)


def _snap_gram() -> FloatArray:
    """``Q`` with ``int_0^1 (d^4 c(tau) / dtau^4)^2 dtau = c^T Q c``."""
    f = _falling_factorials()[_SNAP]
    q = np.zeros((_NCOEF, _NCOEF))
    for k in range(_SNAP, _NCOEF):
        for m in range(_SNAP, _NCOEF):
            q[k, m] = f[k] * f[m] / (k + m - 2 * _SNAP + 1)
    return q


@dataclass(frozen=True)
class _Basis:
    """Constant matrices of the degree-7 Hermite segment, computed once per solve call."""

    hermite: FloatArray  # (8, 8) end values (tau units) -> coefficients
    gram: FloatArray  # (8, 8) snap Gram matrix in the end-value basis
    orders: FloatArray  # (8,) derivative order of each end value: 0 1 2 3 0 1 2 3

    @classmethod
    def build(cls) -> "_Basis":
        h = _hermite_matrix()
        g = h.T @ _snap_gram() @ h
        orders = np.tile(np.arange(_NSHARED, dtype=float), 2)
        return cls(hermite=h, gram=0.5 * (g + g.T), orders=orders)

    def cost_matrix(self, duration: float) -> FloatArray:
        """Segment snap cost in physical end values: ``K_ab = G_ab T^(r_a + r_b - 7)``."""
        expo = self.orders[:, None] + self.orders[None, :] - (2 * _SNAP - 1)
        return self.gram * duration**expo

    def cost_matrix_dt(self, duration: float) -> FloatArray:
        """``dK / dT`` for :meth:`cost_matrix`."""
        expo = self.orders[:, None] + self.orders[None, :] - (2 * _SNAP - 1)
        return self.gram * expo * duration ** (expo - 1)


def _assemble(basis: _Basis, durations: FloatArray) -> FloatArray:
    """Global cost matrix over stacked knot values (index ``4 k + r``)."""
    m = durations.size + 1
    r = np.zeros((_NSHARED * m, _NSHARED * m))
    for k, dur in enumerate(durations):
        sl = slice(_NSHARED * k, _NSHARED * (k + 2))
        r[sl, sl] += basis.cost_matrix(float(dur))
    return r


def _free_mask(m: int) -> NDArray[np.bool_]:
    """Stacked-knot entries that are free: derivatives 1..3 at interior knots."""
    free = np.zeros((m, _NSHARED), dtype=bool)
    free[1:-1, 1:] = True
    return free.reshape(-1)


def _solve_knot_values(basis: _Basis, durations: FloatArray, fixed: FloatArray) -> FloatArray:
    """Optimal stacked knot values.

    Parameters
    ----------
    fixed : (M, 4, D) knot values ``p, p', p'', p'''`` per column; entries at free positions
        (interior derivatives) are ignored.

    Returns
    -------
    (M, 4, D) knot values with the free entries filled in by the minimum-snap solve.
    """
    m, _, dim = fixed.shape
    d = fixed.reshape(m * _NSHARED, dim).copy()
    free = _free_mask(m)
    if free.any():
        r = _assemble(basis, durations)
        r_ff = r[np.ix_(free, free)]
        r_fp = r[np.ix_(free, ~free)]
        scale = 1.0 / np.sqrt(np.diag(r_ff))  # Jacobi scaling: unit diagonal
        lhs = scale[:, None] * r_ff * scale[None, :]
        rhs = -scale[:, None] * (r_fp @ d[~free])
        d[free] = scale[:, None] * np.linalg.solve(lhs, rhs)
    return d.reshape(m, _NSHARED, dim)


def _segment_coefficients(basis: _Basis, durations: FloatArray, knots: FloatArray) -> FloatArray:
    """Monomial coefficients ``(N, 8, D)`` in tau from knot values ``(M, 4, D)``."""
    powers = durations[:, None] ** np.arange(_NSHARED)[None, :]  # (N, 4): T^r
    ends = np.concatenate(
        [knots[:-1] * powers[:, :, None], knots[1:] * powers[:, :, None]], axis=1
    )  # (N, 8, D) end values in tau units
    return np.einsum("ab,nbd->nad", basis.hermite, ends)


def _snap_cost_from_knots(basis: _Basis, durations: FloatArray, knots: FloatArray) -> float:
    seg = np.concatenate([knots[:-1], knots[1:]], axis=1)  # (N, 8, D)
    total = 0.0
    for k, dur in enumerate(durations):
        total += float(np.einsum("ad,ab,bd->", seg[k], basis.cost_matrix(float(dur)), seg[k]))
    return total


def _snap_cost_gradient(basis: _Basis, durations: FloatArray, knots: FloatArray) -> FloatArray:
    """``dJ/dT_k`` at the optimum (envelope theorem: only the explicit dependence counts)."""
    seg = np.concatenate([knots[:-1], knots[1:]], axis=1)
    return np.array(
        [
            float(np.einsum("ad,ab,bd->", seg[k], basis.cost_matrix_dt(float(dur)), seg[k]))
            for k, dur in enumerate(durations)
        ]
    )


# --------------------------------------------------------------------------------------------
# Result object
# --------------------------------------------------------------------------------------------


class TrajectorySample(NamedTuple):
    """Reference at an array of ``N`` times (world frame ENU, SI units)."""

    position: FloatArray  # (N, 3)
    velocity: FloatArray  # (N, 3)
    acceleration: FloatArray  # (N, 3)
    jerk: FloatArray  # (N, 3)
    snap: FloatArray  # (N, 3)
    yaw: FloatArray  # (N,)
    yaw_rate: FloatArray  # (N,)


@dataclass(frozen=True, eq=False)
class PolynomialTrajectory:
    """A piecewise degree-7 polynomial trajectory in x, y, z and yaw.

    Build one with :func:`min_snap_trajectory`. Instances are immutable (arrays are read-only).

    Attributes
    ----------
    knots : (M,) float
        Knot times, ``knots[0] == 0`` and ``knots[-1] == duration``.
    coefficients : (M-1, 8, 4) float
        Per segment, ascending monomial coefficients in normalised time
        ``tau = (t - knots[k]) / durations[k]``; columns x, y, z, yaw.
    waypoints : (M, 3) float
        The position waypoints, passed at the knots.
    yaw_waypoints : (M,) float
        The yaw waypoints, radians.
    """

    knots: FloatArray
    coefficients: FloatArray
    waypoints: FloatArray
    yaw_waypoints: FloatArray

    def __post_init__(self) -> None:
        for name in ("knots", "coefficients", "waypoints", "yaw_waypoints"):
            arr = np.array(getattr(self, name), dtype=np.float64)
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        k, m = self.knots, self.knots.size
        if k.ndim != 1 or m < 2 or k[0] != 0.0 or np.any(np.diff(k) <= 0):
            raise ValueError("knots must be a 1-D increasing array of >= 2 times starting at 0")
        shape = self.coefficients.shape
        if shape != (m - 1, _NCOEF, 4):
            raise ValueError(f"coefficients must have shape ({m - 1}, {_NCOEF}, 4), got {shape}")
        if self.waypoints.shape != (m, 3) or self.yaw_waypoints.shape != (m,):
            raise ValueError(f"waypoints must be ({m}, 3) and yaw_waypoints ({m},)")

    @property
    def durations(self) -> FloatArray:
        """Segment durations, (M-1,) s."""
        return np.diff(self.knots)

    @property
    def duration(self) -> float:
        """Total duration, s."""
        return float(self.knots[-1])

    @property
    def num_segments(self) -> int:
        return int(self.coefficients.shape[0])

    def derivative(self, t: ArrayLike, order: int, side: str = "right") -> FloatArray:
        """``order``-th time derivative of ``[x, y, z, yaw]`` at times ``t``.

        Parameters
        ----------
        t : array_like, shape (N,) or scalar
            Times in s, clamped to ``[0, duration]``.
        order : int
            0 (value) to 7; higher orders are identically zero and returned as such.
        side : {"right", "left"}
            Which segment a time exactly on an interior knot belongs to: the one starting there
            ("right") or the one ending there ("left"). Use both to measure jumps at knots.

        Returns
        -------
        (N, 4) array: columns x, y, z, yaw.
        """
        if side not in ("right", "left"):
            raise ValueError(f"side must be 'right' or 'left', got {side!r}")
        if not isinstance(order, (int, np.integer)) or order < 0:
            raise ValueError(f"order must be a non-negative integer, got {order!r}")
        times = np.atleast_1d(np.asarray(t, dtype=np.float64))
        if times.ndim != 1:
            raise ValueError(f"t must be a scalar or a 1-D array, got shape {times.shape}")
        if np.any(np.isnan(times)):
            raise ValueError("t contains NaN")
        if order > _DEGREE:
            return np.zeros((times.size, 4))
        times = np.clip(times, 0.0, self.duration)
        seg = np.searchsorted(self.knots, times, side=side) - 1
        seg = np.clip(seg, 0, self.num_segments - 1)
        dur = self.durations[seg]
        tau = (times - self.knots[seg]) / dur
        fac = _falling_factorials()[order, order:]  # (8 - order,)
        coef = self.coefficients[seg, order:, :] * fac[None, :, None]  # (N, 8-order, 4)
        out = coef[:, -1, :].copy()
        for k in range(coef.shape[1] - 2, -1, -1):  # Horner in tau
            out = out * tau[:, None] + coef[:, k, :]
        return out / dur[:, None] ** order

    def evaluate(self, t: ArrayLike) -> TrajectorySample:
        """Position, velocity, acceleration, jerk, snap ((N, 3) each), yaw and yaw rate ((N,)).

        Times are clamped to ``[0, duration]`` (the reference holds its end points outside).
        """
        d = [self.derivative(t, r) for r in range(5)]
        xyz = [np.ascontiguousarray(x[:, :3]) for x in d]
        return TrajectorySample(
            position=xyz[0],
            velocity=xyz[1],
            acceleration=xyz[2],
            jerk=xyz[3],
            snap=xyz[4],
            yaw=d[0][:, 3].copy(),
            yaw_rate=d[1][:, 3].copy(),
        )

    def snap_cost(self) -> float:
        """``int_0^T |snap|^2 dt`` summed over x, y, z (yaw excluded), computed exactly."""
        q = _snap_gram()
        c = self.coefficients[:, :, :3]
        per_seg = np.einsum("nad,ab,nbd->n", c, q, c)
        return float(np.sum(per_seg / self.durations ** (2 * _SNAP - 1)))

    def sample(self, dt: float = 0.01) -> dict[str, FloatArray]:
        """Sample at ``t = 0, dt, 2 dt, ...`` up to and including the duration.

        If the duration is not a whole number of ``dt`` (to 1e-9 s), the last step is shorter so
        that the final sample is exactly at the duration.

        Returns
        -------
        dict with ``t`` (N,), ``p``, ``v``, ``a``, ``j`` (N, 3), ``yaw``, ``yaw_rate`` (N,).
        """
        t = _sample_times(self.duration, dt)
        s = self.evaluate(t)
        return {
            "t": t,
            "p": s.position,
            "v": s.velocity,
            "a": s.acceleration,
            "j": s.jerk,
            "yaw": s.yaw,
            "yaw_rate": s.yaw_rate,
        }


def _sample_times(duration: float, dt: float) -> FloatArray:
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be positive and finite, got {dt!r}")
    n = int(round(duration / dt))
    if abs(n * dt - duration) <= 1e-9:
        t = np.arange(n + 1) * dt
        t[-1] = duration
        return t
    n = int(math.floor(duration / dt))
    return np.append(np.arange(n + 1) * dt, duration)


# --------------------------------------------------------------------------------------------
# Input checking and time allocation
# --------------------------------------------------------------------------------------------


def _as_vector3(value: ArrayLike | None, name: str) -> FloatArray:
    if value is None:
        return np.zeros(3)
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (3,):
        raise ValueError(f"{name} must have shape (3,), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or inf")
    return arr


def _as_scalar(value: float, name: str) -> float:
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a real number, got {value!r}") from None
    if not math.isfinite(out):
        raise ValueError(f"{name} must be finite, got {out}")
    return out


def _check_waypoints(waypoints: ArrayLike) -> FloatArray:
    w = np.asarray(waypoints, dtype=np.float64)
    if w.ndim != 2 or w.shape[1] != 3:
        raise ValueError(f"waypoints must have shape (M, 3), got shape {w.shape}")
    if w.shape[0] < 2:
        raise ValueError(f"need at least 2 waypoints, got {w.shape[0]}")
    if not np.all(np.isfinite(w)):
        raise ValueError("waypoints contain NaN or inf")
    return w


def _allocate_durations(
    waypoints: FloatArray,
    durations: ArrayLike | None,
    total_time: float | None,
    average_speed: float | None,
) -> FloatArray:
    given = [name for name, v in (("durations", durations), ("total_time", total_time),
                                  ("average_speed", average_speed)) if v is not None]
    if len(given) > 1:
        raise ValueError(
            f"give only one of durations, total_time or average_speed, got {' and '.join(given)}"
        )
    if not given:
        raise ValueError("give one of durations, total_time or average_speed")
    n_seg = waypoints.shape[0] - 1
    if durations is not None:
        d = np.asarray(durations, dtype=np.float64)
        if d.ndim != 1 or d.size != n_seg:
            raise ValueError(
                f"durations must have one entry per segment ({n_seg} for {n_seg + 1} waypoints),"
                f" got shape {d.shape}"
            )
        if not np.all(np.isfinite(d)):
            raise ValueError("durations contain NaN or inf")
        if np.any(d <= 0):
            raise ValueError(f"durations must be positive, got {d.tolist()}")
        return d
    lengths = np.linalg.norm(np.diff(waypoints, axis=0), axis=1)
    zero = np.flatnonzero(lengths <= 1e-12)
    if zero.size:
        k = int(zero[0])
        raise ValueError(
            f"waypoints {k} and {k + 1} coincide (zero-length segment): time cannot be allocated"
            " by length; give durations explicitly"
        )
    if total_time is not None:
        total = _as_scalar(total_time, "total_time")
        if total <= 0:
            raise ValueError(f"total_time must be positive, got {total}")
        return total * lengths / lengths.sum()
    speed = _as_scalar(average_speed, "average_speed")  # type: ignore[arg-type]
    if speed <= 0:
        raise ValueError(f"average_speed must be positive, got {speed}")
    return lengths / speed


def _optimize_durations(
    basis: _Basis,
    durations: FloatArray,
    fixed: FloatArray,
    max_iterations: int,
    tolerance: float,
) -> FloatArray:
    """Redistribute a fixed total time over the segments to minimise the snap cost.

    BFGS on ``log J(T_total * softmax(theta))`` with an exact gradient and Armijo backtracking.
    Never returns durations with a higher cost than the ones it was given.
    """
    total = float(durations.sum())
    pos = fixed[:, :, :3]

    def cost_and_grad(theta: FloatArray) -> tuple[float, FloatArray]:
        w = np.exp(theta - theta.max())
        w /= w.sum()
        t = total * w
        knots = _solve_knot_values(basis, t, pos)
        j = _snap_cost_from_knots(basis, t, knots)
        g_t = _snap_cost_gradient(basis, t, knots)
        gt_t = g_t * t
        g_theta = gt_t - w * gt_t.sum()
        return math.log(j), g_theta / j

    theta = np.log(durations / total)
    f, g = cost_and_grad(theta)
    h_inv = np.eye(theta.size)
    for _ in range(max_iterations):
        if np.linalg.norm(g) < tolerance:
            break
        step_dir = -h_inv @ g
        slope = float(g @ step_dir)
        if slope >= 0:  # not a descent direction: restart from steepest descent
            h_inv = np.eye(theta.size)
            step_dir, slope = -g, -float(g @ g)
        max_abs = np.max(np.abs(step_dir))
        alpha = min(1.0, 1.0 / max_abs) if max_abs > 0 else 1.0  # at most e-fold per step
        accepted = False
        for _ls in range(40):
            cand = theta + alpha * step_dir
            f_new, g_new = cost_and_grad(cand)
            if f_new <= f + 1e-4 * alpha * slope:
                accepted = True
                break
            alpha *= 0.5
        if not accepted:
            break
        s, y = cand - theta, g_new - g
        sy = float(s @ y)
        if sy > 1e-12:
            rho = 1.0 / sy
            eye = np.eye(theta.size)
            left = eye - rho * np.outer(s, y)
            h_inv = left @ h_inv @ left.T + rho * np.outer(s, s)
        improvement = f - f_new
        theta, f, g = cand, f_new, g_new
        if improvement < 1e-12:
            break
    w = np.exp(theta - theta.max())
    return total * w / w.sum()


# --------------------------------------------------------------------------------------------
# Public constructor
# --------------------------------------------------------------------------------------------


def min_snap_trajectory(
    waypoints: ArrayLike,
    durations: ArrayLike | None = None,
    *,
    total_time: float | None = None,
    average_speed: float | None = None,
    yaw: ArrayLike | None = None,
    start_velocity: ArrayLike | None = None,
    start_acceleration: ArrayLike | None = None,
    start_jerk: ArrayLike | None = None,
    end_velocity: ArrayLike | None = None,
    end_acceleration: ArrayLike | None = None,
    end_jerk: ArrayLike | None = None,
    start_yaw_rate: float = 0.0,
    end_yaw_rate: float = 0.0,
    optimize_times: bool = False,
    max_iterations: int = 200,
    tolerance: float = 1e-9,
) -> PolynomialTrajectory:
    """Minimum-snap trajectory through 3-D waypoints (see the module docstring for the maths).

    Parameters
    ----------
    waypoints : array_like, (M, 3)
        Positions to pass through, M >= 2, in order; the first is the start, the last the end.
    durations : array_like, (M-1,), optional
        Segment durations in s, all positive. Exactly one of ``durations``, ``total_time`` and
        ``average_speed`` must be given.
    total_time : float, optional
        Total duration in s, split over the segments in proportion to their lengths.
    average_speed : float, optional
        Path-length speed in m/s: segment ``k`` gets ``|w_{k+1} - w_k| / average_speed`` s.
    yaw : array_like, (M,), optional
        Yaw waypoints in radians, one per position waypoint (default: all zero).
    start_velocity, start_acceleration, start_jerk, end_velocity, end_acceleration, end_jerk :
        array_like, (3,), optional
        Boundary derivatives (default zero: start and end at rest).
    start_yaw_rate, end_yaw_rate : float
        Boundary yaw rates in rad/s (yaw acceleration and jerk are zero at both ends).
    optimize_times : bool
        Keep the total time (of the given or derived durations) but redistribute it over the
        segments to minimise the snap cost.
    max_iterations, tolerance : int, float
        Limits of the time optimisation (gradient norm of ``log J`` w.r.t. the log-weights).

    Returns
    -------
    PolynomialTrajectory

    Raises
    ------
    ValueError
        Fewer than 2 waypoints, waypoints not (M, 3), NaN/inf anywhere, durations of the wrong
        count or not positive, more or fewer than one of the time specifications, a zero-length
        segment with length-based allocation, yaw waypoints of the wrong count, boundary
        derivatives not shaped (3,).
    """
    w = _check_waypoints(waypoints)
    m = w.shape[0]
    dur = _allocate_durations(w, durations, total_time, average_speed)
    if yaw is None:
        yaw_w = np.zeros(m)
    else:
        yaw_w = np.asarray(yaw, dtype=np.float64)
        if yaw_w.ndim != 1 or yaw_w.size != m:
            raise ValueError(
                f"yaw must have one entry per waypoint ({m}), got shape {yaw_w.shape}"
            )
        if not np.all(np.isfinite(yaw_w)):
            raise ValueError("yaw contains NaN or inf")
    if not isinstance(max_iterations, (int, np.integer)) or max_iterations < 0:
        raise ValueError(f"max_iterations must be a non-negative integer, got {max_iterations!r}")

    fixed = np.zeros((m, _NSHARED, 4))
    fixed[:, 0, :3] = w
    fixed[:, 0, 3] = yaw_w
    fixed[0, 1:, :3] = np.stack(
        [_as_vector3(start_velocity, "start_velocity"),
         _as_vector3(start_acceleration, "start_acceleration"),
         _as_vector3(start_jerk, "start_jerk")]
    )
    fixed[-1, 1:, :3] = np.stack(
        [_as_vector3(end_velocity, "end_velocity"),
         _as_vector3(end_acceleration, "end_acceleration"),
         _as_vector3(end_jerk, "end_jerk")]
    )
    fixed[0, 1, 3] = _as_scalar(start_yaw_rate, "start_yaw_rate")
    fixed[-1, 1, 3] = _as_scalar(end_yaw_rate, "end_yaw_rate")

    basis = _Basis.build()
    if optimize_times and m > 2:
        initial = dur
        initial_cost = _snap_cost_from_knots(
            basis, initial, _solve_knot_values(basis, initial, fixed[:, :, :3])
        )
        dur = _optimize_durations(basis, dur, fixed, max_iterations, tolerance)
        new_cost = _snap_cost_from_knots(
            basis, dur, _solve_knot_values(basis, dur, fixed[:, :, :3])
        )
        if not new_cost <= initial_cost:  # guard (also against NaN)
            dur = initial
    knot_values = _solve_knot_values(basis, dur, fixed)
    coefficients = _segment_coefficients(basis, dur, knot_values)
    knots = np.concatenate([[0.0], np.cumsum(dur)])
    return PolynomialTrajectory(
        knots=knots, coefficients=coefficients, waypoints=w, yaw_waypoints=yaw_w
    )


# --------------------------------------------------------------------------------------------
# Feasibility helpers
# --------------------------------------------------------------------------------------------


def _thrust_direction(a: ArrayLike, g: float) -> FloatArray:
    acc = np.asarray(a, dtype=np.float64)
    if acc.ndim == 0 or acc.shape[-1] != 3:
        raise ValueError(f"a must have shape (..., 3), got {acc.shape}")
    return acc + np.array([0.0, 0.0, g])


def max_tilt_deg(a: ArrayLike, g: float = GRAVITY) -> FloatArray:
    """Tilt the thrust must have, per sample: angle between ``a + g z`` and world z, degrees.

    Parameters
    ----------
    a : array_like, (..., 3)
        Reference accelerations, m/s^2 (ENU).
    g : float
        Gravity, m/s^2.

    Returns
    -------
    (...,) angles in [0, 180] degrees; above 90 means the thrust would have to point downwards.
    Take ``.max()`` for a trajectory's peak tilt.
    """
    f = _thrust_direction(a, g)
    horizontal = np.linalg.norm(f[..., :2], axis=-1)
    return np.degrees(np.arctan2(horizontal, f[..., 2]))


def required_thrust(a: ArrayLike, mass: float = IRIS_MASS, g: float = GRAVITY) -> FloatArray:
    """Collective thrust magnitude needed to follow ``a`` (drag ignored): ``|m (a + g z)|``, N.

    Parameters
    ----------
    a : array_like, (..., 3)
        Reference accelerations, m/s^2.
    mass : float
        Vehicle mass, kg.
    g : float
        Gravity, m/s^2.
    """
    return mass * np.linalg.norm(_thrust_direction(a, g), axis=-1)


def trajectory_summary(sampled: dict[str, FloatArray], mass: float = IRIS_MASS,
                       g: float = GRAVITY) -> dict[str, float]:
    """Headline numbers of a sampled trajectory.

    Returns
    -------
    dict with ``duration`` (s), ``max_speed`` (m/s), ``max_acceleration`` (m/s^2),
    ``max_tilt_deg`` and ``max_thrust`` (N, for ``mass``).
    """
    return {
        "duration": float(sampled["t"][-1] - sampled["t"][0]),
        "max_speed": float(np.linalg.norm(sampled["v"], axis=1).max()),
        "max_acceleration": float(np.linalg.norm(sampled["a"], axis=1).max()),
        "max_tilt_deg": float(max_tilt_deg(sampled["a"], g).max()),
        "max_thrust": float(required_thrust(sampled["a"], mass, g).max()),
    }


def write_pegasus_csv(path: str | Path, sampled: dict[str, FloatArray], *, overwrite: bool = False) -> str:
    """Write a sampled trajectory in Pegasus' CSV format; returns the path.

    15 comma-separated columns, no header: ``t, p(3), v(3), a(3), jerk(3), yaw, yaw_rate``;
    rows in reverse time order (last time first), ``%.8g``; written by
    :func:`quadjax.trajectories.save_csv`, which validates the rows first (an existing file is
    refused unless ``overwrite=True``).
    """
    t = np.asarray(sampled["t"], dtype=np.float64)
    cols = [t[:, None]]
    for key in ("p", "v", "a", "j"):
        arr = np.asarray(sampled[key], dtype=np.float64)
        if arr.shape != (t.size, 3):
            raise ValueError(f"sampled[{key!r}] must have shape ({t.size}, 3), got {arr.shape}")
        cols.append(arr)
    for key in ("yaw", "yaw_rate"):
        arr = np.asarray(sampled[key], dtype=np.float64)
        if arr.shape != (t.size,):
            raise ValueError(f"sampled[{key!r}] must have shape ({t.size},), got {arr.shape}")
        cols.append(arr[:, None])
    from quadjax.trajectories import save_csv  # the one validated Pegasus writer

    return save_csv(path, np.concatenate(cols, axis=1), reverse=True, fmt="%.8g", overwrite=overwrite)


# --------------------------------------------------------------------------------------------
# Named designs
# --------------------------------------------------------------------------------------------

_SAMPLED_KEYS = ("t", "p", "v", "a", "j", "yaw", "yaw_rate")


def _smoothstep7(s: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """The rest-to-rest degree-7 step ``35s^4 - 84s^5 + 70s^6 - 20s^7`` on [0, 1].

    Returns
    -------
    (integral from 0, value, first derivative, second derivative), all with respect to ``s``.
    """
    integral = 7 * s**5 - 14 * s**6 + 10 * s**7 - 2.5 * s**8
    value = 35 * s**4 - 84 * s**5 + 70 * s**6 - 20 * s**7
    d1 = 140 * s**3 - 420 * s**4 + 420 * s**5 - 140 * s**6
    d2 = 420 * s**2 - 1680 * s**3 + 2100 * s**4 - 840 * s**5
    return integral, value, d1, d2


def _phase_profile(t: FloatArray, rate: float, ramp_time: float, duration: float) -> FloatArray:
    """Phase ``phi(t)`` and its first three derivatives, shape (4, N).

    The phase rate rises from 0 to ``rate`` over ``ramp_time`` along the degree-7 smooth step
    (zero rate derivatives up to the 3rd at both ends of the ramp), holds, and falls back to 0
    over the last ``ramp_time`` mirror-symmetrically. ``phi`` is therefore ``C^4``, and so is any
    smooth curve driven by it: position .. snap are continuous and start and end at rest.
    """
    total = rate * (duration - ramp_time)  # each ramp covers rate * ramp_time / 2
    out = np.empty((4, t.size))
    up = t < ramp_time
    down = t > duration - ramp_time
    mid = ~(up | down)
    s = t[up] / ramp_time
    i, v, d1, d2 = _smoothstep7(s)
    out[:, up] = [rate * ramp_time * i, rate * v, rate * d1 / ramp_time, rate * d2 / ramp_time**2]
    out[0, mid] = rate * (t[mid] - ramp_time / 2)
    out[1, mid] = rate
    out[2:, mid] = 0.0
    s = (duration - t[down]) / ramp_time
    i, v, d1, d2 = _smoothstep7(s)
    out[:, down] = [total - rate * ramp_time * i, rate * v, -rate * d1 / ramp_time,
                    rate * d2 / ramp_time**2]
    return out


def _chain(f: FloatArray, phase: FloatArray) -> FloatArray:
    """Time derivatives 0..3 of ``g(phi(t))`` from ``f = [g, g', g'', g''']`` (w.r.t. phi)."""
    _, p1, p2, p3 = phase
    return np.stack([
        f[0],
        f[1] * p1,
        f[2] * p1**2 + f[1] * p2,
        f[3] * p1**3 + 3 * f[2] * p1 * p2 + f[1] * p3,
    ])


def _positive(value: float, name: str) -> float:
    out = _as_scalar(value, name)
    if out <= 0:
        raise ValueError(f"{name} must be positive, got {out}")
    return out


def ellipse(
    center: ArrayLike = (0.0, 0.0, 1.5),
    semi_axes: ArrayLike = (2.0, 1.0),
    *,
    laps: int = 2,
    lap_time: float = 4.0,
    ramp_time: float = 2.0,
    z_amplitude: float = 0.0,
    z_cycles_per_lap: int = 2,
    dt: float = 0.01,
) -> dict[str, FloatArray]:
    """Laps of an ellipse in a horizontal plane, entered from rest and left to rest.

    ``p(t) = center + (a cos phi, b sin phi, h sin(n phi))`` with the phase ``phi`` accelerating
    from rest to ``2 pi / lap_time`` over ``ramp_time`` (degree-7 smooth step of the phase rate),
    holding, and decelerating to rest over the last ``ramp_time``; ``phi`` runs over exactly
    ``laps`` turns, so the trajectory starts and ends at ``center + (a, 0, 0)``. Velocity,
    acceleration and jerk are the exact time derivatives (chain rule), not finite differences.

    Parameters
    ----------
    center : (3,) m
        Centre of the ellipse (its height is the mean flight height).
    semi_axes : (2,) m
        Semi-axes ``(a, b)`` along world x and y.
    laps : int
        Number of full turns (counter-clockwise seen from above), >= 1.
    lap_time : float
        Duration of one turn at cruise rate, s.
    ramp_time : float
        Duration of the spin-up and of the spin-down, s; at most ``laps * lap_time``.
    z_amplitude : float
        Amplitude ``h`` of an optional vertical oscillation, m (0: flat).
    z_cycles_per_lap : int
        ``n``: vertical oscillations per turn (an integer, so the end height equals the start).
    dt : float
        Sample spacing, s.

    Returns
    -------
    dict with ``t, p, v, a, j, yaw, yaw_rate`` (yaw 0); duration ``laps * lap_time + ramp_time``.
    """
    c = _as_vector3(center, "center")
    ax = np.asarray(semi_axes, dtype=np.float64)
    if ax.shape != (2,):
        raise ValueError(f"semi_axes must have shape (2,), got {ax.shape}")
    if not np.all(np.isfinite(ax)) or np.any(ax <= 0):
        raise ValueError(f"semi_axes must be positive and finite, got {ax.tolist()}")
    if not isinstance(laps, (int, np.integer)) or laps < 1:
        raise ValueError(f"laps must be a positive integer, got {laps!r}")
    if not isinstance(z_cycles_per_lap, (int, np.integer)) or z_cycles_per_lap < 0:
        raise ValueError(
            f"z_cycles_per_lap must be a non-negative integer, got {z_cycles_per_lap!r}"
        )
    lap_time = _positive(lap_time, "lap_time")
    ramp_time = _positive(ramp_time, "ramp_time")
    h = _as_scalar(z_amplitude, "z_amplitude")
    if ramp_time > laps * lap_time:
        raise ValueError(
            f"ramp_time ({ramp_time}) must not exceed laps * lap_time ({laps * lap_time})"
        )
    duration = laps * lap_time + ramp_time
    t = _sample_times(duration, dt)
    phase = _phase_profile(t, 2 * np.pi / lap_time, ramp_time, duration)
    phi, n = phase[0], float(z_cycles_per_lap)
    x = _chain(ax[0] * np.stack([np.cos(phi), -np.sin(phi), -np.cos(phi), np.sin(phi)]), phase)
    y = _chain(ax[1] * np.stack([np.sin(phi), np.cos(phi), -np.sin(phi), -np.cos(phi)]), phase)
    z = _chain(h * np.stack([np.sin(n * phi), n * np.cos(n * phi), -n**2 * np.sin(n * phi),
                             -n**3 * np.cos(n * phi)]), phase)
    d = np.stack([x, y, z], axis=-1)  # (4, N, 3)
    d[0] += c
    zeros = np.zeros(t.size)
    return {"t": t, "p": d[0], "v": d[1], "a": d[2], "j": d[3], "yaw": zeros,
            "yaw_rate": zeros.copy()}


_BACK_AND_FORTH_STROKE_TIME = {"slow": 2.5, "fast": 1.0}


def back_and_forth(
    axis: str = "x",
    distance: float = 2.0,
    speed: str | float = "slow",
    repetitions: int = 3,
    *,
    start: ArrayLike = (0.0, 0.0, 1.5),
    dt: float = 0.01,
) -> dict[str, FloatArray]:
    """Back-and-forth along one world axis: a minimum-snap trajectory through alternating points.

    The waypoints are ``start, start + distance e, start, start + distance e, ..., start``
    (``2 * repetitions`` strokes), rest to rest, with a total time of ``2 * repetitions`` mean
    stroke times redistributed by the snap-optimal time allocation (``optimize_times``). That
    allocation gives the first and last strokes (from and to rest) about 1.37 times the interior
    ones, and with it the vehicle turns round *at* each waypoint (velocity there below 1e-6 m/s)
    instead of overshooting the first and last turns.

    Parameters
    ----------
    axis : {"x", "y", "z"}
        World axis of the motion.
    distance : float
        Stroke length, m (negative goes the other way).
    speed : {"slow", "fast"} or float
        Mean stroke time: ``"slow"`` 2.5 s (for 2 m: about 1.4 m/s, 2.0 m/s^2, 12 deg tilt),
        ``"fast"`` 1.0 s (for 2 m: about 3.5 m/s, 12.6 m/s^2, 52 deg tilt, 24 N for the Iris,
        58% of its maximum thrust), or a time in s.
    repetitions : int
        Number of out-and-back cycles, >= 1.
    start : (3,) m
        Start and end point (a hover point).
    dt : float
        Sample spacing, s; the duration is rounded up to a whole number of samples.

    Returns
    -------
    dict with ``t, p, v, a, j, yaw, yaw_rate`` (yaw 0).
    """
    axes = {"x": 0, "y": 1, "z": 2}
    if axis not in axes:
        raise ValueError(f"axis must be one of 'x', 'y', 'z', got {axis!r}")
    if isinstance(speed, str):
        if speed not in _BACK_AND_FORTH_STROKE_TIME:
            raise ValueError(f"speed must be 'slow', 'fast' or a stroke time in s, got {speed!r}")
        stroke = _BACK_AND_FORTH_STROKE_TIME[speed]
    else:
        stroke = _positive(speed, "speed (stroke time)")
    dist = _as_scalar(distance, "distance")
    if dist == 0:
        raise ValueError("distance must be non-zero")
    if not isinstance(repetitions, (int, np.integer)) or repetitions < 1:
        raise ValueError(f"repetitions must be a positive integer, got {repetitions!r}")
    p0 = _as_vector3(start, "start")
    n_seg = 2 * repetitions
    waypoints = np.tile(p0, (n_seg + 1, 1))
    waypoints[1::2, axes[axis]] += dist
    total = math.ceil(n_seg * stroke / dt - 1e-9) * dt  # whole samples
    tr = min_snap_trajectory(waypoints, np.full(n_seg, total / n_seg), optimize_times=True)
    return tr.sample(dt)


# Relay: offsets from the start point and segment-duration proportions (see relay_manoeuvre).
_RELAY_OFFSETS = ((0.0, 0.0, 0.0), (0.0, 0.0, 3.0), (2.5, 0.0, 2.2), (13.5, -3.0, -4.5))
_RELAY_DURATION_SHARES = (1.6, 0.5, 3.0)


def concatenate(*pieces: dict[str, FloatArray], tol: float = 1e-6) -> dict[str, FloatArray]:
    """Join sampled trajectories end to start (each piece's time restarts at 0).

    Every piece must start where the previous one ended (position, velocity, acceleration,
    jerk, yaw and yaw rate within ``tol``) and use the same sample spacing; the duplicate sample
    at each join is dropped.
    """
    if not pieces:
        raise ValueError("concatenate needs at least one sampled trajectory")
    out = {k: np.asarray(v, dtype=np.float64) for k, v in pieces[0].items()}
    dt = float(out["t"][1] - out["t"][0]) if out["t"].size > 1 else None
    for i, piece in enumerate(pieces[1:], start=1):
        piece = {k: np.asarray(v, dtype=np.float64) for k, v in piece.items()}
        for key in ("p", "v", "a", "j", "yaw", "yaw_rate"):
            gap = float(np.max(np.abs(piece[key][0] - out[key][-1])))
            if gap > tol:
                raise ValueError(f"piece {i} does not start where piece {i - 1} ends: {key} jumps by {gap:.3g}")
        if dt is not None and piece["t"].size > 1 and abs(piece["t"][1] - piece["t"][0] - dt) > 1e-9:
            raise ValueError(f"piece {i} has another sample spacing than piece 0 ({dt})")
        t = out["t"][-1] + piece["t"][1:]
        out = {k: np.concatenate([out[k], t if k == "t" else piece[k][1:]]) for k in out}
    return out


def takeoff(start: ArrayLike, end: ArrayLike, duration: float, dt: float = 0.01) -> dict[str, FloatArray]:
    """A rest-to-rest minimum-snap segment from ``start`` to ``end`` (e.g. a vertical take-off)."""
    traj = min_snap_trajectory(np.stack([_as_vector3(start, "start"), _as_vector3(end, "end")]),
                               durations=[_positive(duration, "duration")])
    return traj.sample(dt)


def relay_manoeuvre(
    start: ArrayLike = (2.3, -1.5, 8.0),
    *,
    mirror: bool = False,
    mirror_plane_y: float = 0.0,
    peak_tilt_deg: float = 87.0,
    dt: float = 0.01,
) -> dict[str, FloatArray]:
    """An aggressive relay-style manoeuvre that pitches the thrust vector close to 90 degrees.

    A minimum-snap trajectory, rest to rest, through four points relative to ``start``:
    ``(0, 0, 0)``, a 3 m pop-up ``(0, 0, 3)``, the push-over point ``(2.5, 0, 2.2)`` and the end
    ``(13.5, -3, -4.5)``, with the segment durations in the proportions 1.6 : 0.5 : 3.0. In words:
    the vehicle climbs (winding back about half a metre in x), and as the climb is arrested at
    the top its vertical acceleration approaches ``-g`` just when it accelerates hardest in +x
    (about 8.4 m/s^2): the required thrust vector lies almost horizontal, pitched forward by
    ``peak_tilt_deg``, with about 0.85 m g of thrust. It then dives along an 11 m dash in x
    (peak speed about 9.5 m/s), brakes (the thrust peak, about 23 N, 56% of the Iris' 41.4 N,
    pitched back about 21 degrees) and comes to rest 4.5 m below and 3 m to the side of the
    start, about 5.2 s after it. The peak body rate the reference implies,
    ``|jerk_perp| / |a + g z|``, is about 3 rad/s.

    The total time is not fixed: it is the shortest whole number of samples for which the peak
    tilt of the sampled reference does not exceed ``peak_tilt_deg``, found by bisection (the
    tilt of every sample grows monotonically as the manoeuvre is sped up, since the
    accelerations scale with ``1 / total_time^2`` and gravity does not). Staying below 90 degrees
    keeps the vertical acceleration above ``-g``: the thrust never has to point downwards.

    Parameters
    ----------
    start : (3,) m
        Start point (ENU). The default is the Pegasus tutorial spawn point raised to 8 m.
    mirror : bool
        Reflect the whole trajectory in the plane ``y = mirror_plane_y`` (y velocity,
        acceleration, jerk, yaw and yaw rate change sign). With the defaults, the mirrored copy
        starts at (2.3, 1.5, 8) and the two vehicles stay at least 2.9 m apart throughout, which
        is what a two-vehicle run needs.
    mirror_plane_y : float
        The y coordinate of the mirror plane, m.
    peak_tilt_deg : float
        Target peak tilt, strictly between 0 and 90 degrees.
    dt : float
        Sample spacing, s.

    Returns
    -------
    dict with ``t, p, v, a, j, yaw, yaw_rate`` (yaw 0).
    """
    p0 = _as_vector3(start, "start")
    target = _as_scalar(peak_tilt_deg, "peak_tilt_deg")
    if not 0.0 < target < 90.0:
        raise ValueError(f"peak_tilt_deg must lie strictly between 0 and 90, got {target}")
    waypoints = p0 + np.asarray(_RELAY_OFFSETS)
    shares = np.asarray(_RELAY_DURATION_SHARES) / np.sum(_RELAY_DURATION_SHARES)

    def peak_tilt(total: float) -> float:
        s = min_snap_trajectory(waypoints, shares * total).sample(dt)
        return float(max_tilt_deg(s["a"]).max())

    # The peak tilt falls monotonically as the manoeuvre is slowed down (accelerations scale
    # with 1/total^2 while g does not), so bisect on the total time.
    lo, hi = 1.0, 8.0
    while peak_tilt(lo) <= target:
        lo *= 0.5
    while peak_tilt(hi) > target:
        hi *= 2.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if peak_tilt(mid) > target else (lo, mid)
    total = math.ceil(hi / dt - 1e-9) * dt  # whole samples; only slows it down (tilt <= target)
    sampled = min_snap_trajectory(waypoints, shares * total).sample(dt)
    if mirror:
        y0 = _as_scalar(mirror_plane_y, "mirror_plane_y")
        sampled["p"][:, 1] = 2.0 * y0 - sampled["p"][:, 1]
        for key in ("v", "a", "j"):
            sampled[key][:, 1] = 0.0 - sampled[key][:, 1]  # 0.0 - x: no negative zeros
        sampled["yaw"] = 0.0 - sampled["yaw"]  # a reflection in y reverses headings
        sampled["yaw_rate"] = 0.0 - sampled["yaw_rate"]
    return sampled
