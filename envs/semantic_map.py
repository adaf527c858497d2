"""Semantic mapping (paper V-A): depth + pose -> point cloud -> the current floor's maps.

The floor map is the 2D world's belief (``envs.sensor`` bits EXPLORED, OBSTACLE, VISITED, M x M
cells of ``resolution`` from ``origin``, rows growing with y) plus the 1 x M x M stair map.
Heights are relative to the current floor's z. A frame marks:
  * OBSTACLE (with EXPLORED) at points of walls / floors whose height is in the agent's band
    ``band`` (default 0.1-1.5 m);
  * EXPLORED at points of the floor (within the band's foot, ``band[0]``, of its height) and at
    stair points of any height; points further below (the floor under a stairwell) mark nothing;
  * EXPLORED along each pixel column's horizontal ray (the camera has no pitch or roll, so every
    pixel of a column looks along one horizontal direction, ``column_directions``), in the cells
    it crosses (samples every 0.7 cells), as far as the furthest of the column's pixels sees free
    space: a pixel's ray is free before its hit (a ray without a hit runs to the camera's range)
    while it is below the band's top (a ray that rises above the band may pass over an obstacle).
    Nothing behind a hit is marked. This is the union of every pixel's free ray, one ray a column;
  * the stair map at stair points (the semantic sensor's label 3, or a detector's mask): stair
    cells are not obstacles, so the 2D planner can drive onto a stair.
Pixels that are not ``valid`` (a real camera's 0 or NaN: no reading) mark nothing; a valid pixel
without a hit (inf, or beyond ``range_m``) is free space up to the range. Points above the band
mark nothing. A hit's cell is taken NUDGE cells beyond it along its ray, inside the surface it hit
(a wall face lies on a cell edge: its cell is the wall's). As in ``envs.sensor.update_belief``, one
scatter-max: flags only move up 0 -> EXPLORED -> EXPLORED | OBSTACLE (a VISITED cell stays free).
``numpy_update_floor_map`` is the plain numpy reference of the same kernel (pixel by pixel).
"""
import math

import jax.numpy as jnp
import numpy as np

from envs.depth import (CAMERA_HEIGHT, HFOV_DEG, RANGE_M, camera_frame, hfov_intrinsics, pixel_rays,
                        ray_slopes)
from envs.building import LABEL_STAIR
from envs.sensor import EXPLORED, OBSTACLE, SAMPLE_STEP

BAND = (0.1, 1.5)                                       # m above the floor: the agent's height band
NUDGE = 0.02                        # cells a hit is pushed along its ray: into the surface it hit
MAX_DIST = RANGE_M / math.cos(math.radians(HFOV_DEG) / 2)  # horizontal length of the longest ray


def depth_to_points(depth, pose, *, hfov_deg=HFOV_DEG, intrinsics=None, camera_height=CAMERA_HEIGHT,
                    range_m=RANGE_M):
    """(points float32 [H, W, 3] in the world, hit bool [H, W], valid bool [H, W]) of a z-depth
    image at ``pose`` (x, y, z, yaw) by the camera of ``intrinsics`` (fx, fy, cx, cy; default the
    simulator's of ``hfov_deg``). Valid: a reading (not NaN, > 0); hit: a reading within
    ``range_m``; a valid pixel without a hit (inf or beyond range) is placed at z-depth ``range_m``."""
    H, W = depth.shape
    pos, rot = camera_frame(pose, camera_height)
    valid = depth > 0                                   # False for NaN
    hit = valid & (depth <= range_m)
    z = jnp.where(hit, depth, range_m)
    points = pos + (pixel_rays(H, W, hfov_deg, intrinsics) * z[..., None]) @ rot.T
    return points.astype(jnp.float32), hit, valid


def column_directions(pose, width, *, hfov_deg=HFOV_DEG, intrinsics=None):
    """float32 [W, 2] unit horizontal (x, y) direction of each pixel column at ``pose``."""
    if intrinsics is None:
        intrinsics = hfov_intrinsics(1, width, hfov_deg)
    a, _ = ray_slopes(1, width, intrinsics)
    c, s = jnp.cos(pose[3]), jnp.sin(pose[3])
    d = jnp.stack([c + a * s, s - a * c], -1)             # forward + a right, (x, y)
    return (d / jnp.sqrt(jnp.sum(d * d, -1, keepdims=True))).astype(jnp.float32)


def max_ray_length(width, range_m=RANGE_M, *, hfov_deg=HFOV_DEG, intrinsics=None):
    """Horizontal length (m) of the image's longest ray at z-depth ``range_m`` (host numbers)."""
    fx, _, cx, _ = (float(v) for v in (intrinsics if intrinsics is not None
                                       else hfov_intrinsics(1, width, hfov_deg)))
    a = max(abs(cx), abs(width - 1 - cx)) / fx
    return range_m * math.sqrt(1.0 + a * a)


def _samples(n_samples, resolution):
    return jnp.arange(n_samples, dtype=jnp.float32) * (SAMPLE_STEP * resolution)


def n_free_samples(max_dist, resolution):
    return int(math.ceil(max_dist / (SAMPLE_STEP * resolution))) + 1


def update_floor_map(belief, stair_map, camera, points, hit, labels, dirs, *, floor_z, origin,
                     resolution, valid=None, band=BAND, max_dist=MAX_DIST):
    """Updated (belief uint8 [M, M], stair_map bool [M, M]) from one frame: ``camera`` [3] the
    rays' origin, ``points`` [H, W, 3], ``hit`` [H, W], ``labels`` [H, W] (``envs.depth``; stair
    pixels are LABEL_STAIR), ``dirs`` [W, 2] the columns' horizontal directions, ``valid`` [H, W]
    (default all), ``floor_z`` the current floor's height, ``origin`` [2] world (x, y) of cell
    (0, 0). Free space: up to ``max_dist`` (m) horizontally."""
    M = belief.shape[-1]
    H, W = hit.shape
    origin = jnp.asarray(origin, jnp.float32)
    valid = jnp.ones((H, W), bool) if valid is None else valid
    pts, ok, lab = points.reshape(-1, 3), (hit & valid).reshape(-1), labels.reshape(-1)
    ray = pts - camera
    pts = pts + (NUDGE * resolution) * ray / jnp.maximum(jnp.sqrt(jnp.sum(ray * ray, -1)), 1e-6)[:, None]
    h = pts[:, 2] - floor_z
    stair = ok & (lab == LABEL_STAIR)
    obstacle = ok & ~stair & (h >= band[0]) & (h <= band[1])
    seen = ok & (stair | (jnp.abs(h) < band[0]))               # the floor (not below it: a drop)
    pval = jnp.where(obstacle, EXPLORED | OBSTACLE, jnp.where(seen, EXPLORED, 0))

    # free space: sample t of column u is free where any valid pixel of the column sees it free
    d = points[..., :2] - camera[:2]
    length = jnp.sqrt(jnp.sum(d * d, -1))                                   # [H, W]
    t = _samples(n_free_samples(max_dist, resolution), resolution)          # [S]
    before = jnp.where(hit[..., None], t < length[..., None] - 1e-3 * resolution,
                       t <= length[..., None])
    z = camera[2] + (t / jnp.maximum(length, 1e-6)[..., None]) * (points[..., None, 2] - camera[2])
    free = jnp.any(valid[..., None] & before & (z - floor_z <= band[1]), axis=0)      # [W, S]
    xy = camera[:2] + t[None, :, None] * dirs[:, None, :]                   # [W, S, 2]

    xy = jnp.concatenate([pts[:, :2], xy.reshape(-1, 2)])
    val = jnp.concatenate([pval, jnp.where(free.reshape(-1), EXPLORED, 0)]).astype(belief.dtype)
    cell = jnp.floor((xy - origin) / resolution).astype(jnp.int32)             # (col, row)
    inside = jnp.all((cell >= 0) & (cell < M), -1)
    flat = jnp.where(inside & (val > 0), cell[:, 1] * M + cell[:, 0], M * M)  # M * M: dropped
    belief = belief.reshape(-1).at[flat].max(val, mode="drop").reshape(M, M)
    sflat = jnp.where(inside[:pts.shape[0]] & stair, flat[:pts.shape[0]], M * M)
    stair_map = stair_map.reshape(-1).at[sflat].set(True, mode="drop").reshape(M, M)
    return belief, stair_map


def map_frame(belief, stair_map, depth, labels, pose, *, floor_z, origin, resolution,
              intrinsics=None, hfov_deg=HFOV_DEG, camera_height=CAMERA_HEIGHT, range_m=RANGE_M,
              band=BAND, max_dist=None):
    """``update_floor_map`` of one z-depth image at ``pose`` (x, y, z, yaw) (the simulator's camera
    of ``hfov_deg``, or a real one's ``intrinsics``). ``max_dist`` (static: it sets the samples
    per ray) defaults to ``max_ray_length``, which needs concrete intrinsics."""
    H, W = depth.shape
    if max_dist is None:
        max_dist = max_ray_length(W, range_m, hfov_deg=hfov_deg, intrinsics=intrinsics)
    points, hit, valid = depth_to_points(depth, pose, hfov_deg=hfov_deg, intrinsics=intrinsics,
                                         camera_height=camera_height, range_m=range_m)
    dirs = column_directions(pose, W, hfov_deg=hfov_deg, intrinsics=intrinsics)
    return update_floor_map(belief, stair_map, camera_frame(pose, camera_height)[0], points, hit,
                            labels, dirs, floor_z=floor_z, origin=origin, resolution=resolution,
                            valid=valid, band=band, max_dist=max_dist)


# ------------------------------------------------------------------------- numpy reference

def numpy_depth_to_points(depth, pose, *, hfov_deg=HFOV_DEG, intrinsics=None,
                          camera_height=CAMERA_HEIGHT, range_m=RANGE_M):
    H, W = depth.shape
    fx, fy, cx, cy = (float(v) for v in (intrinsics if intrinsics is not None
                                         else hfov_intrinsics(H, W, hfov_deg)))
    c, s = math.cos(pose[3]), math.sin(pose[3])
    pos = np.array([pose[0], pose[1], pose[2] + camera_height], np.float32)
    valid = np.nan_to_num(depth, nan=-1.0) > 0
    hit = valid & (depth <= range_m)
    z = np.where(hit, depth, range_m).astype(np.float32)
    points = np.zeros((H, W, 3), np.float32)
    for v in range(H):
        for u in range(W):
            a, b = (u - cx) / fx, -(v - cy) / fy
            ray = np.array([c + a * s, s - a * c, b]) * z[v, u]
            points[v, u] = pos + ray
    return points, hit, valid


def numpy_update_floor_map(belief, stair_map, camera, points, hit, labels, dirs, *, floor_z, origin,
                           resolution, valid=None, band=BAND, max_dist=MAX_DIST):
    belief, stair_map = belief.copy(), stair_map.copy()
    M = belief.shape[0]
    f32 = np.float32
    step = f32(SAMPLE_STEP * resolution)
    n = n_free_samples(max_dist, resolution)
    H, W = hit.shape
    valid = np.ones((H, W), bool) if valid is None else valid

    def mark(x, y, value):
        col = int(np.floor((f32(x) - f32(origin[0])) / f32(resolution)))
        row = int(np.floor((f32(y) - f32(origin[1])) / f32(resolution)))
        if 0 <= row < M and 0 <= col < M:
            belief[row, col] = max(belief[row, col], value)
            return row, col

    for v in range(H):
        for u in range(W):
            if not valid[v, u]:
                continue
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
                    if h > -band[0]:
                        mark(q[0], q[1], EXPLORED)
                elif h <= band[1]:
                    mark(q[0], q[1], EXPLORED | OBSTACLE)
            d = (p[:2] - camera[:2]).astype(f32)
            length = np.sqrt(np.sum(d * d))
            for k in range(n):      # this pixel's free samples, along its column's direction
                t = f32(k) * step
                if t >= length - f32(1e-3 * resolution) if hit[v, u] else t > length:
                    break
                fr = t / max(length, f32(1e-6))
                if camera[2] + fr * (p[2] - camera[2]) - f32(floor_z) <= band[1]:
                    mark(camera[0] + t * dirs[u][0], camera[1] + t * dirs[u][1], EXPLORED)
    return belief, stair_map
