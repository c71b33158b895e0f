"""The one place a sweep worker's process is tuned: library calls change no process-wide state.

init_worker() runs once per worker process (the process pool's initializer; for Dask, at the start
of each task, as a task's thread is not the process's main thread) and again cheaply after that:
- kernels run single-threaded (numba's thread count is per thread; OpenCV's per process): the
  sweep runs one worker per core;
- the worker keeps the memory of dropped TSDF volumes for the next (recon.memory.VOLUMES): memory
  fresh from the OS costs a page fault per page, and a group's forks copy whole volumes;
- glibc keeps freed per-frame arrays for the next frame, also under Dask's
  MALLOC_TRIM_THRESHOLD_ (memory.keep_freed_heap_memory).
"""

from __future__ import annotations

import functools

# up to twice the 2 mm volumes of a group of four, which its next recording needs again
VOLUME_MEMORY_KEPT_BYTES = 2 * 2**30


@functools.cache
def _tune_process() -> None:
    import cv2

    from shelfscan.recon import memory

    cv2.setNumThreads(1)
    memory.VOLUMES.max_free_bytes = VOLUME_MEMORY_KEPT_BYTES
    memory.keep_freed_heap_memory()


def init_worker() -> None:
    import numba

    _tune_process()
    numba.set_num_threads(1)


_PR_SET_PDEATHSIG = 1  # linux/prctl.h


def init_pool_worker() -> None:
    """init_worker for the local process pool's workers, which also end with the sweep: Linux sends
    them SIGKILL when the process that started them dies (a kill -9 of the sweep leaves no orphan
    computing on)."""
    import ctypes
    import ctypes.util
    import signal

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
    except (OSError, AttributeError):
        pass  # not Linux: the pool's own shutdown still ends them with a clean exit
    init_worker()
