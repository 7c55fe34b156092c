"""KITTI odometry I/O: synthetic round trips, every malformed-input error, and the real excerpts."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from voloc.errors import DatasetError
from voloc.kitti import (
    Calib,
    frame_paths,
    load_sequence,
    read_calib,
    read_poses,
    read_times,
    read_velodyne,
    write_calib,
    write_poses,
    write_sequence_meta,
    write_times,
    write_velodyne,
)

KITTI_P0 = np.array([[707.0912, 0.0, 601.8873, 0.0], [0.0, 707.0912, 183.1104, 0.0], [0.0, 0.0, 1.0, 0.0]])


def _rigid(rng: np.random.Generator) -> np.ndarray:
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    t = np.eye(4)
    t[:3, :3], t[:3, 3] = q, rng.normal(scale=10.0, size=3)
    return t


def _calib(rng: np.random.Generator) -> Calib:
    p1 = KITTI_P0.copy()
    p1[0, 3] = -379.8145
    return Calib(P={"P0": KITTI_P0.copy(), "P1": p1}, Tr=_rigid(rng))


def _write_synthetic(root, n=3, with_scans=True, seed=0):
    """A tiny sequence "07" under root: meta files, n PNGs and (optionally) n scans. Returns what was written."""
    rng = np.random.default_rng(seed)
    calib = _calib(rng)
    times = np.arange(n) * 0.1036
    poses = np.stack([np.eye(4)] + [_rigid(rng) for _ in range(n - 1)])  # KITTI: the first pose is identity
    write_sequence_meta(root, "07", calib, times, poses)
    images, scans = [], []
    for i in range(n):
        image_path, velo_path = frame_paths(root, "07", i)
        images.append(rng.integers(0, 256, size=(12, 20), dtype=np.uint8))
        assert cv2.imwrite(str(image_path), images[-1])
        if with_scans:
            scans.append(rng.normal(size=(50 + i, 4)).astype(np.float32))
            write_velodyne(velo_path, scans[-1])
    return calib, times, poses, images, scans


# ---------------------------------------------------------------------------------------------------------------
# round trips


def test_sequence_round_trip(tmp_path):
    calib, times, poses, images, scans = _write_synthetic(tmp_path)
    seq = load_sequence(tmp_path / "sequences" / "07")

    assert seq.name == "07" and len(seq) == 3
    assert [p.name for p in seq.image_paths] == ["000000.png", "000001.png", "000002.png"]
    assert [p.name for p in seq.velodyne_paths] == ["000000.bin", "000001.bin", "000002.bin"]
    assert seq.image_size == (20, 12)
    for i in range(3):
        np.testing.assert_array_equal(seq.image(i), images[i])
        np.testing.assert_array_equal(seq.scan(i), scans[i])
        assert seq.scan(i).dtype == np.float32
    np.testing.assert_allclose(seq.poses, poses, rtol=1e-11, atol=1e-11)
    np.testing.assert_allclose(seq.times, times, rtol=1e-11, atol=1e-15)
    assert sorted(seq.calib.P) == ["P0", "P1"]
    for key in calib.P:
        np.testing.assert_allclose(seq.calib.P[key], calib.P[key], rtol=1e-11)
    np.testing.assert_allclose(seq.calib.Tr, calib.Tr, rtol=1e-11, atol=1e-11)
    np.testing.assert_allclose(seq.calib.K, KITTI_P0[:, :3])

    # map_from_velo = inv(Tr) @ pose @ Tr: identity for the first scan, and world_from_velo = pose @ Tr.
    np.testing.assert_allclose(seq.map_from_velo[0], np.eye(4), atol=1e-9)
    np.testing.assert_allclose(seq.velo_poses, seq.poses @ seq.calib.Tr)
    np.testing.assert_allclose(seq.calib.Tr @ seq.map_from_velo, seq.velo_poses, atol=1e-9)


def test_writers_are_atomic_and_leave_no_temporary_files(tmp_path):
    rng = np.random.default_rng(1)
    poses = np.stack([_rigid(rng) for _ in range(4)])
    write_poses(tmp_path / "p.txt", poses)
    write_poses(tmp_path / "p.txt", poses[:2])  # replaces the file
    assert read_poses(tmp_path / "p.txt").shape == (2, 4, 4)
    assert [p.name for p in tmp_path.iterdir()] == ["p.txt"]
    with pytest.raises(ValueError):
        write_velodyne(tmp_path / "bad.bin", np.zeros((5, 3)))
    assert [p.name for p in tmp_path.iterdir()] == ["p.txt"]


def test_pose_file_is_kitti_formatted(tmp_path):
    write_poses(tmp_path / "p.txt", np.eye(4)[None])
    (line,) = (tmp_path / "p.txt").read_text().splitlines()
    assert line.split()[0] == "1.000000000000e+00" and len(line.split()) == 12


def test_trailing_empty_lines_are_tolerated(tmp_path):
    row = " ".join(["1", "0", "0", "0", "0", "1", "0", "0", "0", "0", "1", "2.5"])
    (tmp_path / "p.txt").write_text(f"{row}\n{row}\n\n  \n")
    poses = read_poses(tmp_path / "p.txt")
    assert poses.shape == (2, 4, 4) and poses[1, 2, 3] == 2.5
    (tmp_path / "t.txt").write_text("0.0\n0.1\n\n")
    np.testing.assert_array_equal(read_times(tmp_path / "t.txt"), [0.0, 0.1])


def test_calib_accepts_tr_velo_to_cam_alias(tmp_path):
    p0 = " ".join(f"{v:e}" for v in KITTI_P0.ravel())
    (tmp_path / "calib.txt").write_text(f"P0: {p0}\nTr_velo_to_cam: {' '.join(['0'] * 11 + ['1'])}\n")
    calib = read_calib(tmp_path / "calib.txt")
    assert calib.Tr.shape == (4, 4) and calib.Tr[2, 3] == 1.0 and calib.Tr[3, 3] == 1.0


def test_calib_without_tr_round_trips(tmp_path):
    write_calib(tmp_path / "calib.txt", Calib(P={"P0": KITTI_P0}))
    calib = read_calib(tmp_path / "calib.txt")
    assert calib.Tr is None and list(calib.P) == ["P0"]


# ---------------------------------------------------------------------------------------------------------------
# malformed input


def test_pose_line_with_11_numbers_names_file_and_line(tmp_path):
    path = tmp_path / "00.txt"
    good = " ".join(["1"] + ["0"] * 11)
    path.write_text(f"{good}\n{good}\n{' '.join(['0'] * 11)}\n")
    with pytest.raises(DatasetError) as err:
        read_poses(path)
    assert "00.txt:3" in str(err.value) and "12" in str(err.value)
    assert err.value.line == 3


@pytest.mark.parametrize("bad", ["nan", "inf", "abc"])
def test_pose_line_with_non_finite_or_non_numeric_value(tmp_path, bad):
    path = tmp_path / "00.txt"
    path.write_text(" ".join(["1"] * 11 + [bad]) + "\n")
    with pytest.raises(DatasetError, match=r"00\.txt:1: "):
        read_poses(path)


def test_empty_line_inside_pose_file_is_an_error(tmp_path):
    good = " ".join(["1"] + ["0"] * 11)
    (tmp_path / "p.txt").write_text(f"{good}\n\n{good}\n")
    with pytest.raises(DatasetError, match=r"p\.txt:2: "):
        read_poses(tmp_path / "p.txt")


def test_velodyne_file_of_20_bytes(tmp_path):
    path = tmp_path / "000000.bin"
    path.write_bytes(b"\0" * 20)
    with pytest.raises(DatasetError, match="000000.bin"):
        read_velodyne(path)


def test_calib_without_p0(tmp_path):
    path = tmp_path / "calib.txt"
    path.write_text("P1: " + " ".join(["0"] * 12) + "\n")
    with pytest.raises(DatasetError, match="calib.txt.*P0"):
        read_calib(path)


def test_malformed_calib_line_names_line(tmp_path):
    path = tmp_path / "calib.txt"
    path.write_text("P0: " + " ".join(["0"] * 12) + "\nTr: 1 2 3\n")
    with pytest.raises(DatasetError, match=r"calib\.txt:2: "):
        read_calib(path)
    path.write_text("P0 " + " ".join(["0"] * 12) + "\n")
    with pytest.raises(DatasetError, match=r"calib\.txt:1: "):
        read_calib(path)


def test_singular_tr_and_non_finite_times_are_refused_where_they_are_made(tmp_path):
    """A singular Tr failed in inv(Tr) with a LinAlgError when the LiDAR was put in the map frame (a camera-only
    run still reads the calibration); NaN times were written and then refused by read_times."""
    seq = tmp_path / "sequences" / "00"
    (seq / "image_0").mkdir(parents=True)
    cv2.imwrite(str(seq / "image_0" / "000000.png"), np.zeros((8, 8), np.uint8))
    p0 = " ".join(f"{v:e}" for v in KITTI_P0.ravel())
    (seq / "calib.txt").write_text(f"P0: {p0}\nTr: " + " ".join(["0"] * 12) + "\n")
    write_poses(tmp_path / "poses.txt", np.eye(4)[None])
    loaded = load_sequence(seq, poses=tmp_path / "poses.txt")
    assert loaded.calib.K[0, 0] == KITTI_P0[0, 0]
    with pytest.raises(DatasetError, match=r"calib\.txt.*Tr .* is singular"):
        loaded.map_from_velo
    with pytest.raises(ValueError, match="index 1"):
        write_times(tmp_path / "times.txt", [0.0, np.nan])
    assert not (tmp_path / "times.txt").exists()


def test_missing_sequence_folder(tmp_path):
    with pytest.raises(DatasetError, match="not found"):
        load_sequence(tmp_path / "sequences" / "99")


def test_pose_file_shorter_than_frames(tmp_path):
    _, _, poses, _, _ = _write_synthetic(tmp_path)
    write_poses(tmp_path / "poses" / "07.txt", poses[:2])
    with pytest.raises(DatasetError, match=r"07\.txt.*2 poses for 3 frames"):
        load_sequence(tmp_path / "sequences" / "07")


def test_longer_pose_file_is_cut_to_the_frames(tmp_path):
    _, _, poses, _, _ = _write_synthetic(tmp_path)
    write_poses(tmp_path / "other.txt", np.concatenate([poses, poses]))
    seq = load_sequence(tmp_path / "sequences" / "07", poses=tmp_path / "other.txt")
    assert seq.poses.shape == (3, 4, 4)


def test_scan_count_must_match_images(tmp_path):
    _write_synthetic(tmp_path)
    (tmp_path / "sequences" / "07" / "velodyne" / "000002.bin").unlink()
    with pytest.raises(DatasetError, match="3 images.*2 scans"):
        load_sequence(tmp_path / "sequences" / "07")


def test_scans_only_sequence_counts_scans(tmp_path):
    _write_synthetic(tmp_path)
    for p in (tmp_path / "sequences" / "07" / "image_0").iterdir():
        p.unlink()
    seq = load_sequence(tmp_path / "sequences" / "07")
    assert len(seq) == 3 and seq.image_paths == []
    with pytest.raises(DatasetError, match="no images"):
        seq.image(0)


def test_missing_transforms_raise(tmp_path):
    _write_synthetic(tmp_path, with_scans=False)
    (tmp_path / "poses" / "07.txt").unlink()
    seq = load_sequence(tmp_path / "sequences" / "07")
    assert seq.poses is None and seq.velodyne_paths == []
    with pytest.raises(DatasetError, match="no poses"):
        seq.map_from_velo


# ---------------------------------------------------------------------------------------------------------------
# the real excerpts


def test_real_sequence_04(kitti_root):
    seq = load_sequence(kitti_root / "sequences" / "04")
    assert len(seq) == 51 and len(seq.velodyne_paths) == 51
    assert seq.poses.shape == (51, 4, 4)  # poses/04.txt covers the whole drive (271 lines)
    assert seq.times.shape == (51,) and seq.times[0] == 0.0
    assert seq.image_size == (1226, 370)
    assert seq.image(50).shape == (370, 1226) and seq.image(0).dtype == np.uint8
    assert seq.calib.Tr is not None and sorted(seq.calib.P) == ["P0", "P1", "P2", "P3"]
    assert seq.calib.K[0, 0] == pytest.approx(707.0912)
    # Map frame = velodyne of scan 0, z up: the car drives along +x on a nearly flat road (about 69 m).
    positions = seq.map_from_velo[:, :3, 3]
    assert positions[-1, 0] == pytest.approx(69.1, abs=1.0)
    assert np.all(np.abs(positions[:, 2]) < 1.0) and np.all(np.abs(positions[:, 1]) < 1.0)


def test_real_sequence_06_has_no_tr_and_no_times(kitti_root):
    seq = load_sequence(kitti_root / "sequences" / "06")
    assert len(seq) == 51 and seq.velodyne_paths == []
    assert seq.calib.Tr is None and seq.times is None
    assert sorted(seq.calib.P) == ["P0", "P1"]
    assert seq.poses.shape == (51, 4, 4)
    with pytest.raises(DatasetError, match="Tr"):
        seq.velo_poses


def _median_nn_distance(seq, scan_index: int, pose: np.ndarray) -> float:
    """Median distance from the off-ground points of scan ``scan_index`` (within 20 m), moved into the map frame
    by ``pose``, to their nearest neighbours in scan 0.

    Ground returns are left out (z < -1.3 m in the scanner frame; the HDL-64E sits 1.73 m above the road): the
    rings they form are centred on the scanner, so with all points a wrong pose that stacks scan 10 on scan 0
    matches the rings better than the right one does (measured 0.10 m wrong vs 0.17 m right).
    """
    from scipy.spatial import cKDTree

    def to_map(transform, points):
        return points[:, :3] @ transform[:3, :3].T + transform[:3, 3]

    reference = cKDTree(to_map(seq.map_from_velo[0], seq.scan(0)))
    scan = seq.scan(scan_index)
    keep = (np.linalg.norm(scan[:, :3], axis=1) < 20.0) & (scan[:, 2] > -1.3)
    distances, _ = reference.query(to_map(pose, scan[keep]))
    return float(np.median(distances))


def test_real_poses_align_scans_in_the_map_frame(kitti_root):
    pytest.importorskip("scipy")
    seq = load_sequence(kitti_root / "sequences" / "04")
    # Measured: 0.114 m with the right pose; 1.03 m with frame 0's pose, about 0.48 m with a neighbour's (1.3 m off).
    assert _median_nn_distance(seq, 10, seq.map_from_velo[10]) < 0.2
    assert _median_nn_distance(seq, 10, seq.map_from_velo[0]) > 0.5
    assert _median_nn_distance(seq, 10, seq.map_from_velo[9]) > 0.3
