"""PPO, checkpoints and configs."""
import dataclasses
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lite_jax import checkpoint, training
from lite_jax.config import load_config
from lite_jax.optim import adamw
from lite_jax.policies import Lite2D, make_policy
from lite_jax.ppo import PPOConfig, gae, init_train_state, make_update
from envs.world import World
from tests.helpers import GoalBandit


def learn_goal_bandit(policy, iterations, L=16):
    """PPO on the GoalBandit at L: the mean reward of every iteration, and the final state. Two
    epochs of two minibatches: on CPU the update's loops are unrolled, so its compile grows with
    epochs x minibatches."""
    env = GoalBandit()
    env.config = dataclasses.replace(env.config, L=L)
    cfg = PPOConfig(num_envs=64, num_steps=4, epochs=2, minibatches=2, ent_coef=0.0)
    opt = adamw(3e-3, max_grad_norm=1.0)
    ts = init_train_state(env, policy, opt, None, cfg, jax.random.PRNGKey(1))
    update = jax.jit(make_update(env, opt, cfg))
    rewards = []
    for _ in range(iterations):
        ts, m = update(ts, None)
        rewards.append(float(m["reward"]))
    return rewards, ts


def test_ppo_learns_a_tiny_task():
    rewards, ts = learn_goal_bandit(make_policy("ans_global", jax.random.PRNGKey(0), 16, hidden=64), 25)
    assert np.mean(rewards[:3]) < -0.35
    assert np.mean(rewards[-5:]) > np.mean(rewards[:3]) + 0.15   # clearly learned where the target is
    assert int(ts.frames) == 25 * 64 * 4


def test_ppo_learns_a_tiny_task_with_the_patch_mixture():
    """lite2d_mixture's goal distribution end to end: the mixture log-density's gradient moves
    the patch logits to the target's patch (4 patches at L=32)."""
    policy = Lite2D.init(jax.random.PRNGKey(0), 32, channels=(8, 16, 16, 32), d=32, depth=1, heads=2,
                         hidden=32, mixture=True)
    rewards, _ = learn_goal_bandit(policy, 15, L=32)
    assert np.mean(rewards[:3]) < -0.3
    assert np.mean(rewards[-5:]) > np.mean(rewards[:3]) + 0.1, rewards


def test_ppo_imitates_an_expert_where_it_finds_a_goal(monkeypatch):
    """ppo.imitate: the expert's goal's log-likelihood pulls the goals to it against the reward
    (the bandit pays for its target, the expert always says the corner cell (3, 3)); where the
    expert finds nothing the update is PPO's alone."""
    from lite_jax import explorers
    found = {"corner": True, "nowhere": False}
    for name, ok in found.items():
        monkeypatch.setitem(explorers.EXPERTS, name, lambda world, ok=ok: lambda maps: (
            jnp.array([3.5, 3.5]), jnp.bool_(ok)))
    env, opt = GoalBandit(), adamw(3e-3, max_grad_norm=1.0)
    policy = make_policy("ans_global", jax.random.PRNGKey(0), 16, hidden=32)

    def train(iterations, **kw):
        cfg = PPOConfig(**{**dict(num_envs=32, num_steps=4, epochs=2, minibatches=2, ent_coef=0.0), **kw})
        ts = init_train_state(env, policy, opt, None, cfg, jax.random.PRNGKey(1))
        update = jax.jit(make_update(env, opt, cfg))
        for _ in range(iterations):
            ts, m = update(ts, None)
        mean, _, _ = jax.vmap(ts.policy)(ts.obs.maps, ts.obs.orientation)
        return ts, m, jax.nn.sigmoid(mean) * 16
    # a schedule longer than any run (past int32: the coefficient stays at imitate_coef)
    _, m, goals = train(20, imitate="corner", imitate_coef=5.0, imitate_frames=10 ** 12)
    assert float(m["imitate_coef"]) == pytest.approx(5.0) and float(m["expert_found"]) == 1.0
    assert float(jnp.abs(goals - 3.5).max()) < 1.5, goals          # at the expert's corner, not the targets
    one = dict(epochs=1, minibatches=1)   # one minibatch step is enough to compare the updates
    ts_none, m, _ = train(1, imitate="nowhere", imitate_frames=10 ** 6, **one)
    assert float(m["imitation_nll"]) == 0.0
    ts_ppo, _, _ = train(1, **one)
    for a, b in zip(jax.tree.leaves(ts_none.policy), jax.tree.leaves(ts_ppo.policy)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # a privileged expert (explorers.PRIVILEGED_EXPERTS) reads the state its observation shows: it
    # finds a goal only where the state's target is the cell the maps light
    monkeypatch.setitem(explorers.PRIVILEGED_EXPERTS, "teacher", lambda world: lambda maps, state, params: (
        state.target + 0.5, maps[1, state.target[1], state.target[0]] == 1))
    _, m, _ = train(1, imitate="teacher", imitate_frames=10 ** 6, **one)
    assert float(m["expert_found"]) == 1.0 and np.isfinite(float(m["imitation_nll"]))
    with pytest.raises(ValueError, match="PPOConfig.imitate: unknown expert 'bogus'; valid: '' \\(none\\), nearest"):
        PPOConfig(imitate="bogus", imitate_frames=1)
    with pytest.raises(ValueError, match="PPOConfig.imitate_frames: must be > 0"):
        PPOConfig(imitate="nearest_frontier")


def test_ppo_learns_as_the_fallback_of_an_expert(monkeypatch):
    """ppo.fallback_for: the world takes the expert's goal where it finds one, the policy's
    elsewhere, and only the policy's decisions enter its loss. An expert that finds every target
    leaves a zero reward and no policy loss; one that finds the left half's (saying the corner)
    leaves the policy the right half, where its goals move; one that finds none leaves PPO's update."""
    from lite_jax import explorers
    L = 16
    target = lambda maps: jnp.stack([jnp.argmax(maps[1].max(0)), jnp.argmax(maps[1].max(1))]) + 0.5
    experts = {"oracle": lambda maps: (target(maps), jnp.bool_(True)),
               "left": lambda maps: (jnp.array([3.5, 3.5]), target(maps)[0] < L // 2),
               "nowhere": lambda maps: (jnp.zeros(2), jnp.bool_(False))}
    for name, e in experts.items():
        monkeypatch.setitem(explorers.EXPERTS, name, lambda world, e=e: e)
    env, opt = GoalBandit(), adamw(3e-3, max_grad_norm=1.0)
    policy = make_policy("ans_global", jax.random.PRNGKey(0), L, hidden=32)

    def train(iterations, **kw):
        cfg = PPOConfig(**{**dict(num_envs=32, num_steps=4, epochs=2, minibatches=2, ent_coef=0.0), **kw})
        ts = init_train_state(env, policy, opt, None, cfg, jax.random.PRNGKey(1))
        update = jax.jit(make_update(env, opt, cfg))
        ms = []
        for _ in range(iterations):
            ts, m = update(ts, None)
            ms.append({k: float(v) for k, v in m.items()})
        return ts, ms
    one = dict(epochs=1, minibatches=1)   # one minibatch step is enough where only the plumbing is tested
    _, (m,) = train(1, fallback_for="oracle", **one)
    assert m["reward"] == 0.0 and m["own_decisions"] == 0.0 and m["policy_loss"] == 0.0, m
    ts, ms = train(10, fallback_for="left")
    assert 0.3 < np.mean([m["own_decisions"] for m in ms]) < 0.7   # targets are drawn over both halves
    t = jnp.stack(jnp.meshgrid(jnp.arange(2, L - 2), jnp.arange(2, L - 2)), -1).reshape(-1, 2)
    obs = jax.vmap(env._obs)(t)
    mean_x = lambda p: float(jax.nn.sigmoid(jax.vmap(p)(obs.maps, obs.orientation)[0][:, 0]).mean()) * L
    assert abs(mean_x(policy) - L / 2) < 1 and mean_x(ts.policy) > 0.7 * L, (mean_x(policy), mean_x(ts.policy))
    ts_none, (m,) = train(1, fallback_for="nowhere", **one)
    assert m["own_decisions"] == 1.0
    ts_ppo, _ = train(1, **one)
    for a, b in zip(jax.tree.leaves(ts_none.policy), jax.tree.leaves(ts_ppo.policy)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-7)
    with pytest.raises(ValueError,
                       match="PPOConfig.fallback_for: unknown expert 'bogus'; valid: '' \\(none\\), nearest"):
        PPOConfig(fallback_for="bogus")
    with pytest.raises(ValueError, match="PPOConfig.imitate: 'nearest_frontier' with fallback_for='nearest_frontier'"):
        PPOConfig(fallback_for="nearest_frontier", imitate="nearest_frontier", imitate_frames=1)


@dataclasses.dataclass(frozen=True)
class _SnapCfg:       # the GoalBandit's, with a robot one cell across (its lone target cell is a frontier region)
    L: int = 16
    M: int = 16
    frames_per_goal: int = 1
    agent_radius: float = 0.02
    cell_size: float = 0.05


def test_snap_hands_the_world_the_nearest_frontier_cell():
    """ppo.snap: every sampled goal reaches the world moved onto the nearest frontier region, here
    the bandit's target cell, so every reward is 0 from the first rollout (sampled goals score
    about -0.52, never exactly 0)."""
    env, opt = GoalBandit(), adamw(3e-3)
    env.config = _SnapCfg()
    policy = make_policy("ans_global", jax.random.PRNGKey(0), 16, hidden=32)
    cfg = PPOConfig(num_envs=32, num_steps=2, epochs=1, minibatches=1, snap=True)
    ts = init_train_state(env, policy, opt, None, cfg, jax.random.PRNGKey(1))
    _, m = jax.jit(make_update(env, opt, cfg))(ts, None)
    assert float(m["reward"]) == 0.0 and float(m["goal_dist"]) > 0.0


@dataclasses.dataclass(frozen=True)
class _BiasCfg(_SnapCfg):   # cells 0.5 m: Nearest Frontier's 0.5 m minimum is one cell
    cell_size: float = 0.5
    plan_stride: int = 1


def test_snap_bias_hands_the_world_the_goal_biased_frontier_cell(monkeypatch):
    """ppo.snap_bias A: goals go through explorers.snap_goals(world, A) (the bandit's lone target
    cell, reachable through unknown space); snap and snap_bias at once is refused."""
    from envs import floor as fl
    from lite_jax import explorers
    biases, snap_goals = [], explorers.snap_goals
    monkeypatch.setattr(explorers, "snap_goals",
                        lambda world, bias=None: biases.append(bias) or snap_goals(world, bias))
    env, opt = GoalBandit(), adamw(3e-3)
    env.config, env.P, env.plan_offsets = _BiasCfg(), 16, fl.disk_offsets(0)
    policy = make_policy("ans_global", jax.random.PRNGKey(0), 16, hidden=32)
    cfg = PPOConfig(num_envs=32, num_steps=2, epochs=1, minibatches=1, snap_bias=0.3)
    ts = init_train_state(env, policy, opt, None, cfg, jax.random.PRNGKey(1))
    _, m = jax.jit(make_update(env, opt, cfg))(ts, None)
    assert biases == [0.3]
    # sampled goals score about -0.52; a target on the agent's own cell is no Nearest Frontier cell (it stays)
    assert float(m["reward"]) > -0.05 and float(m["goal_dist"]) > 0.0
    with pytest.raises(ValueError, match="PPOConfig.snap_bias: 0.3 with snap=True: two snaps"):
        PPOConfig(snap=True, snap_bias=0.3)
    with pytest.raises(ValueError, match="PPOConfig.snap_bias: expected a finite number"):
        PPOConfig(snap_bias=float("nan"))


def test_a_goal_distribution_inverts_its_squash():
    """sample_of_goal: the u of a goal maps back to that goal (the expert's target for imitation)."""
    from lite_jax.policies import PatchMixture, SquashedNormal
    goal = jnp.asarray(np.random.default_rng(0).uniform(0.5, 239.5, (64, 2)), jnp.float32)
    for dist in (SquashedNormal, PatchMixture):
        np.testing.assert_allclose(np.asarray(dist.goal(dist.sample_of_goal(goal, 240), 240)),
                                   np.asarray(goal), rtol=0, atol=2e-3)


def gae_numpy(reward, value, done, truncated, final_value, last_value, gamma, lam):
    """Per env: a time-limited step's return is r + gamma V(its last observation); a terminal one's r."""
    adv, a, nxt = np.zeros_like(reward), 0.0, last_value
    for t in reversed(range(len(reward))):
        if done[t]:
            target, a = reward[t] + gamma * (final_value if truncated[t] else 0.0), 0.0
        else:
            target = reward[t] + gamma * nxt
        a = target - value[t] + gamma * lam * a
        adv[t], nxt = a, value[t]
    return adv, adv + value


def test_gae_bootstraps_time_limits_as_numpy_does():
    rng = np.random.default_rng(0)
    T, B = 12, 5
    r, v = rng.normal(size=(T, B)).astype(np.float32), rng.normal(size=(T, B)).astype(np.float32)
    last, final = rng.normal(size=B).astype(np.float32), rng.normal(size=B).astype(np.float32)
    done = rng.random((T, B)) < 0.3
    truncated = done & (rng.random((T, B)) < 0.5)
    boot = np.where(truncated, final[None], 0.0).astype(np.float32)
    adv, ret = gae(r, v, done, boot, last, 0.99, 0.95)
    for b in range(B):
        ref_adv, ref_ret = gae_numpy(r[:, b], v[:, b], done[:, b], truncated[:, b], final[b], last[b], 0.99, 0.95)
        np.testing.assert_allclose(np.asarray(adv)[:, b], ref_adv, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(np.asarray(ret)[:, b], ref_ret, rtol=1e-5, atol=1e-5)
    # a time limit's one-step return is r + gamma V(last observation), a terminal state's r
    _, ret1 = gae(r, v, np.ones_like(done), boot, last, 0.99, 0.0)
    np.testing.assert_allclose(np.asarray(ret1), r + 0.99 * boot, rtol=1e-5, atol=1e-5)
    assert truncated.any() and (done & ~truncated).any()


def test_a_rollout_bootstraps_the_time_limit_from_the_last_observation():
    """The world's time limit (info "truncated") is not a terminal state: a one-decision episode
    that always ends at its frame budget gets returns r + gamma V(last obs), so the value learns
    the discounted sum (-> r / (1 - gamma) for a constant reward), not r."""
    class TimeLimited(GoalBandit):
        def transition(self, key, state, action, params):
            obs, state, _, done, info = super().transition(key, state, action, params)
            return obs, state, jnp.float32(1.0), done, dict(info, truncated=params)
    env, opt = TimeLimited(), adamw(3e-3, max_grad_norm=10.0)
    policy = make_policy("ans_global", jax.random.PRNGKey(0), 16, hidden=16)
    cfg = PPOConfig(num_envs=8, num_steps=4, epochs=2, minibatches=1, gamma=0.5, gae_lambda=1.0)
    update = jax.jit(make_update(env, opt, cfg))
    values = {}
    for truncated in (False, True):
        ts = init_train_state(env, policy, opt, None, cfg, jax.random.PRNGKey(1))
        for _ in range(15):
            ts, _ = update(ts, jnp.bool_(truncated))
        values[truncated] = float(jax.vmap(ts.policy)(ts.obs.maps, ts.obs.orientation)[2].mean())
    # reward 1 per step: terminal -> V = 1; time limit -> V = 1 / (1 - 0.5) = 2
    assert abs(values[False] - 1.0) < 0.25 and values[True] > 1.5, values


def test_success_continues_changes_the_update_only_after_successes():
    """ppo.success_continues bootstraps through episode ends that are successes, so the update
    differs exactly when the task reports them (here the env params say whether it does: one
    program per setting for both)."""
    class Bandit(GoalBandit):
        def transition(self, key, state, action, params):
            out = super().transition(key, state, action, params)
            return out[:4] + (dict(out[4], success=params),)
    env, opt = Bandit(), adamw(1e-3, max_grad_norm=1.0)
    policy = make_policy("ans_global", jax.random.PRNGKey(0), 16, hidden=16)
    leaves = {}
    for cont in (False, True):
        cfg = PPOConfig(num_envs=8, num_steps=2, epochs=1, minibatches=1, success_continues=cont)
        ts = init_train_state(env, policy, opt, None, cfg, jax.random.PRNGKey(1))
        update = jax.jit(make_update(env, opt, cfg))
        for success in (False, True):
            leaves[cont, success] = jax.tree.leaves(update(ts, jnp.bool_(success))[0].policy)
    same = lambda success: all(np.array_equal(np.asarray(a), np.asarray(b))
                               for a, b in zip(leaves[False, success], leaves[True, success]))
    assert same(False) and not same(True)


def test_checkpoint_round_trips_exactly(tmp_path):
    pol = make_policy("lite2d", jax.random.PRNGKey(3), 32)
    path = str(tmp_path / "p.npz")
    checkpoint.save(path, pol, {"policy": "lite2d"})
    back, meta = checkpoint.load(path, make_policy("lite2d", jax.random.PRNGKey(4), 32))
    assert meta == {"policy": "lite2d"}
    for a, b in zip(jax.tree.leaves(pol), jax.tree.leaves(back)):
        assert a.dtype == b.dtype and np.array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(ValueError, match="does not match"):
        checkpoint.load(path, make_policy("ans_global", jax.random.PRNGKey(0), 32))


def test_config_errors_name_the_key(tmp_path):
    cfg = load_config(None, ["world.L=60", "ppo.num_envs=4", "train.policy=ans_global"])
    assert cfg["world"].L == 60 and cfg["ppo"].num_envs == 4 and cfg["train"].policy == "ans_global"
    with pytest.raises(ValueError, match="world.bogus"):
        load_config(None, ["world.bogus=1"])
    with pytest.raises(ValueError, match="ppo.num_envs"):
        load_config(None, ["ppo.num_envs=many"])
    with pytest.raises(ValueError, match="WorldConfig.L: L=100 does not fit M=480"):
        load_config(None, ["world.L=100"])
    with pytest.raises(ValueError, match=r"TrainConfig.eval_floors: must be >= 0"):
        load_config(None, ["train.eval_floors=-1"])
    with pytest.raises(ValueError, match=r"TrainConfig.log_std_lr: must be >= 0 \(got -0.1\)"):
        load_config(None, ["train.log_std_lr=-0.1"])
    with pytest.raises(ValueError, match=r"PPOConfig.oracle_reveal_m / oracle_path_offset_m: .* got -1.0 / 1.0"):
        load_config(None, ["ppo.oracle_reveal_m=-1", "ppo.imitate=oracle_frontier", "ppo.imitate_frames=1"])
    with pytest.raises(ValueError,
                       match=r"3.0 / 1.0 are imitate=oracle_frontier's constants; imitate is 'nearest_frontier'"):
        load_config(None, ["ppo.oracle_reveal_m=3", "ppo.imitate=nearest_frontier", "ppo.imitate_frames=1"])
    p = tmp_path / "c.yaml"
    p.write_text("trian:\n  policy: x\n")
    with pytest.raises(ValueError, match="unknown section 'trian'"):
        load_config(str(p))


TINY = ["world.L=48", "world.M=240", "world.episode_frames=100", "world.n_rays=32",
        "ppo.num_envs=2", "ppo.num_steps=2", "ppo.epochs=1", "ppo.minibatches=1",
        "train.floors=4", "train.refresh_every=2", "train.eval_floors=2", "train.checkpoint_every=1"]


def test_a_bank_refresh_keeps_every_running_episode_on_its_floor():
    """train.py's refresh swaps in never-seen floors for new episodes, while each env's running
    episode keeps its true map (before, its floor id named another floor of the new bank)."""
    cfg = load_config(None, TINY + ["ppo.num_envs=6"])
    wc, tc = cfg["world"], cfg["train"]
    world = World(wc)
    index = training.initial_bank_index(tc, 6)
    old = training.floor_bank(tc, world, index)
    reset = jax.jit(jax.vmap(world.reset, (0, None)))   # one program for both banks
    _, state = reset(jax.random.split(jax.random.PRNGKey(0), 6), old)
    new_index, slots = training.refresh_bank(tc, tc.refresh_every, index, state.floor_id)
    new = training.floor_bank(tc, world, new_index)
    before = np.asarray(old.floors.cells)[np.asarray(state.floor_id)]
    np.testing.assert_array_equal(np.asarray(new.floors.cells)[slots], before)
    assert not set(new_index[:tc.floors]) & set(index[:tc.floors])   # new episodes: never-seen floors
    drawn = np.concatenate([reset(jax.random.split(jax.random.PRNGKey(k), 6), new)[1].floor_id
                            for k in range(1, 5)])
    assert drawn.max() < tc.floors and len(set(drawn.tolist())) > 1


def test_killed_and_resumed_run_matches_an_uninterrupted_one(tmp_path):
    """The default recipe (configs/default.yaml: lite2d_mixture, the oracle imitated) at the tiny
    world, over three iterations of 100 frames, across a bank refresh: the resumed run continues
    the imitation coefficient's schedule (it follows the frames done) and its running episodes'
    floors, and its final.json carries the verdict."""
    import train
    full, part = str(tmp_path / "full"), str(tmp_path / "part")
    no_check = ["train.eval_floors=0",   # the final comparison runs once, after the resume
                "ppo.imitate_frames=300"]
    train.main(["--run-dir", full] + TINY + no_check + ["train.iterations=3"])
    train.main(["--run-dir", part] + TINY + no_check + ["train.iterations=2"])   # "killed" after 2
    train.main(["--resume", part, "train.iterations=3", "train.eval_floors=2"])
    assert not os.path.exists(full + "/final.json")
    final = json.load(open(part + "/final.json"))   # the held-out comparison ran once
    assert 0 < final["coverage_policy"] <= 1 and 0 < final["coverage_random"] <= 1
    assert final["verdict"] in ("above", "level", "below") and final["floors"] == 2
    d = np.subtract(final["per_floor"]["policy"], final["per_floor"]["random"])
    np.testing.assert_allclose([final["margin"], final["standard_error"]], [d.mean(), d.std(ddof=1) / np.sqrt(2)])
    assert 0 < final["coverage_initial"] <= 1 and final["seconds"] > 0
    assert json.load(open(part + "/config.json"))["train"]["policy"] == "lite2d_mixture"   # the default's
    a, _ = checkpoint.load(full + "/state.npz", checkpoint_like(full))
    b, _ = checkpoint.load(part + "/state.npz", checkpoint_like(full))
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        assert np.array_equal(np.asarray(x), np.asarray(y))
    lines = [json.loads(l) for l in open(part + "/metrics.jsonl").read().splitlines()]
    assert [int(m["iteration"]) for m in lines] == [1, 2, 3]
    np.testing.assert_allclose([m["imitate_coef"] for m in lines], [1, 2 / 3, 1 / 3], rtol=1e-6)
    assert all(np.isfinite(m["imitation_nll"]) and 0 <= m["expert_found"] <= 1 for m in lines)


def test_a_diverging_run_stops_and_keeps_its_last_good_checkpoint(tmp_path):
    """A learning rate of 1e30 blows the weights up after the first iteration: train.py stops at the
    first non-finite loss or parameter with a message naming it, and what it saved loads (finite)."""
    import train
    run = str(tmp_path / "run")
    with pytest.raises(SystemExit, match=r"train.py: iteration \d+: .* training diverged"):
        train.main(["--run-dir", run] + TINY + ["train.iterations=3", "train.lr=1e30", "train.max_grad_norm=1e30",
                                                "train.eval_floors=0"])
    assert not os.path.exists(run + "/final.json")
    if os.path.exists(run + "/policy.npz"):   # iteration 1's weights, if they were still finite
        cfg = json.load(open(run + "/config.json"))
        checkpoint.load(run + "/policy.npz", make_policy(cfg["train"]["policy"], jax.random.PRNGKey(0),
                                                         cfg["world"]["L"]))


def test_the_curve_counts_each_ended_episode_once(tmp_path):
    """final.json's first / last tenth: an iteration where one quick success ended weighs one
    episode, not as much as one where sixteen did (early iterations end only successes), and a
    tenth spans at least the iterations of one episode."""
    rows = [(0, float("nan")), (1, 0.96), (16, 0.72)] + [(4, 0.8)] * 27 + [(8, 0.9), (2, 0.6), (6, 0.85)]
    (tmp_path / "m.jsonl").write_text("".join(json.dumps({"episodes": e, "episode_coverage": c}) + "\n"
                                              for e, c in rows))
    t = training.curve_tenths(str(tmp_path / "m.jsonl"))   # 33 iterations: tenths of 3
    np.testing.assert_allclose(t["episode_coverage_first_tenth"], (0.96 + 16 * 0.72) / 17)
    np.testing.assert_allclose(t["episode_coverage_last_tenth"], (8 * 0.9 + 2 * 0.6 + 6 * 0.85) / 16)
    t = training.curve_tenths(str(tmp_path / "m.jsonl"), 4)   # an episode takes 4 iterations
    np.testing.assert_allclose(t["episode_coverage_first_tenth"], (0.96 + 16 * 0.72 + 4 * 0.8) / 21)
    np.testing.assert_allclose(t["episode_coverage_last_tenth"], (4 * 0.8 + 8 * 0.9 + 2 * 0.6 + 6 * 0.85) / 20)


def test_annealed_goal_std_schedule_and_its_errors():
    """train.goal_std_final: geometric from the first iteration's std to the last's, and Adam
    leaves log_std alone (a run that follows it: the fine-tuning test below)."""
    from lite_jax.config import TrainConfig
    assert training.annealed_goal_std(TrainConfig(iterations=5, goal_std_final=0.5), 3, 2.0) == pytest.approx(1.0)
    policy = make_policy("lite2d", jax.random.PRNGKey(0), 48)
    assert training.log_std_lr_scale(TrainConfig(lr=1e-4, goal_std_final=0.5))(policy).log_std == 0.0
    with pytest.raises(ValueError, match="TrainConfig.log_std_lr: an annealed goal std"):
        TrainConfig(goal_std_final=0.5, log_std_lr=1e-3)
    with pytest.raises(ValueError, match=r"TrainConfig.goal_std_final: must be >= 0"):
        TrainConfig(goal_std_final=-1.0)


def test_a_run_fine_tunes_another_runs_weights_with_an_annealed_goal_std(tmp_path, caplog):
    """train.init_from: the run starts from the given run's policy (at lr 1e-9 it ends on those
    weights, leaf for leaf, far from another init); goal_std > 0 resets only the goal std; another
    policy, L or G is refused naming the file. The same run anneals the goal std
    (train.goal_std_final): every rollout samples at the scheduled std and the saved log_std is
    the last one's, untouched by Adam (one run for both: each train.py run compiles its update),
    and its update is compiled once, not again when the annealed log_std comes committed."""
    import train
    from envs.pytree import replace
    from envs.world import WorldConfig
    from lite_jax.config import TrainConfig, to_dict
    src, ft = str(tmp_path / "src"), str(tmp_path / "ft")
    cfg = to_dict(load_config(None, TINY))   # a run's policy.npz, as train.py writes it (other weights)
    a = make_policy("lite2d", jax.random.PRNGKey(7), 48)
    checkpoint.save(src + "/policy.npz", a, {"policy": "lite2d", "iteration": 1, "frames": 100, "config": cfg})
    with jax.log_compiles(), caplog.at_level("WARNING"):
        train.main(["--run-dir", ft] + TINY + ["train.iterations=2", "train.eval_floors=0", "train.lr=1e-9",
                                               f"train.init_from={src}", "train.goal_std_final=0.5",
                                               "train.policy=lite2d"])
    compiles = [m for m in (r.getMessage() for r in caplog.records)   # compiled, or read from the cache
                if m.startswith("Finished XLA compilation of jit(update)") or "cache hit for 'jit_update'" in m]
    assert len(compiles) == 1, compiles
    like = make_policy("lite2d", jax.random.PRNGKey(0), 48)   # another init
    b, _ = checkpoint.load(ft + "/policy.npz", like)
    for x, y, z in zip(jax.tree.leaves(replace(a, log_std=b.log_std)), jax.tree.leaves(b), jax.tree.leaves(like)):
        np.testing.assert_allclose(np.asarray(y), np.asarray(x), rtol=0, atol=1e-6)
    std = [json.loads(line)["goal_std"] for line in open(ft + "/metrics.jsonl")]
    np.testing.assert_allclose(std, [float(np.exp(a.log_std).mean()), 0.5], rtol=1e-5)
    np.testing.assert_allclose(np.exp(b.log_std), 0.5, rtol=1e-6)
    assert max(float(jnp.abs(x - z).max()) for x, z in zip(jax.tree.leaves(a), jax.tree.leaves(like))) > 0.01
    wc = WorldConfig(L=48, M=240)
    p = training.initial_policy(TrainConfig(init_from=src, goal_std=0.25), wc, jax.random.PRNGKey(0))
    np.testing.assert_allclose(np.exp(np.asarray(p.log_std)), 0.25, rtol=1e-6)
    for x, y in zip(jax.tree.leaves(replace(p, log_std=a.log_std)), jax.tree.leaves(a)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    for tc, w, msg in ((TrainConfig(init_from=src, policy="ans_global"), wc, "holds a 'lite2d' policy; this run "
                        "trains train.policy='ans_global'"),
                       (TrainConfig(init_from=src), WorldConfig(L=80, M=240),
                        "trained at L=48; this run observes L=80"),
                       (TrainConfig(init_from=src), WorldConfig(L=48, M=480),
                        "trained at G=240; this run observes G=480"),
                       (TrainConfig(init_from=str(tmp_path / "none")), wc, "none does not exist")):
        with pytest.raises(ValueError, match="train.init_from: .*" + msg):
            training.initial_policy(tc, w, jax.random.PRNGKey(0))


def checkpoint_like(run_dir):
    """A TrainState of the run's shapes, to load a state checkpoint into."""
    from envs.world import EnvParams, World
    from lite_jax.config import load_config
    from envs.procedural import generate_split
    saved = json.load(open(run_dir + "/config.json"))
    cfg = load_config(None, [f"{s}.{k}={json.dumps(v)}" for s, d in saved.items() for k, v in d.items()])
    world = World(cfg["world"])
    params = EnvParams.from_floors(generate_split("small", "train", 0, 2, M=cfg["world"].M))
    pol = make_policy(cfg["train"].policy, jax.random.PRNGKey(0), cfg["world"].L)
    return init_train_state(world, pol, adamw(1e-3), params, cfg["ppo"], jax.random.PRNGKey(0))


def test_every_shipped_config_loads_and_variants_inherit(tmp_path):
    import glob
    import os
    root = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "configs")
    paper = load_config(os.path.join(root, "lite2d.yaml"))
    for path in glob.glob(os.path.join(root, "*.yaml")):
        cfg = load_config(path)
        if "lite2d_imitation" in path:   # the paper's setting, plus the oracle's imitation
            assert (cfg["world"], cfg["train"].policy) == (paper["world"], "lite2d_mixture"), path
            assert dataclasses.replace(cfg["ppo"], imitate="", imitate_frames=0) == paper["ppo"], path
            assert cfg["ppo"].imitate == "oracle_frontier" and cfg["ppo"].imitate_frames > 0
        elif "lite2d" in path or "ans_global" in path:   # the paper's setting, one change at most
            assert (cfg["world"].L, cfg["world"].M, cfg["ppo"]) == (240, 480, paper["ppo"]), path
    assert load_config(os.path.join(root, "ans_global.yaml"))["train"].policy == "ans_global"
    assert load_config(os.path.join(root, "lite2d_no_frontier.yaml"))["world"].frontier_weight == 0
    (tmp_path / "child.yaml").write_text("base: missing.yaml\n")
    with pytest.raises(OSError):
        load_config(str(tmp_path / "child.yaml"))
    (tmp_path / "bad.yaml").write_text("base: 3\n")
    with pytest.raises(ValueError, match="base: expected the path"):
        load_config(str(tmp_path / "bad.yaml"))


def test_log_std_lr_scales_only_the_goal_std():
    from lite_jax.config import TrainConfig
    policy = make_policy("lite2d", jax.random.PRNGKey(0), 32)
    assert training.log_std_lr_scale(TrainConfig(lr=1e-4)) is None
    scale = training.log_std_lr_scale(TrainConfig(lr=1e-4, log_std_lr=1e-3))(policy)
    leaves = jax.tree_util.tree_leaves(scale)
    assert len(leaves) == len(jax.tree_util.tree_leaves(policy))
    assert scale.log_std == pytest.approx(10.0) and sorted(set(leaves)) == [1.0, pytest.approx(10.0)]
    assert leaves.count(1.0) == len(leaves) - 1
