"""Frozen dataclasses that are JAX pytrees (the one helper both envs/ and lite_jax/ use).

Fields are pytree leaves (arrays) unless declared with ``static_field()``, which makes them part
of the tree structure (shapes, sizes, names): changing one recompiles.
"""
import dataclasses

import jax


def static_field(**kwargs):
    return dataclasses.field(metadata={"static": True}, **kwargs)


def pytree_dataclass(cls):
    cls = dataclasses.dataclass(frozen=True)(cls)
    fields = dataclasses.fields(cls)
    data = [f.name for f in fields if not f.metadata.get("static")]
    meta = [f.name for f in fields if f.metadata.get("static")]
    return jax.tree_util.register_dataclass(cls, data_fields=data, meta_fields=meta)


def replace(obj, **changes):
    return dataclasses.replace(obj, **changes)
