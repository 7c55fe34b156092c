"""``voloc bench bandwidth --json OUT [--plot PNG]``: what one query costs on the wire, and what a map weighs.

For every query window of a camera drive (40 m of travel every 20 m, as the client makes them), the bytes of:

- ``descriptor_int8_bytes`` / ``descriptor_f32_bytes``: the descriptor request body as ``VOLocClient`` sends it
  (``voloc.wire.encode_descriptor_request``, top_k 5, no prior);
- ``qpc_bytes``: the compressed query-cloud request body (``voloc.wire.encode_qpc_request`` of the GPC-encoded,
  map-grid-snapped QPC, with the camera's heading and path and the free-space raster, as ``VOLocClient`` sends it);
- ``jpeg_window_bytes``: the alternative of sending the pictures: the window's camera frames as JPEG, quality 90;
- ``lidar_query_bytes``: the window's LiDAR cut like a sub-map (``voloc.mapbuild.window_cloud``, 0.1 m voxels)
  as float32 xyz, the Retriever-style LiDAR query;

and per map ``map_bytes`` (the ``.vlmap`` file) and ``raw_map_bytes`` (its sub-maps as float32 xyz). The JSON
holds the median of each per-query figure at the top level, the mean / median / max under ``per_query``, the
paper's query sizes beside them, and the targets (descriptor body <= 300 B, compressed QPC <= 30 KB).

The default drive is the demo world (``voloc demo``'s loop, rendered and mapped into the cache on first use),
so the benchmark runs on a fresh machine; ``--seq SEQ_DIR --map MAP`` measures another (``--lidar`` where the
LiDAR of the drive lives in another folder, e.g. the LiDAR twin of 07).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Callable

import numpy as np

from .atomic import write_json
from .argtypes import positive_int
from .errors import SettingError

# The paper's query sizes (Table: data size per query), in MB.
PAPER_QUERY_MB = {"DSO": 2.89, "VINS-Mono": 0.26, "ORB-SLAM3": 0.03, "LiDAR": 14.22}
TARGETS = {"descriptor_int8_bytes": 300, "qpc_bytes": 30_000}
QUERY_KEYS = ("descriptor_int8_bytes", "descriptor_f32_bytes", "qpc_bytes", "jpeg_window_bytes",
              "lidar_query_bytes")
JPEG_QUALITY = 90
TOP_K = 5


def jpeg_bytes(image: np.ndarray, quality: int = JPEG_QUALITY) -> int:
    """Size of one frame as a JPEG of the given quality (OpenCV's encoder)."""
    import cv2

    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError("OpenCV could not JPEG-encode the frame")
    return int(buf.size)


def run_bandwidth(seq_dir=None, map_path=None, *, lidar_dir=None, poses=None, vo_cache=None,
                  limit: int | None = None, progress: Callable[[str, int, int], None] | None = None) -> dict:
    """Measure the bytes per query and per map (see the module docstring); returns the JSON-ready dict.

    ``seq_dir`` and ``map_path`` default to the demo world and its map (built with the shipped models when not
    cached); ``lidar_dir`` defaults to ``seq_dir`` (it needs ``velodyne/``); ``limit`` keeps the first N queries.
    ``progress(stage, done, total)`` reports the slow steps."""
    from . import wire
    from .aggregate import PlaceEncoder, map_grid
    from .kitti import load_sequence
    from .mapbuild import window_cloud
    from .mapfile import MapFile
    from .recallcli import query_windows

    if seq_dir is None:
        from .demo import DEMO_LAPS, DEMO_LOOP_M, DEMO_SEED, demo_map, render_world

        seq_dir, _, _ = render_world(DEMO_SEED, DEMO_LOOP_M, DEMO_LAPS, progress)
        if map_path is None:
            map_path, _, _ = demo_map(load_sequence(seq_dir), progress)
    from .errors import DatasetError

    if map_path is None:
        raise DatasetError("a map of the same place is needed with a sequence (--map, from voloc build-map)", seq_dir)
    seq_dir, map_path = Path(seq_dir), Path(map_path)

    # 1. The query windows of the drive, through our VO (the client's stages before the GPC).
    t0 = time.perf_counter()
    seq, _, qpcs, truth = query_windows(seq_dir, poses, vo_cache)
    vo_s = time.perf_counter() - t0
    if limit is not None:
        if limit < 1:
            raise SettingError(f"limit must be >= 1 query window, got {limit}")
        qpcs, truth = qpcs[:limit], truth[:limit]
    if not qpcs:
        raise DatasetError("the VO made no query windows from the drive", seq_dir)
    lidar = load_sequence(lidar_dir or seq_dir)
    if not lidar.velodyne_paths:
        raise DatasetError("no LiDAR scans (velodyne/) for the LiDAR-query baseline; pass --lidar", lidar.seq_dir)

    # 2. Per window, every way of asking, encoded as it would be sent.
    with MapFile.open(map_path) as m:   # queries snapped to the map's own grid, as the client snaps them
        encoder = PlaceEncoder(grid=map_grid(m.header))
    frame_jpeg: dict[int, int] = {}
    rows = {k: [] for k in QUERY_KEYS}
    points = []
    for n, (q, centre) in enumerate(zip(qpcs, truth)):
        compressed = encoder.compress(q.points)
        points.append(len(compressed))
        descriptor = encoder.aggregator.describe(compressed[:, :3], compressed[:, 3:])
        frames = range(q.frames[0], q.frames[1] + 1)
        for i in frames:
            if i not in frame_jpeg:
                frame_jpeg[i] = jpeg_bytes(seq.image(i))
        cloud = window_cloud(lidar.scan, lidar.map_from_velo, frames, centre)
        rows["descriptor_int8_bytes"].append(len(wire.encode_descriptor_request(descriptor, TOP_K, dtype="int8")))
        rows["descriptor_f32_bytes"].append(len(wire.encode_descriptor_request(descriptor, TOP_K, dtype="float32")))
        heading = q.stats.get("heading_box_rad")   # as the client sends it: with heading, path and free space
        rows["qpc_bytes"].append(len(wire.encode_qpc_request(compressed, TOP_K, heading=heading, free=q.free,
                                                             path=None if heading is None else q.path)))
        rows["jpeg_window_bytes"].append(sum(frame_jpeg[i] for i in frames))
        rows["lidar_query_bytes"].append(12 * len(cloud))  # float32 x, y, z
        if progress:
            progress("queries", n + 1, len(qpcs))

    # 3. The map.
    with MapFile.open(map_path) as m:
        raw_points = (m.header.get("meta") or {}).get("raw_points") or {}
        segments = len(m)
    map_bytes = map_path.stat().st_size
    raw_map_bytes = 12 * sum(int(v) for v in raw_points.values()) if raw_points else None

    out = {k: int(np.median(v)) for k, v in rows.items()}
    out.update(map_bytes=int(map_bytes), raw_map_bytes=raw_map_bytes)
    out["per_query"] = {k: {"mean": float(np.mean(v)), "median": float(np.median(v)), "max": int(np.max(v)),
                            "min": int(np.min(v))} for k, v in rows.items()}
    out["queries"] = len(qpcs)
    out["map_segments"] = segments
    out["map_ratio"] = round(raw_map_bytes / map_bytes, 1) if raw_map_bytes else None
    out["paper_query_bytes"] = {k: int(v * 1e6) for k, v in PAPER_QUERY_MB.items()}
    out["targets"] = TARGETS
    out["meets_targets"] = {k: out["per_query"][k]["max"] <= v for k, v in TARGETS.items()}
    out["details"] = {
        "seq": str(seq_dir), "lidar": str(lidar.seq_dir), "map": str(map_path), "top_k": TOP_K,
        "jpeg_quality": JPEG_QUALITY, "frames_per_query_median": float(np.median([q.frames[1] - q.frames[0] + 1
                                                                                    for q in qpcs])),
        "compressed_points_median": float(np.median(points)), "gpc_encoder": encoder.gpc.path.name,
        "aggregator": encoder.aggregator.path.name, "vo_seconds": round(vo_s, 1),
        "notes": "top level: medians per query (request bodies as sent, voloc.wire); paper MB taken as 1e6 bytes; "
                 "meets_targets compares the largest query",
    }
    return out


def plot_bandwidth(result: dict, path, title: str | None = None) -> None:
    """Bar plot (log scale) of the bytes per query beside the paper's, and the map against its raw sub-maps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = ["descriptor\nint8", "descriptor\nfloat32", "compressed\nQPC", "JPEG\nwindow", "LiDAR\nquery"]
    ours = [result[k] for k in QUERY_KEYS]
    paper = list(result["paper_query_bytes"].items())
    fig, (ax, ax_map) = plt.subplots(1, 2, figsize=(11, 4.6), dpi=110, gridspec_kw={"width_ratios": [4, 1.3]})
    xs = np.arange(len(ours) + len(paper))
    bars = ax.bar(xs[:len(ours)], ours, color="tab:blue", label="voloc (median per query)")
    bars += ax.bar(xs[len(ours):], [v for _, v in paper], color="0.6", label="paper (per query)")
    for bar in bars:
        ax.text(bar.get_x() + bar.get_width() / 2, bar.get_height() * 1.15, _human(bar.get_height()),
                ha="center", va="bottom", fontsize=8)
    for key, limit in TARGETS.items():
        i = QUERY_KEYS.index(key)
        ax.plot([i - 0.45, i + 0.45], [limit, limit], "--", color="tab:red", lw=1)
    ax.plot([], [], "--", color="tab:red", lw=1, label="targets (300 B, 30 KB)")
    ax.set_xticks(xs, labels + [f"{name}\n(paper)" for name, _ in paper], fontsize=8)
    ax.set_yscale("log")
    ax.set_ylim(100, max(ours + [v for _, v in paper]) * 8)
    ax.set_ylabel("bytes per query")
    ax.grid(axis="y", alpha=0.3, which="both")
    ax.legend(fontsize=8, loc="upper left")
    ax.set_title(title or f"bytes per query ({result['queries']} queries)")
    sizes = [result["map_bytes"]] + ([result["raw_map_bytes"]] if result.get("raw_map_bytes") else [])
    map_bars = ax_map.bar(range(len(sizes)), sizes, color=["tab:blue", "0.6"][:len(sizes)])
    for bar in map_bars:
        ax_map.text(bar.get_x() + bar.get_width() / 2, bar.get_height() * 1.15, _human(bar.get_height()),
                    ha="center", va="bottom", fontsize=8)
    ax_map.set_xticks(range(len(sizes)), ["compressed\n.vlmap", "raw sub-maps\n(float32 xyz)"][:len(sizes)],
                      fontsize=8)
    ax_map.set_yscale("log")
    ax_map.set_ylim(min(sizes) / 3, max(sizes) * 8)
    ax_map.set_title(f"map ({result['map_segments']} sub-maps)")
    ax_map.grid(axis="y", alpha=0.3, which="both")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _human(n: float) -> str:
    for unit, scale in (("MB", 1e6), ("KB", 1e3)):
        if n >= scale:
            return f"{n / scale:.3g} {unit}"
    return f"{n:.0f} B"


# ---------------------------------------------------------------------------------------------------- the CLI


def register(subparsers) -> None:
    from .benchcli import bench_subparsers

    p = bench_subparsers(subparsers).add_parser(
        "bandwidth", help="bytes per query (descriptor, compressed QPC, JPEG, LiDAR) and per map",
        description="Bytes on the wire per query window of a camera drive, and the map's size, beside the "
                    "paper's query sizes. Default drive: the demo world (rendered and mapped into the cache on "
                    "first use).")
    p.add_argument("--json", required=True, metavar="OUT")
    p.add_argument("--plot", metavar="PNG", help="bar plot, log scale")
    p.add_argument("--seq", metavar="SEQ_DIR", help="camera sequence (image_0/, calib.txt, poses); default: the "
                                                    "demo world")
    p.add_argument("--map", metavar="MAP.vlmap", help="the map of the same place (needed with --seq)")
    p.add_argument("--lidar", metavar="SEQ_DIR", help="the drive's LiDAR (velodyne/) when not in SEQ_DIR")
    p.add_argument("--poses", metavar="FILE", help="pose file of the drive (default: SEQ_DIR/../../poses/XX.txt)")
    p.add_argument("--vo-cache", metavar="FILE.npz", help="reuse (or write) the VO run of the sequence")
    p.add_argument("--limit", type=positive_int, metavar="N", help="only the first N query windows")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=_cli)


def _cli(args) -> int:
    if args.seq and not args.map:
        print("voloc: error: --seq needs --map MAP.vlmap (build one with voloc build-map)", file=sys.stderr)
        return 2
    from .demo import optional_progress

    progress, close = optional_progress(not args.no_progress)
    try:
        result = run_bandwidth(args.seq, args.map, lidar_dir=args.lidar, poses=args.poses, vo_cache=args.vo_cache,
                               limit=args.limit, progress=progress)
    finally:
        close()
    write_json(args.json, result)
    if args.plot:
        plot_bandwidth(result, args.plot)
    print(f"{result['queries']} queries, median bytes per query:")
    for key in QUERY_KEYS:
        target = f"  (target <= {TARGETS[key]}, max {result['per_query'][key]['max']})" if key in TARGETS else ""
        print(f"  {key:<22} {result[key]:>12,}{target}")
    print("  paper: " + ", ".join(f"{k} {v / 1e6:g} MB" for k, v in result["paper_query_bytes"].items()))
    raw = (f" (raw sub-maps {result['raw_map_bytes']:,} bytes, {result['map_ratio']}x)"
           if result["raw_map_bytes"] else "")
    print(f"map: {result['map_bytes']:,} bytes for {result['map_segments']} sub-maps{raw}")
    return 0
