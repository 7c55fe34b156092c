"""``voloc build-map SEQ_DIR --out MAP.vlmap``: cut a LiDAR sequence into sub-maps, compress them with the GPC
encoder and write the map file (descriptors stay empty until the aggregator stage fills them)."""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

DEFAULT_ENCODER = "gpc_encoder.int8.onnx"


# Storage defaults: features snapped to the 16 levels the shipped GPC was trained with, coordinates at 1/32 m
# (trained with 1/64 m noise; 1/32 m adds ~1 mm of chamfer on the twins of 07/10 and takes them from 346x /
# 278x to 399x / 3xx against float32 xyz of the 0.1 m sub-maps).
DEFAULT_XYZ_STEP = 0.03125
DEFAULT_FEATURE_LEVELS = 16


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "build-map", help="build a compressed .vlmap map from a KITTI-layout LiDAR sequence",
        description="Accumulate the scans in the map frame, cut 40 x 40 x 15 m sub-maps every 20 m of travel, "
                    "compress each with the GPC encoder and write a .vlmap file.")
    parser.add_argument("seq_dir", metavar="SEQ_DIR", nargs="?", help="sequence folder (velodyne/, calib.txt; poses "
                                                                        "from ../../poses/XX.txt unless --poses)")
    parser.add_argument("--submaps", metavar="DIR", help="instead of SEQ_DIR: a folder of ready sub-maps (*.npz with "
                                                         "points relative to the box centre, center, frame, "
                                                         "sequence; segment id = file stem)")
    parser.add_argument("--out", required=True, metavar="MAP.vlmap", help="map file to write")
    parser.add_argument("--poses", metavar="FILE", help="KITTI pose file (world_from_cam0 per frame)")
    parser.add_argument("--encoder", metavar="PATH", help=f"GPC encoder ONNX file (default: $VOLOC_MODELS or the "
                                                          f"repository's models/ folder, {DEFAULT_ENCODER})")
    parser.add_argument("--map-id", help="map id stored in the header (default: the sequence name)")
    parser.add_argument("--xyz-step", type=float, default=DEFAULT_XYZ_STEP, metavar="M",
                        help=f"coordinate quantization step in metres (default {DEFAULT_XYZ_STEP} = 1/32 m; "
                             "0 for box / 65535 = 0.6 mm)")
    parser.add_argument("--feature-levels", type=int, default=DEFAULT_FEATURE_LEVELS, metavar="N",
                        help=f"snap the GPC features (in [-1, 1]) to N uniform levels before storing (default "
                             f"{DEFAULT_FEATURE_LEVELS}, as trained; 0: the map file's 8-bit coding only)")
    parser.add_argument("--force", action="store_true", help="overwrite an existing map file")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(func=_build_map)

    from .benchcli import bench_subparsers
    from .storagebench import register as register_storage

    register_storage(bench_subparsers(subparsers))


def default_encoder_path() -> Path:
    """Where the shipped encoder is looked for: ``$VOLOC_MODELS``, then ``models/`` of the repository."""
    folders = [Path(os.environ["VOLOC_MODELS"])] if os.environ.get("VOLOC_MODELS") else []
    folders.append(Path(__file__).resolve().parents[2] / "models")
    for folder in folders:
        if (folder / DEFAULT_ENCODER).is_file():
            return folder / DEFAULT_ENCODER
    return folders[0] / DEFAULT_ENCODER


def snap_features(features, levels: int):
    """Features in [-1, 1] (the encoder's tanh) snapped to ``levels`` uniform values, ends included."""
    import numpy as np

    step = 2.0 / (levels - 1)
    return (np.round((np.clip(features, -1.0, 1.0) + 1.0) / step) * step - 1.0).astype(np.float32)


def _progress_bar(total: int, enabled: bool, unit: str = "scan"):
    """A tqdm bar where tqdm is installed and progress is wanted, else a no-op; returns (update, close)."""
    if enabled:
        try:
            from tqdm import tqdm
        except ImportError:
            tqdm = None
        if tqdm is not None:
            bar = tqdm(total=total, unit=unit, desc="build-map", file=sys.stderr)
            state = {"done": 0}

            def update(done: int, _total: int) -> None:
                bar.update(done - state["done"])
                state["done"] = done

            return update, bar.close, bar.set_postfix
    return (lambda done, total: None), (lambda: None), (lambda **kw: None)


def _build_map(args) -> int:
    import numpy as np

    from .errors import ModelError, OutputExistsError
    from .gpc import GPCEncoder
    from .kitti import load_sequence
    from .mapbuild import SubmapConfig, submaps
    from .mapfile import write_map

    if (args.seq_dir is None) == (args.submaps is None):
        print("voloc: error: build-map needs exactly one of SEQ_DIR and --submaps DIR", file=sys.stderr)
        return 2
    out = Path(args.out)
    if out.exists() and not args.force:
        raise OutputExistsError(f"{out} exists (use --force to overwrite)")
    encoder_path = Path(args.encoder) if args.encoder else default_encoder_path()
    if not encoder_path.is_file():
        raise ModelError(f"GPC encoder not found at {encoder_path}; pass --encoder PATH "
                         "(tools/export/export_gpc.py writes one)")
    encoder = GPCEncoder(encoder_path)
    config = SubmapConfig()
    if args.submaps is not None:
        from .storagebench import submap_folder

        n_files = len(list(Path(args.submaps).glob("*.npz")))
        items, total, name = submap_folder(args.submaps), n_files, Path(args.submaps).name
        update, close, postfix = _progress_bar(total, not args.no_progress, unit="sub-map")
    else:
        seq = load_sequence(args.seq_dir, poses=args.poses)
        name = seq.name
        update, close, postfix = _progress_bar(len(seq), not args.no_progress)
        items = submaps(seq, config, progress=update)
    segments, compressed, raw_points = [], [], []
    t_encode = 0.0
    try:
        for segment, points in items:
            t0 = time.perf_counter()
            xyz, features = encoder.encode(points)
            t_encode += time.perf_counter() - t0
            if args.feature_levels > 1:
                features = snap_features(features, args.feature_levels)
            segments.append(segment)
            compressed.append(np.concatenate([xyz, features], axis=1))
            raw_points.append(int(len(points)))
            postfix(submaps=len(segments))
            if args.submaps is not None:
                update(len(segments), total)
    finally:
        close()
    if not segments:
        print(f"voloc: error: no sub-maps in {args.seq_dir or args.submaps}", file=sys.stderr)
        return 1
    order = sorted(range(len(segments)), key=lambda i: segments[i].id)
    segments = [segments[i] for i in order]
    compressed = [compressed[i] for i in order]
    raw_points = [raw_points[i] for i in order]
    meta = {"source": str(args.seq_dir) if args.seq_dir else None, "poses": str(args.poses) if args.poses else None,
            "submaps": str(Path(args.submaps).resolve()) if args.submaps else None,
            "submap_config": config.to_dict() if args.seq_dir else None,
            "feature_levels": args.feature_levels or None,
            "raw_points": dict(zip([str(s.id) for s in segments], raw_points)),
            "encode_seconds": round(t_encode, 3)}
    models = {"gpc_encoder": {"file": encoder_path.name, "sha256": encoder.sha256}}
    report = write_map(out, segments, compressed, map_id=args.map_id or name, models=models, meta=meta,
                       xyz_step=args.xyz_step or None, point_order="sorted")
    raw_bytes = 12 * sum(raw_points)
    print(f"wrote {report.path}: {report.segments} sub-maps, {report.points} compressed points, "
          f"{report.bytes} bytes ({raw_bytes / max(report.bytes, 1):.0f}x smaller than float32 xyz of the "
          f"0.1 m sub-maps, {sum(raw_points)} points); encoding {1e3 * t_encode / len(segments):.0f} ms per sub-map")
    for seg_id, reason in report.skipped:
        print(f"  skipped sub-map {seg_id}: {reason}", file=sys.stderr)
    return 0
