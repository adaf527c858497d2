"""Run configuration: defaults, YAML files and ``key=value`` overrides, strictly checked."""
import dataclasses
import math
import os

from envs import safe_yaml
from envs.checks import check
from envs.safe_yaml import short
from envs.world import WorldConfig
from lite_jax.ppo import PPOConfig


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    policy: str = "lite2d"
    preset: str = "small"          # procedural floors of envs.procedural.PRESETS
    floors: int = 64               # floors in the bank, regenerated from fresh seeds
    refresh_every: int = 10        # iterations between bank refreshes
    iterations: int = 60
    lr: float = 3e-4
    goal_std: float = 0.0          # initial goal std (pre-squash; lite2d_mixture: map sides); 0: the policy's
    log_std_lr: float = 0.0        # learning rate of the goal's log_std; 0: lr (Adam moves a leaf ~lr per step)
    goal_std_final: float = 0.0    # > 0: the goal std is not learned but annealed, geometrically, to this
    max_grad_norm: float = 0.5
    seed: int = 0
    eval_floors: int = 32          # held-out 'val' floors for the final comparison; 0: none
    checkpoint_every: int = 20
    checkpoint_minutes: float = 2.0  # also checkpoint when this much wall time passed since the last
    devices: int = 1               # devices the env axis is sharded over (0: all, of every host)
    init_from: str = ""            # a bundle, run directory or policy.npz to start from (fine-tuning); "": fresh

    def __post_init__(self):
        from envs.procedural import PRESETS
        from lite_jax.policies import POLICIES
        check(self, [
            ("policy", lambda c: c.policy in POLICIES, f"must be one of {', '.join(POLICIES)}"),
            ("preset", lambda c: c.preset in PRESETS, f"must be one of {', '.join(PRESETS)}"),
            ("floors", lambda c: c.floors >= 1, "must be a positive integer"),
            ("refresh_every", lambda c: c.refresh_every >= 1, "must be a positive integer (iterations)"),
            ("iterations", lambda c: c.iterations >= 1, "must be a positive integer"),
            ("lr", lambda c: c.lr > 0, "must be > 0"),
            ("goal_std", lambda c: c.goal_std >= 0, "must be >= 0 (0: the policy's)"),
            ("log_std_lr", lambda c: c.log_std_lr >= 0, "must be >= 0"),
            ("goal_std_final", lambda c: c.goal_std_final >= 0, "must be >= 0"),
            ("max_grad_norm", lambda c: c.max_grad_norm > 0, "must be > 0"),
            ("eval_floors", lambda c: c.eval_floors >= 0, "must be >= 0 (0: no final comparison)"),
            ("checkpoint_every", lambda c: c.checkpoint_every >= 1, "must be a positive integer (iterations)"),
            ("checkpoint_minutes", lambda c: c.checkpoint_minutes > 0, "must be > 0 (minutes of wall time)"),
            ("devices", lambda c: c.devices >= 0, "must be >= 0 (0: all)"),
            ("log_std_lr", lambda c: c.goal_std_final == 0 or c.log_std_lr == 0,
             "an annealed goal std (goal_std_final > 0) is not learned: leave log_std_lr at 0"),
        ])


MAX_CONFIG_BYTES = 1 << 20
SECTIONS = {"world": WorldConfig, "ppo": PPOConfig, "train": TrainConfig}


def _coerce(key, value, default):
    """``value`` as the type of ``default``: no silent conversion (3.7 is not an int, 1 not a bool,
    a list not a string); ValueError naming the key, the value (cut short) and the type."""
    t, v = type(default), value
    if t is bool:
        if isinstance(v, str) and v.lower() in ("true", "yes", "1", "false", "no", "0"):
            v = v.lower() in ("true", "yes", "1")
        ok = isinstance(v, bool)
    elif t is int:
        if isinstance(v, str):
            try:
                v = int(v.strip())
            except ValueError:
                pass
        if isinstance(v, float) and math.isfinite(v) and v.is_integer():
            v = int(v)
        ok = isinstance(v, int) and not isinstance(v, bool)
    elif t is float:
        if isinstance(v, str):
            try:
                v = float(v)
            except ValueError:
                pass
        ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
        v = float(v) if ok else v
    elif t is str:
        ok = isinstance(v, str) or (isinstance(v, (int, float)) and not isinstance(v, bool))
        v = str(v) if ok else v
    else:
        ok = isinstance(v, t)
    if not ok:
        what = {bool: "true or false", int: "an integer", float: "a finite number", str: "a string"}
        raise ValueError(f"config key {key}: expected {what.get(t, t.__name__)}, got {short(value)}")
    return v


def _read(path, depth=0):
    """{section: {key: value}} of a YAML file; ``base: other.yaml`` (relative to the file) is read
    first and then updated, so a variant config states only what differs."""
    with open(path, "rb") as f:
        text = f.read(MAX_CONFIG_BYTES + 1)
    if len(text) > MAX_CONFIG_BYTES:
        raise ValueError(f"{path}: larger than {MAX_CONFIG_BYTES} bytes; expected a config file")
    try:
        data = safe_yaml.load(text) or {}
    except ValueError as e:
        raise ValueError(f"{path}: invalid YAML: {e}") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a mapping of sections {list(SECTIONS)}")
    base = data.pop("base", None)
    if base is not None and (not isinstance(base, str) or depth > 8):
        raise ValueError(f"{path}: base: expected the path of another config file, got {short(base)}")
    raw = _read(os.path.join(os.path.dirname(path), base), depth + 1) if base else {s: {} for s in SECTIONS}
    for s, vals in data.items():
        if s not in SECTIONS:
            raise ValueError(f"{path}: unknown section {short(s)}; valid: base, {', '.join(SECTIONS)}")
        if not isinstance(vals, dict):
            raise ValueError(f"{path}: section {s!r} must be a mapping")
        raw[s].update(vals)
    return raw


def load_config(path=None, overrides=()):
    """{section: dataclass} from defaults, an optional YAML file and ``section.key=value`` strings."""
    raw = _read(path) if path is not None else {s: {} for s in SECTIONS}
    for o in overrides:
        if "=" not in o:
            raise ValueError(f"override {short(o)}: expected section.key=value")
        k, v = o.split("=", 1)
        if "." not in k:
            raise ValueError(f"override {short(o)}: expected section.key=value (sections: {', '.join(SECTIONS)})")
        s, name = k.split(".", 1)
        if s not in SECTIONS:
            raise ValueError(f"override {short(o)}: unknown section {short(s)}; valid: {', '.join(SECTIONS)}")
        try:
            raw[s][name] = safe_yaml.load(v) if v else v
        except ValueError as e:
            raise ValueError(f"override {safe_yaml.cut(o)}: invalid YAML value: {e}") from None
    out = {}
    for s, cls in SECTIONS.items():
        fields = {f.name: f for f in dataclasses.fields(cls)}
        for k in raw[s]:
            if k not in fields:
                raise ValueError(f"unknown config key {s}.{safe_yaml.cut(k) if isinstance(k, str) else short(k)}; "
                                 f"valid: {', '.join(fields)}")
        defaults = cls()
        vals = {k: _coerce(f"{s}.{k}", v, getattr(defaults, k)) for k, v in raw[s].items()}
        try:
            out[s] = cls(**vals)
        except ValueError as e:
            raise _as_given(e, cls, vals) from None
    return out


# a relation's failure is reported as the key the user gave: world.L=100 (M left at 480) is L's error
_PARTNERS = {"M": "L", "G": "L", "plan_stride": "L", "episode_frames": "frames_per_goal", "d_min": "d_max",
             "minibatches": "num_steps"}


def _as_given(e, cls, given):
    key = str(e).split(":", 1)[0].rpartition(".")[2]
    partner = _PARTNERS.get(key)
    if partner is None or key in given or partner not in given:
        return e
    return ValueError(f"{cls.__name__}.{partner}: {partner}={given[partner]} does not fit {key}="
                      f"{getattr(cls(), key)} (set it too): {e}")


def to_dict(cfg):
    return {s: dataclasses.asdict(c) for s, c in cfg.items()}
