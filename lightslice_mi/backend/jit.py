"""Dr.Jit settings that have no Python binding (imports drjit: not for the libLLVM selection)."""

from __future__ import annotations

import ctypes
import os
from collections.abc import Iterator
from contextlib import contextmanager

import drjit as dr


def set_llvm_block_size(size: int) -> int | None:
    """Set Dr.Jit's LLVM work-block size (lanes per parallel task); return the old one, None if unknown.

    A kernel with hundreds of loop iterations per lane (lightcuts' cut search): with the default
    block of 16384 lanes an image of 160 x 90 gather points would run on one thread. The setter is a
    C++ entry point without a Python binding, reached through ctypes; if it is missing nothing changes.
    """
    try:
        lib = ctypes.CDLL(os.path.join(os.path.dirname(dr.__file__), "libdrjit-core.so"))
        getter = lib._Z19jit_llvm_block_sizev
        getter.restype = ctypes.c_uint32
        old = int(getter())
        lib._Z23jit_llvm_set_block_sizej(ctypes.c_uint32(size))
        return old
    except (OSError, AttributeError):
        return None


#: Lanes per parallel task for kernels whose lanes loop for different lengths (lists per group or
#: gather point): many small tasks, so that the two threads finish together.
UNEVEN_LOOP_BLOCK = 1024


@contextmanager
def llvm_block_size(size: int) -> Iterator[None]:
    """:func:`set_llvm_block_size` for the duration of a ``with`` block."""
    old = set_llvm_block_size(size)
    try:
        yield
    finally:
        if old is not None:
            set_llvm_block_size(old)


def release_memory() -> None:
    """Return Dr.Jit's cached device allocations to the system (between the stages of a render).

    Freed arrays stay in Dr.Jit's allocation cache, which serves only requests of the same size class:
    without a release the resident peak is the sum of every stage's own peak, not their maximum.
    """
    dr.sync_thread()
    dr.flush_malloc_cache()
