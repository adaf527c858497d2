"""Multi-floor exploration (lite_jax/multifloor.py): its kernels against numpy references, a two-floor
building explored end to end, depth sensing, vmap against single runs, and eval.py --multi-floor."""
import csv
import json

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import eval as ev
from envs import depth, frontier
from envs.building import STAIR, export_building, pad_building, stack_buildings, stair_ends
from envs.floor import EXPLORABLE, NAVIGABLE
from envs.mesh_import import grid_size, z_up_mesh
from envs.pytree import replace
from envs.sensor import EXPLORED, OBSTACLE, VISITED
from envs.world import WorldConfig
from lite_jax import report
from lite_jax.rosio import read_mcap
from lite_jax import topology as T
from lite_jax.explorers import nearest_frontier
from lite_jax.multifloor import (MultiFloorWorld, cell_pose, depth_scenes, floor_coverage,
                                 generate_buildings, run_building_episodes)

WORLD = WorldConfig(L=240, M=240, episode_frames=500)   # eval.py's MULTI_FLOOR_WORLD
MFW = MultiFloorWorld(WORLD)
NF = nearest_frontier(MFW.world)
# One program each, shared by the tests (and, through the run's XLA cache, by the test workers):
# batches of two buildings of two floors and three stair slots (procedural ones padded to three).
RUN_NF = jax.jit(lambda k, bb: run_building_episodes(MFW, bb, NF, k))
RESET, VRESET, VSTEP = jax.jit(MFW.reset), jax.jit(jax.vmap(MFW.reset)), jax.jit(jax.vmap(MFW.step))


@pytest.fixture(scope="module")
def buildings():
    """Two-floor small buildings of the val split (numpy)."""
    return generate_buildings("val", 0, 2, n_floors=2)


def as_jnp(tree):
    return jax.tree.map(jnp.asarray, tree)


def batch_of(buildings):
    """``buildings`` as one batch in the tests' shape (two floors, three stair slots)."""
    return as_jnp(stack_buildings([pad_building(b, 2, 3) for b in buildings]))


# --- kernels against numpy references ------------------------------------------------------------
def planning_belief_np(topo, belief, margin, beyond):
    """The floor's stair cells are obstacles except those of the stair headed for (GoingToStair:
    the target, OnStair: the stair) within its rectangle grown by ``margin``; in OnStair the stair
    cells seen from on it and (no heights known) its rectangle lengthened by ``beyond`` at both
    ends are free too. Also returns the cells within 1e-3 of those rectangles' borders (float32
    against float64 may differ there)."""
    M = belief.shape[0]
    state = int(topo.state)
    k = int(topo.stair) if state == T.ON_STAIR else int(topo.target) if state == T.GOING_TO_STAIR else -1
    stairs = np.asarray(topo.stair_map)[max(int(topo.floor), 0)]
    out = np.where(stairs, belief | np.uint8(OBSTACLE), belief)
    near = np.zeros((M, M), bool)
    if k < 0:
        return out, near
    c, a = np.asarray(topo.centre[k], np.float64), np.asarray(topo.axis[k], np.float64)
    r, cc = np.mgrid[:M, :M] + 0.5
    along = np.abs((r - c[0]) * a[0] + (cc - c[1]) * a[1])
    across = np.abs(-(r - c[0]) * a[1] + (cc - c[1]) * a[0])
    hl, hw = float(topo.half_len[k]), float(topo.half_wid[k])
    free = stairs & (along <= hl + margin) & (across <= hw + margin)
    near = (np.abs(along - hl - margin) < 1e-3) | (np.abs(across - hw - margin) < 1e-3)
    if state == T.ON_STAIR:
        free |= ((along <= hl + beyond) & (across <= hw)) | np.asarray(topo.climb_seen)
        near |= (np.abs(along - hl - beyond) < 1e-3) | (np.abs(across - hw) < 1e-3)
    return np.where(free, out & ~np.uint8(OBSTACLE), out), near


def random_topology(rng, M, F=3, S=4):
    t = MFW.fst.init() if M == WORLD.M else T.FloorStairTopology(T.TopologyConfig(F=F, S=S, M=M)).init()
    ax = rng.normal(size=(t.axis.shape[0], 2))
    return replace(
        t, state=jnp.int32(rng.integers(0, 4)), floor=jnp.int32(rng.integers(-1, t.seen.shape[0])),
        stair=jnp.int32(rng.integers(-1, t.valid.shape[0])),
        target=jnp.int32(rng.integers(-1, t.valid.shape[0])),
        stair_map=jnp.asarray(rng.random(t.stair_map.shape) < 0.1),
        climb_seen=jnp.asarray(rng.random(t.climb_seen.shape) < 0.05),
        centre=jnp.asarray(rng.uniform(0, M, t.centre.shape), jnp.float32),
        axis=jnp.asarray(ax / np.linalg.norm(ax, axis=1, keepdims=True), jnp.float32),
        half_len=jnp.asarray(rng.uniform(2, M / 3, t.half_len.shape), jnp.float32),
        half_wid=jnp.asarray(rng.uniform(1, M / 8, t.half_wid.shape), jnp.float32))


def test_planning_belief_matches_numpy():
    rng = np.random.default_rng(0)
    M, c = WORLD.M, MFW.fst.config
    plan = jax.jit(MFW.planning_belief)
    seen = set()
    for _ in range(24):
        t = random_topology(rng, M)
        belief = rng.choice(np.array([0, 1, 3, 5], np.uint8), (M, M))
        got = np.asarray(plan(t, jnp.asarray(belief)))
        want, near = planning_belief_np(t, belief, c.match_margin, c.beyond_stair)
        np.testing.assert_array_equal(got[~near], want[~near])
        seen.add((int(t.state), bool((got < belief).any()), bool((got > belief).any())))
    # stairs blocked in every state; some freed (and the centre line cleared) heading for a stair
    assert {(T.ON_STAIR, True, True), (T.GOING_TO_STAIR, True, True), (T.EXPLORING_FLOOR, False, True)} <= seen


def floor_coverage_np(topo, cells, floor_z, tol):
    out = []
    for f in range(cells.shape[0]):
        nodes = [i for i in range(len(topo.seen)) if topo.seen[i] and abs(topo.z[i] - floor_z[f]) <= tol]
        explorable = (cells[f] & EXPLORABLE) > 0
        seen = (topo.belief[nodes[0]] & EXPLORED) > 0 if nodes else np.zeros_like(explorable)
        out.append((seen & explorable).sum() / max(explorable.sum(), 1))
    return np.array(out)


def test_floor_coverage_matches_numpy(buildings):
    rng = np.random.default_rng(1)
    b = buildings[0]
    cover = jax.jit(floor_coverage, static_argnums=2)
    for _ in range(6):
        t = MFW.fst.init()
        F = t.seen.shape[0]
        t = replace(t, seen=jnp.asarray(rng.random(F) < 0.7),
                    z=jnp.asarray(rng.choice([0.0, 0.2, 1.0, 3.0, 3.4, 6.0], F), jnp.float32),
                    belief=jnp.asarray(rng.choice(np.array([0, 1, 3, 5], np.uint8), t.belief.shape)))
        got = cover(t, as_jnp(b), 0.5)
        want = floor_coverage_np(jax.tree.map(np.asarray, t), b.cells, b.floor_z, 0.5)
        np.testing.assert_allclose(got, want, rtol=1e-6)


# --- end to end ----------------------------------------------------------------------------------
def test_two_floor_building_explored_end_to_end(buildings):
    """Nearest Frontier inside the topology, 2D sensing: both floors, then AllExplored, in each
    building of the batch.

    The threshold: on small single floors Nearest Frontier reaches CR 0.97 in 500 frames (Table I
    on CPU); here a floor is also left at T_thre = 250 frames without a new cell, and the stair's
    walled-off end and its closed ring are pockets a frontier explorer may leave, so 0.8."""
    out = jax.device_get(RUN_NF(jax.random.PRNGKey(0), batch_of(buildings[::-1])))
    for j, b in enumerate(buildings[::-1]):
        trace, topo = out["trace"], jax.tree.map(lambda x: x[j], out["topology"])
        floors = trace["floor"][:, j]
        assert bool(out["all_explored"][j]) and int(out["floors_reached"][j]) == 2
        assert set(floors) == {0, 1} and floors[0] == b.start_floor          # it changed floors
        assert T.ON_STAIR in set(trace["state"][:, j]) and trace["state"][-1, j] == T.ALL_EXPLORED
        assert np.all(out["coverage"][j] > 0.8), out["coverage"]
        k = int(np.argmax(topo.visited))
        assert topo.visited[k] and {int(topo.floor_a[k]), int(topo.floor_b[k])} == {0, 1}  # the edge
        assert int(out["frames"][j]) < MFW.frames_per_floor * 2                     # before the budget
        # the agent stands where it fits, on the floor step_pose says; the maps hold no false obstacle
        w = jax.tree.map(lambda x: x[j], out["world"])
        f = int(floors[-1])
        assert b.cells[f][int(w.pose[0]), int(w.pose[1])] & NAVIGABLE
        node_floor = report.node_floors(topo, b.floor_z, MFW.fst.config.floor_tol_m)
        for i, fl in enumerate(node_floor):
            if fl >= 0:
                obst = (np.asarray(topo.belief[i]) & OBSTACLE) > 0
                assert np.all((b.cells[fl][obst] & 3) > 0)                # OCCUPIED | OUTSIDE
                assert np.all(b.cells[fl][(np.asarray(topo.belief[i]) & VISITED) > 0] & NAVIGABLE)


def test_turning_stairs_are_climbed(tmp_path):
    """Nearest Frontier inside the topology climbs an L and a U stair imported from meshes (2D
    sensing: the stair cells seen and their heights): OnStair follows the heights seen onto the
    landing, turns there to see the next flight and leaves past its top; both floors explored."""
    from envs.mesh_import import load_building_meshes
    from tests.test_building import turning_stair_mesh
    for kind in "LU":
        turning_stair_mesh(kind).export(tmp_path / f"{kind}.ply")
    bs, _ = load_building_meshes(tmp_path, "z", multiple=WORLD.L)
    assert [len(b.stair_on) for b in bs] == [3, 3]
    out = jax.device_get(RUN_NF(jax.random.PRNGKey(0), batch_of(bs)))
    assert np.all(out["floors_reached"] == 2) and np.all(out["all_explored"])
    assert np.all(out["coverage"] > 0.9), out["coverage"]


def test_2d_sensing_on_stacked_stairs_sees_the_flight_nearest_the_agent(tmp_path):
    """Two U stairs stacked in one stairwell: from floor 1 the second flight's footprint shows the
    stair arrived by (below the floor), from the landing above it the flight going on up (floor
    1's map holds the lower one there; a landing that saw it climbed the wrong way)."""
    from envs.building import world_to_cell
    from envs.mesh_import import load_building_mesh
    from tests.test_building import stacked_stair_mesh
    stacked_stair_mesh().export(tmp_path / "stacked.ply")
    b = load_building_mesh(tmp_path / "stacked.ply", up="z", M=WORLD.M)
    sense = jax.jit(lambda bj, pose: MFW.sense(bj, None, 1, cell_pose(pose, bj.origin, bj.resolution), pose,
                                               jax.random.PRNGKey(0))[1:3])
    xs, ys = np.meshgrid(np.arange(2.3, 4.1, 0.05), np.arange(4.1, 4.9, 0.05))
    flight = np.zeros((WORLD.M, WORLD.M), bool)                    # the second flights' footprint
    flight[tuple(np.moveaxis(world_to_cell(b, np.stack([xs, ys], -1)), -1, 0))] = True
    for x, y, z, yaw, lo, hi in ((1.5, 4.5, 3.0, 0.0, 1.5, 3.0), (4.8, 4.5, 4.49, np.pi, 4.6, 6.0)):
        stair, sz = (np.asarray(v) for v in sense(as_jnp(b), jnp.asarray([x, y, z, yaw], jnp.float32)))
        seen = stair & flight
        assert seen.sum() > 100, (x, y)
        assert np.all((sz[seen] > lo) & (sz[seen] < hi)), (x, y, np.nanmin(sz[seen]), np.nanmax(sz[seen]))


def test_depth_sensing_maps_the_floor_and_a_stair(buildings):
    b = buildings[0]
    m, scenes = depth_scenes([b])
    scene = jax.tree.map(lambda x: jnp.asarray(x[0]), scenes)
    mfw = MultiFloorWorld(WORLD, sensing="depth", model=depth.scene_model(m), depth_hw=(24, 32))
    bj = as_jnp(b)
    lo = int(b.stair_floors[0, 0])
    ax = b.stair_axis[0]
    x, y = stair_ends(b)[0][0] - 0.6 * ax                          # before the entrance, facing it
    s = jax.jit(mfw.reset)(jax.random.PRNGKey(0), bj, scene)
    rc = np.array([y / 0.05, x / 0.05, np.arctan2(ax[1], ax[0])], np.float32)
    s = replace(s, floor=jnp.int32(lo), topo=mfw.fst.init(),
                world=replace(s.world, pose=jnp.asarray(rc), belief=jnp.zeros_like(s.world.belief)))
    s = jax.jit(mfw.decide)(s, jnp.array([WORLD.L / 2 + 10 * ax[0], WORLD.L / 2 + 10 * ax[1]]))
    frame = jax.jit(lambda s, k: mfw.frame_step(s, bj, k, scene))
    for k in jax.random.split(jax.random.PRNGKey(1), 3):
        s = frame(s, k)
    belief, stairs = np.asarray(s.topo.belief[0]), np.asarray(s.topo.stair_map[0])
    assert ((belief & EXPLORED) > 0).sum() > 200 and ((belief & OBSTACLE) > 0).sum() > 0
    assert stairs.sum() > 0 and np.mean(b.cells[lo][stairs] & STAIR > 0) > 0.9
    assert abs(float(s.pose[2]) - b.floor_z[lo]) < 0.5 and int(s.topo.state) == T.EXPLORING_FLOOR


def test_each_batch_row_runs_as_on_its_own(buildings):
    """vmap: reset equals the unbatched reset, and three decisions of a building batched with
    another equal those of the building batched with itself (the batched step's own program)."""
    batch = batch_of(buildings)
    B, n = len(buildings), 3
    keys = jax.random.split(jax.random.PRNGKey(2), B)
    actions = jax.random.uniform(jax.random.PRNGKey(3), (n, B, 2), minval=0, maxval=WORLD.L)
    alone = [jax.tree.map(lambda x: jnp.stack([x[i]] * B), batch) for i in range(B)]
    sb = VRESET(keys, batch)
    singles = [RESET(keys[i], jax.tree.map(lambda x: x[i], batch)) for i in range(B)]
    for i in range(B):
        jax.tree.map(lambda x, y: np.testing.assert_allclose(x[i], y, atol=1e-4), sb, singles[i])
    singles = [jax.tree.map(lambda x: jnp.stack([x] * B), s) for s in singles]
    for t in range(n):
        ks = jax.random.split(jax.random.PRNGKey(10 + t), B)
        sb = VSTEP(ks, sb, actions[t], batch)
        singles = [VSTEP(jnp.stack([ks[i]] * B), singles[i], jnp.stack([actions[t, i]] * B), alone[i])
                   for i in range(B)]
    for i in range(B):
        jax.tree.map(lambda x, y: np.testing.assert_allclose(x[i], y[0], atol=1e-4), sb, singles[i])
    assert int(sb.world.frame[0]) == n * WORLD.frames_per_goal
    assert not np.array_equal(sb.world.belief[0], sb.world.belief[1])


# --- reports and the CLI -------------------------------------------------------------------------
def test_table3_rows_and_markdown():
    cov = np.array([[0.9, 0.7, 0.0], [1.0, 0.5, 0.6]])
    a = report.summarize_multifloor("A", cov, [2, 3], [100, 300], [True, True], [2, 2])
    assert a["CR"] == pytest.approx(np.mean([0.9, 0.7, 1.0, 0.5, 0.6]))
    assert (a["CR_floor0"], a["CR_floor1"], a["CR_floor2"]) == pytest.approx((0.95, 0.6, 0.6))
    assert (a["Steps"], a["SR"], a["floors"]) == (200.0, 0.5, 5)        # building 1 missed a floor
    b = report.summarize_multifloor("B", cov[:, :2] * 0.5, [2, 2], [150, 150], [True, False], [2, 2])
    assert b["CR_floor1"] == pytest.approx(0.3) and "CR_floor2" not in b
    lines = report.markdown3([a, b]).splitlines()
    assert lines[0] == "| Method | CR↑ | Steps↓ | SR↑ | floors reached | CR floor 0 | CR floor 1 | CR floor 2 |"
    assert lines[2].startswith("| A | **0.740**(±0.185) | 200(±100) | **0.500** |")
    assert lines[3].startswith("| B | 0.388(±0.096) | **150**(±0) | **0.500** |") and lines[3].endswith("| – |")
    (p,) = report.paired([a, b], "A", report.TABLE3_PAIRED)   # per building episode: its floors' mean CR
    assert (p["method"], p["episodes"]) == ("B", 2)
    assert (p["CR"], p["CR_se"]) == pytest.approx((np.mean([0.4 - 0.8, 0.375 - 0.7]), 0.075 / 2))
    assert (p["Steps"], p["Steps_se"], p["SR"], p["SR_se"]) == pytest.approx((-50.0, 100.0, 0.0, 0.0))
    assert "| Method | ΔCR | ΔSteps | ΔSR |" in report.markdown_paired([p], report.TABLE3_PAIRED)


def test_cli_multi_floor_on_building_meshes_writes_every_output(buildings, tmp_path):
    """--meshes: real buildings from mesh files (here the two procedural ones exported, z up), on
    one grid, a multiple of L, that holds both footprints; each is found with its floors and the
    explorer covers them (one method: each compiles its own episode program); table3.md / .csv /
    .json and the first building's maps and topology."""
    folder = tmp_path / "meshes"
    folder.mkdir()
    export_building(buildings[0], folder / "a.obj")
    export_building(buildings[1], folder / "b.obj")
    (folder / "notes.txt").write_text("not a mesh")
    out = tmp_path / "run"
    res = ev.main(["--multi-floor", "--meshes", str(folder), "--up", "z", "--methods", "nearest_frontier",
                   "--frames-per-floor", "50", "--set", "L=120", "--video", "1", "--mcap", "1", "--out", str(out)])
    assert res["meshes"] == ["a.obj", "b.obj"] and res["floors"] == [2, 2]
    need = max(grid_size(z_up_mesh(folder / n, "z")[0]) for n in res["meshes"])
    M = res["world"]["M"]
    assert M % 120 == 0 and need <= M < need + 120 and res["topology"]["M"] == M
    assert [(r["method"], r["buildings"], r["floors"]) for r in res["rows"]] == [("Nearest Frontier", 2, 4)]
    assert all(0.05 < max(r["coverage"]) <= 1.0 for r in res["buildings"]["Nearest Frontier"])
    files = {p.name for p in out.iterdir()}
    assert files == {"table3.md", "table3.csv", "table3.json", "decisions-nearest-frontier-1.mcap"} | {
        f"{k}-nearest-frontier-0{f}.png" for k, f in (("map", "-floor0"), ("map", "-floor1"), ("topology", ""))}
    # --mcap 1: building 1's episode as Foxglove reads it, ending where table3.json says it did
    msgs = read_mcap(out / "decisions-nearest-frontier-1.mcap")
    by = {t: [(ns, m) for tt, ns, m in msgs if tt == t] for t in {t for t, _, _ in msgs}}
    assert set(by) >= {"/lite/goal", "/lite/pose", "/lite/belief", "/lite/stairs", "/lite/state"}
    stamps = [ns for _, ns, _ in msgs]
    assert stamps == sorted(stamps) and stamps[0] > 0
    last_frame = res["buildings"]["Nearest Frontier"][1]["frames"]
    assert by["/lite/pose"][-1][0] == pytest.approx(last_frame * 1e8, abs=25 * 1e8)
    grid = by["/lite/belief"][-1][1]
    assert (grid.info.width, grid.info.height, grid.info.resolution) == (M, M, pytest.approx(0.05))
    data = np.asarray(grid.data)
    assert set(np.unique(data)) <= {-1, 0, 100} and (data == 0).sum() > 100 and (data == 100).sum() > 10
    assert len(by["/lite/goal"]) >= 2 and by["/lite/state"][0][1].data == "ExploringFloor"
    saved = json.loads((out / "table3.json").read_text())
    assert saved["rows"] == res["rows"] and saved["world"]["L"] == 120 and saved["frames_per_floor"] == 50
    assert all(b["frames"] <= 100 for m in saved["buildings"].values() for b in m)
    with open(out / "table3.csv") as f:
        assert [float(r["CR"]) for r in csv.DictReader(f)] == [r["CR"] for r in res["rows"]]
    assert "| Nearest Frontier |" in (out / "table3.md").read_text()
    for name in files - {"table3.md", "table3.csv", "table3.json", "decisions-nearest-frontier-1.mcap"}:
        img = cv2.imread(str(out / name))
        assert img is not None and min(img.shape[:2]) > 50, name
    for bad, says in ((["--meshes", str(folder), "--preset", "small"], "--preset is not used with --meshes"),
                      (["--meshes", str(tmp_path / "none")], "none: no such mesh file or folder"),
                      (["--meshes", str(out)], "run: no mesh files in the folder"),
                      (["--meshes", str(folder / "a.obj"), "--up", "z", "--map-M", "120"], "a.obj: .*needs M >= "),
                      (["--rows", str(tmp_path / "b.md")], "--rows is not used with --multi-floor")):
        with pytest.raises(SystemExit, match=says):
            ev.main(["--multi-floor", "--methods", "random"] + bad)
    with pytest.raises(SystemExit, match="--meshes and --up are --multi-floor options"):
        ev.main(["--meshes", str(folder), "--methods", "random"])


@pytest.mark.parametrize("kw, says", [(dict(camera_pitch_deg=95.0), "camera_pitch_deg is 95.0"),
                                      (dict(camera_pitch_deg=float("nan")), "camera_pitch_deg is nan"),
                                      (dict(camera_height=0.0), "camera_height is 0.0")])
def test_a_bad_camera_mount_is_refused(kw, says):
    with pytest.raises(ValueError, match=says):
        MultiFloorWorld(WORLD, **kw)


def test_kept_window_moves_to_an_agent_that_stood_still(buildings):
    """GoingToStair keeps the planning window and field for the same goal while the agent moves;
    one that stood still over a decision gets a window around it (the way round may lie outside
    the kept one), and every decision records the path length it was taken at."""
    state = RESET(jax.random.PRNGKey(0), jax.tree.map(lambda x: x[0], batch_of(buildings)))
    ws = state.world
    shifted = ws.window + jnp.array([40, -30], jnp.int32)         # the agent still in its middle half
    ws = replace(ws, window=shifted, goal=jnp.floor(ws.pose[:2]) + jnp.array([30.0, -20.0]),
                 path_length=jnp.float32(3.0))
    topo = replace(state.topo, state=jnp.int32(T.GOING_TO_STAIR), target=jnp.int32(0),
                   centre=state.topo.centre.at[0].set(ws.goal))          # heading for stair 0's c_k
    aim, decide = jax.jit(MFW._aim), jax.jit(MFW.decide)
    kept = aim(ws, topo, ws.goal, True)
    assert np.array_equal(kept.window, shifted) and np.array_equal(kept.field, ws.field)
    moved_to = aim(ws, topo, ws.goal, False)
    assert np.array_equal(moved_to.window, MFW.world.local_top_left(ws.pose))
    assert not np.array_equal(moved_to.window, shifted)
    explorer = aim(ws, replace(topo, state=jnp.int32(T.EXPLORING_FLOOR)), ws.goal, True)
    assert np.array_equal(explorer.window, MFW.world.local_top_left(ws.pose))   # never kept there
    s = replace(state, world=ws, topo=topo, aim_path=jnp.float32(2.9))            # moved 0.1 m
    action = T.local_action(ws.goal, ws.pose, WORLD.L)
    after = decide(s, action)
    assert float(after.aim_path) == 3.0
    assert np.array_equal(after.world.window, MFW.world.local_top_left(ws.pose))
    after = decide(replace(s, aim_path=jnp.float32(0.0)), action)            # moved 3 m
    assert np.array_equal(after.world.window, shifted)


def test_cli_multi_floor_runs_a_learned_policy_at_its_training_M(tmp_path):
    """The shipped LITE-2D was trained at M=480: --multi-floor builds the small buildings on an
    M=480 grid (for every method: there is one world), so its global channels have the cells per
    pixel it learned on (and the start floor is explored)."""
    res = ev.main(["--multi-floor", "--buildings", "1", "--floors-per-building", "2", "--split", "val",
                   "--methods", "", "--checkpoint", str(ev.SHIPPED / "lite2d"),
                   "--frames-per-floor", "50", "--video", "0", "--out", str(tmp_path / "run")])
    assert res["world"]["M"] == 480 and res["topology"]["M"] == 480 and res["world"]["L"] == 240
    assert [r["method"] for r in res["rows"]] == ["LITE-2D"]
    assert all(0.0 < max(b["coverage"]) <= 1.0 for m in res["buildings"].values() for b in m)


def test_explorer_sees_stairs_as_obstacles_and_picks_no_goal_on_one(buildings):
    """In ExploringFloor the 2D explorer's observation is the planner's map: every stair cell seen
    is an obstacle there, so Nearest Frontier's goal never lies on a stair (it once chose a
    stairwell's unseen far end, which the planner may not enter, and stood still)."""
    batch = batch_of(buildings)
    state = VRESET(jax.random.split(jax.random.PRNGKey(1), 2), batch)

    @jax.jit
    def choose(k, s):
        obs = jax.vmap(MFW.observe)(s)
        return NF(k, obs), obs

    checked = 0
    for i in range(16):                    # stairs seen from decision 9 (13 checks by 16)
        goals, obs = choose(jax.random.PRNGKey(i), state)
        for j in range(2):
            t = jax.tree.map(lambda x: x[j], state.topo)
            stairs = np.asarray(t.stair_map[max(int(t.floor), 0)])
            if int(t.state) != T.EXPLORING_FLOOR or not stairs.any():
                continue
            ws = jax.tree.map(lambda x: x[j], state.world)
            local = np.asarray(frontier.crop(jnp.asarray(stairs), MFW.world.local_top_left(ws.pose),
                                             WORLD.L, False))   # the stair cells in the local window
            assert np.all(np.asarray(obs.maps[j, 0])[local] == 1)          # the local obstacle channel
            g = np.asarray(MFW.world.goal_from_action(ws, goals[j])).astype(int)
            assert not stairs[min(max(g[0], 0), WORLD.M - 1), min(max(g[1], 0), WORLD.M - 1)]
            checked += 1
        state = VSTEP(jax.random.split(jax.random.PRNGKey(100 + i), 2), state, goals, batch)
    assert checked >= 8


def test_planner_keeps_what_the_frames_on_a_stair_saw(buildings):
    """Off the floor (on a stair) the topology's floor map stands still, and the planner's map
    keeps the obstacles the frames there saw while the floor stays: one turned out of view once
    opened a way that the next look closed, and an agent on a landing turned to and fro."""
    s = RESET(jax.random.PRNGKey(0), jax.tree.map(lambda x: x[0], batch_of(buildings)))
    s = replace(s, pose=s.pose.at[2].set(s.pose[2] + 1.0))          # 1 m up a stair, floor 0
    perceive = jax.jit(MFW.perceive)
    M, cell = WORLD.M, (7, 9)
    assert not np.asarray(s.world.belief)[cell] & OBSTACLE
    seen = jnp.zeros((M, M), jnp.uint8).at[cell].set(OBSTACLE | EXPLORED)
    none, no_stairs = jnp.zeros((M, M), jnp.uint8), jnp.zeros((M, M), bool)
    later = perceive(perceive(s, seen, no_stairs), none, no_stairs)
    assert int(later.topo.floor) == int(s.topo.floor) == 0
    assert np.asarray(later.world.belief)[cell] & OBSTACLE                 # kept for the planner
    assert not np.asarray(later.topo.belief[0])[cell] & OBSTACLE           # not in the floor's map
