"""Camera views of a sub-map (voloc.camview): cameras along the drive, visible surfaces only, reproducible."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from test_buildmap import FakeAggregator, FakeEncoder
from voloc.camview import ViewConfig, camera_view, drive_neighbours, route_cameras, view_cloud
from voloc.mapbuild import build_map
from voloc.mapfile import MapFile, Segment

ROAD = -5.65   # the road in a box frame: the centre is 4 m above a camera 1.65 m above the road


def street(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A street along x in a box frame, as a LiDAR sub-map at 0.1 m: the road, facades at y = +-8 m up to 8 m
    above the road, and a hidden block (y = 12..14 m, behind the left facade). Returns (points, hidden mask)."""
    rng = np.random.default_rng(seed)
    x = np.arange(-20.0, 20.0, 0.1)
    road = np.column_stack([rng.uniform(-20, 20, 60000), rng.uniform(-8, 8, 60000), np.full(60000, ROAD)])
    xx, zz = np.meshgrid(x, np.arange(ROAD, ROAD + 8.0, 0.1))
    facades = [np.column_stack([xx.ravel(), np.full(xx.size, side), zz.ravel()]) for side in (-8.0, 8.0)]
    hx, hy, hz = np.meshgrid(np.arange(-5.0, 5.0, 0.2), np.arange(12.0, 14.0, 0.2), np.arange(ROAD, ROAD + 4, 0.2))
    hidden = np.column_stack([hx.ravel(), hy.ravel(), hz.ravel()])
    points = np.vstack([road, *facades, hidden]).astype(np.float32)
    return points, np.arange(len(points)) >= len(points) - len(hidden)


def test_route_cameras_follow_the_drive_within_the_window():
    config = ViewConfig(half_window_m=20.0, every_m=3.0)
    before, centre, after = np.array([-20.0, 0, 5.65]), np.array([0.0, 0, 5.65]), np.array([14.1, 14.1, 5.65])
    pos, fwd = route_cameras(centre, before, after, config)
    assert len(pos) == 14   # 40 m of the route, one camera every 3 m
    np.testing.assert_allclose(np.linalg.norm(fwd, axis=1), 1.0)
    np.testing.assert_allclose(pos[:, 2], 5.65 - 4.0)   # 4 m under the box centre, level
    # before the key the cameras look along +x, after it along the diagonal the drive took
    np.testing.assert_allclose(fwd[pos[:, 0] < -0.5], [[1.0, 0.0, 0.0]] * int((pos[:, 0] < -0.5).sum()), atol=1e-9)
    assert np.allclose(fwd[-1], [np.sqrt(0.5), np.sqrt(0.5), 0.0])
    assert np.abs(np.linalg.norm(pos[:, :2] - centre[:2], axis=1)).max() <= 20.0 + 1e-9
    # the start of a drive: cameras on the way out only; a lone key: none
    pos, _ = route_cameras(centre, None, after, config)
    assert len(pos) == 7 and np.all(pos[:, 0] >= -1e-9)
    assert route_cameras(centre, None, None, config)[0].shape == (0, 3)


def test_drive_neighbours_chain_each_sequence_in_frame_order():
    centres = np.array([[0, 0, 0], [40, 0, 0], [20, 0, 0], [200, 0, 0], [20, 5, 0]], float)
    around = drive_neighbours(["a", "a", "a", "a", "b"], [0, 20, 10, 30, 0], centres)
    assert around[0] == (-1, 2) and around[2] == (0, 1)
    assert around[1] == (2, -1)          # its next key is 160 m away: not the same stretch of road
    assert around[3] == (-1, -1)
    assert around[4] == (-1, -1)         # another sequence is never a neighbour


def test_a_view_keeps_visible_surfaces_only():
    points, hidden = street()
    centre = np.zeros(3)
    pos, fwd = route_cameras(centre, np.array([-20.0, 0, 0]), np.array([20.0, 0, 0]))
    cloud = camera_view(points.astype(np.float64), pos, fwd, ViewConfig(depth_noise=0.0), np.random.default_rng(0))
    assert 500 < len(cloud) < 20000
    # every point lies on the road, a facade or the block behind the left facade; of the block, the cameras see
    # at most half of what they would see with the facades gone (points at a grazing angle leave gaps that the
    # default footprint does not close), and nothing once the footprint is a whole voxel
    on_road = np.abs(cloud[:, 2] - ROAD) < 1e-4
    on_facade = np.abs(np.abs(cloud[:, 1]) - 8.0) < 1e-4
    behind = cloud[:, 1] > 11.9
    assert np.all(on_road | on_facade | behind) and on_facade.sum() > 500 and on_road.sum() > 200
    alone = camera_view(points[hidden].astype(np.float64), pos, fwd, ViewConfig(depth_noise=0.0),
                        np.random.default_rng(0))
    assert len(alone) > 30 and behind.sum() <= len(alone) // 2
    whole = camera_view(points.astype(np.float64), pos, fwd, ViewConfig(depth_noise=0.0, footprint=1.0),
                        np.random.default_rng(0))
    assert not np.any(whole[:, 1] > 9.0)
    # the cameras look ahead: what they see lies ahead of the first camera, up to the 40 m range
    assert cloud[:, 0].min() > pos[0, 0] + 0.5 and cloud[:, 0].max() < pos[-1, 0] + 40.0
    # with depth noise (one camera: the same rays) the points move along their rays, more the farther they are
    one = [camera_view(points.astype(np.float64), pos[:1], fwd[:1], ViewConfig(depth_noise=noise),
                       np.random.default_rng(1)) for noise in (0.0, 0.004)]
    assert len(one[0]) == len(one[1])
    ray, moved = one[0] - pos[0], one[1] - one[0]
    depth = np.linalg.norm(ray, axis=1)
    np.testing.assert_allclose(np.cross(ray, moved), 0.0, atol=1e-6)
    far = depth > 20
    assert np.median(np.linalg.norm(moved[far], axis=1)) > 3 * np.median(np.linalg.norm(moved[depth < 10], axis=1))


def test_view_cloud_is_reproducible_and_box_local():
    points, _ = street()
    centre = np.array([100.0, 50.0, 5.65])
    a = view_cloud(points, centre, centre - [20, 0, 0], centre + [20, 0, 0], key=3)
    b = view_cloud(points, centre, centre - [20, 0, 0], centre + [20, 0, 0], key=3)
    c = view_cloud(points, centre, centre - [20, 0, 0], centre + [20, 0, 0], key=4)
    assert a.dtype == np.float32 and np.array_equal(a, b) and not np.array_equal(a, c)
    assert np.all(np.abs(a) <= [20, 20, 7.5])
    assert len(view_cloud(points, centre, None, None)) == 0   # no route to look along


@pytest.mark.parametrize("field, value", [("every_m", 0.0), ("levels", (8, 4)), ("keep_off_ground", 1.5),
                                          ("max_range_m", 0.5), ("depth_noise", float("nan")), ("depth_noise", -0.1),
                                          ("camera_below_centre_m", float("nan")), ("voxel_m", -0.1),
                                          ("voxel_m", 0.0), ("footprint", float("nan")), ("half_window_m", np.inf),
                                          ("every_m", float("nan")), ("max_range_m", float("nan")),
                                          ("ground_band_m", float("nan")), ("keep_off_ground", float("nan")),
                                          ("grid_px", 2.5), ("grid_px", float("inf")), ("seed", -1),
                                          ("levels", (4, float("nan"))), ("levels", (4, 8.5)), ("levels", ()),
                                          ("depth_noise", "0.004")])
def test_bad_view_config_names_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        ViewConfig(**{field: value})


def test_drive_neighbours_refuse_a_link_length_that_is_no_distance():
    """A NaN max_link_m linked nothing (every view empty), silently."""
    for bad in (float("nan"), -1.0, None):
        with pytest.raises(ValueError, match="max_link_m"):
            drive_neighbours(["a", "a"], [0, 1], [[0.0, 0.0, 0.0], [20.0, 0.0, 0.0]], max_link_m=bad)


def test_build_map_describes_camera_views(tmp_path, caplog):
    points, _ = street()
    segments = [Segment(id=k, sequence="s", frame=10 * k, center=(20.0 * k, 0.0, 5.65)) for k in range(3)]
    lone = Segment(id=3, sequence="t", frame=0, center=(500.0, 0.0, 5.65))
    items = [(s, points) for s in segments + [lone]]
    plain, viewed = FakeAggregator(), FakeAggregator()
    build_map(iter(items), tmp_path / "a.vlmap", FakeEncoder(), plain, map_id="a")
    counts = []
    with caplog.at_level(logging.WARNING, logger="voloc.mapbuild"):
        build_map(iter(items), tmp_path / "b.vlmap", FakeEncoder(), viewed, map_id="b", views=ViewConfig(),
                  on_view=counts.append)
    assert counts == [1, 2, 3, 4]
    assert "sub-map 3" in caplog.text and "no neighbour" in caplog.text
    with MapFile.open(tmp_path / "a.vlmap") as a, MapFile.open(tmp_path / "b.vlmap") as b:
        assert a.header["meta"]["descriptors_of"] == "sub-maps"
        assert b.header["meta"]["descriptors_of"] == "camera views"
        assert b.header["meta"]["view_config"]["every_m"] == 3.0
        for i in range(4):   # the stored sub-maps are the same; only the descriptors differ
            np.testing.assert_array_equal(a.segment_points(i), b.segment_points(i))
        same = np.isclose((a.descriptors * b.descriptors).sum(axis=1), 1.0, atol=1e-6)
        assert same.tolist() == [False, False, False, True]   # the lone sub-map keeps its points' descriptor
    # the views the aggregator saw are far smaller than the sub-maps (a camera sees part of the box)
    assert all(len(x) < len(points) // 10 for x, _ in viewed.seen[:3])
    # and their features are on the map's 16 levels, as the sub-maps' and a query's are
    levels = np.linspace(-1.0, 1.0, 16)
    for _, f in viewed.seen[:3]:
        assert np.abs(f.ravel()[:, None] - levels).min(axis=1).max() < 1e-6


def test_build_map_cli_views(tmp_path):
    from voloc.cli import main

    points, _ = street()
    folder = tmp_path / "submaps"
    folder.mkdir()
    for k in range(3):
        np.savez(folder / f"{k:05d}.npz", points=points[::4], center=np.array([20.0 * k, 0.0, 5.65]),
                 frame=np.array(10 * k), sequence=np.array("s"))
    for extra, kind in (([], "sub-maps"), (["--views"], "camera views")):
        out = tmp_path / f"{kind[0]}.vlmap"
        assert main(["build-map", "--submaps", str(folder), "--out", str(out), "--no-progress", *extra]) == 0
        with MapFile.open(out) as m:
            assert m.header["meta"]["descriptors_of"] == kind
            np.testing.assert_allclose(np.linalg.norm(m.descriptors, axis=1), 1.0, atol=1e-5)
            assert len(m.segments) == 3
