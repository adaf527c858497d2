"""Every shipped bundle carries its policy.onnx (listed with its sha256 in bundle.json, shipped as
package data): the graph only, its weights ONNX external data in the bundle's weights.safetensors;
and the file, loaded by its path as a user loads it, gives the trained weights' outputs on
observations of the world (procedural hm3d floors at the bundles' L = 240, M = 480, as reset), not
random maps."""
import dataclasses
import json
import os
import tomllib

import jax
import numpy as np
import pytest

from envs.procedural import generate_split
from envs.world import EnvParams, World, WorldConfig, trained_world
from lite_jax.bundle import BUNDLE_JSON, ONNX, WEIGHTS, load_bundle, read_safetensors
from lite_jax.export import TOLERANCE, onnx_max_abs_diff

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BUNDLES = os.path.join(ROOT, "lite_jax", "bundles")
NAMES = sorted(n for n in os.listdir(BUNDLES) if os.path.isfile(os.path.join(BUNDLES, n, BUNDLE_JSON)))
N_FLOORS = 3


def _spec(name):
    with open(os.path.join(BUNDLES, name, BUNDLE_JSON)) as f:
        return json.load(f)


@pytest.fixture(scope="module")
def world_observations():
    """(maps uint8 [B, 8, L, L], orientation int32 [B]) of the world's reset on B = N_FLOORS hm3d
    test floors, the world the bundles were trained in; one batch for all of them, as they all
    observe the same way (the test asserts it)."""
    spec = _spec(NAMES[0])
    assert all(_spec(n)["observation"] == spec["observation"] for n in NAMES)
    fields = {f.name for f in dataclasses.fields(WorldConfig)}
    cfg = WorldConfig(**{k: v for k, v in trained_world(spec["world"]).items() if k in fields})
    world = World(cfg)
    params = EnvParams.from_floors(generate_split("hm3d", "test", 0, N_FLOORS, M=cfg.M))
    obs, _ = jax.jit(jax.vmap(world.reset, (0, None)))(jax.random.split(jax.random.key(5), N_FLOORS), params)
    return np.asarray(obs.maps), np.asarray(obs.orientation).astype(np.int32)


def test_every_bundle_ships_its_onnx():
    with open(os.path.join(ROOT, "pyproject.toml"), "rb") as f:
        data = tomllib.load(f)["tool"]["setuptools"]["package-data"]["lite_jax"]
    assert "bundles/*/*.onnx" in data
    assert len(NAMES) == 6
    for name in NAMES:
        _, spec = load_bundle(os.path.join(BUNDLES, name))      # checks every listed file's sha256
        assert spec["onnx"]["file"] == ONNX and len(spec["onnx"]["sha256"]) == 64, name
        assert WEIGHTS in spec["onnx"]["weights"], name


def test_policy_onnx_reads_its_weights_from_the_safetensors_beside_it():
    onnx = pytest.importorskip("onnx")
    for name in NAMES:
        d = os.path.join(BUNDLES, name)
        assert os.path.getsize(os.path.join(d, ONNX)) < 100_000, name      # the graph, not the weights
        arrays, _ = read_safetensors(os.path.join(d, WEIGHTS))
        with open(os.path.join(d, WEIGHTS), "rb") as f:
            raw = f.read()
        model = onnx.load(os.path.join(d, ONNX), load_external_data=False)
        external = {}
        for t in model.graph.initializer:
            if t.data_location == onnx.TensorProto.EXTERNAL:
                e = {x.key: x.value for x in t.external_data}
                assert e["location"] == WEIGHTS and not t.raw_data, (name, t.name)
                external[t.name] = raw[int(e["offset"]):int(e["offset"]) + int(e["length"])]
        assert set(external) == set(arrays), name                # every weight, each from the file
        for k, a in arrays.items():                              # the tensor's own bytes
            assert external[k] == a.astype(a.dtype.newbyteorder("<")).tobytes(), (name, k)


def test_onnx_matches_jax_on_world_observations(world_observations):
    pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    maps, orientation = world_observations
    explored = maps[:, 1].reshape(len(maps), -1).mean(1)
    assert np.all(explored > 0) and np.all(explored < 1)      # real, partly explored local maps
    assert len(set(orientation.tolist())) > 1
    diffs = {}
    for name in NAMES:
        d = os.path.join(BUNDLES, name)
        policy, spec = load_bundle(d)
        assert spec["observation"]["L"] == maps.shape[-1] == 240
        diffs[name] = onnx_max_abs_diff(policy, 240, os.path.join(d, ONNX), observations=(maps, orientation))
    print("max |ONNX - JAX| on world observations:", {k: f"{v:.1e}" for k, v in diffs.items()})
    assert all(np.isfinite(v) and v <= TOLERANCE for v in diffs.values()), diffs
