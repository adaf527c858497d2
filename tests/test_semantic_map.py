"""Semantic mapping (envs/semantic_map.py): the kernel against its numpy reference, the camera's
geometry (intrinsics, column rays), and a depth frame of a real mjx scene."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import depth, semantic_map
from envs.building import make_building, mjx_scene
from envs.floor import OCCUPIED, OUTSIDE
from envs.sensor import EXPLORED, OBSTACLE


def random_frame(rng, H=6, W=8, M=48):
    camera = np.array([1.2, 1.2, 0.88], np.float32) + rng.uniform(-0.1, 0.1, 3).astype(np.float32)
    points = (camera + rng.uniform(-2.5, 2.5, (H, W, 3)) * [1, 1, 0.6]).astype(np.float32)
    hit = rng.random((H, W)) < 0.8
    labels = rng.integers(0, 4, (H, W)).astype(np.int32)
    ang = rng.uniform(-np.pi, np.pi, W)
    dirs = np.stack([np.cos(ang), np.sin(ang)], -1).astype(np.float32)
    belief = rng.choice(np.array([0, 1, 3, 5], np.uint8), (M, M), p=[0.7, 0.1, 0.1, 0.1])
    stair = rng.random((M, M)) < 0.05
    valid = rng.random((H, W)) < 0.9
    return (belief, stair, camera, points, hit, labels, dirs), valid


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
    d = rng.uniform(0.2, 6.0, (6, 8)).astype(np.float32)
    d[rng.random(d.shape) < 0.2] = np.inf
    d[0, :3] = [np.nan, 0.0, 7.0]                      # no reading twice, beyond range once
    pose = np.array([1.0, -2.0, 3.0, 0.7], np.float32)
    for k in (None, (5.0, 6.0, 3.2, 2.9)):             # the simulator's camera, a real one's K
        pts, hit, valid = semantic_map.depth_to_points(jnp.asarray(d), jnp.asarray(pose), intrinsics=k)
        pts_np, hit_np, valid_np = semantic_map.numpy_depth_to_points(d, pose, intrinsics=k)
        np.testing.assert_allclose(pts, pts_np, atol=1e-5)
        np.testing.assert_array_equal(hit, hit_np)
        np.testing.assert_array_equal(valid, valid_np)
        assert not valid[0, 0] and not valid[0, 1] and valid[0, 2] and not hit[0, 2]


def test_column_rays_are_the_union_of_every_pixels_free_ray():
    """A pinhole camera without pitch or roll: every pixel of a column looks along the column's
    direction, so its free ray (marked pixel by pixel along its own direction) lies on it."""
    pose = jnp.array([2.0, 3.0, 0.5, 0.9])
    k = (30.0, 28.0, 19.0, 13.5)
    pts, hit, _ = semantic_map.depth_to_points(jnp.full((24, 40), 2.0), pose, intrinsics=k)
    dirs = semantic_map.column_directions(pose, 40, intrinsics=k)
    cam = depth.camera_frame(pose)[0]
    own = np.array(pts[..., :2] - cam[:2])
    own /= np.linalg.norm(own, axis=-1, keepdims=True)
    np.testing.assert_allclose(own, np.broadcast_to(np.asarray(dirs), own.shape), atol=1e-5)
    assert semantic_map.max_ray_length(40, 5.0, intrinsics=k) == pytest.approx(
        5.0 * np.sqrt(1 + (20.0 / 30.0) ** 2))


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
        belief, stair = semantic_map.map_frame(belief, stair, d, lab, pose, floor_z=0.0,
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
    dirs = np.array([[1.0, 0.0]] * 4, np.float32)
    args = (np.zeros((48, 48), np.uint8), np.zeros((48, 48), bool), camera, points,
            np.ones((1, 4), bool), labels, dirs)
    kw = dict(floor_z=0.0, origin=(0.0, 0.0), resolution=0.05, max_dist=0.0)   # no free rays
    for belief, stair in (semantic_map.update_floor_map(*map(jnp.asarray, args), **kw),
                          semantic_map.numpy_update_floor_map(*args, **kw)):
        belief, stair = np.asarray(belief), np.asarray(stair)
        assert belief[10, 20] == 0                                       # below the floor
        assert belief[10, 30] == EXPLORED                                # the floor
        assert belief[30, 10] == EXPLORED | OBSTACLE                     # a wall
        assert stair[30, 20] and belief[30, 20] == EXPLORED              # a flight going down
        assert belief.astype(bool).sum() == 4                            # and the camera's cell
