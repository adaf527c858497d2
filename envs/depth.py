"""An RGB-free depth camera in 3D buildings via ``mjx.ray``, with the hit geom's semantic label.

A pinhole camera at ``camera_height`` above the agent's ground z looks along its yaw, pitched down
by ``camera_pitch_deg`` about its right axis (no roll). Its intrinsics (fx, fy, cx, cy) follow
OpenCV's convention (pixel (v, u) has its centre at (u, v)); the simulator's camera has square
pixels, a horizontal FOV ``hfov_deg`` and the principal point in the image centre
(``hfov_intrinsics``). Pixel (v, u) has the camera-frame direction forward + a right + b up with
a = (u - cx) / fx, b = -(v - cy) / fy: the forward component is 1, so ``mjx.ray``'s distance along
that vector is the depth along the optical axis (z-depth, as a depth camera reports it). Pixels
with no hit within ``range_m`` (z-depth) read ``inf`` and label 0. Labels are the simulator's
semantic sensor: 1 wall, 2 floor, 3 stair (``envs.building`` geom groups + 1), 0 nothing.

``depth_camera`` is one building and one pose; ``jax.vmap`` it over buildings (their
``SceneArrays`` and poses) with one shared mjx Model (every building padded to the same geom
count). ``mjx.ray`` tests every geom per ray (no acceleration structure): cost ~ H x W x geoms.
"""
import contextlib
import io
import math

import jax
import jax.numpy as jnp

with contextlib.redirect_stdout(io.StringIO()) as _said:   # mjx prints that Warp (its GPU backend,
    from mujoco import mjx                                 # not used here: mjx.ray) is missing
_rest = [line for line in _said.getvalue().splitlines() if not line.startswith(
    ("Failed to import warp:", "Failed to import mujoco_warp:"))]
if _rest:
    print("\n".join(_rest))

CAMERA_HEIGHT = 0.88   # m above the ground (a quadruped's / Habitat agent's camera)
# Down-tilt of the simulator's camera. Level, the image's lowest ray (33.4 deg down at 64 x 80 and a
# 79 deg HFOV) is no steeper than a 0.17 / 0.255 m flight (33.7 deg): no tread of a flight going down
# is seen from its top. 20 deg keeps the band's top (1.5 m) in view beyond 2.6 m.
CAMERA_PITCH_DEG = 20.0
HFOV_DEG = 79.0
RANGE_M = 5.0


def hfov_intrinsics(height, width, hfov_deg=HFOV_DEG):
    """(fx, fy, cx, cy) of the simulator's camera: square pixels, horizontal FOV ``hfov_deg``."""
    f = (width / 2) / math.tan(math.radians(hfov_deg) / 2)
    return (f, f, (width - 1) / 2, (height - 1) / 2)


def ray_slopes(height, width, intrinsics):
    """(a [W], b [H]): pixel (v, u) looks along forward + a[u] right + b[v] up."""
    fx, fy, cx, cy = (jnp.asarray(v, jnp.float32) for v in intrinsics)
    return (jnp.arange(width) - cx) / fx, -(jnp.arange(height) - cy) / fy


def pixel_rays(height, width, hfov_deg=HFOV_DEG, intrinsics=None):
    """float32 [H, W, 3] camera-frame directions (forward = 1, right, up) of the pixel centres, of
    the camera with ``intrinsics`` (default: ``hfov_intrinsics``)."""
    if intrinsics is None:
        intrinsics = hfov_intrinsics(height, width, hfov_deg)
    a, b = ray_slopes(height, width, intrinsics)
    return jnp.stack(jnp.broadcast_arrays(jnp.ones((height, width)), a[None, :], b[:, None]), -1)


def camera_frame(pose, camera_height=CAMERA_HEIGHT, camera_pitch_deg=CAMERA_PITCH_DEG):
    """(position [3], rotation [3, 3] with columns forward, right, up) of the camera at ``pose``
    (x, y, z, yaw), pitched down by ``camera_pitch_deg``; z is the ground under the agent."""
    c, s = jnp.cos(pose[3]), jnp.sin(pose[3])
    cp, sp = math.cos(math.radians(camera_pitch_deg)), math.sin(math.radians(camera_pitch_deg))
    rot = jnp.array([[cp * c, s, sp * c], [cp * s, -c, sp * s], [-sp, 0.0, cp]])
    return jnp.stack([pose[0], pose[1], pose[2] + camera_height]), rot


def scene_model(mj_model):
    """The mjx Model shared by every building padded to mj_model's geom count."""
    return mjx.put_model(mj_model)


def depth_camera(model, scene, pose, *, height=64, width=80, hfov_deg=HFOV_DEG, range_m=RANGE_M,
                 camera_height=CAMERA_HEIGHT, camera_pitch_deg=CAMERA_PITCH_DEG):
    """(depth float32 [H, W] z-depth in m, inf beyond range; label int32 [H, W]) at ``pose``
    (x, y, z, yaw) in the building of ``scene`` (``envs.building.SceneArrays``)."""
    m = model.replace(geom_size=scene.geom_size)
    d = mjx.make_data(model).replace(geom_xpos=scene.geom_xpos, geom_xmat=scene.geom_xmat)
    pos, rot = camera_frame(pose, camera_height, camera_pitch_deg)
    vec = pixel_rays(height, width, hfov_deg).reshape(-1, 3) @ rot.T
    dist, geom = jax.vmap(lambda v: mjx.ray(m, d, pos, v))(vec)
    hit = (geom >= 0) & (dist <= range_m)
    depth = jnp.where(hit, dist, jnp.inf).astype(jnp.float32)
    label = jnp.where(hit, scene.geom_label[jnp.maximum(geom, 0)], 0)
    return depth.reshape(height, width), label.reshape(height, width).astype(jnp.int32)
