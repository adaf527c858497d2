"""Evaluation episodes of any goal-choosing explorer (learned or not) on a fixed set of floors."""
import dataclasses
import re

import jax
import jax.numpy as jnp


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
        from lite_jax.explorers import frontier_cell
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
    from lite_jax.policies import goal_action, goal_distribution
    dist = goal_distribution(policy)

    def choose(key, obs):
        head, log_std, _ = jax.vmap(policy)(obs.maps, obs.orientation)
        return goal_action(policy, dist.sample(key, head, log_std, std_scale), obs, config)
    return choose


@dataclasses.dataclass(frozen=True)
class GoalRule:
    """How a learned policy's goal is chosen outside training: sampled with its std x
    ``goal_std_scale`` (1: as in training; 0: the mean goal), optionally through
    ``explorers.frontier_snap`` (``snap``, or ``snap_bias`` A: the goal-biased Nearest Frontier;
    ``global_fallback``: the global map's nearest frontier where the local map has none), and with
    ``fallback_for`` (an ``explorers.EXPERTS`` name, as ``ppo.fallback_for``) only where that
    expert finds no goal. A bundle may carry the rule its goals are best read with
    (bundle.json "inference"); eval.py and the runtime use it unless told otherwise."""
    goal_std_scale: float = 1.0
    snap: bool = False
    snap_bias: float | None = None
    global_fallback: bool = False
    fallback_for: str = ""

    def __post_init__(self):   # messages name the field; callers prefix where it came from
        from lite_jax.explorers import EXPERTS
        for k, v in dataclasses.asdict(self).items():
            kind = {"snap": bool, "global_fallback": bool, "fallback_for": str}.get(k)
            number = isinstance(v, (int, float)) and not isinstance(v, bool)
            if not (isinstance(v, kind) if kind else number or (k == "snap_bias" and v is None)):
                raise ValueError(f"{k} {v!r}: expected "
                                 + {bool: "true or false", str: "a string"}.get(kind, "a number"))
        if not 0 <= self.goal_std_scale < float("inf"):
            raise ValueError(f"goal_std_scale {self.goal_std_scale}: expected a finite number >= 0")
        if self.snap_bias is not None and not 0 <= self.snap_bias < float("inf"):
            raise ValueError(f"snap_bias {self.snap_bias}: expected a finite number >= 0")
        if self.snap and self.snap_bias is not None:
            raise ValueError("snap and snap_bias are two snaps: give one")
        if self.global_fallback and not (self.snap or self.snap_bias is not None):
            raise ValueError("global_fallback is the snap's fallback: give snap or snap_bias too")
        if self.fallback_for and self.fallback_for not in EXPERTS:
            raise ValueError(f"fallback_for {self.fallback_for!r}: expected '' (none) or one of {', '.join(EXPERTS)}")

    @classmethod
    def from_json(cls, d, where):
        """A rule from a JSON object (bundle.json's inference.floor / .building); errors name ``where``."""
        if not isinstance(d, dict):
            raise ValueError(f"{where}: expected an object with some of {', '.join(RULE_FIELDS)}, found {d!r}")
        bad = sorted(set(d) - set(RULE_FIELDS))
        if bad:
            raise ValueError(f"{where}.{bad[0]}: unknown field; expected some of {', '.join(RULE_FIELDS)}")
        try:
            return cls(**d)
        except ValueError as e:
            raise ValueError(f"{where}.{e}") from None

    def to_json(self):
        """The fields that differ from training's rule."""
        return {k: v for k, v in dataclasses.asdict(self).items() if v != getattr(AS_TRAINED, k)}

    def label(self):
        """A row-label suffix naming the rule ('' as in training)."""
        from lite_jax.explorers import BASELINES, snap_label
        s = self.goal_std_scale
        return ("" if s == 1 else " (mean goal)" if s == 0 else f" (goal std x{s:g})") \
            + snap_label(self.snap, self.snap_bias, self.global_fallback) \
            + (f" as {BASELINES[self.fallback_for][0]}'s fallback" if self.fallback_for else "")


RULE_FIELDS = tuple(f.name for f in dataclasses.fields(GoalRule))
AS_TRAINED = GoalRule()


def add_goal_rule_flags(ap):
    """eval.py's and the runtime's flags of a GoalRule; given none, each policy keeps its own rule
    (its bundle's "inference", else as trained); given any, they are the whole rule."""
    from lite_jax.explorers import EXPERTS
    g = ap.add_argument_group("how a learned policy's goals are read (default: the bundle's rule, "
                              "else as in training; any of these flags replaces it whole)")
    g.add_argument("--goal-std-scale", type=float, metavar="S",
                   help="goals sampled with S x the policy's std (1: as in training)")
    g.add_argument("--greedy", action="store_const", dest="goal_std_scale", const=0.0,
                   help="the policy's mean goal (--goal-std-scale 0)")
    g.add_argument("--snap", action="store_const", const=True,
                   help="the goal moves to the nearest frontier region of the local map (beyond the paper)")
    g.add_argument("--snap-bias", type=float, metavar="A",
                   help="the goal picks Nearest Frontier's cell of least path length from the agent + A x "
                   "distance from the goal (cells; beyond the paper, RESULTS.md)")
    g.add_argument("--global-fallback", action="store_const", const=True,
                   help="with --snap or --snap-bias: a goal with no frontier to snap to in the local map heads "
                   "for the global map's nearest frontier (as nearest_frontier_global; beyond the paper)")
    g.add_argument("--fallback-for", choices=list(EXPERTS), metavar="EXPERT",
                   help=f"the policy chooses only where EXPERT ({', '.join(EXPERTS)}) finds no goal, EXPERT "
                   "elsewhere (as trained with ppo.fallback_for; beyond the paper)")


def goal_rule_from_flags(a):
    """The GoalRule of ``add_goal_rule_flags``' flags, or None where none was given. Raises
    ValueError naming the flags."""
    given = {k: getattr(a, k) for k in RULE_FIELDS if getattr(a, k) is not None}
    if not given:
        return None
    try:
        return GoalRule(**given)
    except ValueError as e:
        raise ValueError(re.sub(r"\b(" + "|".join(sorted(RULE_FIELDS, key=len, reverse=True)) + r")\b(?!')",
                                lambda m: "--" + m.group(1).replace("_", "-"), str(e))) from None


def learned_goals(policy, world, rule=AS_TRAINED):
    """``policy_goals`` read by ``rule`` (a ``GoalRule``): eval.py's and the runtime's learned explorer."""
    choose = policy_goals(policy, world.config, rule.goal_std_scale)
    if rule.snap or rule.snap_bias is not None:
        from lite_jax.explorers import frontier_snap
        choose = frontier_snap(choose, world, rule.snap_bias, rule.global_fallback)
    if rule.fallback_for:
        from lite_jax.explorers import EXPERTS, with_fallback
        choose = with_fallback(EXPERTS[rule.fallback_for](world), world.config.L, choose)
    return choose


def random_goals(L):
    """The random-goal explorer: the floor of every table."""
    def choose(key, obs):
        B = obs.orientation.shape[0]
        return jax.random.uniform(key, (B, 2), minval=0, maxval=L)
    return choose
