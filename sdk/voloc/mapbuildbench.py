"""``voloc bench mapbuild --json OUT [--plot PNG]``: the sub-map cutter's memory on a drive with loops.

The cutter (:mod:`voloc.mapbuild`) keeps a box open from its first reaching scan to its last, and with revisits
that can be a thousand scans later. Boxes waiting that long go to disk (``spill_after``); this benchmark cuts the
same drive twice, spilling (the default) and all in memory (after a short untimed warm-up cut), and writes

``drive``, ``scans``, ``boxes``, ``points_per_scan``
    the pose file (or the procedural loop), its scans and sub-map boxes, the synthetic points per scan;
``open_boxes_max``, ``in_reach_boxes_max``
    the most boxes open at once (after their first reaching scan and not yet complete) and the most that one scan
    reaches;
``identical``, ``submaps_sha256``
    whether both runs gave the same sub-maps to the bit (ids, centres and points), and their digest;
``spilled``, ``in_memory``
    each run's ``spill_after`` (None: in memory), ``seconds`` (wall time, under ``tracemalloc``),
    ``peak_traced_mb`` (the peak of the memory Python's allocators hold, numpy's arrays included, over the run:
    the scans and the cutter), ``on_disk_max`` (the most boxes waiting on disk) and ``curve`` (every 25 scans:
    scans done, traced MB, open boxes, boxes on disk).

The drive: ``--poses FILE`` (a KITTI pose file, revisits as recorded), else KITTI 00's when a KITTI data folder
is found (``$VOLOC_KITTI_ROOT``, or ``shared/data/kitti`` above the working folder), else a procedural 1.3-lap
loop. Its scans are synthetic (``--points`` per scan, :class:`SyntheticCity`: the road to 60 m around the car,
its density falling with range as a spinning LiDAR's, and the walls of a grid city fixed in the map), so the
benchmark needs no LiDAR data; its sub-maps hold ~200-330k voxels, as the twin of 00's do (190-320k).
"""

from __future__ import annotations

import hashlib
import shutil
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

from .argtypes import positive_int
from .atomic import write_json
from .mapbuild import SPILL_AFTER, SubmapConfig, box_centers, key_frames, reach_mask, reach_span, submaps_from_scans


class SyntheticCity:
    """Synthetic LiDAR scans of a drive, fixed in the map frame so that the scans of one place fill the same
    voxels, as a real street's do: two thirds of a scan's points fall on the road (to 60 m around the car, denser
    near it; the road's height is the nearest pose's road height, on a 4 m grid), the rest on the walls of a grid
    city (8 m high, on lines every ``block_m`` m)."""

    def __init__(self, map_from_velo: np.ndarray, block_m: float = 25.0, cell_m: float = 4.0):
        self.map_from_velo, self.block_m, self.cell_m = map_from_velo, block_m, cell_m
        xy, road = map_from_velo[:, :2, 3], map_from_velo[:, 2, 3] - SubmapConfig().sensor_height
        self.low = xy.min(axis=0) - 70.0
        shape = np.ceil((xy.max(axis=0) + 70.0 - self.low) / cell_m).astype(int) + 1
        cells = self.low + cell_m * np.stack(np.meshgrid(*map(np.arange, shape), indexing="ij"), -1).reshape(-1, 2)
        nearest = np.concatenate([np.argmin(((c[:, None] - xy[None]) ** 2).sum(-1), axis=1)
                                  for c in np.array_split(cells, max(1, len(cells) * len(xy) // 4_000_000))])
        self.road = road[nearest].reshape(shape)

    def scan(self, i: int, points: int) -> np.ndarray:
        """Scan ``i`` in its velodyne frame: (points, 4) float32, the same for the same ``i``."""
        pose = self.map_from_velo[i]
        rng = np.random.default_rng(i)
        r, theta = rng.uniform(3.0, 60.0, points), rng.uniform(0, 2 * np.pi, points)
        xy = pose[:2, 3] + np.c_[r * np.cos(theta), r * np.sin(theta)]
        walls = np.arange(points * 2 // 3, points)
        axis = rng.integers(0, 2, len(walls))
        xy[walls, axis] = np.round(xy[walls, axis] / self.block_m) * self.block_m + 0.05
        cell = np.clip(np.round((xy - self.low) / self.cell_m).astype(int), 0, np.array(self.road.shape) - 1)
        z = self.road[cell[:, 0], cell[:, 1]]
        z[walls] += rng.uniform(0.0, 8.0, len(walls))
        local = (np.c_[xy, z] - pose[:3, 3]) @ pose[:3, :3]  # into the velodyne frame
        return np.c_[local, np.zeros(points)].astype(np.float32)


def run_mapbuild_bench(map_from_velo: np.ndarray, points: int = 100_000, spill_after: int = SPILL_AFTER,
                       every: int = 25, progress=None) -> dict:
    """Cut the drive twice (spilling, then in memory) and measure each; see the module docstring."""
    config = SubmapConfig()
    sensors = map_from_velo[:, :3, 3]
    keys = key_frames(sensors, config.key_spacing)
    reach = reach_mask(sensors, box_centers(map_from_velo, keys, config), config)
    first, last = reach_span(reach)
    scan_ids = np.arange(len(reach))[:, None]
    open_boxes = ((scan_ids >= first) & (scan_ids < last)).sum(axis=1)  # after scan i, as the cutter holds them
    city = SyntheticCity(map_from_velo)
    for _ in submaps_from_scans(lambda i: city.scan(i, points), map_from_velo[:20], "warm-up", config):
        pass  # the first cut's one-time costs (imports, allocator) would count against the spilling run
    runs, digests = {}, {}
    tracing = tracemalloc.is_tracing()
    for name, spill in (("spilled", spill_after), ("in_memory", None)):
        curve = []
        folder = Path(tempfile.mkdtemp(prefix="voloc-bench-"))

        def step(done, total, curve=curve, folder=folder, offset=len(runs) * len(reach)):
            if done % every == 0 or done == total:
                curve.append([done, round(tracemalloc.get_traced_memory()[0] / 1e6, 1), int(open_boxes[done - 1]),
                              sum(1 for _ in folder.rglob("box*.npz"))])
            if progress is not None:
                progress("cut sub-maps twice", offset + done, 2 * total)

        digest = hashlib.sha256()
        tracemalloc.start()
        tracemalloc.reset_peak()
        try:
            start = time.perf_counter()
            for segment, pts in submaps_from_scans(lambda i: city.scan(i, points), map_from_velo, "bench",
                                                   config, step, spill_after=spill, spill_dir=folder):
                digest.update(f"{segment.id} {segment.center}".encode() + pts.tobytes())
            seconds = time.perf_counter() - start
            peak = tracemalloc.get_traced_memory()[1]
        finally:
            if not tracing:
                tracemalloc.stop()
            shutil.rmtree(folder, ignore_errors=True)
        digests[name] = digest.hexdigest()
        runs[name] = {"spill_after": spill, "seconds": round(seconds, 2), "peak_traced_mb": round(peak / 1e6, 1),
                      "on_disk_max": max(c[3] for c in curve), "curve": curve}
    return {"scans": len(reach), "boxes": len(keys), "points_per_scan": points,
            "open_boxes_max": int(open_boxes.max()), "in_reach_boxes_max": int(reach.sum(axis=1).max()),
            "identical": digests["spilled"] == digests["in_memory"], "submaps_sha256": digests["spilled"], **runs}


def plot_mapbuild(result: dict, path, title: str = "") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5))
    for name in ("in_memory", "spilled"):
        curve = np.array(result[name]["curve"], dtype=float)
        label = "all boxes in memory" if name == "in_memory" else f"spill after {result[name]['spill_after']} scans"
        ax.plot(curve[:, 0], curve[:, 1], label=f"{label} (peak {result[name]['peak_traced_mb']:g} MB)")
    ax.set_xlabel("scans cut")
    ax.set_ylabel("traced memory (MB)")
    boxes = ax.twinx()
    curve = np.array(result["in_memory"]["curve"], dtype=float)
    boxes.plot(curve[:, 0], curve[:, 2], ":", color="grey")
    boxes.plot(curve[:, 0], np.array(result["spilled"]["curve"], dtype=float)[:, 3], "--", color="grey", lw=0.8)
    boxes.set_ylabel("open boxes (dotted), of them on disk when spilling (dashed)", color="grey", fontsize=8)
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title(title or f"sub-map cutting: {result['scans']} scans, {result['boxes']} boxes, "
                          f"{result['points_per_scan']:,} points per scan")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _drive(pose_file):
    from .sim.cli import kitti_data_root
    from .sim.trajectory import kitti_twin_trajectory, procedural_loop

    if pose_file is None:
        root = kitti_data_root()
        if root is not None and (root / "poses" / "00.txt").is_file():
            pose_file = root / "poses" / "00.txt"
    if pose_file is None:
        return "procedural loop (seed 0, 1.3 laps of 600 m)", procedural_loop(0).map_from_velo
    return str(pose_file), kitti_twin_trajectory(pose_file, level=False).map_from_velo


# ---------------------------------------------------------------------------------------------------- the CLI


def register(subparsers) -> None:
    from .benchcli import bench_subparsers

    p = bench_subparsers(subparsers).add_parser(
        "mapbuild", help="memory of the sub-map cutter on a drive with loops, spilling and not",
        description="Cut a looping drive into sub-maps twice (boxes waiting for a revisit spilled to disk, and "
                    "all in memory) with synthetic scans, and report time, peak memory and whether the sub-maps "
                    "are the same. Default drive: KITTI 00's poses where a KITTI data folder is found, else a "
                    "procedural loop.")
    p.add_argument("--json", required=True, metavar="OUT")
    p.add_argument("--plot", metavar="PNG", help="memory and open boxes over the scans")
    p.add_argument("--poses", metavar="FILE", help="KITTI pose file of the drive (default: KITTI 00's)")
    p.add_argument("--points", type=positive_int, default=100_000, metavar="N", help="points per scan (100000)")
    p.add_argument("--limit", type=positive_int, metavar="N", help="only the first N scans")
    p.add_argument("--spill-after", type=positive_int, default=SPILL_AFTER, metavar="SCANS",
                   help=f"spill a box whose next pass is more than SCANS scans away (default {SPILL_AFTER})")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=_cli)


def _cli(args) -> int:
    drive, map_from_velo = _drive(args.poses)
    if args.limit:
        map_from_velo = map_from_velo[:args.limit]
    from .demo import optional_progress

    progress, close = optional_progress(not args.no_progress)
    try:
        result = run_mapbuild_bench(map_from_velo, args.points, args.spill_after, progress=progress)
    finally:
        close()
    result = {"drive": drive, **result}
    write_json(args.json, result)
    if args.plot:
        plot_mapbuild(result, args.plot)
    print(f"{drive}: {result['scans']} scans, {result['boxes']} boxes, up to {result['open_boxes_max']} open at "
          f"once, {result['in_reach_boxes_max']} in reach of one scan")
    for name in ("spilled", "in_memory"):
        run = result[name]
        print(f"  {name:<10} peak {run['peak_traced_mb']:>8.1f} MB  {run['seconds']:>7.1f} s")
    print(f"  same sub-maps: {'yes' if result['identical'] else 'NO'}", file=sys.stdout if result["identical"]
          else sys.stderr)
    return 0 if result["identical"] else 1
