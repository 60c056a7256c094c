"""Backends: pure control transforms, their parameters, and how they compose.

A backend is a pair of pure functions, in the style of an optax ``GradientTransformation``::

    ctrl_state = backend.init(vehicle)
    output, ctrl_state = backend.update(state, sensors, ctrl_state, dt)

For the backend that drives the vehicle, ``output`` is one rotor angular velocity (rad/s) per
rotor. Everything a backend needs between calls lives in ``ctrl_state`` (a pytree), split in two
by convention: **parameters** (``ctrl_state.params``: gains, the controller's vehicle model, the
trajectory: what batching, tuning and gradients vary) and **memory** (``ctrl_state.memory``: the
integral, the trajectory index, estimates: what the loop evolves). :func:`params` and
:func:`with_params` are the one route to read and replace parameters, whatever the backend.

Backends compose as optax transforms do, because input and output types match:

* :func:`chain` runs stages in sequence, each one's output the next one's input (an estimator
  whose output is a :class:`quadjax.State`, then a controller, then a mixer...), the last one's
  output the rotor command; its state is the tuple of the stages' states;
* :func:`observe` runs observers beside a driving backend on the same inputs (Pegasus' extra
  backends: they record, they do not drive).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax

from quadjax._pytree import pytree_dataclass

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class Backend:
    """A control backend: ``init(vehicle) -> ctrl_state`` and
    ``update(state, sensors, ctrl_state, dt) -> (output, ctrl_state)``, both pure.

    ``results_file`` (optional) is where :meth:`quadjax.Multirotor.stop` saves the statistics this
    backend records, as Pegasus' ``stop()`` does. ``components``: ``update`` also takes a state
    whose vectors are component tuples (:mod:`quadjax.linalg`) and then returns its output and
    state in that form (the fused loops run such backends as they are; others get array states
    there). Arrays in, arrays out, either way.

    A state's ``statistics`` (a :class:`quadjax.StepStatistics`, as :func:`quadjax.NonlinearController`
    keeps) are an output of the step: the loop's metrics and recordings read them after each
    ``update``, and ``update`` must not read them back, since a loop that returns no final state
    (Monte Carlo, tuning: ``rollout(final_state=False)``) does not carry them between steps.
    """

    init: Callable[[Any], Any]
    update: Callable[[Any, Any, Any, Array], tuple[Any, Any]]
    name: str = "backend"
    results_file: str | None = None
    components: bool = False


# ------------------------------------------------------------------------------ parameters
def params(ctrl_state: Any) -> Any:
    """The parameters of a backend's state (``ctrl_state.params``).

    Raises ``TypeError`` naming the state's type when it keeps no parameters.
    """
    if not hasattr(ctrl_state, "params"):
        raise TypeError(f"the backend state {type(ctrl_state).__name__} keeps no parameters (no 'params' field)")
    return ctrl_state.params


def with_params(ctrl_state: Any, **changes: Any) -> Any:
    """``ctrl_state`` with parameters replaced (``with_params(cs, gains=g, trajectory=t)``).

    A :func:`chain` or :func:`observe` state passes each change to every stage that has that
    parameter. Raises ``ValueError`` naming the parameter when no stage has it.
    """
    if isinstance(ctrl_state, StagesState):
        stages = ctrl_state.stages
        done = set()
        new = []
        for s in stages:
            have = {k: v for k, v in changes.items() if _has_param(s, k)}
            done |= set(have)
            new.append(with_params(s, **have) if have else s)
        missing = sorted(set(changes) - done)
        if missing:
            raise ValueError(f"no stage of this {type(ctrl_state).__name__} has the parameter(s) {missing}")
        return ctrl_state.replace(stages=tuple(new))
    p = params(ctrl_state)
    unknown = sorted(k for k in changes if not hasattr(p, k))
    if unknown:
        names = [f.name for f in dataclasses.fields(p)] if dataclasses.is_dataclass(p) else []
        raise ValueError(f"the backend state {type(ctrl_state).__name__} has no parameter(s) {unknown}; "
                         f"its parameters are {names}")
    return ctrl_state.replace(params=p.replace(**changes))


def _has_param(ctrl_state: Any, name: str) -> bool:
    if isinstance(ctrl_state, StagesState):
        return any(_has_param(s, name) for s in ctrl_state.stages)
    return hasattr(getattr(ctrl_state, "params", None), name)


def has_param(ctrl_state: Any, name: str) -> bool:
    """Whether ``with_params(ctrl_state, name=...)`` would find the parameter."""
    return _has_param(ctrl_state, name)


def get_param(ctrl_state: Any, name: str, default: Any = None) -> Any:
    """The first stage's parameter ``name`` (``default`` when no stage has it)."""
    if isinstance(ctrl_state, StagesState):
        for s in ctrl_state.stages:
            if _has_param(s, name):
                return get_param(s, name)
        return default
    return getattr(getattr(ctrl_state, "params", None), name, default)


# ------------------------------------------------------------------------------ combinators
def _first_statistics(stages: tuple) -> Any:
    for s in stages:
        stats = getattr(s, "statistics", None)
        if stats is not None:
            return stats
    return None


@pytree_dataclass
class StagesState:
    """The states of a :func:`chain`'s stages in order, or of an :func:`observe`'s driver and
    then its observers."""

    stages: tuple

    @property
    def statistics(self) -> Any:
        """The first stage's statistics that records any (what the loop's metrics read)."""
        return _first_statistics(self.stages)


#: The state of a :func:`chain` and of an :func:`observe` (one kind: both are stages in order).
ChainState = ObserveState = StagesState


def chain(*stages: Backend, name: str = "chain") -> Backend:
    """Stages run in sequence: stage ``k + 1``'s input is stage ``k``'s output (optax's ``chain``).

    ``chain(estimator, controller)``: the estimator maps the true state and the sensors to an
    estimated :class:`quadjax.State`, the controller flies on it. The chain takes components in
    the fused loops when every stage does.
    """
    if not stages:
        raise ValueError("chain needs at least one stage")
    for i, s in enumerate(stages):
        if not isinstance(s, Backend):
            raise TypeError(f"chain stage {i} must be a quadjax Backend; got {type(s).__name__}")

    def init(vehicle):
        return StagesState(tuple(s.init(vehicle) for s in stages))

    def update(state, sensors, cs: StagesState, dt):
        x, new = state, []
        for s, st in zip(stages, cs.stages):
            x, st = s.update(x, sensors, st, dt)
            new.append(st)
        return x, StagesState(tuple(new))

    files = [s.results_file for s in stages if s.results_file is not None]
    return Backend(init=init, update=update, name=name, results_file=files[0] if files else None,
                   components=all(s.components for s in stages))


def observe(driver: Backend, *observers: Backend, name: str | None = None) -> Backend:
    """``driver``'s output drives; every observer runs on the same inputs and its output is
    dropped (it records in its state: statistics, estimates)."""
    for i, s in enumerate((driver,) + observers):
        if not isinstance(s, Backend):
            raise TypeError(f"observe's backend {i} must be a quadjax Backend; got {type(s).__name__}")

    def init(vehicle):
        return StagesState(tuple(s.init(vehicle) for s in (driver,) + observers))

    def update(state, sensors, cs: StagesState, dt):
        out, first = driver.update(state, sensors, cs.stages[0], dt)
        rest = tuple(o.update(state, sensors, st, dt)[1] for o, st in zip(observers, cs.stages[1:]))
        return out, StagesState((first,) + rest)

    return Backend(init=init, update=update, name=name or driver.name, results_file=driver.results_file,
                   components=all(s.components for s in (driver,) + observers))


def map_state(fn: Callable[[Any, Any, Any], Any], init: Callable[[Any], Any] | None = None,
              name: str = "estimator", components: bool = False) -> Backend:
    """A stage from a pure ``fn(state, sensors, memory) -> (estimated_state, memory)`` (an
    estimator, a delay, a filter) with ``init(vehicle) -> memory`` (default: no memory)."""

    def _init(vehicle):
        return () if init is None else init(vehicle)

    def update(state, sensors, memory, dt):
        del dt
        return fn(state, sensors, memory)

    return Backend(init=_init, update=update, name=name, components=components)
