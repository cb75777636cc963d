"""glibc malloc thresholds that keep freed tensor memory mapped (torch on CPU).

PyTorch's CPU allocator is plain malloc. glibc serves a block above its mmap threshold with
fresh mmap'd pages and hands the top of its heap back to the kernel above its trim threshold.
Both thresholds start low (128 KiB) and the mmap one only rises as big blocks are freed, so
training steps and batched decisions, whose temporaries are a few hundred KiB to a few MiB
(one 256-row float32 activation of width 256 is 256 KiB), map and zero fresh pages over and
over: thousands of page faults per step. Fixed thresholds keep those pages in the heap, so
the next step reuses them.

Page faults per update on this project's machine (`ru_minflt`, float32, one thread, after 10
warm-up updates), glibc's defaults -> these thresholds: DiDrive at batch 1024 stage 1 4,557 ->
32, stage 2 (16 critics) 2,893 -> 0; CQL 4,467 -> 94 and IQL 163 -> 8 at batch 256. glibc's
own threshold adapts only as big blocks are freed, so early steps fault most: after 3 warm-up
updates, stage 2 faulted 22,573 times per update (docs/notes/baselines-q.md, "Round 3").

`MALLOC_ENV` sets the same thresholds for processes started later (Ray workers: glibc reads
it at start-up, see `raycluster.WORKER_ENV`); `keep_freed_memory` sets them in the running
process (the `didrive` command). Other C libraries ignore both. Whether they buy speed, not
only fewer faults, is `didrive bench allocator`'s question (docs/notes/devices.md).
"""

from __future__ import annotations

import ctypes
import functools
import os

MMAP_THRESHOLD = 256 * 1024**2
"""Blocks at least this big still get their own mapping (datasets, not per-step temporaries)."""
TRIM_THRESHOLD = 1024**3
"""Free memory at the heap's top kept before glibc returns it to the kernel."""
MALLOC_ENV = {
    "MALLOC_MMAP_THRESHOLD_": str(MMAP_THRESHOLD),
    "MALLOC_TRIM_THRESHOLD_": str(TRIM_THRESHOLD),
}
_M_TRIM_THRESHOLD = -1  # glibc <malloc.h>
_M_MMAP_THRESHOLD = -3


@functools.cache
def keep_freed_memory() -> bool:
    """Fix both thresholds in this process; True when the C library is glibc and took them.

    Thresholds the environment already sets (MALLOC_ENV's names) are the user's: left alone.
    """
    if any(key in os.environ for key in MALLOC_ENV):
        return False
    try:
        libc = ctypes.CDLL(None)  # the symbols the interpreter is linked with: its C library
        libc.gnu_get_libc_version  # noqa: B018 (glibc only; musl's mallopt does nothing)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    took_mmap = mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD) == 1
    took_trim = mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD) == 1
    return took_mmap and took_trim
