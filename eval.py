"""Evaluate explorers on held-out floors: the paper's Table I (and II), figure 3 and episode videos.

  python eval.py                          # the baselines and the shipped LITE-2D, LITE-2D imitation and ANS Global
                                          # bundles on 8 hm3d test floors (the bundles' training preset; CPU, minutes)
  python eval.py --checkpoint runs/lite2d-.../policy.npz --datasets hm3d,mp3d --floors 100 --seeds 0,1,2
  python eval.py --checkpoint lite_jax/bundles/lite2d --checkpoint lite_jax/bundles/lite2d_no_attention  # + Table II
  python eval.py --datasets ../shared/data/dungeon/train --methods nearest_frontier,rh_nbv

Methods: the random-goal explorer, Nearest Frontier, Utility Frontier, RH-NBV and learned policies
from train.py's checkpoints (whose world configuration is used). Data sets: the test splits of the
procedural presets (small, hm3d at M=480, mp3d at M=720) and folders of real maps (envs.maps).
Each (method, data set) is compiled once; each seed then runs every floor at once as one batch.
A learned policy's goals are read by its bundle's rule (bundle.json "inference": "floor" here,
"building" with --multi-floor), else as trained; --goal-std-scale, --greedy, --snap, --snap-bias,
--global-fallback or --fallback-for replace that rule whole (--goal-std-scale 1: as trained).
The run folder gets table.md, table.csv, results.json (rows with their episodes, curves,
episodes/s), figure3.png, video-*.gif, paired.md (every row against Nearest Frontier, or
--paired-with's method, episode by episode with standard errors) and, for the ablations, table2.md.

  python eval.py --multi-floor --buildings 4 --methods random,nearest_frontier   # Table III
  python eval.py --multi-floor --meshes scans/ --up y      # real buildings (GLB / OBJ / PLY, metres)

--multi-floor runs every method inside the floor-stair topology (lite_jax.multifloor) on procedural
buildings of the held-out split (--split test: keys lite_jax.multifloor.building_key, disjoint from
train and val by construction), or on the building meshes of --meshes, and writes table3.md /
table3.csv / table3.json, paired.md (CR, Steps and SR against Nearest Frontier, or --paired-with's
method, building episode by building episode), map-*.png (each floor's final map) and
topology-*.png (the final floor-stair graph).
"""
import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import dataclasses
import datetime
import re
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from envs import safe_yaml
from envs.benchmark import append_rows, commit, machine
from envs.building import stack_buildings
from envs.depth import CAMERA_PITCH_DEG
from envs.floor import FloorError, stack_floors
from envs.maps import belief_labels, fit_M, load_map_folder, map_files, save_ros_map
from envs.mesh_import import MESH_EXTENSIONS, UP_CHOICES, load_building_meshes
from envs.procedural import PRESETS, generate_split
from envs.world import EnvParams, World, WorldConfig
from lite_jax import report, rosio
from lite_jax.bundle import BundleError, load_any
from lite_jax.config import _coerce
from lite_jax.explorers import (BASELINES, EXPERTS, ORACLE_PATH_OFFSET_M, ORACLE_REVEAL_M, ORACLES, TABLE_METHODS,
                                baseline, check_oracle_constants, oracle_label)
from lite_jax.multifloor import (SENSING, MultiFloorWorld, depth_scenes, generate_buildings, run_building_episodes,
                                 topology_for)
from lite_jax.goal_rule import add_goal_rule_flags, goal_rule_from_flags, learned_goals
from lite_jax.ppo import make_mesh
from lite_jax.rollout import record_episodes

POLICY_LABELS = {"lite2d": "LITE-2D", "lite2d_mixture": "LITE-2D (mixture head)",
                 "lite2d_no_attention": "LITE-2D w.o. Attention",
                 "lite2d_no_orientation": "LITE-2D w.o. Orientation", "ans_global": "ANS Global"}
SMALL_WORLD = WorldConfig(L=120, M=240, episode_frames=500)   # the CPU default (configs/default.yaml)
PAPER_WORLD = WorldConfig()                                   # L=240, M=480, 1000 frames
# multi-floor on CPU: small buildings and the paper's L (the planner plans inside the local map: a 6 m
# one often cannot route to a stair round a detour)
MULTI_FLOOR_WORLD = WorldConfig(L=240, M=240, episode_frames=500)
ABLATIONS = ("lite2d_no_attention", "lite2d_no_orientation")   # of lite2d (Table II; and lite2d at frontier_weight 0)
TRAINING_ONLY = ("M", "d_min", "d_max", "frontier_weight", "area_scale", "success_bonus")   # no effect on metrics


@dataclasses.dataclass
class Checkpoint:
    label: str
    policy: object
    world: WorldConfig
    preset: str
    rules: dict        # {"floor" | "building": goal_rule.GoalRule}: how its goals are read by default
    name: str = ""     # the policy (lite_jax.policies.POLICIES)

    @property
    def ablation(self):
        """Whether this is one of Table II's ablations of LITE-2D."""
        return self.name in ABLATIONS or (self.name == "lite2d" and self.world.frontier_weight == 0)


@dataclasses.dataclass
class Dataset:
    name: str
    world: World
    params: EnvParams
    source: str


def fail(msg):
    sys.exit(f"eval.py: {msg}")


SHIPPED = Path(__file__).resolve().parent / "lite_jax" / "bundles"   # trained weights (RESULTS.md)


def load_policy(path):
    """bundle.load_any, its errors as eval.py's (a message and exit)."""
    try:
        name, policy, world, preset, rules = load_any(path)
    except (BundleError, ValueError) as e:
        fail(e)
    return name, policy, WorldConfig(**world), preset, rules


def load_checkpoints(paths):
    """Policies of bundles or train.py checkpoints, labelled with the paper's names; their world
    configs must agree on everything that changes the metrics."""
    out = []
    for path in paths:
        name, policy, cfg, preset, rules = load_policy(path)
        label = POLICY_LABELS.get(name, name)
        if name == "lite2d" and cfg.frontier_weight == 0:
            label = "LITE-2D w.o. Frontier"
        out.append(Checkpoint(label, policy, cfg, preset, rules, name))
        diff = [f.name for f in dataclasses.fields(cfg) if f.name not in TRAINING_ONLY
                and getattr(cfg, f.name) != getattr(out[0].world, f.name)]
        if diff:
            fail(f"{path}: world config differs from {paths[0]}'s in {', '.join(diff)}; "
                 f"evaluate them in separate runs")
    labels = [c.label for c in out]
    for c, path in zip(out, paths):
        if labels.count(c.label) > 1:
            p = Path(path).resolve()
            c.label += f" ({(p if p.is_dir() else p.parent).name})"
    return out


def world_overrides(pairs):
    """WorldConfig fields from ``KEY=VALUE`` strings (M comes from each data set)."""
    default, out = dataclasses.asdict(WorldConfig()), {}
    for kv in pairs:
        k, _, v = kv.partition("=")
        if k not in default or k == "M":
            fail(f"--set {kv}: unknown world key {k!r}; valid: {', '.join(f for f in default if f != 'M')}")
        try:   # as train.py's world.KEY=VALUE: YAML read, no silent truncation (3.7 is no int)
            out[k] = _coerce(f"--set {k}", safe_yaml.load(v) if v else v, default[k])
        except ValueError as e:
            fail(e)
    try:
        dataclasses.replace(WorldConfig(), **{k: v for k, v in out.items() if k not in ("L", "G")})
    except ValueError as e:
        fail(f"--set: {e}")
    return out


def load_dataset(name, a, checkpoints):
    """The floors of a data set and the world they run in (a checkpoint's L, the data set's M)."""
    base = checkpoints[0].world if checkpoints else SMALL_WORLD if name == "small" else PAPER_WORLD
    M = PRESETS[name].default_M if name in PRESETS else a.map_M
    if M is None:   # --map-M auto: the smallest multiple of L holding every map and the training M
        L, train_M = world_overrides(a.set).get("L", base.L), max([0] + [c.world.M for c in checkpoints])
        try:
            M, big = fit_M(map_files(name)[:a.floors], L, train_M,
                           world_overrides(a.set).get("cell_size", base.cell_size))
        except FloorError as e:
            subs = sorted(p.name for p in Path(name).iterdir() if p.is_dir())
            fail(f"{e}" + (f" (subfolders: {', '.join(subs[:5])})" if subs else ""))
        print(f"{name}: --map-M auto: M={M}, the smallest multiple of L={L} holding the largest map "
              f"({big[0]} x {big[1]} cells)" + (f" and the checkpoints' training M={train_M}" if train_M else ""))
    try:
        world = World(dataclasses.replace(base, **world_overrides(a.set), M=M))
    except ValueError as e:
        fail(f"data set {name}: global map M={M} with local map L={base.L}: {e}")
    if name in PRESETS:
        floors, source = generate_split(name, a.split, 0, a.floors, M=M), f"procedural {a.split} split"
    else:
        try:
            floors, files = load_map_folder(name, limit=a.floors, M=M)
        except FloorError as e:
            subs = sorted(p.name for p in Path(name).iterdir() if p.is_dir())
            fail(f"{e}" + (f" (subfolders: {', '.join(subs[:5])})" if subs else ""))
        floors = stack_floors(floors)
        source = "maps " + ", ".join(files[:3]) + (", ..." if files[3:] else "")
        name = "/".join(Path(name).resolve().parts[-2:])
    return Dataset(name, world, EnvParams.from_floors(floors), source)


class Progress:
    """A plain-text progress bar on stderr: ``[#####-----] 12/40 method dataset seed: CR  ep/s``."""

    def __init__(self, total, width=20):
        self.total, self.done, self.width = total, 0, width
        self.tty = sys.stderr.isatty()

    def show(self, text):
        n = round(self.width * self.done / max(self.total, 1))
        line = f"[{'#' * n}{'-' * (self.width - n)}] {self.done}/{self.total} {text}"
        sys.stderr.write(f"\r{line:<100}" if self.tty else line + "\n")
        sys.stderr.flush()

    def close(self):
        if self.tty:
            sys.stderr.write("\n")


def compile_episodes(world, params, choose, n_record, mesh=None, expert=None):
    """record_episodes of one explorer on every floor of ``params`` (with the goal trace against
    ``expert``, a target of ``explorers.EXPERTS``), compiled: (key, params) -> results. With a
    ``mesh`` the floors (the env axis) are split over its "data" devices and XLA
    partitions the episode batch (every op is per env), parameters replicated."""
    ids = jnp.arange(params.num_floors)
    if mesh is not None:
        if params.num_floors % mesh.devices.size:
            fail(f"--floors {params.num_floors} do not split over {mesh.devices.size} devices")
        ids = jax.device_put(ids, jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("data")))
    run = jax.jit(lambda k, p, i: record_episodes(world, p, choose, k, i, n_record, expert)) \
        .lower(jax.random.PRNGKey(0), params, ids).compile()
    return lambda k, p: run(k, p, ids)


def sweep(methods, datasets, seeds, n_video=0, mesh=None, trace=None):
    """Every method on every data set and seed. ``methods``: [(label, world -> choose)].

    Returns the table rows, the mean curves {dataset: {method: {frames, CR, CA}}}, the speed of
    each (method, data set), the recorded episodes [(label, dataset, floor, cells, snaps, ends)]
    and, with ``trace`` (an ``explorers.EXPERTS`` name), the goal trace's rows.
    """
    rows, curves, speed, videos, traces = [], {}, [], [], []
    bar = Progress(len(methods) * len(datasets) * len(seeds))
    for ds in datasets:
        c, F = ds.world.config, ds.params.num_floors
        n_rec = min(n_video, F)
        for label, make in methods:
            bar.show(f"{label} {ds.name} compiling")
            t0 = time.perf_counter()
            expert = EXPERTS[trace](ds.world) if trace else None
            run = compile_episodes(ds.world, ds.params, make(ds.world), n_rec, mesh, expert)
            compile_s, seconds, per_seed = time.perf_counter() - t0, 0.0, []
            for i, seed in enumerate(seeds):
                t0 = time.perf_counter()
                cur, snaps = jax.device_get(run(jax.random.PRNGKey(seed), ds.params))
                seconds += time.perf_counter() - t0
                per_seed.append(cur)
                bar.done += 1
                bar.show(f"{label} {ds.name} seed {seed}: CR {cur['coverage_ratio'][-1].mean():.3f}  "
                         f"{F * (i + 1) / seconds:.2f} ep/s")
                if i == 0:
                    ends = cur["frames"][-1] // c.frames_per_goal
                    cells = np.asarray(ds.params.floors.cells)
                    videos += [(label, ds.name, j, cells[j], {k: v[:, j] for k, v in snaps.items()},
                                int(ends[j])) for j in range(n_rec)]
            cur = {k: np.concatenate([s[k] for s in per_seed], axis=1) for k in per_seed[0]}
            rows.append(report.summarize(label, ds.name, *(cur[k][-1] for k in (
                "coverage_ratio", "coverage_area", "apl", "success")), floor=np.tile(np.arange(F), len(seeds))))
            curves.setdefault(ds.name, {})[label] = {
                "frames": ((np.arange(c.decisions_per_episode) + 1) * c.frames_per_goal).tolist(),
                "CR": cur["coverage_ratio"].mean(1).tolist(), "CA": cur["coverage_area"].mean(1).tolist()}
            if trace:
                traces.append(report.summarize_goal_trace(label, ds.name, trace, cur))
            speed.append({"method": label, "dataset": ds.name, "batch": F, "episodes": F * len(seeds),
                          "compile_s": compile_s, "seconds": seconds,
                          "episodes_per_s": F * len(seeds) / seconds})
    bar.close()
    return rows, curves, speed, videos, traces


def write_paired(out, rows, reference, metrics=report.METRICS):
    """paired.md of every row against baseline ``reference``'s (none without its row): (pairs, text)."""
    pairs = report.paired(rows, BASELINES[reference][0], metrics)
    text = report.markdown_paired(pairs, metrics) if pairs else None
    if text:
        report.write_text(os.path.join(out, "paired.md"), text)
    return pairs, text


def multi_floor(a, argv, methods, checkpoints, over, seeds, t_start):
    """Table III: every method inside the floor-stair topology on the held-out buildings."""
    for flag, given in (("--datasets", a.datasets), ("--table2", a.table2), ("--rows", a.rows),
                        ("--devices", a.devices != 1)):
        if given:
            fail(f"{flag} is not used with --multi-floor (buildings come from --preset and --split, or --meshes)")
    for flag, given in (("--preset", a.preset), ("--floors-per-building", a.floors_per_building)):
        if given and a.meshes:
            fail(f"{flag} is not used with --meshes (the buildings are the meshes)")
    if (a.buildings is not None and a.buildings < 1) or (a.floors_per_building or 1) < 1:
        fail("--buildings and --floors-per-building must be at least 1")
    if a.mcap is not None:
        try:
            rosio.require_ros()
        except ImportError as e:
            fail(f"--mcap: {e}")
    preset = a.preset or "small"
    base = checkpoints[0].world if checkpoints else \
        MULTI_FLOOR_WORLD if preset == "small" and not a.meshes else PAPER_WORLD
    t0 = time.perf_counter()
    if a.meshes:   # real buildings on one grid: a multiple of L that holds every footprint and the
        try:       # checkpoints' training M
            buildings, names = load_building_meshes(
                a.meshes, a.up, limit=a.buildings, M=a.map_M, multiple=over.get("L", base.L),
                min_M=max([0] + [c.world.M for c in checkpoints]),
                resolution=over.get("cell_size", base.cell_size))
        except FloorError as e:
            fail(e)
        M, source = buildings[0].cells.shape[-1], "meshes " + ", ".join(names[:3]) + (", ..." if names[3:] else "")
    else:
        M = a.map_M or max([PRESETS[preset].default_M] + [c.world.M for c in checkpoints])
    try:
        cfg = dataclasses.replace(base, **over, M=M)
    except ValueError as e:
        fail(f"--multi-floor: {'mesh' if a.meshes else preset} buildings (M={M}) with local map L={base.L}: {e}")
    if not a.meshes:
        try:
            buildings = generate_buildings(a.split, 0, a.buildings or 4, a.floors_per_building, preset, M)
        except FloorError as e:
            fail(e)
        names, source = None, f"{preset} buildings of the {a.split} split"
    batch = stack_buildings(buildings)
    B, F = batch.cells.shape[:2]
    if a.mcap is not None and a.mcap >= B:
        fail(f"--mcap {a.mcap}: there are {B} buildings (0 to {B - 1})")
    model, scenes = None, None
    if a.sensing == "depth":
        from envs.depth import scene_model
        m, scenes = depth_scenes(buildings)
        model, scenes = scene_model(m), jax.tree.map(jnp.asarray, scenes)
    topo = dataclasses.replace(topology_for(cfg), F=F, S=max(8, batch.stair_on.shape[1]))
    mfw = MultiFloorWorld(cfg, topo, a.sensing, frames_per_floor=a.frames_per_floor, model=model,
                          camera_pitch_deg=a.camera_pitch)
    n_floors = np.asarray(batch.n_floors)
    print(f"{B} {source} ({', '.join(map(str, n_floors))} floors; "
          f"made in {time.perf_counter() - t0:.0f} s), L={cfg.L} M={M}, {a.sensing} sensing, "
          f"{mfw.frames_per_floor} frames per floor, seeds {a.seeds}")
    batch = jax.tree.map(jnp.asarray, batch)
    out = a.out or os.path.join("runs", "eval-multifloor-" + datetime.datetime.now().strftime("%Y%m%d-%H%M%S"))
    rows, per_building, speed, pictures = [], {}, [], []
    bar = Progress(len(methods) * len(seeds))
    for label, make in methods:
        bar.show(f"{label} compiling")
        t0 = time.perf_counter()
        choose = make(mfw.world)
        run = jax.jit(lambda k, b, sc: run_building_episodes(mfw, b, choose, k, scenes=sc, record=a.mcap)) \
            .lower(jax.random.PRNGKey(0), batch, scenes).compile()
        compile_s, seconds, outs = time.perf_counter() - t0, 0.0, []
        for seed in seeds:
            t0 = time.perf_counter()
            outs.append(jax.device_get(run(jax.random.PRNGKey(seed), batch, scenes)))
            seconds += time.perf_counter() - t0
            bar.done += 1
            frames = sum(int(o["world"].frame.sum()) for o in outs)
            bar.show(f"{label} seed {seed}  {frames / seconds:.0f} frames/s")
        cat = {k: np.concatenate([o[k] for o in outs]) for k in
               ("coverage", "frames", "all_explored", "floors_reached")}
        rows.append(report.summarize_multifloor(label, cat["coverage"], np.tile(n_floors, len(seeds)),
                                                cat["frames"], cat["all_explored"], cat["floors_reached"],
                                                building=np.tile(np.arange(B), len(seeds))))
        per_building[label] = [{"seed": s, "building": j, "floors": int(n_floors[j]),
                                "coverage": o["coverage"][j, :n_floors[j]].tolist(),
                                "frames": int(o["frames"][j]), "all_explored": bool(o["all_explored"][j]),
                                "floors_reached": int(o["floors_reached"][j]),
                                "path_length": float(o["path_length"][j])}
                               for s, o in zip(seeds, outs) for j in range(B)]
        speed.append({"method": label, "batch": B, "compile_s": compile_s, "seconds": seconds,
                      "frames_per_s": frames / seconds})
        if a.mcap is not None:   # the first seed's episode in that building
            name = f"decisions-{slug(label)}-{a.mcap}.mcap"
            counts = rosio.write_trace_mcap(os.path.join(out, name), outs[0]["trace"]["episode"],
                                            origin=np.asarray(batch.origin[a.mcap], np.float64),
                                            resolution=cfg.cell_size, frames_per_goal=cfg.frames_per_goal)
            print(f"\n{label}: building {a.mcap}, seed {seeds[0]}: {sum(counts.values())} messages in {name}")
        pictures += [(label, j, jax.tree.map(lambda x: x[j], outs[0]["topology"]),
                      jax.tree.map(lambda x: x[j], outs[0]["world"])) for j in range(min(a.video, B))]
    bar.close()

    table = report.markdown3(rows)
    report.write_text(os.path.join(out, "table3.md"), table)
    report.write_text(os.path.join(out, "table3.csv"), report.csv3_text(rows))
    pairs, paired_md = write_paired(out, rows, a.paired_with, report.TABLE3_PAIRED)
    cells, floor_z = np.asarray(batch.cells), np.asarray(batch.floor_z)
    tol = mfw.fst.config.floor_tol_m
    for label, j, t, w in pictures:
        if a.save_maps:   # every floor node the episode mapped, in the building's world frame
            o = np.asarray(batch.origin[j], np.float64)
            for i in np.nonzero(np.asarray(t.seen))[0]:
                save_ros_map(os.path.join(out, "maps", f"{slug(label)}-{j}-node{i}.yaml"),
                             belief_labels(np.asarray(t.belief[i])), cfg.cell_size, (o[0], o[1], 0.0))
        box = report.building_box(cells[j])
        node = list(report.node_floors(t, floor_z[j], tol))
        for f in range(n_floors[j]):                  # a floor never reached: its map, nothing seen
            i = node.index(f) if f in node else None
            here = i is not None and int(t.floor) == i
            img = report.floor_map(cells[j, f], np.zeros_like(cells[j, f]) if i is None else t.belief[i],
                                   box, 2, w.pose if here else None, w.goal if here else None)
            report.write_png(os.path.join(out, f"map-{slug(label)}-{j}-floor{f}.png"),
                             report.titled(img, [f"{label}, building {j}, floor {f}"
                                                 + ("" if i is not None else " (not reached)")]))
        report.write_png(os.path.join(out, f"topology-{slug(label)}-{j}.png"), report.topology_picture(
            t, cells[j], floor_z[j], tol, f"{label}, building {j}: {int(w.frame)} frames"))
    wall = time.perf_counter() - t_start
    results = {"argv": sys.argv[1:] if argv is None else list(argv), "machine": machine(),
               "commit": commit(), "preset": None if a.meshes else preset,
               "split": None if a.meshes else a.split, "meshes": names, "sensing": a.sensing,
               "world": dataclasses.asdict(cfg), "topology": dataclasses.asdict(topo),
               "frames_per_floor": mfw.frames_per_floor, "camera_pitch_deg": mfw.camera_pitch_deg,
               "floors": n_floors.tolist(), "seeds": seeds,
               "rows": rows, "paired": pairs, "buildings": per_building, "speed": speed, "wall_s": wall}
    report.write_json(os.path.join(out, "table3.json"), results)
    print(table, end="")
    if paired_md:
        print("\n" + paired_md, end="")
    print(f"{len(methods) * len(seeds) * B} building episodes in {wall:.0f} s "
          f"(compile {sum(s['compile_s'] for s in speed):.0f} s); wrote {out}/")
    return results


def learned_methods(checkpoints, rule, setting):
    """(label, make) of each checkpoint's policy, its goals read by ``rule`` (a goal_rule.GoalRule:
    the flags') or, where None, by the checkpoint's own rule for ``setting`` ("floor", "building")."""
    return [(c.label + r.label(), lambda world, c=c, r=r: learned_goals(c.policy, world, r))
            for c in checkpoints for r in [rule or c.rules[setting]]]


def whole(least):
    """An argparse type: an integer >= ``least`` (no silent truncation: 3.7 is refused)."""
    def parse(text):
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{safe_yaml.cut(text)!r}: expected an integer >= {least}") from None
        if v < least:
            raise argparse.ArgumentTypeError(f"{v}: expected an integer >= {least}")
        return v
    parse.__name__ = f"integer >= {least}"
    return parse


def map_M(text):
    """--map-M: a positive integer, or "auto" (None)."""
    if text == "auto":
        return None
    try:
        v = int(text)
    except ValueError:
        v = 0
    if v <= 0:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a positive integer or 'auto'")
    return v


def slug(text):
    return re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-")


def main(argv=None):
    t_start = time.perf_counter()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", action="append", default=None,
                    help="a bundle directory (python -m lite_jax.export), a train.py run directory "
                    "or its policy.npz (repeatable: one row each; default: the shipped LITE-2D, LITE-2D "
                    "imitation and ANS Global bundles, if --methods is not given either)")
    ap.add_argument("--methods", default=",".join(TABLE_METHODS),
                    help=f"comma-separated baselines: {', '.join(BASELINES)}, or oracles (2D only; they read "
                    f"the true floor): {', '.join(ORACLES)} (default: %(default)s; checkpoints add theirs)")
    ap.add_argument("--datasets", help=f"comma-separated: {', '.join(PRESETS)} (procedural) or map "
                    "folders (default: small, or the checkpoint's training preset)")
    ap.add_argument("--preset", help="a single procedural data set (as --datasets)")
    ap.add_argument("--split", default="test", choices=["train", "val", "test"])
    ap.add_argument("--floors", type=whole(1), default=8, help="floors (or maps) per data set")
    ap.add_argument("--seeds", default="0", help="comma-separated seeds (one episode per floor each)")
    ap.add_argument("--map-M", type=map_M, default=None, metavar="M|auto",
                    help="global map size M for map folders (default auto: the smallest multiple of L "
                    "holding every map and the checkpoints' training M) and --multi-floor buildings "
                    "(default: the preset's M, or the checkpoints' training M if larger, so a learned "
                    "policy reads its global channels at the scale it was trained on; --meshes: the "
                    "smallest multiple of L holding every footprint and that training M)")
    ap.add_argument("--save-maps", action="store_true",
                    help="also write each recorded episode's (--video) final explored map in ROS map_server "
                    "format (maps/*.yaml + .pgm, trinary, Nav2 reads them)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a WorldConfig override for every data set (repeatable), "
                    "e.g. --set episode_frames=1000")
    ap.add_argument("--out", help="run folder (default runs/eval-<time>)")
    ap.add_argument("--video", type=whole(0), default=1, help="episodes per method and data set to record")
    ap.add_argument("--mcap", type=whole(0), metavar="BUILDING",
                    help="--multi-floor: also write building BUILDING's episode (the first seed) of each method as "
                         "MCAP (decisions-METHOD-BUILDING.mcap: goals, pose, belief and stair maps, FSM state and its "
                         "transitions, on the simulator's 10 Hz clock; Foxglove opens it; needs .[ros])")
    ap.add_argument("--table2", action="store_true",
                    help="require table2.md: LITE-2D and its ablations (written whenever an ablation and "
                    "another of them are given)")
    ap.add_argument("--paired-with", default="nearest_frontier", metavar="METHOD",
                    help="paired.md compares every row with this baseline's, episode by episode "
                    "(default: %(default)s; it must be among --methods for the table)")
    ap.add_argument("--rows", help="append episodes/s rows to this file (e.g. BENCHMARKS.md)")
    add_goal_rule_flags(ap)
    ap.add_argument("--goal-trace", choices=list(EXPERTS), metavar="EXPERT",
                    help="also compare every method's goals with EXPERT's on the method's own observations "
                         f"({', '.join(EXPERTS)}): goal_trace.md and results.json's goal_trace")
    ap.add_argument("--oracle-reveal-m", type=float, default=ORACLE_REVEAL_M, metavar="M",
                    help="oracle_frontier counts the true floor's unexplored cells within M of a frontier "
                    "cell (default %(default)s; as ppo.oracle_reveal_m)")
    ap.add_argument("--oracle-path-offset-m", type=float, default=ORACLE_PATH_OFFSET_M, metavar="M",
                    help="oracle_frontier's score is (cells + 1) / (path + M) (default %(default)s; smaller "
                    "charges the path more; as ppo.oracle_path_offset_m)")
    ap.add_argument("--devices", type=whole(0), default=1,
                    help="split each batch of floors over this many devices (0: all)")
    mf = ap.add_argument_group("multi-floor (Table III)")
    mf.add_argument("--multi-floor", action="store_true",
                    help="explore buildings with every method inside the floor-stair topology")
    mf.add_argument("--buildings", type=whole(1), help="buildings of the split (default 4), or the first "
                    "N of --meshes (default: all)")
    mf.add_argument("--meshes", metavar="PATH", help="real buildings instead of procedural ones: a mesh "
                    f"file ({', '.join(MESH_EXTENSIONS)}; metres) or a folder of them (envs.mesh_import)")
    mf.add_argument("--up", default="auto", choices=UP_CHOICES,
                    help="the meshes' up axis (default: found from their horizontal surfaces)")
    mf.add_argument("--floors-per-building", type=whole(1), help="floors of each building (default: 2-4, drawn)")
    mf.add_argument("--sensing", default="2d", choices=SENSING,
                    help="the 2D raycaster, or the mjx depth camera with semantic mapping")
    mf.add_argument("--frames-per-floor", type=whole(1),
                    help="frame budget per floor (default 1.5 x the world's episode_frames)")
    mf.add_argument("--camera-pitch", type=float, default=CAMERA_PITCH_DEG,
                    help="depth camera down-tilt in degrees (default %(default)s)")
    a = ap.parse_args(argv)
    try:
        rule = goal_rule_from_flags(a)   # None: each checkpoint's own
    except ValueError as e:
        fail(e)
    try:
        check_oracle_constants(a.oracle_reveal_m, a.oracle_path_offset_m, "--oracle-reveal-m / --oracle-path-offset-m")
    except ValueError as e:
        fail(e)
    names = [m for m in a.methods.split(",") if m]
    bad = [m for m in names if m not in BASELINES and m not in ORACLES]
    if bad:
        fail(f"unknown method {bad[0]!r}; valid: {', '.join(list(BASELINES) + list(ORACLES))}")
    if a.paired_with not in BASELINES:
        fail(f"--paired-with {a.paired_with!r}: expected a baseline, one of {', '.join(BASELINES)}")
    if a.multi_floor and any(m in ORACLES for m in names):
        fail(f"--methods {','.join(m for m in names if m in ORACLES)}: an oracle reads a 2D floor's true "
             "cells; it has no --multi-floor run")
    if a.preset and a.preset not in PRESETS:
        fail(f"unknown preset {a.preset!r}; valid: {', '.join(PRESETS)}")
    try:
        seeds = [int(s) for s in a.seeds.split(",")]
    except ValueError:
        fail(f"--seeds {a.seeds!r}: expected comma-separated integers")
    over = world_overrides(a.set)
    if a.checkpoint is None:   # the shipped policies join the default sweep
        a.checkpoint = [] if a.methods != ",".join(TABLE_METHODS) else \
            [str(SHIPPED / n) for n in ("lite2d", "lite2d_imitation", "ans_global")
             if (SHIPPED / n / "bundle.json").exists()]
    checkpoints = load_checkpoints(a.checkpoint)
    if checkpoints and over.get("L", checkpoints[0].world.L) != checkpoints[0].world.L:
        fail(f"--set L: the checkpoints' policies take L={checkpoints[0].world.L}")
    family = [c for c in checkpoints if c.name in ("lite2d",) + ABLATIONS]   # Table II: LITE-2D and its ablations
    if a.table2 and not any(c.ablation for c in family):
        fail("--table2 needs LITE-2D checkpoints (--checkpoint), with an ablation among them: "
             f"{', '.join(ABLATIONS)} or lite2d trained with world.frontier_weight=0")
    ds_names = (a.datasets.split(",") if a.datasets else [a.preset] if a.preset
                else [checkpoints[0].preset] if checkpoints else ["small"])
    for n in ds_names:
        if n not in PRESETS and not os.path.isdir(n):
            fail(f"unknown data set {n!r}; valid: {', '.join(PRESETS)} or a folder of map files")
    oracle_kw = dict(reveal_m=a.oracle_reveal_m, path_offset_m=a.oracle_path_offset_m)
    methods = [(oracle_label(**oracle_kw), lambda world, m=m: ORACLES[m][1](world, **oracle_kw)) if m in ORACLES
               else baseline(m, a.snap_bias, bool(a.global_fallback)) for m in names] + \
        learned_methods(checkpoints, rule, "building" if a.multi_floor else "floor")
    if not methods:
        fail("no methods to evaluate: give --methods or --checkpoint")
    if (a.meshes or a.up != "auto") and not a.multi_floor:
        fail("--meshes and --up are --multi-floor options")
    if a.mcap is not None and not a.multi_floor:
        fail("--mcap is a --multi-floor option (a recording's replay writes MCAP: python -m lite_jax.runtime replay)")
    if a.multi_floor:
        if a.goal_trace:
            fail("--goal-trace is not used with --multi-floor")
        return multi_floor(a, argv, methods, checkpoints, over, seeds, t_start)
    datasets = [load_dataset(n, a, checkpoints) for n in ds_names]
    for ds in datasets:
        c = ds.world.config
        print(f"{ds.name}: {ds.params.num_floors} floors ({ds.source}), L={c.L} M={c.M}, "
              f"{c.episode_frames}-frame episodes, seeds {a.seeds}")

    try:
        mesh = make_mesh(a.devices, "--devices") if a.devices != 1 else None
    except ValueError as e:
        fail(e)
    rows, curves, speed, videos, traces = sweep(methods, datasets, seeds, a.video, mesh, a.goal_trace)

    out = a.out or os.path.join("runs", "eval-" + datetime.datetime.now().strftime("%Y%m%d-%H%M%S"))
    table = report.markdown(rows)
    report.write_text(os.path.join(out, "table.md"), table)
    report.write_text(os.path.join(out, "table.csv"), report.csv_text(rows))
    report.write_png(os.path.join(out, "figure3.png"), report.figure3(curves))
    family_rows = {m for m, _ in learned_methods(family, rule, "floor")}
    table2 = report.markdown([r for r in rows if r["method"] in family_rows], std=False) \
        if any(c.ablation for c in family) and len(family) >= 2 else None
    if table2:
        report.write_text(os.path.join(out, "table2.md"), table2)
    pairs, paired_md = write_paired(out, rows, a.paired_with)
    trace_md = report.markdown_goal_trace(traces) if traces else None
    if trace_md:
        report.write_text(os.path.join(out, "goal_trace.md"), trace_md)
    for label, dataset, j, cells, snaps, ends in videos:
        ds = next(ds for ds in datasets if ds.name == dataset)
        frames = report.episode_video(cells, snaps, ends, f"{label} on {dataset}, floor {j}",
                                      ds.world.config.frames_per_goal)
        report.write_gif(os.path.join(out, f"video-{slug(label)}-{slug(dataset)}-{j}.gif"), frames)
        if a.save_maps:   # the belief after the episode's last decision, in the floor's world frame
            belief = snaps["belief"][min(ends, len(snaps["belief"]) - 1)]
            save_ros_map(os.path.join(out, "maps", f"{slug(label)}-{slug(dataset)}-{j}.yaml"), belief_labels(belief),
                         ds.world.config.cell_size, np.asarray(ds.params.floors.origin[j], np.float64))
    wall = time.perf_counter() - t_start
    results = {
        "argv": sys.argv[1:] if argv is None else list(argv), "machine": machine(), "commit": commit(),
        "datasets": {ds.name: {"floors": ds.params.num_floors, "source": ds.source,
                               "world": dataclasses.asdict(ds.world.config)} for ds in datasets},
        "seeds": seeds, "rows": rows, "paired": pairs, "curves": curves, "speed": speed, "wall_s": wall,
        **({"goal_trace": traces} if traces else {})}
    report.write_json(os.path.join(out, "results.json"), results)
    if a.rows:
        date, sha, mach = datetime.date.today().isoformat(), commit(), machine()
        conf = {ds.name: f"{ds.name} L={ds.world.config.L} M={ds.world.config.M} "
                         f"frames={ds.world.config.episode_frames}" for ds in datasets}
        rows_out = [(date, sha, mach, f"eval.py episodes ({s['method']})", conf[s["dataset"]],
                     s["batch"], f"{s['episodes_per_s']:.2f} episodes/s") for s in speed]
        rows_out.append((date, sha, mach, "eval.py sweep wall time",
                         f"{','.join(ds_names)} x {len(methods)} methods x {len(seeds)} seeds",
                         sum(s["episodes"] for s in speed), f"{wall:.0f} s"))
        append_rows(rows_out, a.rows)
    print(table, end="")
    if table2:
        print("\nTable II (ablations)\n" + table2, end="")
    if paired_md:
        print("\n" + paired_md, end="")
    if trace_md:
        print(f"\nGoal trace against {a.goal_trace} (cells, median (quartiles))\n" + trace_md, end="")
    print(f"{sum(s['episodes'] for s in speed)} episodes in {wall:.0f} s "
          f"(compile {sum(s['compile_s'] for s in speed):.0f} s); wrote {out}/")
    return results


if __name__ == "__main__":
    main()
