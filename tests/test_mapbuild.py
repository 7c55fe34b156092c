"""Sub-map cutting: key positions every 20 m, boxes around them, points voxelised and relative to the box centre,
box bounds respected, streaming over the scans; on a synthetic street and on the real KITTI 04 excerpt."""

from __future__ import annotations

import numpy as np
import pytest

from voloc.kitti import Calib, load_sequence, write_sequence_meta, write_velodyne
from voloc.mapbuild import SubmapConfig, box_centers, key_frames, submaps, submaps_from_scans

HALF = np.array([20.0, 20.0, 7.5])
SENSOR_HEIGHT = 1.73
FACADE_Y = 7.03  # off the 0.1 m voxel faces, so that every voxel barycentre is unambiguous


def yaw_pose(x, y, yaw, z=0.0):
    c, s = np.cos(yaw), np.sin(yaw)
    pose = np.eye(4)
    pose[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    pose[:3, 3] = [x, y, z]
    return pose


def street(rng, n=100_000, length=90.0):
    """Points of a straight street in the map frame: road at z = -1.73 (under the first scanner), two facades."""
    road = np.c_[rng.uniform(-10, length, n), rng.uniform(-7, 7, n), np.full(n, -SENSOR_HEIGHT)]
    m = n // 3
    left = np.c_[rng.uniform(-10, length, m), np.full(m, FACADE_Y), rng.uniform(-SENSOR_HEIGHT, 4.0, m)]
    right = np.c_[rng.uniform(-10, length, m), np.full(m, -FACADE_Y), rng.uniform(-SENSOR_HEIGHT, 4.0, m)]
    return np.concatenate([road, left, right])


def drive(n_frames=71, step=1.0):
    """map_from_velo of a car driving along +x at ``step`` m per frame with a little yaw wobble."""
    return np.stack([yaw_pose(i * step, 0.2 * np.sin(i / 7), 0.05 * np.sin(i / 5)) for i in range(n_frames)])


def make_scans(world, map_from_velo, rng, per_scan=5_000):
    """Each scan: a random sample of the world points within 50 m, in its velodyne frame."""
    def scan(i):
        pose = map_from_velo[i]
        near = world[np.linalg.norm(world - pose[:3, 3], axis=1) < 49.0]
        pick = near[rng.integers(0, len(near), per_scan)]
        velo = (pick - pose[:3, 3]) @ pose[:3, :3]  # inv(pose) applied to points
        return np.c_[velo, np.zeros(len(velo))].astype(np.float32)
    return scan


def test_key_frames_every_20_m_of_travel():
    positions = np.c_[np.arange(71.0), np.zeros(71), np.zeros(71)]
    assert key_frames(positions, 20.0).tolist() == [0, 20, 40, 60]
    # uneven speed: 0.5 m per frame for 40 frames then 2 m per frame
    steps = np.r_[np.full(40, 0.5), np.full(30, 2.0)]
    positions = np.c_[np.r_[0, np.cumsum(steps)], np.zeros(71), np.zeros(71)]
    assert key_frames(positions, 20.0).tolist() == [0, 40, 50, 60, 70]  # 80 m in all
    assert key_frames(np.zeros((5, 3)), 20.0).tolist() == [0]  # standing still: one key


def test_vertical_placement_is_documented_value():
    config = SubmapConfig()
    # road 1.85 m above the floor of the 15 m box, i.e. the box centre 5.65 m above the road (camera + 4 m)
    assert config.z_offset == pytest.approx(-1.73 + 7.5 - 1.85)
    centers = box_centers(drive(3), np.array([0, 2]), config)
    assert centers[1, :2] == pytest.approx(drive(3)[2, :2, 3])
    assert centers[:, 2] == pytest.approx(drive(3)[[0, 2], 2, 3] + config.z_offset)


def test_synthetic_street_submaps():
    rng = np.random.default_rng(0)
    world = street(rng)
    poses = drive()
    calls = []
    out = list(submaps_from_scans(make_scans(world, poses, rng), poses, "syn",
                                  progress=lambda done, total: calls.append((done, total))))
    assert calls[-1] == (71, 71) and len(calls) == 71
    segments = [s for s, _ in out]
    assert [s.id for s in segments] == [0, 1, 2, 3]  # a drive without loops completes boxes in key order
    keys = key_frames(poses[:, :3, 3], 20.0)
    assert [s.frame for s in segments] == keys.tolist()
    config = SubmapConfig()
    for segment, points in out:
        center = np.array(segment.center)
        assert center == pytest.approx(poses[segment.frame, :3, 3] + [0, 0, config.z_offset])
        assert points.dtype == np.float32 and points.shape[1] == 3
        assert np.all(np.abs(points) <= HALF)  # box bounds, relative to the centre
        # one point per 0.1 m voxel of the box
        voxels = np.floor((points + HALF) / 0.1).astype(np.int64)
        assert len(np.unique(voxels, axis=0)) == len(points)
        # relative to the box centre: back in the map frame the points lie on the street's surfaces
        world_pts = points + center
        on_road = np.abs(world_pts[:, 2] + SENSOR_HEIGHT) < 0.06
        on_facade = np.abs(np.abs(world_pts[:, 1]) - FACADE_Y) < 0.06
        assert np.mean(on_road | on_facade) > 0.99
        # the road sits 1.85 m above the floor of the box
        assert np.median(points[on_road, 2]) == pytest.approx(-7.5 + 1.85, abs=0.05)
        # the box is full across its 40 m (the synthetic scans reach 49 m): road points near both x faces
        assert points[on_road, 0].min() < -19.0 and points[on_road, 0].max() > 19.0 or segment.id in (0, 3)


def test_range_limits_and_bad_points_are_dropped():
    poses = np.stack([np.eye(4)])
    scan = np.array([[1.0, 0, 0, 0],        # nearer than min_range (the car)
                     [60.0, 0, 0, 0],       # outside the box (ranges: test_max_range_keeps_what_the_sensor_reaches)
                     [np.nan, 0, 0, 0],     # not finite
                     [10.0, 2.0, 0.5, 0]], dtype=np.float32)
    ((segment, points),) = list(submaps_from_scans(lambda i: scan, poses, "r"))
    assert len(points) == 1
    assert points[0] + np.array(segment.center) == pytest.approx([10.0, 2.0, 0.5], abs=0.1)


def test_max_range_keeps_what_the_sensor_reaches():
    """The default keeps every point within 80 m of its scanner that falls in a box; a shorter range drops the
    farther ones point by point (here: points of box 0 seen from the second key position, 65 m away, whose
    range sphere still meets box 0 at 50 m)."""
    poses = np.stack([yaw_pose(0, 0, 0), yaw_pose(65, 0, 0)])
    scans = {0: np.array([[15.0, 1.0, 0.5, 0]], np.float32),     # 15 m from its scanner
             1: np.array([[-55.0, 3.0, 0.5, 0],                  # (10, 3) in the map, 55 m from its scanner
                          [-47.0, 3.0, 0.5, 0]], np.float32)}    # (18, 3), 47 m
    assert SubmapConfig().max_range == 80.0

    def box0(config=None):
        out = {s.id: s.center[0] + p[:, 0] for s, p in submaps_from_scans(scans.__getitem__, poses, "r", config)}
        return sorted(np.round(out[0], 1).tolist())

    assert box0() == [10.0, 15.0, 18.0]
    assert box0(SubmapConfig(max_range=50.0)) == [15.0, 18.0]
    assert box0(SubmapConfig(max_range=40.0)) == [15.0]        # scan 1 no longer reaches box 0 at all
    for bad in (float("nan"), float("inf"), 2.0):
        with pytest.raises(ValueError, match="max_range"):
            SubmapConfig(max_range=bad)


def test_empty_boxes_are_skipped_with_a_warning(caplog):
    poses = np.stack([yaw_pose(0, 0, 0), yaw_pose(100, 0, 0), yaw_pose(200, 0, 0)])
    scan = lambda i: np.zeros((0, 4), np.float32)  # noqa: E731
    with caplog.at_level("WARNING", logger="voloc.mapbuild"):
        assert list(submaps_from_scans(scan, poses, "empty")) == []
    assert "sub-map 0" in caplog.text and "sequence empty" in caplog.text


def test_revisits_keep_a_box_open_until_the_return_pass():
    rng = np.random.default_rng(1)
    world = street(rng, n=60_000, length=70.0)
    out_and_back = np.r_[np.arange(0.0, 60.0, 3.0), np.arange(60.0, -1.0, -3.0)]  # 120 m: keys 0..6
    poses = np.stack([yaw_pose(x, 0, 0) for x in out_and_back])
    scans = make_scans(world, poses, rng, per_scan=2_000)
    short = {"max_range": 15.0}  # so that box 0 is out of reach from the far end of the drive
    with_revisits = list(submaps_from_scans(scans, poses, "loop", SubmapConfig(revisits=True, **short)))
    first_pass = list(submaps_from_scans(scans, poses, "loop", SubmapConfig(revisits=False, **short)))
    order = [s.id for s, _ in with_revisits]
    assert sorted(order) == list(range(7))  # the way back gets its own keys (the places seen twice)
    assert order.index(0) > order.index(3)  # box 0 waits for the return pass
    assert [s.id for s, _ in first_pass][:2] == [0, 1]  # without revisits box 0 is done on the way out
    n_with = {s.id: len(p) for s, p in with_revisits}
    n_first = {s.id: len(p) for s, p in first_pass}
    assert n_with[0] > n_first[0]


def _loop_drive():
    """A drive out and back along the street (box 0 waits for the return pass) with scans fixed per frame."""
    rng = np.random.default_rng(3)
    world = street(rng, n=60_000, length=70.0)
    out_and_back = np.r_[np.arange(0.0, 60.0, 3.0), np.arange(60.0, -1.0, -3.0)]
    poses = np.stack([yaw_pose(x, 0.1 * np.sin(x), 0.02 * x) for x in out_and_back])
    make = make_scans(world, poses, rng, per_scan=3_000)
    scans = [make(i) for i in range(len(poses))]
    return poses, (lambda i: scans[i]), SubmapConfig(max_range=15.0)


def test_boxes_waiting_for_a_revisit_are_spilled_to_disk_and_give_the_same_points(tmp_path):
    poses, scan, config = _loop_drive()
    in_memory = list(submaps_from_scans(scan, poses, "loop", config, spill_after=None))
    parked = []

    def progress(done, total):
        parked.append(sum(1 for _ in tmp_path.rglob("box*.npz")))

    spilled = list(submaps_from_scans(scan, poses, "loop", config, progress, spill_after=2, spill_dir=tmp_path))
    assert max(parked) >= 1  # box 0 (at least) waited on disk for the way back
    assert parked[-1] == 0 and list(tmp_path.iterdir()) == []  # the folder is gone with the generator
    assert [s for s, _ in spilled] == [s for s, _ in in_memory]
    for (_, a), (_, b) in zip(spilled, in_memory):
        assert a.tobytes() == b.tobytes()  # to the bit: the voxel sums are integers


def test_voxel_sums_do_not_depend_on_the_order_or_the_merging_of_the_points():
    from voloc.mapbuild import _VoxelBox

    rng = np.random.default_rng(4)
    config = SubmapConfig()
    chunks = [rng.normal(0, [8, 8, 2], (n, 3)).astype(np.float32) for n in (5_000, 20_000, 300, 9_000)]
    chunks += [np.round(c, 1) for c in chunks]  # points on the voxel faces, and many to one voxel
    origin = np.array([1000.25, -3000.5, 12.0])

    def cut(order, merge_every):
        box = _VoxelBox(origin + [0.3, -0.2, 1.0], config)
        for j, i in enumerate(order):
            box.add(chunks[i], origin)
            if j % merge_every == 0:
                box._merge()
        return box.points()

    reference = cut(range(len(chunks)), 100)
    assert reference.tobytes() == cut([5, 2, 7, 0, 3, 1, 6, 4], 1).tobytes()
    assert reference.tobytes() == cut([7, 6, 5, 4, 3, 2, 1, 0], 3).tobytes()


def test_spill_settings_are_checked_before_any_scan(tmp_path):
    from voloc.errors import DatasetError, SettingError

    poses, scan, config = _loop_drive()
    for bad in (0, -1, 2.5, True, "3"):
        with pytest.raises(SettingError, match="spill_after"):
            next(submaps_from_scans(scan, poses, "loop", config, spill_after=bad))
    reference = list(submaps_from_scans(scan, poses, "loop", config, spill_after=None))
    numpy_int = list(submaps_from_scans(scan, poses, "loop", config, spill_after=np.int64(2), spill_dir=tmp_path))
    assert [p.tobytes() for _, p in numpy_int] == [p.tobytes() for _, p in reference]
    scans_read = []
    (tmp_path / "a-file").write_text("")
    for where in (tmp_path / "missing" / "deeper", tmp_path / "a-file"):
        with pytest.raises(DatasetError, match="TMPDIR") as err:
            next(submaps_from_scans(lambda i: scans_read.append(i) or scan(i), poses, "loop", config, spill_dir=where))
        assert str(where) in str(err.value)
    assert scans_read == []  # refused up front, not hours into a drive


def test_a_spill_that_cannot_be_written_keeps_the_boxes_in_memory(tmp_path, monkeypatch, caplog):
    from pathlib import Path

    from voloc import mapbuild

    poses, scan, config = _loop_drive()
    reference = list(submaps_from_scans(scan, poses, "loop", config, spill_after=None))
    calls, savez = [], np.savez

    def disk_full_after_two(path, **arrays):   # two boxes on disk, then the disk is full
        calls.append(path)
        if len(calls) <= 2:
            return savez(path, **arrays)
        Path(path).write_bytes(b"partial")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(mapbuild.np, "savez", disk_full_after_two)
    with caplog.at_level("WARNING", logger="voloc.mapbuild"):
        out = list(submaps_from_scans(scan, poses, "loop", config, spill_after=2, spill_dir=tmp_path))
    assert len(calls) == 3 and "No space left" in caplog.text and "stay in memory" in caplog.text
    assert [p.tobytes() for _, p in out] == [p.tobytes() for _, p in reference]
    assert list(tmp_path.iterdir()) == []


def test_spilling_a_box_twice_keeps_its_voxels(tmp_path):
    from voloc.mapbuild import _VoxelBox

    box = _VoxelBox(np.zeros(3), SubmapConfig())
    box.add(np.random.default_rng(5).normal(0, 5, (1000, 3)).astype(np.float32), np.zeros(3))
    before = box.points()
    box.spill(tmp_path / "a.npz")
    box.spill(tmp_path / "b.npz")
    assert box.points().tobytes() == before.tobytes()


def test_a_run_that_fails_midway_removes_its_spill_folder(tmp_path):
    poses, scan, config = _loop_drive()
    seen = []

    def failing(i):
        seen.append(len(list(tmp_path.rglob("box*.npz"))))
        if i == 20:  # on the way back, boxes of the way out wait on disk
            raise OSError("unreadable scan 20")
        return scan(i)

    with pytest.raises(OSError, match="scan 20"):
        list(submaps_from_scans(failing, poses, "loop", config, spill_after=2, spill_dir=tmp_path))
    assert seen[-1] >= 1 and list(tmp_path.iterdir()) == []


def test_through_kitti_layout_files(tmp_path):
    """Sequence files (calib Tr, world_from_cam0 poses, velodyne .bin) -> the same sub-maps as the poses say."""
    rng = np.random.default_rng(2)
    world = street(rng, n=80_000, length=50.0)
    map_from_velo = drive(31)
    tr = np.array([[0, -1, 0, -0.01], [0, 0, -1, -0.07], [1, 0, 0, -0.27], [0, 0, 0, 1]], dtype=np.float64)
    poses = tr @ map_from_velo @ np.linalg.inv(tr)  # world_from_cam0 = Tr . map_from_velo . Tr^-1
    p0 = np.array([[700, 0, 600, 0], [0, 700, 180, 0], [0, 0, 1, 0]], dtype=np.float64)
    seq_dir = write_sequence_meta(tmp_path, "77", Calib(P={"P0": p0}, Tr=tr), None, poses)
    scans = make_scans(world, map_from_velo, rng, per_scan=4000)
    for i in range(31):
        write_velodyne(seq_dir / "velodyne" / f"{i:06d}.bin", scans(i))
    seq = load_sequence(seq_dir)
    out = list(submaps(seq))
    assert [s.id for s, _ in out] == [0, 1]
    assert all(s.sequence == "77" for s, _ in out)
    for segment, points in out:
        world_pts = points + np.array(segment.center)
        assert np.mean((np.abs(world_pts[:, 2] + SENSOR_HEIGHT) < 0.06)
                       | (np.abs(np.abs(world_pts[:, 1]) - FACADE_Y) < 0.06)) > 0.99


def test_real_kitti_04_excerpt(kitti_root):
    seq = load_sequence(kitti_root / "sequences" / "04")
    out = list(submaps(seq))
    # 51 frames, about 69 m of travel: keys at 0, 20, 40 and 60 m
    assert [s.id for s, _ in out] == [0, 1, 2, 3]
    assert [s.frame for s, _ in out] == key_frames(seq.map_from_velo[:, :3, 3], 20.0).tolist()
    for segment, points in out:
        assert segment.sequence == "04"
        assert 100_000 < len(points) < 1_000_000
        assert np.all(np.abs(points) <= HALF)
        # the road (densest height band) lies about 1.85 m above the floor of the box
        hist, edges = np.histogram(points[:, 2], bins=np.arange(-7.5, 7.6, 0.1))
        assert edges[np.argmax(hist)] == pytest.approx(-7.5 + 1.85, abs=0.4)


def test_mapbuild_bench_cuts_a_loop_both_ways_with_the_same_sub_maps(tmp_path):
    import json

    from voloc.cli import main
    from voloc.sim.trajectory import procedural_loop
    from voloc.mapbuildbench import run_mapbuild_bench

    loop = procedural_loop(0, length_m=1200.0, laps=1.3, step_m=4.0).map_from_velo  # back at its start after 300
    result = run_mapbuild_bench(loop, points=400, spill_after=20, every=10)
    assert result["identical"] and result["scans"] == len(loop)
    assert result["open_boxes_max"] > result["in_reach_boxes_max"]  # boxes wait for the second lap
    assert result["spilled"]["spill_after"] == 20 and result["in_memory"]["spill_after"] is None
    assert result["spilled"]["on_disk_max"] >= 1 and result["in_memory"]["on_disk_max"] == 0
    assert result["in_memory"]["curve"][-1][0] == len(loop)

    poses = tmp_path / "loop.txt"
    np.savetxt(poses, procedural_loop(1, length_m=200.0, laps=1.2, step_m=2.0).kitti_poses[:, :3].reshape(-1, 12))
    out, png = tmp_path / "b.json", tmp_path / "b.png"
    assert main(["bench", "mapbuild", "--poses", str(poses), "--points", "300", "--json", str(out),
                 "--plot", str(png)]) == 0  # with its progress bar
    saved = json.loads(out.read_text())
    assert saved["drive"] == str(poses) and saved["identical"] and png.stat().st_size > 1000
