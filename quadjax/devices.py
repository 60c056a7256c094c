"""Every CPU core as a JAX device, so that batched rollouts use the whole processor.

XLA's CPU backend gives a process one device. A vmapped closed loop over a few thousand worlds
is a long chain of small elementwise kernels, and one device runs one call of them on about one
core. :func:`quadjax.batch.rollout` uses the other cores in either of two ways: on one device it
flies several calls at once from host threads (its ``lanes``, the default), and with several
devices it splits each call over every device in ``jax.devices()`` (``shard=True``, the default),
so making each core a device is the other way, with no change to the rollout call (the measured
gains are in ``docs/monte_carlo.md`` and the README).

JAX fixes its device count when it creates its backends, at the first computation (not at
``import jax`` or ``import quadjax``). :func:`use_cpu_cores` is therefore an explicit,
process-wide opt-in that a script calls first thing; it never runs on import. It sets JAX's own
``jax_num_cpu_devices`` option (the same as ``XLA_FLAGS=--xla_force_host_platform_device_count=N``).
Plain JAX code keeps running on the first device; only code that shards over ``jax.devices()``
(quadjax's batches) spreads.

Known limitation (jaxlib 0.10; ``docs/gradients.md``): a *gradient* of the MJX engine sharded over several CPU
devices hung at 4,096 worlds (256 worked): every XLA worker thread sat in jaxlib's LAPACK
triangular-solve kernel (MJX's mass-matrix solves), each waiting for batch work queued on the
same exhausted thread pool (``--xla_cpu_multi_thread_eigen=false`` did not help). jaxlib's LAPACK
SVD did the same in *forward* flights over two devices from 1,024 worlds, wherever a controller
modelled each world's own vehicle (``NonlinearController(trajectory=...)`` without ``model=``: a
pseudo-inverse of every world's allocation); those now take :func:`quadjax.linalg.pinv`, which
calls no LAPACK kernel. MJX's forward flights (Cholesky and triangular solves) were not seen to
hang; ``quadjax.tune`` and ``quadjax.gradients`` differentiate on one device and are safe; do not
shard an MJX gradient, or a backend of your own that calls ``jnp.linalg``'s factorisations, over
CPU devices yourself (``shard=False``). Two calls at once on one device can deadlock the same way,
so :func:`quadjax.batch.rollout`'s lanes fly a program with a custom call one call at a time
(:func:`quadjax.calls.concurrent_safe`).
"""

from __future__ import annotations

import os
import re

_FLAG = "--xla_force_host_platform_device_count"


def available_cores() -> int:
    """The CPU cores this process may run on (its affinity mask, else ``os.cpu_count()``)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def _flag_count() -> int | None:
    m = re.search(_FLAG + r"=(\d+)", os.environ.get("XLA_FLAGS", ""))
    return int(m.group(1)) if m else None


def use_cpu_cores(n: int | None = None) -> int:
    """Give JAX ``n`` CPU devices (default: one per available core); returns the count in effect.

    Call it before JAX's first computation. If ``XLA_FLAGS`` already sets
    ``--xla_force_host_platform_device_count``, that setting wins and its count is returned. Called
    again after the backends exist it returns the current count when it equals ``n`` (or ``n`` is
    None), and raises ``RuntimeError`` otherwise (JAX cannot change it any more).
    """
    if n is not None:
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ValueError(f"use_cpu_cores needs a positive whole number of devices, got {n!r}")
    import jax
    from jax._src import xla_bridge

    flagged = _flag_count()
    if flagged is not None:
        return flagged
    want = n if n is not None else available_cores()
    if getattr(xla_bridge, "_backends", {}):  # the count is fixed now
        have = len(jax.devices("cpu"))
        if n is None or have == want:
            return have
        raise RuntimeError(
            f"use_cpu_cores({n}): JAX's backends already exist with {have} CPU device(s), and the count "
            "can only be set before the first JAX computation; call quadjax.use_cpu_cores() first thing "
            f"in the script, or start Python with XLA_FLAGS={_FLAG}={n}"
        )
    jax.config.update("jax_num_cpu_devices", want)
    return want
