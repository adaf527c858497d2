"""A floor: ground-truth occupancy at the project's cell size, as plain arrays.

Everything a floor needs is carried in one ``uint8`` array of cell flags (so thousands of floors of
different shapes batch together, padded to the global map size M) plus its start cell, resolution
and world origin. Array rows grow with world y, columns with world x; cell (r, c) covers
``origin + ([c, r] + [0, 1)) * resolution``.

Cell flags (bits of ``Floor.cells``):
  OCCUPIED    a wall, furniture or anything the sensor's rays stop at
  OUTSIDE     outside the building, unknown in the source map, or padding (also stops rays)
  EXPLORABLE  a free cell reachable from the start at the agent's radius: the denominator of CR
  NAVIGABLE   a cell where the agent's centre may stand: the free space eroded by the agent's
              radius, in the start's 8-connected component (collision and start sampling use it)
"""
import numpy as np
import jax.numpy as jnp

from envs.pytree import pytree_dataclass

OCCUPIED, OUTSIDE, EXPLORABLE, NAVIGABLE = 1, 2, 4, 8
BLOCKED = OCCUPIED | OUTSIDE

CELL_SIZE = 0.05      # m per cell (paper VI-B: 0.05 m)
AGENT_RADIUS = 0.18   # m


@pytree_dataclass
class Floor:
    cells: jnp.ndarray       # uint8 [M, M] flags above
    start: jnp.ndarray       # int32 [2] start cell (row, col); NAVIGABLE
    resolution: jnp.ndarray  # float32 [] metres per cell
    origin: jnp.ndarray      # float32 [3] world (x, y, yaw) of cell (0, 0)'s corner

    @property
    def size(self):
        return self.cells.shape[-1]


def disk_offsets(radius_cells):
    """Integer offsets (dr, dc) of the cells whose centres lie within ``radius_cells``."""
    r = int(np.floor(radius_cells))
    d = np.arange(-r, r + 1)
    dr, dc = np.meshgrid(d, d, indexing="ij")
    keep = dr**2 + dc**2 <= radius_cells**2 + 1e-9
    return np.stack([dr[keep], dc[keep]], axis=1)


def _shift_any(mask, offsets):
    """OR of ``mask`` shifted by each offset (numpy; dilation with that footprint)."""
    out = np.zeros_like(mask)
    h, w = mask.shape
    for dr, dc in offsets:
        src = mask[max(0, -dr):h - max(0, dr), max(0, -dc):w - max(0, dc)]
        out[max(0, dr):h - max(0, -dr), max(0, dc):w - max(0, -dc)] |= src
    return out


def navigable_and_explorable(free, start, radius_cells):
    """numpy reference: (navigable, explorable) masks of a free-space mask and a start cell.

    navigable  = the 8-connected component of the start in free space eroded by the agent's disk;
    explorable = free cells the agent's disk covers from some navigable cell.
    """
    from scipy import ndimage

    offsets = disk_offsets(radius_cells)
    cspace = ~_shift_any(~free, offsets)   # erosion: no blocked cell within the radius
    labels, _ = ndimage.label(cspace, structure=np.ones((3, 3), bool))
    lab = labels[start[0], start[1]]
    navigable = (labels == lab) if lab > 0 else np.zeros_like(free)
    explorable = _shift_any(navigable, offsets) & free
    return navigable, explorable


def nearest_navigable(cspace, cell):
    """The cell of ``cspace`` nearest (Euclidean) to ``cell``; None if there is none."""
    rr, cc = np.nonzero(cspace)
    if rr.size == 0:
        return None
    i = np.argmin((rr - cell[0]) ** 2 + (cc - cell[1]) ** 2)
    return int(rr[i]), int(cc[i])


class FloorError(ValueError):
    """A floor that cannot be used; the message names the source and the problem."""


def make_floor(occupied, outside, start=None, *, M, resolution=CELL_SIZE, origin=(0.0, 0.0, 0.0),
               agent_radius=AGENT_RADIUS, rng=None, source="<array>"):
    """Build a Floor (numpy arrays) from boolean occupied / outside masks at ``resolution``.

    The map is centred in an M x M array padded with OUTSIDE (the origin moves accordingly).
    ``start`` is a (row, col) cell of the unpadded map; it snaps to the nearest cell where the
    agent fits. Without one, a start is sampled (``rng``) from the largest navigable component.
    """
    occupied = np.asarray(occupied, bool)
    outside = np.asarray(outside, bool) & ~occupied
    h, w = occupied.shape
    if h > M or w > M:
        need = int(np.ceil(max(h, w) / 8) * 8)
        raise FloorError(f"{source}: map is {h} x {w} cells at {resolution} m, larger than the "
                         f"global map M={M}; it needs M >= {need}")
    free = ~occupied & ~outside
    if not free.any():
        raise FloorError(f"{source}: map has no free cell")
    r0, c0 = (M - h) // 2, (M - w) // 2
    cells = np.full((M, M), OUTSIDE, np.uint8)
    cells[r0:r0 + h, c0:c0 + w] = np.where(occupied, OCCUPIED, np.where(outside, OUTSIDE, 0))
    free_m = cells == 0
    radius_cells = agent_radius / resolution
    cspace = ~_shift_any(~free_m, disk_offsets(radius_cells))
    if not cspace.any():
        raise FloorError(f"{source}: no free cell fits the agent (radius {agent_radius} m)")
    if start is not None:
        s = nearest_navigable(cspace, (start[0] + r0, start[1] + c0))
    else:
        from scipy import ndimage
        labels, n = ndimage.label(cspace, structure=np.ones((3, 3), bool))
        big = np.argmax(np.bincount(labels.ravel())[1:]) + 1
        rr, cc = np.nonzero(labels == big)
        rng = rng if rng is not None else np.random.default_rng(0)
        i = rng.integers(rr.size)
        s = (int(rr[i]), int(cc[i]))
    navigable, explorable = navigable_and_explorable(free_m, s, radius_cells)
    cells |= np.where(navigable, NAVIGABLE, 0).astype(np.uint8)
    cells |= np.where(explorable, EXPLORABLE, 0).astype(np.uint8)
    # the padded map's cell (0, 0) lies (c0, r0) cells before the source's, in the map's frame
    cy, sy = np.cos(origin[2]), np.sin(origin[2])
    ox = origin[0] - (cy * c0 - sy * r0) * resolution
    oy = origin[1] - (sy * c0 + cy * r0) * resolution
    return Floor(cells=cells, start=np.array(s, np.int32),
                 resolution=np.float32(resolution),
                 origin=np.array([ox, oy, origin[2]], np.float32))


def stack_floors(floors):
    """Stack floors (same M) along a leading axis: the floor bank of EnvParams."""
    return Floor(cells=np.stack([np.asarray(f.cells) for f in floors]),
                 start=np.stack([np.asarray(f.start) for f in floors]),
                 resolution=np.stack([np.asarray(f.resolution) for f in floors]),
                 origin=np.stack([np.asarray(f.origin) for f in floors]))


def explorable_area_m2(floor):
    f = np.asarray(floor.cells)
    return float(((f & EXPLORABLE) > 0).sum() * float(floor.resolution) ** 2)
