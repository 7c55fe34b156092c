"""``voloc.mapbuild.build_map``, the code of ``voloc build-map`` and ``voloc demo``: sub-maps in any order ->
compressed, snapped, described -> one map file in segment order. Stand-in models keep it independent of ONNX."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from voloc.errors import DatasetError
from voloc.mapbuild import build_map
from voloc.mapfile import MapFile, Segment


class FakeEncoder:
    """Keeps every 10th point and gives it 3 features in (-1, 1), like the GPC encoder's output."""

    path, sha256 = Path("gpc_encoder.int8.onnx"), "a" * 64

    def encode(self, points):
        xyz = np.asarray(points[::10], np.float32)
        return xyz, np.tanh(xyz[:, :3] / 10.0).astype(np.float32)


class FakeAggregator:
    """A unit vector from the mean of the points it is given (records what it saw)."""

    path, sha256 = Path("aggregator.onnx"), "b" * 64

    def __init__(self):
        self.seen = []

    def describe(self, xyz, features):
        self.seen.append((xyz.copy(), features.copy()))
        v = np.zeros(256, np.float32)
        v[:3] = xyz.mean(axis=0)
        v[3:6] = features.mean(axis=0)
        v[255] = 1.0
        return v / np.linalg.norm(v)


def _items(rng, ids):
    for k in ids:
        center = (20.0 * k, 0.0, 3.9)
        points = rng.uniform([-19, -19, -7], [19, 19, 7], (500, 3)).astype(np.float32)
        yield Segment(id=k, sequence="t", frame=10 * k, center=center), points


def test_build_map_writes_segments_in_id_order_with_descriptors(tmp_path):
    rng = np.random.default_rng(3)
    agg = FakeAggregator()
    counts = []
    built = build_map(_items(rng, [2, 0, 1]), tmp_path / "m.vlmap", FakeEncoder(), agg, map_id="t",
                      meta={"source": "synthetic"}, on_submap=counts.append)
    assert counts == [1, 2, 3]
    assert built.raw_points == 1500 and built.raw_bytes == 18_000
    assert built.report.segments == 3 and built.report.bytes == (tmp_path / "m.vlmap").stat().st_size
    # the aggregator saw the points as the file keeps them: xyz on the 1/32 m grid, features on 16 levels
    for xyz, features in agg.seen:
        np.testing.assert_allclose(xyz * 32, np.round(xyz * 32), atol=1e-4)
        np.testing.assert_allclose((features + 1) * 7.5, np.round((features + 1) * 7.5), atol=1e-4)
    with MapFile.open(tmp_path / "m.vlmap") as m:
        assert [s.id for s in m.segments] == [0, 1, 2]
        assert m.descriptors.shape == (3, 256)
        assert m.header["models"]["aggregator"] == {"file": "aggregator.onnx", "sha256": "b" * 64}
        assert m.header["meta"]["source"] == "synthetic" and m.header["meta"]["raw_points"]["2"] == 500
        assert len(m.segment_points(0)) == 50


@pytest.mark.parametrize("xyz_step, levels", [(0.04, 6), (0.0, 16), (1 / 32, 8), (1 / 32, 256)])
def test_descriptors_are_made_from_the_points_the_file_stores_at_any_step(tmp_path, xyz_step, levels):
    """A step that does not divide the half box (7.5 m / 0.04) or box / 65535 (0), feature levels that do not
    divide 255 (6, 8) or fill the 8 bits (256): the aggregator saw exactly what the file reads back, and a query
    snapped with the map's own grid (map_grid) lands on it too."""
    from voloc.aggregate import map_grid, snap_to_map_grid

    agg = FakeAggregator()
    build_map(_items(np.random.default_rng(4), [0, 1]), tmp_path / "m.vlmap", FakeEncoder(), agg, map_id="t",
              xyz_step=xyz_step, feature_levels=levels)
    with MapFile.open(tmp_path / "m.vlmap") as m:
        for i, (xyz, features) in enumerate(agg.seen):
            stored = m.segment_points(i)
            order = np.lexsort(stored[:, :3].T)
            seen = np.hstack([xyz, features])[np.lexsort(xyz.T)]
            np.testing.assert_allclose(seen[:, :3], stored[order, :3], atol=2e-6)
            np.testing.assert_allclose(seen[:, 3:], stored[order, 3:], atol=1e-6)   # each level's index: exact
        again = np.hstack(snap_to_map_grid(agg.seen[0][0], agg.seen[0][1], **map_grid(m.header)))
        np.testing.assert_allclose(again, np.hstack(agg.seen[0]), atol=1e-6)


def test_build_map_without_aggregator_or_sub_maps(tmp_path):
    built = build_map(_items(np.random.default_rng(4), [0]), tmp_path / "m.vlmap", FakeEncoder(), None, map_id="t")
    with MapFile.open(built.report.path) as m:
        assert m.descriptors.shape[1] == 0 and "aggregator" not in m.header["models"]
    with pytest.raises(DatasetError, match="no sub-maps"):
        build_map(iter(()), tmp_path / "empty.vlmap", FakeEncoder(), None, map_id="t", meta={"source": "S"})
    assert not (tmp_path / "empty.vlmap").exists()
