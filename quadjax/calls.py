"""A batch's compiled calls: how many worlds each flies, their worlds, and lanes that fly several
at once.

Worlds never talk to each other, so a batch can be flown as any number of compiled calls over
slices of it. XLA's CPU backend runs one call on about one core, while two calls made from two
host threads run at the same time on the same CPU device. So on a CPU with one JAX device a batch
is flown in *lanes*: calls of equal size, one host thread each, as many at once as the process
has cores (:func:`default_lanes`).

* :func:`plan` sizes the calls: about equal, a multiple of the lanes, at most ``chunk`` worlds in
  flight at once and, on a CPU, at most :data:`CPU_CALL_WORLDS` worlds a device (cache-sized) in
  whole vectors (:data:`CPU_VECTOR_WORLDS`);
* :func:`take` cuts one call's worlds out of a batch (the last call padded with copies of the
  last world);
* :func:`run` makes the calls, ``lanes`` at a time, and returns their results in order;
* :func:`concurrent_safe` tells whether a compiled program may run in several lanes at once (not
  one that calls a custom kernel such as LAPACK's).

A call of other worlds is a program of other shapes, vectorised differently at its edges, so the
values of a world flown in another split agree to rounding (an ulp or so), not to the bit.
:func:`quadjax.batch.rollout` (and so :func:`quadjax.montecarlo.run`) and :func:`quadjax.tune.tune`
fly their worlds through these.
"""

from __future__ import annotations

import math
import threading
import weakref
from concurrent.futures import FIRST_EXCEPTION, ThreadPoolExecutor, wait
from typing import Any, Callable, Iterable

import jax
import jax.numpy as jnp
import numpy as np

from quadjax.devices import available_cores

#: ``lanes="auto"`` gives each lane at least this many worlds: below it a batch is flown as one
#: call (a second lane's thread and padding cost more than its core gains).
LANE_MIN_WORLDS = 128

#: On a CPU a compiled call flies at most this many worlds (a chunk is split into as many calls,
#: a multiple of the lanes): a call's working set, a few hundred arrays of one value per world,
#: then stays in a core's caches (larger calls are slower per world; docs/monte_carlo.md).
CPU_CALL_WORLDS = 2048

#: On a CPU each device's share of a call of at least ``8 * CPU_VECTOR_WORLDS`` worlds is padded to
#: a multiple of this many (copies of its last world; at most an eighth more): whole 512-bit
#: vectors of float32, and when XLA splits a kernel over two threads (lanes or devices run at
#: the same time) each half is whole cache lines (unpadded shares ran several times slower:
#: docs/monte_carlo.md, "Measured in session 15").
CPU_VECTOR_WORLDS = 32


def check_lanes(lanes: Any) -> None:
    """Refuse a ``lanes`` that is neither ``"auto"`` nor a positive whole number."""
    if isinstance(lanes, str) and lanes == "auto":
        return
    if isinstance(lanes, bool) or not isinstance(lanes, (int, np.integer)) or lanes < 1:
        raise ValueError(f"lanes must be 'auto' or a positive whole number of calls flown at once; got {lanes!r}")


def default_lanes(worlds: int, devices: int = 1) -> int:
    """``lanes="auto"``: calls flown at once. On a CPU with one JAX device, one per core this
    process may run on (:func:`quadjax.devices.available_cores`), each of at least
    :data:`LANE_MIN_WORLDS` of the ``worlds``; otherwise 1 (several devices are sharded over
    instead, and a GPU runs one call on the whole device)."""
    if devices > 1 or jax.devices()[0].platform != "cpu":
        return 1
    return max(1, min(available_cores(), int(worlds) // LANE_MIN_WORLDS))


def plan(n: int, chunk: int, lanes: Any = "auto", devices: int = 1) -> tuple[int, int]:
    """``(lanes, worlds per call)`` for ``n`` worlds, at most ``chunk`` of them in flight at once,
    each call split over ``devices``.

    The worlds are flown as calls of about equal size (the last padded) for ``lanes`` at a time
    (``"auto"``: :func:`default_lanes`; at most ``chunk``): each call about ``chunk / lanes``
    worlds at most (rounded up), on a CPU also at most :data:`CPU_CALL_WORLDS` worlds a device,
    and on a CPU a device's share of 256 worlds or more padded to a multiple of
    :data:`CPU_VECTOR_WORLDS` (up to an eighth more), so that ``lanes`` calls in flight hold about
    ``chunk`` worlds. A call's worlds are a multiple of ``devices``; no call is all padding.
    """
    check_lanes(lanes)
    if int(n) < 1 or int(chunk) < 1:
        raise ValueError(f"calls.plan needs at least one world and a positive chunk; got n={n}, chunk={chunk}")
    n, chunk = int(n), min(int(chunk), int(n))
    lanes = default_lanes(chunk, devices) if isinstance(lanes, str) else min(int(lanes), chunk)
    cpu = jax.devices()[0].platform == "cpu"
    most = math.ceil(chunk / lanes)  # worlds a call
    if cpu:
        most = min(most, CPU_CALL_WORLDS * devices)
    calls = lanes * math.ceil(n / (lanes * most))
    share = math.ceil(n / (calls * devices))  # worlds a device
    if cpu and share >= 8 * CPU_VECTOR_WORLDS:
        share = math.ceil(share / CPU_VECTOR_WORLDS) * CPU_VECTOR_WORLDS
    return lanes, share * devices


def _take_leaf(x: Any, idx: slice | np.ndarray) -> Any:
    """``x[idx]`` along the world axis: on the host for a numpy or CPU array (numpy indexing
    takes microseconds, an eager gather or slice about a millisecond a leaf), on its device
    otherwise."""
    if isinstance(x, np.ndarray):
        return x[idx]
    if (isinstance(x, jax.Array) and not jax.dtypes.issubdtype(x.dtype, jax.dtypes.extended)
            and all(d.platform == "cpu" for d in x.devices())):
        return np.asarray(x)[idx]
    return jnp.asarray(x)[idx]


def take(tree: Any, start: int, size: int) -> Any:
    """Worlds ``start`` to ``start + size`` of every leaf of ``tree`` (a leading world axis);
    past its last world, copies of the last (a padded call). ``tree`` itself when that is all
    of it."""
    n = int(np.shape(jax.tree_util.tree_leaves(tree)[0])[0])
    if start == 0 and size == n:
        return tree
    idx = slice(start, start + size) if start + size <= n else np.minimum(np.arange(start, start + size), n - 1)
    return jax.tree_util.tree_map(lambda x: _take_leaf(x, idx), tree)


def concurrent_safe(*compiled: Any) -> bool:
    """Whether these compiled programs (``jax.stages.Compiled``) may run in several lanes at once:
    none of them calls a custom kernel. jaxlib's CPU LAPACK kernels (MJX's solves, or a user
    backend's ``jnp.linalg`` factorisations) split their batch over the same thread pool
    the calls run on, and two of them at once can deadlock there, each waiting for work queued
    behind the other. Read from the optimised HLO once per executable."""
    for c in compiled:
        key = getattr(c, "_executable", None)
        known = _SAFE.get(key) if key is not None else None
        if known is None:
            text = c.as_text() or ""
            known = "custom-call(" not in text and "custom_call_target" not in text
            if key is not None:
                _SAFE[key] = known
        if not known:
            return False
    return True


#: :func:`concurrent_safe`'s answers, by executable (weakly: gone with the executable).
_SAFE: "weakref.WeakKeyDictionary[Any, bool]" = weakref.WeakKeyDictionary()


def run(fn: Callable[[Any], Any], items: Iterable[Any], lanes: int, stop: threading.Event | None = None) -> list:
    """``[fn(item) for item in items]``, ``lanes`` calls at a time, one host thread each
    (``lanes == 1``: in this thread). ``fn`` should wait for its results (e.g. copy them to the
    host or ``jax.block_until_ready``), so that a lane holds its call until it is done.

    The first error (or an interrupt) sets ``stop`` (an event of the caller's, which ``fn`` may
    check between the steps of a long item; one is made if none is given) and starts no further
    item; it is raised once the running items have returned, so nothing of this run is still
    working when it raises.
    """
    items = list(items)
    stop = threading.Event() if stop is None else stop

    def one(item):
        if stop.is_set():
            raise _Stopped
        try:
            return fn(item)
        except BaseException:
            stop.set()  # at once, from this lane: the pool may hand it the next item before run wakes
            raise

    if lanes <= 1 or len(items) <= 1:
        return [fn(item) for item in items]
    if stop.is_set():
        raise RuntimeError("calls.run: its stop event was set before any item ran")
    pool = ThreadPoolExecutor(min(lanes, len(items)), thread_name_prefix="quadjax-lane")
    futures = [pool.submit(one, item) for item in items]
    try:
        wait(futures, return_when=FIRST_EXCEPTION)
        # a failed item's error (of those failed, the first in item order); the items that did
        # not start because of it raised _Stopped
        for f in futures:
            if f.done() and f.exception() is not None and not isinstance(f.exception(), _Stopped):
                raise f.exception()
        return [f.result() for f in futures]
    except BaseException:
        stop.set()
        raise
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


class _Stopped(Exception):
    """An item not started because an earlier one failed (:func:`run`)."""
