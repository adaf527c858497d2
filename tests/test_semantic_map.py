"""Semantic mapping (envs/semantic_map.py): the kernel against its numpy reference, the camera's
geometry (intrinsics, pitch, the free rays' azimuth bins), and depth frames of real mjx scenes."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import depth, semantic_map
from envs.building import STAIR, generate_building, make_building, mjx_scene, stair_ends
from envs.floor import OCCUPIED, OUTSIDE
from lite_jax import topology as T
from lite_jax.multifloor import depth_scenes
from envs.sensor import EXPLORED, OBSTACLE


def random_frame(rng, H=6, W=8, M=48):
    camera = np.array([1.2, 1.2, 0.88], np.float32) + rng.uniform(-0.1, 0.1, 3).astype(np.float32)
    points = (camera + rng.uniform(-2.5, 2.5, (H, W, 3)) * [1, 1, 0.6]).astype(np.float32)
    hit = rng.random((H, W)) < 0.8
    labels = rng.integers(0, 4, (H, W)).astype(np.int32)
    yaw = np.float32(rng.uniform(-np.pi, np.pi))          # points all round: some behind the camera
    belief = rng.choice(np.array([0, 1, 3, 5], np.uint8), (M, M), p=[0.7, 0.1, 0.1, 0.1])
    stair = rng.random((M, M)) < 0.05
    valid = rng.random((H, W)) < 0.9
    return (belief, stair, camera, yaw, points, hit, labels), valid


def test_semantic_map_matches_numpy_reference():
    rng = np.random.default_rng(0)
    kw = dict(floor_z=0.1, origin=(0.0, -0.05), resolution=0.05, max_dist=2.0)
    update = jax.jit(lambda *a, valid: semantic_map.update_floor_map(*a, valid=valid, **kw))
    for _ in range(4):
        frame, valid = random_frame(rng)
        got = update(*frame, valid=valid)
        want = semantic_map.numpy_update_floor_map(*frame, valid=valid, **kw)
        np.testing.assert_array_equal(got[0], want[0])
        np.testing.assert_array_equal(got[1], want[1])
        np.testing.assert_array_equal(got[2], want[2])                  # stair z (NaN off them)
        assert np.isfinite(want[2]).sum() > 0 and np.all(want[1][np.isfinite(want[2])])   # z on stair cells
    d = rng.uniform(0.2, 6.0, (6, 8)).astype(np.float32)
    d[rng.random(d.shape) < 0.2] = np.inf
    d[0, :3] = [np.nan, 0.0, 7.0]                      # no reading twice, beyond range once
    pose = np.array([1.0, -2.0, 3.0, 0.7], np.float32)
    for k, pitch in ((None, 0.0), (None, 20.0), ((5.0, 6.0, 3.2, 2.9), -7.5)):  # sim's, a real K
        cam = dict(intrinsics=k, camera_pitch_deg=pitch)
        pts, hit, valid = semantic_map.depth_to_points(jnp.asarray(d), jnp.asarray(pose), **cam)
        pts_np, hit_np, valid_np = semantic_map.numpy_depth_to_points(d, pose, **cam)
        np.testing.assert_allclose(pts, pts_np, atol=1e-5)
        np.testing.assert_array_equal(hit, hit_np)
        np.testing.assert_array_equal(valid, valid_np)
        assert not valid[0, 0] and not valid[0, 1] and valid[0, 2] and not hit[0, 2]


def test_pitched_camera_geometry():
    """The optical axis points down by the pitch; the longest horizontal ray is a corner's."""
    pose = jnp.array([2.0, 3.0, 0.5, 0.9])
    k = (30.0, 28.0, 19.0, 13.5)
    for pitch in (0.0, 25.0):
        pos, rot = depth.camera_frame(pose, 0.88, pitch)
        np.testing.assert_allclose(rot.T @ rot, np.eye(3), atol=1e-6)
        assert float(np.degrees(np.arcsin(-rot[2, 0]))) == pytest.approx(pitch, abs=1e-4)
        pts, hit, _ = semantic_map.depth_to_points(jnp.full((24, 40), np.inf), pose, intrinsics=k,
                                                   camera_pitch_deg=pitch)
        assert not np.any(hit)
        length = np.linalg.norm(np.asarray(pts[..., :2] - pos[:2]), axis=-1)
        assert semantic_map.max_ray_length((24, 40), 5.0, intrinsics=k, camera_pitch_deg=pitch) \
            == pytest.approx(length.max(), rel=1e-5)


def test_bins_carve_each_pixels_own_free_ray():
    """The free space gathered in azimuth bins lies within a cell of the cells that every pixel's
    free ray crosses along its own direction, and covers them, for a pitched camera."""
    res, M = 0.05, 300
    pose = np.array([6.0, 6.0, 0.0, 0.4], np.float32)
    rng = np.random.default_rng(3)
    d = rng.uniform(0.4, 6.0, (24, 40)).astype(np.float32)
    d[rng.random(d.shape) < 0.3] = np.inf
    for pitch in (0.0, 30.0):
        cam = dict(hfov_deg=79.0, camera_pitch_deg=pitch)
        max_dist = semantic_map.max_ray_length(d.shape, 5.0, **cam)
        pts, hit, valid = (np.asarray(x) for x in semantic_map.depth_to_points(jnp.asarray(d), pose, **cam))
        camera = np.asarray(depth.camera_frame(pose, 0.88, pitch)[0])
        got, _, _ = semantic_map.update_floor_map(
            jnp.zeros((M, M), jnp.uint8), jnp.zeros((M, M), bool), camera, pose[3], pts,
            np.zeros_like(hit), np.zeros(hit.shape, np.int32), floor_z=0.0, origin=(0.0, 0.0),
            resolution=res, max_dist=max_dist, valid=valid)                   # free space only
        got = np.asarray(got) > 0
        want = np.zeros((M, M), bool)                                         # pixel by pixel
        t = np.arange(semantic_map.n_free_samples(max_dist, res)) * 0.7 * res
        v = pts[..., :2] - camera[:2]
        length = np.linalg.norm(v, axis=-1)
        z = camera[2] + t / length[..., None] * (pts[..., None, 2] - camera[2])
        free = (t < length[..., None]) & (z <= semantic_map.BAND[1])
        xy = camera[:2] + t[:, None] * (v / length[..., None])[..., None, :]
        cell = np.floor(xy[free] / res).astype(int)
        want[cell[:, 1], cell[:, 0]] = True
        near = lambda a: np.any([np.roll(a, (i, j), (0, 1)) for i in (-1, 0, 1) for j in (-1, 0, 1)], 0)
        assert got.sum() > 2000 and want.sum() > 2000
        assert np.all(near(want)[got]) and np.all(near(got)[want])


def test_nothing_behind_a_wall_is_explored():
    M = 96
    occ = np.zeros((M, M), bool)
    occ[8:88, 8:10] = occ[8:88, 86:88] = occ[8:10, 8:88] = occ[86:88, 8:88] = True
    occ[8:88, 50:53] = True                              # a wall across the room at x = 2.5 m
    cells = np.where(occ, OCCUPIED, 0).astype(np.uint8)
    cells[:, :8] = cells[:, 88:] = cells[:8] = cells[88:] = OUTSIDE
    b = make_building(cells[None], [0.0])
    m, scene = mjx_scene(b)
    model = depth.scene_model(m)
    belief, stair = jnp.zeros((M, M), jnp.uint8), jnp.zeros((M, M), bool)
    for yaw in np.linspace(-0.6, 0.6, 4):
        pose = jnp.array([1.6, 2.4, 0.0, yaw], jnp.float32)
        d, lab = depth.depth_camera(model, scene, pose, height=32, width=40)
        belief, stair, _ = semantic_map.map_frame(belief, stair, d, lab, pose, floor_z=0.0,
                                               origin=b.origin, resolution=0.05)
    belief = np.asarray(belief)
    assert not np.any(belief[:, 53:] & EXPLORED)        # behind the wall
    assert np.all(occ[(belief & OBSTACLE) > 0])          # obstacles only on walls
    assert np.all(belief[40:56, 50] & OBSTACLE)          # the wall's face ahead
    assert (belief[10:86, 10:50] & EXPLORED).mean() > 0.3 and not np.any(stair)


def test_points_below_the_floor_mark_nothing():
    """A point well below the floor (the floor under a stairwell, seen through it) says nothing of
    this floor; a floor point marks EXPLORED, a wall point in the band an obstacle, a stair point
    below the floor (a flight going down) the stair map."""
    camera = np.array([0.025, 0.025, 0.88], np.float32)                 # cell (0, 0)
    points = np.array([[[1.025, 0.525, -2.0], [1.525, 0.525, 0.0], [0.525, 1.525, 0.8],
                        [1.025, 1.525, -1.0]]], np.float32)
    labels = np.array([[2, 2, 1, 3]], np.int32)
    args = (np.zeros((48, 48), np.uint8), np.zeros((48, 48), bool), camera, np.float32(0.0), points,
            np.ones((1, 4), bool), labels)
    kw = dict(floor_z=0.0, origin=(0.0, 0.0), resolution=0.05, max_dist=0.0)   # no free rays
    for belief, stair, z in (semantic_map.update_floor_map(*map(jnp.asarray, args), **kw),
                             semantic_map.numpy_update_floor_map(*args, **kw)):
        belief, stair, z = np.asarray(belief), np.asarray(stair), np.asarray(z)
        assert z[30, 20] == pytest.approx(-1.0, abs=0.01) and np.isnan(z[10, 30])
        assert belief[10, 20] == 0                                       # below the floor
        assert belief[10, 30] == EXPLORED                                # the floor
        assert belief[30, 10] == EXPLORED | OBSTACLE                     # a wall
        assert stair[30, 20] and belief[30, 20] == EXPLORED              # a flight going down
        assert belief.astype(bool).sum() == 4                            # and the camera's cell


def test_pitched_camera_sees_a_flight_going_down_from_its_top():
    """From 0.6 m behind a flight's top, facing down it, the level camera's lowest ray (33.4 deg
    down at 64 x 80) is no steeper than the flight: no tread in view. The simulator's camera,
    pitched down, sees the flight and maps it on the stair map of the floor above."""
    b = generate_building(7)
    m, scenes = depth_scenes([b])
    model, scene = depth.scene_model(m), jax.tree.map(lambda x: jnp.asarray(x[0]), scenes)
    ax, hi = b.stair_axis[0], int(b.stair_floors[0, 1])
    x, y = stair_ends(b)[1][0] + 0.6 * ax
    pose = jnp.array([x, y, b.floor_z[hi], np.arctan2(-ax[1], -ax[0])], jnp.float32)
    seen = {}
    for pitch in (0.0, depth.CAMERA_PITCH_DEG):
        d, lab = depth.depth_camera(model, scene, pose, camera_pitch_deg=pitch)     # 64 x 80
        M = b.cells.shape[-1]
        _, stair, z = semantic_map.map_frame(jnp.zeros((M, M), jnp.uint8), jnp.zeros((M, M), bool), d, lab,
                                          pose, floor_z=pose[2], origin=b.origin, resolution=0.05,
                                          camera_pitch_deg=pitch)
        seen[pitch] = np.asarray(stair), np.asarray(z)
    assert not seen[0.0][0].any()
    stair, z = seen[depth.CAMERA_PITCH_DEG]
    assert stair.sum() > 20 and np.all(b.cells[hi][stair] & STAIR)
    # the heights seen fall down the flight: the topology's rectangle takes its run from them
    rect = T.fit_rectangle(jnp.asarray(stair), jnp.asarray(z), 0.2 * 0.05)
    assert abs(float(np.dot(rect.axis, [ax[1], ax[0]]))) > 0.95              # (row, col)
