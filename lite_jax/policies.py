"""Exploration policies pi_theta(a_t | o_t): LITE-2D (paper V-B), its ablations, and ANS Global.

Every policy maps ONE observation to (head, log_std [2], value []), head the mean [2] of a
``SquashedNormal`` (every policy but the mixtures, lite2d_*mixture) or the patch logits [P^2] of a
``PatchMixture``:
  maps:        uint8 [8, L, L] in {0, 1}: local (obstacle, explored, position, trail), then the same
               four of the observed G x G global map max-pooled to L x L (envs.world.Observation);
               cast to the parameters' dtype (float32).
  orientation: int32 [] heading in 5-degree bins, 0..71.
The action a_t is a global goal (x, y) = (col, row) in the local L x L map (lite2d_global: in the
observed G x G global map; ``goal_action`` writes either in the local map's frame). The policy gives
a diagonal Normal over a pre-squash goal u in R^2; ``goal_from_sample(u, L) = sigmoid(u) * L`` maps
a sample to the map (as ANS does); LITE-2D's mean is the soft-argmax of per-patch logits. PPO takes
the log-prob (``normal_log_prob``) of u, not of the squashed goal, so no change-of-variables term is
needed. log_std is a learnable, state-independent vector (PPO convention), initialised at
log(pi / sqrt 3): the std of the logistic distribution, whose sigmoid is uniform, so an untrained
policy spreads its goals over the local map about as the random-goal explorer does. LITE-2D with
state_std=True adds a state-dependent part (a zero-initialised linear map of the pooled tokens,
bounded to +-2), so the policy can be sharp where it knows the goal and wide where it does not.
"""
import math

import jax
import jax.numpy as jnp

from envs import frontier
from envs.pytree import pytree_dataclass, static_field
from envs.world import ORIENTATION_BINS as N_ORIENTATIONS   # 5-degree heading bins
from lite_jax.nn import Conv2d, Embedding, LayerNorm, Linear, TransformerBlock, max_pool2d, normal, orthogonal

N_CHANNELS = 8        # stacked map m_t: 4 local + 4 pooled global channels
GOAL_STD_INIT = math.pi / math.sqrt(3.0)   # the logistic distribution's std: sigmoid(u) uniform
STD_RANGE = 2.0       # state_std: the state-dependent part of log_std lies in (-2, 2)


# --- the Normal over pre-squash goals ---------------------------------------------------------
def goal_from_sample(u, L):
    """Pre-squash sample u [..., 2] -> goal (x, y) in [0, L) local-map cells (float32)."""
    return jnp.clip(jax.nn.sigmoid(u) * L, 0.0, L - 1e-3)   # float32 sigmoid saturates at 1


def normal_log_prob(u, mean, log_std):
    """log N(u; mean, exp(log_std)^2), summed over the 2 goal coordinates."""
    z = (u - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * z ** 2 - log_std - 0.5 * math.log(2 * math.pi), axis=-1)


def normal_entropy(log_std):
    return jnp.sum(log_std + 0.5 * (1.0 + math.log(2 * math.pi)), axis=-1)


# --- goal distributions: what a policy's first output parametrises -------------------------------
# Both act on batches (leading dims) of (head, log_std); ``sample`` draws its noise with the shape
# of the batch it is given, so PPO (vmapped over per-env keys) and eval.py reproduce earlier runs.
class SquashedNormal:
    """u ~ N(mean, exp(log_std)) per coordinate; goal = sigmoid(u) * L (ANS's convention)."""
    HEAD = "mean"        # the name of the policy's first output (bundle.json, ONNX)

    @staticmethod
    def sample(key, mean, log_std, std_scale=1.0):
        if std_scale == 0:
            return mean
        return mean + std_scale * jnp.exp(log_std) * jax.random.normal(key, mean.shape)

    log_prob = staticmethod(lambda mean, log_std, u: normal_log_prob(u, mean, log_std))
    entropy = staticmethod(lambda mean, log_std: normal_entropy(log_std))
    goal = staticmethod(goal_from_sample)

    @staticmethod
    def sample_of_goal(goal, L):
        """The u whose goal is ``goal`` (cells strictly inside the map): logit(goal / L)."""
        p = jnp.clip(goal / L, 0.5 / L, 1 - 0.5 / L)
        return jnp.log(p) - jnp.log1p(-p)


def patch_centres(P):
    """(x, y) = (col + 0.5, row + 0.5) / P of the P^2 patches in row-major order: map-side units."""
    c = (jnp.arange(P, dtype=jnp.float32) + 0.5) / P
    return jnp.stack([jnp.tile(c, P), jnp.repeat(c, P)], -1)


class PatchMixture:
    """u ~ sum_i p_i N(c_i, diag exp(log_std)^2), p = softmax(logits) over the P^2 patches and c_i
    their centres, u in units of the local map's side; goal = u * L clipped to the map. The policy
    makes a goal sharp by its logits (as fast as any output moves) and keeps several frontiers in
    one distribution, where a Normal's mean falls between them. ``entropy`` is H(p) + H(Normal),
    the mixture's entropy when its components do not overlap (an upper bound otherwise)."""
    HEAD = "logits"

    @staticmethod
    def sample(key, logits, log_std, std_scale=1.0):
        centres = patch_centres(math.isqrt(logits.shape[-1]))
        if std_scale == 0:
            return centres[jnp.argmax(logits, -1)]
        k_patch, k_noise = jax.random.split(key)
        c = centres[jax.random.categorical(k_patch, logits, -1)]
        return c + std_scale * jnp.exp(log_std) * jax.random.normal(k_noise, c.shape)

    @staticmethod
    def log_prob(logits, log_std, u):
        centres = patch_centres(math.isqrt(logits.shape[-1]))          # [K, 2]
        per_patch = normal_log_prob(u[..., None, :], centres, log_std[..., None, :])   # [..., K]
        return jax.nn.logsumexp(jax.nn.log_softmax(logits, -1) + per_patch, -1)

    @staticmethod
    def entropy(logits, log_std):
        logp = jax.nn.log_softmax(logits, -1)
        return -jnp.sum(jnp.exp(logp) * logp, -1) + normal_entropy(log_std)

    @staticmethod
    def goal(u, L):
        return jnp.clip(u * L, 0.0, L - 1e-3)

    @staticmethod
    def sample_of_goal(goal, L):
        """The u whose goal is ``goal``: goal / L (map sides)."""
        return goal / L


def goal_distribution(policy):
    """The distribution a policy's first two outputs parametrise."""
    return PatchMixture if getattr(policy, "mixture", False) else SquashedNormal


def goal_action(policy, u, obs, config):
    """The action (x, y) in local-map cells of pre-squash samples u [..., 2]: the point u places
    in the local L x L map or, for a global-goal policy, in the observed G x G global map
    (``obs.global_window``), then written in the local map's frame (``obs.window``: its top-left
    (row, col)), so it may lie beyond the local map."""
    dist = goal_distribution(policy)
    if getattr(policy, "global_goal", False):
        shift = obs.global_window[..., ::-1] - obs.window[..., ::-1]
        return dist.goal(u, config.observed_global) + shift.astype(jnp.float32)
    return dist.goal(u, config.L)


def _mlp(layers, x):
    """Linear layers with ReLU between them (none after the last)."""
    for layer in layers[:-1]:
        x = jax.nn.relu(layer(x))
    return layers[-1](x)


# --- LITE-2D -----------------------------------------------------------------------------------
@pytree_dataclass
class Lite2D:
    """CNN feature extractor -> P^2 tokens + positional embedding -> transformer encoder ->
    goal-generation head with two fully connected branches. P = L / 16 (P^2 = 225 at L = 240).

    Goal branch: an MLP over each token (with the orientation embedding) gives a logit per patch;
    the goal mean is the soft-argmax of the patch centres, mean = logit(sum_i p_i c_i / L), so
    the goal is placed where the attention-encoded tokens point (a mean-pooled token fed to an FC
    layer learned less: held-out CR 0.880 vs 0.915 after 15 M frames, RESULTS.md). Value branch:
    an MLP over the mean-pooled tokens and the orientation embedding.

    attention=False (LITE-2D w.o. Attention): the C x P x P features are flattened into a fully
    connected layer, whose output feeds both branches (the goal branch then regresses the mean).
    orientation=False (w.o. Orientation): no orientation embedding.
    state_std=True: log_std = the learned vector + STD_RANGE * tanh(std_head(h) / STD_RANGE), h
    as the value branch's input; std_head starts at zero, so training starts from the constant.
    mixture=True: the goal branch's patch logits are the output (``PatchMixture``: a goal near
    one patch's centre, std half a patch to start), not their soft-argmax.
    global_goal=True (beyond the paper, whose goal lies in the local map; ANS's long-term goal):
    the goal is a point of the global map, each token's patch centre that of its global
    (pooled) channels, so the policy can send the robot to what its local map no longer shows.
    frontier_input=True (beyond the paper, whose input is the 8 maps): the CNN also reads the
    frontier edge cells (``envs.frontier.edges_of``) of the local and of the pooled global
    belief, derived from the 8 maps inside the policy (its input is unchanged), so the goal branch
    need not find one-cell frontiers in the explored channels itself.
    frontier_patches=True (beyond the paper; with mixture): the goal branch scores candidates, the
    patches that hold a frontier edge cell of the local belief: the others' logits fall by
    MASKED_LOGIT, so the network's choice (sampled or its mean goal) is always a frontier region
    of its own choosing; where the local map has no frontier no patch is masked.
    """
    cnn: tuple             # 3x3 stride-2 Conv2d + ReLU, total stride 16: [L, L, 8 (+2)] -> [P, P, C]
    patch: Linear | None   # token projection C -> d
    pos_embed: jax.Array | None  # learnable positional embedding [P^2, d]
    blocks: tuple          # transformer encoder (TransformerBlock x depth)
    norm: LayerNorm | None  # final LayerNorm of the tokens
    flat: Linear | None    # w.o. Attention: P^2 C -> d
    orient: Embedding | None  # orientation embedding [72, d_o]
    actor: tuple           # goal branch: a logit per token (w.o. Attention: the mean [2])
    critic: tuple          # value branch -> V(s)
    log_std: jax.Array     # [2]
    std_head: Linear | None  # state_std: d_in -> 2, added to log_std
    attention: bool = static_field(default=True)
    orientation: bool = static_field(default=True)
    mixture: bool = static_field(default=False)
    global_goal: bool = static_field(default=False)
    frontier_input: bool = static_field(default=False)
    frontier_patches: bool = static_field(default=False)

    @staticmethod
    def init(key, L, channels=(32, 64, 128, 128), d=128, depth=2, heads=4, mlp_ratio=4,
             d_orient=8, hidden=256, attention=True, orientation=True, state_std=False,
             mixture=False, global_goal=False, frontier_input=False, frontier_patches=False, goal_std=None):
        for on, what in ((state_std, "state_std"), (mixture, "mixture")):
            if on and not attention:
                raise ValueError(f"Lite2D: {what} needs attention=True (the tokens)")
        if frontier_patches and not (mixture and not global_goal):
            raise ValueError("Lite2D: frontier_patches masks the local mixture's patches: it needs mixture=True "
                             "and global_goal=False")
        keys = iter(jax.random.split(key, len(channels) + depth + 5))
        c_in = (N_CHANNELS + 2 * frontier_input,) + tuple(channels[:-1])
        cnn = tuple(Conv2d.init(next(keys), a, b, 3, stride=2, padding=1)
                    for a, b in zip(c_in, channels))
        P, _, C = jax.eval_shape(lambda cnn, m: Lite2D._features_of(cnn, m, frontier_input), cnn,
                                 jax.ShapeDtypeStruct((N_CHANNELS, L, L), jnp.uint8)).shape
        patch = pos = norm = flat = None
        blocks = ()
        if attention:
            patch = Linear.init(next(keys), C, d)
            pos = normal(next(keys), (P * P, d), 0.02)
            blocks = tuple(TransformerBlock.init(next(keys), d, heads, mlp_ratio)
                           for _ in range(depth))
            norm = LayerNorm.init(None, d)
        else:
            flat = Linear.init(next(keys), P * P * C, d, orthogonal(math.sqrt(2)))
        orient = Embedding.init(next(keys), N_ORIENTATIONS, d_orient) if orientation else None
        d_in = d + (d_orient if orientation else 0)
        ka, kc = jax.random.split(next(keys))
        actor = (Linear.init(ka, d_in, hidden, orthogonal(math.sqrt(2))),
                 Linear.init(jax.random.fold_in(ka, 1), hidden, 1 if attention else 2, orthogonal(0.01)))
        critic = (Linear.init(kc, d_in, hidden, orthogonal(math.sqrt(2))),
                  Linear.init(jax.random.fold_in(kc, 1), hidden, 1, orthogonal(1.0)))
        # a key of its own, so the other layers' initial weights are those of state_std=False
        std_head = Linear.init(jax.random.fold_in(key, 1), d_in, 2, orthogonal(0.0)) if state_std else None
        if goal_std is None:   # the mixture's: half a patch (its components then tile the map)
            goal_std = 0.5 / P if mixture else GOAL_STD_INIT
        return Lite2D(cnn, patch, pos, blocks, norm, flat, orient, actor, critic,
                      jnp.full((2,), math.log(goal_std), jnp.float32), std_head, attention,
                      orientation, mixture, global_goal, frontier_input, frontier_patches)

    @staticmethod
    def _features_of(cnn, maps, frontier_input=False):
        if frontier_input:      # the frontier edges of the local (0, 1) and global (4, 5) beliefs
            edges = [frontier.edges_of(maps[k + 1] > 0, maps[k] > 0) for k in (0, 4)]
            maps = jnp.concatenate([maps, jnp.stack(edges).astype(maps.dtype)])
        x = maps.astype(cnn[0].weight.dtype).transpose(1, 2, 0)   # CHW -> HWC
        for conv in cnn:
            x = jax.nn.relu(conv(x))
        return x

    def features(self, maps):
        """CNN features [P, P, C] of the stacked map [8, L, L]."""
        return Lite2D._features_of(self.cnn, maps, self.frontier_input)

    def tokens(self, maps):
        """The encoder's output tokens [P^2, d]."""
        f = self.features(maps)
        tokens = self.patch(f.reshape(-1, f.shape[-1])) + self.pos_embed
        for block in self.blocks:
            tokens = block(tokens)
        return self.norm(tokens)

    def __call__(self, maps, orientation):
        o = [self.orient(orientation)] if self.orientation else []
        if not self.attention:
            h = jnp.concatenate([jax.nn.relu(self.flat(self.features(maps).reshape(-1)))] + o)
            return _mlp(self.actor, h), self.log_std, _mlp(self.critic, h)[0]
        t = self.tokens(maps)
        n = t.shape[0]
        P = math.isqrt(n)
        per_token = jnp.concatenate([t] + [jnp.broadcast_to(x, (n, x.shape[-1])) for x in o], -1)
        logits = _mlp(self.actor, per_token)[:, 0]                             # row-major patches
        if self.mixture:
            head = logits
            if self.frontier_patches:   # the local belief's channels: obstacle 0, explored 1
                head = logits - MASKED_LOGIT * (1.0 - frontier.patches_with_edges(maps[1] > 0, maps[0] > 0, P))
        else:
            p = jax.nn.softmax(logits).reshape(P, P)                           # [row, col]
            centre = (jnp.arange(P, dtype=jnp.float32) + 0.5) / P              # patch centres / L
            xy = jnp.stack([p.sum(0) @ centre, p.sum(1) @ centre])             # (x, y) = (col, row)
            head = jnp.log(xy) - jnp.log1p(-xy)        # sigmoid(mean) * L is the soft-argmax
        h = jnp.concatenate([t.mean(0)] + o)
        log_std = self.log_std
        if self.std_head is not None:
            log_std = log_std + STD_RANGE * jnp.tanh(self.std_head(h) / STD_RANGE)
        return head, log_std, _mlp(self.critic, h)[0]


MASKED_LOGIT = 1e4   # a masked patch's logit offset: e^-10000 of the mass, finite in log_prob and ONNX


# --- ANS Global policy (Chaplot et al. 2020), the paper's learned baseline ------------------------
@pytree_dataclass
class AnsGlobal:
    """Active Neural SLAM's Global_Policy: MaxPool(2), conv32, MaxPool, conv64, MaxPool, conv128,
    MaxPool, conv64, conv32 (3x3, stride 1, ReLU), flatten, concat orientation embedding 72 x 8,
    FC hidden (256) + ReLU, FC 256 + ReLU, then the actor (2-d Normal) and critic (1) heads."""
    convs: tuple         # 5 Conv2d
    orient: Embedding    # [72, 8]
    linear1: Linear      # 32 (L/16)^2 + 8 -> hidden
    linear2: Linear      # hidden -> 256
    actor: Linear        # 256 -> mean [2]
    critic: Linear       # 256 -> V(s)
    log_std: jax.Array   # [2]

    POOL_BEFORE = (True, True, True, True, False)   # MaxPool2d(2) before each conv

    @staticmethod
    def init(key, L, hidden=256, goal_std=GOAL_STD_INIT):
        k = jax.random.split(key, 10)
        chans = (N_CHANNELS, 32, 64, 128, 64, 32)
        convs = tuple(Conv2d.init(k[i], chans[i], chans[i + 1], 3, 1, 1) for i in range(5))
        n_flat = math.prod(jax.eval_shape(AnsGlobal._features_of, convs, jax.ShapeDtypeStruct(
            (N_CHANNELS, L, L), jnp.uint8)).shape)
        h = orthogonal(math.sqrt(2))
        return AnsGlobal(convs, Embedding.init(k[5], N_ORIENTATIONS, 8),
                         Linear.init(k[6], n_flat + 8, hidden, h), Linear.init(k[7], hidden, 256, h),
                         Linear.init(k[8], 256, 2, orthogonal(0.01)),
                         Linear.init(k[9], 256, 1, orthogonal(1.0)),
                         jnp.full((2,), math.log(goal_std), jnp.float32))

    @staticmethod
    def _features_of(convs, maps):
        x = maps.astype(convs[0].weight.dtype).transpose(1, 2, 0)   # CHW -> HWC
        for conv, pool in zip(convs, AnsGlobal.POOL_BEFORE):
            x = jax.nn.relu(conv(max_pool2d(x) if pool else x))
        return x

    def features(self, maps):
        return AnsGlobal._features_of(self.convs, maps)

    def __call__(self, maps, orientation):
        x = jnp.concatenate([self.features(maps).reshape(-1), self.orient(orientation)])
        x = jax.nn.relu(self.linear2(jax.nn.relu(self.linear1(x))))
        return self.actor(x), self.log_std, self.critic(x)[0]


# --- factory ------------------------------------------------------------------------------------
POLICIES = {
    "lite2d": lambda key, L, **kw: Lite2D.init(key, L, **kw),
    "lite2d_no_attention": lambda key, L, **kw: Lite2D.init(key, L, attention=False, **kw),
    "lite2d_no_orientation": lambda key, L, **kw: Lite2D.init(key, L, orientation=False, **kw),
    "lite2d_state_std": lambda key, L, **kw: Lite2D.init(key, L, state_std=True, **kw),
    "lite2d_mixture": lambda key, L, **kw: Lite2D.init(key, L, mixture=True, **kw),
    "lite2d_global": lambda key, L, **kw: Lite2D.init(key, L, global_goal=True, **kw),
    "lite2d_frontier": lambda key, L, **kw: Lite2D.init(key, L, frontier_input=True, **kw),
    "lite2d_frontier_mixture": lambda key, L, **kw: Lite2D.init(key, L, frontier_input=True, mixture=True, **kw),
    "lite2d_frontier_patches": lambda key, L, **kw: Lite2D.init(key, L, frontier_input=True, mixture=True,
                                                                frontier_patches=True, **kw),
    "ans_global": lambda key, L, **kw: AnsGlobal.init(key, L, **kw),
}


def make_policy(name, key, L, **kw):
    """A policy by name (the rows of Tables I and II); kw go to its init."""
    if name not in POLICIES:
        raise ValueError(f"unknown policy {name!r}; valid: {', '.join(POLICIES)}")
    return POLICIES[name](key, L, **kw)
