"""``voloc demo``: the whole pipeline on a small synthetic world, as far as it is built.

Today: generate a procedural road loop with a revisit (cached after the first run), show what the simulator
made (world content, camera and LiDAR statistics, preview PNGs) and run the visual odometry on the drive
(ATE and metric-scale error against the simulator's ground truth). Each later capability (map building,
localisation online and offline) adds a stage here.
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable


log = logging.getLogger("voloc.demo")

DEMO_SEED = 7
DEMO_LOOP_M = 300.0
DEMO_LAPS = 1.25


def cache_dir() -> Path:
    """``$VOLOC_CACHE`` or ``~/.cache/voloc``."""
    return Path(os.environ.get("VOLOC_CACHE") or Path.home() / ".cache" / "voloc")


@dataclass
class DemoReport:
    rows: list[tuple[str, str]]
    files: list[Path]
    summary: dict


def run_demo(out_dir: Path, *, seed: int = DEMO_SEED, loop_m: float = DEMO_LOOP_M, laps: float = DEMO_LAPS,
             progress: Callable[[str, int, int], None] | None = None) -> DemoReport:
    """Run the demo, writing its PNGs and ``demo.json`` into ``out_dir``. ``progress(stage, done, total)``."""
    from .kitti import load_sequence
    from .sim.realism import lidar_stats, orb_stats
    from .sim.trajectory import procedural_loop
    from .sim.twin import SimSpec, write_sequence

    out_dir.mkdir(parents=True, exist_ok=True)
    world_root = cache_dir() / "demo" / f"loop-{seed}-{int(loop_m)}m-{laps:g}laps"
    traj = procedural_loop(seed, loop_m, laps)
    seq_dir = world_root / "sequences" / "loop"
    t0 = time.perf_counter()
    if not (seq_dir / "sim.json").is_file():
        log.info("rendering the demo world into %s", world_root)
        write_sequence(SimSpec(traj, seed), world_root, "loop", overwrite=True,
                       progress=(lambda d, n: progress("render world", d, n)) if progress else None)
        cached = False
    else:
        cached = True
    sim_s = time.perf_counter() - t0
    seq = load_sequence(seq_dir)
    meta = json.loads((seq_dir / "sim.json").read_text())

    sample = range(min(len(seq), 20))  # consecutive frames: the track ratio compares neighbours
    cam = orb_stats((seq.image(i) for i in sample), seq.calib.K)
    lid = lidar_stats(seq.scan(i) for i in sample)

    from .vo import evaluate as vo_eval
    from .vo import run_vo

    n_vo = len(seq)
    images = [seq.image(i) for i in range(n_vo)]
    t0 = time.perf_counter()
    vo_progress = (lambda index, status: progress("visual odometry", index + 1, n_vo)) if progress else None
    result = run_vo(images, seq.calib.K, progress=vo_progress)
    vo_s = time.perf_counter() - t0
    metrics = vo_eval.evaluate_trajectory(result.world_from_cam, seq.poses[:n_vo])
    files = [seq_dir / "preview_map.png", seq_dir / "preview_camera.png", seq_dir / "preview_lidar.png"]
    traj_png = out_dir / "demo_vo_trajectory.png"
    vo_eval.plot_trajectory(result.world_from_cam, seq.poses[:n_vo], traj_png,
                            title=f"demo loop (seed {seed}): VO vs ground truth")
    files.append(traj_png)

    c = meta["world"]
    rows = [
        ("world", f"{loop_m:.0f} m loop x {laps:g} laps, seed {seed}" + (" (cached)" if cached else f" (rendered in {sim_s:.0f} s)")),
        ("content", f"{c['buildings']} buildings, {c['trees']} trees, {c['poles']} poles, {c['signs']} signs, "
                    f"{c['cars']} parked cars, {c['walls'] + c['fences'] + c['hedges']} walls/fences/hedges"),
        ("frames", f"{len(seq)} camera frames {seq.image_size[0]}x{seq.image_size[1]} + {len(seq.velodyne_paths)} LiDAR scans"),
        ("camera", f"{cam['median_keypoints']:.0f} ORB keypoints per frame, {100 * cam['track_ratio']:.0f}% of matches "
                   "consistent with the essential matrix"),
        ("lidar", f"{lid['median_points']:.0f} points per scan, {100 * lid['far_returns_fraction']:.1f}% beyond 40 m"),
        ("visual odometry", f"{n_vo} frames at {n_vo / vo_s:.1f} fps, tracked {100 * metrics['tracked_fraction']:.0f}%, "
                            f"ATE {metrics['ate_rmse_m']:.2f} m ({metrics['ate_percent']:.2f}% of "
                            f"{metrics['path_length_m']:.0f} m), scale error {metrics['scale_error_percent']:.1f}%"),
    ]
    summary = {"seed": seed, "world_cache": str(world_root), "world": c, "camera": cam, "lidar": lid,
               "vo": {k: v for k, v in metrics.items() if not isinstance(v, dict)}}
    (out_dir / "demo.json").write_text(json.dumps(summary, indent=2, default=float) + "\n")
    files.append(out_dir / "demo.json")
    return DemoReport(rows, files, summary)


def register(subparsers) -> None:
    p = subparsers.add_parser("demo", help="run the pipeline on a small synthetic world and show the results")
    p.add_argument("--out", type=Path, default=Path("voloc-demo"), help="folder for the PNGs and demo.json")
    p.add_argument("--seed", type=int, default=DEMO_SEED, help=f"world seed (default {DEMO_SEED})")
    p.set_defaults(func=_cli)


def _cli(args) -> int:
    from tqdm import tqdm

    bars: dict[str, tqdm] = {}

    def progress(stage, done, total):
        bar = bars.get(stage)
        if bar is None:
            bar = bars[stage] = tqdm(total=total, desc=stage, unit="frame")
        bar.n = done
        bar.refresh()
        if done >= total:
            bar.close()

    report = run_demo(args.out, seed=args.seed, progress=progress)
    for bar in bars.values():
        bar.close()
    width = max(len(k) for k, _ in report.rows)
    print()
    for key, value in report.rows:
        print(f"  {key:<{width}}  {value}")
    print("\nfiles:")
    for f in report.files:
        print(f"  {f}")
    return 0
