"""Export: bundles (hand-written safetensors + bundle.json), their refusals, ONNX vs JAX, the CLI."""
import dataclasses
import hashlib
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.pytree import pytree_dataclass
from envs.world import WorldConfig
from lite_jax import checkpoint
from lite_jax.bundle import (BUNDLE_JSON, WEIGHTS, BundleError, load_any, load_bundle, read_safetensors,
                             safetensors_bytes, save_bundle)
from lite_jax.export import RULES, TOLERANCE, main, onnx_max_abs_diff, primitives, to_onnx
from lite_jax.policies import POLICIES, make_policy
from lite_jax.goal_rule import AS_TRAINED, GoalRule

L = 32


def _meta(name):   # as train.py writes it beside policy.npz
    return {"policy": name, "iteration": 3, "frames": 1536,
            "config": {"world": dataclasses.asdict(WorldConfig(L=L, M=2 * L)), "ppo": {}, "train": {}}}


@pytest.fixture(scope="module")
def lite2d_bundle(tmp_path_factory):
    d = str(tmp_path_factory.mktemp("bundle"))
    policy = make_policy("lite2d", jax.random.key(0), L)
    save_bundle(policy, "lite2d", _meta("lite2d"), d)
    return d, policy


def _same(a, b):
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        assert x.dtype == y.dtype and np.array_equal(np.asarray(x), np.asarray(y))


def _read_json(path):
    with open(path) as f:
        return json.load(f)


def _write_json(path, obj):
    with open(path, "w") as f:
        json.dump(obj, f)


def _rewrite(d, blob):
    """Replace the weights file and its checksum, so that the checks after the checksum run."""
    with open(os.path.join(d, WEIGHTS), "wb") as f:
        f.write(blob)
    spec = _read_json(os.path.join(d, BUNDLE_JSON))
    spec["weights"]["sha256"] = hashlib.sha256(blob).hexdigest()
    _write_json(os.path.join(d, BUNDLE_JSON), spec)


@pytest.mark.parametrize("name", list(POLICIES))
def test_bundle_round_trips_exactly(tmp_path, name):
    policy = make_policy(name, jax.random.key(1), L)
    save_bundle(policy, name, _meta(name), str(tmp_path))
    back, spec = load_bundle(str(tmp_path))
    _same(policy, back)
    assert spec["policy"] == name and spec["observation"]["L"] == L
    assert len(spec["observation"]["channels"]) == 8 and spec["training"]["frames"] == 1536


def test_load_any_reads_a_bundle_and_a_run_directory_alike(tmp_path):
    """The same policy from its bundle, a train.py run directory and its policy.npz (eval.py and
    lite_jax.leftovers take all three); a missing path and an unknown policy name are named."""
    policy, meta = make_policy("lite2d_global", jax.random.key(4), L), _meta("lite2d_global")
    meta["config"]["train"] = {"preset": "small"}
    action = save_bundle(policy, "lite2d_global", meta, str(tmp_path / "bundle"))["action"]
    assert "in the observed G x G global map = sigmoid(u) * G" in action["convention"]
    assert action["global_goal"] == "(row, col) = the global window's top-left cell + (y, x)"
    os.makedirs(tmp_path / "run")
    checkpoint.save(str(tmp_path / "run" / "policy.npz"), policy, meta)
    for path in ("bundle", "bundle/bundle.json", "run", "run/policy.npz"):
        name, back, world, _, rules = load_any(str(tmp_path / path))
        assert name == "lite2d_global" and back.global_goal and world["M"] == 2 * L
        assert rules == {"floor": AS_TRAINED, "building": AS_TRAINED}   # trained without a snap
        assert world["G"] == 2 * L      # saved without G: observed its training M
        _same(policy, back)
    with pytest.raises(BundleError, match="nothing.*does not exist"):
        load_any(str(tmp_path / "nothing"))
    checkpoint.save(str(tmp_path / "run" / "policy.npz"), policy, dict(meta, policy="lite3d"))
    with pytest.raises(ValueError, match="policy.npz.json: unknown policy 'lite3d'"):
        load_any(str(tmp_path / "run"))
    os.remove(tmp_path / "run" / "policy.npz.json")
    with pytest.raises(ValueError, match="policy.npz.json: missing; train.py writes"):
        load_any(str(tmp_path / "run"))


def test_a_bundle_carries_the_rule_its_goals_are_read_with(lite2d_bundle, tmp_path):
    """bundle.json's optional "inference": the exporter writes the rule a run trained with (here
    as Nearest Frontier's fallback); a hand-chosen one per setting is read back; a setting left
    out is as in training; a bad field is named with its file."""
    policy = lite2d_bundle[1]
    meta = _meta("lite2d")
    meta["config"]["ppo"] = {"fallback_for": "nearest_frontier", "snap_bias": -1.0}
    spec = save_bundle(policy, "lite2d", meta, str(tmp_path / "fb"))
    assert spec["inference"] == {"floor": {"fallback_for": "nearest_frontier"},
                                 "building": {"fallback_for": "nearest_frontier"}, "chosen_on": "as trained"}
    assert load_any(str(tmp_path / "fb"))[4]["building"] == GoalRule(fallback_for="nearest_frontier")
    os.makedirs(tmp_path / "run")                       # a run trained through the goal-biased snap
    meta["config"].update(ppo={"snap_bias": 0.5}, train={"preset": "hm3d"})
    checkpoint.save(str(tmp_path / "run" / "policy.npz"), policy, meta)
    assert load_any(str(tmp_path / "run"))[4]["floor"] == GoalRule(snap_bias=0.5)
    assert "inference" not in _read_json(os.path.join(lite2d_bundle[0], BUNDLE_JSON))   # trained plainly

    d = str(tmp_path / "b")
    save_bundle(policy, "lite2d", _meta("lite2d"), d)
    spec_path = os.path.join(d, BUNDLE_JSON)
    spec = _read_json(spec_path)
    _write_json(spec_path, {**spec, "inference": {"floor": {"goal_std_scale": 0, "snap_bias": 0.3,
                                                            "global_fallback": True}, "chosen_on": "val"}})
    assert load_any(d)[4] == {"floor": GoalRule(0.0, snap_bias=0.3, global_fallback=True), "building": AS_TRAINED}
    for inference, message in [
            ({"flor": {}}, "bundle.json: inference.flor: unknown field; expected floor, building or chosen_on"),
            ({"floor": {"greedy": True}}, "bundle.json: inference.floor.greedy: unknown field; expected some of "
                                          "goal_std_scale, snap"),
            ({"building": {"goal_std_scale": -1}}, "bundle.json: inference.building.goal_std_scale -1: expected "
                                                   "a finite number >= 0"),
            ({"floor": {"snap": "yes"}}, "bundle.json: inference.floor.snap 'yes': expected true or false"),
            ({"floor": {"global_fallback": True}}, "bundle.json: inference.floor.global_fallback is the snap's "
                                                   "fallback: give snap or snap_bias too"),
            ({"floor": []}, "bundle.json: inference.floor: expected an object")]:
        _write_json(spec_path, {**spec, "inference": inference})
        with pytest.raises(BundleError, match=message.replace("(", r"\(")):
            load_bundle(d)


def test_hand_written_safetensors_equals_the_package(lite2d_bundle, tmp_path):
    st = pytest.importorskip("safetensors.numpy")
    from safetensors import safe_open
    d, _ = lite2d_bundle
    mine, meta = read_safetensors(os.path.join(d, WEIGHTS))
    theirs = st.load_file(os.path.join(d, WEIGHTS))
    assert mine.keys() == theirs.keys()
    for k in mine:
        assert mine[k].dtype == theirs[k].dtype and np.array_equal(mine[k], theirs[k])
    with safe_open(os.path.join(d, WEIGHTS), "numpy") as f:
        assert f.metadata() == meta == {"format": "lite-jax-bundle", "policy": "lite2d"}
    arrays = {"a": np.arange(6, dtype=np.int32).reshape(2, 3), "b": np.array([True, False]),
              "c": np.ones((0, 4), np.float16), "d": np.array(2.5)}
    path = str(tmp_path / "x.safetensors")
    st.save_file(arrays, path)                     # the package's file, read by hand
    back, _ = read_safetensors(path)
    assert all(np.array_equal(back[k], v) and back[k].dtype == v.dtype for k, v in arrays.items())
    assert st.load(safetensors_bytes(arrays)).keys() == arrays.keys()


def test_corrupt_byte_is_a_checksum_error(lite2d_bundle, tmp_path):
    d = str(tmp_path / "b")
    save_bundle(lite2d_bundle[1], "lite2d", _meta("lite2d"), d)
    path = os.path.join(d, WEIGHTS)
    with open(path, "r+b") as f:          # flip a bit of the last tensor
        f.seek(-5, os.SEEK_END)
        byte = f.read(1)[0]
        f.seek(-5, os.SEEK_END)
        f.write(bytes([byte ^ 1]))
    with pytest.raises(BundleError, match="sha256 .* does not match"):
        load_bundle(d)


def test_newer_format_and_unknown_policy_are_refused(lite2d_bundle, tmp_path):
    d = str(tmp_path / "b")
    save_bundle(lite2d_bundle[1], "lite2d", _meta("lite2d"), d)
    spec_path = os.path.join(d, BUNDLE_JSON)
    spec = _read_json(spec_path)
    _write_json(spec_path, {**spec, "format_version": 99})
    with pytest.raises(BundleError, match=r"bundle.json: format_version: 99 is newer .*\(<= 1\)"):
        load_bundle(d)
    _write_json(spec_path, {**spec, "policy": "lite3d"})
    with pytest.raises(BundleError, match="policy: expected one of lite2d.*found 'lite3d'"):
        load_bundle(d)


def test_mismatched_tensors_are_named(lite2d_bundle, tmp_path):
    d = str(tmp_path / "b")
    save_bundle(lite2d_bundle[1], "lite2d", _meta("lite2d"), d)
    arrays, _ = read_safetensors(os.path.join(d, WEIGHTS))
    _rewrite(d, safetensors_bytes({**arrays, ".log_std": np.zeros(3, np.float32)}))
    with pytest.raises(BundleError, match=r"tensor '.log_std': expected float32\[2\].*found float32\[3\]"):
        load_bundle(d)
    _rewrite(d, safetensors_bytes({k: v for k, v in arrays.items() if k != ".log_std"}))
    with pytest.raises(BundleError, match=r"missing \['.log_std'\]"):
        load_bundle(d)
    _rewrite(d, (10 ** 6).to_bytes(8, "little") + b"{}")      # a header length past the file
    with pytest.raises(BundleError, match="malformed safetensors header: header length"):
        load_bundle(d)


def test_every_primitive_of_every_policy_has_an_onnx_rule():   # without onnx installed too
    for name in POLICIES:
        assert primitives(make_policy(name, jax.random.key(0), L), L) <= set(RULES), name


@pytest.mark.parametrize("name", list(POLICIES))
def test_onnx_matches_jax(name):
    pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    policy = make_policy(name, jax.random.key(2), L)
    model = to_onnx(policy, L, name).SerializeToString()
    for batch in (1, 4):             # the batch dimension is dynamic
        assert onnx_max_abs_diff(policy, L, model, batch=batch) <= TOLERANCE


@pytree_dataclass
class _Zoo:
    """Policy-shaped: the primitives with a rule that no policy uses yet."""
    w: jax.Array   # [5, 2]

    def __call__(self, maps, orientation):
        a, _ = jnp.split(maps[:2].astype(jnp.float32), 2)
        y = jnp.pad(a[0], ((1, 2), (0, 3)), constant_values=0.5)
        z = jax.lax.reduce_window(y, -jnp.inf, jax.lax.max, (3, 3), (2, 2), ((1, 1), (0, 1)))
        o = jnp.where(orientation >= 36, orientation - 36, orientation)
        u = jnp.stack([jnp.tanh(z).mean(), jnp.sqrt(z + 1).min(), jnp.expm1(z[:2, :2]).prod(),
                       jnp.argmax(z.sum(0)) / L, jnp.sign(z - 0.5).mean(), (z ** 1.5).max(),
                       jnp.where(z != 0.5, z, -z).mean(), jax.lax.clamp(0.2, o / 36, 0.8),
                       jax.lax.select_n((o > 12).astype(jnp.int32) + (o > 24), 0.1, 0.2, 0.3),
                       (z ** 3).mean()])
        mean = jnp.einsum("ij,ik->k", u.reshape(5, 2), self.w) + jnp.abs(self.w).min()
        return mean, self.w[0], u.sum()


def test_rarer_primitives_match_jax():
    pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    zoo = _Zoo(jax.random.normal(jax.random.key(4), (5, 2)))
    assert {"split", "pad", "reduce_window_max", "ge", "tanh", "sqrt", "expm1", "reduce_prod",
            "argmax", "sign", "pow", "ne", "reduce_min", "clamp", "abs", "integer_pow",
            "select_n"} <= primitives(zoo, L)
    for batch in (1, 4):
        assert onnx_max_abs_diff(zoo, L, to_onnx(zoo, L).SerializeToString(), batch) <= TOLERANCE


@pytree_dataclass
class _Sorted:
    w: jax.Array

    def __call__(self, maps, orientation):
        x = jnp.sort(maps.reshape(-1).astype(jnp.float32))[:2] * self.w
        return x, self.w, x.sum()


def test_unsupported_primitive_is_named():
    pytest.importorskip("onnx")
    with pytest.raises(NotImplementedError, match="no rule for the JAX primitive 'sort'"):
        to_onnx(_Sorted(jnp.ones(2)), L)


def test_cli_exports_a_checkpoint(tmp_path, capsys):
    name = "ans_global"
    policy = make_policy(name, jax.random.key(3), L)
    run = tmp_path / "run"
    checkpoint.save(str(run / "policy.npz"), policy, _meta(name))
    out = str(tmp_path / "bundle")
    main([str(run), out])
    back, spec = load_bundle(out)
    _same(policy, back)
    assert spec["world"]["M"] == 2 * L and spec["training"]["iteration"] == 3
    has_onnx = os.path.exists(os.path.join(out, "policy.onnx"))
    assert has_onnx == ("onnx" in spec)
    main([str(run / "policy.npz"), out, "--no-onnx"])
    assert not os.path.exists(os.path.join(out, "policy.onnx"))
    with pytest.raises(SystemExit, match="nowhere: not found"):
        main([str(tmp_path / "nowhere"), out])
