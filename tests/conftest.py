import os

# One BLAS thread: XLA's CPU QR (orthogonal init) otherwise oversubscribes a 2-core machine.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
