"""A hand-written PPO (Schulman et al. 2017) over the batched world, PureJaxRL style.

``make_update(world, optimiser, cfg)`` returns one pure function ``update(ts, params) -> (ts,
metrics)``: a rollout of ``num_steps`` global steps of ``num_envs`` floors (``lax.scan``), GAE
(``lax.scan`` in reverse), then ``epochs`` x ``minibatches`` clipped-surrogate updates
(``lax.scan``), compiled once. Nothing returns to the host inside an iteration. The env axis is
the leading axis of every rollout array, so it can be sharded over devices later.
"""
import dataclasses

import jax
import jax.numpy as jnp

from envs.pytree import pytree_dataclass
from lite_jax.policies import goal_from_sample, normal_entropy, normal_log_prob


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    num_envs: int = 16
    num_steps: int = 8            # global steps per env per rollout
    epochs: int = 4
    minibatches: int = 4
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_eps: float = 0.2
    vf_coef: float = 0.5
    ent_coef: float = 0.001


@pytree_dataclass
class TrainState:
    policy: object        # the policy module (its parameters)
    opt_state: object
    env_state: object     # batched EnvState
    obs: object           # batched Observation
    key: jax.Array
    frames: jax.Array     # int32 [] low-level frames so far (as the paper counts)


def init_train_state(world, policy, optimiser, env_params, cfg, key):
    k_env, key = jax.random.split(key)
    obs, env_state = jax.vmap(world.reset, (0, None))(jax.random.split(k_env, cfg.num_envs), env_params)
    return TrainState(policy, optimiser.init(policy), env_state, obs, key, jnp.int32(0))


def evaluate(policy, obs):
    return jax.vmap(policy)(obs.maps, obs.orientation)


def make_update(world, optimiser, cfg):
    L = world.config.L
    n_batch = cfg.num_envs * cfg.num_steps
    # XLA's CPU backend runs convolution gradients inside a while loop ~30x slower: unroll there
    unroll = jax.default_backend() == "cpu"
    assert n_batch % cfg.minibatches == 0, "num_envs * num_steps must divide into minibatches"

    def rollout(ts, env_params):
        def step(carry, _):
            env_state, obs, key = carry
            key, k_act, k_env = jax.random.split(key, 3)
            mean, log_std, value = evaluate(ts.policy, obs)
            u = mean + jnp.exp(log_std) * jax.random.normal(k_act, mean.shape)
            logp = normal_log_prob(u, mean, log_std)
            goal = goal_from_sample(u, L)
            obs2, env_state, reward, done, info = jax.vmap(world.step, (0, 0, 0, None))(
                jax.random.split(k_env, cfg.num_envs), env_state, goal, env_params)
            tr = dict(obs=obs, u=u, logp=logp, value=value, reward=reward, done=done,
                      coverage=info["coverage_ratio"])
            return (env_state, obs2, key), tr
        (env_state, obs, key), traj = jax.lax.scan(step, (ts.env_state, ts.obs, ts.key), None,
                                                   cfg.num_steps)
        return env_state, obs, key, traj

    def gae(traj, last_value):
        def body(carry, t):
            adv, next_value = carry
            nonterminal = 1.0 - t["done"].astype(jnp.float32)
            delta = t["reward"] + cfg.gamma * next_value * nonterminal - t["value"]
            adv = delta + cfg.gamma * cfg.gae_lambda * nonterminal * adv
            return (adv, t["value"]), adv
        _, adv = jax.lax.scan(body, (jnp.zeros_like(last_value), last_value),
                              {k: traj[k] for k in ("done", "reward", "value")}, reverse=True)
        return adv, adv + traj["value"]

    def loss_fn(policy, batch):
        mean, log_std, value = evaluate(policy, batch["obs"])
        logp = normal_log_prob(batch["u"], mean, log_std)
        ratio = jnp.exp(logp - batch["logp"])
        adv = batch["adv"]
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        pg = -jnp.minimum(ratio * adv, jnp.clip(ratio, 1 - cfg.clip_eps, 1 + cfg.clip_eps) * adv).mean()
        v_clip = batch["value"] + jnp.clip(value - batch["value"], -cfg.clip_eps, cfg.clip_eps)
        vf = 0.5 * jnp.maximum((value - batch["ret"]) ** 2, (v_clip - batch["ret"]) ** 2).mean()
        ent = normal_entropy(log_std).mean()
        total = pg + cfg.vf_coef * vf - cfg.ent_coef * ent
        return total, dict(policy_loss=pg, value_loss=vf, entropy=ent,
                           approx_kl=((ratio - 1) - jnp.log(ratio)).mean())

    def update(ts, env_params):
        env_state, obs, key, traj = rollout(ts, env_params)
        _, _, last_value = evaluate(ts.policy, obs)
        adv, ret = gae(traj, last_value)
        data = dict(obs=traj["obs"], u=traj["u"], logp=traj["logp"], value=traj["value"],
                    adv=adv, ret=ret)
        data = jax.tree.map(lambda x: x.reshape((n_batch,) + x.shape[2:]), data)

        def epoch(carry, k):
            policy, opt_state = carry
            perm = jax.random.permutation(k, n_batch)
            mbs = jax.tree.map(lambda x: x[perm].reshape((cfg.minibatches, -1) + x.shape[1:]), data)

            def minibatch(carry, batch):
                policy, opt_state = carry
                (_, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(policy, batch)
                policy, opt_state = optimiser.update(grads, opt_state, policy)
                return (policy, opt_state), aux
            return jax.lax.scan(minibatch, (policy, opt_state), mbs, unroll=unroll)

        key, k_epochs = jax.random.split(key)
        (policy, opt_state), aux = jax.lax.scan(epoch, (ts.policy, ts.opt_state),
                                                jax.random.split(k_epochs, cfg.epochs), unroll=unroll)
        frames = ts.frames + n_batch * world.config.frames_per_goal
        done = traj["done"]
        metrics = {k: v.mean() for k, v in aux.items()}
        metrics.update(
            reward=traj["reward"].mean(),
            episodes=done.sum(),
            # coverage of episodes that ended in this rollout (NaN if none did)
            episode_coverage=jnp.where(done.any(), (traj["coverage"] * done).sum()
                                       / jnp.maximum(done.sum(), 1), jnp.nan),
        )
        return TrainState(policy, opt_state, env_state, obs, key, frames), metrics

    return update
