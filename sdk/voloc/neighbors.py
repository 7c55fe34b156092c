"""Exact k-nearest-neighbour search in 3D without scipy: OpenCV's FLANN single k-d tree with an unbounded search.

FLANN's ``KDTREE_SINGLE`` index with ``checks=-1`` (``FLANN_CHECKS_UNLIMITED``) and ``eps=0`` visits every leaf
that could hold a closer point, so the answer is the exact k nearest neighbours (up to float32 rounding of the
coordinates and of tied distances), not an approximation. It ships with opencv-python-headless, one of the SDK's
runtime dependencies, and is single-threaded: on a 20k-point street cloud at K=21 it is about 2-3x faster than
scipy's ``cKDTree`` with ``workers=1``.

Coordinates are centred on their mean before the float32 conversion, so clouds far from the origin (a VO world
after kilometres of driving) keep their sub-millimetre resolution. Distances are Euclidean (not squared),
returned as float64 computed from the float32 squared distances (relative error about 1e-7).

For callers that run many queries of the same size (:func:`voloc.qpc.refine`), the index can be built from
coordinate columns (3, N) into a given float32 buffer and :meth:`NeighborIndex.query_self_sq` can write FLANN's
answer into given arrays: a 20k-point, 21-neighbour query returns 3.4 MB, which would otherwise be fresh pages,
page-faulted in on every call.

A big query can be split between threads (``threads`` > 1): FLANN's search is single-threaded but OpenCV lets go
of Python's GIL while it runs, and searches of the same tree do not interfere, so row blocks searched on separate
cores give the same answer, bit for bit, in about 1 / threads of the time (the search alone, 20k points, K=21:
31 -> 20 ms on two cores of this machine). A query is split only where each thread's share is at least 2048 rows
(below that the hand-over costs more than it saves); the rows are cut into up to 4 chunks per thread, at least 512
rows each, which the threads take as they come free, so that one thread started late or slowed by another process
does not keep the other waiting (against two fixed halves: 21.6 -> 17.1 ms for the search alone, median of 20).
"""

from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np

from .errors import SettingError

_FLANN_INDEX_KDTREE_SINGLE = 4
_FLANN_CHECKS_UNLIMITED = -1
_MIN_ROWS_PER_THREAD = 2048  # smaller blocks: the hand-over costs more than the search saves
_CHUNKS_PER_THREAD = 4  # a split query is searched in this many chunks per thread, taken as threads come free
_MIN_ROWS_PER_CHUNK = 512
_MAX_THREADS = 8
_CGROUP_CPU_MAX = "/sys/fs/cgroup/cpu.max"  # cgroup v2: "<quota> <period>" in microseconds, or "max <period>"
_pool: ThreadPoolExecutor | None = None
_pool_lock = threading.Lock()


def available_cores() -> int:
    """The CPU cores this process may run on, at least 1: its affinity mask where the system has one (``taskset -c
    0`` gives 1), capped by a cgroup v2 CPU quota (a container limited to 1.5 CPUs gives 2)."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cores = os.cpu_count() or 1
    try:
        with open(_CGROUP_CPU_MAX, encoding="ascii") as f:
            quota, period = f.read().split()[:2]
        if quota != "max":
            cores = min(cores, -(-int(quota) // int(period)))
    except (OSError, ValueError):
        pass
    return max(1, cores)


def resolve_threads(threads: int) -> int:
    """``threads`` as a count: 0 means :func:`available_cores` (at most 8); a negative count is an error."""
    threads = int(threads)
    if threads < 0:
        raise SettingError(f"threads must be >= 0 (0: the available cores), got {threads}")
    return min(available_cores(), _MAX_THREADS) if threads == 0 else threads


def search_blocks(rows: int, threads: int) -> int:
    """The row blocks (threads) a query of ``rows`` points is searched in with ``threads`` (0: the available
    cores): one per thread, but none under ``_MIN_ROWS_PER_THREAD`` rows, and at most ``_MAX_THREADS`` (the shared
    pool's workers and the caller: more would only queue)."""
    return max(1, min(resolve_threads(threads), _MAX_THREADS, rows // _MIN_ROWS_PER_THREAD))


def _search_pool() -> ThreadPoolExecutor:
    global _pool
    with _pool_lock:
        if _pool is None:
            _pool = ThreadPoolExecutor(_MAX_THREADS - 1, thread_name_prefix="voloc-knn")
        return _pool


def _forget_pool() -> None:
    """In a forked child: the parent's pool threads do not exist here (its executor would wait on them forever)."""
    global _pool, _pool_lock
    _pool, _pool_lock = None, threading.Lock()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_pool)


class _Chunks:
    """Row chunks ``bounds[i]:bounds[i + 1]`` handed to whichever thread asks next. After an error no new chunk is
    handed out; :meth:`finish` waits until no thread is searching one (whether or not its pool job ever started:
    a job that starts late finds nothing left) and re-raises the first error."""

    def __init__(self, bounds: list[int]):
        self._bounds, self._next, self._busy = bounds, 0, 0
        self._stopped, self._error = False, None
        self._cond = threading.Condition()

    def work(self, search) -> None:
        while True:
            with self._cond:
                if self._stopped or self._next == len(self._bounds) - 1:
                    return
                c, self._next, self._busy = self._next, self._next + 1, self._busy + 1
            try:
                search(self._bounds[c], self._bounds[c + 1])
            except BaseException as e:  # noqa: BLE001 - handed to finish(), which re-raises it in the caller
                with self._cond:
                    self._stopped = True
                    self._error = self._error or e
                return
            finally:
                with self._cond:
                    self._busy -= 1
                    self._cond.notify_all()

    def finish(self) -> None:
        with self._cond:
            self._stopped = True
            self._cond.wait_for(lambda: self._busy == 0)
            error = self._error
        if error is not None:
            raise error


class NeighborIndex:
    """A k-d tree over ``points`` (N, 3); :meth:`query` answers exact kNN queries against it."""

    def __init__(self, points: np.ndarray, leaf_size: int = 10, *, columns: bool = False,
                 data_out: np.ndarray | None = None):
        """``points``: (N, 3), or with ``columns=True`` coordinate columns (3, N) (no transposed copy).
        ``data_out``: an (N, 3) C-contiguous float32 array to hold the index's centred coordinates instead of a new
        one (a caller's reusable buffer: the index reads it for as long as it lives, so leave it alone meanwhile)."""
        points = np.asarray(points, dtype=np.float64)
        cols = points if columns else points.T
        if points.ndim != 2 or cols.shape[0] != 3:
            want = "(3, N)" if columns else "(N, 3)"
            raise ValueError(f"points must be {want}, got shape {points.shape}")
        n = cols.shape[1]
        if n == 0:
            raise ValueError("cannot index an empty point cloud")
        self.n = n
        # Centre on the mean, reduced over contiguous columns (numpy does that far faster than over rows): a
        # non-finite coordinate makes its column's mean non-finite too.
        self._origin = (np.ascontiguousarray(cols) if cols.strides[1] != cols.itemsize else cols).mean(axis=1)
        if not np.isfinite(self._origin).all() and not np.isfinite(cols).all():
            raise ValueError("points contain NaN or inf")
        if data_out is None:
            data_out = np.empty((n, 3), dtype=np.float32)
        elif (data_out.shape != (n, 3) or data_out.dtype != np.float32 or not data_out.flags.c_contiguous):
            raise ValueError(f"data_out must be a C-contiguous ({n}, 3) float32 array")
        np.subtract(cols.T, self._origin, out=data_out, casting="same_kind")
        self._data = data_out  # (N, 3) C order; FLANN keeps a pointer
        self._index = cv2.flann_Index(self._data, dict(algorithm=_FLANN_INDEX_KDTREE_SINGLE,
                                                       leaf_max_size=int(leaf_size)))
        self._params = dict(checks=_FLANN_CHECKS_UNLIMITED, eps=0.0)

    def query(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Distances (M, k) float64 and indices (M, k) int64 of the ``k`` nearest indexed points of each query
        point, nearest first. ``k`` may not exceed the number of indexed points."""
        queries = np.asarray(queries, dtype=np.float64).reshape(-1, 3)
        if not 1 <= k <= self.n:
            raise SettingError(f"k must be in 1..{self.n} (the indexed points), got {k}")
        if len(queries) == 0:
            return np.zeros((0, k)), np.zeros((0, k), dtype=np.int64)
        return self._search(np.ascontiguousarray(queries - self._origin, dtype=np.float32), k)

    def _search(self, q32: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        d2, idx = self._search_sq(q32, k)
        return np.sqrt(d2, dtype=np.float64), idx.astype(np.int64)

    def _search_sq(self, q32: np.ndarray, k: int, out: tuple[np.ndarray, np.ndarray] | None = None,
                   threads: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """FLANN's own answer: squared distances (M, k) float32 and indices (M, k) int32, written into ``out``
        (two such arrays, C-contiguous) where given; in row chunks on ``threads`` threads when the query is big
        enough (the same answer). After an error in one chunk no other chunk is started, and the error reaches the
        caller once no thread is searching any more."""
        m = len(q32)
        parts = search_blocks(m, threads)
        if parts <= 1:
            d_out, i_out = out if out is not None else (None, None)
            idx, d2 = self._index.knnSearch(q32, int(k), i_out, d_out, params=self._params)
            return d2, idx
        d2, idx = out if out is not None else (np.empty((m, k), np.float32), np.empty((m, k), np.int32))
        # More chunks than threads, each thread taking the next one free (see the module's docstring)
        n_chunks = max(parts, min(_CHUNKS_PER_THREAD * parts, m // _MIN_ROWS_PER_CHUNK))
        chunks = _Chunks(np.linspace(0, m, n_chunks + 1).astype(int).tolist())

        def search(a: int, b: int) -> None:
            got_i, got_d = self._index.knnSearch(q32[a:b], int(k), idx[a:b], d2[a:b], params=self._params)
            if got_i.ctypes.data != idx[a:b].ctypes.data or got_d.ctypes.data != d2[a:b].ctypes.data:
                idx[a:b], d2[a:b] = got_i, got_d  # OpenCV answered in new arrays after all

        for _ in range(parts - 1):  # this thread works too; the pool's threads join it
            try:
                _search_pool().submit(chunks.work, search)
            except RuntimeError:  # shutting down, or no thread to be had: this thread does the rest
                break
        try:
            chunks.work(search)
        finally:
            chunks.finish()  # no chunk is still being written into buffers the caller may reuse
        return d2, idx

    def query_self(self, k: int, rows: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The ``k`` nearest neighbours of indexed points themselves, each point excluded from its own list:
        distances (M, k) float64 and indices (M, k) int64, nearest first.

        ``rows``: the indices of the indexed points to answer for (default all). With exact duplicates the point
        itself may not come first among its zero-distance neighbours; it is removed wherever it appears (else the
        last, farthest, column goes).
        """
        d2, idx = self.query_self_sq(k, rows)
        return np.sqrt(d2, dtype=np.float64), idx.astype(np.int64)

    def query_self_sq(self, k: int, rows: np.ndarray | None = None,
                      out: tuple[np.ndarray, np.ndarray] | None = None, threads: int = 1
                      ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`query_self` as FLANN computes it, without conversions: squared distances (M, k) float32 (from
        the float32 coordinates, the same value for a pair whichever point asks) and indices (M, k) int32: views
        of FLANN's (M, k + 1) answer, the caller's to modify. ``out``: (M, k + 1) C-contiguous float32 and int32
        arrays to hold that answer (reusable buffers: no allocation, no page faults on big queries); their column 0
        then holds each point itself (at squared distance 0), the k neighbours follow: whole rows, for callers
        that prefer contiguous (M, k + 1) arrays to the (M, k) views. ``threads``: search row blocks on that many
        threads (0: :func:`resolve_threads`), the same answer."""
        if not 1 <= k < self.n:
            raise SettingError(f"k must be in 1..{self.n - 1} (the other points), got {k}")
        if rows is None:
            m, q32 = self.n, self._data
        else:
            rows = np.asarray(rows, dtype=np.int64).reshape(-1)
            m, q32 = len(rows), self._data[rows]
        if m == 0:
            return np.zeros((0, k), dtype=np.float32), np.zeros((0, k), dtype=np.int32)
        if out is not None:
            d_out, i_out = out
            if (d_out.shape != (m, k + 1) or i_out.shape != (m, k + 1) or d_out.dtype != np.float32
                    or i_out.dtype != np.int32 or not (d_out.flags.c_contiguous and i_out.flags.c_contiguous)):
                raise ValueError(f"out must be C-contiguous ({m}, {k + 1}) float32 and int32 arrays")
        d2, idx = self._search_sq(q32, k + 1, out, threads)
        first = idx[:, 0]
        odd = np.flatnonzero(first != (np.arange(self.n, dtype=np.int32) if rows is None else rows))
        if len(odd):
            # Move the point itself (where found) to the end of its row and shift the row right by one, so that
            # columns 1..k hold the neighbours in every row.
            me = odd if rows is None else rows[odd]
            order = np.argsort(idx[odd] == me[:, None], axis=1, kind="stable")
            d2[odd, 1:] = np.take_along_axis(d2[odd], order, axis=1)[:, :k]
            idx[odd, 1:] = np.take_along_axis(idx[odd], order, axis=1)[:, :k]
            d2[odd, 0], idx[odd, 0] = 0.0, me  # and column 0 of FLANN's answer holds the point itself, always
        return d2[:, 1:], idx[:, 1:]


def knn(points: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Distances and indices (N, k) of the ``k`` nearest other points of every point of ``points`` (N, 3)."""
    return NeighborIndex(points).query_self(k)
