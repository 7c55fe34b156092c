"""Write a synthetic sequence in the KITTI odometry layout: ``OUT/sequences/NAME/...`` and ``OUT/poses/NAME.txt``.

The sequence is rendered into a hidden temporary folder beside the output and moved into place only when
complete, so an interrupted run never leaves a half-written sequence behind. Frames are rendered by worker
processes (each builds its own ray-casting scene); every frame's randomness is seeded by (seed, frame), so
the files are byte-identical for the same seed and trajectory whatever the number of workers.
"""

from __future__ import annotations

import json
import logging
import multiprocessing as mp
import os
import shutil
import signal
import time
from dataclasses import dataclass, field
from glob import escape as glob_escape
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from .. import __version__
from ..errors import OutputExistsError, SettingError
from ..kitti import Calib, frame_paths, write_sequence_meta
from .trajectory import Trajectory, check_seed, kitti_camera
from .world import World, build_world

log = logging.getLogger("voloc.sim")

FRAME_PERIOD_S = 0.1  # KITTI records at 10 Hz


@dataclass
class SimSpec:
    """Everything a synthetic sequence depends on."""

    trajectory: Trajectory
    seed: int
    camera_sequence: str = "04"  # which KITTI camera group (intrinsics, image size) to imitate
    frames: slice = field(default_factory=lambda: slice(None))
    lidar: bool = True
    camera: bool = True

    @property
    def frame_indices(self) -> range:
        return range(*self.frames.indices(len(self.trajectory)))


def parse_frames(text: str | None) -> slice:
    """'0:500' -> slice(0, 500); '100:' -> slice(100, None); None -> everything. SettingError for anything else."""
    if not text:
        return slice(None)
    parts = text.split(":")
    try:
        if len(parts) != 2:
            raise ValueError
        start, stop = (int(p) if p.strip() else None for p in parts)
    except ValueError:
        raise SettingError(f"--frames must look like START:STOP with whole numbers (e.g. 0:500 or 100:), "
                           f"got {text!r}") from None
    return slice(start, stop)


def _frames_text(frames: slice) -> str:
    return ":".join("" if v is None else str(v) for v in (frames.start, frames.stop))


def check_spec(spec: SimSpec) -> None:
    """SettingError, naming the option, for a spec that would write an empty or unreproducible sequence: a seed
    that is not a whole number >= 0, neither camera nor LiDAR, or a frame range with no frame of the trajectory."""
    check_seed(spec.seed)
    if not (spec.camera or spec.lidar):
        raise SettingError("--no-camera and --no-lidar together leave nothing to render: drop one of them")
    if not len(spec.frame_indices):
        n = len(spec.trajectory)
        raise SettingError(f"--frames {_frames_text(spec.frames)} selects no frame of trajectory "
                           f"{spec.trajectory.name!r}, which has {n} poses (frames 0:{n})")


# Worker state: set in the parent before the pool forks (or rebuilt in a spawned worker).
_STATE: dict = {}


def _init_pool_worker(*args):
    # Ctrl-C reaches the whole process group: the parent handles it (and terminates the pool), so a worker
    # must not die of it mid-task, which would leave its task unfinished and the pool waiting for it forever.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _init_worker(*args)


def _init_worker(spec: SimSpec, world: World | None, tmp_root: str, name: str):
    from .render import Renderer

    if cv2.getNumThreads() != 1:  # a forked child inherits 1 from write_sequence; spawned ones start fresh
        cv2.setNumThreads(1)
    if world is None:
        world = build_world(spec.seed, spec.trajectory)
    _STATE.update(spec=spec, renderer=Renderer(world, threads=1), tmp_root=tmp_root, name=name)


def _render_frame(job: tuple[int, int]) -> tuple[int, dict]:
    out_index, src_index = job
    spec: SimSpec = _STATE["spec"]
    renderer = _STATE["renderer"]
    traj = spec.trajectory
    image_path, velo_path = frame_paths(_STATE["tmp_root"], _STATE["name"], out_index)
    timings = {}
    map_from_velo = traj.map_from_velo[src_index]
    if spec.camera:
        t0 = time.perf_counter()
        P0, size = kitti_camera(spec.camera_sequence)
        map_from_cam = map_from_velo @ np.linalg.inv(traj.cam_from_velo)
        image = renderer.camera(map_from_cam, P0[:, :3], size, frame=src_index)
        timings["camera_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        cv2.imwrite(str(image_path), image, [cv2.IMWRITE_PNG_COMPRESSION, 1])
        timings["write_s"] = time.perf_counter() - t0
    if spec.lidar:
        t0 = time.perf_counter()
        scan = renderer.lidar(map_from_velo, frame=src_index)
        timings["lidar_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        # The whole sequence folder is temporary until it is complete, so no per-file atomic write here.
        np.ascontiguousarray(scan, dtype="<f4").tofile(velo_path)
        timings["write_s"] = timings.get("write_s", 0.0) + time.perf_counter() - t0
    return out_index, timings


def write_sequence(
    spec: SimSpec,
    out_root: str | Path,
    name: str,
    *,
    overwrite: bool = False,
    workers: int | None = None,
    previews: bool = True,
    progress: Callable[[int, int], None] | None = None,
) -> dict:
    """Render ``spec`` into ``out_root/sequences/<name>`` and ``out_root/poses/<name>.txt``.

    Raises SettingError for a spec :func:`check_spec` refuses and OutputExistsError if the sequence (or its pose
    file) exists and ``overwrite`` is false, both before anything is written. Returns a summary dict (frames,
    seconds, frames_per_s, per-stage seconds per frame, world counts), also written to
    ``sequences/<name>/sim.json``. The temporary folders of earlier runs of ``name`` that were killed (their
    process is gone) are removed.
    """
    check_spec(spec)
    out_root = Path(out_root)
    seq_dir = out_root / "sequences" / name
    pose_file = out_root / "poses" / f"{name}.txt"
    existing = next((p for p in (seq_dir, pose_file) if p.exists()), None)
    if existing is not None and not overwrite:
        raise OutputExistsError(f"{existing} already exists (pass overwrite=True / --overwrite to replace it)")
    out_root.mkdir(parents=True, exist_ok=True)
    _remove_stale_incomplete(out_root, name)
    tmp_root = out_root / f".{name}.incomplete-{os.getpid()}"
    if tmp_root.exists():
        shutil.rmtree(tmp_root)
    started = time.perf_counter()
    try:
        t0 = time.perf_counter()
        world = build_world(spec.seed, spec.trajectory)
        world_s = time.perf_counter() - t0
        indices = list(spec.frame_indices)
        P0, size = kitti_camera(spec.camera_sequence)
        calib = Calib(P={"P0": P0}, Tr=spec.trajectory.cam_from_velo)
        write_sequence_meta(tmp_root, name, calib, np.arange(len(indices)) * FRAME_PERIOD_S,
                            spec.trajectory.kitti_poses[indices])
        if not spec.lidar:
            (tmp_root / "sequences" / name / "velodyne").rmdir()
        if not spec.camera:
            (tmp_root / "sequences" / name / "image_0").rmdir()
        timings = _render_all(spec, world, tmp_root, name, indices, workers, progress)
        meta = {
            "generator": f"voloc {__version__}",
            "trajectory": spec.trajectory.name,
            "seed": spec.seed,
            "camera_sequence": spec.camera_sequence,
            "image_size": list(size),
            "source_frames": [indices[0], indices[-1] + 1] if indices else [0, 0],
            "frames": len(indices),
            "world": world.counts,
            "levelled_revisits_m": round(spec.trajectory.levelled_m, 3),
            "note": "poses are those of the source trajectory's frames, in its map frame (not re-based); "
                    "levelled_revisits_m: the largest height change that brought its revisits to one height",
        }
        (tmp_root / "sequences" / name / "sim.json").write_text(json.dumps(meta, indent=2) + "\n")
        if previews and indices:
            from .preview import write_previews

            write_previews(world, spec, tmp_root / "sequences" / name, indices)
        # Move into place: the pose file first, the sequence folder last (its presence marks completion).
        if overwrite:
            shutil.rmtree(seq_dir, ignore_errors=True)
        pose_file.parent.mkdir(parents=True, exist_ok=True)
        os.replace(tmp_root / "poses" / f"{name}.txt", pose_file)
        seq_dir.parent.mkdir(parents=True, exist_ok=True)
        os.replace(tmp_root / "sequences" / name, seq_dir)
    finally:
        shutil.rmtree(tmp_root, ignore_errors=True)
    seconds = time.perf_counter() - started
    summary = {
        "frames": len(indices),
        "seconds": seconds,
        "world_s": world_s,
        "frames_per_s": len(indices) / max(timings["wall_s"], 1e-9) if indices else 0.0,
        "per_frame_s": {k: float(np.mean(v)) for k, v in timings.items() if k.endswith("_s") and isinstance(v, list)},
        "workers": timings["workers"],
        "world": world.counts,
    }
    return summary


def _pid_alive(pid: int) -> bool:
    if os.name != "posix":  # os.kill(pid, 0) would send CTRL_C_EVENT on Windows: assume it is alive
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # PermissionError: alive, another user's
        return True
    return True


def _remove_stale_incomplete(out_root: Path, name: str) -> None:
    """Remove ``.NAME.incomplete-PID`` folders left by runs that were killed (no process PID any more)."""
    prefix = f".{name}.incomplete-"
    for path in out_root.glob(f"{glob_escape(prefix)}*"):
        pid = path.name[len(prefix):]
        if pid.isdigit() and int(pid) != os.getpid() and not _pid_alive(int(pid)):
            log.info("removing %s, left by a run that was killed", path)
            shutil.rmtree(path, ignore_errors=True)


def _render_all(spec, world, tmp_root, name, indices, workers, progress) -> dict:
    # One worker more than cores: each worker idles between frames (handing results back, writing files),
    # and the spare one fills those gaps (5.0 -> 5.7 frames/s on 2 cores).
    workers = max(1, min(workers or (os.cpu_count() or 1) + 1, len(indices) or 1))
    jobs = list(enumerate(indices))
    per_stage: dict[str, list[float]] = {}
    t0 = time.perf_counter()
    threads = cv2.getNumThreads()  # _init_worker sets 1 in this process where it renders here: restored after
    pool = None
    finished = False
    try:
        if workers == 1 or len(jobs) < 4:
            _init_worker(spec, world, str(tmp_root), name)
            results = map(_render_frame, jobs)
        else:
            fork = "fork" in mp.get_all_start_methods()
            ctx = mp.get_context("fork" if fork else "spawn")
            world_arg = world if fork else None  # spawned workers rebuild it
            # Stop OpenCV's thread pool before forking: a child must not inherit a pool whose threads it lacks.
            cv2.setNumThreads(1)
            pool = ctx.Pool(workers, initializer=_init_pool_worker, initargs=(spec, world_arg, str(tmp_root), name))
            cv2.setNumThreads(threads)
            results = pool.imap_unordered(_render_frame, jobs, chunksize=1)
        for done, (_, timing) in enumerate(results, 1):
            for k, v in timing.items():
                per_stage.setdefault(k, []).append(v)
            if progress:
                progress(done, len(jobs))
        finished = True
    finally:
        # On any failure (a worker's exception, Ctrl-C, a failing progress callback) stop the workers now rather
        # than wait for every queued frame.
        if pool is not None:
            if finished:
                pool.close()
            else:
                pool.terminate()
            pool.join()
        cv2.setNumThreads(threads)
    per_stage_out: dict = dict(per_stage)
    per_stage_out["wall_s"] = time.perf_counter() - t0
    per_stage_out["workers"] = workers
    return per_stage_out
