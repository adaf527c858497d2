"""How a learned policy's goal is read: the ``GoalRule`` (its sampling std, an optional frontier
snap, an expert it stands in for) and the one function that applies it, ``read_goals``: in PPO's
rollout (``PPOConfig.goal_rule``), train.py's held-out check, eval.py and the runtime."""
import dataclasses
import re

import jax
import jax.numpy as jnp

from lite_jax import explorers
from lite_jax.explorers import BASELINES, EXPERTS, snap_label
from lite_jax.rollout import policy_goals


@dataclasses.dataclass(frozen=True)
class GoalRule:
    """How a learned policy's goal is read: sampled with its std x ``goal_std_scale`` (1: as in
    training; 0: the mean goal), optionally through
    ``explorers.frontier_snap`` (``snap``, or ``snap_bias`` A: the goal-biased Nearest Frontier;
    ``global_fallback``: the global map's nearest frontier where the local map has none), and with
    ``fallback_for`` (an ``explorers.EXPERTS`` name, as ``ppo.fallback_for``) only where that
    expert finds no goal. Training reads its goals by ``PPOConfig.goal_rule``; a bundle may carry
    the rule its goals are best read with (bundle.json "inference"); eval.py and the runtime use it
    unless told otherwise."""
    goal_std_scale: float = 1.0
    snap: bool = False
    snap_bias: float | None = None
    global_fallback: bool = False
    fallback_for: str = ""

    def __post_init__(self):   # messages name the field; callers prefix where it came from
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
    def of_training(cls, snap=False, snap_bias=-1.0, fallback_for=""):
        """The rule a policy was trained with, from PPOConfig's fields (``snap_bias`` < 0: none)."""
        return cls(snap=bool(snap), snap_bias=None if snap_bias < 0 else float(snap_bias), fallback_for=fallback_for)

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
        s = self.goal_std_scale
        return ("" if s == 1 else " (mean goal)" if s == 0 else f" (goal std x{s:g})") \
            + snap_label(self.snap, self.snap_bias, self.global_fallback) \
            + (f" as {BASELINES[self.fallback_for][0]}'s fallback" if self.fallback_for else "")


RULE_FIELDS = tuple(f.name for f in dataclasses.fields(GoalRule))
AS_TRAINED = GoalRule()


def add_goal_rule_flags(ap):
    """eval.py's and the runtime's flags of a GoalRule; given none, each policy keeps its own rule
    (its bundle's "inference", else as trained); given any, they are the whole rule."""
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


def read_goals(rule, world):
    """``read(key, goals [B, 2], obs) -> (goals, own [B])``: a policy's goals (already sampled
    with the rule's std) through ``rule``'s snap and then ``fallback_for``; ``own``: where the
    policy's goal stands, not the expert's; ``key``: the global fallback's (else unused). The one
    reading of a learned goal: PPO's rollout, train.py's held-out check, eval.py, the runtime."""
    snap = None
    if rule.snap or rule.snap_bias is not None:
        snap = explorers.snap_to_frontiers(world, rule.snap_bias, rule.global_fallback)
    expert = jax.vmap(EXPERTS[rule.fallback_for](world)) if rule.fallback_for else None

    def read(key, goals, obs):
        if snap is not None:
            goals = snap(key, goals, obs)
        own = jnp.ones(goals.shape[0], bool)
        if expert is not None:   # the expert's goal where it finds one, the policy's elsewhere
            g, found = expert(obs.maps)
            goals, own = jnp.where(found[:, None], g, goals), ~found
        return goals, own
    return read


def through(rule, choose, world):
    """``choose(key, obs)`` (a policy's goals, or a control's such as random goals) read by
    ``rule``: ``read_goals``, the key split in two (the first for ``choose``) only where the global
    fallback draws its own."""
    read = read_goals(rule, world)

    def goals(key, obs):
        k_goal, k_read = jax.random.split(key) if rule.global_fallback else (key, None)
        return read(k_read, choose(k_goal, obs), obs)[0]
    return goals


def learned_goals(policy, world, rule=AS_TRAINED):
    """``policy_goals`` (sampled with ``rule.goal_std_scale`` x its std) read by ``rule``: eval.py's
    and the runtime's learned explorer."""
    return through(rule, policy_goals(policy, world.config, rule.goal_std_scale), world)
