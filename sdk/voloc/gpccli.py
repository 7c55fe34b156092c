"""``voloc build-map SEQ_DIR --out MAP.vlmap``: cut a LiDAR sequence into sub-maps, compress them with the GPC
encoder, describe them with the aggregator and write the map file (:func:`voloc.mapbuild.build_map`)."""

from __future__ import annotations

import os
import sys
from pathlib import Path

from .mapbuild import DEFAULT_FEATURE_LEVELS, DEFAULT_XYZ_STEP, SubmapConfig, snap_features  # noqa: F401

DEFAULT_ENCODER = "gpc_encoder.int8.onnx"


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
    parser.add_argument("--encoder", metavar="PATH", help=f"GPC encoder ONNX file (default: {DEFAULT_ENCODER} from "
                                                          f"$VOLOC_MODELS or the shipped models)")
    parser.add_argument("--map-id", help="map id stored in the header (default: the sequence name)")
    parser.add_argument("--max-range", type=float, metavar="M",
                        help=f"with SEQ_DIR: drop LiDAR points farther than M from their scanner (default "
                             f"{SubmapConfig.max_range:g}; the shipped models were trained on sub-maps cut at 50)")
    parser.add_argument("--xyz-step", type=float, default=DEFAULT_XYZ_STEP, metavar="M",
                        help=f"coordinate quantization step in metres (default {DEFAULT_XYZ_STEP} = 1/32 m; "
                             "0 for box / 65535 = 0.6 mm)")
    parser.add_argument("--feature-levels", type=int, default=DEFAULT_FEATURE_LEVELS, metavar="N",
                        help=f"snap the GPC features (in [-1, 1]) to N uniform levels before storing (default "
                             f"{DEFAULT_FEATURE_LEVELS}, as trained; 0: the map file's 8-bit coding only)")
    parser.add_argument("--aggregator", metavar="PATH", help="aggregator ONNX file for the place descriptors "
                                                             "(default: the shipped fp32 models/aggregator.onnx)")
    parser.add_argument("--no-descriptors", action="store_true", help="store no descriptors (compression only)")
    parser.add_argument("--views", action="store_true", help="describe each sub-map by its camera view (what a "
                        "camera driving the map's route would triangulate of it: voloc.camview) instead of its "
                        "points; ~0.4 s more per sub-map")
    parser.add_argument("--force", action="store_true", help="overwrite an existing map file")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(func=_build_map)

    from .benchcli import bench_subparsers
    from .storagebench import register as register_storage

    register_storage(bench_subparsers(subparsers))


def default_encoder_path() -> Path:
    """The shipped GPC encoder, found by :func:`voloc.modelpaths.model_path` ($VOLOC_MODELS first)."""
    from .modelpaths import model_path

    return model_path(DEFAULT_ENCODER)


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


def _folder_config(folder: Path) -> dict | None:
    """How a sub-map folder was cut, from the DONE file that ``tools/export/make_submaps.py`` writes (None when
    there is none or it cannot be read), so that the map records it as a map cut from a sequence does."""
    import json

    try:
        config = json.loads((folder / "DONE").read_text()).get("config")
    except (OSError, ValueError, AttributeError):
        return None
    return config if isinstance(config, dict) else None


def _build_map(args) -> int:
    from .errors import ModelError, OutputExistsError
    from .gpc import GPCEncoder
    from .kitti import load_sequence
    from .mapbuild import build_map, submaps

    if (args.seq_dir is None) == (args.submaps is None):
        print("voloc: error: build-map needs exactly one of SEQ_DIR and --submaps DIR", file=sys.stderr)
        return 2
    if args.submaps is not None and (args.max_range is not None or args.poses is not None):
        flag = "--max-range" if args.max_range is not None else "--poses"
        print(f"voloc: error: {flag} applies to SEQ_DIR (the sub-maps in --submaps DIR are cut already)",
              file=sys.stderr)
        return 2
    if args.views and args.no_descriptors:
        print("voloc: error: --views describes the sub-maps; it has no use with --no-descriptors", file=sys.stderr)
        return 2
    try:
        config = SubmapConfig() if args.max_range is None else SubmapConfig(max_range=args.max_range)
    except ValueError as exc:
        print(f"voloc: error: --max-range: {exc}", file=sys.stderr)
        return 2
    import numpy as np

    from .mapfile import DEFAULT_BOX_SIZE, _xyz_step

    try:   # checked before the sub-maps are encoded, not when the file is written at the end
        _xyz_step(np.asarray(DEFAULT_BOX_SIZE, np.float64), args.xyz_step or None)
    except ValueError as exc:
        print(f"voloc: error: --xyz-step: {exc}", file=sys.stderr)
        return 2
    if not 0 <= args.feature_levels <= 256:
        print(f"voloc: error: --feature-levels must be 0..256 (the file codes features in 8 bits), got "
              f"{args.feature_levels}", file=sys.stderr)
        return 2
    out = Path(args.out)
    if out.exists() and not args.force:
        raise OutputExistsError(f"{out} exists (use --force to overwrite)")
    try:   # checked now: the file is written after all the work
        out.parent.mkdir(parents=True, exist_ok=True)
        problem = "is a folder" if out.is_dir() else None if os.access(out.parent, os.W_OK) else "not writable"
    except OSError as exc:
        problem = f"its folder cannot be made ({exc.strerror})"
    if problem:
        print(f"voloc: error: --out {out}: {problem}", file=sys.stderr)
        return 2
    encoder_path = Path(args.encoder) if args.encoder else default_encoder_path()
    if not encoder_path.is_file():
        raise ModelError(f"GPC encoder not found at {encoder_path}; pass --encoder PATH "
                         "(tools/export/export_gpc.py writes one)")
    encoder = GPCEncoder(encoder_path)
    aggregator = None
    if not args.no_descriptors:
        from .aggregate import Aggregator, default_aggregator_path

        aggregator = Aggregator(args.aggregator or default_aggregator_path(int8=False))
    views = None
    if args.views and aggregator is not None:
        from .camview import ViewConfig

        views = ViewConfig()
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
    meta = {"source": str(Path(args.seq_dir).resolve()) if args.seq_dir else None,   # found from any folder later
            "poses": str(Path(args.poses).resolve()) if args.poses else None,
            "submaps": str(Path(args.submaps).resolve()) if args.submaps else None,
            "submap_config": config.to_dict() if args.seq_dir else _folder_config(Path(args.submaps))}

    def on_submap(count: int) -> None:
        postfix(submaps=count)
        if args.submaps is not None:
            update(count, total)

    try:  # DatasetError (exit status 1) when no sub-map came out
        built = build_map(items, out, encoder, aggregator, map_id=args.map_id or name, xyz_step=args.xyz_step,
                          feature_levels=args.feature_levels, meta=meta, on_submap=on_submap,
                          views=views, on_view=lambda count: postfix(views=count))
    finally:
        close()
    report = built.report
    print(f"wrote {report.path}: {report.segments} sub-maps, {report.points} compressed points, "
          f"{report.bytes} bytes ({built.raw_bytes / max(report.bytes, 1):.0f}x smaller than float32 xyz of the "
          f"0.1 m sub-maps, {built.raw_points} points); encoding "
          f"{1e3 * built.encode_seconds / report.segments:.0f} ms per sub-map")
    for seg_id, reason in report.skipped:
        print(f"  skipped sub-map {seg_id}: {reason}", file=sys.stderr)
    return 0
