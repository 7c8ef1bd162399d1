"""glibc's allocator, set so that the memory of large bodies goes back to the OS once they are freed.

glibc serves a large allocation with mmap and unmaps it on free, but each time it frees such a block it raises its
threshold to that block's size (up to 32 MiB). After a few multi-megabyte bodies (a hostile peer's 15 MB Zenoh
message, say), buffers of that size come from the heap arenas of whichever thread allocated them (Zenoh's, the
batcher's) and stay resident, fragmented, as do the 64 KiB receive batches Zenoh allocates beyond its pool while it
reassembles a large message: RSS steps up now and then under the same repeated traffic
(``python -m bench.zenoh_hostile``). A fixed threshold below both keeps every such block on mmap.
"""

from __future__ import annotations

import ctypes
import os
import platform

M_MMAP_THRESHOLD = -3  # glibc's mallopt parameter
LARGE_BYTES = 32 * 1024  # below Zenoh's 64 KiB receive batches, which otherwise stay in the heap once freed


def return_large_blocks_to_the_os() -> bool:
    """Fix glibc's mmap threshold at :data:`LARGE_BYTES`; False where the allocator is not glibc's or the
    process was started with its own ``MALLOC_MMAP_THRESHOLD_``."""
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc" or "MALLOC_MMAP_THRESHOLD_" in os.environ:
        return False
    return bool(ctypes.CDLL(None).mallopt(M_MMAP_THRESHOLD, LARGE_BYTES))
