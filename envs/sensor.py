"""The depth sensor as 2D occupancy raycasting, and the map update it drives.

Rays are traversed exactly (Amanatides-Woo DDA over 4-connected cells), so a ray can never pass
between two wall cells that touch at a corner: nothing behind a wall is ever marked explored.
Units are cells; a pose is (row, col, yaw) with yaw measured from +col towards +row.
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


def n_ray_steps(range_cells):
    """Most cells a ray of this length can enter (|cos| + |sin| <= sqrt 2), plus the first two."""
    return int(np.ceil(range_cells * np.sqrt(2.0))) + 2


def raycast(cells, pose, hfov, n_rays, range_cells, noise=0.0, key=None):
    """Cast ``n_rays`` over ``hfov`` from ``pose`` through the floor's cells.

    Returns (seen [n_rays, S, 2] cells, seen_ok [n_rays, S], hit [n_rays, 2], hit_ok [n_rays],
    depth [n_rays]): the cells each ray entered before its (measured) depth, and the cell where
    the measured depth ends on an obstacle. ``noise`` is the std of Gaussian depth noise (cells).
    """
    cells = jnp.asarray(cells)
    M = cells.shape[-1]
    steps = n_ray_steps(range_cells)
    theta = ray_angles(pose[2], hfov, n_rays)
    dr, dc = jnp.sin(theta), jnp.cos(theta)
    r0, c0 = pose[0], pose[1]
    cr, cc = jnp.floor(r0).astype(jnp.int32), jnp.floor(c0).astype(jnp.int32)
    step_r = jnp.where(dr >= 0, 1, -1).astype(jnp.int32)
    step_c = jnp.where(dc >= 0, 1, -1).astype(jnp.int32)
    inv_r = 1.0 / jnp.maximum(jnp.abs(dr), _EPS)
    inv_c = 1.0 / jnp.maximum(jnp.abs(dc), _EPS)
    # distance along the ray to the first row / column boundary
    t_r = jnp.where(dr >= 0, cr + 1 - r0, r0 - cr) * inv_r
    t_c = jnp.where(dc >= 0, cc + 1 - c0, c0 - cc) * inv_c

    def body(carry, _):
        r, c, t_r, t_c, t_in, hit_t, hit_rc = carry
        inside = (r >= 0) & (r < M) & (c >= 0) & (c < M)
        blocked = ~inside | ((cells[jnp.clip(r, 0, M - 1), jnp.clip(c, 0, M - 1)] & BLOCKED) > 0)
        first = (hit_t > t_in) & blocked                # the first blocked cell of the ray
        hit_t = jnp.where(first, t_in, hit_t)
        rc = jnp.stack([r, c], -1)
        hit_rc = jnp.where(first[:, None], rc, hit_rc)
        out = (rc, t_in)
        go_r = t_r < t_c
        t_next = jnp.minimum(t_r, t_c)
        r = jnp.where(go_r, r + step_r, r)
        c = jnp.where(go_r, c, c + step_c)
        t_r = jnp.where(go_r, t_r + inv_r, t_r)
        t_c = jnp.where(go_r, t_c, t_c + inv_c)
        return (r, c, t_r, t_c, t_next, hit_t, hit_rc), out

    zeros = jnp.zeros(n_rays)
    init = (jnp.broadcast_to(cr, (n_rays,)), jnp.broadcast_to(cc, (n_rays,)), t_r, t_c,
            zeros, jnp.full((n_rays,), jnp.inf), jnp.zeros((n_rays, 2), jnp.int32))
    (_, _, _, _, _, hit_t, hit_rc), (seen, t_in) = jax.lax.scan(body, init, None, length=steps)
    seen, t_in = jnp.swapaxes(seen, 0, 1), jnp.swapaxes(t_in, 0, 1)
    depth = jnp.minimum(hit_t, range_cells)
    if noise > 0.0:
        depth = jnp.clip(depth + noise * jax.random.normal(key, depth.shape), 0.0, range_cells)
    # free space: cells entered before both the measured depth and the true obstacle
    seen_ok = (t_in < depth[:, None]) & (t_in < hit_t[:, None])
    hit_ok = (hit_t < range_cells) & (depth < range_cells)
    hit = hit_rc
    if noise > 0.0:  # the obstacle is marked where the measured depth ends
        p = depth + 1e-3
        hit = jnp.stack([jnp.floor(r0 + p * dr), jnp.floor(c0 + p * dc)], -1).astype(jnp.int32)
    return seen, seen_ok, hit, hit_ok, depth


def update_belief(belief, seen, seen_ok, hit, hit_ok):
    """OR the sensed cells into the belief map: seen cells EXPLORED, hit cells EXPLORED|OBSTACLE."""
    belief = jnp.asarray(belief)
    M = belief.shape[-1]

    def mark(b, rc, ok, flag):
        rc = rc.reshape(-1, 2)
        ok = ok.reshape(-1) & (rc[:, 0] >= 0) & (rc[:, 0] < M) & (rc[:, 1] >= 0) & (rc[:, 1] < M)
        r = jnp.where(ok, rc[:, 0], M)          # out-of-range index: dropped by the scatter
        c = jnp.where(ok, rc[:, 1], M)
        old = b.at[r, c].get(mode="fill", fill_value=0)
        return b.at[r, c].set(old | flag, mode="drop")

    belief = mark(belief, seen, seen_ok, EXPLORED)
    return mark(belief, hit, hit_ok, EXPLORED | OBSTACLE)
