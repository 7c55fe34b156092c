"""``voloc sim ...``: generate KITTI twins and procedural loops, compare them with real data, benchmark."""

from __future__ import annotations

import os
from pathlib import Path

from ..atomic import write_json
from ..errors import DatasetError


def register(subparsers) -> None:
    sim = subparsers.add_parser("sim", help="synthetic KITTI-twin worlds (camera + LiDAR)")
    sub = sim.add_subparsers(dest="sim_command", metavar="SIM_COMMAND")
    sim.set_defaults(func=lambda args: sim.print_help() or 2)

    twin = sub.add_parser("twin", help="a city laid along a KITTI ground-truth trajectory, in the KITTI layout")
    twin.add_argument("sequence", help="KITTI sequence number, e.g. 07 (its poses/XX.txt gives the trajectory)")
    twin.add_argument("--poses", type=Path, help="pose file to use (default: poses/XX.txt of the KITTI data folder)")
    twin.add_argument("--recorded-heights", action="store_true",
                      help="keep the pose file's heights where the drive revisits a road at another height (the "
                      "twins made before 2026-12-17 session 15); default: bring the passes to one height")
    _common(twin)
    twin.set_defaults(func=_twin)

    loop = sub.add_parser("loop", help="a procedural road loop with a revisit (needs no data)")
    loop.add_argument("--length", type=float, default=600.0, help="loop length in metres (default 600)")
    loop.add_argument("--laps", type=float, default=1.3, help="laps driven (default 1.3: the start is revisited)")
    loop.add_argument("--name", default="loop", help="sequence name in the output layout (default 'loop')")
    _common(loop)
    loop.set_defaults(func=_loop)

    cmp_ = sub.add_parser("compare-real", help="realism ratios of a synthetic sequence against a real one")
    cmp_.add_argument("sim_seq", type=Path)
    cmp_.add_argument("real_seq", type=Path)
    cmp_.add_argument("--frames", type=int, default=None, help="compare only the first N frames")
    cmp_.add_argument("--json", type=Path, required=True, help="write the ratios here")
    cmp_.set_defaults(func=_compare)

    bench = sub.add_parser("bench", help="rendering + writing speed at KITTI size")
    bench.add_argument("--frames", type=int, default=40, help="frames to render (default 40)")
    bench.add_argument("--workers", type=int, default=None, help="worker processes (default: cores + 1)")
    bench.add_argument("--json", type=Path, required=True)
    bench.add_argument("--plot", type=Path, default=None, help="PNG of the per-frame stage times")
    bench.set_defaults(func=_bench)


def _common(p) -> None:
    p.add_argument("--frames", default=None, help="frame range START:STOP (default: all)")
    p.add_argument("--seed", type=int, default=0, help="world seed (default 0)")
    p.add_argument("--out", type=Path, required=True, help="output root: OUT/sequences/NAME, OUT/poses/NAME.txt")
    p.add_argument("--overwrite", action="store_true", help="replace an existing sequence")
    p.add_argument("--workers", type=int, default=None, help="worker processes (default: cores + 1)")
    p.add_argument("--no-lidar", action="store_true", help="camera only")
    p.add_argument("--no-camera", action="store_true", help="LiDAR only")


def kitti_data_root() -> Path | None:
    """The KITTI data folder: $VOLOC_KITTI_ROOT, else a ``shared/data/kitti`` beside or above the cwd."""
    env = os.environ.get("VOLOC_KITTI_ROOT")
    if env:
        return Path(env)
    here = Path.cwd().resolve()
    for base in [here, *here.parents]:
        for cand in (base / "shared" / "data" / "kitti", base / "data" / "kitti"):
            if (cand / "poses").is_dir():
                return cand
    return None


def _run(spec, args, name: str) -> int:
    from .twin import check_spec, write_sequence

    check_spec(spec)  # before the progress bar shows
    bar = _progress_bar(len(spec.frame_indices), f"sim {name}")
    try:
        summary = write_sequence(spec, args.out, name, overwrite=args.overwrite, workers=args.workers,
                                 progress=lambda done, total: bar.update(1))
    finally:
        bar.close()
    print(f"wrote {args.out / 'sequences' / name} ({summary['frames']} frames, {summary['frames_per_s']:.1f} frames/s, "
          f"world: {summary['world']['triangles']} triangles, {summary['world']['buildings']} buildings)")
    return 0


def _spec_from_args(args, traj):
    from .twin import SimSpec, parse_frames

    seq = getattr(args, "sequence", "04")
    return SimSpec(traj, args.seed, camera_sequence=seq if seq.isdigit() else "04", frames=parse_frames(args.frames),
                   lidar=not args.no_lidar, camera=not args.no_camera)


def _twin(args) -> int:
    from .trajectory import kitti_twin_trajectory

    seq = f"{int(args.sequence):02d}" if args.sequence.isdigit() else args.sequence
    args.sequence = seq
    pose_file = args.poses
    if pose_file is None:
        root = kitti_data_root()
        if root is None:
            raise DatasetError("no KITTI data folder found: pass --poses FILE or set VOLOC_KITTI_ROOT")
        pose_file = root / "poses" / f"{seq}.txt"
    traj = kitti_twin_trajectory(pose_file, seq, level=not args.recorded_heights)
    return _run(_spec_from_args(args, traj), args, seq)


def _loop(args) -> int:
    from .trajectory import procedural_loop

    traj = procedural_loop(args.seed, args.length, args.laps)
    return _run(_spec_from_args(args, traj), args, args.name)


def _compare(args) -> int:
    from ..kitti import load_sequence
    from .realism import compare_sequences

    result = compare_sequences(load_sequence(args.sim_seq), load_sequence(args.real_seq), frames=args.frames)
    _write_json(args.json, result)
    for key in ("orb_keypoints_ratio", "orb_track_ratio", "lidar_points_ratio", "far_returns_ratio"):
        print(f"{key:22s} {result[key]:.3f}")
    return 0


def _bench(args) -> int:
    from .bench import run_bench

    result = run_bench(frames=args.frames, workers=args.workers, plot=args.plot)
    _write_json(args.json, result)
    print(f"{result['frames_per_s']:.2f} frames/s with {result['workers']} workers; peak memory {result['peak_rss_mb']:.0f} MB")
    return 0


_write_json = write_json   # the folder made, the file written atomically


def _progress_bar(total: int, desc: str):
    try:
        from tqdm import tqdm

        return tqdm(total=total, desc=desc, unit="frame")
    except ImportError:  # pragma: no cover - tqdm comes with the sim extra
        class _Null:
            def update(self, n):
                pass

            def close(self):
                pass

        return _Null()
