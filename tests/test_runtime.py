"""The deployment runtime (lite_jax/runtime.py): a simulator episode replayed through it gives the
same decisions, bad frames never stop it, the replay CLI and recordings, and its import hygiene."""
import csv
import json
import os
import subprocess
import sys

import cv2
import jax
import numpy as np
import pytest

from envs.depth import scene_model
from envs.world import WorldConfig
from lite_jax import runtime
from lite_jax.bundle import load_bundle
from lite_jax.explorers import BASELINES
from lite_jax.multifloor import MultiFloorWorld, depth_scenes, generate_buildings, record_episode
from lite_jax.goal_rule import GoalRule
from lite_jax.runtime import Explorer
from lite_jax.topology import STATES

WORLD = WorldConfig(L=240, M=240, episode_frames=500)   # eval.py's MULTI_FLOOR_WORLD
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def sim():
    """A two-floor val building with its depth scene, and a robot-mode MultiFloorWorld."""
    b = generate_buildings("val", 0, 1, n_floors=2)
    mj, scenes = depth_scenes(b)
    mfw = MultiFloorWorld(WORLD, sensing="depth", model=scene_model(mj), depth_hw=(32, 40),
                          known_coverage=False)
    return mfw, b[0], jax.tree.map(lambda a: a[0], scenes)


@pytest.fixture(scope="module")
def recording(sim):
    mfw, b, scene = sim
    return record_episode(mfw, b, scene, BASELINES["nearest_frontier"][1](mfw.world), jax.random.key(1))


def replay_decisions(ex, rec, n=None):
    return [ex.step(rec["depth"][i], rec["intrinsics"], rec["pose"][i], labels=rec["labels"][i])
            for i in range(n or len(rec["pose"]))]


def assert_same(decisions, rec):
    for i, d in enumerate(decisions):
        assert (d.state, d.floor) == (STATES[rec["state"][i]], rec["floor"][i]), f"frame {i}"
        np.testing.assert_array_equal(d.goal_cell, rec["goal"][i], err_msg=f"frame {i}")
        assert not d.events, d.events


# --- replay equality ----------------------------------------------------------------------------
def test_a_recorded_episode_replays_to_the_same_decisions(sim, recording):
    rec = recording
    states = set(rec["state"].tolist())
    assert {0, 2}.issubset(states) and rec["floor"].max() == 1   # it climbed to the other floor
    ex = Explorer(WORLD, "nearest_frontier", stairs="ground_truth", origin=rec["origin"],
                  max_frames=int(rec["budget"]), camera_height=float(rec["camera_height"]),
                  camera_pitch_deg=float(rec["camera_pitch_deg"]))
    ds = replay_decisions(ex, rec)
    assert_same(ds, rec)
    assert ds[0].new_goal and sum(d.new_goal for d in ds) >= len(ds) // WORLD.frames_per_goal // 2
    gx, gy = ds[-1].goal
    r, c = ds[-1].goal_cell
    assert (gx, gy) == pytest.approx((rec["origin"][0] + c * 0.05, rec["origin"][1] + r * 0.05), abs=1e-4)


def test_a_learned_policy_replays_to_the_same_decisions(sim):
    """The shipped LITE-2D, sampling its goals (the key of decision n is fold_in(key(seed), n))."""
    mfw, b, scene = sim
    policy, _ = load_bundle(os.path.join(ROOT, "lite_jax", "bundles", "lite2d"))
    from lite_jax.rollout import policy_goals
    rec = record_episode(mfw, b, scene, policy_goals(policy, WORLD), jax.random.key(2),
                         max_frames=160, seed=7)
    ex = Explorer(WORLD, policy=policy, stairs="ground_truth", origin=rec["origin"], seed=7,
                  max_frames=int(rec["budget"]))
    assert_same(replay_decisions(ex, rec), rec)


# --- robustness ---------------------------------------------------------------------------------
class Broken:
    def detect(self, frame):
        raise RuntimeError("camera driver crashed")


def test_bad_frames_never_stop_the_runtime(recording):
    rec = recording
    ex = Explorer(WORLD, "nearest_frontier", stairs=Broken(), origin=rec["origin"])
    k, pose = rec["intrinsics"], rec["pose"]
    first = ex.step(rec["depth"][0], k, pose[0], frame_index=0)
    assert first.state == "ExploringFloor" and first.floor == 0 and first.new_goal
    assert any("stair detector failed" in e for e in first.events)
    bad_depth = np.full_like(rec["depth"][1], np.nan)
    cases = [
        (dict(depth=None), "no depth image"),
        (dict(depth=bad_depth), "no valid depth pixel"),
        (dict(depth=np.zeros((0, 0))), "no depth image"),
        (dict(pose=[np.nan, 0, 0, 0]), "not a finite"),
        (dict(pose=[1, 2]), "not a finite"),
        (dict(intrinsics=[0, 1, 2, 3]), "intrinsics"),
        (dict(intrinsics="bogus"), "intrinsics"),
        (dict(pose=pose[1] + np.array([3.0, 0, 0, 0], np.float32)), "pose jumped"),
        (dict(frame_index=20), "frames missing"),
    ]
    for i, (change, says) in enumerate(cases, start=1):
        args = dict(depth=rec["depth"][i], intrinsics=k, pose=pose[i], frame_index=i)
        args.update(change)
        d = ex.step(args["depth"], args["intrinsics"], args["pose"], frame_index=args["frame_index"])
        assert any(says in e for e in d.events), (change, d.events)
        assert d.state in STATES and np.all(np.isfinite(d.goal))
    assert d.frame == 20                               # the missing frames counted as time
    assert ex._frame._cache_size() == 1                # and none recompiled the frame program
    later = ex.step(rec["depth"][21], k, pose[21], frame_index=21)
    assert later.floor == 0 and np.all(np.isfinite(later.goal))
    assert (later.belief > 0).sum() >= (first.belief > 0).sum()


def test_an_internal_error_keeps_the_last_decision(recording, monkeypatch):
    rec = recording
    ex = Explorer(WORLD, "nearest_frontier", stairs="ground_truth", origin=rec["origin"])
    d0 = ex.step(rec["depth"][0], rec["intrinsics"], rec["pose"][0], labels=rec["labels"][0])
    monkeypatch.setattr(ex, "_frame", lambda *a, **k: 1 / 0)
    d1 = ex.step(rec["depth"][1], rec["intrinsics"], rec["pose"][1], labels=rec["labels"][1])
    assert any("ZeroDivisionError" in e for e in d1.events) and not d1.new_goal
    np.testing.assert_array_equal(d1.goal, d0.goal)


def test_unknown_names_are_clear_errors():
    with pytest.raises(ValueError, match="nearest_frontier"):
        Explorer(WORLD, "nearest")
    with pytest.raises(ValueError, match="geometric"):
        Explorer(WORLD, stairs="magic")
    with pytest.raises(ValueError, match="Explorer: rule 0.0: expected a lite_jax.goal_rule.GoalRule"):
        Explorer(WORLD, rule=0.0)


def test_from_bundle_reads_goals_by_the_bundles_building_rule(tmp_path):
    """A bundle's inference.building rule (bundle.json) is the runtime's default; ``rule`` replaces it."""
    import dataclasses
    from lite_jax.bundle import BUNDLE_JSON, save_bundle
    from lite_jax.policies import make_policy
    from lite_jax.goal_rule import AS_TRAINED
    world = WorldConfig(L=48, M=96)
    meta = {"policy": "lite2d", "iteration": 1, "frames": 1,
            "config": {"world": dataclasses.asdict(world), "ppo": {}, "train": {}}}
    save_bundle(make_policy("lite2d", jax.random.PRNGKey(0), 48), "lite2d", meta, str(tmp_path))
    spec = json.loads((tmp_path / BUNDLE_JSON).read_text())
    spec["inference"] = {"floor": {"goal_std_scale": 0, "snap": True}, "building": {"goal_std_scale": 0}}
    (tmp_path / BUNDLE_JSON).write_text(json.dumps(spec))
    assert Explorer.from_bundle(str(tmp_path), stairs="none").rule == GoalRule(goal_std_scale=0.0)
    assert Explorer.from_bundle(str(tmp_path), stairs="none", rule=AS_TRAINED).rule == AS_TRAINED


# --- recordings and the CLI ---------------------------------------------------------------------
def test_replay_cli_writes_the_recorded_decisions(tmp_path, recording):
    rec = {k: v for k, v in recording.items()}
    n = 120
    for k in ("depth", "labels", "pose", "goal", "state", "floor"):
        rec[k] = rec[k][:n]
    path = tmp_path / "rec.npz"
    np.savez(path, **rec)
    out = tmp_path / "out"
    runtime.main(["replay", str(path), str(out), "--explorer", "nearest_frontier",
                  "--stairs", "ground_truth", "--M", "240", "--video", "maps.gif"])
    rows = list(csv.DictReader(open(out / "decisions.csv")))
    assert len(rows) == n
    for i, r in enumerate(rows):
        assert r["state"] == STATES[rec["state"][i]] and int(r["floor"]) == rec["floor"][i]
        assert float(r["goal_row"]) == pytest.approx(rec["goal"][i][0], abs=1e-3)
    summary = json.load(open(out / "summary.json"))       # under the recording's budgets
    assert (summary["frames"], summary["budget"], summary["floor_budget"]) == (n, rec["budget"], WORLD.episode_frames)
    assert (out / "maps.gif").stat().st_size > 1000


def test_a_folder_recording_with_16_bit_depth_pngs(tmp_path, recording):
    rec, n = recording, 30
    d = tmp_path / "seq"
    (d / "depth").mkdir(parents=True)
    fx, fy, cx, cy = (float(v) for v in rec["intrinsics"])
    (d / "intrinsics.json").write_text(json.dumps({"fx": fx, "fy": fy, "cx": cx, "cy": cy,
                                                    "depth_scale": 0.001, "origin": rec["origin"].tolist()}))
    with open(d / "poses.csv", "w") as f:
        f.write("frame,x,y,z,yaw\n")
        for i in range(n):
            f.write(",".join([str(i)] + [repr(float(v)) for v in rec["pose"][i]]) + "\n")
    for i in range(n):
        if i == 7:
            continue                                   # a dropped frame: no depth file
        mm = np.where(np.isfinite(rec["depth"][i]), np.round(rec["depth"][i] * 1000), 0)
        cv2.imwrite(str(d / "depth" / f"{i:06d}.png"), mm.astype(np.uint16))
    frames, meta = runtime.load_recording(str(d))
    assert len(frames) == n and frames[3]["depth"].dtype == np.uint16 and frames[7]["depth"] is None
    ex = Explorer(WORLD, "nearest_frontier", stairs="none", origin=meta["origin"],
                  depth_scale=meta["depth_scale"])
    ds = runtime.replay(frames, ex, str(tmp_path / "out"))
    assert len(ds) == n and any("no depth image" in e for e in ds[7].events)
    assert not ds[8].events and (ds[-1].belief > 0).sum() > (ds[0].belief > 0).sum()
    spec = json.loads((d / "intrinsics.json").read_text())
    (d / "intrinsics.json").write_text(json.dumps(dict(spec, floor_budget=12.5)))
    with pytest.raises(SystemExit, match="floor_budget is 12.5; expected a positive whole number"):
        runtime.main(["replay", str(d), str(tmp_path / "out2"), "--stairs", "none"])
    os.remove(d / "poses.csv")
    with pytest.raises(runtime.RecordingError, match="poses.csv"):
        runtime.load_recording(str(d))
    np.savez(tmp_path / "bad.npz", depth=np.zeros((2, 4, 4)))
    with pytest.raises(runtime.RecordingError, match="pose, intrinsics"):
        runtime.load_recording(str(tmp_path / "bad.npz"))


def test_the_runtime_imports_no_training_code():
    code = ("import sys, lite_jax.runtime; bad = [m for m in ('lite_jax.ppo', 'lite_jax.optim', "
            "'lite_jax.config', 'train', 'eval') if m in sys.modules]; assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT)


def test_from_bundle_with_the_geometric_stair_detector(recording):
    """The shipped bundle's world (M=480) and the detector that needs no model, on real frames;
    the policy's goals through the goal-biased snap with the global fallback (eval.py's flags)."""
    rec = recording
    ex = Explorer.from_bundle(os.path.join(ROOT, "lite_jax", "bundles", "lite2d"), stairs="geometric",
                              rule=GoalRule(goal_std_scale=0.0, snap_bias=0.3, global_fallback=True))
    assert ex.mfw.config.M == 480 and ex.explorer_name == "policy"
    ds = [ex.step(rec["depth"][i], rec["intrinsics"], rec["pose"][i]) for i in range(30)]
    assert not any(d.events for d in ds)
    assert [i for i, d in enumerate(ds) if d.new_goal][:2] == [0, 25]
    centre = rec["pose"][0][:2]                        # the map is centred on the first pose
    assert np.all(np.abs(ds[-1].goal - centre) < 240 * 0.05)   # inside the local map of L=240
