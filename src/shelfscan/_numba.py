"""The one place numba flags live. Kernels stay single-threaded: the sweep runs one worker per core."""

NJIT_OPTIONS = {"cache": True, "nogil": True, "fastmath": False, "error_model": "numpy"}
# The simulator's renderer is not a product kernel; it may use both cores.
NJIT_PARALLEL_OPTIONS = {**NJIT_OPTIONS, "parallel": True}
