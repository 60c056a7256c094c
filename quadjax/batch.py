"""Batched rollouts: many independent worlds per call, chunked and sharded over devices.

A batch is described by :class:`Worlds`, a pytree whose leaves carry a leading batch axis: the
initial states, and optionally per-world vehicle parameters, controller gains, trajectories
(padded to a common row count, see :func:`stack_trajectories`) and wind processes (each with its
own PRNG key). :func:`rollout` vmaps :func:`quadjax.sim.rollout` over it.

    worlds = Worlds(state=stack([...]), vehicle=stack([...]))
    final, out = batch.rollout(engine, model, backends, worlds, num_steps=2500,
                               chunk_size=4096, record_states=False)
    out.outcome.rms_position_error      # (B,)

* Chunking (``chunk_size``): the batch is flown in chunks of that many worlds (the last one padded),
  each chunk's results copied to host memory, so batches larger than device memory work and give
  the same numbers as one big call.
* Sharding (``shard=True``, default): every chunk is split over all devices in
  ``jax.devices()`` along the batch axis (a 1-D ``Mesh`` named ``"batch"``); worlds never talk to
  each other, so XLA partitions the computation without communication. With
  ``jax.distributed.initialize()`` called first, ``jax.devices()`` spans every host and the same
  code shards over all of them; results are gathered to every process (tested with two local
  CPU processes over gloo: ``jax.config.update("jax_cpu_collectives_implementation", "gloo")``
  before ``jax.distributed.initialize``). On one CPU, :func:`quadjax.use_cpu_cores` makes each
  core a device.
"""

from __future__ import annotations

import functools
import math
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from quadjax import backends as backends_mod
from quadjax import sim
from quadjax._pytree import pytree_dataclass
from quadjax.controllers import Backend
from quadjax.engines import WORLD_AXIS, Engine
from quadjax.state import State
from quadjax.trajectories import Trajectory, pad
from quadjax.vehicle import Vehicle
from quadjax.wind import Wind

Array = jax.Array


@pytree_dataclass
class Worlds:
    """Per-world inputs, each leaf with a leading batch axis; ``None`` fields use the model's.

    Attributes
    ----------
    state: initial vehicle states (required).
    vehicle: simulated vehicle parameters (the controller's own model is the backend's business:
        ``NonlinearController(model=IRIS)`` keeps a nominal controller while the vehicle varies).
    gains: :class:`quadjax.Gains` for the first backend (which must have ``gains`` in its state).
    trajectory: :class:`quadjax.Trajectory` for the first backend (which must have been built with a
        tabulated trajectory, any one: it is replaced).
    wind: :class:`quadjax.wind.Wind` processes (their keys make the gusts differ per world).
    sensors: a :class:`quadjax.sensors.SensorSuite` per world (batched parameters; sweep them) and
    sensor_key: each world's sensor-noise PRNG key, ``(B, 2)`` (:func:`with_sensors` sets both).
    """

    state: State
    vehicle: Vehicle | None = None
    gains: Any | None = None
    trajectory: Trajectory | None = None
    wind: Wind | None = None
    sensors: Any | None = None
    sensor_key: Array | None = None

    @property
    def size(self) -> int:
        return int(jnp.shape(self.state.position)[0])


def stack(items: Sequence[Any]) -> Any:
    """Stack a list of identical pytrees (states, vehicles, gains, ...) along a new batch axis."""
    if not items:
        raise ValueError("cannot stack an empty list")
    return jax.tree_util.tree_map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *items)


def stack_trajectories(trajectories: Sequence[Trajectory]) -> Trajectory:
    """Stack trajectories of different lengths: each is padded to the longest (``length`` kept)."""
    if not trajectories:
        raise ValueError("cannot stack an empty list of trajectories")
    rows = max(t.num_rows for t in trajectories)
    return stack([pad(t, rows) for t in trajectories])


def broadcast(tree: Any, size: int) -> Any:
    """Repeat one world's pytree ``size`` times along a new leading axis."""
    return jax.tree_util.tree_map(lambda x: jnp.broadcast_to(jnp.asarray(x), (size,) + jnp.shape(x)), tree)


def with_sensors(worlds: Worlds, suite: Any, key: Array) -> Worlds:
    """``worlds`` carrying ``suite`` (one :class:`quadjax.sensors.SensorSuite` for all, or one
    already batched) and an independent noise key per world, split from ``key``."""
    from quadjax.sensors import SensorSuite

    if not isinstance(suite, SensorSuite):
        raise TypeError(f"suite must be a quadjax.sensors.SensorSuite; got {type(suite).__name__}")
    n = worlds.size
    # every parameter of one world's suite is a scalar except the magnetometer's field (3,) and
    # gradient (3, 3); a batched suite has one more leading axis of n on each
    def single_ndim(path):
        names = [getattr(k, "name", "") for k in path]
        return {"field": 1, "gradient": 2}.get(names[-1], 0) if "magnetometer" in names else 0

    flat = jax.tree_util.tree_flatten_with_path(suite)[0]
    batched = [jnp.ndim(x) == single_ndim(path) + 1 and jnp.shape(x)[0] == n for path, x in flat]
    single = [jnp.ndim(x) == single_ndim(path) for path, x in flat]
    if all(single):
        suite = broadcast(suite, n)
    elif not all(batched):
        raise ValueError(f"with_sensors: the suite is neither one world's nor batched over {n} worlds (some parameters have a leading axis of "
                         f"{n}, others not); give one suite for all worlds, or batch every parameter "
                         "(batch.broadcast(suite, n) then replace the ones that vary)")
    from quadjax.noise import raw_key

    return worlds.replace(sensors=suite, sensor_key=raw_key(jax.random.split(key, n)))


def _customize_controller(cs: Any, world: Worlds) -> Any:
    """The first backend's state with the world's parameters (:func:`quadjax.backends.with_params`)."""
    if world.gains is not None:
        if not backends_mod.has_param(cs, "gains"):
            raise ValueError("Worlds.gains is set but the first backend's state has no 'gains' parameter")
        cs = backends_mod.with_params(cs, gains=world.gains)
    if world.trajectory is not None:
        if backends_mod.get_param(cs, "trajectory") is None:
            raise ValueError(
                "Worlds.trajectory is set but the first backend has no tabulated trajectory to "
                "replace: build it with trajectory=<any Trajectory or CSV>"
            )
        cs = backends_mod.with_params(cs, trajectory=world.trajectory)
    return cs


def init_world(engine: Engine, model: Any, backends: Sequence[Backend], world: Worlds, reference: Any = None):
    """Model and initial :class:`quadjax.SimState` of one world (unbatched ``world``;
    ``reference``: :func:`quadjax.sim.init`'s, shared by every world)."""
    if world.vehicle is not None:
        model = engine.with_vehicle(model, world.vehicle)
    if (world.sensors is None) != (world.sensor_key is None):
        raise ValueError("Worlds.sensors and Worlds.sensor_key go together (batch.with_sensors sets both)")
    s0 = sim.init(engine, model, backends, world.state, wind=world.wind, sensors=world.sensors,
                  key=world.sensor_key, reference=reference)
    ctrl = (_customize_controller(s0.ctrl[0], world),) + tuple(s0.ctrl[1:])
    return model, s0.replace(ctrl=ctrl)


#: From this many worlds per call, ``rollout(fused="auto")`` (the default) flies the rigid engine
#: on components (:mod:`quadjax.fused`); below it the array loop is as fast or faster
#: (``docs/kernels.md``).
FUSED_MIN_WORLDS = 16


#: From this many worlds per device, ``rollout(fused="auto")`` on a GPU flies the fused closed loop
#: as one Pallas kernel (:mod:`quadjax.kernels`: every step of a block of worlds in one launch).
KERNEL_MIN_WORLDS = 4096


def _kernel_rollout(engine: Engine, backends: tuple, num_steps: int, options: dict, mesh: Mesh | None):
    """The batched rollout through :func:`quadjax.kernels.rollout_worlds` (state in registers)."""
    from quadjax import kernels

    tuning = {k: options.pop(k) for k in ("block", "num_warps", "interpret") if k in options}
    options.pop("checkpoint", None)  # the kernel's backward pass is checkpointed per step anyway
    options.pop("unroll", None)
    if options.get("record_states") or options.get("record_statistics") or options.get("record_every", 1) != 1:
        raise ValueError("fused='kernel', but the kernel does not cover this: recording states or statistics "
                         "is not done in the kernel (it keeps no per-step rows)")
    loop = sim.Loop(engine, backends, tuple(options.pop("metrics", None) or ()),
                    bounds=options.pop("bounds", sim.health_mod.Bounds()))

    def many(model, worlds, reference):
        if reference is not None:
            raise ValueError("fused='kernel', but the kernel does not cover this: the loop's own reference "
                             "(reference=) is not sampled in the kernel")
        final, out = kernels.rollout_worlds(loop, engine, model, backends, worlds, init_world, num_steps, mesh,
                                            **tuning)
        return _without_trajectories(final), out

    return many


@functools.lru_cache(maxsize=32)
def _compiled(engine: Engine, backends: tuple, num_steps: int, options: tuple, sharded: bool):
    kwargs = dict(options)
    if kwargs.get("fused") == "kernel":
        kwargs.pop("fused")
        return jax.jit(_kernel_rollout(engine, backends, num_steps, kwargs, _mesh() if sharded else None))

    if kwargs.get("metrics") is not None:
        kwargs["metrics"] = dict(kwargs["metrics"])

    def one(model, world, reference):
        m, s0 = init_world(engine, model, backends, world, reference)
        final, out = sim.rollout(engine, m, backends, s0, num_steps, **kwargs)
        return _without_trajectories(final), out

    return jax.jit(jax.vmap(one, in_axes=(None, 0, None), axis_name=WORLD_AXIS))


def _without_trajectories(final: sim.SimState) -> sim.SimState:
    """The final state without the tabulated trajectories (the backends' and the loop
    reference's: inputs, not results)."""
    return sim._without_loop_tables(final)


def default_chunk(worlds: Worlds, num_steps: int, rows_per_world: int = 0) -> int:
    """Worlds per compiled call: on a GPU as many as half its free memory holds, at an estimated
    64 times one world's inputs plus its recorded rows (the loop's carry, its temporaries and the
    outputs), rounded down to a power of two; on the CPU 16,384 (cache-sized chunks)."""
    del num_steps
    n = worlds.size
    device = jax.devices()[0]
    if device.platform != "gpu":
        return min(n, 16384)
    per_world = sum(np.dtype(jnp.result_type(x)).itemsize * int(np.prod(jnp.shape(x)[1:]))
                    for x in jax.tree_util.tree_leaves(worlds)) * 64 + 4 * rows_per_world
    stats = device.memory_stats() or {}
    free = stats.get("bytes_limit", 16 << 30) - stats.get("bytes_in_use", 0)
    fit = max(1024, int(free // 2 // max(per_world, 1)))
    return min(n, 1 << (fit.bit_length() - 1))


def _kernel_applies(engine: Engine, model: Any, backends: tuple, worlds: Worlds, options: dict) -> bool:
    from quadjax import kernels

    if jax.devices()[0].platform != "gpu":
        return False
    first = jax.tree_util.tree_map(lambda x: jnp.asarray(x)[0], worlds)
    m, s0 = init_world(engine, model, backends, first)
    keep = ("record_states", "record_statistics", "record_every", "metrics")
    return kernels.supports(engine, m, backends, s0, **{k: v for k, v in options.items() if k in keep}) is None


def _mesh() -> Mesh:
    return Mesh(np.asarray(jax.devices()), ("batch",))


def _place(tree: Any, mesh: Mesh) -> Any:
    sharding = NamedSharding(mesh, PartitionSpec("batch"))

    def put(x):
        x = np.asarray(x)
        return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])

    return jax.tree_util.tree_map(put, tree)


def _replicate(tree: Any, mesh: Mesh) -> Any:
    # jax arrays only: MJX keeps some model fields as numpy arrays for trace-time dispatch
    sharding = NamedSharding(mesh, PartitionSpec())
    return jax.tree_util.tree_map(lambda x: jax.device_put(x, sharding) if isinstance(x, jax.Array) else x, tree)


def _to_host(tree: Any) -> Any:
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        return multihost_utils.process_allgather(tree, tiled=True)
    return jax.device_get(tree)


def rollout(
    engine: Engine,
    model: Any,
    backends: Sequence[Backend],
    worlds: Worlds,
    num_steps: int,
    *,
    chunk_size: int | None = None,
    shard: bool = True,
    progress: bool = False,
    host: bool = False,
    reference: Any = None,
    **rollout_kwargs: Any,
) -> tuple[sim.SimState, sim.Rollout]:
    """Fly every world of ``worlds`` for ``num_steps`` steps; results have a leading batch axis.

    ``rollout_kwargs`` go to :func:`quadjax.sim.rollout` (``metrics``, ``record_states``,
    ``record_statistics``, ``record_every``, ``checkpoint``, ``unroll``, ``fused``, ``bounds``).
    ``reference``: the loop's own reference for every world (:func:`quadjax.sim.init`; one table,
    not copied per world), so that any backend's flight gets position errors. Unlike
    :func:`quadjax.sim.rollout`, nothing is recorded per step unless ``record_states`` /
    ``record_statistics`` ask for it: a batch returns every world's ``Rollout.outcome`` and
    ``Rollout.metrics``.
    ``fused="auto"`` (the default here) flies the one loop on components (:mod:`quadjax.fused`)
    wherever the engine steps components (the rigid engine), from :data:`FUSED_MIN_WORLDS` worlds
    per call, and as the Pallas kernel of :mod:`quadjax.kernels` on a GPU from
    :data:`KERNEL_MIN_WORLDS` worlds per device where the kernel applies (nothing recorded). ``fused="kernel"`` asks for the kernel (on a CPU it runs in Pallas' interpreter:
    slow, for tests), with its options ``block``, ``num_warps`` and ``interpret``. The returned
    final state leaves out the backends' tabulated trajectories (inputs, never copied per world
    into results). Returns host (numpy) arrays when ``host``, ``chunk_size`` is given or the batch
    is sharded over several processes, device arrays otherwise.
    """
    backends = tuple(backends)
    n = worlds.size
    if worlds.sensors is not None and not isinstance(model.dt, jax.core.Tracer):
        from quadjax.sensors import check_rates

        check_rates(worlds.sensors, float(np.asarray(model.dt)))  # static rates: one check for all worlds
    fused = rollout_kwargs.pop("fused", "auto")
    rollout_kwargs.setdefault("record_states", False)  # a batch records nothing unless asked
    rollout_kwargs.setdefault("record_statistics", False)
    if n < 1:
        raise ValueError("worlds is empty")
    devices = len(jax.devices()) if shard else 1
    chunk = n if chunk_size is None else int(chunk_size)
    if chunk < 1:
        raise ValueError(f"chunk_size must be positive; got {chunk_size}")
    chunk = min(chunk, n)
    chunk = math.ceil(chunk / devices) * devices  # every device gets the same number of worlds
    if fused not in (True, False, "auto", "kernel"):
        raise ValueError(f"fused must be True, False, 'auto' or 'kernel'; got {fused!r}")
    if reference is not None:
        reference = sim._as_reference(reference, jnp.result_type(model.dt))
    if fused == "auto" and reference is None and chunk // devices >= KERNEL_MIN_WORLDS and _kernel_applies(
            engine, model, backends, worlds, rollout_kwargs):
        fused = "kernel"
    elif fused == "auto" and chunk < FUSED_MIN_WORLDS:
        fused = False  # the generic loop is as fast or faster for small batches
    elif fused != "kernel":
        for k in ("block", "num_warps", "interpret"):
            if k in rollout_kwargs:
                raise ValueError(f"{k}= is an option of fused='kernel' only")
    rollout_kwargs["fused"] = fused
    if rollout_kwargs.get("metrics") is not None:
        rollout_kwargs["metrics"] = tuple(sorted(dict(rollout_kwargs["metrics"]).items()))
    fn = _compiled(engine, backends, int(num_steps), tuple(sorted(rollout_kwargs.items())), devices > 1)
    mesh = _mesh() if devices > 1 else None
    if mesh is not None:
        model = _replicate(model, mesh)
    starts = range(0, n, chunk)
    if progress:
        from tqdm.auto import tqdm

        starts = tqdm(starts, desc="worlds", unit="chunk", total=math.ceil(n / chunk))
    outs = []
    for start in starts:
        idx = np.minimum(np.arange(start, start + chunk), n - 1)  # pad with copies of the last world
        part = jax.tree_util.tree_map(lambda x: jnp.asarray(x)[idx], worlds)
        if mesh is not None:
            part = _place(part, mesh)
        out = fn(model, part, reference)
        keep = min(chunk, n - start)
        out = jax.tree_util.tree_map(lambda x: x[:keep], out)
        to_host = host or chunk_size is not None or jax.process_count() > 1
        outs.append(_to_host(out) if to_host else out)
    if len(outs) == 1:
        return outs[0]
    cat = np.concatenate if (host or chunk_size is not None) else jnp.concatenate
    return jax.tree_util.tree_map(lambda *xs: cat(xs, axis=0), *outs)
