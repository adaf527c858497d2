"""The floor-stair topology G = (V, E), its finite state machine and the policy switcher
(paper V-C, Algorithms 1 and 2), in pure JAX with fixed shapes.

One implementation serves simulation (``jax.vmap`` over buildings) and a robot (called unbatched):

  fst = FloorStairTopology(TopologyConfig(...))
  topo = fst.init()
  topo = fst.update(topo, pose, belief, stair_obs, coverage_ratio, stair_z)   # every frame
  goal, stop = fst.choose_goal(topo, explorer_goal)                  # every decision

Units and frames. Maps are the M x M global grid (cells of ``cell_size`` m, indexed [row, col]),
one x-y frame shared by every floor. A pose is (row, col, z, yaw): row and col in cells (as the 2D
world's pose), z the height of the agent's base in metres (z up), yaw in radians (carried only).
Goals are global (row, col) in cells; ``local_action`` turns one into the 2D world's local (x, y).
Time is counted in ``update`` calls (frames; 25 per decision in the world).

Beyond the paper (robustness): a floor change must persist ``floor_confirm`` frames and a new floor
lies ``floor_gap_m`` from every known one (a jumping z makes no phantom floors); a stair that is
not approached for ``stall_frames`` frames, or whose climb changes no floor, counts a failed
attempt and after ``max_fails`` is unreachable; a floor with nothing left but traversed stairs
routes through them to the nearest floor with work left; a stair seen from both its floors
before it is climbed is one edge, resolved, where the heights seen join the two floors; stair
cells below the floor are a stair apart from those above it (stairs stacked in one stairwell);
GoingToStair with no stair to go to is AllExplored; GoingToStair holds its k* unless another stair
is ``stair_hysteresis`` nearer; in OnStair the stair cells seen from on the flight extend its
rectangle's far end (a stair is often seen only in part from its floor), and at its foot (z still at
the floor) a fuller view refits it (the agent stays OnStair within match_margin past the refitted
entrance end);
stair cells close together are one stair and, where the stair's heights are known (a depth
camera's points, ``stair_z``) and rise, its run is along their gradient (``fit_rectangle``);
in OnStair the goal follows those heights (``climb_goal``: past the far end where it reaches
another floor's height, else onto the farthest cells seen, turning on a landing to see the next
flight), so turning stairs are climbed, and the agent stays OnStair on any stair cell seen from
on it;
a non-finite pose leaves the topology as it was (``pose_ok``
False).
"""
import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from envs import frontier
from envs.pytree import lazy_cond, pytree_dataclass, replace
from envs.sensor import EXPLORED

CLIMB_WINDOW = 200   # cells (10 m) round a climbed stair's centre where its goal is looked for

# S_t, the FSM's states (Algorithm 2)
EXPLORING_FLOOR, GOING_TO_STAIR, ON_STAIR, ALL_EXPLORED = 0, 1, 2, 3
STATES = ("ExploringFloor", "GoingToStair", "OnStair", "AllExplored")


@dataclasses.dataclass(frozen=True)
class TopologyConfig:
    """Sizes (static) and thresholds; lengths in cells unless the name says metres."""
    F: int = 4                      # floor nodes at most
    S: int = 8                      # stair edges at most
    M: int = 480                    # global map size M (cells); paper: 480
    cell_size: float = 0.05         # m per cell; paper: 0.05
    floor_tol_m: float = 0.5        # |z - floor height| below this: on that floor
    floor_gap_m: float = 2.0        # a new floor is at least this far from every known floor
    floor_confirm: int = 3          # frames a floor change must persist
    success_coverage: float = 0.95  # f_done: explored ratio > 95% (simulation); paper: 95%
    t_thre: int = 250               # f_done: frames with no new explored cell (T_thre)
    floor_budget: int = 2000        # f_done: ExploringFloor frames on one floor (time budget)
    min_stair_cells: int = 40       # stair components smaller than this are detector noise (0.1 m^2)
    match_margin: float = 10.0      # a component this close to an edge's rectangle is that stair
    on_stair_margin: float = 4.0    # e_on_stair: pose within a stair rectangle grown by this
    beyond_stair: float = 20.0      # OnStair goal: this far past the far short side
    stall_frames: int = 250         # GoingToStair frames without getting closer: a failed attempt
    progress_cells: float = 4.0     # "closer" means by at least this much
    stair_hysteresis: float = 20.0  # GoingToStair: k* changes only to a stair this much nearer
    on_stair_frames: int = 400      # OnStair frames before giving up (Cond 3 forced)
    arrive_frames: int = 50         # frames after leaving a stair to identify the floor, else a failed attempt
    max_fails: int = 2              # failed attempts before a stair is unreachable
    min_flight_slope: float = 0.2   # m/m: stair heights rising at least this steeply give the run's axis
    stair_join_m: float = 0.3       # stair cells this close are one stair (a flight going down, seen
                                    # from its top, shows each tread's front only: a strip per tread)
    climb_band_m: float = 0.6       # OnStair: the stair cells seen this far below the highest (above
                                    # the lowest, going down) give the climb's direction there
    landing_look: float = 10.0      # OnStair: within this of the highest cells seen, short of a floor
                                    # (a landing), the agent turns to look for the next flight
    down_m: float = 0.1             # stair cells this far below / above the floor go down / up from
                                    # it: a region with both is two stairs (stacked in a stairwell)
    end_look_m: float = 1.0         # GoingToStair, no stair cell near the agent: the nearest within
                                    # this says whether it is at an end at the floor's height

    @property
    def min_rise(self):
        """min_flight_slope in m per cell."""
        return self.min_flight_slope * self.cell_size

    @property
    def join_cells(self):
        """Cells a stair map is grown by before its components are taken (``stair_join_m`` / 2)."""
        return round(self.stair_join_m / self.cell_size / 2)

    def __post_init__(self):
        checks = [
            (self.F >= 1 and self.S >= 1 and self.M >= 8, "need F >= 1, S >= 1, M >= 8", "F"),
            (0 < self.floor_tol_m < self.floor_gap_m, "need 0 < floor_tol_m < floor_gap_m", "floor_tol_m"),
            (0 < self.success_coverage <= 1, "must be in (0, 1]", "success_coverage"),
            (self.floor_confirm >= 1, "must be >= 1", "floor_confirm"),
            (self.max_fails >= 1, "must be >= 1", "max_fails"),
            (self.cell_size > 0 and math.isfinite(self.cell_size), "must be a positive number", "cell_size"),
        ]
        for ok, msg, key in checks:
            if not ok:
                raise ValueError(f"TopologyConfig.{key}: {msg} (got {getattr(self, key)!r})")


@pytree_dataclass
class Topology:
    # V: a node v_i per floor
    seen: jnp.ndarray             # bool [F] v_i exists
    z: jnp.ndarray                # float32 [F] floor height (m)
    belief: jnp.ndarray           # uint8 [F, M, M] EXPLORED | OBSTACLE | VISITED (envs.sensor)
    stair_map: jnp.ndarray        # bool [F, M, M] l_t: stair cells seen on the floor
    stair_z: jnp.ndarray          # float32 [F, M, M] world z of the stair seen in each cell (NaN: none / unknown)
    climb_map: jnp.ndarray        # bool [M, M] cells of the stair being climbed seen from on it (OnStair)
    climb_z: jnp.ndarray          # float32 [M, M] their z, as first seen (NaN: none)
    climb_seen: jnp.ndarray       # bool [M, M] every stair cell seen from on the stair being climbed
    climb_seen_z: jnp.ndarray     # float32 [M, M] their z, as first seen: a flight stacked above
                                  # the climbed one, seen higher later, does not replace it
    stair_cells: jnp.ndarray      # int32 [F] stair map cells when its edges were last refreshed
    explored_cells: jnp.ndarray   # int32 [F]
    last_gain_frame: jnp.ndarray  # int32 [F] frame of the last new explored cell
    frames_on_floor: jnp.ndarray  # int32 [F] ExploringFloor frames spent there
    done: jnp.ndarray             # bool [F] f_done was reached there (sticky)
    # E: an edge e_k per stair, its rectangle fitted on floor_a's stair map
    valid: jnp.ndarray            # bool [S]
    floor_a: jnp.ndarray          # int32 [S] floor it was seen from (-1: no edge)
    floor_b: jnp.ndarray          # int32 [S] floor it led to (-1 until traversed)
    centre: jnp.ndarray           # float32 [S, 2] c_k (row, col)
    axis: jnp.ndarray             # float32 [S, 2] unit vector along the run
    half_len: jnp.ndarray         # float32 [S] half the rectangle along the run
    half_wid: jnp.ndarray         # float32 [S] half its width (the entrance / exit side)
    cells: jnp.ndarray            # int32 [S] cells of the component the rectangle was fitted to
    z_lo: jnp.ndarray             # float32 [S] lowest / highest stair height seen in that component
    z_hi: jnp.ndarray             # float32 [S] (NaN: unknown)
    entrance: jnp.ndarray         # float32 [S] entrance side along axis (+1 / -1), set on entering
    visited: jnp.ndarray          # bool [S]
    fails: jnp.ndarray            # int32 [S] failed attempts
    unreachable: jnp.ndarray      # bool [S] fails >= max_fails
    # the FSM
    state: jnp.ndarray            # int32 S_t
    floor: jnp.ndarray            # int32 current floor (-1 before the first frame)
    target: jnp.ndarray           # int32 k*, the stair GoingToStair heads for (-1: none)
    stair: jnp.ndarray            # int32 the stair of OnStair (-1: none)
    frames_in_state: jnp.ndarray  # int32
    frame: jnp.ndarray            # int32 update calls so far
    pose: jnp.ndarray             # float32 [4] the last finite pose
    floor_votes: jnp.ndarray      # int32 consecutive frames whose z says another floor
    arriving: jnp.ndarray         # int32 stair left by Cond 3, until the floor is identified (-1: none)
    arrive_frame: jnp.ndarray     # int32 frame of that Cond 3
    best_dist: jnp.ndarray        # float32 closest approach to k* so far (cells)
    stall: jnp.ndarray            # int32 frames without getting closer to k*
    pose_ok: jnp.ndarray          # bool the last pose was finite
    overflow: jnp.ndarray         # bool a floor or a stair did not fit F or S


class Rect(NamedTuple):
    centre: jnp.ndarray    # [..., 2] c_k (row, col), cell centres at +0.5
    axis: jnp.ndarray      # [..., 2] unit, along the long side
    half_len: jnp.ndarray  # [...]
    half_wid: jnp.ndarray  # [...]
    cells: jnp.ndarray     # [...] int32


# --- stair instances on a floor's stair map -----------------------------------------------------
def rectangle_from_moments(n, centre, a, b, d):
    """The rectangle with a component's first and second moments (a, b, d: the covariance
    [[a, b], [b, d]] of its cell centres): c_k, the principal axis (the long side: the run), and
    half extents sqrt(3 lambda + 1/4), exact for a rasterised axis-aligned rectangle."""
    theta = 0.5 * jnp.arctan2(2 * b, a - d)            # the major eigenvector's angle from +row
    axis = jnp.stack([jnp.cos(theta), jnp.sin(theta)], -1)
    mean, dev = (a + d) / 2, jnp.sqrt(((a - d) / 2) ** 2 + b ** 2)
    return Rect(centre, axis, half_extent(mean + dev), half_extent(mean - dev), n.astype(jnp.int32))


def half_extent(var):
    """Half the side of a rasterised rectangle whose cell centres spread with variance ``var``."""
    return jnp.sqrt(3 * jnp.maximum(var, 0.0) + 0.25)


def at_parts(part, v):
    """A per-part value ``v`` [n] at each cell of ``part`` (0 off the parts)."""
    return jnp.where(part >= 0, v[jnp.maximum(part, 0)], 0.0)


def fit_parts(part, n, z=None, min_rise=math.inf):
    """Rect [n]: the rectangle of each stair part of ``part`` (int [h, w]: the cell's part in
    [0, n), -1: none; an empty part has 0 cells): c_k is the paper's mean of its cells (cell
    centres at +0.5), the axes those of its 2x2 covariance. With heights ``z`` [h, w] (world z,
    NaN unknown) rising at least ``min_rise`` (m per cell) over the cells that have them, the run
    is along their gradient instead (a least-squares plane) and the extents are the cells' spread
    along and across it: the top of a flight seen from above is a strip across the run, longer
    than deep, whose long side is its width."""
    rc = cell_centres(*part.shape)
    r, c = rc[..., 0], rc[..., 1]
    s = frontier.label_sums(part, n, 1.0, r, c)
    cnt = s[:, 0]
    nn = jnp.maximum(cnt, 1.0)
    cr, cc = s[:, 1] / nn, s[:, 2] / nn
    dr, dc = r - at_parts(part, cr), c - at_parts(part, cc)
    a, b, d = (frontier.label_sums(part, n, dr * dr, dr * dc, dc * dc) / nn[:, None]).T
    rect = rectangle_from_moments(cnt, jnp.stack([cr, cc], -1), a, b, d)
    if z is None:
        return rect
    g, det = height_gradient(part, n, z)
    rise = jnp.sqrt(jnp.sum(g * g, -1))
    use = (det > 1e-3) & (rise >= min_rise)
    u = g / jnp.maximum(rise, 1e-9)[:, None]
    var = lambda ur, uc: ur * ur * a + 2 * ur * uc * b + uc * uc * d
    along = Rect(rect.centre, u, half_extent(var(u[:, 0], u[:, 1])),
                 half_extent(var(-u[:, 1], u[:, 0])), rect.cells)
    pick = lambda x, y: jnp.where(use[:, None] if x.ndim > 1 else use, x, y)
    return jax.tree.map(pick, along, rect)


def fit_rectangle(mask, z=None, min_rise=math.inf):
    """The rectangle (``fit_parts``) of the stair cells ``mask`` bool [h, w]."""
    return jax.tree.map(lambda a: a[0], fit_parts(jnp.where(mask, 0, -1), 1, z, min_rise))


def height_gradient(part, n, z):
    """Of each part of ``part`` (as ``fit_parts``) [n]: dz / d(row, col) [n, 2] of the
    least-squares plane through the heights ``z`` [h, w] known in its cells (cell centres at +0.5;
    0 where they lie on a line) and the determinant of their 2x2 covariance [n]."""
    rc = cell_centres(*part.shape)
    r, c = rc[..., 0], rc[..., 1]
    known = jnp.where((part >= 0) & jnp.isfinite(z), part, -1)
    zk = jnp.where(known >= 0, z, 0.0)
    s = frontier.label_sums(known, n, 1.0, r, c, zk)
    nk = jnp.maximum(s[:, 0], 1.0)
    kr, kc, kz = s[:, 1] / nk, s[:, 2] / nk, s[:, 3] / nk
    er, ec, ez = r - at_parts(known, kr), c - at_parts(known, kc), zk - at_parts(known, kz)
    ka, kb, kd, sr, sc = (frontier.label_sums(known, n, er * er, er * ec, ec * ec, er * ez, ec * ez) / nk[:, None]).T
    det = ka * kd - kb * kb
    safe = jnp.where(det > 1e-3, det, 1.0)
    g = jnp.stack([kd * sr - kb * sc, ka * sc - kb * sr], -1) / safe[:, None]
    return jnp.where((det > 1e-3)[:, None], g, 0.0), det


def one_hot(i, n):
    """bool [n]: True at index ``i``."""
    return jnp.arange(n) == i


def cell_centres(h, w=None, top_left=(0, 0)):
    """float32 [h, w, 2]: the (row, col) centres of the cells of an h x w window at ``top_left``."""
    w = h if w is None else w
    rc = jnp.stack(jnp.meshgrid(jnp.arange(h), jnp.arange(w), indexing="ij"), -1).astype(jnp.float32)
    return rc + 0.5 + jnp.asarray(top_left, jnp.float32)


def window_at(centre, size, M):
    """Top-left cell (int32 [2]) of the size x size window round ``centre`` kept inside the M x M map."""
    return jnp.clip(jnp.floor(centre).astype(jnp.int32) - size // 2, 0, M - size)


def heights_rise(seen, z, z_from):
    """Whether the heights ``z`` known in the cells ``seen`` lie above ``z_from`` on average."""
    return jnp.sum(jnp.where(seen & jnp.isfinite(z), z - z_from, 0.0)) >= 0


def climb_goal(seen, z, pose, z_from, config, top_left=(0, 0), up=None):
    """OnStair's goal from the heights ``z`` of the climbed stair's cells seen (``seen``; a window
    at ``top_left`` of the map), from the farthest of them along the climb: the highest going up,
    the lowest going down (``up``; None: as the heights' mean lies above or below ``z_from``, the
    floor left). Where those reach another floor's height (``floor_gap_m`` from z_from):
    ``beyond_stair`` past them along the climb's direction there (the gradient of the heights
    within ``climb_band_m`` of them), a flight's far end. Short of it (a landing, or a flight seen
    only in part): those cells themselves, and once the agent is within ``landing_look`` of them a
    point ``beyond_stair`` to its left, so it turns and sees the next flight of a turning stair.
    Where the heights there do not rise (a flat top, or a wide landing with the next flight's
    first steps), the climb's direction there is the way from the agent to them. Returns (goal
    (row, col), ok, the way out: a Rect from the far cells to the goal, as wide as they are): not
    ok where fewer than ``min_stair_cells`` heights are known (the rectangle's goal then)."""
    c = config
    known = seen & jnp.isfinite(z)
    n = jnp.sum(known)
    zk = jnp.where(known, z, 0.0)
    up = heights_rise(seen, z, z_from) if up is None else up
    h = jnp.where(up, zk, -zk)                                          # grows along the climb
    e = jnp.max(jnp.where(known, h, -jnp.inf))
    g, det = (a[0] for a in height_gradient(jnp.where(known & (h >= e - c.climb_band_m), 0, -1), 1, h))
    top = known & (h >= e - 0.1)
    centres = cell_centres(*known.shape)
    far_w = jnp.sum(jnp.where(top[..., None], centres, 0.0), (0, 1)) / jnp.maximum(jnp.sum(top), 1)
    far = far_w + jnp.asarray(top_left, jnp.float32)                  # in the map
    rise = jnp.sqrt(jnp.sum(g * g))
    to_far = far - pose[:2]
    flat = (det <= 1e-3) | (rise < c.min_rise)                 # no direction there
    u = jnp.where(flat, to_far / jnp.maximum(jnp.linalg.norm(to_far), 1e-6), g / jnp.maximum(rise, 1e-9))
    across = jnp.sum((centres - far_w) * jnp.stack([-u[1], u[0]]), -1)
    wide = half_extent(jnp.sum(jnp.where(top, across ** 2, 0.0)) / jnp.maximum(jnp.sum(top), 1))
    floor_reached = jnp.where(up, e - z_from, e + z_from) >= c.floor_gap_m
    ok = n >= c.min_stair_cells
    near = jnp.linalg.norm(pose[:2] - far) <= c.landing_look
    left = pose[:2] + c.beyond_stair * jnp.stack([jnp.cos(pose[3]), -jnp.sin(pose[3])])
    out = jnp.where(floor_reached, c.beyond_stair, 0.0)
    way = Rect(far + u * out / 2, u, out / 2, wide, n.astype(jnp.int32))
    return jnp.where(floor_reached, far + out * u, jnp.where(near, left, far)), ok, way


def stair_components(stair_map, K, min_cells, join=0, below=None, above=None):
    """int32 [h, w]: each stair cell's component in [0, K) (-1: none) of the components of a stair
    map with at least ``min_cells`` cells, 8-connected once the map is grown by ``join`` cells (so
    gaps up to 2 x join cells are bridged); the first K in raster order of the grown component's
    first cell. With ``below`` and ``above`` (bool [h, w]: cells lower / higher than the floor)
    its part in [0, 2K): a component with cells both below and above is split into those not
    below and those below (stairs stacked in one stairwell: the one going up from the floor and
    the one coming up to it are one component in plan), and each side into its own components
    (the foot of the stair going up and its landing, seen apart, join only through the one
    coming up); the parts with ``min_cells``, the first 2K: those not below in raster order,
    then those below."""
    grow = lambda m: m if join == 0 else jax.lax.reduce_window(
        m, False, jax.lax.bitwise_or, (2 * join + 1,) * 2, (1, 1), "SAME")

    def components(mask, n, init=None):
        """(each cell's part, the grown map's labels: each component's first cell)."""
        raw = frontier.frontier_clusters(grow(mask), init)
        lab = jnp.where(mask, raw, -1)
        big = frontier.cluster_sizes(lab) >= max(min_cells, 1)              # at the label's flat index
        order = jnp.cumsum(big) - 1
        at = jnp.maximum(lab, 0)
        return jnp.where((lab >= 0) & big[at] & (order[at] < n), order[at], -1).astype(jnp.int32), raw

    part, raw = components(stair_map, K)
    if below is None:
        return part
    n_below, n_above = frontier.label_sums(part, K, below, above).T
    both = at_parts(part, ((n_below > 0) & (n_above > 0)).astype(jnp.float32)) > 0
    split = both & below
    # both sides labelled at once, one above the other with a gap the growing does not bridge;
    # the components not split start from their labels (one round where none is split)
    h, w = stair_map.shape
    g = 2 * join + 1
    idx = jnp.arange((2 * h + g) * w, dtype=jnp.int32).reshape(2 * h + g, w)
    init = idx.at[:h].set(jnp.where(grow(both), idx[:h], raw))   # a split component's cells: their own
    two, _ = components(jnp.concatenate([(part >= 0) & ~split, jnp.zeros((g, w), bool), split]), 2 * K, init)
    return jnp.where(split, two[h + g:], two[:h])


def height_range(part, n, z):
    """(lowest, highest) [n] of the heights ``z`` [h, w] known in each part of ``part`` (as
    ``fit_parts``; NaN where none is known)."""
    seg = jnp.where((part >= 0) & jnp.isfinite(z), part, n).reshape(-1)
    lo = jax.ops.segment_min(z.reshape(-1), seg, n + 1)[:n]
    hi = jax.ops.segment_max(z.reshape(-1), seg, n + 1)[:n]
    return jnp.where(jnp.isfinite(lo), lo, jnp.nan), jnp.where(jnp.isfinite(hi), hi, jnp.nan)


def joins_floors(lo, hi, z_from, z_to, floor_z, config):
    """Whether stair heights seen from the floor at ``z_from`` (the range [lo, hi]) belong to a
    stair from it to the floor at ``z_to``: they lie between the two floors (within floor_tol_m),
    their middle is on z_to's side of z_from, and no known floor (``floor_z``, NaN: none) lies
    between the two. False where the heights are unknown."""
    tol = config.floor_tol_m
    lo, hi, z_from, z_to = jnp.broadcast_arrays(lo, hi, z_from, z_to)
    a, b = jnp.minimum(z_from, z_to), jnp.maximum(z_from, z_to)
    between = jnp.any((floor_z > a[..., None] + tol) & (floor_z < b[..., None] - tol), -1)
    towards = ((lo + hi) / 2 - z_from) * (z_to - z_from) > 0
    return (lo >= a - tol) & (hi <= b + tol) & towards & ~between


def along_across(p, centre, axis):
    """Point(s) p (row, col) in a rectangle's frame: (along its axis, across it) from its centre."""
    d = p - centre
    return (d[..., 0] * axis[..., 0] + d[..., 1] * axis[..., 1],
            -d[..., 0] * axis[..., 1] + d[..., 1] * axis[..., 0])


def inside_rectangle(p, rect, margin):
    """Whether point p (row, col) lies in the rectangle(s) grown by ``margin``."""
    along, across = along_across(p, rect.centre, rect.axis)
    return (jnp.abs(along) <= rect.half_len + margin) & (jnp.abs(across) <= rect.half_wid + margin)


def on_climbed_stair(p, rect, entrance, margin, foot_margin):
    """OnStair's e_on_stair: p within the stair's rectangle grown by ``margin``, and by
    ``foot_margin`` past its entrance end (a refit from the foot can move that end past an
    agent that was on the old rectangle's margin, before it steps on)."""
    along, across = along_across(p, rect.centre, rect.axis)
    a = along * entrance                                       # > 0 towards the entrance
    return (jnp.abs(across) <= rect.half_wid + margin) & (a >= -rect.half_len - margin) & \
        (a <= rect.half_len + jnp.maximum(margin, foot_margin))


def entrance_side(rc, centre, axis):
    """The side (+1 / -1 along ``axis``) of a stair's centre that ``rc`` is on: its entrance."""
    return jnp.where(jnp.dot(rc - centre, axis) >= 0, 1.0, -1.0)


def on_stair_goal(rect, entrance, beyond):
    """OnStair's goal: along the perpendicular bisector of the short sides (the centre line), past
    the far short side, on the side away from the entrance (``entrance`` = +1 / -1 along axis)."""
    return rect.centre - entrance * rect.axis * (rect.half_len + beyond)


def edge_rects(topo):
    """The stair edges' rectangles as a Rect of [S] arrays."""
    return Rect(topo.centre, topo.axis, topo.half_len, topo.half_wid, topo.cells)


# --- the graph's bookkeeping -------------------------------------------------------------------
def pending_floors(topo):
    """Floors with work left: seen and not done, or holding a stair seen there and not resolved
    (visited or unreachable)."""
    F = topo.seen.shape[0]
    open_ = topo.valid & ~topo.visited & ~topo.unreachable
    here = topo.floor_a[None, :] == jnp.arange(F)[:, None]              # [F, S]
    return topo.seen & (~topo.done | jnp.any(here & open_[None], axis=1))


def g_all_visited(topo):
    """g_all_visited: every floor explored and every stair visited (or unreachable)."""
    return ~jnp.any(pending_floors(topo))


def hops_to_pending(topo):
    """Traversed stairs from each floor to the nearest pending floor (inf: none reachable)."""
    F = topo.seen.shape[0]
    trav = topo.valid & topo.visited & ~topo.unreachable & (topo.floor_b >= 0)
    fa, fb = jnp.maximum(topo.floor_a, 0), jnp.maximum(topo.floor_b, 0)
    at_a = fa[None, :] == jnp.arange(F)[:, None]                        # [F, S]
    at_b = fb[None, :] == jnp.arange(F)[:, None]
    hops = jnp.where(pending_floors(topo), 0.0, jnp.inf)
    for _ in range(F - 1):                                              # Bellman-Ford, F tiny
        up = jnp.where(trav, hops[fb] + 1, jnp.inf)                     # from floor_a through e
        down = jnp.where(trav, hops[fa] + 1, jnp.inf)
        hops = jnp.minimum(hops, jnp.min(jnp.where(at_a, up[None], jnp.inf), axis=1))
        hops = jnp.minimum(hops, jnp.min(jnp.where(at_b, down[None], jnp.inf), axis=1))
    return hops


def choose_stair(topo, rc, hysteresis=0.0):
    """k*: the stair GoingToStair heads for from the current floor (-1: none).

    First the stairs seen on this floor and not resolved, fewer failed attempts first, then the
    nearest c_k to the agent (the paper's k*); if there is none, a traversed stair towards the
    floor with work left that is fewest stairs away (then fewer fails, then nearest). In
    GoingToStair the stair being headed for stays k* while it is one of the best by those keys
    and no other c_k is ``stair_hysteresis`` nearer (the nearest c_k changes as the agent walks
    round a detour, and flipping between two stairs reaches neither).
    """
    f = topo.floor
    open_ = topo.valid & ~topo.visited & ~topo.unreachable & (topo.floor_a == f)
    trav = topo.valid & topo.visited & ~topo.unreachable & (topo.floor_b >= 0) \
        & ((topo.floor_a == f) | (topo.floor_b == f))
    other = jnp.where(topo.floor_a == f, topo.floor_b, topo.floor_a)
    via = jnp.where(trav, hops_to_pending(topo)[jnp.maximum(other, 0)], jnp.inf)
    big = jnp.int32(2 ** 30)
    route = 1000 * (1 + jnp.minimum(via, 1e6)).astype(jnp.int32) + topo.fails
    prio = jnp.where(open_, topo.fails, jnp.where(trav & jnp.isfinite(via), route, big))
    dist = jnp.linalg.norm(topo.centre - rc, axis=-1)
    pick = (prio < big) & (prio == jnp.min(prio))
    k = jnp.argmin(jnp.where(pick, dist, jnp.inf)).astype(jnp.int32)
    t = jnp.maximum(topo.target, 0)
    held = (topo.state == GOING_TO_STAIR) & (topo.target >= 0) & pick[t] & (dist[t] <= dist[k] + hysteresis)
    return jnp.where(held, topo.target, jnp.where(jnp.any(pick), k, -1))


# --- helpers for the 2D world's local actions ----------------------------------------------------
def local_action(goal, pose, L):
    """The 2D world's action (x, y) = (col, row) in the local L x L map around ``pose`` for a
    global goal (row, col) (the world clips it to the local map)."""
    g = goal - (jnp.floor(pose[:2]) - L // 2)
    return jnp.stack([g[1], g[0]])


def global_goal(action, pose, L):
    """The global goal (row, col) of a local action (x, y): the inverse of ``local_action``."""
    return jnp.floor(pose[:2]) - L // 2 + jnp.stack([action[1], action[0]])


# --- Algorithms 1 and 2 --------------------------------------------------------------------------
class FloorStairTopology:
    def __init__(self, config=TopologyConfig()):
        self.config = config

    def init(self):
        c = self.config
        F, S, M = c.F, c.S, c.M
        i32 = lambda v, n=(): jnp.full(n, v, jnp.int32)
        return Topology(
            seen=jnp.zeros(F, bool), z=jnp.zeros(F, jnp.float32),
            belief=jnp.zeros((F, M, M), jnp.uint8), stair_map=jnp.zeros((F, M, M), bool),
            stair_z=jnp.full((F, M, M), jnp.nan, jnp.float32),
            climb_map=jnp.zeros((M, M), bool), climb_z=jnp.full((M, M), jnp.nan, jnp.float32),
            climb_seen=jnp.zeros((M, M), bool), climb_seen_z=jnp.full((M, M), jnp.nan, jnp.float32),
            stair_cells=i32(0, F),
            explored_cells=i32(0, F), last_gain_frame=i32(0, F), frames_on_floor=i32(0, F),
            done=jnp.zeros(F, bool),
            valid=jnp.zeros(S, bool), floor_a=i32(-1, S), floor_b=i32(-1, S),
            centre=jnp.zeros((S, 2), jnp.float32), axis=jnp.tile(jnp.array([1.0, 0.0]), (S, 1)),
            half_len=jnp.zeros(S, jnp.float32), half_wid=jnp.zeros(S, jnp.float32),
            cells=i32(0, S), z_lo=jnp.full(S, jnp.nan, jnp.float32), z_hi=jnp.full(S, jnp.nan, jnp.float32),
            entrance=jnp.ones(S, jnp.float32), visited=jnp.zeros(S, bool),
            fails=i32(0, S), unreachable=jnp.zeros(S, bool),
            state=i32(EXPLORING_FLOOR), floor=i32(-1), target=i32(-1), stair=i32(-1),
            frames_in_state=i32(0), frame=i32(0), pose=jnp.zeros(4, jnp.float32),
            floor_votes=i32(0), arriving=i32(-1), arrive_frame=i32(0),
            best_dist=jnp.float32(jnp.inf), stall=i32(0),
            pose_ok=jnp.bool_(True), overflow=jnp.bool_(False))

    def update(self, topo, pose, belief, stair_obs, coverage_ratio=-1.0, stair_z=None):
        """One frame of Algorithm 1 (lines 4-18) with Algorithm 2's transition.

        ``pose`` (row, col, z, yaw); ``belief`` uint8 [M, M] and ``stair_obs`` bool [M, M] (l_t's
        new cells) of the floor the agent is on, as a whole map or only this frame's cells: they
        are OR-ed into the current node while z is within floor_tol_m of its height (not on a
        stair), and the node's map, ``topo.belief[topo.floor]``, is the one to explore;
        ``coverage_ratio`` that floor's explored ratio where the explorable area is known
        (simulation), else negative; ``stair_z`` float32 [M, M] the world z of the stair seen in
        ``stair_obs``' cells (a depth camera's points; NaN or None: unknown). Returns the new
        topology.
        """
        pose = jnp.asarray(pose, jnp.float32)
        ok = jnp.all(jnp.isfinite(pose))
        stair_obs = jnp.asarray(stair_obs, bool)
        stair_z = jnp.full(stair_obs.shape, jnp.nan, jnp.float32) if stair_z is None else \
            jnp.where(stair_obs, jnp.asarray(stair_z, jnp.float32), jnp.nan)
        new = self._step(topo, jnp.where(ok, pose, topo.pose), jnp.asarray(belief, jnp.uint8),
                         stair_obs, stair_z, jnp.asarray(coverage_ratio, jnp.float32))
        held = replace(topo, frame=topo.frame + 1, pose_ok=jnp.bool_(False))
        return jax.tree.map(lambda a, b: jnp.where(ok, a, b), new, held)

    def choose_goal(self, topo, explorer_goal):
        """The policy switcher: (goal (row, col) in cells, stop). ExploringFloor: the 2D explorer's
        goal (any explorer, given as a global goal); GoingToStair: c_{k*}; OnStair: past the far
        end of the stair, as the heights of its cells seen show it (``climb_goal``: a turning
        stair's next flight too), else (no heights) past the far end of its rectangle's centre
        line; AllExplored: stop where the agent is."""
        k = jnp.maximum(topo.target, 0)
        here = topo.pose[:2]
        to_stair = jnp.where(topo.target >= 0, topo.centre[k], here)
        climb, _ = self.climb(topo)
        goal = jnp.select([topo.state == EXPLORING_FLOOR, topo.state == GOING_TO_STAIR,
                           topo.state == ON_STAIR],
                          [jnp.asarray(explorer_goal, jnp.float32), to_stair, climb], here)
        return goal, topo.state == ALL_EXPLORED

    def on_floor(self, topo, z):
        """Whether z lies at the current floor node's height (within floor_tol_m): not on a stair."""
        return (topo.floor >= 0) & (jnp.abs(z - topo.z[jnp.maximum(topo.floor, 0)]) <= self.config.floor_tol_m)

    def climb(self, topo):
        """OnStair's goal and the way the planner may take to it (a Rect of cells freed on the map
        it plans on): past the far end the heights of the stair's cells seen show (any stair
        shape, ``climb_goal``), else past the far end of its rectangle's centre line."""
        c = self.config
        s, f, n = jnp.maximum(topo.stair, 0), jnp.maximum(topo.floor, 0), min(c.M, CLIMB_WINDOW)
        rect = jax.tree.map(lambda a: a[s], edge_rects(topo))
        tl = window_at(rect.centre, n, c.M)
        cut = lambda a: jax.lax.dynamic_slice(a, tl, (n, n))
        seen = cut(topo.climb_seen) | (cut(topo.stair_map[f]) & inside_rectangle(cell_centres(n, n, tl), rect,
                                                                                 c.match_margin))
        z = jnp.where(cut(topo.climb_seen) & jnp.isfinite(cut(topo.climb_seen_z)), cut(topo.climb_seen_z),
                      cut(topo.stair_z[f]))
        # up or down: to the floor it leads to, else as its heights seen from its floor
        other = jnp.where(topo.floor_a[s] == f, topo.floor_b[s], topo.floor_a[s])
        mid = (topo.z_lo[s] + topo.z_hi[s]) / 2
        up = jnp.where(other >= 0, topo.z[jnp.maximum(other, 0)] > topo.z[f],
                       jnp.where(jnp.isfinite(mid), mid >= topo.z[f], heights_rise(seen, z, topo.z[f])))
        by_height, ok, way = climb_goal(seen, z, topo.pose, topo.z[f], c, tl, up)
        line = Rect(rect.centre, rect.axis, rect.half_len + c.beyond_stair, rect.half_wid, rect.cells)
        pick = lambda a, b: jnp.where(ok, a, b)
        return pick(by_height, on_stair_goal(rect, topo.entrance[s], c.beyond_stair)), jax.tree.map(pick, way, line)

    # --- the pieces of one frame ---
    def _step(self, topo, pose, belief, stair_obs, stair_z, coverage):
        state0 = topo.state
        topo = self._identify_floor(topo, pose[2])
        on_floor = self.on_floor(topo, pose[2])
        topo = self._map(topo, belief, stair_obs, stair_z, on_floor)
        topo = self._grow_edges(topo, on_floor, pose[:2])
        topo = self._grow_climbed(topo, stair_obs, stair_z, on_floor)
        topo = self._transition(topo, pose[:2], coverage)
        return replace(topo, frame=topo.frame + 1, pose=pose, pose_ok=jnp.bool_(True),
                       frames_in_state=jnp.where(topo.state == state0, topo.frames_in_state + 1, 0))

    def _identify_floor(self, topo, z):
        """Algorithm 1 lines 7-10: the floor is the known height nearest z within floor_tol_m, else a
        new node; a change persists floor_confirm frames, and only in ExploringFloor / GoingToStair.
        Arriving through a stair stores it: floor_b, visited."""
        c = self.config
        t = topo.frame
        first = topo.floor < 0                                  # line 1: the agent starts here
        topo = replace(topo, seen=topo.seen.at[0].set(topo.seen[0] | first),
                       z=topo.z.at[0].set(jnp.where(first, z, topo.z[0])),
                       last_gain_frame=topo.last_gain_frame.at[0].set(
                           jnp.where(first, t, topo.last_gain_frame[0])),
                       floor=jnp.where(first, 0, topo.floor))
        dz = jnp.where(topo.seen, jnp.abs(topo.z - z), jnp.inf)
        near = jnp.argmin(dz).astype(jnp.int32)
        known = dz[near] <= c.floor_tol_m
        elsewhere = (known & (near != topo.floor)) | (dz[near] >= c.floor_gap_m)
        may = (topo.state == EXPLORING_FLOOR) | (topo.state == GOING_TO_STAIR)
        votes = jnp.where(may & elsewhere, topo.floor_votes + 1, 0)
        free = ~topo.seen
        fits = known | jnp.any(free)
        switch = (votes >= c.floor_confirm) & fits
        dest = jnp.where(known, near, jnp.argmax(free).astype(jnp.int32))
        add = switch & ~known
        k = jnp.maximum(topo.arriving, 0)
        used = switch & (topo.arriving >= 0)
        return replace(
            topo,
            seen=topo.seen.at[dest].set(topo.seen[dest] | add),
            z=topo.z.at[dest].set(jnp.where(add, z, topo.z[dest])),
            last_gain_frame=topo.last_gain_frame.at[dest].set(
                jnp.where(switch, t, topo.last_gain_frame[dest])),
            floor=jnp.where(switch, dest, topo.floor),
            floor_b=topo.floor_b.at[k].set(jnp.where(used & (topo.floor_b[k] < 0), dest, topo.floor_b[k])),
            visited=topo.visited.at[k].set(topo.visited[k] | used),
            arriving=jnp.where(switch, -1, topo.arriving),
            state=jnp.where(switch, EXPLORING_FLOOR, topo.state),
            floor_votes=jnp.where(switch, 0, votes),
            overflow=topo.overflow | ((votes >= c.floor_confirm) & ~fits))

    def _map(self, topo, belief, stair_obs, stair_z, on_floor):
        """Merge the frame's maps into the current node (only when z is at its height); a stair
        cell's z is the latest seen."""
        f = topo.floor
        here = (jnp.arange(topo.belief.shape[0]) == f)[:, None, None] & on_floor
        belief = jnp.where(here, topo.belief | belief, topo.belief)   # a select, not a scatter:
        stair_map = topo.stair_map | (here & stair_obs)              # fast under vmap
        stair_z = jnp.where(here & jnp.isfinite(stair_z), stair_z, topo.stair_z)
        n = jnp.sum((belief[f] & EXPLORED) > 0, dtype=jnp.int32)
        gained = n > topo.explored_cells[f]
        return replace(topo, belief=belief, stair_map=stair_map, stair_z=stair_z,
                       explored_cells=topo.explored_cells.at[f].set(n),
                       last_gain_frame=topo.last_gain_frame.at[f].set(
                           jnp.where(gained, topo.frame, topo.last_gain_frame[f])))

    def _grow_edges(self, topo, on_floor, rc):
        """Algorithm 1 lines 11-13, when the floor's stair map has grown: each stair component of l_t
        is matched to an edge seen from this floor (its centre in the other's rectangle, grown by
        match_margin), to a traversed edge leading here (its centre inside that rectangle) or to an
        edge seen from another floor whose heights and its own join the two floors (near as the
        first; that edge is then resolved: it leads here, there is no stair to climb twice), else
        it is a new edge. The rectangle is refitted when the stair shows more cells from floor_a,
        also in OnStair while z is still at the floor: from the foot of a flight the agent sees all
        of it, where from beside it saw a corner (whose moments gave a skewed axis that walked the
        climb into the side wall); the entrance is then the side the agent (at the foot) is on.
        Edges are not removed, except that the pieces of one stair seen apart merge: an edge of
        this floor, not resolved, whose centre lies in a part's refitted rectangle is dropped (its
        slot free for a new edge)."""
        c = self.config
        f = topo.floor
        cells = jnp.sum(topo.stair_map[f], dtype=jnp.int32)
        may = on_floor & (topo.state != ALL_EXPLORED) & (cells != topo.stair_cells[f])

        def grow(topo):
            zf = topo.z[f]
            z = topo.stair_z[f]                                     # NaN: unknown
            parts = stair_components(topo.stair_map[f], c.S, c.min_stair_cells, c.join_cells,
                                     z < zf - c.down_m, z > zf + c.down_m)
            down = lambda lo, hi: (lo + hi) / 2 < zf                # False where unknown
            inst = fit_parts(parts, 2 * c.S, z, c.min_rise)
            lo, hi = height_range(parts, 2 * c.S, z)
            floor_z = jnp.where(topo.seen, topo.z, jnp.nan)

            def body(j, e):   # one-hot selects, not scatters (i, m differ per building under vmap)
                rect, z_lo, z_hi, valid, fa, fb, visited, overflow, fresh = e
                k = order[j]
                r = jax.tree.map(lambda a: a[k], inst)
                ok = r.cells >= c.min_stair_cells
                near = (inside_rectangle(r.centre, rect, c.match_margin)
                        | inside_rectangle(rect.centre, r, c.match_margin))
                # a part going down is not the stair going up from here, nor one coming up here
                # from below the other way round (where heights are known)
                z_a = topo.z[jnp.maximum(fa, 0)]
                same = valid & (fa == f) & near \
                    & (jnp.isnan(hi[k]) | jnp.isnan(z_hi) | (down(lo[k], hi[k]) == down(z_lo, z_hi)))
                cross = valid & (fb == f) & inside_rectangle(r.centre, rect, 0.0) \
                    & (jnp.isnan(hi[k]) | (down(lo[k], hi[k]) == (z_a < zf)))
                # seen from its other floor before it is climbed: the heights of both views lie
                # between the two floors (stacked stairs in one stairwell differ there)
                twin = valid & (fa != f) & ((fb < 0) | (fb == f)) & near \
                    & joins_floors(z_lo, z_hi, z_a, zf, floor_z, c) & joins_floors(lo[k], hi[k], zf, z_a, floor_z, c)
                m = one_hot(jnp.where(jnp.any(same), jnp.argmax(same), jnp.argmax(cross | twin)), c.S)
                match = jnp.any(same | cross | twin)
                refit = ok & match & jnp.any(m & (fa == f) & (r.cells > rect.cells))
                # the pieces of one stair seen apart (a flight's foot, its landing) that the part
                # refitted to now holds: one edge, not one per piece (never a stair in use)
                merged = refit & same & ~m & inside_rectangle(rect.centre, r, 0.0) & ~visited & (fb < 0) \
                    & (slot != topo.stair) & (slot != topo.arriving)
                valid = valid & ~merged
                both = ok & match & jnp.any(m & twin & (fb < 0))              # its other end: resolved
                free = ~valid
                add = ok & ~match & jnp.any(free)
                i = jnp.where(add, one_hot(jnp.argmax(free), c.S), m)
                write = i & (add | refit)
                rect = jax.tree.map(lambda a, v: jnp.where(write.reshape((-1,) + (1,) * (a.ndim - 1)), v, a), rect, r)
                return (rect, jnp.where(write, lo[k], z_lo), jnp.where(write, hi[k], z_hi),
                        valid | (i & add), jnp.where(i & add, f, fa),
                        jnp.where(i & add, -1, jnp.where(i & both, f, fb)), visited | (i & both),
                        overflow | (ok & ~match & ~jnp.any(free)), fresh | (i & add))

            exists = inst.cells >= c.min_stair_cells            # the parts that exist, in order:
            order = jnp.argsort(~exists, stable=True)                # a floor has a few of its 2S
            slot = jnp.arange(c.S)
            rect, z_lo, z_hi, valid, fa, fb, visited, overflow, fresh = jax.lax.fori_loop(
                0, jnp.sum(exists), body, (edge_rects(topo), topo.z_lo, topo.z_hi, topo.valid, topo.floor_a,
                               topo.floor_b, topo.visited, topo.overflow, jnp.zeros(c.S, bool)))
            s = jnp.maximum(topo.stair, 0)
            refit = (topo.state == ON_STAIR) & (topo.stair >= 0) & (rect.cells[s] != topo.cells[s])
            side = entrance_side(rc, rect.centre[s], rect.axis[s])
            return replace(topo, centre=rect.centre, axis=rect.axis, half_len=rect.half_len,
                           half_wid=rect.half_wid, cells=rect.cells, z_lo=z_lo, z_hi=z_hi, valid=valid,
                           floor_a=fa, floor_b=fb, visited=visited, overflow=overflow,
                           stair_cells=topo.stair_cells.at[f].set(cells),
                           fails=jnp.where(fresh, 0, topo.fails), unreachable=topo.unreachable & ~fresh,
                           entrance=jnp.where(fresh, 1.0,
                                              topo.entrance.at[s].set(jnp.where(refit, side, topo.entrance[s]))),
                           climb_map=topo.climb_map & ~refit)

        return lazy_cond(may, grow, lambda t: t, topo)   # rare: batched, a select would run it every frame

    def _grow_climbed(self, topo, stair_obs, stair_z, on_floor):
        """OnStair: the stair being climbed is refitted to the cells seen of it, those of the floor
        left inside its rectangle (grown by match_margin) and those seen from on it in its strip
        (the rectangle's width grown by match_margin, past its entrance end): the axis and width
        from their moments, the ends from their extent along the axis. From its floor a stair is
        often seen only in part: the top of a flight is out of sight from below, and a depth camera
        beside a flight sees a wedge whose moments give a skewed axis (the climb then walks into
        the side wall). Without the far end moving out, Cond 3 (leaving the rectangle) would fire
        mid-flight and the goal past the far end would lie on the flight. The rectangle never
        shrinks (the agent entered it: its old ends and width are kept where the cells seen reach
        less far), the entrance stays on the side it was, and an axis more than 45 degrees off
        the old one (a short part seen, as wide as long) is not taken. Only once z has left the
        floor: at the foot the floor's stair map refits it (``_grow_edges``), one component per
        stair, where the strip of a part seen skewed would reach across a stair beside it."""
        on = (topo.state == ON_STAIR) & (topo.stair >= 0) & ~on_floor
        return lazy_cond(on, lambda t: self._refit_climbed(t, stair_obs, stair_z), lambda t: t, topo)

    def _refit_climbed(self, topo, stair_obs, stair_z):
        c = self.config
        s = topo.stair
        rc = cell_centres(topo.climb_map.shape[0])
        old = jax.tree.map(lambda a: a[s], edge_rects(topo))
        exit_dir = -topo.entrance[s] * old.axis
        along, across = along_across(rc, old.centre, exit_dir)          # along: towards the exit
        strip = (jnp.abs(across) <= old.half_wid + c.match_margin) & (along >= -old.half_len)
        new = stair_obs & strip
        climb = topo.climb_map | new
        first = lambda z_old: jnp.isfinite(stair_z) & ~jnp.isfinite(z_old)   # a cell's first height seen
        climb_z = jnp.where(new & first(topo.climb_z), stair_z, topo.climb_z)
        f = jnp.maximum(topo.floor, 0)
        seen = climb | (topo.stair_map[f] & inside_rectangle(rc, old, c.match_margin))
        fit = fit_rectangle(seen, jnp.where(climb, climb_z, topo.stair_z[f]), c.min_rise)
        turn = jnp.dot(fit.axis, old.axis)
        axis = jnp.where(jnp.abs(turn) >= math.sqrt(0.5), jnp.where(turn < 0, -fit.axis, fit.axis), old.axis)
        t, _ = along_across(rc, fit.centre, axis)
        mid = jnp.dot(old.centre - fit.centre, axis)                     # it never shrinks: the
        reach = old.half_len * jnp.abs(jnp.dot(old.axis, axis))          # agent entered it
        lo = jnp.minimum(jnp.min(jnp.where(seen, t - 0.5, jnp.inf)), mid - reach)
        hi = jnp.maximum(jnp.max(jnp.where(seen, t + 0.5, -jnp.inf)), mid + reach)
        hl, hw = (hi - lo) / 2, jnp.maximum(fit.half_wid, old.half_wid)
        refit = Rect(fit.centre + axis * (lo + hi) / 2, axis, hl, hw,
                     jnp.maximum(old.cells, (4 * hl * hw).astype(jnp.int32)))
        rect = jax.tree.map(lambda a, v: a.at[s].set(jnp.where(fit.cells >= c.min_stair_cells, v, a[s])),
                            edge_rects(topo), refit)
        return replace(topo, climb_map=climb, climb_z=climb_z, centre=rect.centre, axis=rect.axis,
                       half_len=rect.half_len, half_wid=rect.half_wid, cells=rect.cells,
                       climb_seen=topo.climb_seen | stair_obs,
                       climb_seen_z=jnp.where(stair_obs & first(topo.climb_seen_z), stair_z, topo.climb_seen_z))

    def _transition(self, topo, rc, coverage):
        """Algorithm 2 (Cond 1-4) with f_done, g_all_visited and e_on_stair, plus the failed-attempt
        bookkeeping of stairs."""
        c = self.config
        f, s, t = topo.floor, topo.state, topo.frame
        exploring, going, on = s == EXPLORING_FLOOR, s == GOING_TO_STAIR, s == ON_STAIR
        # f_done: explored ratio > 95% (simulation), no new area for T_thre frames, or the time
        # budget; held off while the floor after a stair is not yet identified
        f_done = (topo.arriving < 0) & (
            topo.done[f] | ((coverage >= 0) & (coverage > c.success_coverage))
            | (t - topo.last_gain_frame[f] >= c.t_thre) | (topo.frames_on_floor[f] >= c.floor_budget))
        topo = replace(topo, done=topo.done.at[f].set(topo.done[f] | (exploring & f_done)),
                       frames_on_floor=topo.frames_on_floor.at[f].add(exploring.astype(jnp.int32)))
        all_visited = g_all_visited(topo)
        k_star = choose_stair(topo, rc, c.stair_hysteresis)
        rects = edge_rects(topo)
        at = lambda i: jax.tree.map(lambda a: a[jnp.maximum(i, 0)], rects)
        climbed = jnp.maximum(topo.stair, 0)
        m = math.ceil(c.on_stair_margin) + 2                          # cells round the agent
        look = c.end_look_m / c.cell_size
        n = min(c.M, 2 * max(m, math.ceil(look)) + 1)
        tl = window_at(rc, n, c.M)
        cut = lambda a: jax.lax.dynamic_slice(a, tl, (n, n))
        d2 = jnp.sum((cell_centres(n, n, tl) - rc) ** 2, -1)
        # a turning stair's next flight: on a stair cell seen from on it
        on_seen = jnp.any(cut(topo.climb_seen) & (d2 <= c.on_stair_margin ** 2))
        # GoingToStair steps on at an end at the floor's height: not where every stair cell near
        # the agent lies higher or lower (a walled landing, the side of a flight, that a rectangle
        # fitted to a part seen reaches past); with none near (the moments of an uneven part reach
        # past its cells), not where the nearest within end_look_m lies higher or lower
        stair = cut(topo.stair_map[f])
        at_floor = ~(jnp.abs(cut(topo.stair_z[f]) - topo.z[f]) > c.floor_tol_m)   # True where unknown
        close = stair & (d2 <= m ** 2)
        d2_seen = jnp.where(stair & (d2 <= look ** 2), d2, jnp.inf)
        nearest = jnp.argmin(d2_seen)
        at_end = jnp.where(jnp.any(close), jnp.any(close & at_floor),
                           ~jnp.isfinite(d2_seen.reshape(-1)[nearest]) | at_floor.reshape(-1)[nearest])
        e_on_stair = jnp.where(on, (topo.stair >= 0) & (on_seen | on_climbed_stair(
                                   rc, at(topo.stair), topo.entrance[climbed], c.on_stair_margin, c.match_margin)),
                               (k_star >= 0) & inside_rectangle(rc, at(k_star), c.on_stair_margin) & at_end)
        cond1 = exploring & f_done & ~all_visited
        cond4 = exploring & f_done & all_visited
        cond2 = going & e_on_stair
        stranded = going & ~cond2 & (k_star < 0)                 # nothing reachable is left
        cond3 = on & (~e_on_stair | (topo.frames_in_state + 1 >= c.on_stair_frames))
        state = jnp.select([cond4 | stranded, cond1, cond2, cond3],
                           [ALL_EXPLORED, GOING_TO_STAIR, ON_STAIR, EXPLORING_FLOOR], s).astype(jnp.int32)
        # no progress towards k* for stall_frames: a failed attempt
        k = jnp.maximum(k_star, 0)
        d = jnp.linalg.norm(rc - topo.centre[k])
        reset = ~going | (k_star != topo.target) | (d < topo.best_dist - c.progress_cells)
        stall = jnp.where(reset, 0, topo.stall + 1)
        fail_go = going & ~cond2 & (k_star >= 0) & (stall >= c.stall_frames)
        # a climb after which no other floor was identified: a failed attempt
        a = jnp.maximum(topo.arriving, 0)
        fail_climb = (topo.arriving >= 0) & (t - topo.arrive_frame >= c.arrive_frames)
        fails = topo.fails.at[k].add(fail_go.astype(jnp.int32)).at[a].add(fail_climb.astype(jnp.int32))
        side = entrance_side(rc, topo.centre[k], topo.axis[k])
        return replace(
            topo, state=state, target=k_star, climb_map=topo.climb_map & ~cond2,
            climb_seen=topo.climb_seen & ~cond2, climb_z=jnp.where(cond2, jnp.nan, topo.climb_z),
            climb_seen_z=jnp.where(cond2, jnp.nan, topo.climb_seen_z),
            stair=jnp.where(cond2, k_star, jnp.where(cond3, -1, topo.stair)),
            entrance=topo.entrance.at[k].set(jnp.where(cond2, side, topo.entrance[k])),
            arriving=jnp.where(cond3, topo.stair, jnp.where(fail_climb, -1, topo.arriving)),
            arrive_frame=jnp.where(cond3, t, topo.arrive_frame),
            best_dist=jnp.where(reset | fail_go, d, topo.best_dist),
            stall=jnp.where(fail_go, 0, stall),
            fails=fails, unreachable=fails >= c.max_fails)
