"""Where the rest of a floor lies when an episode ends short of success (RESULTS.md, "Why LITE-2D
does not finish floors").

  python -m lite_jax.leftovers --checkpoint lite_jax/bundles/lite2d --methods nearest_frontier \
      --split val --floors 32 --seed 1

Every explorer runs one episode per procedural hm3d floor (the same floors and keys for each);
for the episodes that end at or below the success coverage it prints, from the final belief: the
explorable area still unexplored (m^2), in how many pockets (8-connected, at least
``min_pocket_m2``), the share of it outside the final local window (L x L, centred on the agent:
where no goal can be placed) and its median distance from the agent, and the share of the last
10 decisions that gained under 0.5 m^2; over every episode, how far its goals lay from the agent,
how far it walked per decision and what its decisions came to (``decision_kinds``: a gain, or why
none), over every episode and over those that ended short.
"""
import argparse
import dataclasses

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from envs import floor as fl
from envs.procedural import generate_split
from envs.sensor import EXPLORED
from envs.world import EnvParams, World, WorldConfig


def leftovers(cells, belief, pose, top_left, L, cell_size, min_pocket_m2=0.16):
    """The unexplored explorable cells of one floor: {missing_m2, pockets, outside_window,
    median_dist_m}. ``cells``/``belief`` [M, M] uint8, ``pose`` (row, col, ...) in cells,
    ``top_left`` the local window's (``World.local_top_left``)."""
    miss = ((cells & fl.EXPLORABLE) > 0) & ((belief & EXPLORED) == 0)
    rr, cc = np.nonzero(miss)
    if not len(rr):
        return {"missing_m2": 0.0, "pockets": 0, "outside_window": 0.0, "median_dist_m": 0.0}
    n, _, stats, _ = cv2.connectedComponentsWithStats(miss.astype(np.uint8), connectivity=8)
    pockets = int(np.sum(stats[1:, cv2.CC_STAT_AREA] * cell_size ** 2 >= min_pocket_m2))
    tl = np.asarray(top_left)
    inside = (rr >= tl[0]) & (rr < tl[0] + L) & (cc >= tl[1]) & (cc < tl[1] + L)
    d = np.hypot(rr + 0.5 - pose[0], cc + 0.5 - pose[1]) * cell_size
    return {"missing_m2": float(len(rr) * cell_size ** 2), "pockets": pockets,
            "outside_window": float(1 - inside.mean()), "median_dist_m": float(np.median(d))}


def stalled(coverage_area, decisions, last=10, gain_m2=0.5):
    """Share of an episode's last ``last`` decisions that gained under ``gain_m2``."""
    ca = np.asarray(coverage_area[:decisions], np.float64)
    gains = np.diff(np.concatenate([[0.0], ca]))[-last:]
    return float(np.mean(gains < gain_m2))


def pace(goal, pose, path_length, ends, cell_size):
    """Over the decisions of every episode (``ends`` [n] decisions each; ``goal`` [T + 1, n, 2] and
    ``pose`` [T + 1, n, 3] in cells and ``path_length`` [T + 1, n] m, at the reset and after each
    decision): the median distance of a decision's goal from where the agent stood (m) and the
    mean path walked per decision (m)."""
    goal, pose, path = (np.asarray(x, np.float64) for x in (goal, pose, path_length))
    live = np.arange(goal.shape[0] - 1)[:, None] < np.asarray(ends)[None, :]   # [T, n]
    reach = np.linalg.norm(goal[1:] - pose[:-1, :, :2], axis=-1) * cell_size
    return float(np.median(reach[live])), float(np.diff(path, axis=0)[live].mean())


KINDS = ("gained", "no frontier", "no reachable frontier", "reached, no gain", "not reached, no gain")


def decision_kinds(gain, frontier_gap, expert_range, left, ends, gain_m2=0.5, reach_m=0.5):
    """What each decision came to, as the shares of ``KINDS`` over the live decisions (``ends``
    [n] decisions per episode; the rest [T, n]): it ``gained`` at least ``gain_m2`` (m^2), or, with
    less, its observation held no frontier region of the robot's size in the local map
    (``frontier_gap`` NaN, ``rollout.record_episodes``' goal trace), or frontier regions but no
    Nearest Frontier target (``expert_range`` NaN: none reachable beyond 0.5 m), or the agent
    ended within ``reach_m`` of its goal (``left`` m), or it did not."""
    gain, fgap, erange, left = (np.asarray(x, np.float64) for x in (gain, frontier_gap, expert_range, left))
    live = np.arange(gain.shape[0])[:, None] < np.asarray(ends)[None, :]
    kind = np.select([gain >= gain_m2, np.isnan(fgap), np.isnan(erange), left < reach_m],
                     [0, 1, 2, 3], 4)[live]
    return np.bincount(kind, minlength=len(KINDS)) / max(kind.size, 1)


def main(argv=None):
    from lite_jax.bundle import load_any
    from lite_jax.explorers import BASELINES, baseline, nearest_frontier_target
    from lite_jax.goal_rule import add_goal_rule_flags, goal_rule_from_flags, learned_goals
    from lite_jax.rollout import record_episodes
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", action="append", default=[],
                   help="a bundle or train.py run directory (repeatable)")
    p.add_argument("--methods", default="nearest_frontier", help="comma-separated baselines")
    p.add_argument("--split", default="val", choices=("train", "val", "test"))
    p.add_argument("--floors", type=int, default=32)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--episode-frames", type=int, help="frames per episode (default: the world's, 1000)")
    add_goal_rule_flags(p)
    a = p.parse_args(argv)
    try:
        rule = goal_rule_from_flags(a)   # None: each checkpoint's own (eval.py's)
    except ValueError as e:
        raise SystemExit(e) from None
    if a.episode_frames is not None and a.episode_frames <= 0:
        raise SystemExit(f"--episode-frames {a.episode_frames}: expected a positive number of frames")
    explorers, cfg = [], WorldConfig(L=240, M=480)   # the paper's; a checkpoint's world otherwise
    for path in a.checkpoint:
        _, policy, world, _, rules = load_any(path)
        cfg, r = WorldConfig(**world), rule or rules["floor"]
        explorers.append((path + r.label(), lambda w, policy=policy, r=r: learned_goals(policy, w, r)))
    if a.episode_frames:
        cfg = dataclasses.replace(cfg, episode_frames=a.episode_frames)
    world = World(cfg)
    for m in filter(None, a.methods.split(",")):
        if m not in BASELINES:
            raise SystemExit(f"--methods: unknown {m!r}; valid: {', '.join(BASELINES)}")
        explorers.append(baseline(m, a.snap_bias, bool(a.global_fallback)))
    params = EnvParams.from_floors(generate_split("hm3d", a.split, 0, a.floors, M=cfg.M))
    cells, ids = np.asarray(params.floors.cells), jnp.arange(a.floors)
    print(f"hm3d {a.split} floors 0-{a.floors - 1}, seed {a.seed}, L={cfg.L} M={cfg.M}")
    for label, make in explorers:
        choose = make(world)
        cur, snaps = jax.device_get(jax.jit(lambda k: record_episodes(
            world, params, choose, k, ids, a.floors, expert=nearest_frontier_target(world)))(
            jax.random.PRNGKey(a.seed)))
        ends = cur["frames"][-1] // cfg.frames_per_goal
        cr = cur["coverage_ratio"][-1]
        failed = [j for j in range(a.floors) if cr[j] <= cfg.success_coverage]
        rows = []
        for j in failed:
            pose = snaps["pose"][ends[j], j]
            rows.append(dict(leftovers(cells[j], snaps["belief"][ends[j], j], pose,
                                       world.local_top_left(pose), cfg.L, cfg.cell_size),
                             stalled=stalled(cur["coverage_area"][:, j], ends[j])))
        mean = {k: np.mean([r[k] for r in rows]) if rows else float("nan") for k in
                ("missing_m2", "pockets", "outside_window", "median_dist_m", "stalled")}
        reach, walk = pace(snaps["goal"], snaps["pose"], snaps["path_length"], ends, cfg.cell_size)
        gain = np.diff(cur["coverage_area"], axis=0, prepend=0.0)
        left = np.linalg.norm(snaps["pose"][1:, ..., :2] - snaps["goal"][1:], axis=-1) * cfg.cell_size
        kinds = lambda e: decision_kinds(gain, cur["frontier_gap"], cur["expert_range"], left, e)
        short = np.where(cr <= cfg.success_coverage, ends, 0)
        print(f"{label}: CR {cr.mean():.3f}, SR {1 - len(failed) / a.floors:.3f}; {len(failed)} episodes "
              f"short of success: missing {mean['missing_m2']:.1f} m^2 in {mean['pockets']:.1f} pockets, "
              f"{mean['outside_window']:.2f} of it outside the final local window, median "
              f"{mean['median_dist_m']:.2f} m from the agent; last 10 decisions gaining < 0.5 m^2: "
              f"{mean['stalled']:.2f}; every episode: goal {reach:.2f} m from the agent (median), "
              f"{walk:.2f} m walked per decision (mean); short on floors {failed}")
        for name, e in (("every episode", ends), ("the episodes short", short)):
            print(f"  decisions, {name}: " + ", ".join(f"{k} {v:.2f}" for k, v in zip(KINDS, kinds(e))))


if __name__ == "__main__":
    main()
