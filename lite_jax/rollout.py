"""Evaluation episodes of any goal-choosing explorer (learned or not) on a fixed set of floors."""
import jax
import jax.numpy as jnp


def run_episodes(world, env_params, choose_goal, key, floor_ids):
    """One full episode on each floor of ``floor_ids`` (batched), goals from
    ``choose_goal(key, obs) -> [B, 2]`` local-map goals. Returns per-env final coverage ratio,
    area (m^2), path length (m) and the coverage after every decision [T, B]."""
    B = floor_ids.shape[0]
    T = world.config.decisions_per_episode
    k_yaw, k_sense, key = jax.random.split(key, 3)
    obs, state = jax.vmap(world.reset_to, (0, 0, 0, None))(
        jax.random.split(k_yaw, B), jax.random.split(k_sense, B), floor_ids, env_params)

    def body(carry, k):
        obs, state, finished, last = carry
        k_goal, k_env = jax.random.split(k)
        goal = choose_goal(k_goal, obs)
        obs, state, _, done, info = jax.vmap(world.step, (0, 0, 0, None))(
            jax.random.split(k_env, B), state, goal, env_params)
        # keep each env's first episode: freeze its metrics once it is done
        last = jax.tree.map(lambda old, new: jnp.where(finished, old, new), last, info)
        return (obs, state, finished | done, last), last["coverage_ratio"]

    info0 = jax.eval_shape(lambda: jax.vmap(world.step, (0, 0, 0, None))(
        jax.random.split(key, B), state, jnp.zeros((B, 2)), env_params)[4])
    last0 = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), info0)
    (_, _, _, last), curve = jax.lax.scan(body, (obs, state, jnp.zeros(B, bool), last0),
                                          jax.random.split(key, T))
    return last, curve


def policy_goals(policy, L):
    """A learned policy as an explorer: goals sampled from it, as in training (the mean alone
    is a poor explorer)."""
    from lite_jax.policies import goal_from_sample

    def choose(key, obs):
        mean, log_std, _ = jax.vmap(policy)(obs.maps, obs.orientation)
        return goal_from_sample(mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape), L)
    return choose


def random_goals(L):
    """The random-goal explorer: the floor of every table."""
    def choose(key, obs):
        B = obs.orientation.shape[0]
        return jax.random.uniform(key, (B, 2), minval=0, maxval=L)
    return choose
