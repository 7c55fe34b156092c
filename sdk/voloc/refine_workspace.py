"""Scratch memory for :func:`voloc.qpc.refine`, kept between calls, one workspace per thread."""

from __future__ import annotations

import threading

import numpy as np


class Workspace:
    """Scratch memory that outlives a :func:`voloc.qpc.refine` call, one per thread (:func:`workspace`).

    A refine of a 20k-point cloud goes through about 30 MB of temporaries. Allocated afresh on every call, glibc
    serves the big ones by ``mmap`` or hands them back to the system when the top of its heap is freed, and the
    kernel zero-fills every page again on its first touch: thousands of page faults per call (7-13 ms at 20k
    points). Kept here and overwritten instead, they cost nothing after the first call, and no process-wide
    allocator setting is touched.

    ``array(name, shape, dtype)`` is a view of the byte buffer ``name`` (grown, with 25 % headroom, when too
    small); its contents are whatever the last user left. Temporaries whose lifetimes do not overlap share a name
    (whatever their dtypes), which keeps the memory touched per call, and so the cache misses, down. A buffer that
    would take the workspace beyond ``max_bytes`` is not kept (allocated afresh each time), so one huge cloud
    does not pin its memory.
    """

    def __init__(self, max_bytes: int):
        self.max_bytes = int(max_bytes)
        self._buffers: dict[str, np.ndarray] = {}
        self._ranges: dict[str, np.ndarray] = {}

    @property
    def nbytes(self) -> int:
        return sum(b.nbytes for b in self._buffers.values()) + sum(r.nbytes for r in self._ranges.values())

    def array(self, name: str, shape, dtype) -> np.ndarray:
        dtype = np.dtype(dtype)
        shape = (int(shape),) if np.ndim(shape) == 0 else tuple(int(s) for s in shape)
        nbytes = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
        buf = self._buffers.get(name)
        if buf is None or len(buf) < nbytes:
            grown = nbytes + nbytes // 4 + 4096
            if self.nbytes - (len(buf) if buf is not None else 0) + grown > self.max_bytes:
                return np.empty(shape, dtype=dtype)
            self._buffers[name] = buf = np.empty(grown, dtype=np.uint8)
        return buf[:nbytes].view(dtype).reshape(shape)

    def arange(self, n: int, dtype=np.intp) -> np.ndarray:
        """``np.arange(n, dtype=dtype)`` (read-only), from a cached longer range."""
        dtype = np.dtype(dtype)
        r = self._ranges.get(dtype.str)
        if r is None or len(r) < n:
            r = np.arange(n + n // 4 + 64, dtype=dtype)
            r.flags.writeable = False
            if self.nbytes + r.nbytes > self.max_bytes:
                return r[:n]
            self._ranges[dtype.str] = r
        return r[:n]

    def clear(self) -> None:
        self._buffers.clear()
        self._ranges.clear()



_WORKSPACE_MAX_BYTES = 160 << 20  # about 1.3 KB per point: clouds up to ~120k points keep all their buffers
_local = threading.local()


def workspace() -> Workspace:
    """The calling thread's workspace (created on first use)."""
    ws = getattr(_local, "workspace", None)
    if ws is None:
        ws = _local.workspace = Workspace(_WORKSPACE_MAX_BYTES)
    return ws


def release_workspace() -> None:
    """Free the calling thread's refine scratch memory (:func:`voloc.qpc.refine` keeps it between calls, sized by
    the largest cloud refined so far, so that later calls cause no page faults)."""
    ws = getattr(_local, "workspace", None)
    if ws is not None:
        ws.clear()
