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

from .errors import require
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
    workers: int = 1         # kNN threads (scipy); 1 keeps the client single-core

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


def _kdtree(points: np.ndarray):
    return require("scipy.spatial", "export", "scipy").cKDTree(points)


def _knn(points: np.ndarray, k: int, workers: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Distances and indices of the ``k`` nearest neighbours of every point, itself excluded."""
    dist, idx = _kdtree(points).query(points, k=k + 1, workers=workers)
    return dist[:, 1:], idx[:, 1:]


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
    (``knn_idx`` (N, k): neighbour indices already known)."""
    points = np.asarray(points, dtype=np.float64)
    if len(points) < 2 or k <= 0:
        return points.copy()
    k = min(k, len(points) - 1)
    idx = knn_idx if knn_idx is not None else _knn(points, k)[1]
    mids = 0.5 * (points[:, None, :] + points[idx[:, :k]])
    return np.vstack([points, mids.reshape(-1, 3)])


def voxel_deduplicate(points: np.ndarray, voxel_m: float = 0.1) -> np.ndarray:
    """One point per occupied voxel of edge ``voxel_m``: the centroid of the points in it."""
    points = np.asarray(points)
    if len(points) == 0:
        return np.zeros((0, 3))
    lo = points.min(axis=0)
    q = ((points - lo) * (1.0 / voxel_m)).astype(np.int64)  # non-negative, so truncation is floor
    span = q.max(axis=0) + 1
    key = (q[:, 0] * span[1] + q[:, 1]) * span[2] + q[:, 2]
    if int(np.prod(span)) < 2**31:  # a sub-map box at 0.1 m fits: sort 32-bit keys, twice as fast
        key = key.astype(np.int32)
    _, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    out = np.empty((len(counts), 3))
    for d in range(3):
        out[:, d] = np.bincount(inverse, weights=points[:, d], minlength=len(counts))
    return out / counts[:, None]


def refine(points: np.ndarray, config: QPCConfig | None = None) -> tuple[np.ndarray, dict]:
    """Outlier removal, densification, voxel de-duplication. Returns (points, counts and timings).

    One kNN query serves both the outlier test and the densification: the outliers are by construction far from
    the other points and so rarely among an inlier's neighbours; the few inliers that had one get an exact query
    among the inliers instead.
    """
    cfg = config or QPCConfig()
    t0 = time.perf_counter()
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    k_out, k_den = cfg.outlier_k, min(cfg.densify_k, max(len(points) - 1, 0))
    k = max(k_out, k_den)
    if len(points) <= k + 1:
        keep = np.ones(len(points), dtype=bool)
        kept, idx = points, None
    else:
        dist, nbr = _knn(points, k, cfg.workers)
        keep = remove_statistical_outliers(points, k_out, cfg.outlier_mu, (dist[:, :k_out], nbr[:, :k_out]))
        kept = points[keep]
        idx = None
        if k_den > 0 and len(kept) > k_den:
            new_index = np.cumsum(keep) - 1
            nbr = nbr[keep, :k_den]
            clean = keep[nbr].all(axis=1)
            idx = new_index[nbr]
            if not clean.all():
                _, fix = _kdtree(kept).query(kept[~clean], k=k_den + 1, workers=cfg.workers)
                idx[~clean] = fix[:, 1:]
    t1 = time.perf_counter()
    dense = densify_midpoints(kept, k_den, idx) if idx is not None else densify_midpoints(kept, k_den)
    t2 = time.perf_counter()
    out = voxel_deduplicate(dense, cfg.voxel_m)
    t3 = time.perf_counter()
    stats = {"input": int(len(points)), "after_outliers": int(keep.sum()), "after_densify": int(len(dense)),
             "output": int(len(out)), "outlier_ms": (t1 - t0) * 1e3, "densify_ms": (t2 - t1) * 1e3,
             "voxel_ms": (t3 - t2) * 1e3, "refine_ms": (t3 - t0) * 1e3}
    return out, stats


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
