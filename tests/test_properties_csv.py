"""Property-based tests (hypothesis, derandomized: tests/conftest.py) of the trajectory CSV files.

The reference is Python's own text handling: a row written with ``fmt`` is the float that
``float(fmt % x)`` parses, so a file read back must hold exactly those numbers (float64), and a
file that is not a valid trajectory must be refused naming the file and the line (and the column
for a bad value). numpy-level code apart from one ``device_put`` per column: no compilation.
"""

from __future__ import annotations

import os
import tempfile

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import assume, given, settings, strategies as st

import quadjax as qj
from quadjax.trajectories import CSV_COLUMNS, TrajectoryError

NCOL = len(CSV_COLUMNS)

finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, allow_infinity=False)
wide = st.floats(allow_nan=False, allow_infinity=False, width=64)  # any finite float64


@st.composite
def tables(draw, min_rows=1, max_rows=40, values=finite):
    """(N, 15) float64 rows in strictly increasing time, with arbitrary (finite) other columns."""
    n = draw(st.integers(min_rows, max_rows))
    t0 = draw(st.floats(-100.0, 100.0))
    steps = draw(st.lists(st.floats(1e-3, 10.0), min_size=n - 1, max_size=n - 1))
    t = t0 + np.concatenate([[0.0], np.cumsum(steps)])
    assume(np.all(np.diff(t) > 0))
    rest = draw(st.lists(st.lists(values, min_size=NCOL - 1, max_size=NCOL - 1), min_size=n, max_size=n))
    return np.column_stack([t, np.asarray(rest, dtype=np.float64).reshape(n, NCOL - 1)])


_DIR = tempfile.TemporaryDirectory(prefix="quadjax-csv-")  # removed at exit; one file per example
_COUNT = iter(range(1 << 62))


def _tmpfile(text: str | bytes) -> str:
    path = os.path.join(_DIR.name, f"traj{next(_COUNT)}.csv")
    with open(path, "wb") as f:
        f.write(text.encode("utf-8") if isinstance(text, str) else text)
    return path


def _load64(path, **kw) -> np.ndarray:
    with jax.enable_x64(True):
        traj = qj.load_csv(path, dtype=jnp.float64, **kw)
        assert traj.t.dtype == jnp.float64
        return traj.to_numpy()


def _written(rows: np.ndarray, fmt: str) -> np.ndarray:
    """What a reader parses back from ``rows`` written with ``fmt`` (the reference)."""
    return np.vectorize(lambda x: float(fmt % x))(rows)


# ------------------------------------------------------------------------------- round trips
@given(rows=tables(), reverse=st.booleans(), fmt=st.sampled_from(["%.10g", "%.17g", "%.6e", "%.16e"]))
def test_save_then_load_gives_back_the_written_numbers(rows, reverse, fmt):
    written = _written(rows, fmt)
    assume(np.all(np.diff(written[:, 0]) > 0))  # a coarse format may merge times (next test)
    path = _tmpfile("")
    qj.save_csv(path, rows, reverse=reverse, fmt=fmt, overwrite=True)
    raw = np.loadtxt(path, delimiter=",", ndmin=2)
    np.testing.assert_array_equal(raw, written[::-1] if reverse else written)  # Pegasus' order by default
    np.testing.assert_array_equal(_load64(path), written)
    if fmt in ("%.17g", "%.16e"):  # round-trip formats: bit-exact
        np.testing.assert_array_equal(_load64(path), rows)
    if len(rows) > 1:  # the order is detected, or given
        order = "reversed" if reverse else "forward"
        np.testing.assert_array_equal(_load64(path, order=order), written)
        with pytest.raises(TrajectoryError, match="not strictly monotonic"):
            qj.load_csv(path, order="forward" if reverse else "reversed")


@given(rows=tables(values=wide), fmt=st.sampled_from(["%.10g", "%.4g"]))
def test_save_never_writes_a_file_that_load_refuses(rows, fmt):
    """A trajectory that save_csv accepts must read back; if the format cannot hold it (times that
    round to the same text, a finite value that rounds to inf), save_csv refuses it instead."""
    path = _tmpfile("")
    try:
        qj.save_csv(path, rows, fmt=fmt, overwrite=True)
    except TrajectoryError as exc:
        written = _written(rows, fmt)
        assert not (np.all(np.isfinite(written)) and np.all(np.diff(written[:, 0]) > 0)), str(exc)
        assert "fmt" in str(exc)
        return
    np.testing.assert_array_equal(_load64(path), _written(rows, fmt))


@given(rows=tables(max_rows=8))
def test_trajectory_object_round_trip_float32(rows):
    """A float32 Trajectory written and read back holds the same float32 numbers."""
    rows32 = rows.astype(np.float32).astype(np.float64)
    assume(np.all(np.diff(rows32[:, 0]) > 0))
    traj = qj.trajectories.from_array(rows32, dtype=jnp.float32)
    path = _tmpfile("")
    qj.save_csv(path, traj, fmt="%.9g", overwrite=True)  # 9 significant digits hold any float32
    back = qj.load_csv(path, dtype=jnp.float32)
    assert back.t.dtype == jnp.float32 and int(back.length) == len(rows)
    np.testing.assert_array_equal(back.to_numpy(), traj.to_numpy())


@given(
    rows=tables(max_rows=12),
    sep=st.sampled_from([",", ", ", " ,", "\t,\t", " , "]),
    indent=st.sampled_from(["", " ", "\t"]),
    newline=st.sampled_from(["\n", "\r\n"]),
    blank_every=st.integers(0, 4),
    comment=st.booleans(),
    header=st.booleans(),
    bom=st.booleans(),
    trailing_newline=st.booleans(),
)
def test_odd_but_valid_files_load(rows, sep, indent, newline, blank_every, comment, header, bom,
                                  trailing_newline):
    """Whitespace around fields, CRLF, blank and comment lines, a header naming the 15 columns,
    a UTF-8 byte-order mark, no final newline, and Python's float spellings ('1e-3', '+.5', '5.')."""
    spell = [lambda x: repr(float(x)), lambda x: "%.17e" % x, lambda x: "%+.17E" % x]
    lines = []
    if comment:
        lines.append("# generated by hand")
    if header:
        lines.append(sep.join(CSV_COLUMNS))
    for i, row in enumerate(rows):
        lines.append(indent + sep.join(spell[(i + j) % 3](x) for j, x in enumerate(row)) + indent)
        if blank_every and i % blank_every == 0:
            lines.append("   " if i % 2 else "")
    text = newline.join(lines) + (newline if trailing_newline else "")
    path = _tmpfile(("\ufeff" if bom else "") + text)
    np.testing.assert_array_equal(_load64(path), rows)


@settings(max_examples=4)
@given(n=st.integers(2000, 10000), dt=st.sampled_from([0.01, 0.004, 1e-3]))
def test_many_rows(n, dt):
    t = np.arange(n) * dt
    rows = np.zeros((n, NCOL))
    rows[:, 0] = t
    rows[:, 1:4] = np.column_stack([np.cos(t), np.sin(t), 1.0 + 0.1 * t])
    path = _tmpfile("")
    qj.save_csv(path, rows, fmt="%.17g", overwrite=True)
    np.testing.assert_array_equal(_load64(path), rows)


# ------------------------------------------------------------------------ invalid files refused
def _text(rows: np.ndarray) -> list[str]:
    return [",".join(repr(float(x)) for x in row) for row in rows]


@given(rows=tables(min_rows=2, max_rows=12), data=st.data())
def test_non_monotonic_time_is_refused_naming_both_lines(rows, data):
    k = data.draw(st.integers(1, len(rows) - 1), label="row")
    bad = rows.copy()
    bad[k, 0] = bad[k - 1, 0] - data.draw(st.sampled_from([0.0, 1e-9, 0.5]), label="step back")
    reverse = data.draw(st.booleans(), label="reversed file")
    lines = _text(bad[::-1] if reverse else bad)
    path = _tmpfile("\n".join(lines) + "\n")
    with pytest.raises(TrajectoryError) as err:
        qj.load_csv(path, order="reversed" if reverse else "forward")
    msg = str(err.value)
    line_k = len(rows) - k if reverse else k + 1  # the 1-based line of row k
    assert path in msg and "monotonic" in msg
    assert f"line {line_k} " in msg, msg


@given(rows=tables(max_rows=12), data=st.data())
def test_non_finite_value_is_refused_naming_line_and_column(rows, data):
    r = data.draw(st.integers(0, len(rows) - 1), label="row")
    c = data.draw(st.integers(0, NCOL - 1), label="column")
    spelled = data.draw(st.sampled_from(["nan", "NaN", "inf", "-inf", "Infinity", "1e999"]), label="value")
    lines = _text(rows)
    fields = lines[r].split(",")
    fields[c] = spelled
    lines[r] = ",".join(fields)
    path = _tmpfile("\n".join(lines) + "\n")
    with pytest.raises(TrajectoryError) as err:
        qj.load_csv(path, order="forward")
    msg = str(err.value)
    assert path in msg and f"line {r + 1}:" in msg and f"column {c + 1} ({CSV_COLUMNS[c]})" in msg, msg


@given(rows=tables(max_rows=12), data=st.data())
def test_wrong_column_count_is_refused_naming_the_line(rows, data):
    r = data.draw(st.integers(0, len(rows) - 1), label="row")
    count = data.draw(st.integers(1, 30).filter(lambda k: k != NCOL), label="columns")
    lines = _text(rows)
    fields = (lines[r].split(",") * 3)[:count]
    lines[r] = ",".join(fields)
    path = _tmpfile("\n".join(lines) + "\n")
    with pytest.raises(TrajectoryError) as err:
        qj.load_csv(path)
    msg = str(err.value)
    assert path in msg and f"line {r + 1}:" in msg and f"{count} columns, expected {NCOL}" in msg, msg


@given(rows=tables(max_rows=6), data=st.data())
def test_text_that_is_not_a_number_is_refused_naming_the_line(rows, data):
    r = data.draw(st.integers(0, len(rows) - 1), label="row")
    c = data.draw(st.integers(0, NCOL - 1), label="column")
    junk = data.draw(st.sampled_from(["", "x", "1.0.0", "0x10", "1,5", "--1", "'1'", "t"]), label="text")
    lines = _text(rows)
    fields = lines[r].split(",")
    fields[c] = junk
    lines[r] = ",".join(fields)
    path = _tmpfile("\n".join(lines) + "\n")
    with pytest.raises(TrajectoryError) as err:
        qj.load_csv(path)
    msg = str(err.value)
    assert path in msg and f"line {r + 1}:" in msg, msg


@given(text=st.lists(st.sampled_from(["", "   ", "\t", "# a comment", "#"]), max_size=5),
       newline=st.sampled_from(["\n", "\r\n"]))
def test_empty_file_is_refused_naming_it(text, newline):
    path = _tmpfile(newline.join(text))
    with pytest.raises(TrajectoryError, match="no trajectory rows") as err:
        qj.load_csv(path)
    assert path in str(err.value)


@given(rows=tables(max_rows=6), data=st.data())
def test_invalid_arrays_are_refused_before_anything_is_written(rows, data):
    bad = rows.copy()
    kind = data.draw(st.sampled_from(["nan", "inf", "time", "columns"]), label="defect")
    if kind == "nan":
        bad[data.draw(st.integers(0, len(rows) - 1)), data.draw(st.integers(0, NCOL - 1))] = np.nan
    elif kind == "inf":
        bad[data.draw(st.integers(0, len(rows) - 1)), data.draw(st.integers(0, NCOL - 1))] = -np.inf
    elif kind == "time":
        assume(len(rows) > 1)
        bad[-1, 0] = bad[0, 0]
    else:
        bad = bad[:, :data.draw(st.integers(1, NCOL - 1))]
    path = _tmpfile("")
    os.remove(path)
    with pytest.raises(TrajectoryError) as err:
        qj.save_csv(path, bad, overwrite=True)
    assert path in str(err.value)
    assert not os.path.exists(path)


@given(rows=tables(min_rows=2, max_rows=6), data=st.data())
def test_times_that_collide_in_the_working_precision_are_refused(rows, data):
    """Times distinct in float64 but equal in float32 would give a float32 trajectory with repeated
    times (a zero-length row interval): refused when the target dtype is float32."""
    k = data.draw(st.integers(1, len(rows) - 1), label="row")
    bad = rows.copy()
    bad[:, 0] = 1000.0 + np.arange(len(rows), dtype=np.float64)
    bad[k, 0] = bad[k - 1, 0] + 1e-6  # distinct in float64, the same float32 near 1000
    assert np.float32(bad[k, 0]) == np.float32(bad[k - 1, 0])
    with pytest.raises(TrajectoryError, match="float32") as err:
        qj.trajectories.from_array(bad, dtype=jnp.float32)
    assert f"t[{k - 1}]" in str(err.value)
    with jax.enable_x64(True):
        traj = qj.trajectories.from_array(bad, dtype=jnp.float64)
        np.testing.assert_array_equal(traj.to_numpy(), bad)
