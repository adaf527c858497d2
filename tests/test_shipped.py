"""The trained bundles shipped in lite_jax/bundles load, and LITE-2D beats random goals with them."""
import dataclasses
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
NAMES = ("lite2d", "ans_global", "lite2d_no_frontier", "lite2d_no_attention", "lite2d_no_orientation")


@pytest.mark.parametrize("name", NAMES)
def test_shipped_bundle_loads_and_answers(name):
    policy, spec = load_bundle(os.path.join(SHIPPED, name))
    assert spec["training"]["frames"] >= 15_000_000            # the paper's 15 M frames
    L = spec["observation"]["L"]
    assert (L, spec["observation"]["M"]) == (240, 480)
    maps = jax.random.bernoulli(jax.random.PRNGKey(0), 0.3, (8, L, L)).astype(jnp.uint8)
    mean, log_std, value = policy(maps, jnp.int32(5))
    assert mean.shape == (2,) and log_std.shape == (2,) and np.isfinite(float(value))


def test_shipped_lite2d_beats_random_goals_on_test_floors():
    """Short episodes (300 frames) of the bundle's world: where the learned policy's early lead is
    widest, in a fraction of the CPU time of full ones (8 test floors, seed 0: 0.694 vs 0.617;
    16 floors, full 1000-frame episodes 0.920 vs 0.838)."""
    policy, spec = load_bundle(os.path.join(SHIPPED, "lite2d"))
    world = World(dataclasses.replace(WorldConfig(**spec["world"]), episode_frames=300))
    n = 8
    params = EnvParams.from_floors(generate_split("hm3d", "test", 0, n, M=world.config.M))
    ids = jnp.arange(n)
    ev = jax.jit(lambda choose, k: run_episodes(world, params, choose, k, ids)[0]["coverage_ratio"],
                 static_argnums=0)
    key = jax.random.PRNGKey(0)
    cr_policy = np.asarray(ev(policy_goals(policy, world.config), key))
    cr_random = np.asarray(ev(random_goals(world.config.L), key))
    assert cr_policy.mean() > cr_random.mean() + 0.05, (cr_policy, cr_random)
