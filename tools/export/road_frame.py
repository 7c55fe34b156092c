"""Road frames: turn a cloud about its box centre so the road it was recorded on runs along +-x.

The aggregator's own canonical yaw (``aggregator_model.canonical_yaw``) turns a cloud by the principal axis of
its horizontal spread. On the test twins that axis is a poor reference: a LiDAR sub-map's spread is nearly round
(eigenvalue ratio ~1.2), so its axis and that of the VO query of the same place disagree by a median of ~30
degrees (07 and 10, session 26). The drive gives a better one on both sides: a sub-map's key positions follow
the mapping drive, a query window's camera path follows the query drive, and the two directions agree to ~1
degree (median) wherever the drives share a road. The remaining sign (the drive's direction) the aggregator's
180-degree symmetrisation removes.
"""

from __future__ import annotations

import numpy as np

MAX_LINK_M = 30.0   # consecutive key positions of a drive are ~20 m apart; farther ones are another pass


def submap_road_angles(centres: np.ndarray, frames: np.ndarray, max_link_m: float = MAX_LINK_M) -> np.ndarray:
    """(n,) the drive's direction (radians, map axes) at each sub-map of one drive: the chord between its key
    neighbours in frame order (one side at a drive's ends or where the other is over ``max_link_m`` away); NaN
    for a sub-map with no neighbour that near."""
    centres = np.asarray(centres, np.float64).reshape(-1, 3)[:, :2]
    order = np.argsort(np.asarray(frames), kind="stable")
    p = centres[order]
    out = np.full(len(p), np.nan)
    for k in range(len(p)):
        a = p[k - 1] if k > 0 and np.linalg.norm(p[k] - p[k - 1]) <= max_link_m else p[k]
        b = p[k + 1] if k + 1 < len(p) and np.linalg.norm(p[k + 1] - p[k]) <= max_link_m else p[k]
        if np.any(a != b):
            out[k] = np.arctan2(b[1] - a[1], b[0] - a[0])
    angles = np.empty(len(p))
    angles[order] = out
    return angles


def path_angle(path: np.ndarray) -> float:
    """The direction (radians, box axes) of a window's camera path ((S, 2) positions): first to last; NaN if the
    camera did not move."""
    d = np.asarray(path, np.float64)[-1] - np.asarray(path, np.float64)[0]
    return float(np.arctan2(d[1], d[0])) if np.hypot(*d) > 1e-6 else float("nan")


def principal_angle(xy: np.ndarray) -> float:
    """The principal axis of a cloud's horizontal spread (the aggregator's own reference), for clouds whose drive
    direction is unknown."""
    d = np.asarray(xy, np.float64)[:, :2]
    d = d - d.mean(axis=0)
    a, c, b = (d[:, 0] ** 2).mean(), (d[:, 1] ** 2).mean(), (d[:, 0] * d[:, 1]).mean()
    return 0.5 * float(np.arctan2(2 * b, a - c))


def to_road_frame(points: np.ndarray, angle: float) -> np.ndarray:
    """``points`` (N, >=2) turned about the box centre by ``-angle``, so a road along ``angle`` runs along +x
    (NaN: the cloud's principal axis instead). The other columns are kept."""
    if not np.isfinite(angle):
        angle = principal_angle(points)
    c, s = np.cos(angle), np.sin(angle)
    out = np.array(points, dtype=np.float32, copy=True)
    x, y = out[:, 0].copy(), out[:, 1].copy()
    out[:, 0] = c * x + s * y
    out[:, 1] = c * y - s * x
    return out
