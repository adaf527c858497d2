"""Seeded procedural indoor floors in pure JAX (jit- and vmap-able, static shapes).

Layout of one floor (all in cells of 0.05 m):
  1. A building box, sized from a target area, is cut across its long side, optionally with a
     corridor strip in the cut; each half is split recursively (BSP, a fixed number of levels,
     vectorised over the nodes of a level). A node stops splitting below a random area, so room
     sizes vary; some splits cut off a narrow room (closet, hallway, dead end).
  2. Rooms sharing a wall with enough overlap are adjacent. Prim's algorithm with random edge
     weights (corridor edges first) grows a spanning tree from the corridor (or a random room)
     until the rooms' interior area reaches the target; the rooms left out become OUTSIDE, which
     makes the outline irregular. Each tree edge is a door (0.8-1.2 m, mostly near 0.8 m) or an
     open archway (the shared wall removed: L-shaped rooms); a few extra doors make loops.
  3. Furniture: wall-flush or free-standing rectangles inside rooms, each either touching a wall
     or at least CLEAR cells from it, at least CLEAR cells from other pieces and from every
     opening.
  4. Masks are painted as unions of rectangles (one small matmul per kind), NAVIGABLE is the free
     space eroded by the agent's disk, EXPLORABLE its dilation within free space; start is a
     uniformly random NAVIGABLE cell.

Why the eroded free space is one connected component (so NAVIGABLE needs no flood fill):
  * every room interior is at least 1 m wide, so its erosion (the interior shrunk by 3 cells) is
    a non-empty rectangle;
  * an opening lies inside the overlap of both rooms' interiors and is >= 16 cells wide, so the
    straight lines through its middle cells are in the erosion on both sides and through the wall;
  * inside a room, each piece of furniture is a rectangle that touches the room's boundary in at
    most one connected arc (one wall or one corner, never two opposite walls) and keeps >= CLEAR
    (10) cells from everything it does not touch: the other walls, other pieces and the openings.
    Eroding by the disk (3 cells) leaves >= 4 cells in every gap, and removing disjoint convex
    obstacles that each meet the boundary in one arc from a rectangle cannot disconnect it;
  * so every room's erosion is connected and contains the lines through its openings, and the
    rooms form a tree (plus loops) of openings. tests/test_procedural.py checks the result
    against the scipy reference on many floors.

Speed (floors/s, M=480 hm3d / M=720 mp3d): ~130 / ~38 on 2 CPU cores (batch 16-64); ~138k / ~67k
on one H100 at batch 1024 (jax 0.11.2). CPU and GPU give bit-identical floors.
"""
import argparse
import dataclasses
import functools
import zlib

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from envs.floor import (AGENT_RADIUS, CELL_SIZE, EXPLORABLE, NAVIGABLE, OCCUPIED, OUTSIDE, Floor,
                        disk_offsets)

RES = CELL_SIZE
RADIUS_CELLS = AGENT_RADIUS / CELL_SIZE
DOOR_MIN, DOOR_MAX = 16, 24        # door width in cells: 0.8-1.2 m
FRAME = 2                          # cells of wall kept between a door and a room corner
MIN_OVERLAP = DOOR_MIN + 2 * FRAME  # interior overlap two rooms need to share a door
CLEAR = 10                         # clearance (cells) around furniture, see the module docstring
FURNISH_MIN = 48                   # rooms narrower than this (2.4 m) get no furniture
PAD = 8                            # OUTSIDE cells at least between the building and the map edge


@dataclasses.dataclass(frozen=True)
class FloorPreset:
    """Static numbers of a family of floors (hashable: usable as a jit static argument)."""
    default_M: int
    area: tuple            # target explorable area (m^2): lo, hi
    levels: int            # BSP levels under the top cut: 2 * 2**levels room slots + 1 corridor
    split_area: tuple      # a node splits while its area (m^2) exceeds a threshold drawn from this
    box_slack: tuple       # building-box area / target area (the rest of the box stays OUTSIDE)
    fill: float            # expected explorable area / room interior area (furniture, corners)
    min_room: float        # m, smallest interior side of an ordinary room
    p_corridor: float      # a corridor runs along the building
    corridor_width: tuple  # m, interior
    p_narrow: float        # a split cuts off a narrow room
    narrow_width: tuple    # m, interior
    p_arch: float          # a tree edge is an open archway rather than a door
    n_loops: int           # extra doors between rooms that are already connected
    p_loop: float
    n_furniture: int       # furniture slots per room


PRESETS = {
    "hm3d": FloorPreset(default_M=480, area=(50.0, 110.0), levels=3, split_area=(9.0, 30.0),
                        box_slack=(1.35, 1.9), fill=0.94, min_room=2.0, p_corridor=0.4,
                        corridor_width=(1.0, 1.6), p_narrow=0.15, narrow_width=(1.0, 1.5),
                        p_arch=0.2, n_loops=2, p_loop=0.5, n_furniture=4),
    "mp3d": FloorPreset(default_M=720, area=(100.0, 250.0), levels=4, split_area=(10.0, 35.0),
                        box_slack=(1.35, 1.9), fill=0.94, min_room=2.0, p_corridor=0.6,
                        corridor_width=(1.0, 1.8), p_narrow=0.15, narrow_width=(1.0, 1.5),
                        p_arch=0.2, n_loops=4, p_loop=0.5, n_furniture=4),
    # not a paper scale: a flat of a few rooms for quick CPU runs (train.py's default)
    "small": FloorPreset(default_M=240, area=(20.0, 45.0), levels=2, split_area=(8.0, 20.0),
                         box_slack=(1.35, 1.9), fill=0.94, min_room=2.0, p_corridor=0.3,
                         corridor_width=(1.0, 1.4), p_narrow=0.15, narrow_width=(1.0, 1.5),
                         p_arch=0.2, n_loops=1, p_loop=0.5, n_furniture=3),
}
SPLITS = {"train": 0, "val": 1, "test": 2}


def _preset(preset):
    return PRESETS[preset] if isinstance(preset, str) else preset


def _lerp(lo_hi, u):
    return lo_hi[0] + (lo_hi[1] - lo_hi[0]) * u


def _cells(metres):
    return jnp.round(metres / RES).astype(jnp.int32)


# ---------------------------------------------------------------------------------- morphology

def _disk_rects(radius_cells):
    """The disk of ``disk_offsets`` as a union of centred rectangles (row half, col half)."""
    off = disk_offsets(radius_cells)
    half = {}
    for dr, dc in off:
        half[int(dr)] = max(half.get(int(dr), 0), abs(int(dc)))
    rects = [(max(abs(dr) for dr in half if half[dr] >= w), w) for w in sorted(set(half.values()))]
    cover = {(dr, dc) for rh, ch in rects for dr in range(-rh, rh + 1) for dc in range(-ch, ch + 1)}
    assert cover == {(int(a), int(b)) for a, b in off}
    return rects


def _window_any(x, r, axis):
    """OR of x over a window of +-r cells along ``axis`` (cells beyond the edge count as False)."""
    if r == 0:
        return x
    n = x.shape[axis]
    pad = [(0, 0)] * x.ndim
    pad[axis % x.ndim] = (r, r)
    xp = jnp.pad(x, pad)
    parts = [lax.slice_in_dim(xp, k, k + n, axis=axis) for k in range(2 * r + 1)]
    return functools.reduce(jnp.logical_or, parts)


def dilate_disk(mask, radius_cells=RADIUS_CELLS):
    """Boolean dilation of ``mask`` [..., H, W] by the disk of ``disk_offsets(radius_cells)``;
    the same as floor._shift_any (nothing enters from beyond the array edge)."""
    out, by_width = None, {}
    for rh, ch in _disk_rects(radius_cells):
        if ch not in by_width:
            by_width[ch] = _window_any(mask, ch, -1)
        d = _window_any(by_width[ch], rh, -2)
        out = d if out is None else out | d
    return out


def _paint(M, r0, r1, c0, c1, on):
    """Union of the rectangles [r0, r1) x [c0, c1) with ``on``, as a bool [M, M] (a matmul)."""
    i = jnp.arange(M)
    rows = ((i >= r0[:, None]) & (i < r1[:, None]) & on[:, None]).astype(jnp.float32)
    cols = ((i >= c0[:, None]) & (i < c1[:, None])).astype(jnp.float32)
    return (rows.T @ cols) > 0.5


def _gap(a, b):
    """Chebyshev gap between rectangles (r0, r1, c0, c1): free cells between them (<= 0: touch)."""
    rg = jnp.maximum(b[0] - a[1], a[0] - b[1])
    cg = jnp.maximum(b[2] - a[3], a[2] - b[3])
    return jnp.maximum(rg, cg)


# ---------------------------------------------------------------------------------- generation

class _Uniforms:
    """Consecutive slices of one array of uniform numbers (one threefry call per floor keeps the
    compile short)."""

    def __init__(self, key, n):
        self.u, self.i = jax.random.uniform(key, (n,)), 0

    def __call__(self, *shape):
        k = int(np.prod(shape))
        assert self.i + k <= self.u.shape[0], "too few uniforms drawn"
        self.i += k
        return self.u[self.i - k:self.i].reshape(shape)


def _bsp(u, p, R0, H, C0, W, cw, t):
    """Rooms of the box [R0, R0+H) x [C0, C0+W) (W >= H): top part, corridor rows of height
    ``cw`` (absent when 0), bottom part, each part split for ``p.levels`` levels.
    Returns r0, r1, c0, c1, alive of 2 * 2**levels rooms followed by the corridor."""
    mr = _cells(p.min_room) + t                      # smallest room rectangle side
    cut = R0 + mr + jnp.floor(_lerp((0.3, 0.7), u()) * jnp.maximum(H - cw - 2 * mr, 0)).astype(
        jnp.int32)
    r0 = jnp.stack([R0, cut + cw])
    r1 = jnp.stack([cut, R0 + H])
    c0 = jnp.stack([C0, C0])
    c1 = jnp.stack([C0 + W, C0 + W])
    alive = jnp.ones(2, bool)
    final = jnp.zeros(2, bool)
    for _ in range(p.levels):                        # static: doubles the node arrays each level
        n = r0.shape[0]
        ub = u(7, n)
        h, w = r1 - r0, c1 - c0
        can_v, can_h = w >= 2 * mr, h >= 2 * mr      # v: a vertical wall (splits the columns)
        vert = jnp.where(can_v & can_h, w * _lerp((0.85, 1.18), ub[0]) > h, can_v)
        split = alive & ~final & (can_v | can_h) & (h * w * RES**2 > _lerp(p.split_area, ub[1]))
        lo, L = jnp.where(vert, c0, r0), jnp.where(vert, w, h)
        nw = _cells(_lerp(p.narrow_width, ub[2])) + t
        narrow = (ub[3] < p.p_narrow) & (L >= nw + mr)
        narrow_low = ub[4] < 0.5
        f = (ub[5] + ub[6]) / 2                       # split position, biased to the middle
        pos = lo + mr + jnp.floor(f * (L - 2 * mr + 1)).astype(jnp.int32)
        pos = jnp.where(narrow, jnp.where(narrow_low, lo + nw, lo + L - nw), pos)
        sv, sh = split & vert, split & ~vert
        lo_child = (r0, jnp.where(sh, pos, r1), c0, jnp.where(sv, pos, c1), alive,
                    ~split | (narrow & narrow_low))
        hi_child = (jnp.where(sh, pos, r0), r1, jnp.where(sv, pos, c0), c1, split,
                    ~split | (narrow & ~narrow_low))
        r0, r1, c0, c1, alive, final = (jnp.stack([a, b], 1).reshape(2 * n)
                                        for a, b in zip(lo_child, hi_child))
    corridor = cw > 0
    return (jnp.append(r0, cut), jnp.append(r1, cut + cw), jnp.append(c0, C0),
            jnp.append(c1, C0 + W), jnp.append(alive, corridor))


def floor_layout(key, preset="hm3d", M=None):
    """The rectangles that generate_floor(key) paints (``preset`` and ``M`` static). A dict of
    rooms / openings / furniture: int32 [n, 4] rectangles (r0, r1, c0, c1), half-open, with
    bool [n] ``*_on`` flags; ``arch`` marks openings that are archways; ``wall`` is the wall
    thickness in cells."""
    p = _preset(preset)
    M = M or p.default_M
    N, K, S = 2 * 2**p.levels + 1, p.n_furniture, 2 * 2**p.levels + 1 + p.n_loops
    u = _Uniforms(key, 16 + 7 * N * p.levels + 2 * N * N + 4 * S + 10 * N * K)
    g = u(9)

    # ---- building box and walls
    t = 2 + jnp.floor(3 * g[8]).astype(jnp.int32)   # wall thickness 2-4 cells (0.1-0.2 m)
    a, b = (t + 1) // 2, t // 2                      # the wall of a cut at s covers [s - b, s + a)
    target = _lerp(p.area, g[0])                     # explorable m^2 aimed at
    box_area = target * _lerp(p.box_slack, g[1]) / RES**2
    lim = M - 2 * (PAD + 2)                          # the box, outer walls (<= 2 cells) aside
    has_corridor = g[2] < p.p_corridor
    cw = jnp.where(has_corridor, _cells(_lerp(p.corridor_width, g[3])) + t, 0)
    W = jnp.clip(jnp.sqrt(box_area * jnp.exp(_lerp((0.0, 0.8), g[4]))), 0, lim)
    H = jnp.clip(box_area / W, 2 * (_cells(p.min_room) + t) + cw + 8, W)
    W, H = W.astype(jnp.int32), H.astype(jnp.int32)
    R0 = PAD + 2 + jnp.floor(g[5] * (lim - H + 1)).astype(jnp.int32)
    C0 = PAD + 2 + jnp.floor(g[6] * (lim - W + 1)).astype(jnp.int32)
    r0, r1, c0, c1, alive = _bsp(u, p, R0, H, C0, W, cw, t)
    r0, r1, c0, c1 = jnp.where(g[7] < 0.5, jnp.stack([r0, r1, c0, c1]), jnp.stack([c0, c1, r0, r1]))
    ids = jnp.arange(N)

    # ---- adjacency: rooms sharing a wall with an interior overlap that fits a door
    col, row = (lambda x: x[:, None]), (lambda x: x[None, :])
    right = col(c1) == row(c0)                       # room j right of room i
    below = col(r1) == row(r0)                       # room j below room i
    ov_r0, ov_r1 = jnp.maximum(col(r0), row(r0)) + a, jnp.minimum(col(r1), row(r1)) - b
    ov_c0, ov_c1 = jnp.maximum(col(c0), row(c0)) + a, jnp.minimum(col(c1), row(c1)) - b
    pair = col(alive) & row(alive) & (col(ids) != row(ids))
    is_v = (right | right.T) & (ov_r1 - ov_r0 >= MIN_OVERLAP) & pair
    is_h = (below | below.T) & (ov_c1 - ov_c0 >= MIN_OVERLAP) & pair
    adj = is_v | is_h
    wall = jnp.where(is_v, jnp.where(right, col(c1), col(c0)), jnp.where(below, col(r1), col(r0)))
    o0, o1 = jnp.where(is_v, ov_r0, ov_c0), jnp.where(is_v, ov_r1, ov_c1)

    # ---- Prim's spanning tree with random weights, grown until the target area is reached
    interior = jnp.where(alive, (r1 - r0 - t) * (c1 - c0 - t), 0)
    is_corr = ids == N - 1
    wts = u(N, N)
    wts = wts + wts.T - 2.0 * (col(is_corr) | row(is_corr))
    root = jnp.where(has_corridor, N - 1, jnp.argmax(jnp.where(alive, u(N), -1.0)))
    goal = target / RES**2 / p.fill                  # interior cells aimed at
    cap = p.area[1] / RES**2 / p.fill                # a room that would overshoot this is skipped

    def grow(_, state):
        in_tree, parent, total = state
        cand = adj & col(in_tree) & ~row(in_tree) & row(total + interior <= cap)
        k = jnp.argmin(jnp.where(cand, wts, jnp.inf).ravel())
        i, j = k // N, k % N
        add = (ids == j) & cand.ravel()[k] & (total < goal)
        total = total + jnp.sum(jnp.where(add, interior, 0))
        return in_tree | add, jnp.where(add, i, parent), total

    in_tree, parent, _ = lax.fori_loop(0, N - 1, grow,
                                       (ids == root, jnp.full(N, -1), interior[root]))

    # ---- openings: one per tree edge (room j to its parent), plus a few loop doors
    tree = (row(parent) == col(ids)) | (col(parent) == row(ids))
    loop_ok = adj & col(in_tree) & row(in_tree) & ~tree & (col(ids) < row(ids))
    score, flat = lax.top_k(jnp.where(loop_ok, u(N, N), -1.0).ravel(), p.n_loops)
    uo = u(4, S)
    oi = jnp.concatenate([jnp.maximum(parent, 0), flat // N])
    oj = jnp.concatenate([ids, flat % N])
    on = jnp.concatenate([parent >= 0, (score >= 0) & (uo[0, N:] < p.p_loop)])
    arch = on & jnp.concatenate([(uo[1, :N] < p.p_arch) & ~is_corr[oi[:N]] & ~is_corr,
                                 jnp.zeros(p.n_loops, bool)])  # corridors keep their doors
    v, s, lo, hi = is_v[oi, oj], wall[oi, oj], o0[oi, oj], o1[oi, oj]
    width = DOOR_MIN + jnp.floor((DOOR_MAX - DOOR_MIN + 1) * uo[2] ** 2).astype(jnp.int32)
    width = jnp.minimum(width, hi - lo - 2 * FRAME)
    d0 = lo + FRAME + jnp.floor(uo[3] * (hi - lo - 2 * FRAME - width + 1)).astype(jnp.int32)
    d0, d1 = jnp.where(arch, lo, d0), jnp.where(arch, hi, d0 + width)
    opening = (jnp.where(v, d0, s - b), jnp.where(v, d1, s + a),
               jnp.where(v, s - b, d0), jnp.where(v, s + a, d1))

    # ---- furniture, in each room's interior [ir0, ir1) x [ic0, ic1)
    K = p.n_furniture
    ir0, ir1, ic0, ic1 = r0 + a, r1 - b, c0 + a, c1 - b
    ih, iw = col(ir1 - ir0), col(ic1 - ic0)
    uf = u(10, N, K)
    side = jnp.floor(uf[0] * 4).astype(jnp.int32)     # 0 top, 1 bottom, 2 left, 3 right wall
    along_rows = side >= 2
    L_al, L_pp = jnp.where(along_rows, ih, iw), jnp.where(along_rows, iw, ih)
    length = jnp.minimum(_lerp((12, 44), uf[1]), L_al - CLEAR).astype(jnp.int32)
    depth = jnp.minimum(_lerp((7, 40), uf[2] ** 2), 0.45 * L_pp).astype(jnp.int32)
    x = jnp.floor(uf[3] * (L_al - length + 1)).astype(jnp.int32)
    x = jnp.where(x < CLEAR, 0, x)                   # snap into the corner or keep CLEAR from it
    x = jnp.where(L_al - length - x < CLEAR, L_al - length, x)
    y = jnp.where(side % 2 == 0, 0, L_pp - depth)
    fr0, fr1 = jnp.where(along_rows, x, y), jnp.where(along_rows, x + length, y + depth)
    fc0, fc1 = jnp.where(along_rows, y, x), jnp.where(along_rows, y + depth, x + length)
    flush_ok = (length >= 8) & (depth >= 6)
    hh, ww = _lerp((10, 30), uf[4]).astype(jnp.int32), _lerp((10, 30), uf[5]).astype(jnp.int32)
    sr = CLEAR + jnp.floor(uf[6] * (ih - 2 * CLEAR - hh + 1)).astype(jnp.int32)
    sc = CLEAR + jnp.floor(uf[7] * (iw - 2 * CLEAR - ww + 1)).astype(jnp.int32)
    island_ok = (ih - 2 * CLEAR - hh >= 0) & (iw - 2 * CLEAR - ww >= 0)
    island = uf[8] < 0.3
    piece = (col(ir0) + jnp.where(island, sr, fr0), col(ir0) + jnp.where(island, sr + hh, fr1),
             col(ic0) + jnp.where(island, sc, fc0), col(ic0) + jnp.where(island, sc + ww, fc1))
    ok = jnp.where(island, island_ok, flush_ok) & (uf[9] < 0.8)
    ok &= col(in_tree & (jnp.minimum(ir1 - ir0, ic1 - ic0) >= FURNISH_MIN))
    far = _gap([e[..., None] for e in piece], [e[None, None] for e in opening]) >= CLEAR
    ok &= jnp.all(far | ~on[None, None], axis=-1)
    keep = []
    for k in range(K):                               # static: pieces of a room keep CLEAR apart
        ok_k = ok[:, k]
        for j in range(k):
            ok_k &= ~keep[j] | (_gap([e[:, k] for e in piece], [e[:, j] for e in piece]) >= CLEAR)
        keep.append(ok_k)
    keep = jnp.stack(keep, 1)

    rect = lambda r: jnp.stack([e.ravel() for e in r], -1).astype(jnp.int32)
    return dict(rooms=rect((r0, r1, c0, c1)), room_on=in_tree, wall=t,
                openings=rect(opening), opening_on=on, arch=arch,
                furniture=rect(piece), furniture_on=keep.ravel())


def paint_floor(layout, key, M) -> Floor:
    """Paint a layout into an M x M Floor; ``key`` draws the start cell."""
    t = layout["wall"]
    a, b = (t + 1) // 2, t // 2
    r0, r1, c0, c1 = layout["rooms"].T
    on = layout["room_on"]
    building = _paint(M, r0 - b, r1 + a, c0 - b, c1 + a, on)
    inside = (_paint(M, r0 + a, r1 - b, c0 + a, c1 - b, on)
              | _paint(M, *layout["openings"].T, layout["opening_on"]))
    free = inside & ~_paint(M, *layout["furniture"].T, layout["furniture_on"])
    navigable = ~dilate_disk(~free)                  # one component by construction (docstring)
    explorable = dilate_disk(navigable) & free
    u = jax.random.uniform(key, (2,))                # start: a uniform navigable cell
    per_row = jnp.cumsum(navigable.sum(1))
    r = jnp.sum(per_row <= jnp.minimum(jnp.floor(u[0] * per_row[-1]), per_row[-1] - 1))
    in_row = jnp.cumsum(navigable[r])
    c = jnp.sum(in_row <= jnp.minimum(jnp.floor(u[1] * in_row[-1]), in_row[-1] - 1))
    cells = (jnp.where(building, 0, OUTSIDE) | jnp.where(building & ~free, OCCUPIED, 0)
             | jnp.where(explorable, EXPLORABLE, 0) | jnp.where(navigable, NAVIGABLE, 0))
    return Floor(cells=cells.astype(jnp.uint8), start=jnp.stack([r, c]).astype(jnp.int32),
                 resolution=jnp.float32(RES), origin=jnp.zeros(3, jnp.float32))


def generate_floor(key, preset="hm3d", M=None) -> Floor:
    """One procedural floor (jnp arrays) from a PRNG key; ``preset`` (name or FloorPreset) and
    ``M`` (default: the preset's) are static. vmap over keys for a batch. An M below the
    preset's default shrinks the building box to fit (the area then falls below the range)."""
    M = M or _preset(preset).default_M
    layout = lax.optimization_barrier(floor_layout(key, preset, M))  # keeps compiles short
    return paint_floor(layout, jax.random.fold_in(key, 1), M)


# ---------------------------------------------------------------------------------- splits

def floor_key(preset_name, split, index):
    """PRNG key of floor ``index`` of ``split`` ("train", "val", "test") of a preset. Splits are
    disjoint by construction: each folds its own id into the preset's base key. ``split`` may also
    be the split's id (a traced int)."""
    base = jax.random.PRNGKey(zlib.crc32(preset_name.encode()))
    split_id = SPLITS[split] if isinstance(split, str) else split
    return jax.random.fold_in(jax.random.fold_in(base, split_id), index)


@functools.partial(jax.jit, static_argnums=(0, 3))
def _generate_batch(preset_name, split_id, indices, M):
    keys = jax.vmap(lambda i: floor_key(preset_name, split_id, i))(indices)
    return jax.vmap(lambda k: generate_floor(k, preset_name, M))(keys)


def generate_split(preset_name, split, start_index, count, M=None) -> Floor:
    """Floors start_index .. start_index + count - 1 of a split, batched (leading axis count);
    jitted, compiled once per (preset, count, M)."""
    return generate_floors(preset_name, split, start_index + np.arange(count), M)


def generate_floors(preset_name, split, indices, M=None) -> Floor:
    """Floors ``indices`` (any int array) of a split, batched; the same floor for an index as
    ``generate_split``'s. Compiled once per (preset, len(indices), M)."""
    M = M or PRESETS[preset_name].default_M
    return _generate_batch(preset_name, jnp.int32(SPLITS[split]), jnp.asarray(indices, jnp.int32), M)


# ---------------------------------------------------------------------------------- preview

def render(cells, start=None):
    """BGR uint8 image of a floor: OUTSIDE grey, OCCUPIED black, explorable white (navigable
    tinted blue), free but not explorable red, start green."""
    cells = np.asarray(cells)
    img = np.full(cells.shape + (3,), 110, np.uint8)
    img[(cells & OCCUPIED) > 0] = 0
    free = (cells & (OCCUPIED | OUTSIDE)) == 0
    img[free] = (0, 0, 255)
    img[(cells & EXPLORABLE) > 0] = 255
    img[(cells & NAVIGABLE) > 0] = (255, 235, 215)
    if start is not None:
        import cv2
        cv2.circle(img, (int(start[1]), int(start[0])), 5, (0, 160, 0), -1)
    return img


def main(argv=None):
    import cv2
    ap = argparse.ArgumentParser(description="write a PNG grid of procedural floors")
    ap.add_argument("--preset", default="hm3d", choices=sorted(PRESETS))
    ap.add_argument("--split", default="train", choices=sorted(SPLITS))
    ap.add_argument("--start", type=int, default=0)
    ap.add_argument("--count", type=int, default=8)
    ap.add_argument("--M", type=int, default=None)
    ap.add_argument("--out", default="/tmp/floors.png")
    args = ap.parse_args(argv)
    floors = generate_split(args.preset, args.split, args.start, args.count, args.M)
    cells, starts = np.asarray(floors.cells), np.asarray(floors.start)
    tiles = []
    for i, (c, s) in enumerate(zip(cells, starts)):
        img = render(c, s)
        area = ((c & EXPLORABLE) > 0).sum() * RES**2
        cv2.putText(img, f"{args.split} {args.start + i}: {area:.0f} m2", (8, 24),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.7, (0, 0, 0), 2)
        tiles.append(cv2.copyMakeBorder(img, 2, 2, 2, 2, cv2.BORDER_CONSTANT, value=(255,) * 3))
    ncol = int(np.ceil(np.sqrt(len(tiles))))
    tiles += [np.full_like(tiles[0], 110)] * (-len(tiles) % ncol)
    grid = np.vstack([np.hstack(tiles[i:i + ncol]) for i in range(0, len(tiles), ncol)])
    cv2.imwrite(args.out, grid)
    print(f"wrote {args.out}: {args.count} {args.preset} floors")


if __name__ == "__main__":
    main()
