"""The deployment runtime: a trained bundle (or a baseline) explores with a robot, frame by frame.

  from lite_jax.runtime import Explorer
  explorer = Explorer.from_bundle("lite_jax/bundles/lite2d", stairs="geometric")
  for depth, pose in camera:                       # z-depth [H, W] in m, pose (x, y, z, yaw)
      d = explorer.step(depth, (fx, fy, cx, cy), pose)
      robot.go_to(d.goal)                          # (x, y) m in the world frame; d.stop at the end

It runs the simulator's own code for a frame (``lite_jax.multifloor.MultiFloorWorld``): the semantic
mapping of the depth image (``map_depth``), the floor-stair topology with its state machine and the
policy switcher (``perceive``, ``decide``), and the 2D explorer every ``frames_per_goal`` frames. The
robot's pose replaces the simulator's planner and the robot's own navigation drives to the goal, so
a simulator episode replayed here gives its decisions again (tests/test_runtime.py). f_done is
T_thre or the floor's time budget (no true map on a robot). No training code is imported.

Conventions: world frame z up, metres, yaw from +x towards +y; the camera looks along the yaw,
pitched down by ``camera_pitch_deg`` (no roll), ``camera_height`` above the pose's z (the ground
under the robot); both default to the simulator's camera (0.88 m, 20 deg); depth is
z-depth (metres, or integers times ``depth_scale``: 0.001 for a 16-bit PNG in mm); intrinsics
(fx, fy, cx, cy) in OpenCV's convention or a 3 x 3 K. The global map (M x M cells) is centred on
the first pose unless ``origin`` (world (x, y) of cell (0, 0)) is given.

Robustness: a frame never raises. NaN, zero or missing depth maps nothing (the pixels have no
reading); +inf is no return within the range (free space up to it) except lone +inf pixels amid near
readings and -inf, which are implausible and read as NaN; a non-finite pose or bad intrinsics skip
the frame; missing frames (``frame_index`` jumps) count as time passed; a pose jump is reported; a
failing stair detector means no stairs this frame. ``Decision.events`` says what happened.

  python -m lite_jax.runtime replay RECORDING OUT [--bundle B | --explorer NAME] [--stairs S]
  python -m lite_jax.runtime replay BAG OUT --world-frame map --base-frame base_link   # ROS 1 / 2 bags
  python -m lite_jax.runtime record OUT.npz [--explorer NAME] [--frames N]   # a simulator episode
"""
import argparse
import csv
import dataclasses
import io
import json
import logging
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

from envs.building import LABEL_STAIR
from envs.depth import CAMERA_HEIGHT, CAMERA_PITCH_DEG, hfov_intrinsics
from envs.pytree import replace
from envs.safe_yaml import cut, short
from envs.semantic_map import depth_to_points, free_ray_length
from envs.world import WorldConfig, trained_world
from lite_jax.explorers import BASELINES
from lite_jax.multifloor import MultiFloorWorld, cell_pose, topology_for, world_xy
from lite_jax.goal_rule import AS_TRAINED, GoalRule, add_goal_rule_flags, goal_rule_from_flags, learned_goals
from lite_jax.topology import STATES

log = logging.getLogger("lite_jax.runtime")
STAIR_DETECTORS = ("ground_truth", "geometric", "none")   # or "yolo:PATH.onnx", or an object


@dataclasses.dataclass
class Decision:
    goal: np.ndarray        # float64 [2] world (x, y) m: where the robot should go
    goal_cell: np.ndarray   # float32 [2] (row, col) of the goal in the global map
    state: str              # the FSM state (lite_jax.topology.STATES)
    floor: int              # the topology's floor node (-1 before the first mapped frame)
    new_goal: bool          # the goal changed this frame
    stop: bool              # AllExplored (or the time budget): exploration is over
    frame: int              # frames since reset (missing frames counted)
    events: list            # what went wrong this frame, and what the runtime did about it
    belief: np.ndarray      # uint8 [M, M] the current floor's map (envs.sensor flags)
    stair_map: np.ndarray   # bool [M, M] the current floor's stair cells


def as_intrinsics(k):
    """(fx, fy, cx, cy) float64 of a 4-sequence or a 3 x 3 K; ValueError if not positive/finite."""
    try:
        a = np.asarray(k, np.float64)
    except (TypeError, ValueError):
        a = np.zeros(0)
    if a.shape == (3, 3):
        a = np.array([a[0, 0], a[1, 1], a[0, 2], a[1, 2]])
    if a.shape != (4,) or not np.all(np.isfinite(a)) or a[0] <= 0 or a[1] <= 0:
        raise ValueError(f"intrinsics: expected (fx, fy, cx, cy) with fx, fy > 0 or a 3 x 3 K, got {short(k)}")
    return a


def upper_triangular(k):
    """Whether ``k`` (anything) is a 3 x 3 K of the pinhole form [[fx, s, cx], [0, fy, cy], [0, 0, 1]]."""
    try:
        a = np.asarray(k, np.float64)
    except (TypeError, ValueError):
        return False
    return a.shape == (3, 3) and a[1, 0] == 0 and a[2, 0] == 0 and a[2, 1] == 0 and a[2, 2] == 1


# Implausible data: reported as an event the first time in an exploration, counted every time
# (Explorer.implausible, summary.json's "implausible")
DEPTH_MM_M = 50.0    # a median valid depth above this (m) is millimetres read as metres
MAX_RAY_RANGES = 4   # intrinsics whose longest ray is beyond this many depth ranges are too wide


INF_FRACTION = 0.005   # isolated +inf pixels (of all) from which a frame's +inf are implausible


def _implausible_infinities(d, range_m):
    """-inf pixels, and +inf pixels whose four neighbours are all readings nearer than ``range_m``
    (+inf is "no return within range", REP 117, as the simulator writes it: it borders far space,
    never a lone pixel in a wall). The image's border counts as a near reading."""
    near = np.pad(np.isfinite(d) & (d > 0) & (d < range_m), 1, constant_values=True)
    lone = near[:-2, 1:-1] & near[2:, 1:-1] & near[1:-1, :-2] & near[1:-1, 2:]
    return np.isneginf(d) | (np.isposinf(d) & lone)


class Explorer:
    """One robot's explorer. ``explorer``: a baseline name of ``lite_jax.explorers.BASELINES`` or
    a learned policy (``from_bundle``); ``stairs``: "ground_truth" (``labels`` given with each
    frame, LABEL_STAIR where a stair is: the simulator's semantic sensor), "geometric"
    (``lite_jax.stairs.GeometricStairs`` on the depth point cloud), "yolo:PATH.onnx" (the paper's
    YOLO11-seg, needs ``rgb``), "none", or an object with ``detect(frame) -> (masks, scores)``.
    ``rule``: how a learned policy's goals are read (``goal_rule.GoalRule``: the sampling std, a
    frontier snap, an expert it is the fallback of; ``from_bundle``: the bundle's "building" rule).
    ``max_frames``: the episode's frame budget; ``floor_budget``: ExploringFloor frames on one floor
    before it counts as explored (default: the world's ``episode_frames``)."""

    def __init__(self, world_config=WorldConfig(), explorer="nearest_frontier", *, policy=None,
                 stairs="geometric", camera_height=CAMERA_HEIGHT, camera_pitch_deg=CAMERA_PITCH_DEG,
                 origin=None, rule=AS_TRAINED, seed=0,
                 topology_config=None, max_frames=2 ** 30, floor_budget=None, jump_m=1.0, depth_scale=1.0):
        if not isinstance(rule, GoalRule):
            raise ValueError(f"Explorer: rule {rule!r}: expected a lite_jax.goal_rule.GoalRule")
        self.rule = rule
        if floor_budget is not None:      # ExploringFloor frames on one floor (default: the episode's)
            if not (isinstance(floor_budget, (int, np.integer)) and floor_budget > 0):
                raise ValueError(f"Explorer: floor_budget {floor_budget!r}: expected a positive integer (frames)")
            topology_config = dataclasses.replace(topology_config or topology_for(world_config),
                                                  floor_budget=int(floor_budget))
        # the robot's depth is mapped by map_depth; the world's own sensing is never called
        self.mfw = MultiFloorWorld(world_config, topology_config, "2d", camera_height=camera_height,
                                   camera_pitch_deg=camera_pitch_deg, known_coverage=False)
        c = self.mfw.config
        if policy is not None:
            self.explorer_name, choose = "policy", learned_goals(policy, self.mfw.world, rule)
        elif explorer in BASELINES:
            self.explorer_name, choose = explorer, BASELINES[explorer][1](self.mfw.world)
        else:
            raise ValueError(f"Explorer: explorer {explorer!r} is not a baseline "
                             f"({', '.join(BASELINES)}); for a learned policy use Explorer.from_bundle")
        self.detector, self.stairs = self._detector(stairs), stairs
        self.origin0 = None if origin is None else np.asarray(origin, np.float32)
        self.seed, self.max_frames, self.jump_m, self.depth_scale = seed, max_frames, jump_m, depth_scale
        mfw, res = self.mfw, jnp.float32(c.cell_size)

        def first(pose, origin):
            return mfw.initial_state(cell_pose(pose, origin, res), max_frames)

        def frame(state, depth, labels, pose, intrinsics, origin, advance, seed, decisions, decide, max_dist):
            key = jax.random.fold_in(jax.random.key(seed), decisions)
            ws = state.world
            rc = cell_pose(pose, origin, res)
            moved = jnp.linalg.norm(rc[:2] - ws.pose[:2]) * res
            ws = replace(ws, pose=rc, frame=ws.frame + advance, path_length=ws.path_length + moved)
            m, stair, stair_z = mfw.map_depth(depth, labels, pose, rc, origin, intrinsics, max_dist)
            state = mfw.perceive(replace(state, world=ws, pose=pose), m, stair, stair_z=stair_z)
            act = lambda s: mfw.decide(s, choose(key, jax.tree.map(lambda x: x[None], mfw.observe(s)))[0])
            state = jax.lax.cond(decide, act, lambda s: s, state)
            f = jnp.maximum(state.topo.floor, 0)
            return state, state.topo.stair_map[f]

        self._first = jax.jit(first)
        self._frame = jax.jit(frame, static_argnames="max_dist")
        self._points = jax.jit(lambda d, p, k: depth_to_points(
            d, p, intrinsics=k, camera_height=camera_height, camera_pitch_deg=camera_pitch_deg,
            range_m=c.range_m)[0])
        self.reset()

    @classmethod
    def from_bundle(cls, path, explorer=None, **kw):
        """The bundle's policy (``python -m lite_jax.export``) with the world it was trained in (L, M,
        cell size, planner) and, unless ``rule`` is given, its "building" GoalRule; ``explorer`` a
        baseline name instead of the policy, same world."""
        from lite_jax.bundle import goal_rules, load_bundle
        policy, spec = load_bundle(path)
        fields = {f.name for f in dataclasses.fields(WorldConfig)}
        world = WorldConfig(**{k: v for k, v in trained_world(spec.get("world", {})).items() if k in fields})
        if explorer is not None:
            return cls(world, explorer, **kw)
        kw.setdefault("rule", goal_rules(spec, path)["building"])
        return cls(world, policy=policy, **kw)

    def _detector(self, stairs):
        if not isinstance(stairs, str):
            if not hasattr(stairs, "detect"):
                raise ValueError(f"Explorer: stairs {stairs!r} has no detect(frame) method")
            return stairs
        if stairs.startswith("yolo:"):
            from lite_jax.stairs import YoloSegDetector
            return YoloSegDetector(stairs[5:])
        if stairs == "geometric":
            from lite_jax.stairs import GeometricStairs
            return GeometricStairs(cell=self.mfw.config.cell_size)
        if stairs in ("ground_truth", "none"):
            return None
        raise ValueError(f"Explorer: stairs {stairs!r}; expected one of {', '.join(STAIR_DETECTORS)}, "
                         "'yolo:PATH.onnx' or a detector object")

    # --- the loop -------------------------------------------------------------------------------
    def reset(self, origin=None):
        """A new exploration (a new building): empty maps, the FSM in ExploringFloor."""
        self.origin = self.origin0 if origin is None else np.asarray(origin, np.float32)
        self.state, self.last, self.pose, self.shape, self.good_k = None, None, None, None, None
        self.frame, self.applied, self.index, self.decisions = 0, 0, None, 0
        self.implausible = {}   # {kind: frames}: depth_in_mm, infinite_depth, k_not_upper_triangular, ...

    def step(self, depth, intrinsics, pose, rgb=None, labels=None, frame_index=None):
        """One camera frame -> Decision. Never raises: what went wrong is in ``events``."""
        events = []
        try:
            return self._step(depth, intrinsics, pose, rgb, labels, frame_index, events)
        except Exception as e:   # the robot's loop must go on: keep the last decision
            log.exception("lite_jax.runtime: frame failed")
            events.append(f"runtime error ({type(e).__name__}: {e}); kept the last decision")
            return self._decision(events, new_goal=False)

    def _step(self, depth, intrinsics, pose, rgb, labels, frame_index, events):
        pose = np.asarray(pose, np.float32).reshape(-1)
        if pose.shape != (4,) or not np.all(np.isfinite(pose)):
            events.append(f"pose {pose.tolist()} is not a finite (x, y, z, yaw): frame skipped")
            if self.state is not None:
                self._advance(frame_index, events)
            return self._decision(events, new_goal=False)
        if self.pose is not None:
            jump = float(np.linalg.norm(pose[:3] - self.pose[:3]))
            if jump > self.jump_m:
                events.append(f"pose jumped {jump:.2f} m since the last frame")
                self.implausible["pose_jump"] = self.implausible.get("pose_jump", 0) + 1
        self.pose = pose
        depth, labels, intrinsics = self._frame_inputs(depth, intrinsics, labels, rgb, pose, events)
        if self.state is None:
            if self.origin is None:   # the map centred on the first pose
                half = self.mfw.config.M * self.mfw.config.cell_size / 2
                self.origin = (pose[:2] - half).astype(np.float32)
            self.state = self._first(jnp.asarray(pose), jnp.asarray(self.origin))
            self.index = frame_index
        else:
            self._advance(frame_index, events)
        fpg = self.mfw.config.frames_per_goal
        advance, self.applied = self.frame - self.applied, self.frame
        decide = self.decisions == 0 or (self.frame // fpg) != ((self.frame - advance) // fpg)
        max_dist = free_ray_length(depth.shape, intrinsics, self.mfw.config.range_m,
                                   self.mfw.camera_pitch_deg)
        goal0 = None if self.last is None else self.last.goal_cell
        # numpy in, converted by jit's own dispatch (no per-argument jnp.asarray on the host)
        self.state, stair = self._frame(self.state, depth, labels, pose, np.asarray(intrinsics, np.float32),
                                        self.origin, np.int32(advance), np.int32(self.seed),
                                        np.int32(self.decisions), np.bool_(decide), max_dist=max_dist)
        self.decisions += int(decide)
        goal = np.asarray(self.state.world.goal, np.float32)
        self.last = self._decision(events, goal0 is None or not np.array_equal(goal0, goal), stair)
        return self.last

    def _advance(self, frame_index, events):
        """Count this frame and the missing ones before it (``frame_index`` jumps)."""
        gap = 1
        if frame_index is not None:
            if self.index is not None and frame_index - self.index > 1:
                gap = int(frame_index - self.index)
                events.append(f"{gap - 1} frames missing before frame {frame_index}")
            self.index = frame_index
        self.frame += gap

    def _frame_inputs(self, depth, intrinsics, labels, rgb, pose, events):
        """(depth float32 [H, W] m, NaN where no reading; stair labels int32 [H, W]; intrinsics)."""
        try:
            square = np.shape(intrinsics) == (3, 3)
        except ValueError:
            square = False
        if square and not upper_triangular(intrinsics):
            if upper_triangular(np.transpose(np.asarray(intrinsics, np.float64))):
                intrinsics = np.transpose(np.asarray(intrinsics, np.float64))
                self._implausible("k_not_upper_triangular", "K is not upper triangular: read as its transpose "
                                  "(K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]])", events)
            else:
                self._implausible("k_not_upper_triangular", "K is not upper triangular, nor its transpose: "
                                  "mapped nothing (K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]])", events)
                intrinsics = None
        try:
            k = as_intrinsics(intrinsics)
        except ValueError as e:
            events.append(f"{e}: mapped nothing this frame")
            k = None
        d = None if depth is None else np.asarray(depth)
        if d is None or d.ndim != 2 or d.size == 0:
            events.append("no depth image (expected [H, W]): mapped nothing this frame")
            d = np.full(self.shape or (2, 2), np.nan, np.float32)
        else:
            d = d.astype(np.float32) * np.float32(self.depth_scale) if d.dtype.kind in "ui" \
                else d.astype(np.float32)
            bad = _implausible_infinities(d, self.mfw.config.range_m)
            if bad.sum() >= max(1, INF_FRACTION * d.size) or np.isneginf(d).any():
                self._implausible("infinite_depth", f"depth has {int(bad.sum())} infinite pixels amid near "
                                  "readings (or -inf): read as no reading (NaN); +inf means no return within "
                                  "range only where the scene is far", events)
                d = np.where(bad, np.float32(np.nan), d)
            valid = d[np.isfinite(d) & (d > 0)]   # (+inf: far; not in the median)
            if not np.any(d > 0):
                events.append("no valid depth pixel (all 0 or NaN): mapped nothing this frame")
            elif valid.size and float(np.median(valid)) > DEPTH_MM_M:
                self._implausible("depth_in_mm", f"median depth {float(np.median(valid)):.0f} m: millimetres read "
                                  f"as metres? (give depth_scale, 0.001 for mm; this one is {self.depth_scale})",
                                  events)
        if self.shape is not None and d.shape != self.shape and depth is not None:
            events.append(f"depth image size changed {self.shape} -> {d.shape}")
        self.shape = d.shape
        if k is not None:   # a z-depth camera sees less than a half-plane: a longer ray is a wrong K
            far = free_ray_length(d.shape, k, self.mfw.config.range_m, self.mfw.camera_pitch_deg)
            if far > MAX_RAY_RANGES * self.mfw.config.range_m:
                self._implausible("intrinsics_too_wide", f"intrinsics fx={k[0]:g}, fy={k[1]:g} for a "
                                  f"{d.shape[1]} x {d.shape[0]} image reach {far:g} m at the depth range "
                                  f"{self.mfw.config.range_m} m: mapped nothing", events)
                k = None
        if k is None:   # nothing mapped; the last good intrinsics keep the compiled frame program
            d = np.full(d.shape, np.nan, np.float32)
            k = self.good_k[0] if self.good_k is not None and self.good_k[1] == d.shape else \
                np.asarray(hfov_intrinsics(*d.shape), np.float64)
        else:
            self.good_k = (k, d.shape)
        return d, self._stair_labels(d, k, labels, rgb, pose, events), k

    def _implausible(self, kind, text, events):
        """Count ``kind`` in this frame; its event only the first time in this exploration."""
        n = self.implausible.get(kind, 0)
        self.implausible[kind] = n + 1
        if n == 0:
            events.append(f"{text} (said once; summary.json's implausible counts the frames)")

    def _stair_labels(self, depth, k, labels, rgb, pose, events):
        H, W = depth.shape
        none = np.zeros((H, W), np.int32)
        if self.stairs == "none":
            return none
        if self.stairs == "ground_truth":
            if labels is None or np.shape(labels) != (H, W):
                events.append("stairs='ground_truth' needs labels [H, W] with each frame: no stairs this frame")
                return none
            return np.where(np.asarray(labels) == LABEL_STAIR, LABEL_STAIR, 0).astype(np.int32)
        from lite_jax.stairs import Frame
        try:
            points = None
            if np.any(depth > 0):
                points = np.array(self._points(jnp.asarray(depth), jnp.asarray(pose),
                                                 jnp.asarray(k, jnp.float32)))
                points[~(depth > 0)] = np.nan
            masks, _ = self.detector.detect(Frame(rgb=rgb, labels=labels, points=points,
                                                  floor_z=float(pose[2])))
            mask = np.any(np.asarray(masks, bool), axis=0) if len(masks) else np.zeros((H, W), bool)
            if mask.shape != (H, W):
                raise ValueError(f"masks of {mask.shape}, the depth image is {(H, W)}")
            return np.where(mask, LABEL_STAIR, 0).astype(np.int32)
        except Exception as e:
            events.append(f"stair detector failed ({type(e).__name__}: {e}): no stairs this frame")
            return none

    def _decision(self, events, new_goal=False, stair=None):
        c = self.mfw.config
        if self.state is None:   # nothing mapped yet: stay
            M = c.M
            here = np.zeros(2) if self.pose is None else self.pose[:2].astype(np.float64)
            return Decision(here, np.zeros(2, np.float32), STATES[0], -1, False, False, self.frame,
                            events, np.zeros((M, M), np.uint8), np.zeros((M, M), bool))
        s = self.state
        if stair is None:
            stair = self.last.stair_map if self.last is not None else np.zeros((c.M, c.M), bool)
        gc = np.asarray(s.world.goal, np.float32)
        x, y = world_xy(gc.astype(np.float64), self.origin.astype(np.float64), c.cell_size)
        return Decision(np.array([x, y]), gc, STATES[int(s.topo.state)], int(s.topo.floor), new_goal,
                        bool(s.done), self.frame, events, np.asarray(s.world.belief), np.asarray(stair))


# --- recordings and the replay CLI --------------------------------------------------------------
class RecordingError(ValueError):
    pass


# a recording's optional settings
META = ("origin", "budget", "floor_budget", "camera_height", "camera_pitch_deg", "depth_scale")


def load_recording(path):
    """Frames of a recording: an .npz (``depth`` [N, H, W] m (or integers x ``depth_scale``),
    ``pose`` [N, 4], ``intrinsics`` [4], [3, 3] or [N, 4]; optional ``labels``, ``rgb``,
    ``frame_index``, ``origin``, ``budget``, ``floor_budget``, ``camera_height``, ``camera_pitch_deg``,
    ``depth_scale``) or a folder (``intrinsics.json`` {fx, fy, cx, cy} or {K}, optional
    depth_scale / camera_height / camera_pitch_deg / origin / budget / floor_budget;
    ``poses.csv`` with columns frame, x, y, z, yaw; ``depth/<frame>.png`` (16-bit) or ``.npy``;
    optional ``labels/<frame>.png``, ``rgb/<frame>.png``). A frame whose depth file is missing
    replays as a frame without depth. Returns (frames: list of dicts, meta: dict)."""
    if os.path.isdir(path):
        return _load_folder(path)
    from lite_jax.checkpoint import open_npz
    try:
        z = open_npz(path)
    except (OSError, ValueError) as e:
        raise RecordingError(f"{path}: not a recording (.npz or folder): {e}") from None
    with z:
        return _load_npz(z, path)


MAX_RECORDING_BYTES = 1 << 32   # one array of a recording


def _usable_intrinsics(k):
    try:
        as_intrinsics(k)
        return True
    except ValueError:
        return False


def _load_npz(z, path):
    from lite_jax.checkpoint import npz_array

    def arr(name, max_bytes=MAX_RECORDING_BYTES):
        try:
            a = npz_array(z, name, path, max_bytes=max_bytes)
        except ValueError as e:
            raise RecordingError(str(e)) from None
        if a.dtype.kind not in "biuf":
            raise RecordingError(f"{path}: {name}: {a.dtype} values; expected numbers")
        return a
    need = [k for k in ("depth", "pose", "intrinsics") if k not in z.files]
    if need:
        raise RecordingError(f"{path}: missing array(s) {', '.join(need)} (have {cut(', '.join(z.files))})")
    depth, pose, k = arr("depth"), arr("pose"), arr("intrinsics", 1 << 24)
    if depth.ndim != 3 or pose.shape != (len(depth), 4):
        raise RecordingError(f"{path}: depth must be [N, H, W] and pose [N, 4]; got {depth.shape}, {pose.shape}")
    n = len(depth)
    if n == 0 or depth[0].size == 0:
        raise RecordingError(f"{path}: no frames (depth {depth.shape}): nothing to replay")
    per_frame = k.shape in ((n, 4), (n, 3, 3))
    if not per_frame and k.shape not in ((4,), (3, 3)):
        raise RecordingError(f"{path}: intrinsics {list(k.shape)}; expected [4] or [3, 3] (fx, fy, cx, cy or K), "
                             f"or one per frame: [{n}, 4] or [{n}, 3, 3]")
    if not any(_usable_intrinsics(x) for x in (k if per_frame else k[None])):
        raise RecordingError(f"{path}: no usable intrinsics in any frame: fx and fy must be finite and > 0 "
                             f"(first: {short(k[0] if per_frame else k)})")
    if not np.isfinite(pose).all(axis=1).any():
        raise RecordingError(f"{path}: no usable pose: every frame's (x, y, z, yaw) has a NaN or inf")
    opt = {}
    for name in ("labels", "rgb", "frame_index"):
        if name in z.files:
            opt[name] = arr(name)
            if len(opt[name]) != n or (name == "frame_index"
                                       and (opt[name].ndim != 1 or opt[name].dtype.kind not in "iu")):
                raise RecordingError(f"{path}: {name}: {opt[name].dtype}{list(opt[name].shape)}; expected one per "
                                     f"frame ({n}{', integers' if name == 'frame_index' else ''})")
    frames = []
    for i in range(n):
        f = {"depth": depth[i], "pose": pose[i], "intrinsics": k[i] if per_frame else k,
             "frame_index": int(opt["frame_index"][i]) if "frame_index" in opt else i}
        for name in ("labels", "rgb"):
            if name in opt:
                f[name] = opt[name][i]
        frames.append(f)
    meta = {key: arr(key, 4096).tolist() for key in META if key in z.files}
    return frames, meta


def _load_folder(path):
    import cv2
    spec_path = os.path.join(path, "intrinsics.json")
    try:
        with open(spec_path) as f:
            spec = json.load(f)
        k = spec["K"] if "K" in spec else [spec[n] for n in ("fx", "fy", "cx", "cy")]
        as_intrinsics(k)
    except FileNotFoundError:
        raise RecordingError(f"{spec_path}: not found (a recording folder needs intrinsics.json)") from None
    except (KeyError, ValueError, TypeError) as e:
        raise RecordingError(f"{spec_path}: expected fx, fy, cx, cy (or K) as numbers ({cut(str(e))})") from None
    poses_path = os.path.join(path, "poses.csv")
    try:
        with open(poses_path, newline="") as f:
            rows = list(csv.DictReader(f))
        poses = [(int(r["frame"]), [float(r[n]) for n in ("x", "y", "z", "yaw")]) for r in rows]
    except FileNotFoundError:
        raise RecordingError(f"{poses_path}: not found") from None
    except (KeyError, ValueError, TypeError, csv.Error) as e:
        raise RecordingError(f"{poses_path}: expected columns frame, x, y, z, yaw of numbers ({cut(str(e))})") from None
    if not poses:
        raise RecordingError(f"{poses_path}: no frames (no rows under the header frame, x, y, z, yaw): "
                             "nothing to replay")
    if not any(np.all(np.isfinite(p)) for _, p in poses):
        raise RecordingError(f"{poses_path}: no usable pose: every row's x, y, z, yaw has a NaN or inf")

    def image(sub, i, flags):
        for name in (f"{i:06d}", str(i)):
            for ext in (".npy", ".png", ".jpg"):
                p = os.path.join(path, sub, name + ext)
                if os.path.exists(p):
                    return _read_frame_image(p, flags)
        return None
    frames = []
    for i, pose in poses:
        f = {"depth": image("depth", i, cv2.IMREAD_UNCHANGED), "pose": pose, "intrinsics": k,
             "frame_index": i, "labels": image("labels", i, cv2.IMREAD_UNCHANGED),
             "rgb": image("rgb", i, cv2.IMREAD_COLOR)}
        frames.append(f)
    meta = {n: spec[n] for n in META if n in spec}
    return frames, meta


def _read_frame_image(p, flags):
    """An image of a recording folder (.npy, or .png / .jpg by cv2), its size read from the header
    before it is decoded; RecordingError naming the file."""
    import cv2

    from envs.maps import MAX_PIXELS, raster_size
    try:
        with open(p, "rb") as f:
            if p.endswith(".npy"):
                version = np.lib.format.read_magic(f)
                if version not in ((1, 0), (2, 0)):
                    raise ValueError(f".npy format version {version}")
                shape, _, dtype = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                                   else np.lib.format.read_array_header_2_0)(f)
                size = (int(np.prod(shape, dtype=np.float64)), 1)
                if dtype.hasobject:
                    raise ValueError("object arrays are not read")
            else:
                size = raster_size(f.read(1 << 16))
        if size is None:
            raise ValueError("no readable image header")
        if size[0] * size[1] > MAX_PIXELS:
            raise ValueError(f"{size[0]} x {size[1]} pixels, more than {MAX_PIXELS:,} (envs.maps.MAX_PIXELS)")
        img = np.load(p, allow_pickle=False) if p.endswith(".npy") else cv2.imread(p, flags)
    except (OSError, ValueError, EOFError, cv2.error) as e:
        raise RecordingError(f"{p}: not a readable image ({cut(' '.join(str(e).split()))})") from None
    if img is None:
        raise RecordingError(f"{p}: not a readable image")
    return img[..., ::-1].copy() if img.ndim == 3 else img


def render_decision(d, pose_cell, scale=2):
    """BGR picture of a decision's map: explored, obstacles, frontiers, trail, robot, goal."""
    import cv2
    from envs.floor import OUTSIDE
    from envs.render import render_state
    from envs.sensor import EXPLORED
    unknown = np.where((d.belief & EXPLORED) > 0, 0, OUTSIDE).astype(np.uint8)
    img = np.ascontiguousarray(render_state(unknown, d.belief, pose_cell, d.goal_cell, scale)[::-1])
    img[np.repeat(np.repeat(d.stair_map, scale, 0), scale, 1)] = (200, 0, 200)
    img = np.ascontiguousarray(img[::-1])
    cv2.putText(img, f"frame {d.frame}  floor {d.floor}  {d.state}", (6, 18),
                cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def replay(frames, explorer, out_dir, video=None, every=5, mcap=None, maps=None, world_frame="map"):
    """Drive ``explorer`` with recorded frames; write decisions.csv and summary.json (and a video
    of the maps, every ``every``-th frame, to ``video``: .mp4 or .gif; the decisions as MCAP to
    ``mcap`` (``lite_jax.rosio.McapDecisions``, on the frames' ``stamp_ns`` clock, else frame_index x
    100 ms; frame ``world_frame``); each floor's explored map in map_server format into the folder
    ``maps`` (``save_maps``)). Returns the decisions."""
    from lite_jax.checkpoint import atomic_write
    os.makedirs(out_dir, exist_ok=True)
    decisions, pictures, writer = [], [], None
    for i, f in enumerate(frames):
        d = explorer.step(f.get("depth"), f["intrinsics"], f["pose"], rgb=f.get("rgb"),
                          labels=f.get("labels"), frame_index=f.get("frame_index"))
        decisions.append(d)
        if mcap and explorer.origin is not None:
            from lite_jax.rosio import FRAME_PERIOD_NS, McapDecisions
            if writer is None:
                c = explorer.mfw.config
                writer = McapDecisions(os.path.join(out_dir, mcap), origin=explorer.origin,
                                       resolution=c.cell_size, frame_id=world_frame, map_every=c.frames_per_goal)
            ns = f.get("stamp_ns", (f.get("frame_index") if f.get("frame_index") is not None else i) * FRAME_PERIOD_NS)
            writer.add(d, f["pose"], int(ns), last=d.stop or i == len(frames) - 1)
        if video and (len(decisions) % every == 1 or d.stop):
            M, res = explorer.mfw.config.M, explorer.mfw.config.cell_size
            p = np.asarray(f["pose"], np.float64)
            cell = ([(p[1] - explorer.origin[1]) / res, (p[0] - explorer.origin[0]) / res, p[3]]
                    if explorer.origin is not None and np.all(np.isfinite(p)) else [M / 2, M / 2, 0])
            pictures.append(render_decision(d, cell))
        if d.stop:
            break
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["frame", "state", "floor", "goal_x", "goal_y", "goal_row", "goal_col", "new_goal", "stop", "events"])
    for d in decisions:
        w.writerow([d.frame, d.state, d.floor, f"{d.goal[0]:.4f}", f"{d.goal[1]:.4f}", f"{d.goal_cell[0]:.4f}",
                    f"{d.goal_cell[1]:.4f}", int(d.new_goal), int(d.stop), " | ".join(d.events)])
    atomic_write(os.path.join(out_dir, "decisions.csv"), lambda fh: fh.write(buf.getvalue().encode()))
    summary = {"frames": len(decisions), "stopped": bool(decisions and decisions[-1].stop),
               "final_state": decisions[-1].state if decisions else None,
               "floors": 1 + max([d.floor for d in decisions], default=-1),
               "frames_with_events": sum(bool(d.events) for d in decisions),
               "implausible": dict(explorer.implausible),   # {kind: frames} (Explorer._implausible)
               "budget": explorer.max_frames, "floor_budget": explorer.mfw.fst.config.floor_budget}
    if writer is not None:
        summary["mcap"] = {"file": mcap, "messages": writer.close()}
    if maps and explorer.state is not None:
        summary["maps"] = save_maps(explorer, os.path.join(out_dir, maps))
    atomic_write(os.path.join(out_dir, "summary.json"), lambda fh: fh.write(json.dumps(summary, indent=2).encode()))
    if video and pictures:
        write_video(os.path.join(out_dir, video), pictures)
    return decisions


def save_maps(explorer, folder):
    """Each mapped floor's belief as a ROS map_server map (``envs.maps.save_ros_map``: trinary PGM
    + YAML, origin the global map's cell (0, 0) in the world frame): ``floor<i>.yaml`` for the
    topology's floor node i. Returns [{"yaml", "z"}] (the floor's height, which map_server has no
    field for)."""
    from envs.maps import belief_labels, save_ros_map
    topo, c = explorer.state.topo, explorer.mfw.config
    out = []
    for i in np.nonzero(np.asarray(topo.seen))[0]:
        path = os.path.join(folder, f"floor{i}.yaml")
        save_ros_map(path, belief_labels(np.asarray(topo.belief[i])), c.cell_size,
                     (float(explorer.origin[0]), float(explorer.origin[1]), 0.0))
        out.append({"yaml": os.path.relpath(path, os.path.dirname(folder.rstrip(os.sep)) or "."),
                    "z": float(topo.z[i])})
    return out


def write_video(path, pictures, fps=10):
    """An .mp4 (OpenCV's mp4v) or .gif of BGR pictures, written atomically."""
    import cv2
    if path.endswith(".gif"):
        from lite_jax.report import write_gif
        return write_gif(path, pictures, ms_per_frame=1000 // fps)
    h, w = pictures[0].shape[:2]
    tmp = path + ".tmp.mp4"
    vw = cv2.VideoWriter(tmp, cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    if not vw.isOpened():
        raise OSError(f"{path}: OpenCV cannot write mp4 here; use a .gif name")
    for p in pictures:
        vw.write(cv2.resize(p, (w, h)))
    vw.release()
    os.replace(tmp, path)


def _explorer_from_args(a, meta):
    kw = dict(stairs=a.stairs, seed=a.seed)
    rule = goal_rule_from_flags(a)   # None: the bundle's
    if rule is not None:
        kw["rule"] = rule
    for k in ("origin", "camera_height", "camera_pitch_deg", "depth_scale"):
        if k in meta:
            kw[k] = meta[k]
    for k, arg in (("budget", "max_frames"), ("floor_budget", "floor_budget")):
        if k in meta:
            v = meta[k]
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and v > 0 and float(v).is_integer()):
                raise SystemExit(f"{a.recording}: {k} is {v!r}; expected a positive whole number of frames")
            kw[arg] = int(v)
    if a.bundle:
        return Explorer.from_bundle(a.bundle, explorer=a.explorer, **kw)
    return Explorer(WorldConfig(L=a.L, M=a.M), a.explorer or "nearest_frontier", **kw)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    rp = sub.add_parser("replay", help="drive the runtime with a recorded sequence")
    rp.add_argument("recording", help="an .npz, a folder (see load_recording) or a ROS bag: a ROS 1 .bag, a "
                    "rosbag2 folder or its .db3 / .mcap file (lite_jax.rosio; pip install -e \".[ros]\")")
    rp.add_argument("out", help="folder for decisions.csv, summary.json, decisions.mcap, maps/ and the video")
    rp.add_argument("--bundle", help="a policy bundle (default: none, a baseline explorer)")
    rp.add_argument("--explorer", help=f"a baseline instead of the bundle's policy: {', '.join(BASELINES)}")
    rp.add_argument("--stairs", default="geometric", help="ground_truth, geometric, none or yolo:PATH.onnx")
    rp.add_argument("--video", default="maps.mp4", help="video file name in OUT (.mp4 or .gif); '' for none")
    add_goal_rule_flags(rp)
    rp.add_argument("--seed", type=int, default=0)
    rp.add_argument("--L", type=int, default=240, help="local map size without a bundle")
    rp.add_argument("--M", type=int, default=480, help="global map size without a bundle")
    rp.add_argument("--mcap", default="decisions.mcap", help="the decisions as MCAP (Foxglove) in OUT; '' for "
                    "none (default: %(default)s where rosbags and mcap are installed)")
    rp.add_argument("--maps", default="maps", help="folder in OUT for each floor's map in map_server "
                    "format (YAML + PGM, Nav2); '' for none")
    bag = rp.add_argument_group("ROS bags (lite_jax.rosio)")
    bag.add_argument("--depth-topic", help="sensor_msgs/Image 16UC1 (mm) / 32FC1 (m), or compressedDepth "
                     "(default /camera/depth/image_raw, else the bag's one image topic named depth)")
    bag.add_argument("--info-topic", help="sensor_msgs/CameraInfo (default: camera_info beside the depth topic)")
    bag.add_argument("--rgb-topic", default="/camera/color/image_raw", help="optional colour for --stairs yolo:...")
    bag.add_argument("--labels-topic", help="optional per-pixel class image (for --stairs ground_truth)")
    bag.add_argument("--pose-source", default="tf", choices=["tf", "odom"],
                     help="the pose from /tf (--world-frame -> --base-frame) or a nav_msgs/Odometry topic")
    bag.add_argument("--world-frame", default="map")
    bag.add_argument("--base-frame", default="base_link")
    bag.add_argument("--odom-topic", default="/odom")
    bag.add_argument("--period", type=float, help="seconds per runtime frame: one depth image per period "
                     "(default: every image)")
    rc = sub.add_parser("record", help="record a simulator episode (depth camera) to replay")
    rc.add_argument("out", help="the .npz to write")
    rc.add_argument("--explorer", default="nearest_frontier", help=", ".join(BASELINES))
    rc.add_argument("--split", default="test")
    rc.add_argument("--building", type=int, default=0, help="index of the building in the split")
    rc.add_argument("--floors", type=int, default=2)
    rc.add_argument("--frames", type=int, default=None, help="at most this many frames")
    rc.add_argument("--depth-hw", default="60x80", help="H x W of the depth images")
    rc.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    if a.cmd == "record":
        return _record(a)
    from lite_jax import rosio
    try:
        if rosio.is_bag(a.recording):
            frames, meta = rosio.read_bag(
                a.recording, depth_topic=a.depth_topic, info_topic=a.info_topic, rgb_topic=a.rgb_topic,
                labels_topic=a.labels_topic, pose_source=a.pose_source, world_frame=a.world_frame,
                base_frame=a.base_frame, odom_topic=a.odom_topic, period_s=a.period)
            print(f"{meta['source']}: {len(frames)} frames, camera {meta['camera_height']} m up, pitched down "
                  f"{meta['camera_pitch_deg']} deg" + "".join(f"\n  {n}" for n in meta["notes"]))
        else:
            frames, meta = load_recording(a.recording)
        explorer = _explorer_from_args(a, meta)
    except (RecordingError, ValueError, OSError, ImportError) as e:
        sys.exit(f"lite_jax.runtime replay: {e}")
    mcap = a.mcap or None
    if mcap and a.mcap == "decisions.mcap":      # the default: only where the [ros] extra is installed
        try:
            rosio._require("mcap"), rosio._require("rosbags")
        except ImportError as e:
            print(f"no {mcap}: {e}", file=sys.stderr)
            mcap = None
    ds = replay(frames, explorer, a.out, video=a.video or None, mcap=mcap, maps=a.maps or None,
                world_frame=meta.get("world_frame", "map"))
    print(f"{len(ds)} frames -> {a.out}/decisions.csv{f', {mcap}' if mcap else ''}"
          f"{f', {a.maps}/' if a.maps else ''}; final state {ds[-1].state if ds else '-'}; "
          f"{sum(bool(d.events) for d in ds)} frames with events")


def _record(a):
    from envs.depth import scene_model
    from lite_jax.multifloor import depth_scenes, generate_buildings, record_episode
    from lite_jax.checkpoint import atomic_write
    if a.explorer not in BASELINES:
        sys.exit(f"lite_jax.runtime record: --explorer {a.explorer!r}; valid: {', '.join(BASELINES)}")
    H, W = (int(v) for v in a.depth_hw.split("x"))
    world = WorldConfig(L=240, M=240, episode_frames=500)   # small buildings, as eval.py --multi-floor
    b = generate_buildings(a.split, a.building, 1, n_floors=a.floors)
    mj, scenes = depth_scenes(b)
    mfw = MultiFloorWorld(world, sensing="depth", model=scene_model(mj), depth_hw=(H, W), known_coverage=False)
    rec = record_episode(mfw, b[0], jax.tree.map(lambda x: x[0], scenes),
                         BASELINES[a.explorer][1](mfw.world), jax.random.key(a.seed), a.frames, a.seed)

    def write(fh):
        np.savez_compressed(fh, **rec)
    atomic_write(a.out, write)
    print(f"{len(rec['pose'])} frames of {a.split} building {a.building} ({a.explorer}) -> {a.out}; replay: "
          f"python -m lite_jax.runtime replay {a.out} OUT --explorer {a.explorer} --stairs ground_truth --M 240")


if __name__ == "__main__":
    main()
