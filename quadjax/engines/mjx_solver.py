"""MJX's constraint solve in a fixed-length scan: reverse-mode gradients through contacts.

MJX's constraint solver iterates in a ``lax.while_loop``, which reverse-mode ``jax.grad`` cannot
differentiate. This module is quadjax's one fork of MJX internals (mujoco-mjx 3.17, the pinned
release line): the same warm start, iteration and stopping test as
``mujoco.mjx._src.solver.solve`` with the outer loop a ``lax.scan`` of ``opt.iterations`` steps
whose body is a ``lax.cond`` (MJX's own ``_while_loop_scan``), and ``forward`` / the integrators
composed around it. :func:`mjx_step` picks the loop (``solver_loop``); see
:mod:`quadjax.engines.mjx` for what each choice means.
"""

from __future__ import annotations

import contextlib
import io
import jax
import jax.numpy as jnp
import mujoco
import numpy as np

# mujoco.mjx prints a notice when its optional Warp backend is not installed; it is not an error.
with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx

Array = jax.Array

#: How :class:`quadjax.MjxEngine` runs MJX's constraint solver loop.
SOLVER_LOOPS = ("auto", "scan", "while")


def _mjx_internals():
    # MJX's building blocks of mjx.step (mujoco-mjx 3.17; the package pins that release line).
    from mujoco.mjx._src import forward as mjx_forward
    from mujoco.mjx._src import scan as mjx_scan
    from mujoco.mjx._src import sensor as mjx_sensor
    from mujoco.mjx._src import solver as mjx_solver
    from mujoco.mjx._src.types import DisableBit, IntegratorType, SolverType

    return mjx_forward, mjx_scan, mjx_sensor, mjx_solver, DisableBit, IntegratorType, SolverType


def _solve_scan(m: mjx.Model, d: mjx.Data) -> mjx.Data:
    """MJX's constraint solve with the outer ``while_loop`` replaced by a fixed-length scan.

    Same warm start, iteration (line search, constraint and gradient update, Newton or
    Polak-Ribiere CG direction) and stopping test (``iterations``, ``tolerance`` on the rescaled
    improvement and gradient) as ``mujoco.mjx._src.solver.solve``; iterations after the test
    passes are no-ops of a ``lax.cond``, so the result equals MJX's, and reverse mode works.
    """
    _, _, _, S, DisableBit, _, SolverType = _mjx_internals()

    def cond(ctx):
        improvement = S._rescale(m, d, ctx.prev_cost - ctx.cost)
        gradient = S._rescale(m, d, S.math.norm(ctx.grad))
        done = ctx.solver_niter >= m.opt.iterations
        done |= improvement < m.opt.tolerance
        done |= gradient < m.opt.tolerance
        return ~done

    def body(ctx):
        ctx = S._linesearch(m, d, ctx)
        prev_grad, prev_mgrad = ctx.grad, ctx.Mgrad
        ctx = S._update_constraint(m, d, ctx)
        ctx = S._update_gradient(m, d, ctx)
        if m.opt.solver == SolverType.NEWTON:
            search = -ctx.Mgrad
        else:  # Polak-Ribiere conjugate gradient
            beta = jnp.dot(ctx.grad, ctx.Mgrad - prev_mgrad)
            beta = beta / jnp.maximum(mujoco.mjMINVAL, jnp.dot(prev_grad, prev_mgrad))
            search = -ctx.Mgrad + jnp.maximum(0, beta) * ctx.search
        return ctx.replace(search=search, solver_niter=ctx.solver_niter + 1)

    qacc = d.qacc_smooth
    if not m.opt.disableflags & DisableBit.WARMSTART:
        warm = S.Context.create(m, d.replace(qacc=d.qacc_warmstart), grad=False)
        smooth = S.Context.create(m, d.replace(qacc=d.qacc_smooth), grad=False)
        qacc = jnp.where(warm.cost < smooth.cost, d.qacc_warmstart, d.qacc_smooth)
    d = d.replace(qacc=qacc)
    ctx = S.Context.create(m, d)
    ctx = S._while_loop_scan(cond, body, ctx, m.opt.iterations)
    return d.tree_replace({
        "qfrc_constraint": ctx.qfrc_constraint,
        "qacc": ctx.qacc,
        "_impl.efc_force": ctx.efc_force,
    })


def _forward_scan(m: mjx.Model, d: mjx.Data) -> mjx.Data:
    """``mjx.forward`` with :func:`_solve_scan` as the constraint solver."""
    F, _, sensor, _, _, _, _ = _mjx_internals()
    d = F.fwd_position(m, d)
    d = sensor.sensor_pos(m, d)
    d = F.fwd_velocity(m, d)
    d = sensor.sensor_vel(m, d)
    d = F.fwd_actuation(m, d)
    d = F.fwd_acceleration(m, d)
    if d._impl.efc_J.size == 0:
        return d.replace(qacc=d.qacc_smooth)
    d = _solve_scan(m, d)
    return sensor.sensor_acc(m, d)


def _rk4_scan(m: mjx.Model, d: mjx.Data) -> mjx.Data:
    """``mjx.rungekutta4`` with :func:`_forward_scan` for the intermediate stages."""
    F, scan, _, _, _, _, _ = _mjx_internals()
    a_mat, b_vec = F._RK4_A, F._RK4_B
    c_vec = np.tril(a_mat).sum(axis=0)
    d0 = d
    times = d.time + c_vec * m.opt.timestep
    qvel, qacc, act_dot = (b_vec[0] * d.qvel, b_vec[0] * d.qacc, b_vec[0] * d.act_dot)

    def integrate(*args):
        return F._integrate_pos(*args, dt=m.opt.timestep)

    def stage(carry, x):
        qvel, qacc, act_dot, kqvel, d = carry
        a, b, t = x
        kqpos = scan.flat(m, integrate, "jqv", "q", m.jnt_type, d0.qpos, a * kqvel)
        kact = d0.act + a * d.act_dot * m.opt.timestep
        kqvel = d0.qvel + a * d.qacc * m.opt.timestep
        d = _forward_scan(m, d.replace(qpos=kqpos, qvel=kqvel, act=kact, time=t))
        return (qvel + b * kqvel, qacc + b * d.qacc, act_dot + b * d.act_dot, kqvel, d), None

    table = jnp.asarray(np.vstack([np.diag(a_mat), b_vec[1:4], np.zeros(3)]).T)
    table = table.at[:, 2].set(times)
    (qvel, qacc, act_dot, _, d1), _ = jax.lax.scan(stage, (qvel, qacc, act_dot, d.qvel, d), table)
    d = d1.replace(qpos=d0.qpos, qvel=d0.qvel, act=d0.act, time=d0.time)
    return F._advance(m, d, act_dot, qacc, qvel)


def _step_scan(m: mjx.Model, d: mjx.Data) -> mjx.Data:
    F, _, _, _, _, Integrator, _ = _mjx_internals()
    if m.opt.integrator == Integrator.RK4:
        return _rk4_scan(m, _forward_scan(m, d))
    d = _forward_scan(m, d)
    if m.opt.integrator == Integrator.EULER:
        return F.euler(m, d)
    if m.opt.integrator == Integrator.IMPLICITFAST:
        return F.implicit(m, d)
    raise NotImplementedError(f"integrator {m.opt.integrator} is not supported")


def _step_auto(m: mjx.Model, d: mjx.Data) -> mjx.Data:
    """Values from ``mjx.step`` (MJX's while loop); reverse-mode derivatives from :func:`_step_scan`.

    A ``jax.custom_vjp``: evaluated (jit, vmap) it is ``mjx.step``; under ``jax.grad`` / ``vjp`` its
    forward pass is the scan solver, whose values are the same, and its backward pass that
    solver's VJP. The model's numpy leaves (MJX dispatches on them while tracing) stay constants
    of the rule; only JAX-array leaves are differentiated. Forward-mode ``jvp`` is not defined for
    a ``custom_vjp``: use ``solver_loop="while"`` (or ``"scan"``) for that.
    """
    m_leaves, m_tree = jax.tree_util.tree_flatten(m)
    d_leaves, d_tree = jax.tree_util.tree_flatten(d)
    m_idx = [i for i, x in enumerate(m_leaves) if not isinstance(x, np.ndarray)]
    d_idx = [i for i, x in enumerate(d_leaves) if not isinstance(x, np.ndarray)]

    def rebuild(tree, leaves, idx, dynamic):
        leaves = list(leaves)
        for i, x in zip(idx, dynamic):
            leaves[i] = x
        return jax.tree_util.tree_unflatten(tree, leaves)

    def run(step, m_dyn, d_dyn):
        return step(rebuild(m_tree, m_leaves, m_idx, m_dyn), rebuild(d_tree, d_leaves, d_idx, d_dyn))

    @jax.custom_vjp
    def stepped(m_dyn, d_dyn):
        return run(mjx.step, m_dyn, d_dyn)

    def forward(m_dyn, d_dyn):
        return jax.vjp(lambda a, b: run(_step_scan, a, b), m_dyn, d_dyn)

    def backward(vjp, cotangent):
        return vjp(cotangent)

    stepped.defvjp(forward, backward)
    return stepped([m_leaves[i] for i in m_idx], [d_leaves[i] for i in d_idx])


def mjx_step(m: mjx.Model, d: mjx.Data, solver_loop: str = "auto") -> mjx.Data:
    """``mjx.step``, with the constraint solver loop chosen by ``solver_loop``.

    ``"while"`` is ``mjx.step`` itself (values and forward-mode derivatives only through
    contacts). ``"scan"`` (:func:`_solve_scan`) gives the same values (to the last bits of XLA's
    fusion choices) and supports reverse mode; it composes MJX's own stage functions (Euler,
    implicitfast and RK4 integrators) around that solver. ``"auto"`` (:func:`_step_auto`) is
    ``"while"`` when evaluated and ``"scan"`` when reverse-differentiated. Without constraint rows
    all three are ``mjx.step``.
    """
    if solver_loop not in SOLVER_LOOPS:
        raise ValueError(f"unknown solver_loop {solver_loop!r}; choose one of {SOLVER_LOOPS}")
    if solver_loop == "while" or d._impl.efc_J.size == 0:  # no constraint rows: no solver loop
        return mjx.step(m, d)
    if solver_loop == "auto":
        return _step_auto(m, d)
    return _step_scan(m, d)
