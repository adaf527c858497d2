"""Issue 60: bad input never hangs, never eats memory, never passes silently. One test per row of
the issue's table (maps, configs, bundles, recordings, eval outputs); nothing here compiles a
world or a policy program."""
import json
import math
import re
import time
from pathlib import Path

import numpy as np
import pytest

from envs.floor import FloorError
from envs.maps import MAX_CELLS, MAX_PIXELS, load_ros_map, read_raster
from lite_jax.config import load_config
from tests.bad_input_files import (
    ROS_YAML,
    K,
    billion_laughs,
    free_room,
    png_bytes,
    png_claiming,
    recording,
    rewrite_weights,
    tiny_bundle,
    write_folder_recording,
    write_npz,
    write_ros_map,
)


# --- maps --------------------------------------------------------------------------------------
def test_a_billion_laughs_yaml_is_refused_at_once(tmp_path):
    path = write_ros_map(tmp_path, billion_laughs())
    t0 = time.perf_counter()
    with pytest.raises(FloorError, match=r"map.yaml: invalid YAML: aliases \(\*name\) are not allowed"):
        load_ros_map(path)
    assert time.perf_counter() - t0 < 1.0


@pytest.mark.parametrize("side", [20000, 60000])
def test_an_image_header_claiming_a_huge_size_is_refused_before_decoding(tmp_path, side):
    import resource
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    path = write_ros_map(tmp_path, ROS_YAML.replace("map.pgm", "map.png"), png_claiming(side, side), "map.png")
    with pytest.raises(FloorError, match=f"PNG header says {side} x {side} pixels, more than this loader's "
                                         f"limit of {MAX_PIXELS:,} pixels"):
        load_ros_map(path)
    assert (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) < 200_000   # KiB: nothing allocated
    pgm = tmp_path / "big.pgm"                              # the same for a PGM header
    pgm.write_bytes(f"P5\n{side} {side}\n255\n".encode() + b"\0" * 1000)
    with pytest.raises(FloorError, match="PGM header says"):
        load_ros_map(write_ros_map(tmp_path / "p", ROS_YAML.replace("map.pgm", str(pgm))))


def test_a_decoder_error_is_named_not_raised(tmp_path, monkeypatch):
    import cv2

    def broken(*a, **k):
        raise cv2.error("OpenCV(5): error: (-215:Assertion failed) pixels <= CV_IO_MAX_IMAGE_PIXELS")
    p = tmp_path / "m.png"
    p.write_bytes(png_bytes(free_room()))
    monkeypatch.setattr(cv2, "imread", broken)
    with pytest.raises(FloorError, match="m.png: OpenCV could not decode the image"):
        read_raster(p)


@pytest.mark.parametrize("resolution", ["1000", "1e300"])
def test_a_huge_resolution_is_refused_without_allocating(tmp_path, resolution):
    path = write_ros_map(tmp_path, ROS_YAML.replace("resolution: 0.05", f"resolution: {resolution}"))
    t0 = time.perf_counter()
    with pytest.raises(FloorError, match=rf"map.yaml: (40 x 48 pixels at .* more than {MAX_CELLS} cells|"
                                         r"field 'resolution' is)"):
        load_ros_map(path, M=480)
    assert time.perf_counter() - t0 < 1.0


def test_yaml_floats_are_read_as_ros_reads_them(tmp_path):
    """yaml-cpp (ROS 2) reads 5e-2 as 0.05, YAML 1.1 as a string."""
    from envs import safe_yaml
    assert safe_yaml.load("a: 5e-2\nb: 1e3\nc: 5\nd: .inf\ne: 1.0e-3\nf: '5e-2'") == \
        {"a": 0.05, "b": 1000.0, "c": 5, "d": math.inf, "e": 0.001, "f": "5e-2"}
    floor = load_ros_map(write_ros_map(tmp_path, ROS_YAML.replace("resolution: 0.05", "resolution: 5e-2")), M=96)
    assert floor.cells.shape == (96, 96)
    assert load_config(None, ["ppo.gamma=5e-1"])["ppo"].gamma == 0.5


def test_values_in_messages_are_cut_short():
    from envs.safe_yaml import short
    deep = ["lol"] * 9
    for _ in range(12):                 # 9^13 leaves, shared: repr would never end
        deep = [deep] * 9
    t0 = time.perf_counter()
    text = short(deep)
    assert len(text) <= 80 and text.endswith("...") and time.perf_counter() - t0 < 0.1
    assert short("x" * 10_000).endswith("...") and short(10 ** 5000) == "<a huge integer>"
    assert short([1, 2.5, "a"]) == "[1, 2.5, 'a']"


# --- configs -----------------------------------------------------------------------------------
@pytest.mark.parametrize("override, says", [
    ("ppo.num_envs=0", r"PPOConfig.num_envs: must be a positive integer \(got 0\)"),
    ("ppo.num_envs=-4", r"PPOConfig.num_envs: must be a positive integer \(got -4\)"),
    ("ppo.num_envs=3.7", r"config key ppo.num_envs: expected an integer, got 3.7"),
    ("ppo.minibatches=0", r"PPOConfig.minibatches: must be a positive divisor of num_steps=8 \(got 0\)"),
    ("ppo.minibatches=3", r"PPOConfig.minibatches: must be a positive divisor of num_steps=8 \(got 3\)"),
    ("train.checkpoint_every=0", r"TrainConfig.checkpoint_every: must be a positive integer"),
    ("world.L=-120", r"WorldConfig.L: must be a positive integer \(cells\) \(got -120\)"),
    ("world.L=100", r"WorldConfig.L: L=100 does not fit M=480"),
    ("train.iterations=-1", r"TrainConfig.iterations: must be a positive integer \(got -1\)"),
    ("train.floors=0", r"TrainConfig.floors: must be a positive integer \(got 0\)"),
    ("ppo.gamma=2", r"PPOConfig.gamma: must be in \(0, 1\] \(got 2.0\)"),
    ("ppo.gae_lambda=-0.1", r"PPOConfig.gae_lambda: must be in \[0, 1\]"),
    ("world.episode_frames=0", r"WorldConfig.episode_frames: must be a positive multiple of frames_per_goal=25"),
    ("world.plan_stride=0", r"WorldConfig.plan_stride: must be a positive divisor of L=240"),
    ("world.cell_size=.nan", r"config key world.cell_size: expected a finite number"),
    ("ppo.snap=2", r"config key ppo.snap: expected true or false, got 2"),
    ("train.policy=[1, 2]", r"config key train.policy: expected a string, got \[1, 2\]"),
    ("train.policy=lite3d", r"TrainConfig.policy: must be one of lite2d, "),
    ("train.preset=nowhere", r"TrainConfig.preset: must be one of hm3d, mp3d, small"),
    ("train.seed=1.5", r"config key train.seed: expected an integer"),
])
def test_every_config_value_is_checked_before_anything_runs(override, says):
    with pytest.raises(ValueError, match=says):
        load_config(None, [override])


def test_config_types_are_not_converted_silently():
    cfg = load_config(None, ["ppo.num_envs=4.0", "ppo.snap=true", "train.lr=1e-3", "world.L=60"])
    assert cfg["ppo"].num_envs == 4 and type(cfg["ppo"].num_envs) is int and cfg["ppo"].snap is True
    assert cfg["train"].lr == 1e-3 and cfg["world"].L == 60


def test_a_config_file_with_aliases_or_huge_values_is_refused_quickly(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("x: &a [1, 2]\ntrain:\n  policy: *a\n")
    with pytest.raises(ValueError, match="c.yaml: invalid YAML: aliases"):
        load_config(str(p))
    p.write_text("train:\n  policy: " + "[" * 5000 + "]" * 5000 + "\n")
    with pytest.raises(ValueError):
        load_config(str(p))


def test_train_py_refuses_a_bad_config_before_making_a_run_folder(tmp_path):
    import train
    run = tmp_path / "run"
    with pytest.raises(SystemExit, match="PPOConfig.num_envs: must be a positive integer"):
        train.main(["--run-dir", str(run), "ppo.num_envs=-4"])
    assert not run.exists()


# --- bundles and checkpoints ---------------------------------------------------------------------
@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    return tiny_bundle(tmp_path_factory.mktemp("bundle") / "b")


def test_a_bundle_with_nan_weights_and_a_matching_checksum_is_refused(bundle, tmp_path):
    import shutil

    from lite_jax.bundle import BundleError, load_bundle
    d = str(tmp_path / "nan")
    shutil.copytree(bundle[0], d)
    load_bundle(d)

    def poison(arrays):
        name = sorted(arrays)[3]
        arrays[name] = arrays[name].copy()
        arrays[name].flat[0] = np.nan
        poison.name = name
    rewrite_weights(d, poison)
    with pytest.raises(BundleError, match=rf"weights.safetensors: tensor {re.escape(poison.name)}: non-finite"):
        load_bundle(d)


def test_a_checkpoint_with_an_inf_is_refused_naming_the_tensor(bundle, tmp_path):
    import jax

    from lite_jax import checkpoint
    policy = bundle[1]
    bad = jax.tree.map(lambda x: x, policy)
    leaves, tree = jax.tree_util.tree_flatten(bad)
    leaves[1] = np.asarray(leaves[1]).copy()
    leaves[1].flat[-1] = np.inf
    bad = jax.tree_util.tree_unflatten(tree, leaves)
    path = str(tmp_path / "policy.npz")
    checkpoint.save(path, bad, bundle[2])
    name = checkpoint.first_nonfinite(bad)
    assert name == jax.tree_util.keystr(jax.tree_util.tree_flatten_with_path(policy)[0][1][0])
    with pytest.raises(ValueError, match=rf"policy.npz: tensor {re.escape(name)}: non-finite values"):
        checkpoint.load(path, policy)
    checkpoint.save(path, policy, bundle[2])
    checkpoint.load(path, policy)


def test_first_nonfinite_names_a_diverged_metric_or_parameter():
    from lite_jax.checkpoint import first_nonfinite
    assert first_nonfinite({"policy_loss": 0.3, "value_loss": 1.0}) is None
    assert first_nonfinite({"policy_loss": 0.3, "value_loss": float("nan")}) == "['value_loss']"
    assert first_nonfinite({"w": np.ones(3), "b": np.array([1.0, np.inf]), "i": np.arange(3)}) == "['b']"


# --- recordings and the runtime ------------------------------------------------------------------
@pytest.mark.parametrize("change, says", [
    (lambda r: r.update(intrinsics=np.zeros(4)), "no usable intrinsics in any frame"),
    (lambda r: r.update(intrinsics=np.tile([0.0, 12, 7.5, 5.5], (4, 1))), "no usable intrinsics in any frame"),
    (lambda r: r.update(depth=r["depth"][:0], pose=r["pose"][:0]), r"no frames \(depth \(0, 12, 16\)\)"),
    (lambda r: r["pose"].fill(np.nan), "no usable pose"),
    (lambda r: r.update(intrinsics=np.ones((2, 2))), r"intrinsics \[2, 2\]; expected \[4\] or \[3, 3\]"),
    (lambda r: r.update(frame_index=np.arange(3)), "frame_index: int64"),
])
def test_an_unusable_recording_is_refused_at_once(tmp_path, change, says):
    from lite_jax.runtime import RecordingError, load_recording
    r = recording()
    change(r)
    with pytest.raises(RecordingError, match=says):
        load_recording(write_npz(tmp_path / "r.npz", r))


def test_an_unusable_recording_folder_is_refused_at_once(tmp_path):
    from lite_jax.runtime import RecordingError, load_recording
    d = write_folder_recording(tmp_path / "f")
    assert len(load_recording(d)[0]) == 3
    (tmp_path / "f" / "poses.csv").write_text("frame,x,y,z,yaw\n")
    with pytest.raises(RecordingError, match="poses.csv: no frames"):
        load_recording(d)
    (tmp_path / "f" / "poses.csv").write_text("frame,x,y,z,yaw\n0,nan,0,0,0\n")
    with pytest.raises(RecordingError, match="poses.csv: no usable pose"):
        load_recording(d)
    (tmp_path / "f" / "poses.csv").write_text("frame,x,y,z,yaw\n0,0,0,0,0\n")
    (tmp_path / "f" / "depth" / "000000.png").write_bytes(png_claiming(60000, 60000, 100))
    with pytest.raises(RecordingError, match="000000.png: not a readable image .*more than"):
        load_recording(d)


@pytest.fixture(scope="module")
def explorer():
    from envs.world import WorldConfig
    from lite_jax.runtime import Explorer
    return Explorer(WorldConfig(L=48, M=96, episode_frames=100), "nearest_frontier", stairs="none")


def _inputs(explorer, depth, k):
    events = []
    d, _, kk = explorer._frame_inputs(depth, k, None, None, np.zeros(4, np.float32), events)
    return d, kk, events


def test_implausible_frames_are_reported_once_and_counted(explorer):
    """Depth in mm read as metres, infinite depth, a transposed K, intrinsics too wide: an event
    the first time, counted every time (no frame program is run: only the frame's inputs)."""
    explorer.reset()
    depth = np.full((12, 16), 2.0, np.float32)
    mm = (depth * 1000).astype(np.uint16)
    assert _inputs(explorer, depth, K)[2] == []
    for i in range(2):
        _, _, events = _inputs(explorer, mm, K)
        assert (len(events) == 1 and "millimetres read as metres" in events[0]) if i == 0 else events == []
    far = depth.copy()
    far[:, 8:] = np.inf        # no return within range (the simulator's far space): plausible
    assert _inputs(explorer, far, K)[2] == []
    inf = depth.copy()
    inf[2, 3] = inf[5, 9] = inf[8, 12] = np.inf   # lone +inf pixels in a wall 2 m away
    d, _, events = _inputs(explorer, inf, K)
    assert "depth has 3 infinite pixels amid near readings" in events[0] and np.isnan(d[2, 3])
    assert np.isfinite(d[1]).all()
    Kt = np.array([[12, 0, 7.5], [0, 12, 5.5], [0, 0, 1.0]]).T
    _, kk, events = _inputs(explorer, depth, Kt)
    assert "K is not upper triangular: read as its transpose" in events[0] and np.allclose(kk, K)
    d, kk, events = _inputs(explorer, depth, [1e-3, 1e-3, 7.5, 5.5])
    assert "mapped nothing" in events[0] and np.isnan(d).all() and np.allclose(kk, K)   # the last good K
    assert explorer.implausible == {"depth_in_mm": 2, "infinite_depth": 1, "k_not_upper_triangular": 1,
                                    "intrinsics_too_wide": 1}
    explorer.reset()
    assert explorer.implausible == {}


def test_the_replay_summary_counts_implausible_frames(explorer, tmp_path, monkeypatch):
    from lite_jax.runtime import replay
    explorer.reset()

    def step(depth, intrinsics, pose, rgb=None, labels=None, frame_index=None):   # the inputs, no program
        events = []
        explorer._frame_inputs(depth, intrinsics, labels, rgb, np.asarray(pose, np.float32), events)
        return explorer._decision(events)
    monkeypatch.setattr(explorer, "step", step)
    r = recording(3)
    frames = [{"depth": (r["depth"][i] * 1000).astype(np.uint16), "pose": r["pose"][i], "intrinsics": K}
              for i in range(3)]
    replay(frames, explorer, str(tmp_path / "out"))
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["implausible"] == {"depth_in_mm": 3} and summary["frames_with_events"] == 1


# --- eval outputs --------------------------------------------------------------------------------
def test_figure3s_legend_is_inside_the_figure():
    from lite_jax.report import figure3, legend_layout
    labels = ["Random", "Nearest Frontier", "Utility Frontier", "RH-NBV", "LITE-2D (lite2d)",
              "LITE-2D (lite2d_imitation) + goal-biased NF snap (A=0.3) + global fallback", "ANS Global"]
    for width in (1040, 400):
        boxes, _ = legend_layout(labels, width)
        assert all(16 <= x0 < x1 <= width - 16 for x0, _, x1, _ in boxes), (width, boxes)
        assert len({(x0, y0) for x0, y0, _, _ in boxes}) == len(labels)            # no two overlap
    curve = {"frames": [0, 10, 20], "CR": [0, 0.5, 0.7], "CA": [0, 5, 7]}
    img = figure3({"hm3d": {m: curve for m in labels}})
    boxes, _ = legend_layout(labels, img.shape[1])
    assert img.shape[0] >= 340 + max(b[3] for b in boxes)


def test_table2_needs_ablations_of_one_policy():
    import eval as ev
    from envs.world import WorldConfig
    w = WorldConfig()
    ck = lambda name, fw=10.0: ev.Checkpoint(name, None, WorldConfig(frontier_weight=fw), "hm3d", {}, name)
    assert not ck("lite2d").ablation and ck("lite2d_no_attention").ablation and ck("lite2d", 0.0).ablation
    assert not ck("ans_global").ablation and w.frontier_weight > 0
    with pytest.raises(SystemExit, match="--table2 needs LITE-2D checkpoints"):
        ev.main(["--table2", "--methods", "random"])


def test_readme_states_what_eval_runs_by_default():
    import eval as ev
    readme = (Path(__file__).parent.parent / "README.md").read_text()
    assert "8 hm3d test floors (the bundles' preset)" in readme and "8 small test floors" not in readme
    presets = {json.loads((ev.SHIPPED / n / "bundle.json").read_text())["training"]["preset"]
               for n in ("lite2d", "lite2d_imitation", "ans_global")}
    assert presets == {"hm3d"}


def test_eval_flags_refuse_silent_truncation():
    import eval as ev
    with pytest.raises(SystemExit, match=r"--set episode_frames: expected an integer, got 3.7"):
        ev.world_overrides(["episode_frames=3.7"])
    with pytest.raises(SystemExit, match=r"--set: WorldConfig.episode_frames: must be a positive multiple"):
        ev.world_overrides(["episode_frames=7"])
    with pytest.raises(SystemExit):
        ev.main(["--floors", "0"])
    assert ev.world_overrides(["depth_noise_m=5e-2"]) == {"depth_noise_m": 0.05}
