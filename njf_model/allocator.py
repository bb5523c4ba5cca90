"""Keep the memory of freed tensors in the process, so the next batch reuses it.

torch on the CPU takes each tensor from the C library's malloc. glibc serves large blocks with
fresh pages from the kernel and hands freed memory back as soon as a few MB lie free at the top
of its heap, so a batch whose activations are tens of MB faults in every page again on every
layer: rendering one 128x96 image 4096 rays at a time took 0.8-2.1 million page faults, half its time
(docs/benchmarks.md, "Page faults"). Raising glibc's two thresholds keeps blocks up to 32 MB in
the heap and freed memory in the process. The peak memory is what it was; the resident size
stops shrinking after a peak.

`njf` sets this when it starts; a program that uses the API directly can call
:func:`keep_freed_memory` itself. Elsewhere than glibc (macOS, musl) it does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools

# mallopt's parameters (glibc's malloc.h).
M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
MMAP_THRESHOLD_BYTES = 32 << 20  # glibc's largest: blocks above it are always mapped afresh
TRIM_THRESHOLD_BYTES = 1 << 30


@functools.cache
def keep_freed_memory() -> bool:
    """Raise glibc's mmap and trim thresholds for this process; True when they were set."""
    name = ctypes.util.find_library("c")
    if name is None:
        return False
    try:
        mallopt = ctypes.CDLL(name).mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    return bool(mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES)) and bool(mallopt(M_TRIM_THRESHOLD,
                                                                                   TRIM_THRESHOLD_BYTES))
