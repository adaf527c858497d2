"""Evaluate explorers on held-out floors and print the paper's Table I columns (CR, CA, APL, SR).

  python eval.py                                    # the baselines (+ a policy if --checkpoint)
  python eval.py --checkpoint runs/lite2d-.../policy.npz --preset small --floors 32
  python eval.py --methods nearest_frontier,random

Methods: the random-goal explorer, Nearest Frontier, Utility Frontier, RH-NBV, and learned
policies from checkpoints, on procedural floors. Real-map folders and the figures are to come.
"""
import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import json
import sys

import jax
import jax.numpy as jnp
import numpy as np

from envs.procedural import PRESETS, generate_split
from envs.world import EnvParams, World, WorldConfig
from lite_jax import checkpoint
from lite_jax.policies import POLICIES, make_policy
from lite_jax.explorers import nearest_frontier, rh_nbv, utility_frontier
from lite_jax.rollout import policy_goals, random_goals, run_episodes

BASELINES = {
    "random": ("Random goals", lambda world: random_goals(world.config.L)),
    "nearest_frontier": ("Nearest Frontier", nearest_frontier),
    "utility_frontier": ("Utility Frontier", utility_frontier),
    "rh_nbv": ("RH-NBV", rh_nbv),
}


def row(name, info):
    cr, ca = np.asarray(info["coverage_ratio"]), np.asarray(info["coverage_area"])
    apl, sr = np.asarray(info["apl"]), np.asarray(info["success"])
    return (f"| {name} | {100 * cr.mean():.1f} ± {100 * cr.std():.1f} | {ca.mean():.1f} ± {ca.std():.1f} "
            f"| {apl.mean():.3f} ± {apl.std():.3f} | {100 * sr.mean():.1f} |"), \
        dict(method=name, CR=float(cr.mean()), CA=float(ca.mean()), APL=float(apl.mean()), SR=float(sr.mean()))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", help="a policy.npz written by train.py")
    ap.add_argument("--preset", default=None, help=f"procedural floors: {', '.join(PRESETS)}")
    ap.add_argument("--split", default="test", choices=["train", "val", "test"])
    ap.add_argument("--floors", type=int, default=16)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", help="also write the rows here")
    ap.add_argument("--methods", default=",".join(BASELINES),
                    help=f"comma-separated baselines: {', '.join(BASELINES)} (a --checkpoint adds its policy)")
    a = ap.parse_args(argv)
    names = [m for m in a.methods.split(",") if m]
    bad = [m for m in names if m not in BASELINES]
    if bad:
        sys.exit(f"eval.py: unknown method {bad[0]!r}; valid: {', '.join(BASELINES)}")
    world_cfg, policy, name = WorldConfig(L=120, M=240, episode_frames=500), None, None
    preset = a.preset or "small"
    if a.checkpoint:
        if not os.path.exists(a.checkpoint):
            sys.exit(f"eval.py: checkpoint {a.checkpoint} does not exist")
        meta = checkpoint.load_meta(a.checkpoint)
        name = meta.get("policy")
        if name not in POLICIES:
            sys.exit(f"eval.py: {a.checkpoint}.json: unknown policy {name!r}; valid: {', '.join(POLICIES)}")
        world_cfg = WorldConfig(**meta["config"]["world"])
        preset = a.preset or meta["config"]["train"]["preset"]
        like = make_policy(name, jax.random.PRNGKey(0), world_cfg.L)
        policy, _ = checkpoint.load(a.checkpoint, like)
    if preset not in PRESETS:
        sys.exit(f"eval.py: unknown preset {preset!r}; valid: {', '.join(PRESETS)}")
    world = World(world_cfg)
    params = EnvParams.from_floors(generate_split(preset, a.split, 0, a.floors, M=world_cfg.M))
    ids = jnp.arange(a.floors)
    key = jax.random.PRNGKey(a.seed)
    methods = [(BASELINES[m][0], BASELINES[m][1](world)) for m in names]
    if policy is not None:
        methods.append((name, policy_goals(policy, world_cfg.L)))
    print(f"{a.floors} procedural {preset} {a.split} floors, {world_cfg.episode_frames}-frame episodes, "
          f"L={world_cfg.L} M={world_cfg.M}")
    print("| Method | CR (%) | CA (m²) | APL | SR (%) |\n|---|---|---|---|---|")
    out = []
    for label, choose in methods:
        info, _ = jax.jit(lambda k: run_episodes(world, params, choose, k, ids))(key)
        text, rec = row(label, info)
        print(text)
        out.append(rec)
    if a.json:
        with open(a.json, "w") as f:
            json.dump(out, f, indent=2)


if __name__ == "__main__":
    main()
