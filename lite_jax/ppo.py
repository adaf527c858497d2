"""A hand-written PPO (Schulman et al. 2017) over the batched world, PureJaxRL style.

``make_update(world, optimiser, cfg)`` returns one pure function ``update(ts, params) -> (ts,
metrics)``: a rollout of ``num_steps`` global steps of ``num_envs`` floors (``lax.scan``), GAE
(``lax.scan`` in reverse), then ``epochs`` x ``minibatches`` clipped-surrogate updates
(``lax.scan``), compiled once. Nothing returns to the host inside an iteration. The env axis is
sharded over several devices when ``make_update`` gets a mesh.
"""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from envs.pytree import pytree_dataclass
from lite_jax import explorers
from lite_jax.goal_rule import GoalRule, read_goals
from lite_jax.policies import goal_action, goal_distribution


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
    # A success (CR > success_coverage) starts the next floor at once (the paper). False: it ends
    # the return, so finishing a floor forgoes the frontier reward of the frames left. True: the
    # return runs on into the next floor (only the frame budget's end cuts it), so finishing early pays.
    success_continues: bool = False
    # Imitation (not the paper's; off by default): for the first imitate_frames frames the loss adds
    # imitate_coef, falling linearly to 0, times the negative log-likelihood of an expert's goal
    # (lite_jax.explorers.EXPERTS, or PRIVILEGED_EXPERTS: teachers that read the true floor) in the
    # states of the policy's own rollouts (DAgger's, beta = 0), where the expert finds one.
    imitate: str = ""
    imitate_coef: float = 1.0
    imitate_frames: int = 0
    # imitate=oracle_frontier's constants (explorers.oracle_frontier_target): the true floor's
    # unexplored cells counted within oracle_reveal_m of a frontier cell, per path + oracle_path_offset_m
    oracle_reveal_m: float = explorers.ORACLE_REVEAL_M
    oracle_path_offset_m: float = explorers.ORACLE_PATH_OFFSET_M
    # Frontier snap in training (not the paper's; off by default): each sampled goal moves to the
    # nearest frontier region (explorers.snap_goals) before the world takes it; evaluate with --snap.
    snap: bool = False
    # >= 0: the goal-biased Nearest Frontier snap instead (explorers.frontier_cell, A = snap_bias);
    # evaluate with --snap-bias A. < 0: none.
    snap_bias: float = -1.0
    # Learned fallback (not the paper's; off by default): an expert (explorers.EXPERTS) whose goal
    # the world takes wherever it finds one; the policy's goal elsewhere, and the policy loss counts
    # only those decisions (the value learns the mixed explorer's return). Evaluate with
    # --fallback-for NAME.
    fallback_for: str = ""

    def __post_init__(self):
        from envs.checks import check  # each field's type, then the ranges, in order
        check(self, [
            ("num_envs", lambda c: c.num_envs >= 1, "must be a positive integer"),
            ("num_steps", lambda c: c.num_steps >= 1, "must be a positive integer"),
            ("epochs", lambda c: c.epochs >= 1, "must be a positive integer"),
            ("minibatches", lambda c: c.minibatches >= 1 and c.num_steps % c.minibatches == 0,
             lambda c: f"must be a positive divisor of num_steps={c.num_steps}"),
            ("gamma", lambda c: 0 < c.gamma <= 1, "must be in (0, 1]"),
            ("gae_lambda", lambda c: 0 <= c.gae_lambda <= 1, "must be in [0, 1]"),
            ("clip_eps", lambda c: c.clip_eps > 0, "must be > 0"),
            ("vf_coef", lambda c: c.vf_coef >= 0, "must be >= 0"),
            ("ent_coef", lambda c: c.ent_coef >= 0, "must be >= 0"),
            ("imitate_coef", lambda c: c.imitate_coef >= 0, "must be >= 0"),
            ("imitate_frames", lambda c: c.imitate_frames >= 0, "must be >= 0 (frames)"),
        ])
        EXPERTS, PRIVILEGED_EXPERTS = explorers.EXPERTS, explorers.PRIVILEGED_EXPERTS
        if self.imitate and self.imitate not in EXPERTS and self.imitate not in PRIVILEGED_EXPERTS:
            raise ValueError(f"PPOConfig.imitate: unknown expert {self.imitate!r}; valid: '' (none), "
                             + ", ".join(list(EXPERTS) + list(PRIVILEGED_EXPERTS)))
        if self.imitate and self.imitate_frames <= 0:
            raise ValueError(f"PPOConfig.imitate_frames: must be > 0 with imitate={self.imitate!r} "
                             f"(got {self.imitate_frames})")
        if self.fallback_for and self.fallback_for not in EXPERTS:
            raise ValueError(f"PPOConfig.fallback_for: unknown expert {self.fallback_for!r}; valid: '' (none), "
                             + ", ".join(EXPERTS))
        if self.fallback_for and self.imitate:
            raise ValueError(f"PPOConfig.imitate: {self.imitate!r} with fallback_for={self.fallback_for!r}: "
                             "the expert's goals are not the policy's decisions; give one")
        oracle = (self.oracle_reveal_m, self.oracle_path_offset_m)
        explorers.check_oracle_constants(*oracle, "PPOConfig.oracle_reveal_m / oracle_path_offset_m")
        if oracle != (explorers.ORACLE_REVEAL_M, explorers.ORACLE_PATH_OFFSET_M) and self.imitate != "oracle_frontier":
            raise ValueError(f"PPOConfig.oracle_reveal_m / oracle_path_offset_m: {oracle[0]} / {oracle[1]} are "
                             f"imitate=oracle_frontier's constants; imitate is {self.imitate!r}")
        if self.snap and self.snap_bias >= 0:
            raise ValueError(f"PPOConfig.snap_bias: {self.snap_bias} with snap=True: two snaps, give one")
        if not self.snap_bias < float("inf"):
            raise ValueError(f"PPOConfig.snap_bias: expected a finite number (>= 0: the bias; < 0: none), "
                             f"got {self.snap_bias}")

    @property
    def goal_rule(self):
        """The GoalRule training reads its goals by (snap, snap_bias, fallback_for)."""
        return GoalRule.of_training(self.snap, self.snap_bias, self.fallback_for)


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
    obs, env_state = jax.jit(jax.vmap(world.reset, (0, None)))(jax.random.split(k_env, cfg.num_envs), env_params)
    return TrainState(policy, optimiser.init(policy), env_state, obs, key, jnp.int32(0))


def gae(reward, value, done, bootstrap, last_value, gamma, lam):
    """Generalised advantage estimation over [T, ...] rewards and values (``lax.scan`` in reverse).
    ``done[t]``: the episode ended after step t, so the value after it is ``bootstrap[t]`` (0 for a
    terminal state; the value of its last observation for a time limit, a truncation) instead of
    ``value[t + 1]`` (``last_value`` after the last step), and no advantage flows back across it.
    Returns (advantages, returns)."""
    def body(carry, t):
        adv, next_value = carry
        r, v, d, b = t
        cont = 1.0 - d.astype(jnp.float32)
        delta = r + gamma * (cont * next_value + (1.0 - cont) * b) - v
        adv = delta + gamma * lam * cont * adv
        return (adv, v), adv
    _, adv = jax.lax.scan(body, (jnp.zeros_like(last_value), last_value), (reward, value, done, bootstrap),
                          reverse=True)
    return adv, adv + value


def _expand(mask, x):   # a [B] mask broadcast against a [B, ...] leaf
    return mask.reshape(mask.shape + (1,) * (x.ndim - mask.ndim))


def evaluate(policy, obs):
    return jax.vmap(policy)(obs.maps, obs.orientation)


def make_update(world, optimiser, cfg, mesh=None):
    """The compiled-once PPO iteration. With a ``mesh`` (a 1-D ``jax.sharding.Mesh`` whose axis is
    named ``"data"``) the env axis is split over its devices by ``jax.shard_map``: each device runs
    its envs' rollout and minibatch gradients, ``lax.pmean`` averages the gradients, parameters stay
    replicated. Random streams (per env, ``fold_in`` of the global env index) and minibatches (every
    env's steps, shuffled per env) do not depend on the device count, so one device and n devices
    compute the same update up to float summation order."""
    L = world.config.L
    T, mb = cfg.num_steps, cfg.minibatches
    if T % mb:
        raise ValueError(f"PPOConfig.minibatches: num_steps ({T}) must be a multiple of minibatches ({mb})")
    axis = "data" if mesh is not None else None
    n_dev = 1 if mesh is None else mesh.devices.size
    D = getattr(world.config, "decisions_per_episode", T)
    if T > D:
        raise ValueError(f"PPOConfig.num_steps: {T} decisions per rollout exceed an episode's {D} "
                         "(world.episode_frames / frames_per_goal): a rollout holds at most one time limit "
                         "per env, whose last observation its return bootstraps from")
    if cfg.num_envs % n_dev:
        raise ValueError(f"PPOConfig.num_envs: {cfg.num_envs} envs do not split over {n_dev} devices")
    n_local = cfg.num_envs // n_dev

    def pmean(x):
        return x if axis is None else jax.lax.pmean(x, axis)

    def psum(x):
        return x if axis is None else jax.lax.psum(x, axis)

    def masked_mean(mask, x):
        """Device d's share of the mean of x over the masked entries of every device's minibatch:
        pmean'd (as the gradients are), the mean over all of them (a local count would weight
        the devices unequally)."""
        return (mask * x).sum() * n_dev / jnp.maximum(psum(mask.sum()), 1.0)

    def env_keys(key):   # one key per local env, by its global index
        first = 0 if axis is None else jax.lax.axis_index(axis) * n_local
        return jax.vmap(jax.random.fold_in, (None, 0))(key, first + jnp.arange(n_local))

    expert = None
    if cfg.imitate:   # expert(obs, env_state, env_params) -> (goal, found) [B]
        if cfg.imitate in explorers.EXPERTS:
            target = jax.vmap(explorers.EXPERTS[cfg.imitate](world))
            expert = lambda obs, state, params: target(obs.maps)
        else:
            kw = dict(reveal_m=cfg.oracle_reveal_m, path_offset_m=cfg.oracle_path_offset_m) \
                if cfg.imitate == "oracle_frontier" else {}
            target = jax.vmap(explorers.PRIVILEGED_EXPERTS[cfg.imitate](world, **kw), (0, 0, None))
            expert = lambda obs, state, params: target(obs.maps, state, params)

    read = read_goals(cfg.goal_rule, world)   # the trained rule: snap and fallback_for, as outside training

    def rollout(ts, env_params):
        def step(carry, _):
            env_state, obs, final_obs, key = carry
            key, k_act, k_env = jax.random.split(key, 3)
            head, log_std, value = evaluate(ts.policy, obs)
            dist = goal_distribution(ts.policy)
            u = jax.vmap(dist.sample)(env_keys(k_act), head, log_std)
            logp = dist.log_prob(head, log_std, u)
            goal, own = read(None, goal_action(ts.policy, u, obs, world.config), obs)
            taught = {}
            if expert is not None:   # the expert's goal as a pre-squash sample, where it finds one
                g, taught["expert_found"] = expert(obs, env_state, env_params)
                taught["u_expert"] = dist.sample_of_goal(g, L)
            k_step, k_reset = jax.vmap(jax.random.split, out_axes=1)(env_keys(k_env))
            last, env_state, reward, done, info = jax.vmap(world.transition, (0, 0, 0, None))(
                k_step, env_state, goal, env_params)
            truncated = info["truncated"]   # a time limit: its return bootstraps from `last`
            final_obs = jax.tree.map(lambda a, b: jnp.where(_expand(truncated, a), a, b), last, final_obs)
            obs2, env_state = jax.vmap(world.auto_reset, (0, 0, 0, 0, None))(
                k_reset, last, env_state, done, env_params)
            tr = dict(taught, obs=obs, u=u, logp=logp, value=value, reward=reward, done=done,
                      truncated=truncated, success=info["success"], goal_std=jnp.exp(log_std).mean(-1),
                      coverage=info["coverage_ratio"], goal_dist=jnp.linalg.norm(goal - L / 2, axis=-1))
            tr.update({k: info[k] for k in ("r_g", "r_f") if k in info})
            if cfg.fallback_for:
                tr["own"] = own
            return (env_state, obs2, final_obs, key), tr
        (env_state, obs, final_obs, key), traj = jax.lax.scan(
            step, (ts.env_state, ts.obs, ts.obs, ts.key), None, T)
        return env_state, obs, final_obs, key, traj

    def loss_fn(policy, batch, imitate_coef):
        head, log_std, value = evaluate(policy, batch["obs"])
        dist = goal_distribution(policy)
        own = batch.get("own")

        def avg(x):   # over the policy's own decisions (all, without fallback_for); pmean'd: every device's
            return x.mean() if own is None else masked_mean(own, x)
        logp = dist.log_prob(head, log_std, batch["u"])
        ratio = jnp.exp(logp - batch["logp"])
        adv = batch["adv"]
        mu = pmean(avg(adv))   # normalised over the whole minibatch, on every device
        adv = (adv - mu) / (jnp.sqrt(jnp.maximum(pmean(avg(adv ** 2)) - mu ** 2, 0.0)) + 1e-8)
        pg = -avg(jnp.minimum(ratio * adv, jnp.clip(ratio, 1 - cfg.clip_eps, 1 + cfg.clip_eps) * adv))
        v_clip = batch["value"] + jnp.clip(value - batch["value"], -cfg.clip_eps, cfg.clip_eps)
        vf = 0.5 * jnp.maximum((value - batch["ret"]) ** 2, (v_clip - batch["ret"]) ** 2).mean()
        ent = avg(dist.entropy(head, log_std))
        total = pg + cfg.vf_coef * vf - cfg.ent_coef * ent
        aux = dict(policy_loss=pg, value_loss=vf, entropy=ent, approx_kl=avg((ratio - 1) - jnp.log(ratio)))
        if expert is not None:
            found = batch["expert_found"].astype(jnp.float32)
            nll = -masked_mean(found, dist.log_prob(head, log_std, batch["u_expert"]))
            total = total + imitate_coef * nll
            aux.update(imitation_nll=nll)
        return total, aux

    def update(ts, env_params):
        env_state, obs, final_obs, key, traj = rollout(ts, env_params)
        _, _, last_value = evaluate(ts.policy, obs)
        _, _, final_value = evaluate(ts.policy, final_obs)   # each env's (at most one) time limit
        done = traj["done"] & ~traj["success"] if cfg.success_continues else traj["done"]
        bootstrap = jnp.where(traj["truncated"], final_value[None], 0.0)
        adv, ret = gae(traj["reward"], traj["value"], done, bootstrap, last_value, cfg.gamma, cfg.gae_lambda)
        data = dict(obs=traj["obs"], u=traj["u"], logp=traj["logp"], value=traj["value"],
                    adv=adv, ret=ret)   # leaves [T, n_local, ...]
        imitate_coef = 0.0
        if expert is not None:
            if getattr(ts.policy, "global_goal", False):
                raise ValueError("PPOConfig.imitate: the experts give local-map goals; a global-goal policy "
                                 "cannot imitate them")
            data.update(u_expert=traj["u_expert"], expert_found=traj["expert_found"])
            imitate_coef = cfg.imitate_coef * jnp.clip(1.0 - ts.frames / float(cfg.imitate_frames), 0.0, 1.0)
        if cfg.fallback_for:
            data.update(own=traj["own"].astype(jnp.float32))

        def epoch(carry, k):
            policy, opt_state = carry
            # minibatch i holds T / mb steps of every env, drawn per env without replacement
            order = jax.vmap(lambda k: jax.random.permutation(k, T))(env_keys(k))   # [n_local, T]
            order = order.T.reshape(mb, T // mb, n_local)
            env = jnp.arange(n_local)
            mbs = jax.tree.map(lambda x: x[order, env].reshape((mb, -1) + x.shape[2:]), data)

            def minibatch(carry, batch):
                policy, opt_state = carry
                (_, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(policy, batch, imitate_coef)
                policy, opt_state = optimiser.update(pmean(grads), opt_state, policy)
                return (policy, opt_state), aux
            return jax.lax.scan(minibatch, (policy, opt_state), mbs)

        key, k_epochs = jax.random.split(key)
        (policy, opt_state), aux = jax.lax.scan(epoch, (ts.policy, ts.opt_state),
                                                jax.random.split(k_epochs, cfg.epochs))
        frames = ts.frames + cfg.num_envs * T * world.config.frames_per_goal
        done = traj["done"]
        n_done = psum(done.sum())
        metrics = {k: pmean(v.mean()) for k, v in aux.items()}
        if expert is not None:
            metrics.update(imitate_coef=imitate_coef, expert_found=pmean(traj["expert_found"].mean()))
        if cfg.fallback_for:   # the share of decisions that were the policy's
            metrics.update(own_decisions=pmean(traj["own"].mean()))
        # goal_std: the pre-squash std the rollout's goals were sampled with
        metrics.update({k: pmean(traj[k].mean()) for k in ("reward", "r_g", "r_f", "goal_dist", "goal_std")
                        if k in traj})
        metrics.update(
            episodes=n_done,
            # coverage of episodes that ended in this rollout (NaN if none did)
            episode_coverage=jnp.where(n_done > 0, psum((traj["coverage"] * done).sum())
                                       / jnp.maximum(n_done, 1), jnp.nan),
        )
        return TrainState(policy, opt_state, env_state, obs, key, frames), metrics

    if mesh is None:
        return update
    from jax.sharding import PartitionSpec as P
    envs, rep = P("data"), P()
    spec = TrainState(policy=rep, opt_state=rep, env_state=envs, obs=envs, key=rep, frames=rep)
    return jax.shard_map(update, mesh=mesh, in_specs=(spec, rep), out_specs=(spec, rep), check_vma=False)


def make_mesh(n, what):
    """A 1-D "data" mesh over the first n devices (all of them, over every host, for n = 0): the
    env axis of training and of evaluation; ValueError naming ``what`` where fewer are present."""
    devices = jax.devices()
    if n > len(devices):
        raise ValueError(f"{what}: {n} devices asked for, {len(devices)} present")
    return jax.sharding.Mesh(np.array(devices[:n or len(devices)]), ("data",))


def shard_train_state(ts, mesh):
    """Place a TrainState on ``mesh``: env axis split over "data", everything else replicated."""
    from jax.sharding import NamedSharding, PartitionSpec as P
    rep, envs = NamedSharding(mesh, P()), NamedSharding(mesh, P("data"))
    return TrainState(*(jax.device_put(getattr(ts, f), envs if f in ("env_state", "obs") else rep)
                        for f in ("policy", "opt_state", "env_state", "obs", "key", "frames")))
