"""Large arrays kept for reuse within a process (a sweep's worker allocates a TSDF volume per run and
per fork, run after run, of a few sizes).

Memory fresh from the OS costs a page fault per page on first write, which made copying a 2 mm
volume into new memory an order of magnitude slower than into memory already mapped
(bench/results/design-measurements.md). Off by default (max_free_bytes 0: plain np.empty), so a
long-lived process (the live node) does not hold the memory of volumes it dropped; the sweep's
workers switch it on (sweep.worker). They also let glibc keep smaller freed arrays for reuse
(keep_freed_heap_memory), up to 256 MiB before it trims.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

import numpy as np


class ArrayPool:
    """np.empty that hands out an earlier array of the same shape and dtype once nothing else refers
    to it (CPython's reference count: the pool's list and the call's argument only). Making a new
    array first drops the oldest free ones until they and it come to at most max_free_bytes."""

    def __init__(self, max_free_bytes: int = 0) -> None:
        self.max_free_bytes = max_free_bytes
        self._arrays: list[np.ndarray] = []

    def _is_free(self, n: int) -> bool:
        return sys.getrefcount(self._arrays[n]) <= 2  # the list's reference and getrefcount's argument

    def empty(self, shape: tuple[int, ...], dtype) -> np.ndarray:
        """A C-ordered array of that shape and dtype, contents undefined (as np.empty)."""
        dtype, shape = np.dtype(dtype), tuple(int(n) for n in shape)
        if self.max_free_bytes <= 0:
            self._arrays.clear()
            return np.empty(shape, dtype)
        for n in range(len(self._arrays)):
            if self._arrays[n].shape == shape and self._arrays[n].dtype == dtype and self._is_free(n):
                self._arrays.append(self._arrays.pop(n))  # most recently used last
                return self._arrays[-1]
        self._trim(self.max_free_bytes - dtype.itemsize * int(np.prod(shape)))
        self._arrays.append(np.empty(shape, dtype))
        return self._arrays[-1]

    def _trim(self, max_free_bytes: int) -> None:
        free = [n for n in range(len(self._arrays)) if self._is_free(n)]
        excess = sum(self._arrays[n].nbytes for n in free) - max_free_bytes
        drop = set()
        for n in free:  # oldest first
            if excess <= 0:
                break
            drop.add(n)
            excess -= self._arrays[n].nbytes
        self._arrays = [a for n, a in enumerate(self._arrays) if n not in drop]

    @property
    def free_bytes(self) -> int:
        return sum(self._arrays[n].nbytes for n in range(len(self._arrays)) if self._is_free(n))


VOLUMES = ArrayPool()  # dense copies of TsdfVolume (the projection's); sweep.worker sets how much it keeps


# glibc's mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
HEAP_MMAP_THRESHOLD_BYTES = 32 * 2**20  # glibc's largest: allocations below it come from the heap
HEAP_TRIM_THRESHOLD_BYTES = 256 * 2**20


def keep_freed_heap_memory() -> bool:
    """Let glibc keep freed memory below 32 MiB for the next allocation instead of returning it to
    the system at once. Dask's workers start with MALLOC_TRIM_THRESHOLD_=65536, which also pins
    the mmap threshold at 128 KiB: every per-frame array above that (ICP's reduction buffers, the
    raycast's maps) was then mapped fresh and paid its page faults on every call. Returns
    whether glibc took the setting (False elsewhere: nothing changes)."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        return bool(libc.mallopt(_M_MMAP_THRESHOLD, HEAP_MMAP_THRESHOLD_BYTES)) and bool(
            libc.mallopt(_M_TRIM_THRESHOLD, HEAP_TRIM_THRESHOLD_BYTES)
        )
    except (OSError, AttributeError):
        return False
