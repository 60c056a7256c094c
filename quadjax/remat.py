"""Rematerialising a scanned step in the backward pass: ``jax.checkpoint``, or "pinned".

:func:`quadjax.sim.rollout` (array and fused loops alike) wraps its scanned step with
:func:`wrap` when asked to checkpoint. Both modes keep only the loop carry of every step for the
backward pass and recompute the step's intermediates from it; they differ in what the compiler is
given for that backward step.

* ``True`` (``jax.checkpoint``): JAX's rematerialisation. On the CPU, XLA then compiles the
  backward step into many small loop fusions (no multi-output fusion on the CPU), and it
  duplicates every cheap elementwise producer (``mul``, ``add``, ``select``, even ``sin``) into
  each fusion that consumes it. For the fused closed loop (:mod:`quadjax.fused`) the backward step
  has ~1,800 operations before fusion and ~20,000 after it (~11 copies of each), and the gradient
  costs ~13x the forward (``docs/gradients.md``).
* ``"pinned"``: a ``jax.custom_vjp`` around the step. Its forward is the step itself (so values
  are bitwise those of the plain loop); its backward traces the step's VJP to a jaxpr and
  evaluates it equation by equation, dividing every intermediate that is used more than once, and
  whose producing chain since the last such point holds at least ``threshold`` operations, by a
  ``1.0`` the compiler cannot fold (``1 + 0 * isnan(x)``). The division is exact (``x / 1 == x``
  for every float, NaN and inf included) and XLA's CPU fusion does not duplicate a division into
  several consumers (it counts it as expensive), so each such value is computed once and read
  from memory by its consumers. Same
  gradient to rounding (only the fusion, hence the order of float32 operations, changes); about
  2.5x less gradient time for the fused loop on the CPU. No forward-mode derivative (a
  ``custom_vjp``): use ``True`` for ``jax.jvp`` or Hessians.
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

try:  # jax >= 0.4.31
    from jax.extend.core import ClosedJaxpr, Literal, jaxpr_as_fun
except ImportError:  # pragma: no cover - older jax
    from jax.core import ClosedJaxpr, Literal, jaxpr_as_fun  # type: ignore[attr-defined,no-redef]

#: Values of ``checkpoint`` that :func:`wrap` accepts.
MODES = (False, True, "pinned")

#: Default operation count of a chain below which a shared intermediate is left to XLA to
#: recompute (chosen by measurement, ``docs/gradients.md``).
THRESHOLD = 4

# primitives that cost nothing after compilation (layout, dtype, shape) or inline (calls)
_FREE = frozenset({"broadcast_in_dim", "convert_element_type", "reshape", "squeeze", "expand_dims",
                   "copy", "copy_p"})
_CALLS = frozenset({"jit", "pjit", "closed_call", "core_call"})


def resolve(checkpoint: Any, engine: Any, otherwise: bool = True) -> bool | str:
    """``checkpoint`` with ``"auto"`` resolved: ``"pinned"`` for the rigid engine when JAX's
    default backend is the CPU, ``otherwise`` elsewhere (MJX, GPUs; the measurements behind the
    rule are in ``docs/gradients.md``). Any other value
    must be one of :data:`MODES`."""
    if checkpoint == "auto":
        from quadjax.engines.base import capabilities  # lazy: the engines import the loop's modules

        fusable = capabilities(engine).fusable
        return "pinned" if fusable and jax.default_backend() == "cpu" else otherwise
    if checkpoint not in MODES:
        raise ValueError(f"checkpoint must be False, True, 'pinned' or 'auto'; got {checkpoint!r}")
    return checkpoint


def wrap(body: Callable, checkpoint: Any, threshold: int = THRESHOLD) -> Callable:
    """``body(carry, x) -> (carry, y)`` rematerialised as ``checkpoint`` says (see module doc)."""
    if checkpoint is False or checkpoint is None:
        return body
    if checkpoint is True:
        return jax.checkpoint(body)
    if checkpoint == "pinned":
        return pinned(body, threshold)
    raise ValueError(f"checkpoint must be one of {MODES}; got {checkpoint!r}")


def pinned(body: Callable, threshold: int = THRESHOLD) -> Callable:
    """``body`` with the "pinned" rematerialisation (module docstring)."""

    def wrapped(carry, x):
        # every value the step closes over (gains, vehicle, trajectory tables, per-world integers
        # under vmap, ...) becomes an explicit input of the custom VJP
        closed, out_shape = jax.make_jaxpr(lambda c: body(c, x), return_shape=True)(carry)
        out_tree = jax.tree_util.tree_structure(out_shape)
        out = _remat(closed.jaxpr, int(threshold))(tuple(jax.tree_util.tree_leaves(carry)),
                                                   tuple(closed.consts))
        return jax.tree_util.tree_unflatten(out_tree, out)

    return wrapped


def _is_float(x: Any) -> bool:
    return jnp.issubdtype(jnp.result_type(x), jnp.inexact)


def _remat(jaxpr, threshold: int) -> Callable:
    def fn(args, consts):  # the step itself, as JAX evaluates a jaxpr
        return jaxpr_as_fun(ClosedJaxpr(jaxpr, list(consts)))(*args)

    @jax.custom_vjp
    def f(args, consts):
        return fn(args, consts)

    def fwd(args, consts):
        return fn(args, consts), (args, consts)

    def bwd(res, ct):
        leaves, tree = jax.tree_util.tree_flatten(res)
        floats = [_is_float(x) for x in leaves]

        def step(xf):  # the step as a function of its float inputs, to its float outputs
            it = iter(xf)
            args, consts = jax.tree_util.tree_unflatten(tree, [next(it) if f_ else x
                                                               for x, f_ in zip(leaves, floats)])
            return [y for y in fn(args, consts) if _is_float(y)]

        xf = [x for x, f_ in zip(leaves, floats) if f_]
        ctf = [c for c in jax.tree_util.tree_leaves(ct) if _is_float(c)]

        def vjp(xf, ctf):
            return jax.vjp(step, xf)[1](ctf)[0]

        closed = jax.make_jaxpr(vjp)(xf, ctf)
        args = jax.tree_util.tree_leaves((xf, ctf))
        outs, _ = _evaluate(closed.jaxpr, closed.consts, args, [0] * len(args), threshold)
        it = iter(outs)
        cts = [next(it) if f_ else np.zeros(np.shape(x), jax.dtypes.float0) for x, f_ in zip(leaves, floats)]
        return tuple(jax.tree_util.tree_unflatten(tree, cts))

    f.defvjp(fwd, bwd)
    return f


def _pin(y):
    # y / 1.0, with a 1.0 the compiler cannot fold (1 + 0 * isnan(y): exactly 1, NaN or not) and
    # that keeps y's shape and batching
    return y / (1.0 + 0.0 * jnp.isnan(y).astype(y.dtype))


def _evaluate(jaxpr, consts, args, arg_costs, threshold):
    """Evaluate ``jaxpr``, pinning shared intermediates; returns (outputs, their chain costs)."""
    uses: dict = {}
    for eqn in jaxpr.eqns:
        for v in eqn.invars:
            if not isinstance(v, Literal):
                uses[v] = uses.get(v, 0) + 1
    for v in jaxpr.outvars:
        if not isinstance(v, Literal):
            uses[v] = uses.get(v, 0) + 1
    env: dict = {}
    cost: dict = {}

    def read(v):
        return v.val if isinstance(v, Literal) else env[v]

    def chain(v):
        return 0 if isinstance(v, Literal) else cost.get(v, 0)

    for v, x in zip(jaxpr.constvars, consts):
        env[v], cost[v] = x, 0
    for v, x, c in zip(jaxpr.invars, args, arg_costs):
        env[v], cost[v] = x, c
    for eqn in jaxpr.eqns:
        invals = [read(v) for v in eqn.invars]
        inner = eqn.params.get("jaxpr", eqn.params.get("call_jaxpr"))
        if eqn.primitive.name in _CALLS and isinstance(inner, ClosedJaxpr):
            outs, costs = _evaluate(inner.jaxpr, inner.consts, invals, [chain(v) for v in eqn.invars],
                                    threshold)
        else:
            params = eqn.primitive.get_bind_params(eqn.params)
            subfuns, params = params if isinstance(params, tuple) else ((), params)
            ctx = getattr(getattr(eqn, "ctx", None), "manager", None)
            if ctx is None:
                outs = eqn.primitive.bind(*subfuns, *invals, **params)
            else:
                with ctx:
                    outs = eqn.primitive.bind(*subfuns, *invals, **params)
            if not eqn.primitive.multiple_results:
                outs = [outs]
            c = (0 if eqn.primitive.name in _FREE else 1) + sum(chain(v) for v in eqn.invars)
            costs = [c] * len(outs)
        for v, y, c in zip(eqn.outvars, outs, costs):
            if (uses.get(v, 0) > 1 and c >= threshold and hasattr(y, "dtype")
                    and jnp.issubdtype(y.dtype, jnp.floating)):
                y, c = _pin(y), 0
            env[v], cost[v] = y, c
    return [read(v) for v in jaxpr.outvars], [chain(v) for v in jaxpr.outvars]
