"""Run configuration: defaults, YAML files and ``key=value`` overrides, strictly checked."""
import dataclasses
import os

import yaml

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
    eval_floors: int = 16          # held-out 'val' floors for the final comparison; 0: none
    checkpoint_every: int = 20
    devices: int = 1               # devices the env axis is sharded over (0: all, of every host)
    init_from: str = ""            # a bundle, run directory or policy.npz to start from (fine-tuning); "": fresh

    def __post_init__(self):
        for ok, msg, key in ((self.lr > 0, "must be > 0", "lr"), (self.log_std_lr >= 0, "must be >= 0", "log_std_lr"),
                             (self.goal_std_final >= 0, "must be >= 0", "goal_std_final"),
                             (self.eval_floors >= 0, "must be >= 0 (0: no final comparison)", "eval_floors"),
                             (self.goal_std_final == 0 or self.log_std_lr == 0,
                              "an annealed goal std (goal_std_final > 0) is not learned: leave log_std_lr at 0",
                              "log_std_lr")):
            if not ok:
                raise ValueError(f"TrainConfig.{key}: {msg} (got {getattr(self, key)!r})")


SECTIONS = {"world": WorldConfig, "ppo": PPOConfig, "train": TrainConfig}


def _coerce(key, value, default):
    t = type(default)
    try:
        if t is bool:
            if isinstance(value, str):
                if value.lower() in ("true", "1", "yes"):
                    return True
                if value.lower() in ("false", "0", "no"):
                    return False
                raise ValueError
            return bool(value)
        return t(value) if not isinstance(value, t) else value
    except (TypeError, ValueError):
        raise ValueError(f"config key {key!r}: expected {t.__name__}, got {value!r}") from None


def _read(path, depth=0):
    """{section: {key: value}} of a YAML file; ``base: other.yaml`` (relative to the file) is read
    first and then updated, so a variant config states only what differs."""
    with open(path) as f:
        data = yaml.safe_load(f) or {}
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a mapping of sections {list(SECTIONS)}")
    base = data.pop("base", None)
    if base is not None and (not isinstance(base, str) or depth > 8):
        raise ValueError(f"{path}: base: expected the path of another config file, got {base!r}")
    raw = _read(os.path.join(os.path.dirname(path), base), depth + 1) if base else {s: {} for s in SECTIONS}
    for s, vals in data.items():
        if s not in SECTIONS:
            raise ValueError(f"{path}: unknown section {s!r}; valid: base, {', '.join(SECTIONS)}")
        if not isinstance(vals, dict):
            raise ValueError(f"{path}: section {s!r} must be a mapping")
        raw[s].update(vals)
    return raw


def load_config(path=None, overrides=()):
    """{section: dataclass} from defaults, an optional YAML file and ``section.key=value`` strings."""
    raw = _read(path) if path is not None else {s: {} for s in SECTIONS}
    for o in overrides:
        if "=" not in o:
            raise ValueError(f"override {o!r}: expected section.key=value")
        k, v = o.split("=", 1)
        if "." not in k:
            raise ValueError(f"override {o!r}: expected section.key=value (sections: {', '.join(SECTIONS)})")
        s, name = k.split(".", 1)
        if s not in SECTIONS:
            raise ValueError(f"override {o!r}: unknown section {s!r}; valid: {', '.join(SECTIONS)}")
        raw[s][name] = yaml.safe_load(v) if v else v
    out = {}
    for s, cls in SECTIONS.items():
        fields = {f.name: f for f in dataclasses.fields(cls)}
        for k in raw[s]:
            if k not in fields:
                raise ValueError(f"unknown config key {s}.{k}; valid: {', '.join(fields)}")
        defaults = cls()
        vals = {k: _coerce(f"{s}.{k}", v, getattr(defaults, k)) for k, v in raw[s].items()}
        out[s] = cls(**vals)
    return out


def to_dict(cfg):
    return {s: dataclasses.asdict(c) for s, c in cfg.items()}
