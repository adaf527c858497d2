"""The depth sensor as 2D occupancy raycasting, and the map update it drives.

Every ray is sampled at once (no sequential marching: GPU-friendly), densely enough that the
cells a ray passes through are known exactly; a ray stops at the first blocked cell it touches,
so a ray never passes between two wall cells that meet at a corner and nothing behind a wall is
ever marked explored. Units are cells; a pose is (row, col, yaw), yaw from +col towards +row.
"""
import jax
import jax.numpy as jnp
import numpy as np

from envs.floor import BLOCKED

# Belief-map flags (bits of EnvState.belief): what the agent knows.
EXPLORED, OBSTACLE, VISITED = 1, 2, 4

_EPS = 1e-6


def ray_angles(yaw, hfov, n_rays):
    return yaw + jnp.linspace(-hfov / 2, hfov / 2, n_rays)


SAMPLE_STEP = 0.7  # cells between samples along a ray: < 1/sqrt(2), so at most one row and one
                   # column boundary lie between two samples


def n_ray_samples(range_cells):
    return int(np.ceil(range_cells / SAMPLE_STEP)) + 1


def raycast(cells, pose, hfov, n_rays, range_cells, noise=0.0, key=None):
    """Cast ``n_rays`` over ``hfov`` from ``pose`` through the floor's cells, all samples at once.

    Each ray is sampled every SAMPLE_STEP cells. Two consecutive samples are in the same cell, in
    4-neighbours, or in diagonal cells; in the last case the ray passed through one of the two
    cells beside both, and the ray stops if either is blocked (a ray grazing a wall's corner
    stops there). So a ray stops at the first blocked cell it touches, and the cells it reports
    as seen are exactly the sampled cells before that: a 4-connected free path from the agent.

    Returns (seen [n_rays, S, 2] cells, seen_ok [n_rays, S], hit [n_rays, 2], hit_ok [n_rays],
    depth [n_rays]) with depth in cells (``noise``: std of Gaussian depth noise, cells).
    """
    cells = jnp.asarray(cells)
    M = cells.shape[-1]
    S = n_ray_samples(range_cells)
    theta = ray_angles(pose[2], hfov, n_rays)
    d = jnp.stack([jnp.sin(theta), jnp.cos(theta)], -1)                   # [R, 2] (row, col)
    t = jnp.arange(S, dtype=jnp.float32) * SAMPLE_STEP                    # [S]
    rc = jnp.floor(pose[:2] + t[None, :, None] * d[:, None, :]).astype(jnp.int32)  # [R, S, 2]

    def blocked(r, c):
        inside = (r >= 0) & (r < M) & (c >= 0) & (c < M)
        return ~inside | ((cells[jnp.clip(r, 0, M - 1), jnp.clip(c, 0, M - 1)] & BLOCKED) > 0)

    r, c = rc[..., 0], rc[..., 1]
    at = blocked(r, c)                                                    # [R, S]
    # between sample k and k+1 along a diagonal step: the two side cells
    diag = (r[:, 1:] != r[:, :-1]) & (c[:, 1:] != c[:, :-1])
    side1 = blocked(r[:, 1:], c[:, :-1])
    side2 = blocked(r[:, :-1], c[:, 1:])
    between = diag & (side1 | side2)                                      # [R, S-1]
    # events in ray order: sample 0, gap 0, sample 1, gap 1, ...; the first one stops the ray
    events = jnp.concatenate([at[:, :-1, None], between[..., None]], -1).reshape(n_rays, -1)
    events = jnp.concatenate([events, at[:, -1:]], -1)                    # [R, 2S-1]
    first = jnp.argmax(events, axis=1)
    stopped = jnp.any(events, axis=1)
    k = first // 2
    is_gap = (first % 2) == 1
    hit_t = jnp.where(stopped, t[k] + jnp.where(is_gap, 0.5 * SAMPLE_STEP, 0.0), jnp.inf)
    hit_rc = jnp.take_along_axis(rc, k[:, None, None], axis=1)[:, 0]
    k1 = jnp.minimum(k + 1, S - 1)
    next_rc = jnp.take_along_axis(rc, k1[:, None, None], axis=1)[:, 0]
    side_rc = jnp.where(jnp.take_along_axis(side1, jnp.minimum(k, S - 2)[:, None], 1),
                        jnp.stack([next_rc[:, 0], hit_rc[:, 1]], -1),
                        jnp.stack([hit_rc[:, 0], next_rc[:, 1]], -1))
    hit_rc = jnp.where(is_gap[:, None], side_rc, hit_rc)
    depth = jnp.minimum(hit_t, range_cells)
    if noise > 0.0:
        depth = jnp.clip(depth + noise * jax.random.normal(key, depth.shape), 0.0, range_cells)
    # free space: sampled cells before the stop and before the measured depth; a cell sampled
    # twice in a row is reported once
    n_before = jnp.where(stopped, k + is_gap.astype(jnp.int32), S)        # samples before stop
    first_in_cell = jnp.concatenate([jnp.ones((n_rays, 1), bool),
                                     (r[:, 1:] != r[:, :-1]) | (c[:, 1:] != c[:, :-1])], 1)
    seen_ok = (jnp.arange(S)[None, :] < n_before[:, None]) & (t[None, :] < depth[:, None]) \
        & (t[None, :] < range_cells) & first_in_cell
    hit_ok = stopped & (hit_t < range_cells) & (depth < range_cells)
    hit = hit_rc
    if noise > 0.0:  # the obstacle is marked where the measured depth ends
        p = pose[:2] + (depth + 1e-3)[:, None] * d
        hit = jnp.floor(p).astype(jnp.int32)
    return rc, seen_ok, hit, hit_ok, depth


def update_belief(belief, seen, seen_ok, hit, hit_ok):
    """Mark sensed cells: seen cells EXPLORED, hit cells EXPLORED | OBSTACLE.

    One scatter-max, no read-back: a cell's flags only ever move up the chain
    0 -> EXPLORED (1) -> EXPLORED|OBSTACLE (3) or EXPLORED|VISITED (5), so max is OR here
    (a visited cell stays free even if a noisy ray later ends on it).
    """
    belief = jnp.asarray(belief)
    M = belief.shape[-1]
    rc = jnp.concatenate([seen.reshape(-1, 2), hit.reshape(-1, 2)])
    ok = jnp.concatenate([seen_ok.reshape(-1), hit_ok.reshape(-1)])
    val = jnp.concatenate([jnp.full(seen_ok.size, EXPLORED, belief.dtype),
                           jnp.full(hit_ok.size, EXPLORED | OBSTACLE, belief.dtype)])
    flat = jnp.where(ok, rc[:, 0] * M + rc[:, 1], M * M)      # out of range: dropped
    ok_rc = (rc[:, 0] >= 0) & (rc[:, 0] < M) & (rc[:, 1] >= 0) & (rc[:, 1] < M)
    flat = jnp.where(ok_rc, flat, M * M)
    return belief.reshape(-1).at[flat].max(val, mode="drop").reshape(M, M)


def mark_visited(belief, pose):
    """The agent's cell joins the visited trail (it is free and seen: EXPLORED | VISITED)."""
    r, c = jnp.floor(pose[0]).astype(jnp.int32), jnp.floor(pose[1]).astype(jnp.int32)
    return belief.at[r, c].max(jnp.uint8(EXPLORED | VISITED))
