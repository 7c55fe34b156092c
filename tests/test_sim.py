"""The synthetic KITTI-twin world: layout, determinism, revisits, content and realism against real KITTI."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest

pytest.importorskip("embreex")

from voloc import kitti
from voloc.cli import main
from voloc.errors import OutputExistsError
from voloc.sim import twin as twin_mod
from voloc.sim.render import Renderer, hdl64_elevations
from voloc.sim.trajectory import procedural_loop
from voloc.sim.twin import SimSpec, write_sequence
from voloc.sim.world import build_world


def _tree_hash(root) -> str:
    h = hashlib.sha256()
    for path in sorted(p for p in root.rglob("*") if p.is_file()):
        h.update(str(path.relative_to(root)).encode())
        h.update(path.read_bytes())
    return h.hexdigest()


@pytest.fixture(scope="module")
def loop():
    return procedural_loop(seed=3, length_m=400.0, laps=1.3)


@pytest.fixture(scope="module")
def loop_world(loop):
    return build_world(3, loop)


def test_same_seed_and_trajectory_give_identical_files(tmp_path, loop):
    spec = SimSpec(loop, seed=3, frames=slice(10, 13))
    write_sequence(spec, tmp_path / "a", "loop", workers=1, previews=False)
    write_sequence(spec, tmp_path / "b", "loop", workers=2, previews=False)
    assert _tree_hash(tmp_path / "a") == _tree_hash(tmp_path / "b")
    other = SimSpec(loop, seed=4, frames=slice(10, 13))
    write_sequence(other, tmp_path / "c", "loop", workers=1, previews=False)
    assert _tree_hash(tmp_path / "a") != _tree_hash(tmp_path / "c")


def test_loop_revisit_shows_the_same_geometry(loop, loop_world):
    renderer = Renderer(loop_world, threads=1)
    pos = loop.positions
    lap_frames = int(len(loop) / 1.3)
    i = 20
    later = np.arange(lap_frames - 20, len(loop))
    j = later[np.argmin(np.linalg.norm(pos[later] - pos[i], axis=1))]
    assert np.linalg.norm(pos[j] - pos[i]) < 1.0 and j - i > 100

    def above_ground_in_map(frame):
        scan = renderer.lidar(loop.map_from_velo[frame], frame)
        pts = scan[(scan[:, 2] > -1.2) & (np.linalg.norm(scan[:, :3], axis=1) < 30), :3]
        return pts @ loop.map_from_velo[frame][:3, :3].T + loop.map_from_velo[frame][:3, 3]

    from scipy.spatial import cKDTree

    first, again = above_ground_in_map(i), above_ground_in_map(j)
    same = np.median(cKDTree(first).query(again)[0])
    elsewhere = np.median(cKDTree(first).query(above_ground_in_map(i + 60))[0])
    assert same < 0.15, same
    assert elsewhere > 1.0, elsewhere


def test_world_has_the_city_content(loop_world):
    c = loop_world.counts
    for key in ("buildings", "trees", "poles", "signs", "cars"):
        assert c[key] > 0, (key, c)
    assert c["walls"] + c["fences"] + c["hedges"] > 0
    assert 7.0 <= loop_world.centerline.width.min() and loop_world.centerline.width.max() <= 12.0
    heights = loop_world.params[loop_world.object_kind == "building", 7]
    assert heights.min() >= 3.0 and heights.max() <= 35.0


def test_lidar_is_hdl64_like(loop, loop_world):
    el = np.rad2deg(hdl64_elevations())
    assert len(el) == 64 and el[0] == pytest.approx(2.0) and el[-1] == pytest.approx(-24.9)
    scan = Renderer(loop_world, threads=1).lidar(loop.map_from_velo[30], 30)
    assert scan.dtype == np.float32 and scan.shape[1] == 4
    r = np.linalg.norm(scan[:, :3], axis=1)
    assert r.max() <= 120.0 + 0.1 and 80_000 < len(scan) <= 64 * 2000
    elevation = np.rad2deg(np.arcsin(scan[:, 2] / r))
    assert elevation.max() < 2.0 + 0.1 and elevation.min() > -24.9 - 0.1
    assert 0 <= scan[:, 3].min() and scan[:, 3].max() <= 1


def test_cli_twin_writes_kitti_layout_and_refuses_to_overwrite(tmp_path, kitti_root, capsys):
    out = tmp_path / "twin"
    args = ["sim", "twin", "04", "--frames", "0:3", "--seed", "5", "--out", str(out),
            "--poses", str(kitti_root / "poses" / "04.txt"), "--workers", "1"]
    assert main(args) == 0
    seq = kitti.load_sequence(out / "sequences" / "04")
    assert len(seq) == 3 and len(seq.velodyne_paths) == 3 and seq.image_size == (1226, 370)
    real_poses = kitti.read_poses(kitti_root / "poses" / "04.txt")[:3]
    np.testing.assert_allclose(seq.poses, real_poses, atol=1e-9)
    assert seq.image(0).dtype == np.uint8 and seq.image(0).shape == (370, 1226)
    for name in ("preview_map.png", "preview_camera.png", "preview_lidar.png", "sim.json"):
        assert (out / "sequences" / "04" / name).is_file()
    assert json.loads((out / "sequences" / "04" / "sim.json").read_text())["seed"] == 5
    before = _tree_hash(out)
    assert main(args) == 1
    assert "already exists" in capsys.readouterr().err
    assert _tree_hash(out) == before
    assert main(args + ["--overwrite", "--seed", "6"]) == 0
    assert _tree_hash(out) != before


def test_failed_run_leaves_nothing_behind(tmp_path, loop, monkeypatch):
    calls = {"n": 0}
    real = twin_mod._render_frame

    def flaky(job):
        calls["n"] += 1
        if calls["n"] == 2:
            raise RuntimeError("disk on fire")
        return real(job)

    monkeypatch.setattr(twin_mod, "_render_frame", flaky)
    with pytest.raises(RuntimeError):
        write_sequence(SimSpec(loop, 1, frames=slice(0, 3)), tmp_path, "loop", workers=1, previews=False)
    assert list(tmp_path.iterdir()) == [] or all(p.name in ("sequences", "poses") and not any(p.iterdir())
                                                 for p in tmp_path.iterdir())
    with pytest.raises(OutputExistsError):
        monkeypatch.setattr(twin_mod, "_render_frame", real)
        write_sequence(SimSpec(loop, 1, frames=slice(0, 2)), tmp_path, "loop", workers=1, previews=False)
        write_sequence(SimSpec(loop, 1, frames=slice(0, 2)), tmp_path, "loop", workers=1, previews=False)


def test_twin_of_04_is_as_textured_and_trackable_as_the_real_excerpt(tmp_path, kitti_root):
    """The realism thresholds of the issue ([0.7, 1.4] for every ratio): the default twin (seed 0) of the
    51-frame real excerpt of 04, camera and LiDAR."""
    from voloc.sim.realism import compare_sequences
    from voloc.sim.trajectory import kitti_twin_trajectory

    traj = kitti_twin_trajectory(kitti_root / "poses" / "04.txt", "04")
    write_sequence(SimSpec(traj, 0, frames=slice(0, 51)), tmp_path, "04", previews=False)
    ratios = compare_sequences(kitti.load_sequence(tmp_path / "sequences" / "04"),
                               kitti.load_sequence(kitti_root / "sequences" / "04"))
    for key in ("orb_keypoints_ratio", "orb_track_ratio", "lidar_points_ratio", "far_returns_ratio"):
        assert 0.7 <= ratios[key] <= 1.4, (key, ratios[key])


def _ground_below(renderer, pose, frame: int) -> float:
    """Height of the sensor above the road 3-20 m ahead (least-squares plane of the returns there)."""
    p = renderer.lidar(pose, frame=frame)[:, :3]
    near = (p[:, 0] > 3) & (p[:, 0] < 20) & (np.abs(p[:, 1]) < 6) & (p[:, 2] < -1.0)
    A = np.c_[p[near, 0], p[near, 1], np.ones(int(near.sum()))]
    return -float(np.linalg.lstsq(A, p[near, 2], rcond=None)[0][2])


def test_a_drifting_revisit_keeps_the_sensor_on_its_road(loop):
    """A ground truth whose height drifts (KITTI 08: 6.5 m between the passes of one road) put the second pass
    above or below the one road surface the world lays there; levelled, the sensor rides 1.73 m above it."""
    from voloc.sim.trajectory import Trajectory, VELODYNE_HEIGHT, level_revisits

    poses = loop.map_from_velo.copy()
    poses[:, 2, 3] += 0.005 * loop.along_m                     # 2 m higher when the loop comes round
    drifted = Trajectory("drift", poses, loop.cam_from_velo.copy())
    levelled = level_revisits(drifted)
    assert levelled.levelled_m > 1.0
    frames = [30, 60, 440, 470]                                # both passes of the same stretch
    heights = {}
    for name, traj in (("drifted", drifted), ("levelled", levelled)):
        renderer = Renderer(build_world(3, traj), threads=1)
        heights[name] = [_ground_below(renderer, traj.map_from_velo[f], f) for f in frames]
    assert np.abs(np.array(heights["levelled"]) - VELODYNE_HEIGHT).max() < 0.15, heights
    assert np.abs(np.array(heights["drifted"]) - VELODYNE_HEIGHT).max() > 0.5, heights
