"""Visual odometry: the real KITTI excerpt, bad input, metrics, and the TUM + PLY round trip."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from voloc.errors import CalibrationError, FrameError
from voloc.vo import FrameStatus, MapPoints, VOResult, VisualOdometry, run_vo
from voloc.vo.evaluate import evaluate_trajectory, kitti_drift, umeyama
from voloc.vo.io import export_tum_ply, import_tum_ply, matrix_to_quaternion, quaternion_to_matrix, read_ply

KITTI = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti"
SEQ04 = KITTI / "sequences" / "04"
needs_kitti = pytest.mark.skipif(not (SEQ04 / "image_0").is_dir(), reason="KITTI excerpt not present")


@pytest.fixture(scope="module")
def seq04():
    from voloc.kitti import load_sequence

    return load_sequence(SEQ04, poses=KITTI / "poses" / "04.txt")


@pytest.fixture(scope="module")
def frames04(seq04):
    return [seq04.image(i) for i in range(30)]


@needs_kitti
def test_vo_recovers_kitti04_trajectory_and_metric_scale(seq04, frames04):
    cv2.setNumThreads(1)
    result = run_vo(frames04, seq04.calib.K)
    assert len(result) == 30
    metrics = evaluate_trajectory(result.world_from_cam, seq04.poses[:30], result.valid)
    assert metrics["tracked_fraction"] >= 0.95
    assert metrics["ate_percent"] <= 1.0, metrics
    assert metrics["scale_error_percent"] <= 8.0, metrics  # issue target on 51 frames: 5 %
    # Our own metric scale, without any alignment: the 30-frame path length (about 40 m) within 8 %.
    est_len = np.sum(np.linalg.norm(np.diff(result.positions[result.valid], axis=0), axis=1))
    assert est_len == pytest.approx(metrics["path_length_m"], rel=0.08)
    # Map points with their bookkeeping; the road normal points up (-y in KITTI's camera frame).
    assert len(result.points) > 500
    assert np.all(result.points.observations >= 2)
    assert np.nanmedian(result.points.reprojection_error) < 1.5
    assert result.up_world is not None and result.up_world[1] < -0.98
    assert result.keyframes[0] == 0 and np.all(np.diff(result.keyframes) > 0)


@needs_kitti
def test_result_points_reproject_onto_their_reference_keyframes_observations(seq04, frames04):
    """The metric cloud of ``result()`` against the tracker's own measurements: each point, taken through its
    reference keyframe's metric pose and the camera matrix, lands on the pixel that keyframe observed it at."""
    cv2.setNumThreads(1)
    vo = VisualOdometry(seq04.calib.K)
    for f in frames04[:20]:
        vo.track(f)
    result = vo.result()
    pts = result.points
    pids = list(vo._xyz)   # the order result() keeps
    assert len(pids) == len(pts) > 500
    px = []
    for p, xyz, ref in zip(pids, pts.xyz, pts.reference_keyframe):
        kf = vo.keyframes[ref]
        uv = next(uv for k, uv in vo._obs[p] if k == kf.id)
        cam_from_world = np.linalg.inv(result.world_from_cam[kf.frame])
        x = seq04.calib.K @ (cam_from_world[:3, :3] @ xyz + cam_from_world[:3, 3])
        px.append(np.linalg.norm(x[:2] / x[2] - uv))
    assert np.median(px) < 1.0 and np.percentile(px, 90) < 3.0


def test_up_world_leaves_out_road_planes_tilted_away_from_the_camera_horizontal():
    """Twenty keyframes on a level road (normal -y in the camera, the world = the camera) and ten on a warped
    stretch whose planes tilt 13 degrees: the up vector is the level ones' mean; with only warped ones, theirs."""
    from voloc.vo.tracker import _Keyframe

    vo = VisualOdometry(np.array([[700.0, 0, 600], [0, 700.0, 180], [0, 0, 1]]))
    t = np.deg2rad(13.0)
    warped = np.array([np.sin(t), -np.cos(t), 0.0])
    level = np.array([0.0, -1.0, 0.0])
    vo.keyframes = [_Keyframe(i, i, 0, np.eye(4), plane_normal=level if i < 20 else warped) for i in range(30)]
    world = {i: np.eye(4) for i in range(30)}
    np.testing.assert_allclose(vo._up_world(world), level, atol=1e-12)
    plain_mean = (20 * level + 10 * warped) / np.linalg.norm(20 * level + 10 * warped)
    assert np.degrees(np.arccos(plain_mean @ level)) > 4.0   # what the mean of all planes would have been
    vo.keyframes = vo.keyframes[20:]
    np.testing.assert_allclose(vo._up_world(world), warped, atol=1e-12)
    vo.keyframes = []
    assert vo._up_world(world) is None


@needs_kitti
def test_black_and_blurred_frames_give_statuses_and_tracking_recovers(seq04, frames04):
    frames = [f.copy() for f in frames04[:16]]
    frames[8] = np.zeros_like(frames[8])
    frames[11] = cv2.GaussianBlur(frames[11], (0, 0), 12)
    vo = VisualOdometry(seq04.calib.K)
    statuses = [vo.track(f) for f in frames]
    assert statuses[8] is FrameStatus.BAD_IMAGE
    assert statuses[11] in (FrameStatus.BAD_IMAGE, FrameStatus.LOST)
    assert all(s.has_pose for s in statuses[12:])
    result = vo.result()
    metrics = evaluate_trajectory(result.world_from_cam, seq04.poses[:16], result.valid)
    assert metrics["ate_percent"] < 2.0


@needs_kitti
def test_a_restarted_segment_measures_its_own_scale(seq04):
    """A jump of 12 frames (16 m) loses the track; the VO starts a new segment in new units (its first baseline).
    The scale filter starts over with it: with the first segment's measurements kept, the second segment's path
    came out 30% long (29.7 m for 22.8)."""
    cv2.setNumThreads(1)
    idx = list(range(0, 20)) + list(range(32, 51))
    vo = VisualOdometry(seq04.calib.K)
    statuses = [vo.track(seq04.image(i)) for i in idx]
    assert FrameStatus.LOST in statuses[20:23] and all(s.has_pose for s in statuses[25:])
    result = vo.result()
    assert result.info["segments"] == 2
    truth = np.array([seq04.poses[i][:3, 3] for i in idx])
    for part in (slice(2, 20), slice(23, None)):
        ok = result.valid[part]
        assert ok.sum() >= 15
        length = np.linalg.norm(np.diff(result.positions[part][ok], axis=0), axis=1).sum()
        assert length == pytest.approx(np.linalg.norm(np.diff(truth[part][ok], axis=0), axis=1).sum(), rel=0.1)


@needs_kitti
def test_a_segment_after_a_reinitialisation_continues_where_the_last_one_ended(seq04):
    """Six noise frames after frame 29 lose the track; the VO re-initialises on the real frames after them as a
    second segment, anchored on the last good frame, 29, which is no keyframe. The new segment starts at that
    frame's pose and goes on forward: it restarted at the world origin, 39 m back (only keyframe poses were known
    when it was chained on). The travel while lost is not measured: the second segment is its length short."""
    cv2.setNumThreads(1)
    images = [seq04.image(i) for i in range(51)]
    noise = [np.random.default_rng(0).integers(0, 255, images[0].shape, dtype=np.uint8) for _ in range(6)]
    idx = list(range(30)) + [-1] * 6 + list(range(30, 51))
    vo = VisualOdometry(seq04.calib.K)
    for i in idx:
        vo.track(images[i] if i >= 0 else noise.pop())
    result = vo.result()
    assert result.info["segments"] == 2 and vo.segments[1].anchor_frame == 29 and 29 not in result.keyframes
    segments = result.frame_segments
    assert segments.tolist() == result.info["frame_segments"]
    assert np.all(segments[:30] == 0) and np.all(segments[30:36] == -1)
    second = np.flatnonzero(segments == 1)
    assert len(second) >= 12 and np.all(segments[second[0]:] == 1) and np.all(segments[36:second[0]] == -1)
    pos = result.positions
    np.testing.assert_allclose(pos[second[0]], pos[29], atol=1e-9)   # its first keyframe, placed at the anchor
    truth = np.array([seq04.poses[i][:3, 3] for i in idx])
    moved, true_moved = pos[second[-1]] - pos[second[0]], truth[second[-1]] - truth[second[0]]
    assert np.linalg.norm(moved) == pytest.approx(np.linalg.norm(true_moved), rel=0.1)
    assert moved[2] > 0.95 * np.linalg.norm(moved)   # on along the road (+z), as the first segment drove
    # the noise frames were sharp and the VO lost them: they stay out of the sharpness history, so the real frames
    # after them are not taken for blurred (five of them were BAD_IMAGE)
    assert FrameStatus.BAD_IMAGE not in result.status[36:]


@needs_kitti
def test_static_camera_waits_then_initialises(seq04, frames04):
    frames = [frames04[0]] * 5 + frames04[1:12]
    vo = VisualOdometry(seq04.calib.K)
    statuses = [vo.track(f) for f in frames]
    assert statuses[1] is FrameStatus.NOT_ENOUGH_MOTION
    assert all(s.has_pose for s in statuses[-6:])


@needs_kitti
def test_colour_frames_are_converted(seq04, frames04):
    colour = [cv2.cvtColor(f, cv2.COLOR_GRAY2BGR) for f in frames04[:6]]
    result = run_vo(colour, seq04.calib.K)
    assert result.valid[-1]


def test_frames_of_differing_size_or_dtype_name_the_first_bad_index():
    K = np.array([[500.0, 0, 160], [0, 500.0, 120], [0, 0, 1]])
    rng = np.random.default_rng(0)
    good = rng.integers(0, 255, (240, 320), dtype=np.uint8)
    vo = VisualOdometry(K)
    vo.track(good)
    vo.track(good)
    with pytest.raises(FrameError, match="frame 2") as info:
        vo.track(good[:200])
    assert info.value.index == 2 and isinstance(info.value, ValueError)
    vo = VisualOdometry(K)
    vo.track(good)
    with pytest.raises(FrameError, match="frame 1.*dtype"):
        vo.track(good.astype(np.float32) / 255)
    with pytest.raises(FrameError, match="frame 0"):
        VisualOdometry(K).track(np.zeros((240, 320), dtype=np.int64))


def test_missing_intrinsics_and_too_few_frames_are_clear_errors():
    with pytest.raises(CalibrationError, match="intrinsics"):
        VisualOdometry(None)
    with pytest.raises(CalibrationError):
        VisualOdometry(np.eye(2))
    K = np.array([[500.0, 0, 160], [0, 500.0, 120], [0, 0, 1]])
    with pytest.raises(FrameError, match="at least two frames"):
        run_vo([np.zeros((240, 320), np.uint8)], K)


def test_black_frames_only_give_statuses_not_exceptions():
    K = np.array([[500.0, 0, 160], [0, 500.0, 120], [0, 0, 1]])
    result = run_vo([np.zeros((240, 320), np.uint8)] * 4, K)
    assert result.status == [FrameStatus.BAD_IMAGE] * 4
    assert result.tracked_fraction == 0.0


# ----------------------------------------------------------------------------------------------------------------
# metrics


def _random_rotation(rng):
    q = rng.normal(size=4)
    return quaternion_to_matrix(q / np.linalg.norm(q))


def test_umeyama_recovers_a_similarity():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(50, 3))
    R, s, t = _random_rotation(rng), 2.5, np.array([1.0, -2.0, 3.0])
    sim = umeyama(x, s * x @ R.T + t)
    assert sim.scale == pytest.approx(s)
    np.testing.assert_allclose(sim.R, R, atol=1e-9)
    np.testing.assert_allclose(sim.t, t, atol=1e-9)


def test_metrics_of_a_scaled_trajectory_and_kitti_drift():
    n = 120
    gt = np.tile(np.eye(4), (n, 1, 1))
    gt[:, 2, 3] = np.arange(n) * 1.5  # 178.5 m straight
    est = gt.copy()
    est[:, :3, 3] *= 1.04
    m = evaluate_trajectory(est, gt)
    assert m["ate_rmse_m"] < 1e-9
    assert m["scale_error_percent"] == pytest.approx(100 * (1 / 1.04 - 1) * -1, rel=1e-6)
    assert m["drift_percent"] == pytest.approx(4.0, rel=0.01)  # KITTI divides by the nominal length
    assert kitti_drift(gt[:50], gt[:50]) is None  # 73.5 m: no 100 m segment


# ----------------------------------------------------------------------------------------------------------------
# external import


def test_quaternions_round_trip():
    rng = np.random.default_rng(2)
    for _ in range(20):
        R = _random_rotation(rng)
        np.testing.assert_allclose(quaternion_to_matrix(matrix_to_quaternion(R)), R, atol=1e-12)


def test_tum_ply_round_trip(tmp_path):
    rng = np.random.default_rng(3)
    n = 12
    poses = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):
        poses[i, :3, :3] = _random_rotation(rng)
        poses[i, :3, 3] = rng.normal(size=3) * 10
    status = [FrameStatus.OK] * n
    poses[5] = np.nan
    status[5] = FrameStatus.LOST
    points = MapPoints(rng.normal(size=(100, 3)) * 20, rng.integers(2, 9, 100), rng.uniform(0, 2, 100))
    original = VOResult(poses, status, points, np.arange(0, n, 3))
    stamps = 1000.0 + 0.1 * np.arange(n)
    export_tum_ply(original, tmp_path / "run.tum", tmp_path / "run.ply", timestamps=stamps)

    loaded = import_tum_ply(tmp_path / "run.tum", tmp_path / "run.ply", frame_timestamps=stamps)
    assert loaded.status == status
    ok = original.valid
    np.testing.assert_allclose(loaded.world_from_cam[ok], poses[ok], atol=1e-8)
    assert np.isnan(loaded.world_from_cam[5]).all()
    np.testing.assert_allclose(loaded.points.xyz, points.xyz, atol=1e-12)
    np.testing.assert_array_equal(loaded.points.observations, points.observations)
    np.testing.assert_allclose(loaded.points.reprojection_error, points.reprojection_error, rtol=1e-6)
    # Without frame timestamps every TUM line is a frame (an ORB-SLAM3 keyframe trajectory).
    plain = import_tum_ply(tmp_path / "run.tum", tmp_path / "run.ply")
    assert len(plain) == n - 1 and plain.tracked_fraction == 1.0


def test_ascii_ply_with_only_xyz(tmp_path):
    path = tmp_path / "cloud.ply"
    path.write_text("ply\nformat ascii 1.0\ncomment from DSO\nelement vertex 2\nproperty float x\n"
                    "property float y\nproperty float z\nproperty uchar red\nend_header\n1 2 3 255\n4 5 6 0\n")
    pts = read_ply(path)
    np.testing.assert_allclose(pts.xyz, [[1, 2, 3], [4, 5, 6]])
    assert np.isnan(pts.reprojection_error).all()


# ----------------------------------------------------------------------------------------------------------------
# the command


@needs_kitti
def test_eval_vo_command_writes_the_metrics(tmp_path):
    from voloc.cli import main

    out = tmp_path / "m.json"
    rc = main(["eval-vo", str(SEQ04), "--poses", str(KITTI / "poses" / "04.txt"), "--json", str(out),
               "--frames", "12", "--plot", str(tmp_path / "m.png")])
    assert rc == 0
    m = json.loads(out.read_text())
    for key in ("frames", "tracked_fraction", "path_length_m", "ate_rmse_m", "ate_percent", "scale_error_percent",
                "drift_percent", "fps"):
        assert key in m
    assert m["frames"] == 12 and m["drift_percent"] is None and m["tracked_fraction"] >= 0.9
    assert (tmp_path / "m.png").stat().st_size > 1000


@needs_kitti
def test_a_vo_cache_is_reused_only_for_the_frames_it_was_made_from(seq04, tmp_path):
    """eval-recall's --vo-cache: the same frames reuse it; a run over other frames (another sequence of the same
    length, or another frame count) is refused by name instead of scoring one drive's VO against another's poses."""
    from voloc.errors import DatasetError
    from voloc.kitti import load_sequence
    from voloc.recallcli import run_vo_cached
    from voloc.vo.io import load_result, save_result

    cache = tmp_path / "vo.npz"
    first = run_vo_cached(seq04, cache)
    again = run_vo_cached(seq04, cache)
    np.testing.assert_array_equal(again.world_from_cam, first.world_from_cam)
    seq06 = load_sequence(KITTI / "sequences" / "06")
    assert len(seq06) == len(seq04)
    with pytest.raises(DatasetError, match="other images") as info:
        run_vo_cached(seq06, cache)
    assert info.value.path == cache
    old = load_result(cache)   # a cache from before the fingerprint: the frame count is still checked
    del old.info["frames_sha256"]
    short = VOResult(old.world_from_cam[:40], old.status[:40], old.points, old.keyframes[old.keyframes < 40],
                     info=old.info)
    save_result(cache, short)
    with pytest.raises(DatasetError, match=r"40 frames\) than .* \(51 frames\)"):
        run_vo_cached(seq04, cache)
    older = dict(old.info, segments=2)   # an older voloc's run of two segments: no frame_segments recorded
    del older["frame_segments"]
    save_result(cache, VOResult(old.world_from_cam, old.status, old.points, old.keyframes, info=older))
    rerun = run_vo_cached(seq04, cache)   # its later segments were misplaced: run again, and replaced
    np.testing.assert_array_equal(rerun.world_from_cam, first.world_from_cam)
    assert load_result(cache).info["frame_segments"] == first.info["frame_segments"]
    for bad in (b"", np.zeros(3)):
        if isinstance(bad, bytes):
            cache.write_bytes(bad)
        else:
            np.save(tmp_path / "vo.npy", bad)
            cache = tmp_path / "vo.npy"
        with pytest.raises(DatasetError, match="not a saved VO run"):
            run_vo_cached(seq04, cache)


# ----------------------------------------------------------------------------------------------------------------
# bad settings and bad input


@pytest.mark.parametrize("field, value", [
    ("camera_height_m", 0.0), ("camera_height_m", -1.65), ("camera_height_m", float("nan")),
    ("camera_height_m", float("inf")), ("scale_window", 0), ("ba_window", 0), ("ba_fixed", 0),
    ("plane_keyframes", 0), ("keyframe_max_gap", 0), ("reinit_after_lost", 0), ("ba_every", 0),
    ("ba_max_points", -1), ("min_pnp_inliers", 3), ("min_tracks", 4), ("klt_window", 2), ("klt_levels", -1),
    ("min_pnp_inlier_ratio", 1.5), ("keyframe_tracked_ratio", -0.1), ("blur_ratio", float("nan")),
    ("up_max_tilt_deg", 91.0), ("ransac_threshold_px", 0.0), ("seed", -1), ("ba_window", 2.5),
    ("max_features", True), ("ba_iterations", "10")])
def test_vo_config_refuses_out_of_range_values_by_field_name(field, value):
    """A height of 0 collapsed the poses, a negative one made every frame LOST, scale_window=0 left the output in
    VO units and ba_window=0 adjusted the whole segment, all without an error."""
    from dataclasses import replace

    from voloc.vo import VOConfig, config_from_preset

    with pytest.raises(ValueError, match=rf"VOConfig\.{field} must be"):
        VOConfig(**{field: value})
    with pytest.raises(ValueError, match=rf"VOConfig\.{field}"):
        config_from_preset("fast", **{field: value})
    with pytest.raises(ValueError, match=rf"VOConfig\.{field}"):
        replace(VOConfig(), **{field: value})
    config = VOConfig()
    setattr(config, field, value)   # set after the config was made: the tracker checks again
    with pytest.raises(ValueError, match=rf"VOConfig\.{field}"):
        VisualOdometry(np.array([[500.0, 0, 160], [0, 500.0, 120], [0, 0, 1]]), config)


def test_every_preset_and_dict_round_trip_passes_the_config_checks():
    from dataclasses import fields

    from voloc.vo import PRESETS, VOConfig, config_from_preset
    from voloc.vo.tracker import _LIMITS

    numeric = {f.name for f in fields(VOConfig) if f.type in ("int", "float")}
    assert numeric == set(_LIMITS)   # every numeric field has a range
    for name in PRESETS:
        config = config_from_preset(name)
        assert VOConfig(**config.to_dict()) == config
    assert config_from_preset("accurate").ba_max_points == 0   # 0 (all points) is valid
    edge = VOConfig(camera_height_m=2, klt_levels=0, fast_threshold=0, ba_max_points=0, min_pnp_inliers=4,
                    min_tracks=5, klt_window=3, min_pnp_inlier_ratio=1.0, up_max_tilt_deg=90.0, seed=0)
    assert VOConfig(**edge.to_dict()) == edge
    with pytest.raises(ValueError, match="unknown VO preset"):
        config_from_preset("nope")


def test_float_frames_outside_0_to_1_or_not_finite_are_refused_by_index(caplog):
    """A float frame in 0..255 (as ``astype(np.float32)`` gives) was clipped to white: every frame BAD_IMAGE."""
    K = np.array([[500.0, 0, 160], [0, 500.0, 120], [0, 0, 1]])
    rng = np.random.default_rng(0)
    good = rng.integers(0, 255, (240, 320), dtype=np.uint8)
    with pytest.raises(FrameError, match=r"frame 0: .*up to 254.*0\.\.1") as info:
        VisualOdometry(K).track(good.astype(np.float32))
    assert info.value.index == 0
    vo = VisualOdometry(K)
    unit = good.astype(np.float64) / 255
    vo.track(unit)
    vo.track(np.clip(unit * 1.03, 0, None))   # an interpolation's overshoot above 1: clipped, as before
    bad = unit.copy()
    bad[10, 20] = np.nan
    with pytest.raises(FrameError, match=r"frame 2: .*non-finite") as info:
        vo.track(bad)
    assert info.value.index == 2
    bad[10, 20] = -np.inf
    with pytest.raises(FrameError, match="non-finite"):
        vo.track(bad)
    # uint16 is read as 16-bit (>> 8); 12-bit data is warned about (not rescaled: results stay as they were).
    with caplog.at_level("WARNING", logger="voloc.vo"):
        VisualOdometry(K).track(good.astype(np.uint16) << 4)
    assert "12-bit" in caplog.text


def test_intrinsics_are_checked_after_normalising_by_k22():
    K = np.array([[500.0, 0, 160], [0, 500.0, 120], [0, 0, 1]])
    flipped = K.copy()
    flipped[2, 2] = -1.0   # passed the check, normalised to negative focal lengths
    with pytest.raises(CalibrationError, match=r"intrinsics K .*K\[2, 2\]"):
        VisualOdometry(flipped)
    with pytest.raises(CalibrationError, match="intrinsics K"):
        VisualOdometry(np.diag([500.0, 500.0, 0.0]))
    np.testing.assert_allclose(VisualOdometry(2 * K).K, K)   # a scaled K is the same camera


def _failing_fsync(monkeypatch):
    import errno
    import os

    def full_disk(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", full_disk)


def test_tum_and_ply_writers_keep_the_old_file_when_a_write_fails(tmp_path, monkeypatch):
    from voloc.vo.io import read_tum, write_ply, write_tum

    small = MapPoints(np.zeros((5, 3)), np.ones(5, np.int64), np.zeros(5))
    big = MapPoints(np.ones((2000, 3)), np.ones(2000, np.int64), np.zeros(2000))
    write_ply(tmp_path / "m.ply", small)
    write_ply(tmp_path / "a.ply", small, binary=False)
    write_tum(tmp_path / "t.tum", np.arange(3.0), np.tile(np.eye(4), (3, 1, 1)))
    _failing_fsync(monkeypatch)
    with pytest.raises(OSError, match="No space"):
        write_ply(tmp_path / "m.ply", big)
    with pytest.raises(OSError, match="No space"):
        write_ply(tmp_path / "a.ply", big, binary=False)
    with pytest.raises(OSError, match="No space"):
        write_tum(tmp_path / "t.tum", np.arange(500.0), np.tile(np.eye(4), (500, 1, 1)))
    monkeypatch.undo()
    assert len(read_ply(tmp_path / "m.ply")) == 5 and len(read_ply(tmp_path / "a.ply")) == 5
    assert len(read_tum(tmp_path / "t.tum")[0]) == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.ply", "m.ply", "t.tum"]   # no temporary files left


_PLY_HEAD = b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"


@pytest.mark.parametrize("data, message", [
    (_PLY_HEAD + b"end_header\n1 2 3\n4 5 6\n", "2 vertices for the declared 3"),
    (_PLY_HEAD + b"end_header\n1 2 3\n4 5\n7 8 9\n", "vertex 1 has 2 values for the 3 properties"),
    (_PLY_HEAD + b"end_header\n1 2 3\n4 x 6\n7 8 9\n", "non-numeric value in vertex 1"),
    (_PLY_HEAD.replace(b"vertex 3", b"vertex three") + b"end_header\n", r":3: expected 'element NAME COUNT'"),
    (_PLY_HEAD.replace(b"vertex 3", b"vertex") + b"end_header\n", r":3: expected 'element NAME COUNT'"),
    (_PLY_HEAD.replace(b"ascii", b"binary_little_endian") + b"end_header", "no newline after 'end_header'"),
    (_PLY_HEAD.replace(b"format ascii 1.0", b"format") + b"end_header\n", ":2: 'format' line without a format"),
    (_PLY_HEAD.replace(b"property float z", b"property float") + b"end_header\n", ":6: incomplete property"),
], ids=["short", "short-row", "non-numeric", "count-word", "no-count", "no-newline", "bare-format", "bare-prop"])
def test_malformed_ply_files_are_dataset_errors_naming_the_file(tmp_path, data, message):
    from voloc.errors import DatasetError

    path = tmp_path / "bad.ply"
    path.write_bytes(data)
    with pytest.raises(DatasetError, match=message) as info:
        read_ply(path)
    assert info.value.path == path and str(path) in str(info.value)


def test_unreadable_tum_and_ply_paths_are_dataset_errors(tmp_path):
    from voloc.errors import DatasetError
    from voloc.vo.io import read_tum

    latin1 = tmp_path / "latin1.tum"
    latin1.write_bytes("# caf\xe9\n0 0 0 0 0 0 0 1\n".encode("latin-1"))
    with pytest.raises(DatasetError, match="not UTF-8") as info:
        read_tum(latin1)
    assert info.value.path == latin1
    with pytest.raises(DatasetError, match="is a folder") as info:
        read_tum(tmp_path)
    assert info.value.path == tmp_path
    with pytest.raises(DatasetError, match="is a folder"):
        read_ply(tmp_path)


def test_bundle_adjust_returns_only_points_with_two_observations_among_the_keyframes():
    """What the docstring says: a point seen by one of the given keyframes is left out of the adjustment and of
    the returned points."""
    from voloc.vo.bundle import bundle_adjust

    rng = np.random.default_rng(0)
    K = np.array([[700.0, 0, 320], [0, 700, 240], [0, 0, 1]])
    poses = {i: np.eye(4) for i in range(3)}
    for i in range(3):
        poses[i][2, 3] = -0.5 * i
    obs, pts = {}, {}
    for p, x in enumerate(rng.uniform([-3, -2, 8], [3, 2, 15], (30, 3))):
        seen = [0, 1, 2] if p < 29 else [2]
        obs[p] = [(k, K[:2, :2] @ ((x + poses[k][:3, 3])[:2] / (x + poses[k][:3, 3])[2]) + K[:2, 2]) for k in seen]
        pts[p] = x + rng.normal(0, 0.01, 3)
    new_poses, new_points = bundle_adjust(K, (640, 480), poses, {2}, obs, pts)
    assert set(new_poses) == {2} and set(new_points) == set(range(29))


def test_eval_vo_refuses_bad_frames_preset_and_height_as_usage_errors(tmp_path, capsys):
    from voloc.cli import main

    out = tmp_path / "m.json"
    base = ["eval-vo", str(tmp_path), "--poses", str(tmp_path / "p.txt"), "--json", str(out)]
    for extra, option in [(["--frames", "1"], "--frames"), (["--frames", "0"], "--frames"),
                          (["--frames", "ten"], "--frames"), (["--preset", "nope"], "--preset"),
                          (["--camera-height", "0"], "--camera-height"),
                          (["--camera-height", "nan"], "--camera-height")]:
        with pytest.raises(SystemExit) as info:
            main(base + extra)
        assert info.value.code == 2
        assert f"argument {option}" in capsys.readouterr().err
    assert not out.exists()


@needs_kitti
def test_eval_vo_keeps_the_old_metrics_file_when_the_write_fails(tmp_path, monkeypatch):
    from voloc.cli import main

    out = tmp_path / "m.json"
    out.write_text('{"old": 1}\n')
    _failing_fsync(monkeypatch)
    with pytest.raises(OSError, match="No space"):
        main(["eval-vo", str(SEQ04), "--poses", str(KITTI / "poses" / "04.txt"), "--json", str(out), "--frames", "4"])
    assert json.loads(out.read_text()) == {"old": 1} and [p.name for p in tmp_path.iterdir()] == ["m.json"]


def test_bench_qpc_keeps_the_old_report_when_the_write_fails(tmp_path, monkeypatch):
    from voloc.cli import main

    out = tmp_path / "q.json"
    out.write_text('{"old": 1}\n')
    _failing_fsync(monkeypatch)
    with pytest.raises(OSError, match="No space"):
        main(["bench", "qpc", "--json", str(out), "--points", "2000", "--repeat", "1"])
    assert json.loads(out.read_text()) == {"old": 1} and [p.name for p in tmp_path.iterdir()] == ["q.json"]
