"""Layers, optimiser and policies of lite_jax: gradients, Adam by hand, invariances, shapes, learning."""
import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lite_jax import nn, optim, policies as pol

tree_map = jax.tree_util.tree_map


@functools.cache
def policy(name, L):
    """Each policy is built once per module (an init compiles in ~1-3 s on a CPU)."""
    return pol.make_policy(name, jax.random.key(8), L)


@functools.cache
def small_lite2d(L=32):
    return pol.Lite2D.init(jax.random.key(2), L, channels=(8, 16, 16, 32), d=32, depth=1, heads=2,
                           hidden=32)


# jitted batched call with the model as an argument (one compile per model structure)
apply = jax.jit(jax.vmap(lambda m, maps, orientation: m(maps, orientation), (None, 0, 0)))


def random_maps(rng, L, batch=None):
    shape = (8, L, L) if batch is None else (batch, 8, L, L)
    return jnp.asarray(rng.integers(0, 2, shape), jnp.uint8)


# --- gradients against central finite differences (float64) -----------------------------------
def check_grad(f, params, seed, n_dirs=3, eps=1e-5):
    """Directional derivatives of scalar f(params) against central differences, in float64."""
    with jax.enable_x64(True):
        params = tree_map(lambda x: jnp.asarray(x, jnp.float64), params)
        value_and_grad = jax.jit(jax.value_and_grad(f))   # one compile serves both
        f = lambda p: value_and_grad(p)[0]
        g = value_and_grad(params)[1]
        leaves, tdef = jax.tree_util.tree_flatten(params)
        rng = np.random.default_rng(seed)
        for _ in range(n_dirs):
            d = [rng.standard_normal(x.shape) for x in leaves]
            norm = math.sqrt(sum((x ** 2).sum() for x in d))
            d = jax.tree_util.tree_unflatten(tdef, [jnp.asarray(x / norm) for x in d])
            shift = lambda s: tree_map(lambda p, v: p + s * v, params, d)
            fd = (f(shift(eps)) - f(shift(-eps))) / (2 * eps)
            ad = sum(jnp.vdot(a, b) for a, b in zip(jax.tree_util.tree_leaves(g),
                                                    jax.tree_util.tree_leaves(d)))
            rel = abs(float(fd - ad)) / max(abs(float(fd)), abs(float(ad)), 1e-12)
            assert rel < 1e-4, (float(fd), float(ad), rel)


def test_grad_conv2d():
    rng = np.random.default_rng(0)
    conv = nn.Conv2d.init(jax.random.key(0), 3, 5, 3, stride=2, padding=1)
    x = rng.standard_normal((9, 9, 3))
    w = rng.standard_normal((5, 5, 5))
    check_grad(lambda c: jnp.sum(jnp.tanh(c(jnp.asarray(x))) * w), conv, 0)


def test_grad_transformer_block():
    rng = np.random.default_rng(1)
    block = nn.TransformerBlock.init(jax.random.key(1), 16, 4, mlp_ratio=2)
    x = rng.standard_normal((6, 16))
    w = rng.standard_normal((6, 16))
    check_grad(lambda b: jnp.sum(b(jnp.asarray(x)) * w), block, 1)


def test_grad_lite2d():
    rng = np.random.default_rng(2)
    model = small_lite2d()
    maps, o = random_maps(rng, 32), jnp.int32(7)

    def loss(m):
        mean, log_std, value = m(maps, o)
        return jnp.sum(mean ** 2) + value ** 2 + jnp.sum(log_std)
    check_grad(loss, model, 2)


# --- Adam / AdamW against the formulas in numpy ----------------------------------------------------
def numpy_adamw(params, grads_seq, lrs, b1, b2, eps, wd, max_norm):
    p = {k: v.astype(np.float64) for k, v in params.items()}
    m = {k: np.zeros_like(v) for k, v in p.items()}
    v = {k: np.zeros_like(x) for k, x in p.items()}
    for t, (g, lr) in enumerate(zip(grads_seq, lrs), start=1):
        g = {k: x.astype(np.float64) for k, x in g.items()}
        if max_norm is not None:
            norm = math.sqrt(sum((x ** 2).sum() for x in g.values()))
            g = {k: x * min(1.0, max_norm / norm) for k, x in g.items()}
        for k in p:
            m[k] = b1 * m[k] + (1 - b1) * g[k]
            v[k] = b2 * v[k] + (1 - b2) * g[k] ** 2
            m_hat, v_hat = m[k] / (1 - b1 ** t), v[k] / (1 - b2 ** t)
            p[k] = p[k] - lr * (m_hat / (np.sqrt(v_hat) + eps) + wd * p[k])
    return p


@pytest.mark.parametrize("wd,max_norm", [(0.0, None), (0.1, None), (0.0, 0.5), (0.05, 0.5)])
def test_adamw_matches_formulas(wd, max_norm):
    rng = np.random.default_rng(3)
    params = {"w": rng.standard_normal((3, 4)).astype(np.float32),
              "b": rng.standard_normal(4).astype(np.float32)}
    grads_seq = [{k: rng.standard_normal(x.shape).astype(np.float32) for k, x in params.items()}
                 for _ in range(3)]
    schedule = optim.linear(1e-2, 4e-3, 2)   # 1e-2, 7e-3, 4e-3 at steps 0, 1, 2
    opt = optim.adamw(schedule, b1=0.8, b2=0.95, eps=1e-6, weight_decay=wd, max_grad_norm=max_norm)
    p, state = tree_map(jnp.asarray, params), opt.init(params)
    update = jax.jit(opt.update)
    for g in grads_seq:
        p, state = update(tree_map(jnp.asarray, g), state, p)
    ref = numpy_adamw(params, grads_seq, [1e-2, 7e-3, 4e-3], 0.8, 0.95, 1e-6, wd, max_norm)
    assert int(state.step) == 3
    for k in params:
        np.testing.assert_allclose(np.asarray(p[k]), ref[k], rtol=1e-5, atol=1e-6)


def test_decay_mask_skips_biases():
    params = {"w": jnp.ones((2, 2)), "b": jnp.ones(2)}
    zero = tree_map(jnp.zeros_like, params)
    opt = optim.adamw(0.1, weight_decay=0.5, decay_mask=optim.decay_matrices)
    p, _ = opt.update(zero, opt.init(params), params)
    np.testing.assert_allclose(p["w"], 1 - 0.1 * 0.5)
    np.testing.assert_allclose(p["b"], 1.0)


def test_lr_scale_multiplies_one_leafs_step():
    # Adam's first step is lr * sign(g) per element (m_hat / sqrt(v_hat) = g / |g|), times the leaf's scale
    params = {"w": jnp.ones((2, 2)), "log_std": jnp.zeros(2)}
    grads = {"w": jnp.full((2, 2), 0.3), "log_std": jnp.array([2.0, -0.01])}
    opt = optim.adamw(0.1, lr_scale=lambda p: {"w": 1.0, "log_std": 10.0})
    p, _ = opt.update(grads, opt.init(params), params)
    np.testing.assert_allclose(p["w"], 1 - 0.1, rtol=1e-5)
    np.testing.assert_allclose(p["log_std"], [-1.0, 1.0], rtol=1e-4)


def test_clip_by_global_norm():
    tree = {"a": jnp.array([3.0, 0.0]), "b": jnp.array([[4.0]])}   # global norm 5
    clipped = optim.clip_by_global_norm(tree, 1.0)
    np.testing.assert_allclose(optim.global_norm(clipped), 1.0, rtol=1e-6)
    np.testing.assert_allclose(clipped["a"], [0.6, 0.0], rtol=1e-6)
    np.testing.assert_allclose(clipped["b"], [[0.8]], rtol=1e-6)
    same = optim.clip_by_global_norm(tree, 10.0)
    np.testing.assert_allclose(same["a"], tree["a"])
    zero = optim.clip_by_global_norm({"a": jnp.zeros(3)}, 1.0)       # no division by zero
    assert np.all(np.isfinite(zero["a"]))


def test_schedules():
    assert float(optim.constant(3e-4)(1234)) == pytest.approx(3e-4)
    lin = optim.linear(1.0, 0.0, 10)
    for step, want in [(0, 1.0), (5, 0.5), (10, 0.0), (20, 0.0)]:
        assert float(lin(step)) == pytest.approx(want)
    cos = optim.cosine(2.0, 110, warmup=10)
    for step, want in [(0, 0.0), (5, 1.0), (10, 2.0), (60, 1.0), (110, 0.0), (200, 0.0)]:
        assert float(cos(step)) == pytest.approx(want, abs=1e-6)
    assert float(jax.jit(cos)(jnp.int32(35))) == pytest.approx(1.0 + math.cos(math.pi / 4))


# --- properties of attention and normalisation -----------------------------------------------------
def test_attention_is_permutation_equivariant():
    rng = np.random.default_rng(4)
    x = jnp.asarray(rng.standard_normal((10, 32)), jnp.float32)
    perm = rng.permutation(10)
    mha = nn.MultiHeadAttention.init(jax.random.key(4), 32, 4)
    block = nn.TransformerBlock.init(jax.random.key(5), 32, 4)
    for f in (mha, block):
        np.testing.assert_allclose(f(x[perm]), f(x)[perm], rtol=1e-5, atol=1e-5)


def test_layernorm_standardises_tokens():
    x = jnp.asarray(np.random.default_rng(5).normal(3.0, 7.0, (6, 64)), jnp.float32)
    y = nn.LayerNorm.init(None, 64)(x)
    np.testing.assert_allclose(y.mean(-1), 0.0, atol=1e-5)
    np.testing.assert_allclose(y.var(-1), 1.0, rtol=1e-3)


def test_linear_conv_embedding_shapes():
    k = jax.random.key(6)
    assert nn.Linear.init(k, 5, 7)(jnp.ones((3, 5))).shape == (3, 7)
    assert nn.Conv2d.init(k, 8, 16, 3, stride=2)(jnp.ones((240, 240, 8))).shape == (120, 120, 16)
    assert nn.max_pool2d(jnp.ones((15, 15, 2))).shape == (7, 7, 2)
    assert nn.Embedding.init(k, 72, 8)(jnp.int32(71)).shape == (8,)


# --- policies -------------------------------------------------------------------------------------
def test_lite2d_tokens_at_paper_size():
    model = policy("lite2d", 240)
    maps = random_maps(np.random.default_rng(7), 240)
    P, P2, C = jax.eval_shape(model.features, maps).shape
    assert P * P2 == 225 and model.pos_embed.shape == (225, 128)
    n = nn.param_count(model)
    print(f"Lite2D params at L=240: {n}")
    assert 0 < n < 10_000_000


@pytest.mark.parametrize("name,L", [(n, L) for n in sorted(pol.POLICIES) for L in (48, 240)
                                    if not (n in ("lite2d_state_std", "lite2d_mixture", "lite2d_global",
                                             "lite2d_frontier_mixture", "lite2d_frontier_patches") and L == 240)])
def test_policies_run(name, L):    # these change only the head: L=240 as lite2d's
    model = policy(name, L)
    rng = np.random.default_rng(8)
    maps, o = random_maps(rng, L, batch=3), jnp.asarray([0, 35, 71], jnp.int32)
    head, log_std, value = apply(model, maps, o)
    mixture = pol.goal_distribution(model) is pol.PatchMixture
    assert head.shape == ((3, (L // 16) ** 2) if mixture else (3, 2))
    assert log_std.shape == (3, 2) and value.shape == (3,)
    assert all(np.all(np.isfinite(x)) for x in (head, log_std, value))
    assert jax.eval_shape(model.features, maps[0]).shape[:2] == (L // 16, L // 16)


def test_frontier_input_reads_the_frontier_edges_of_both_beliefs():
    """lite2d_frontier: its CNN reads the 8 maps and, as channels 9 and 10, the frontier edges of
    the local and of the pooled global belief (envs.reference.frontier_edges); on sparse random
    beliefs there are edges in both and the features differ from those of zeroed edge channels."""
    from envs import reference
    from envs.sensor import EXPLORED, OBSTACLE
    model = policy("lite2d_frontier", 48)
    rng = np.random.default_rng(11)
    maps = np.asarray(random_maps(rng, 48)).copy()
    for k in (0, 4):          # mostly explored free space, so the edges are a sparse set
        maps[k + 1] = rng.random((48, 48)) < 0.8
        maps[k] = rng.random((48, 48)) < 0.1
    edges = [reference.frontier_edges(maps[k + 1] * EXPLORED | maps[k] * OBSTACLE) for k in (0, 4)]
    assert all(0 < e.sum() < e.size // 2 for e in edges)
    ten = np.concatenate([maps, np.stack(edges).astype(np.uint8)])
    feats = jax.jit(model.features)(jnp.asarray(maps))
    np.testing.assert_allclose(feats, jax.jit(pol.Lite2D._features_of)(model.cnn, jnp.asarray(ten)),
                               rtol=1e-5, atol=1e-6)
    ten[8:] = 0
    assert not np.allclose(feats, jax.jit(pol.Lite2D._features_of)(model.cnn, jnp.asarray(ten)), atol=1e-4)


def test_frontier_patches_choose_only_patches_with_a_frontier():
    """lite2d_frontier_patches: the mean goal and every sampled patch hold a frontier edge cell of
    the local belief (envs.reference.frontier_edges, per 16 x 16 patch); without a frontier in the
    local map its logits are lite2d_frontier_mixture's with the same weights (nothing masked)."""
    from envs import reference
    from envs.sensor import EXPLORED, OBSTACLE
    L, P = 48, 3
    model = policy("lite2d_frontier_patches", L)
    unmasked = dataclasses.replace(model, frontier_patches=False)
    rng = np.random.default_rng(12)
    for trial in range(4):
        maps = np.zeros((8, L, L), np.uint8)
        r, c = rng.integers(0, L - 12, 2)
        maps[1, r:r + 12, c:c + 12] = 1          # one explored room: frontiers on its border only
        maps[0, r:r + 12, c] = 1                  # its west wall
        edges = reference.frontier_edges(maps[1] * EXPLORED | maps[0] * OBSTACLE)
        has = edges.reshape(P, L // P, P, L // P).any((1, 3)).reshape(-1)
        assert 0 < has.sum() < P * P
        head = np.asarray(model(jnp.asarray(maps), jnp.int32(trial))[0])
        assert has[np.argmax(head)]
        k = jax.random.categorical(jax.random.PRNGKey(trial), jnp.asarray(head), shape=(256,))
        assert has[np.asarray(k)].all()
    empty = jnp.zeros((8, L, L), jnp.uint8)
    np.testing.assert_array_equal(model(empty, jnp.int32(0))[0], unmasked(empty, jnp.int32(0))[0])


def test_vmap_equals_per_example():
    model = policy("lite2d", 48)
    rng = np.random.default_rng(9)
    maps, o = random_maps(rng, 48, batch=3), jnp.asarray([1, 2, 60], jnp.int32)
    batched = apply(model, maps, o)
    single_call = jax.jit(lambda m, x, o: m(x, o))
    for i in range(3):
        single = single_call(model, maps[i], o[i])
        for a, b in zip(batched, single):
            np.testing.assert_allclose(a[i], b, rtol=1e-5, atol=1e-6)


def test_state_std_starts_constant_then_depends_on_the_state():
    """lite2d_state_std: log_std is the learned vector at init (std_head is zero), varies with the
    observation once std_head has weights, and stays within STD_RANGE of the vector."""
    model = policy("lite2d_state_std", 48)
    rng = np.random.default_rng(10)
    maps, o = random_maps(rng, 48, batch=4), jnp.asarray([0, 9, 30, 71], jnp.int32)
    _, log_std, _ = apply(model, maps, o)
    np.testing.assert_allclose(log_std, np.broadcast_to(model.log_std, (4, 2)), atol=1e-6)
    w = 0.05 * jnp.asarray(rng.standard_normal(model.std_head.weight.shape), jnp.float32)
    moved = dataclasses.replace(model, std_head=dataclasses.replace(model.std_head, weight=w))
    _, log_std, _ = apply(moved, maps, o)
    dev = np.asarray(log_std - model.log_std)
    assert np.ptp(dev[:, 0]) > 0.1 and np.all(np.abs(dev) <= pol.STD_RANGE + 1e-6)
    plain = policy("lite2d", 48)   # the same key: every other weight as without state_std
    for a, b in zip(jax.tree.leaves(dataclasses.replace(model, std_head=None)), jax.tree.leaves(plain)):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="state_std needs attention"):
        pol.Lite2D.init(jax.random.key(0), 48, attention=False, state_std=True)


def test_make_policy_unknown_name():
    with pytest.raises(ValueError, match="lite2d_no_attention"):
        pol.make_policy("lite3d", jax.random.key(0), 48)


def test_goal_and_normal_helpers():
    u = jnp.array([[-50.0, 50.0], [0.0, 0.0]])
    goal = pol.goal_from_sample(u, 32)
    assert np.all((goal >= 0) & (goal < 32)) and np.allclose(goal[1], 16.0)
    mean, log_std = jnp.array([0.5, -1.0]), jnp.array([0.2, -0.3])
    x = jnp.array([1.0, 0.0])
    want = sum(-0.5 * ((x[i] - mean[i]) / math.exp(log_std[i])) ** 2 - log_std[i]
               - 0.5 * math.log(2 * math.pi) for i in range(2))
    assert float(pol.normal_log_prob(x, mean, log_std)) == pytest.approx(float(want), rel=1e-6)
    assert float(pol.normal_entropy(jnp.zeros(2))) == pytest.approx(1 + math.log(2 * math.pi))


# --- a tiny supervised sanity check -------------------------------------------------------------
def blob_batch(key, n, L):
    """Random discs in the 'explored' channel; target = their centroid in [-1, 1]^2."""
    kc, kr = jax.random.split(key)
    centre = jax.random.uniform(kc, (n, 2), minval=0.25 * L, maxval=0.75 * L)
    radius = jax.random.uniform(kr, (n,), minval=3.0, maxval=6.0)
    rr, cc = jnp.mgrid[:L, :L] + 0.5
    disc = ((rr - centre[:, :1, None]) ** 2 + (cc - centre[:, 1:, None]) ** 2
            <= radius[:, None, None] ** 2)
    maps = jnp.zeros((n, 8, L, L), jnp.uint8).at[:, 1].set(disc.astype(jnp.uint8))
    return maps, 2 * centre / L - 1


def test_lite2d_learns_blob_centroid():
    L = 32
    model = small_lite2d(L)
    opt = optim.adamw(optim.cosine(3e-3, 100, warmup=5), weight_decay=1e-4, max_grad_norm=1.0)

    def loss_fn(m, maps, target):
        mean, _, _ = jax.vmap(m)(maps, jnp.zeros(maps.shape[0], jnp.int32))
        return jnp.mean((mean - target) ** 2)

    @jax.jit
    def train(m, key):
        def step(carry, k):
            m, s = carry
            loss, g = jax.value_and_grad(loss_fn)(m, *blob_batch(k, 16, L))
            m, s = opt.update(g, s, m)
            return (m, s), loss
        (m, _), losses = jax.lax.scan(step, (m, opt.init(m)), jax.random.split(key, 100))
        return m, losses

    test = blob_batch(jax.random.key(11), 128, L)
    before = float(loss_fn(model, *test))
    trained, _ = train(model, jax.random.key(12))
    after = float(loss_fn(trained, *test))
    print(f"blob centroid MSE: {before:.4f} -> {after:.4f}")
    assert after < before / 10


# --- the patch mixture (lite2d_mixture's goal distribution) -----------------------------------
def mixture_log_prob_numpy(logits, log_std, u):
    """log sum_i softmax(logits)_i N(u; c_i, diag exp(log_std)^2), one example, by loops."""
    P = math.isqrt(len(logits))
    w = np.exp(logits - logits.max())
    w /= w.sum()
    total = 0.0
    for i in range(P * P):
        c = np.array([(i % P + 0.5) / P, (i // P + 0.5) / P])
        s = np.exp(log_std)
        total += w[i] * np.prod(np.exp(-0.5 * ((u - c) / s) ** 2) / (s * math.sqrt(2 * math.pi)))
    return math.log(total)


def test_patch_mixture_matches_numpy():
    rng = np.random.default_rng(11)
    logits = rng.normal(0, 2, (6, 16)).astype(np.float32)
    log_std = rng.uniform(-3, -1, (6, 2)).astype(np.float32)
    u = rng.uniform(-0.1, 1.1, (6, 2)).astype(np.float32)
    got = pol.PatchMixture.log_prob(jnp.asarray(logits), jnp.asarray(log_std), jnp.asarray(u))
    want = [mixture_log_prob_numpy(*x) for x in zip(logits, log_std, u)]
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)
    p = np.exp(logits) / np.exp(logits).sum(-1, keepdims=True)
    h = -(p * np.log(p)).sum(-1) + (log_std + 0.5 * (1 + math.log(2 * math.pi))).sum(-1)
    np.testing.assert_allclose(pol.PatchMixture.entropy(jnp.asarray(logits), jnp.asarray(log_std)), h,
                               rtol=1e-5, atol=1e-5)
    # the mode (std scale 0) is the most likely patch's centre: patch 6 of 4 x 4 is (col 2, row 1)
    one_hot = jnp.zeros(16).at[6].set(5.0)
    np.testing.assert_allclose(pol.PatchMixture.sample(None, one_hot, jnp.zeros(2), 0.0),
                               [2.5 / 4, 1.5 / 4])


def test_patch_mixture_samples_follow_its_density():
    """The share of samples in each patch equals the density's integral over it, and the density
    integrates to 1: sample and log_prob describe the same distribution."""
    rng = np.random.default_rng(12)
    logits, log_std = jnp.asarray(rng.normal(0, 1.5, 9), jnp.float32), jnp.log(jnp.array([0.12, 0.07]))
    n = 40_000
    u = jax.vmap(pol.PatchMixture.sample, (0, None, None))(jax.random.split(jax.random.key(3), n),
                                                           logits, log_std)
    g = np.linspace(-0.75, 1.75, 501)
    h = g[1] - g[0]
    xy = np.stack(np.meshgrid(g, g, indexing="xy"), -1).reshape(-1, 2)
    dens = np.exp(jax.vmap(pol.PatchMixture.log_prob, (None, None, 0))(logits, log_std, jnp.asarray(xy)))
    assert abs(dens.sum() * h * h - 1) < 1e-3
    cell = lambda v: np.clip(np.floor(v * 3), -1, 3).astype(int)   # -1 / 3: outside the map
    want = np.zeros((5, 5))
    np.add.at(want, (cell(xy[:, 1]) + 1, cell(xy[:, 0]) + 1), dens * h * h)
    got = np.zeros((5, 5))
    np.add.at(got, (cell(np.asarray(u[:, 1])) + 1, cell(np.asarray(u[:, 0])) + 1), 1.0 / n)
    np.testing.assert_allclose(got, want, atol=0.01)
    assert want[1:4, 1:4].min() > 0.005 and np.ptp(want[1:4, 1:4]) > 0.2   # every patch, not uniform


def test_untrained_mixture_spreads_goals_like_random_goals():
    """At init the patch logits are near 0 and the std half a patch: the goal density is about
    uniform over the local map (as the Normal policies' logistic std makes theirs) between the
    outer patch centres; beyond them it falls to about half at the map's edge."""
    model = policy("lite2d_mixture", 48)
    rng = np.random.default_rng(13)
    head, log_std, _ = apply(model, random_maps(rng, 48, batch=2), jnp.asarray([3, 40], jnp.int32))
    assert head.shape == (2, 9) and np.allclose(np.exp(log_std), 0.5 / 3)
    g = np.linspace(1 / 6, 5 / 6, 20)                   # between the outer patch centres
    xy = jnp.asarray(np.stack(np.meshgrid(g, g), -1).reshape(-1, 2), jnp.float32)
    dens = np.exp(jax.vmap(pol.PatchMixture.log_prob, (None, None, 0))(head[0], log_std[0], xy))
    assert 0.8 < dens.min() and dens.max() < 1.2
