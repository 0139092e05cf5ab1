"""Process settings every entry point applies once (the CLI, the backends' workers, the benches):
`tune_process()`. Numbers are unchanged by either; only where memory and threads come from moves.

1. numpy's BLAS on one thread. numpy's OpenBLAS keeps its own threads busy-waiting for a while
   after each call, and on a 2-core machine they take the cores from torch's OpenMP threads: a
   ConvXformer forward pass right after the trajectory attack's Kalman smoother (small numpy
   matrix products) took 117 ms instead of 28 ms for 256 windows, and the attack's 2,880 predictor
   calls took 141 s; with one BLAS thread the whole phase took 77 s (the `default` profile, `none`,
   its bank cached). The project's numpy
   linear algebra is on matrices of a few rows, where a second thread buys nothing.

2. Freed memory kept in the process instead of handed back to the OS after every step.
A training step of a per-sample-gradient defense creates and frees tens of megabytes of per-example
tensors ((B, *shape) for every parameter: 64 x 1.7e5 floats for `pico`). glibc's malloc serves
blocks above its mmap threshold with fresh mappings and trims freed heap tops, so each step pays a
page fault for every 4 KiB it touches again; on the 2-core reference machine that was a third of a
DP-SGD step (bench/step_time.py, docs/architecture.md section 5). Raising the mmap threshold to
its ceiling and the trim threshold well above one step's working set makes the allocator reuse the
same pages. A no-op where the C library is not glibc.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import logging

from threadpoolctl import threadpool_info, threadpool_limits

log = logging.getLogger(__name__)
_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_THRESHOLD = -1, -2, -3  # <malloc.h>
MMAP_THRESHOLD = 32 * 2**20  # glibc's ceiling for M_MMAP_THRESHOLD on 64-bit systems
TRIM_THRESHOLD = 1 * 2**30
TOP_PAD = 64 * 2**20
_done = False


def keep_freed_memory() -> bool:
    """Tune glibc's malloc as above (once per process); False where that is not possible."""
    global _done
    if _done:
        return True
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError, TypeError):
        log.debug("no glibc mallopt here (%s); the allocator is left as it is", name)
        return False
    ok = all(mallopt(opt, val) == 1 for opt, val in (
        (_M_MMAP_THRESHOLD, MMAP_THRESHOLD), (_M_TRIM_THRESHOLD, TRIM_THRESHOLD), (_M_TOP_PAD, TOP_PAD)))
    _done = ok
    return ok


def single_threaded_numpy_blas() -> bool:
    """numpy's BLAS (OpenBLAS, not torch's) limited to one thread for the rest of the process;
    whether every BLAS pool the process loaded now has one thread."""
    threadpool_limits(limits=1, user_api="blas")
    return all(d["num_threads"] == 1 for d in threadpool_info() if d["user_api"] == "blas")


def tune_process() -> dict[str, bool]:
    """Both settings above; which of them hold now."""
    return {"numpy_blas_threads_1": single_threaded_numpy_blas(), "malloc_keeps_memory": keep_freed_memory()}
