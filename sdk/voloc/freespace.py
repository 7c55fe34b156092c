"""The free space a query window saw: bird's-eye cells its camera looked through.

A VO point is seen from the keyframe that created it, so the line from that camera to the point crossed empty
space. On the map the same cells must be empty too: a candidate fit that puts the map's walls or trees where the
query's camera saw through is a wrong fit, however well the query's own structure lands on the map's. The
verifier (``voloc.verify``, ``VerifyConfig.free_weight``) subtracts the map's structure on these cells from the
overlap; on a street lined with look-alike trees that is what tells the right stretch from a similar one.

The raster is in the query box frame (x, y metres from the box centre), ``FREE_CELL_M`` cells over the box,
``side`` cells a side: cell (i, j) covers x in [i * cell - side * cell / 2, ...). Only rays to structure points
(above ``min_z_m`` in the box frame, ~2.15 m above the road: walls and trees, not cars) are traced, and each
stops ``margin_m`` short of its point (the point's own cell and the VO's depth noise are not free).
"""

from __future__ import annotations

import numpy as np

from .checks import finite
from .errors import SettingError

FREE_CELL_M = 0.5      # raster cell
FREE_MARGIN_M = 2.0    # a ray stops this far short of its point
FREE_MIN_Z_M = -3.5    # rays to points above this height in the box frame (the box centre is camera + 4 m)
RAY_STEP_M = 0.25      # samples along a ray, at most half a cell apart (free_raster): no cell the ray runs through
#                        for half a cell or more is skipped (one whose corner it clips may be)


def free_raster(points, origins, half_m: float = 20.0, cell_m: float = FREE_CELL_M,
                margin_m: float = FREE_MARGIN_M, min_z_m: float = FREE_MIN_Z_M) -> np.ndarray:
    """(side, side) bool raster, side = 2 * half_m / cell_m, of the cells crossed by the rays from ``origins``
    (N, 3) to ``points`` (N, 3), both in the box frame, each ray stopped ``margin_m`` short of its point and
    sampled every ``RAY_STEP_M`` or half a cell, whichever is shorter (0.25 m at the default 0.5 m cells)."""
    for name, value in (("half_m", half_m), ("cell_m", cell_m)):
        if not finite(value) or value <= 0:
            raise SettingError(f"free_raster's {name} must be a positive number (metres), got {value!r}")
    if not finite(margin_m) or margin_m < 0:
        raise SettingError(f"free_raster's margin_m must be a finite number >= 0 (metres), got {margin_m!r}")
    if not finite(min_z_m):
        raise SettingError(f"free_raster's min_z_m must be a finite height (metres, box frame), got {min_z_m!r}")
    step = min(RAY_STEP_M, cell_m / 2)
    p, o = np.asarray(points, np.float64).reshape(-1, 3), np.asarray(origins, np.float64).reshape(-1, 3)
    if p.shape != o.shape:
        raise ValueError(f"points {p.shape} and ray origins {o.shape} must pair up")
    keep = (p[:, 2] > min_z_m) & np.isfinite(p).all(axis=1) & np.isfinite(o).all(axis=1)
    p, o = p[keep, :2], o[keep, :2]
    side = int(round(2 * half_m / cell_m))
    out = np.zeros((side, side), bool)
    d = p - o
    length = np.linalg.norm(d, axis=1)
    n = np.maximum(np.ceil((length - margin_m) / step).astype(np.int64), 0)   # samples short of the margin
    if not n.sum():
        return out
    ray = np.repeat(np.arange(len(p)), n)
    t = (np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)) * step
    xy = o[ray] + d[ray] * (t / length[ray])[:, None]
    ij = np.floor(xy / cell_m).astype(np.int64) + side // 2
    ok = ((ij >= 0) & (ij < side)).all(axis=1)
    out[ij[ok, 0], ij[ok, 1]] = True
    return out


def raster_centres(free: np.ndarray, cell_m: float = FREE_CELL_M) -> np.ndarray:
    """(M, 2) float32 box-frame centres of a raster's set cells (``cell_m`` metres)."""
    if not finite(cell_m) or cell_m <= 0:
        raise SettingError(f"a free-space raster's cell_m must be a positive number (metres), got {cell_m!r}")
    free = np.asarray(free, bool)
    if free.ndim != 2 or free.shape[0] != free.shape[1]:
        raise ValueError(f"a free-space raster must be square (side, side), got shape {free.shape}")
    i, j = np.nonzero(free)
    side = free.shape[0]
    return np.column_stack([(i - side // 2 + 0.5) * cell_m, (j - side // 2 + 0.5) * cell_m]).astype(np.float32)


