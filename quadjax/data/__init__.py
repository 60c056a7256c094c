"""Files shipped with quadjax: the built-in reference trajectories, by name.

The trajectories are Pegasus-format CSVs (``quadjax/data/trajectories/<name>.csv``, installed as
package data) designed by :mod:`quadjax.minsnap` (``tools/generate_trajectories.py`` in the
source repository writes them). :func:`quadjax.load_csv`, :func:`quadjax.NonlinearController`,
:func:`quadjax.tune.tune` and ``quadjax fly --trajectory`` accept a name wherever they accept a
path. This module uses the standard library only.
"""

from __future__ import annotations

import os
from importlib import resources

__all__ = ["resolve_trajectory", "trajectory_names", "trajectory_path"]

_SUFFIX = ".csv"


def _folder():
    return resources.files(__name__) / "trajectories"


def trajectory_names() -> tuple[str, ...]:
    """The built-in trajectories' names, sorted (e.g. ``"ellipse"``, ``"relay_90deg"``)."""
    return tuple(sorted(p.name[: -len(_SUFFIX)] for p in _folder().iterdir() if p.name.endswith(_SUFFIX)))


def trajectory_path(name: str) -> str:
    """The installed file of the built-in trajectory ``name``.

    Raises
    ------
    ValueError
        ``name`` is not one of :func:`trajectory_names`.
    """
    names = trajectory_names()
    if name not in names:
        raise ValueError(f"unknown built-in trajectory {name!r}; the built-in trajectories are {', '.join(names)}")
    return os.fspath(_folder() / f"{name}{_SUFFIX}")


def resolve_trajectory(path_or_name: str | os.PathLike) -> str:
    """A trajectory file's path: ``path_or_name`` itself when it is an existing file, else the
    built-in trajectory of that name (a bare name: no directory, no ``.csv``).

    Raises
    ------
    FileNotFoundError
        Neither a file nor a built-in name; the message lists the built-in names.
    """
    path = os.fspath(path_or_name)
    if os.path.isfile(path):
        return path
    if os.path.isdir(path):
        raise FileNotFoundError(f"trajectory file {path!r} is a directory; expected a CSV file or a built-in name")
    names = trajectory_names()
    if path in names:
        return trajectory_path(path)
    raise FileNotFoundError(f"trajectory file not found: {path} (or give a built-in name: {', '.join(names)})")
