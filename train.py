"""Train an exploration policy (LITE-2D by default) with PPO on procedural floors.

  python train.py                                   # the CPU default: small floors, minutes
  python train.py --config configs/lite2d.yaml      # the paper's setting (L=240, M=480)
  python train.py train.policy=ans_global ppo.num_envs=32
  python train.py --resume runs/lite2d-...                # continue a killed run

At the end the policy and the random-goal explorer run one episode on each of the same held-out
'val' floors, and the script says whether the policy covers more.
"""
import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")   # XLA's CPU QR (orthogonal init) oversubscribes

import argparse
import json
import sys
import time

import jax
import jax.numpy as jnp

from envs.procedural import generate_split
from envs.world import EnvParams, World
from lite_jax import checkpoint
from lite_jax.config import load_config, to_dict
from lite_jax.optim import adamw
from lite_jax.policies import make_policy
from lite_jax.ppo import init_train_state, make_update
from lite_jax.rollout import policy_goals, random_goals, run_episodes


def floor_bank(tc, world, split, start, count):
    return EnvParams.from_floors(generate_split(tc.preset, split, start, count, M=world.config.M))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", help="YAML file with sections world, ppo, train (default: configs/default.yaml)")
    ap.add_argument("--run-dir", default=None, help="default: runs/<policy>-<time>")
    ap.add_argument("--resume", metavar="RUN_DIR", help="continue a run from its last checkpoint")
    ap.add_argument("overrides", nargs="*", help="section.key=value")
    a = ap.parse_args(argv)
    try:
        if a.resume:   # the run's own resolved config; overrides may extend it (e.g. iterations)
            with open(os.path.join(a.resume, "config.json")) as f:
                saved = json.load(f)
            base = [f"{s}.{k}={json.dumps(v)}" for s, d in saved.items() for k, v in d.items()]
            cfg = load_config(None, base + a.overrides)
        else:
            config = a.config or os.path.join(os.path.dirname(os.path.abspath(__file__)), "configs",
                                              "default.yaml")
            cfg = load_config(config, a.overrides)
    except (ValueError, OSError) as e:
        sys.exit(f"train.py: {e}")
    wc, pc, tc = cfg["world"], cfg["ppo"], cfg["train"]
    run_dir = a.resume or a.run_dir or os.path.join("runs", f"{tc.policy}-{time.strftime('%Y%m%d-%H%M%S')}")
    os.makedirs(run_dir, exist_ok=True)
    with open(os.path.join(run_dir, "config.json"), "w") as f:
        json.dump(to_dict(cfg), f, indent=2)

    world = World(wc)
    key = jax.random.PRNGKey(tc.seed)
    k_pol, k_ts, k_eval = jax.random.split(key, 3)
    policy = make_policy(tc.policy, k_pol, wc.L)
    opt = adamw(tc.lr, max_grad_norm=tc.max_grad_norm)

    def bank_start(it):   # the bank is refreshed with never-seen floors every refresh_every iterations
        return (it // tc.refresh_every) * tc.floors
    params = floor_bank(tc, world, "train", bank_start(1), tc.floors)
    ts = init_train_state(world, policy, opt, params, pc, k_ts)
    done_its = 0
    state_path = os.path.join(run_dir, "state.npz")
    if a.resume:
        if not os.path.exists(state_path):
            sys.exit(f"train.py: {state_path} does not exist: nothing to resume")
        ts, meta = checkpoint.load(state_path, ts)
        done_its = int(meta["iteration"])
        params = floor_bank(tc, world, "train", bank_start(done_its + 1), tc.floors)
        print(f"resuming {run_dir} after iteration {done_its}")
    update = jax.jit(make_update(world, opt, pc))
    n_params = sum(x.size for x in jax.tree.leaves(policy))
    print(f"{tc.policy}: {n_params:,} parameters; {pc.num_envs} envs x {pc.num_steps} decisions x "
          f"{wc.frames_per_goal} frames per iteration; run dir {run_dir}")

    log_path = os.path.join(run_dir, "metrics.jsonl")
    if a.resume and os.path.exists(log_path):   # drop lines written after the checkpoint
        with open(log_path) as f:
            keep = [l for l in f if json.loads(l)["iteration"] <= done_its]
        with open(log_path, "w") as f:
            f.writelines(keep)
    log = open(log_path, "a")
    t_start = time.perf_counter()
    for it in range(done_its + 1, tc.iterations + 1):
        if bank_start(it) != bank_start(it - 1):
            params = floor_bank(tc, world, "train", bank_start(it), tc.floors)
        t0 = time.perf_counter()
        ts, m = update(ts, params)
        m = {k: float(v) for k, v in jax.device_get(m).items()}
        dt = time.perf_counter() - t0
        m.update(iteration=it, frames=int(ts.frames), seconds=time.perf_counter() - t_start,
                 fps=pc.num_envs * pc.num_steps * wc.frames_per_goal / dt)
        log.write(json.dumps(m) + "\n")
        log.flush()
        print(f"[{it:4d}/{tc.iterations}] frames {m['frames']:>9,}  {m['fps']:>7,.0f} f/s  "
              f"reward {m['reward']:.3f}  ep CR {m['episode_coverage']:.3f}  "
              f"loss pi {m['policy_loss']:+.3f} v {m['value_loss']:.3f}", flush=True)
        if it % tc.checkpoint_every == 0 or it == tc.iterations:
            meta = {"policy": tc.policy, "iteration": it, "frames": int(ts.frames), "config": to_dict(cfg)}
            checkpoint.save(os.path.join(run_dir, "policy.npz"), ts.policy, meta)
            checkpoint.save(state_path, ts, meta)

    # held-out comparison with the random-goal explorer on the same floors and seeds
    val = floor_bank(tc, world, "val", 0, tc.eval_floors)
    ids = jnp.arange(tc.eval_floors)

    ev = jax.jit(lambda choose, k: run_episodes(world, val, choose, k, ids), static_argnums=0)
    cr_policy = float(ev(policy_goals(ts.policy, wc.L), k_eval)[0]["coverage_ratio"].mean())
    cr_random = float(ev(random_goals(wc.L), k_eval)[0]["coverage_ratio"].mean())
    verdict = "above" if cr_policy > cr_random else "NOT above"
    summary = {"coverage_policy": cr_policy, "coverage_random": cr_random,
               "frames": int(ts.frames), "seconds": time.perf_counter() - t_start}
    with open(os.path.join(run_dir, "final.json"), "w") as f:
        json.dump(summary, f, indent=2)
    print(f"held-out val floors ({tc.eval_floors}): {tc.policy} CR {cr_policy:.3f} vs random goals "
          f"CR {cr_random:.3f}: the policy is {verdict} the random-goal explorer")


if __name__ == "__main__":
    main()
