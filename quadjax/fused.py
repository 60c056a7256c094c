"""The fused closed loop: the one step of :func:`quadjax.sim.rollout`, on scalar components.

Vmapped over thousands of worlds, a step written on ``(3,)`` arrays costs a fusion boundary at
every stack of a vector and every small reduction, so a closed-loop step becomes dozens of
kernels, each reading and writing the whole batch. The stages of quadjax's loop (controller,
allocation, rotor lag, wrench, the rigid engine's step, wind, metrics) are written on
components (:mod:`quadjax.linalg`): given a carry whose vectors are tuples of scalars, the very
same functions are elementwise arithmetic on ``(batch,)`` arrays, which XLA compiles into a
handful of loop fusions per step. There is no second implementation: this module only says
when that form applies and flies it::

    final, out = fused.rollout(engine, model, backends, sim_state, num_steps)
    # = sim.rollout(engine, model, backends, sim_state, num_steps, fused=True)

It covers every configuration whose engine steps components (:class:`quadjax.RigidEngine` with
the Euler / implicitfast integrator), one vehicle per world, with any backends (those that take
arrays only see the state joined into arrays), wind, metrics and recording. MJX steps MuJoCo's
pipeline on arrays and is not fused (:func:`supports` says so).
"""

from __future__ import annotations

from typing import Any, Sequence

from quadjax import sim


def supports(engine: Any, model: Any, backends: Sequence[Any], sim_state: Any, **options: Any) -> str | None:
    """``None`` if the fused loop can fly this configuration, else the reason it cannot."""
    del backends, options
    return sim.fusable(engine, model, sim_state)


def rollout(engine: Any, model: Any, backends: Sequence[Any], sim_state: Any, num_steps: int, **kwargs: Any):
    """:func:`quadjax.sim.rollout` with ``fused=True`` (raises ``ValueError`` naming the reason
    if the configuration is not covered)."""
    kwargs.pop("fused", None)
    return sim.rollout(engine, model, backends, sim_state, num_steps, fused=True, **kwargs)
