"""Reference trajectories: Pegasus CSV files, the seed's built-in Gaussian curve, and sampling.

A tabulated trajectory is a :class:`Trajectory` pytree (time, position, velocity, acceleration,
jerk, yaw, yaw rate; world frame ENU). It is data, not code, so a batch of worlds can fly a batch
of trajectories: rows past ``length`` are padding and are never reached by the samplers.

Pegasus' CSV format: 15 comma-separated columns and no header,
``t, px, py, pz, vx, vy, vz, ax, ay, az, jx, jy, jz, yaw, yaw_rate``, 0.01 s between rows,
rows stored **last time first** (the seed flips them when loading). :func:`load_csv` accepts
either order and :func:`save_csv` writes Pegasus' order. The built-in trajectories load by name
(:func:`builtin_names`, :func:`builtin`, or ``load_csv("ellipse")``).

Sampling, at controller time ``t``:

* ``"row"`` (the seed's rule, default): keep a row index; each control step it advances by at
  most one row, when ``t >= t[index + 1]`` (the controller's ``t`` is ``t0 + k dt`` from its
  integer step count, and a row time within ``dt / 8`` after a step counts as that step, so
  float32 and float64 pick the same rows; Pegasus' float64 running sum ``t += dt`` misses some
  of those exact ties by rounding). See :func:`advance_index`.
* ``"linear"``: linear interpolation between rows, clamped at both ends. See :func:`interpolate`.
"""

from __future__ import annotations

import os
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from quadjax.data import resolve_trajectory, trajectory_names, trajectory_path
from quadjax.trajectory_csv import CSV_COLUMNS, TrajectoryError, read_rows
from quadjax._pytree import pytree_dataclass

Array = jax.Array

SAMPLING_MODES = ("row", "linear")


@pytree_dataclass
class Reference:
    """The reference for one control step (world frame ENU)."""

    p: Array
    v: Array
    a: Array
    j: Array
    yaw: Array
    yaw_rate: Array


@pytree_dataclass
class Trajectory:
    """A tabulated reference: ``N`` rows in increasing time, of which the first ``length`` are real.

    Attributes
    ----------
    t: (N,) s.   p, v, a, j: (N, 3) position, velocity, acceleration, jerk.
    yaw, yaw_rate: (N,) rad, rad/s.   length: integer scalar, number of valid rows.
    """

    t: Array
    p: Array
    v: Array
    a: Array
    j: Array
    yaw: Array
    yaw_rate: Array
    length: Array

    @property
    def duration(self) -> Array:
        """Time of the last valid row (read on the host when nothing is traced: no program to
        compile for it)."""
        if isinstance(self.t, jax.core.Tracer) or isinstance(self.length, jax.core.Tracer) or np.ndim(self.length):
            return self.t[self.length - 1]
        return np.asarray(self.t)[int(self.length) - 1]

    @property
    def num_rows(self) -> int:
        """Allocated rows, padding included."""
        return self.t.shape[-1]

    def time_at(self, index: Array) -> Array:
        """The time of row ``index``."""
        return self.t[index]

    def row(self, index: Array) -> Reference:
        """The reference stored in row ``index``."""
        return Reference(
            p=self.p[index], v=self.v[index], a=self.a[index], j=self.j[index],
            yaw=self.yaw[index], yaw_rate=self.yaw_rate[index],
        )

    def to_numpy(self) -> np.ndarray:
        """The valid rows as an (length, 15) array in increasing time (CSV column order)."""
        n = int(self.length)
        cols = [np.asarray(self.t)[:n, None]]
        cols += [np.asarray(getattr(self, k))[:n] for k in ("p", "v", "a", "j")]
        cols += [np.asarray(self.yaw)[:n, None], np.asarray(self.yaw_rate)[:n, None]]
        return np.concatenate(cols, axis=1)


def check_rows(rows: np.ndarray, *, source: str = "array", dtype=None) -> np.ndarray:
    """Validate an (N, 15) array in increasing time (as float64), and again in ``dtype`` (the
    working precision, default JAX's float): returns it as float64; raises :class:`TrajectoryError`."""
    rows = np.asarray(rows, dtype=float)
    if rows.ndim != 2 or rows.shape[1] != len(CSV_COLUMNS):
        raise TrajectoryError(
            f"{source}: a trajectory needs {len(CSV_COLUMNS)} columns ({', '.join(CSV_COLUMNS)}); "
            f"got shape {rows.shape}"
        )
    if rows.shape[0] == 0:
        raise TrajectoryError(f"{source}: the trajectory has no rows")
    bad = np.argwhere(~np.isfinite(rows))
    if bad.size:
        r, c = bad[0]
        raise TrajectoryError(
            f"{source}: row {r} column {c} ({CSV_COLUMNS[c]}) is {rows[r, c]}; "
            f"{len(np.unique(bad[:, 0]))} row(s) contain NaN or inf"
        )
    dt = np.diff(rows[:, 0])
    if np.any(dt <= 0):
        r = int(np.argmax(dt <= 0))
        raise TrajectoryError(
            f"{source}: time is not strictly increasing: t[{r}] = {rows[r, 0]} is followed by "
            f"t[{r + 1}] = {rows[r + 1, 0]}"
        )
    dtype = np.dtype(dtype or jnp.result_type(float))
    # the checks again in the working precision: a finite float64 value beyond its range becomes
    # inf, and times closer than its resolution become equal (a zero-length row interval)
    with np.errstate(over="ignore"):
        cast = rows.astype(dtype)
    bad = np.argwhere(~np.isfinite(cast))
    if bad.size:
        r, c = bad[0]
        raise TrajectoryError(
            f"{source}: row {r} column {c} ({CSV_COLUMNS[c]}) is {rows[r, c]}, beyond the range of {dtype}"
        )
    if np.any(np.diff(cast[:, 0]) <= 0):
        r = int(np.argmax(np.diff(cast[:, 0]) <= 0))
        raise TrajectoryError(
            f"{source}: t[{r}] = {float(rows[r, 0])!r} and t[{r + 1}] = {float(rows[r + 1, 0])!r} are the same time in "
            f"{dtype} (time must be strictly increasing in the working precision); use float64 "
            "(jax_enable_x64) or rows further apart"
        )
    return rows


def from_array(rows: np.ndarray, *, source: str = "array", dtype=None) -> Trajectory:
    """A trajectory from an (N, 15) array in increasing time, validated (:func:`check_rows`)."""
    dtype = np.dtype(dtype or jnp.result_type(float))
    rows = check_rows(rows, source=source, dtype=dtype)
    a = lambda x: jax.device_put(np.asarray(x, dtype))  # noqa: E731  (no eager compile per column)
    return Trajectory(
        t=a(rows[:, 0]), p=a(rows[:, 1:4]), v=a(rows[:, 4:7]), a=a(rows[:, 7:10]),
        j=a(rows[:, 10:13]), yaw=a(rows[:, 13]), yaw_rate=a(rows[:, 14]),
        length=jnp.asarray(rows.shape[0], jnp.int32),
    )


def from_arrays(
    t: Sequence[float], p, v=None, a=None, j=None, yaw=None, yaw_rate=None, *, dtype=None
) -> Trajectory:
    """A trajectory from separate arrays; missing derivatives and yaw are zero."""
    t = np.asarray(t, dtype=float).reshape(-1)
    n = t.shape[0]
    def vec(name, x):
        x = np.zeros((n, 3)) if x is None else np.asarray(x, dtype=float)
        if x.shape != (n, 3):
            raise TrajectoryError(f"{name} must have shape ({n}, 3) to match t; got {x.shape}")
        return x
    def scal(name, x):
        x = np.zeros((n,)) if x is None else np.asarray(x, dtype=float).reshape(-1)
        if x.shape != (n,):
            raise TrajectoryError(f"{name} must have {n} entries to match t; got {x.shape}")
        return x
    rows = np.concatenate(
        [t[:, None], vec("p", p), vec("v", v), vec("a", a), vec("j", j),
         scal("yaw", yaw)[:, None], scal("yaw_rate", yaw_rate)[:, None]],
        axis=1,
    )
    return from_array(rows, dtype=dtype)


def builtin_names() -> tuple[str, ...]:
    """Names of the built-in trajectories shipped with quadjax (:mod:`quadjax.data`)."""
    return trajectory_names()


def builtin(name: str, *, dtype=None) -> Trajectory:
    """The built-in trajectory ``name`` (one of :func:`builtin_names`, e.g. ``"ellipse"``)."""
    return load_csv(trajectory_path(name), dtype=dtype)


def load_csv(path: str | os.PathLike, *, order: str = "auto", dtype=None) -> Trajectory:
    """Load a Pegasus trajectory CSV (15 columns; blank lines, ``#`` comments and a header line
    naming the columns, ``t,px,...,yaw_rate``, are skipped).

    Parameters
    ----------
    path:
        A CSV file, or the name of a built-in trajectory (:func:`builtin_names`, e.g.
        ``"ellipse"``); an existing file of that name comes first.
    order:
        ``"reversed"`` (Pegasus' files: last time first), ``"forward"``, or ``"auto"`` (default):
        reversed when the first time is larger than the last.

    Raises
    ------
    FileNotFoundError
        If the file does not exist and ``path`` is not a built-in name.
    TrajectoryError
        Wrong column count (naming the line), a value that is not a number, NaN/inf, an empty
        file, or time that is not strictly monotonic.
    """
    path = resolve_trajectory(path)
    return from_array(read_rows(path, order=order), source=path, dtype=dtype)


def save_csv(path: str | os.PathLike, trajectory: Trajectory | np.ndarray, *, reverse: bool = True,
             fmt: str = "%.10g", overwrite: bool = False) -> str:
    """Write a trajectory in Pegasus' CSV format (last time first unless ``reverse=False``).

    ``trajectory`` is a :class:`Trajectory` or an (N, 15) array in increasing time; it is
    validated (column count, finite values, increasing time), and so are the numbers as ``fmt``
    prints them, before anything is written: a file that :func:`load_csv` would refuse is never
    written. The file is written as named; an existing file is refused unless ``overwrite=True``,
    a directory is refused, and the write is atomic (:func:`quadjax.files.write_atomic`). Returns
    the path.
    """
    from quadjax.files import write_atomic

    rows = trajectory.to_numpy() if isinstance(trajectory, Trajectory) else np.asarray(trajectory)
    source = os.fspath(path)
    rows = check_rows(rows, source=source, dtype=np.float64)  # validate before writing
    lines = [",".join(fmt % x for x in row) for row in (rows[::-1] if reverse else rows)]
    # what a reader parses back: a format too coarse for the data (times that print alike, a finite
    # value that prints beyond the float range) must not leave a file that load_csv refuses
    parsed = np.array([[float(x) for x in line.split(",")] for line in lines])
    try:
        check_rows(parsed[::-1] if reverse else parsed, source=f"{source} (as written with fmt={fmt!r})",
                   dtype=np.float64)
    except TrajectoryError as exc:
        raise TrajectoryError(f"{exc}; nothing written: use a finer fmt, e.g. fmt='%.17g'") from None
    text = ("\n".join(lines) + "\n").encode("utf-8")
    return write_atomic(path, lambda f: f.write(text), overwrite=overwrite, what="trajectory file")


def pad(trajectory: Trajectory, num_rows: int) -> Trajectory:
    """Pad to ``num_rows`` rows by repeating the last row (``length`` is kept), for batching."""
    n = trajectory.num_rows
    if num_rows < n:
        raise TrajectoryError(f"cannot pad a {n}-row trajectory to {num_rows} rows")
    idx = jnp.minimum(jnp.arange(num_rows), trajectory.length - 1)
    fields = {k: getattr(trajectory, k)[idx] for k in ("t", "p", "v", "a", "j", "yaw", "yaw_rate")}
    return Trajectory(length=trajectory.length, **fields)


# ---------------------------------------------------------------------------------- sampling
def advance_index(trajectory: Trajectory, index: Array, time: Array, tolerance: Array | float = 0.0) -> Array:
    """The seed's row rule: move to the next row when ``time >= t[index + 1] - tolerance`` (one
    row a call). ``tolerance`` absorbs the rounding of ``time`` and of the stored row times at
    exact ties (the controller passes ``dt / 8``)."""
    nxt = jnp.minimum(index + 1, trajectory.length - 1)
    step = (index < trajectory.length - 1) & (time >= trajectory.time_at(nxt) - tolerance)
    return jnp.where(step, index + 1, index)


def interpolate(trajectory: Trajectory, time: Array) -> Reference:
    """Linear interpolation between rows at ``time`` (clamped to the first and last valid rows)."""
    n = trajectory.length
    t = trajectory.t
    # index of the row at or before `time`, within [0, n-2] so that i+1 is valid
    i = jnp.clip(jnp.searchsorted(t, time, side="right") - 1, 0, jnp.maximum(n - 2, 0))
    i1 = jnp.minimum(i + 1, n - 1)
    span = t[i1] - t[i]
    w = jnp.where(span > 0, jnp.clip((time - t[i]) / jnp.where(span > 0, span, 1.0), 0.0, 1.0), 0.0)
    lo, hi = trajectory.row(i), trajectory.row(i1)
    return jax.tree_util.tree_map(lambda a, b: a + w * (b - a), lo, hi)


def gaussian(time: Array, s: float = 0.6, reverse: bool = False) -> Reference:
    """The seed's built-in trajectory: ``x = t``, ``y = exp(-t^2 / 2s^2) / s``, ``z = y + 1``.

    ``reverse`` mirrors ``y`` to ``4.5 - exp(-t^2 / 2s^2) / s`` (two vehicles flying it face each
    other). Yaw is 0. Velocity, acceleration and jerk are the exact derivatives.
    """
    t = jnp.asarray(time)
    g = jnp.exp(-0.5 * (t / s) ** 2)
    y0 = g / s
    y1 = -t * g / s**3
    y2 = (t**2 / s**5 - 1.0 / s**3) * g
    y3 = (3.0 * t / s**5 - t**3 / s**7) * g
    sign = -1.0 if reverse else 1.0
    offset = 4.5 if reverse else 0.0
    zero, one = jnp.zeros_like(t), jnp.ones_like(t)
    return Reference(
        p=jnp.stack([t, offset + sign * y0, y0 + 1.0]),
        v=jnp.stack([one, sign * y1, y1]),
        a=jnp.stack([zero, sign * y2, y2]),
        j=jnp.stack([zero, sign * y3, y3]),
        yaw=zero,
        yaw_rate=zero,
    )


#: The built-in trajectory's parameter value at the first control step is -5 + dt.
GAUSSIAN_START_TIME = -5.0
