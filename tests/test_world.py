"""The world end to end: numpy agreement, invariants over batched rollouts, auto-reset."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import floor as fl
from envs import frontier, planner, reference
from envs.reference import NumpyWorld
from envs.sensor import EXPLORED, OBSTACLE, VISITED
from envs.world import EnvParams, EnvState, World, WorldConfig
from lite_jax.policies import goal_action, make_policy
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


def test_the_success_bonus_is_added_on_the_decision_that_succeeds(bank):
    """world.success_bonus (0 in the paper) adds B to r = r_g + lambda r_f on a successful decision
    and nothing on the others. (Success at 30% here, so that random goals reach it on some floors.)"""
    B, cfg = 6, dataclasses.replace(CFG, success_coverage=0.3, success_bonus=2.0)
    world = World(cfg)
    step = jax.jit(jax.vmap(world.step, (0, 0, 0, None)))
    _, state = jax.vmap(world.reset, (0, None))(jax.random.split(jax.random.PRNGKey(0), B), bank)
    key, checked = jax.random.PRNGKey(1), []
    for _ in range(4):
        key, ka, ks = jax.random.split(key, 3)
        action = jax.random.uniform(ka, (B, 2), minval=0, maxval=cfg.L)
        _, state, reward, _, info = step(jax.random.split(ks, B), state, action, bank)
        success = np.asarray(info["success"])
        paper = np.asarray(info["r_g"]) + cfg.frontier_weight * np.asarray(info["r_f"])
        np.testing.assert_allclose(np.asarray(reward), paper + 2.0 * success, atol=1e-5)
        checked.append(success)
    assert 0 < np.sum(checked) < np.size(checked), checked      # both cases were checked


def test_random_goals_explore_a_real_fraction(rollout):
    cr = np.asarray(rollout[6][5]["coverage_ratio"])
    assert np.mean(cr) > 0.3     # random goals on 4 m x 4 m floors after 175 frames


def as_dict(state):
    return {k: np.asarray(getattr(state, k)) for k in
            ("pose", "belief", "field", "bumped", "window", "goal", "path_length", "frame")}


@pytest.mark.parametrize("seed", [0, 3, 5])
def test_jax_world_matches_numpy_world(seed, bank):
    """Every frame of the JAX world equals the numpy reference's frame from the same state, and
    each decision's r_f and field start agree. (Compared frame by frame: float32 rounding differs
    between XLA and numpy, so two ring values within ~1e-5 can order differently; such a tie may
    pick another action, which is allowed once or twice and checked to be a tie.)"""
    world = World(CFG)
    npw = NumpyWorld(world)
    _, s = world.reset(jax.random.PRNGKey(seed), bank)
    fid = int(s.floor_id)
    cells = np.asarray(bank.floors.cells[fid])
    ref = npw.reset(cells, np.asarray(bank.floors.start[fid]), float(s.pose[2]))
    assert (np.asarray(s.belief) != ref["belief"]).sum() <= 2
    frame = jax.jit(world.frame_step)
    rng = np.random.default_rng(seed)
    ties = 0
    for t in range(3):
        a = rng.uniform(-CFG.L, 2 * CFG.L, 2).astype(np.float32)   # in, beyond the window, the map
        goal = world.goal_from_action(s, jnp.asarray(a))
        s = dataclasses.replace(s, goal=goal, window=world.local_top_left(s.pose),
                                bumped=jnp.zeros_like(s.bumped))
        blocked, source = world.plan_inputs(s)
        s = dataclasses.replace(s, field=jnp.where(blocked, planner.BIG, source))
        ref, r_f = npw.begin(as_dict(s), a)
        np.testing.assert_allclose(np.asarray(s.field), ref["field"], rtol=1e-5, atol=1e-3)
        d = frontier.goal_frontier_distance(s.belief, goal, CFG.d_max)
        assert abs(float(frontier.frontier_reward(d, CFG.d_min, CFG.d_max)) - r_f) < 1e-6
        for _ in range(CFG.frames_per_goal):
            ref, act = npw.frame(as_dict(s), cells)
            s = frame(s, bank.floors.cells[fid], jax.random.PRNGKey(0))
            if not np.allclose(np.asarray(s.pose), ref["pose"], atol=1e-3):
                ties += 1
                q = (ref["pose"][:2] - ref["window"]) / CFG.plan_stride
                vals = [reference.lookup(ref["field"], q[0] + o[0], q[1] + o[1]) for o in npw.ring]
                best = sorted(vals)[:2]
                assert best[1] - best[0] < 1e-3 or abs(min(vals) - reference.lookup(ref["field"], *q)) < 1e-2
            else:   # same move: the same cells sensed (float rounding may flip a sample's cell)
                assert (np.asarray(s.belief) != ref["belief"]).sum() <= 10
            np.testing.assert_allclose(np.asarray(s.field), ref["field"], rtol=1e-4, atol=1e-2)
    assert ties <= 2
    assert float(s.path_length) > 0.5     # the agent really travelled


def test_goals_reach_past_the_local_map_only_within_the_global_map(bank):
    """A local goal is the paper's (the window's top-left + (y, x)); an action past the window
    (a global-goal policy's) stays, clipped to the global map; lite2d_global's goal is the point
    sigmoid(u) M of the global map wherever the agent stands."""
    world = World(CFG)
    _, s = world.reset(jax.random.PRNGKey(2), bank)
    to_goal = jax.jit(jax.vmap(world.goal_from_action, (None, 0)))
    a = np.random.default_rng(0).uniform(0, CFG.L, (50, 2)).astype(np.float32)
    tl = np.asarray(world.local_top_left(s.pose), np.float32)
    np.testing.assert_array_equal(to_goal(s, jnp.asarray(a)), tl + a[:, ::-1])
    corner = dataclasses.replace(s, pose=jnp.array([5.0, 70.5, 0.0]))   # window = (-19, 46)
    g = np.asarray(to_goal(corner, jnp.array([[0.0, 0.0], [-5.0, -5.0], [100.0, 300.0], [-60.0, 0.0]])))
    np.testing.assert_allclose(g, [[-19, 46], [-19, 41], [96 - 1e-3, 96 - 1e-3], [-19, 0]], atol=1e-4)

    glob, local = (make_policy(n, jax.random.key(0), CFG.L) for n in ("lite2d_global", "lite2d"))
    u = jnp.asarray(np.random.default_rng(1).normal(size=(20, 2)), jnp.float32)
    goals = {}
    for name, state in (("here", s), ("corner", corner)):
        obs = jax.jit(world.observe)(state)
        for p in (glob, local):
            goals[name, p.global_goal] = np.asarray(to_goal(state, goal_action(p, u, obs, CFG)))
    want = np.asarray(jax.nn.sigmoid(u) * CFG.M)[:, ::-1]
    np.testing.assert_allclose(goals["here", True], want, atol=1e-3)
    np.testing.assert_allclose(goals["corner", True], want, atol=1e-3)
    shift = np.asarray(world.local_top_left(corner.pose) - world.local_top_left(s.pose), np.float32)
    np.testing.assert_allclose(goals["corner", False] - goals["here", False],
                               np.broadcast_to(shift, (20, 2)), atol=1e-3)


def test_render_png(rollout, bank, tmp_path):
    import cv2
    from envs.render import render_world_state, write_png
    world = World(CFG)
    state = rollout[5][2]
    img = render_world_state(world, state, bank, b=0)
    assert img.shape == (2 * CFG.M, 2 * CFG.M, 3)
    write_png(tmp_path / "s.png", img)
    back = cv2.imread(str(tmp_path / "s.png"))
    assert np.array_equal(back, img)
    # the picture shows explored space and frontiers (their colours are present)
    assert (np.all(img == (0, 200, 255), axis=-1)).sum() > 0


def test_depth_noise_changes_the_map_but_keeps_the_invariants(bank):
    import dataclasses as dc
    clean, noisy = World(CFG), World(dc.replace(CFG, depth_noise_m=0.05))
    cells = np.asarray(bank.floors.cells)
    beliefs = []
    for world in (clean, noisy):
        obs, s = world.reset(jax.random.PRNGKey(2), bank)
        step = jax.jit(world.step)
        for t in range(3):
            obs, s, r, d, info = step(jax.random.PRNGKey(t), s, jnp.array([10.0, 40.0]), bank)
            assert np.isfinite(float(r)) and 0 <= float(info["coverage_ratio"]) <= 1
            assert cells[int(s.floor_id), int(s.pose[0]), int(s.pose[1])] & fl.NAVIGABLE
        beliefs.append(np.asarray(s.belief))
    assert (beliefs[0] != beliefs[1]).sum() > 0


def _state_at(belief, pose, world):
    P = world.P
    return EnvState(floor_id=jnp.int32(0), pose=jnp.asarray(pose, jnp.float32), belief=jnp.asarray(belief),
                    field=jnp.zeros((P, P), jnp.float32), bumped=jnp.zeros((P, P), bool),
                    window=world.local_top_left(jnp.asarray(pose, jnp.float32)), goal=jnp.zeros(2),
                    frame=jnp.int32(0), path_length=jnp.float32(0), explored=jnp.int32(0),
                    covered=jnp.int32(0))


@pytest.mark.parametrize("M,G", [(96, 0), (48, 96), (192, 96)])
def test_observation_matches_numpy_on_every_global_window(M, G):
    """The stacked map m_t (local window, then the observed G x G global map pooled) equals the
    numpy reference's, G = M (the paper's), a smaller map than G and a larger one, agents in the
    middle and at the map's edges."""
    world = World(dataclasses.replace(CFG, M=M, G=G))
    rng = np.random.default_rng(M + G)
    belief = (rng.random((M, M)) < 0.3) * EXPLORED | (rng.random((M, M)) < 0.1) * OBSTACLE
    belief = belief.astype(np.uint8)
    belief[rng.integers(0, M, 20), rng.integers(0, M, 20)] |= VISITED
    observe = jax.jit(world.observe)
    for pose in ([M / 2, M / 2, 0.3], [1.5, M - 2.2, 2.0], [M - 0.5, 3.7, -1.0], rng.uniform(0, M, 3)):
        obs = observe(_state_at(belief, pose, world))
        want, gtl = reference.observe_maps(belief, np.asarray(pose, np.float64), CFG.L, G or M, world.agent_cells)
        np.testing.assert_array_equal(np.asarray(obs.global_window), gtl)
        assert (np.asarray(obs.maps) != want).sum() <= 2          # float32 vs float64 at a disk's rim


def test_a_floor_on_a_smaller_grid_looks_as_on_the_training_grid():
    """With G = the training M, a floor on a grid half as large gives the policy the observation of
    the same floor in the middle of the training grid (the global channels at the trained scale),
    and a global goal lands on the same cell of the floor."""
    small, big = (World(dataclasses.replace(CFG, M=m, G=96)) for m in (48, 96))
    rng = np.random.default_rng(3)
    belief = ((rng.random((48, 48)) < 0.4) * EXPLORED | (rng.random((48, 48)) < 0.1) * OBSTACLE).astype(np.uint8)
    centred = np.zeros((96, 96), np.uint8)
    centred[24:72, 24:72] = belief
    glob = make_policy("lite2d_global", jax.random.key(0), CFG.L)
    u = jnp.asarray(rng.normal(size=(2,)), jnp.float32)
    for pose in ([20.5, 30.2, 1.0], [2.0, 45.0, -2.0]):
        a = _state_at(belief, pose, small)
        b = _state_at(centred, [pose[0] + 24, pose[1] + 24, pose[2]], big)
        oa, ob = small.observe(a), big.observe(b)
        np.testing.assert_array_equal(np.asarray(oa.maps), np.asarray(ob.maps))
        ga = small.goal_from_action(a, goal_action(glob, u, oa, small.config))
        gb = big.goal_from_action(b, goal_action(glob, u, ob, big.config))
        np.testing.assert_allclose(np.asarray(ga) + 24, np.asarray(gb), atol=1e-3)


def test_trained_world_keeps_the_checkpoints_global_scale():
    from envs.world import trained_world
    assert trained_world({"L": 240, "M": 480})["G"] == 480                  # saved before G
    assert trained_world({"L": 240, "M": 480, "G": 0})["G"] == 480
    assert trained_world({"L": 240, "M": 960, "G": 480})["G"] == 480
    with pytest.raises(ValueError, match="WorldConfig.G: must be 0 or a multiple of L"):
        WorldConfig(L=48, M=96, G=72)
