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
from lite_jax.explorers import random_goals
from lite_jax.rollout import policy_goals, run_episodes

SHIPPED = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "lite_jax", "bundles")
NAMES = ("lite2d", "lite2d_imitation", "ans_global", "lite2d_no_frontier", "lite2d_no_attention",
         "lite2d_no_orientation")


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


N_TEST_FLOORS = 8


def short_episodes(spec, frames):
    """The bundle's world with ``frames``-frame episodes, the first 8 procedural hm3d test floors."""
    world = World(dataclasses.replace(WorldConfig(**spec["world"]), episode_frames=frames))
    params = EnvParams.from_floors(generate_split("hm3d", "test", 0, N_TEST_FLOORS, M=world.config.M))
    return world, params


@pytest.fixture(scope="module")
def random_coverage():
    """Random goals' CR after every decision [T, 8] of 600-frame episodes in the bundles' world
    (every shipped bundle trained in the same one): one run serves both bundles' frame counts."""
    _, spec = load_bundle(os.path.join(SHIPPED, "lite2d"))
    world, params = short_episodes(spec, 600)
    curve = jax.jit(lambda k: run_episodes(world, params, random_goals(world.config.L), k,
                                           jnp.arange(N_TEST_FLOORS))[1])(jax.random.PRNGKey(0))
    return np.asarray(curve), spec["world"]


@pytest.mark.parametrize("name, frames", [("lite2d", 300), ("lite2d_imitation", 600)])
def test_shipped_lite2d_beats_random_goals_on_test_floors(name, frames, random_coverage):
    """Short episodes of the bundle's world, in a fraction of the CPU time of full ones: lite2d's
    early lead is widest at 300 frames (8 test floors, seed 0: 0.694 vs 0.617; 16 floors, full
    1000-frame episodes 0.920 vs 0.838); lite2d_imitation, Nearest Frontier-like, starts slower
    (300 frames: 0.651 vs 0.617; 600: 0.883 vs 0.769; 1000: 0.958 vs 0.878). Random goals' CR at
    ``frames`` is read off one 600-frame run (decision frames / 25)."""
    policy, spec = load_bundle(os.path.join(SHIPPED, name))
    curve, random_world = random_coverage
    assert WorldConfig(**spec["world"]) == WorldConfig(**random_world), name   # the same world
    world, params = short_episodes(spec, frames)
    ev = jax.jit(lambda k: run_episodes(world, params, policy_goals(policy, world.config), k,
                                        jnp.arange(N_TEST_FLOORS))[0]["coverage_ratio"])
    cr_policy = np.asarray(ev(jax.random.PRNGKey(0)))
    cr_random = curve[frames // world.config.frames_per_goal - 1]
    assert cr_policy.mean() > cr_random.mean() + 0.05, (cr_policy, cr_random)
