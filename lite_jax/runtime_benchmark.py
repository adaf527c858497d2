"""Per-frame latency of the deployment runtime on ONE CPU core (the robot's budget).

  python -m lite_jax.runtime_benchmark                  # paper scale: M=480, L=240, 120 x 160 depth
  python -m lite_jax.runtime_benchmark --frames 100 --no-append

A simulator episode with the depth camera (a procedural test building at M=480, Nearest
Frontier) is recorded first, then timed through the runtime frame by frame: the semantic mapping of
one depth frame (``MultiFloorWorld.map_depth``), one policy decision at L=240 (LITE-2D and ANS
Global bundles: the observation and the forward pass), and the whole ``Explorer.step`` (mapping,
topology and FSM, and on decision frames the explorer), split into frames with and without a
decision. The process is pinned to one core and XLA to one thread before JAX starts. Medians over
the frames (compile excluded); rows go to BENCHMARKS.md. Targets (issue): decision <= 20 ms,
mapping <= 5 ms.
"""
import os

os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") +
                           " --xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1").strip()
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
if hasattr(os, "sched_setaffinity"):
    os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})

import argparse  # noqa: E402
import datetime  # noqa: E402
import time  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from envs.benchmark import append_rows, commit, machine  # noqa: E402
from envs.depth import scene_model  # noqa: E402
from envs.world import WorldConfig  # noqa: E402
from lite_jax.bundle import load_bundle  # noqa: E402
from lite_jax.explorers import BASELINES  # noqa: E402
from envs.semantic_map import free_ray_length  # noqa: E402
from lite_jax.multifloor import (MultiFloorWorld, cell_pose, depth_scenes, generate_buildings,  # noqa: E402
                                 record_episode)
from lite_jax.runtime import Explorer  # noqa: E402

BUNDLES = os.path.join(os.path.dirname(os.path.abspath(__file__)), "bundles")


def timed(fn, reps):
    """Median ms of ``fn()`` after a compile and a warm-up call."""
    for _ in range(2):
        jax.block_until_ready(fn())
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t0)
    return 1000 * float(np.median(ts))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=200, help="frames of the recorded episode")
    ap.add_argument("--depth-hw", default="120x160")
    ap.add_argument("--M", type=int, default=480)
    ap.add_argument("--reps", type=int, default=30)
    ap.add_argument("--no-append", action="store_true")
    ap.add_argument("--rows", default="BENCHMARKS.md")
    a = ap.parse_args(argv)
    H, W = (int(v) for v in a.depth_hw.split("x"))
    world = WorldConfig(L=240, M=a.M)
    b = generate_buildings("test", 0, 1, n_floors=2, M=a.M)
    mj, scenes = depth_scenes(b)
    scene = jax.tree.map(lambda x: x[0], scenes)
    mfw = MultiFloorWorld(world, sensing="depth", model=scene_model(mj), depth_hw=(H, W),
                          known_coverage=False)
    t0 = time.perf_counter()
    rec = record_episode(mfw, b[0], scene, BASELINES["nearest_frontier"][1](mfw.world),
                         jax.random.key(0), max_frames=a.frames)
    n = len(rec["pose"])
    print(f"recorded {n} frames of {H} x {W} depth at M={a.M} in {time.perf_counter() - t0:.0f} s; "
          f"{machine()}, one core")

    rows, results = [], []
    origin, k = jnp.asarray(rec["origin"]), jnp.asarray(rec["intrinsics"], jnp.float32)
    res = jnp.float32(world.cell_size)
    max_dist = free_ray_length((H, W), rec["intrinsics"], world.range_m, mfw.camera_pitch_deg)
    mapping = jax.jit(lambda d, lab, p: mfw.map_depth(d, lab, p, cell_pose(p, origin, res), origin, k,
                                                      max_dist))
    i = [0]

    def one_map():
        i[0] = (i[0] + 1) % n
        return mapping(jnp.asarray(rec["depth"][i[0]]), jnp.asarray(rec["labels"][i[0]]),
                       jnp.asarray(rec["pose"][i[0]]))
    results.append(("mapping of one depth frame", f"{H}x{W} depth, M={a.M}", timed(one_map, a.reps)))

    obs = jax.tree.map(lambda x: x[None], mfw.observe(mfw.initial_state(jnp.array([a.M / 2, a.M / 2, 0.0]), 1)))
    for name in ("lite2d", "ans_global"):
        policy, _ = load_bundle(os.path.join(BUNDLES, name))
        fwd = jax.jit(lambda m, o: jax.vmap(policy)(m, o))
        results.append((f"policy forward pass ({name})", "L=240, 8 x L x L observation",
                        timed(lambda: fwd(obs.maps, obs.orientation), a.reps)))
    nf = jax.jit(BASELINES["nearest_frontier"][1](mfw.world))
    results.append(("explorer decision (nearest_frontier)", "L=240",
                    timed(lambda: nf(jax.random.key(0), obs), a.reps)))

    for name in ("lite2d", "nearest_frontier"):
        if name == "lite2d":
            ex = Explorer.from_bundle(os.path.join(BUNDLES, name), stairs="ground_truth",
                                      origin=rec["origin"])
        else:
            ex = Explorer(world, name, stairs="ground_truth", origin=rec["origin"])
        for warm in range(2):     # compile both branches (decision frames and the others)
            ex.step(rec["depth"][warm], rec["intrinsics"], rec["pose"][warm], labels=rec["labels"][warm])
        ex.reset()
        dec, other = [], []
        for j in range(n):
            t = time.perf_counter()
            d = ex.step(rec["depth"][j], rec["intrinsics"], rec["pose"][j], labels=rec["labels"][j])
            (dec if j % world.frames_per_goal == 0 else other).append(time.perf_counter() - t)
            assert not d.events, d.events
        cfg = f"{H}x{W} depth, M={a.M}, L=240, ground-truth stairs"
        results.append((f"runtime step, decision frame ({name})", cfg, 1000 * float(np.median(dec))))
        results.append((f"runtime step, other frame ({name})", cfg, 1000 * float(np.median(other))))

    date, sha, mach = datetime.date.today().isoformat(), commit(), machine()
    print(f"{'benchmark':<44} {'config':<44} {'ms':>8}")
    for bench, cfg, ms in results:
        print(f"{bench:<44} {cfg:<44} {ms:8.2f}")
        rows.append((date, sha, mach + ", 1 core", f"runtime latency: {bench}", cfg, 1, f"{ms:.2f} ms/frame"))
    if not a.no_append:
        append_rows(rows, a.rows)
        print(f"appended {len(rows)} rows to {a.rows}")


if __name__ == "__main__":
    main()
