"""glibc malloc settings that let each frame reuse the memory of the one before.

A frame's step allocates a few dozen tensors of 0.2-4 MB (pixel features, neighbourhood
blocks, the point convolution's layers) and frees them at its end. With glibc's defaults
each such block is a fresh ``mmap`` or a heap the allocator has just given back to the
kernel, so every frame pays a page fault per 4 KiB touched: on the 2-core dev machine
(KVM) the point convolution of 3071 points took 18 ms of CPU instead of 11. Serving
blocks under 32 MB (glibc's largest threshold) from the heap and keeping up to 256 MB
of freed heap removes that; the process keeps its peak working set instead of returning
it between frames.

Process-wide, so the programs call it (``fapc``, ``fapc-server``, the benchmarks), not
the library: a program embedding the segmenter may call :func:`keep_freed_memory` too.
"""

from __future__ import annotations

import ctypes
import logging
import sys

log = logging.getLogger(__name__)

M_TRIM_THRESHOLD = -1  # glibc's mallopt parameter numbers (malloc.h)
M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD_BYTES = 32 << 20  # blocks below are served from the heap (glibc's maximum)
TRIM_THRESHOLD_BYTES = 256 << 20  # freed heap kept at the top before giving it back


def keep_freed_memory() -> bool:
    """Apply the settings above; False (nothing changed) where the C library is not glibc."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return False
    done = bool(mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES)) and \
        bool(mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES))
    log.debug("malloc keeps freed memory: %s", done)
    return done
