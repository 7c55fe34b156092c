"""Realism metrics on tiny inputs whose answers are known, and the synthetic/real comparison."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from voloc.kitti import Calib, frame_paths, load_sequence, write_sequence_meta, write_velodyne
from voloc.sim.realism import compare_sequences, image_stats, lidar_stats, orb_stats

K = np.array([[300.0, 0.0, 160.0], [0.0, 300.0, 120.0], [0.0, 0.0, 1.0]])


def _texture(height=260, width=360, seed=0) -> np.ndarray:
    """Blob texture with plenty of corners at all ORB pyramid levels."""
    rng = np.random.default_rng(seed)
    noise = rng.random((height // 4, width // 4)).astype(np.float32)
    image = cv2.resize(noise, (width, height), interpolation=cv2.INTER_CUBIC)
    image = cv2.GaussianBlur(image, (0, 0), 1.5)
    image = (image - image.min()) / (image.max() - image.min())
    return (255 * image).astype(np.uint8)


def _shifted_frames(count=4, step=3):
    """Crops of one texture moving by ``step`` px per frame: a camera translating past a fronto-parallel wall."""
    big = _texture()
    return [big[10:250, 10 + step * i:330 + step * i].copy() for i in range(count)]


def test_shifted_texture_tracks_almost_perfectly():
    stats = orb_stats(_shifted_frames(), K=K)
    assert stats["frames"] == 4
    assert stats["median_keypoints"] > 300
    assert stats["fast_corners_median"] > 100
    assert stats["track_ratio"] > 0.9
    assert stats["track_inliers_median"] > 0.9 * stats["matches_median"] > 300


def test_unrelated_frames_do_not_track():
    frames = [_texture(seed=s)[:240, :320] for s in range(3)]
    stats = orb_stats(frames, K=K)
    # A handful of chance matches still fits an essential matrix (about 40 % inliers here): the inlier count,
    # not the fraction, is what shows there is no track.
    assert stats["track_ratio"] < 0.6
    assert stats["track_inliers_median"] < 30


def test_flat_image_has_no_keypoints_and_no_track():
    flat = np.full((240, 320), 128, dtype=np.uint8)
    stats = orb_stats([flat, flat, flat])
    assert stats["median_keypoints"] == 0 and stats["fast_corners_median"] == 0
    assert stats["track_ratio"] == 0.0
    assert stats["intensity_mean"] == 128.0 and stats["intensity_std"] == 0.0


def test_image_stats_counts_saturated_pixels():
    image = np.zeros((10, 10), dtype=np.uint8)
    image[:2] = 255  # 20 % saturated
    image[2:4] = 250  # counts as near-saturated too
    stats = image_stats([image, np.full((10, 10), 100, dtype=np.uint8)])
    assert stats["saturated_fraction"] == pytest.approx(40 / 200)
    assert stats["dark_fraction"] == pytest.approx(60 / 200)  # the 6 zero rows
    assert stats["frame_mean_std"] == pytest.approx(abs(image.mean() - 100) / 2)


def _scan_at_ranges(ranges, seed=0) -> np.ndarray:
    """Points at the given ranges in random directions, reflectance 0.5."""
    rng = np.random.default_rng(seed)
    directions = rng.normal(size=(len(ranges), 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    xyz = directions * np.asarray(ranges, dtype=np.float64)[:, None]
    return np.column_stack([xyz, np.full(len(ranges), 0.5)]).astype(np.float32)


def test_lidar_far_fraction_is_exact_and_near_returns_are_dropped():
    scans = [_scan_at_ranges([10.0, 50.0]), _scan_at_ranges([10.0, 20.0, 39.0, 0.0, 0.3, 41.0, 70.0])]
    stats = lidar_stats(scans)
    # Valid returns (> 0.5 m): 2 in the first scan, 5 in the second; far (> 40 m): 50, 41, 70.
    assert stats["scans"] == 2
    assert stats["median_points"] == 3.5
    assert stats["far_returns_fraction"] == pytest.approx(3 / 7)
    assert stats["reflectance_mean"] == pytest.approx(0.5)


def _write_tiny_sequence(root, name, frames, scans=None):
    calib = Calib(P={"P0": np.hstack([K, np.zeros((3, 1))])}, Tr=np.eye(4))
    write_sequence_meta(root, name, calib, np.arange(len(frames)) * 0.1, None)
    for i, image in enumerate(frames):
        image_path, velo_path = frame_paths(root, name, i)
        assert cv2.imwrite(str(image_path), image)
        if scans is not None:
            write_velodyne(velo_path, scans[i])
    return load_sequence(root / "sequences" / name)


def test_compare_sequences_gives_ratios_and_raw_stats(tmp_path):
    frames = _shifted_frames(count=3)
    scans = [_scan_at_ranges([5.0, 50.0, 60.0, 10.0], seed=i) for i in range(3)]
    real = _write_tiny_sequence(tmp_path, "00", frames, scans)
    sim = _write_tiny_sequence(tmp_path, "01", frames, [s[:2] for s in scans])  # half the points, 1 far of 2

    result = compare_sequences(sim, real)
    assert set(result) == {"orb_keypoints_ratio", "orb_track_ratio", "lidar_points_ratio", "far_returns_ratio",
                           "sim", "real"}
    assert result["orb_keypoints_ratio"] == pytest.approx(1.0)
    assert result["orb_track_ratio"] == pytest.approx(1.0)
    assert result["lidar_points_ratio"] == pytest.approx(0.5)
    assert result["far_returns_ratio"] == pytest.approx((1 / 2) / (2 / 4))
    assert result["real"]["orb"]["frames"] == 3 and result["sim"]["lidar"]["median_points"] == 2

    first_two = compare_sequences(sim, real, frames=2)
    assert first_two["real"]["orb"]["frames"] == 2


def test_compare_without_scans_gives_nan_lidar_ratios(tmp_path):
    frames = _shifted_frames(count=2)
    real = _write_tiny_sequence(tmp_path, "00", frames)
    sim = _write_tiny_sequence(tmp_path, "01", frames, [_scan_at_ranges([5.0, 50.0])] * 2)
    result = compare_sequences(sim, real)
    assert result["real"]["lidar"] is None
    assert math.isnan(result["lidar_points_ratio"]) and math.isnan(result["far_returns_ratio"])
    assert result["orb_keypoints_ratio"] == pytest.approx(1.0)


def test_real_excerpt_is_in_the_expected_range(kitti_root):
    """Pins the real figures the simulator is tuned against (measured on frames 0-10 of sequence 04)."""
    seq = load_sequence(kitti_root / "sequences" / "04")
    stats = orb_stats((seq.image(i) for i in range(11)), K=seq.calib.K)
    assert stats["median_keypoints"] > 2800  # the 3000 cap is nearly reached
    assert 0.7 < stats["track_ratio"] < 0.95
    lidar = lidar_stats(seq.scan(i) for i in range(0, 11, 5))
    assert 115_000 < lidar["median_points"] < 130_000
    assert 0.03 < lidar["far_returns_fraction"] < 0.12
