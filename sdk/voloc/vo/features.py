"""Feature detection with an even spatial distribution (grid bucketing).

ORB's FAST detector at full resolution (one pyramid level: the tracker follows the corners with KLT, which has
its own pyramid), then at most a fixed number of the strongest corners per grid cell, so that weakly textured
regions such as the road, which carry the scale, still get features.
"""

from __future__ import annotations

import cv2
import numpy as np


class GridDetector:
    """Corners bucketed into ``rows`` x ``cols`` cells, at most ``max_features`` in total."""

    def __init__(self, max_features: int = 1000, rows: int = 6, cols: int = 20, fast_threshold: int = 10,
                 min_distance_px: float = 10.0):
        self.max_features = int(max_features)
        self.rows, self.cols = int(rows), int(cols)
        self.min_distance_px = float(min_distance_px)
        self._orb = cv2.ORB_create(nfeatures=8 * self.max_features, nlevels=1, edgeThreshold=15,
                                   fastThreshold=int(fast_threshold), scoreType=cv2.ORB_FAST_SCORE)

    def detect(self, grey: np.ndarray, existing: np.ndarray | None = None) -> np.ndarray:
        """New corners (M, 2) float32, away from the ``existing`` (N, 2) points, filling the cells they leave
        short of their quota."""
        h, w = grey.shape[:2]
        mask = np.full((h, w), 255, dtype=np.uint8)
        n_cells = self.rows * self.cols
        quota = max(1, int(np.ceil(self.max_features / n_cells)))
        cell_count = np.zeros(n_cells, dtype=np.int64)
        if existing is not None and len(existing):
            e = np.asarray(existing, dtype=np.float32).reshape(-1, 2)
            r = max(1, int(self.min_distance_px))
            for x, y in e.astype(np.int32):
                cv2.circle(mask, (int(x), int(y)), r, 0, -1)
            cell_count = np.bincount(self._cell(e, w, h), minlength=n_cells)
        keypoints = self._orb.detect(grey, mask)
        if not keypoints:
            return np.zeros((0, 2), dtype=np.float32)
        pts = np.array([k.pt for k in keypoints], dtype=np.float32)
        response = np.array([k.response for k in keypoints], dtype=np.float32)
        cell = self._cell(pts, w, h)
        # Strongest first within each cell; keep the first (quota - already there) of each cell.
        order = np.lexsort((-response, cell))
        cell_sorted = cell[order]
        first = np.searchsorted(cell_sorted, cell_sorted, side="left")
        rank = np.arange(len(order)) - first
        room = np.maximum(quota - cell_count, 0)
        chosen = order[rank < room[cell_sorted]]
        budget = self.max_features - int(min(cell_count.sum(), self.max_features))
        if len(chosen) > budget:
            chosen = chosen[np.argsort(-response[chosen])[:budget]]
        return pts[chosen]

    def _cell(self, pts: np.ndarray, w: int, h: int) -> np.ndarray:
        cx = np.clip((pts[:, 0] * self.cols / w).astype(np.int64), 0, self.cols - 1)
        cy = np.clip((pts[:, 1] * self.rows / h).astype(np.int64), 0, self.rows - 1)
        return cy * self.cols + cx
