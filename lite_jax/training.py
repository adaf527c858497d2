"""Training runs of train.py: the floor bank and its refresh, the run loop (checkpoints by
iteration and wall time, a stop on divergence), and the held-out check against random goals."""
import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")   # XLA's CPU QR (orthogonal init) oversubscribes

import dataclasses
import json
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from envs.procedural import generate_floors, generate_split
from envs.pytree import replace
from envs.world import EnvParams, World
from lite_jax import checkpoint
from lite_jax.config import load_config, to_dict
from lite_jax.explorers import random_goals
from lite_jax.goal_rule import through
from lite_jax.optim import adamw
from lite_jax.policies import make_policy
from lite_jax.ppo import init_train_state, make_mesh, make_update, shard_train_state
from lite_jax.rollout import policy_goals, run_episodes


def floor_bank(tc, world, indices):
    """The training bank: floors ``indices`` of the train split. Resets draw from its first
    train.floors; the other num_envs slots hold the floors of episodes still running."""
    return EnvParams.from_floors(generate_floors(tc.preset, "train", indices, M=world.config.M),
                                 reset_floors=tc.floors)


def bank_start(tc, it):
    """The first never-seen floor of iteration it's bank (refreshed every train.refresh_every)."""
    return (it // tc.refresh_every) * tc.floors


def initial_bank_index(tc, num_envs):
    """Train-split indices of the first bank: its train.floors, then filler for the running slots."""
    head = bank_start(tc, 1) + np.arange(tc.floors)
    return np.concatenate([head, head[np.arange(num_envs) % tc.floors]])


def refresh_bank(tc, it, index, floor_id):
    """A bank refresh at iteration it, keeping every running episode on its own floor: (the new
    bank's train-split indices, each env's slot in it). New episodes draw from train.floors
    never-seen floors; env i's running episode continues on its floor, now at slot floors + i."""
    floor_id = np.asarray(floor_id)
    head = bank_start(tc, it) + np.arange(tc.floors)
    return np.concatenate([head, index[floor_id]]), tc.floors + np.arange(floor_id.size, dtype=np.int32)


def log_std_lr_scale(tc):
    """The optimiser's per-leaf lr multipliers: train.log_std_lr / train.lr for the goal's log_std
    (Adam moves a leaf by about lr per step, so at lr 2.5e-4 the std can fall only ~e^-0.5 in 15 M
    frames), 0 when it is annealed (train.goal_std_final), 1 elsewhere. None: all at lr."""
    if tc.log_std_lr == 0 and tc.goal_std_final == 0:
        return None
    ratio = 0.0 if tc.goal_std_final > 0 else tc.log_std_lr / tc.lr
    return lambda p: replace(jax.tree_util.tree_map(lambda _: 1.0, p), log_std=ratio)


def annealed_goal_std(tc, it, std0):
    """train.goal_std_final > 0: the goal std of iteration it (1-based), geometric from std0 at the
    first iteration to goal_std_final at the last (wide goals explore early, sharp ones finish).
    The schedule spans train.iterations: a resume that extends them stretches what is left."""
    frac = (it - 1) / max(tc.iterations - 1, 1)
    return std0 * (tc.goal_std_final / std0) ** frac


def initial_policy(tc, wc, key):
    """The policy a run starts from: fresh (``make_policy``) or, with ``train.init_from``, the
    weights of a bundle / run / policy.npz of the same policy, L and G (train.goal_std > 0 resets
    their goal std). Raises ValueError naming the file."""
    goal_std = {"goal_std": tc.goal_std} if tc.goal_std > 0 else {}
    if not tc.init_from:
        return make_policy(tc.policy, key, wc.L, **goal_std)
    from lite_jax.bundle import load_any
    try:
        name, policy, world, _, _ = load_any(tc.init_from)
    except ValueError as e:   # (a BundleError is one)
        raise ValueError(f"train.init_from: {e}") from None
    if name != tc.policy:
        raise ValueError(f"train.init_from: {tc.init_from} holds a {name!r} policy; this run trains "
                         f"train.policy={tc.policy!r}")
    for field, ours in (("L", wc.L), ("G", wc.observed_global)):   # what the policy observes
        if int(world[field]) != ours:
            raise ValueError(f"train.init_from: {tc.init_from} was trained at {field}={world[field]}; this run "
                             f"observes {field}={ours}")
    if goal_std:
        fresh = make_policy(tc.policy, key, wc.L, **goal_std)
        policy = replace(policy, log_std=fresh.log_std)
    return policy


def init_distributed():
    """Join a multi-host run when its usual environment variables are set (JAX's coordinator
    variables, SLURM or Open MPI); a single process otherwise."""
    if any(v in os.environ for v in ("JAX_COORDINATOR_ADDRESS", "SLURM_NTASKS", "OMPI_COMM_WORLD_SIZE")):
        jax.distributed.initialize()


def host_copy(tree):
    """Numpy copy of a (possibly sharded over several hosts) pytree, on every process."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils
        return multihost_utils.process_allgather(tree, tiled=True)
    return jax.device_get(tree)


class MetricsLog:
    """metrics.jsonl of a run (lines after a resumed checkpoint dropped), and TensorBoard scalars
    under tb/ when the tensorboard package is installed."""

    def __init__(self, run_dir, done_its):
        self.path = os.path.join(run_dir, "metrics.jsonl")
        if os.path.exists(self.path):
            with open(self.path) as f:
                keep = [line for line in f if json.loads(line)["iteration"] <= done_its]
            checkpoint.atomic_write(self.path, lambda f: f.write("".join(keep).encode()))
        self.file = open(self.path, "a")
        self.tb = None
        try:
            from tensorboard.compat.proto import event_pb2, summary_pb2
            from tensorboard.summary.writer.event_file_writer import EventFileWriter
            self.tb = EventFileWriter(os.path.join(run_dir, "tb"))
            self._pb = event_pb2, summary_pb2
        except ImportError:
            pass

    def write(self, m):
        self.file.write(json.dumps(m) + "\n")
        self.file.flush()
        if self.tb is not None:
            event_pb2, summary_pb2 = self._pb
            values = [summary_pb2.Summary.Value(tag=k, simple_value=v) for k, v in m.items()]
            self.tb.add_event(event_pb2.Event(step=int(m["frames"]), wall_time=time.time(),
                                              summary=summary_pb2.Summary(value=values)))
            self.tb.flush()

    def close(self):
        self.file.close()
        if self.tb is not None:
            self.tb.close()


def clock(seconds):
    seconds = int(round(seconds))
    return f"{seconds // 3600}:{seconds // 60 % 60:02d}:{seconds % 60:02d}" if seconds >= 3600 \
        else f"{seconds // 60}:{seconds % 60:02d}"


def progress(it, total, m, eta):
    """One line per iteration with the elapsed time and the ETA (None: not known yet); redrawn in
    place on a terminal."""
    done = int(24 * it / total)
    line = (f"[{'#' * done}{'.' * (24 - done)}] {it}/{total}  {clock(m['seconds'])} "
            f"ETA {'?' if eta is None else clock(eta)}  frames {m['frames']:,}  "
            f"{m['fps']:,.0f} f/s  ep CR {m['episode_coverage']:.3f}  reward {m['reward']:.3f}  "
            f"loss pi {m['policy_loss']:+.3f} v {m['value_loss']:.3f}  goal std {m['goal_std']:.3g}"
            + (f"  own {m['own_decisions']:.2f}" if "own_decisions" in m else ""))
    tty = sys.stdout.isatty()
    print(("\r" + line + "\x1b[K") if tty else line, end="\n" if not tty or it == total else "", flush=True)


def run(a):
    """A training run of train.py's parsed arguments ``a`` (config, run_dir, resume, overrides)."""
    t_main = time.perf_counter()
    try:
        if a.resume:   # the run's own resolved config; overrides may extend it (e.g. iterations)
            with open(os.path.join(a.resume, "config.json")) as f:
                saved = json.load(f)
            base = [f"{s}.{k}={json.dumps(v)}" for s, d in saved.items() for k, v in d.items()]
            cfg = load_config(None, base + a.overrides)
        else:
            cfg = load_config(a.config, a.overrides)
    except (ValueError, OSError) as e:
        sys.exit(f"train.py: {e}")
    wc, pc, tc = cfg["world"], cfg["ppo"], cfg["train"]
    init_distributed()
    writer = jax.process_index() == 0   # only process 0 writes checkpoints and logs
    try:
        mesh = make_mesh(tc.devices, "config key train.devices") if tc.devices != 1 else None
    except ValueError as e:
        sys.exit(f"train.py: {e}")
    run_dir = a.resume or a.run_dir or os.path.join("runs", f"{tc.policy}-{time.strftime('%Y%m%d-%H%M%S')}")

    world = World(wc)
    key = jax.random.PRNGKey(tc.seed)
    k_pol, k_ts, k_eval = jax.random.split(key, 3)
    try:   # (a resumed run's weights come from its own state)
        policy = initial_policy(dataclasses.replace(tc, init_from="") if a.resume else tc, wc, k_pol)
    except ValueError as e:
        sys.exit(f"train.py: {e}")
    policy0 = policy   # the weights it started from, beside the trained ones in the final check
    opt = adamw(tc.lr, max_grad_norm=tc.max_grad_norm, lr_scale=log_std_lr_scale(tc))

    try:
        update = jax.jit(make_update(world, opt, pc, mesh))
    except ValueError as e:
        sys.exit(f"train.py: {e}")
    if writer:   # (every input checked: a bad one makes no run folder)
        text = json.dumps(to_dict(cfg), indent=2).encode()
        checkpoint.atomic_write(os.path.join(run_dir, "config.json"), lambda f: f.write(text))
    bank_index = initial_bank_index(tc, pc.num_envs)
    params = floor_bank(tc, world, bank_index)
    ts = init_train_state(world, policy, opt, params, pc, k_ts)
    done_its = 0
    state_path = os.path.join(run_dir, "state.npz")
    if a.resume:
        if not os.path.exists(state_path):
            sys.exit(f"train.py: {state_path} does not exist: nothing to resume")
        ts, meta = checkpoint.load(state_path, ts)
        done_its = int(meta["iteration"])
        bank_index = np.asarray(meta["bank"], np.int64)   # the running episodes' floors with it
        params = floor_bank(tc, world, bank_index)
        print(f"resuming {run_dir} after iteration {done_its}")
    # committed to its device(s) from the start, as update's outputs are: a state that mixed
    # uncommitted leaves with committed ones (the annealed log_std below) compiled update twice
    ts = shard_train_state(ts, mesh) if mesh is not None else jax.device_put(ts, jax.devices()[0])
    n_params = sum(x.size for x in jax.tree.leaves(policy))
    print(f"{tc.policy}: {n_params:,} parameters; {pc.num_envs} envs x {pc.num_steps} decisions x "
          f"{wc.frames_per_goal} frames per iteration on {1 if mesh is None else mesh.devices.size} "
          f"device(s); run dir {run_dir}")

    log = MetricsLog(run_dir, done_its) if writer else None
    t_start = t_saved = time.perf_counter()
    first = None   # (iteration, seconds) at the end of this process's first iteration
    std0 = float(jnp.exp(policy.log_std[0]))
    for it in range(done_its + 1, tc.iterations + 1):
        if bank_start(tc, it) != bank_start(tc, it - 1):
            bank_index, slots = refresh_bank(tc, it, bank_index, host_copy(ts.env_state.floor_id))
            params = floor_bank(tc, world, bank_index)
            floor_id = jax.device_put(slots, ts.env_state.floor_id.sharding)
            ts = replace(ts, env_state=replace(ts.env_state, floor_id=floor_id))
        if tc.goal_std_final > 0:
            log_std = ts.policy.log_std
            log_std = jax.device_put(jnp.full_like(log_std, np.log(annealed_goal_std(tc, it, std0))),
                                     log_std.sharding)
            ts = replace(ts, policy=replace(ts.policy, log_std=log_std))
        t0 = time.perf_counter()
        ts, m = update(ts, params)
        m = {k: float(v) for k, v in jax.device_get(m).items()}
        bad = next((k for k in ("policy_loss", "value_loss", "imitation_nll", "approx_kl", "entropy")
                    if k in m and not np.isfinite(m[k])), None)
        if bad is not None:
            sys.exit(f"train.py: iteration {it}: {bad} is {m[bad]}: training diverged; the last good "
                     f"checkpoint stays in {run_dir}")
        dt = time.perf_counter() - t0
        m.update(iteration=it, frames=int(ts.frames), seconds=time.perf_counter() - t_start,
                 fps=pc.num_envs * pc.num_steps * wc.frames_per_goal / dt)
        # the ETA from this process's iterations after its first (which compiled update)
        first = first or (it, m["seconds"])
        eta = (m["seconds"] - first[1]) / (it - first[0]) * (tc.iterations - it) if it > first[0] else None
        if writer:
            log.write(m)
            progress(it, tc.iterations, m, eta)
        # by iteration, and by wall time (a kill loses at most checkpoint_minutes); one process
        # decides for all of them: every process takes part in host_copy's collective
        due = time.perf_counter() - t_saved >= 60 * tc.checkpoint_minutes
        if jax.process_count() > 1:
            from jax.experimental import multihost_utils
            due = bool(multihost_utils.broadcast_one_to_all(np.bool_(due)))
        if it % tc.checkpoint_every == 0 or it == tc.iterations or due:
            t_saved = time.perf_counter()
            host_ts = host_copy(ts)   # a collective on several hosts: every process takes part
            bad = checkpoint.first_nonfinite(host_ts.policy)
            if bad is not None:
                sys.exit(f"train.py: iteration {it}: parameter {bad} is not finite: training diverged; "
                         f"nothing saved, the last good checkpoint stays in {run_dir}")
            if writer:
                meta = {"policy": tc.policy, "iteration": it, "frames": int(ts.frames), "config": to_dict(cfg)}
                checkpoint.save(os.path.join(run_dir, "policy.npz"), host_ts.policy, meta)
                checkpoint.save(state_path, host_ts, dict(meta, bank=bank_index.tolist()))
    if not writer:
        return
    log.close()
    if tc.eval_floors == 0:
        print("train.eval_floors=0: no held-out comparison")
        return
    policy = ts.policy if mesh is None else jax.tree.map(jnp.asarray, host_copy(ts.policy))
    final = held_out_check(world, tc, pc, policy, k_eval, initial=policy0)
    episode_its = -(-wc.decisions_per_episode // pc.num_steps)
    final.update(frames=int(ts.frames), seconds=time.perf_counter() - t_main, **curve_tenths(log.path, episode_its))
    text = json.dumps(final, indent=2).encode()
    checkpoint.atomic_write(os.path.join(run_dir, "final.json"), lambda f: f.write(text))
    role = f" as {pc.fallback_for}'s fallback" if pc.fallback_for else ""
    print(f"held-out val floors ({final['floors']}, one episode each): {tc.policy}{role} CR "
          f"{final['coverage_policy']:.3f} vs random goals{role} CR {final['coverage_random']:.3f}: margin "
          f"{final['margin']:+.3f} ± {final['standard_error']:.3f} (standard error over floors): the policy is "
          f"{VERDICTS[final['verdict']]} the random-goal explorer")
    print(f"the weights it started from: CR {final['coverage_initial']:.3f} on the same episodes; episode CR in "
          f"training {final['episode_coverage_first_tenth']:.3f} over its first tenth, "
          f"{final['episode_coverage_last_tenth']:.3f} over its last; {clock(final['seconds'])} in all")
    print(f"next: python eval.py --checkpoint {run_dir}        # evaluate it beside the baselines\n"
          f"      python -m lite_jax.export {run_dir} BUNDLE   # export it for the runtime (ONNX included)")


def curve_tenths(metrics_path, episode_iterations=1):
    """Mean CR of the episodes that ended over the first and the last tenth of a run's iterations
    (metrics.jsonl), each episode counted once (an iteration's mean weighted by its episodes). A
    tenth spans at least ``episode_iterations`` (the iterations one whole episode takes): before
    the first episodes reach their time limit only quick successes end."""
    with open(metrics_path) as f:
        rows = [json.loads(line) for line in f]
    cr = np.array([r["episode_coverage"] for r in rows], np.float64)
    n = np.array([r["episodes"] for r in rows], np.float64)
    k = max(len(rows) // 10, episode_iterations, 1)

    def mean(sl):
        w = n[sl] * np.isfinite(cr[sl])
        return float(np.nansum(cr[sl] * w) / w.sum()) if w.sum() > 0 else float("nan")
    return {"episode_coverage_first_tenth": mean(slice(0, k)), "episode_coverage_last_tenth": mean(slice(-k, None))}


VERDICTS = {"above": "above", "level": "level with (within two standard errors of)", "below": "below"}


def held_out_check(world, tc, pc, policy, key, initial=None):
    """The policy and the random-goal explorer (both read by the trained GoalRule), one episode on each of the
    same train.eval_floors held-out 'val' floors with the same seeds: per-floor CR, the paired
    margin and its standard error (the floor as the unit), and the verdict: "above" / "below"
    where the margin exceeds two standard errors, else "level". With ``initial`` (the weights
    the run started from), their CR on the same episodes too: what the training itself added."""
    wc = world.config
    val = EnvParams.from_floors(generate_split(tc.preset, "val", 0, tc.eval_floors, M=wc.M))
    ids = jnp.arange(tc.eval_floors)

    def as_trained(choose):   # both read as training reads its goals (ppo.snap, ppo.fallback_for)
        return through(pc.goal_rule, choose, world)

    def episodes(choose):
        run = jax.jit(lambda *args: run_episodes(world, val, as_trained(choose(*args[:-1])), args[-1], ids)[0])
        return lambda *args: np.asarray(run(*args)["coverage_ratio"], np.float64)
    learned = episodes(lambda p: policy_goals(p, wc))   # one program for any weights
    cr_policy = learned(policy, key)
    cr_random = episodes(lambda: random_goals(wc.L))(key)
    d = cr_policy - cr_random
    margin, se = float(d.mean()), float(d.std(ddof=1) / np.sqrt(d.size)) if d.size > 1 else float("nan")
    verdict = "above" if margin > 2 * se else "below" if margin < -2 * se else "level"
    out = {"verdict": verdict, "margin": margin, "standard_error": se, "floors": int(d.size),
           "coverage_policy": float(cr_policy.mean()), "coverage_random": float(cr_random.mean()),
           "per_floor": {"policy": cr_policy.tolist(), "random": cr_random.tolist()}}
    if initial is not None:
        cr_initial = learned(initial, key)
        out["coverage_initial"] = float(cr_initial.mean())
        out["per_floor"]["initial"] = cr_initial.tolist()
    return out

