"""Semantic mapping (paper V-A): depth + pose -> point cloud -> the current floor's maps.

The floor map is the 2D world's belief (``envs.sensor`` bits EXPLORED, OBSTACLE, VISITED, M x M
cells of ``resolution`` from ``origin``, rows growing with y) plus the 1 x M x M stair map.
Heights are relative to the current floor's z. A frame marks:
  * OBSTACLE (with EXPLORED) at points of walls / floors whose height is in the agent's band
    ``band`` (default 0.1-1.5 m);
  * EXPLORED at points of the floor (within the band's foot, ``band[0]``, of its height) and at
    stair points of any height; points further below (the floor under a stairwell) mark nothing;
  * EXPLORED along each pixel's free ray, in the cells it crosses (samples every 0.7 cells along
    its horizontal direction), as far as the pixel sees free space: before its hit (a ray without
    a hit runs to the camera's range) while it is below the band's top (a ray that rises above the
    band may pass over an obstacle). Nothing behind a hit is marked. The rays are gathered in
    azimuth bins ahead of the camera (``n_bins``: one cell wide at ``max_dist``): a bin's samples
    are free where any of its pixels' intervals covers them (a difference array, so the cost is
    pixels + bins x samples, not their product) and lie on the bin's centre line;
  * the stair map at stair points (the semantic sensor's label 3, or a detector's mask): stair
    cells are not obstacles, so the 2D planner can drive onto a stair; and each stair cell's world
    z (the highest stair point in it this frame): the heights give a flight's run.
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

from envs.depth import (CAMERA_HEIGHT, CAMERA_PITCH_DEG, HFOV_DEG, RANGE_M, camera_frame,
                        hfov_intrinsics, pixel_rays)
from envs.building import LABEL_STAIR
from envs.sensor import EXPLORED, OBSTACLE, SAMPLE_STEP

BAND = (0.1, 1.5)                                       # m above the floor: the agent's height band
NUDGE = 0.02                        # cells a hit is pushed along its ray: into the surface it hit


def depth_to_points(depth, pose, *, hfov_deg=HFOV_DEG, intrinsics=None, camera_height=CAMERA_HEIGHT,
                    camera_pitch_deg=CAMERA_PITCH_DEG, range_m=RANGE_M):
    """(points float32 [H, W, 3] in the world, hit bool [H, W], valid bool [H, W]) of a z-depth
    image at ``pose`` (x, y, z, yaw) by the camera of ``intrinsics`` (fx, fy, cx, cy; default the
    simulator's of ``hfov_deg``), pitched down by ``camera_pitch_deg``. Valid: a reading (not
    NaN, > 0); hit: a reading within ``range_m``; a valid pixel without a hit (inf or beyond
    range) is placed at z-depth ``range_m``."""
    H, W = depth.shape
    pos, rot = camera_frame(pose, camera_height, camera_pitch_deg)
    valid = depth > 0                                   # False for NaN
    hit = valid & (depth <= range_m)
    z = jnp.where(hit, depth, range_m)
    points = pos + (pixel_rays(H, W, hfov_deg, intrinsics) * z[..., None]) @ rot.T
    return points.astype(jnp.float32), hit, valid


def max_ray_length(shape, range_m=RANGE_M, *, hfov_deg=HFOV_DEG, intrinsics=None,
                   camera_pitch_deg=CAMERA_PITCH_DEG):
    """Horizontal length (m) of the longest ray of an image of ``shape`` (H, W) at z-depth
    ``range_m`` (host numbers): pixel (v, u) runs (cos p + b sin p) forward and a right per metre
    of z-depth, longest at a corner."""
    H, W = shape
    fx, fy, cx, cy = (float(v) for v in (intrinsics if intrinsics is not None
                                         else hfov_intrinsics(H, W, hfov_deg)))
    cp, sp = math.cos(math.radians(camera_pitch_deg)), math.sin(math.radians(camera_pitch_deg))
    a = max(abs(cx), abs(W - 1 - cx)) / fx
    f = max(abs(cp + b * sp) for b in (cy / fy, -(H - 1 - cy) / fy))
    return range_m * math.sqrt(f * f + a * a)


def free_ray_length(shape, intrinsics=None, range_m=RANGE_M, camera_pitch_deg=CAMERA_PITCH_DEG,
                    hfov_deg=HFOV_DEG):
    """The mapping's free-space ray length (m, static: it sets the samples per ray and the bins):
    ``max_ray_length`` rounded up to 0.5 m, so that close intrinsics share one compile and the
    simulator's camera and a robot's with the same numbers map alike."""
    return math.ceil(2 * max_ray_length(shape, range_m, hfov_deg=hfov_deg, intrinsics=intrinsics,
                                        camera_pitch_deg=camera_pitch_deg)) / 2


def n_bins(max_dist, resolution):
    """Azimuth bins over the half-plane ahead of the camera: each a cell wide at ``max_dist``."""
    return max(1, int(math.ceil(math.pi * max_dist / resolution)))


def _samples(n_samples, resolution):
    return jnp.arange(n_samples, dtype=jnp.float32) * (SAMPLE_STEP * resolution)


def n_free_samples(max_dist, resolution):
    return int(math.ceil(max_dist / (SAMPLE_STEP * resolution))) + 1


def free_intervals(camera, points, hit, valid, *, floor_z, band, resolution, n_samples):
    """(lo, hi) int32 [H, W]: the free-space samples k (t = k * SAMPLE_STEP * resolution m from
    the camera, horizontally) of each pixel's ray are lo <= k < hi (empty where lo >= hi)."""
    step = SAMPLE_STEP * resolution
    d = points[..., :2] - camera[:2]
    length = jnp.maximum(jnp.sqrt(jnp.sum(d * d, -1)), 1e-6)
    hi = jnp.where(hit, jnp.ceil((length - 1e-3 * resolution) / step),    # t < length - eps
                   jnp.floor(length / step) + 1)                          # t <= length
    slope = (points[..., 2] - camera[2]) / length            # rise per metre
    head = floor_z + band[1] - camera[2]                     # z - floor_z <= band[1]: t * slope <= head
    bound = head / jnp.where(slope == 0, 1.0, slope) / step
    hi = jnp.where(slope > 0, jnp.minimum(hi, jnp.floor(bound) + 1), hi)
    lo = jnp.where(slope < 0, jnp.maximum(jnp.ceil(bound), 0), 0)
    hi = jnp.where((slope == 0) & (head < 0), 0, jnp.minimum(hi, n_samples))
    return lo.astype(jnp.int32), jnp.where(valid, hi, 0).astype(jnp.int32)


def azimuth_bin(camera, yaw, points, K):
    """int32 [H, W] bin of each pixel's horizontal direction: floor((phi + pi / 2) / pi * K) with
    phi its angle from ``yaw``; pixels behind the camera (|phi| >= pi / 2) get K (no bin)."""
    dx, dy = points[..., 0] - camera[0], points[..., 1] - camera[1]
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    phi = jnp.arctan2(dy * c - dx * s, dx * c + dy * s)
    k = jnp.floor((phi + math.pi / 2) * (K / math.pi)).astype(jnp.int32)
    return jnp.where((k >= 0) & (k < K), k, K)


def bin_directions(yaw, K):
    """float32 [K, 2] unit (x, y) direction of each bin's centre line."""
    phi = yaw + (jnp.arange(K, dtype=jnp.float32) + 0.5) * (math.pi / K) - math.pi / 2
    return jnp.stack([jnp.cos(phi), jnp.sin(phi)], -1).astype(jnp.float32)


def update_floor_map(belief, stair_map, camera, yaw, points, hit, labels, *, floor_z, origin,
                     resolution, max_dist, valid=None, band=BAND):
    """Updated (belief uint8 [M, M], stair_map bool [M, M]) and this frame's stair z (float32
    [M, M] world z, NaN off its stair cells) from one frame: ``camera`` [3] the
    rays' origin, ``yaw`` the camera's heading, ``points`` [H, W, 3], ``hit`` [H, W], ``labels``
    [H, W] (``envs.depth``; stair pixels are LABEL_STAIR), ``valid`` [H, W] (default all),
    ``floor_z`` the current floor's height, ``origin`` [2] world (x, y) of cell (0, 0). Free
    space: up to ``max_dist`` (m, static) horizontally."""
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

    # free space: the union of the pixels' free intervals, per azimuth bin
    S, K = n_free_samples(max_dist, resolution), n_bins(max_dist, resolution)
    lo, hi = free_intervals(camera, points, hit, valid, floor_z=floor_z, band=band,
                            resolution=resolution, n_samples=S)
    k = jnp.where(lo < hi, azimuth_bin(camera, yaw, points, K), K).reshape(-1)
    diff = jnp.zeros((K, S + 1), jnp.int32).at[k, lo.reshape(-1)].add(1, mode="drop")
    diff = diff.at[k, hi.reshape(-1)].add(-1, mode="drop")
    free = jnp.cumsum(diff[:, :S], axis=1) > 0                                # [K, S]
    xy = camera[:2] + _samples(S, resolution)[None, :, None] * bin_directions(yaw, K)[:, None, :]

    xy = jnp.concatenate([pts[:, :2], xy.reshape(-1, 2)])
    val = jnp.concatenate([pval, jnp.where(free.reshape(-1), EXPLORED, 0)]).astype(belief.dtype)
    cell = jnp.floor((xy - origin) / resolution).astype(jnp.int32)             # (col, row)
    inside = jnp.all((cell >= 0) & (cell < M), -1)
    flat = jnp.where(inside & (val > 0), cell[:, 1] * M + cell[:, 0], M * M)  # M * M: dropped
    belief = belief.reshape(-1).at[flat].max(val, mode="drop").reshape(M, M)
    sflat = jnp.where(inside[:pts.shape[0]] & stair, flat[:pts.shape[0]], M * M)
    stair_map = stair_map.reshape(-1).at[sflat].set(True, mode="drop").reshape(M, M)
    z = jnp.full(M * M, -jnp.inf, jnp.float32).at[sflat].max(pts[:, 2], mode="drop").reshape(M, M)
    return belief, stair_map, jnp.where(z > -jnp.inf, z, jnp.nan)


def map_frame(belief, stair_map, depth, labels, pose, *, floor_z, origin, resolution,
              intrinsics=None, hfov_deg=HFOV_DEG, camera_height=CAMERA_HEIGHT,
              camera_pitch_deg=CAMERA_PITCH_DEG, range_m=RANGE_M, band=BAND, max_dist=None):
    """``update_floor_map`` of one z-depth image at ``pose`` (x, y, z, yaw) (the simulator's camera
    of ``hfov_deg``, or a real one's ``intrinsics``), pitched down by ``camera_pitch_deg``.
    ``max_dist`` (static: it sets the samples per ray) defaults to ``free_ray_length``, which needs
    concrete intrinsics."""
    cam = dict(hfov_deg=hfov_deg, intrinsics=intrinsics, camera_pitch_deg=camera_pitch_deg)
    if max_dist is None:
        max_dist = free_ray_length(depth.shape, range_m=range_m, **cam)
    points, hit, valid = depth_to_points(depth, pose, camera_height=camera_height, range_m=range_m, **cam)
    return update_floor_map(belief, stair_map, camera_frame(pose, camera_height, camera_pitch_deg)[0],
                            pose[3], points, hit, labels, floor_z=floor_z, origin=origin,
                            resolution=resolution, valid=valid, band=band, max_dist=max_dist)


# ------------------------------------------------------------------------- numpy reference

def numpy_depth_to_points(depth, pose, *, hfov_deg=HFOV_DEG, intrinsics=None,
                          camera_height=CAMERA_HEIGHT, camera_pitch_deg=CAMERA_PITCH_DEG, range_m=RANGE_M):
    H, W = depth.shape
    fx, fy, cx, cy = (float(v) for v in (intrinsics if intrinsics is not None
                                         else hfov_intrinsics(H, W, hfov_deg)))
    c, s = math.cos(pose[3]), math.sin(pose[3])
    cp, sp = math.cos(math.radians(camera_pitch_deg)), math.sin(math.radians(camera_pitch_deg))
    pos = np.array([pose[0], pose[1], pose[2] + camera_height], np.float32)
    valid = np.nan_to_num(depth, nan=-1.0) > 0
    hit = valid & (depth <= range_m)
    z = np.where(hit, depth, range_m).astype(np.float32)
    points = np.zeros((H, W, 3), np.float32)
    forward, right, up = (np.array([cp * c, cp * s, -sp]), np.array([s, -c, 0.0]),
                          np.array([sp * c, sp * s, cp]))
    for v in range(H):
        for u in range(W):
            a, b = (u - cx) / fx, -(v - cy) / fy
            points[v, u] = pos + (forward + a * right + b * up) * z[v, u]
    return points, hit, valid


def numpy_update_floor_map(belief, stair_map, camera, yaw, points, hit, labels, *, floor_z, origin,
                           resolution, max_dist, valid=None, band=BAND):
    belief, stair_map = belief.copy(), stair_map.copy()
    M = belief.shape[0]
    f32 = np.float32
    step = f32(SAMPLE_STEP * resolution)
    n, K = n_free_samples(max_dist, resolution), n_bins(max_dist, resolution)
    H, W = hit.shape
    valid = np.ones((H, W), bool) if valid is None else valid
    free = np.zeros((K, n), bool)
    stair_z = np.full((M, M), np.nan, np.float32)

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
                        stair_z[rc] = np.fmax(stair_z[rc], q[2])
                elif h < band[0]:
                    if h > -band[0]:
                        mark(q[0], q[1], EXPLORED)
                elif h <= band[1]:
                    mark(q[0], q[1], EXPLORED | OBSTACLE)
            d = (p[:2] - camera[:2]).astype(f32)
            phi = math.atan2(d[1], d[0]) - float(yaw)
            phi = (phi + math.pi) % (2 * math.pi) - math.pi           # from the yaw, in [-pi, pi)
            k = math.floor((phi + math.pi / 2) * K / math.pi)
            if not 0 <= k < K:
                continue                                                 # behind the camera
            length = max(np.sqrt(np.sum(d * d)), f32(1e-6))
            for j in range(n):      # this pixel's free samples, gathered in its azimuth bin
                t = f32(j) * step
                if t >= length - f32(1e-3 * resolution) if hit[v, u] else t > length:
                    break
                if camera[2] + t / length * (p[2] - camera[2]) - f32(floor_z) <= band[1]:
                    free[k, j] = True
    phi = f32(yaw) + (np.arange(K, dtype=f32) + f32(0.5)) * f32(math.pi / K) - f32(math.pi / 2)
    for k, j in zip(*np.nonzero(free)):       # a bin's samples lie on its centre line
        t = f32(j) * step
        mark(camera[0] + t * np.cos(phi[k]), camera[1] + t * np.sin(phi[k]), EXPLORED)
    return belief, stair_map, stair_z
