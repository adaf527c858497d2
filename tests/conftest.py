import os
import shutil
import tempfile

# One BLAS thread: XLA's CPU QR (orthogonal init) otherwise oversubscribes a 2-core machine.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def pytest_configure(config):
    """One XLA compilation cache for the whole run, shared by the xdist workers (they inherit the
    variable): tests that build the same world or policy again load its programs, not recompile
    them. A fresh folder per run, so no test leans on an earlier run; removed at the end."""
    if hasattr(config, "workerinput") or "JAX_COMPILATION_CACHE_DIR" in os.environ:
        return
    config._xla_cache = tempfile.mkdtemp(prefix="lite-jax-xla-cache-")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = config._xla_cache


def pytest_unconfigure(config):
    if getattr(config, "_xla_cache", None):
        shutil.rmtree(config._xla_cache, ignore_errors=True)
