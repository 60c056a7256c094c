"""What every sensor model shares: its rate, the "new sample" flag, and holding the last sample.

A sensor with rate ``r`` samples on the steps ``k`` with ``k % period == 0``, where ``period`` is
``1 / (r dt)`` rounded to whole physics steps (at least 1): the first step samples, and a 10 Hz
GPS at 250 Hz physics samples every 25 steps. Integer step counts keep the schedule exact over
any flight length (no float clock to drift). Between samples the stage hands the backends the
last sample again, with ``new`` False.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from quadjax import linalg

Array = jax.Array


def period(rate: Array, dt: Array) -> Array:
    """Physics steps per sample of a sensor at ``rate`` Hz (int32, at least 1)."""
    steps = jnp.floor(1.0 / (rate * dt) + 0.5)
    return jnp.maximum(steps, 1.0).astype(jnp.int32)


def due(count: Array, rate: Array, dt: Array) -> tuple[Array, Array]:
    """``(new, sample_dt)``: whether step ``count`` samples, and the time between samples (s)."""
    p = period(rate, dt)
    return (jnp.asarray(count) % p) == 0, p.astype(jnp.result_type(dt)) * dt


def hold(new: Array, fresh, last):
    """``fresh`` where ``new``, else ``last`` (pytrees of one structure, arrays or components)."""
    return jax.tree_util.tree_map(lambda a, b: jnp.where(new, a, b), fresh, last)


def same_form(template, tree):
    """``tree``'s component tuples joined into arrays when ``template`` is an array (the form of
    the stage's input state), else kept as components."""
    return tree if isinstance(template, tuple) else linalg.join_tree(tree)


def when(new: Array, fresh, stale):
    """``fresh()`` where ``new``, else ``stale()`` (two thunks of one result structure).

    A scalar ``new`` (the schedule of a whole batch under ``vmap``) is a ``lax.cond``: only the
    taken branch runs (``vmap`` turns it into a select if ``new`` is batched after all). A block of
    flags (inside a Pallas kernel) runs both and selects per world.
    """
    if jnp.ndim(new) == 0:
        return jax.lax.cond(new, fresh, stale)
    return hold(new, fresh(), stale())
