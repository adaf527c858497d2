"""Semantic mapping (paper V-A): depth + pose -> point cloud -> the current floor's maps.

The floor map is the 2D world's belief (``envs.sensor`` bits EXPLORED, OBSTACLE, VISITED, M x M
cells of ``resolution`` from ``origin``, rows growing with y) plus the 1 x M x M stair map.
Heights are relative to the current floor's z. A frame marks:
  * OBSTACLE (with EXPLORED) at points of walls / floors whose height is in the agent's band
    ``band`` (default 0.1-1.5 m);
  * EXPLORED at points below the band (the floor) and at stair points of any height;
  * EXPLORED along the rays of every ``free_stride``-th pixel row, in the cells it crosses (samples every
    0.7 cells of its horizontal projection) before its hit, while the ray is below the band's top
    (a ray that rises above the band may pass over an obstacle); a ray without a hit runs to the
    camera's range. Nothing behind a hit is marked;
  * the stair map at stair points (the semantic sensor's label 3): stair cells are not obstacles,
    so the 2D planner can drive onto a stair.
Points above the band mark nothing. A hit's cell is taken NUDGE cells beyond it along its ray,
inside the surface it hit (a wall face lies on a cell edge: its cell is the wall's). As in ``envs.sensor.update_belief``, one scatter-max: flags
only move up 0 -> EXPLORED -> EXPLORED | OBSTACLE (a VISITED cell stays free).
``numpy_update_floor_map`` is the plain numpy reference of the same kernel.
"""
import math

import jax.numpy as jnp
import numpy as np

from envs.depth import CAMERA_HEIGHT, HFOV_DEG, RANGE_M, camera_frame, pixel_rays
from envs.building import LABEL_STAIR
from envs.sensor import EXPLORED, OBSTACLE, SAMPLE_STEP

BAND = (0.1, 1.5)                                       # m above the floor: the agent's height band
NUDGE = 0.02                        # cells a hit is pushed along its ray: into the surface it hit
MAX_DIST = RANGE_M / math.cos(math.radians(HFOV_DEG) / 2)  # horizontal length of the longest ray


def depth_to_points(depth, pose, *, hfov_deg=HFOV_DEG, camera_height=CAMERA_HEIGHT,
                    range_m=RANGE_M):
    """(points float32 [H, W, 3] in the world, hit bool [H, W]) of a z-depth image at ``pose``
    (x, y, z, yaw); a pixel without a hit (inf) is placed at z-depth ``range_m`` with hit False."""
    H, W = depth.shape
    pos, rot = camera_frame(pose, camera_height)
    hit = jnp.isfinite(depth)
    z = jnp.where(hit, depth, range_m)
    points = pos + (pixel_rays(H, W, hfov_deg) * z[..., None]) @ rot.T
    return points.astype(jnp.float32), hit


def _samples(n_samples, resolution):
    return jnp.arange(n_samples, dtype=jnp.float32) * (SAMPLE_STEP * resolution)


def n_free_samples(max_dist, resolution):
    return int(math.ceil(max_dist / (SAMPLE_STEP * resolution))) + 1


def update_floor_map(belief, stair_map, camera, points, hit, labels, *, floor_z, origin,
                     resolution, band=BAND, free_stride=2, max_dist=MAX_DIST):
    """Updated (belief uint8 [M, M], stair_map bool [M, M]) from one frame: ``camera`` [3] the
    rays' origin, ``points`` [H, W, 3], ``hit`` [H, W], ``labels`` [H, W] (``envs.depth``),
    ``floor_z`` the current floor's height, ``origin`` [2] world (x, y) of cell (0, 0).
    Free-space rays: every ``free_stride``-th pixel row, up to ``max_dist`` (m) horizontally."""
    M = belief.shape[-1]
    origin = jnp.asarray(origin, jnp.float32)
    pts, ok, lab = points.reshape(-1, 3), hit.reshape(-1), labels.reshape(-1)
    ray = pts - camera
    pts = pts + (NUDGE * resolution) * ray / jnp.maximum(jnp.sqrt(jnp.sum(ray * ray, -1)), 1e-6)[:, None]
    h = pts[:, 2] - floor_z
    stair = ok & (lab == LABEL_STAIR)
    obstacle = ok & ~stair & (h >= band[0]) & (h <= band[1])
    seen = ok & (stair | (h < band[0]))
    pval = jnp.where(obstacle, EXPLORED | OBSTACLE, jnp.where(seen, EXPLORED, 0))

    # free space along the rays
    ray_end = points[::free_stride].reshape(-1, 3)
    ray_hit = hit[::free_stride].reshape(-1)
    d = ray_end[:, :2] - camera[:2]
    length = jnp.sqrt(jnp.sum(d * d, -1))
    t = _samples(n_free_samples(max_dist, resolution), resolution)
    frac = t[None, :] / jnp.maximum(length, 1e-6)[:, None]                 # [R, S]
    xy = camera[:2] + frac[..., None] * d[:, None, :]
    z = camera[2] + frac * (ray_end[:, None, 2] - camera[2])
    before = jnp.where(ray_hit[:, None], t[None, :] < length[:, None] - 1e-3 * resolution,
                       t[None, :] <= length[:, None])
    free = before & (z - floor_z <= band[1])

    xy = jnp.concatenate([pts[:, :2], xy.reshape(-1, 2)])
    val = jnp.concatenate([pval, jnp.where(free.reshape(-1), EXPLORED, 0)]).astype(belief.dtype)
    cell = jnp.floor((xy - origin) / resolution).astype(jnp.int32)             # (col, row)
    inside = jnp.all((cell >= 0) & (cell < M), -1)
    flat = jnp.where(inside & (val > 0), cell[:, 1] * M + cell[:, 0], M * M)  # M * M: dropped
    belief = belief.reshape(-1).at[flat].max(val, mode="drop").reshape(M, M)
    sflat = jnp.where(inside[:pts.shape[0]] & stair, flat[:pts.shape[0]], M * M)
    stair_map = stair_map.reshape(-1).at[sflat].set(True, mode="drop").reshape(M, M)
    return belief, stair_map


# ------------------------------------------------------------------------- numpy reference

def numpy_depth_to_points(depth, pose, *, hfov_deg=HFOV_DEG, camera_height=CAMERA_HEIGHT,
                          range_m=RANGE_M):
    H, W = depth.shape
    f = (W / 2) / math.tan(math.radians(hfov_deg) / 2)
    c, s = math.cos(pose[3]), math.sin(pose[3])
    pos = np.array([pose[0], pose[1], pose[2] + camera_height], np.float32)
    hit = np.isfinite(depth)
    z = np.where(hit, depth, range_m).astype(np.float32)
    points = np.zeros((H, W, 3), np.float32)
    for v in range(H):
        for u in range(W):
            a, b = (u + 0.5 - W / 2) / f, -(v + 0.5 - H / 2) / f
            ray = np.array([c + a * s, s - a * c, b]) * z[v, u]
            points[v, u] = pos + ray
    return points, hit


def numpy_update_floor_map(belief, stair_map, camera, points, hit, labels, *, floor_z, origin,
                           resolution, band=BAND, free_stride=2, max_dist=MAX_DIST):
    belief, stair_map = belief.copy(), stair_map.copy()
    M = belief.shape[0]
    f32 = np.float32
    step = f32(SAMPLE_STEP * resolution)
    n = n_free_samples(max_dist, resolution)

    def mark(x, y, value):
        col = int(np.floor((f32(x) - f32(origin[0])) / f32(resolution)))
        row = int(np.floor((f32(y) - f32(origin[1])) / f32(resolution)))
        if 0 <= row < M and 0 <= col < M:
            belief[row, col] = max(belief[row, col], value)
            return row, col

    H, W = hit.shape
    for v in range(H):
        for u in range(W):
            p = points[v, u]
            ray = (p - camera).astype(f32)
            q = p + f32(NUDGE * resolution) * ray / max(np.sqrt(np.sum(ray * ray)), f32(1e-6))
            h = f32(q[2] - f32(floor_z))
            if hit[v, u]:
                if labels[v, u] == LABEL_STAIR:
                    rc = mark(q[0], q[1], EXPLORED)
                    if rc:
                        stair_map[rc] = True
                elif h < band[0]:
                    mark(q[0], q[1], EXPLORED)
                elif h <= band[1]:
                    mark(q[0], q[1], EXPLORED | OBSTACLE)
            if v % free_stride:
                continue
            d = (p[:2] - camera[:2]).astype(f32)
            length = np.sqrt(np.sum(d * d))
            for k in range(n):
                t = f32(k) * step
                if t >= length - f32(1e-3 * resolution) if hit[v, u] else t > length:
                    break
                fr = t / max(length, f32(1e-6))
                if camera[2] + fr * (p[2] - camera[2]) - f32(floor_z) <= band[1]:
                    mark(camera[0] + fr * d[0], camera[1] + fr * d[1], EXPLORED)
    return belief, stair_map
