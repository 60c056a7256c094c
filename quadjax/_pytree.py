"""Frozen dataclasses registered as JAX pytrees.

Every parameter and state object in quadjax is a frozen dataclass whose array fields are pytree
leaves (so they jit, vmap and differentiate) and whose ``static`` fields are part of the tree
structure (hashable Python values such as a rotor count or a mode string).

    @pytree_dataclass
    class Gains:
        kp: jax.Array
        mode: str = static_field(default="exact")
"""

from __future__ import annotations

import dataclasses
from typing import Any, TypeVar

import jax

T = TypeVar("T")

_STATIC = "quadjax_static"


def static_field(**kwargs: Any) -> Any:
    """A dataclass field that is part of the pytree structure, not a leaf."""
    metadata = dict(kwargs.pop("metadata", {}) or {})
    metadata[_STATIC] = True
    return dataclasses.field(metadata=metadata, **kwargs)


def pytree_dataclass(cls: type[T]) -> type[T]:
    """Make ``cls`` a frozen dataclass and register it with JAX as a pytree."""
    cls = dataclasses.dataclass(frozen=True)(cls)
    fields = dataclasses.fields(cls)
    data_fields = [f.name for f in fields if not f.metadata.get(_STATIC, False)]
    meta_fields = [f.name for f in fields if f.metadata.get(_STATIC, False)]
    jax.tree_util.register_dataclass(cls, data_fields=data_fields, meta_fields=meta_fields)

    def replace(self: T, **changes: Any) -> T:
        """Return a copy with ``changes`` applied (dataclasses.replace)."""
        return dataclasses.replace(self, **changes)

    cls.replace = replace  # type: ignore[attr-defined]
    return cls


def astype(tree: T, dtype: Any) -> T:
    """Cast every floating-point leaf of ``tree`` to ``dtype`` (e.g. ``jnp.float64``).

    Presets such as :data:`quadjax.IRIS` are built in the default precision when quadjax is
    imported; after ``jax.config.update("jax_enable_x64", True)`` use
    ``astype(IRIS, jnp.float64)`` to get a float64 copy.
    """
    import jax.numpy as jnp

    def cast(x: Any) -> Any:
        x = jnp.asarray(x)
        return x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x

    return jax.tree_util.tree_map(cast, tree)
