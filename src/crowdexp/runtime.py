"""Process-wide settings that every command shares: torch threads and the memory allocator."""

from __future__ import annotations

import ctypes
import sys

import torch

DEFAULT_THREADS = 1  # torch intra-op threads; train, evaluate, bench and baselines alike
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc mallopt parameters (malloc.h)
_KEEP_BYTES = 1 << 30


def configure(threads: int = DEFAULT_THREADS) -> None:
    """Set torch's intra-op threads and keep freed memory for reuse (see below)."""
    torch.set_num_threads(threads)
    keep_freed_memory()


def keep_freed_memory() -> bool:
    """Serve large tensors from glibc's heap instead of fresh ``mmap`` regions.

    By default glibc maps every allocation above a (dynamic) threshold afresh and unmaps it when
    freed, so each new multi-MB activation tensor page-faults on first touch; in the PPO update
    that costs about 10 % of a minibatch. Raising the mmap and trim thresholds keeps freed memory
    in the heap for the next tensor of the same size (what jemalloc or tcmalloc would do). A
    no-op where the C library is not glibc; returns whether the setting took.
    """
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return False
    ok = libc.mallopt(_M_MMAP_THRESHOLD, _KEEP_BYTES) == 1
    return ok and libc.mallopt(_M_TRIM_THRESHOLD, 2 * _KEEP_BYTES) == 1
