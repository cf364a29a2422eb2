"""Keep freed memory in the process: the C allocator's thresholds for large arrays.

glibc's malloc gives arrays above its mmap threshold (128 kB, raised on the fly up to a few MB
as large blocks are freed) their own pages and returns them to the kernel when they are freed,
and it trims the heap's free top above twice that threshold.  The reconstruction allocates
temporaries of 5–20 MB at 192² in every inner iteration (coil images of the subspace
convolution, FFT buffers), so every one of them is mapped, zero-filled page by page on first
touch and unmapped again: measured on the thesis protocol at 192², 6 Gauss–Newton steps, one
rank, 1.9–2.9 million page faults and 17 s of kernel time in a 73–81 s run; with the settings
below 0.17 million and 2.7 s in 60 s (docs/scaling.md, ``python bench/allocator.py``).

:func:`keep_freed_memory` raises the mmap threshold to :data:`MMAP_THRESHOLD`, the trim
threshold to :data:`TRIM_THRESHOLD` and the top pad to :data:`TOP_PAD`, so such arrays come
from the heap and their pages are reused.  The price: freed memory stays with the process
until it ends (every reconstruction is a process of its own, the watched-folder service's
included), so the peak resident memory grows a little (192² defaults: 1 rank 2.25 → 2.58 GB, 2 ranks 1.56–1.61 → 1.67–1.69 GB per
rank).

Nothing is changed when the C library is not glibc, when the user tuned malloc through its
environment variables, or with ``BLOCHMAP_ALLOCATOR=system``.
"""
from __future__ import annotations

import ctypes
import os

#: the environment variable that keeps the C library's own thresholds (value ``system``)
ALLOCATOR_ENV = "BLOCHMAP_ALLOCATOR"
#: arrays up to this size [bytes] come from the heap instead of pages of their own (1 GB: the
#: per-step NUFFT's coil images of all frames, 0.4 GB at 192², too; with 256 MB they were
#: mapped afresh every step and the 1-rank peak was 0.4 GB higher)
MMAP_THRESHOLD = 1 << 30
#: free memory at the heap's top is returned to the kernel above this size [bytes] (the
#: largest value mallopt takes)
TRIM_THRESHOLD = (1 << 31) - 1
#: extra memory [bytes] the heap grows by when it must grow (untouched pages cost nothing)
TOP_PAD = 256 << 20
#: the user's own malloc settings, which we leave alone
USER_SETTINGS = ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_", "MALLOC_TOP_PAD_",
                 "MALLOC_MMAP_MAX_")
_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_THRESHOLD = -1, -2, -3  # mallopt parameters (malloc.h)


def _glibc():
    """The process's C library if it has mallopt (glibc; musl's always refuses), else None.
    (``CDLL(None)``: the symbols already loaded; ``ctypes.util.find_library`` would cost 19 ms
    of start-up for running ldconfig.)"""
    try:
        libc = ctypes.CDLL(None)
        libc.mallopt  # noqa: B018  (AttributeError without it, e.g. macOS)
    except (OSError, AttributeError):
        return None
    return libc


def keep_freed_memory(environ=os.environ) -> bool:
    """Raise glibc's mmap and trim thresholds and top pad (module docstring); True if set."""
    if environ.get(ALLOCATOR_ENV, "").strip().lower() == "system":
        return False
    if any(name in environ for name in USER_SETTINGS) or "glibc.malloc" in environ.get(
            "GLIBC_TUNABLES", ""):
        return False
    libc = _glibc()
    if libc is None:
        return False
    return bool(libc.mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)
                and libc.mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD)
                and libc.mallopt(_M_TOP_PAD, TOP_PAD))
