"""The trained bundles shipped in lite_jax/bundles load, and LITE-2D beats random goals with them."""
import dataclasses
import math
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.procedural import generate_split
from envs.world import EnvParams, World, WorldConfig
from lite_jax.bundle import load_bundle
from lite_jax.rollout import policy_goals, random_goals, run_episodes

SHIPPED = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "lite_jax", "bundles")
NAMES = ("lite2d", "lite2d_imitation", "ans_global", "lite2d_no_frontier", "lite2d_no_attention", "lite2d_no_orientation")


@pytest.mark.parametrize("name", NAMES)
def test_shipped_bundle_loads_and_answers(name):
    policy, spec = load_bundle(os.path.join(SHIPPED, name))
    assert spec["training"]["frames"] >= 15_000_000            # the paper's 15 M frames
    L = spec["observation"]["L"]
    assert (L, spec["observation"]["M"]) == (240, 480)
    maps = jax.random.bernoulli(jax.random.PRNGKey(0), 0.3, (8, L, L)).astype(jnp.uint8)
    head, log_std, value = policy(maps, jnp.int32(5))
    if "logits" in spec["action"]["outputs"]:   # the patch mixture: P^2 logits
        assert head.shape[0] == round(math.sqrt(head.shape[0])) ** 2 > 1
    else:
        assert head.shape == (2,)
    assert log_std.shape == (2,) and np.isfinite(float(value)) and np.isfinite(np.asarray(head)).all()


@pytest.mark.parametrize("name, frames", [("lite2d", 300), ("lite2d_imitation", 600)])
def test_shipped_lite2d_beats_random_goals_on_test_floors(name, frames):
    """Short episodes of the bundle's world, in a fraction of the CPU time of full ones: lite2d's
    early lead is widest at 300 frames (8 test floors, seed 0: 0.694 vs 0.617; 16 floors, full
    1000-frame episodes 0.920 vs 0.838); lite2d_imitation, Nearest Frontier-like, starts slower
    (300 frames: 0.651 vs 0.617; 600: 0.883 vs 0.769; 1000: 0.958 vs 0.878)."""
    policy, spec = load_bundle(os.path.join(SHIPPED, name))
    world = World(dataclasses.replace(WorldConfig(**spec["world"]), episode_frames=frames))
    n = 8
    params = EnvParams.from_floors(generate_split("hm3d", "test", 0, n, M=world.config.M))
    ids = jnp.arange(n)
    ev = jax.jit(lambda choose, k: run_episodes(world, params, choose, k, ids)[0]["coverage_ratio"],
                 static_argnums=0)
    key = jax.random.PRNGKey(0)
    cr_policy = np.asarray(ev(policy_goals(policy, world.config), key))
    cr_random = np.asarray(ev(random_goals(world.config.L), key))
    assert cr_policy.mean() > cr_random.mean() + 0.05, (cr_policy, cr_random)
