"""Pegasus trajectory CSV files read as numpy rows, checked (numpy only, no JAX).

Pegasus' format: 15 comma-separated columns and no header,
``t, px, py, pz, vx, vy, vz, ax, ay, az, jx, jy, jz, yaw, yaw_rate``, rows stored last time
first. :func:`read_rows` gives the rows in increasing time; :func:`quadjax.load_csv` turns them
into a :class:`quadjax.Trajectory`. ``quadjax fly`` reads its trajectory here before JAX is
imported.
"""

from __future__ import annotations

import os

import numpy as np

__all__ = ["CSV_COLUMNS", "TrajectoryError", "read_rows"]

CSV_COLUMNS = (
    "t", "px", "py", "pz", "vx", "vy", "vz", "ax", "ay", "az", "jx", "jy", "jz", "yaw", "yaw_rate"
)


class TrajectoryError(ValueError):
    """A trajectory file or array is malformed; the message names the problem and where."""


def read_rows(path: str | os.PathLike, *, order: str = "auto") -> np.ndarray:
    """The rows of a Pegasus CSV file as an (N, 15) float array in increasing time.

    ``order``: ``"reversed"`` (last time first), ``"forward"``, or ``"auto"``: reversed when the
    first time is larger than the last. Blank lines, lines starting with ``#``, a byte-order mark
    and a header line naming the columns (``t,px,...,yaw_rate``) before the first row are skipped.

    Raises
    ------
    FileNotFoundError
        No such file.
    TrajectoryError
        Wrong column count (naming the line), a value that is not a number, NaN/inf, an empty
        file, or time that is not strictly monotonic.
    """
    path = os.fspath(path)
    if order not in ("auto", "reversed", "forward"):
        raise ValueError(f"order must be 'auto', 'reversed' or 'forward'; got {order!r}")
    if not os.path.isfile(path):
        raise FileNotFoundError(f"trajectory file not found: {path}")
    rows: list[list[float]] = []
    lines: list[int] = []
    # utf-8-sig: a byte-order mark (spreadsheet exports) is not part of the first number
    with open(path, "r", encoding="utf-8-sig") as f:
        for lineno, line in enumerate(f, start=1):
            text = line.strip()
            if not text or text.startswith("#"):
                continue
            fields = text.split(",")
            if not rows and [x.strip().lower() for x in fields] == list(CSV_COLUMNS):
                continue  # a header naming the columns, before the first row
            if len(fields) != len(CSV_COLUMNS):
                raise TrajectoryError(
                    f"{path}, line {lineno}: {len(fields)} columns, expected {len(CSV_COLUMNS)} "
                    f"({', '.join(CSV_COLUMNS)})"
                )
            try:
                rows.append([float(x) for x in fields])
            except ValueError:
                raise TrajectoryError(
                    f"{path}, line {lineno}: not all fields are numbers: {text!r}"
                ) from None
            lines.append(lineno)
    if not rows:
        raise TrajectoryError(f"{path}: the file holds no trajectory rows")
    data = np.asarray(rows)
    line_of = np.asarray(lines)
    bad = np.argwhere(~np.isfinite(data))
    if bad.size:
        r, c = bad[0]
        raise TrajectoryError(
            f"{path}, line {line_of[r]}: column {c + 1} ({CSV_COLUMNS[c]}) is {data[r, c]}; "
            f"{len(np.unique(bad[:, 0]))} line(s) contain NaN or inf"
        )
    reverse = order == "reversed" or (order == "auto" and data.shape[0] > 1 and data[0, 0] > data[-1, 0])
    if reverse:
        data, line_of = data[::-1], line_of[::-1]
    dt = np.diff(data[:, 0])
    if np.any(dt <= 0):
        r = int(np.argmax(dt <= 0))
        direction = "decreasing (last time first)" if reverse else "increasing"
        raise TrajectoryError(
            f"{path}: time is not strictly monotonic: expected {direction} time but line "
            f"{line_of[r]} has t = {data[r, 0]} and line {line_of[r + 1]} has t = {data[r + 1, 0]}"
        )
    return data
