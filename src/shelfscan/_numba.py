"""The one place numba flags live. The parallel kernels (prange) use numba's threads where a process
has them (the live node, a single reconstruct); a sweep worker sets one thread (sweep.worker), as
the sweep runs one worker per core."""

NJIT_OPTIONS = {"cache": True, "nogil": True, "fastmath": False, "error_model": "numpy"}
NJIT_PARALLEL_OPTIONS = {**NJIT_OPTIONS, "parallel": True}
# Hot loops may reassociate and contract floating point (what lets LLVM vectorise a reduction, as
# ICP's) but keep NaN and infinity semantics: no "nnan"/"ninf", so the kernels' NaN = no-return
# checks still hold.
FAST_MATH = {"contract", "arcp", "reassoc", "nsz"}
NJIT_FAST_OPTIONS = {**NJIT_OPTIONS, "fastmath": FAST_MATH}
NJIT_FAST_PARALLEL_OPTIONS = {**NJIT_PARALLEL_OPTIONS, "fastmath": FAST_MATH}
