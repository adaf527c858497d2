"""eval.py and lite_jax/report.py: metrics against hand counts, tables, figure 3, videos, the CLI."""
import csv
import json
import re
from types import SimpleNamespace

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import eval as ev
from envs import floor as fl
from envs.sensor import EXPLORED
from envs.world import EnvParams, World, WorldConfig
from lite_jax import report
from lite_jax.explorers import random_goals
from lite_jax.rollout import run_episodes

TINY = WorldConfig(L=48, M=96, episode_frames=100)       # 4 decisions
SWEPT = ("random", "nearest_frontier", "rh_nbv")


def room(h, w, start, pillar=False):
    """A walled room (cells), optionally with a pillar right of its centre."""
    occ = np.zeros((h, w), bool)
    occ[:2], occ[-2:], occ[:, :2], occ[:, -2:] = True, True, True, True
    if pillar:
        occ[h // 2 - 3:h // 2 + 3, w // 2 + 6:w // 2 + 12] = True
    return fl.make_floor(occ, np.zeros_like(occ), start, M=TINY.M)


def rooms():
    return EnvParams.from_floors(fl.stack_floors([room(36, 44, (18, 22)), room(40, 40, (10, 10), True)]))


@pytest.fixture(scope="module")
def tiny_sweep():
    """Three baselines (random goals, a frontier explorer, a view planner; each compiles its own
    episode program, and the other baselines finish a corridor in test_explorers) on two small rooms
    (the whole room fits the local map), both recorded, with the goal trace against Nearest Frontier."""
    world = World(TINY)
    ds = ev.Dataset("rooms", world, rooms(), "hand-built")
    methods = [ev.BASELINES[m] for m in SWEPT]
    rows, curves, speed, videos, traces = ev.sweep(methods, [ds], [0], n_video=2,
                                                   trace="nearest_frontier")
    return SimpleNamespace(world=world, rows=rows, curves=curves, speed=speed, videos=videos, traces=traces)


def hand_metrics(cells, snaps, ends, cfg):
    """CR, CA, APL and success of a recorded episode, counted from its final belief with numpy."""
    explorable = (cells & fl.EXPLORABLE) > 0
    covered = int((((snaps["belief"][ends] & EXPLORED) > 0) & explorable).sum())
    cr = covered / explorable.sum()
    ca = covered * cfg.cell_size ** 2
    path = snaps["path_length"][ends]
    return cr, ca, ca / path if path > 0 else 0.0, cr > cfg.success_coverage


def test_each_swept_baseline_covers_a_small_room(tiny_sweep):
    t = tiny_sweep
    for label, _, j, cells, snaps, ends in t.videos:
        cr = hand_metrics(cells, snaps, ends, t.world.config)[0]
        # the room fits the sensor's range: goals in it reveal it all; random goals nearly so
        assert cr > (0.9 if label == "Random goals" else t.world.config.success_coverage), (label, j, cr)
    assert all(r["SR"] == 1.0 for r in t.rows if r["method"] != "Random goals"), t.rows


def test_metrics_equal_hand_counts(tiny_sweep):
    t, c = tiny_sweep, tiny_sweep.world.config
    for r in t.rows:
        eps = [v for v in t.videos if v[0] == r["method"]]
        assert len(eps) == r["episodes"] == 2
        m = np.array([hand_metrics(cells, s, ends, c) for _, _, _, cells, s, ends in eps], float)
        for k, col in zip(report.METRICS, m.T):
            np.testing.assert_allclose([r[k], r[k + "_std"]], [col.mean(), col.std()], rtol=1e-5,
                                       atol=1e-6, err_msg=f"{r['method']} {k}")
        for _, _, _, cells, s, ends in eps:
            path = s["path_length"][ends]
            # the agent moves only by whole forward steps, and at least the decision poses' chords
            assert abs(path / c.forward_m - round(path / c.forward_m)) < 1e-3
            chords = np.linalg.norm(np.diff(s["pose"][:ends + 1, :2], axis=0), axis=1).sum()
            assert path >= chords * c.cell_size - 1e-4
            # the episode ended at its first success (or the last decision)
            crs = [hand_metrics(cells, s, t, c)[0] for t in range(1, ends + 1)]
            assert all(x <= c.success_coverage for x in crs[:-1])
            assert ends == c.decisions_per_episode or crs[-1] > c.success_coverage
        cur = t.curves["rooms"][r["method"]]
        assert cur["frames"] == [25, 50, 75, 100]
        assert np.all(np.diff(cur["CR"]) >= -1e-7)
        np.testing.assert_allclose([cur["CR"][-1], cur["CA"][-1]], [r["CR"], r["CA"]], rtol=1e-5)
    assert all(s["episodes_per_s"] > 0 and s["compile_s"] > 0 for s in t.speed)


def test_goal_trace_against_nearest_frontier(tiny_sweep):
    """Nearest Frontier's own goals are the expert's, on frontier cells; random goals are not. Every
    decision of every episode until its end is counted (frozen metrics are not)."""
    by = {r["method"]: r for r in tiny_sweep.traces}
    assert set(by) == {ev.BASELINES[m][0] for m in SWEPT}
    nf, rnd = by["Nearest Frontier"], by["Random goals"]
    for r in by.values():
        assert r["expert"] == "nearest_frontier" and 0 < r["compared"] <= r["decisions"] <= 2 * 4
        assert r["expert_range"][0] >= 8          # min_dist_m = 0.5 m, geodesic on the coarse grid
    assert nf["expert_gap"] == [0.0, 0.0, 0.0] and nf["within_10"] == 1.0 and nf["frontier_gap"][1] == 0.0
    assert rnd["expert_gap"][1] > 10 and rnd["within_10"] < 1.0 and rnd["frontier_gap"][1] > 0.0
    for label, r in by.items():                         # the recorded episodes' decisions until their ends
        assert r["decisions"] == sum(e[-1] for e in tiny_sweep.videos if e[0] == label), label
    md = report.markdown_goal_trace(tiny_sweep.traces).splitlines()
    assert md[0].startswith("| Method | data set | decisions |") and len(md) == 2 + len(by)


def test_recorded_episodes_end_where_the_worlds_do():
    """record_episodes (behind run_episodes) keeps each env's first episode as the world's own
    auto-resetting step runs it; here success (CR > 0.6) ends episodes mid-way."""
    world, params = World(WorldConfig(L=48, M=96, episode_frames=100, success_coverage=0.6)), rooms()
    ids, B, key = jnp.arange(2), 2, jax.random.PRNGKey(3)
    choose = random_goals(world.config.L)
    last, curve = jax.jit(lambda k: run_episodes(world, params, choose, k, ids))(key)
    k_yaw, k_sense, k = jax.random.split(key, 3)
    obs, state = jax.vmap(world.reset_to, (0, 0, 0, None))(
        jax.random.split(k_yaw, B), jax.random.split(k_sense, B), ids, params)
    step = jax.jit(jax.vmap(world.step, (0, 0, 0, None)))
    want, done_at = {}, np.full(B, -1)
    for t, kt in enumerate(jax.random.split(k, world.config.decisions_per_episode)):
        k_goal, k_env = jax.random.split(kt)
        obs, state, _, done, info = step(jax.random.split(k_env, B), state, choose(k_goal, obs), params)
        for b in np.nonzero(np.asarray(done) & (done_at < 0))[0]:
            done_at[b] = t
            want[b] = {n: float(info[n][b]) for n in ("coverage_ratio", "coverage_area", "apl", "success")}
    assert np.all(done_at >= 0) and np.any(done_at < world.config.decisions_per_episode - 1)
    for b in range(B):
        for n, v in want[b].items():
            assert float(last[n][b]) == pytest.approx(v, rel=1e-6), (b, n)
        assert np.all(np.asarray(curve)[done_at[b]:, b] == np.asarray(curve)[done_at[b], b])


def hand_rows():
    return [report.summarize("A", "d1", [0.5, 1.0], [10, 20], [1, 3], [False, True]),
            report.summarize("B", "d1", [0.9, 0.9], [15, 15], [0.5, 0.5], [False, False]),
            report.summarize("A", "d2", [0.2, 0.3], [1, 2], [1, 1], [False, False]),
            report.summarize("B", "d2", [0.3, 0.3], [2, 1], [2, 2], [False, False])]


def test_summary_and_best_in_bold():
    rows = hand_rows()
    a = rows[0]
    assert (a["CR"], a["CR_std"], a["CA"], a["CA_std"]) == (0.75, 0.25, 15.0, 5.0)
    assert (a["APL"], a["APL_std"], a["SR"], a["SR_std"], a["episodes"]) == (2.0, 1.0, 0.5, 0.5, 2)
    lines = report.markdown(rows).splitlines()
    assert lines[0].startswith("| Method | d1 CR↑ | d1 CA (m²)↑ | d1 APL (m)↑ | d1 SR↑ | d2 CR↑")
    table = {ln.split(" | ")[0][2:]: ln.strip("| ").split(" | ")[1:] for ln in lines[2:]}
    # d1: CA ties at 15 (both bold); d2: CA ties at 1.5, SR at 0
    assert table["A"][:4] == ["0.750(±0.250)", "**15.0**(±5.0)", "**2.000**(±1.000)", "**0.500**"]
    assert table["B"][:4] == ["**0.900**(±0.000)", "**15.0**(±0.0)", "0.500(±0.000)", "0.000"]
    assert table["B"][4:] == ["**0.300**(±0.000)", "**1.5**(±0.5)", "**2.000**(±0.000)", "**0.000**"]
    assert table["A"][4:] == ["0.250(±0.050)", "**1.5**(±0.5)", "1.000(±0.000)", "**0.000**"]
    # every column: the bold entries are exactly the largest printed values
    for col in range(8):
        vals = {m: float(re.match(r"\**([0-9.]+)", v[col]).group(1)) for m, v in table.items()}
        bold = {m for m, v in table.items() if v[col].startswith("**")}
        assert bold == {m for m in vals if vals[m] == max(vals.values())}
    assert "±" not in report.markdown(rows, std=False)


def test_csv_and_json_parse_back(tmp_path):
    rows = hand_rows()
    report.write_text(tmp_path / "t.csv", report.csv_text(rows))
    report.write_json(tmp_path / "t.json", {"rows": rows})
    with open(tmp_path / "t.csv") as f:
        back = list(csv.DictReader(f))
    assert [(b["method"], b["dataset"]) for b in back] == [(r["method"], r["dataset"]) for r in rows]
    for b, r in zip(back, rows):
        assert {k: float(b[k]) for k in report.CSV_FIELDS[2:]} == {k: r[k] for k in report.CSV_FIELDS[2:]}
    assert json.loads((tmp_path / "t.json").read_text())["rows"] == rows


def test_figure3_and_video_are_readable(tiny_sweep, tmp_path):
    report.write_png(tmp_path / "f.png", report.figure3(tiny_sweep.curves))
    img = cv2.imread(str(tmp_path / "f.png"))
    assert img.shape == (340 + 30 + 12, 2 * 520, 3)      # one legend row (30 px) of three methods
    panels = img[:340]
    for colour in report.COLOURS[:len(SWEPT)]:      # every method's curve is drawn in both panels
        hit = np.all(panels == colour, axis=-1)
        assert hit[:, :520].sum() > 20 and hit[:, 520:].sum() > 20, colour
    label, _, j, cells, snaps, ends = tiny_sweep.videos[1]
    frames = report.episode_video(cells, snaps, ends, f"{label} on rooms, floor {j}", 25)
    report.write_gif(tmp_path / "v.gif", frames)
    ok, anim = cv2.imreadanimation(str(tmp_path / "v.gif"))
    assert ok and len(anim.frames) == ends + 1 == len(frames)
    assert {f.shape for f in anim.frames} == {frames[0].shape}
    assert cv2.VideoCapture(str(tmp_path / "v.gif")).get(cv2.CAP_PROP_FRAME_COUNT) == ends + 1


def write_ros_map(folder, name, h, w):
    """A ROS map_server map: a walled h x w room (0.05 m pixels)."""
    img = np.full((h, w), 254, np.uint8)
    img[:2], img[-2:], img[:, :2], img[:, -2:] = 0, 0, 0, 0
    assert cv2.imwrite(str(folder / f"{name}.pgm"), img)
    (folder / f"{name}.yaml").write_text(
        f"image: {name}.pgm\nresolution: 0.05\norigin: [0.0, 0.0, 0.0]\nnegate: 0\n"
        "occupied_thresh: 0.65\nfree_thresh: 0.196\n")


def test_cli_writes_every_output(tmp_path):
    maps, out, bench = tmp_path / "maps", tmp_path / "run", tmp_path / "BENCH.md"
    maps.mkdir()
    write_ros_map(maps, "a", 36, 44)
    write_ros_map(maps, "b", 40, 30)
    res = ev.main(["--datasets", str(maps), "--methods", "random,nearest_frontier", "--floors", "2",
                   "--map-M", "96", "--set", "L=48", "--set", "episode_frames=50", "--seeds", "0,1",
                   "--out", str(out), "--rows", str(bench), "--goal-trace", "nearest_frontier"])
    name = "/".join(maps.parts[-2:])
    assert [(r["method"], r["dataset"], r["episodes"]) for r in res["rows"]] == \
        [("Random goals", name, 4), ("Nearest Frontier", name, 4)]
    assert res["datasets"][name]["world"]["L"] == 48 and res["datasets"][name]["floors"] == 2
    files = {p.name for p in out.iterdir()}
    slug = ev.slug(name)
    assert files == {"table.md", "table.csv", "results.json", "figure3.png", "goal_trace.md", "paired.md",
                     f"video-random-goals-{slug}-0.gif", f"video-nearest-frontier-{slug}-0.gif"}
    saved = json.loads((out / "results.json").read_text())
    assert saved["rows"] == res["rows"] and saved["goal_trace"] == res["goal_trace"]
    assert [(r["method"], r["expert"]) for r in res["goal_trace"]] == \
        [("Random goals", "nearest_frontier"), ("Nearest Frontier", "nearest_frontier")]
    assert "| Nearest Frontier | " + name + " |" in (out / "goal_trace.md").read_text()
    rnd, nf = res["rows"]                           # the same 4 episodes (2 seeds x 2 floors) in one order
    assert [len(r["per_episode"]["CR"]) for r in res["rows"]] == [4, 4]
    assert [(p["method"], p["reference"]) for p in saved["paired"]] == [("Random goals", "Nearest Frontier")]
    np.testing.assert_allclose(saved["paired"][0]["CR"], rnd["CR"] - nf["CR"], atol=1e-12)
    assert "| Random goals | " in (out / "paired.md").read_text()
    with open(out / "table.csv") as f:
        assert [float(r["CR"]) for r in csv.DictReader(f)] == [r["CR"] for r in res["rows"]]
    md = (out / "table.md").read_text()
    assert "| Random goals |" in md and "| Nearest Frontier |" in md and md.count("**") >= 8
    assert cv2.imread(str(out / "figure3.png")).shape[:2] == (340 + 30 + 12, 1040)
    ok, anim = cv2.imreadanimation(str(out / f"video-random-goals-{slug}-0.gif"))
    assert ok and 2 <= len(anim.frames) <= 3            # the reset and 1-2 decisions
    text = bench.read_text()
    assert text.count("episodes/s |") == 2 and "eval.py sweep wall time" in text
    assert [s["episodes"] for s in res["speed"]] == [4, 4]


def test_cli_errors_are_clear(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(SystemExit, match=re.escape(f"{tmp_path / 'empty'}: no map files in the folder")):
        ev.main(["--datasets", str(tmp_path / "empty")])
    (tmp_path / "top" / "train").mkdir(parents=True)
    with pytest.raises(SystemExit, match=r"no map files in the folder.*\(subfolders: train\)"):
        ev.main(["--datasets", str(tmp_path / "top")])
    with pytest.raises(SystemExit, match="unknown data set 'nope'; valid: hm3d, mp3d, small or a folder"):
        ev.main(["--datasets", "small,nope"])
    with pytest.raises(SystemExit, match="unknown world key 'bogus'"):
        ev.main(["--set", "bogus=1", "--floors", "1"])
    with pytest.raises(SystemExit, match="--table2 needs LITE-2D checkpoints"):
        ev.main(["--table2", "--methods", "random"])
    with pytest.raises(SystemExit, match="--goal-trace is not used with --multi-floor"):
        ev.main(["--multi-floor", "--goal-trace", "nearest_frontier", "--methods", "random"])
    with pytest.raises(SystemExit, match="--paired-with 'nope': expected a baseline, one of random, "):
        ev.main(["--paired-with", "nope", "--methods", "random"])
    with pytest.raises(SystemExit, match="--goal-std-scale -0.5: expected a finite number >= 0"):
        ev.main(["--goal-std-scale", "-0.5", "--methods", "random"])
    with pytest.raises(SystemExit, match="--oracle-reveal-m / --oracle-path-offset-m: expected finite metres, "
                                         ">= 0 / > 0, got 0.75 / 0.0"):
        ev.main(["--oracle-path-offset-m", "0", "--methods", "oracle_frontier"])


def test_paired_differences_episode_by_episode():
    """The paired difference's mean and standard error by hand: B is A + 0.1 on every episode but
    one, so the difference is tiny in error though both rows spread widely over their floors."""
    a_cr = np.array([0.2, 0.9, 0.5, 0.7])
    b_cr = a_cr + np.array([0.1, 0.1, 0.1, 0.3])
    ones = np.ones(4)
    rows = [report.summarize("A", "d", a_cr, ones, ones, ones), report.summarize("B", "d", b_cr, ones, ones, 0 * ones),
            report.summarize("C", "e", a_cr, ones, ones, ones),             # no reference on its data set
            report.summarize("A", "f", a_cr[:3], ones[:3], ones[:3], ones[:3]),
            report.summarize("B", "f", a_cr, ones, ones, ones)]                # other episodes: left out
    (p,) = report.paired(rows, "A")
    assert (p["method"], p["dataset"], p["reference"], p["episodes"]) == ("B", "d", "A", 4)
    d = np.array([0.1, 0.1, 0.1, 0.3])
    np.testing.assert_allclose([p["CR"], p["CR_se"]], [0.15, np.sqrt(((d - 0.15) ** 2).sum() / 3) / 2])
    assert p["CR_se"] < 0.3 * rows[1]["CR_std"]
    assert (p["SR"], p["SR_se"], p["CA"], p["CA_se"]) == (-1.0, 0.0, 0.0, 0.0)
    md = report.markdown_paired([p])
    assert md.startswith("Against A, episode by episode") and "| B | +0.150(±0.050) | +0.0(±0.0) |" in md


def test_paired_standard_errors_take_the_floor_as_the_unit():
    """Two seeds on each of 3 floors: the standard error is over the 3 floors' mean differences,
    not the 6 episodes (copying every episode would otherwise shrink it by sqrt 2)."""
    floor = np.tile(np.arange(3), 2)                 # seed-major, then floor, as eval.py runs them
    d = np.array([0.1, 0.3, 0.2, 0.3, 0.1, 0.4])      # B - A per episode
    a = np.full(6, 0.5)
    ones = np.ones(6)
    rows = [report.summarize("A", "x", a, ones, ones, ones, floor=floor),
            report.summarize("B", "x", a + d, ones, ones, ones, floor=floor)]
    (p,) = report.paired(rows, "A")
    means = np.array([0.2, 0.2, 0.3])                # per floor
    np.testing.assert_allclose(p["CR_se"], means.std(ddof=1) / np.sqrt(3))
    assert p["floors"] == 3 and p["episodes"] == 6
    twice = [report.summarize(r["method"], "x", np.tile(r["per_episode"]["CR"], 2), np.ones(12), np.ones(12),
                              np.ones(12), floor=np.tile(floor, 2)) for r in rows]
    assert report.paired(twice, "A")[0]["CR_se"] == p["CR_se"]   # more seeds of the same floors: same unit
    other = [rows[0], report.summarize("B", "x", a + d, ones, ones, ones, floor=np.arange(6))]
    assert report.paired(other, "A") == []           # other floors: not the same episodes


def test_paired_across_runs_of_the_same_episodes(tmp_path):
    """python -m lite_jax.report paired: rows of two runs (a shared row equal episode by episode)
    against a row of either; runs of other episodes are refused, naming the file and field."""
    ones = np.ones(3)
    nf = report.summarize("NF", "hm3d", [0.5, 0.6, 0.7], ones, ones, ones)
    ds = {"hm3d": {"floors": 3, "source": "procedural test split", "world": {"L": 240}}}

    def run(name, rows, **change):
        path = tmp_path / name
        path.write_text(json.dumps({"datasets": {"hm3d": {**ds["hm3d"], **change}}, "seeds": [0], "rows": rows}))
        return str(path)
    a = run("a.json", [nf, report.summarize("UF", "hm3d", [0.6, 0.6, 0.9], ones, ones, ones)])
    b = run("b.json", [nf, report.summarize("greedy", "hm3d", [0.7, 0.8, 0.9], ones, ones, ones)])
    text = report.main(["paired", a, b, "--reference", "UF"])
    assert "| NF | -0.100(±0.058) |" in text and "| greedy | +0.100(±0.058) |" in text
    rows, metrics = report.merge_runs([a, b])
    assert len(rows) == 3 and metrics == report.METRICS          # NF once
    other = run("c.json", [report.summarize("NF", "hm3d", [0.5, 0.6, 0.8], ones, ones, ones)])
    with pytest.raises(SystemExit, match="c.json: row 'NF' on hm3d differs from .*a.json's episode by episode"):
        report.merge_runs([a, other])
    val = run("v.json", [], source="procedural val split")
    with pytest.raises(SystemExit, match="v.json: datasets.hm3d.source is 'procedural val split'; expected "
                                         "'procedural test split'"):
        report.merge_runs([a, val])
    wide = run("w.json", [], world={"L": 240, "M": 480})
    with pytest.raises(SystemExit, match="w.json: datasets.hm3d.world.M is 480; expected None"):
        report.merge_runs([a, wide])
    with pytest.raises(SystemExit, match="--reference 'RH': no such row; rows: NF, UF"):
        report.main(["paired", a, "--reference", "RH"])
    (tmp_path / "bad.json").write_text("{}")
    with pytest.raises(SystemExit, match="bad.json: not an eval.py results.json or table3.json"):
        report.merge_runs([str(tmp_path / "bad.json")])


def test_paired_across_table3_runs_of_the_same_buildings(tmp_path):
    """python -m lite_jax.report paired over --multi-floor runs' table3.json: CR, Steps and SR per
    building episode; G = 0 is G = M; other buildings (split, grid) or a Table I run are refused."""
    same = {"preset": "small", "split": "test", "meshes": None, "sensing": "2d", "topology": {"t_thre": 250},
            "frames_per_floor": 500, "camera_pitch_deg": 0.0, "floors": [2, 3], "seeds": [0]}

    def row(method, cr, steps, sr):   # two two-floor buildings, each floor at its building's CR
        return report.summarize_multifloor(method, np.repeat(np.array(cr)[:, None], 2, 1), np.array([2, 2]),
                                           np.array(steps), np.array(sr), np.array([2, 2]))

    def run(name, rows, G=480, **change):
        path = tmp_path / name
        path.write_text(json.dumps({**same, "world": {"L": 240, "M": 480, "G": G}, **change, "rows": rows,
                                    "buildings": {}}))
        return str(path)
    a = run("a.json", [row("NF", [0.9, 0.8], [900, 1000], [True, False])])
    b = run("b.json", [row("LITE", [0.95, 0.9], [800, 1000], [True, True])], G=0)
    rows, metrics = report.merge_runs([a, b])
    assert metrics == report.TABLE3_PAIRED
    text = report.main(["paired", a, b, "--reference", "NF"])
    assert "| Method | ΔCR | ΔSteps | ΔSR |" in text and "| LITE | +0.075(±0.025) | -50(±50) | +0.500(±0.500) |" in text
    with pytest.raises(SystemExit, match="v.json: split is 'val'; expected 'test'"):
        report.merge_runs([a, run("v.json", [], split="val")])
    with pytest.raises(SystemExit, match="m.json: world.M is 240; expected 480"):
        report.merge_runs([a, run("m.json", [], G=240, world={"L": 240, "M": 240, "G": 240})])
    other = tmp_path / "t1.json"
    other.write_text(json.dumps({"datasets": {}, "seeds": [0], "rows": []}))
    with pytest.raises(SystemExit, match="t1.json: a results.json, .*a.json is the other kind"):
        report.merge_runs([a, str(other)])


def test_goal_std_scale_scales_the_pre_squash_noise():
    """S x the policy's std around its mean, before the sigmoid: 0 is the mean goal, 1 a training sample."""
    from lite_jax.policies import make_policy
    from lite_jax.rollout import policy_goals
    L, key = 32, jax.random.PRNGKey(3)
    policy = make_policy("lite2d", jax.random.PRNGKey(0), L)
    obs = SimpleNamespace(maps=jax.random.uniform(jax.random.PRNGKey(1), (3, 8, L, L)),
                          orientation=jnp.array([0, 5, 11]), window=jnp.zeros((3, 2), jnp.int32))
    mean, log_std, _ = jax.vmap(policy)(obs.maps, obs.orientation)
    logit = lambda g: np.log(np.asarray(g) / (L - np.asarray(g)))   # sigmoid(u) * L -> u
    u = {s: logit(policy_goals(policy, SimpleNamespace(L=L, M=2 * L), s)(key, obs)) for s in (0.0, 0.5, 1.0)}
    np.testing.assert_allclose(u[0.0], mean, atol=1e-4)
    np.testing.assert_allclose(u[0.5] - mean, 0.5 * (u[1.0] - mean), atol=1e-3)
    assert np.abs(u[1.0] - mean).max() > 0.1                             # the noise is there
    from lite_jax.goal_rule import GoalRule
    assert GoalRule(0.0).label() == " (mean goal)" and GoalRule(0.5).label() == " (goal std x0.5)"
    assert GoalRule().label() == ""


def test_leftovers_cli_reports_every_short_episode(capsys):
    """python -m lite_jax.leftovers at the paper's L and M on two hm3d test floors, 100-frame
    episodes (neither can reach success): both are reported short, with what they left, and each
    set of decision kinds sums to 1; a bad frame count is named."""
    from lite_jax import leftovers
    leftovers.main(["--methods", "nearest_frontier", "--floors", "2", "--episode-frames", "100", "--split", "test"])
    out = capsys.readouterr().out
    assert "hm3d test floors 0-1, seed 1, L=240 M=480" in out
    line = next(l for l in out.splitlines() if l.startswith("Nearest Frontier: "))
    cr = float(re.search(r"CR ([0-9.]+)", line).group(1))
    missing = float(re.search(r"missing ([0-9.]+) m\^2", line).group(1))
    assert 0 < cr < 0.95 and "SR 0.000; 2 episodes short of success" in line and missing > 1.0
    assert line.endswith("short on floors [0, 1]")
    kinds = [l for l in out.splitlines() if l.startswith("  decisions, ")]
    assert len(kinds) == 2
    for l in kinds:
        assert abs(sum(float(v) for v in re.findall(r" ([0-9.]+)(?:,|$)", l.split(": ", 1)[1])) - 1) < 0.02, l
    with pytest.raises(SystemExit, match="--episode-frames 0: expected a positive number of frames"):
        leftovers.main(["--episode-frames", "0"])


def test_leftovers_finds_the_pockets_and_where_they_lie():
    """Two unexplored explorable pockets, one inside the agent's local window and one outside
    it, plus a one-cell sliver below the pocket size: their area, count, the share outside the
    window and the median distance are those counted by hand."""
    from envs import floor as fl
    from envs.sensor import EXPLORED
    from lite_jax.leftovers import decision_kinds, leftovers, pace, stalled
    M, L, res = 64, 16, 0.5
    cells = np.full((M, M), fl.EXPLORABLE, np.uint8)
    belief = np.full((M, M), EXPLORED, np.uint8)
    belief[10:12, 10:14] = 0          # 8 cells inside the window (rows/cols 2..17 of pose 10, 10)
    belief[40:44, 40:44] = 0          # 16 cells outside it
    belief[0, 63] = 0                 # a 1-cell sliver (0.25 m^2 < 1 m^2): not a pocket
    cells[30, 30] = 0                 # not explorable: never missing
    belief[30, 30] = 0
    pose = np.array([10.0, 10.0, 0.0])
    tl = np.array([2, 2])             # World.local_top_left of pose 10, 10 at L = 16
    out = leftovers(cells, belief, pose, tl, L, res, min_pocket_m2=1.0)
    assert out["missing_m2"] == pytest.approx(25 * res ** 2)
    assert out["pockets"] == 2
    assert out["outside_window"] == pytest.approx(17 / 25)
    rr, cc = np.nonzero(((cells & fl.EXPLORABLE) > 0) & (belief == 0))
    d = [np.hypot(r + 0.5 - 10, c + 0.5 - 10) * res for r, c in zip(rr, cc)]
    assert out["median_dist_m"] == pytest.approx(np.median(d))
    assert leftovers(cells, np.full((M, M), EXPLORED, np.uint8), pose, tl, L, res)["missing_m2"] == 0
    # coverage after each decision: gains 5, 0.2, 0.3, 2 -> 2 of the last 3 under 0.5 m^2
    assert stalled([5.0, 5.2, 5.5, 7.5, 7.5], 4, last=3) == pytest.approx(2 / 3)
    # pace: episode 0 ends after 2 decisions, episode 1 after 1 (its later decisions not counted)
    goal = np.array([[[0, 0], [0, 0]], [[3, 4], [0, 2]], [[6, 8], [9, 9]], [[9, 9], [9, 9]]], float)
    pose = np.array([[[0, 0, 0], [0, 0, 0]], [[0, 0, 0], [0, 1, 0]], [[3, 4, 0], [9, 9, 0]],
                     [[5, 5, 0], [9, 9, 0]]], float)
    path = np.array([[0, 0], [1.0, 0.5], [3.0, 9.0], [4.0, 9.0]])
    reach, walk = pace(goal, pose, path, [2, 1], res)
    assert reach == pytest.approx(np.median([5, 10, 2]) * res)
    assert walk == pytest.approx(np.mean([1.0, 2.0, 0.5]))
    # decision kinds: episode 0 lives 5 decisions, episode 1 two (its third not counted)
    nan = np.nan
    gain = np.array([[2.0, 0.1], [0.1, 0.6], [0.2, 0.0], [0.3, 0.0], [0.4, 0.0]])
    fgap = np.array([[1.0, 3.0], [nan, 2.0], [2.0, nan], [4.0, 1.0], [5.0, 1.0]])
    erange = np.array([[9.0, nan], [nan, 9.0], [nan, 9.0], [9.0, 9.0], [9.0, 9.0]])
    left = np.array([[0.1, 0.2], [0.1, 3.0], [0.1, 1.0], [0.2, 1.0], [2.0, 1.0]])
    # episode 0: gained, no frontier, no reachable frontier, reached, not reached;
    # episode 1: no reachable frontier (fgap finite, erange NaN), gained
    np.testing.assert_allclose(decision_kinds(gain, fgap, erange, left, [5, 2]),
                               np.array([2, 1, 2, 1, 1]) / 7)


def test_a_bundles_own_rule_reads_its_goals_unless_flags_replace_it(tmp_path):
    """A bundle whose bundle.json carries an inference rule (the mean goal through the goal-biased
    snap, for one floor) is evaluated with it by default: the same episodes as the flags that spell
    it out; any rule flag replaces it whole; --multi-floor takes its "building" rule."""
    import dataclasses
    from lite_jax.bundle import BUNDLE_JSON, save_bundle
    from lite_jax.policies import make_policy
    from lite_jax.goal_rule import GoalRule
    world = dataclasses.replace(TINY, episode_frames=50, n_rays=32)
    meta = {"policy": "lite2d", "iteration": 1, "frames": 1,
            "config": {"world": dataclasses.asdict(world), "ppo": {}, "train": {"preset": "small"}}}
    bundle = tmp_path / "b"
    save_bundle(make_policy("lite2d", jax.random.PRNGKey(0), world.L), "lite2d", meta, str(bundle))
    spec = json.loads((bundle / BUNDLE_JSON).read_text())
    spec["inference"] = {"floor": {"goal_std_scale": 0, "snap_bias": 0.3, "global_fallback": True},
                         "building": {"goal_std_scale": 0}, "chosen_on": "a test"}
    (bundle / BUNDLE_JSON).write_text(json.dumps(spec))
    maps = tmp_path / "maps"
    maps.mkdir()
    write_ros_map(maps, "a", 36, 44)
    common = ["--datasets", str(maps), "--methods=", "--checkpoint", str(bundle), "--map-M", "96", "--video", "0"]
    own = ev.main(common + ["--out", str(tmp_path / "own")])["rows"]
    spelled = ev.main(common + ["--greedy", "--snap-bias", "0.3", "--global-fallback",
                                "--out", str(tmp_path / "f")])["rows"]
    assert [r["method"] for r in own] == ["LITE-2D (mean goal) + goal-biased NF snap (A=0.3) + global fallback"]
    assert own[0]["per_episode"] == spelled[0]["per_episode"] and own[0]["method"] == spelled[0]["method"]
    ck = ev.load_checkpoints([str(bundle)])
    assert [m for m, _ in ev.learned_methods(ck, GoalRule(goal_std_scale=1.0), "floor")] == ["LITE-2D"]
    assert [m for m, _ in ev.learned_methods(ck, None, "building")] == ["LITE-2D (mean goal)"]
