"""Query point clouds: refinement as the paper specifies, chunking by travelled distance, the stream, the bench."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("scipy")

from voloc.qpc import (QPCConfig, QPCStream, build_qpc, chunk, densify_midpoints, refine,
                       remove_statistical_outliers, voxel_deduplicate)
from voloc.vo import FrameStatus, MapPoints, VOResult


def _plane_cloud(rng, n=2000):
    xy = rng.uniform(-10, 10, (n, 2))
    return np.column_stack([xy, rng.normal(0, 0.02, n)])


def test_statistical_outlier_removal_drops_planted_outliers():
    rng = np.random.default_rng(0)
    inliers = _plane_cloud(rng)
    outliers = rng.uniform(-10, 10, (20, 3))
    outliers[:, 2] = rng.choice([-1, 1], 20) * rng.uniform(3, 8, 20)  # well off the plane
    keep = remove_statistical_outliers(np.vstack([inliers, outliers]), k=20, mu=2.0)
    assert not keep[len(inliers):].any()
    assert keep[: len(inliers)].mean() > 0.97


def test_statistical_outlier_rule_is_mean_plus_mu_std_of_mean_knn_distance():
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(1)
    pts = rng.normal(size=(300, 3)) ** 3
    d, _ = cKDTree(pts).query(pts, k=21)
    t = d[:, 1:].mean(axis=1)
    np.testing.assert_array_equal(remove_statistical_outliers(pts, 20, 2.0), t < t.mean() + 2 * t.std())


def test_densification_adds_the_midpoints_to_the_k_nearest_neighbours():
    rng = np.random.default_rng(2)
    pts = rng.uniform(0, 5, (60, 3))
    dense = densify_midpoints(pts, k=5)
    assert len(dense) == 60 * 6
    np.testing.assert_array_equal(dense[:60], pts)
    # Brute force: the midpoints of point 7 are those to its 5 nearest others.
    d = np.linalg.norm(pts - pts[7], axis=1)
    nearest = np.argsort(d)[1:6]
    expected = 0.5 * (pts[7] + pts[nearest])
    got = dense[60 + 7 * 5: 60 + 8 * 5]
    np.testing.assert_allclose(np.sort(got, axis=0), np.sort(expected, axis=0))


def test_voxel_deduplication_keeps_one_centroid_per_voxel():
    pts = np.array([[0.01, 0.01, 0.01], [0.05, 0.05, 0.05], [0.25, 0.0, 0.0], [0.26, 0.02, 0.0]])
    out = voxel_deduplicate(pts, 0.1)
    assert len(out) == 2
    np.testing.assert_allclose(sorted(out[:, 0]), [0.03, 0.255])


def test_refine_removes_outliers_densifies_and_deduplicates():
    rng = np.random.default_rng(3)
    inliers = _plane_cloud(rng, 3000)
    outliers = np.column_stack([rng.uniform(-10, 10, (30, 2)), rng.uniform(4, 7, 30)])
    out, stats = refine(np.vstack([inliers, outliers]), QPCConfig())
    assert stats["after_outliers"] <= 3000
    assert stats["after_densify"] == stats["after_outliers"] * 21
    assert stats["output"] == len(out) > 3 * 3000  # much denser, still one point per 0.1 m voxel
    assert np.all(out[:, 2] < 1.0)  # no planted outlier, nor a midpoint towards one, survives
    q = np.floor(out / 0.1).astype(int)
    assert len(np.unique(q, axis=0)) >= 0.95 * len(out)


def _straight_run(length_m=100.0, step_m=1.0):
    """A camera driving along +z of a KITTI-like world (y down), points on the road and two walls."""
    n = int(length_m / step_m) + 1
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 2, 3] = np.arange(n) * step_m
    rng = np.random.default_rng(4)
    keyframes = np.arange(0, n, 2)
    xyz, ref = [], []
    for j, f in enumerate(keyframes):
        z0 = poses[f, 2, 3]
        road = np.column_stack([rng.uniform(-5, 5, 40), np.full(40, 1.65), z0 + rng.uniform(5, 25, 40)])
        wall = np.column_stack([rng.choice([-8, 8], 40), rng.uniform(-6, 1.6, 40), z0 + rng.uniform(5, 25, 40)])
        xyz += [road, wall]
        ref += [np.full(80, j)]
    xyz = np.vstack(xyz)
    pts = MapPoints(xyz, np.full(len(xyz), 3), np.full(len(xyz), 0.5), np.concatenate(ref))
    return VOResult(poses, [FrameStatus.OK] * n, pts, keyframes, up_world=np.array([0.0, -1.0, 0.0]))


def test_chunking_by_travelled_distance_into_gravity_aligned_boxes():
    result = _straight_run(100.0)
    qpcs = chunk(result, QPCConfig())
    assert len(qpcs) == 4  # windows starting at 0, 20, 40, 60 m
    q = qpcs[1]
    assert q.frames == (20, 60) and q.centre_frame == 40
    # The box centre is 4 m above the centre camera (up is -y in the world frame).
    np.testing.assert_allclose(q.centre_world, [0, -4.0, 40.0])
    # z is up: the road (1.65 m below the camera) sits at z = -5.65 in the box frame.
    assert np.all(np.abs(q.points) <= [20, 20, 7.5])
    assert np.percentile(q.points[:, 2], 5) == pytest.approx(-5.65, abs=0.1)
    assert q.raw_points > 0 and len(q.points) > q.raw_points


class _FakeVO:
    """Replays a finished run frame by frame, as the tracker would grow it."""

    def __init__(self, full: VOResult):
        self.full, self.n = full, 0

    def track(self, frame):
        self.n += 1

    @property
    def travelled_m(self):
        return float(self.full.positions[self.n - 1, 2])

    def result(self):
        n = self.n
        keep = self.full.keyframes[self.full.keyframes < n]
        pts = self.full.points
        sel = pts.reference_keyframe < len(keep)
        return VOResult(self.full.world_from_cam[:n], self.full.status[:n],
                        MapPoints(pts.xyz[sel], pts.observations[sel], pts.reprojection_error[sel],
                                  pts.reference_keyframe[sel]), keep, up_world=self.full.up_world)


def test_stream_yields_a_qpc_whenever_a_window_completes():
    full = _straight_run(85.0)
    stream = QPCStream(_FakeVO(full))
    got = [(i, q) for i in range(len(full)) if (q := stream.add(None)) is not None]
    assert [i for i, _ in got] == [40, 60, 80]
    assert got[0][1].frames == (0, 40)
    reference = build_qpc(full, 0.0)
    assert len(got[0][1].points) == len(reference.points)


def test_bench_qpc_command(tmp_path):
    from voloc.cli import main

    out = tmp_path / "bench.json"
    assert main(["bench", "qpc", "--json", str(out), "--points", "3000", "--repeat", "1"]) == 0
    report = json.loads(out.read_text())
    s = report["synthetic"]
    assert s["points_before"] == 3000 and s["points_after"] > s["points_before"]
    assert s["refine_ms"] > 0
    assert (tmp_path / "bench.png").stat().st_size > 1000
