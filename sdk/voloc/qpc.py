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
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from .neighbors import NeighborIndex
from .vo.result import VOResult

log = logging.getLogger("voloc.qpc")


@dataclass
class QPCConfig:
    window_m: float = 40.0
    step_m: float = 20.0
    box_m: tuple[float, float, float] = (40.0, 40.0, 15.0)
    box_centre_above_camera_m: float = 4.0
    outlier_k: int = 20
    outlier_mu: float = 2.0
    densify_k: int = 20      # the paper: 20 for ORB-SLAM / VINS clouds, 10 for DSO
    voxel_m: float = 0.1
    min_points: int = 30     # fewer points in a window: no QPC for it

    def to_dict(self) -> dict:
        return asdict(self)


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
    the mean of the ``t_i`` over the cloud plus ``mu`` standard deviations."""
    points = np.asarray(points, dtype=np.float64)
    if len(points) <= k:
        return np.ones(len(points), dtype=bool)
    dist, _ = knn if knn is not None else _knn(points, k)
    t = dist.mean(axis=1)
    return t < t.mean() + mu * t.std()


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


def _spatial_order(cols: np.ndarray, cell_m: float = 1.0) -> np.ndarray:
    """A permutation that puts points given as coordinate columns (3, N) in x-major order of ``cell_m`` cells:
    nearby points end up near each other in memory, which makes the kNN queries and the gathers cache-friendly
    (several per cent of the refine on a 20k-point cloud)."""
    q = [((c - c.min()) * (1.0 / cell_m)).astype(np.int64) for c in cols]
    span = [int(c.max()) + 1 for c in q]
    key = q[0]
    key *= span[1]
    key += q[1]
    key *= span[2]
    key += q[2]
    n = cols.shape[1]
    bits = max(int(n - 1).bit_length(), 1)
    if float(span[0]) * span[1] * span[2] >= 2.0 ** (63 - bits):
        return np.argsort(key, kind="stable")
    key <<= bits
    key |= np.arange(n, dtype=np.int64)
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


def _distinct_pairs(d2: np.ndarray, nbr: np.ndarray, keep: np.ndarray) -> tuple[np.ndarray, ...]:
    """The (point, neighbour) pairs of the densification with each distinct midpoint once: (i1, j1) the pairs of
    weight 1, (i2, j2) those of weight 2, as index arrays. ``d2``, ``nbr`` (N, k): every point's squared distances
    to and indices of its K neighbours, nearest first (the final lists: an inlier's K nearest inliers), as
    :meth:`NeighborIndex.query_self_sq` gives them; ``keep`` (N,): the inliers, the only rows used.

    Point ``i``'s neighbour ``j`` gives the same midpoint as ``j``'s neighbour ``i`` when the pair is mutual; in a
    street cloud about 85 % of the pairs are, so about 40 % of the midpoints are copies. ``i`` is certainly in
    ``j``'s list when ``d(i, j)`` is below ``j``'s k-th neighbour distance or ``i`` is ``j``'s k-th neighbour (the
    distances are FLANN's, from the same float32 coordinates, equal whichever point asks, and the search is exact).
    A pair is taken as mutual when that holds both ways, a test that both points evaluate alike; it is then taken
    once, from its smaller index, with weight 2. Any other pair (a tie at a k-th distance) is kept as it comes,
    with weight 1, and its copy, if there is one, too: the weights are always right.
    """
    n, k = nbr.shape
    rows = np.arange(n, dtype=nbr.dtype)[:, None]
    last_d2, last = np.ascontiguousarray(d2[:, -1]), np.ascontiguousarray(nbr[:, -1])
    mutual = d2 < np.take(last_d2, nbr)  # i is certainly in j's list
    mutual |= np.take(last, nbr) == rows
    # ... and j in i's: always, but where i's k-th distance is tied inside i's own list
    tied = np.flatnonzero(d2[:, -2] == last_d2) if k > 1 else np.zeros(0, dtype=np.intp)
    if len(tied):
        sure = d2[tied] < last_d2[tied, None]
        sure[:, -1] = True
        mutual[tied] &= sure
    inlier = np.broadcast_to(keep[:, None], mutual.shape)
    single = np.greater(inlier, mutual)  # an inlier's pair, not mutual
    double = nbr > rows
    double &= mutual
    double &= inlier
    f1, f2 = np.flatnonzero(single), np.flatnonzero(double)
    flat_nbr = nbr.reshape(-1)
    return f1 // k, np.take(flat_nbr, f1), f2 // k, np.take(flat_nbr, f2)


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
    Every pass runs over contiguous coordinate columns (3, N), which numpy does several times faster than over
    (N, 3) rows.
    """
    cfg = config or QPCConfig()
    t0 = time.perf_counter()
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    n = len(points)
    cols = np.ascontiguousarray(points.T)
    if n > 1:
        cols = np.take(cols, _spatial_order(cols), axis=1)
    k_out, k_den = cfg.outlier_k, min(cfg.densify_k, max(n - 1, 0))
    k = max(k_out, k_den)
    keep = np.ones(n, dtype=bool)
    d2 = nbr = None
    if n > k + 1:
        index = NeighborIndex(cols.T)
        d2, nbr = index.query_self_sq(k)
        t = np.sqrt(d2[:, :k_out]).sum(axis=1, dtype=np.float64)
        t *= 1.0 / k_out
        keep = t < t.mean() + cfg.outlier_mu * t.std()
        if k_den > 0 and np.count_nonzero(keep) > k_den:
            d2, nbr = d2[:, :k_den], nbr[:, :k_den]
            bad = np.flatnonzero(~np.take(keep, nbr)) // k_den
            dirty = bad[np.take(keep, bad)]
            if len(dirty):
                dirty = np.unique(dirty)
                d2[dirty], nbr[dirty] = _nearest_among_sq(index, dirty, keep, k_den)
        else:
            d2 = nbr = None
    elif k_den > 0 and n > 1:
        d2, nbr = NeighborIndex(cols.T).query_self_sq(k_den)
    t1 = time.perf_counter()
    kept_rows = np.flatnonzero(keep)
    n_kept = len(kept_rows)
    if n_kept == 0:
        return np.zeros((0, 3)), _refine_stats(n, 0, 0, 0, 0, (t0, t1, t1, t1))
    # Densify directly in voxel units from the inliers' corner: the midpoints lie between inliers, so the inliers'
    # bounds are the dense cloud's, and the voxel coordinates are plain truncations.
    kept = np.take(cols, kept_rows, axis=1)
    lo = kept.min(axis=1)
    units = cols - lo[:, None]
    units *= 1.0 / cfg.voxel_m
    units = units.astype(np.float32)
    i1 = j1 = i2 = j2 = np.zeros(0, dtype=np.intp)
    if nbr is not None:
        i1, j1, i2, j2 = _distinct_pairs(d2, nbr, keep)
    m1 = n_kept + len(i1)  # the inliers and the midpoints of weight 1, then those of weight 2
    total = m1 + len(i2)
    # A weight-2 midpoint is stored as the sum of its two points (twice the midpoint, exactly: its share of its
    # voxel's sum), which skips its halving.
    dense = np.empty((3, total), dtype=np.float32)
    for d in range(3):
        c, col = units[d], dense[d]
        np.take(c, kept_rows, out=col[:n_kept])
        mids = col[n_kept:m1]
        np.take(c, i1, out=mids)
        mids += np.take(c, j1)
        mids *= 0.5
        sums = col[m1:]
        np.take(c, i2, out=sums)
        sums += np.take(c, j2)
    t2 = time.perf_counter()
    span = [int(dense[d, :n_kept].max()) + 1 for d in range(3)]  # the inliers' bounds are the cloud's
    small = float(span[0]) * span[1] * span[2] < 2.0**31
    cells = []
    for d in range(3):
        q = dense[d].astype(np.int32 if small else np.int64)  # non-negative: truncation is floor
        q[m1:] >>= 1  # floor(s / 2) = floor(floor(s) / 2) for s >= 0: the voxel of the midpoint s / 2
        cells.append(q)
    key = _voxel_key(cells, span)
    order, number, starts = _group_by_key(key)
    m = len(starts)
    voxel_of = np.empty(total, dtype=np.intp)
    voxel_of[order] = number
    counts = np.diff(starts, append=total).astype(np.float64)
    if total > m1:
        counts += np.bincount(voxel_of[m1:], minlength=m)  # a weight-2 point counts twice
    scale = cfg.voxel_m / counts
    out = np.empty((m, 3))
    for d in range(3):
        s = np.bincount(voxel_of, weights=dense[d], minlength=m)
        s *= scale
        s += lo[d]
        out[:, d] = s
    t3 = time.perf_counter()
    return out, _refine_stats(n, n_kept, n_kept * (1 + (nbr.shape[1] if nbr is not None else 0)), total, m,
                              (t0, t1, t2, t3))


def _group_by_key(key: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Group points by an integer key (n,) >= 0: the points in key order (n,) (ties in index order), the group
    number of each point in that order (n,) intp (groups numbered in key order), and the start of each group in
    that order (V,). ``voxel_of[order] = number`` then gives each point its group, for bincounts over columns as
    they lie in memory (faster than gathering the columns into key order).

    A single integer sort of 64-bit words that hold the key above the point's index (numpy's vectorised sort:
    several times faster than ``np.unique(..., return_inverse=True)`` or a stable argsort).
    """
    n = len(key)
    bits = max(int(n - 1).bit_length(), 1)
    if bits <= 31 and int(key.max()) < 2 ** (63 - bits):
        packed = key.astype(np.int64)
        packed <<= bits
        packed |= np.arange(n, dtype=np.int64)
        packed.sort()
        order = packed & ((1 << bits) - 1)
        packed >>= bits
        skey = packed
    else:  # a huge extent: key and index do not fit one word
        order = np.argsort(key, kind="stable")
        skey = key[order]
    first = np.empty(n, dtype=bool)
    first[0] = True
    np.not_equal(skey[1:], skey[:-1], out=first[1:])
    number = np.cumsum(first, dtype=np.intp)
    number -= 1
    return order, number, np.flatnonzero(first)


def _refine_stats(n_in, n_kept, n_dense, n_distinct, n_out, times) -> dict:
    t0, t1, t2, t3 = times
    return {"input": int(n_in), "after_outliers": int(n_kept), "after_densify": int(n_dense),
            "distinct_after_densify": int(n_distinct), "output": int(n_out), "outlier_ms": (t1 - t0) * 1e3,
            "densify_ms": (t2 - t1) * 1e3, "voxel_ms": (t3 - t2) * 1e3, "refine_ms": (t3 - t0) * 1e3}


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
    starts, s = [], 0.0
    while s + config.window_m <= total_m + 1e-9:
        starts.append(s)
        s += config.step_m
    return starts


def build_qpc(result: VOResult, start_m: float, config: QPCConfig | None = None,
              distance: np.ndarray | None = None) -> QPC | None:
    """The QPC of the window [start_m, start_m + window_m] of travel; None when it has too few points."""
    cfg = config or QPCConfig()
    dist = travelled_distance(result) if distance is None else distance
    ok = result.valid
    in_window = ok & (dist >= start_m) & (dist <= start_m + cfg.window_m)
    frames = np.flatnonzero(in_window)
    if len(frames) == 0:
        return None
    mid = start_m + 0.5 * cfg.window_m
    centre_frame = int(frames[np.argmin(np.abs(dist[frames] - mid))])
    R = result.gravity_from_world
    centre_world = result.positions[centre_frame] + R.T @ np.array([0.0, 0.0, cfg.box_centre_above_camera_m])

    kf_frames = result.keyframes
    window_kf = np.flatnonzero((kf_frames >= frames[0]) & (kf_frames <= frames[-1]))
    pts = result.points
    sel = np.isin(pts.reference_keyframe, window_kf) if len(window_kf) else np.zeros(len(pts), bool)
    local = (pts.xyz[sel] - centre_world) @ R.T
    half = np.asarray(cfg.box_m, dtype=np.float64) / 2.0
    local = local[np.all(np.abs(local) <= half, axis=1)]
    if len(local) < cfg.min_points:
        log.debug("window at %.1f m: %d points, too few for a QPC", start_m, len(local))
        return None
    refined, stats = refine(local, cfg)
    refined = refined[np.all(np.abs(refined) <= half, axis=1)]
    stats.update(start_m=start_m, centre_frame=centre_frame)
    return QPC(refined, centre_world, R, (int(frames[0]), int(frames[-1])), kf_frames[window_kf], len(local),
               stats["refine_ms"], stats)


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

    ``vo`` is a :class:`voloc.vo.VisualOdometry` (or anything with ``track(image)`` and ``result()``).
    A window completes once the camera has travelled past its end; its QPC uses the map as it stands then.
    """

    def __init__(self, vo, config: QPCConfig | None = None):
        self.vo = vo
        self.config = config or QPCConfig()
        self._next_start = 0.0
        self._last_pos: np.ndarray | None = None
        self._travelled = 0.0

    def add(self, frame: np.ndarray) -> QPC | None:
        self.vo.track(frame)
        # The tracker's running distance is cheap; the full metric result is built only when a window is done.
        travelled = getattr(self.vo, "travelled_m", None)
        result = None
        if travelled is None:
            result = self.vo.result()
            travelled = float(travelled_distance(result)[-1])
        if travelled < self._next_start + self.config.window_m:
            return None
        result = result or self.vo.result()
        qpc = build_qpc(result, self._next_start, self.config)
        self._next_start += self.config.step_m
        return qpc

    def flush(self) -> QPC | None:
        """At the end of a run: the QPC of the last, incomplete window if it is at least half full."""
        result = self.vo.result()
        total = float(travelled_distance(result)[-1]) if len(result) else 0.0
        if total - self._next_start < 0.5 * self.config.window_m:
            return None
        qpc = build_qpc(result, self._next_start, self.config)
        self._next_start += self.config.step_m
        return qpc
