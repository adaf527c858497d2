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


def lazy_cond(pred, true_fn, false_fn, *operands):
    """``lax.cond(pred, true_fn, false_fn, *operands)`` that stays a branch under ``vmap``.

    vmap turns a cond whose ``pred`` is batched into a select: both branches run for every
    element, every step (a stair map relabelled each frame of each building though it rarely
    changes). Here the batched cond runs ``true_fn`` on the whole batch, then selects, only when
    some element takes it; the values are lax.cond's. The branches may close over traced values.
    """
    flat, tree = jax.tree.flatten(operands)
    (tj, shape), (fj, _) = (jax.make_jaxpr(lambda *xs, fn=fn: fn(*jax.tree.unflatten(tree, xs)),
                                           return_shape=True)(*flat) for fn in (true_fn, false_fn))
    run_true = lambda tc, fc, xs: jax.core.eval_jaxpr(tj.jaxpr, tc, *xs)
    run_false = lambda tc, fc, xs: jax.core.eval_jaxpr(fj.jaxpr, fc, *xs)

    @jax.custom_batching.custom_vmap
    def branch(pred, tc, fc, xs):
        return jax.lax.cond(pred, run_true, run_false, tc, fc, xs)

    @branch.def_vmap
    def batched(axis_size, in_batched, pred, tc, fc, xs):
        axes = jax.tree.map(lambda b: 0 if b else None, tuple(in_batched[1:]))
        vt, vf = (jax.vmap(f, in_axes=axes, axis_size=axis_size) for f in (run_true, run_false))
        if not in_batched[0]:
            out = jax.lax.cond(pred, vt, vf, tc, fc, xs)
        else:
            def both(*args):
                return [jax.numpy.where(pred.reshape((-1,) + (1,) * (t.ndim - 1)), t, f)
                        for t, f in zip(vt(*args), vf(*args))]
            out = jax.lax.cond(jax.numpy.any(pred), both, vf, tc, fc, xs)
        return out, [True] * len(out)

    out = branch(jax.numpy.asarray(pred), list(tj.consts), list(fj.consts), flat)
    return jax.tree.unflatten(jax.tree.structure(shape), out)
