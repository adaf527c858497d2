"""YAML as ROS reads it, and values cut short for error messages.

``load(text)``: PyYAML's safe loader with two changes. Floats are read as yaml-cpp (ROS 2, YAML 1.2
core schema) reads them: ``5e-2`` and ``1e3`` are numbers, where YAML 1.1 reads them as strings.
Aliases (``*name``) are refused: a "billion laughs" document builds a structure of 10^9 nodes from
a few hundred bytes, which any later ``repr`` or traversal of it would walk.

``short(value)``: a ``repr`` of at most ``cap`` characters that visits at most ``cap`` nodes, so
a huge or deeply shared structure formats in constant time.
"""
import re

import yaml

# YAML 1.2 core floats that YAML 1.1's regex misses: an exponent without a dot or without a sign
_FLOAT_12 = re.compile(r"^[-+]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)[eE][-+]?[0-9]+$")


class YamlError(ValueError):
    """A YAML document that cannot be read (the message says where and why)."""


class Loader(yaml.SafeLoader):
    def compose_node(self, parent, index):
        if self.check_event(yaml.AliasEvent):
            mark = self.peek_event().start_mark
            raise yaml.composer.ComposerError(None, None, "aliases (*name) are not allowed here", mark)
        return super().compose_node(parent, index)


Loader.add_implicit_resolver("tag:yaml.org,2002:float", _FLOAT_12, list("-+0123456789."))


def load(text):
    """The document of ``text`` (str or bytes); YamlError (a ValueError) on any YAML problem."""
    try:
        return yaml.load(text, Loader=Loader)
    except (yaml.YAMLError, UnicodeDecodeError, RecursionError) as e:
        raise YamlError(cut(" ".join(str(e).split()), 300)) from None


def cut(text, cap=80):
    """``text`` cut to ``cap`` characters (with "...")."""
    return text if len(text) <= cap else text[:cap - 3] + "..."


def short(value, cap=80):
    """``repr(value)`` cut to ``cap`` characters (with "..."), visiting at most ``cap`` nodes."""
    out, budget, cut = [], [cap], [False]

    def emit(s):
        out.append(s)
        budget[0] -= len(s)

    def walk(v):
        if budget[0] <= 0:
            cut[0] = True
            return
        if isinstance(v, (list, tuple, dict)):   # containers: their items until the budget is spent
            ends = "{}" if isinstance(v, dict) else "[]" if isinstance(v, list) else "()"
            emit(ends[0])
            for i, x in enumerate(v.items() if isinstance(v, dict) else v):
                if budget[0] <= 0:
                    cut[0] = True
                    return
                if i:
                    emit(", ")
                if isinstance(v, dict):
                    walk(x[0])
                    emit(": ")
                    x = x[1]
                walk(x)
            emit(ends[1])
        elif isinstance(v, (str, bytes)):
            emit(repr(v[:cap + 1]))
        elif isinstance(v, (bool, int, float, type(None))):
            emit(repr(v) if not isinstance(v, int) or abs(v) < 10 ** cap else "<a huge integer>")
        elif hasattr(v, "shape") and hasattr(v, "dtype"):
            if getattr(v, "size", cap) <= 16 and hasattr(v, "tolist"):
                walk(v.tolist())
            else:
                emit(f"<{v.dtype} array of shape {tuple(v.shape)}>")
        else:
            emit(f"<{type(v).__name__}>")
    walk(value)
    text = "".join(out)
    return text if len(text) <= cap and not cut[0] else text[:cap - 3] + "..."
