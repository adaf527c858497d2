"""Buildings (envs/building.py), their meshes and import (envs/mesh_import.py), the mjx depth
camera (envs/depth.py) and semantic mapping (envs/semantic_map.py)."""
import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
import trimesh
from scipy import ndimage

from envs import depth, planner
from envs.building import (LABEL_STAIR, STAIR, building_boxes, building_mesh, export_building,
                           generate_building, height_at, make_building, mjx_scene, stack_buildings,
                           stair_ends, stair_mask, step_pose, world_to_cell)
from envs.floor import (BLOCKED, EXPLORABLE, NAVIGABLE, OCCUPIED, OUTSIDE, FloorError,
                        navigable_and_explorable)
from envs.mesh_import import load_building_mesh
from envs.world import World, WorldConfig
from lite_jax.multifloor import building_key

SEEDS = range(8)
HM3D = range(6, 14)   # hm3d test-split buildings: some with two stairs on a pair, some start above
RADIUS_CELLS = 0.18 / 0.05


@pytest.fixture(scope="module")
def buildings():
    return [generate_building(s) for s in SEEDS]


@pytest.fixture(scope="module")
def hm3d_buildings():
    return [generate_building(building_key("test", i, "hm3d"), preset="hm3d") for i in HM3D]


def cell_centre(b, rc):
    return np.asarray(b.origin) + (np.asarray(rc)[::-1] + 0.5) * float(b.resolution)


def test_generation_is_deterministic(buildings):
    again = generate_building(SEEDS[1])
    for x, y in zip(jax.tree.leaves(buildings[1]), jax.tree.leaves(again)):
        np.testing.assert_array_equal(x, y)


def test_a_larger_grid_centres_the_same_building(buildings):
    # building i of a split is one building on every grid M >= the preset's: the larger grid
    # adds OUTSIDE (and no stair height) around the preset's plans and moves the origin, so
    # stairs, starts and every cell keep their world coordinates
    big = generate_building(SEEDS[1], M=300)
    b = buildings[1]
    F, M = b.cells.shape[:2]
    a = (300 - M) // 2
    inner = (slice(None), slice(a, a + M), slice(a, a + M))
    assert big.cells.shape == (F, 300, 300)
    np.testing.assert_array_equal(big.cells[inner], b.cells)
    ring = np.ones((300, 300), bool)
    ring[a:a + M, a:a + M] = False
    assert np.all(big.cells[:, ring] == OUTSIDE) and np.all(np.isnan(big.stair_height[:, ring].astype(np.float32)))
    np.testing.assert_array_equal(big.stair_height[inner], b.stair_height)
    np.testing.assert_array_equal(big.starts, b.starts + a)
    np.testing.assert_allclose(big.origin, np.asarray(b.origin) - a * float(b.resolution), atol=1e-6)
    for k in ("start_floor", "floor_z", "stair_centre", "stair_axis", "stair_on", "stair_z"):
        np.testing.assert_array_equal(getattr(big, k), getattr(b, k))


def test_floors_are_valid_and_reach_their_stairs(buildings):
    for b in buildings:
        F = int(b.n_floors)
        assert 2 <= F <= 4 and b.cells.shape[0] == F and 0 <= b.start_floor < F
        np.testing.assert_allclose(b.floor_z, 3.0 * np.arange(F))
        for f in range(F):
            c = b.cells[f]
            free = (c & BLOCKED) == 0
            nav, exp = navigable_and_explorable(free, b.starts[f], RADIUS_CELLS)
            np.testing.assert_array_equal((c & NAVIGABLE) > 0, nav)
            np.testing.assert_array_equal((c & EXPLORABLE) > 0, exp)
            assert ndimage.label(nav, structure=np.ones((3, 3)))[1] == 1
            assert not np.any((c & STAIR) & (c & BLOCKED))
        entrance, exit_ = stair_ends(b)
        for s in range(len(b.stair_on)):
            lo, hi = b.stair_floors[s]
            assert hi == lo + 1
            on = stair_mask(b, s)
            for f in (lo, hi):                           # the stair is NAVIGABLE on both floors
                assert np.all(b.cells[f][on] & STAIR)
                assert np.mean((b.cells[f][on] & NAVIGABLE) > 0) > 0.5
            ax = b.stair_axis[s]
            before = world_to_cell(b, entrance[s] - 0.3 * ax)   # the landings are reachable
            after = world_to_cell(b, exit_[s] + 0.3 * ax)
            assert b.cells[lo][tuple(before)] & NAVIGABLE and b.cells[hi][tuple(after)] & NAVIGABLE
            # the ring is open at the entrance on the lower floor only, at the exit on the upper only
            ring_in, ring_out = (world_to_cell(b, p) for p in (entrance[s] - 0.07 * ax, exit_[s] + 0.07 * ax))
            assert b.cells[lo][tuple(ring_in)] & NAVIGABLE and b.cells[hi][tuple(ring_in)] & OCCUPIED
            assert b.cells[hi][tuple(ring_out)] & NAVIGABLE and b.cells[lo][tuple(ring_out)] & OCCUPIED
            # the stair joins the floors' heights
            for pt, z in ((entrance[s], b.floor_z[lo]), (exit_[s], b.floor_z[hi])):
                assert float(height_at(b, lo, *pt)) == pytest.approx(z, abs=1e-4)


def two_stairs(b):
    return np.unique(b.stair_floors, axis=0).shape[0] < len(b.stair_on)


def test_variety(buildings, hm3d_buildings):
    # small flats rarely have room for two stairs between one pair of floors; hm3d floors do
    for bs in (buildings, hm3d_buildings):
        down = [b.start_floor > 0 for b in bs]
        assert any(down) and not all(down)
    assert any(two_stairs(b) for b in hm3d_buildings)
    assert len({int(b.n_floors) for b in buildings + hm3d_buildings}) == 3
    assert int(generate_building(0, n_floors=2).n_floors) == 2


def planner_components(obstacle, shift, agent=None):
    """(labels, cell -> planner cell): the 4-connected components of the local planner's free
    cells over a whole floor map (its own pooling and dilation, envs.world / envs.planner), its
    cells aligned as in a planning window whose top-left cell is ``shift`` mod plan_stride; with
    the agent at cell ``agent``, its planner cell and their 8 neighbours free, as the planner has
    them."""
    world = World(WorldConfig())
    k = world.config.plan_stride
    window = np.pad(obstacle, [(d, -(obstacle.shape[0] + d) % k) for d in shift], constant_values=True)
    blocked = np.array(planner.coarse_blocked(jnp.asarray(window), k, world.plan_offsets))
    q = lambda rc: tuple((np.asarray(rc) + shift) // k)
    if agent is not None:
        r, c = q(agent)
        blocked[max(r - 1, 0):r + 2, max(c - 1, 0):c + 2] = False
    return ndimage.label(~blocked)[0], q


@pytest.mark.parametrize("preset", ["small", "hm3d"])
def test_every_stair_end_is_reachable_by_the_planner(preset, buildings, hm3d_buildings):
    """The local planner (0.1 m cells, obstacles grown by the agent's radius, moving between
    4-neighbours) reaches every stair end of the building from the start, on every alignment of
    its window. On each floor, heading for a stair (its cells free, the other stairs' obstacles,
    as lite_jax.multifloor plans), a point 0.25 m onto its open end and one 0.6 m out on its landing
    are in one component with the landings of the floor's other stairs (the ways in from other
    floors) and, on the start floor, with the start."""
    bs = buildings if preset == "small" else hm3d_buildings
    assert any(b.start_floor > 0 for b in bs)                # stairs down from the start
    assert preset == "small" or any(map(two_stairs, bs))      # two stairs between a pair of floors
    for b in bs:
        entrance, exit_ = stair_ends(b)
        ends = {f: [] for f in range(int(b.n_floors))}       # floor -> (stair, on it, its landing)
        for s in range(len(b.stair_on)):
            ax, (lo, hi) = b.stair_axis[s], b.stair_floors[s]
            at = lambda p, d: world_to_cell(b, p + d * ax)
            ends[lo].append((s, at(entrance[s], 0.25), at(entrance[s], -0.6)))
            ends[hi].append((s, at(exit_[s], -0.25), at(exit_[s], 0.6)))
        for f, here in ends.items():
            cells = b.cells[f]
            stairs = (cells & STAIR) > 0
            for shift in np.ndindex(2, 2):
                for s, on, landing in here:
                    obstacle = ((cells & BLOCKED) > 0) | (stairs & ~stair_mask(b, s))
                    labels, q = planner_components(obstacle, shift)
                    others = [l for t, _, l in here if t != s]   # landings of the ways in
                    way = {labels[q(p)] for p in [on, landing] + others}
                    assert len(way) == 1 and 0 not in way, (preset, f, s, shift, way)
                    if f == b.start_floor:
                        labels, q = planner_components(obstacle, shift, agent=b.starts[f])
                        assert labels[q(b.starts[f])] == labels[q(landing)], (preset, f, s, shift)
        reached = {int(b.start_floor)}                        # and the stairs join every floor
        for _ in range(int(b.n_floors)):
            reached |= {int(x) for fl in b.stair_floors if reached & set(fl.tolist()) for x in fl}
        assert reached == set(range(int(b.n_floors)))


def test_z_follows_the_stair(buildings):
    b = buildings[0]
    entrance, exit_ = stair_ends(b)
    s = 0
    lo, hi = b.stair_floors[s]
    ax = b.stair_axis[s]
    step = jax.jit(step_pose)
    floor, zs, floors = jnp.int32(lo), [], []
    for t in np.linspace(-0.4, b.stair_length[s] + 0.4, 25):
        x, y = entrance[s] + t * ax
        pose, floor = step(b, floor, jnp.float32(x), jnp.float32(y), jnp.float32(0.0))
        zs.append(float(pose[2]))
        floors.append(int(floor))
    assert zs[0] == b.floor_z[lo] and zs[-1] == b.floor_z[hi]
    assert np.all(np.diff(zs) >= 0) and np.all(np.diff(floors) >= 0)
    assert floors[0] == lo and floors[-1] == hi
    mid = np.searchsorted(np.linspace(-0.4, b.stair_length[s] + 0.4, 25), b.stair_length[s] / 2)
    assert floors[mid - 1] == lo and floors[mid + 1] == hi
    # batched over buildings (padded)
    batch = stack_buildings(buildings[:3])
    z = jax.vmap(height_at, (0, None, 0, 0))(batch, 0, jnp.asarray(batch.stair_centre[:, 0, 0]),
                                             jnp.asarray(batch.stair_centre[:, 0, 1]))
    np.testing.assert_allclose(z, 1.5, atol=1e-4)


@pytest.mark.parametrize("ext,up", [("glb", "auto"), ("obj", "z")])
def test_mesh_round_trip(buildings, tmp_path, ext, up):
    b = buildings[3]                                     # four floors, three stairs
    path = export_building(b, tmp_path / f"building.{ext}")
    got = load_building_mesh(path, up=up, origin=b.origin, M=b.cells.shape[-1])
    np.testing.assert_allclose(got.floor_z, b.floor_z, atol=0.01)
    for f in range(int(b.n_floors)):
        sr, sc = np.nonzero(got.cells[f] & STAIR)    # each start is navigable and >= 1 m from the stairs
        r, c = got.starts[f]
        assert got.cells[f, r, c] & NAVIGABLE and np.hypot(sr - r, sc - c).min() * 0.05 >= 1.0 - 1e-6
        src, imp = (b.cells[f] & OCCUPIED) > 0, (got.cells[f] & OCCUPIED) > 0
        assert (src & imp).sum() / (src | imp).sum() > 0.9
        src, imp = (b.cells[f] & OUTSIDE) > 0, (got.cells[f] & OUTSIDE) > 0
        assert (src & imp).sum() / (src | imp).sum() > 0.9
    assert len(got.stair_on) == len(b.stair_on)
    for s in range(len(b.stair_on)):
        k = np.argmin(np.linalg.norm(got.stair_centre - b.stair_centre[s], axis=1))
        np.testing.assert_allclose(got.stair_centre[k], b.stair_centre[s], atol=0.06)
        np.testing.assert_allclose(got.stair_axis[k], b.stair_axis[s], atol=1e-3)
        np.testing.assert_array_equal(got.stair_floors[k], b.stair_floors[s])
        assert got.stair_length[k] == pytest.approx(b.stair_length[s], abs=0.06)


def assert_same_floors_and_stairs(got, b):
    """An imported building has the source's floor heights (2 cm) and each of its stairs: centre
    (6 cm), floors, steps and length (10 cm)."""
    np.testing.assert_allclose(got.floor_z, b.floor_z, atol=0.02)
    assert len(got.stair_on) == len(b.stair_on)
    for s in range(len(b.stair_on)):
        k = np.argmin(np.linalg.norm(got.stair_centre - b.stair_centre[s], axis=1))
        np.testing.assert_allclose(got.stair_centre[k], b.stair_centre[s], atol=0.06)
        np.testing.assert_array_equal(got.stair_floors[k], b.stair_floors[s])
        assert got.stair_steps[k] == b.stair_steps[s]
        assert got.stair_length[k] == pytest.approx(b.stair_length[s], abs=0.1)


def scan_like(b, rng, noise=0.01, edge=0.25, stair_edge=0.1):
    """A building's mesh as a scan sees it: one surface of small triangles (``edge`` m, stairs
    ``stair_edge`` m), every vertex jittered by ``noise`` m, and a bookshelf of eight shelves
    (0.15-2.8 m: upward faces stacked over one spot) on floor 0, where it is most open."""
    scene = building_mesh(b)
    parts = []
    for name, g in scene.geometry.items():
        v, f = trimesh.remesh.subdivide_to_size(g.vertices, g.faces, stair_edge if name == "stairs" else edge)
        parts.append(trimesh.Trimesh(v, f))
    room = ndimage.distance_transform_edt((b.cells[0] & NAVIGABLE) > 0)
    r, c = np.unravel_index(np.argmax(room), room.shape)
    shelf = np.asarray(b.origin) + (np.array([c, r]) + 0.5) * float(b.resolution)
    for h in np.linspace(0.15, 2.8, 8):
        parts.append(trimesh.creation.box((1.0, 0.35, 0.02), trimesh.transformations.translation_matrix(
            (shelf[0], shelf[1], float(b.floor_z[0]) + h))))
    mesh = trimesh.util.concatenate(parts)
    mesh.merge_vertices()                                  # one surface: shared vertices move together
    mesh.vertices = mesh.vertices + rng.normal(0, noise, mesh.vertices.shape)
    return mesh, shelf


def test_mesh_import_of_a_scan_like_mesh(buildings, tmp_path):
    """Noise (1 cm), small triangles and furniture do not move floors or stairs: every stair is
    found with its steps (tread parts the noise splits are joined, riser slivers are no treads,
    faces tilted by the noise still count as floor), walls stay within a cell, and a bookshelf,
    whose shelves climb the storey over one spot, is no stair (left out, with a warning)."""
    b = buildings[3]                                     # four floors, three stairs
    mesh, shelf = scan_like(b, np.random.default_rng(0))
    mesh.export(tmp_path / "scan.ply")
    with pytest.warns(UserWarning, match="scan.ply: upward faces at .* climb from floor 0 to floor 1 "
                                         "in 8 treads .* not along one axis"):
        got = load_building_mesh(tmp_path / "scan.ply", up="z", origin=b.origin, M=b.cells.shape[-1])
    assert_same_floors_and_stairs(got, b)
    r, c = world_to_cell(b, shelf)
    assert got.cells[0, r, c] & OCCUPIED and not got.cells[0, r, c] & STAIR
    rows, cols = np.indices(b.cells.shape[1:])
    near_shelf = (np.abs(rows - r) <= 8) & (np.abs(cols - c) <= 14)
    for f in range(int(b.n_floors)):
        src, imp = (b.cells[f] & OCCUPIED) > 0, (got.cells[f] & OCCUPIED) > 0
        one = np.ones((3, 3), bool)
        far = imp & ~ndimage.binary_dilation(src, one) & ~(near_shelf & (f == 0))   # beyond a cell of a wall
        assert far.sum() <= 0.002 * src.sum()
        assert not (src & ~ndimage.binary_dilation(imp, one)).any()
        es, ei = (b.cells[f] & EXPLORABLE) > 0, (got.cells[f] & EXPLORABLE) > 0
        assert (es & ei).sum() / (es | ei).sum() > 0.85


def surface_scan(b, rng, noise=0.01):
    """What a scanner sees of a building: only the surfaces that face its free space, one sided
    (no wall, slab or step has a back): per free cell a floor quad (none over a stairwell) and a
    ceiling quad, a wall quad on each edge to an OCCUPIED cell (facing the free cell), each
    step's tread and riser; shared vertices jittered by ``noise`` m."""
    res, o, F = float(b.resolution), np.asarray(b.origin, float), int(b.n_floors)
    z = np.asarray(b.floor_z, float)
    storey = np.append(np.diff(z[:F]), 3.0)
    V, Q = [], []                                        # vertices, quads (counter-clockwise seen from the front)

    def quad(corners):
        Q.append(np.arange(4) + len(V) * 4)
        V.append(corners)

    for f in range(F):
        cells = np.asarray(b.cells[f])
        free = (cells & (OCCUPIED | OUTSIDE)) == 0
        hole = np.zeros_like(free)                       # the stairwell: the stairs up to this floor
        for st in range(len(b.stair_on)):
            if b.stair_floors[st, 1] == f:
                hole |= stair_mask(b, st)
        top = z[f] + storey[f] - 0.1
        for r, c in np.argwhere(free):
            x0, y0 = o + np.array([c, r]) * res
            x1, y1 = x0 + res, y0 + res
            if not hole[r, c] and not cells[r, c] & STAIR:
                quad([(x0, y0, z[f]), (x1, y0, z[f]), (x1, y1, z[f]), (x0, y1, z[f])])
            quad([(x0, y0, top), (x0, y1, top), (x1, y1, top), (x1, y0, top)])
            for dr, dc, a, bb in ((0, -1, (x0, y1), (x0, y0)), (0, 1, (x1, y0), (x1, y1)),
                                  (-1, 0, (x0, y0), (x1, y0)), (1, 0, (x1, y1), (x0, y1))):
                rr, cc = r + dr, c + dc
                if 0 <= rr < cells.shape[0] and 0 <= cc < cells.shape[1] and cells[rr, cc] & OCCUPIED:
                    quad([(*bb, z[f]), (*a, z[f]), (*a, top), (*bb, top)])
    centre, half, yaw, group = building_boxes(b)
    for i in np.nonzero(group == 2)[0]:                 # steps: the tread, and the riser facing down the run
        box = trimesh.creation.box(2 * half[i])
        T = trimesh.transformations.rotation_matrix(yaw[i], [0, 0, 1])
        T[:3, 3] = centre[i]
        box.apply_transform(T)
        n = box.face_normals
        axis = np.array([np.cos(yaw[i]), np.sin(yaw[i]), 0.0])
        keep = (n[:, 2] > 0.9) | (n @ axis < -0.9)
        V.append(box.vertices[box.faces[keep]].reshape(-1, 3))
        Q.append(None)
    tris = []
    for v, q in zip(V, Q):
        v = np.asarray(v, float)
        tris.append(v[[0, 1, 2, 0, 2, 3]].reshape(2, 3, 3) if q is not None else v.reshape(-1, 3, 3))
    tris = np.concatenate(tris)
    mesh = trimesh.Trimesh(tris.reshape(-1, 3), np.arange(tris.shape[0] * 3).reshape(-1, 3))
    mesh.merge_vertices()
    mesh.vertices = mesh.vertices + rng.normal(0, noise, mesh.vertices.shape)
    return mesh


def test_mesh_import_of_a_one_sided_scan(buildings, tmp_path):
    """A scan has no backs: one-sided floors, ceilings, walls and steps, 1 cm of noise, the up
    axis found (ceilings face down, floors up). Floors and stairs are found as in the solid mesh,
    and the explorable area is the source's but for the noise's cell at walls (a wall's inside,
    which no scan sees, is no floor the agent reaches)."""
    b = buildings[3]
    surface_scan(b, np.random.default_rng(1)).export(tmp_path / "scan.ply")
    got = load_building_mesh(tmp_path / "scan.ply", origin=b.origin, M=b.cells.shape[-1])
    assert_same_floors_and_stairs(got, b)
    one = np.ones((3, 3), bool)
    for f in range(int(b.n_floors)):
        es, ei = (b.cells[f] & EXPLORABLE) > 0, (got.cells[f] & EXPLORABLE) > 0
        assert (es & ei).sum() / (es | ei).sum() > 0.9
        # explorable beyond a cell of the source's: only where a stair's rectangle, grown by the
        # noise, opens a wall's inside (a few cells)
        assert (ei & ~ndimage.binary_dilation(es, one)).sum() <= 0.001 * es.sum()


def test_mesh_floor_no_stair_reaches_is_named(buildings, tmp_path):
    """A building whose top stair is not in the mesh (an elevator, a turning stair left out):
    the import says which floor no stair joins to floor 0."""
    b = buildings[3]                                     # four floors, stairs 0-1, 1-2, 2-3
    last = int(np.argmax(b.stair_floors[:, 1]))
    on = b.stair_on.copy()
    on[last] = False
    export_building(dataclasses.replace(b, stair_on=on), tmp_path / "b.obj")
    with pytest.warns(UserWarning, match=r"b.obj: no stair found joins floor\(s\) \[3\] \(at \[9.0\] m\)"):
        got = load_building_mesh(tmp_path / "b.obj", up="z", origin=b.origin, M=b.cells.shape[-1])
    assert len(got.stair_on) == 2 and len(got.floor_z) == 4


def open_stair_mesh():
    """Two 10 m floors 3 m apart joined by a straight stair in open space, with no railing: 12
    steps (x 2 -> 6 m, y 4 -> 5 m) under a hole in the upper slab, which surrounds it."""
    box = lambda ext, c: trimesh.creation.box(ext, trimesh.transformations.translation_matrix(c))
    parts = [box((10, 10, 0.2), (5, 5, -0.1)), box((10, 4, 0.2), (5, 2, 2.9)), box((10, 5, 0.2), (5, 7.5, 2.9)),
             box((2, 1, 0.2), (1, 4.5, 2.9)), box((4, 1, 0.2), (8, 4.5, 2.9))]
    parts += [box((1 / 3, 1.0, 0.25 * (i + 1)), (2 + (i + 0.5) / 3, 4.5, 0.125 * (i + 1))) for i in range(12)]
    for z in (1.4, 4.4):
        parts += [box((10, 0.1, 2.8), (5, 0.05, z)), box((10, 0.1, 2.8), (5, 9.95, z)),
                  box((0.1, 10, 2.8), (0.05, 5, z)), box((0.1, 10, 2.8), (9.95, 5, z))]
    return trimesh.util.concatenate(parts)


def test_mesh_stair_is_entered_only_at_its_floors_end(tmp_path):
    """An imported stair with nothing beside it is walled on both floors but at the end at that
    floor's height: from the lower floor only its foot, from the upper floor only its top (a step
    onto its side, or down onto its foot from the slab above, would change floors mid-air)."""
    open_stair_mesh().export(tmp_path / "open.ply")
    b = load_building_mesh(tmp_path / "open.ply", up="z")
    assert len(b.stair_on) == 1 and list(b.stair_floors[0]) == [0, 1]
    cell = lambda x, y: tuple(world_to_cell(b, np.array([x, y])))
    blocked = lambda f, x, y: bool(b.cells[f][cell(x, y)] & BLOCKED)
    for f in (0, 1):
        assert blocked(f, 4.0, 5.08) and blocked(f, 4.0, 3.92)            # its sides
        assert b.cells[f][cell(4.0, 4.5)] & NAVIGABLE                       # its middle is reached
    assert not blocked(0, 1.9, 4.5) and blocked(0, 6.08, 4.5)              # lower floor: foot open, top closed
    assert blocked(1, 1.92, 4.5) and not blocked(1, 6.1, 4.5)              # upper floor: foot closed, top open
    assert b.cells[0][cell(1.5, 4.5)] & NAVIGABLE and b.cells[1][cell(6.5, 4.5)] & NAVIGABLE


def turning_stair_mesh(kind):
    """Two 10 m floors 3 m apart joined by a turning stair in open space (18 risers of 1/6 m, treads
    0.28 m, flights 1 m wide, no railing) under a hole in the upper slab: an "L" (8 treads along
    +x from x = 2 at y 3-4, a 1 m square landing at 1.5 m, 8 treads along +y) or a "U" (the second
    flight back along -x at y 4-5, touching the first with no wall between; landing 1.2 m deep)."""
    box = lambda lo, hi: trimesh.creation.box(np.subtract(hi, lo), trimesh.transformations.translation_matrix(
        np.add(lo, hi) / 2))
    r, d = 3.0 / 18, 0.28
    a = [box((2 + k * d, 3, 0), (2 + (k + 1) * d, 4, (k + 1) * r)) for k in range(8)]
    x1 = 2 + 8 * d
    if kind == "L":
        hole = (2, x1 + 1, 3, 4 + 8 * d)
        parts = a + [box((x1, 3, 0), (x1 + 1, 4, 9 * r))]
        parts += [box((x1, 4 + k * d, 0), (x1 + 1, 4 + (k + 1) * d, (k + 10) * r)) for k in range(8)]
    else:
        hole = (2, x1 + 1.2, 3, 5)
        parts = a + [box((x1, 3, 0), (x1 + 1.2, 5, 9 * r))]
        parts += [box((x1 - (k + 1) * d, 4, 0), (x1 - k * d, 5, (k + 10) * r)) for k in range(8)]
    x0, x1_, y0, y1 = hole
    parts += [box((0, 0, -0.2), (10, 10, 0)), box((0, 0, 2.8), (10, y0, 3)), box((0, y1, 2.8), (10, 10, 3)),
              box((0, y0, 2.8), (x0, y1, 3)), box((x1_, y0, 2.8), (10, y1, 3))]
    for z in (0, 3):
        parts += [box((0, 0, z), (10, 0.1, z + 2.8)), box((0, 9.9, z), (10, 10, z + 2.8)),
                  box((0, 0, z), (0.1, 10, z + 2.8)), box((9.9, 0, z), (10, 10, z + 2.8))]
    return trimesh.util.concatenate(parts)


def stacked_stair_mesh(n=3):
    """``n`` floors 3 m apart joined by U stairs stacked in one stairwell (each as
    ``turning_stair_mesh("U")``, 3 m above the one below; the slabs have a hole over the well)."""
    box = lambda lo, hi: trimesh.creation.box(np.subtract(hi, lo), trimesh.transformations.translation_matrix(
        np.add(lo, hi) / 2))
    r, d = 3.0 / 18, 0.28
    x1 = 2 + 8 * d
    parts = [box((0, 0, -0.2), (10, 10, 0))]
    for z in 3.0 * np.arange(n - 1):
        parts += [box((2 + k * d, 3, z), (2 + (k + 1) * d, 4, z + (k + 1) * r)) for k in range(8)]
        parts += [box((x1, 3, z), (x1 + 1.2, 5, z + 9 * r))]
        parts += [box((x1 - (k + 1) * d, 4, z), (x1 - k * d, 5, z + (k + 10) * r)) for k in range(8)]
    for z in 3.0 * np.arange(1, n):
        parts += [box((0, 0, z - 0.2), (10, 3, z)), box((0, 5, z - 0.2), (10, 10, z)),
                  box((0, 3, z - 0.2), (2, 5, z)), box((x1 + 1.2, 3, z - 0.2), (10, 5, z))]
    for z in 3.0 * np.arange(n):
        parts += [box((0, 0, z), (10, 0.1, z + 2.8)), box((0, 9.9, z), (10, 10, z + 2.8)),
                  box((0, 0, z), (0.1, 10, z + 2.8)), box((9.9, 0, z), (10, 10, z + 2.8))]
    return trimesh.util.concatenate(parts)


def walk(b, points, floor=0, n=400):
    """(z, floor) at ``n`` points along the polyline ``points`` (x, y), stepping the pose."""
    pts = np.asarray(points, float)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s = np.linspace(0, seg.sum(), n)
    xy = np.stack([np.interp(s, np.concatenate([[0], np.cumsum(seg)]), pts[:, k]) for k in (0, 1)], 1)
    step, floor, out = jax.jit(step_pose), jnp.int32(floor), []
    z = b.floor_z[floor]
    for x, y in xy:
        pose, floor = step(b, floor, jnp.float32(x), jnp.float32(y), jnp.float32(0.0), jnp.float32(z))
        z = pose[2]
        out.append((float(pose[2]), int(floor)))
    return np.array(out)


@pytest.mark.parametrize("kind", ["L", "U"])
def test_mesh_import_of_a_turning_stair(kind, tmp_path):
    """An L or U stair is imported as its flights and the landing between them (one stair, three
    pieces with their own heights): walking up it z rises from floor 0's height to floor 1's, the
    floor switches on the landing, and each floor's map opens it only at the end at its height;
    a U stair's flights have a wall between them (none in the mesh: they touch). Its mesh
    round-trips."""
    turning_stair_mesh(kind).export(tmp_path / "turn.ply")
    b = load_building_mesh(tmp_path / "turn.ply", up="z")
    assert len(b.stair_on) == 3 and np.all(b.stair_floors == [0, 1])
    np.testing.assert_allclose(b.stair_z, [[0, 8 / 6], [1.5, 1.5], [1.5, 3.0]], atol=0.02)
    np.testing.assert_array_equal(b.stair_steps, [8, 1, 9])
    np.testing.assert_allclose(b.stair_axis[[0, 2]], [[1, 0], [0, 1]] if kind == "L" else [[1, 0], [-1, 0]], atol=0.01)
    x1 = 2 + 8 * 0.28
    path = [(1.5, 3.5), (x1 + 0.5, 3.5), (x1 + 0.5, 7.0)] if kind == "L" else \
        [(1.5, 3.45), (x1 + 0.6, 3.45), (x1 + 0.6, 4.55), (1.5, 4.55)]
    zf = walk(b, path)
    assert zf[0, 0] == pytest.approx(0.0) and zf[-1, 0] == pytest.approx(3.0, abs=1e-4)
    assert np.all(np.diff(zf[:, 0]) >= -1e-4) and np.all(np.diff(zf[:, 1]) >= 0)
    assert list(np.unique(zf[:, 1])) == [0, 1]
    switch = np.argmax(zf[:, 1] == 1)
    assert zf[switch, 0] == pytest.approx(1.5, abs=0.02)                  # on the landing
    cell = lambda x, y: tuple(world_to_cell(b, np.array([x, y])))
    blocked = lambda f, x, y: bool(b.cells[f][cell(x, y)] & BLOCKED)
    top = (x1 + 0.5, 6.6) if kind == "L" else (1.64, 4.55)   # past the top step (flush with floor 1)
    for f in (0, 1):
        assert blocked(f, 3.0, 2.92)                                        # the first flight's side
        assert b.cells[f][cell(x1 + 0.5, 3.5)] & NAVIGABLE                  # the landing is reached
    assert not blocked(0, 1.9, 3.5) and blocked(0, *top)                    # lower floor: foot open, top closed
    assert blocked(1, 1.92, 3.5) and not blocked(1, *top)                   # upper floor: foot closed, top open
    if kind == "U":
        for f in (0, 1):
            assert blocked(f, 3.0, 3.93) and blocked(f, 3.0, 4.07)          # the divider
            assert b.cells[f][cell(3.0, 3.45)] & NAVIGABLE and b.cells[f][cell(3.0, 4.55)] & NAVIGABLE
    got = load_building_mesh(export_building(b, tmp_path / "again.ply"), up="z", origin=b.origin,
                             M=b.cells.shape[-1])
    np.testing.assert_allclose(got.stair_z, b.stair_z, atol=0.02)
    np.testing.assert_allclose(got.stair_centre, b.stair_centre, atol=0.06)
    np.testing.assert_array_equal(got.stair_steps, b.stair_steps)


def test_stairs_stacked_in_one_stairwell(tmp_path):
    """Three floors joined by two U stairs stacked in plan: on floor 1 both ends there are open
    (the foot of the stair up beside the top of the stair arrived by), the agent walking up both
    stays on the flight it walks (z continuous from 0 to 6 m, floors 0, 1, 2; not dropped onto the
    flight below where they overlap), and floor 1's stair heights are those nearest its height
    (the stair up where it starts, the stair down where it arrives)."""
    stacked_stair_mesh().export(tmp_path / "stacked.ply")
    b = load_building_mesh(tmp_path / "stacked.ply", up="z")
    np.testing.assert_array_equal(b.stair_floors, [[0, 1]] * 3 + [[1, 2]] * 3)
    cell = lambda x, y: tuple(world_to_cell(b, np.array([x, y])))
    blocked = lambda f, x, y: bool(b.cells[f][cell(x, y)] & BLOCKED)
    assert not blocked(1, 1.92, 3.5) and not blocked(1, 1.64, 4.55)        # both ends open on floor 1
    assert not blocked(0, 1.92, 3.5) and blocked(0, 1.64, 4.55)            # floor 0: the foot only
    assert blocked(2, 1.92, 3.5) and not blocked(2, 1.64, 4.55)            # floor 2: the top only
    x1 = 2 + 8 * 0.28
    u = [(1.5, 3.45), (x1 + 0.6, 3.45), (x1 + 0.6, 4.55), (1.5, 4.55)]
    zf = walk(b, u + u, n=800)
    assert zf[0, 0] == pytest.approx(0.0) and zf[-1, 0] == pytest.approx(6.0, abs=1e-4)
    assert np.all(np.abs(np.diff(zf[:, 0])) < 0.2) and np.all(np.diff(zf[:, 1]) >= 0)
    assert list(np.unique(zf[:, 1])) == [0, 1, 2]
    h = lambda f, x, y: float(b.stair_height[f][cell(x, y)])
    assert 3.0 < h(1, 2.2, 3.5) < 3.3 and 2.5 < h(1, 2.2, 4.5) < 3.0


@pytest.mark.parametrize("kind", ["straight", "U"])
def test_stair_height_map_matches_height_at(kind, buildings, tmp_path):
    """The numpy stair_height map (the 2D sensor's stair heights) equals the JAX ramp
    (``height_at``) at the centres of the stair cells of every floor, to float16's precision."""
    if kind == "U":
        turning_stair_mesh("U").export(tmp_path / "u.ply")
        b = load_building_mesh(tmp_path / "u.ply", up="z")
    else:
        b = buildings[3]
    h = jax.jit(jax.vmap(height_at, (None, None, 0, 0)))
    rng = np.random.default_rng(0)
    for f in range(int(b.n_floors)):
        rr, cc = np.nonzero(np.isfinite(b.stair_height[f].astype(np.float32)))
        assert len(rr) > 100
        i = rng.choice(len(rr), 200)
        x, y = (np.asarray(b.origin)[k] + (v[i] + 0.5) * float(b.resolution) for k, v in ((0, cc), (1, rr)))
        got = h(b, f, jnp.asarray(x, jnp.float32), jnp.asarray(y, jnp.float32))
        np.testing.assert_allclose(b.stair_height[f, rr[i], cc[i]].astype(np.float32), got, atol=0.01)


def test_make_building_starts_central_and_clear_of_the_stairs():
    cells = np.full((1, 64, 64), OUTSIDE, np.uint8)
    cells[0, 8:56, 8:56] = 0                                   # a 2.4 m room, no stairs
    assert np.abs(make_building(cells, [0.0]).starts[0] - 31.5).max() <= 0.5
    cells[0, 26:38, 26:38] = STAIR                            # a stair in its middle
    b = make_building(cells, [0.0])
    r, c = b.starts[0]
    sr, sc = np.nonzero(cells[0] & STAIR)
    assert b.cells[0, r, c] & NAVIGABLE and np.hypot(sr - r, sc - c).min() * 0.05 >= 1.0


def test_mesh_upside_down_and_grid(buildings, tmp_path):
    b = buildings[3]
    path = export_building(b, tmp_path / "building.obj")
    grid = dict(origin=b.origin, M=b.cells.shape[-1])
    want = load_building_mesh(path, up="z", **grid)
    mesh = trimesh.load(path, force="mesh")
    mesh.apply_transform(trimesh.transformations.rotation_matrix(np.pi, [1, 0, 0]))   # upside down
    mesh.export(tmp_path / "flipped.obj")
    got = load_building_mesh(tmp_path / "flipped.obj", up="-z", **grid)
    np.testing.assert_allclose(got.floor_z, want.floor_z, atol=1e-3)
    assert np.mean(got.cells != want.cells) < 1e-3          # float noise of the turn at cell edges
    # no origin: the footprint is centred in a larger grid, and nothing is cut
    need = load_building_mesh(path, up="z")
    big = load_building_mesh(path, up="z", M=need.cells.shape[-1] + 80)
    for flag in (OCCUPIED, EXPLORABLE):
        assert ((big.cells & flag) > 0).sum() == pytest.approx(((need.cells & flag) > 0).sum(), rel=0.02)
    with pytest.raises(FloorError, match=f"building.obj: .*does not fit the grid of M=64 .*needs M >= "
                                         f"{need.cells.shape[-1]}"):
        load_building_mesh(path, up="z", M=64)
    with pytest.raises(FloorError, match="flipped.obj: up is 'down'; expected one of 'auto'"):
        load_building_mesh(tmp_path / "flipped.obj", up="down")


def test_mesh_import_errors(buildings, tmp_path):
    path = export_building(buildings[1], tmp_path / "b.glb")
    with pytest.raises(FloorError, match="b.glb: up='z' contradicts"):
        load_building_mesh(path, up="z")
    mesh = trimesh.load(path, force="mesh")
    for scale in (1000.0, 0.01):                         # millimetres (any building > 1 m); hectometres
        mesh.copy().apply_scale(scale).export(tmp_path / "scaled.ply")
        with pytest.raises(FloorError, match="scaled.ply: .*expected metres"):
            load_building_mesh(tmp_path / "scaled.ply")
    trimesh.creation.box((4, 4, 4)).export(tmp_path / "cube.obj")
    with pytest.raises(FloorError, match="cube.obj: up axis ambiguous"):
        load_building_mesh(tmp_path / "cube.obj")
    trimesh.creation.box((0.1, 6, 3)).export(tmp_path / "wall.obj")
    with pytest.raises(FloorError, match="wall.obj: no floor found"):
        load_building_mesh(tmp_path / "wall.obj", up="z")
    (tmp_path / "broken.glb").write_bytes(b"not a mesh")
    with pytest.raises(FloorError, match="broken.glb: cannot read"):
        load_building_mesh(tmp_path / "broken.glb")


def pose_at(b, f, xy, yaw):
    return jnp.array([xy[0], xy[1], b.floor_z[f], yaw], jnp.float32)


def test_depth_equals_native_ray_and_sees_the_stair(buildings):
    b = buildings[0]
    G = max(len(building_boxes(x)[3]) for x in buildings[:2]) + 5
    (m, scene), (_, scene2) = mjx_scene(b, G), mjx_scene(buildings[1], G)
    model = depth.scene_model(m)
    entrance, _ = stair_ends(b)
    lo = int(b.stair_floors[0, 0])
    ax = b.stair_axis[0]
    pose = pose_at(b, lo, entrance[0] - 0.5 * ax, np.arctan2(ax[1], ax[0]))
    cam = jax.jit(lambda s, p: depth.depth_camera(model, s, p, height=12, width=16))
    d, lab = cam(scene, pose)
    assert np.all(lab[6:, 6:10] == LABEL_STAIR)         # the lower half ahead: the stair

    data = mujoco.MjData(m)
    mujoco.mj_kinematics(m, data)
    pos, rot = depth.camera_frame(pose)
    rays = np.asarray(depth.pixel_rays(12, 16, depth.HFOV_DEG).reshape(-1, 3) @ rot.T, np.float64)
    geom = np.zeros(1, np.int32)
    for i in range(0, rays.shape[0], 7):
        dist = mujoco.mj_ray(m, data, np.asarray(pos, np.float64), rays[i], None, 1, -1, geom)
        want = dist if 0 <= dist <= depth.RANGE_M else np.inf
        assert float(d.reshape(-1)[i]) == pytest.approx(want, rel=1e-4)
        if np.isfinite(want):
            assert lab.reshape(-1)[i] == scene.geom_label[geom[0]]
    # a batch of two buildings: one vmapped call equals the single ones
    both = jax.tree.map(lambda *x: jnp.stack(x), scene, scene2)
    poses = jnp.stack([pose, pose_at(buildings[1], 0, cell_centre(buildings[1], buildings[1].starts[0]), 1.0)])
    db, lb = jax.jit(jax.vmap(lambda s, p: depth.depth_camera(model, s, p, height=12, width=16)))(both, poses)
    for k, (s, p) in enumerate(((scene, pose), (scene2, poses[1]))):
        one = cam(s, p)
        np.testing.assert_allclose(db[k], one[0], rtol=1e-6)
        np.testing.assert_array_equal(lb[k], one[1])


