"""Robot data in and out (lite_jax.rosio, envs.maps.save_ros_map): a simulator episode written as a
ROS 1 / ROS 2 bag replays to the .npz replay's decisions frame for frame, the tf conventions of a
typical robot (REP 103 / 105 frames, an optical camera frame) give the runtime's camera, the MCAP
written beside the decisions holds them, map folders as ROS users keep them and --map-M auto.
Bags are built here with rosbags; nothing is downloaded."""
import argparse
import csv
import dataclasses
import json
import math

import jax
import numpy as np
import pytest

pytest.importorskip("rosbags")
pytest.importorskip("mcap")

from envs.depth import scene_model
from envs.maps import (
    FREE,
    OCC,
    UNKNOWN,
    load_ros_map,
    read_image,
    read_ros_yaml,
    ros_labels,
)
from lite_jax.multifloor import (
    MultiFloorWorld,
    depth_scenes,
    generate_buildings,
    record_episode,
)
from envs.semantic_map import depth_to_points
from envs.world import WorldConfig
from lite_jax import rosio, runtime
from lite_jax.explorers import BASELINES

# The recorded episode's world and camera are the CLI test's (--L 48 --M 240, the robot bag's camera
# 0.5 m up, 15 deg down): a small local map, so the recording and the replays compile faster.
WORLD = WorldConfig(L=48, M=240)
CAMERA = dict(camera_height=0.5, camera_pitch_deg=15.0)    # _robot_bag's mount
FRAMES = 80                                             # a few decisions (25 frames each)
LABELS = "/camera/labels"


@pytest.fixture(scope="module")
def episode(tmp_path_factory):
    """A val building's depth episode recorded by the simulator, saved and loaded as an .npz."""
    b = generate_buildings("val", 0, 1, n_floors=2)
    mj, scenes = depth_scenes(b)
    mfw = MultiFloorWorld(dataclasses.replace(WORLD, episode_frames=500), sensing="depth", model=scene_model(mj),
                          depth_hw=(24, 32), known_coverage=False, **CAMERA)
    rec = record_episode(mfw, b[0], jax.tree.map(lambda a: a[0], scenes), BASELINES["nearest_frontier"][1](mfw.world),
                         jax.random.key(3), max_frames=FRAMES)
    path = str(tmp_path_factory.mktemp("episode") / "episode.npz")
    np.savez(path, **rec)
    frames, meta = runtime.load_recording(path)
    assert {k: meta[k] for k in CAMERA} == CAMERA
    for i, f in enumerate(frames):
        f["stamp_ns"] = 1_700_000_000_000_000_000 + i * 100_000_000   # a 10 Hz camera's clock
    return frames, meta


@pytest.fixture(scope="module")
def explorer(episode):
    _, meta = episode
    return runtime.Explorer(WORLD, "nearest_frontier", stairs="ground_truth", camera_height=meta["camera_height"],
                            camera_pitch_deg=meta["camera_pitch_deg"], max_frames=int(meta["budget"]))


def run(explorer, frames, out, **kw):
    explorer.reset()
    return runtime.replay(frames, explorer, str(out), **kw)


def test_a_bag_replays_to_the_npz_decisions_frame_for_frame(episode, explorer, tmp_path):
    frames, meta = episode
    bags = {}
    for storage, name in (("sqlite3", "bag2_sqlite"), ("mcap", "bag2_mcap"), ("ros1", "run.bag")):
        path = rosio.write_bag(tmp_path / name, frames, camera_height=meta["camera_height"],
                               camera_pitch_deg=meta["camera_pitch_deg"], storage=storage, labels_topic=LABELS)
        assert rosio.is_bag(path)
        bags[storage], got_meta = rosio.read_bag(path, labels_topic=LABELS)
        assert (got_meta["camera_height"], got_meta["camera_pitch_deg"]) == \
            (meta["camera_height"], meta["camera_pitch_deg"]), storage        # the mount from /tf_static
    for storage, got in bags.items():        # every storage reads back the same frames, bit for bit
        assert len(got) == len(frames), storage
        for g, f in zip(got, bags["sqlite3"]):
            for k in ("depth", "pose", "intrinsics", "labels", "frame_index", "stamp_ns"):
                np.testing.assert_array_equal(g[k], f[k], err_msg=f"{storage} {k}")
    want = run(explorer, frames, tmp_path / "npz")
    assert sum(d.new_goal for d in want) >= 3
    got = run(explorer, bags["sqlite3"], tmp_path / "bag")
    assert len(got) == len(want)
    for i, (g, w) in enumerate(zip(got, want)):
        assert (g.state, g.floor, g.new_goal, g.events) == (w.state, w.floor, w.new_goal, w.events), i
        np.testing.assert_array_equal(g.goal_cell, w.goal_cell, err_msg=f"frame {i}")
    np.testing.assert_array_equal(got[-1].belief, want[-1].belief)


def test_the_cli_replays_a_bag_into_decisions_mcap_and_nav2_maps(tmp_path):
    bag = _robot_bag(tmp_path / "r", "mcap", drop=(5,))
    out = tmp_path / "out"
    runtime.main(["replay", str(bag), str(out), "--explorer", "nearest_frontier", "--stairs", "none",
                  "--L", "48", "--M", "240", "--video", ""])
    rows = list(csv.DictReader(open(out / "decisions.csv")))
    summary = json.loads((out / "summary.json").read_text())
    assert len(rows) == 27 and rows[-1]["frame"] == "27" and "1 frames missing before frame 6" in rows[5]["events"]
    by = {}
    for topic, t, m in rosio.read_mcap(out / "decisions.mcap"):
        by.setdefault(topic, []).append((t, m))
    stamps = [int(round((100.025 + k * 0.1) * 1e9)) for k in range(28) if k != 5]
    assert [t for t, _ in by["/lite/pose"]] == stamps                       # on the bag's clock
    goals = [r for r in rows if r["new_goal"] == "1"]
    assert len(by["/lite/goal"]) == len(goals) >= 2
    frame_stamp = dict(zip([int(r["frame"]) for r in rows], stamps))
    for (t, m), r in zip(by["/lite/goal"], goals):
        assert m.header.frame_id == "map" and t == frame_stamp[int(r["frame"])]
        goal = (float(r["goal_x"]), float(r["goal_y"]))
        assert (m.pose.position.x, m.pose.position.y) == pytest.approx(goal, abs=1e-4)
    assert by["/lite/state"][0][1].data == "ExploringFloor"
    t, grid = by["/lite/belief"][-1]
    assert t == stamps[-1] and (grid.info.width, grid.info.height) == (240, 240)
    assert grid.info.resolution == pytest.approx(0.05)
    data = np.asarray(grid.data).reshape(240, 240)
    assert set(np.unique(data).tolist()) == {-1, 0, 100} and (data == 0).sum() > 100
    # the Nav2 map of the same floor holds the same cells: free 0, occupied 100, unknown -1
    (entry,) = summary["maps"]
    m = read_ros_yaml(out / entry["yaml"])
    labels = ros_labels(*read_image(m["image"]), negate=m["negate"], mode=m["mode"],
                        occupied_thresh=m["occupied_thresh"], free_thresh=m["free_thresh"])[::-1]
    np.testing.assert_array_equal(np.select([labels == OCC, labels == FREE], [100, 0], -1), data)
    assert m["origin"][:2] == pytest.approx((grid.info.origin.position.x, grid.info.origin.position.y), abs=1e-6)


# --- the tf conventions of a typical robot (not the writer's own) --------------------------------
def _robot_bag(path, storage="sqlite3", *, drop=(), tf_gap=(), odom=False):
    """map -> odom (a fixed offset, on /tf at 2 Hz) -> base_link (moving, 20 Hz; or nav_msgs/Odometry),
    base_link -> camera_link (0.1 m ahead, 0.5 m up, 15 deg down) -> camera_depth_optical_frame
    (rpy -pi/2, 0, -pi/2) on /tf_static; a 10 Hz 16UC1 depth camera whose image ``drop`` is not
    recorded, tf missing for the times in ``tf_gap`` (s)."""
    ts = rosio._typestore(storage == "ros1")
    T = ts.types
    ros1 = storage == "ros1"
    ser = ts.serialize_ros1 if ros1 else ts.serialize_cdr

    def hdr(t, frame):
        kw = dict(seq=0) if ros1 else {}
        stamp = T["builtin_interfaces/msg/Time"](sec=int(t), nanosec=int(round(t % 1 * 1e9)))
        return T["std_msgs/msg/Header"](stamp=stamp,
                                        frame_id=frame, **kw)

    def tfs(t, parent, child, xyz, q):
        return T["geometry_msgs/msg/TransformStamped"](header=hdr(t, parent), child_frame_id=child, transform=T[
            "geometry_msgs/msg/Transform"](translation=T["geometry_msgs/msg/Vector3"](x=xyz[0], y=xyz[1], z=xyz[2]),
                                           rotation=T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3])))
    yawq = lambda a: (0.0, 0.0, math.sin(a / 2), math.cos(a / 2))
    if ros1:
        from rosbags.rosbag1 import Writer
        w = Writer(path)
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer
        w = Writer(path, version=9, storage_plugin=StoragePlugin[storage.upper()])
    K = [120.0, 0, 15.5, 0, 110.0, 11.5, 0, 0, 1]
    with w:
        c = {n: w.add_connection(n, ty, typestore=ts) for n, ty in (
            ("/tf", rosio.TF_MESSAGE), ("/tf_static", rosio.TF_MESSAGE), ("/camera/depth/image_raw", rosio.IMAGE),
            ("/camera/depth/camera_info", rosio.CAMERA_INFO), ("/odom", rosio.ODOMETRY))}
        ns = lambda t: int(round(t * 1e9))
        s15 = (0.0, math.sin(math.radians(15) / 2), 0.0, math.cos(math.radians(15) / 2))
        w.write(c["/tf_static"], ns(100), ser(T[rosio.TF_MESSAGE](transforms=[
            tfs(100, "base_link", "camera_link", (0.1, 0.0, 0.5), s15),
            tfs(100, "camera_link", "camera_depth_optical_frame", (0.0, 0.0, 0.0), (-0.5, 0.5, -0.5, 0.5))]),
            rosio.TF_MESSAGE))
        for k in range(61):                       # 3 s at 20 Hz: x = t, yaw = 0.2 t
            t = 100 + k * 0.05
            if any(a <= t - 100 <= b for a, b in tf_gap):
                continue
            if k % 10 == 0:
                w.write(c["/tf"], ns(t), ser(T[rosio.TF_MESSAGE](transforms=[
                    tfs(t, "map", "odom", (2.0, -1.0, 0.0), yawq(math.pi / 2))]), rosio.TF_MESSAGE))
            pose = ((t - 100), 0.0, 0.0), yawq(0.2 * (t - 100))
            if odom:
                P = T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=pose[0][0], y=0.0, z=0.0),
                                                orientation=T["geometry_msgs/msg/Quaternion"](*pose[1]))
                cov = T["geometry_msgs/msg/PoseWithCovariance"](pose=P, covariance=np.zeros(36))
                tw = T["geometry_msgs/msg/TwistWithCovariance"](twist=T["geometry_msgs/msg/Twist"](
                    linear=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                    angular=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)), covariance=np.zeros(36))
                w.write(c["/odom"], ns(t), ser(T[rosio.ODOMETRY](header=hdr(t, "odom"), child_frame_id="base_link",
                                                                 pose=cov, twist=tw), rosio.ODOMETRY))
            else:
                w.write(c["/tf"], ns(t), ser(T[rosio.TF_MESSAGE](transforms=[tfs(t, "odom", "base_link", *pose)]),
                                             rosio.TF_MESSAGE))
        for k in range(28):                          # 10 Hz, from 0.025 s (between tf stamps)
            t = 100.025 + k * 0.1
            if k in drop:
                continue
            depth = np.full((24, 32), 2000, np.uint16)
            depth[0, 0] = 0                          # no reading
            img = T[rosio.IMAGE](header=hdr(t, "camera_depth_optical_frame"), height=24, width=32, encoding="16UC1",
                                 is_bigendian=0, step=64, data=depth.view(np.uint8).reshape(-1))
            w.write(c["/camera/depth/image_raw"], ns(t), ser(img, rosio.IMAGE))
            names = ("D", "K", "R", "P") if ros1 else ("d", "k", "r", "p")
            info = T[rosio.CAMERA_INFO](header=hdr(t, "camera_depth_optical_frame"), height=24, width=32,
                                        distortion_model="plumb_bob", binning_x=0, binning_y=0,
                                        roi=T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0,
                                                                                  width=0, do_rectify=False),
                                        **dict(zip(names, (np.zeros(5), np.array(K), np.eye(3).reshape(-1),
                                                           np.array(K[:3] + [0] + K[3:6] + [0] + K[6:] + [0])))))
            w.write(c["/camera/depth/camera_info"], ns(t), ser(info, rosio.CAMERA_INFO))
    return path


def _expected_camera(t):
    """T_map_optical at bag time t (s after 100), composed here by hand."""
    def rz(a):
        return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
    p = math.radians(15)
    ry = np.array([[math.cos(p), 0, math.sin(p)], [0, 1, 0], [-math.sin(p), 0, math.cos(p)]])
    optical = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)    # columns: x right, y down, z forward
    R = rz(math.pi / 2) @ rz(0.2 * t) @ ry @ optical
    pos = np.array([2.0, -1.0, 0]) + rz(math.pi / 2) @ (np.array([t, 0, 0]) + rz(0.2 * t) @ np.array([0.1, 0, 0.5]))
    return R, pos


@pytest.mark.parametrize("storage,odom", [("sqlite3", False), ("ros1", False), ("mcap", True)])
def test_a_robots_tf_tree_gives_the_runtimes_camera(tmp_path, storage, odom):
    path = _robot_bag(tmp_path / ("r.bag" if storage == "ros1" else "r"), storage, drop=(5,), odom=odom)
    frames, meta = rosio.read_bag(path, pose_source="odom" if odom else "tf")
    assert (meta["camera_height"], meta["camera_pitch_deg"]) == (0.5, 15.0)
    assert [f["frame_index"] for f in frames] == [k for k in range(28) if k != 5]    # the drop is a gap
    K = frames[0]["intrinsics"]
    assert K.tolist() == [120.0, 110.0, 15.5, 11.5]                                     # K row-major
    assert frames[0]["depth"][1, 1] == pytest.approx(2.0) and frames[0]["depth"][0, 0] == 0   # mm, 0: none
    for f in frames:
        t = 0.025 + f["frame_index"] * 0.1              # between tf stamps: interpolated
        R, rel = _expected_camera(t)
        if odom:                                        # the world is the odometry's frame
            R = np.array([[0, 1, 0], [-1, 0, 0], [0, 0, 1]]) @ R          # undo map -> odom
            rel = np.array([[0, 1, 0], [-1, 0, 0], [0, 0, 1]]) @ (rel - np.array([2.0, -1.0, 0]))
        x, y, z, yaw = f["pose"].astype(np.float64)
        assert (x, y, z + meta["camera_height"]) == pytest.approx(tuple(rel), abs=1e-5)
        # the runtime's camera puts a pixel's reading where tf puts it
        u, v, d = 7, 19, 2.0
        want = R @ np.array([(u - K[2]) / K[0] * d, (v - K[3]) / K[1] * d, d]) + rel
        depth = np.full((24, 32), np.nan, np.float32)
        depth[v, u] = d
        pts, _, _ = depth_to_points(depth, np.array([x, y, z, yaw], np.float32), intrinsics=K,
                                    camera_height=meta["camera_height"], camera_pitch_deg=meta["camera_pitch_deg"])
        np.testing.assert_allclose(np.asarray(pts)[v, u], want, atol=1e-4)


def test_tf_gaps_are_frames_without_a_pose(tmp_path):
    frames, meta = rosio.read_bag(_robot_bag(tmp_path / "r", drop=(5,), tf_gap=[(1.51, 2.49)]), max_gap_s=0.6)
    lost = [f["frame_index"] for f in frames if not np.all(np.isfinite(f["pose"]))]
    assert lost == list(range(16, 24))       # tf 1.5 s, then 2.5 s: none within 0.1 s of 1.625 .. 2.325 s
    assert any("8 of 27 frames without a pose map -> base_link" in n for n in meta["notes"])
    held = next(f for f in frames if f["frame_index"] == 24)      # 2.425 s: 2.5 s's tf, held
    assert held["pose"][1] == pytest.approx(-1.0 + 2.5 + 0.1 * math.cos(0.5), abs=1e-5)


def test_bag_errors_name_the_topic_and_the_frames(tmp_path):
    path = _robot_bag(tmp_path / "r")
    with pytest.raises(rosio.BagError,
                       match=r"no depth topic '/nope'; image topics in the bag: /camera/depth/image_raw"):
        rosio.read_bag(path, depth_topic="/nope")
    with pytest.raises(rosio.BagError, match=r"no tf path from map to base_footprint.*frames in the bag: "
                                             r"base_link, camera_depth_optical_frame, camera_link, map, odom"):
        rosio.read_bag(path, base_frame="base_footprint")
    with pytest.raises(rosio.BagError, match="not found"):
        rosio.read_bag(tmp_path / "absent.bag")


def test_a_missing_package_names_the_extra(monkeypatch):
    import sys
    monkeypatch.setitem(sys.modules, "rosbags.highlevel", None)
    with pytest.raises(ImportError, match=r'pip install -e "\.\[ros\]"'):
        rosio.read_bag("x.bag")


# --- map folders as ROS users keep them ----------------------------------------------------------
def _ros_map(folder, rows, cols):
    """A map_server map folder/map.yaml + map.pgm: free inside a wall ring, unknown outside."""
    from envs.maps import save_ros_map
    labels = np.full((rows, cols), UNKNOWN, np.uint8)
    labels[2:-2, 2:-2] = OCC
    labels[3:-3, 3:-3] = FREE
    return save_ros_map(folder / "map.yaml", labels, 0.05, (-1.0, 2.0, 0.0))


def test_a_folder_of_map_folders_is_a_data_set_with_auto_M(tmp_path, capsys):
    import eval as ev
    _ros_map(tmp_path / "office", 760, 700)
    _ros_map(tmp_path / "lab", 100, 90)
    a = argparse.Namespace(set=[], floors=8, map_M=None, split="test")
    ds = ev.load_dataset(str(tmp_path), a, [])
    assert ds.params.floors.cells.shape == (2, 960, 960)          # 760 cells -> 4 x L=240
    assert "M=960, the smallest multiple of L=240 holding the largest map (760 x 700 cells)" in capsys.readouterr().out
    assert "lab/map.yaml" in ds.source and "office/map.yaml" in ds.source
    small = ev.load_dataset(str(tmp_path), argparse.Namespace(set=[], floors=1, map_M=None, split="test"), [])
    assert small.world.config.M == 240                             # lab alone (the first by name)
    fl = load_ros_map(tmp_path / "lab" / "map.yaml", M=240)
    np.testing.assert_array_equal(np.asarray(small.params.floors.cells[0]), fl.cells)
