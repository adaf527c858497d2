"""Real building meshes (GLB / OBJ / PLY, e.g. a scanned building) -> Building.

  1. Up axis: the axis whose perpendicular faces gather in the fewest levels (floors, slabs and
     ceilings lie at a few heights; walls at many positions): the share of their area in the
     LEVELS fullest 0.1 m bins. ``up="auto"`` takes the best axis and fails when the runner-up
     is within AMBIGUOUS; a given ``up`` fails when another axis is clearly better. The mesh is
     then turned to z up (y up: (x, y, z) -> (x, -z, y)). The sign cannot be read off the
     geometry (a slab's two faces point both ways), so "auto" takes +; an upside-down mesh needs
     ``up="-z"`` (or "-x", "-y": the + turn, then half a turn about x).
  2. Floor heights: the histogram of upward-facing (walkable: within 25 deg of up, as a scan's
     noise tilts small faces) face area over height; a level's mask (the faces within 60 deg of
     up at its height), closed by the agent's disk (gaps it spans are floor), is a floor if the
     agent's disk fits on ``min_floor_area`` m^2 of it (wall and furniture tops do not) and on at
     least a quarter of the best floor's area; levels closer than ``min_storey`` merge.
  3. Occupancy per floor: sections at ``slice_heights`` above the floor (the agent's height band),
     each rasterised at the cell centres by the winding number of its oriented segments (so
     boxes touching face to face are one solid), plus the cells just behind each segment, sampled
     at most every half cell (walls of a scan are single surfaces); the union over heights is
     OCCUPIED.
  4. Stairs: upward faces strictly between two consecutive floors form connected regions (parts
     within JOIN joined); a region whose heights span half the storey or more in at least 3
     treads (peaks of its area over height) is a stair if its treads rise along its long axis,
     each by MIN_TREAD or more (a straight stair: its rectangle is the region's minimum rotated
     rectangle, lengthened by one tread at its top, where the top step is flush with the upper
     floor), or if treads LANDING_DEPTH deep both ways (landings) split it into runs that each do
     (an L or U stair: flights and landings, pieces of one stair, each with its own heights). A
     bookshelf's stacked shelves, or a winding stair, are neither: left out, with a warning when
     they climb the whole storey. Stair cells are free and STAIR on both floors; a RING-cell
     railing walls each stair on both floors but at the end at that floor's height, and a divider
     stands between a U stair's flights (``envs.building.stair_walls``).
  5. A cell is OUTSIDE unless a floor surface (or a stair) lies under it or it is OCCUPIED.
  Floors that no stair found joins to floor 0 are named in a warning (an episode cannot reach them).
Every problem raises FloorError naming the file and what was expected.
"""
import warnings
from pathlib import Path

import numpy as np
import shapely
import trimesh

from envs.building import STAIR, Building, make_building, stair_walls
from envs.floor import AGENT_RADIUS, CELL_SIZE, OCCUPIED, OUTSIDE, FloorError, _shift_any, disk_offsets

AXES = "xyz"
LEVELS = 12          # bins that count as "few levels" for the up-axis score
AMBIGUOUS = 0.1      # a runner-up axis within this score of the best makes "auto" fail
FLAT = 0.98          # |cos| between a face normal and an axis for "perpendicular"
WALKABLE = 0.9       # cos of the steepest walkable slope (25 deg: a scan's noise tilts small faces)
FACING_UP = 0.5      # cos: a face this near up at a floor's height is floor (a noisy scan's smallest)
RISER_GAP = 0.05     # m: upward faces this close in height are one tread (risers are >= 0.1 m)
MIN_TREAD = 0.15     # m: the least run of a stair's step (building codes ask >= 0.22 m)
JOIN = 0.025         # m: upward faces this close in plan are one surface (half a cell)
LANDING_DEPTH = 0.6  # m: a stair's tread this deep both ways is a landing (treads are <= 0.45 m)
TO_Z_UP = {"x": [[0, 1, 0], [0, 0, 1], [1, 0, 0]], "y": [[1, 0, 0], [0, 0, -1], [0, 1, 0]],
           "z": np.eye(3)}
TO_Z_UP.update({"-" + a: np.diag([1.0, -1.0, -1.0]) @ np.asarray(r, float) for a, r in TO_Z_UP.items()})
UP_CHOICES = ("auto", "x", "y", "z", "-x", "-y", "-z")
MESH_EXTENSIONS = (".glb", ".gltf", ".obj", ".ply", ".stl")   # what trimesh reads as one mesh


def read_mesh(path):
    try:
        mesh = trimesh.load(str(path), force="mesh")
    except Exception as e:  # trimesh raises many kinds
        raise FloorError(f"{path}: cannot read a mesh ({type(e).__name__}: {e}); "
                         f"expected a GLB, OBJ or PLY file") from e
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise FloorError(f"{path}: no triangles; expected a mesh of a building")
    return mesh


def up_scores(mesh):
    """Per axis x, y, z: the share of the area of faces perpendicular to it in its LEVELS
    fullest 0.1 m bins (1.0: all in a few levels, as floors are)."""
    scores = []
    for a in range(3):
        flat = np.abs(mesh.face_normals[:, a]) > FLAT
        w = mesh.area_faces[flat]
        if w.sum() == 0:
            scores.append(0.0)
            continue
        h = mesh.triangles_center[flat, a]
        bins = np.floor((h - h.min()) / 0.1).astype(np.int64)
        scores.append(float(np.sort(np.bincount(bins, w))[::-1][:LEVELS].sum() / w.sum()))
    return np.array(scores)


def check_scale(mesh, path):
    size = float(np.max(mesh.extents))
    if not 1.0 <= size <= 1000.0:
        raise FloorError(f"{path}: the mesh is {size:.4g} units across; expected metres (a building "
                         f"1 m to 1 km across): rescale it (millimetres or centimetres?)")


def choose_up(mesh, up, path):
    """The up axis as a key of TO_Z_UP ("x" .. "-z"), checked against the mesh's level scores."""
    s = up_scores(mesh)
    best = int(np.argmax(s))
    if up == "auto":
        second = np.sort(s)[-2]
        if s[best] - second < AMBIGUOUS:
            raise FloorError(f"{path}: up axis ambiguous (level scores x, y, z = "
                             f"{np.round(s, 2).tolist()}); give up: one of {', '.join(map(repr, UP_CHOICES[1:]))}")
        return AXES[best]
    signed = up[1:] if isinstance(up, str) and up[:1] == "+" else up
    if signed not in TO_Z_UP:
        raise FloorError(f"{path}: up is {up!r}; expected one of {', '.join(map(repr, UP_CHOICES))}")
    if s[best] - s[AXES.index(signed[-1])] >= AMBIGUOUS:
        raise FloorError(f"{path}: up='{up}' contradicts the mesh: its horizontal surfaces say "
                         f"up='{AXES[best]}' or '-{AXES[best]}' (level scores x, y, z = "
                         f"{np.round(s, 2).tolist()})")
    return signed


def raster_faces(tris, origin, resolution, M):
    """bool [M, M]: cells whose centres lie in the union of triangles ``tris`` [T, 3, >=2]."""
    if len(tris) == 0:
        return np.zeros((M, M), bool)
    polys = shapely.polygons(np.asarray(tris)[:, :, :2])
    polys = polys[shapely.area(polys) > 1e-10]
    shape = shapely.union_all(shapely.make_valid(polys))
    x = origin[0] + (np.arange(M) + 0.5) * resolution
    y = origin[1] + (np.arange(M) + 0.5) * resolution
    X, Y = np.meshgrid(x, y)
    return shapely.contains_xy(shape, X, Y)


def section_occupancy(mesh, z, origin, resolution, M):
    """bool [M, M]: cells inside the solid cut by the plane at height z (winding number at the
    cell centres), or just behind a cut segment."""
    segs, faces = trimesh.intersections.mesh_plane(mesh, plane_normal=[0, 0, 1],
                                                   plane_origin=[0, 0, z], return_faces=True)
    occ = np.zeros((M, M), bool)
    if len(segs) == 0:
        return occ
    n = mesh.face_normals[faces][:, :2]
    keep = np.linalg.norm(n, axis=1) > 0.1                   # nearly horizontal faces: no wall
    p = (segs[keep, :, :2] - origin) / resolution            # cell units
    n = n[keep]
    # winding: a crossing of the row line y = r + 0.5 at x enters the solid going +x if n_x < 0
    y0, y1 = np.minimum(p[:, 0, 1], p[:, 1, 1]), np.maximum(p[:, 0, 1], p[:, 1, 1])
    r0 = np.clip(np.ceil(y0 - 0.5), 0, M).astype(int)        # rows with y0 <= r + 0.5 < y1
    r1 = np.clip(np.ceil(y1 - 0.5), 0, M).astype(int)
    k = np.repeat(np.arange(len(p)), r1 - r0)
    rows = np.arange(k.size) - np.repeat(np.cumsum(r1 - r0) - (r1 - r0), r1 - r0) + r0[k]
    a, b = p[k, 0], p[k, 1]
    x = a[:, 0] + (rows + 0.5 - a[:, 1]) * (b[:, 0] - a[:, 0]) / (b[:, 1] - a[:, 1])
    col = np.clip(np.ceil(x - 0.5), 0, M).astype(int)        # first cell centre right of x
    diff = np.zeros((M, M + 1))
    np.add.at(diff, (rows, col), -np.sign(n[k, 0]))
    occ |= np.cumsum(diff, 1)[:, :M] > 0.5
    # just behind each segment (a single-surface wall)
    length = np.linalg.norm(p[:, 1] - p[:, 0], axis=1)
    t = [(np.arange(k) + 0.5) / k for k in np.maximum(1, np.ceil(2 * length).astype(int))]
    idx = np.repeat(np.arange(len(p)), [len(v) for v in t])
    t = np.concatenate(t)[:, None]
    q = p[idx, 0] + t * (p[idx, 1] - p[idx, 0]) - 0.02 * n[idx] / np.linalg.norm(n[idx], axis=1)[:, None]
    cell = np.floor(q).astype(int)
    ok = np.all((cell >= 0) & (cell < M), 1)
    occ[cell[ok, 1], cell[ok, 0]] = True
    return occ


def floor_levels(mesh, origin, resolution, M, min_floor_area, min_storey, agent_radius):
    """Floor heights (sorted) and their floor masks, from the upward faces' area histogram."""
    facing = mesh.face_normals[:, 2] > FACING_UP
    tris, h, w = mesh.triangles[facing], mesh.triangles_center[facing, 2], mesh.area_faces[facing]
    walk = mesh.face_normals[facing, 2] > WALKABLE
    if not walk.any():
        return [], []
    bins = np.round(h / 0.05).astype(np.int64)
    hist = np.bincount(bins - bins.min(), np.where(walk, w, 0.0))
    peaks = [i for i in np.argsort(hist)[::-1] if hist[i] >= min_floor_area / 2]
    offs = disk_offsets(agent_radius / resolution)
    levels = []
    for i in peaks:
        z = (i + bins.min()) * 0.05
        if any(abs(z - lz) < min_storey for lz, _, _ in levels):
            continue
        near = np.abs(h - z) <= 0.05
        mask = raster_faces(tris[near], origin, resolution, M)
        mask = ~_shift_any(~_shift_any(mask, offs), offs)    # closed: gaps the agent spans are floor
        walkable = (~_shift_any(~mask, offs)).sum() * resolution ** 2
        if walkable >= min_floor_area:
            near &= walk
            levels.append((float(np.average(h[near], weights=w[near])), walkable, mask))
    best = max((a for _, a, _ in levels), default=0.0)
    levels = sorted((z, m) for z, a, m in levels if a >= best / 4)
    return [z for z, _ in levels], [m for _, m in levels]


def tread_levels(h, w):
    """Tread heights of a stair's upward faces at heights ``h`` with areas ``w``: the peaks of
    their area over height (1 cm bins, the highest within RISER_GAP), each with the area within
    half a RISER_GAP of it; a peak of less than a quarter of the median tread's area is no tread
    (a noisy riser's slivers, which also join treads in height: no single-linkage chain)."""
    b = np.round(h / 0.01).astype(np.int64)
    hist = np.bincount(b - b.min(), w)
    r = int(round(RISER_GAP / 0.01))
    smooth = np.convolve(hist, np.ones(3), "same")
    pad = np.pad(smooth, r)
    window = np.lib.stride_tricks.sliding_window_view(pad, 2 * r + 1).max(1)
    peaks = np.nonzero((smooth > 0) & (smooth >= window))[0]
    peaks = peaks[np.insert(np.diff(peaks) > r, 0, True)]          # one of a flat top's bins
    area = np.array([hist[max(0, i - r // 2):i + r // 2 + 1].sum() for i in peaks])
    keep = area >= np.median(area) / 4
    return (peaks[keep] + b.min()) * 0.01


def _rectangle(geom):
    """(centre [2], unit long axis [2], length, width) of a shape's minimum rotated rectangle."""
    corners = np.asarray(shapely.oriented_envelope(geom).exterior.coords)[:4]
    e1, e2 = corners[1] - corners[0], corners[2] - corners[1]
    if np.linalg.norm(e1) < np.linalg.norm(e2):
        e1, e2 = e2, e1
    length = np.linalg.norm(e1)
    return corners.mean(0), e1 / max(length, 1e-12), length, np.linalg.norm(e2)


def _flight(shape, xy, hz, treads, z, top):
    """A straight run of ``treads`` (heights; the union of their faces ``shape``, the faces'
    centres ``xy`` at heights ``hz``) as a stair piece whose ground rises from z[0] to z[1]:
    (piece or None, the treads' positions along its axis). None when the treads do not each lie a
    tread further along one axis. ``top``: the run ends at the upper floor, its top step flush
    with it (the rectangle is one tread longer there)."""
    centre, axis, length, width = _rectangle(shape)
    along = (xy - centre) @ axis
    if np.sum(along * (hz - hz.mean())) < 0:
        axis, along = -axis, -along
    at = np.array([along[np.abs(hz - t) <= RISER_GAP / 2].mean() for t in treads])
    tread = length / treads.size
    if np.any(np.diff(at) < MIN_TREAD) or tread < MIN_TREAD:
        return None, at
    grow = tread if top else 0.0
    return dict(x=centre[0] + axis[0] * grow / 2, y=centre[1] + axis[1] * grow / 2, axis=axis,
                length=length + grow, width=width, z=tuple(z), steps=treads.size + int(top)), at


def _pieces(part, xy, hz, tris_xy, treads, z0, z1):
    """The pieces of a stair region climbing z0 -> z1 in ``treads``: one straight flight, or
    flights joined by landings (treads whose rectangle is LANDING_DEPTH deep or more both ways: an
    L or U stair), each flight rising along its own axis: (pieces or None, tread positions)."""
    one, at = _flight(part, xy, hz, treads, (z0, z1), True)
    if one is not None:
        return [one], at
    level = [np.abs(hz - t) <= RISER_GAP / 2 for t in treads]
    shapes = [shapely.union_all(shapely.make_valid(shapely.polygons(tris_xy[m]))) for m in level]
    deep = np.array([_rectangle(g)[3] >= LANDING_DEPTH for g in shapes])
    if not deep.any() or deep[0] or deep[-1] or np.any(deep[1:] & deep[:-1]):
        return None, at
    pieces, run, base = [], [], z0
    for i in range(treads.size + 1):
        if i < treads.size and not deep[i]:
            run.append(i)
            continue
        sel = np.any([level[k] for k in run], 0)
        last = i == treads.size
        fl, at = _flight(shapely.union_all([shapes[k] for k in run]), xy[sel], hz[sel], treads[run],
                         (base, z1 if last else treads[run[-1]]), last)
        if fl is None:
            return None, at
        pieces.append(fl)
        if not last:
            c, axis, length, width = _rectangle(shapes[i])
            pieces.append(dict(x=c[0], y=c[1], axis=axis, length=length, width=width,
                               z=(treads[i], treads[i]), steps=1))
            run, base = [], treads[i]
    return pieces, at


def find_stairs(mesh, floor_z, path="mesh", margin=(0.05, 0.15)):
    """Stairs between consecutive floors, each a list of pieces (dicts for make_building) in
    climbing order: a straight flight, or flights and the landings between them (an L or U
    stair). A region of upward faces that spans half the storey in 3 or more treads but whose
    treads do not rise along one axis per flight (treads stacked, e.g. a bookshelf, or a winding
    stair) is left out, with a warning when it spans the whole storey."""
    up = mesh.face_normals[:, 2] > WALKABLE
    tris, c, w = mesh.triangles[up], mesh.triangles_center[up], mesh.area_faces[up]
    stairs = []
    for i in range(len(floor_z) - 1):
        z0, z1 = floor_z[i], floor_z[i + 1]
        sel = (c[:, 2] > z0 + margin[0]) & (c[:, 2] < z1 - margin[1])
        if not sel.any():
            continue
        polys = shapely.polygons(tris[sel][:, :, :2])
        region = shapely.union_all(shapely.make_valid(polys[shapely.area(polys) > 1e-10]))
        # parts closer than JOIN are one surface (a scan's noise opens slivers between treads)
        for joined in getattr(region.buffer(JOIN), "geoms", [region.buffer(JOIN)]):
            part = region.intersection(joined)
            inside = shapely.contains_xy(joined, c[sel, 0], c[sel, 1])
            xy, hz = c[sel][inside, :2], c[sel][inside, 2]
            treads = tread_levels(hz, w[sel][inside])
            if treads.size < 3 or hz.max() - hz.min() < 0.5 * (z1 - z0):
                continue
            pieces, at = _pieces(part, xy, hz, tris[sel][inside][:, :, :2], treads, z0, z1)
            if pieces is None:
                if hz.max() - hz.min() >= 0.9 * (z1 - z0) - margin[1]:
                    centre = np.asarray(part.centroid.coords[0])
                    warnings.warn(f"{path}: upward faces at {np.round(centre, 2).tolist()} m climb from "
                                  f"floor {i} to floor {i + 1} in {treads.size} treads (at "
                                  f"{np.round(treads, 2).tolist()} m) but not along one axis per flight "
                                  f"(treads' positions along it {np.round(at, 2).tolist()} m); straight, L "
                                  f"and U stairs (flights joined by landings) are modelled: left out",
                                  stacklevel=3)
                continue
            stairs.append([dict(p, floors=(i, i + 1)) for p in pieces])
    return stairs


def z_up_mesh(path, up):
    """(the mesh of ``path`` turned to z up, the up it was read with: a key of TO_Z_UP)."""
    mesh = read_mesh(path)
    check_scale(mesh, path)
    up = choose_up(mesh, up, path)
    mesh.vertices = mesh.vertices @ np.asarray(TO_Z_UP[up], float).T
    return mesh, up


def grid_size(mesh, resolution=CELL_SIZE):
    """Cells (a multiple of 8) of the square grid that holds a z-up mesh's footprint and 0.5 m of margin."""
    return int(np.ceil((np.max(np.ptp(mesh.bounds[:, :2], 0)) + 1.0) / resolution / 8) * 8)


def load_building_mesh(path, up="auto", *, M=None, origin=None, resolution=CELL_SIZE,
                       slice_heights=(0.3, 0.9, 1.4), min_floor_area=4.0, min_storey=1.8,
                       agent_radius=AGENT_RADIUS, z_up=None) -> Building:
    """A Building from a mesh file in metres (GLB / OBJ / PLY via trimesh); ``up`` is one of
    UP_CHOICES. The grid: ``origin`` (x, y) of cell (0, 0) in the z-up frame, M x M cells of
    ``resolution``. Without an origin the mesh's footprint, with 0.5 m of margin, is centred in
    the grid; without M the grid is that footprint (``grid_size``). A footprint the grid does
    not hold is an error (the mesh would be cut), naming the M it needs. ``z_up``: the file's
    ``z_up_mesh(path, up)``, already read."""
    mesh, up = z_up or z_up_mesh(path, up)
    need = grid_size(mesh, resolution)
    if M is None:
        M = need
    hint = "" if origin is None else " and an origin that holds it"
    if origin is None:
        centre = mesh.bounds[:, :2].mean(0)
        origin = np.floor((centre - M * resolution / 2) / resolution) * resolution
    origin = np.asarray(origin, float)
    if np.any(mesh.bounds[0, :2] < origin - resolution) or \
            np.any(mesh.bounds[1, :2] > origin + (M + 1) * resolution):
        raise FloorError(f"{path}: the mesh's footprint ({np.round(np.ptp(mesh.bounds[:, :2], 0), 2).tolist()} "
                         f"m, up='{up}') does not fit the grid of M={M} cells of {resolution} m from "
                         f"origin {np.round(origin, 3).tolist()}; it needs M >= {need}{hint}")
    floor_z, floor_mask = floor_levels(mesh, origin, resolution, M, min_floor_area, min_storey,
                                       agent_radius)
    if not floor_z:
        raise FloorError(f"{path}: no floor found (up='{up}'); expected an upward-facing surface "
                         f"where the agent (radius {agent_radius} m) fits on {min_floor_area} m^2")
    F = len(floor_z)
    stairs = find_stairs(mesh, floor_z, path)
    cells = np.zeros((F, M, M), np.uint8)
    for f in range(F):
        occ = np.zeros((M, M), bool)
        for dz in slice_heights:
            occ |= section_occupancy(mesh, floor_z[f] + dz, origin, resolution, M)
        stair, rails, opening = (np.zeros((M, M), bool) for _ in range(3))
        for pieces in stairs:
            if f in pieces[0]["floors"]:
                cells_, wall, open_ = stair_walls(pieces, f == pieces[0]["floors"][0], origin, resolution, M)
                stair |= cells_
                rails |= wall
                opening |= open_          # a stair stacked on another: its railing leaves their ends open
        occ = (occ | (rails & ~opening)) & ~stair
        cells[f] = np.where(occ, OCCUPIED, np.where(floor_mask[f] | stair, 0, OUTSIDE))
        cells[f] |= np.where(stair, STAIR, 0).astype(np.uint8)
    joined = {0}
    for _ in range(F):
        joined |= {f for st in stairs if joined & set(st[0]["floors"]) for f in st[0]["floors"]}
    if len(joined) < F:
        warnings.warn(f"{path}: no stair found joins floor(s) {sorted(set(range(F)) - joined)} (at "
                      f"{[round(floor_z[f], 2) for f in sorted(set(range(F)) - joined)]} m) to floor 0: "
                      f"an episode from floor 0 cannot reach them (their CR counts 0)", stacklevel=2)
    return make_building(cells, floor_z, [p for st in stairs for p in st], resolution=resolution, origin=origin,
                         agent_radius=agent_radius)


def mesh_files(path):
    """A mesh file, or the mesh files of a folder sorted by name."""
    path = Path(path)
    if path.is_file():
        return [path]
    if not path.is_dir():
        raise FloorError(f"{path}: no such mesh file or folder")
    files = sorted(p for p in path.iterdir() if p.is_file() and p.suffix.lower() in MESH_EXTENSIONS)
    if not files:
        raise FloorError(f"{path}: no mesh files in the folder; expected files ending in "
                         f"{', '.join(MESH_EXTENSIONS)}")
    return files


def load_building_meshes(path, up="auto", *, limit=None, M=None, multiple=8, min_M=0, **kw):
    """(buildings, names) of a mesh file or the first ``limit`` of a folder, on one grid size (so
    they stack): ``M``, or the smallest multiple of ``multiple`` that holds every footprint and
    ``min_M``."""
    files = mesh_files(path)[:limit]
    read = [z_up_mesh(p, up) for p in files]
    if M is None:
        need = max([min_M] + [grid_size(m, kw.get("resolution", CELL_SIZE)) for m, _ in read])
        M = -(-need // multiple) * multiple
    return [load_building_mesh(p, M=M, z_up=r, **kw) for p, r in zip(files, read)], [p.name for p in files]
