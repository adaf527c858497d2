"""ROS data in and out: a ROS 1 / ROS 2 bag as a runtime recording, the runtime's decisions as MCAP.

  frames, meta = read_bag("run.bag")                 # or a rosbag2 folder, .db3 or .mcap file
  python -m lite_jax.runtime replay BAG OUT          # decisions.csv, decisions.mcap, maps

Bags are read with the pure-Python ``rosbags`` package (no ROS install; ``pip install -e ".[ros]"``):
ROS 2 (sqlite3 and MCAP storage, a bag folder or one .db3 / .mcap file) and ROS 1 (.bag). The
frames are the dicts of ``lite_jax.runtime.load_recording`` (plus ``stamp_ns``), so the replay is
one implementation whatever the recording.

What is read (topics and frames are options with the usual defaults):
  depth      sensor_msgs/Image 16UC1 (mm) or 32FC1 (m) (REP 118: z-depth along the optical axis;
             0 / NaN no reading, +Inf nothing within range), or a compressedDepth
             sensor_msgs/CompressedImage (PNG); default /camera/depth/image_raw
  intrinsics sensor_msgs/CameraInfo beside it (<ns>/camera_info): K row-major, fx = K[0],
             fy = K[4], cx = K[2], cy = K[5], scaled if the image is binned or resized
  pose       /tf (tf2_msgs/TFMessage, quaternions x, y, z, w) from --world-frame (map) to
             --base-frame (base_link) through any chain (map -> odom -> base_link), or a
             nav_msgs/Odometry topic; the camera from the base through /tf_static
  rgb        optional sensor_msgs/Image (rgb8, bgr8, rgba8, bgra8, mono8) or CompressedImage, for
             the YOLO stair detector; labels: an optional per-pixel class image (stairs="ground_truth")

The runtime's pose convention (``lite_jax.runtime``): pose (x, y, z, yaw) puts the camera at
(x, y, z + camera_height), looking along yaw, pitched down by camera_pitch_deg, without roll. The
depth image is in its header.frame_id, an optical frame (REP 103: z forward, x right, y down). With
T = T_world_base(t) T_base_camera (the static mount), the camera's forward axis f = T's z column:
yaw = atan2(f_y, f_x); the camera's (x, y) is the pose's (x, y) (the mount's horizontal offset is
kept: rays start where the camera is); camera_height and camera_pitch_deg are the mount's
(T_base_camera: the camera's height above base_link, REP 105's frame on the ground, and the down
tilt asin(-f_z)); z = camera z - camera_height, the ground under a level robot. A camera frame
without a static transform is mounted as the runtime's defaults (or ``camera_height`` /
``camera_pitch_deg`` given), at the base's (x, y), looking along its yaw.

Time: a frame is stamped by its depth image's header.stamp (the bag's log time where it is 0); tf is
interpolated there (translation linearly, rotation by slerp) between stamps at most ``max_gap_s``
apart, or held from the nearest stamp within ``tolerance_s``; no pose there: a NaN pose, which
the runtime counts as a skipped frame. ``frame_index`` = round((stamp - first) / period) (period:
``period_s`` or the median image interval), so dropped images are missing frames for the runtime,
as a recording's frame_index jumps are; with ``period_s`` longer than the camera's, one image per
period is kept (the simulator's frame is one planner move, up to 0.25 m).

MCAP out (``McapDecisions``): the runtime's decisions on the bag's clock as ROS 2 messages (CDR,
ros2msg schemas) that Foxglove opens: /lite/goal (geometry_msgs/PoseStamped, each new goal),
/lite/pose (the pose used, every frame), /lite/belief and /lite/stairs (nav_msgs/OccupancyGrid: 0
free, 100 occupied (stair), -1 unknown; every ``map_every`` frames, on a floor change and at the
end), /lite/state (std_msgs/String, on each change) and /lite/events (std_msgs/String).
"""
import math
import os
import tempfile
from pathlib import Path

import numpy as np

INSTALL = 'pip install -e ".[ros]"'
DEPTH_TOPIC = "/camera/depth/image_raw"
RGB_TOPIC = "/camera/color/image_raw"
WORLD_FRAME, BASE_FRAME = "map", "base_link"
FRAME_PERIOD_NS = 100_000_000      # the clock of a recording without stamps (.npz, folder): 10 Hz
IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
ODOMETRY = "nav_msgs/msg/Odometry"


class BagError(ValueError):
    """A bag that cannot be replayed: names the file, the topic or frame, and what was expected."""


def _require(module):
    try:
        if module == "rosbags":
            import rosbags.highlevel
            import rosbags.typesys  # noqa: F401
        else:
            import mcap.writer  # noqa: F401
    except ImportError:
        raise ImportError(f"lite_jax.rosio needs the {module} package: {INSTALL}") from None


def require_ros():
    """ImportError (naming the install command) unless rosbags and mcap are installed."""
    _require("rosbags")
    _require("mcap")


def is_bag(path):
    """A ROS 1 .bag, a rosbag2 folder (metadata.yaml) or one rosbag2 storage file (.db3, .mcap)."""
    p = Path(path)
    return p.suffix in (".bag", ".db3", ".mcap") and p.is_file() or p.is_dir() and (p / "metadata.yaml").is_file()


# --- rigid transforms -----------------------------------------------------------------------------
def quat_matrix(q):
    """3 x 3 rotation of a quaternion (x, y, z, w), as tf2 orders it (normalised here)."""
    x, y, z, w = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def matrix_quat(r):
    """(x, y, z, w) of a 3 x 3 rotation."""
    m = np.asarray(r, np.float64)
    t = np.trace(m)
    if t > 0:
        s = 2 * math.sqrt(t + 1)
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, s / 4]
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2 * math.sqrt(1 + m[i, i] - m[j, j] - m[k, k])
        q = [0.0] * 4
        q[i], q[j], q[k] = s / 4, (m[j, i] + m[i, j]) / s, (m[k, i] + m[i, k]) / s
        q[3] = (m[k, j] - m[j, k]) / s
    return np.array(q)


def _slerp(q0, q1, u):
    q0, q1 = q0 / np.linalg.norm(q0), q1 / np.linalg.norm(q1)
    d = float(np.dot(q0, q1))
    if d < 0:
        q1, d = -q1, -d
    if d > 0.9995:
        q = q0 + u * (q1 - q0)
        return q / np.linalg.norm(q)
    a = math.acos(d)
    return (math.sin((1 - u) * a) * q0 + math.sin(u * a) * q1) / math.sin(a)


def transform(t, q):
    """4 x 4 of a translation (x, y, z) and a quaternion (x, y, z, w)."""
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = quat_matrix(q), t
    return m


class TfBuffer:
    """The transforms of a bag, as tf2 keeps them: each child frame has one parent; a static edge
    holds at any time, a dynamic one is interpolated between its stamps (``lookup``)."""

    def __init__(self, max_gap_s=1.0, tolerance_s=0.1):
        self.edges = {}        # child -> [parent, static, [stamp ns], [translation], [quaternion]]
        self.conflicts = set()
        self.max_gap, self.tol = int(max_gap_s * 1e9), int(tolerance_s * 1e9)

    def add(self, parent, child, stamp, t, q, static=False):
        parent, child = parent.lstrip("/"), child.lstrip("/")
        e = self.edges.setdefault(child, [parent, static, [], [], []])
        if e[0] != parent:
            self.conflicts.add(f"{child} has parents {e[0]} and {parent} (kept {e[0]})")
            return
        if static:
            e[1], e[2], e[3], e[4] = True, [stamp], [t], [q]
        else:
            e[2].append(stamp), e[3].append(t), e[4].append(q)

    def freeze(self):
        for e in self.edges.values():
            order = np.argsort(np.asarray(e[2], np.int64), kind="stable")
            e[2] = np.asarray(e[2], np.int64)[order]
            e[3] = np.asarray(e[3], np.float64).reshape(-1, 3)[order]
            e[4] = np.asarray(e[4], np.float64).reshape(-1, 4)[order]
        return self

    def _edge(self, child, stamp):
        parent, static, ts, tr, qs = self.edges[child]
        if static or stamp is None:
            return transform(tr[-1], qs[-1]) if static else None
        i = int(np.searchsorted(ts, stamp))
        if i < len(ts) and ts[i] == stamp:
            return transform(tr[i], qs[i])
        if 0 < i < len(ts) and ts[i] - ts[i - 1] <= self.max_gap:
            u = (stamp - ts[i - 1]) / (ts[i] - ts[i - 1])
            return transform(tr[i - 1] + u * (tr[i] - tr[i - 1]), _slerp(qs[i - 1], qs[i], u))
        near = [j for j in (i - 1, i) if 0 <= j < len(ts) and abs(int(ts[j]) - stamp) <= self.tol]
        if near:
            j = min(near, key=lambda j: abs(int(ts[j]) - stamp))
            return transform(tr[j], qs[j])
        return None

    def _chain(self, frame):
        chain = [frame]
        while chain[-1] in self.edges and len(chain) <= len(self.edges):
            chain.append(self.edges[chain[-1]][0])
        return chain

    def has_path(self, target, source):
        return bool(set(self._chain(target.lstrip("/"))) & set(self._chain(source.lstrip("/"))))

    def is_static_path(self, target, source):
        target, source = target.lstrip("/"), source.lstrip("/")
        up, down = self._chain(source), self._chain(target)
        common = next((f for f in up if f in down), None)
        if common is None:
            return False
        return all(self.edges[f][1] for f in up[:up.index(common)] + down[:down.index(common)])

    def lookup(self, target, source, stamp=None):
        """4 x 4 T_target_source (a point in ``source`` -> ``target``) at ``stamp`` ns, None if there
        is no path or a dynamic edge has no transform near then (``stamp`` None: static edges only)."""
        target, source = target.lstrip("/"), source.lstrip("/")
        up, down = self._chain(source), self._chain(target)
        common = next((f for f in up if f in down), None)
        if common is None:
            return None

        def to_common(chain):
            m = np.eye(4)
            for f in chain[:chain.index(common)]:
                e = self._edge(f, stamp)
                if e is None:
                    return None
                m = e @ m
            return m
        a, b = to_common(up), to_common(down)
        return None if a is None or b is None else np.linalg.inv(b) @ a

    def frames(self):
        return sorted(set(self.edges) | {e[0] for e in self.edges.values()})


def camera_mount(T_base_cam):
    """(camera_height m, camera_pitch_deg, roll_deg) of an optical frame in the base's frame: the
    height above the base, the down tilt of its z (forward) axis and the roll of its x (right) axis
    out of the horizontal plane. Rounded to 1e-6 (no mount is known better)."""
    f, right = T_base_cam[:3, 2], T_base_cam[:3, 0]
    pitch = math.degrees(math.asin(float(np.clip(-f[2], -1, 1))))
    roll = math.degrees(math.asin(float(np.clip(-right[2], -1, 1))))
    return round(float(T_base_cam[2, 3]), 6), round(pitch, 6), round(roll, 6)


def runtime_pose(T_world_cam, camera_height):
    """The runtime's pose (x, y, z, yaw) of an optical frame's pose in the world (module docstring)."""
    f = T_world_cam[:3, 2]
    return np.array([T_world_cam[0, 3], T_world_cam[1, 3], T_world_cam[2, 3] - camera_height,
                     math.atan2(f[1], f[0])])


# --- message decoding -----------------------------------------------------------------------------
def _stamp_ns(header, fallback):
    s = header.stamp
    ns = int(s.sec) * 1_000_000_000 + int(s.nanosec)
    return ns if ns > 0 else int(fallback)


def _image_array(msg, where):
    dtypes = {"16UC1": ">u2", "mono16": ">u2", "32FC1": ">f4", "8UC1": "u1", "mono8": "u1", "16SC1": ">i2",
              "32SC1": ">i4", "rgb8": "u1", "bgr8": "u1", "rgba8": "u1", "bgra8": "u1"}
    channels = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4}
    enc = msg.encoding
    if enc not in dtypes:
        raise BagError(f"{where}: image encoding {enc!r}; expected one of {', '.join(dtypes)}")
    dt = np.dtype(dtypes[enc])
    if dt.itemsize > 1 and not msg.is_bigendian:
        dt = dt.newbyteorder("<")
    c = channels.get(enc, 1)
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.asarray(msg.data, np.uint8)
    if step < w * c * dt.itemsize or data.size < h * step:
        raise BagError(f"{where}: {enc} image of {h} x {w} with step {step} has {data.size} bytes; "
                       f"expected step >= {w * c * dt.itemsize} and {h} x step bytes")
    rows = data[:h * step].reshape(h, step)[:, :w * c * dt.itemsize]
    a = np.ascontiguousarray(rows).view(dt).reshape(h, w, c) if c > 1 else \
        np.ascontiguousarray(rows).view(dt).reshape(h, w)
    a = a.astype(dt.newbyteorder("="))
    if enc in ("bgr8", "bgra8"):
        a = a[..., 2::-1]
    elif enc == "rgba8":
        a = a[..., :3]
    return np.ascontiguousarray(a)


def decode_depth(msg, msgtype, where):
    """float32 [H, W] z-depth in m (0 / NaN: no reading) of a depth Image or compressedDepth."""
    if msgtype == COMPRESSED:
        return _compressed_depth(msg, where)
    a = _image_array(msg, where)
    if msg.encoding in ("16UC1", "mono16"):
        return a.astype(np.float32) * np.float32(0.001)       # REP 118: millimetres
    if msg.encoding == "32FC1":
        return a.astype(np.float32)
    raise BagError(f"{where}: depth encoding {msg.encoding!r}; expected 16UC1 (mm) or 32FC1 (m)")


def _compressed_depth(msg, where):
    import cv2
    fmt = msg.format
    data = bytes(np.asarray(msg.data, np.uint8))
    if "compressedDepth" not in fmt or "png" not in fmt or len(data) < 12:
        raise BagError(f"{where}: CompressedImage format {fmt!r}; expected a compressedDepth PNG "
                       "(image_transport compressed_depth_image_transport)")
    params = np.frombuffer(data[4:12], "<f4")     # ConfigHeader: format (int32), depthParam[2]
    img = cv2.imdecode(np.frombuffer(data[12:], np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise BagError(f"{where}: compressedDepth PNG does not decode")
    if fmt.startswith("16UC1") or fmt.startswith("mono16"):
        return img.astype(np.float32) * np.float32(0.001)
    a, b = float(params[0]), float(params[1])       # 32FC1: inverse depth, depth = a / (v - b)
    v = img.astype(np.float32)
    with np.errstate(divide="ignore"):
        return np.where(v > 0, a / (v - b), np.nan).astype(np.float32)


def decode_rgb(msg, msgtype, where):
    """uint8 [H, W, 3] RGB of an Image or CompressedImage."""
    if msgtype == COMPRESSED:
        import cv2
        img = cv2.imdecode(np.asarray(msg.data, np.uint8), cv2.IMREAD_COLOR)
        if img is None:
            raise BagError(f"{where}: CompressedImage ({msg.format}) does not decode")
        return np.ascontiguousarray(img[..., ::-1])
    a = _image_array(msg, where)
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=2)
    return a.astype(np.uint8)


def camera_intrinsics(info, shape):
    """(fx, fy, cx, cy) of a CameraInfo's K (row-major), scaled to an image of ``shape`` (H, W)
    where the CameraInfo's size differs (binning or a resized image)."""
    k = np.asarray(info.k if hasattr(info, "k") else info.K, np.float64).reshape(3, 3)
    fx, fy, cx, cy = k[0, 0], k[1, 1], k[0, 2], k[1, 2]
    H, W = shape
    w, h = int(info.width), int(info.height)
    if w > 0 and h > 0 and (w, h) != (W, H):
        sx, sy = W / w, H / h
        fx, cx, fy, cy = fx * sx, (cx + 0.5) * sx - 0.5, fy * sy, (cy + 0.5) * sy - 0.5
    return np.array([fx, fy, cx, cy])


# --- bags in ------------------------------------------------------------------------------------
def _frame_indices(stamps, period_ns):
    """(kept positions, frame_index) of sorted stamps: one image per period, index by time."""
    keep, index, last = [], [], None
    t0 = stamps[0] if len(stamps) else 0
    for i, t in enumerate(stamps):
        k = int(round((t - t0) / period_ns))
        if last is not None and k <= last:
            if period_ns and len(keep) and t - stamps[keep[-1]] < 0.75 * period_ns:
                continue                  # a second image in this period
            k = last + 1
        keep.append(i), index.append(k)
        last = k
    return keep, index


def read_bag(path, *, depth_topic=None, info_topic=None, rgb_topic=RGB_TOPIC, labels_topic=None,
             pose_source="tf", world_frame=WORLD_FRAME, base_frame=BASE_FRAME, odom_topic="/odom",
             period_s=None, max_gap_s=1.0, tolerance_s=0.1, sync_s=0.05, max_frames=None,
             camera_height=None, camera_pitch_deg=None):
    """(frames, meta) of a bag, as ``lite_jax.runtime.load_recording`` returns them (see the module
    docstring for the conventions). ``pose_source``: "tf" (``world_frame`` -> ``base_frame`` on
    /tf) or "odom" (nav_msgs/Odometry on ``odom_topic``: its child frame's pose in its frame).
    ``depth_topic`` None: /camera/depth/image_raw, else the bag's one image topic named "depth".
    ``camera_height`` / ``camera_pitch_deg``: the mount where the bag has no static transform from
    the base to the depth image's frame. meta: camera_height, camera_pitch_deg, the frames' clock
    (``stamps``) and ``notes`` on what was chosen or missing. Raises BagError naming the bag and
    the topic or frame."""
    _require("rosbags")
    from rosbags.highlevel import AnyReader, AnyReaderError
    from rosbags.typesys import Stores, get_typestore
    p = Path(path)
    if not p.exists():
        raise BagError(f"{p}: bag not found")
    if pose_source not in ("tf", "odom"):
        raise BagError(f"{p}: pose_source {pose_source!r}; expected 'tf' or 'odom'")
    notes = []
    try:
        reader = AnyReader([p], default_typestore=get_typestore(Stores.LATEST))
        reader.open()
    except (AnyReaderError, OSError, ValueError, KeyError) as e:
        raise BagError(f"{p}: not a readable ROS 1 / ROS 2 bag ({type(e).__name__}: {e})") from None
    try:
        topics = {c.topic: c.msgtype for c in reader.connections}

        def conns(topic):
            return [c for c in reader.connections if c.topic == topic]

        def listing(types):
            found = sorted(t for t, ty in topics.items() if ty in types)
            return ", ".join(found) or "none"
        depthish = sorted(t for t, ty in topics.items() if ty in (IMAGE, COMPRESSED) and "depth" in t)
        if depth_topic is None and DEPTH_TOPIC not in topics and len(depthish) == 1:
            notes.append(f"depth topic {depthish[0]} (no {DEPTH_TOPIC})")
            depth_topic = depthish[0]
        depth_topic = depth_topic or DEPTH_TOPIC
        if depth_topic not in topics:
            raise BagError(f"{p}: no depth topic {depth_topic!r}; image topics in the bag: "
                           f"{listing((IMAGE, COMPRESSED))} (choose one with --depth-topic)")
        if topics[depth_topic] not in (IMAGE, COMPRESSED):
            raise BagError(f"{p}: topic {depth_topic} is {topics[depth_topic]}; expected {IMAGE} "
                           f"(16UC1 / 32FC1) or a compressedDepth {COMPRESSED}")
        ns = depth_topic.rsplit("/", 1)[0]
        if depth_topic.endswith("/compressedDepth"):
            ns = ns.rsplit("/", 1)[0]
        info_topic = info_topic or f"{ns}/camera_info"
        if topics.get(info_topic) != CAMERA_INFO:
            raise BagError(f"{p}: no {CAMERA_INFO} on {info_topic} for the depth camera's intrinsics; "
                           f"CameraInfo topics in the bag: {listing((CAMERA_INFO,))}")
        if rgb_topic and rgb_topic not in topics:
            rgb_topic = None                  # optional: only the YOLO detector needs colour
        if labels_topic and topics.get(labels_topic) != IMAGE:
            raise BagError(f"{p}: no {IMAGE} on the labels topic {labels_topic}")
        if pose_source == "odom" and topics.get(odom_topic) != ODOMETRY:
            raise BagError(f"{p}: no {ODOMETRY} on {odom_topic}; odometry topics in the bag: {listing((ODOMETRY,))}")

        tf = TfBuffer(max_gap_s, tolerance_s)
        want = [c for c in reader.connections if c.topic in (depth_topic, info_topic, rgb_topic, labels_topic)
                or c.msgtype == TF_MESSAGE and c.topic in ("/tf", "/tf_static")
                or pose_source == "odom" and c.topic == odom_topic]
        depth_msgs, infos, rgbs, labels, odom_frame = [], [], [], [], None
        for con, log_t, raw in reader.messages(connections=want):
            where = f"{p}: {con.topic}"
            if con.msgtype == TF_MESSAGE:
                if pose_source == "odom" and con.topic == "/tf":
                    continue              # the pose is the odometry's; the mount is on /tf_static
                msg = reader.deserialize(raw, con.msgtype)
                for ts in msg.transforms:
                    tr, r = ts.transform.translation, ts.transform.rotation
                    tf.add(ts.header.frame_id, ts.child_frame_id, _stamp_ns(ts.header, log_t),
                           (tr.x, tr.y, tr.z), (r.x, r.y, r.z, r.w), static=con.topic == "/tf_static")
                continue
            msg = reader.deserialize(raw, con.msgtype)
            if con.topic == depth_topic:
                depth_msgs.append((_stamp_ns(msg.header, log_t), msg.header.frame_id, con.msgtype, msg, where))
            elif con.topic == info_topic:
                infos.append((_stamp_ns(msg.header, log_t), msg))
            elif con.topic == odom_topic:
                po = msg.pose.pose
                odom_frame = msg.header.frame_id.lstrip("/")
                base_frame = msg.child_frame_id.lstrip("/") or base_frame
                tf.add(odom_frame, base_frame, _stamp_ns(msg.header, log_t),
                       (po.position.x, po.position.y, po.position.z),
                       (po.orientation.x, po.orientation.y, po.orientation.z, po.orientation.w))
            elif con.topic == rgb_topic:
                rgbs.append((_stamp_ns(msg.header, log_t), con.msgtype, msg, where))
            else:
                labels.append((_stamp_ns(msg.header, log_t), msg, where))
    finally:
        reader.close()
    if not depth_msgs:
        raise BagError(f"{p}: no messages on the depth topic {depth_topic}")
    if not infos:
        raise BagError(f"{p}: no messages on {info_topic}")
    tf.freeze()
    if tf.conflicts:
        notes += sorted(tf.conflicts)
    if pose_source == "odom":
        if odom_frame is None:
            raise BagError(f"{p}: no messages on the odometry topic {odom_topic}")
        world_frame = odom_frame
    depth_msgs.sort(key=lambda m: m[0])
    stamps = [m[0] for m in depth_msgs]
    gaps = np.diff(stamps)
    period = int(period_s * 1e9) if period_s else \
        int(np.median(gaps[gaps > 0])) if np.any(gaps > 0) else FRAME_PERIOD_NS
    keep, index = _frame_indices(stamps, period)
    if max_frames is not None:
        keep, index = keep[:max_frames], index[:max_frames]

    # the camera's mount: the static chain base -> the depth image's frame
    cam_frame = depth_msgs[0][1].lstrip("/")
    if not tf.has_path(world_frame, base_frame):
        raise BagError(f"{p}: no tf path from {world_frame} to {base_frame} (pose source {pose_source}); "
                       f"frames in the bag: {', '.join(tf.frames()) or 'none'} (choose --world-frame / --base-frame)")
    mount = tf.lookup(base_frame, cam_frame) if cam_frame and tf.is_static_path(base_frame, cam_frame) else None
    if mount is not None:
        height, pitch, roll = camera_mount(mount)
        if abs(roll) > 2:
            notes.append(f"the camera {cam_frame} is rolled {roll:.1f} deg; the runtime assumes no roll")
        if camera_height is not None or camera_pitch_deg is not None:
            notes.append(f"camera mount from /tf_static ({base_frame} -> {cam_frame}), not the options")
    else:
        from envs.depth import CAMERA_HEIGHT, CAMERA_PITCH_DEG
        height = CAMERA_HEIGHT if camera_height is None else float(camera_height)
        pitch = CAMERA_PITCH_DEG if camera_pitch_deg is None else float(camera_pitch_deg)
        notes.append(f"no static transform {base_frame} -> {cam_frame or '(no frame_id)'}: the camera "
                     f"{height} m above {base_frame}, pitched down {pitch} deg, looking along its yaw")
        level = np.eye(4)
        c, s = math.cos(math.radians(pitch)), math.sin(math.radians(pitch))
        # optical axes (x right, y down, z forward) in the base frame (x forward, y left, z up)
        level[:3, :3] = np.array([[0, -s, c], [-1, 0, 0], [0, -c, -s]])
        level[2, 3] = height
        mount = level

    info_t = np.asarray([t for t, _ in infos], np.int64)
    rgb_t = np.asarray([m[0] for m in rgbs], np.int64)
    lab_t = np.asarray([m[0] for m in labels], np.int64)

    def nearest(ts, t, tol):      # the message closest to t, within tol ns
        if not len(ts):
            return None
        j = int(np.argmin(np.abs(ts - t)))
        return j if abs(int(ts[j]) - t) <= tol else None

    frames, no_pose, yaw = [], 0, None
    for pos, k in zip(keep, index):
        t, _, msgtype, msg, where = depth_msgs[pos]
        depth = decode_depth(msg, msgtype, where)
        j = max(int(np.searchsorted(info_t, t, side="right")) - 1, 0)   # the latest CameraInfo then
        T = tf.lookup(world_frame, base_frame, t)
        if T is None:
            pose = np.full(4, np.nan)
            no_pose += 1
        else:
            pose = runtime_pose(T @ mount, height)
            if yaw is not None:            # a continuous yaw, as a robot's odometry keeps it
                pose[3] = yaw + math.remainder(pose[3] - yaw, 2 * math.pi)
            yaw = pose[3]
        f = {"depth": depth, "pose": pose.astype(np.float32), "frame_index": int(k), "stamp_ns": int(t),
             "intrinsics": camera_intrinsics(infos[j][1], depth.shape)}
        r = nearest(rgb_t, t, int(sync_s * 1e9))
        if r is not None:
            f["rgb"] = decode_rgb(rgbs[r][2], rgbs[r][1], rgbs[r][3])
        lb = nearest(lab_t, t, int(sync_s * 1e9))
        if labels_topic:
            f["labels"] = None if lb is None else _image_array(labels[lb][1], labels[lb][2]).astype(np.int32)
        frames.append(f)
    if no_pose == len(frames):
        raise BagError(f"{p}: no pose {world_frame} -> {base_frame} at any depth image's stamp "
                       f"(tf within {tolerance_s} s; frames in the bag: {', '.join(tf.frames())})")
    if no_pose:
        notes.append(f"{no_pose} of {len(frames)} frames without a pose {world_frame} -> {base_frame}: skipped")
    if len(keep) < len(stamps) and max_frames is None:
        notes.append(f"{len(stamps) - len(keep)} of {len(stamps)} depth images share a "
                     f"{period / 1e9:.3f} s period: dropped")
    meta = {"camera_height": height, "camera_pitch_deg": pitch, "period_s": period / 1e9, "notes": notes,
            "world_frame": world_frame, "source": f"{p} ({depth_topic}, pose {pose_source} "
                                                   f"{world_frame} -> {base_frame})"}
    return frames, meta


# --- a recording written as a bag (tests, and a simulator episode for ROS tools) -------------------
def _typestore(ros1=False):
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore
    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    if TF_MESSAGE not in ts.types:          # rosbags' noetic store has no tf2_msgs
        ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", TF_MESSAGE))
    return ts


def write_bag(path, frames, *, camera_height, camera_pitch_deg, storage="sqlite3", depth_encoding="32FC1",
              world_frame=WORLD_FRAME, base_frame=BASE_FRAME, camera_frame="camera_depth_optical_frame",
              depth_topic=DEPTH_TOPIC, labels_topic=None):
    """Write runtime frames (``load_recording``'s dicts; depth in m) as a bag as a robot records it:
    depth (``depth_encoding`` 32FC1 m or 16UC1 mm) and CameraInfo on the camera's topics, /tf
    ``world_frame`` -> ``base_frame`` (the pose's (x, y, z) and yaw), /tf_static ``base_frame`` ->
    camera_link (``camera_height`` up, pitched down) -> ``camera_frame`` (the optical rotation),
    and optional per-pixel ``labels`` (32SC1) on ``labels_topic``. ``storage``: "sqlite3", "mcap"
    (a rosbag2 folder) or "ros1" (a .bag file). Stamps: ``stamp_ns``, else frame_index x 100 ms."""
    _require("rosbags")
    ros1 = storage == "ros1"
    ts = _typestore(ros1)
    T = ts.types
    Time, Header = T["builtin_interfaces/msg/Time"], T["std_msgs/msg/Header"]
    Vec, Quat = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"]
    Tr, TrS, TFM = T["geometry_msgs/msg/Transform"], T["geometry_msgs/msg/TransformStamped"], T[TF_MESSAGE]
    Img, Info = T[IMAGE], T[CAMERA_INFO]
    seq = [0]

    def header(ns, frame):
        kw = dict(seq=seq[0]) if ros1 else {}
        seq[0] += 1
        return Header(stamp=Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000), frame_id=frame, **kw)

    def tf_msg(ns, parent, child, t, q):
        return TFM(transforms=[TrS(header=header(ns, parent), child_frame_id=child,
                                   transform=Tr(translation=Vec(x=float(t[0]), y=float(t[1]), z=float(t[2])),
                                                rotation=Quat(x=float(q[0]), y=float(q[1]), z=float(q[2]),
                                                              w=float(q[3]))))])

    def image(ns, a, enc):
        a = np.ascontiguousarray(a)
        return Img(header=header(ns, camera_frame), height=a.shape[0], width=a.shape[1], encoding=enc,
                   is_bigendian=0, step=a.shape[1] * a.itemsize, data=a.view(np.uint8).reshape(-1))

    def info(ns, k, shape):
        fx, fy, cx, cy = (float(v) for v in np.asarray(k, np.float64).reshape(-1)[:4]) if np.size(k) == 4 else \
            (float(k[0][0]), float(k[1][1]), float(k[0][2]), float(k[1][2]))
        K = np.array([fx, 0, cx, 0, fy, cy, 0, 0, 1], np.float64)
        P = np.array([fx, 0, cx, 0, 0, fy, cy, 0, 0, 0, 1, 0], np.float64)
        names = dict(D="D", K="K", R="R", P="P") if ros1 else dict(D="d", K="k", R="r", P="p")
        kw = {names["D"]: np.zeros(5), names["K"]: K, names["R"]: np.eye(3).reshape(-1), names["P"]: P}
        Roi = T["sensor_msgs/msg/RegionOfInterest"]
        return Info(header=header(ns, camera_frame), height=shape[0], width=shape[1], distortion_model="plumb_bob",
                    binning_x=0, binning_y=0, roi=Roi(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
                    **kw)

    p = Path(path)
    info_topic = depth_topic.rsplit("/", 1)[0] + "/camera_info"
    c, s = math.cos(math.radians(camera_pitch_deg) / 2), math.sin(math.radians(camera_pitch_deg) / 2)
    mount_q = (0.0, s, 0.0, c)                   # about +y: a positive pitch looks down (REP 103)
    optical_q = (-0.5, 0.5, -0.5, 0.5)           # camera_link -> optical (z forward, x right, y down)
    if ros1:
        from rosbags.rosbag1 import Writer
        w = Writer(p)
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer
        w = Writer(p, version=9, storage_plugin={"sqlite3": StoragePlugin.SQLITE3, "mcap": StoragePlugin.MCAP}[storage])
    ser = (lambda m, ty: ts.serialize_ros1(m, ty)) if ros1 else (lambda m, ty: ts.serialize_cdr(m, ty))
    with w:
        con = {}
        for topic, ty in ((depth_topic, IMAGE), (info_topic, CAMERA_INFO), ("/tf", TF_MESSAGE),
                          ("/tf_static", TF_MESSAGE)) + (((labels_topic, IMAGE),) if labels_topic else ()):
            con[topic] = w.add_connection(topic, ty, typestore=ts)
        t0 = frames[0].get("stamp_ns", 0)
        for m in (tf_msg(t0, base_frame, "camera_link", (0, 0, camera_height), mount_q),
                  tf_msg(t0, "camera_link", camera_frame, (0, 0, 0), optical_q)):
            w.write(con["/tf_static"], t0, ser(m, TF_MESSAGE))
        for f in frames:
            ns = int(f.get("stamp_ns", f.get("frame_index", 0) * FRAME_PERIOD_NS))
            x, y, z, yaw = (float(v) for v in f["pose"])
            if all(math.isfinite(v) for v in (x, y, z, yaw)):
                w.write(con["/tf"], ns, ser(tf_msg(ns, world_frame, base_frame, (x, y, z),
                                                   (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))), TF_MESSAGE))
            d = np.asarray(f["depth"], np.float32)
            if depth_encoding == "16UC1":
                mm = np.where(np.isfinite(d) & (d > 0), np.rint(d * 1000), 0)
                w.write(con[depth_topic], ns, ser(image(ns, np.clip(mm, 0, 65535).astype(np.uint16), "16UC1"), IMAGE))
            else:
                w.write(con[depth_topic], ns, ser(image(ns, d, "32FC1"), IMAGE))
            w.write(con[info_topic], ns, ser(info(ns, f["intrinsics"], d.shape), CAMERA_INFO))
            if labels_topic and f.get("labels") is not None:
                w.write(con[labels_topic], ns, ser(image(ns, np.asarray(f["labels"], np.int32), "32SC1"), IMAGE))
    return p


# --- MCAP out -----------------------------------------------------------------------------------
def occupancy(belief):
    """int8 OccupancyGrid data of a belief map (envs.sensor flags): 100 obstacle, 0 explored, -1 unknown."""
    from envs.sensor import EXPLORED, OBSTACLE
    b = np.asarray(belief)
    return np.where((b & OBSTACLE) > 0, 100, np.where((b & EXPLORED) > 0, 0, -1)).astype(np.int8)


class McapDecisions:
    """Stream the runtime's decisions into an MCAP file (written atomically at ``close``)."""

    TOPICS = {"/lite/goal": "geometry_msgs/msg/PoseStamped", "/lite/pose": "geometry_msgs/msg/PoseStamped",
              "/lite/belief": "nav_msgs/msg/OccupancyGrid", "/lite/stairs": "nav_msgs/msg/OccupancyGrid",
              "/lite/state": "std_msgs/msg/String", "/lite/events": "std_msgs/msg/String"}

    def __init__(self, path, *, origin, resolution, frame_id=WORLD_FRAME, map_every=25):
        _require("mcap")
        _require("rosbags")
        from mcap.writer import Writer
        self.path, self.frame_id, self.map_every = str(path), frame_id, map_every
        self.origin, self.resolution = np.asarray(origin, np.float64), float(resolution)
        self.ts = _typestore()
        d = os.path.dirname(os.path.abspath(self.path))
        os.makedirs(d, exist_ok=True)
        fd, self.tmp = tempfile.mkstemp(dir=d, prefix=".tmp-", suffix=".mcap")
        self.fh = os.fdopen(fd, "wb")
        self.w = Writer(self.fh)
        self.w.start(profile="ros2", library="lite-jax")
        schemas, self.channels = {}, {}
        for topic, ty in self.TOPICS.items():
            if ty not in schemas:
                text, _ = self.ts.generate_msgdef(ty, ros_version=2)
                schemas[ty] = self.w.register_schema(name=ty, encoding="ros2msg", data=text.encode())
            self.channels[topic] = self.w.register_channel(topic=topic, message_encoding="cdr",
                                                           schema_id=schemas[ty])
        self.seq, self.last = 0, None
        self.counts = dict.fromkeys(self.TOPICS, 0)

    def _header(self, ns):
        T = self.ts.types
        return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](
            sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000), frame_id=self.frame_id)

    def _write(self, topic, ns, msg):
        self.w.add_message(self.channels[topic], log_time=ns, publish_time=ns, sequence=self.seq,
                           data=self.ts.serialize_cdr(msg, self.TOPICS[topic]))
        self.seq += 1
        self.counts[topic] += 1

    def _pose(self, ns, x, y, z, yaw):
        T = self.ts.types
        return T["geometry_msgs/msg/PoseStamped"](header=self._header(ns), pose=T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=float(x), y=float(y), z=float(z)),
            orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))))

    def _grid(self, ns, data, z):
        T = self.ts.types
        M = data.shape
        info = T["nav_msgs/msg/MapMetaData"](
            map_load_time=T["builtin_interfaces/msg/Time"](sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000),
            resolution=self.resolution, width=M[1], height=M[0],
            origin=T["geometry_msgs/msg/Pose"](
                position=T["geometry_msgs/msg/Point"](x=float(self.origin[0]), y=float(self.origin[1]), z=float(z)),
                orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)))
        return T["nav_msgs/msg/OccupancyGrid"](header=self._header(ns), info=info, data=data.reshape(-1))

    def add(self, d, pose, ns, last=False):
        """One frame's Decision ``d`` (lite_jax.runtime) at ``pose`` (x, y, z, yaw), stamp ``ns``."""
        String = self.ts.types["std_msgs/msg/String"]
        p = np.asarray(pose, np.float64)
        z = float(p[2]) if p.shape == (4,) and np.isfinite(p[2]) else 0.0
        if p.shape == (4,) and np.all(np.isfinite(p)):
            self._write("/lite/pose", ns, self._pose(ns, *p))
        if d.new_goal:
            self._write("/lite/goal", ns, self._pose(ns, d.goal[0], d.goal[1], z, 0.0))
        if self.last is None or d.state != self.last.state:
            self._write("/lite/state", ns, String(data=d.state))
        if d.events:
            self._write("/lite/events", ns, String(data=" | ".join(d.events)))
        if self.last is None or last or d.floor != self.last.floor or d.frame // self.map_every != \
                self.last.frame // self.map_every:
            self._write("/lite/belief", ns, self._grid(ns, occupancy(d.belief), z))
            explored = np.where(occupancy(d.belief) >= 0, 0, -1).astype(np.int8)
            self._write("/lite/stairs", ns, self._grid(ns, np.where(d.stair_map, 100, explored).astype(np.int8), z))
        self.last = d

    def close(self):
        self.w.finish()
        self.fh.flush()
        os.fsync(self.fh.fileno())
        self.fh.close()
        os.chmod(self.tmp, 0o644)
        os.replace(self.tmp, self.path)
        return self.counts


def write_trace_mcap(path, trace, *, origin, resolution, frame_id=WORLD_FRAME, frames_per_goal=25):
    """One simulated building episode (``lite_jax.multifloor.run_building_episodes``' trace
    ``episode`` with ``record``: per decision ``pose``, ``goal`` (row, col), ``belief``,
    ``stair_map``, ``state``, ``node``, ``frame``, ``done``; numpy) as ``McapDecisions`` on the
    simulator's clock (frame x FRAME_PERIOD_NS), up to the decision at which it stopped. Events:
    the FSM's transitions.
    Returns the messages per topic."""
    from types import SimpleNamespace

    from lite_jax.multifloor import world_xy
    from lite_jax.topology import STATES
    T = len(trace["frame"])
    stop = np.nonzero(trace["done"])[0]
    n = int(stop[0]) + 1 if stop.size else T
    writer = McapDecisions(path, origin=origin, resolution=resolution, frame_id=frame_id, map_every=frames_per_goal)
    prev = None
    for i in range(n):
        goal = np.asarray(trace["goal"][i], np.float64)
        state = STATES[int(trace["state"][i])]
        x, y = world_xy(goal, origin, resolution)
        d = SimpleNamespace(goal=np.array([x, y]), goal_cell=goal.astype(np.float32), state=state,
                            floor=int(trace["node"][i]), frame=int(trace["frame"][i]), stop=bool(trace["done"][i]),
                            new_goal=prev is None or not np.array_equal(goal, prev.goal_cell),
                            events=[] if prev is None or prev.state == state else [f"{prev.state} -> {state}"],
                            belief=np.asarray(trace["belief"][i]), stair_map=np.asarray(trace["stair_map"][i]))
        writer.add(d, np.asarray(trace["pose"][i], np.float64), d.frame * FRAME_PERIOD_NS, last=i == n - 1)
        prev = d
    writer.close()
    return dict(writer.counts)


def read_mcap(path):
    """[(topic, log_time ns, message)] of an MCAP file of ROS 2 (cdr) messages, decoded with rosbags."""
    _require("mcap")
    from mcap.reader import make_reader
    ts = _typestore()
    out = []
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            out.append((channel.topic, message.log_time, ts.deserialize_cdr(message.data, schema.name)))
    return out
