"""``voloc sim``: bad input refused up front with a typed error, interrupted runs that end promptly and clean up, short
drives that still get a city, and outputs written atomically."""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest

from voloc import kitti
from voloc.cli import main
from voloc.errors import DatasetError, OutputExistsError, SettingError
from voloc.sim import cli as sim_cli
from voloc.sim import twin as twin_mod
from voloc.sim.trajectory import from_kitti_poses, procedural_loop
from voloc.sim.twin import SimSpec, parse_frames, write_sequence
from voloc.sim.world import MIN_ROAD_M, build_world


def _straight_poses(length_m: float, n: int) -> np.ndarray:
    """KITTI camera poses of a straight drive of ``length_m`` metres (camera z is forward)."""
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 2, 3] = np.linspace(0.0, length_m, n)
    return poses


def _straight(length_m: float, n: int = 41, name: str = "straight"):
    return from_kitti_poses(_straight_poses(length_m, n), name)


def _incomplete(root) -> list:
    return sorted(p.name for p in root.glob(".*incomplete*")) if root.exists() else []


# ---- item: interrupted and failed runs end promptly, without leftovers


def _slow_frame(job):
    """Stands in for ``twin._render_frame`` in the pool's workers: one second per frame."""
    time.sleep(1.0)
    return job[0], {}


def _failing_frame(job):
    if job[0] == 1:
        raise RuntimeError("disk on fire")
    return _slow_frame(job)


def test_a_failing_worker_ends_the_run_at_once_and_leaves_nothing(tmp_path, monkeypatch):
    """40 one-second frames on 2 workers: waiting for the queued frames (pool.close + join) took 20 s."""
    pytest.importorskip("embreex")
    monkeypatch.setattr(twin_mod, "_render_frame", _failing_frame)
    t0 = time.perf_counter()
    with pytest.raises(RuntimeError, match="disk on fire"):
        write_sequence(SimSpec(_straight(40.0), 0), tmp_path, "s", workers=2, previews=False)
    assert time.perf_counter() - t0 < 10.0
    assert _incomplete(tmp_path) == [] and not (tmp_path / "sequences" / "s").exists()


def test_an_interrupt_in_the_parent_ends_the_run_at_once_and_leaves_nothing(tmp_path, monkeypatch):
    pytest.importorskip("embreex")
    monkeypatch.setattr(twin_mod, "_render_frame", _slow_frame)

    def interrupt(done, total):
        raise KeyboardInterrupt

    t0 = time.perf_counter()
    with pytest.raises(KeyboardInterrupt):
        write_sequence(SimSpec(_straight(40.0), 0), tmp_path, "s", workers=2, previews=False, progress=interrupt)
    assert time.perf_counter() - t0 < 10.0
    assert _incomplete(tmp_path) == [] and not (tmp_path / "sequences" / "s").exists()


def test_ctrl_c_to_the_process_group_ends_the_cli_run(tmp_path):
    """Ctrl-C in a terminal signals the parent and its workers: workers that died of it left the pool waiting for
    their frames for ever."""
    pytest.importorskip("embreex")
    poses = tmp_path / "p.txt"
    kitti.write_poses(poses, _straight_poses(40.0, 41))
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "voloc.cli", "sim", "twin", "00", "--poses", str(poses),
                             "--out", str(out), "--workers", "2"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        deadline = time.monotonic() + 60
        while not list(out.glob(".00.incomplete-*/sequences/00/image_0/*.png")):
            assert proc.poll() is None and time.monotonic() < deadline, "the run ended before its first frame"
            time.sleep(0.05)
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 130 and "interrupted" in err, err
    assert _incomplete(out) == [] and not (out / "sequences" / "00").exists()


def test_the_leftovers_of_a_killed_run_are_removed_by_the_next(tmp_path, monkeypatch):
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()
    dead = tmp_path / f".s.incomplete-{gone.pid}"
    alive = tmp_path / f".s.incomplete-{os.getppid()}"   # a run still going: left alone
    other = tmp_path / f".t.incomplete-{gone.pid}"      # another sequence's: left alone
    for folder in (dead, alive, other):
        (folder / "sequences").mkdir(parents=True)

    def no_world(seed, traj):
        raise RuntimeError("stop after the sweep")

    monkeypatch.setattr(twin_mod, "build_world", no_world)
    with pytest.raises(RuntimeError, match="stop after the sweep"):
        write_sequence(SimSpec(_straight(40.0), 0), tmp_path, "s", workers=1, previews=False)
    assert _incomplete(tmp_path) == sorted([alive.name, other.name])


# ---- item: short drives get a world


@pytest.mark.parametrize("length_m", [5.1, 12.0, 30.0])
def test_a_short_drive_gets_a_road_and_a_city_around_it(length_m):
    pytest.importorskip("scipy")
    traj = _straight(length_m, n=11)
    world = build_world(0, traj)
    cl = world.centerline
    assert cl.s[-1] >= MIN_ROAD_M - 1.0
    assert world.counts["buildings"] > 0 and world.counts["trees"] > 0, world.counts
    # The road runs on straight beyond both ends of the drive, and the drive is on it.
    forward = traj.positions[-1, :2] - traj.positions[0, :2]
    forward /= np.linalg.norm(forward)
    along = (cl.xy - traj.positions[0, :2]) @ forward
    extra = (MIN_ROAD_M - length_m) / 2
    assert along.min() == pytest.approx(-extra, abs=1.0) and along.max() == pytest.approx(length_m + extra, abs=1.0)
    road, _, _ = world.surface.sample(traj.positions[:, :2])
    assert road.min() > 0.99


def test_a_long_enough_drive_keeps_its_road_as_long_as_the_drive():
    pytest.importorskip("scipy")
    world = build_world(0, _straight(150.0, n=151))
    assert world.centerline.s[-1] == pytest.approx(150.0, abs=1.0)   # longer than MIN_ROAD_M: as it was


# ---- item: empty outputs and bad values refused before anything is written


def _twin_args(poses, out, *extra):
    return ["sim", "twin", "00", "--poses", str(poses), "--out", str(out), "--workers", "1", *extra]


@pytest.fixture
def short_poses(tmp_path):
    path = tmp_path / "short.txt"
    kitti.write_poses(path, _straight_poses(5.0, 6))
    return path


@pytest.mark.parametrize("extra, words", [
    (["--frames", "50:60"], ["--frames 50:60", "6 poses"]),
    (["--frames", "6:"], ["--frames 6:", "6 poses"]),
    (["--no-camera", "--no-lidar"], ["--no-camera", "--no-lidar"]),
    (["--frames", "10"], ["--frames", "'10'"]),
    (["--frames", "a:b"], ["--frames", "'a:b'"]),
    (["--seed", "-1"], ["--seed", "-1"]),
])
def test_twin_refuses_bad_options_before_writing_anything(tmp_path, short_poses, capsys, extra, words):
    out = tmp_path / "out"
    assert main(_twin_args(short_poses, out, *extra)) == 2   # a SettingError: a usage error
    err = capsys.readouterr().err
    assert "Traceback" not in err and all(w in err for w in words), err
    assert not out.exists()


def test_twin_refuses_an_empty_pose_file(tmp_path, capsys):
    empty = tmp_path / "empty.txt"
    empty.write_text("")
    out = tmp_path / "out"
    assert main(_twin_args(empty, out)) == 1
    err = capsys.readouterr().err
    assert str(empty) in err and "no poses" in err, err
    assert not out.exists()


@pytest.mark.parametrize("extra, option", [
    (["--seed", "-1"], "--seed"),
    (["--length", "0"], "--length"),
    (["--laps", "0"], "--laps"),
    (["--length", "nan"], "--length"),
    (["--length", "0.5"], "--length"),
])
def test_loop_refuses_bad_options_before_writing_anything(tmp_path, capsys, extra, option):
    out = tmp_path / "out"
    assert main(["sim", "loop", "--out", str(out), *extra]) == 2   # a SettingError: a usage error
    err = capsys.readouterr().err
    assert option in err and "Traceback" not in err, err
    assert not out.exists()


def test_the_api_refuses_seeds_that_do_not_reproduce_a_world():
    with pytest.raises(SettingError, match="--seed"):
        procedural_loop(None)   # was a random loop named 'loopNone'
    with pytest.raises(SettingError, match="--seed"):
        procedural_loop(1.5)
    with pytest.raises(SettingError, match="--seed"):
        build_world(-1, _straight(40.0))
    with pytest.raises(SettingError, match="--length") as info:
        procedural_loop(0, length_m=0.0)
    assert not isinstance(info.value, DatasetError)   # an option out of range: no dataset is involved
    with pytest.raises(DatasetError, match="no poses"):
        build_world(0, from_kitti_poses(np.zeros((0, 4, 4)), "empty"))
    for text in ("10", "a:b", "1:2:3"):
        with pytest.raises(SettingError, match="--frames"):
            parse_frames(text)
    assert parse_frames("3:") == slice(3, None) and parse_frames(":7") == slice(None, 7)


def test_bench_refuses_zero_frames(tmp_path, capsys):
    result = tmp_path / "bench.json"
    assert main(["sim", "bench", "--frames", "0", "--json", str(result)]) == 2
    assert "--frames" in capsys.readouterr().err
    assert not result.exists()


def test_compare_real_refuses_zero_frames(tmp_path, kitti_root, capsys):
    seq = kitti_root / "sequences" / "04"
    result = tmp_path / "ratios.json"
    assert main(["sim", "compare-real", str(seq), str(seq), "--frames", "0", "--json", str(result)]) == 2
    assert "--frames" in capsys.readouterr().err
    assert not result.exists()


# ---- item: the existing output named, the progress bar closed, OpenCV's threads restored, JSON written atomically


def test_an_existing_pose_file_is_the_path_named(tmp_path):
    pose_file = tmp_path / "poses" / "s.txt"
    pose_file.parent.mkdir()
    pose_file.write_text("")
    with pytest.raises(OutputExistsError) as exc:
        write_sequence(SimSpec(_straight(40.0), 0), tmp_path, "s", workers=1, previews=False)
    assert str(pose_file) in str(exc.value) and "sequences" not in str(exc.value)


def test_the_progress_bar_is_closed_when_the_run_fails(tmp_path, short_poses, monkeypatch, capsys):
    bars = []

    class Bar:
        closed = False

        def update(self, n):
            pass

        def close(self):
            self.closed = True

    def make_bar(total, desc):
        bars.append(Bar())
        return bars[-1]

    monkeypatch.setattr(sim_cli, "_progress_bar", make_bar)
    (tmp_path / "out" / "sequences" / "00").mkdir(parents=True)
    assert main(_twin_args(short_poses, tmp_path / "out")) == 1
    assert "already exists" in capsys.readouterr().err
    assert len(bars) == 1 and bars[0].closed


def test_a_single_process_run_leaves_opencv_threads_as_they_were(tmp_path):
    pytest.importorskip("embreex")
    before = cv2.getNumThreads()
    try:
        cv2.setNumThreads(2)
        write_sequence(SimSpec(_straight(40.0), 0, frames=slice(0, 1), lidar=False), tmp_path, "s", workers=1,
                       previews=False)
        assert cv2.getNumThreads() == 2
    finally:
        cv2.setNumThreads(before)


def test_json_results_are_written_atomically(tmp_path, monkeypatch):
    """A failed write (a full disk at fsync) keeps the old file whole and leaves no temporary file."""
    path = tmp_path / "result.json"
    path.write_text('{"old": 1}\n')

    def full_disk(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", full_disk)
    with pytest.raises(OSError):
        sim_cli._write_json(path, {"new": 2})
    monkeypatch.undo()
    assert json.loads(path.read_text()) == {"old": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["result.json"]
    sim_cli._write_json(path, {"new": 2})
    assert path.read_text() == json.dumps({"new": 2}, indent=2) + "\n"
