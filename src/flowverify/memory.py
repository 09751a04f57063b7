"""The C allocator's settings for CPU inference (glibc only).

The networks allocate and free tensors of a few MiB to tens of MiB at every layer. glibc serves
allocations above a dynamic threshold (128 KiB at start) with fresh ``mmap`` pages and gives freed
memory back to the system early, so every forward pass faults its activations in anew: on this
project's 2-core machine that cost a quarter of the detector's time per image and 8 % of
FlowVerify's (``benchmarks/bench_allocator.py``: ``FLOWVERIFY_MALLOC=0`` against the default,
alternating in one run). :func:`tune_allocator` keeps allocations up to 32 MiB (glibc's
largest threshold) on the heap and up to 1 GiB of freed heap for reuse. The cost is memory kept,
not used: the process's resident size stays near its peak (3 % more in that run).

``FLOWVERIFY_MALLOC=0`` in the environment leaves the allocator as it is. Elsewhere than glibc
(macOS, musl) nothing is changed.
"""

from __future__ import annotations

import ctypes
import functools
import os
import platform
import resource

MMAP_THRESHOLD = 32 << 20  # glibc's maximum (DEFAULT_MMAP_THRESHOLD_MAX on 64-bit)
TRIM_THRESHOLD = 1 << 30
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # malloc.h


@functools.cache
def tune_allocator() -> bool:
    """Apply the settings above once per process (the models call it when built); returns
    whether they are in effect."""
    if os.environ.get("FLOWVERIFY_MALLOC", "1") == "0" or platform.libc_ver()[0] != "glibc":
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return False
    ok = libc.mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD) == 1
    return libc.mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD) == 1 and ok


def peak_mb() -> float:
    """Peak resident memory of this process and of its (forked) children, the larger, MB."""
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    kids = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return max(own, kids) / 1024
