"""The fused closed loop: the rigid engine and the geometric controller as one scalar step.

:func:`quadjax.sim.rollout` is generic: any engine, any backends, vectors as ``(3,)`` arrays.
Vmapped over a million worlds on a GPU, every ``jnp.stack`` of a vector and every small
reduction becomes a fusion boundary, so one closed-loop step of the rigid engine with the
controller costs about twenty kernel launches, each reading and writing the whole batch
(benchmarks/throughput.py counts them). This module runs the same closed loop — the
:func:`quadjax.NonlinearController` backend (row sampling of a tabulated trajectory, exact
saturation), :func:`quadjax.vehicle.allocate`, the rotor lag, :func:`quadjax.vehicle.body_wrench`,
and :class:`quadjax.RigidEngine`'s semi-implicit Euler step with its ground — with every vector
held as a tuple of scalars. Under ``vmap`` each scalar is a ``(batch,)`` array and every
operation in the step is elementwise, so XLA compiles the whole step into a single loop fusion.

The loop carries exactly what :func:`quadjax.sim.rollout` carries and returns the same
:class:`quadjax.sim.SimState` and :class:`quadjax.sim.Outcome`; the values agree with the
generic path to rounding (tests/test_fused.py: ~1e-6 m in float32 over 10 s, ~1e-12 m in
float64), and it jits, vmaps and differentiates the same way (``checkpoint`` included).

What it covers: one vehicle per world, ``RigidEngine`` with the Euler / implicitfast integrator
(ground on or off), no wind, a single :func:`NonlinearController` with a tabulated trajectory,
``sampling="row"`` and ``saturation="exact"``, no recorded states or statistics. :func:`supports`
says why anything else is not covered; :func:`quadjax.sim.rollout` and
:func:`quadjax.batch.rollout` use this path when asked (``fused=True``) or, with
``fused="auto"``, whenever it applies.
"""

from __future__ import annotations

from typing import Any, Sequence

import jax
import jax.numpy as jnp

from quadjax import remat
from quadjax.vehicle import clip

Array = jax.Array


# ----------------------------------------------------------------------------- eligibility
def supports(engine: Any, model: Any, backends: Sequence[Any], sim_state: Any, **options: Any) -> str | None:
    """``None`` if :func:`rollout` can fly this configuration, else the reason it cannot."""
    from quadjax.controllers import NonlinearControllerState
    from quadjax.rigid import RigidEngine

    if not isinstance(engine, RigidEngine):
        return f"the engine is {type(engine).__name__}, not RigidEngine"
    if getattr(model, "integrator", None) not in ("Euler", "implicitfast"):
        return f"integrator {getattr(model, 'integrator', None)!r} (only Euler / implicitfast)"
    if len(backends) != 1:
        return f"{len(backends)} backends (exactly one NonlinearController)"
    meta = dict(getattr(backends[0], "meta", ()) or ())
    if meta.get("kind") != "NonlinearController":
        return f"backend {getattr(backends[0], 'name', backends[0])!r} is not a NonlinearController"
    if meta.get("sampling") != "row" or meta.get("builtin"):
        return "the controller must sample a tabulated trajectory by rows (sampling='row')"
    cs = sim_state.ctrl[0]
    if not isinstance(cs, NonlinearControllerState) or cs.trajectory is None:
        return "the controller state has no tabulated trajectory"
    if cs.model.allocation.saturation != "exact":
        return "saturation='smooth' is not fused"
    if sim_state.wind is not None:
        return "wind is not fused"
    if jnp.ndim(sim_state.physics.position) != 1:
        return "one vehicle per world (call it under vmap for batches)"
    if options.get("record_states") or options.get("record_statistics"):
        return "recording states or statistics is not fused"
    if options.get("record_every", 1) != 1:
        return "record_every is not fused"
    return None


# ----------------------------------------------------------------------- scalar vector algebra
def _sub(a, b):
    return tuple(x - y for x, y in zip(a, b))


def _dot(a, b):
    out = a[0] * b[0]
    for x, y in zip(a[1:], b[1:]):
        out = out + x * y
    return out


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _normalize(v, eps=1e-12):
    # as quadjax.linalg.normalize: the norm is floored at eps (finite value and gradient at 0)
    inv = 1.0 / jnp.sqrt(jnp.maximum(_dot(v, v), eps * eps))
    return tuple(x * inv for x in v)


def _rotation(q):
    """Rows of ``R`` (body FLU -> world ENU) of a unit [x, y, z, w] quaternion."""
    x, y, z, w = q
    return (
        (1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)),
        (2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)),
        (2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)),
    )


def _col(R, j):
    return (R[0][j], R[1][j], R[2][j])


def _split(x):
    return tuple(x[..., i] for i in range(x.shape[-1]))


# ------------------------------------------------------------------------------- the step
#: Columns of the trajectory table the step reads (:func:`table`), in order.
COLUMNS = ("t", "px", "py", "pz", "vx", "vy", "vz", "ax", "ay", "az", "jx", "jy", "jz",
           "cos_yaw", "sin_yaw", "yaw_rate")


def table(trajectory: Any, dtype: Any) -> tuple[Array, Array]:
    """``(rows, length)``: the trajectory as one ``(..., T, 16)`` table of :data:`COLUMNS`.

    The heading's cos / sin are taken once per row here, not once per step.
    """
    tr = trajectory
    cols = [tr.t[..., None], tr.p, tr.v, tr.a, tr.j, jnp.cos(tr.yaw)[..., None],
            jnp.sin(tr.yaw)[..., None], tr.yaw_rate[..., None]]
    return jnp.concatenate([jnp.asarray(x, dtype) for x in cols], axis=-1), jnp.asarray(tr.length)


class _Rows:
    """Row lookup in one world's trajectory table (a gather under ``vmap``)."""

    def __init__(self, rows: Array):
        self.rows = rows

    def __call__(self, index: Array, column: int) -> Array:
        return self.rows[index, column]


def _step(c, consts, rows, ground):
    """One closed-loop step on scalar components.

    ``c``: the carry dictionary; ``consts``: the per-world constants of :func:`prepare`;
    ``rows(index, column)``: the trajectory table's entry (see :data:`COLUMNS`); ``ground``: the
    engine's ground switch (a Python bool).
    """
    dt, veh, length, gains, m_ctrl, g_ctrl, pinv, wmax, env = consts
    p, q, v, w, omega = c["p"], c["q"], c["v"], c["w"], c["omega"]
    dtype = p[0].dtype

    # --- the controller (NonlinearController.update with row sampling) --------------------
    time = c["time"] + dt
    index = c["index"]
    nxt = jnp.minimum(index + 1, length - 1)
    index = jnp.where((index < length - 1) & (time >= rows(nxt, 0)), index + 1, index)
    ref = [rows(index, k) for k in range(1, len(COLUMNS))]
    ref_p, ref_v, ref_a, ref_j = (tuple(ref[3 * i: 3 * i + 3]) for i in range(4))
    cos_yaw, sin_yaw, yaw_rate = ref[12], ref[13], ref[14]

    qn = jax.lax.rsqrt(_dot(q, q))
    R = _rotation(tuple(x * qn for x in q))
    ep = _sub(p, ref_p)
    ev = _sub(v, ref_v)
    integral = tuple(i + e * dt for i, e in zip(c["integral"], ep))
    Kp, Kd, Ki, Kr, Kw = gains
    F = tuple(-Kp[i] * ep[i] - Kd[i] * ev[i] - Ki[i] * integral[i] + m_ctrl * ref_a[i]
              for i in range(3))
    F = (F[0], F[1], F[2] + m_ctrl * g_ctrl)
    u1 = _dot(F, _col(R, 2))
    zb = _normalize(F)
    xc = (cos_yaw, sin_yaw, jnp.zeros_like(cos_yaw))
    yb = _normalize(_cross(zb, xc))
    xb = _cross(yb, zb)
    Rd_cols = (xb, yb, zb)

    def M(i, j):  # (R_des^T R)[i, j]
        return _dot(Rd_cols[i], _col(R, j))

    e_R = (0.5 * (M(2, 1) - M(1, 2)), 0.5 * (M(0, 2) - M(2, 0)), 0.5 * (M(1, 0) - M(0, 1)))
    ok = jnp.abs(u1) > 1e-6
    m_over_u1 = jnp.where(ok, m_ctrl / jnp.where(ok, u1, 1.0), 0.0)
    jz = _dot(zb, ref_j)
    hw = tuple(m_over_u1 * (ref_j[i] - jz * zb[i]) for i in range(3))
    w_des = (-_dot(hw, yb), _dot(hw, xb), yaw_rate * zb[2])
    e_w = _sub(w, w_des)
    tau = tuple(-Kr[i] * e_R[i] - Kw[i] * e_w[i] for i in range(3))

    # --- allocation (exact saturation) -----------------------------------------------------
    wrench = (u1,) + tau
    n = len(omega)
    sq = tuple(jnp.maximum(_dot(pinv[i], wrench), 0.0) for i in range(n))
    ratio = sq[0] / wmax[0] ** 2
    for i in range(1, n):
        ratio = jnp.maximum(ratio, sq[i] / wmax[i] ** 2)
    sat = ratio >= 1.0
    div = jnp.where(sat, ratio, 1.0)
    sq = tuple(jnp.where(sat, s / div, s) for s in sq)
    rotor_ref = tuple(jnp.where(s > 0, jnp.sqrt(jnp.where(s > 0, s, 1.0)), 0.0) for s in sq)

    # --- physics (RigidEngine.step, Euler) ----------------------------------------------------
    Rb = _rotation(q)  # the engine reads its quaternion as unit
    target = tuple(clip(rotor_ref[i], veh["wmin"][i], veh["wmax"][i]) for i in range(n))
    lag = veh["lag"]
    lagged = lag > 0
    alpha = jnp.where(lagged, jnp.exp(-dt / jnp.where(lagged, lag, 1.0)), 0.0)
    omega1 = tuple(t + alpha * (o - t) for t, o in zip(target, omega))
    om = tuple(clip(omega1[i], veh["wmin"][i], veh["wmax"][i]) for i in range(n))
    om2 = tuple(o * o for o in om)
    thrust = tuple(veh["kT"][i] * om2[i] for i in range(n))
    total = thrust[0]
    tx = veh["r"][0][1] * thrust[0]
    ty = -veh["r"][0][0] * thrust[0]
    tz = veh["kM"][0] * om2[0] * veh["dir"][0]
    for i in range(1, n):
        total = total + thrust[i]
        tx = tx + veh["r"][i][1] * thrust[i]
        ty = ty - veh["r"][i][0] * thrust[i]
        tz = tz + veh["kM"][i] * om2[i] * veh["dir"][i]
    vb = tuple(_dot(_col(Rb, i), v) for i in range(3))  # R^T v
    fb = (-veh["drag"][0] * vb[0], -veh["drag"][1] * vb[1], total - veh["drag"][2] * vb[2])
    mass, I = veh["mass"], veh["I"]
    a = tuple(_dot(Rb[i], fb) / mass + env["gravity"][i] for i in range(3))
    Iw = tuple(I[i] * w[i] for i in range(3))
    gyro = _cross(w, Iw)
    torque = (tx, ty, tz)
    v1 = tuple(v[i] + dt * a[i] for i in range(3))
    w1 = tuple(w[i] + dt * (torque[i] - gyro[i]) / I[i] for i in range(3))
    if ground:
        contact = p[2] + dt * v1[2] < env["landing"]
        sink = -v1[2]
        touching = contact & (sink > 0)
        cap_v = env["friction"] * sink
        v_c = (v1[0] - jnp.clip(v1[0], -cap_v, cap_v), v1[1] - jnp.clip(v1[1], -cap_v, cap_v),
               jnp.zeros_like(v1[2]))
        caps = tuple(sink * mass * env["radius"] / I[i] * (env["friction"] if i == 2 else 1.0)
                     for i in range(3))
        w_c = tuple(w1[i] - jnp.clip(w1[i], -caps[i], caps[i]) for i in range(3))
        v1 = tuple(jnp.where(touching, v_c[i], v1[i]) for i in range(3))
        w1 = tuple(jnp.where(touching, w_c[i], w1[i]) for i in range(3))
    p1 = tuple(p[i] + dt * v1[i] for i in range(3))
    if ground:
        p1 = (p1[0], p1[1], jnp.where(contact, env["landing"], p1[2]))
    # q1 = normalize(q * exp(dt w1 / 2))
    n2 = _dot(w1, w1)
    nonzero = n2 > 0
    nrm = jnp.sqrt(jnp.where(nonzero, n2, 1.0))
    half = 0.5 * dt * nrm
    s = jnp.where(nonzero, jnp.sin(half) / nrm, 0.5 * dt)
    cq = jnp.where(nonzero, jnp.cos(half), 1.0)
    dq = (s * w1[0], s * w1[1], s * w1[2], cq)
    x1, y1, z1, r1 = q
    x2, y2, z2, r2 = dq
    q1 = (r1 * x2 + x1 * r2 + y1 * z2 - z1 * y2,
          r1 * y2 - x1 * z2 + y1 * r2 + z1 * x2,
          r1 * z2 + x1 * y2 - y1 * x2 + z1 * r2,
          r1 * r2 - x1 * x2 - y1 * y2 - z1 * z2)
    inv = jax.lax.rsqrt(_dot(q1, q1))
    q1 = tuple(x * inv for x in q1)
    acc1 = tuple((v1[i] - v[i]) / dt for i in range(3))

    # --- bookkeeping (as quadjax.sim.rollout) ---------------------------------------------------
    err2 = _dot(ep, ep)
    err = jnp.where(err2 > 0, jnp.sqrt(jnp.where(err2 > 0, err2, 1.0)), 0.0)
    checksum = sum(p) + sum(q) + sum(v) + sum(vb) + sum(w) + sum(c["acc"]) + sum(rotor_ref)
    sat_any = rotor_ref[0] >= env["limit"][0]
    for i in range(1, n):
        sat_any = sat_any | (rotor_ref[i] >= env["limit"][i])
    out = dict(
        p=p1, q=q1, v=v1, w=w1, omega=omega1, acc=acc1,
        time=time, index=index, integral=integral,
        stats=(ep, ev, e_R, e_w, p, ref_p),
        sq=c["sq"] + err2, max=jnp.maximum(c["max"], err), last=err,
        zmin=jnp.minimum(c["zmin"], p[2]), sat=c["sat"] + sat_any.astype(dtype),
        bad=c["bad"] | ~jnp.isfinite(checksum),
    )
    return out


def prepare(engine: Any, model: Any, backends: Sequence[Any], sim_state: Any):
    """``(consts, rows, carry)`` of one world, all arrays (so it can be vmapped).

    ``consts``: the per-world constants :func:`_step` reads, every leaf a scalar (the trajectory's
    row count among them); ``rows``: the trajectory :func:`table`; ``carry``: the loop's initial
    carry (scalars).
    The configuration must be one :func:`supports` accepts.
    """
    cs = sim_state.ctrl[0]
    ph = sim_state.physics
    veh = model.vehicle
    dtype = model.dt.dtype
    n = ph.rotor_speed.shape[-1]

    def per_rotor(x):
        return tuple(jnp.broadcast_to(jnp.asarray(x, dtype), (n,))[i] for i in range(n))

    vconst = dict(
        mass=jnp.asarray(veh.mass, dtype), I=_split(jnp.asarray(veh.inertia, dtype)),
        kT=per_rotor(veh.thrust_coefficient), kM=per_rotor(veh.moment_coefficient),
        dir=per_rotor(veh.rotor_directions), wmin=per_rotor(veh.min_rotor_speed),
        wmax=per_rotor(veh.max_rotor_speed), lag=jnp.asarray(veh.rotor_time_constant, dtype),
        drag=_split(jnp.broadcast_to(jnp.asarray(veh.drag, dtype), (3,))),
        r=tuple(_split(jnp.asarray(veh.rotor_positions, dtype)[i][:2]) for i in range(n)),
    )
    limit = jnp.broadcast_to(jnp.asarray(veh.max_rotor_speed, dtype), (n,)) * (1.0 - 1e-6)
    env = dict(gravity=_split(jnp.asarray(model.gravity, dtype)),
               landing=jnp.asarray(model.landing_height, dtype),
               radius=jnp.asarray(model.contact_radius, dtype),
               friction=jnp.asarray(model.friction, dtype),
               limit=tuple(limit[i] for i in range(n)))
    rows, length = table(cs.trajectory, dtype)
    g = cs.gains
    gains = tuple(_split(jnp.broadcast_to(jnp.asarray(k, dtype), (3,))) for k in (g.Kp, g.Kd, g.Ki, g.Kr, g.Kw))
    alloc = cs.model.allocation
    pinv = tuple(_split(jnp.asarray(alloc.pinv, dtype)[i]) for i in range(n))
    wmax = per_rotor(alloc.max_rotor_speed)
    consts = (jnp.asarray(model.dt, dtype), vconst, jnp.asarray(length, jnp.int32), gains,
              jnp.asarray(cs.model.mass, dtype), jnp.asarray(cs.model.gravity, dtype), pinv, wmax, env)

    z = jnp.zeros((), dtype)
    carry = dict(
        p=_split(ph.position), q=_split(ph.quaternion), v=_split(ph.linear_velocity),
        w=_split(ph.angular_velocity), omega=_split(ph.rotor_speed),
        acc=_split(ph.linear_acceleration), time=jnp.asarray(cs.time, dtype),
        index=jnp.asarray(cs.index, jnp.int32), integral=_split(cs.integral),
        stats=tuple((z, z, z) for _ in range(6)),
        sq=z, max=z, last=z, zmin=jnp.asarray(jnp.inf, dtype), sat=z, bad=jnp.asarray(False),
    )
    return consts, rows, carry


def finish(sim_state: Any, c: dict, num_steps: int):
    """``(final SimState, Rollout)`` of one world from the loop's final carry ``c``."""
    from quadjax.rigid import RigidState
    from quadjax.sim import Outcome, Rollout

    cs = sim_state.ctrl[0]

    def vec(t):
        return jnp.stack(t)

    physics = RigidState(position=vec(c["p"]), quaternion=vec(c["q"]), linear_velocity=vec(c["v"]),
                         angular_velocity=vec(c["w"]), rotor_speed=vec(c["omega"]),
                         linear_acceleration=vec(c["acc"]))
    ep, ev, er, ew, pp, dp = (vec(t) for t in c["stats"])
    stats = cs.statistics.replace(time=c["time"], p=pp, desired_p=dp, ep=ep, ev=ev, er=er, ew=ew)
    ctrl = cs.replace(time=c["time"], index=c["index"].astype(jnp.asarray(cs.index).dtype),
                      integral=vec(c["integral"]), statistics=stats)
    final = sim_state.replace(physics=physics, ctrl=(ctrl,) + tuple(sim_state.ctrl[1:]),
                              step=sim_state.step + num_steps)
    end = (jnp.sum(physics.position) + jnp.sum(physics.quaternion) + jnp.sum(physics.linear_velocity)
           + jnp.sum(physics.angular_velocity) + jnp.sum(physics.linear_acceleration))
    outcome = Outcome(
        rms_position_error=jnp.sqrt(c["sq"] / num_steps),
        max_position_error=c["max"],
        final_position_error=c["last"],
        min_altitude=c["zmin"],
        saturation_fraction=c["sat"] / num_steps,
        diverged=c["bad"] | ~jnp.isfinite(end),
    )
    return final, Rollout(statistics=(None,), states=None, rotor_ref=None, outcome=outcome)


def rollout(engine: Any, model: Any, backends: Sequence[Any], sim_state: Any, num_steps: int, *,
            checkpoint: bool | str = False, unroll: int = 1, **options: Any):
    """:func:`quadjax.sim.rollout` for the fused configuration (see :func:`supports`).

    Returns ``(final SimState, Rollout)`` with ``Rollout.outcome`` filled and no recorded
    states or statistics; the final controller state's ``statistics`` are those of the last step.
    Raises ``ValueError`` naming the reason if the configuration is not covered.
    ``checkpoint``: as for :func:`quadjax.sim.rollout` (``"auto"``: ``"pinned"`` when JAX's
    default backend is the CPU, where the gradient then costs ~5x the forward instead of
    ~13-16x, ``docs/gradients.md``; ``jax.checkpoint`` otherwise).
    """
    reason = supports(engine, model, backends, sim_state, **options)
    if reason is not None:
        raise ValueError(f"the fused rollout does not cover this configuration: {reason}")
    consts, rows, carry = prepare(engine, model, backends, sim_state)
    lookup = _Rows(rows)
    ground = bool(model.ground)

    def body(c, _):
        return _step(c, consts, lookup, ground), None

    body = remat.wrap(body, remat.resolve(checkpoint, engine))
    if unroll < 1:
        raise ValueError(f"unroll must be a positive number of steps; got {unroll}")
    c, _ = jax.lax.scan(body, carry, None, length=int(num_steps), unroll=int(unroll))
    return finish(sim_state, c, num_steps)
