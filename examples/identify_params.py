"""System identification by gradient descent: recover mass, thrust constant and drag from a flight log.

1. A "true" vehicle (an Iris whose mass, thrust coefficient and drag differ from the nominal
   values) flies the built-in ``ellipse`` and ``relay_90deg`` trajectories with the
   geometric controller, which only knows the nominal Iris. The flight log keeps what a real log has: the commanded rotor speeds and the
   measured states (position, velocity, body rates), with Gaussian sensor noise (explicit PRNG key).
2. The identifier starts from the nominal Iris and fits ``log(mass)``, ``log(k_T)`` and
   ``log(drag)`` (3 axes) with optax's Adam. The loss is a multiple-shooting prediction error: from
   every ``--window``-th logged state, the candidate vehicle is flown ``--window`` steps with the
   logged rotor commands (``engine.step`` in a ``lax.scan``, differentiated by ``jax.grad``), and
   its positions, velocities and body rates are compared with the log. The logged states that
   start the windows are noisy too, so each window's initial position, velocity and body rates
   are fitted with the parameters (standard multiple shooting); otherwise their noise biases the
   drag estimates by tens of percent.

Inertia and the moment coefficient are taken as known: body rates then fix ``k_T`` (torque = ``k_T
omega^2`` times the arm, over the known inertia), and the linear motion fixes the mass and drag
(acceleration = ``(k_T sum omega^2 z_B - drag v) / m``).

    python examples/identify_params.py                 # rigid engine, ~1 minute on a laptop CPU
    python examples/identify_params.py --engine mjx    # same on MuJoCo MJX

Prints the estimates against the truth and exits non-zero if any is off by more than 2 %.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

import quadjax as qj
from quadjax import sim

HERE = os.path.dirname(os.path.abspath(__file__))
#: The logged flights: a smooth ellipse and the aggressive relay (vertical speeds up to 5 m/s).
TRAJECTORIES = ["ellipse", "relay_90deg"]  # built-in trajectories, by name

#: The vehicle that flew the log (unknown to the identifier, which starts from qj.IRIS).
TRUE = dict(mass=1.62, thrust_coefficient=9.1e-6, drag=(0.42, 0.36, 0.25))
#: Sensor noise of the log (1 sigma): position m, velocity m/s, body rates rad/s.
NOISE = dict(position=1e-3, velocity=5e-3, angular_velocity=5e-3)


def flight_log(engine, path: str, seconds: float, key: jax.Array):
    """Fly the true vehicle along ``path`` with the nominal controller; return (states, rotor commands)."""
    true_vehicle = qj.IRIS.replace(mass=np.float64(TRUE["mass"]),
                                   thrust_coefficient=np.full(4, TRUE["thrust_coefficient"]),
                                   drag=np.asarray(TRUE["drag"]))
    model = engine.build(true_vehicle, 1.0 / 250.0)
    trajectory = qj.load_csv(path)
    backends = (qj.NonlinearController(trajectory, model=qj.IRIS),)  # the controller knows the nominal Iris
    start = qj.State.create(np.asarray(trajectory.p[0]))
    s0 = sim.init(engine, model, backends, start)
    steps = int(round(min(seconds, float(trajectory.duration)) * 250))
    _, out = jax.jit(lambda s: sim.rollout(engine, model, backends, s, steps))(s0)
    if bool(out.diverged):
        raise RuntimeError("the logged flight diverged")
    states = out.states
    keys = jax.random.split(key, 3)
    noisy = dict(
        position=states.position + NOISE["position"] * jax.random.normal(keys[0], states.position.shape),
        linear_velocity=states.linear_velocity
        + NOISE["velocity"] * jax.random.normal(keys[1], states.linear_velocity.shape),
        angular_velocity=states.angular_velocity
        + NOISE["angular_velocity"] * jax.random.normal(keys[2], states.angular_velocity.shape),
    )
    log_states = states.replace(**noisy)
    return log_states, out.rotor_ref


def make_loss(engine, model, logs, window: int):
    """Multiple-shooting prediction error of a candidate vehicle (a function of log-parameters).

    ``logs`` is a list of (states, rotor commands) flight logs; each is cut into windows.
    """
    fields = ("position", "linear_velocity", "angular_velocity")
    parts = []
    for log_states, commands in logs:
        k = (commands.shape[0] - 1) // window
        starts = np.arange(k) * window
        idx = starts[:, None] + 1 + np.arange(window)[None, :]
        parts.append((jax.tree_util.tree_map(lambda x: x[starts], log_states),
                      commands[: k * window].reshape(k, window, -1),
                      {f: getattr(log_states, f)[idx] for f in fields}))
    s0 = jax.tree_util.tree_map(lambda *xs: jnp.concatenate(xs), *[p[0] for p in parts])
    cmds = jnp.concatenate([p[1] for p in parts])
    target = {f: jnp.concatenate([p[2][f] for p in parts]) for f in fields}
    n = cmds.shape[0]
    scale = {"position": NOISE["position"], "linear_velocity": NOISE["velocity"],
             "angular_velocity": NOISE["angular_velocity"]}
    nominal = model.vehicle

    def vehicle_of(theta):
        return nominal.replace(mass=nominal.mass * jnp.exp(theta["mass"]),
                               thrust_coefficient=nominal.thrust_coefficient * jnp.exp(theta["thrust_coefficient"]),
                               drag=jnp.exp(theta["drag"]))

    def shoot(m, state, u):
        def body(ps, u_k):
            ps = engine.step(m, ps, u_k)
            st = engine.read_state(m, ps)
            return ps, (st.position, st.linear_velocity, st.angular_velocity)

        _, (p, v, w) = jax.lax.scan(jax.checkpoint(body), engine.init(m, state), u)
        return dict(position=p, linear_velocity=v, angular_velocity=w)

    def loss(theta):
        m = engine.with_vehicle(model, vehicle_of(theta))
        nodes = theta["nodes"]  # per-window initial-state corrections, in units of the noise
        start = s0.replace(**{f: getattr(s0, f) + scale[f] * nodes[f] for f in nodes})
        pred = jax.vmap(shoot, in_axes=(None, 0, 0))(m, start, cmds)
        return sum(jnp.mean(((pred[f] - target[f]) / scale[f]) ** 2) for f in pred)

    nodes0 = {f: jnp.zeros((n, 3)) for f in scale}
    return loss, vehicle_of, nodes0


def identify(engine_name: str = "rigid", seconds: float = 10.0, window: int = 50, iterations: int = 600,
             learning_rate: float = 0.1, seed: int = 0, verbose: bool = True):
    """Run the whole identification; returns (estimates, truth, relative errors) as dicts."""
    engine = qj.get_engine(engine_name, scene=qj.Scene(ground=False))
    keys = jax.random.split(jax.random.PRNGKey(seed), len(TRAJECTORIES))
    logs = [flight_log(engine, path, seconds, k) for path, k in zip(TRAJECTORIES, keys)]
    model = engine.build(qj.IRIS, 1.0 / 250.0)
    loss, vehicle_of, nodes0 = make_loss(engine, model, logs, window)
    # start from the nominal Iris's mass and k_T; drag starts at 0.1 on every axis (the Iris has
    # no z drag, and log(0) is no starting point); window starts at their logged (noisy) values
    theta = dict(mass=jnp.zeros(()), thrust_coefficient=jnp.zeros(()), drag=jnp.log(jnp.full(3, 0.1)),
                 nodes=nodes0)
    optimizer = optax.adam(learning_rate)
    opt_state = optimizer.init(theta)

    @jax.jit
    def update(theta, opt_state):
        value, grads = jax.value_and_grad(loss)(theta)
        updates, opt_state = optimizer.update(grads, opt_state, theta)
        return optax.apply_updates(theta, updates), opt_state, value

    t0 = time.perf_counter()
    for i in range(iterations):
        theta, opt_state, value = update(theta, opt_state)
        if verbose and (i % 50 == 0 or i == iterations - 1):
            v = vehicle_of(theta)
            print(f"  iter {i:4d}  loss {float(value):12.4f}  mass {float(v.mass):.4f}  "
                  f"k_T {float(v.thrust_coefficient[0]):.4e}  drag {np.round(np.asarray(v.drag), 4)}", flush=True)
    elapsed = time.perf_counter() - t0
    v = vehicle_of(theta)
    estimate = dict(mass=float(v.mass), thrust_coefficient=float(v.thrust_coefficient[0]),
                    drag_x=float(v.drag[0]), drag_y=float(v.drag[1]), drag_z=float(v.drag[2]))
    truth = dict(mass=TRUE["mass"], thrust_coefficient=TRUE["thrust_coefficient"],
                 drag_x=TRUE["drag"][0], drag_y=TRUE["drag"][1], drag_z=TRUE["drag"][2])
    errors = {k: abs(estimate[k] - truth[k]) / abs(truth[k]) for k in truth}
    if verbose:
        print(f"\n{iterations} Adam iterations in {elapsed:.1f} s ({engine_name} engine)\n")
        print(f"{'parameter':20s} {'nominal':>12s} {'true':>12s} {'estimate':>12s} {'error':>8s}")
        nominal = dict(mass=1.5, thrust_coefficient=8.54858e-6, drag_x=0.5, drag_y=0.3, drag_z=0.0)
        for k in truth:
            print(f"{k:20s} {nominal[k]:12.5g} {truth[k]:12.5g} {estimate[k]:12.5g} {100 * errors[k]:7.3f}%")
    return estimate, truth, errors


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="Identify mass, thrust constant and drag from a flight log.",
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--engine", default="rigid", choices=["rigid", "mjx"], help="physics engine of the flights")
    ap.add_argument("--seconds", type=float, default=10.0, help="longest flight log, s (each trajectory at most)")
    ap.add_argument("--window", type=int, default=50, help="multiple-shooting window, steps")
    ap.add_argument("--iterations", type=int, default=600, help="optimiser iterations")
    ap.add_argument("--learning-rate", type=float, default=0.1, help="optimiser step size")
    ap.add_argument("--seed", type=int, default=0, help="PRNG seed of the flight logs' noise")
    args = ap.parse_args(argv)
    _, _, errors = identify(args.engine, args.seconds, args.window, args.iterations, args.learning_rate, args.seed)
    worst = max(errors, key=errors.get)
    ok = errors[worst] <= 0.02
    print(f"\nworst error {100 * errors[worst]:.3f}% ({worst}): {'within' if ok else 'NOT within'} 2%")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
