"""A self-describing policy bundle for deployment: the weights and what they mean, no pickle.

  OUT_DIR/weights.safetensors  the policy's leaves, keyed by tree path (".cnn[0].weight")
  OUT_DIR/bundle.json          format and version, the architecture (policy name, init kwargs),
                               observation and action conventions, world config, versions,
                               training progress, sha256 of every file
  OUT_DIR/policy.onnx          optional (lite_jax.export): the graph, reading its weights from
                               weights.safetensors beside it (ONNX external data)

  policy, spec = load_bundle("OUT_DIR")
  head, log_std, value = policy(maps, orientation)       # one observation, as in training
  u = goal_distribution(policy).sample(key, head, log_std)
  action = goal_action(policy, u, obs, world_config)      # (x, y) in the local map's frame

Loading needs the architectures (lite_jax.policies), not the training code nor its config.
safetensors is written and read here by hand (8-byte little-endian header length, a JSON header
{name: {dtype, shape, data_offsets}, "__metadata__": {str: str}}, then the raw little-endian
bytes, https://github.com/huggingface/safetensors), so the safetensors package is not needed.
"""
import hashlib
import importlib.metadata
import json
import math
import os

import jax
import jax.numpy as jnp
import numpy as np

from envs.safe_yaml import cut, short
from envs.world import ORIENTATION_BINS, trained_world
from lite_jax import checkpoint
from lite_jax.nn import param_count
from lite_jax.policies import N_CHANNELS, POLICIES, PatchMixture, goal_distribution, make_policy
from lite_jax.goal_rule import GoalRule

FORMAT = "lite-jax-bundle"
FORMAT_VERSION = 1          # bump on any change a version-1 reader would misread
BUNDLE_JSON = "bundle.json"
WEIGHTS = "weights.safetensors"
ONNX = "policy.onnx"
MAX_HEADER = 100 << 20      # bytes, as the safetensors reference implementation

# the 8 x L x L stacked map m_t, in the order of envs.world.World.observe
CHANNELS = ["local obstacle", "local explored", "local position", "local trail",
            "global obstacle", "global explored", "global position", "global trail"]
ACTION = {   # {map}, {S} and {origin}: see action_spec
    "convention": "goal (x, y) = (col, row) in the {map} = sigmoid(u) * {S}, "
                  "u ~ N(mean, exp(log_std)) (diagonal)",
    "sample": "as in training (how RESULTS.md evaluates); the mean goal is sigmoid(mean) * {S}",
    "clip": "goal clipped to [0, {S} - 1e-3]",
    "global_goal": "(row, col) = {origin}(y, x)",
    "outputs": {"mean": "float32 [2]", "log_std": "float32 [2]", "value": "float32 []"},
}
ACTION_MIXTURE = dict(    # lite2d_mixture (policies.PatchMixture)
    ACTION, convention="goal (x, y) = (col, row) in the {map} = u * {S}, u ~ sum_i "
                       "softmax(logits)_i N(c_i, diag exp(log_std)^2), c_i = ((i mod P) + 0.5, "
                       "(i div P) + 0.5) / P for the P^2 logits",
    sample="as in training (how RESULTS.md evaluates); the mean goal is c_argmax(logits) * {S}",
    outputs={"logits": "float32 [P^2]", "log_std": "float32 [2]", "value": "float32 []"})


def action_spec(policy):
    """bundle.json's "action": how ``policy``'s outputs become a goal (local or global map)."""
    spec = ACTION_MIXTURE if goal_distribution(policy) is PatchMixture else ACTION
    where = (dict(map="observed G x G global map", S="G", origin="the global window's top-left cell + ")
             if getattr(policy, "global_goal", False)
             else dict(map="local L x L map", S="L", origin="floor(agent (row, col)) - L // 2 + "))
    return {k: v.format(**where) if isinstance(v, str) else v for k, v in spec.items()}


_DTYPES = {"F64": np.float64, "F32": np.float32, "F16": np.float16, "BF16": jnp.bfloat16,
           "I64": np.int64, "I32": np.int32, "I16": np.int16, "I8": np.int8,
           "U64": np.uint64, "U32": np.uint32, "U16": np.uint16, "U8": np.uint8, "BOOL": np.bool_}
_NAMES = {np.dtype(t): n for n, t in _DTYPES.items()}


class BundleError(ValueError):
    """A bundle that cannot be loaded; the message names the file, the field and what was expected."""


# --- safetensors by hand ----------------------------------------------------------------------
def safetensors_bytes(arrays, metadata=None):
    """The safetensors file of {name: array} with {str: str} metadata."""
    header, offset = {}, 0
    for name, a in arrays.items():
        a = np.asarray(a)
        if a.dtype not in _NAMES:
            raise ValueError(f"{name}: dtype {a.dtype} has no safetensors name")
        header[name] = {"dtype": _NAMES[a.dtype], "shape": list(a.shape),
                        "data_offsets": [offset, offset + a.nbytes]}
        offset += a.nbytes
    if metadata:
        header["__metadata__"] = {str(k): str(v) for k, v in metadata.items()}
    text = json.dumps(header, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 8)          # the data starts 8-byte aligned, as the reference
    data = b"".join(np.ascontiguousarray(a, np.asarray(a).dtype.newbyteorder("<")).tobytes()
                    for a in arrays.values())
    return len(text).to_bytes(8, "little") + text + data


def read_safetensors(path):
    """({name: np.ndarray}, metadata) of a safetensors file, every header field checked."""
    with open(path, "rb") as f:
        raw = f.read()

    def bad(msg):
        return BundleError(f"{path}: malformed safetensors header: {msg}")
    if len(raw) < 8:
        raise bad(f"expected at least 8 bytes, found {len(raw)}")
    n = int.from_bytes(raw[:8], "little")
    if n > min(len(raw) - 8, MAX_HEADER):
        raise bad(f"header length {n} exceeds the file ({len(raw)} bytes) or {MAX_HEADER}")
    try:
        header = json.loads(raw[8:8 + n].decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise bad(f"not UTF-8 JSON ({cut(str(e))})") from None
    if not isinstance(header, dict):
        raise bad("expected a JSON object")
    metadata = header.pop("__metadata__", {})
    if not (isinstance(metadata, dict) and all(isinstance(v, str) for v in metadata.values())):
        raise bad("__metadata__: expected an object of strings")
    data = memoryview(raw)[8 + n:]
    arrays, spans = {}, []
    for name, e in header.items():
        if not (isinstance(e, dict) and set(e) == {"dtype", "shape", "data_offsets"}):
            raise bad(f"{short(name)}: expected {{dtype, shape, data_offsets}}, found {short(e)}")
        dtype, shape, offsets = e["dtype"], e["shape"], e["data_offsets"]
        if dtype not in _DTYPES:
            raise bad(f"{short(name)}: dtype: expected one of {', '.join(_DTYPES)}, found {short(dtype)}")
        if not (isinstance(shape, list) and all(type(d) is int and d >= 0 for d in shape)):
            raise bad(f"{short(name)}: shape: expected a list of non-negative integers, found {short(shape)}")
        dt = np.dtype(_DTYPES[dtype]).newbyteorder("<")
        size = math.prod(shape) * dt.itemsize
        if not (isinstance(offsets, list) and len(offsets) == 2
                and all(type(o) is int for o in offsets) and 0 <= offsets[0]
                and offsets[1] == offsets[0] + size <= len(data)):
            raise bad(f"{short(name)}: data_offsets: expected [begin, begin + {size}] within "
                      f"{len(data)} bytes, found {short(offsets)}")
        begin, end = offsets
        arrays[name] = np.frombuffer(data[begin:end], dt).reshape(shape).astype(dt.newbyteorder("="))
        spans.append((begin, end))
    end, gap = 0, bad("the tensors must cover the data without holes or overlaps")
    for begin, stop in sorted(spans):
        if begin != end:
            raise gap
        end = stop
    if end != len(data):
        raise gap
    return arrays, metadata


# --- the bundle -------------------------------------------------------------------------------
MAX_DIM = 4096   # L and every number of a bundle's init_kwargs (a policy's widths, depths)


def _bounded(x, depth=0):
    """A JSON value of init_kwargs: nested at most 4 deep, numbers at most MAX_DIM."""
    if depth > 4:
        return False
    if isinstance(x, (list, dict)):
        vals = x.values() if isinstance(x, dict) else x
        return len(x) <= 64 and all(_bounded(v, depth + 1) for v in vals)
    return not isinstance(x, (int, float)) or isinstance(x, bool) or abs(x) <= MAX_DIM


def _sha256(path):
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _verify(path, sha, where):
    if not os.path.exists(path):
        raise BundleError(f"{path}: not found")
    if _sha256(path) != sha:
        raise BundleError(f"{path}: sha256 {_sha256(path)} does not match {where} {sha}: "
                          "the file is corrupt or was changed")


def _flat(tree):
    return {jax.tree_util.keystr(p): v for p, v in jax.tree_util.tree_flatten_with_path(tree)[0]}


def _tuples(x):  # JSON lists back to the tuples an init takes (its static arguments must hash)
    if isinstance(x, list):
        return tuple(_tuples(v) for v in x)
    return {k: _tuples(v) for k, v in x.items()} if isinstance(x, dict) else x


def _architecture(name, L, init_kwargs, where):
    """The policy's pytree of ShapeDtypeStructs (no weights computed)."""
    if name not in POLICIES:
        raise BundleError(f"{where}: policy: expected one of {', '.join(POLICIES)}, found {short(name)}")
    try:
        return jax.eval_shape(lambda k: make_policy(name, k, L, **_tuples(init_kwargs)),
                              jax.random.key(0))
    except (TypeError, ValueError) as e:
        raise BundleError(f"{where}: init_kwargs: {short(init_kwargs)} do not build policy {name!r} "
                          f"at L={L}: {cut(str(e), 200)}") from None


def _check_tensors(arrays, like, where, what):
    want = _flat(like)
    missing, extra = sorted(set(want) - set(arrays)), sorted(set(arrays) - set(want))
    if missing or extra:
        raise BundleError(f"{where}: tensors do not match {what}: missing {missing[:5]}, "
                          f"unexpected {[cut(k) for k in extra[:5]]}")
    for k, ref in want.items():
        a = arrays[k]
        if a.shape != ref.shape or a.dtype != ref.dtype:
            raise BundleError(f"{where}: tensor {k!r}: expected {ref.dtype}{list(ref.shape)} for "
                              f"{what}, found {a.dtype}{list(a.shape)}")


def _version(package):
    try:
        return importlib.metadata.version(package)
    except importlib.metadata.PackageNotFoundError:
        return None


def observation_spec(world):
    """The bundle's "observation": what the policy sees, for a runtime that builds it itself."""
    L = int(world["L"])
    return {
        "L": L, "M": int(world["M"]), "G": int(world.get("G") or world["M"]), "cell_size": world["cell_size"],
        "maps": f"uint8 [{N_CHANNELS}, L, L] in {{0, 1}}, arrays [row, col], rows grow with world y",
        "channels": CHANNELS,
        "local": "the L x L window of the global map whose top-left cell is "
                 "floor(agent (row, col)) - L // 2; cells outside the global map are 0",
        "global": "the G x G window of the M x M global map, each flag max-pooled over (G / L) x "
                  "(G / L) blocks: the map itself where M = G; where M < G the map in its middle "
                  "(top-left cell (M - G) // 2), cells outside it 0; where M > G the window whose "
                  "top-left cell is floor(agent (row, col)) - G // 2, clipped to [0, M - G]",
        "orientation": f"int32 [] = floor((yaw mod 2 pi) / 2 pi * {ORIENTATION_BINS}), "
                       "yaw from +col towards +row",
        "orientation_bins": ORIENTATION_BINS,
    }


def save_bundle(policy, name, meta, out_dir, init_kwargs=None, onnx=None):
    """Write a bundle of ``policy`` (built by ``make_policy(name, key, L, **init_kwargs)``).
    ``meta`` is a checkpoint's metadata as train.py writes it ({"iteration", "frames",
    "config": {"world": WorldConfig fields}}); ``onnx``: the serialised ONNX model, if any.
    bundle.json is written last; it returns the spec written there."""
    world = meta["config"]["world"]
    L, init_kwargs = int(world["L"]), dict(init_kwargs or {})
    arrays = {k: np.asarray(v) for k, v in _flat(policy).items()}
    what = f"policy {name!r} at L={L}"
    _check_tensors(arrays, _architecture(name, L, init_kwargs, "save_bundle"), "save_bundle", what)
    spec = {
        "format": FORMAT, "format_version": FORMAT_VERSION,
        "policy": name, "init_kwargs": init_kwargs, "parameters": param_count(policy),
        "observation": observation_spec(world),
        "action": action_spec(policy),
        "world": world,
        "training": {"iteration": meta.get("iteration"), "frames": meta.get("frames"),
                     "preset": meta.get("config", {}).get("train", {}).get("preset")},
        "versions": {"lite_jax": _version("lite-jax"), "jax": jax.__version__, "numpy": np.__version__},
    }
    trained = trained_rule(meta.get("config", {})).to_json()
    if trained:   # a policy trained through a snap or as an expert's fallback is read the same way
        spec["inference"] = {**dict.fromkeys(SETTINGS, trained), "chosen_on": "as trained"}
    os.makedirs(out_dir, exist_ok=True)
    weights = os.path.join(out_dir, WEIGHTS)
    blob = safetensors_bytes(arrays, {"format": FORMAT, "policy": name})
    checkpoint.atomic_write(weights, lambda f: f.write(blob))
    spec["weights"] = {"file": WEIGHTS, "sha256": _sha256(weights)}
    onnx_path = os.path.join(out_dir, ONNX)
    if onnx is not None:
        checkpoint.atomic_write(onnx_path, lambda f: f.write(onnx))
        spec["onnx"] = onnx_spec(onnx_path, spec["action"])
    elif os.path.exists(onnx_path):
        os.remove(onnx_path)          # a stale graph of an earlier export
    text = json.dumps(spec, indent=2).encode()
    checkpoint.atomic_write(os.path.join(out_dir, BUNDLE_JSON), lambda f: f.write(text))
    return spec


def onnx_spec(onnx_path, action, external_weights=False):
    """bundle.json's "onnx" section of the graph at ``onnx_path`` for the bundle's ``action``;
    ``external_weights``: its weights are ONNX external data in the bundle's weights.safetensors
    (lite_jax.export.external_weights), said in the section."""
    spec = {"file": ONNX, "sha256": _sha256(onnx_path), "batch": "B, dynamic",
            "inputs": {"maps": f"uint8 [B, {N_CHANNELS}, L, L]", "orientation": "int32 [B]"},
            "outputs": {k: v.replace("[", "[B, ").replace(", ]", "]") for k, v in action["outputs"].items()}}
    if external_weights:
        spec["weights"] = (f"the graph only: its weights are ONNX external data in {WEIGHTS} beside it "
                           f"(location {WEIGHTS}, byte offset and length in the file); keep the two "
                           f"files together and load {ONNX} by its path")
    return spec


def load_bundle(path):
    """(policy, spec) of a bundle directory (or its bundle.json). Raises BundleError on a wrong
    checksum (of any file of the bundle), a newer format version, an unknown policy, or tensors
    that do not match its architecture."""
    d = path if os.path.isdir(path) else os.path.dirname(path) or "."
    spec_path = os.path.join(d, BUNDLE_JSON)
    try:
        with open(spec_path, "rb") as f:
            spec = json.loads(f.read(MAX_HEADER))
    except FileNotFoundError:
        raise BundleError(f"{spec_path}: not found (a bundle is a directory written by "
                          "python -m lite_jax.export)") from None
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as e:
        raise BundleError(f"{spec_path}: not JSON ({cut(str(e))})") from None

    def field(key, ok, expected):
        v = spec.get(key) if isinstance(spec, dict) else None
        if not ok(v):
            raise BundleError(f"{spec_path}: {key}: expected {expected}, found {short(v)}")
        return v
    field("format", lambda v: v == FORMAT, repr(FORMAT))
    version = field("format_version", lambda v: type(v) is int and v >= 1, "a positive integer")
    if version > FORMAT_VERSION:
        raise BundleError(f"{spec_path}: format_version: {version} is newer than this lite-jax "
                          f"reads (<= {FORMAT_VERSION}); upgrade lite-jax")
    name = field("policy", lambda v: isinstance(v, str), "a policy name")
    init_kwargs = field("init_kwargs", lambda v: isinstance(v, dict) and _bounded(v),
                        f"an object (of numbers at most {MAX_DIM}, strings, lists)")
    L = field("observation", lambda v: isinstance(v, dict) and type(v.get("L")) is int
              and 0 < v["L"] <= MAX_DIM, f"an object with an integer L in 1..{MAX_DIM}")["L"]
    field("world", lambda v: isinstance(v, dict) and all(isinstance(k, str) for k in v),
          "an object (the WorldConfig it was trained in)")
    field("training", lambda v: v is None or isinstance(v, dict), "an object")
    field("weights", lambda v: isinstance(v, dict) and isinstance(v.get("sha256"), str),
          "an object with sha256")
    for key, file in (("weights", WEIGHTS), ("onnx", ONNX)):
        if key in spec:
            sha = spec[key].get("sha256") if isinstance(spec[key], dict) else None
            _verify(os.path.join(d, file), sha, f"{spec_path} {key}.sha256")
    goal_rules(spec, spec_path)
    like = _architecture(name, L, init_kwargs, spec_path)
    weights = os.path.join(d, WEIGHTS)
    arrays, _ = read_safetensors(weights)
    _check_tensors(arrays, like, weights, f"policy {name!r} at L={L}")
    bad = checkpoint.first_nonfinite(arrays)
    if bad is not None:
        raise BundleError(f"{weights}: tensor {bad[2:-2]}: non-finite values (NaN or inf); a policy's weights "
                          "must be finite (the training diverged, or the file was changed with its checksum)")
    leaves = [jnp.asarray(arrays[k]) for k in _flat(like)]
    return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(like), leaves), spec


SETTINGS = ("floor", "building")   # a 2D floor (eval.py), a building's topology (--multi-floor, the runtime)


def goal_rules(spec, where):
    """{setting: goal_rule.GoalRule} of a bundle's optional "inference" section ({"floor": {...},
    "building": {...}, "chosen_on": "how it was chosen"}; a setting left out: as in training)."""
    inference = spec.get("inference", {})
    if not isinstance(inference, dict):
        raise BundleError(f"{where}: inference: expected an object with {', '.join(SETTINGS)} and chosen_on, "
                          f"found {inference!r}")
    bad = sorted(set(inference) - {*SETTINGS, "chosen_on"})
    if bad:
        raise BundleError(f"{where}: inference.{bad[0]}: unknown field; expected {', '.join(SETTINGS)} or chosen_on")
    try:
        return {s: GoalRule.from_json(inference.get(s, {}), f"{where}: inference.{s}") for s in SETTINGS}
    except ValueError as e:
        raise BundleError(str(e)) from None


def trained_rule(config):
    """The GoalRule a train.py run's policy was trained with (``PPOConfig.goal_rule`` of its saved
    ppo section)."""
    ppo = config.get("ppo", {})
    return GoalRule.of_training(ppo.get("snap", False), ppo.get("snap_bias", -1.0), ppo.get("fallback_for", ""))


def load_any(path):
    """(policy name, policy, world config fields, training preset, {setting: GoalRule}) of a
    bundle directory (or its bundle.json), a train.py run directory or its policy.npz (whose rule
    is the one it trained with, in both settings). Raises BundleError (a bundle) or ValueError (a
    checkpoint) naming the file."""
    if not os.path.exists(path):
        raise BundleError(f"checkpoint {path} does not exist")
    if os.path.isdir(path) and not os.path.exists(os.path.join(path, BUNDLE_JSON)) \
            and os.path.exists(os.path.join(path, "policy.npz")):
        path = os.path.join(path, "policy.npz")   # a run directory of train.py
    if os.path.isdir(path) or path.endswith(BUNDLE_JSON):
        policy, spec = load_bundle(path)
        preset = (spec.get("training") or {}).get("preset") or "hm3d"
        if not isinstance(preset, str):
            raise BundleError(f"{path}: training.preset: expected a preset name, found {short(preset)}")
        return spec["policy"], policy, _world(spec["world"], f"{path}: world"), preset, goal_rules(spec, path)
    meta = checkpoint.load_meta(path)
    if not meta:
        raise ValueError(f"{path}.json: missing; train.py writes this metadata (policy, config) "
                         f"beside every checkpoint: copy it with the .npz")
    name = meta.get("policy")
    if not isinstance(name, str) or name not in POLICIES:
        raise ValueError(f"{path}.json: unknown policy {short(name)}; valid: {', '.join(POLICIES)}")
    config = meta.get("config")
    if not (isinstance(config, dict) and all(isinstance(config.get(s), dict) for s in ("world", "ppo", "train"))
            and type(config["world"].get("L")) is int and 0 < config["world"]["L"] <= MAX_DIM
            and isinstance(config["train"].get("preset"), str)):
        raise ValueError(f"{path}.json: config: expected train.py's {{world, ppo, train}} sections with "
                         f"world.L an integer in 1..{MAX_DIM} and train.preset; found {short(config)}")
    world = meta["config"]["world"]
    policy, _ = checkpoint.load(path, make_policy(name, jax.random.PRNGKey(0), int(world["L"])))
    try:
        rule = trained_rule(meta["config"])
    except (TypeError, ValueError, AttributeError) as e:
        raise ValueError(f"{path}.json: config.ppo: {cut(str(e))}") from None
    return name, policy, _world(world, f"{path}.json: config.world"), meta["config"]["train"]["preset"], \
        dict.fromkeys(SETTINGS, rule)


def _world(fields, where):
    """``trained_world(fields)``, checked to make a WorldConfig (BundleError naming ``where``)."""
    from envs.world import WorldConfig
    try:
        world = trained_world(fields)
        WorldConfig(**world)
    except (TypeError, ValueError) as e:
        raise BundleError(f"{where}: {cut(str(e), 200)}") from None
    return world
