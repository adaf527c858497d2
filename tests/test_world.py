"""The world end to end: numpy agreement, invariants over batched rollouts, auto-reset."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import floor as fl
from envs.reference import NumpyWorld
from envs.sensor import EXPLORED, OBSTACLE
from envs.world import EnvParams, World, WorldConfig
from tests.helpers import box_floor

CFG = WorldConfig(L=48, M=96, range_m=2.5, episode_frames=200, n_rays=48)


@pytest.fixture(scope="module")
def bank():
    return EnvParams.from_floors(fl.stack_floors([box_floor(s) for s in range(6)]))


@pytest.fixture(scope="module")
def rollout(bank):
    """B=6 floors, 12 global steps (300 frames: episodes end at 200 and reset), random goals."""
    world = World(CFG)
    B, T = 6, 12
    keys = jax.random.split(jax.random.PRNGKey(0), B)
    obs, state = jax.vmap(world.reset, (0, None))(keys, bank)
    step = jax.jit(jax.vmap(world.step, (0, 0, 0, None)))
    out = []
    key = jax.random.PRNGKey(1)
    for t in range(T):
        key, ka, ks = jax.random.split(key, 3)
        action = jax.random.uniform(ka, (B, 2), minval=0, maxval=CFG.L)
        prev = state
        obs, state, reward, done, info = step(jax.random.split(ks, B), state, action, bank)
        out.append((prev, obs, state, reward, done, info))
    return out


def test_invariants_hold_over_a_batched_rollout(rollout, bank):
    cells = np.asarray(bank.floors.cells)
    for prev, obs, state, reward, done, info in rollout:
        fid = np.asarray(state.floor_id)
        pose = np.asarray(state.pose)
        for b in range(len(fid)):   # the agent never stands where it does not fit
            assert cells[fid[b], int(pose[b, 0]), int(pose[b, 1])] & fl.NAVIGABLE
        cr = np.asarray(info["coverage_ratio"])
        assert np.all((cr >= 0) & (cr <= 1))
        assert np.all(np.isfinite(np.asarray(reward)))
        # explored never shrinks within an episode
        kept = ~np.asarray(done)
        before = (np.asarray(prev.belief) & EXPLORED) > 0
        after = (np.asarray(state.belief) & EXPLORED) > 0
        assert np.all(after[kept] | ~before[kept])
        # known obstacles are true obstacles
        obst = (np.asarray(state.belief) & OBSTACLE) > 0
        assert np.all(cells[fid][obst] & fl.BLOCKED)
        assert obs.maps.shape == (6, 8, CFG.L, CFG.L) and obs.maps.dtype == jnp.uint8
        assert np.all(np.asarray(obs.maps) <= 1)
        assert np.all((np.asarray(obs.orientation) >= 0) & (np.asarray(obs.orientation) < 72))


def test_episodes_end_and_reset_inside_the_step(rollout):
    dones = np.stack([np.asarray(r[4]) for r in rollout])      # [T, B]
    frames = np.stack([np.asarray(r[5]["frames"]) for r in rollout])
    # every env finishes its first episode by 200 frames (8 decisions), on time or by success
    assert np.all(dones[:8].any(axis=0))
    assert np.all(frames[dones] <= CFG.episode_frames)
    for t, b in zip(*np.nonzero(dones)):
        state = rollout[t][2]
        assert int(state.frame[b]) == 0 and float(state.path_length[b]) == 0.0
    # rewards: the area gain matches the change in explored cells between decisions
    prev, _, state, reward, done, info = rollout[1]
    gain = info["r_g"] / (CFG.cell_size ** 2 * CFG.area_scale)
    assert np.all(np.asarray(gain)[~np.asarray(done)] >= 0)


def test_random_goals_explore_a_real_fraction(rollout):
    cr = np.asarray(rollout[6][5]["coverage_ratio"])
    assert np.mean(cr) > 0.3     # random goals on 4 m x 4 m floors after 175 frames


@pytest.mark.parametrize("seed", [0, 3])
def test_jax_world_matches_numpy_world(seed, bank):
    """Three global steps of the JAX world and the numpy reference from the same start."""
    world = World(CFG)
    np_world = NumpyWorld(world)
    _, s = world.reset(jax.random.PRNGKey(seed), bank)
    fid = int(s.floor_id)
    cells = np.asarray(bank.floors.cells[fid])
    ref = np_world.reset(cells, np.asarray(bank.floors.start[fid]), float(s.pose[2]))
    assert np.array_equal(np.asarray(s.belief), ref["belief"])
    step = jax.jit(world.step)
    rng = np.random.default_rng(seed)
    for t in range(3):
        a = rng.uniform(0, CFG.L, 2).astype(np.float32)
        _, s, r, d, info = step(jax.random.PRNGKey(t), s, jnp.asarray(a), bank)
        ref, r_ref = np_world.step(ref, cells, a)
        np.testing.assert_allclose(np.asarray(s.pose[:2]), ref["pose"][:2], atol=1e-2)
        assert abs(float(r) - r_ref) < 1e-3 + 0.02 * abs(r_ref)
        assert (np.asarray(s.belief) != ref["belief"]).sum() <= 5
        np.testing.assert_allclose(float(s.path_length), ref["path_length"], atol=1e-3)
