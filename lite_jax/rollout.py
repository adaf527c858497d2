"""Evaluation episodes of any goal-choosing explorer (learned or not) on a fixed set of floors."""
import dataclasses

import jax
import jax.numpy as jnp

from lite_jax.explorers import frontier_cell
from lite_jax.policies import goal_action, goal_distribution


def run_episodes(world, env_params, choose_goal, key, floor_ids):
    """One full episode on each floor of ``floor_ids`` (batched), goals from
    ``choose_goal(key, obs) -> [B, 2]`` local-map goals. Returns per-env final coverage ratio,
    area (m^2), path length (m) and the coverage after every decision [T, B]."""
    curves, _ = record_episodes(world, env_params, choose_goal, key, floor_ids)
    return jax.tree.map(lambda x: x[-1], curves), curves["coverage_ratio"]


def record_episodes(world, env_params, choose_goal, key, floor_ids, n_record=0, expert=None):
    """``run_episodes`` keeping every decision (``choose_goal`` may be an oracle,
    ``explorers.ORACLES``, that also reads the states and the floors): each env's metrics after every decision
    ({name: [T, B]}, frozen once its episode has ended) and, for the first ``n_record`` envs, the
    belief, pose, global goal and path length at the reset and after every decision
    ({name: [T + 1, n, ...]}).

    The goal trace: with an ``expert`` (``explorers.EXPERTS``, ``target(maps) -> (goal, found)``)
    the metrics also hold, for every decision [T, B] (NaN once the episode has ended), the cells
    from the chosen goal to the expert's on the same observation (``expert_gap``; NaN where the
    expert finds no target), to the nearest cell of a frontier region (``frontier_gap``,
    ``explorers.frontier_cell``; NaN where there is none) and from the agent (``goal_range``,
    ``expert_range``).

    The world steps with its own episode end switched off, so that the state after the last
    decision is kept instead of being reset; an episode ends where the world's would (success or
    ``episode_frames``) and its metrics freeze there.
    """
    c = world.config
    privileged = getattr(choose_goal, "privileged", False)   # an oracle: it also reads state, params
    endless = type(world)(dataclasses.replace(
        c, episode_frames=c.episode_frames + c.frames_per_goal, success_coverage=1.0))
    B, T = floor_ids.shape[0], c.decisions_per_episode
    k_yaw, k_sense, key = jax.random.split(key, 3)
    obs, state = jax.vmap(endless.reset_to, (0, 0, 0, None))(
        jax.random.split(k_yaw, B), jax.random.split(k_sense, B), floor_ids, env_params)

    def snapshot(state):
        return {"belief": state.belief[:n_record], "pose": state.pose[:n_record],
                "goal": state.goal[:n_record], "path_length": state.path_length[:n_record]}

    def goal_trace(obs, goal, finished):
        target, found = jax.vmap(expert)(obs.maps)
        cell, on = jax.vmap(frontier_cell(world))(goal, obs.maps)
        gap = lambda a, b, ok: jnp.where(ok & ~finished, jnp.linalg.norm(a - b, axis=-1), jnp.nan)
        centre = jnp.full(2, c.L / 2)
        return {"expert_gap": gap(goal, target, found), "frontier_gap": gap(goal, cell, on),
                "goal_range": gap(goal, centre, True), "expert_range": gap(target, centre, found)}

    def body(carry, k):
        obs, state, finished, last = carry
        k_goal, k_env = jax.random.split(k)
        goal = choose_goal(k_goal, obs, state, env_params) if privileged else choose_goal(k_goal, obs)
        trace = goal_trace(obs, goal, finished) if expert is not None else {}
        obs, state, _, _, info = jax.vmap(endless.step, (0, 0, 0, None))(
            jax.random.split(k_env, B), state, goal, env_params)
        info = dict(info, success=info["coverage_ratio"] > c.success_coverage)
        last = jax.tree.map(lambda old, new: jnp.where(finished, old, new), last, info)
        done = info["success"] | (info["frames"] >= c.episode_frames)
        return (obs, state, finished | done, last), (dict(last, **trace), snapshot(state))

    first = snapshot(state)
    info0 = jax.eval_shape(lambda: jax.vmap(endless.step, (0, 0, 0, None))(
        jax.random.split(key, B), state, jnp.zeros((B, 2)), env_params)[4])
    last0 = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), info0)
    _, (curves, snaps) = jax.lax.scan(body, (obs, state, jnp.zeros(B, bool), last0),
                                      jax.random.split(key, T))
    return curves, jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), first, snaps)


def policy_goals(policy, config, std_scale=1.0):
    """A learned policy as an explorer in a world of ``config`` (its L, M): goals sampled from it
    with its std times ``std_scale`` (1: as in training; 0: its mean goal, a mixture's most likely
    patch centre)."""
    dist = goal_distribution(policy)

    def choose(key, obs):
        head, log_std, _ = jax.vmap(policy)(obs.maps, obs.orientation)
        return goal_action(policy, dist.sample(key, head, log_std, std_scale), obs, config)
    return choose
