"""Neural-network layers as pytrees (the Equinox idea in a few lines, no dependency).

A layer is a frozen dataclass registered as a pytree (``envs.pytree.pytree_dataclass``): its fields
are arrays or other layers, sizes are ``static_field()``s, ``init(key, ...)`` builds it from an
explicit key and ``__call__`` acts on ONE example. Batch with ``jax.vmap``.

Images are HWC (one example of NHWC, channels last). Token sequences are [N, d].
Default initialisers: Xavier-uniform for Linear, He-uniform for Conv2d (followed by ReLU), zero
biases; ``orthogonal(scale)`` for the policy heads (PPO convention: sqrt(2) hidden, 0.01 actor,
1 critic).
"""
import functools
import inspect
import math

import jax
import jax.numpy as jnp
import numpy as np

from envs.pytree import pytree_dataclass, static_field


def _fans(shape):  # weight [..., fan_in, fan_out]; leading axes are the receptive field
    receptive = math.prod(shape[:-2])
    return shape[-2] * receptive, shape[-1] * receptive


def _uniform(key, shape, limit, dtype):
    # drawn flat then reshaped: partitionable threefry compiles slowly for rank >= 3 (CPU: ~1.5 s)
    return jax.random.uniform(key, (math.prod(shape),), dtype, -limit, limit).reshape(shape)


def xavier_uniform(key, shape, dtype=jnp.float32):
    fan_in, fan_out = _fans(shape)
    return _uniform(key, shape, math.sqrt(6.0 / (fan_in + fan_out)), dtype)


def he_uniform(key, shape, dtype=jnp.float32):
    return _uniform(key, shape, math.sqrt(6.0 / _fans(shape)[0]), dtype)


@functools.cache   # one object per scale, so a jit_init taking it as a static argument caches
def orthogonal(scale=1.0):
    return jax.nn.initializers.orthogonal(scale)


def jit_init(fn):
    """Compile an ``init(key, ...)`` once per configuration (every argument but the key is static).
    Run eagerly, each random op of an init compiles on its own: seconds on a CPU. Only the inits
    that draw arrays (Linear, Conv2d, Embedding, ``normal``) are compiled; those that compose them
    run eagerly, so a policy of another size compiles only its new layer shapes (one jit round a
    whole policy compiled its ~30 draws anew per configuration: 3-5 s on a CPU)."""
    return jax.jit(fn, static_argnames=[p for p in inspect.signature(fn).parameters if p != "key"])


@jit_init
def normal(key, shape, scale=1.0):
    """scale x N(0, 1) of ``shape`` (float32)."""
    return scale * jax.random.normal(key, shape, jnp.float32)


@pytree_dataclass
class Linear:
    weight: jax.Array  # [d_in, d_out]
    bias: jax.Array    # [d_out]

    @staticmethod
    @jit_init
    def init(key, d_in, d_out, w_init=xavier_uniform):
        return Linear(w_init(key, (d_in, d_out), jnp.float32), jnp.zeros((d_out,), jnp.float32))

    def __call__(self, x):  # [..., d_in] -> [..., d_out]
        return x @ self.weight + self.bias


CONV_AS_MATMUL = None   # Conv2d as im2col + matmul: None on the CPU backend only; True / False: always / never


@pytree_dataclass
class Conv2d:
    weight: jax.Array  # [k, k, c_in, c_out] (HWIO)
    bias: jax.Array    # [c_out]
    stride: int = static_field(default=1)
    padding: int = static_field(default=1)  # symmetric zero padding (cells), as torch's padding=

    @staticmethod
    @jit_init
    def init(key, c_in, c_out, kernel=3, stride=1, padding=1, w_init=he_uniform):
        w = w_init(key, (kernel, kernel, c_in, c_out), jnp.float32)
        return Conv2d(w, jnp.zeros((c_out,), jnp.float32), stride, padding)

    def __call__(self, x):  # [H, W, c_in] -> [H', W', c_out], H' = (H + 2p - k) // s + 1
        p, s = self.padding, self.stride
        x = x.astype(self.weight.dtype)
        if CONV_AS_MATMUL is None and jax.default_backend() == "cpu" or CONV_AS_MATMUL:
            # im2col: the k^2 shifted strided views side by side, one matmul. XLA's CPU convolution
            # gradient is ~30x slower inside a while loop (PPO's epochs and minibatches), this not
            k = self.weight.shape[0]
            H, W = ((n + 2 * p - k) // s + 1 for n in x.shape[:2])
            xp = jnp.pad(x, ((p, p), (p, p), (0, 0)))
            cols = jnp.concatenate([xp[i:i + s * (H - 1) + 1:s, j:j + s * (W - 1) + 1:s]
                                    for i in range(k) for j in range(k)], -1)
            return cols @ self.weight.reshape(-1, self.weight.shape[-1]) + self.bias
        y = jax.lax.conv_general_dilated(x[None], self.weight, (s, s), [(p, p), (p, p)],
                                         dimension_numbers=("NHWC", "HWIO", "NHWC"))
        return y[0] + self.bias


def max_pool2d(x, window=2):
    """[H, W, C] -> [H // w, W // w, C], non-overlapping (torch's MaxPool2d(w))."""
    return jax.lax.reduce_window(x, -jnp.inf, jax.lax.max, (window, window, 1),
                                 (window, window, 1), "VALID")


@pytree_dataclass
class LayerNorm:
    weight: jax.Array  # [d]
    bias: jax.Array    # [d]
    eps: float = static_field(default=1e-5)

    @staticmethod
    def init(key, d, eps=1e-5):  # key unused (deterministic init), kept for a uniform signature
        return LayerNorm(jnp.ones((d,), jnp.float32), jnp.zeros((d,), jnp.float32), eps)

    def __call__(self, x):  # normalises the last axis
        mean = x.mean(-1, keepdims=True)
        var = ((x - mean) ** 2).mean(-1, keepdims=True)
        return (x - mean) * jax.lax.rsqrt(var + self.eps) * self.weight + self.bias


@pytree_dataclass
class MultiHeadAttention:
    """Self-attention over a token sequence [N, d]; no positional information of its own."""
    qkv: Linear   # d -> 3d (queries, keys, values)
    out: Linear   # d -> d
    heads: int = static_field(default=4)

    @staticmethod
    def init(key, d, heads):
        assert d % heads == 0, "model width d must be a multiple of heads"
        k1, k2 = jax.random.split(key)
        return MultiHeadAttention(Linear.init(k1, d, 3 * d), Linear.init(k2, d, d), heads)

    def __call__(self, x):  # [N, d] -> [N, d]
        n, d = x.shape
        qkv = self.qkv(x).reshape(n, 3, self.heads, d // self.heads)
        q, k, v = qkv[:, 0], qkv[:, 1], qkv[:, 2]                  # [N, heads, d_head]
        logits = jnp.einsum("qhc,khc->hqk", q, k) / math.sqrt(d // self.heads)
        o = jnp.einsum("hqk,khc->qhc", jax.nn.softmax(logits, axis=-1), v)
        return self.out(o.reshape(n, d))


@pytree_dataclass
class TransformerBlock:
    """Pre-norm encoder block: x + MHA(LN(x)), then x + MLP(LN(x)) with GELU."""
    norm1: LayerNorm
    attn: MultiHeadAttention
    norm2: LayerNorm
    fc1: Linear   # d -> mlp_ratio * d
    fc2: Linear   # mlp_ratio * d -> d

    @staticmethod
    def init(key, d, heads, mlp_ratio=4):
        k1, k2, k3 = jax.random.split(key, 3)
        return TransformerBlock(LayerNorm.init(None, d), MultiHeadAttention.init(k1, d, heads),
                                LayerNorm.init(None, d), Linear.init(k2, d, mlp_ratio * d),
                                Linear.init(k3, mlp_ratio * d, d))

    def __call__(self, x):  # [N, d] -> [N, d]
        x = x + self.attn(self.norm1(x))
        return x + self.fc2(jax.nn.gelu(self.fc1(self.norm2(x)), approximate=False))


@pytree_dataclass
class Embedding:
    table: jax.Array  # [n, d]

    @staticmethod
    @jit_init
    def init(key, n, d):
        return Embedding(jax.random.normal(key, (n, d), jnp.float32))

    def __call__(self, i):  # int [...] -> [..., d]
        return self.table[i]


def param_count(tree):
    """Number of scalars in the floating-point leaves of a pytree."""
    return sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(tree)
               if jnp.issubdtype(x.dtype, jnp.inexact))
