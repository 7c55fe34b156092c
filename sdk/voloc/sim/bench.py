"""``voloc sim bench``: frames per second of camera + LiDAR rendering and writing at KITTI size."""

from __future__ import annotations

import os
import platform
import resource
import tempfile
import time
from pathlib import Path

import numpy as np

from .trajectory import kitti_twin_trajectory, procedural_loop
from .twin import SimSpec, write_sequence


def run_bench(frames: int = 40, workers: int | None = None, plot: Path | None = None, seed: int = 0) -> dict:
    """Render ``frames`` frames of the twin of KITTI 07 (a procedural loop when no pose file is found) into a
    temporary folder and time it. Memory is the peak resident size of the parent plus each worker. SettingError
    for fewer than 1 frame."""
    from ..errors import SettingError
    from .cli import kitti_data_root

    if isinstance(frames, bool) or not isinstance(frames, (int, np.integer)) or frames < 1:
        raise SettingError(f"--frames must be a whole number >= 1, got {frames!r}")
    root = kitti_data_root()
    pose_file = root / "poses" / "07.txt" if root else None
    if pose_file is not None and pose_file.is_file():
        traj, source = kitti_twin_trajectory(pose_file, "07"), "KITTI 07 twin"
    else:
        traj, source = procedural_loop(seed), "procedural loop"
    spec = SimSpec(traj, seed, camera_sequence="07", frames=slice(100, 100 + frames))
    with tempfile.TemporaryDirectory(prefix="voloc-sim-bench-") as tmp:
        t0 = time.perf_counter()
        summary = write_sequence(spec, tmp, "bench", workers=workers, previews=False)
        total = time.perf_counter() - t0
    parent_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    child_mb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    n_workers = summary["workers"]
    result = {
        "frames_per_s": summary["frames_per_s"],
        "frames": summary["frames"],
        "workers": n_workers,
        "source": source,
        "image_size": [1226, 370],
        "lidar_rays_per_scan": 64 * 2000,
        "world_build_s": summary["world_s"],
        "total_s_including_world": total,
        "per_frame_s": summary["per_frame_s"],
        "peak_rss_mb": parent_mb + (child_mb * n_workers if n_workers > 1 else 0.0),
        "peak_rss_parent_mb": parent_mb,
        "peak_rss_worker_mb": child_mb,
        "projected_07_minutes": 1101 / max(summary["frames_per_s"], 1e-9) / 60,
        "cpu_count": os.cpu_count(),
        "machine": platform.machine(),
    }
    if plot is not None:
        _plot(result, Path(plot))
    return result


def _plot(result: dict, path: Path) -> None:
    from ..errors import require

    require("matplotlib", "sim")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    stages = result["per_frame_s"]
    fig, ax = plt.subplots(figsize=(6, 3.5))
    names = list(stages)
    ax.barh(names, [1000 * stages[k] for k in names], color="tab:blue")
    ax.set_xlabel("ms per frame, one worker")
    ax.set_title(f"sim bench: {result['frames_per_s']:.2f} frames/s with {result['workers']} workers "
                 f"({result['source']})", fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
