"""Process-wide allocator tuning for the command-line runs (not applied on import: a library
user keeps the process as it was)."""
import os
import sys


def keep_freed_memory() -> None:
    """Every step makes temporaries of one value per point (tens of MB each). glibc maps each
    of them fresh from the kernel and unmaps it when freed, so the kernel zeroes every page
    again: a third of a second of system time per million points. Arrays up to 32 MB come
    from the heap instead, and the freed heap is kept for the next step (the peak memory is
    unchanged). The threads (background steps, KD-tree workers, the LAZ codec) use the same
    heap: an arena of their own gives its freed pages back to the kernel, which zeroes them
    again on the next use. Only on glibc, and not when the user tunes malloc through its
    variables."""
    if not sys.platform.startswith("linux") or any(k.startswith("MALLOC_") for k in os.environ):
        return
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6")
        M_TRIM_THRESHOLD, M_TOP_PAD, M_MMAP_THRESHOLD, M_ARENA_MAX = -1, -2, -3, -8
        libc.mallopt(M_MMAP_THRESHOLD, 32 << 20)  # glibc's largest allowed threshold
        libc.mallopt(M_TRIM_THRESHOLD, 1 << 30)
        libc.mallopt(M_TOP_PAD, 256 << 20)
        libc.mallopt(M_ARENA_MAX, 1)
    except (OSError, AttributeError):  # not glibc
        pass
