"""`host_memory.keep_freed_memory`: glibc's malloc keeps large freed blocks in the process.

Each case runs in a fresh interpreter (the allocator's thresholds are process-wide, and a
fresh process has glibc's defaults), which allocates and frees a 64 MiB block with `malloc`
itself and reports `mallinfo2`: where the block came from (mmap or the heap) and whether its
memory stayed in the process after `free`.
"""

from __future__ import annotations

import ctypes
import json
import os
import platform
import subprocess
import sys

import pytest

from jaxcaustics import host_memory

GLIBC = platform.system() == "Linux" and platform.libc_ver()[0] == "glibc"
MALLINFO2 = GLIBC and hasattr(ctypes.CDLL("libc.so.6"), "mallinfo2")  # glibc >= 2.33

PROBE = r"""
import ctypes, json, sys
from jaxcaustics import host_memory

class Info(ctypes.Structure):  # struct mallinfo2 (glibc >= 2.33)
    _fields_ = [(name, ctypes.c_size_t) for name in (
        "arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks",
        "fordblks", "keepcost")]

libc = ctypes.CDLL("libc.so.6")
libc.mallinfo2.restype = Info
libc.malloc.restype = ctypes.c_void_p
libc.free.argtypes = [ctypes.c_void_p]
kept = host_memory.keep_freed_memory() if sys.argv[1] == "keep" else None
size = 64 << 20
before = libc.mallinfo2()
block = libc.malloc(size)
ctypes.memset(block, 1, size)  # touch every page
during = libc.mallinfo2()
libc.free(block)
after = libc.mallinfo2()
print(json.dumps(dict(
    kept=kept,
    mmapped=during.hblkhd - before.hblkhd,        # bytes the block added to mmapped memory
    heap_free_after=after.fordblks + after.keepcost,  # free bytes still held by the heap
)))
"""


def _probe(mode: str, **env):
    # (glibc's own MALLOC_* / GLIBC_TUNABLES settings would change the defaults under test.)
    environ = {k: v for k, v in os.environ.items()
               if k != host_memory.OPT_OUT and not k.startswith(("MALLOC_", "GLIBC_TUNABLES"))}
    environ.update(env)
    out = subprocess.run([sys.executable, "-c", PROBE, mode], env=environ, capture_output=True,
                         text=True, timeout=120, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(not MALLINFO2, reason="glibc >= 2.33's malloc and mallinfo2 (other C libraries: nothing to set)")
def test_glibc_keeps_a_freed_64_mib_block_only_when_asked():
    size = 64 << 20
    default = _probe("default")
    assert default["mmapped"] >= size  # glibc's default: mmapped, and unmapped on free
    assert default["heap_free_after"] < size
    kept = _probe("keep")
    assert kept["kept"] is True
    assert kept["mmapped"] == 0  # from the heap ...
    assert kept["heap_free_after"] >= size  # ... and still there after free
    opted_out = _probe("keep", **{host_memory.OPT_OUT: "1"})
    assert opted_out["kept"] is False
    assert opted_out["mmapped"] >= size


def test_other_c_libraries_change_nothing(monkeypatch):
    monkeypatch.delenv(host_memory.OPT_OUT, raising=False)
    monkeypatch.setattr(host_memory.platform, "libc_ver", lambda: ("", ""))
    assert host_memory._mallopt() is None
    assert host_memory.keep_freed_memory() is False
