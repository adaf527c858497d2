"""Checkpoints without pickle: the pytree's leaves in an .npz (keyed by their tree paths) plus a
JSON file of metadata, each written atomically (temporary file, fsync, rename)."""
import json
import os
import tempfile

import jax
import jax.numpy as jnp
import numpy as np


def atomic_write(path, write):
    """Write ``path`` by ``write(binary_file)`` into a temporary file, fsync, then rename."""
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=d, prefix=".tmp-")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)   # mkstemp's 0600 -> the usual permissions
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def _flat(tree):
    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    return {jax.tree_util.keystr(p): np.asarray(v) for p, v in leaves}


def save(path, tree, meta=None):
    """Write ``path`` (.npz) and ``path``.json."""
    arrays = _flat(tree)
    atomic_write(path, lambda f: np.savez(f, **arrays))
    text = json.dumps(meta or {}, indent=2, sort_keys=True).encode()
    atomic_write(path + ".json", lambda f: f.write(text))


def load_meta(path):
    """The JSON metadata beside a checkpoint ({} if there is none)."""
    meta_path = path + ".json"
    if not os.path.exists(meta_path):
        return {}
    with open(meta_path) as f:
        return json.load(f)


def load(path, like):
    """Leaves of ``path`` into the structure of ``like``; shapes and dtypes must match."""
    want = _flat(like)
    with np.load(path, allow_pickle=False) as z:
        have = set(z.files)
        missing, extra = set(want) - have, have - set(want)
        if missing or extra:
            raise ValueError(f"{path}: checkpoint does not match the model: missing "
                             f"{sorted(missing)[:5]}, unexpected {sorted(extra)[:5]}")
        out = []
        for k, ref in want.items():
            a = z[k]
            if a.shape != ref.shape or a.dtype != ref.dtype:
                raise ValueError(f"{path}: {k}: expected {ref.dtype}{list(ref.shape)}, "
                                 f"found {a.dtype}{list(a.shape)}")
            out.append(jnp.asarray(a))
    return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(like), out), load_meta(path)
