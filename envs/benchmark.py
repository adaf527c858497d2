"""World speed: frames per second of the batched step (random goals, planner in the loop).

  python -m envs.benchmark                        # B = 1, 64, 1024, 4096 at L=240, M=480
  python -m envs.benchmark --batches 1,16 --steps 2 --no-append

Frames are low-level steps, as the paper counts them (25 per global step). Each measurement is
one compiled ``lax.scan`` over global steps of ``jit(vmap(step))`` (compile time is excluded and
printed), so nothing returns to the host between steps. The numpy reference (envs/reference.py)
runs one env on the same machine and is reported as a ratio. Rows go to BENCHMARKS.md. JAX's GPU
memory preallocation is left at its default; memory per floor is counted from array sizes.
"""
import argparse
import datetime
import functools
import os
import platform
import subprocess
import time

import jax
import numpy as np

from envs.procedural import generate_split
from envs.reference import NumpyWorld
from envs.world import EnvParams, World, WorldConfig


def machine():
    d = jax.devices()[0]
    if d.platform == "cpu":
        return f"CPU {os.cpu_count()} cores ({platform.processor() or platform.machine()})"
    return f"{d.device_kind} (JAX {jax.__version__})"


@functools.cache
def commit():
    """The commit this process's code came from, read once (at import): a run that outlasts a new
    commit reports the code it ran; "-dirty" marks uncommitted changes to tracked files."""
    if os.environ.get("BENCH_COMMIT"):
        return os.environ["BENCH_COMMIT"]
    try:
        return subprocess.check_output(["git", "describe", "--always", "--dirty", "--abbrev=7"],
                                       text=True, stderr=subprocess.DEVNULL,
                                       cwd=os.path.dirname(os.path.abspath(__file__))).strip()
    except Exception:
        return "unknown"


commit()


def make_rollout(world, steps):
    L = world.config.L

    def rollout(key, state, params):
        def body(carry, k):
            state = carry
            ka, ks = jax.random.split(k)
            B = state.pose.shape[0]
            action = jax.random.uniform(ka, (B, 2), minval=0, maxval=L)
            _, state, reward, done, info = jax.vmap(world.step, (0, 0, 0, None))(
                jax.random.split(ks, B), state, action, params)
            return state, info["coverage_ratio"].mean()
        return jax.lax.scan(body, state, jax.random.split(key, steps))
    return jax.jit(rollout)


def bench_world(world, params, B, steps):
    keys = jax.random.split(jax.random.PRNGKey(0), B)
    _, state = jax.jit(jax.vmap(world.reset, (0, None)))(keys, params)
    t0 = time.perf_counter()
    run = make_rollout(world, steps).lower(jax.random.PRNGKey(1), state, params).compile()
    compile_s = time.perf_counter() - t0
    out = run(jax.random.PRNGKey(1), state, params)    # warm-up: first episodes under way
    jax.block_until_ready(out)
    t0 = time.perf_counter()
    out = run(jax.random.PRNGKey(2), out[0], params)
    jax.block_until_ready(out)
    dt = time.perf_counter() - t0
    frames = B * steps * world.config.frames_per_goal
    per_env = sum(x.nbytes for x in jax.tree.leaves(state)) / B
    return frames / dt, compile_s, per_env


def bench_numpy(world, params, steps=1):
    npw = NumpyWorld(world)
    cells = np.asarray(params.floors.cells[0])
    s = npw.reset(cells, np.asarray(params.floors.start[0]), 0.0)
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    for _ in range(steps):
        s, _ = npw.step(s, cells, rng.uniform(0, world.config.L, 2))
    return steps * world.config.frames_per_goal / (time.perf_counter() - t0)


def profile(world, params, B):
    """Milliseconds per batched call of each part of a frame / decision (where time goes)."""
    from envs import frontier, planner
    keys = jax.random.split(jax.random.PRNGKey(0), B)
    _, st = jax.jit(jax.vmap(world.reset, (0, None)))(keys, params)
    fid = st.floor_id
    cells = params.floors.cells[fid]
    c = world.config
    parts = {
        "raycast+map update": (jax.vmap(lambda b, cl, p: world.sense(b, cl, p, None)),
                               (st.belief, cells, st.pose)),
        "plan inputs (pool+dilate)": (jax.vmap(world.plan_inputs), (st,)),
        f"eikonal x{c.plan_iters}": (jax.vmap(lambda s: planner.relax(
            s.field, *world.plan_inputs(s), c.plan_iters)), (st,)),
        "whole frame": (jax.vmap(lambda s, cl: world.frame_step(s, cl, jax.random.PRNGKey(0))),
                        (st, cells)),
        "observe (per decision)": (jax.vmap(world.observe), (st,)),
        "coverage (per decision)": (jax.vmap(lambda s: world.coverage(s, params)), (st,)),
        "D_fg (per decision)": (jax.vmap(lambda b, g: frontier.goal_frontier_distance(b, g, c.d_max)),
                                (st.belief, st.pose[:, :2])),
    }
    out = {}
    for name, (f, args) in parts.items():
        f = jax.jit(f)
        jax.block_until_ready(f(*args))
        t0 = time.perf_counter()
        for _ in range(10):
            r = f(*args)
        jax.block_until_ready(r)
        out[name] = (time.perf_counter() - t0) / 10 * 1e3
    return out


def append_rows(rows, path="BENCHMARKS.md"):
    header = ("| date | commit | machine | benchmark | config | batch | result |\n"
              "|---|---|---|---|---|---|---|\n")
    new = not os.path.exists(path)
    with open(path, "a") as f:
        if new:
            f.write("# Benchmarks\n\nRows appended by the benchmark scripts; compare ratios within "
                    "one run, absolute numbers only from a GPU.\n\n" + header)
        for r in rows:
            f.write("| " + " | ".join(str(x) for x in r) + " |\n")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batches", default="1,64,1024,4096")
    ap.add_argument("--steps", type=int, default=4, help="global steps per timed call")
    ap.add_argument("--L", type=int, default=240)
    ap.add_argument("--M", type=int, default=480)
    ap.add_argument("--floors", type=int, default=64, help="floors in the bank")
    ap.add_argument("--numpy-steps", type=int, default=1)
    ap.add_argument("--no-append", action="store_true")
    ap.add_argument("--rows", default="BENCHMARKS.md", help="file the table rows are appended to")
    ap.add_argument("--profile", type=int, default=0, help="also time the parts at this batch size")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a WorldConfig override (repeatable), e.g. --set plan_iters=4")
    a = ap.parse_args(argv)
    import dataclasses
    over = {}
    for kv in a.set:
        k, v = kv.split("=", 1)
        over[k] = type(getattr(WorldConfig(), k))(v)
    world = World(dataclasses.replace(WorldConfig(L=a.L, M=a.M), **over))
    t0 = time.perf_counter()
    floors = generate_split("hm3d", "train", 0, a.floors, M=a.M)
    jax.block_until_ready(floors)
    gen_s = time.perf_counter() - t0
    params = EnvParams.from_floors(floors)
    date, sha, mach = datetime.date.today().isoformat(), commit(), machine()
    cfg = f"L={a.L} M={a.M} rays={world.config.n_rays} plan_iters={world.config.plan_iters}" + \
        "".join(f" {kv}" for kv in a.set if not kv.startswith(("n_rays", "plan_iters")))
    rows = []
    print(f"{mach}: {a.floors} hm3d floors generated in {gen_s:.1f} s (incl. compile)")
    ref = bench_numpy(world, params, a.numpy_steps)
    rows.append((date, sha, mach, "world step, numpy reference", cfg, 1, f"{ref:,.0f} frames/s"))
    print(f"numpy reference: {ref:,.1f} frames/s")
    print(f"{'B':>6} {'frames/s':>14} {'x numpy':>9} {'compile s':>10} {'MB/env':>8}")
    for B in [int(b) for b in a.batches.split(",")]:
        fps, comp, per_env = bench_world(world, params, B, a.steps)
        print(f"{B:>6} {fps:>14,.0f} {fps / ref:>9,.0f} {comp:>10.1f} {per_env / 2**20:>8.2f}")
        rows.append((date, sha, mach, "world step (random goals, planner in loop)", cfg, B,
                     f"{fps:,.0f} frames/s"))
    rows.append((date, sha, mach, "env state memory per floor", cfg, "-",
                 f"{per_env / 2**20:.2f} MB (+ {a.M * a.M / 2**20:.2f} MB bank floor)"))
    if a.profile:
        print(f"parts at B={a.profile} (ms per batched call):")
        for k, v in profile(world, params, a.profile).items():
            print(f"  {k:28s} {v:9.2f} ms")
    if not a.no_append:
        append_rows(rows, a.rows)


if __name__ == "__main__":
    main()
