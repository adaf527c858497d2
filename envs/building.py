"""Multi-floor buildings: procedural floors stacked and joined by stairs, as arrays.

A ``Building`` is F floor maps on one grid (the cells of ``envs.floor``, 0.05 m, rows growing
with world y; cell (r, c) covers ``origin + ([c, r] + [0, 1)) * resolution``; origin yaw is 0),
the floors' heights, and S stair pieces. Each piece is a rectangle (centre, unit axis from
entrance to exit, length along the axis, width) joining a lower floor to the floor above it,
whose ground rises from ``stair_z[0]`` at its entrance (bottom short side) to ``stair_z[1]`` at
its exit in ``steps`` equal risers. A straight stair is one piece from floor to floor (the last
step flush with the upper floor); a turning (L or U) stair, as mesh import finds them, is its
flights and the landings between them, consecutive pieces in climbing order (a landing: one
flat step). ``stair_height`` holds each piece's ground height per cell (the 2D sensor's stair
heights). Procedural buildings have straight stairs; ``stair_walls`` walls any of them.

How a stair shows in the 2D floor maps (both floors it joins):
  * its rectangle is free, NAVIGABLE and flagged STAIR on both floors;
  * a wall ring (``RING`` cells) surrounds it on both floors, open only at the entrance on the
    lower floor and only at the exit on the upper floor. On the upper floor the rectangle is the
    stairwell opening (a hole in the slab, filled by the steps below): the ring is its railing,
    so the opening is entered only from the exit, onto the stair;
  * a landing ``LANDING`` cells (1.0 m) deep and as wide as the ring is cleared in front of the
    open end, inside the building;
  * round the rest of the ring (both long sides and the closed end) a band ``SIDE`` cells
    (0.8 m) deep is either cleared or, line by line where the building's outline (or another
    stair's wall) comes within it, walled up to there: a passage beside a stair is at least
    0.8 m wide, or there is none. No free cell touches OUTSIDE (a wall stays between).
The agent's floor index switches where the ground is halfway up (``step_pose``): a straight
stair's midpoint, a turning stair's middle landing; there the map it plans on changes from the
lower floor's (exit end closed) to the upper floor's (exit end open). Where pieces overlap in plan
(stairs stacked in one stairwell) the agent is on the one whose ground is nearest its height.

Generation is numpy (not in the training loop): floors come from ``envs.procedural``, each
shifted so the building outlines share a centre; a stair's footprint (stair, ring, landings and
bands) is placed where its core (stair, ring and the open end's landing) is inside the building
on both floors and off the other stairs' footprints (bands may overlap bands), leaving a middle
floor room for the stair up from it; it is carved into both maps (``_carve``) and kept only if,
on both floors, every stair's landing there is in one component of the local planner's c-space
(``envs.world``: 0.1 m planner cells, obstacles dilated by the agent's radius rounded up to
planner cells, 4-connected) on every alignment of the planning window, together with the floor's
start, and the navigable space stays one component (at most 8% cut off). A place that fails is
redrawn (``tries`` per direction), then the upper floor, then the whole set of floors
(``attempts``), then FloorError. NAVIGABLE and EXPLORABLE are then recomputed with
``envs.floor``.
"""
import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from scipy import ndimage

from envs.floor import (AGENT_RADIUS, BLOCKED, CELL_SIZE, EXPLORABLE, NAVIGABLE, OCCUPIED,
                        OUTSIDE, Floor, FloorError, _shift_any, disk_offsets,
                        navigable_and_explorable)
from envs.procedural import PRESETS, generate_floor
from envs.pytree import pytree_dataclass
from envs.world import WorldConfig

STAIR = 16            # cell flag: a stair's footprint (free, NAVIGABLE on both floors it joins)
FLOOR_HEIGHT = 3.0    # m between floors
RISER = 0.17          # m, nominal step height (the count is rounded to fit the floor height)
TREAD = 0.25          # m per step along the run: 18 steps make a 4.5 m stair
STAIR_WIDTH = (1.0, 1.3)  # m
RING = 3              # cells of wall around a stair (0.15 m)
LANDING = 20          # cells clear in front of each short side (1.0 m): the open end's landing
SIDE = 16             # cells beside each long side (0.8 m): a passage this wide or none
SLAB = 0.1            # m, floor slab thickness (mesh only)
BANK = 16             # procedural floors drawn per attempt (one shape: one compile)
START_CLEAR_M = 1.0   # m from any stair for make_building's start (imported buildings)
CUT_OFF = 0.08        # largest fraction of a floor's navigable space a stair may cut off
PLAN_STRIDE = WorldConfig.plan_stride  # the local planner's cell, in map cells


@pytree_dataclass
class Building:
    cells: np.ndarray         # uint8 [F, M, M] Floor flags | STAIR
    floor_z: np.ndarray       # float32 [F] height of each floor (m)
    starts: np.ndarray        # int32 [F, 2] a NAVIGABLE cell (row, col) of each floor
    start_floor: np.ndarray   # int32 [] the floor the agent starts on
    n_floors: np.ndarray      # int32 [] floors in use (the rest is padding: all OUTSIDE)
    resolution: np.ndarray    # float32 [] m per cell
    origin: np.ndarray        # float32 [2] world (x, y) of cell (0, 0)'s corner
    stair_centre: np.ndarray  # float32 [S, 2] (x, y) m
    stair_axis: np.ndarray    # float32 [S, 2] unit vector from the entrance to the exit
    stair_length: np.ndarray  # float32 [S] m along the axis
    stair_width: np.ndarray   # float32 [S] m
    stair_floors: np.ndarray  # int32 [S, 2] (from, to): the lower and the upper floor
    stair_steps: np.ndarray   # int32 [S] risers
    stair_on: np.ndarray      # bool [S] False for padding
    stair_z: np.ndarray       # float32 [S, 2] ground height (m) at the entrance and the exit end
    stair_height: np.ndarray  # float16 [F, M, M] ground height (m) of the cells on a stair joining
                              # each floor (its piece's ramp at the cell centre), NaN elsewhere

    def floor(self, i) -> Floor:
        """Floor ``i`` as an ``envs.floor.Floor`` (for the 2D world; STAIR bits kept)."""
        o = np.asarray(self.origin)
        return Floor(cells=np.asarray(self.cells[i]), start=np.asarray(self.starts[i]),
                     resolution=np.float32(self.resolution),
                     origin=np.array([o[0], o[1], 0.0], np.float32))


def stair_ends(b):
    """(entrance, exit) [S, 2]: the midpoints of each stair's bottom and top short sides."""
    half = (np.asarray(b.stair_length) / 2)[:, None] * np.asarray(b.stair_axis)
    return np.asarray(b.stair_centre) - half, np.asarray(b.stair_centre) + half


def world_to_cell(b, xy):
    """Cell (row, col) holding world point(s) ``xy`` [..., 2]."""
    c = np.floor((np.asarray(xy) - np.asarray(b.origin)) / float(b.resolution)).astype(np.int32)
    return c[..., ::-1]


def rect_mask(centre, axis, length, width, origin, resolution, M):
    """bool [M, M]: cells whose centres lie on the rectangle (centre, unit axis, length, width)."""
    x = origin[0] + (np.arange(M) + 0.5) * resolution - centre[0]
    y = origin[1] + (np.arange(M) + 0.5) * resolution - centre[1]
    along = x[None, :] * axis[0] + y[:, None] * axis[1]
    across = -x[None, :] * axis[1] + y[:, None] * axis[0]
    return (np.abs(along) < length / 2) & (np.abs(across) < width / 2)


def stair_mask(b, s):
    """bool [M, M]: the cells of stair ``s``."""
    return rect_mask(b.stair_centre[s], b.stair_axis[s], b.stair_length[s], b.stair_width[s],
                     np.asarray(b.origin, np.float64), float(b.resolution), b.cells.shape[-1])


def stair_walls(pieces, lower, origin, resolution, M):
    """(stair, wall, opening) bool [M, M] of one stair on one of its floors; ``pieces`` its dicts
    (x, y, axis, length, width) in climbing order: one for a straight stair, flights and landings for a
    turning one. ``stair`` is their footprint (gaps of a few cells between consecutive pieces
    closed); a RING-cell railing walls it but at the end at this floor's height (the first
    piece's entrance on the lower floor, the last one's exit on the upper), and a divider stands
    between pieces that do not follow each other (a U stair's two flights), carved out of both:
    an agent steps onto the stair only at that end, never from a flight's side nor from one
    flight onto the other. ``opening`` is the open end's cells outside the footprint (kept free of
    the walls of a stair stacked above or below it in one stairwell)."""
    rect = lambda c, axis, length, width: rect_mask(np.asarray(c, float), np.asarray(axis, float),
                                                    length, width, origin, resolution, M)
    masks = [rect((st["x"], st["y"]), st["axis"], st["length"], st["width"]) for st in pieces]
    disk = lambda r: np.hypot(*np.mgrid[-r:r + 1, -r:r + 1]) <= r
    stair = masks[0].copy()
    for m0, m1 in zip(masks, masks[1:]):             # consecutive pieces meet (a scan leaves slivers)
        stair |= ndimage.binary_closing(m0 | m1, disk(2))
    near = [ndimage.binary_dilation(m, disk(RING)) for m in masks]
    divider = np.zeros_like(stair)
    for i in range(len(pieces)):
        for j in range(i + 2, len(pieces)):
            divider |= near[i] & near[j]
    e = 0 if lower else len(pieces) - 1
    end, t = pieces[e], RING * resolution
    axis = np.asarray(end["axis"], float)
    tip = np.array([end["x"], end["y"]], float) + (-1.0 if lower else 1.0) * axis * (end["length"] + t) / 2
    opening = rect(tip, axis, t + resolution, end["width"])          # not beside a flight it does not join
    opening &= ~np.any([near[j] for j in range(len(pieces)) if abs(j - e) >= 2] or [np.zeros_like(stair)], 0)
    wall = ndimage.binary_dilation(stair, disk(RING)) & ~stair & ~opening
    return stair & ~divider, wall | divider, opening


# ------------------------------------------------------------------------ agent motion (JAX)

def stair_coords(b, x, y):
    """Per stair: the distance along its axis from the entrance (m) and whether (x, y) is on it."""
    d = jnp.stack([x, y]) - b.stair_centre
    along = jnp.sum(d * b.stair_axis, -1) + b.stair_length / 2
    across = d[:, 0] * -b.stair_axis[:, 1] + d[:, 1] * b.stair_axis[:, 0]
    on = b.stair_on & (along >= 0) & (along <= b.stair_length) & (jnp.abs(across) <= b.stair_width / 2)
    return along, on


def _ramp(b, floor, x, y):
    """(on [S]: (x, y) lies on the piece and it joins ``floor``, ramp [S]: its ground height there,
    linear from stair_z's entrance height to its exit height)."""
    along, on = stair_coords(b, x, y)
    on &= (b.stair_floors[:, 0] == floor) | (b.stair_floors[:, 1] == floor)
    t = jnp.clip(along / b.stair_length, 0.0, 1.0)
    return on, b.stair_z[:, 0] + t * (b.stair_z[:, 1] - b.stair_z[:, 0])


def _piece(b, floor, x, y, z):
    """(on a piece, which, its ramp there) under (x, y) for an agent on ``floor`` at height ``z``
    (None: the floor's): of the pieces joining ``floor`` there, the one whose ramp is nearest z,
    so that in a stairwell with stairs stacked in plan the agent stays on the flight it walks."""
    on, ramp = _ramp(b, floor, x, y)
    z = b.floor_z[floor] if z is None else z
    i = jnp.argmin(jnp.where(on, jnp.abs(ramp - z), jnp.inf))
    return jnp.any(on), i, ramp[i]


def height_at(b, floor, x, y, z=None):
    """Height (m) of the ground under (x, y) for an agent on ``floor`` (at height ``z``; None: the
    floor's): the floor's height, or on a stair (a piece of one) joining ``floor`` its ramp
    (``_ramp``; of stacked pieces the nearest z, ``_piece``)."""
    if b.stair_on.shape[0] == 0:
        return b.floor_z[floor]
    on, _, ramp = _piece(b, floor, x, y, z)
    return jnp.where(on, ramp, b.floor_z[floor])


def step_pose(b, floor, x, y, yaw, z=None):
    """The agent, at height ``z`` (None: the floor's), moved to (x, y, yaw) on ``floor`` (the 2D
    planner's move, collision-checked on that floor's map): returns (pose (x, y, z, yaw) float32
    [4], floor index). On a stair the floor index is the stair's upper floor where the ground is
    at least halfway up from the lower floor's height to the upper's (a straight stair's upper
    half; a turning stair's from its middle landing), else its lower floor; z follows the stair
    (``height_at``: of pieces stacked in plan, the one nearest the agent's z)."""
    if b.stair_on.shape[0] == 0:
        return jnp.stack([x, y, b.floor_z[floor], yaw]).astype(jnp.float32), jnp.int32(floor)
    on, i, ramp = _piece(b, floor, x, y, z)
    f0, f1 = b.stair_floors[i, 0], b.stair_floors[i, 1]
    upper = ramp >= (b.floor_z[f0] + b.floor_z[f1]) / 2
    floor = jnp.where(on, b.stair_floors[i, upper.astype(jnp.int32)], floor)
    z = jnp.where(on, ramp, b.floor_z[floor])
    return jnp.stack([x, y, z, yaw]).astype(jnp.float32), floor.astype(jnp.int32)


# ------------------------------------------------------------------------------- generation

@functools.partial(jax.jit, static_argnums=(1, 2))
def _floors(keys, preset, M):
    return jax.vmap(lambda k: generate_floor(k, preset, M))(keys)


def _rng(key_or_seed):
    if isinstance(key_or_seed, (int, np.integer)):
        return np.random.default_rng(int(key_or_seed))
    k = key_or_seed
    if jnp.issubdtype(k.dtype, jax.dtypes.prng_key):
        k = jax.random.key_data(k)
    return np.random.default_rng(np.asarray(k).ravel().tolist())


def _shift(cells, start, dr, dc):
    """Move a floor map by (dr, dc) cells (OUTSIDE comes in), clamped to keep a 2-cell margin."""
    M = cells.shape[0]
    rr, cc = np.nonzero((cells & OUTSIDE) == 0)
    dr = int(np.clip(dr, 2 - rr.min(), M - 3 - rr.max()))
    dc = int(np.clip(dc, 2 - cc.min(), M - 3 - cc.max()))
    out = np.full_like(cells, OUTSIDE)
    src = cells[max(0, -dr):M - max(0, dr), max(0, -dc):M - max(0, dc)]
    out[max(0, dr):M - max(0, -dr), max(0, dc):M - max(0, -dc)] = src
    return out, np.array([start[0] + dr, start[1] + dc], np.int32)


def _footprint(length, width):
    """Codes of a stair's footprint in its own frame [along, across], entrance at along = 0."""
    A, W = 2 * (LANDING + RING) + length, width + 2 * (RING + SIDE)
    code = np.zeros((A, W), np.uint8)
    a0, w0, w1 = LANDING + RING, SIDE + RING, SIDE + RING + width   # the stair's first row, columns
    code[:, :SIDE], code[:, W - SIDE:] = 7, 8          # side bands (their corners too)
    code[:LANDING, SIDE:W - SIDE] = 5                  # entrance end: landing below, band above
    code[A - LANDING:, SIDE:W - SIDE] = 6              # exit end: band below, landing above
    code[LANDING:A - LANDING, SIDE:W - SIDE] = 2       # ring (a wall on both floors)
    code[a0:a0 + length, w0:w1] = 1                    # the stair
    code[LANDING:a0, w0:w1] = 3                        # entrance opening (open on the lower floor)
    code[a0 + length:A - LANDING, w0:w1] = 4           # exit opening (open on the upper floor)
    return code


_ORIENT = {(1, 0): lambda c: c.T, (-1, 0): lambda c: c[::-1].T,
           (0, 1): lambda c: c, (0, -1): lambda c: c[::-1]}   # axis (x, y) -> frame [row, col]
_UNORIENT = {(1, 0): lambda g: g.T, (-1, 0): lambda g: g.T[::-1],
             (0, 1): lambda g: g, (0, -1): lambda g: g[::-1]}  # the inverse (numpy views)
_FREE = {0: (1, 3, 5), 1: (1, 4, 6)}                   # codes carved free on the lower / upper floor
_WALL = {0: (2, 4), 1: (2, 3)}
_LANDING = {0: 5, 1: 6}                                # the open end's landing
_INSIDE = {0: (1, 2, 3, 4, 5), 1: (1, 2, 3, 4, 6)}     # codes that must lie inside the building


def _band_lines(a, side):
    """The lines of a stair's bands in ``a`` (its cells in the stair's frame with a 1-cell margin,
    [A + 2, W + 2]) on the lower (``side`` 0) or upper floor, as views [lines, SIDE + 1]: each row
    runs out from the ring across a long side, or along the axis past the closed end; its last
    cell lies just past the band."""
    A, W = a.shape[0] - 2, a.shape[1] - 2
    across = slice(SIDE + 1, W - SIDE + 1)             # the ring's columns
    closed = (a[A - LANDING + 1:A - LANDING + SIDE + 2, across],   # the exit end, below
              a[LANDING:LANDING - SIDE - 1:-1, across])[side]      # the entrance end, above
    return a[1:A + 1, SIDE::-1], a[1:A + 1, W - SIDE + 1:], closed.T


def _carve(ext, code, side, locked):
    """Carve one floor's part of a stair footprint, in place: ``ext`` is the floor's cells under
    the footprint in the stair's frame [along, across] with a 1-cell margin (a view, [A + 2, W + 2];
    the margin is read, never written), ``side`` 0 for the lower floor, 1 for the upper, and
    ``locked`` (bool, same shape) the cells of other stairs' footprints, never written.

    The stair, the open end's opening and its landing are cleared, the ring and the closed end's
    opening become wall. Each band round the ring (both long sides and the closed end, SIDE deep)
    is handled line by line out from the ring: a line that meets OUTSIDE, or a blocked cell of
    another stair's footprint, within the band or just past it is walled up to there (the ring
    flush with the outline or with the other stair's wall), any other line is cleared. So every
    passage left beside the ring is at least SIDE cells wide. Last, a free cell touching OUTSIDE
    becomes wall, as in the procedural floors (a wall always separates the inside from the
    outside)."""
    A, W = code.shape
    win, lock = ext[1:-1, 1:-1], locked[1:-1, 1:-1]
    win[np.isin(code, _FREE[side])] &= ~np.uint8(OCCUPIED)
    win[np.isin(code, _WALL[side])] |= OCCUPIED
    win[code == 1] |= STAIR
    for band, held in zip(_band_lines(ext, side), _band_lines(locked, side)):
        stop = ((band & OUTSIDE) > 0) | (held & ((band & BLOCKED) > 0))
        k = np.where(stop.any(1), stop.argmax(1), -1)[:, None]
        i = np.arange(SIDE + 1)[None, :]
        band[(i < k) & ~held] |= OCCUPIED
        band[(k < 0) & (i < SIDE) & ~held] &= ~np.uint8(OCCUPIED)
    out = (ext & OUTSIDE) > 0
    near = np.zeros((A, W), bool)
    for dr in (0, 1, 2):
        for dc in (0, 1, 2):
            near |= out[dr:A + dr, dc:W + dc]
    win[near & ~lock & ((win & BLOCKED) == 0)] |= OCCUPIED


def _component(cells, seed, radius_cells):
    """(navigable, explorable, cut-off fraction of the free space the agent fits in)."""
    free = (cells & BLOCKED) == 0
    cspace = ~_shift_any(~free, disk_offsets(radius_cells))
    nav, exp = navigable_and_explorable(free, seed, radius_cells)
    return nav, exp, 1.0 - nav.sum() / max(cspace.sum(), 1)


def plan_cspace(blocked, stride, offsets, shift=(0, 0)):
    """bool [ceil(M / stride)] ** 2: the cells the local planner (``envs.world``) may use, on a
    grid of ``stride`` x ``stride`` map cells shifted by ``shift`` cells (the planning window's
    alignment: its top-left cell mod stride): ``blocked`` max-pooled, dilated by ``offsets``
    (the agent's disk in planner cells) and inverted. The planner's field moves between
    4-neighbours, so its reachable sets are this mask's 4-connected components."""
    M0, M1 = blocked.shape
    pad = ((shift[0], -(M0 + shift[0]) % stride), (shift[1], -(M1 + shift[1]) % stride))
    b = np.pad(blocked, pad, constant_values=True)
    pooled = b.reshape(b.shape[0] // stride, stride, b.shape[1] // stride, stride).any(axis=(1, 3))
    return ~_shift_any(pooled, offsets)


def plan_offsets(agent_radius=AGENT_RADIUS, stride=PLAN_STRIDE, resolution=CELL_SIZE):
    """The planner's disk: the agent's radius rounded up to whole planner cells (as ``World``)."""
    return disk_offsets(math.ceil(agent_radius / (resolution * stride)))


def _coarse_reach(cells, seed, points, stride, offsets):
    """Whether the cells ``points`` (row, col) are connected to each other in the local planner's
    c-space (``plan_cspace``; every STAIR cell blocked) on every window alignment, and whether
    the agent at ``seed`` reaches them too (the planner frees the agent's own planner cell and
    its 8 neighbours): (points ok, seed ok)."""
    blocked = (cells & (BLOCKED | STAIR)) > 0
    seed_ok = True
    near = np.ones((5, 5), bool)
    near[[0, 0, -1, -1], [0, -1, 0, -1]] = False       # 3 x 3 cells and their 4-neighbours
    for shift in np.ndindex(stride, stride):
        labels, _ = ndimage.label(plan_cspace(blocked, stride, offsets, shift))
        q = lambda p: ((p[0] + shift[0]) // stride, (p[1] + shift[1]) // stride)
        comp = {int(labels[q(p)]) for p in points}
        if len(comp) != 1 or 0 in comp:
            return False, False
        r, c = q(seed)
        around = np.pad(labels, 2)[r:r + 5, c:c + 5]
        seed_ok &= bool(np.any(around[near] == comp.pop()))
    return True, seed_ok


def _clear_windows(bad, h, w):
    """bool [M - h + 1, M - w + 1]: top-left cells of h x w windows with no ``bad`` cell."""
    ii = np.pad(np.cumsum(np.cumsum(bad, 0), 1), ((1, 0), (1, 0)))
    return (ii[h:, w:] - ii[:-h, w:] - ii[h:, :-w] + ii[:-h, :-w]) == 0


def _windows(cells, core_res, box_res, code, side):
    """bool [M - h + 1, M - w + 1]: top-left cells where the footprint ``code`` [h, w] (oriented)
    fits on a floor as its lower (``side`` 0) or upper floor: the core (codes ``_INSIDE``) with a
    1-cell margin inside the building and off the earlier footprints ``box_res``, the whole
    footprint with a 1-cell margin off the earlier cores ``core_res``."""
    h, w = code.shape
    ok = True
    for part, bad in ((np.isin(code, _INSIDE[side]), ((cells & OUTSIDE) > 0) | box_res),
                      (code > 0, core_res)):
        rr, cc = np.nonzero(part)                     # its bounding box and a 1-cell margin
        win = _clear_windows(np.pad(bad, 1, constant_values=True),
                             rr.max() - rr.min() + 3, cc.max() - cc.min() + 3)
        ok = ok & win[rr.min():, cc.min():][:cells.shape[0] - h + 1, :cells.shape[1] - w + 1]
    return ok


def _place_stair(rng, cells, seeds, must, lo, axis, length, width, reserved, radius_cells, tries,
                 stride=PLAN_STRIDE, offsets=None, room_above=None):
    """Carve one stair between floors lo and lo + 1 into a copy of ``cells``: (cells, per-floor
    (seed, landings that must stay reachable), stair rect, (r0, c0, oriented footprint codes)), or
    None if none of ``tries`` places keeps the floors whole and every stair reachable (``must``:
    floor -> the landings of the stairs placed so far; ``reserved``: (core, box) bool [F, M, M],
    the earlier stairs' cores, see below, and whole footprints).

    A place needs, on each floor, the core (stair, ring and the open end's landing, with a 1-cell
    margin) inside the building and off the earlier footprints, and the whole footprint off the
    earlier cores: bands may overlap bands. After carving (``_carve``), on both floors: every
    landing there (this stair's and the earlier ones') is in one component of the local
    planner's c-space on every window alignment (``_coarse_reach``); the floor's seed reaches it
    too, else the new landing becomes the seed; and the NAVIGABLE component of the seed holds the
    landings and this stair's middle and cuts off at most CUT_OFF of the free space the agent fits
    in. With ``room_above`` (frame codes of the next stair up, at its widest), the upper floor must
    still have a place for it as its lower floor (else a middle floor often has room for one
    stair only, and the building is redrawn)."""
    offsets = plan_offsets(radius_cells * CELL_SIZE, stride) if offsets is None else offsets
    core_res, box_res = reserved
    frame = _footprint(length, width)
    code = _ORIENT[axis](frame)
    h, w = code.shape
    ok = _windows(cells[lo], core_res[lo], box_res[lo], code, 0) \
        & _windows(cells[lo + 1], core_res[lo + 1], box_res[lo + 1], code, 1)
    pr, pc = np.nonzero(ok)
    for k in rng.permutation(pr.size)[:tries]:
        r0, c0 = pr[k], pc[k]
        new, out = cells.copy(), {}
        for side, f in ((0, lo), (1, lo + 1)):
            padded = np.pad(new[f], 1, constant_values=OUTSIDE)
            locked = np.pad(box_res[f], 1)
            view = lambda a: _UNORIENT[axis](a[r0:r0 + h + 2, c0:c0 + w + 2])
            _carve(view(padded), frame, side, view(locked))
            new[f] = padded[1:-1, 1:-1]
            land = tuple(np.argwhere(code == _LANDING[side]).mean(0).astype(int) + (r0, c0))
            mid = tuple(np.argwhere(code == 1).mean(0).astype(int) + (r0, c0))
            landings = must.get(f, []) + [land]
            sr, sc = seeds[f]
            keep = (new[f, sr, sc] & BLOCKED) == 0 and not (r0 <= sr < r0 + h and c0 <= sc < c0 + w)
            reach, seed_reaches = _coarse_reach(new[f], (sr, sc), landings, stride, offsets)
            if not reach:
                break
            seed = (sr, sc) if keep and seed_reaches else land
            nav, _, lost = _component(new[f], seed, radius_cells)
            if lost > CUT_OFF or not all(nav[t] for t in landings + [mid]):
                break
            out[f] = (np.asarray(seed, np.int32), landings)
        else:
            if room_above is not None:                 # the floor above can still take a stair up
                core, box = core_res[lo + 1].copy(), box_res[lo + 1].copy()
                core[r0:r0 + h, c0:c0 + w] |= np.isin(code, _INSIDE[1])
                box[r0:r0 + h, c0:c0 + w] = True
                if not any(_windows(new[lo + 1], core, box, _ORIENT[a](room_above), 0).any()
                           for a in _ORIENT):
                    continue
            rr, cc = np.nonzero(code == 1)
            return new, out, (r0 + rr.min(), r0 + rr.max() + 1, c0 + cc.min(), c0 + cc.max() + 1), \
                (r0, c0, code)
    return None


def _try_building(rng, F, preset, M, floor_height, p_two_stairs, radius_cells, tries, stride,
                  offsets):
    """One attempt: (cells, seeds, stairs), or None if a pair of floors found no stair place."""
    keys = jax.random.split(jax.random.PRNGKey(int(rng.integers(2**31))), BANK)
    bank = _floors(keys, preset, M)
    bank_cells, bank_starts = np.asarray(bank.cells), np.asarray(bank.start)
    centre = lambda c: np.argwhere((c & OUTSIDE) == 0).mean(0)
    c0 = centre(bank_cells[0])

    def take(i):
        dr, dc = np.round(c0 - centre(bank_cells[i])).astype(int)
        return _shift(bank_cells[i], bank_starts[i], dr, dc)

    floors = [take(i) for i in range(F)]
    cells = np.stack([f[0] for f in floors])
    seeds = {i: f[1] for i, f in enumerate(floors)}
    must = {}
    reserved = np.zeros((2, F, M, M), bool)          # the stairs' cores, their whole footprints
    n_steps = max(1, int(round(floor_height / RISER)))
    length = int(round(n_steps * TREAD / CELL_SIZE))
    room_above = _footprint(length, int(round(STAIR_WIDTH[1] / CELL_SIZE)))
    stairs, spare = [], F
    for lo in range(F - 1):
        for k in range(2 if rng.random() < p_two_stairs else 1):
            got = None
            while got is None:
                width = int(round(rng.uniform(*STAIR_WIDTH) / CELL_SIZE))
                for a in rng.permutation(len(_ORIENT)):
                    axis = list(_ORIENT)[a]
                    got = _place_stair(rng, cells, seeds, must, lo, axis, length, width, reserved,
                                       radius_cells, tries, stride, offsets,
                                       room_above if lo + 2 < F else None)
                    if got is not None:
                        break
                if got is not None or k > 0:           # a second stair is optional
                    break
                if spare == BANK:
                    return None
                (cells[lo + 1], seeds[lo + 1]), spare = take(spare), spare + 1  # another upper floor
            if got is None:
                continue
            cells, out, (r0, r1, c0_, c1), (br0, bc0, code) = got
            for f, (seed, targets) in out.items():
                seeds[f], must[f] = seed, targets
            for side in (0, 1):
                box = (lo + side, slice(br0, br0 + code.shape[0]), slice(bc0, bc0 + code.shape[1]))
                reserved[0][box] |= np.isin(code, _INSIDE[side])
                reserved[1][box] = True
            along_y = axis[1] != 0
            stairs.append(dict(x=(c0_ + c1) / 2 * CELL_SIZE, y=(r0 + r1) / 2 * CELL_SIZE, axis=axis,
                               length=((r1 - r0) if along_y else (c1 - c0_)) * CELL_SIZE,
                               width=((c1 - c0_) if along_y else (r1 - r0)) * CELL_SIZE,
                               floors=(lo, lo + 1), steps=n_steps))
    return cells, seeds, stairs


def _stair_fields(stairs, floor_z):
    """Building's stair_* arrays from dicts x, y, axis, length, width, floors, steps and, for a
    piece of a turning stair, z (heights at its two ends; default its floors' heights)."""
    col = lambda k, dt, shape=(): np.array([s[k] for s in stairs], dt).reshape((len(stairs),) + shape)
    z = [s.get("z", [floor_z[f] for f in s["floors"]]) for s in stairs]
    return dict(stair_centre=np.stack([col("x", np.float32), col("y", np.float32)], -1),
                stair_axis=col("axis", np.float32, (2,)), stair_length=col("length", np.float32),
                stair_width=col("width", np.float32), stair_floors=col("floors", np.int32, (2,)),
                stair_steps=col("steps", np.int32), stair_on=np.ones(len(stairs), bool),
                stair_z=np.array(z, np.float32).reshape(len(stairs), 2))


def generate_building(key_or_seed, n_floors=None, preset="small", M=None, *,
                      floor_height=FLOOR_HEIGHT, p_two_stairs=0.3, p_start_above=0.35,
                      agent_radius=AGENT_RADIUS, plan_stride=PLAN_STRIDE, tries=12,
                      attempts=8) -> Building:
    """A procedural building (numpy arrays), deterministic in ``key_or_seed`` (int or PRNG key).

    ``n_floors`` 2-4 (drawn when None); each floor is a procedural ``preset`` plan drawn on the
    preset's own grid and centred in an M x M one (default the preset's M) padded with OUTSIDE,
    the origin moving accordingly (as ``envs.floor.make_floor``): a key gives one building, in
    world coordinates, on every grid at least that large (a smaller M shrinks the plans). Floor
    i+1 is reached from floor i by one stair, or by two with probability ``p_two_stairs``; with
    probability ``p_start_above`` the agent starts on a floor above the ground floor, so a stair
    goes down from its start floor. A floor pair where no stair fits (``tries`` places per
    direction) swaps the upper floor for a fresh one; after ``attempts`` fresh sets of floors,
    FloorError. Every stair end is reachable by the local planner of cells ``plan_stride`` x
    0.05 m for an agent of ``agent_radius`` (module docstring).
    """
    rng = _rng(key_or_seed)
    M = M or PRESETS[preset].default_M
    G = min(M, PRESETS[preset].default_M)              # the grid the plans are drawn on
    F = int(n_floors or rng.integers(2, 5))
    if not 1 <= F <= BANK // 2:
        raise FloorError(f"generate_building: n_floors is {F}; expected 1 to {BANK // 2}")
    radius_cells = agent_radius / CELL_SIZE
    offsets = plan_offsets(agent_radius, plan_stride)
    for _ in range(attempts):
        got = _try_building(rng, F, preset, G, floor_height, p_two_stairs, radius_cells, tries,
                            plan_stride, offsets)
        if got is not None:
            break
    else:
        raise FloorError(f"generate_building({key_or_seed!r}): no place for the stairs in "
                         f"{attempts} sets of {preset} floors (M={M}); expected a larger M or preset")
    cells, seeds, stairs = got
    for f in range(F):                                 # final flags of every floor
        nav, exp, _ = _component(cells[f], seeds[f], radius_cells)
        cells[f] &= np.uint8(BLOCKED | STAIR)
        cells[f] |= np.where(nav, NAVIGABLE, 0).astype(np.uint8)
        cells[f] |= np.where(exp, EXPLORABLE, 0).astype(np.uint8)
    a = (M - G) // 2
    cells = np.pad(cells, ((0, 0), (a, M - G - a), (a, M - G - a)), constant_values=OUTSIDE)
    start_floor = int(rng.integers(1, F)) if F > 1 and rng.random() < p_start_above else 0
    floor_z = (np.arange(F) * floor_height).astype(np.float32)
    return _with_stair_height(Building(
        cells=cells, floor_z=floor_z, starts=np.stack([seeds[f] for f in range(F)]).astype(np.int32) + a,
        start_floor=np.int32(start_floor), n_floors=np.int32(F), resolution=np.float32(CELL_SIZE),
        origin=np.full(2, -a * CELL_SIZE, np.float32), **_stair_fields(stairs, floor_z), stair_height=None))


def make_building(cells, floor_z, stairs=(), *, resolution=CELL_SIZE, origin=(0.0, 0.0),
                  start_floor=0, agent_radius=AGENT_RADIUS) -> Building:
    """A Building from per-floor cells (uint8 [F, M, M] with OCCUPIED / OUTSIDE / STAIR set) and
    stairs (dicts x, y, axis, length, width, floors, steps). Each floor's NAVIGABLE component is
    its largest one, seeded (the floor's start) at the cell of it nearest its centroid that lies
    at least START_CLEAR_M from any stair (a start on a stair would begin the episode climbing);
    failing that, off the stairs; failing that, anywhere in it."""
    cells = np.array(cells, np.uint8) & np.uint8(BLOCKED | STAIR)
    radius_cells = agent_radius / resolution
    starts = []
    for f in range(cells.shape[0]):
        free = (cells[f] & BLOCKED) == 0
        cspace = ~_shift_any(~free, disk_offsets(radius_cells))
        labels, n = ndimage.label(cspace, structure=np.ones((3, 3), bool))
        if n == 0:
            raise FloorError(f"make_building: floor {f} has no free cell the agent fits in "
                             f"(radius {agent_radius} m)")
        rr, cc = np.nonzero(labels == np.argmax(np.bincount(labels.ravel())[1:]) + 1)
        stair = (cells[f] & STAIR) > 0
        clear = ndimage.distance_transform_edt(~stair)[rr, cc] * resolution if stair.any() \
            else np.full(rr.shape, np.inf)
        for ok in (clear >= START_CLEAR_M, clear > 0, np.ones_like(clear, bool)):
            if ok.any():
                break
        i = np.argmin(np.where(ok, (rr - rr.mean()) ** 2 + (cc - cc.mean()) ** 2, np.inf))
        starts.append((rr[i], cc[i]))
        nav, exp = navigable_and_explorable(free, starts[-1], radius_cells)
        cells[f] |= np.where(nav, NAVIGABLE, 0).astype(np.uint8) | np.where(exp, EXPLORABLE, 0).astype(np.uint8)
    return _with_stair_height(Building(
        cells=cells, floor_z=np.asarray(floor_z, np.float32), starts=np.array(starts, np.int32),
        start_floor=np.int32(start_floor), n_floors=np.int32(cells.shape[0]),
        resolution=np.float32(resolution), origin=np.asarray(origin, np.float32),
        **_stair_fields(stairs, floor_z), stair_height=None))


def _with_stair_height(b) -> Building:
    """``b`` with its stair_height map: each piece's ramp (``height_at``) at its cells' centres on
    both floors it joins (where pieces overlap, the first nearest that floor's height)."""
    F, M = b.cells.shape[:2]
    h = np.full((F, M, M), np.nan, np.float32)
    res, o = float(b.resolution), np.asarray(b.origin, np.float64)
    x = o[0] + (np.arange(M) + 0.5) * res
    y = o[1] + (np.arange(M) + 0.5) * res
    for s in range(len(b.stair_on)):
        along = (x[None, :] - b.stair_centre[s, 0]) * b.stair_axis[s, 0] + \
            (y[:, None] - b.stair_centre[s, 1]) * b.stair_axis[s, 1] + b.stair_length[s] / 2
        t = np.clip(along / b.stair_length[s], 0.0, 1.0)
        ramp = b.stair_z[s, 0] + t * (b.stair_z[s, 1] - b.stair_z[s, 0])
        on = stair_mask(b, s)
        for f in b.stair_floors[s]:
            z = b.floor_z[f]
            h[f] = np.where(on & ~(np.abs(h[f] - z) <= np.abs(ramp - z)), ramp, h[f])
    return dataclasses.replace(b, stair_height=h.astype(np.float16))


def pad_building(b, n_floors, n_stairs) -> Building:
    """Pad to ``n_floors`` floors (all OUTSIDE, a storey apart) and ``n_stairs`` stairs (off), so
    buildings stack into one batch (``jax.tree.map(np.stack, ...)``)."""
    F, S = b.cells.shape[0], b.stair_on.shape[0]
    if F > n_floors or S > n_stairs:
        raise FloorError(f"pad_building: building has {F} floors and {S} stairs; expected at most "
                         f"{n_floors} and {n_stairs}")
    pf, ps = n_floors - F, n_stairs - S
    top = b.floor_z[-1] if F else 0.0
    pad = lambda x, n, v=0: np.concatenate([x, np.full((n,) + x.shape[1:], v, x.dtype)])
    return Building(
        cells=pad(b.cells, pf, OUTSIDE),
        floor_z=np.concatenate([b.floor_z, top + FLOOR_HEIGHT * np.arange(1, pf + 1)]).astype(np.float32),
        starts=pad(b.starts, pf), start_floor=b.start_floor, n_floors=b.n_floors,
        resolution=b.resolution, origin=b.origin,
        stair_centre=pad(b.stair_centre, ps), stair_axis=pad(b.stair_axis, ps, 1.0),
        stair_length=pad(b.stair_length, ps, 1.0), stair_width=pad(b.stair_width, ps),
        stair_floors=pad(b.stair_floors, ps), stair_steps=pad(b.stair_steps, ps, 1),
        stair_on=pad(b.stair_on, ps, False), stair_z=pad(b.stair_z, ps),
        stair_height=pad(b.stair_height, pf, np.nan))


def stack_buildings(buildings) -> Building:
    """One batch (leading axis) of buildings padded to the largest floor and stair counts."""
    F = max(b.cells.shape[0] for b in buildings)
    S = max(b.stair_on.shape[0] for b in buildings)
    padded = [pad_building(b, F, S) for b in buildings]
    return jax.tree.map(lambda *x: np.stack(x), *padded)


# ------------------------------------------------------------------------------------ meshes

def merge_rects(mask):
    """A bool mask as disjoint rectangles (r0, r1, c0, c1): row runs merged down the rows."""
    rects, open_ = [], {}
    for r in range(mask.shape[0] + 1):
        row = np.concatenate([[False], mask[r] if r < mask.shape[0] else [], [False]]).astype(np.int8)
        d = np.diff(row)
        runs = set(zip(np.nonzero(d == 1)[0], np.nonzero(d == -1)[0]))
        for run in list(open_):
            if run not in runs:
                rects.append((open_.pop(run), r) + run)
        for run in runs - open_.keys():
            open_[run] = r
    return rects


def building_boxes(b):
    """Every box of the building: (centre [N, 3], half size [N, 3], yaw [N], group [N]); group 0
    walls (OCCUPIED cells, floor to the slab above), 1 floor slabs (holes over stairs),
    2 stair steps. Uses floors < n_floors and stairs that are on."""
    F, res, o = int(b.n_floors), float(b.resolution), np.asarray(b.origin, np.float64)
    z = np.asarray(b.floor_z, np.float64)
    storey = np.diff(z[:F]) if F > 1 else np.array([FLOOR_HEIGHT])
    storey = np.append(storey, storey[-1])
    on = np.nonzero(b.stair_on)[0]
    boxes = []

    def cell_box(rect, z0, z1, group):
        r0, r1, c0, c1 = rect
        boxes.append(((o[0] + (c0 + c1) / 2 * res, o[1] + (r0 + r1) / 2 * res, (z0 + z1) / 2),
                      ((c1 - c0) * res / 2, (r1 - r0) * res / 2, (z1 - z0) / 2), 0.0, group))

    for f in range(F):
        cells = np.asarray(b.cells[f])
        for rect in merge_rects((cells & OCCUPIED) > 0):
            cell_box(rect, z[f], z[f] + storey[f] - SLAB, 0)
        slab = (cells & OUTSIDE) == 0
        for s in on:
            if b.stair_floors[s, 1] == f:
                slab &= ~stair_mask(b, s)
        for rect in merge_rects(slab):
            cell_box(rect, z[f] - SLAB, z[f], 1)
    for s in on:
        f0, n = b.stair_floors[s, 0], int(b.stair_steps[s])
        ax, L, W = np.asarray(b.stair_axis[s], np.float64), float(b.stair_length[s]), float(b.stair_width[s])
        (z0, z1), run = np.asarray(b.stair_z[s], np.float64), L / n
        yaw = float(np.arctan2(ax[1], ax[0]))
        for k in range(n):
            a = -L / 2 + (k + 0.5) * run
            top = z0 + (k + 1) * (z1 - z0) / n
            xy = np.asarray(b.stair_centre[s], np.float64) + a * ax
            boxes.append(((xy[0], xy[1], (z[f0] + top) / 2), (run / 2, W / 2, (top - z[f0]) / 2),
                          yaw, 2))
    centre, half, yaw, group = zip(*boxes)
    return (np.array(centre), np.array(half), np.array(yaw), np.array(group, np.int32))


GROUP_NAMES = ("walls", "floors", "stairs")
GROUP_RGBA = ((0.75, 0.75, 0.72, 1.0), (0.55, 0.45, 0.35, 1.0), (0.9, 0.3, 0.2, 1.0))


def _yaw_matrix(yaw):
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def building_mesh(b):
    """A trimesh.Scene of three meshes, ``walls``, ``floors`` and ``stairs`` (z up, metres)."""
    import trimesh
    centre, half, yaw, group = building_boxes(b)
    scene = trimesh.Scene()
    for g, name in enumerate(GROUP_NAMES):
        parts = []
        for i in np.nonzero(group == g)[0]:
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = _yaw_matrix(yaw[i]), centre[i]
            parts.append(trimesh.creation.box(extents=2 * half[i], transform=T))
        if parts:
            mesh = trimesh.util.concatenate(parts)
            mesh.visual.face_colors = (np.array(GROUP_RGBA[g]) * 255).astype(np.uint8)
            scene.add_geometry(mesh, geom_name=name)
    return scene


Y_UP = np.array([[1, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0], [0, 0, 0, 1]], float)  # z-up -> y-up


def export_building(b, path):
    """Write the building's mesh: GLB (y up, as glTF specifies), OBJ or PLY (z up)."""
    scene = building_mesh(b)
    path = str(path)
    if path.lower().endswith((".glb", ".gltf")):
        scene.apply_transform(Y_UP)
        scene.export(path)
    else:
        scene.to_mesh().export(path)
    return path


# --------------------------------------------------------------------------------- MJX scene

@pytree_dataclass
class SceneArrays:
    """The per-building arrays of an MJX scene (vmap over a leading axis for a batch)."""
    geom_size: jnp.ndarray   # float32 [G, 3] box half sizes
    geom_xpos: jnp.ndarray   # float32 [G, 3] box centres
    geom_xmat: jnp.ndarray   # float32 [G, 3, 3] box orientations
    geom_label: jnp.ndarray  # int32 [G] 0 padding, 1 wall, 2 floor, 3 stair


LABEL_NONE, LABEL_WALL, LABEL_FLOOR, LABEL_STAIR = 0, 1, 2, 3
PAD_POS = (0.0, 0.0, -1.0e4)   # padding boxes: tiny and far below, never within a sensor's range


def mjx_scene(b, max_geoms=None):
    """(mujoco.MjModel, SceneArrays) of the building's boxes, padded to ``max_geoms`` boxes.

    Geom groups: walls 0, floors 1, stairs 2 (label = group + 1). Buildings padded to the same
    ``max_geoms`` share one model's static shapes: ``envs.depth`` uses any one of their models
    with each building's SceneArrays (geom_xpos / geom_xmat are written into the Data directly,
    the scene being static)."""
    import mujoco
    centre, half, yaw, group = building_boxes(b)
    n = len(group)
    G = max_geoms or n
    if n > G:
        raise FloorError(f"mjx_scene: building has {n} boxes; max_geoms is {G} (expected >= {n})")
    mats = "".join(f'<material name="{g}" rgba="{" ".join(map(str, c))}"/>'
                   for g, c in zip(GROUP_NAMES, GROUP_RGBA))
    geoms = []
    for i in range(G):
        if i < n:
            num = lambda v: " ".join(f"{float(x):.9g}" for x in v)
            q = (np.cos(yaw[i] / 2), 0, 0, np.sin(yaw[i] / 2))
            g = int(group[i])
            geoms.append(f'<geom type="box" pos="{num(centre[i])}" size="{num(half[i])}" '
                         f'quat="{num(q)}" group="{g}" material="{GROUP_NAMES[g]}"/>')
        else:
            geoms.append(f'<geom type="box" pos="{PAD_POS[0]} {PAD_POS[1]} {PAD_POS[2]}" '
                         f'size="0.001 0.001 0.001" group="3" material="walls"/>')
    xml = (f'<mujoco model="building"><asset>{mats}</asset><worldbody>{"".join(geoms)}'
           f'</worldbody></mujoco>')
    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    label = np.zeros(G, np.int32)
    label[:n] = group + 1
    return m, SceneArrays(geom_size=m.geom_size.astype(np.float32),
                          geom_xpos=d.geom_xpos.astype(np.float32),
                          geom_xmat=d.geom_xmat.reshape(G, 3, 3).astype(np.float32),
                          geom_label=label)
