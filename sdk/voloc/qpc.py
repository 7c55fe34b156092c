"""Query point clouds (QPC): the VO cloud chunked into sub-map-sized windows and refined (the paper's GRM, second
half).

Chunking. The trajectory is cut by travelled distance into windows of ``window_m`` (40 m) every ``step_m``
(20 m), like the sub-maps of the map (40 x 40 x 15 m boxes every 20 m). The window centre is the camera position
at the middle of the window's distance range. The points are those created by the window's keyframes.

Normalisations, in order (every one documented, none hidden):

1. gravity: rotate by ``gravity_from_world`` (the VO's road-plane normal to +z), so z is up; the yaw stays the
   VO's (the models are yaw-invariant);
2. centre: subtract the window-centre camera position, then ``box_centre_above_camera_m`` (default 4 m, the
   sub-maps' convention of key pose + 4 m): the box centre is the origin;
3. crop: keep |x|, |y| <= 20 m and |z| <= 7.5 m (the box);
4. metric: the VO is metric already (camera height), nothing is rescaled here; the GPC stage divides by the box
   half-size (the DESIGN's aggregator contract) instead of the paper's [0, 1] normalisation;
5. refine: statistical outlier removal (K=20, mu=2), midpoint densification with K=20 neighbours, voxel
   de-duplication at 0.1 m (one point per voxel: the centroid).
"""

from __future__ import annotations

import logging
import sys
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from .checks import check_number
from .errors import SettingError
from .freespace import free_raster
from .neighbors import NeighborIndex, search_blocks
from .refine_workspace import Workspace as _Workspace
from .refine_workspace import release_workspace  # noqa: F401  (part of this module's API)
from .refine_workspace import workspace as _workspace
from .vo.result import VOResult

log = logging.getLogger("voloc.qpc")
PATH_SAMPLES = 5   # camera positions a QPC keeps along its window (ends included): the verifier's route gate


@dataclass
class QPCConfig:
    """Window and refine settings. Checked when made (and by the functions that use one: fields may be set
    later): a field out of its range (``_QPC_LIMITS``) or a ``box_m`` that is not three positive lengths raises
    SettingError (a ValueError) naming the field."""

    window_m: float = 40.0
    step_m: float = 20.0
    box_m: tuple[float, float, float] = (40.0, 40.0, 15.0)
    box_centre_above_camera_m: float = 4.0
    outlier_k: int = 20
    outlier_mu: float = 2.0
    densify_k: int = 20      # the paper: 20 for ORB-SLAM / VINS clouds, 10 for DSO; 0: no densification
    voxel_m: float = 0.1
    min_points: int = 30     # fewer points in a window: no QPC for it
    threads: int = 0         # the refine's kNN search: 0 = the cores this process may use (at most 8), 1 = one

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise SettingError naming the first field out of its range: a step of 0 m would cut windows for ever, a
        voxel or outlier K of 0 divide by zero, a negative window or voxel quietly give no windows or no
        de-duplication, a ``box_m`` of two values fail deep in the crop."""
        for name, (integer, low, low_allowed) in _QPC_LIMITS.items():
            check_number(f"QPCConfig.{name}", getattr(self, name), integer, low, low_allowed)
        box = self.box_m
        if isinstance(box, (str, bytes)) or not hasattr(box, "__len__") or len(box) != 3:
            raise SettingError(f"QPCConfig.box_m must be three box lengths (x, y, z) in metres, got {box!r}")
        for value in box:
            check_number("QPCConfig.box_m", value, False, 0, False, shown=box)

    def to_dict(self) -> dict:
        return asdict(self)


# The valid range of each numeric QPCConfig field: (integer, low (None: any finite value), low itself allowed).
# A step longer than the window is allowed: windows then leave stretches of the drive out, which is a choice.
_QPC_LIMITS: dict[str, tuple[bool, float | None, bool]] = {
    "window_m": (False, 0, False),
    "step_m": (False, 0, False),
    "box_centre_above_camera_m": (False, None, True),
    "outlier_k": (True, 1, True),
    "outlier_mu": (False, 0, True),
    "densify_k": (True, 0, True),
    "voxel_m": (False, 0, False),
    "min_points": (True, 1, True),
    "threads": (True, 0, True),
}


@dataclass
class QPC:
    """One query cloud: ``points`` (N, 3) metres, gravity-aligned (z up), relative to the box centre."""

    points: np.ndarray
    centre_world: np.ndarray          # box centre in the VO world frame
    gravity_from_world: np.ndarray    # 3x3
    frames: tuple[int, int]           # first and last frame of the window
    keyframes: np.ndarray             # frame indices of the window's keyframes
    raw_points: int                   # cropped points before refinement
    refine_ms: float
    stats: dict = field(default_factory=dict)
    path: np.ndarray | None = None    # (PATH_SAMPLES, 2) camera positions along the window, box frame, metres
    free: np.ndarray | None = None    # (80, 80) bool: the cells the camera saw through (voloc.freespace), box frame

    @property
    def centre_frame(self) -> int:
        return self.stats.get("centre_frame", -1)


# ----------------------------------------------------------------------------------------------------------------
# refinement (pure functions)


def _knn(points: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Distances and indices of the ``k`` nearest neighbours of every point, itself excluded (exact search,
    :mod:`voloc.neighbors`)."""
    return NeighborIndex(points).query_self(k)


def remove_statistical_outliers(points: np.ndarray, k: int = 20, mu: float = 2.0,
                                knn: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Keep-mask: a point is an outlier when its mean distance ``t_i`` to its ``k`` nearest neighbours is at least
    the mean of the ``t_i`` over the cloud plus ``mu`` standard deviations; none when every ``t_i`` is the same
    (:func:`_inliers`)."""
    points = np.asarray(points, dtype=np.float64)
    if len(points) <= k:
        return np.ones(len(points), dtype=bool)
    dist, _ = knn if knn is not None else _knn(points, k)
    return _inliers(dist.mean(axis=1), mu)


def _inliers(t: np.ndarray, mu: float) -> np.ndarray:
    """Keep-mask of the outlier rule on the mean neighbour distances ``t``: ``t < mean + mu * std``. Nothing lies
    below that only where every ``t`` is the same (up to rounding: duplicated or perfectly regular points, the
    std 0), and then no point stands out: all are kept (the rule alone would empty the cloud)."""
    keep = t < t.mean() + mu * t.std()
    if not keep.any():
        keep[:] = True
    return keep


def densify_midpoints(points: np.ndarray, k: int = 20, knn_idx: np.ndarray | None = None) -> np.ndarray:
    """The points plus the midpoint between each point and each of its ``k`` nearest neighbours
    (``knn_idx`` (N, k): neighbour indices already known): (N * (k + 1), 3), the points first, then the ``k``
    midpoints of point 0, of point 1, ... Keeps a float32 input's dtype, else float64."""
    points = np.asarray(points)
    if points.dtype != np.float32:
        points = points.astype(np.float64)
    if len(points) < 2 or k <= 0:
        return points.copy()
    k = min(k, len(points) - 1)
    idx = knn_idx if knn_idx is not None else _knn(points, k)[1]
    return _densify_columns(np.ascontiguousarray(points.T), idx[:, :k]).T


def _densify_columns(cols: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """:func:`densify_midpoints` on coordinate columns (3, N) -> (3, N * (k + 1)); one contiguous pass per
    coordinate, which numpy does several times faster than on (N, 3) rows."""
    n, k = idx.shape
    out = np.empty((3, n * (k + 1)), dtype=cols.dtype)
    for d in range(3):
        c = cols[d]
        out[d, :n] = c
        mids = out[d, n:].reshape(n, k)
        np.take(c, idx, out=mids)
        mids += c[:, None]
        mids *= 0.5
    return out


def voxel_deduplicate(points: np.ndarray, voxel_m: float = 0.1) -> np.ndarray:
    """One point per occupied voxel of edge ``voxel_m``: the centroid of the points in it (float64), in voxel-key
    order (x, then y, then z; voxels counted from the points' minimum corner)."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(points) == 0:
        return np.zeros((0, 3))
    lo = points.min(axis=0)
    units = np.ascontiguousarray(((points - lo) * (1.0 / voxel_m)).T)
    return _voxel_centroids(units, np.floor(units.max(axis=1)).astype(np.int64) + 1) * voxel_m + lo


def _voxel_key(cells: list[np.ndarray], span: list[int]) -> np.ndarray:
    """One integer per voxel from its three cell indices (0 <= cells[d] < span[d]): mixed radix, x major.
    Reuses the first array as the accumulator."""
    key = cells[0]
    for d in (1, 2):
        key *= span[d]
        key += cells[d]
    return key


def _voxel_centroids(units: np.ndarray, span: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Voxel centroids (V, 3) of points given as coordinate columns (3, N) in voxel units from the grid's corner
    (so 0 <= units[d] < span[d]), in voxel units, float64, in voxel-key order; ``weights`` (N,): the points'
    multiplicities."""
    span = [int(s) for s in span]
    # non-negative: truncation is floor
    key = _voxel_key([np.minimum(units[d].astype(np.int64), span[d] - 1) for d in range(3)], span)
    order, number, starts = _group_by_key(key)
    m = len(starts)
    if weights is None:
        counts = np.diff(starts, append=units.shape[1]).astype(np.float64)
    else:
        weights = np.take(np.asarray(weights, dtype=np.float64), order)
        counts = np.bincount(number, weights=weights, minlength=m)
    out = np.empty((m, 3))
    for d in range(3):
        w = np.take(units[d], order)
        out[:, d] = np.bincount(number, weights=w if weights is None else w * weights, minlength=m)
    out /= counts[:, None]
    return out


_LEAF_SIZE = 16  # the refine's k-d tree: a little faster to build than NeighborIndex's default, as fast to query


def _take(a: np.ndarray, indices: np.ndarray, out: np.ndarray, axis: int | None = None) -> np.ndarray:
    """``np.take(a, indices, out=out)`` for indices known to be valid: ``mode="clip"``, because with the default
    ``"raise"`` numpy gathers into a temporary and copies that into ``out``. intp indices are the fast kind (numpy
    converts others first)."""
    return np.take(a, indices, axis=axis, out=out, mode="clip")


_MORTON_BITS = 10
_MORTON_SPREAD = np.zeros(1 << _MORTON_BITS, dtype=np.int64)  # bit b of v moved to bit 3b
for _b in range(_MORTON_BITS):
    _MORTON_SPREAD |= ((np.arange(1 << _MORTON_BITS, dtype=np.int64) >> _b) & 1) << (3 * _b)
del _b


def _spatial_order(cols: np.ndarray, ws: _Workspace | None = None) -> np.ndarray:
    """A permutation (intp) that puts points given as coordinate columns (3, N) in Morton (Z-curve) order on a
    1024^3 grid over their bounding box: nearby points end up near each other in memory, which makes the kNN
    queries and the gathers cache-friendly (several per cent of the refine on a 20k-point cloud)."""
    ws = ws or _Workspace(0)
    n = cols.shape[1]
    top = (1 << _MORTON_BITS) - 1
    lo = cols.min(axis=1)
    extent = float((cols.max(axis=1) - lo).max())
    scale = top / extent if extent > 0 else 0.0
    u = ws.array("order_u", n, np.float64)
    q = ws.array("order_q", n, np.intp)
    spread = ws.array("order_spread", n, np.int64)
    key = ws.array("order_key", n, np.int64)
    for d in range(3):
        np.subtract(cols[d], lo[d], out=u)
        u *= scale
        np.copyto(q, u, casting="unsafe")  # non-negative: truncation is floor
        np.minimum(q, top, out=q)  # rounding at the top edge
        if d == 0:
            _take(_MORTON_SPREAD, q, key)
        else:
            key <<= 1
            key |= _take(_MORTON_SPREAD, q, spread)
    bits = max(int(n - 1).bit_length(), 1)  # the 30-bit key above the index: one word while n <= 2^33
    key <<= bits
    key |= ws.arange(n, np.int64)
    key.sort()
    key &= (1 << bits) - 1
    return key


def _nearest_among_sq(index: NeighborIndex, rows: np.ndarray, allowed: np.ndarray,
                      k: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_nearest_among` in :meth:`NeighborIndex.query_self_sq`'s terms: squared distances (float32) and
    indices (int32)."""
    kk = k
    while True:
        kk = min(2 * kk + 1, index.n - 1)
        d2, nbr = index.query_self_sq(kk, rows=rows)
        ok = np.take(allowed, nbr)
        if kk >= index.n - 1 or ok.sum(axis=1).min() >= k:
            break
    order = np.argsort(~ok, axis=1, kind="stable")[:, :k]
    return np.take_along_axis(d2, order, axis=1), np.take_along_axis(nbr, order, axis=1)


def _nearest_among(index: NeighborIndex, rows: np.ndarray, allowed: np.ndarray,
                   k: int) -> tuple[np.ndarray, np.ndarray]:
    """Distances and indices (len(rows), k) of the ``k`` nearest other indexed points with ``allowed`` set, for the
    indexed points ``rows``: a longer query against the same index, filtered (doubling until each row has ``k``)."""
    d2, nbr = _nearest_among_sq(index, rows, allowed, k)
    return np.sqrt(d2, dtype=np.float64), nbr.astype(np.int64)


def _rows_with_outliers(nbr: np.ndarray, keep: np.ndarray, scratch: np.ndarray) -> np.ndarray:
    """The inliers (``keep``) with an outlier among their neighbours ``nbr`` (N, k) (or whole rows (N, k + 1), the
    point itself first: an inlier is no outlier), sorted; ``scratch``: a bool buffer of ``nbr``'s shape."""
    hit = np.flatnonzero(_take(~keep, nbr, scratch)) // nbr.shape[1]
    return np.unique(hit[np.take(keep, hit)])


def _distinct_pairs(d2: np.ndarray, nbr: np.ndarray, keep: np.ndarray, ws: _Workspace | None = None,
                    slots: tuple[str, str, str] = ("pairs_word", "pairs_bool_a", "pairs_bool_b")
                    ) -> tuple[np.ndarray, ...]:
    """The (point, neighbour) pairs of the densification with each distinct midpoint once: (i1, j1) the pairs of
    weight 1, (i2, j2) those of weight 2, as intp index arrays. ``d2``, ``nbr`` (N, k + 1): whole rows as FLANN
    answers a self query (:meth:`NeighborIndex.query_self_sq` with ``out``): each point itself first (at squared
    distance 0), then its squared distances to and indices of its k neighbours, nearest first (the final lists:
    an inlier's k nearest inliers); any integer type, intp C-contiguous is the fastest; ``keep`` (N,): the
    inliers, the only rows used. ``ws``: where the temporaries and the results live (the results stay valid until
    the workspace's next use); ``slots``: the names of its buffers for an (N, k + 1) word and two (N, k + 1) bool
    temporaries. Whole rows make every pass one flat, contiguous loop (numpy runs (N, k) views of them row by
    row, several times slower).

    Point ``i``'s neighbour ``j`` gives the same midpoint as ``j``'s neighbour ``i`` when the pair is mutual; in a
    street cloud about 85 % of the pairs are, so about 40 % of the midpoints are copies. ``i`` is certainly in
    ``j``'s list when ``d(i, j)`` is below ``j``'s k-th neighbour distance or ``i`` is ``j``'s k-th neighbour (the
    distances are FLANN's, from the same float32 coordinates, equal whichever point asks, and the search is exact).
    A pair is taken as mutual when that holds both ways, a test that both points evaluate alike; it is then taken
    once, from its smaller index, with weight 2. Any other pair (a tie at a k-th distance) is kept as it comes,
    with weight 1, and its copy, if there is one, too: the weights are always right.
    """
    ws = ws or _Workspace(0)
    word, bool_a, bool_b = slots
    n, w = nbr.shape  # w = k + 1: the point itself, then its k neighbours
    if nbr.dtype != np.intp or not nbr.flags.c_contiguous:
        nbr = _copy(nbr, ws.array("pairs_nbr", (n, w), np.intp))
    d2 = np.ascontiguousarray(d2)
    flat_d2, flat_nbr = d2.reshape(-1), nbr.reshape(-1)
    last_d2, last = np.ascontiguousarray(d2[:, -1]), np.ascontiguousarray(nbr[:, -1])
    reach = _take(last_d2, flat_nbr, ws.array(word, n * w, last_d2.dtype))  # j's k-th distance
    mutual = np.less(flat_d2, reach, out=ws.array(bool_a, n * w, bool))  # i is certainly in j's list
    flag = np.equal(flat_d2, reach, out=ws.array(bool_b, n * w, bool))
    # ... or is j's k-th neighbour itself, then at exactly j's k-th distance (a few entries: test those only)
    at_last = np.flatnonzero(flag)
    mutual[at_last] = np.take(last, np.take(flat_nbr, at_last)) == at_last // w
    # ... and j in i's: always, but where i's k-th distance is tied inside i's own list
    tied = np.flatnonzero(d2[:, -2] == last_d2) if w > 2 else np.zeros(0, dtype=np.intp)
    if len(tied):
        sure = d2[tied] < last_d2[tied, None]
        sure[:, -1] = True
        mutual.reshape(n, w)[tied] &= sure
    outliers = np.flatnonzero(~keep)
    # weight 1: an inlier's pair, not mutual (the point itself, column 0, is no pair)
    np.logical_not(mutual, out=flag)
    rows = flag.reshape(n, w)
    rows[:, 0] = False
    rows[outliers] = False
    f1 = np.flatnonzero(flag)
    # weight 2: an inlier's mutual pair with a larger neighbour index (never the point itself)
    np.greater(nbr, ws.arange(n)[:, None], out=rows)
    flag &= mutual
    rows[outliers] = False
    f2 = np.flatnonzero(flag)
    out = []
    for name, f in (("1", f1), ("2", f2)):
        out.append(np.floor_divide(f, w, out=ws.array("pairs_i" + name, len(f), np.intp)))
        out.append(_take(flat_nbr, f, ws.array("pairs_j" + name, len(f), np.intp)))
    return tuple(out)


def _copy(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    np.copyto(dst, src, casting="unsafe")
    return dst


def refine(points: np.ndarray, config: QPCConfig | None = None) -> tuple[np.ndarray, dict]:
    """Outlier removal, densification, voxel de-duplication. Returns (points, counts and timings).

    One kNN query serves both the outlier test and the densification: the outliers are by construction far from
    the other points and so rarely among an inlier's neighbours; the few inliers that had one get an exact query
    among the inliers instead, so every inlier's neighbours are exactly its K nearest inliers, as if queried
    after the removal.

    The densified cloud is never built in full: each midpoint that both points of a mutual pair would give is
    computed once and counts twice in its voxel's centroid (:func:`_distinct_pairs`), which is the same centroid.
    The midpoints are float32 in voxel units from the inliers' minimum corner (a 40 m box at 0.1 m resolves to
    3 um), the centroids float64. The output is in voxel-key order (x, then y, then z), whatever the input order.
    The passes run over contiguous arrays, which numpy does several times faster than over strided views: the
    neighbour lists as FLANN's whole (N, K + 1) rows (the point itself first), the points and midpoints as
    (w / 2, z, y, x) float32 quadruples (w the weight), each gathered as one 16-byte word and truncated to the
    voxel's sort word in one conversion (:func:`_sort_voxels`). Everything lives in the calling thread's workspace
    (:class:`voloc.refine_workspace.Workspace`), kept between calls so that big temporaries cause no page faults
    (:func:`release_workspace` frees it). The kNN search, most of the refine's time, runs in row blocks on
    ``config.threads`` threads (default: the cores this process may use; at least 2048 points per thread, so a
    cloud under 4096 points stays on one; the rows in chunks the threads take as they come free), which gives the
    same answer bit for bit; ``threads=1`` keeps the whole refine on the calling thread.
    ``stats["knn_threads"]``: the threads it used.
    """
    cfg = config or QPCConfig()
    cfg.validate()
    t0 = time.perf_counter()
    ws = _workspace()
    # Workspace slots, each reused by temporaries whose lives do not overlap (less memory touched per call):
    # "A" (3, N) float64: the input columns, then the inliers', then the voxel units; "B" (N, 3) float32: the k-d
    # tree's coordinates, then the points as quadruples (N, 4); "C", "D" FLANN's distances and indices (N, K + 1),
    # later the voxel sort's words and key order, then a float64 column; "E" the neighbours as intp (N, K + 1),
    # later the int16 voxel cells and each point's voxel; "F" the distances (N, K + 1) and the pairs' distance
    # word, later the midpoints' second points, the group numbers and the per-voxel sums; "G", "H" (N, K + 1) bool.
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    n = len(points)
    cols_in = _copy(points.T, ws.array("A", (3, n), np.float64))
    cols = ws.array("cols", (3, n), np.float64)  # in Morton order from here on
    if n > 1:
        _take(cols_in, _spatial_order(cols_in, ws), cols, axis=1)
    else:
        cols[:] = cols_in
    k_out, k_den = cfg.outlier_k, min(cfg.densify_k, max(n - 1, 0))
    k = max(k_out, k_den)
    keep = np.ones(n, dtype=bool)
    blocks = search_blocks(n, cfg.threads)  # the kNN search's threads (1 for a small cloud); checks cfg.threads
    d2 = nbr = None  # (N, k_den + 1) whole rows: the point itself, then its neighbours
    if n >= k + 1:  # every point has its K neighbours among the others
        index = NeighborIndex(cols, leaf_size=_LEAF_SIZE, columns=True, data_out=ws.array("B", (n, 3), np.float32))
        full_d2, full_nbr = ws.array("C", (n, k + 1), np.float32), ws.array("D", (n, k + 1), np.int32)
        # column 0: the point itself, at distance 0; the same answer on any number of threads
        index.query_self_sq(k, out=(full_d2, full_nbr), threads=blocks)
        # the mean distances, the row sums in float64: over the whole rows where they are the K nearest (one flat
        # pass, the point itself adds 0)
        if k_out == k:
            dist = np.sqrt(full_d2, out=ws.array("F", (n, k + 1), np.float32))
        else:
            dist = np.sqrt(full_d2[:, 1:k_out + 1], out=ws.array("F", (n, k_out), np.float32))
        t = np.einsum("ij->i", dist, dtype=np.float64)  # faster than .sum(axis=1)
        t *= 1.0 / k_out
        keep = _inliers(t, cfg.outlier_mu)
        if k_den > 0 and np.count_nonzero(keep) > k_den:
            d2 = full_d2 if k_den == k else _copy(full_d2[:, :k_den + 1],
                                                          ws.array("d2_den", (n, k_den + 1), np.float32))
            nbr = _copy(full_nbr[:, :k_den + 1], ws.array("E", (n, k_den + 1), np.intp))  # numpy's index type
            dirty = _rows_with_outliers(nbr, keep, ws.array("G", (n, k_den + 1), bool))
            if len(dirty):
                d2[dirty, 1:], nbr[dirty, 1:] = _nearest_among_sq(index, dirty, keep, k_den)
        del index  # it reads slot B
    elif k_den > 0 and n > 1:
        d2, nbr = np.empty((n, k_den + 1), np.float32), np.empty((n, k_den + 1), np.int32)
        NeighborIndex(cols, columns=True).query_self_sq(k_den, out=(d2, nbr))
    t1 = time.perf_counter()
    kept_rows = np.flatnonzero(keep)
    n_kept = len(kept_rows)
    if n_kept == 0:
        return np.zeros((0, 3)), _refine_stats(n, 0, 0, 0, 0, (t0, t1, t1, t1), blocks)
    # Densify directly in voxel units from the inliers' corner: the midpoints lie between inliers, so the inliers'
    # bounds are the dense cloud's, and the voxel coordinates are plain truncations. Each point is a float32
    # quadruple (w / 2, z, y, x), w its weight, gathered as one 16-byte word (:func:`_words`).
    lo = _take(cols, kept_rows, ws.array("A", (3, n_kept), np.float64), axis=1).min(axis=1)
    units64 = np.subtract(cols, lo[:, None], out=ws.array("A", (3, n), np.float64))
    units64 *= 1.0 / cfg.voxel_m
    quads = ws.array("B", (n, 4), np.float32)
    np.copyto(quads[:, :0:-1], units64.T, casting="unsafe")  # x, y, z into lanes 3, 2, 1
    quads[:, 0] = 0.5
    i1 = j1 = i2 = j2 = np.zeros(0, dtype=np.intp)
    if nbr is not None:
        i1, j1, i2, j2 = _distinct_pairs(d2, nbr, keep, ws, slots=("F", "G", "H"))
    m1 = n_kept + len(i1)  # the inliers and the midpoints of weight 1, then those of weight 2
    total = m1 + len(i2)
    # A weight-2 midpoint is stored as the sum of its two points (twice the midpoint, exactly, and w / 2 = 1: its
    # share of its voxel's sums), which skips its halving.
    dense = ws.array("dense", (total, 4), np.float32)
    other = ws.array("F", (max(len(i1), len(i2)), 4), np.float32)
    words, dense_words, other_words = (_words(a) for a in (quads, dense, other))
    _take(words, kept_rows, dense_words[:n_kept])
    mids = dense[n_kept:m1]
    _take(words, i1, dense_words[n_kept:m1])
    mids += _take(words, j1, other_words[:len(j1)]).view(np.float32).reshape(-1, 4)
    mids *= 0.5
    _take(words, i2, dense_words[m1:])
    dense[m1:] += _take(words, j2, other_words[:len(j2)]).view(np.float32).reshape(-1, 4)
    t2 = time.perf_counter()
    order, number = _sort_voxels(dense, n_kept, m1, ws)
    m = int(number[-1]) + 1
    voxel_of = ws.array("E", total, np.intp)
    voxel_of[order] = number
    # Sums per voxel into kept buffers (:func:`_sum_by`): the half weights, then the coordinates.
    column = ws.array("C", total, np.float64)
    counts, sums = ws.array("F", (2, m), np.float64)
    scale = np.divide(0.5 * cfg.voxel_m, _sum_by(voxel_of, _copy(dense[:, 0], column), counts), out=counts)
    out = np.empty((m, 3))
    for d in range(3):
        _sum_by(voxel_of, _copy(dense[:, 3 - d], column), sums)
        sums *= scale
        np.add(sums, lo[d], out=out[:, d])
    t3 = time.perf_counter()
    return out, _refine_stats(n, n_kept, n_kept * (1 + (nbr.shape[1] - 1 if nbr is not None else 0)), total, m,
                              (t0, t1, t2, t3), blocks)


def _sort_voxels(dense: np.ndarray, n_kept: int, m1: int, ws: _Workspace) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_sort_groups` of the densified cloud's quadruples (w / 2, z, y, x) (M, 4) float32 in voxel units
    (the inliers ``[:n_kept]``, the weight-1 midpoints, then from ``m1`` the weight-2 sums) by voxel, in voxel-key
    order (x, then y, then z): the floor of each coordinate (non-negative: truncation), floor(s / 2) for a
    weight-2 sum s >= 0 (= floor(floor(s) / 2): the voxel of the midpoint s / 2).

    Truncated to int16, a quadruple is a little-endian 64-bit word x << 48 | y << 32 | z << 16 (the weight lane
    truncates to 0), already ordered as the voxel keys: shifted to make room for the index below it, it is the
    sort word itself. Too wide a grid for that (or a big-endian machine) takes mixed-radix int64 keys instead."""
    total = len(dense)
    span = [int(dense[:n_kept, 3 - d].max()) + 1 for d in range(3)]  # the inliers' bounds are the cloud's
    bits = max(int(total - 1).bit_length(), 1)
    slots = ("C", "D", "G", "F")
    if sys.byteorder == "little" and 2 * max(span) < 2**15 and bits <= 31 and span[0] <= 2 ** (31 - bits):
        cells = _copy(dense, ws.array("E", (total, 4), np.int16))
        cells[m1:] >>= 1
        cell_words = cells.view(np.int64).reshape(total)
        packed = ws.array("C", total, np.int64)
        if bits >= 16:
            np.left_shift(cell_words, bits - 16, out=packed)
        else:
            np.right_shift(cell_words, 16 - bits, out=packed)
        packed |= ws.arange(total, np.int64)
        return _group_packed(packed, bits, ws, slots[1:])
    cells = _copy(dense[:, 1:], ws.array("E", (total, 3), np.int64))
    cells[m1:] >>= 1
    key = cells[:, 2] * (span[1] * span[2])
    key += cells[:, 1] * span[2]
    key += cells[:, 0]
    return _sort_groups(key, ws, slots)


def _words(quads: np.ndarray) -> np.ndarray:
    """An (M, 4) float32 array as M 16-byte words (complex128, never computed with: numpy gathers those with one
    copy each, about three times faster than the three coordinates one by one)."""
    return quads.view(np.complex128).reshape(len(quads))


_FAST_ADD_AT = np.lib.NumpyVersion(np.__version__) >= "1.25.0"  # ufunc.at's fast loops


def _sum_by(group: np.ndarray, values: np.ndarray, out: np.ndarray) -> np.ndarray:
    """``out[g]`` = the sum of the float64 ``values`` of group ``g`` (``group`` intp, 0 <= g < len(out)), written
    into ``out``: ``np.add.at`` into it, as fast as ``np.bincount`` here, which returns a new array (fresh pages,
    page faults); ``np.bincount`` before numpy 1.25, where ``np.add.at`` is many times slower."""
    if _FAST_ADD_AT:
        out[:] = 0.0
        np.add.at(out, group, values)
    else:
        out[:] = np.bincount(group, weights=values, minlength=len(out))
    return out


def _sort_groups(key: np.ndarray, ws: _Workspace | None = None,
                 slots: tuple[str, str, str, str] = ("group_packed", "group_order", "group_new", "group_number")
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Group points by an integer key (n,) >= 0: the points in key order (n,) (ties in index order) and the group
    number of each point in that order (n,) intp (groups numbered in key order). ``voxel_of[order] = number``
    then gives each point its group, for sums over columns as they lie in memory (faster than gathering the
    columns into key order). ``key`` is overwritten when it is int64 (it becomes the sort buffer); ``ws``: where
    the temporaries and the results live, ``slots``: the names of its buffers for the sort words, the order, a
    bool temporary and the group numbers.

    A single integer sort of 64-bit words that hold the key above the point's index (numpy's vectorised sort:
    several times faster than ``np.unique(..., return_inverse=True)`` or a stable argsort).
    """
    ws = ws or _Workspace(0)
    packed_slot, order_slot, new_slot, number_slot = slots
    n = len(key)
    bits = max(int(n - 1).bit_length(), 1)
    if bits <= 31 and int(key.max()) < 2 ** (63 - bits):
        packed = key if key.dtype == np.int64 else _copy(key, ws.array(packed_slot, n, np.int64))
        packed <<= bits
        packed |= ws.arange(n, np.int64)
        return _group_packed(packed, bits, ws, (order_slot, new_slot, number_slot))
    # a huge extent: key and index do not fit one word
    order = np.argsort(key, kind="stable")
    return order, _number_groups(key[order], ws, (new_slot, number_slot))


def _group_packed(packed: np.ndarray, bits: int, ws: _Workspace,
                  slots: tuple[str, str, str]) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_sort_groups` of int64 sort words ``packed`` (n,) >= 0 that hold a key above the ``bits``-bit index
    of its point (sorted in place, then made the keys); ``slots``: the workspace's buffers for the order, a bool
    temporary and the group numbers."""
    order_slot, new_slot, number_slot = slots
    packed.sort()
    order = np.bitwise_and(packed, (1 << bits) - 1, out=ws.array(order_slot, len(packed), np.int64))
    packed >>= bits
    return order, _number_groups(packed, ws, (new_slot, number_slot))


def _number_groups(skey: np.ndarray, ws: _Workspace, slots: tuple[str, str]) -> np.ndarray:
    """The group number (intp) of each of the sorted keys ``skey`` (n,), numbered from 0 in key order."""
    new_slot, number_slot = slots
    n = len(skey)
    new = ws.array(new_slot, n, bool)  # a group starts here, but the first one (numbered 0)
    new[0] = False
    np.not_equal(skey[1:], skey[:-1], out=new[1:])
    return np.cumsum(new, dtype=np.intp, out=ws.array(number_slot, n, np.intp))


def _group_by_key(key: np.ndarray, ws: _Workspace | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`_sort_groups` and the start of each group in key order (V,)."""
    order, number = _sort_groups(key, ws)
    first = np.empty(len(number), dtype=bool)
    first[0] = True
    np.not_equal(number[1:], number[:-1], out=first[1:])
    return order, number, np.flatnonzero(first)


def _refine_stats(n_in, n_kept, n_dense, n_distinct, n_out, times, knn_threads) -> dict:
    t0, t1, t2, t3 = times
    return {"input": int(n_in), "knn_threads": int(knn_threads), "after_outliers": int(n_kept),
            "after_densify": int(n_dense), "distinct_after_densify": int(n_distinct), "output": int(n_out),
            "outlier_ms": (t1 - t0) * 1e3, "densify_ms": (t2 - t1) * 1e3, "voxel_ms": (t3 - t2) * 1e3,
            "refine_ms": (t3 - t0) * 1e3}


# ----------------------------------------------------------------------------------------------------------------
# chunking


def travelled_distance(result: VOResult) -> np.ndarray:
    """(n,) cumulative distance along the frames with a pose (frames without one keep the last value)."""
    pos = result.positions
    ok = result.valid & np.isfinite(pos).all(axis=1)
    dist = np.zeros(len(pos))
    last, total = None, 0.0
    for i in range(len(pos)):
        if ok[i]:
            if last is not None:
                total += float(np.linalg.norm(pos[i] - pos[last]))
            last = i
        dist[i] = total
    return dist


def window_starts(total_m: float, config: QPCConfig) -> list[float]:
    """Start distances of the complete windows within ``total_m`` of travel."""
    config.validate()
    starts, s = [], 0.0
    while s + config.window_m <= total_m + 1e-9:
        starts.append(s)
        s += config.step_m
    return starts


def window_frames(dist: np.ndarray, start_m: float, config: QPCConfig,
                  valid: np.ndarray | None = None) -> tuple[np.ndarray, int]:
    """The frames of the window [start_m, start_m + window_m] of travel (among the ``valid`` ones) and its centre
    frame, the one nearest the middle of the window (-1 when the window holds no frame)."""
    inside = (dist >= start_m) & (dist <= start_m + config.window_m)
    frames = np.flatnonzero(inside if valid is None else valid & inside)
    if len(frames) == 0:
        return frames, -1
    mid = start_m + 0.5 * config.window_m
    return frames, int(frames[np.argmin(np.abs(dist[frames] - mid))])


def build_qpc(result: VOResult, start_m: float, config: QPCConfig | None = None,
              distance: np.ndarray | None = None, refined: bool = True) -> QPC | None:
    """The QPC of the window [start_m, start_m + window_m] of travel; None when it has too few points.
    ``refined=False`` stops after the crop (the ablation's "no refine" queries)."""
    cfg = config or QPCConfig()
    cfg.validate()
    dist = travelled_distance(result) if distance is None else distance
    frames, centre_frame = window_frames(dist, start_m, cfg, result.valid)
    if len(frames) == 0:
        return None
    R = result.gravity_from_world
    centre_world = result.positions[centre_frame] + R.T @ np.array([0.0, 0.0, cfg.box_centre_above_camera_m])

    kf_frames = result.keyframes
    window_kf = np.flatnonzero((kf_frames >= frames[0]) & (kf_frames <= frames[-1]))
    pts = result.points
    sel = np.isin(pts.reference_keyframe, window_kf) if len(window_kf) else np.zeros(len(pts), bool)
    local = (pts.xyz[sel] - centre_world) @ R.T
    half = np.asarray(cfg.box_m, dtype=np.float64) / 2.0
    inside = np.all(np.abs(local) <= half, axis=1)
    local = local[inside]
    if len(local) < cfg.min_points:
        log.debug("window at %.1f m: %d points, too few for a QPC", start_m, len(local))
        return None
    # each point was seen from the keyframe that made it: the ray between crossed free space
    made_by = result.positions[kf_frames[pts.reference_keyframe[sel][inside]]]
    free = free_raster(local, (made_by - centre_world) @ R.T, half_m=float(half[0]))
    if refined:
        out, stats = refine(local, cfg)
        out = out[np.all(np.abs(out) <= half, axis=1)]
        if len(out) < cfg.min_points:   # a few distinct spots seen many times: de-duplicated to a handful
            log.debug("window at %.1f m: %d points after the refine (%d before), too few for a QPC", start_m,
                      len(out), len(local))
            return None
    else:
        out, stats = local, {"refine_ms": 0.0, "refined": False}
    forward = R @ result.world_from_cam[centre_frame, :3, 2]   # the camera's optical axis in the box frame
    placed = frames[np.isfinite(result.positions[frames]).all(axis=1)]   # a valid frame should have a pose
    path = (result.positions[placed[np.linspace(0, len(placed) - 1, PATH_SAMPLES).round().astype(int)]]
            - centre_world) @ R.T if len(placed) else None
    stats.update(start_m=start_m, centre_frame=centre_frame,
                 heading_box_rad=float(np.arctan2(forward[1], forward[0])),
                 vo_segments=_window_segment(result, frames, centre_frame))
    return QPC(out, centre_world, R, (int(frames[0]), int(frames[-1])), kf_frames[window_kf], len(local),
               stats["refine_ms"], stats, None if path is None else path[:, :2].copy(), free)


def _window_segment(result: VOResult, frames: np.ndarray, centre_frame: int) -> int | None:
    """A window's ``stats["vo_segments"]``: the number (1, 2, ...) of the VO segment of its centre frame, when all
    the window's frames lie in that segment; None when it spans a re-initialisation (its frames lie in two VO
    frames) or the run does not say which frame lies in which."""
    segments = result.frame_segments
    if segments is None:
        return None
    own = int(segments[centre_frame])
    if own < 0 or np.any(segments[frames] != own):
        return None
    return own + 1


def motion_between(previous: QPC, current: QPC, max_tilt_deg: float = 3.0) -> np.ndarray | None:
    """The VO's displacement (2,) of the box centre from ``previous`` to ``current``, in ``current``'s box frame,
    when both come from one continuous VO frame: each window within one VO segment and both in the same
    (``stats["vo_segments"]``, None for a window across a re-initialisation), gravity estimates within
    ``max_tilt_deg`` (a streaming VO refines its up vector as it goes) and a step no longer than two windows.
    None otherwise (nothing to chain)."""
    segment = previous.stats.get("vo_segments")
    if segment is None or segment != current.stats.get("vo_segments"):
        return None
    up0, up1 = previous.gravity_from_world[2], current.gravity_from_world[2]
    if np.degrees(np.arccos(np.clip(float(up0 @ up1), -1.0, 1.0))) > max_tilt_deg:
        return None
    step = current.gravity_from_world @ (current.centre_world - previous.centre_world)
    if not np.all(np.isfinite(step)) or np.linalg.norm(step[:2]) > 2.0 * QPCConfig.window_m:
        return None
    return step[:2]


def chunk(result: VOResult, config: QPCConfig | None = None) -> list[QPC]:
    """All complete windows of a finished run."""
    cfg = config or QPCConfig()
    dist = travelled_distance(result)
    out = []
    for s in window_starts(float(dist[-1]) if len(dist) else 0.0, cfg):
        q = build_qpc(result, s, cfg, dist)
        if q is not None:
            out.append(q)
    return out


class QPCStream:
    """Feed frames one by one; ``add`` returns a QPC whenever a window of travel completes (else None).

    ``vo`` is a :class:`voloc.vo.VisualOdometry` (or anything with ``track(image)`` and ``result()``). A window
    [s, s + window_m] completes once the VO's metric result has travelled past its end; its QPC uses the map as it
    stands then. The tracker's running distance (``vo.travelled_m``, cheap) only says when to build the result
    and look; the window closes on the result's own distance, the one ``build_qpc`` cuts windows by, so no window
    misses its last frames where the two differ (late in 08 the running one is ahead by up to 40 frames).
    """

    def __init__(self, vo, config: QPCConfig | None = None):
        self.vo = vo
        self.config = config or QPCConfig()
        self.config.validate()
        self._next_start = 0.0
        self._look_at = 0.0   # running distance before which the result is not built again
        self._partial_given = False   # flush() gave the last, partial window
        self._final = None   # flush()'s (result, distance) of the run as it ended: one build for every call

    def add(self, frame: np.ndarray) -> QPC | None:
        self.vo.track(frame)
        self._partial_given, self._final = False, None   # the run goes on
        cfg = self.config
        due = self._next_start + cfg.window_m
        running = getattr(self.vo, "travelled_m", None)
        if running is not None and running < max(due, self._look_at):
            return None
        result = self.vo.result()
        dist = travelled_distance(result)
        if dist[-1] < due:
            if running is not None:   # the result lags the running distance: look again once it may have caught up
                self._look_at = running + (due - dist[-1])
            return None
        qpc = build_qpc(result, self._next_start, cfg, dist)
        self._next_start += cfg.step_m
        return qpc

    def flush(self) -> QPC | None:
        """At the end of a run: the next window the stream still owes, one per call, None when there is none left.
        First every complete window not given yet (``add`` looks at the result only once the tracker's running
        distance says a window may be complete: where that lags the result's, as after a re-initialisation,
        complete windows are still waiting at the end), then the last, incomplete window if it is at least half
        full. Called until None, the stream has given the windows :func:`chunk` cuts from the final result (those
        with enough points), plus that partial one."""
        cfg = self.config
        if self._partial_given:
            return None
        if self._final is None:
            result = self.vo.result()
            self._final = result, travelled_distance(result) if len(result) else np.zeros(1)
        result, dist = self._final
        while self._next_start + cfg.window_m <= dist[-1] + 1e-9:   # complete, as window_starts has it
            qpc = build_qpc(result, self._next_start, cfg, dist)
            self._next_start += cfg.step_m
            if qpc is not None:
                return qpc
        if dist[-1] - self._next_start < 0.5 * cfg.window_m:
            return None
        qpc = build_qpc(result, self._next_start, cfg, dist)
        self._next_start += cfg.step_m
        self._partial_given = True
        return qpc

    def flush_all(self) -> list[QPC]:
        """Every window :meth:`flush` still gives, in order."""
        out = []
        while (qpc := self.flush()) is not None:
            out.append(qpc)
        return out
