"""Keep freed host memory in the process (glibc's malloc), for the command line and examples.

XLA:CPU allocates every program's temporaries and outputs afresh on each call. Under glibc's
default thresholds, blocks above a few MiB (and XLA packs all of a program's temporaries into
one block) are `mmap`ed and unmapped again when freed, so every call faults its pages back in,
and the kernel zeroes them: at Renou's size (512² water → 1536² floor map) a floor map took
2–2.5× as long as with the memory kept (29–37 against 10.5–14 ms, and on a slower hour of the
same shared machine 40–48 against 20–22 ms; fresh processes alternating; `jaxcaustics bench
renou` measures it side by side). `keep_freed_memory()` raises
`M_MMAP_THRESHOLD` to `MMAP_THRESHOLD` (blocks up to 1 GiB come from malloc's heaps),
`M_TRIM_THRESHOLD` to its maximum (freed heap memory is not handed back to the kernel) and
`M_TOP_PAD` to `TOP_PAD` (XLA's worker threads allocate from their own arenas, whose 64 MiB
heaps glibc unmaps whole when they empty unless the pad keeps them: without it about a third
of the calls at Renou's size still faulted their pages in), which is what allocators such as
tcmalloc and jemalloc do by default. The price: the process keeps its peak heap resident until
it exits.

Like `compile_cache`, the library changes nothing at import: only the `jaxcaustics` command's
`main` and the example scripts call this (set `JAXCAUSTICS_RETURN_FREED_MEMORY=1` to opt out).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import platform

OPT_OUT = "JAXCAUSTICS_RETURN_FREED_MEMORY"
"""Environment variable: set to anything but `""`/`"0"` to keep glibc's defaults."""

MMAP_THRESHOLD = 1 << 30
"""Blocks of at least this many bytes are still `mmap`ed (and returned when freed)."""

TRIM_THRESHOLD = (1 << 31) - 1
"""The largest `M_TRIM_THRESHOLD` (`mallopt` takes an `int`)."""

TOP_PAD = 64 << 20
"""`M_TOP_PAD`: the size of a thread arena's heap (`HEAP_MAX_SIZE` on 64-bit glibc)."""

_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_THRESHOLD = -1, -2, -3  # <malloc.h>


def _mallopt():
    """glibc's `mallopt`, or `None` on another C library (musl, macOS, Windows)."""
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return None
    try:
        return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").mallopt
    except (OSError, AttributeError):
        return None


def keep_freed_memory() -> bool:
    """Set glibc's malloc to keep freed memory (see the module docstring).

    **Returns:** whether it did: `False` where the C library is not glibc, or where
    `JAXCAUSTICS_RETURN_FREED_MEMORY` opts out (then nothing changes).
    """
    if os.environ.get(OPT_OUT, "") not in ("", "0"):
        return False
    mallopt = _mallopt()
    if mallopt is None:
        return False
    settings = ((_M_MMAP_THRESHOLD, MMAP_THRESHOLD), (_M_TRIM_THRESHOLD, TRIM_THRESHOLD), (_M_TOP_PAD, TOP_PAD))
    return all([bool(mallopt(option, value)) for option, value in settings])
