"""Metric scale and gravity from the road plane.

A monocular VO knows its trajectory up to scale. A car's camera sits at a known height above the road (KITTI:
1.65 m), so fitting the road plane among the map points below the camera gives the height in VO units and hence
the scale; the plane's normal is the up direction. Everything here is scale-free (thresholds are relative to
the fitted height), so it works in whatever units the VO happens to be in.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np


@dataclass
class PlaneFit:
    """Road plane in a camera frame: ``normal`` (unit, pointing from the road towards the camera, roughly -y),
    ``height`` (camera centre to plane, the frame's units), ``inliers`` (count)."""

    normal: np.ndarray
    height: float
    inliers: int


def fit_road_plane(points_cam: np.ndarray, *, rng: np.random.Generator, iterations: int = 150,
                   relative_threshold: float = 0.03, max_tilt_deg: float = 15.0, min_inliers: int = 15,
                   max_lateral: float = 4.0, max_forward: float = 25.0) -> PlaneFit | None:
    """RANSAC plane among ``points_cam`` (N, 3) in a camera frame (y down).

    Candidates are points below the camera, ahead of it and no further sideways than ``max_lateral`` times their
    height below it nor further ahead than ``max_forward`` times (a scale-free road corridor). Planes tilted more
    than ``max_tilt_deg`` from the camera's horizontal are rejected; the inlier band is ``relative_threshold`` of
    the plane's height. Returns None where no plane has ``min_inliers`` inliers.
    """
    p = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
    below = p[:, 1]
    keep = (below > 0) & (p[:, 2] > 0) & (np.abs(p[:, 0]) < max_lateral * below) & (p[:, 2] < max_forward * below)
    p = p[keep]
    if len(p) < min_inliers:
        return None
    cos_tilt = np.cos(np.deg2rad(max_tilt_deg))
    # All hypotheses at once: planes through random triples, oriented with the normal up (-y).
    triples = p[rng.integers(0, len(p), size=(iterations, 3))]
    n = np.cross(triples[:, 1] - triples[:, 0], triples[:, 2] - triples[:, 0])
    norm = np.linalg.norm(n, axis=1)
    valid = norm > 1e-12
    n = n[valid] / norm[valid, None]
    n *= np.where(n[:, 1] > 0, -1.0, 1.0)[:, None]
    d = -np.einsum("ij,ij->i", n, triples[valid, 0])  # plane n.x + d = 0; the camera is at distance d
    valid = (-n[:, 1] >= cos_tilt) & (d > 0)
    n, d = n[valid], d[valid]
    if len(n) == 0:
        return None
    counts = np.count_nonzero(np.abs(p @ n.T + d) < relative_threshold * d, axis=0)
    best_i = int(np.argmax(counts))
    if counts[best_i] < min_inliers:
        return None
    best = (n[best_i], float(d[best_i]))
    # Least-squares refit on the inliers (smallest singular vector of the centred inliers).
    n, d = best
    inl = p[np.abs(p @ n + d) < relative_threshold * d]
    centre = inl.mean(axis=0)
    _, _, vt = np.linalg.svd(inl - centre, full_matrices=False)
    n = vt[-1]
    if n[1] > 0:
        n = -n
    d = -float(n @ centre)
    if d <= 0 or -n[1] < cos_tilt:
        return None
    return PlaneFit(normal=n, height=d, inliers=len(inl))


class ScaleFilter:
    """Smooths the per-keyframe scale measurements (metres per VO unit) over time.

    The estimate is the median of the last ``window`` measurements in log space: robust to a wrong plane (a car
    side, a kerb) and slow enough not to bend the trajectory, yet it follows a slowly drifting VO scale.
    """

    def __init__(self, camera_height_m: float, window: int = 9):
        self.camera_height_m = float(camera_height_m)
        self._log_scales: deque[float] = deque(maxlen=window)

    def add(self, height_vo: float) -> None:
        if height_vo > 0 and np.isfinite(height_vo):
            self._log_scales.append(float(np.log(self.camera_height_m / height_vo)))

    @property
    def count(self) -> int:
        return len(self._log_scales)

    @property
    def scale(self) -> float | None:
        if not self._log_scales:
            return None
        return float(np.exp(np.median(np.asarray(self._log_scales))))
