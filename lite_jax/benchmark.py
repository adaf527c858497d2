"""End-to-end training speed: frames per second of one PPO iteration (rollout + GAE + update).

  python -m lite_jax.benchmark                                   # the CPU default config
  python -m lite_jax.benchmark --config configs/lite2d.yaml --envs 64,256,1024
  python -m lite_jax.benchmark --config configs/lite2d.yaml train.policy=ans_global

Frames are low-level steps as the paper counts them (num_envs x num_steps x 25 per iteration).
Each size is compiled once (time printed, excluded), run once to warm up, then timed over
``--iters`` iterations with the floor bank fixed. Rows go to BENCHMARKS.md.
"""
import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import dataclasses
import datetime
import time

import jax

from envs.benchmark import append_rows, commit, machine
from envs.procedural import generate_split
from envs.world import EnvParams, World
from lite_jax.config import load_config
from lite_jax.optim import adamw
from lite_jax.policies import make_policy
from lite_jax.ppo import init_train_state, make_update


def bench(cfg, num_envs, iters):
    wc, pc, tc = cfg["world"], dataclasses.replace(cfg["ppo"], num_envs=num_envs), cfg["train"]
    world = World(wc)
    params = EnvParams.from_floors(generate_split(tc.preset, "train", 0, tc.floors, M=wc.M))
    policy = make_policy(tc.policy, jax.random.PRNGKey(0), wc.L)
    opt = adamw(tc.lr, max_grad_norm=tc.max_grad_norm)
    ts = init_train_state(world, policy, opt, params, pc, jax.random.PRNGKey(1))
    t0 = time.perf_counter()
    update = jax.jit(make_update(world, opt, pc)).lower(ts, params).compile()
    compile_s = time.perf_counter() - t0
    ts, m = update(ts, params)
    jax.block_until_ready(m)
    t0 = time.perf_counter()
    for _ in range(iters):
        ts, m = update(ts, params)
    jax.block_until_ready(m)
    dt = time.perf_counter() - t0
    return iters * num_envs * pc.num_steps * wc.frames_per_goal / dt, compile_s


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default=os.path.join(os.path.dirname(__file__), "..", "configs", "default.yaml"))
    ap.add_argument("--envs", default=None, help="comma-separated num_envs (default: the config's)")
    ap.add_argument("--iters", type=int, default=2, help="timed iterations per size")
    ap.add_argument("--no-append", action="store_true")
    ap.add_argument("--rows", default="BENCHMARKS.md")
    ap.add_argument("overrides", nargs="*", help="section.key=value")
    a = ap.parse_args(argv)
    cfg = load_config(a.config, a.overrides)
    wc, pc, tc = cfg["world"], cfg["ppo"], cfg["train"]
    sizes = [int(b) for b in a.envs.split(",")] if a.envs else [pc.num_envs]
    date, sha, mach = datetime.date.today().isoformat(), commit(), machine()
    desc = (f"{tc.policy} L={wc.L} M={wc.M} {pc.num_steps} decisions x {wc.frames_per_goal} frames, "
            f"{pc.epochs} epochs x {pc.minibatches} minibatches")
    print(f"{mach}: {desc}")
    print(f"{'envs':>6} {'frames/s':>12} {'compile s':>10}")
    rows = []
    for B in sizes:
        fps, comp = bench(cfg, B, a.iters)
        print(f"{B:>6} {fps:>12,.0f} {comp:>10.1f}", flush=True)
        rows.append((date, sha, mach, "PPO training end to end (env + policy + update)", desc, B,
                     f"{fps:,.0f} frames/s"))
    if not a.no_append:
        append_rows(rows, a.rows)


if __name__ == "__main__":
    main()
