"""Thread pinning for the PyTorch peers (bench/torch_*.py).

torch.set_num_threads(n) sets PyTorch's intra-op pool only: Debian's torch does its matrix products in OpenBLAS,
whose own thread pool is sized from OPENBLAS_NUM_THREADS (or OMP_NUM_THREADS, else every core) when the library
is loaded. A peer that calls torch.set_num_threads(1) alone still multiplies on every core. So each peer calls
pin_threads(n) BEFORE it imports torch (the variables are read when the libraries load), then check(torch, n)
after, which reads the thread counts back from PyTorch and from the loaded OpenBLAS (through threadpoolctl when
it is installed, else through OpenBLAS's own openblas_get_num_threads) and stops the script when any differs
from n. The peers print the counts they checked.
"""
import ctypes
import os
import sys

_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "GOTO_NUM_THREADS")


def threads_from_argv(default=1):
    """The value of --threads N / --threads=N in sys.argv (before argparse runs), else default."""
    argv = sys.argv[1:]
    for i, a in enumerate(argv):
        if a == "--threads" and i + 1 < len(argv):
            return int(argv[i + 1])
        if a.startswith("--threads="):
            return int(a.split("=", 1)[1])
    return default


_pinned = None


def pin_threads(n):
    """Sets every BLAS/OpenMP thread variable to n; must run before torch (or numpy) is imported (a second call
    with the same n, from a peer that imports another, does nothing)."""
    global _pinned
    if _pinned == n:
        return n
    if n < 1:
        raise SystemExit(f"torch_threads: thread count must be >= 1, got {n}")
    loaded = [m for m in ("torch", "numpy") if m in sys.modules]
    if loaded:
        raise SystemExit(f"torch_threads: pin_threads must run before importing {', '.join(loaded)}")
    for v in _VARS:
        os.environ[v] = str(n)
    _pinned = n
    return n


def _openblas_threads():
    """[(library path, threads)] of every OpenBLAS loaded in this process."""
    try:
        from threadpoolctl import threadpool_info  # optional
        return [(i.get("filepath", "?"), int(i["num_threads"])) for i in threadpool_info()
                if i.get("internal_api") == "openblas"]
    except ImportError:
        pass
    found = []
    with open("/proc/self/maps") as maps:
        paths = sorted({line.split()[-1] for line in maps if "openblas" in line.split()[-1].lower()})
    for p in paths:
        try:
            lib = ctypes.CDLL(p)
            f = lib.openblas_get_num_threads
        except (OSError, AttributeError):
            continue
        f.restype = ctypes.c_int
        found.append((p, f()))
    return found


def check(torch, n):
    """Sets torch's pools to n, checks torch and every loaded OpenBLAS report n, and returns a line saying so."""
    torch.set_num_threads(n)
    if torch.get_num_threads() != n:
        raise SystemExit(f"torch_threads: torch reports {torch.get_num_threads()} threads, wanted {n}")
    torch.zeros(64, 64) @ torch.zeros(64, 64)  # a product, so that the BLAS library is loaded and initialised
    blas = _openblas_threads()
    bad = [(p, t) for p, t in blas if t != n]
    if bad:
        raise SystemExit(f"torch_threads: OpenBLAS runs {bad[0][1]} threads ({bad[0][0]}), wanted {n}")
    names = ", ".join(f"{os.path.basename(p)} {t}" for p, t in blas) or "no OpenBLAS loaded"
    return (f"threads: torch {torch.get_num_threads()}, interop {torch.get_num_interop_threads()}, {names}, "
            f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}, "
            f"OPENBLAS_CORETYPE={os.environ.get('OPENBLAS_CORETYPE', '(unset)')}")
