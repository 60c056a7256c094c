"""Gradient-based tuning of the geometric controller's gains with optax.

The pipeline, one stage per function::

    problem = make_problem(files, key, samples=16)        # the (trajectory, sample) worlds
    loss = make_loss(engine, model, backends, weights)    # pure: (log_gains, problem) -> (loss, metrics)
    vg = make_value_and_grad(engine, model, backends)     # jitted, per-world gradients, NaN-safe
    result = tune(files, iterations=100)                  # all of it, with optax and early stopping
    result.gains, result.loss_history
    evaluate(result.gains, ["ellipse"], key=jax.random.PRNGKey(1))   # held out

* **Worlds.** Every (trajectory, Monte Carlo sample) pair is one world: the vehicle's mass and
  linear drag are drawn as scale factors of the nominal Iris (default mass 0.8..1.2, drag
  0.5..1.5), and the start position is offset from the trajectory's first point (default
  N(0, 0.1 m) per axis, never below the landing height), so the loss sees take-off transients and
  model mismatch. The controller keeps the *nominal* mass and allocation
  (``NonlinearController(model=vehicle)``); it does not know the sampled vehicle.
* **Parametrisation.** The optimiser works on ``log(gains)`` (a :class:`quadjax.Gains` pytree of
  logarithms); ``exp`` maps back, so every gain stays positive whatever step the optimiser takes,
  and steps are relative (0.05 in log space is 5 %). ``share`` (:data:`SHARE_MODES`) ties axes:
  by default x = y for Kp, Kd, Ki and roll = pitch for Kr, Kw (10 parameters of the 15).
* **Loss.** Per world, over its own horizon (trajectory duration + ``settle`` seconds)::

      loss_w = RMS_t |e_p|  +  w_att * RMS_t |e_R|  +  w_eff * RMS_{t,i} (omega_i - omega_hover) / omega_max

  ``e_p`` the position error (m), ``e_R`` the controller's attitude error vector
  (``1/2 vee(R_d^T R - R^T R_d)``, dimensionless, ~ sin of the tilt error), ``omega_i`` the
  commanded rotor speeds and ``omega_hover = sqrt(m g / sum k_T)`` the equal-share hover speed of
  the world's vehicle, both normalised by
  the rotor speed limit (dimensionless effort). Weights in :class:`LossWeights` (default
  ``position=1, attitude=0.1, effort=0.1``: metres, metres per unit of ``|e_R|``, metres per unit
  of normalised rotor speed). The tuning loss is the mean of ``loss_w`` over all worlds, plus
  ``LossWeights.tail`` times the tail term (per trajectory the mean of its worst
  ``tail_fraction`` of samples, averaged over trajectories; off by default). With
  ``LossWeights.saturation`` each world's loss also has a saturation-margin term, a smooth
  penalty on the allocation's demand before saturation (the largest ``omega_i**2 / max_i**2``
  asked for, which keeps a gradient past the limit where the clipped command has none; off by
  default; docs/tuning.md).
* **Samples.** :func:`tune` draws its training and validation samples as a Latin hypercube per
  trajectory (``stratified=True``), so that each sampled range is covered, its ends included.
* **Diverged worlds.** A world whose state or commands became non-finite, or whose loss or
  gradient is non-finite, is *flagged*, contributes the constant ``LossWeights.diverged``
  (default 10) to the mean and nothing to the gradient. The count is in every iteration's info;
  NaNs are never averaged.
* **Gradient.** ``jax.vmap(jax.value_and_grad(world_loss))`` over the worlds gives per-world
  gradients in one batched reverse pass (that is what allows masking diverged worlds); it is
  ``jax.jit``-compiled once. The optimiser loop (``iterations``, not a time loop) runs in Python
  with a tqdm progress bar; the gradient's norm is clipped before the built-in optimisers
  (``clip``), a step that raises the training loss by more than ``backtrack`` is taken again at
  half the scale from the lowest-loss iterate, early stopping (:func:`should_stop`: the
  criterion, median-smoothed over ``smoothing`` iterates, has not improved by ``min_delta`` for
  ``patience`` iterations) ends the run, and the gains of the lowest criterion seen are kept;
  with ``validation`` samples, early stopping and the choice of gains use their loss (mean, a
  percentile or the worst sample).

**Rematerialisation** (``tune(checkpoint="auto")``, the default): on the rigid engine with JAX on
the CPU the rollout's step is rematerialised with :mod:`quadjax.remat`'s "pinned" VJP, elsewhere
it is not rematerialised (``checkpoint=False``); the measured costs of each mode are in
``docs/tuning.md``. Each world's loss terms are a metric of the one rollout
(:func:`quadjax.metrics.tracking_losses`), so nothing is recorded per step and the rigid engine
flies the fused loop (``fused="auto"``).

**Through the Pallas kernel** (``tune(kernel=...)``, :func:`kernel_metrics`): every world flies
its own copy of the log-gains in :mod:`quadjax.kernels`, so one reverse pass of the kernel gives
every world's gradient, masked as above; the worlds of each horizon (``Problem.horizons``) are
one kernel call. ``kernel="auto"`` takes it on a GPU from
:data:`quadjax.batch.KERNEL_MIN_WORLDS` worlds per horizon, for the gradient only with
``backward="kernel"`` (``docs/tuning.md``, "Tuning through the kernel").
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import time
from typing import Any, Callable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax

from quadjax import batch, calls, compile_options, remat, sim, trajectories as traj_mod
from quadjax import metrics as metrics_mod
from quadjax._pytree import dtype_of, pytree_dataclass, static_field
from quadjax.batch import Worlds
from quadjax.controllers import DEFAULT_GAINS, Gains, NonlinearController, check_feedforward_floor
from quadjax.montecarlo import Normal, Sweep, Uniform, sample as mc_sample
from quadjax.engines import WORLD_AXIS, get_engine
from quadjax.scene import Scene
from quadjax.trajectories import Trajectory
from quadjax.constants import DT
from quadjax.vehicle import IRIS, Vehicle

Array = jax.Array

GAIN_NAMES = tuple(DEFAULT_GAINS)

#: The gains the Pegasus tutorial flies with (the seed's defaults with Ki 0.5, Kr 2.0).
TUTORIAL_GAINS = dict(Kp=10.0, Kd=8.5, Ki=0.5, Kr=2.0, Kw=0.5)

#: What varies between Monte Carlo samples by default: mass +-20 %, drag 0.5..1.5 x nominal, and
#: a start offset of 0.1 m (std, per axis) from the trajectory's first point.
DEFAULT_SWEEP = Sweep(mass=Uniform(0.8, 1.2), drag=Uniform(0.5, 1.5), position=Normal(0.0, 0.1))

FORMAT = "quadjax.gains/1"

#: Which axes of each gain share one parameter. ``"xy"``: x = y for Kp, Kd, Ki and roll = pitch
#: for Kr, Kw (10 parameters; the Iris is nearly symmetric, and trajectories that excite one
#: horizontal axis more than the other would otherwise detune the other); ``"none"``: all 15;
#: ``"all"``: one number per gain (5).
SHARE_MODES = {"none": (0, 1, 2), "xy": (0, 0, 1), "all": (0, 0, 0)}


# ------------------------------------------------------------------------------- weights
@dataclasses.dataclass(frozen=True)
class LossWeights:
    """Weights of the per-world loss (see the module docstring).

    Attributes
    ----------
    position: weight of the RMS position error (m); 1 makes the loss read in metres.
    attitude: weight of the RMS attitude error ``|e_R|`` (dimensionless).
    effort: weight of the RMS normalised rotor command deviation from hover (dimensionless).
    diverged: loss charged for a diverged world instead of its (non-finite) loss.
    tail, tail_fraction: weight of a tail term added to the mean over worlds: per trajectory the
        mean of the worst ``ceil(tail_fraction * samples)`` world losses (the conditional value at
        risk of its samples), averaged over trajectories. ``tail=0`` (the default) is the plain mean.
    saturation, saturation_threshold, saturation_sharpness: weight of the saturation-margin term
        (per world, the mean over its steps of ``softplus(k log(d_t / threshold)) / k``, ``d_t``
        the largest ``omega_i**2 / max_i**2`` the allocation was asked for before saturation,
        ``k`` the sharpness; :func:`quadjax.metrics.tracking_losses`). It sees saturation coming, and
        keeps a gradient past the limit where the clipped rotor command has none. ``saturation=0``
        (the default) leaves the loss and its compiled function as they were without it.
    """

    position: float = 1.0
    attitude: float = 0.1
    effort: float = 0.1
    diverged: float = 10.0
    tail: float = 0.0
    tail_fraction: float = 0.25
    saturation: float = 0.0
    saturation_threshold: float = 0.9
    saturation_sharpness: float = 20.0

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"loss weight {f.name} must be a finite number >= 0; got {v!r}")
        if not 0 < self.tail_fraction <= 1:
            raise ValueError(f"tail_fraction must be in (0, 1]; got {self.tail_fraction!r}")
        if not self.saturation_sharpness > 0:
            raise ValueError(f"saturation_sharpness must be > 0; got {self.saturation_sharpness!r}")
        if not self.saturation_threshold > 0:
            raise ValueError(f"saturation_threshold must be > 0 (a fraction of omega_max**2); "
                             f"got {self.saturation_threshold!r}")

    @property
    def margin(self) -> tuple[float, float] | None:
        """``(saturation_threshold, saturation_sharpness)`` when the saturation term is on, else
        None (what :func:`quadjax.metrics.tracking_losses` takes)."""
        if self.saturation == 0:
            return None
        return float(self.saturation_threshold), float(self.saturation_sharpness)


# --------------------------------------------------------------------------------- gains
def as_gains(gains: Gains | Mapping[str, Any] | None = None, dtype=None) -> Gains:
    """:class:`Gains` from a Gains, a dict (``{"Kp": 10, "Kr": [2, 2, 3]}``) or None (the
    tutorial's gains); every gain must be finite and positive (they are tuned in log space)."""
    if gains is None:
        gains = Gains.create(dtype=dtype, **TUTORIAL_GAINS)
    elif isinstance(gains, Mapping):
        unknown = sorted(set(gains) - set(GAIN_NAMES))
        if unknown:
            raise ValueError(f"unknown gain(s) {unknown}; the gains are {list(GAIN_NAMES)}")
        gains = Gains.create(dtype=dtype, **{**TUTORIAL_GAINS, **dict(gains)})
    elif not isinstance(gains, Gains):
        raise TypeError(f"gains must be a quadjax.Gains, a dict or None; got {type(gains).__name__}")
    for name in GAIN_NAMES:
        value = np.asarray(getattr(gains, name), float)
        if value.shape != (3,):
            raise ValueError(f"gain {name} must have 3 values (x, y, z); got shape {value.shape}")
        if not np.all(np.isfinite(value)) or np.any(value <= 0):
            raise ValueError(
                f"gain {name} = {value.tolist()} is not positive: tuning works on log(gains), so "
                "every gain must be a finite number > 0"
            )
    return gains


def to_log(gains: Gains) -> Gains:
    """The optimiser's parameters: ``log`` of every gain."""
    return jax.tree_util.tree_map(jnp.log, gains)


def from_log(log_gains: Gains) -> Gains:
    """Gains from their logarithms (always positive)."""
    return jax.tree_util.tree_map(jnp.exp, log_gains)


def _share_index(share: str) -> np.ndarray:
    if share not in SHARE_MODES:
        raise ValueError(f"unknown share {share!r}; choose one of {list(SHARE_MODES)}")
    return np.asarray(SHARE_MODES[share])


def tie(log_gains: Gains, share: str = "xy") -> Gains:
    """The optimiser's parameters for ``share`` (see :data:`SHARE_MODES`): each leaf holds one
    entry per distinct axis group; tied axes take the mean of their logs (geometric mean)."""
    idx = _share_index(share)
    k = int(idx.max()) + 1
    counts = np.bincount(idx, minlength=k)
    return jax.tree_util.tree_map(lambda x: jax.ops.segment_sum(x, jnp.asarray(idx), k) / counts, log_gains)


def untie(params: Gains, share: str = "xy") -> Gains:
    """Per-axis log-gains (each leaf (3,)) from the parameters of :func:`tie`."""
    idx = jnp.asarray(_share_index(share))
    return jax.tree_util.tree_map(lambda x: x[idx], params)


def gains_dict(gains: Gains) -> dict[str, list[float]]:
    """``{"Kp": [x, y, z], ...}``, plain floats: what :meth:`Gains.create` and JSON accept."""
    return {name: [float(v) for v in np.asarray(getattr(gains, name))] for name in GAIN_NAMES}


def gains_string(gains: Gains, digits: int = 6) -> str:
    """The gains as ``quadjax fly --gains`` text: ``Kp=x/y/z,Kd=...``."""
    return ",".join(
        f"{name}=" + "/".join(f"{v:.{digits}g}" for v in values) for name, values in gains_dict(gains).items()
    )


def save_gains(path: str | os.PathLike, gains: Gains, *, overwrite: bool = False, **metadata: Any) -> str:
    """Write gains as JSON: ``{"format", "gains": {"Kp": [x, y, z], ...}, "fly_gains", ...metadata}``.

    ``fly_gains`` is the same gains as ``quadjax fly --gains`` text. Returns the path (written
    as given, no suffix added). An existing file is refused unless ``overwrite=True``, a
    directory is refused, and the write is atomic (:func:`quadjax.files.write_atomic`).
    """
    from quadjax.files import write_atomic

    doc = {"format": FORMAT, "gains": gains_dict(gains), "fly_gains": gains_string(gains)}
    doc.update(metadata)
    text = json.dumps(doc, indent=2, default=_json_default) + "\n"  # fails before anything is written
    return write_atomic(path, lambda f: f.write(text), overwrite=overwrite, binary=False, what="gains file")


def load_gains(path: str | os.PathLike, dtype=None) -> Gains:
    """Read gains written by :func:`save_gains` (or a plain ``{"Kp": ..., ...}`` JSON object);
    every gain is checked (:func:`quadjax.gain_io.read_gains_file`: finite, >= 0, named with the file)."""
    from quadjax.gain_io import read_gains_file

    return Gains.create(dtype=dtype, **read_gains_file(path))


def _json_default(x: Any) -> Any:
    if isinstance(x, (np.ndarray, jax.Array)):
        return np.asarray(x).tolist()
    if isinstance(x, (np.floating, np.integer, np.bool_)):
        return x.item()
    if isinstance(x, Gains):
        return gains_dict(x)
    raise TypeError(f"cannot write {type(x).__name__} as JSON")


# ------------------------------------------------------------------------------- problem
@pytree_dataclass
class Problem:
    """The worlds a loss is averaged over: one per (trajectory, sample), flattened.

    Attributes
    ----------
    worlds: :class:`quadjax.batch.Worlds` with ``state``, ``vehicle`` and ``trajectory`` set
        (leading axis ``num_trajectories * samples``, trajectory-major).
    steps: (B,) int, how many physics steps of each world's flight count (its horizon).
    trajectory_index: (B,) int, which trajectory each world flies.
    num_trajectories, samples: static sizes.
    num_steps: static, steps every world is flown (the longest horizon; shorter ones are masked).
    horizons: static, each trajectory's horizon in steps (``steps`` of its worlds), as
        :func:`make_problem` sets it; the Pallas kernel's path (:func:`tune`'s ``kernel``) needs
        it (a horizon is a constant of the kernel's metric), the generic path reads ``steps``.
    """

    worlds: Worlds
    steps: Array
    trajectory_index: Array
    num_trajectories: int = static_field(default=1)
    samples: int = static_field(default=1)
    num_steps: int = static_field(default=1)
    horizons: tuple = static_field(default=())

    @property
    def size(self) -> int:
        return self.num_trajectories * self.samples


def _load(trajectories: Sequence[str | os.PathLike | Trajectory]) -> list[Trajectory]:
    if isinstance(trajectories, (str, os.PathLike, Trajectory)):
        trajectories = [trajectories]
    trajectories = list(trajectories)
    if not trajectories:
        raise ValueError("no trajectories given: tuning needs at least one trajectory")
    out = []
    for t in trajectories:
        if isinstance(t, (str, os.PathLike)):
            out.append(traj_mod.load_csv(t))
        elif isinstance(t, Trajectory):
            out.append(t)
        else:
            raise TypeError(f"a trajectory must be a CSV path or a quadjax.Trajectory; got {type(t).__name__}")
    return out


def make_problem(
    trajectories: Sequence[str | os.PathLike | Trajectory],
    key: Array,
    samples: int = 16,
    *,
    sweep: Sweep = DEFAULT_SWEEP,
    vehicle: Vehicle = IRIS,
    dt: float = DT,
    settle: float = 1.0,
    landing_height: float = Scene().landing_height,
    sensors: Any = None,
    stratified: bool = False,
) -> Problem:
    """Sample ``samples`` worlds per trajectory from ``sweep`` (explicit PRNG ``key``).

    ``stratified=True``: each trajectory's samples are a Latin hypercube
    (:func:`quadjax.montecarlo.sample`), so every sampled range is covered, its ends included,
    even with a few samples (what :func:`tune` trains on by default).

    ``sensors`` (a :class:`quadjax.sensors.SensorSuite`): every world carries it, with its own
    noise seed (and the sweep's sensor-noise scales), for tuning a controller that flies on an
    estimator.

    Each world starts at rest at its trajectory's first point plus the sweep's offsets (the height
    is kept at or above ``landing_height``, so nobody starts inside the ground) and counts
    ``duration + settle`` seconds of flight. Trajectory ``i`` uses ``fold_in(key, i)``.
    """
    trajs = _load(trajectories)
    if int(samples) < 1:
        raise ValueError(f"samples must be a positive number of Monte Carlo samples; got {samples}")
    if not (math.isfinite(settle) and settle >= 0):
        raise ValueError(f"settle must be a non-negative number of seconds; got {settle}")
    samples = int(samples)
    from quadjax.state import State

    dtype = dtype_of(vehicle.mass)
    parts, steps = [], []
    for i, t in enumerate(trajs):
        start = State.create(np.asarray(t.p[0]), dtype=dtype)
        w = mc_sample(jax.random.fold_in(key, i), samples, vehicle, start, sweep, sensors=sensors,
                      stratified=stratified)
        pos = w.state.position
        pos = pos.at[:, 2].set(jnp.maximum(pos[:, 2], landing_height))
        parts.append(w.replace(state=w.state.replace(position=pos)))
        steps.append(int(round((float(t.duration) + settle) / dt)))
    worlds = batch.stack(parts)  # (T, S, ...)
    worlds = jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:]), worlds)
    stacked = batch.stack_trajectories(trajs)
    stacked = jax.tree_util.tree_map(
        lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x, stacked)
    idx = np.repeat(np.arange(len(trajs)), samples)
    worlds = worlds.replace(trajectory=jax.tree_util.tree_map(lambda x: x[idx], stacked))
    return Problem(worlds=worlds, steps=jnp.asarray(np.repeat(steps, samples), jnp.int32),
                   trajectory_index=jnp.asarray(idx, jnp.int32), num_trajectories=len(trajs), samples=samples,
                   num_steps=max(steps), horizons=tuple(steps))


# ---------------------------------------------------------------------------------- loss
def world_metrics(engine: Any, model: Any, backends: tuple, gains: Gains, world: Worlds, steps: Array,
                  num_steps: int, checkpoint: bool | str = False,
                  margin: tuple[float, float] | None = None) -> dict[str, Array]:
    """Fly one world for ``num_steps`` steps and measure its first ``steps`` steps.

    Returns scalars: ``position`` (RMS position error, m), ``attitude`` (RMS ``|e_R|``),
    ``effort`` (RMS of ``(omega_cmd - omega_hover) / omega_max`` over steps and rotors),
    ``max_position`` (m) and ``diverged`` (bool: a non-finite state, command or metric); with
    ``margin`` (``(threshold, sharpness)``, :attr:`LossWeights.margin`) also ``saturation`` (the
    saturation-margin term) and ``max_demand`` (the largest pre-saturation ``omega_i**2 /
    max_i**2``), :func:`quadjax.metrics.tracking_losses`.
    """
    m, s0 = batch.init_world(engine, model, backends, world.replace(gains=gains))
    _, out = sim.rollout(engine, m, backends, s0, num_steps, record_states=False, record_statistics=False,
                         checkpoint=checkpoint, fused="auto", final_state=False,
                         metrics={"tracking": metrics_mod.tracking_losses(steps, None, margin)})
    return _flagged(out)


def per_world(tree: Any, n: int) -> Any:
    """``tree`` (e.g. one set of gains) repeated along a new leading axis of ``n`` worlds."""
    return jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (n,) + jnp.shape(x)), tree)


def _horizons_refusal(problem: Problem, check_steps: bool = True) -> str | None:
    """None if ``problem.horizons`` gives each trajectory's horizon (and, with ``check_steps``
    and concrete ``steps``, agrees with every world's ``steps``), else what is missing."""
    if len(problem.horizons) != problem.num_trajectories:
        return (f"Problem.horizons (one per trajectory, as make_problem sets them); this problem has "
                f"{len(problem.horizons)} for {problem.num_trajectories} trajectories")
    if check_steps:
        try:
            steps = np.asarray(problem.steps)
        except jax.errors.TracerArrayConversionError:  # inside a trace: nothing to compare
            return None
        want = np.repeat(np.asarray(problem.horizons, np.int64), problem.samples)
        if not np.array_equal(steps, want):
            return ("Problem.horizons that agree with Problem.steps (each trajectory's worlds count its horizon); "
                    "a problem whose steps were changed needs its horizons changed too")
    return None


def _flagged(out: Any) -> dict[str, Array]:
    """A rollout's tracking losses, with ``diverged`` (the rollout's flag, or a non-finite loss)."""
    metrics = dict(out.metrics["tracking"])
    finite = jnp.all(jnp.stack([jnp.isfinite(v) for v in metrics.values()]), axis=0)
    metrics["diverged"] = out.diverged | ~finite
    return metrics


def kernel_metrics(engine: Any, model: Any, backends: tuple, gains: Gains, problem: Problem,
                   margin: tuple[float, float] | None = None, **tuning: Any) -> dict[str, Array]:
    """:func:`world_metrics` of every world of ``problem`` at once, flown by the Pallas kernel.

    ``gains``: one set per world (leading axis ``problem.size``), so that ``jax.grad`` with
    respect to them gives every world's own gradient. The worlds of each distinct horizon
    (``problem.horizons``) are one kernel call of :func:`quadjax.kernels.rollout_worlds` with the
    same metric as the generic path (:func:`quadjax.metrics.tracking_losses`), flown for
    ``problem.num_steps`` steps like every world there; ``tuning``: the kernel's options
    (:data:`quadjax.batch.KERNEL_OPTIONS`: ``backward``, ``block``, ``interpret``, ...).
    """
    from quadjax import kernels

    reason = _horizons_refusal(problem, check_steps=False)
    if reason is not None:
        raise ValueError(f"the kernel's path needs {reason}")
    for path, x in jax.tree_util.tree_flatten_with_path(gains)[0]:
        if jnp.ndim(x) != 2 or jnp.shape(x)[0] != problem.size:
            raise ValueError(f"kernel_metrics takes one set of gains per world: gains{jax.tree_util.keystr(path)} "
                             f"must be ({problem.size}, 3); got shape {jnp.shape(x)} (per_world(gains, n) repeats "
                             "one set)")
    horizon_of = np.repeat(np.asarray(problem.horizons, np.int64), problem.samples)  # each world's
    parts, order = [], []
    for h in sorted(set(problem.horizons)):
        idx = np.flatnonzero(horizon_of == h)
        pick = (lambda x: x) if len(idx) == problem.size else (lambda x, i=idx: x[i])
        worlds = jax.tree_util.tree_map(pick, problem.worlds).replace(gains=jax.tree_util.tree_map(pick, gains))
        loop = sim.Loop(engine, backends, (("tracking", metrics_mod.tracking_losses(int(h), None, margin)),),
                        carry_statistics=False)
        _, out = kernels.rollout_worlds(loop, engine, model, backends, worlds, batch.init_world, problem.num_steps,
                                        **tuning)
        parts.append(_flagged(out))
        order.append(idx)
    if len(parts) == 1:
        return parts[0]
    back = np.argsort(np.concatenate(order))  # the problem's own (trajectory-major) order
    return {k: jnp.concatenate([p[k] for p in parts])[back] for k in parts[0]}


def _combine(metrics: dict[str, Array], weights: LossWeights) -> Array:
    loss = (weights.position * metrics["position"] + weights.attitude * metrics["attitude"]
            + weights.effort * metrics["effort"])
    if weights.saturation:
        loss = loss + weights.saturation * metrics["saturation"]
    return loss


def make_loss(
    engine: Any, model: Any, backends: Sequence, weights: LossWeights = LossWeights(),
    *, checkpoint: bool | str = False,
) -> Callable[[Gains, Problem], tuple[Array, dict]]:
    """The tuning loss as a pure function ``loss(log_gains, problem) -> (loss, metrics)``.

    ``loss`` is the mean over the problem's worlds of each world's weighted loss (diverged worlds
    count ``weights.diverged``), plus ``weights.tail`` times the tail term (:class:`LossWeights`);
    ``metrics`` holds the per-world arrays (``position``,
    ``attitude``, ``effort``, ``max_position``, ``loss``, ``diverged``; with ``weights.saturation``
    also ``saturation`` and ``max_demand``). It jits, and it is
    differentiable (``jax.grad(lambda lg: loss(lg, problem)[0])``), but one diverged world's NaN
    would poison that gradient: :func:`make_value_and_grad` masks per-world gradients instead.
    ``loss.per_world(log_gains, world, steps, num_steps)`` is one world's ``(loss, metrics)``.
    """
    backends = tuple(backends)

    def per_world(log_gains, world, steps, num_steps):
        m = world_metrics(engine, model, backends, from_log(log_gains), world, steps, num_steps, checkpoint,
                          weights.margin)
        return _combine(m, weights), m

    def loss(log_gains, problem):
        one = functools.partial(per_world, num_steps=problem.num_steps)
        value, m = jax.vmap(one, in_axes=(None, 0, 0), axis_name=WORLD_AXIS)(log_gains, problem.worlds, problem.steps)
        bad = m["diverged"] | ~jnp.isfinite(value)
        value = jnp.where(bad, jnp.asarray(weights.diverged, value.dtype), value)
        return jnp.sum(_world_weights(value, problem, weights) * value), {**m, "loss": value, "diverged": bad}

    loss.per_world = per_world  # type: ignore[attr-defined]
    return loss


def _world_weights(value: Array, problem: Problem, weights: LossWeights) -> Array:
    """(B,) weights of the world losses in the tuning loss: ``1/B`` each (the mean) plus, with
    ``weights.tail``, ``tail / (k T)`` on each trajectory's ``k`` worst worlds (held constant in
    the gradient: the gradient of a mean of the k largest values almost everywhere)."""
    n = value.shape[0]
    w = jnp.full((n,), 1.0 / n, value.dtype)
    if weights.tail == 0:
        return w
    t, s = problem.num_trajectories, problem.samples
    k = max(1, int(math.ceil(weights.tail_fraction * s)))
    per = jax.lax.stop_gradient(value).reshape(t, s)
    rank = jnp.argsort(jnp.argsort(-per, axis=1), axis=1)  # 0 = the worst world of its trajectory
    tail = jnp.where(rank < k, weights.tail / (k * t), 0.0).astype(value.dtype).reshape(n)
    return w + tail


def _world_values_and_grads(engine, model, backends, weights, checkpoint):
    """``f(log_gains, problem) -> (value, metrics, grad)``, each per world (leading axis): one
    batched reverse pass of every world's own loss, before :func:`_masked` combines them."""
    per_world = make_loss(engine, model, backends, weights, checkpoint=checkpoint).per_world

    def each(log_gains, problem):
        vg = jax.value_and_grad(functools.partial(per_world, num_steps=problem.num_steps), has_aux=True)
        (value, m), g = jax.vmap(vg, in_axes=(None, 0, 0), axis_name=WORLD_AXIS)(
            log_gains, problem.worlds, problem.steps)
        return value, m, g

    return each


def _value_and_grad_impl(engine, model, backends, weights, checkpoint, kernel=None):
    if kernel is not None:
        return _kernel_value_and_grad(engine, model, backends, weights, dict(kernel))
    each = _world_values_and_grads(engine, model, backends, weights, checkpoint)

    def value_and_grad(log_gains, problem):
        return _masked(*each(log_gains, problem), problem, weights)

    return value_and_grad


def _kernel_value_and_grad(engine, model, backends, weights, tuning):
    """:func:`_value_and_grad_impl` through the Pallas kernel: every world flies its own copy of
    the log-gains, so the gradient of the summed world losses with respect to the copies is every
    world's own gradient (one reverse pass of the kernel: ``tuning["backward"]``)."""

    def value_and_grad(log_gains, problem):
        copies = per_world(log_gains, problem.size)

        def total(copies):
            m = kernel_metrics(engine, model, backends, from_log(copies), problem, weights.margin, **tuning)
            value = _combine(m, weights)
            return jnp.sum(value), (value, m)

        (_, (value, m)), g = jax.value_and_grad(total, has_aux=True)(copies)
        return _masked(value, m, g, problem, weights)

    return value_and_grad


def _masked(value, m, g, problem, weights):
    """``((loss, metrics), grad)`` from per-world values, metrics and gradients: a world whose
    flight, loss or gradient is not finite is charged ``weights.diverged`` and gives no gradient."""
    g_ok = jnp.all(jnp.stack([jnp.all(jnp.isfinite(x), axis=-1) for x in jax.tree_util.tree_leaves(g)]), axis=0)
    bad = m["diverged"] | ~jnp.isfinite(value) | ~g_ok
    value = jnp.where(bad, jnp.asarray(weights.diverged, value.dtype), value)
    w = _world_weights(value, problem, weights)
    grad = jax.tree_util.tree_map(lambda x: jnp.sum(jnp.where(bad[:, None], 0.0, w[:, None] * x), axis=0), g)
    return (jnp.sum(w * value), {**m, "loss": value, "diverged": bad}), grad


_masked_compiled = jax.jit(_masked, static_argnames=("weights",))


def _calls(problem: Problem, lanes: Any) -> tuple[int, list[Problem] | None]:
    """``(lanes, parts)``: the problem's worlds as :func:`quadjax.calls.plan`'s calls, each part a
    :class:`Problem` of one call's worlds (the last padded with copies of the last world). Every
    part keeps the whole problem's static fields (``num_trajectories``, ``samples``,
    ``horizons``), which do not describe it: parts are for the generic path, which reads only
    their ``worlds``, ``steps`` and ``num_steps`` (never the kernel's, which reads the horizons).
    ``parts`` is None when one call flies them all. Tuning runs on one device, so the lanes are
    planned for one (also after :func:`quadjax.use_cpu_cores`)."""
    lanes, size = calls.plan(problem.size, problem.size, lanes)
    if size >= problem.size:
        return lanes, None
    return lanes, [problem.replace(worlds=calls.take(problem.worlds, start, size),
                                   steps=calls.take(problem.steps, start, size),
                                   trajectory_index=calls.take(problem.trajectory_index, start, size))
                   for start in range(0, problem.size, size)]


def _flown(fn: Callable[[Problem], Any], parts: list[Problem], lanes: int, n: int) -> Any:
    """``fn(part)`` of every part (:func:`quadjax.calls.run`, ``lanes`` at a time), copied to the
    host and joined along the world axis, the padding cut: the per-world results of one call."""
    outs = calls.run(lambda part: jax.device_get(fn(part)), parts, lanes)
    return jax.tree_util.tree_map(lambda *xs: np.concatenate(xs)[:n], *outs)


def make_value_and_grad(
    engine: Any, model: Any, backends: Sequence, weights: LossWeights = LossWeights(),
    *, checkpoint: bool | str = False,
) -> Callable[[Gains, Problem], tuple[tuple[Array, dict], Gains]]:
    """Jitted ``(log_gains, problem) -> ((loss, metrics), grad)`` with per-world gradients.

    Every world's value and gradient come from ``vmap(value_and_grad(world_loss))``, one batched
    reverse pass; a world that diverged or whose loss or gradient is non-finite is charged
    ``weights.diverged`` and gives no gradient. ``grad`` is the gradient of the returned mean with
    the charged worlds held constant.
    """
    return jax.jit(_value_and_grad_impl(engine, model, tuple(backends), weights, checkpoint),
                   compiler_options=compile_options.loop_options())


def _forward_weights(weights: LossWeights, margin: bool = False) -> LossWeights:
    """The weights a forward (metrics) function is compiled for: only the saturation margin
    changes what it measures, so every other weight is left at its default (one compiled function
    for all of them). ``margin=True``: measure the margin terms even when ``weights.saturation``
    is 0."""
    if weights.margin is None and not margin:
        return LossWeights()
    return LossWeights(saturation=1.0, saturation_threshold=weights.saturation_threshold,
                       saturation_sharpness=weights.saturation_sharpness)


class _ByValue:
    """Hashable by content: lets compiled functions be cached per (concrete) vehicle."""

    def __init__(self, tree: Any):
        self.value = tree
        leaves, treedef = jax.tree_util.tree_flatten(tree)
        self._key = (treedef, tuple((np.asarray(x).dtype.str, np.asarray(x).shape, np.asarray(x).tobytes())
                                    for x in leaves))

    def __hash__(self):
        return hash(self._key)

    def __eq__(self, other):
        return isinstance(other, _ByValue) and self._key == other._key


def _controller(vehicle: Vehicle, sampling: str, sensors: Any = None, feedforward_floor: float = 0.0) -> tuple:
    # a nominal controller; its placeholder trajectory is replaced by each world's own; with
    # sensors, it flies on the EKF's estimate
    placeholder = traj_mod.from_array(np.array([[0.0] * 15, [1.0] + [0.0] * 14]), source="placeholder")
    controller = NonlinearController(trajectory=placeholder, model=vehicle, sampling=sampling,
                                     feedforward_floor=feedforward_floor)
    if sensors is None:
        return (controller,)
    from quadjax.backends import chain
    from quadjax.estimators import ekf

    return (chain(ekf(sensors), controller),)


@functools.lru_cache(maxsize=16)
def _compiled(kind: str, engine: Any, vehicle: _ByValue, weights: LossWeights, checkpoint: bool | str,
              sampling: str, sensors: _ByValue | None = None, feedforward_floor: float = 0.0,
              kernel: tuple | None = None):
    """Jitted ``f(log_gains or gains, problem, model)``, cached so repeated calls compile once.
    ``kernel``: None (the generic path) or the Pallas kernel's options as sorted ``(name, value)``
    pairs (:func:`_kernel_options`)."""
    backends = _controller(vehicle.value, sampling, None if sensors is None else sensors.value, feedforward_floor)
    options = compile_options.loop_options()  # the CPU's 512-bit vectors
    if kind == "value_and_grad":
        return jax.jit(lambda lg, problem, model: _value_and_grad_impl(
            engine, model, backends, weights, checkpoint, kernel)(lg, problem), compiler_options=options)
    if kind == "world_values_and_grads":  # one call's worlds, before _masked combines every call's
        return jax.jit(lambda lg, problem, model: _world_values_and_grads(
            engine, model, backends, weights, checkpoint)(lg, problem), compiler_options=options)

    if kernel is not None:
        def through_kernel(gains, problem, model):
            return kernel_metrics(engine, model, backends, per_world(gains, problem.size), problem, weights.margin,
                                  **dict(kernel))

        return jax.jit(through_kernel, compiler_options=options)

    def metrics(gains, problem, model):
        return jax.vmap(lambda w, s: world_metrics(engine, model, backends, gains, w, s, problem.num_steps,
                                                   margin=weights.margin),
                        axis_name=WORLD_AXIS)(
            problem.worlds, problem.steps)

    return jax.jit(metrics, compiler_options=options)


# ------------------------------------------------------------------------------ optimiser
def make_optimizer(optimizer: str | optax.GradientTransformation | None = None,
                   learning_rate: float = 0.05) -> optax.GradientTransformation:
    """An optax transform: None -> ``optax.adam(learning_rate)``; a name of an optax optimiser
    (``"adam"``, ``"sgd"``, ``"adamw"``, ``"lion"``, ...) -> ``optax.<name>(learning_rate)``;
    any ``optax.GradientTransformation`` as it is."""
    if not (isinstance(learning_rate, (int, float)) and math.isfinite(learning_rate) and learning_rate > 0):
        raise ValueError(f"learning_rate must be a positive number; got {learning_rate!r}")
    if optimizer is None:
        return optax.adam(learning_rate)
    if isinstance(optimizer, optax.GradientTransformation):
        return optimizer
    if isinstance(optimizer, str):
        factory = getattr(optax, optimizer, None)
        names = ("adam", "adamw", "sgd", "rmsprop", "lion", "adabelief", "nadam", "radam", "lamb", "adagrad")
        if optimizer.startswith("_") or not callable(factory):
            raise ValueError(f"unknown optimizer {optimizer!r}: not an optax optimiser (e.g. {', '.join(names)})")
        try:
            opt = factory(learning_rate)
        except TypeError as e:
            raise ValueError(f"unknown optimizer {optimizer!r}: optax.{optimizer} is not an optimiser that takes "
                             f"a learning rate ({e})") from None
        if not isinstance(opt, optax.GradientTransformation):
            raise ValueError(f"unknown optimizer {optimizer!r}: optax.{optimizer}(lr) is not a GradientTransformation")
        return opt
    raise TypeError(f"optimizer must be None, an optax optimiser name or an optax.GradientTransformation; "
                    f"got {type(optimizer).__name__}")


@dataclasses.dataclass(frozen=True)
class TuneResult:
    """What :func:`tune` returns.

    Attributes
    ----------
    gains: the gains with the lowest loss seen (:class:`quadjax.Gains`).
    initial_gains: the gains tuning started from.
    loss_history: (k,) the loss at every evaluated iterate; entry 0 is the initial gains' loss.
    info: one dict per evaluated iterate: ``loss``, ``position``/``attitude``/``effort`` (means over
        non-diverged worlds), ``diverged`` (count), ``grad_norm`` (of the log-gain gradient),
        ``gains`` (dict), ``time_s`` (since the start, compile included).
    best_iteration: index into ``loss_history`` of ``gains`` (the lowest validation loss when
        there is a validation set, else the lowest training loss).
    stopped_early: whether early stopping ended the run before ``iterations``.
    wall_time_s: total time, compile included.
    validation_history: (k,) the validation loss at every iterate, or None without validation.
    feedforward_floor: the controller's ``feedforward_floor`` the gains were tuned with (fly them
        with it: ``NonlinearController(..., feedforward_floor=result.feedforward_floor)``).
    """

    gains: Gains
    initial_gains: Gains
    loss_history: np.ndarray
    info: tuple
    best_iteration: int
    stopped_early: bool
    wall_time_s: float
    validation_history: np.ndarray | None = None
    feedforward_floor: float = 0.0

    @property
    def initial_loss(self) -> float:
        return float(self.loss_history[0])

    @property
    def best_loss(self) -> float:
        return float(self.loss_history[self.best_iteration])

    def save(self, path: str | os.PathLike, *, overwrite: bool = False, **metadata: Any) -> str:
        """:func:`save_gains` of the tuned gains, with the loss history, the initial gains and the
        controller options they were tuned with (``"controller": {"feedforward_floor": ...}``,
        which ``quadjax fly --gains-file`` applies); an existing file is refused unless
        ``overwrite=True``."""
        if self.validation_history is not None:
            metadata = {"validation_history": [float(x) for x in self.validation_history], **metadata}
        metadata = {"controller": {"feedforward_floor": float(self.feedforward_floor)}, **metadata}
        return save_gains(path, self.gains, overwrite=overwrite, initial_gains=gains_dict(self.initial_gains),
                          loss_history=[float(x) for x in self.loss_history], best_iteration=self.best_iteration,
                          stopped_early=self.stopped_early, **metadata)


# ------------------------------------------------------------------------- early stopping
def smoothed(values: Sequence[float], window: int = 1) -> np.ndarray:
    """The trailing median of ``values`` over ``window`` entries (fewer at the start): what
    :func:`should_stop` compares. A median ignores an isolated spike (one noisy iterate) but
    follows a rise that lasts more than half the window."""
    v = np.asarray(values, float)
    window = int(window)
    if window < 1:
        raise ValueError(f"smoothing window must be at least 1; got {window}")
    head = [np.median(v[:i + 1]) for i in range(min(window - 1, len(v)))]
    tail = np.median(np.lib.stride_tricks.sliding_window_view(v, window), axis=1) if len(v) >= window else []
    return np.concatenate([np.asarray(head, float), np.asarray(tail, float)])


def should_stop(values: Sequence[float], patience: int, min_delta: float = 0.0, window: int = 1) -> bool:
    """The early-stopping rule of :func:`tune` on a criterion history (lower is better).

    Stop when the :func:`smoothed` criterion (trailing median over ``window`` iterates) has not
    fallen below its lowest earlier value minus ``min_delta`` for ``patience`` consecutive
    iterates. ``window=1`` is the unsmoothed rule (what :func:`tune` used before ``smoothing``
    existed). Non-finite values count as no improvement.
    """
    s = smoothed(np.where(np.isfinite(np.asarray(values, float)), values, np.inf), window)
    best, best_i = math.inf, 0
    for i, x in enumerate(s):
        if x < best - min_delta:
            best, best_i = x, i
    return len(s) - 1 - best_i >= int(patience)


def _checkpoint(engine: Any, checkpoint: bool | str) -> bool | str:
    """``tune``'s ``checkpoint`` resolved: ``"auto"`` is ``"pinned"`` for the rigid engine on the
    CPU, ``False`` otherwise (``docs/tuning.md``)."""
    return remat.resolve(checkpoint, engine, otherwise=False)


def _check_kernel(kernel: Any, backward: Any) -> bool | str:
    """:func:`tune`'s and :func:`evaluate`'s ``kernel`` (returned as ``True``, ``False`` or
    ``"auto"``) and ``backward``, refused with the field named."""
    if isinstance(kernel, np.bool_):
        kernel = bool(kernel)
    if not (isinstance(kernel, bool) or (isinstance(kernel, str) and kernel == "auto")):
        raise ValueError(f"kernel must be True, False or 'auto'; got {kernel!r}")
    if backward not in ("xla", "kernel"):
        raise ValueError(f"backward must be 'xla' (jax.vjp of the XLA loop) or 'kernel' (the backward Pallas kernel); "
                         f"got {backward!r}")
    return kernel


def _kernel_options(kernel: bool | str, backward: str | None, engine: Any, model: Any, backends: tuple,
                    problems: Sequence[Problem | None]) -> tuple | None:
    """:func:`tune`'s and :func:`evaluate`'s ``kernel`` and ``backward`` resolved: None (the
    generic path) or the kernel's options for :func:`_compiled`; ``backward=None`` for a forward
    pass. ``"auto"`` takes the kernel on a GPU when every horizon of every problem has
    :data:`quadjax.batch.KERNEL_MIN_WORLDS` worlds or more and the kernel covers the
    configuration (:func:`quadjax.batch.kernel_refusal`); for a gradient only with
    ``backward="kernel"``: the XLA backward of the kernel is slower than the fused loop's
    gradient (``docs/kernels.md``), so tuning by default stays on the fused loop."""
    kernel = _check_kernel(kernel, backward or "xla")
    problems = [p for p in problems if p is not None]
    if kernel is False or not problems:  # nothing to fly through it (e.g. no validation set)
        return None
    if kernel == "auto" and (not batch.on_gpu() or backward == "xla"):
        return None
    for p in problems:
        reason = _horizons_refusal(p)
        if reason is None and kernel == "auto":  # the worlds of the smallest horizon group
            if p.samples * min(p.horizons.count(h) for h in set(p.horizons)) < batch.KERNEL_MIN_WORLDS:
                return None
        reason = reason or batch.kernel_refusal(engine, model, backends, p.worlds)
        if reason is not None:
            if kernel == "auto":
                return None
            raise ValueError(f"kernel=True, but the Pallas kernel does not cover this: {reason}")
    return (("backward", backward or "xla"),)


def _setup(engine, scene, vehicle, dt):
    if scene is not None and not isinstance(engine, str):
        raise ValueError("scene is used with an engine name only; an engine object brings its own scene")
    if isinstance(engine, str):
        if scene is None:
            scene = Scene(ground=True)
        engine = get_engine(engine, scene=scene)
    model = engine.build(vehicle, dt)
    return engine, model


def _percentile(statistic: str) -> float | None:
    if statistic == "mean":
        return None
    if statistic == "max":
        return 100.0
    if isinstance(statistic, str) and statistic.startswith("p"):
        try:
            q = float(statistic[1:])
        except ValueError:
            q = -1.0
        if 0 <= q <= 100:
            return q
    raise ValueError(f"unknown validation_statistic {statistic!r}; use 'mean', 'max' or 'pNN' with 0 <= NN <= 100 "
                     "(e.g. 'p95')")


def tune(
    trajectories: Sequence[str | os.PathLike | Trajectory],
    *,
    gains: Gains | Mapping[str, Any] | None = None,
    key: Array | None = None,
    samples: int = 16,
    sweep: Sweep = DEFAULT_SWEEP,
    engine: str | Any = "rigid",
    scene: Scene | None = None,
    vehicle: Vehicle = IRIS,
    dt: float = DT,
    settle: float = 1.0,
    sampling: str = "row",
    weights: LossWeights = LossWeights(),
    share: str = "xy",
    optimizer: str | optax.GradientTransformation | None = None,
    learning_rate: float = 0.05,
    iterations: int = 100,
    patience: int = 10,
    min_delta: float = 1e-4,
    smoothing: int = 5,
    clip: float | None = 0.1,
    backtrack: float | None = 0.05,
    validation: int | Problem | None = None,
    validation_statistic: str = "mean",
    checkpoint: bool | str = "auto",
    progress: bool = True,
    sensors: Any = None,
    stratified: bool = True,
    feedforward_floor: float = 0.0,
    kernel: bool | str = "auto",
    backward: str = "xla",
    lanes: int | str = "auto",
) -> TuneResult:
    """Tune the geometric controller's gains by gradient descent on :func:`make_loss`.

    Parameters
    ----------
    trajectories: CSV paths or :class:`quadjax.Trajectory` objects (at least one).
    gains: where to start (:class:`Gains`, a dict, or None for the tutorial's
        Kp 10, Kd 8.5, Ki 0.5, Kr 2.0, Kw 0.5); every gain must be positive.
    key: PRNG key of the Monte Carlo samples (default ``PRNGKey(0)``); ``samples`` per trajectory,
        drawn from ``sweep`` (default :data:`DEFAULT_SWEEP`).
    engine: ``"rigid"`` (default, fast), ``"mjx"`` or an engine object; ``scene`` (default: ground
        plane on) is used when ``engine`` is a name.
    vehicle, dt: the nominal vehicle (the controller's model, and what ``sweep`` scales) and step.
    settle: seconds after each trajectory's end that still count in its loss.
    weights: :class:`LossWeights`.
    share: which axes share a parameter (:data:`SHARE_MODES`; default ``"xy"``: x = y and
        roll = pitch). Tied axes of the starting gains start from their geometric mean.
    optimizer, learning_rate: see :func:`make_optimizer` (default Adam, 0.05 in log-gain units).
    clip: for the default or a named optimiser, clip the gradient's global norm to ``clip``
        before it (``optax.clip_by_global_norm``; default 0.1, None: no clipping). A world that
        falls off a cliff of the loss (rotor saturation) can give gradients 1e5 times the usual;
        unclipped, one such step inflates Adam's second moment and the steps that follow shrink to
        nothing. An ``optax.GradientTransformation`` passed as ``optimizer`` is used as it is.
    backtrack: reject an iterate whose training loss exceeds the lowest training loss so far by
        more than this fraction (default 0.05; None: never): the next step is taken again from
        the lowest-loss iterate (its parameters, optimiser state and gradient) at half the scale
        (each rejection halves it again; it never grows back). The training worlds are fixed,
        so such a rise is no noise: it is a step over a cliff of the loss, from which the
        gradients of fallen worlds would not lead back. Rejected iterates stay in the histories
        (``info[i]["rejected"]``, ``info[i]["step_scale"]``).
    iterations: maximum number of optimiser updates.
    patience, min_delta, smoothing: stop when the criterion (the validation loss, else the
        training loss) smoothed by a trailing median over ``smoothing`` iterates
        (:func:`should_stop`) has not fallen below its best - ``min_delta`` for ``patience``
        consecutive iterations, so that one noisy iterate neither resets nor triggers the count
        (``smoothing=1``: the unsmoothed rule). The returned gains are those of the lowest
        unsmoothed criterion seen.
    validation: a number of validation samples per trajectory (drawn with
        ``fold_in(key, 2**30)``, disjoint from the training samples) or a ready :class:`Problem`.
        With it, early stopping and the returned gains use the validation loss (forward only,
        each iteration) instead of the training loss: the guard against gains that fit the
        training samples and fail on others.
    validation_statistic: how the validation worlds' losses are reduced: ``"mean"`` (the
        training loss's own reduction), ``"pNN"`` (e.g. ``"p95"``: per trajectory the NNth
        percentile over its samples, then the mean over trajectories), which guards the tail of
        the sample distribution rather than its mean, or ``"max"`` (= ``"p100"``: the worst
        sample), which guards the worst case.
    checkpoint: rematerialise the rollout's steps in the backward pass: ``"auto"`` (default:
        ``"pinned"`` for the rigid engine on the CPU, else ``False``), ``False``, ``True``
        (``jax.checkpoint``) or ``"pinned"`` (:func:`quadjax.sim.rollout`; the module docstring
        and ``docs/gradients.md`` have the costs).
    progress: show a tqdm progress bar.
    sensors: a :class:`quadjax.sensors.SensorSuite`: every world carries it (a noise seed each) and
        the controller flies on the EKF's estimate (``chain(ekf(sensors), controller)``); the
        gains are tuned for flight on the estimate.
    stratified: draw the training and validation samples as a Latin hypercube per trajectory
        (:func:`make_problem`; default True) rather than independently (False, what ``tune`` did
        before the option existed): with a few samples, independent draws can miss an end of a
        range (e.g. every light vehicle) that the tuned gains then fail on.
    feedforward_floor: the controller's ``feedforward_floor`` (:func:`quadjax.NonlinearController`:
        the jerk feed-forward fades where the thrust is below this fraction of hover thrust; 0,
        the default, is the tutorial's law). The gains are tuned for that law and should be flown
        with it: :meth:`TuneResult.save` records it and ``quadjax fly --gains-file`` applies it.
        ``docs/tuning.md``'s recipe uses 0.5.
    kernel: fly the worlds in the Pallas kernel (:mod:`quadjax.kernels`): ``"auto"`` (default) on a
        GPU when each horizon's worlds (the samples of the trajectories of one duration) number
        :data:`quadjax.batch.KERNEL_MIN_WORLDS` or more and the kernel covers the configuration
        (:func:`quadjax.kernels.supports`: the rigid engine) — the validation pass always, the
        gradient with ``backward="kernel"`` only and not with ``sensors`` —, ``True`` always (on a CPU it runs in Pallas'
        interpreter, slowly: for tests), ``False`` never. Same losses and gradients as the generic
        path to float32 rounding (with ``sensors``, the EKF's GPS updates amplify rounding to
        about 3e-4 relative); ``checkpoint`` is then not used. (``batch.rollout`` says
        ``fused="kernel"`` for the same choice; here the generic path already flies the fused
        loop, so the choice is only whether to take the kernel.)
    backward: the kernel's reverse pass (:func:`quadjax.kernels.loop`): ``"xla"`` (default:
        ``jax.vjp`` of the XLA loop the kernel compiles from, slower on a GPU than the fused
        loop's own gradient, so ``kernel="auto"`` keeps the gradient there) or ``"kernel"`` (the
        backward Pallas kernel, which recomputes the forward from stored carries;
        ``docs/tuning.md``, "Tuning through the kernel").
    lanes: on the generic path, each iteration's worlds are flown as the calls of
        :func:`quadjax.calls.plan` (on a CPU at most :data:`quadjax.calls.CPU_CALL_WORLDS` worlds
        each), ``lanes`` at a time from host threads (``"auto"``: one per core on a CPU with one
        JAX device), and their per-world losses and gradients are combined as one call's.
    """
    t_start = time.perf_counter()
    check_feedforward_floor(feedforward_floor)
    kernel = _check_kernel(kernel, backward)
    calls.check_lanes(lanes)
    if int(iterations) < 0:
        raise ValueError(f"iterations must be >= 0; got {iterations}")
    if int(patience) < 1:
        raise ValueError(f"patience must be at least 1 iteration; got {patience}")
    if not (math.isfinite(min_delta) and min_delta >= 0):
        raise ValueError(f"min_delta must be a number >= 0; got {min_delta}")
    if isinstance(smoothing, bool) or not isinstance(smoothing, (int, np.integer)) or smoothing < 1:
        raise ValueError(f"smoothing must be a whole number of iterates >= 1; got {smoothing!r}")
    if backtrack is not None and not (isinstance(backtrack, (int, float)) and math.isfinite(backtrack)
                                      and backtrack >= 0):
        raise ValueError(f"backtrack must be a number >= 0 or None; got {backtrack!r}")
    if clip is not None and not (isinstance(clip, (int, float)) and math.isfinite(clip) and clip > 0):
        raise ValueError(f"clip must be a positive number or None; got {clip!r}")
    if not isinstance(weights, LossWeights):
        raise TypeError(f"weights must be a quadjax.tune.LossWeights; got {type(weights).__name__}")
    opt = make_optimizer(optimizer, learning_rate)
    if clip is not None and not isinstance(optimizer, optax.GradientTransformation):
        opt = optax.chain(optax.clip_by_global_norm(float(clip)), opt)
    idx = _share_index(share)
    _percentile(validation_statistic)
    dtype = dtype_of(vehicle.mass)
    gains0 = as_gains(gains, dtype)
    key = jax.random.PRNGKey(0) if key is None else key
    if sensors is not None:
        from quadjax.sensors import check_rates

        check_rates(sensors, dt)
    problem = make_problem(trajectories, key, samples, sweep=sweep, vehicle=vehicle, dt=dt, settle=settle,
                           sensors=sensors, stratified=stratified)
    if validation is not None and not isinstance(validation, Problem):
        validation = make_problem(trajectories, jax.random.fold_in(key, 2**30), validation, sweep=sweep,
                                  vehicle=vehicle, dt=dt, settle=settle, sensors=sensors, stratified=stratified)
    engine, model = _setup(engine, scene, vehicle, dt)
    suite = None if sensors is None else _ByValue(sensors)
    floor = float(feedforward_floor)
    controller = _controller(vehicle, sampling, sensors, floor)
    # "auto" keeps a gradient through the EKF off the kernel: that combination is untested (docs/tuning.md)
    grad_kernel = False if kernel == "auto" and sensors is not None else kernel
    grad_options = _kernel_options(grad_kernel, backward, engine, model, controller, (problem,))
    forward_options = _kernel_options(kernel, None, engine, model, controller, (validation,))
    # the generic path flies the worlds as quadjax.calls.plan's calls, ``lanes`` at a time (one
    # call where that is all of them: then _masked is compiled into the call)
    grad_lanes, grad_parts = (1, None) if grad_options is not None else _calls(problem, lanes)
    val_lanes, val_parts = (1, None) if validation is None or forward_options is not None else _calls(validation, lanes)
    compiled = _compiled("value_and_grad" if grad_parts is None else "world_values_and_grads", engine,
                         _ByValue(vehicle), weights, _checkpoint(engine, checkpoint), sampling, suite, floor,
                         grad_options)
    forward = _compiled("metrics", engine, _ByValue(vehicle), _forward_weights(weights), False, sampling, suite,
                        floor, forward_options)

    percentile = _percentile(validation_statistic)

    def validation_loss(log_gains):
        gains = from_log(log_gains)
        if val_parts is None:
            m = jax.device_get(forward(gains, validation, model))
        else:
            m = _flown(lambda part: forward(gains, part, model), val_parts, val_lanes, validation.size)
        loss = np.asarray(_combine(m, weights))
        bad = np.asarray(m["diverged"]) | ~np.isfinite(loss)
        loss = np.where(bad, weights.diverged, loss).reshape(validation.num_trajectories, validation.samples)
        per_traj = loss.mean(axis=1) if percentile is None else np.percentile(loss, percentile, axis=1)
        return float(per_traj.mean()), int(bad.sum())

    def value_and_grad(log_gains, problem):
        if grad_parts is None:
            return compiled(log_gains, problem, model)  # positional: one jit cache entry per shape
        value, m, g = _flown(lambda part: compiled(log_gains, part, model), grad_parts, grad_lanes, problem.size)
        return _masked_here(value, m, g, problem, weights)

    groups = int(idx.max()) + 1

    @jax.jit
    def update(params, opt_state, grad, scale):
        # chain rule through untie: a shared parameter collects the gradients of its axes
        grad = jax.tree_util.tree_map(lambda g: jax.ops.segment_sum(g, jnp.asarray(idx), groups), grad)
        updates, opt_state = opt.update(grad, opt_state, params)
        updates = jax.tree_util.tree_map(lambda u: u * scale, updates)
        return optax.apply_updates(params, updates), opt_state

    params = tie(to_log(gains0), share)
    opt_state = opt.init(params)
    history, val_history, info, criteria = [], [], [], []
    best, best_i, best_params = math.inf, 0, params
    best_train, saved, scale = math.inf, None, 1.0
    stopped_early = False
    from tqdm.auto import tqdm

    bar = tqdm(total=int(iterations) + 1, desc="tune: compiling", unit="it", disable=not progress)
    # compiling is its own phase (ahead of time), so the bar's rate and times are the iterations'
    t_compile = time.perf_counter()
    lowered = compiled.lower(untie(params, share), problem if grad_parts is None else grad_parts[0], model)
    if grad_parts is not None:  # the combination of every call's per-world results, compiled here too
        whole = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct((problem.size,) + x.shape[1:], x.dtype),
                                       lowered.out_info)
        masked = _masked_compiled.lower(*whole, problem, weights=weights).compile()
        _masked_here = lambda value, m, g, problem, weights: masked(value, m, g, problem)  # noqa: E731
    lowered = lowered.compile()
    if grad_lanes > 1 and not calls.concurrent_safe(lowered):
        grad_lanes = 1  # a custom kernel (LAPACK, e.g. MJX's solves) in the gradient: one call at a time
    compiled = lambda lg, problem, model: lowered(lg, problem, model)  # noqa: E731
    if validation is not None:
        forward_c = forward.lower(from_log(untie(params, share)), validation if val_parts is None else val_parts[0],
                                  model).compile()
        if val_lanes > 1 and not calls.concurrent_safe(forward_c):
            val_lanes = 1
        forward = lambda g, problem, model: forward_c(g, problem, model)  # noqa: E731
    bar.reset(total=int(iterations) + 1)
    bar.set_description(f"tune (compiled in {time.perf_counter() - t_compile:.0f} s)")
    try:
        for i in range(int(iterations) + 1):
            (value, m), grad = value_and_grad(untie(params, share), problem)
            value = float(value)
            bad = np.asarray(m["diverged"])
            ok = ~bad
            entry = dict(
                iteration=i, loss=value, diverged=int(bad.sum()),
                grad_norm=float(optax.tree.norm(grad)),
                gains=gains_dict(from_log(untie(params, share))), time_s=time.perf_counter() - t_start,
            )
            for k in ("position", "attitude", "effort", "saturation"):
                if k in m:
                    entry[k] = float(np.mean(np.asarray(m[k])[ok])) if ok.any() else float("nan")
            if "max_demand" in m:
                entry["max_demand"] = float(np.max(np.asarray(m["max_demand"])[ok])) if ok.any() else float("nan")
            rejected = backtrack is not None and value > best_train * (1 + backtrack)
            entry["rejected"], entry["step_scale"] = bool(rejected), scale
            criterion = value
            if validation is not None:
                criterion, entry["validation_diverged"] = validation_loss(untie(params, share))
                entry["validation_loss"] = criterion
                val_history.append(criterion)
            history.append(value)
            info.append(entry)
            if criterion < best - min_delta:
                best, best_i, best_params = criterion, i, params
            postfix = dict(loss=f"{value:.4f}", best=f"{best:.4f}", diverged=entry["diverged"])
            if validation is not None:
                postfix["val"] = f"{criterion:.4f}"
            bar.set_postfix(**postfix)
            bar.update(1)
            if i == int(iterations):
                break
            criteria.append(criterion)
            if should_stop(criteria, patience, min_delta, smoothing):
                stopped_early = True
                break
            if value < best_train:
                best_train, saved = value, (params, opt_state, grad)
            if rejected:  # back to the lowest training loss, half the step from there
                params, opt_state, grad = saved
                scale *= 0.5
            params, opt_state = update(params, opt_state, grad, jnp.asarray(scale, dtype))
    finally:
        bar.close()
    return TuneResult(
        gains=from_log(untie(best_params, share)), initial_gains=gains0, loss_history=np.asarray(history),
        info=tuple(info), best_iteration=best_i, stopped_early=stopped_early,
        wall_time_s=time.perf_counter() - t_start,
        validation_history=np.asarray(val_history) if validation is not None else None,
        feedforward_floor=floor,
    )


# ----------------------------------------------------------------------------- evaluation
@dataclasses.dataclass(frozen=True)
class Evaluation:
    """Per-world metrics of one set of gains, each (num_trajectories, samples), numpy.

    ``position`` RMS position error (m), ``attitude``, ``effort``, ``max_position`` (m), ``loss``
    (the tuning loss per world, ``weights.diverged`` where diverged), ``diverged`` (bool),
    ``saturation`` (the saturation-margin term, :class:`LossWeights`, at the evaluation weights'
    threshold and sharpness, whatever its weight) and ``max_demand`` (the largest ``omega_i**2 /
    max_i**2`` the allocation was asked for before saturation: above 1 the rotors saturated).
    Error statistics exclude diverged worlds (NaN there).
    """

    position: np.ndarray
    attitude: np.ndarray
    effort: np.ndarray
    max_position: np.ndarray
    loss: np.ndarray
    diverged: np.ndarray
    saturation: np.ndarray | None = None
    max_demand: np.ndarray | None = None

    def per_trajectory(self, name: str = "position", stat: str = "mean") -> np.ndarray:
        """``stat`` (``"mean"``, ``"median"`` or ``"pNN"`` e.g. ``"p95"``) over samples of
        ``name``, ignoring diverged worlds: one number per trajectory."""
        x = np.where(self.diverged, np.nan, getattr(self, name))
        if stat == "mean":
            return np.nanmean(x, axis=1)
        if stat == "median":
            return np.nanmedian(x, axis=1)
        if stat.startswith("p") and stat[1:].replace(".", "", 1).isdigit():
            return np.nanpercentile(x, float(stat[1:]), axis=1)
        raise ValueError(f"unknown statistic {stat!r}; use 'mean', 'median' or 'pNN' (e.g. 'p95')")


def evaluate(
    gains: Gains | Mapping[str, Any] | None,
    trajectories: Sequence[str | os.PathLike | Trajectory] | None = None,
    *,
    problem: Problem | None = None,
    key: Array | None = None,
    samples: int = 16,
    sweep: Sweep = DEFAULT_SWEEP,
    engine: str | Any = "rigid",
    scene: Scene | None = None,
    vehicle: Vehicle = IRIS,
    dt: float = DT,
    settle: float = 1.0,
    sampling: str = "row",
    weights: LossWeights = LossWeights(),
    feedforward_floor: float = 0.0,
    kernel: bool | str = "auto",
    lanes: int | str = "auto",
) -> Evaluation:
    """Fly ``gains`` on every (trajectory, sample) world with the tuning's own machinery
    (:func:`world_metrics`, or :func:`kernel_metrics` through the kernel; forward only). Give ``trajectories`` (and ``key``, ``samples``,
    ``sweep``) or a ready ``problem``; use another ``key`` than the tuning's for held-out samples.
    ``feedforward_floor``: the controller's (:func:`tune`); evaluate tuned gains with the value
    they were tuned with. ``kernel``: fly the worlds in the Pallas kernel (:func:`tune`).
    ``lanes``: :func:`tune`'s (the generic path's calls flown at once)."""
    check_feedforward_floor(feedforward_floor)
    kernel = _check_kernel(kernel, "xla")
    calls.check_lanes(lanes)
    dtype = dtype_of(vehicle.mass)
    gains = as_gains(gains, dtype)
    if problem is None:
        if trajectories is None:
            raise ValueError("give trajectories or a problem to evaluate on")
        key = jax.random.PRNGKey(0) if key is None else key
        problem = make_problem(trajectories, key, samples, sweep=sweep, vehicle=vehicle, dt=dt, settle=settle)
    engine, model = _setup(engine, scene, vehicle, dt)
    floor = float(feedforward_floor)
    fast = _kernel_options(kernel, None, engine, model, _controller(vehicle, sampling, None, floor), (problem,))
    run = _compiled("metrics", engine, _ByValue(vehicle), _forward_weights(weights, margin=True), False, sampling,
                    None, floor, fast)
    lanes, parts = (1, None) if fast is not None else _calls(problem, lanes)
    if parts is None:
        m = jax.device_get(run(gains, problem, model))
    else:
        one = run.lower(gains, parts[0], model).compile()
        lanes = lanes if calls.concurrent_safe(one) else 1  # a custom kernel: one call at a time
        m = _flown(lambda part: one(gains, part, model), parts, lanes, problem.size)
    loss = np.asarray(_combine(m, weights))
    bad = np.asarray(m["diverged"]) | ~np.isfinite(loss)
    loss = np.where(bad, weights.diverged, loss)
    shape = (problem.num_trajectories, problem.samples)
    return Evaluation(
        position=np.asarray(m["position"]).reshape(shape), attitude=np.asarray(m["attitude"]).reshape(shape),
        effort=np.asarray(m["effort"]).reshape(shape), max_position=np.asarray(m["max_position"]).reshape(shape),
        loss=loss.reshape(shape), diverged=bad.reshape(shape),
        saturation=np.asarray(m["saturation"]).reshape(shape), max_demand=np.asarray(m["max_demand"]).reshape(shape),
    )
