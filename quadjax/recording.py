"""Recordings streamed to disk: :class:`NpyRecorder` writes the rows of a long rollout as they come.

:func:`quadjax.batch.rollout` with ``steps_per_call`` and ``rows_sink=NpyRecorder(...)`` hands
each call's recorded rows (numpy, ``(worlds, rows, ...)``) to the recorder, which writes them into
one ``.npy`` file per recorded quantity, memory-mapped (``numpy.lib.format.open_memmap``), so host
memory holds one call's rows at a time whatever the flight's length. The files are ordinary
``.npy`` arrays of shape ``(worlds, rows, ...)``: ``numpy.load(path, mmap_mode="r")`` reads them
back (:func:`load`), also while a flight is still being written.
"""

from __future__ import annotations

import json
import os
import re
from typing import Any

import jax
import numpy as np


def _name(path: tuple) -> str:
    """A file name for a pytree key path (``rows['_recording'][1].position`` -> ``_recording.1.position``)."""
    parts = []
    for k in path:
        for attr in ("key", "name", "idx"):
            if hasattr(k, attr):
                parts.append(str(getattr(k, attr)))
                break
        else:
            parts.append(str(k))
    name = ".".join(parts)
    for prefix, readable in (("_recording.0.", "statistics."), ("_recording.1.", "states."),
                             ("_recording.2", "rotor_ref")):
        if name.startswith(prefix):
            name = readable + name[len(prefix):]
    return re.sub(r"[^A-Za-z0-9_.-]", "_", name) or "rows"


class NpyRecorder:
    """Streams rows into ``directory/<quantity>.npy`` (one memory-mapped array per leaf of the
    rows pytree, shape ``(worlds, rows, ...)``).

    ``worlds``, ``rows``: the full recording's size (a batch's world count; ``num_steps //
    record_every``). The directory must not hold a recording already unless ``overwrite`` (its
    files are then replaced); ``index.json`` lists the files and how many rows of each world were
    written so far (``rows_written``), updated after every call.
    """

    def __init__(self, directory: str | os.PathLike, worlds: int, rows: int, overwrite: bool = False):
        self.directory = os.fspath(directory)
        if int(worlds) < 1 or int(rows) < 1:
            raise ValueError(f"NpyRecorder needs at least one world and one row; got worlds={worlds}, rows={rows}")
        self.worlds, self.rows = int(worlds), int(rows)
        if os.path.exists(self.directory) and not os.path.isdir(self.directory):
            raise ValueError(f"NpyRecorder: {self.directory!r} exists and is not a directory")
        index = os.path.join(self.directory, "index.json")
        if os.path.exists(index) and not overwrite:
            raise FileExistsError(f"{self.directory!r} already holds a recording (index.json); pass overwrite=True "
                                  "to replace it")
        os.makedirs(self.directory, exist_ok=True)
        self._files: dict[str, np.memmap] = {}
        self._written = np.zeros(self.worlds, np.int64)

    def __call__(self, first_world: int, first_row: int, rows: Any) -> None:
        flat = jax.tree_util.tree_flatten_with_path(rows)[0]
        for path, x in flat:
            x = np.asarray(x)
            name = _name(path)
            if name not in self._files:
                shape = (self.worlds, self.rows) + x.shape[2:]
                self._files[name] = np.lib.format.open_memmap(
                    os.path.join(self.directory, name + ".npy"), mode="w+", dtype=x.dtype, shape=shape)
            out = self._files[name]
            out[first_world:first_world + x.shape[0], first_row:first_row + x.shape[1]] = x
            out.flush()
        self._written[first_world:first_world + (flat[0][1].shape[0] if flat else 0)] = first_row + (
            flat[0][1].shape[1] if flat else 0)
        tmp = os.path.join(self.directory, "index.json.tmp")
        with open(tmp, "w") as f:
            json.dump({"files": sorted(f"{k}.npy" for k in self._files), "worlds": self.worlds, "rows": self.rows,
                       "rows_written": self._written.tolist()}, f)
        os.replace(tmp, os.path.join(self.directory, "index.json"))


def load(directory: str | os.PathLike) -> dict[str, np.ndarray]:
    """The arrays an :class:`NpyRecorder` wrote (memory-mapped, read-only), by quantity name."""
    directory = os.fspath(directory)
    index = os.path.join(directory, "index.json")
    if not os.path.exists(index):
        raise FileNotFoundError(f"{directory!r} holds no NpyRecorder recording (no index.json)")
    with open(index) as f:
        files = json.load(f)["files"]
    return {name[:-4]: np.load(os.path.join(directory, name), mmap_mode="r") for name in files}
