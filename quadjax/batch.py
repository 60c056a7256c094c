"""Batched rollouts: many independent worlds per call, chunked and sharded over devices.

A batch is described by :class:`Worlds`, a pytree whose leaves carry a leading batch axis: the
initial states, and optionally per-world vehicle parameters, controller gains, trajectories
(padded to a common row count, see :func:`stack_trajectories`) and wind processes (each with its
own PRNG key). :func:`rollout` vmaps :func:`quadjax.sim.rollout` over it.

    worlds = Worlds(state=stack([...]), vehicle=stack([...]))
    final, out = batch.rollout(engine, model, backends, worlds, num_steps=2500,
                               chunk_size=4096, record_states=False)
    out.outcome.rms_position_error      # (B,)

* Chunking (``chunk_size``): at most that many worlds are in flight at once (calls of about equal
  size, the last one padded, :func:`quadjax.calls.plan`), each call's results copied to host
  memory, so batches larger than device memory work and give the numbers of one big call (to
  rounding: a call of other shapes is vectorised differently at its edges).
* Sharding (``shard=True``, default): every chunk is split over all devices in
  ``jax.devices()`` along the batch axis (a 1-D ``Mesh`` named ``"batch"``); worlds never talk to
  each other, so XLA partitions the computation without communication. With
  ``jax.distributed.initialize()`` called first, ``jax.devices()`` spans every host and the same
  code shards over all of them; results are gathered to every process (tested with two local
  CPU processes over gloo: ``jax.config.update("jax_cpu_collectives_implementation", "gloo")``
  before ``jax.distributed.initialize``). On one CPU, :func:`quadjax.use_cpu_cores` makes each
  core a device.
* Lanes (``lanes="auto"``, default; :mod:`quadjax.calls`): on a CPU with one JAX device, the
  calls are flown one per core at the same time, each from its own host thread, and each is at
  most :data:`quadjax.calls.CPU_CALL_WORLDS` worlds. XLA runs one call on about one core, so this
  is how one device uses the whole processor without :func:`quadjax.use_cpu_cores`.
"""

from __future__ import annotations

import functools
import os
import threading
import time
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from quadjax import backends as backends_mod
from quadjax import calls, compile_options, sim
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
    faults: a :class:`quadjax.faults.Faults` schedule per world (``batch.stack`` of one per world,
        all of the same kinds; a world that should not fail takes ``inf`` times), e.g. drawn by a
        Monte Carlo sweep's ``failure_*`` fields.
    """

    state: State
    vehicle: Vehicle | None = None
    gains: Any | None = None
    trajectory: Trajectory | None = None
    wind: Wind | None = None
    sensors: Any | None = None
    sensor_key: Array | None = None
    faults: Any | None = None

    @property
    def size(self) -> int:
        return int(jnp.shape(self.state.position)[0])

    def check(self) -> None:
        """Refuse a batch whose fields disagree on the number of worlds (the leading axis), naming
        the field: a single world's value where a batch is expected is the usual slip
        (:func:`broadcast` repeats it)."""
        if jnp.ndim(self.state.position) < 2 or jnp.shape(self.state.position)[-1] != 3:
            raise ValueError(f"Worlds.state.position must be (worlds, 3) (or (worlds, vehicles, 3)); got shape {jnp.shape(self.state.position)} "
                             "(batch.stack([...]) or batch.broadcast(state, n) make a batch)")
        n = self.size
        for path, x in jax.tree_util.tree_flatten_with_path(self)[0]:
            shape = jnp.shape(x)
            if not shape or shape[0] != n:
                name = "Worlds" + jax.tree_util.keystr(path)
                raise ValueError(f"{name} has shape {shape}, but the batch has {n} worlds (Worlds.state): every field "
                                 "needs the leading world axis (batch.broadcast(x, n) repeats one world's value)")


def stack(items: Sequence[Any]) -> Any:
    """Stack a list of identical pytrees (states, vehicles, gains, ...) along a new batch axis.

    Items of different structures are refused naming the first that differs (for fault schedules:
    the kinds it lacks or adds; every item needs the same kinds, with ``inf`` times for never)."""
    if not items:
        raise ValueError("cannot stack an empty list")
    first = jax.tree_util.tree_structure(items[0])
    for i, item in enumerate(items[1:], 1):
        if jax.tree_util.tree_structure(item) != first:
            from quadjax.faults import Faults

            hint = ""
            if isinstance(items[0], Faults) and isinstance(item, Faults):
                hint = (f": item 0 has the {sorted(items[0].kinds)} faults, item {i} the {sorted(item.kinds)}; give "
                        "every schedule the same kinds (inf times for a failure or a stuck rotor that never "
                        "happens, Faults.impulse() for no push)")
            raise ValueError(f"stack: item {i} differs in structure from item 0 ({type(item).__name__}){hint}")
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
                  key=world.sensor_key, reference=reference, faults=world.faults)
    ctrl = (_customize_controller(s0.ctrl[0], world),) + tuple(s0.ctrl[1:])
    return model, s0.replace(ctrl=ctrl)


#: From this many worlds per call, ``rollout(fused="auto")`` (the default) flies the rigid engine
#: on components (:mod:`quadjax.fused`); below it the array loop is as fast or faster
#: (``docs/kernels.md``).
FUSED_MIN_WORLDS = 16


#: The longest flight :func:`rollout` flies (steps are counted in int32).
MAX_STEPS = 2**31 - 2

#: From this many worlds per device, ``rollout(fused="auto")`` on a GPU flies the fused closed loop
#: as one Pallas kernel (:mod:`quadjax.kernels`: every step of a block of worlds in one launch).
KERNEL_MIN_WORLDS = 4096

#: The options of ``rollout(fused="kernel")``: :func:`quadjax.kernels.loop`'s tuning.
KERNEL_OPTIONS = ("block", "num_warps", "interpret", "backward", "checkpoint_every")


def _kernel_rollout(engine: Engine, backends: tuple, num_steps: int, options: dict, mesh: Mesh | None):
    """The batched rollout through :func:`quadjax.kernels.rollout_worlds` (state in registers)."""
    from quadjax import kernels

    tuning = {k: options.pop(k) for k in KERNEL_OPTIONS if k in options}
    options.pop("checkpoint", None)  # the kernel's backward pass is checkpointed per step anyway
    options.pop("unroll", None)
    if options.get("record_states") or options.get("record_statistics") or options.get("record_every", 1) != 1:
        raise ValueError("fused='kernel', but the kernel does not cover this: recording states or statistics "
                         "is not done in the kernel (it keeps no per-step rows)")
    final_state = bool(options.pop("final_state", True))
    loop = sim.Loop(engine, backends, tuple(options.pop("metrics", None) or ()),
                    bounds=options.pop("bounds", sim.health_mod.Bounds()), carry_statistics=final_state)

    def many(model, worlds, reference):
        if reference is not None:
            raise ValueError("fused='kernel', but the kernel does not cover this: the loop's own reference "
                             "(reference=) is not sampled in the kernel")
        final, out = kernels.rollout_worlds(loop, engine, model, backends, worlds, init_world, num_steps, mesh,
                                            **tuning)
        return (_without_trajectories(final) if final_state else None), out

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
        return (None if final is None else _without_trajectories(final)), out

    return jax.jit(jax.vmap(one, in_axes=(None, 0, None), axis_name=WORLD_AXIS),
                   compiler_options=compile_options.loop_options())


@functools.lru_cache(maxsize=32)
def _segmented(engine: Engine, backends: tuple, num_steps: int, steps_per_call: int, options: tuple):
    """The batched rollout as three compiled pieces — start, ``steps_per_call`` steps, finish —
    for :func:`rollout`'s ``steps_per_call``: the loop's carry stays on the device between calls,
    so device memory does not grow with the flight's length; the same steps as one call."""
    kw = dict(options)
    fused = kw.pop("fused", False)
    record_every = int(kw.pop("record_every", 1))
    checkpoint, unroll = kw.pop("checkpoint", False), int(kw.pop("unroll", 1))
    final_state = bool(kw.pop("final_state", True))
    loop = sim.Loop(engine, backends, tuple(kw.pop("metrics", None) or ()), bool(kw.pop("record_states", False)),
                    bool(kw.pop("record_statistics", False)), kw.pop("bounds", sim.health_mod.Bounds()),
                    carry_statistics=final_state)
    if kw:
        raise TypeError(f"unknown rollout option(s) {sorted(kw)}")
    checkpoint = sim._checkpoint_mode(engine, checkpoint)

    def prepared(model, world, reference):
        m, s0 = init_world(engine, model, backends, world, reference)
        components = False
        if fused:
            reason = sim.fusable(engine, m, s0)
            if reason is None:
                components = True
            elif fused is True:
                raise ValueError(f"fused=True, but the fused rollout does not cover this: {reason}")
        carry, lm, tables = loop.start(m, s0, components)
        return m, s0, carry, lm, tables

    def start(model, world, reference):
        return prepared(model, world, reference)[2]

    def segment(model, world, reference, carry):
        _, _, _, lm, tables = prepared(model, world, reference)
        return loop.scan(carry, lm, tables, steps_per_call, record_every, checkpoint, unroll)

    def finish(model, world, reference, carry):
        m, s0, _, _, tables = prepared(model, world, reference)
        final, out = loop.finish(m, s0, carry, tables, num_steps, None)
        return (_without_trajectories(final) if final_state else None), out

    vm = functools.partial(jax.vmap, axis_name=WORLD_AXIS)
    options = compile_options.loop_options()
    return (jax.jit(vm(start, in_axes=(None, 0, None)), compiler_options=options),
            jax.jit(vm(segment, in_axes=(None, 0, None, 0)), compiler_options=options),
            jax.jit(vm(finish, in_axes=(None, 0, None, 0)), compiler_options=options))


def _rows_into(out: sim.Rollout, rows: Any, record_states: bool, record_statistics: bool) -> sim.Rollout:
    """``out`` (from :func:`_segmented`'s finish, which saw no rows) with the segments' rows."""
    rows = dict(rows or {})
    recorded = rows.pop("_recording", None)
    if recorded is None:
        return out.replace(rows=rows)
    stats, states, rotor_ref = recorded
    return out.replace(statistics=stats if record_statistics else out.statistics, states=states,
                       rotor_ref=rotor_ref, rows=rows)


def _host_memory() -> int:
    """Bytes of physical memory of this host (0 if unknown)."""
    try:
        return int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return 0


def _nbytes(tree: Any) -> int:
    return sum(int(np.prod(x.shape)) * np.dtype(x.dtype).itemsize for x in jax.tree_util.tree_leaves(tree))


def _compile(pieces: tuple, args: tuple, chunks: int, segments: int, streamed: bool, bar: Any,
             mesh: Mesh | None = None) -> tuple:
    """The compiled rollout pieces for these arguments, ahead of time: each piece is traced once,
    its results' size is checked against host memory (a rollout whose results, recorded rows
    included, cannot fit is refused with the estimate before anything is compiled or flown), then
    it is compiled, so a progress bar shows compiling as its own phase and the flight apart."""
    if bar is not None:
        bar.set_description("compiling")
    t0 = time.perf_counter()
    if len(pieces) == 1:
        lowered = (pieces[0].lower(*args),)
        total = _nbytes(lowered[0].out_info) * chunks
    else:
        begin, segment, finish = pieces
        lb = begin.lower(*args)
        carry = lb.out_info
        if mesh is not None:  # the carry between segments is split over the batch axis (_by_batch)
            by_batch = NamedSharding(mesh, PartitionSpec("batch"))
            carry = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=by_batch), carry)
        lowered = (lb, segment.lower(*args, carry), finish.lower(*args, carry))
        rows = 0 if streamed else _nbytes(lowered[1].out_info[1]) * segments
        total = (_nbytes(lowered[2].out_info) + rows) * chunks
    memory = _host_memory()
    if memory and total > 0.8 * memory:
        raise ValueError(
            f"this rollout's results would take {total / 2**30:.1f} GiB, more than this host's memory "
            f"({memory / 2**30:.1f} GiB): record less (record_every, fewer recorded fields) or stream the rows to "
            "disk (steps_per_call with rows_sink=quadjax.recording.NpyRecorder(...))")
    out = tuple(x.compile() for x in lowered)
    if bar is not None:
        postfix = f"compiled in {time.perf_counter() - t0:.1f} s; results {total / 2**20:.1f} MiB; {bar.postfix or ''}"
        bar.reset(total=bar.total)  # the rate counts the flight's steps only
        bar.set_description("flying")
        bar.set_postfix_str(postfix.rstrip("; "))
    return out


def _without_trajectories(final: sim.SimState) -> sim.SimState:
    """The final state without the tabulated trajectories (the backends' and the loop
    reference's: inputs, not results)."""
    return sim._without_loop_tables(final)


def default_chunk(worlds: Worlds, num_steps: int, rows_per_world: int = 0) -> int:
    """The most worlds in flight at once (:func:`rollout`'s ``chunk_size``): on a GPU (one compiled
    call) as many as half its free memory holds, at an estimated 64 times one world's inputs plus
    its recorded rows (the loop's carry, its temporaries and the outputs), rounded down to a power
    of two; on the CPU 16,384 (flown as calls of at most :data:`quadjax.calls.CPU_CALL_WORLDS`
    worlds a device, :func:`rollout`'s ``lanes`` at a time)."""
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


def on_gpu() -> bool:
    """Whether JAX's default device is a GPU (where ``fused="auto"`` may pick the kernel)."""
    return jax.devices()[0].platform == "gpu"


def kernel_refusal(engine: Engine, model: Any, backends: tuple, worlds: Worlds, **options: Any) -> str | None:
    """None if the Pallas kernel can fly these worlds (judged on the first), else the reason
    (:func:`quadjax.kernels.supports`; ``options``: the rollout's ``record_*`` and ``metrics``)."""
    from quadjax import kernels

    reason = sim.fusable(engine, model)  # before building a world: an MJX world is not cheap
    if reason is not None:
        return reason
    first = jax.tree_util.tree_map(lambda x: jnp.asarray(x)[0], worlds)
    m, s0 = init_world(engine, model, backends, first)
    keep = ("record_states", "record_statistics", "record_every", "metrics")
    return kernels.supports(engine, m, backends, s0, **{k: v for k, v in options.items() if k in keep})


def _kernel_applies(engine: Engine, model: Any, backends: tuple, worlds: Worlds, options: dict) -> bool:
    return on_gpu() and kernel_refusal(engine, model, backends, worlds, **options) is None


def _mesh() -> Mesh:
    return Mesh(np.asarray(jax.devices()), ("batch",))


def _place(tree: Any, mesh: Mesh) -> Any:
    sharding = NamedSharding(mesh, PartitionSpec("batch"))

    def put(x):
        x = np.asarray(x)
        return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])

    return jax.tree_util.tree_map(put, tree)


def _first(x: Any, keep: int) -> Any:
    """The first ``keep`` worlds of ``x``: ``x`` itself when it has no padding (a slice of a
    device array compiles a program of its own per shape)."""
    return x if np.shape(x)[0] == keep else x[:keep]


def _by_batch(carry: Any, mesh: Mesh | None) -> Any:
    """The loop's carry (device arrays, a leading world axis) split over ``mesh``'s batch axis, as
    the compiled segment expects it: XLA may return a leaf that is the same in every world (a
    constant gain, rotors at rest) replicated instead, which the next call would refuse."""
    if mesh is None:
        return carry
    return jax.device_put(carry, NamedSharding(mesh, PartitionSpec("batch")))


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
    steps_per_call: int | None = None,
    rows_sink: Any = None,
    lanes: int | str = "auto",
    **rollout_kwargs: Any,
) -> tuple[sim.SimState | None, sim.Rollout]:
    """Fly every world of ``worlds`` for ``num_steps`` steps; results have a leading batch axis.

    ``rollout_kwargs`` go to :func:`quadjax.sim.rollout` (``metrics``, ``record_states``,
    ``record_statistics``, ``record_every``, ``checkpoint``, ``unroll``, ``fused``, ``bounds``,
    ``final_state``: ``False`` returns ``(None, Rollout)`` without the final states, whose
    backend statistics the loop then does not carry: faster, what :func:`quadjax.montecarlo.run`
    and tuning use).
    ``reference``: the loop's own reference for every world (:func:`quadjax.sim.init`; one table,
    not copied per world), so that any backend's flight gets position errors. Unlike
    :func:`quadjax.sim.rollout`, nothing is recorded per step unless ``record_states`` /
    ``record_statistics`` ask for it: a batch returns every world's ``Rollout.outcome`` and
    ``Rollout.metrics``.
    ``fused="auto"`` (the default here) flies the one loop on components (:mod:`quadjax.fused`)
    wherever the engine steps components (the rigid engine), from :data:`FUSED_MIN_WORLDS` worlds
    per call, and as the Pallas kernel of :mod:`quadjax.kernels` on a GPU from
    :data:`KERNEL_MIN_WORLDS` worlds per device where the kernel applies (nothing recorded). ``fused="kernel"`` asks for the kernel (on a CPU it runs in Pallas' interpreter:
    slow, for tests), with its options ``block``, ``num_warps``, ``interpret`` and, for its gradient,
    ``backward`` and ``checkpoint_every`` (:func:`quadjax.kernels.loop`). The returned
    final state leaves out the backends' tabulated trajectories (inputs, never copied per world
    into results). Returns host (numpy) arrays when ``host``, ``chunk_size`` is given or the batch
    is sharded over several processes, device arrays otherwise.

    Long flights: ``steps_per_call`` flies each chunk in calls of that many steps (a divisor of
    ``num_steps`` and a multiple of ``record_every``), the loop's carry staying on the device
    between them: device memory does not grow with the flight, the progress bar moves with every
    call, and the results are those of one call. ``rows_sink(first_world, first_row, rows)`` then
    receives each call's recorded rows on the host (numpy, ``(worlds, rows, ...)``) instead of
    keeping them (e.g. :class:`quadjax.recording.NpyRecorder`, which streams them to disk); the
    result's recorded fields are then None. The Pallas kernel flies whole flights only.
    With ``progress``, compiling shows as its own phase before the steps.

    ``chunk_size``: the most worlds in flight at once (None: all of them); the worlds are flown as
    calls of about equal size (:func:`quadjax.calls.plan`: on a CPU at most
    :data:`quadjax.calls.CPU_CALL_WORLDS` worlds a device), the last padded with copies of the last
    world. ``lanes``: how many calls are flown at the same time, each from its own host thread
    (``"auto"``: :func:`quadjax.calls.default_lanes`, one per core on a CPU with one JAX device,
    else 1; only 1 with several processes). ``rows_sink`` is then called from those threads, one
    call at a time, in no particular order of worlds. At the first error no further call starts,
    the other lanes stop at their next segment (nothing more reaches ``rows_sink``), and the error
    is raised once they have.
    """
    backends = tuple(backends)
    if not isinstance(worlds, Worlds):
        raise TypeError(f"worlds must be a quadjax.batch.Worlds; got {type(worlds).__name__}")
    if any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves((worlds, model, reference))):
        raise TypeError("batch.rollout compiles and flies its calls itself, so it cannot run under jax.jit, vmap or "
                        "grad (its worlds, model or reference are traced here); call it outside, or vmap "
                        "quadjax.sim.rollout over the worlds inside your own transformation (batch.init_world "
                        "builds each world's model and state)")
    worlds.check()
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
    if lanes not in ("auto", 1) and jax.process_count() > 1:
        raise ValueError(f"lanes={lanes!r}: with several processes every process gathers each call's results in "
                         "the same order, which lanes would not keep; use lanes=1 (or 'auto')")
    # from here ``chunk`` is the worlds of one compiled call, the same number on every device
    lanes, chunk = calls.plan(n, chunk, lanes, devices)
    if fused not in (True, False, "auto", "kernel"):
        raise ValueError(f"fused must be True, False, 'auto' or 'kernel'; got {fused!r}")
    num_steps = int(num_steps)
    if not 1 <= num_steps <= MAX_STEPS:
        raise ValueError(f"num_steps must be between 1 and {MAX_STEPS:,} (the loop counts steps in int32); got "
                         f"{num_steps:,}")
    record_every = int(rollout_kwargs.get("record_every", 1))
    if steps_per_call is not None:
        steps_per_call = int(steps_per_call)
        if steps_per_call < 1 or num_steps % steps_per_call or steps_per_call % record_every:
            raise ValueError(f"steps_per_call ({steps_per_call}) must divide num_steps ({num_steps}) and be a "
                             f"multiple of record_every ({record_every})")
        if fused == "kernel":
            raise ValueError("steps_per_call flies the loop in several calls; the Pallas kernel (fused='kernel') "
                             "flies whole flights only")
    elif rows_sink is not None:
        raise ValueError("rows_sink receives the rows of each call of steps_per_call steps: give steps_per_call")
    if reference is not None:
        reference = sim._as_reference(reference, jnp.result_type(model.dt))
    if fused == "auto" and reference is None and steps_per_call is None and chunk // devices >= KERNEL_MIN_WORLDS and _kernel_applies(
            engine, model, backends, worlds, rollout_kwargs):
        fused = "kernel"
    elif fused == "auto" and chunk < FUSED_MIN_WORLDS:
        fused = False  # the generic loop is as fast or faster for small batches
    elif fused != "kernel":
        for k in KERNEL_OPTIONS:
            if k in rollout_kwargs:
                raise ValueError(f"{k}= is an option of fused='kernel' only")
    rollout_kwargs["fused"] = fused
    if rollout_kwargs.get("metrics") is not None:
        rollout_kwargs["metrics"] = tuple(sorted(dict(rollout_kwargs["metrics"]).items()))
    options = tuple(sorted(rollout_kwargs.items()))
    mesh = _mesh() if devices > 1 else None
    if mesh is not None:
        model = _replicate(model, mesh)
        if reference is not None:
            reference = _replicate(reference, mesh)
    starts = range(0, n, chunk)
    lanes = min(lanes, len(starts))
    segments = 1 if steps_per_call is None else num_steps // steps_per_call
    bar = None
    if progress:
        from tqdm.auto import tqdm

        postfix = f"{len(starts)} call(s) of {chunk} worlds" + (f", {lanes} at a time" if lanes > 1 else "")
        bar = tqdm(total=len(starts) * num_steps, desc="worlds", unit="step", unit_scale=True, postfix=postfix)
    if steps_per_call is None:
        pieces = (_compiled(engine, backends, num_steps, options, devices > 1),)
    else:
        pieces = _segmented(engine, backends, num_steps, steps_per_call, options)
    to_host = host or chunk_size is not None or jax.process_count() > 1
    lock = threading.Lock()  # the progress bar and rows_sink, one lane at a time

    def part_at(start):
        part = calls.take(worlds, start, chunk)
        return part if mesh is None else _place(part, mesh)

    def advance(steps):
        if bar is not None:
            with lock:
                bar.update(steps)

    stop = threading.Event()  # set by calls.run at the first error: the other lanes stop between segments

    def fly(start):
        part = parts[start] if start in parts else part_at(start)
        keep = min(chunk, n - start)
        if steps_per_call is None:
            out = compiled[0](model, part, reference)
            advance(num_steps)
        else:
            begin, segment, finish = compiled
            carry = _by_batch(begin(model, part, reference), mesh)
            rows = []
            for k in range(segments):
                if stop.is_set():
                    return None  # another lane failed: its error is raised
                carry, seg_rows = segment(model, part, reference, carry)
                carry = _by_batch(carry, mesh)
                if seg_rows is not None:
                    seg_rows = jax.tree_util.tree_map(lambda x: np.asarray(_to_host(_first(x, keep))), seg_rows)
                    if rows_sink is not None:
                        with lock:
                            if stop.is_set():  # another lane failed: nothing more reaches the sink
                                return None
                            try:
                                rows_sink(start, k * (steps_per_call // record_every), seg_rows)
                            except BaseException:
                                stop.set()  # before the lock is released: no lane waiting on it calls again
                                raise
                    else:
                        rows.append(seg_rows)
                advance(steps_per_call)
            final, o = finish(model, part, reference, carry)
            if rows:
                rows = jax.tree_util.tree_map(lambda *xs: np.concatenate(xs, axis=1), *rows)
            o = _rows_into(o, rows or None, bool(rollout_kwargs.get("record_states")),
                           bool(rollout_kwargs.get("record_statistics")))
            out = (final, o)
        if to_host:  # the padding cut on the host: a slice of a device array is a call of its own
            return jax.tree_util.tree_map(lambda x: _first(x, keep), _to_host(out))
        # waited for here: a lane's thread holds its call until the call is done
        return jax.block_until_ready(jax.tree_util.tree_map(lambda x: _first(x, keep), out))

    try:
        # with lanes, every call's worlds are cut here before any flies (on a CPU, views of the
        # host arrays), so that the lanes only fly; one lane cuts each call's as it goes
        parts = {start: part_at(start) for start in (starts if lanes > 1 else starts[:1])}
        # compiling is its own phase, timed apart from the flight
        compiled = _compile(pieces, (model, parts[0], reference), len(starts), segments, rows_sink is not None,
                            bar, mesh)
        if lanes > 1 and not calls.concurrent_safe(*compiled):
            lanes = 1  # a custom kernel (LAPACK) in the flight: one call at a time (calls.concurrent_safe)
        outs = calls.run(fly, starts, lanes, stop)
    finally:
        if bar is not None:
            bar.close()
    if len(outs) == 1:
        return outs[0]
    cat = np.concatenate if (host or chunk_size is not None) else jnp.concatenate
    return jax.tree_util.tree_map(lambda *xs: cat(xs, axis=0), *outs)
