"""Adam / AdamW written out (Kingma & Ba 2015; Loshchilov & Hutter 2019), and learning-rate schedules.

  opt = adamw(cosine(3e-4, 10_000, warmup=100), weight_decay=0.01, max_grad_norm=0.5)
  state = opt.init(params)
  params, state = opt.update(grads, state, params)    # jit-able, state is a pytree

One update, t = state.step + 1, lr = lr_schedule(state.step) (the schedule sees 0, 1, 2, ...):
  g <- clip_by_global_norm(g, max_grad_norm)                     (if max_grad_norm is set)
  m <- b1 m + (1 - b1) g,   v <- b2 v + (1 - b2) g^2
  m_hat = m / (1 - b1^t),   v_hat = v / (1 - b2^t)
  p <- p - lr * s * (m_hat / (sqrt(v_hat) + eps) + wd * p)       (decoupled weight decay)
with s a per-leaf lr multiplier (``lr_scale``, default 1).
"""
import dataclasses
from typing import Any, Callable

import jax
import jax.numpy as jnp

from envs.pytree import pytree_dataclass

tree_map = jax.tree_util.tree_map


# --- schedules: plain functions of the step ---------------------------------------------------
def constant(lr):
    return lambda step: jnp.asarray(lr, jnp.float32)


def linear(lr0, lr1, steps):
    """lr0 at step 0 to lr1 at `steps`, then lr1."""
    return lambda step: jnp.float32(lr0) + (lr1 - lr0) * jnp.clip(step / steps, 0.0, 1.0)


def cosine(lr0, steps, warmup=0):
    """Linear warm-up 0 -> lr0 over `warmup` steps, then cosine decay to 0 at `steps` (total)."""
    def schedule(step):
        step = jnp.asarray(step, jnp.float32)
        frac = jnp.clip((step - warmup) / max(steps - warmup, 1), 0.0, 1.0)
        decay = 0.5 * lr0 * (1.0 + jnp.cos(jnp.pi * frac))
        return jnp.where(step < warmup, lr0 * step / max(warmup, 1), decay)
    return schedule


# --- gradient clipping ---------------------------------------------------------------------------
def global_norm(tree):
    return jnp.sqrt(sum(jnp.sum(jnp.square(x)) for x in jax.tree_util.tree_leaves(tree)))


def clip_by_global_norm(tree, max_norm):
    """Scales the whole tree by min(1, max_norm / ||tree||) (one factor for all leaves)."""
    norm = global_norm(tree)
    scale = max_norm / jnp.maximum(norm, max_norm)
    return tree_map(lambda x: (x * scale).astype(x.dtype), tree)


def decay_matrices(params):
    """A weight-decay mask: decay weights of rank >= 2, not biases, norms or log_std."""
    return tree_map(lambda p: p.ndim >= 2, params)


# --- Adam / AdamW ------------------------------------------------------------------------------
@pytree_dataclass
class OptState:
    step: jax.Array  # int32 [] updates done so far
    mu: Any          # first moment m, same tree as params
    nu: Any          # second moment v


@dataclasses.dataclass(frozen=True)
class AdamW:
    lr_schedule: Callable
    b1: float = 0.9
    b2: float = 0.999
    eps: float = 1e-8
    weight_decay: float = 0.0
    max_grad_norm: float | None = None
    decay_mask: Callable | None = None  # params -> tree of bools; None decays every leaf
    lr_scale: Callable | None = None    # params -> tree of per-leaf lr multipliers; None: 1 for all

    def init(self, params):
        return OptState(jnp.zeros((), jnp.int32), tree_map(jnp.zeros_like, params),
                        tree_map(jnp.zeros_like, params))

    def update(self, grads, state, params):
        if self.max_grad_norm is not None:
            grads = clip_by_global_norm(grads, self.max_grad_norm)
        b1, b2 = self.b1, self.b2
        lr = self.lr_schedule(state.step)
        t = (state.step + 1).astype(jnp.float32)
        mu = tree_map(lambda m, g: b1 * m + (1 - b1) * g, state.mu, grads)
        nu = tree_map(lambda v, g: b2 * v + (1 - b2) * jnp.square(g), state.nu, grads)
        c1, c2 = 1 - b1 ** t, 1 - b2 ** t
        mask = (self.decay_mask(params) if self.decay_mask is not None
                else tree_map(lambda _: True, params))
        scale = (self.lr_scale(params) if self.lr_scale is not None
                 else tree_map(lambda _: 1.0, params))

        def step(p, m, v, decay, s):
            wd = self.weight_decay * decay
            return (p - lr * s * ((m / c1) / (jnp.sqrt(v / c2) + self.eps) + wd * p)).astype(p.dtype)

        new_params = tree_map(step, params, mu, nu, mask, scale)
        return new_params, OptState(state.step + 1, mu, nu)


def adamw(lr_schedule, b1=0.9, b2=0.999, eps=1e-8, weight_decay=0.0, max_grad_norm=None,
          decay_mask=None, lr_scale=None):
    """AdamW (Adam when weight_decay = 0). `lr_schedule`: a function of the step, or a float."""
    if not callable(lr_schedule):
        lr_schedule = constant(lr_schedule)
    return AdamW(lr_schedule, b1, b2, eps, weight_decay, max_grad_norm, decay_mask, lr_scale)
