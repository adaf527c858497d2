"""Field checks of the config dataclasses (WorldConfig, PPOConfig, TrainConfig), one mechanism.

``check(obj, rules)``: ``rules`` is a sequence of (key, ok, allowed): ``ok(obj)`` is evaluated after
every field's type is checked, in order, so a later rule may rely on the earlier ones (``M % L``
after ``L >= 1``); the first rule that fails raises ``ValueError("Class.key: allowed (got value)")``.
"""
import dataclasses
import math

import numpy as np

from envs.safe_yaml import short

_TYPES = {"int": int, "float": float, "bool": bool, "str": str}


def integral(x):
    return isinstance(x, (int, np.integer)) and not isinstance(x, (bool, np.bool_))


def finite(x):
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, (bool, np.bool_)) \
        and math.isfinite(x)


def _type_ok(t, v):
    if t is int:
        return integral(v)
    if t is float:
        return finite(v)
    if t is bool:
        return isinstance(v, (bool, np.bool_))
    return not isinstance(t, type) or isinstance(v, t)


_ALLOWED = {int: "expected an integer", float: "expected a finite number", bool: "expected true or false",
            str: "expected a string"}


def check(obj, rules):
    """Every field of the dataclass ``obj`` of its declared type (int, float, bool, str), then ``rules``."""
    for f in dataclasses.fields(obj):
        t = _TYPES.get(f.type, f.type) if isinstance(f.type, str) else f.type
        if t in _ALLOWED and not _type_ok(t, getattr(obj, f.name)):
            raise ValueError(f"{type(obj).__name__}.{f.name}: {_ALLOWED[t]} (got {short(getattr(obj, f.name))})")
    for key, ok, allowed in rules:   # allowed: a text, or a function of obj giving it
        if not ok(obj):
            allowed = allowed(obj) if callable(allowed) else allowed
            raise ValueError(f"{type(obj).__name__}.{key}: {allowed} (got {short(getattr(obj, key))})")
