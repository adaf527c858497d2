"""Depth camera speed: frames per second of ``mjx.ray`` depth images for B different buildings.

  python -m envs.depth_benchmark                         # B = 1, 4 at 64x80 and 120x160 (CPU: quick)
  python -m envs.depth_benchmark --batches 64,256 --preset hm3d --no-append

Each timed call is one ``jit(vmap(depth_camera))`` over B buildings (padded to one geom count, one
shared mjx Model) at B random navigable poses; compile time is excluded and printed. The buildings
are generated once (``--preset``, 2-4 floors); the geom count is the batch's largest. A batch that
fails (out of memory) is reported and skipped. Rows go to BENCHMARKS.md
(``envs.benchmark.append_rows``). JAX's GPU memory preallocation is left at its default.
"""
import argparse
import datetime
import time

import jax
import jax.numpy as jnp
import numpy as np

from envs.benchmark import append_rows, commit, machine
from envs.building import NAVIGABLE, building_boxes, generate_building, mjx_scene
from envs.depth import HFOV_DEG, RANGE_M, depth_camera, scene_model


def scenes(n, preset):
    """n buildings: (shared mjx Model, stacked SceneArrays, navigable poses [n, 4], geom count)."""
    buildings = [generate_building(i, preset=preset) for i in range(n)]
    G = max(len(building_boxes(b)[3]) for b in buildings)
    built = [mjx_scene(b, G) for b in buildings]
    rng = np.random.default_rng(0)
    poses = []
    for b in buildings:
        f = int(b.start_floor)
        rr, cc = np.nonzero(b.cells[f] & NAVIGABLE)
        i = rng.integers(rr.size)
        res = float(b.resolution)
        poses.append([b.origin[0] + (cc[i] + 0.5) * res, b.origin[1] + (rr[i] + 0.5) * res,
                      b.floor_z[f], rng.uniform(-np.pi, np.pi)])
    stacked = jax.tree.map(lambda *x: jnp.stack(x), *[s for _, s in built])
    return scene_model(built[0][0]), stacked, jnp.asarray(poses, jnp.float32), G


def bench(model, stacked, poses, B, H, W, calls):
    idx = np.arange(B) % poses.shape[0]
    sc = jax.tree.map(lambda x: x[idx], stacked)
    p = poses[idx]
    fn = jax.jit(jax.vmap(lambda s, q: depth_camera(model, s, q, height=H, width=W)))
    t0 = time.perf_counter()
    jax.block_until_ready(fn(sc, p))
    comp = time.perf_counter() - t0
    turned = jax.block_until_ready([p.at[:, 3].add(0.1 * (k + 1)) for k in range(calls)])  # not timed
    t0 = time.perf_counter()
    for q in turned:
        out = fn(sc, q)
    jax.block_until_ready(out)
    return B * calls / (time.perf_counter() - t0), comp


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batches", default="1,4")
    ap.add_argument("--sizes", default="64x80,120x160", help="H x W rays per image")
    ap.add_argument("--buildings", type=int, default=4, help="distinct buildings (cycled to B)")
    ap.add_argument("--preset", default="small")
    ap.add_argument("--calls", type=int, default=3, help="timed calls per measurement")
    ap.add_argument("--no-append", action="store_true")
    ap.add_argument("--rows", default="BENCHMARKS.md")
    a = ap.parse_args(argv)
    t0 = time.perf_counter()
    model, stacked, poses, G = scenes(a.buildings, a.preset)
    date, sha, mach = datetime.date.today().isoformat(), commit(), machine()
    print(f"{mach}: {a.buildings} {a.preset} buildings, {G} box geoms each, built in "
          f"{time.perf_counter() - t0:.1f} s")
    print(f"{'rays':>9} {'B':>6} {'frames/s':>11} {'Mrays/s':>9} {'compile s':>10}")
    rows = []
    for size in a.sizes.split(","):
        H, W = (int(v) for v in size.split("x"))
        for B in (int(v) for v in a.batches.split(",")):
            try:
                fps, comp = bench(model, stacked, poses, B, H, W, a.calls)
            except Exception as e:  # XlaRuntimeError RESOURCE_EXHAUSTED: report, go on
                print(f"{size:>9} {B:>6}  failed: {str(e).splitlines()[0][:100]}")
                continue
            print(f"{size:>9} {B:>6} {fps:>11,.1f} {fps * H * W / 1e6:>9.2f} {comp:>10.1f}")
            cfg = f"{H}x{W} rays, {G} boxes ({a.preset}), hfov {HFOV_DEG:g}, range {RANGE_M:g} m"
            rows.append((date, sha, mach, "depth camera (mjx.ray)", cfg, B, f"{fps:,.1f} frames/s"))
    if not a.no_append:
        append_rows(rows, a.rows)


if __name__ == "__main__":
    main()
