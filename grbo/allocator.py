"""glibc allocator settings for large, short-lived tensors (CPU runs).

PyTorch's CPU tensors come from ``malloc``. glibc serves blocks above its mmap threshold (128 KB,
raised dynamically up to 32 MB) by fresh ``mmap`` calls and returns memory above its trim
threshold to the system on every ``free``, so each step's multi-MB intermediates (edge
embeddings, gathered keys) are page-faulted in again each time: measured, a relative-embedding
pass over 120k edges 97 -> 56 ms and 32 x 16 real-scene rollouts 2-8% faster (three
measurements) with both thresholds raised. ``tune_malloc`` raises them once (grbo calls it on import); freed memory then
stays in the process for reuse, so resident memory stays near its peak instead of shrinking.
Set ``GRBO_MALLOC_TUNE=0`` to keep glibc's defaults.
"""

from __future__ import annotations

import ctypes
import os
import sys

M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # mallopt parameters (malloc.h)
THRESHOLD_BYTES = 1 << 30


def tune_malloc(threshold: int = THRESHOLD_BYTES) -> bool:
    """Raise glibc's mmap and trim thresholds to ``threshold`` bytes. Returns True when applied
    (Linux with glibc, not disabled by ``GRBO_MALLOC_TUNE=0``); a no-op elsewhere."""
    if os.environ.get("GRBO_MALLOC_TUNE", "1") == "0" or not sys.platform.startswith("linux"):
        return False
    try:
        mallopt = ctypes.CDLL("libc.so.6").mallopt  # glibc's soname (find_library would spawn ldconfig)
    except (OSError, AttributeError):  # not glibc (e.g. musl has no mallopt)
        return False
    value = ctypes.c_int(min(threshold, 2**31 - 1))
    return bool(mallopt(M_MMAP_THRESHOLD, value)) and bool(mallopt(M_TRIM_THRESHOLD, value))
