"""Large arrays kept for reuse within a process (a sweep's worker allocates a TSDF volume per run and
per fork, run after run, of a few sizes).

Memory fresh from the OS costs a page fault per page on first write: measured in a sweep worker,
copying the 2 mm volume (157 + 78 MB) into new memory took 0.62-0.72 s, into memory already mapped
0.04 s. Off by default (max_free_bytes 0: plain np.empty), so a long-lived process (the live node)
does not hold the memory of volumes it dropped; the sweep's workers switch it on.
"""

from __future__ import annotations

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


VOLUMES = ArrayPool()  # TsdfVolume's TSDF and weight arrays
