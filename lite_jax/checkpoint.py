"""Checkpoints without pickle: the pytree's leaves in an .npz (keyed by their tree paths) plus a
JSON file of metadata, each written atomically (temporary file, fsync, rename)."""
import json
import math
import os
import tempfile

import jax
import jax.numpy as jnp
import numpy as np

from envs.safe_yaml import cut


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
    try:
        with open(meta_path, "rb") as f:
            meta = json.loads(f.read(1 << 24))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as e:
        raise ValueError(f"{meta_path}: not JSON ({cut(str(e))})") from None
    if not isinstance(meta, dict):
        raise ValueError(f"{meta_path}: expected a JSON object")   # noqa: TRY004  (a file's content: ValueError)
    return meta


def first_nonfinite(tree):
    """The path (``jax.tree_util.keystr``) of the first floating leaf of ``tree`` holding a NaN or
    an inf, or None: a checkpoint, a bundle's tensors or an iteration's metrics ({name: float})."""
    for p, v in jax.tree_util.tree_flatten_with_path(tree)[0]:
        a = np.asarray(v)
        if a.dtype.kind in "fc" and not np.all(np.isfinite(a)):
            return jax.tree_util.keystr(p)
    return None


def npz_header(z, name):
    """(shape, dtype) of array ``name`` of an open NpzFile, read from its header only (no data)."""
    member = name if name in z.zip.namelist() else name + ".npy"
    with z.zip.open(member) as f:
        version = np.lib.format.read_magic(f)
        read = {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0}
        if version not in read:
            raise ValueError(f"{name}: .npy format version {version}; expected 1.0 or 2.0")
        shape, _, dtype = read[version](f)
    return shape, dtype


def open_npz(path):
    """np.load of an .npz without pickles; every failure (not a zip, truncated, ...) a ValueError."""
    try:
        return np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise
    except Exception as e:   # noqa: BLE001  (BadZipFile, EOFError, OSError, ValueError, ...)
        raise ValueError(f"{path}: not a readable .npz ({type(e).__name__}: {cut(str(e))})") from None


def npz_array(z, name, path, shape=None, dtype=None, max_bytes=1 << 31):
    """Array ``name`` of an open NpzFile, its header checked (against ``shape`` / ``dtype`` if
    given, and ``max_bytes``) before any data is read; ValueError naming the file and the array."""
    try:
        have_shape, have_dtype = npz_header(z, name)
    except Exception as e:   # noqa: BLE001  (a tampered zip member: any error of zipfile or numpy)
        raise ValueError(f"{path}: {name}: unreadable array header ({type(e).__name__}: {cut(str(e))})") from None
    if shape is not None and (tuple(have_shape) != tuple(shape) or have_dtype != dtype):
        raise ValueError(f"{path}: {name}: expected {dtype}{list(shape)}, found {have_dtype}{list(have_shape)}")
    if have_dtype.hasobject or math.prod(have_shape) * have_dtype.itemsize > max_bytes:
        raise ValueError(f"{path}: {name}: {have_dtype}{list(have_shape)}: expected a numeric array of at "
                         f"most {max_bytes:,} bytes")
    try:
        return z[name]
    except Exception as e:   # noqa: BLE001  (truncated or corrupt data: zlib, zipfile, numpy errors)
        raise ValueError(f"{path}: {name}: unreadable array data ({type(e).__name__}: {cut(str(e))})") from None


def load(path, like):
    """Leaves of ``path`` into the structure of ``like``; shapes and dtypes must match and every
    floating value be finite (ValueError naming the tensor)."""
    want = _flat(like)
    with open_npz(path) as z:
        have = set(z.files)
        missing, extra = set(want) - have, have - set(want)
        if missing or extra:
            raise ValueError(f"{path}: checkpoint does not match the model: missing "
                             f"{[cut(k) for k in sorted(missing)[:5]]}, "
                             f"unexpected {[cut(k) for k in sorted(extra)[:5]]}")
        out = []
        for k, ref in want.items():
            a = npz_array(z, k, path, ref.shape, ref.dtype)
            if first_nonfinite(a) is not None:
                raise ValueError(f"{path}: tensor {k}: non-finite values (NaN or inf): the checkpoint is "
                                 "corrupt or its training diverged")
            out.append(jnp.asarray(a))
    return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(like), out), load_meta(path)
