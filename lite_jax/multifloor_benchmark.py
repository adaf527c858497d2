"""Multi-floor speed: frames per second of MultiFloorWorld (the 2D world, the floor-stair topology
and the policy switcher; Nearest Frontier chooses the goals) over batches of procedural buildings.

  python -m lite_jax.multifloor_benchmark                      # B = 1, 16, 64 at M=240 and M=480
  python -m lite_jax.multifloor_benchmark --batches 1,4 --Ms 240 --no-append

Each measurement is one compiled ``lax.scan`` over decisions of ``jit(vmap(step))`` from the
buildings' reset, as ``run_building_episodes`` runs them (compile time excluded and printed): a
warm-up call, then a timed one that continues from its state. Frames are low-level steps (25 per
decision). Rows go to BENCHMARKS.md.
"""
import argparse
import datetime
import time

import jax
import jax.numpy as jnp

from envs.benchmark import append_rows, commit, machine
from envs.building import stack_buildings
from envs.world import WorldConfig
from lite_jax.explorers import nearest_frontier
from lite_jax.multifloor import MultiFloorWorld, generate_buildings


def bench(mfw, buildings, decisions):
    B = buildings.cells.shape[0]
    choose = nearest_frontier(mfw.world)

    def run(state, key):
        def body(state, k):
            k_goal, k_env = jax.random.split(k)
            action = choose(k_goal, jax.vmap(mfw.observe)(state))
            return jax.vmap(mfw.step)(jax.random.split(k_env, B), state, action, buildings), None
        return jax.lax.scan(body, state, jax.random.split(key, decisions))[0]

    state = jax.jit(jax.vmap(mfw.reset))(jax.random.split(jax.random.PRNGKey(0), B), buildings)
    t0 = time.perf_counter()
    run = jax.jit(run).lower(state, jax.random.PRNGKey(1)).compile()
    compile_s = time.perf_counter() - t0
    state = jax.block_until_ready(run(state, jax.random.PRNGKey(1)))      # warm-up: under way
    t0 = time.perf_counter()
    jax.block_until_ready(run(state, jax.random.PRNGKey(2)))
    return B * decisions * mfw.config.frames_per_goal / (time.perf_counter() - t0), compile_s


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batches", default="1,16,64")
    ap.add_argument("--Ms", default="240,480", help="global map sizes (eval.py --multi-floor: 240, "
                    "480 with the shipped LITE-2D)")
    ap.add_argument("--decisions", type=int, default=4, help="decisions (25 frames each) per timed call")
    ap.add_argument("--floors", type=int, default=2, help="floors per building")
    ap.add_argument("--no-append", action="store_true")
    ap.add_argument("--rows", default="BENCHMARKS.md", help="file the table rows are appended to")
    a = ap.parse_args(argv)
    date, sha, mach = datetime.date.today().isoformat(), commit(), machine()
    batches = [int(b) for b in a.batches.split(",")]
    rows = []
    print(f"{mach}, commit {sha}")
    print(f"{'M':>5} {'B':>5} {'frames/s':>12} {'compile s':>10}")
    for M in [int(m) for m in a.Ms.split(",")]:
        world = WorldConfig(L=240, M=M, episode_frames=500)
        mfw = MultiFloorWorld(world)
        pool = generate_buildings("val", 0, max(batches), a.floors, "small", M)
        for B in batches:
            buildings = jax.tree.map(jnp.asarray, stack_buildings(pool[:B]))
            fps, comp = bench(mfw, buildings, a.decisions)
            print(f"{M:>5} {B:>5} {fps:>12,.0f} {comp:>10.1f}")
            rows.append((date, sha, mach, "multi-floor step (Nearest Frontier in the topology, 2d sensing)",
                         f"L=240 M={M}, {a.floors}-floor small buildings", B, f"{fps:,.0f} frames/s"))
    if not a.no_append:
        append_rows(rows, a.rows)


if __name__ == "__main__":
    main()
