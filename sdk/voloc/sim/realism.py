"""How real does a synthetic sequence look? Image, ORB and LiDAR statistics, synthetic against real KITTI.

The figures are chosen for what the pipeline consumes: ORB keypoints and how many of their matches survive an
essential-matrix RANSAC (the VO front end), and the density and reach of the LiDAR returns (the map builder).
:func:`compare_sequences` reports each as a ratio synthetic / real, so 1.0 means "like KITTI".
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Sequence

import cv2
import numpy as np

from ..errors import SettingError
from ..kitti import KittiSequence

log = logging.getLogger(__name__)

ORB_FEATURES = 3000
LOWE_RATIO = 0.8
RANSAC_CONFIDENCE = 0.999
RANSAC_THRESHOLD_PX = 1.0
MIN_RANGE_M = 0.5  # returns closer than this are "no return" (zeros) or hits on the car itself
FAR_RANGE_M = 40.0
FAST_THRESHOLD = 20  # ORB's own FAST threshold
SATURATED_LEVEL = 250  # grey level at and above which a pixel counts as near-saturated


def _default_K(width: int, height: int) -> np.ndarray:
    """KITTI-like intrinsics for an image size (focal = 0.577 width, as 707 px for 1226 px)."""
    f = 0.577 * width
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


def _essential_inliers(kp_a, des_a, kp_b, des_b, K: np.ndarray, matcher) -> tuple[int, int]:
    """(ratio-test ORB matches, inliers of a RANSAC essential matrix among them) between two frames."""
    if des_a is None or des_b is None or len(kp_a) < 2 or len(kp_b) < 2:
        return 0, 0
    good = [m[0] for m in matcher.knnMatch(des_a, des_b, k=2)
            if len(m) == 2 and m[0].distance < LOWE_RATIO * m[1].distance]
    if len(good) < 5:  # the five-point solver needs five
        return len(good), 0
    pts_a = np.float64([kp_a[m.queryIdx].pt for m in good])
    pts_b = np.float64([kp_b[m.trainIdx].pt for m in good])
    try:
        E, mask = cv2.findEssentialMat(pts_a, pts_b, K, cv2.RANSAC, RANSAC_CONFIDENCE, RANSAC_THRESHOLD_PX)
    except cv2.error:  # degenerate samples (e.g. unrelated frames) can make the polynomial solver assert
        return len(good), 0
    if E is None or mask is None:
        return len(good), 0
    return len(good), int(np.count_nonzero(mask))


def orb_stats(images: Iterable[np.ndarray], K: np.ndarray | None = None) -> dict:
    """ORB statistics of a frame sequence (grey uint8 images, in order).

    ``median_keypoints``: median ORB keypoints per frame (``nfeatures=3000``, so at most 3000), with its 10th and
    90th percentiles. ``track_ratio``: median over consecutive frame pairs of the fraction of Lowe-ratio (0.8)
    Hamming matches that are inliers of ``cv2.findEssentialMat`` (RANSAC, 0.999, 1 px) with intrinsics ``K``
    (by default KITTI-like for the image size; the 1 px threshold makes the figure insensitive to the focal).
    Pairs with fewer than 5 matches count as 0. The fraction alone flatters frames that barely match (a
    handful of chance matches fits an essential matrix well), so ``track_inliers_median`` gives the median
    inlier count per pair and ``matches_median`` the median ratio-test match count.

    On KITTI the 3000 cap is reached in most frames, so ``fast_corners_median`` (and p10/p90) counts FAST
    corners (threshold 20, non-maximum suppression, full resolution) without a cap, to tell texture density
    apart above the cap. Also the pooled grey-level statistics of the frames (see :func:`image_stats`).
    """
    orb = cv2.ORB_create(nfeatures=ORB_FEATURES)
    fast = cv2.FastFeatureDetector_create(threshold=FAST_THRESHOLD, nonmaxSuppression=True)
    corners: list[int] = []
    matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
    counts: list[int] = []
    ratios: list[float] = []
    matches: list[int] = []
    inliers: list[int] = []
    grey = _GreyAccumulator()
    previous = None
    for image in images:
        image = _as_grey(image)
        grey.add(image)
        if K is None:
            K = _default_K(image.shape[1], image.shape[0])
        keypoints, descriptors = orb.detectAndCompute(image, None)
        counts.append(len(keypoints))
        corners.append(len(fast.detect(image)))
        if previous is not None:
            n_matches, n_inliers = _essential_inliers(*previous, keypoints, descriptors, K, matcher)
            matches.append(n_matches)
            inliers.append(n_inliers)
            ratios.append(n_inliers / n_matches if n_matches else 0.0)
        previous = (keypoints, descriptors)
    if not counts:
        raise ValueError("orb_stats needs at least one image")
    return {
        "frames": len(counts),
        "median_keypoints": float(np.median(counts)),
        "keypoints_p10": float(np.percentile(counts, 10)),
        "keypoints_p90": float(np.percentile(counts, 90)),
        "fast_corners_median": float(np.median(corners)),
        "fast_corners_p10": float(np.percentile(corners, 10)),
        "fast_corners_p90": float(np.percentile(corners, 90)),
        "track_ratio": float(np.median(ratios)) if ratios else float("nan"),
        "track_ratio_p10": float(np.percentile(ratios, 10)) if ratios else float("nan"),
        "matches_median": float(np.median(matches)) if matches else float("nan"),
        "track_inliers_median": float(np.median(inliers)) if inliers else float("nan"),
        **grey.stats(),
    }


def image_stats(images: Iterable[np.ndarray]) -> dict:
    """Grey-level statistics over all pixels of all frames.

    ``intensity_mean`` and ``intensity_std`` (pooled over pixels: brightness and global contrast),
    ``frame_mean_std`` (spread of the per-frame mean: exposure flicker), ``saturated_fraction`` (pixels >= 250)
    and ``dark_fraction`` (pixels <= 5).
    """
    grey = _GreyAccumulator()
    for image in images:
        grey.add(_as_grey(image))
    return grey.stats()


class _GreyAccumulator:
    def __init__(self):
        self.histogram = np.zeros(256, dtype=np.int64)
        self.frame_means: list[float] = []

    def add(self, image: np.ndarray) -> None:
        self.histogram += np.bincount(image.ravel(), minlength=256)
        self.frame_means.append(float(image.mean()))

    def stats(self) -> dict:
        total = self.histogram.sum()
        if total == 0:
            return {}
        levels = np.arange(256)
        mean = float((levels * self.histogram).sum() / total)
        std = float(np.sqrt(((levels - mean) ** 2 * self.histogram).sum() / total))
        return {
            "intensity_mean": mean,
            "intensity_std": std,
            "frame_mean_std": float(np.std(self.frame_means)),
            "saturated_fraction": float(self.histogram[SATURATED_LEVEL:].sum() / total),
            "dark_fraction": float(self.histogram[:6].sum() / total),
        }


def _as_grey(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if image.dtype != np.uint8:
        raise ValueError(f"images must be uint8, got {image.dtype}")
    return image


def lidar_stats(scans: Iterable[np.ndarray]) -> dict:
    """LiDAR statistics of a scan sequence ((N, >=3) arrays, x, y, z in the scanner frame, metres).

    Only returns with range > 0.5 m count (KITTI stores no zero points, but a simulator may write misses as
    zeros). ``median_points``: median returns per scan, with 10th/90th percentiles. ``far_returns_fraction``:
    fraction of all returns (pooled over scans) with range > 40 m. Also the median and 99th-percentile range,
    and the mean reflectance where the scans have a 4th column.
    """
    counts: list[int] = []
    far = 0
    range_histogram = np.zeros(1201, dtype=np.int64)  # 0.1 m bins up to 120 m, last bin open
    reflectance_sum, reflectance_n = 0.0, 0
    for scan in scans:
        scan = np.asarray(scan)
        ranges = np.linalg.norm(scan[:, :3].astype(np.float64), axis=1)
        valid = ranges > MIN_RANGE_M
        ranges = ranges[valid]
        counts.append(int(valid.sum()))
        far += int(np.count_nonzero(ranges > FAR_RANGE_M))
        range_histogram += np.bincount(np.minimum((ranges * 10).astype(np.int64), 1200), minlength=1201)
        if scan.shape[1] > 3:
            reflectance_sum += float(scan[valid, 3].astype(np.float64).sum())
            reflectance_n += int(valid.sum())
    if not counts:
        raise ValueError("lidar_stats needs at least one scan")
    total = int(sum(counts))
    cumulative = np.cumsum(range_histogram)

    def range_percentile(q):
        return float(np.searchsorted(cumulative, q / 100.0 * total) + 0.5) / 10.0 if total else float("nan")
    return {
        "scans": len(counts),
        "median_points": float(np.median(counts)),
        "points_p10": float(np.percentile(counts, 10)),
        "points_p90": float(np.percentile(counts, 90)),
        "far_returns_fraction": far / total if total else float("nan"),
        "range_median_m": range_percentile(50),
        "range_p99_m": range_percentile(99),
        "reflectance_mean": reflectance_sum / reflectance_n if reflectance_n else float("nan"),
    }


def _frame_indices(seq: KittiSequence, frames: int | Sequence[int] | None) -> list[int]:
    if frames is None:
        return list(range(len(seq)))
    if isinstance(frames, (int, np.integer)):
        return list(range(min(int(frames), len(seq))))
    return [int(i) for i in frames]


def sequence_stats(seq: KittiSequence, frames: int | Sequence[int] | None = None) -> dict:
    """:func:`orb_stats` of the images (with the sequence's K) and :func:`lidar_stats` of the scans (None if it
    has none). ``frames``: None for all, an int for the first n, or explicit indices."""
    indices = _frame_indices(seq, frames)
    stats = {"name": seq.name, "orb": orb_stats((seq.image(i) for i in indices), K=seq.calib.K), "lidar": None}
    if seq.velodyne_paths:
        stats["lidar"] = lidar_stats(seq.scan(i) for i in indices)
    return stats


def _ratio(a: float, b: float) -> float:
    return float(a) / float(b) if b and np.isfinite(a) and np.isfinite(b) else float("nan")


def compare_sequences(sim_seq: KittiSequence, real_seq: KittiSequence,
                      frames: int | Sequence[int] | None = None) -> dict:
    """Synthetic / real ratios of the ORB and LiDAR statistics (1.0 = like the real sequence).

    Returns ``orb_keypoints_ratio``, ``orb_track_ratio``, ``lidar_points_ratio``, ``far_returns_ratio`` (NaN where
    either sequence has no scans), and the raw statistics under ``"sim"`` and ``"real"``. ``frames`` selects the
    same frames of both: None for all of each, an int for the first n of each, or explicit indices. SettingError
    for an int below 1 or no indices.
    """
    if isinstance(frames, (int, np.integer)) and frames < 1:
        raise SettingError(f"--frames must be at least 1 (the first N frames of each sequence), got {frames}")
    if frames is not None and not isinstance(frames, (int, np.integer)) and not len(frames):
        raise SettingError("frames selects no frame: give at least one index")
    sim = sequence_stats(sim_seq, frames)
    real = sequence_stats(real_seq, frames)
    if sim["lidar"] is None or real["lidar"] is None:
        log.warning("no LiDAR scans in %s: LiDAR ratios are NaN",
                    " and ".join(s["name"] for s in (sim, real) if s["lidar"] is None))
    nan_lidar = {"median_points": float("nan"), "far_returns_fraction": float("nan")}
    sim_lidar, real_lidar = sim["lidar"] or nan_lidar, real["lidar"] or nan_lidar
    return {
        "orb_keypoints_ratio": _ratio(sim["orb"]["median_keypoints"], real["orb"]["median_keypoints"]),
        "orb_track_ratio": _ratio(sim["orb"]["track_ratio"], real["orb"]["track_ratio"]),
        "lidar_points_ratio": _ratio(sim_lidar["median_points"], real_lidar["median_points"]),
        "far_returns_ratio": _ratio(sim_lidar["far_returns_fraction"], real_lidar["far_returns_fraction"]),
        "sim": sim,
        "real": real,
    }
