"""Keep freed memory in the process rather than handing it back to the OS after every large free.

TVB's forward makes a few tensors of megabytes per frame (at N = 30 the candidates and their
probabilities are 6 MB each). glibc's malloc returns such blocks to the kernel when they are
freed and asks for them again on the next frame, so every page of them page-faults anew. How
much that costs depends on how many such tensors a frame makes: for the shipped TVB at N = 50
about 5 to 10 % of the forward, for a leaner per-sample path at N = 100 about 17 %
(docs/benchmarks.md, "Model"). PyTorch's CPU performance guide suggests swapping in jemalloc or
tcmalloc for this reason; two mallopt calls get the same effect from glibc itself. Where the C
library is not glibc this does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util

_M_TRIM_THRESHOLD = -1   # glibc <malloc.h>: free memory at the heap's top kept before trimming
_M_MMAP_THRESHOLD = -3   # glibc <malloc.h>: requests at least this large get their own mmap
_MMAP_THRESHOLD_MAX = 32 * 2**20   # glibc's ceiling for the mmap threshold on 64-bit systems


def keep_freed_memory(trim_bytes: int = 512 * 2**20) -> bool:
    """Serve blocks up to 32 MiB from the heap and keep up to `trim_bytes` of freed memory; True if applied.

    Call it once at the start of a process that runs a model frame after frame. The cost is
    memory: up to `trim_bytes` that the process no longer uses stays mapped.
    """
    name = ctypes.util.find_library("c")
    if name is None:
        return False
    try:
        mallopt = ctypes.CDLL(name).mallopt
    except (OSError, AttributeError):   # no such library, or a C library without mallopt
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    return bool(mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD_MAX)) and bool(mallopt(_M_TRIM_THRESHOLD, trim_bytes))
