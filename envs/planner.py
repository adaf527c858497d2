"""The local planner: a geodesic distance field (first-order Eikonal) and the action that follows it.

The paper uses the Fast Marching Method. FMM's heap does not vectorise, so the same first-order
upwind Eikonal equation |grad u| = 1 is solved by red-black sweeps: every cell of one colour of a
checkerboard takes the standard two-point upwind update from its four neighbours, then every
cell of the other. Run to convergence it agrees with scikit-fmm
(``order=1``; see tests/test_planner.py for the tolerance).

In the world the field lives on a coarse planning window (the local map at decision time, every
``stride`` cells pooled) and is warm-started: a few sweeps per frame on the current known map, so it
tracks obstacles as they are discovered and costs a fixed amount per frame. Known obstacles are
dilated by the agent's radius; unknown space counts as free (it is what the agent explores); values
that a new obstacle invalidates are raised back to their source at once. The goal is a soft source:
every free cell starts at ``goal_weight`` x its straight-line distance to the goal, so before the
wave arrives the agent heads straight for the goal, a goal in an obstacle or in unreachable space
leads to the reachable cell nearest to it, and the planner can never hang: the field is finite and
descending it always ends at a local minimum.
"""
import jax
import jax.numpy as jnp
import numpy as np

BIG = 1e6  # the field's value in blocked cells


def eikonal_update(u):
    """The first-order upwind Eikonal update of every cell from its neighbours (unit speed, unit
    cells)."""
    p = jnp.pad(u, 1, constant_values=BIG)
    a = jnp.minimum(p[:-2, 1:-1], p[2:, 1:-1])   # best vertical neighbour
    b = jnp.minimum(p[1:-1, :-2], p[1:-1, 2:])   # best horizontal neighbour
    lo, hi = jnp.minimum(a, b), jnp.maximum(a, b)
    two = 0.5 * (a + b + jnp.sqrt(jnp.maximum(2.0 - (a - b) ** 2, 0.0)))
    return jnp.where(hi - lo >= 1.0, lo + 1.0, two)


def relax(u, blocked, source, iters, unroll=1):
    """``iters`` sweeps of u = min(source, eikonal_update(u)), blocked cells at BIG, red-black:
    even sweeps update the cells whose row + column is even, odd sweeps the others.

    A cell whose neighbours no longer support its value (a path through it was cut by a newly
    found obstacle) is raised straight back to its source value instead of creeping up one cell
    per sweep, so the field stays an upper bound and the agent never waits in a stale pit.
    Updating all cells at once (Jacobi) with that rule lets neighbours that hold each other up
    swap values every sweep (one raised, the other lowered from it; seen as a checkerboard round
    an agent standing on a stair landing). Red-black, a cell's neighbours are all of the other
    colour and move in the sweep between: a stale field settles in fewer sweeps
    (tests/test_planner.py).
    """
    red = (jnp.arange(u.shape[-2])[:, None] + jnp.arange(u.shape[-1])) % 2 == 0

    def body(i, u):
        t = jnp.minimum(source, eikonal_update(u))
        new = jnp.where(t > u + 1e-3, source, t)
        return jnp.where(blocked, BIG, jnp.where(red == (i % 2 == 0), new, u))
    return jax.lax.fori_loop(0, iters, body, u, unroll=unroll)


def soft_source(shape, goal, goal_weight):
    """goal_weight x the Euclidean distance of each cell centre to ``goal`` (cells, (row, col))."""
    r = jnp.arange(shape[0], dtype=jnp.float32)[:, None] + 0.5
    c = jnp.arange(shape[1], dtype=jnp.float32)[None, :] + 0.5
    d = jnp.sqrt((r - goal[0]) ** 2 + (c - goal[1]) ** 2)
    return jnp.where(d < 0.5, 0.0, goal_weight * d)


def dilate(mask, offsets):
    """Binary dilation of ``mask`` by the footprint ``offsets`` (from floor.disk_offsets)."""
    h, w = mask.shape
    k = int(np.abs(offsets).max()) if len(offsets) else 0
    p = jnp.pad(mask, k)
    out = jnp.zeros_like(mask)
    for dr, dc in offsets:  # a static footprint of a few dozen offsets
        out = out | p[k - dr:k - dr + h, k - dc:k - dc + w]
    return out


def coarse_blocked(obstacle, stride, offsets):
    """Known obstacles of a fine window, max-pooled by ``stride`` and dilated by the agent
    (``offsets``: its disk in planner cells). Conservative: passages narrower than about 0.55 m
    are closed (dilating on the fine map instead, exact or with a margin, was measured and lost
    floors in buildings: RESULTS, "The planner's c-space")."""
    h, w = obstacle.shape
    pooled = obstacle.reshape(h // stride, stride, w // stride, stride).any(axis=(1, 3))
    return dilate(pooled, offsets)


def ring_offsets(n_dirs, radius):
    a = np.arange(n_dirs) * 2 * np.pi / n_dirs
    return np.stack([np.sin(a), np.cos(a)], -1) * radius, a


def lookup(field, rc):
    """Nearest-cell values of ``field`` at continuous (row, col) points; BIG outside."""
    h, w = field.shape
    r = jnp.floor(rc[..., 0]).astype(jnp.int32)
    c = jnp.floor(rc[..., 1]).astype(jnp.int32)
    ok = (r >= 0) & (r < h) & (c >= 0) & (c < w)
    return jnp.where(ok, field[jnp.clip(r, 0, h - 1), jnp.clip(c, 0, w - 1)], BIG)


FORWARD, LEFT, RIGHT = 0, 1, 2


def follow(field, pos, yaw, ring, ring_angles, turn, tolerance=1e-3):
    """The low-level action that descends ``field`` from ``pos`` (continuous field cells).

    Looks at the field on a ring of points around the agent; the lowest is the short-term goal.
    Forward when it lies within ``turn`` of the heading, else turn towards it. At a local minimum
    (the goal, or the reachable cell nearest to it) the agent turns in place (it scans).
    Returns (action, arrived, the short-term goal point).
    """
    here = lookup(field, pos)
    vals = lookup(field, pos + ring)
    k = jnp.argmin(vals)
    arrived = vals[k] >= here - tolerance
    d = ring_angles[k] - yaw
    delta = jnp.arctan2(jnp.sin(d), jnp.cos(d))   # wrapped to (-pi, pi]
    action = jnp.where(jnp.abs(delta) <= turn, FORWARD, jnp.where(delta > 0, LEFT, RIGHT))
    return jnp.where(arrived, LEFT, action), arrived, pos + ring[k]
