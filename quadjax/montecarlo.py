"""Monte Carlo sweeps: sample worlds, fly them in batches, summarise per-world outcomes.

    sweep = Sweep(mass=Uniform(0.8, 1.2), drag=Uniform(0.5, 1.5),
                  position=Normal(0.0, 0.3), wind_speed=Uniform(0.0, 3.0), gust_std=0.5)
    worlds = sample(jax.random.PRNGKey(0), 10_000, IRIS, start_state, sweep)
    result = run(engine, model, backends, worlds, num_steps=2500, chunk_size=2048)
    result.summary["success_rate"], result.summary["rms_position_error"]["p95"]

Vehicle parameters are sampled as *scale factors* of the nominal vehicle (mass 0.8..1.2 means
+-20 %), except ``rotor_time_constant``, which is in seconds. Initial position, velocity and the
attitude tilt are offsets from the start state. Wind is a mean of random horizontal direction
and speed ``wind_speed`` plus a gust process (:mod:`quadjax.wind`) with its own key per world.

Per-world outcome: RMS, max and final position error, minimum altitude, the fraction of steps with
a saturated rotor, ``diverged`` (a non-finite value) and ``hit_ground`` (altitude below
``ground_margin`` above the landing height, for worlds that start in the air). Diverged worlds are
counted and excluded from the error statistics, never averaged in.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from quadjax import batch, rotations
from quadjax.batch import Worlds
from quadjax.controllers import Backend
from quadjax.physics import Engine
from quadjax.state import State
from quadjax.vehicle import Vehicle
from quadjax.wind import Wind

Array = jax.Array


# ---------------------------------------------------------------------------- distributions
@dataclasses.dataclass(frozen=True)
class Fixed:
    """Always ``value``."""

    value: float = 0.0

    def sample(self, key: Array, shape: tuple) -> Array:
        del key
        return jnp.full(shape, self.value)


@dataclasses.dataclass(frozen=True)
class Uniform:
    """Uniform on ``[low, high]``."""

    low: float
    high: float

    def __post_init__(self):
        if not self.high >= self.low:
            raise ValueError(f"Uniform needs low <= high; got [{self.low}, {self.high}]")

    def sample(self, key: Array, shape: tuple) -> Array:
        return jax.random.uniform(key, shape, minval=self.low, maxval=self.high)


@dataclasses.dataclass(frozen=True)
class Normal:
    """Normal with ``mean`` and standard deviation ``std``."""

    mean: float = 0.0
    std: float = 1.0

    def __post_init__(self):
        if self.std < 0:
            raise ValueError(f"Normal needs std >= 0; got {self.std}")

    def sample(self, key: Array, shape: tuple) -> Array:
        return self.mean + self.std * jax.random.normal(key, shape)


def _dist(x: Any) -> Any:
    if isinstance(x, (Fixed, Uniform, Normal)):
        return x
    if isinstance(x, (int, float)):
        return Fixed(float(x))
    raise TypeError(f"expected a number or a Fixed/Uniform/Normal distribution; got {x!r}")


@dataclasses.dataclass(frozen=True)
class Sweep:
    """What varies between worlds. Numbers mean fixed values; vehicle entries are scale factors.

    Attributes
    ----------
    mass, inertia, thrust_coefficient, drag: scale factors of the nominal vehicle's values.
    rotor_time_constant: seconds (absolute).
    position: offset per axis added to the start position, m.
    velocity: initial velocity per axis, m/s.
    tilt: initial roll and pitch, rad (each drawn independently); yaw: initial yaw, rad.
    wind_speed: mean wind speed, m/s, in a random horizontal direction.
    gust_std: stationary std of the gust per axis, m/s; gust_time_constant in s.
    """

    mass: Any = 1.0
    inertia: Any = 1.0
    thrust_coefficient: Any = 1.0
    drag: Any = 1.0
    rotor_time_constant: Any = 0.0
    position: Any = 0.0
    velocity: Any = 0.0
    tilt: Any = 0.0
    yaw: Any = 0.0
    wind_speed: Any = 0.0
    gust_std: Any = 0.0
    gust_time_constant: float = 2.0

    def __post_init__(self):
        for f in dataclasses.fields(self):
            if f.name != "gust_time_constant":
                object.__setattr__(self, f.name, _dist(getattr(self, f.name)))

    @property
    def has_wind(self) -> bool:
        return not (isinstance(self.wind_speed, Fixed) and self.wind_speed.value == 0.0
                    and isinstance(self.gust_std, Fixed) and self.gust_std.value == 0.0)


def sample(key: Array, n: int, vehicle: Vehicle, start: State, sweep: Sweep) -> Worlds:
    """``n`` worlds drawn from ``sweep`` around ``vehicle`` and the ``start`` state."""
    if n < 1:
        raise ValueError(f"n must be positive; got {n}")
    keys = iter(jax.random.split(key, 16))
    nominal = jax.tree_util.tree_map(jnp.asarray, vehicle)
    dtype = jnp.asarray(nominal.mass).dtype

    def draw(dist, shape=()):
        return dist.sample(next(keys), (n,) + shape).astype(dtype)

    inertia_scale = draw(sweep.inertia)
    vehicles = jax.vmap(
        lambda m, i, k, d, tau: nominal.replace(
            mass=nominal.mass * m, inertia=nominal.inertia * i,
            thrust_coefficient=nominal.thrust_coefficient * k, drag=nominal.drag * d,
            rotor_time_constant=jnp.maximum(tau, 0.0) + 0.0 * nominal.rotor_time_constant,
        )
    )(draw(sweep.mass), inertia_scale, draw(sweep.thrust_coefficient), draw(sweep.drag),
      draw(sweep.rotor_time_constant))
    roll, pitch, yaw = draw(sweep.tilt), draw(sweep.tilt), draw(sweep.yaw)
    q = jax.vmap(rotations.from_rpy)(roll, pitch, yaw)
    q0 = jnp.asarray(start.attitude, dtype)
    q = jax.vmap(lambda a: rotations.quat_multiply_xyzw(a, q0))(q)
    pos = jnp.asarray(start.position, dtype) + draw(sweep.position, (3,))
    vel = jnp.asarray(start.linear_velocity, dtype) + draw(sweep.velocity, (3,))
    w0 = jnp.broadcast_to(jnp.asarray(start.angular_velocity, dtype), (n, 3))
    states = jax.vmap(lambda p, qq, v, w: State.create(p, qq, v, w, dtype=dtype))(pos, q, vel, w0)
    wind = None
    if sweep.has_wind:
        speed, heading = draw(sweep.wind_speed), jax.random.uniform(next(keys), (n,), dtype, 0.0, 2 * jnp.pi)
        mean = jnp.stack([speed * jnp.cos(heading), speed * jnp.sin(heading), jnp.zeros_like(speed)], -1)
        std = draw(sweep.gust_std)
        wind_keys = jax.random.split(next(keys), n)
        wind = jax.vmap(lambda m, s, k: Wind.create(m, s, sweep.gust_time_constant, key=k, dtype=dtype))(
            mean, std, wind_keys)
    return Worlds(state=states, vehicle=vehicles, wind=wind)


# ---------------------------------------------------------------------------------- results
@dataclasses.dataclass(frozen=True)
class MonteCarloResult:
    """Per-world outcomes (numpy, leading batch axis), the summary, and optional paths."""

    outcome: dict
    summary: dict
    positions: np.ndarray | None = None  # (B, T, 3) recorded positions, decimated
    time: np.ndarray | None = None

    def save(self, path: str | os.PathLike) -> str:
        """Write outcomes (and positions, if recorded) to an ``.npz``; the summary is its ``summary_*`` keys."""
        path = os.fspath(path)
        if os.path.dirname(path):
            os.makedirs(os.path.dirname(path), exist_ok=True)
        arrays = {f"outcome_{k}": v for k, v in self.outcome.items()}
        if self.positions is not None:
            arrays["positions"] = self.positions
            arrays["time"] = self.time
        flat = _flatten(self.summary)
        arrays.update({f"summary_{k}": np.asarray(v) for k, v in flat.items()})
        np.savez(path, **arrays)
        return path if path.endswith(".npz") else path + ".npz"


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}_"))
        else:
            out[f"{prefix}{k}"] = v
    return out


def summarize(outcome: dict, success_threshold: float = 0.25) -> dict:
    """Percentiles of the error metrics over non-diverged worlds, and the rates.

    A world succeeds when it did not diverge, did not hit the ground and its RMS position error
    is below ``success_threshold`` metres.
    """
    diverged = np.asarray(outcome["diverged"], bool)
    ok = ~diverged
    n = diverged.size
    summary: dict = {"worlds": int(n), "diverged": int(diverged.sum()),
                     "hit_ground": int(np.asarray(outcome["hit_ground"], bool)[ok].sum())}
    for key in ("rms_position_error", "max_position_error", "final_position_error", "saturation_fraction"):
        x = np.asarray(outcome[key], float)[ok]
        x = x[np.isfinite(x)]
        if x.size == 0:
            summary[key] = {p: float("nan") for p in ("mean", "p5", "p50", "p95", "max")}
            continue
        summary[key] = {"mean": float(x.mean()), "p5": float(np.percentile(x, 5)),
                        "p50": float(np.percentile(x, 50)), "p95": float(np.percentile(x, 95)),
                        "max": float(x.max())}
    success = ok & ~np.asarray(outcome["hit_ground"], bool) & (
        np.nan_to_num(np.asarray(outcome["rms_position_error"], float), nan=np.inf) < success_threshold)
    summary["success_rate"] = float(success.mean())
    summary["success_threshold_m"] = success_threshold
    return summary


def run(
    engine: Engine,
    model: Any,
    backends: Sequence[Backend],
    worlds: Worlds,
    num_steps: int,
    *,
    chunk_size: int | None = 4096,
    record_every: int | None = None,
    success_threshold: float = 0.25,
    ground_margin: float = 0.02,
    progress: bool = True,
    shard: bool = True,
) -> MonteCarloResult:
    """Fly all worlds and summarise. ``record_every`` keeps positions for spaghetti plots."""
    record = record_every is not None
    _, out = batch.rollout(
        engine, model, backends, worlds, num_steps, chunk_size=chunk_size, shard=shard,
        progress=progress, record_states=record, record_statistics=False,
        record_every=record_every or 1,
    )
    o = jax.device_get(out.outcome)
    landing = float(getattr(getattr(engine, "scene", None), "landing_height", 0.0))
    start_z = np.asarray(worlds.state.position)[:, 2]
    airborne = start_z > landing + ground_margin
    outcome = {k: np.asarray(getattr(o, k)) for k in
               ("rms_position_error", "max_position_error", "final_position_error", "min_altitude",
                "saturation_fraction", "diverged")}
    outcome["hit_ground"] = airborne & (outcome["min_altitude"] <= landing + ground_margin) & ~outcome["diverged"]
    positions = time = None
    if record:
        positions = np.asarray(out.states.position)
        time = (np.arange(positions.shape[1]) + 1) * record_every * float(np.asarray(model.dt))
    return MonteCarloResult(outcome=outcome, summary=summarize(outcome, success_threshold),
                            positions=positions, time=time)


def plot(result: MonteCarloResult, path: str | os.PathLike, reference: np.ndarray | None = None,
         max_paths: int = 200) -> str:
    """Histogram of RMS errors and a spaghetti plot of the recorded paths (top view and altitude)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    o, s = result.outcome, result.summary
    ok = ~np.asarray(o["diverged"], bool)
    fig, axes = plt.subplots(1, 3 if result.positions is not None else 1, figsize=(15, 4.5), squeeze=False)
    ax = axes[0, 0]
    rms = np.asarray(o["rms_position_error"])[ok]
    ax.hist(rms, bins=50, color="tab:blue", alpha=0.8)
    for p, style in (("p50", "-"), ("p95", "--")):
        ax.axvline(s["rms_position_error"][p], color="k", ls=style, label=f"{p} {s['rms_position_error'][p]:.3f} m")
    ax.set_xlabel("RMS position error [m]")
    ax.set_ylabel("worlds")
    ax.set_title(f"{s['worlds']} worlds, success {100 * s['success_rate']:.1f} %, diverged {s['diverged']}")
    ax.legend()
    if result.positions is not None:
        idx = np.flatnonzero(ok)[:max_paths]
        P = result.positions[idx]
        for k in range(P.shape[0]):
            axes[0, 1].plot(P[k, :, 0], P[k, :, 1], lw=0.5, alpha=0.3, color="tab:blue")
            axes[0, 2].plot(result.time, P[k, :, 2], lw=0.5, alpha=0.3, color="tab:blue")
        if reference is not None:
            axes[0, 1].plot(reference[:, 1], reference[:, 2], "k--", lw=1.5, label="reference")
            axes[0, 2].plot(reference[:, 0], reference[:, 3], "k--", lw=1.5, label="reference")
            axes[0, 1].legend()
        axes[0, 1].set_xlabel("x [m]")
        axes[0, 1].set_ylabel("y [m]")
        axes[0, 1].set_title(f"paths (first {len(idx)} worlds)")
        axes[0, 1].axis("equal")
        axes[0, 2].set_xlabel("time [s]")
        axes[0, 2].set_ylabel("z [m]")
    fig.tight_layout()
    path = os.fspath(path)
    if os.path.dirname(path):
        os.makedirs(os.path.dirname(path), exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
