"""Property-based fuzzing (hypothesis) of every reader of user files: ROS maps (YAML, PGM, PNG),
DungeonMaps PNGs, bundles (bundle.json, safetensors), checkpoints (.npz), recordings (.npz and
folders) and configs (YAML files, overrides). Inputs: random bytes, truncations and mutations of
valid files. Each input either loads or raises the project's error type (a ValueError: FloorError,
BundleError, RecordingError, ...) within a time limit (``deadline``) and without growing the
process's peak memory by more than MEMORY_MB. Derandomized: the same cases every run.
"""
import os
import resource
import shutil
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.bad_input_files import (
    ROS_YAML,
    free_room,
    pgm_bytes,
    png_bytes,
    recording,
    tiny_bundle,
    write_folder_recording,
    write_npz,
)

MEMORY_MB = 400
FUZZ = settings(max_examples=60, deadline=3000, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture,
                                       HealthCheck.data_too_large])
INTERESTING = [b"\xff\xff\xff\xff", b"\x00\x00\x00\x00", b"nan", b"-1", b"1e308", b"*a", b"&a ", b"[", b"{",
               b"99999999999", b"\n", b"0", b".inf", b"\x7f\xff\xff\xff"]


@st.composite
def mutated(draw, valid):
    """Random bytes, a truncation, byte flips, an insertion or an interesting value spliced in."""
    kind = draw(st.sampled_from(["random", "truncate", "flip", "insert", "splice"]))
    if kind == "random":
        return draw(st.binary(max_size=2048))
    data = bytearray(valid)
    i = draw(st.integers(0, max(len(data) - 1, 0)))
    if kind == "truncate":
        return bytes(data[:i])
    if kind == "flip":
        for j in draw(st.lists(st.integers(0, len(data) - 1), min_size=1, max_size=8)):
            data[j] = draw(st.integers(0, 255))
        return bytes(data)
    chunk = draw(st.sampled_from(INTERESTING)) if kind == "splice" else draw(st.binary(min_size=1, max_size=64))
    return bytes(data[:i] + chunk + data[i + (len(chunk) if kind == "splice" else 0):])


CASES = {}   # {reader: cases run}


class Budget:
    """Counts the cases and checks the peak memory (ru_maxrss) after each one."""

    def __init__(self, name):
        self.name, self.start = name, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        CASES[name] = 0

    def run(self, load):
        CASES[self.name] += 1
        try:
            load()
        except ValueError:    # the project's errors (FloorError, BundleError, RecordingError) are ValueErrors
            pass
        grown = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - self.start) / 1024
        assert grown < MEMORY_MB, f"{self.name}: peak memory grew {grown:.0f} MB"


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    return tmp_path_factory.mktemp("fuzz")


def _write(path, data):
    with open(path, "wb") as f:
        f.write(data)
    return str(path)


# --- maps --------------------------------------------------------------------------------------
def test_fuzz_ros_map_yaml(workdir):
    from envs.maps import load_ros_map
    d, budget = workdir / "yaml", Budget("ROS map YAML")
    d.mkdir()
    _write(d / "map.pgm", pgm_bytes(free_room()))

    @FUZZ
    @given(mutated(ROS_YAML.encode()))
    def case(data):
        budget.run(lambda: load_ros_map(_write(d / "map.yaml", data), M=96))
    case()


@pytest.mark.parametrize("ext", ["pgm", "png"])
def test_fuzz_map_images(workdir, ext):
    from envs.maps import load_dungeon_png, load_ros_map
    d, budget = workdir / ext, Budget(f"map image .{ext}")
    d.mkdir()
    _write(d / "map.yaml", ROS_YAML.replace("map.pgm", f"map.{ext}").encode())
    valid = pgm_bytes(free_room()) if ext == "pgm" else png_bytes(free_room())

    @FUZZ
    @given(mutated(valid))
    def case(data):
        _write(d / f"map.{ext}", data)
        budget.run(lambda: load_ros_map(str(d / "map.yaml"), M=96))
        if ext == "png":
            budget.run(lambda: load_dungeon_png(str(d / "map.png"), M=96, start=None))
    case()


# --- bundles and checkpoints ---------------------------------------------------------------------
@pytest.fixture(scope="module")
def bundle(workdir):
    return tiny_bundle(workdir / "bundle")


@pytest.mark.parametrize("file", ["bundle.json", "weights.safetensors"])
def test_fuzz_bundles(workdir, bundle, file):
    from lite_jax.bundle import load_bundle, read_safetensors
    d, budget = workdir / f"b-{file}", Budget(f"bundle {file}")
    shutil.copytree(bundle[0], d)
    valid = Path(os.path.join(bundle[0], file)).read_bytes()

    @FUZZ
    @given(mutated(valid))
    def case(data):
        _write(d / file, data)
        budget.run(lambda: load_bundle(str(d)))
        if file == "weights.safetensors":   # past the checksum: the parser itself
            budget.run(lambda: read_safetensors(str(d / file)))
    case()


def test_fuzz_checkpoints(workdir, bundle):
    from lite_jax import checkpoint
    from lite_jax.bundle import load_any
    d, budget = workdir / "ckpt", Budget("checkpoint .npz")
    d.mkdir()
    checkpoint.save(str(d / "policy.npz"), bundle[1], bundle[2])
    valid = Path(d / "policy.npz").read_bytes()
    meta = Path(d / "policy.npz.json").read_bytes()
    load_any(str(d / "policy.npz"))   # (its policy's init compiled once, outside the deadline)

    @FUZZ
    @given(mutated(valid), st.booleans())
    def case(data, meta_too):
        _write(d / "policy.npz", valid if meta_too else data)
        _write(d / "policy.npz.json", data if meta_too else meta)
        budget.run(lambda: load_any(str(d / "policy.npz")))
    case()


# --- recordings ----------------------------------------------------------------------------------
def test_fuzz_recording_npz(workdir):
    from lite_jax.runtime import load_recording
    budget = Budget("recording .npz")
    valid = Path(write_npz(workdir / "valid.npz", recording())).read_bytes()

    @FUZZ
    @given(mutated(valid))
    def case(data):
        budget.run(lambda: load_recording(_write(workdir / "rec.npz", data)))
    case()


@pytest.mark.parametrize("file", ["intrinsics.json", "poses.csv", "depth/000001.png"])
def test_fuzz_recording_folder(workdir, file):
    from lite_jax.runtime import load_recording
    d, budget = workdir / f"f-{file.replace('/', '-')}", Budget(f"recording folder {file}")
    write_folder_recording(d)
    valid = Path(d / file).read_bytes()

    @FUZZ
    @given(mutated(valid))
    def case(data):
        _write(d / file, data)
        budget.run(lambda: load_recording(str(d)))
    case()


def test_fuzz_recording_arrays(workdir):
    """Valid .npz files of wrong arrays: shapes, dtypes, NaN / inf / 0 values."""
    from lite_jax.runtime import load_recording
    budget = Budget("recording arrays")
    values = st.sampled_from([0.0, -1.0, np.nan, np.inf, 1e30, 2.0])

    @FUZZ
    @given(st.integers(0, 3), st.sampled_from(["depth", "pose", "intrinsics", "frame_index", "labels"]),
           st.sampled_from(["shape", "value", "dtype", "drop"]), values)
    def case(n, name, how, value):
        r = recording(max(n, 1))
        if n == 0:
            r = {k: v[:0] if k != "intrinsics" else v for k, v in r.items()}
        a = np.asarray(r.get(name, np.zeros(max(n, 1), np.int64)))
        if how == "shape":
            a = a.reshape(-1)[: max(a.size - 1, 0)]
        elif how == "value" and a.size and a.dtype.kind == "f":
            a = a.copy()
            a.flat[0] = value
        elif how == "dtype":
            a = a.astype(np.complex64) if n % 2 else a.astype("U3")
        r[name] = a
        if how == "drop":
            r.pop(name)
        budget.run(lambda: load_recording(write_npz(workdir / "arr.npz", r)))
    case()


# --- configs -------------------------------------------------------------------------------------
def test_fuzz_config_files(workdir):
    from lite_jax.config import load_config
    budget = Budget("config YAML")
    valid = (Path(__file__).parent.parent / "configs" / "default.yaml").read_bytes()

    @FUZZ
    @given(mutated(valid))
    def case(data):
        budget.run(lambda: load_config(_write(workdir / "c.yaml", data)))
    case()


def test_fuzz_config_overrides():
    import dataclasses

    from lite_jax.config import SECTIONS, load_config
    budget = Budget("config overrides")
    keys = [f"{s}.{f.name}" for s, cls in SECTIONS.items() for f in dataclasses.fields(cls)]
    values = st.one_of(st.sampled_from(["0", "-1", "3.7", "1e9", "nan", ".inf", "true", "[1, 2]", "{a: 1}", "",
                                        "*a", "'x'", "1e-300", "-0.0", "2", "99999999999999999999"]),
                       st.text(max_size=40))

    @FUZZ
    @given(st.lists(st.tuples(st.sampled_from(keys), values), min_size=1, max_size=3))
    def case(pairs):
        budget.run(lambda: load_config(None, [f"{k}={v}" for k, v in pairs]))
    case()


def test_fuzz_ran_every_reader():
    """The count of each reader's cases (pytest -s prints them; the issue's closing note quotes them)."""
    if len(CASES) < 10:
        pytest.skip("run with the whole file")
    print("fuzz cases:", CASES, "total", sum(CASES.values()))
    assert all(n >= 60 for n in CASES.values()), CASES
