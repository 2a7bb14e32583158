"""The supervisor's heap: glibc malloc set to give freed memory back (``mallopt``).

A run's preparation allocates and frees block-sized arrays (hundreds of kB to MB), an upload's
chunks many small objects.  glibc's defaults keep much of it: its mmap threshold rises to the size
of the largest mmapped chunk freed (up to 32 MB), after which such arrays come from the heap and a
heap with one live chunk at its top is not trimmed; and each thread that allocates gets an arena of
its own, so the supervisor's memory grows run after run with the defaults and stays flat with a
fixed threshold of 128 kB and one arena (``bench/trajectory_prep.py --lock-memory`` shows it).
The supervisor allocates nothing in a cycle, so the cost (an mmap and its
page faults per large array, threads sharing one arena's lock) is off the real-time path; the cycle
process is left with the defaults (it allocates nothing once warm).
"""

from __future__ import annotations

import ctypes
import ctypes.util

M_MMAP_THRESHOLD = -3        #: glibc <malloc.h>
M_ARENA_MAX = -8
MMAP_THRESHOLD_BYTES = 128 * 1024


def give_freed_memory_back(libc=None) -> bool:
    """A fixed mmap threshold of 128 kB and a single arena for this process (glibc's ``mallopt``);
    call it before any thread starts.  False where the C library has no ``mallopt`` (musl) or
    refuses (nothing changed then)."""
    if libc is None:
        name = ctypes.util.find_library("c")
        if name is None:
            return False
        libc = ctypes.CDLL(name)
    mallopt = getattr(libc, "mallopt", None)
    if mallopt is None:
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    return bool(mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES)) and bool(mallopt(M_ARENA_MAX, 1))
