"""Export a trained policy for deployment: a bundle (lite_jax.bundle) and an ONNX graph.

  python -m lite_jax.export RUN_DIR_OR_policy.npz OUT_DIR [--no-onnx]
  python -m lite_jax.export BUNDLE_DIR          # (re)write a bundle's policy.onnx from its weights

The ONNX graph (opset 18) is converted from the policy's jaxpr primitive by primitive (jax2onnx
pulls in flax), so any policy of lite_jax.policies.POLICIES converts; a primitive without a rule
is an error naming it. Inputs: maps uint8 [B, 8, L, L], orientation int32 [B]; outputs: mean
[B, 2] (lite2d_mixture: logits [B, P^2]), log_std [B, 2], value [B]; B is dynamic; the weights
are initializers named by their tree paths, as in weights.safetensors.

A bundle's policy.onnx holds the graph only: its weight initializers are ONNX external data
(data_location EXTERNAL, location "weights.safetensors", offset and length of the tensor's bytes in
that file), so it reads its weights from the bundle's weights.safetensors beside it and is not a
second copy of them (small constants stay inline). Keep the two files together: load it by path,
onnxruntime.InferenceSession("BUNDLE/policy.onnx") (from bytes, onnxruntime cannot find the
weights). onnx and onnxruntime are optional (pip install -e ".[export]"); with onnxruntime the
file is checked against JAX as written, loaded by its path.
"""
import argparse
import json
import os
import string
import sys

import jax
import jax.numpy as jnp
import numpy as np
from jax.extend.core import ClosedJaxpr, Jaxpr, Literal

from envs.world import ORIENTATION_BINS
from lite_jax import checkpoint, nn
from lite_jax.bundle import BUNDLE_JSON, ONNX, WEIGHTS, save_bundle
from lite_jax.policies import N_CHANNELS, goal_distribution, make_policy

OPSET = 18
TOLERANCE = 1e-4     # max abs difference ONNX vs JAX on random observations
INPUTS = ("maps", "orientation")


def outputs(policy):
    """The graph's output names: the goal distribution's head, log_std, value."""
    return (goal_distribution(policy).HEAD, "log_std", "value")

CALLS = {"jit", "pjit", "closed_call", "core_call", "custom_jvp_call", "custom_vjp_call",
         "checkpoint", "remat"}     # primitives that call an inner jaxpr: inlined


def _affine(d):
    """A dimension as (a, c): d = a * B + c, B the symbolic batch size."""
    if isinstance(d, (int, np.integer)):
        return 0, int(d)
    c = d._evaluate({"B": 0})
    a = d._evaluate({"B": 1}) - c
    if d._evaluate({"B": 2}) != 2 * a + c:
        raise NotImplementedError(f"dimension {d} is not affine in the batch size")
    return a, c


class _Graph:
    """ONNX nodes and initializers built from a jaxpr."""

    def __init__(self, onnx):
        self.onnx, self.nodes, self.inits, self.n = onnx, [], [], 0
        self._batch = None

    def fresh(self):
        self.n += 1
        return f"v{self.n}"

    def node(self, op, inputs, outputs=1, **attrs):
        names = [self.fresh() for _ in range(outputs)]
        self.nodes.append(self.onnx.helper.make_node(op, list(inputs), names, **attrs))
        return names[0] if outputs == 1 else names

    def const(self, value, name=None):
        name = name or self.fresh()
        self.inits.append(self.onnx.numpy_helper.from_array(np.asarray(value), name))
        return name

    def ints(self, values):
        return self.const(np.asarray(values, np.int64).reshape(-1))

    def shape(self, dims):
        """An int64 [len(dims)] tensor of the dims; symbolic ones evaluated at run time."""
        forms = [_affine(d) for d in dims]
        if all(a == 0 for a, _ in forms):
            return self.ints([c for _, c in forms])
        if self._batch is None:
            self._batch = self.node("Shape", [INPUTS[0]], start=0, end=1)
        parts = []
        for a, c in forms:
            x = self.ints([c]) if a == 0 else self._batch
            if a not in (0, 1):
                x = self.node("Mul", [x, self.ints([a])])
            if a and c:
                x = self.node("Add", [x, self.ints([c])])
            parts.append(x)
        return self.node("Concat", parts, axis=0)

    def cast(self, x, src, dst):
        if np.dtype(src) == np.dtype(dst):
            return x
        return self.node("Cast", [x], to=self.onnx.helper.np_dtype_to_tensor_dtype(np.dtype(dst)))

    def run(self, jaxpr, consts, args):
        """Emit the nodes of ``jaxpr`` on ONNX values ``args``; returns the output values."""
        env = dict(zip(jaxpr.constvars, [self.const(c) for c in consts]))
        env.update(zip(jaxpr.invars, args))

        def read(v):
            return self.const(np.asarray(v.val, v.aval.dtype)) if isinstance(v, Literal) else env[v]
        for e in jaxpr.eqns:
            ins = [read(v) for v in e.invars]
            name = e.primitive.name
            if name in CALLS:
                inner = next(p for k, p in e.params.items()
                             if k in ("jaxpr", "call_jaxpr", "fun_jaxpr"))
                if isinstance(inner, ClosedJaxpr):
                    outs = self.run(inner.jaxpr, inner.consts, ins)
                else:
                    assert isinstance(inner, Jaxpr)
                    outs = self.run(inner, (), ins)
            elif name in RULES:
                outs = RULES[name](self, e, *ins)
                outs = outs if e.primitive.multiple_results else [outs]
            else:
                raise NotImplementedError(f"ONNX export: no rule for the JAX primitive {name!r}; "
                                          "add one to lite_jax.export.RULES, or export --no-onnx")
            env.update(zip(e.outvars, outs))
        return [read(v) for v in jaxpr.outvars]


def _unsupported(e, why):
    return NotImplementedError(f"ONNX export: {e.primitive.name} {why}")


# --- rules: (graph, eqn, *input values) -> output value(s) -------------------------------------
def _elementwise(op):
    return lambda g, e, *xs: g.node(op, xs)


def _with_one(f):  # f(g, x, one): unary ops built with the constant 1 of x's dtype
    return lambda g, e, x: f(g, x, g.const(np.ones((), e.invars[0].aval.dtype)))


def _reduce(op):
    def rule(g, e, x):
        axes = [int(a) for a in e.params["axes"]]
        return g.node(op, [x, g.ints(axes)], keepdims=0) if axes else x
    return rule


def _arg(op):
    def rule(g, e, x):
        i = g.node(op, [x], axis=int(e.params["axes"][0]), keepdims=0)
        return g.cast(i, np.int64, e.params["index_dtype"])
    return rule


def _broadcast_in_dim(g, e, x):
    shape, bdims = e.params["shape"], [int(d) for d in e.params["broadcast_dimensions"]]
    in_shape = e.invars[0].aval.shape
    new = [i for i in range(len(shape)) if i not in bdims]
    y = g.node("Unsqueeze", [x, g.ints(new)]) if new else x
    target = [1 if i in bdims and _affine(in_shape[bdims.index(i)]) == _affine(d) else d
              for i, d in enumerate(shape)]
    return g.node("Expand", [y, g.shape(target)]) if any(_affine(d) != (0, 1) for d in target) else y


def _reshape(g, e, x):
    if e.params.get("dimensions") is not None:
        raise _unsupported(e, "with dimensions")
    return g.node("Reshape", [x, g.shape(e.params["new_sizes"])])


def _slice(g, e, x):
    p, n = e.params, len(e.params["start_indices"])
    steps = p["strides"] or (1,) * n
    return g.node("Slice", [x, g.shape(p["start_indices"]), g.shape(p["limit_indices"]),
                            g.ints(range(n)), g.ints(steps)])


def _select_n(g, e, pred, *cases):
    if e.invars[0].aval.dtype == np.bool_:
        return g.node("Where", [pred, cases[1], cases[0]])
    out = cases[0]
    for k, c in enumerate(cases[1:], 1):
        k = g.const(np.asarray(k, e.invars[0].aval.dtype))
        out = g.node("Where", [g.node("Equal", [pred, k]), c, out])
    return out


def _iota(g, e):
    p = e.params
    shape = [_affine(d) for d in p["shape"]]
    if any(a for a, _ in shape):
        raise _unsupported(e, "of a batch-dependent size")
    shape = [c for _, c in shape]
    dim = int(p["dimension"])
    ramp = np.arange(shape[dim], dtype=p["dtype"])
    ramp = ramp.reshape([-1 if i == dim else 1 for i in range(len(shape))])
    return g.const(np.broadcast_to(ramp, shape).copy())


def _dot_general(g, e, x, y):
    (lc, rc), (lb, rb) = e.params["dimension_numbers"]
    xa, ya = e.invars[0].aval, e.invars[1].aval
    if not lb and ya.ndim == 2 and tuple(rc) == (0,) and tuple(lc) == (xa.ndim - 1,):
        z = g.node("MatMul", [x, y])
    else:
        letters = iter(string.ascii_letters)
        xl, yl = [None] * xa.ndim, [None] * ya.ndim
        for i, j in list(zip(lb, rb)) + list(zip(lc, rc)):
            xl[i] = yl[j] = next(letters)
        xl = [c or next(letters) for c in xl]
        yl = [c or next(letters) for c in yl]
        out = ([xl[i] for i in lb] + [c for i, c in enumerate(xl) if i not in lb and i not in lc]
               + [c for j, c in enumerate(yl) if j not in rb and j not in rc])
        z = g.node("Einsum", [x, y], equation=f"{''.join(xl)},{''.join(yl)}->{''.join(out)}")
    return g.cast(z, xa.dtype, e.outvars[0].aval.dtype)


def _conv(g, e, x, w):
    p = e.params
    dn = p["dimension_numbers"]
    if any(d != 1 for d in p["lhs_dilation"]) or p["batch_group_count"] != 1:
        raise _unsupported(e, "with lhs_dilation or batch_group_count (transposed convolution)")
    if any(lo < 0 or hi < 0 for lo, hi in p["padding"]):
        raise _unsupported(e, "with negative padding")
    x = g.node("Transpose", [x], perm=list(dn.lhs_spec))        # -> N C spatial
    w = g.node("Transpose", [w], perm=list(dn.rhs_spec))        # -> O I spatial
    y = g.node("Conv", [x, w], strides=list(p["window_strides"]), dilations=list(p["rhs_dilation"]),
               pads=[lo for lo, _ in p["padding"]] + [hi for _, hi in p["padding"]],
               group=p["feature_group_count"])
    y = g.node("Transpose", [y], perm=[int(i) for i in np.argsort(dn.out_spec)])
    return g.cast(y, e.invars[0].aval.dtype, e.outvars[0].aval.dtype)


def _max_pool(g, e, x):
    """reduce_window_max -> MaxPool on the windowed axes, the others folded into N."""
    p = e.params
    if any(d != 1 for d in p["base_dilation"]):
        raise _unsupported(e, "with base_dilation")
    win, stride, pad, dil = (p["window_dimensions"], p["window_strides"], p["padding"],
                             p["window_dilation"])
    in_shape, out_shape = e.invars[0].aval.shape, e.outvars[0].aval.shape
    sp = [i for i in range(len(win)) if win[i] != 1 or stride[i] != 1 or tuple(pad[i]) != (0, 0)]
    rest = [i for i in range(len(win)) if i not in sp]
    if any(_affine(in_shape[i])[0] for i in sp):
        raise _unsupported(e, "over the batch axis")
    perm = rest + sp
    y = g.node("Transpose", [x], perm=perm)
    y = g.node("Reshape", [y, g.ints([-1, 1] + [int(in_shape[i]) for i in sp])])
    y = g.node("MaxPool", [y], kernel_shape=[int(win[i]) for i in sp],
               strides=[int(stride[i]) for i in sp], dilations=[int(dil[i]) for i in sp],
               pads=[int(pad[i][0]) for i in sp] + [int(pad[i][1]) for i in sp])
    y = g.node("Reshape", [y, g.shape([out_shape[i] for i in perm])])
    return g.node("Transpose", [y], perm=[int(i) for i in np.argsort(perm)])


def _gather(g, e, operand, indices):
    """Embedding-style gathers: each indexed axis takes one index (slice size 1) or all of it."""
    p, dn = e.params, e.params["dimension_numbers"]
    shape, slices = e.invars[0].aval.shape, p["slice_sizes"]
    if dn.operand_batching_dims or p["mode"].name not in ("CLIP", "PROMISE_IN_BOUNDS"):
        raise _unsupported(e, f"with batching dims or mode {p['mode']}")
    keep = []          # (component of the index vector, operand axis) that select
    for k, ax in enumerate(dn.start_index_map):
        if slices[ax] == 1:
            keep.append((k, ax))
        elif slices[ax] != shape[ax]:   # a full slice starts at 0 whatever the (clipped) index
            raise _unsupported(e, f"slicing {slices[ax]} of {shape[ax]} on an indexed axis")
    if not keep or any(slices[i] != shape[i] for i in range(len(shape))
                       if i not in dn.start_index_map):
        raise _unsupported(e, "without an index or with a partial slice")
    axes = [ax for _, ax in keep]
    others = [i for i in range(len(shape)) if i not in axes]
    data = g.node("Transpose", [operand], perm=axes + others)
    idx = g.node("Gather", [g.cast(indices, e.invars[1].aval.dtype, np.int64),
                            g.ints([k for k, _ in keep])], axis=-1)
    idx = g.node("Min", [g.node("Max", [idx, g.ints([0])]), g.ints([shape[a] - 1 for a in axes])])
    y = g.node("GatherND", [data, idx])                   # [batch..., others...]
    out = e.outvars[0].aval.shape
    n_batch = len(out) - len(dn.offset_dims)
    batch = [out[i] for i in range(len(out)) if i not in dn.offset_dims]
    y = g.node("Reshape", [y, g.shape(batch + [out[i] for i in dn.offset_dims])])
    src = iter(range(n_batch))
    perm = [n_batch + list(dn.offset_dims).index(i) if i in dn.offset_dims else next(src)
            for i in range(len(out))]
    return g.node("Transpose", [y], perm=perm)


def _pad(g, e, x, value):
    cfg = e.params["padding_config"]
    if any(lo < 0 or hi < 0 or mid for lo, hi, mid in cfg):
        raise _unsupported(e, "with negative or interior padding")
    return g.node("Pad", [x, g.ints([lo for lo, _, _ in cfg] + [hi for _, hi, _ in cfg]), value])


RULES = {
    **{k: _elementwise(v) for k, v in {
        "add": "Add", "sub": "Sub", "mul": "Mul", "div": "Div", "max": "Max", "min": "Min",
        "pow": "Pow", "lt": "Less", "gt": "Greater", "le": "LessOrEqual", "ge": "GreaterOrEqual",
        "eq": "Equal", "and": "And", "or": "Or", "exp": "Exp", "log": "Log", "tanh": "Tanh",
        "logistic": "Sigmoid", "sqrt": "Sqrt", "neg": "Neg", "abs": "Abs", "sign": "Sign",
        "floor": "Floor", "ceil": "Ceil", "erf": "Erf", "not": "Not"}.items()},
    "ne": lambda g, e, x, y: g.node("Not", [g.node("Equal", [x, y])]),
    "rsqrt": lambda g, e, x: g.node("Reciprocal", [g.node("Sqrt", [x])]),
    "log1p": _with_one(lambda g, x, one: g.node("Log", [g.node("Add", [x, one])])),
    "expm1": _with_one(lambda g, x, one: g.node("Sub", [g.node("Exp", [x]), one])),
    "erfc": _with_one(lambda g, x, one: g.node("Sub", [one, g.node("Erf", [x])])),
    "square": lambda g, e, x: g.node("Mul", [x, x]),
    "integer_pow": lambda g, e, x: (g.node("Mul", [x, x]) if e.params["y"] == 2 else g.node(
        "Pow", [x, g.const(np.asarray(e.params["y"], e.invars[0].aval.dtype))])),
    "clamp": lambda g, e, lo, x, hi: g.node("Min", [g.node("Max", [x, lo]), hi]),
    "copy": lambda g, e, x: x, "copy_p": lambda g, e, x: x, "stop_gradient": lambda g, e, x: x,
    "convert_element_type": lambda g, e, x: g.cast(x, e.invars[0].aval.dtype, e.params["new_dtype"]),
    "select_n": _select_n,
    "reduce_sum": _reduce("ReduceSum"), "reduce_max": _reduce("ReduceMax"),
    "reduce_min": _reduce("ReduceMin"), "reduce_prod": _reduce("ReduceProd"),
    "argmax": _arg("ArgMax"), "argmin": _arg("ArgMin"),
    "broadcast_in_dim": _broadcast_in_dim,
    "reshape": _reshape,
    "transpose": lambda g, e, x: g.node("Transpose", [x],
                                        perm=[int(i) for i in e.params["permutation"]]),
    "squeeze": lambda g, e, x: g.node("Squeeze", [x, g.ints(e.params["dimensions"])]),
    "expand_dims": lambda g, e, x: g.node("Unsqueeze", [x, g.ints(e.params["dimensions"])]),
    "concatenate": lambda g, e, *xs: g.node("Concat", xs, axis=int(e.params["dimension"])),
    "stack": lambda g, e, *xs: g.node("Concat", [g.node("Unsqueeze", [x, g.ints([e.params["axis"]])])
                                                 for x in xs], axis=int(e.params["axis"])),
    "split": lambda g, e, x: g.node("Split", [x, g.ints(e.params["sizes"])], len(e.params["sizes"]),
                                    axis=int(e.params["axis"])),
    "slice": _slice,
    "pad": _pad,
    "iota": _iota,
    "dot_general": _dot_general,
    "conv_general_dilated": _conv,
    "reduce_window_max": _max_pool,
    "gather": _gather,
}


def primitives(policy, L):
    """Names of the primitives in the policy's batched jaxpr, calls inlined."""
    def walk(jaxpr, acc):
        for e in jaxpr.eqns:
            if e.primitive.name not in CALLS:
                acc.add(e.primitive.name)
            for p in e.params.values():
                if isinstance(p, (ClosedJaxpr, Jaxpr)):
                    walk(getattr(p, "jaxpr", p), acc)
        return acc
    return walk(_jaxpr(policy, L).jaxpr, set())


def _jaxpr(policy, L):
    B, = jax.export.symbolic_shape("B")
    was, nn.CONV_AS_MATMUL = nn.CONV_AS_MATMUL, False   # ONNX's Conv, not its CPU im2col
    try:
        return jax.make_jaxpr(lambda p, maps, orientation: jax.vmap(p)(maps, orientation))(
            policy, jax.ShapeDtypeStruct((B, N_CHANNELS, L, L), jnp.uint8),
            jax.ShapeDtypeStruct((B,), jnp.int32))
    finally:
        nn.CONV_AS_MATMUL = was


def to_onnx(policy, L, name="policy"):
    """The policy as an onnx.ModelProto (see the module docstring for its inputs and outputs)."""
    import onnx
    closed = _jaxpr(policy, L)
    g = _Graph(onnx)
    weights = [g.const(np.asarray(v), jax.tree_util.keystr(path))
               for path, v in jax.tree_util.tree_flatten_with_path(policy)[0]]
    outs = g.run(closed.jaxpr, closed.consts, weights + list(INPUTS))
    for value, out in zip(outs, outputs(policy)):
        g.nodes.append(onnx.helper.make_node("Identity", [value], [out]))

    def info(n, aval):
        dims = [int(d) if _affine(d)[0] == 0 else str(d) for d in aval.shape]
        return onnx.helper.make_tensor_value_info(
            n, onnx.helper.np_dtype_to_tensor_dtype(np.dtype(aval.dtype)), dims)
    graph = onnx.helper.make_graph(
        g.nodes, name, [info(n, v.aval) for n, v in zip(INPUTS, closed.jaxpr.invars[-2:])],
        [info(n, v.aval) for n, v in zip(outputs(policy), closed.jaxpr.outvars)], g.inits)
    model = onnx.helper.make_model(graph, opset_imports=[onnx.helper.make_opsetid("", OPSET)],
                                   ir_version=8, producer_name="lite-jax",
                                   doc_string=f"{name} at L={L}: see bundle.json")
    onnx.checker.check_model(model)
    return model


def external_weights(model, weights_path, location=WEIGHTS):
    """Point every initializer of ``model`` (an onnx.ModelProto, changed in place) whose dtype, shape
    and bytes equal a tensor of the safetensors file ``weights_path`` at that tensor's bytes there:
    ONNX external data at ``location`` (relative to the .onnx file's directory), offset and length
    in bytes from the start of the file. The other initializers stay inline. Returns how many
    initializers were pointed and how many bytes they hold."""
    import onnx
    from lite_jax.bundle import _DTYPES
    with open(weights_path, "rb") as f:
        raw = f.read()
    n = int.from_bytes(raw[:8], "little")
    header = json.loads(raw[8:8 + n])
    header.pop("__metadata__", None)
    spans = {}     # (dtype, shape, bytes) -> (offset in the file, length)
    for e in header.values():
        begin, end = e["data_offsets"]
        dtype = np.dtype(_DTYPES[e["dtype"]])
        spans.setdefault((dtype, tuple(e["shape"]), raw[8 + n + begin:8 + n + end]),
                         (8 + n + begin, end - begin))
    count = size = 0
    for t in model.graph.initializer:
        a = onnx.numpy_helper.to_array(t)
        key = (a.dtype, a.shape, np.ascontiguousarray(a, a.dtype.newbyteorder("<")).tobytes())
        if key not in spans or not a.nbytes:
            continue
        offset, length = spans[key]
        for field in ("raw_data", "float_data", "int32_data", "int64_data", "double_data", "uint64_data"):
            t.ClearField(field)
        t.data_location = onnx.TensorProto.EXTERNAL
        del t.external_data[:]
        for k, v in (("location", location), ("offset", offset), ("length", length)):
            entry = t.external_data.add()
            entry.key, entry.value = k, str(v)
        count, size = count + 1, size + length
    return count, size


def write_onnx(model, bundle_dir):
    """Write ``model`` (its weights in the bundle's weights.safetensors: external_weights) as the
    bundle's policy.onnx; returns its path."""
    external_weights(model, os.path.join(bundle_dir, WEIGHTS))
    path = os.path.join(bundle_dir, ONNX)
    data = model.SerializeToString()
    checkpoint.atomic_write(path, lambda f: f.write(data))
    return path


@jax.jit
def _batched(policy, maps, orientation):   # the weights an argument: one compile per architecture
    return jax.vmap(policy)(maps, orientation)


def onnx_max_abs_diff(policy, L, model, batch=3, seed=0, observations=None):
    """max |ONNX - JAX| over the head, log_std and value (onnxruntime, CPU) on ``observations``
    ((maps uint8 [B, 8, L, L], orientation int32 [B]), e.g. the world's) or random ones.
    ``model``: a path to a .onnx file (its external data beside it, as a user loads it) or the
    serialised bytes of a model whose tensors are all inline."""
    import onnxruntime as ort
    if observations is not None:
        maps, orientation = (np.asarray(observations[0], np.uint8), np.asarray(observations[1], np.int32))
    else:
        rng = np.random.default_rng(seed)
        maps = rng.integers(0, 2, (batch, N_CHANNELS, L, L), dtype=np.uint8)
        orientation = rng.integers(0, ORIENTATION_BINS, (batch,), dtype=np.int32)
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    if isinstance(model, os.PathLike):
        model = os.fspath(model)
    sess = ort.InferenceSession(model, opts, providers=["CPUExecutionProvider"])
    got = sess.run(list(outputs(policy)), {"maps": maps, "orientation": orientation})
    want = _batched(policy, maps, orientation)
    return max(float(np.max(np.abs(np.asarray(w) - o))) for w, o in zip(want, got))


def _checkpoint_path(path):
    p = os.path.join(path, "policy.npz") if os.path.isdir(path) else path
    if not os.path.isfile(p):
        raise FileNotFoundError(f"{p}: not found (expected a run directory of train.py or its "
                                "policy.npz)")
    return p


def export(path, out_dir, onnx=True):
    """Bundle the checkpoint ``path`` (a run directory or a policy.npz) into ``out_dir``."""
    path = _checkpoint_path(path)
    meta = checkpoint.load_meta(path)
    try:
        name, L = meta["policy"], int(meta["config"]["world"]["L"])
    except (KeyError, TypeError, ValueError):
        raise ValueError(f"{path}.json: expected train.py's metadata with policy and "
                         f"config.world.L, found {sorted(meta) if meta else 'no file'}") from None
    init_kwargs = meta.get("init_kwargs", {})    # architecture kwargs, if the trainer passed any
    policy, _ = checkpoint.load(path, make_policy(name, jax.random.key(0), L, **init_kwargs))
    model = None
    if onnx:
        try:
            model = to_onnx(policy, L, name)
        except ImportError:
            print("onnx is not installed (pip install -e '.[export]'): no policy.onnx",
                  file=sys.stderr)
    spec = save_bundle(policy, name, meta, out_dir, init_kwargs)   # the weights policy.onnx reads
    if model is not None:
        diff = _add_checked(policy, spec, model, out_dir)
        if diff is not None:
            print(f"policy.onnx: max abs diff to JAX {diff:.1e} (onnxruntime, random observations)")
    return spec


def _add_checked(policy, spec, model, bundle_dir):
    """Write ``model`` as the bundle's policy.onnx (weights external), check the file against JAX
    (None: onnxruntime is not installed) and list it in bundle.json; on a failed check the file is
    removed and ValueError raised. Returns the max abs diff."""
    from lite_jax.bundle import onnx_spec
    path = write_onnx(model, bundle_dir)
    try:
        diff = onnx_max_abs_diff(policy, spec["observation"]["L"], path)
    except ImportError:
        print("onnxruntime is not installed: policy.onnx not checked", file=sys.stderr)
        diff = None
    if diff is not None and not diff <= TOLERANCE:
        os.remove(path)
        raise ValueError(f"{bundle_dir}: ONNX export of {spec['policy']}: max abs diff {diff:.2e} "
                         f"to JAX > {TOLERANCE}")
    spec["onnx"] = onnx_spec(path, spec["action"], external_weights=True)
    text = json.dumps(spec, indent=2).encode()
    checkpoint.atomic_write(os.path.join(bundle_dir, BUNDLE_JSON), lambda f: f.write(text))
    return diff


def add_onnx(bundle_dir):
    """Write (or rewrite) a bundle's policy.onnx from its weights, checked against JAX, and its
    bundle.json "onnx" section (sha256); the rest of bundle.json is kept. Returns the max abs diff."""
    from lite_jax.bundle import load_bundle
    policy, spec = load_bundle(bundle_dir)
    spec.pop("onnx", None)
    diff = _add_checked(policy, spec, to_onnx(policy, spec["observation"]["L"], spec["policy"]), bundle_dir)
    if diff is None:
        raise ImportError("onnxruntime is not installed: policy.onnx written but not checked")
    return diff


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m lite_jax.export",
                                 description=__doc__.split("\n")[0])
    ap.add_argument("checkpoint", help="a run directory of train.py, or its policy.npz (or, with no "
                    "OUT_DIR, a bundle directory: its policy.onnx is (re)written from its weights)")
    ap.add_argument("out_dir", nargs="?", help="the bundle directory to write")
    ap.add_argument("--no-onnx", action="store_true", help="do not write policy.onnx")
    a = ap.parse_args(argv)
    if a.out_dir is None:
        if not os.path.isfile(os.path.join(a.checkpoint, BUNDLE_JSON)):
            raise SystemExit(f"error: {a.checkpoint}: not a bundle directory (no {BUNDLE_JSON}); "
                             "give OUT_DIR to export a checkpoint")
        try:
            diff = add_onnx(a.checkpoint)
        except (ValueError, NotImplementedError) as e:
            raise SystemExit(f"error: {e}") from None
        print(f"{a.checkpoint}/{ONNX}: max abs diff to JAX {diff:.1e} (onnxruntime, random observations)")
        return
    try:
        spec = export(a.checkpoint, a.out_dir, onnx=not a.no_onnx)
    except (FileNotFoundError, ValueError, NotImplementedError) as e:
        raise SystemExit(f"error: {e}") from None
    size = sum(os.path.getsize(os.path.join(a.out_dir, f)) for f in (BUNDLE_JSON, WEIGHTS, ONNX)
               if os.path.exists(os.path.join(a.out_dir, f)))
    print(f"{a.out_dir}: {spec['policy']} (L={spec['observation']['L']}, "
          f"{spec['parameters']:,} parameters), {size / 1e6:.1f} MB")


if __name__ == "__main__":
    main()
