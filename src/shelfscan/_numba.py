"""The one place numba flags live. Kernels stay single-threaded: the sweep runs one worker per core."""

NJIT_OPTIONS = {"cache": True, "nogil": True, "fastmath": False, "error_model": "numpy"}
# The simulator's renderer is not a product kernel; it may use both cores.
NJIT_PARALLEL_OPTIONS = {**NJIT_OPTIONS, "parallel": True}
# Hot loops may reassociate and contract floating point (what lets LLVM vectorise a reduction: ICP
# 6.7 -> 4.4 ms a 640x480 level on one core) but keep NaN and infinity semantics: no "nnan"/"ninf",
# so the kernels' NaN = no-return checks still hold.
FAST_MATH = {"contract", "arcp", "reassoc", "nsz"}
NJIT_FAST_OPTIONS = {**NJIT_OPTIONS, "fastmath": FAST_MATH}
NJIT_FAST_PARALLEL_OPTIONS = {**NJIT_PARALLEL_OPTIONS, "fastmath": FAST_MATH}
