"""The controller's gains as text and JSON files, checked (standard library only, no JAX).

Two spellings, both read here so that they are checked before any JAX work:

* gain text, ``quadjax fly --gains``: ``"Kp=10,Ki=0.5,Kr=2/2/3"`` (a scalar sets all three axes,
  ``x/y/z`` sets them one by one): :func:`parse_gains`;
* gains JSON, as :func:`quadjax.tune.save_gains` writes it (``{"gains": {"Kp": [x, y, z], ...}}``)
  or a plain ``{"Kp": ..., ...}`` object: :func:`read_gains_file`; the controller options the
  gains were tuned with (``"controller": {...}``): :func:`read_controller_options`.

Every value must be a finite number ``>= 0`` (``> 0`` with ``positive=True``, as tuning in log
space needs); the errors name the gain, the value and, for files, the file.
"""

from __future__ import annotations

import json
import math
import os
from typing import Any

from quadjax.constants import DEFAULT_GAINS

__all__ = ["CONTROLLER_OPTIONS", "FEEDFORWARD_FLOOR_RULE", "GAIN_NAMES", "MIN_FEEDFORWARD_FLOOR", "check_gain", "parse_gains",
           "read_controller_options", "read_gains_file", "valid_feedforward_floor"]

#: The gains, in order: position, velocity, integral, attitude, angular rate.
GAIN_NAMES = tuple(DEFAULT_GAINS)


def check_gain(name: str, value: Any, *, positive: bool = False, where: str = "") -> float | list[float]:
    """``value`` as a float or 3 floats, checked; ``where`` prefixes the error message (a file).

    Raises
    ------
    ValueError
        Unknown name; not a number or 3 numbers; not finite; negative (or zero with ``positive``).
    """
    prefix = f"{where}: " if where else ""
    if name not in DEFAULT_GAINS:
        raise ValueError(f"{prefix}unknown gain {name!r}; the gains are {', '.join(GAIN_NAMES)}")
    values = value if isinstance(value, (list, tuple)) else [value]
    if len(values) not in (1, 3) or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
        raise ValueError(f"{prefix}gain {name} is {value!r}; expected a number or 3 numbers (x, y, z)")
    values = [float(v) for v in values]
    for v in values:
        if positive and not (math.isfinite(v) and v > 0):
            raise ValueError(f"{prefix}gain {name} = {value!r} is not positive and finite; tuning works on "
                             "log(gains), so every value must be a finite number > 0")
        if not (math.isfinite(v) and v >= 0):
            raise ValueError(f"{prefix}gain {name} = {value!r} is negative or not finite; every value must be "
                             "a finite number >= 0")
    return values[0] if len(values) == 1 else values


def parse_gains(text: str | None, *, positive: bool = False) -> dict:
    """``"Kp=10,Ki=0.5,Kr=2/2/3"`` -> ``{"Kp": 10.0, "Ki": 0.5, "Kr": [2.0, 2.0, 3.0]}``, checked."""
    gains: dict = {}
    if not text:
        return gains
    for item in text.split(","):
        item = item.strip()
        if not item:
            continue
        if "=" not in item:
            raise ValueError(f"gain {item!r} is not of the form NAME=VALUE (e.g. Kp=10)")
        name, value = (s.strip() for s in item.split("=", 1))
        if name not in DEFAULT_GAINS:
            raise ValueError(f"unknown gain {name!r}; the gains are {', '.join(GAIN_NAMES)}")
        try:
            parts = [float(v) for v in value.split("/")]
        except ValueError:
            raise ValueError(f"gain {name} has a non-numeric value {value!r}; expected a number or x/y/z") from None
        if len(parts) not in (1, 3):
            raise ValueError(f"gain {name} needs 1 value (all axes) or 3 values x/y/z; got {value!r}")
        if name in gains:
            raise ValueError(f"gain {name} is given twice ({text!r})")
        gains[name] = check_gain(name, parts[0] if len(parts) == 1 else parts, positive=positive)
    return gains


def _read_document(path: str | os.PathLike) -> tuple[str, dict]:
    path = os.fspath(path)
    if os.path.isdir(path):
        raise ValueError(f"gains file {path!r} is a directory; expected a JSON file")
    if not os.path.isfile(path):
        raise FileNotFoundError(f"gains file not found: {path}")
    try:
        with open(path, encoding="utf-8") as f:
            doc = json.load(f)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: not a JSON file ({e})") from None
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: expected a JSON object with the gains; got {type(doc).__name__}")
    return path, doc


def read_gains_file(path: str | os.PathLike, *, positive: bool = False) -> dict:
    """The gains of a JSON file (``{"gains": {...}}`` or a plain object of gains), checked.

    Raises
    ------
    FileNotFoundError
        No such file.
    ValueError
        Not JSON, not an object, no gains, or a gain :func:`check_gain` refuses (named with the file).
    """
    path, doc = _read_document(path)
    gains = doc.get("gains", doc)
    if not isinstance(gains, dict):
        raise ValueError(f"{path}: 'gains' must be an object like {{\"Kp\": [10, 10, 10], ...}}")
    # a plain object's controller options are read_controller_options' business, not a gain
    gains = {k: v for k, v in gains.items() if k in DEFAULT_GAINS or ("gains" not in doc and k != "controller")}
    if not gains:
        raise ValueError(f"{path}: no gains found (expected keys {', '.join(GAIN_NAMES)})")
    return {k: check_gain(k, v, positive=positive, where=path) for k, v in gains.items()}


#: The smallest positive ``feedforward_floor``: below it ``f m g`` nears the float32 denormals.
MIN_FEEDFORWARD_FLOOR = 1e-3
#: What a ``feedforward_floor`` must be (:func:`quadjax.NonlinearController`), for error messages.
FEEDFORWARD_FLOOR_RULE = (f"a finite number >= 0 (a fraction of the hover thrust m g, e.g. 0.5; 0: the tutorial's "
                          f"law; a positive one at least {MIN_FEEDFORWARD_FLOOR:g})")


def valid_feedforward_floor(value: Any) -> bool:
    """Whether ``value`` is one number that :data:`FEEDFORWARD_FLOOR_RULE` allows (no JAX)."""
    return (isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
            and (value == 0 or value >= MIN_FEEDFORWARD_FLOOR))


#: The controller options a gains file may carry (``"controller": {...}``, as
#: :meth:`quadjax.tune.TuneResult.save` writes the ones the gains were tuned with), and the rule
#: each value follows.
_OPTION_RULES = {"feedforward_floor": (valid_feedforward_floor, FEEDFORWARD_FLOOR_RULE)}
CONTROLLER_OPTIONS = tuple(_OPTION_RULES)


def read_controller_options(path: str | os.PathLike) -> dict:
    """The controller options of a gains file (``{"controller": {"feedforward_floor": 0.5}}``),
    checked; ``{}`` when it has none.

    Raises
    ------
    ValueError
        ``controller`` is not an object, names an unknown option, or a value breaks its option's
        rule (named with the file).
    """
    path, doc = _read_document(path)
    options = doc.get("controller", {})
    if not isinstance(options, dict):
        raise ValueError(f"{path}: 'controller' must be an object like {{\"feedforward_floor\": 0.5}}")
    unknown = sorted(set(options) - set(CONTROLLER_OPTIONS))
    if unknown:
        raise ValueError(f"{path}: unknown controller option(s) {unknown}; known: {', '.join(CONTROLLER_OPTIONS)}")
    for name, value in options.items():
        valid, rule = _OPTION_RULES[name]
        if not valid(value):
            raise ValueError(f"{path}: controller option {name} = {value!r}; expected {rule}")
    return {k: float(v) for k, v in options.items()}
