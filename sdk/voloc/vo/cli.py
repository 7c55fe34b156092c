"""``voloc eval-vo`` (the VO on a KITTI-layout sequence against its ground truth) and ``voloc bench qpc``."""

from __future__ import annotations

import os
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from ..argtypes import positive_float, whole_number_at_least
from ..atomic import write_json
from ..benchcli import bench_subparsers
from .tracker import PRESETS


def register(subparsers) -> None:
    p = subparsers.add_parser("eval-vo", help="run the VO on a KITTI-layout sequence, compare with ground truth")
    p.add_argument("seq_dir", metavar="SEQ_DIR", help="sequence folder (image_0/, calib.txt)")
    p.add_argument("--poses", required=True, help="KITTI pose file (its first len(sequence) poses are used)")
    p.add_argument("--json", required=True, metavar="OUT", help="write the metrics here")
    p.add_argument("--plot", metavar="PNG", help="trajectory vs ground truth, top view")
    p.add_argument("--frames", type=whole_number_at_least(2), help="only the first N frames (N >= 2: the VO needs two)")
    p.add_argument("--preset", default="kitti", choices=sorted(PRESETS), help="VO preset (default kitti)")
    p.add_argument("--camera-height", type=positive_float, default=1.65, help="camera height above the road, m")
    p.add_argument("--tum", metavar="FILE", help="also write the trajectory (TUM format)")
    p.add_argument("--ply", metavar="FILE", help="also write the map points (PLY)")
    p.set_defaults(func=_eval_vo)

    q = bench_subparsers(subparsers).add_parser("qpc", help="QPC refine: points before/after and time")
    q.add_argument("--json", required=True, metavar="OUT")
    q.add_argument("--png", metavar="PNG", help="plot (default: OUT with .png)")
    q.add_argument("--points", type=int, default=20000, help="size of the synthetic cloud timed (default 20000)")
    q.add_argument("--repeat", type=int, default=11, help="timed calls (after one untimed warm-up call)")
    q.add_argument("--seq", metavar="SEQ_DIR", help="also run the VO on this sequence and report its QPCs")
    q.set_defaults(func=_bench_qpc)


def _eval_vo(args) -> int:
    import cv2

    from ..kitti import load_sequence
    from .evaluate import evaluate_trajectory, plot_trajectory
    from .io import export_tum_ply
    from .tracker import VisualOdometry, config_from_preset

    cv2.setNumThreads(1)  # fps is single-threaded; Ceres is set to one thread in the bundle adjustment
    seq = load_sequence(args.seq_dir, poses=args.poses)
    n = len(seq) if args.frames is None else min(len(seq), args.frames)
    config = config_from_preset(args.preset, camera_height_m=args.camera_height)
    vo = VisualOdometry(seq.calib.K, config)
    seconds = cpu_seconds = 0.0
    for i in range(n):
        image = seq.image(i)  # reading the PNG is not timed
        t0, c0 = time.perf_counter(), time.process_time()
        vo.track(image)
        seconds += time.perf_counter() - t0
        cpu_seconds += time.process_time() - c0
    t0, c0 = time.perf_counter(), time.process_time()
    result = vo.result()
    seconds += time.perf_counter() - t0
    cpu_seconds += time.process_time() - c0
    metrics = evaluate_trajectory(result.world_from_cam, seq.poses[:n], result.valid)
    metrics["fps"] = n / seconds if seconds > 0 else None
    out = {k: metrics[k] for k in ("frames", "tracked_fraction", "path_length_m", "ate_rmse_m", "ate_percent",
                                   "scale_error_percent", "drift_percent", "fps")}
    out["details"] = {"sequence": seq.name, "sim3_scale": metrics.get("sim3_scale"),
                      "keyframes": int(len(result.keyframes)), "map_points": int(len(result.points)),
                      "segments": result.info.get("segments"),
                      "status_counts": {s.name: int(sum(1 for x in result.status if x is s))
                                        for s in set(result.status)},
                      "fps_cpu": n / cpu_seconds if cpu_seconds > 0 else None,
                      "fps_note": "single-threaded (cv2.setNumThreads(1), Ceres 1 thread), image reading excluded; "
                                  "fps is wall-clock, fps_cpu from the process's CPU time (less sensitive to a "
                                  "busy machine)",
                      "load_average_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
                      "config": config.to_dict()}
    write_json(args.json, out)
    if args.plot:
        plot_trajectory(result.world_from_cam, seq.poses[:n], args.plot, title=f"KITTI {seq.name}: VO vs ground truth")
    if args.tum or args.ply:
        export_tum_ply(result, args.tum or Path(args.json).with_suffix(".tum"),
                       args.ply or Path(args.json).with_suffix(".ply"),
                       timestamps=seq.times[:n] if seq.times is not None else None)

    def fmt(v, spec):
        return "n/a" if v is None else format(v, spec)

    print(f"{seq.name}: {n} frames, tracked {out['tracked_fraction']:.3f}, path {out['path_length_m']:.1f} m, "
          f"ATE {fmt(out['ate_rmse_m'], '.3f')} m ({fmt(out['ate_percent'], '.2f')} %), "
          f"scale error {fmt(out['scale_error_percent'], '.2f')} %, drift {fmt(out['drift_percent'], '.2f')} %, "
          f"{fmt(out['fps'], '.1f')} fps")
    return 0


def synthetic_street_cloud(n: int, rng: np.random.Generator, outlier_fraction: float = 0.02) -> np.ndarray:
    """A VO-like sparse cloud in a 40 x 40 x 15 m box: road, two facades, poles, noise and far outliers."""
    n_out = int(n * outlier_fraction)
    n_in = n - n_out
    parts = []
    road = rng.uniform([-20, -6, 0], [20, 6, 0], (n_in // 3, 3))
    parts.append(road)
    for side in (-8.0, 8.0):
        wall = np.column_stack([rng.uniform(-20, 20, n_in // 4), np.full(n_in // 4, side),
                                rng.uniform(0, 10, n_in // 4)])
        parts.append(wall)
    rest = n_in - sum(len(p) for p in parts)
    poles = np.column_stack([rng.choice(np.arange(-18, 19, 6), rest) + rng.normal(0, 0.1, rest),
                             rng.choice([-6.5, 6.5], rest) + rng.normal(0, 0.1, rest), rng.uniform(0, 6, rest)])
    parts.append(poles)
    cloud = np.vstack(parts) + rng.normal(0, 0.05, (n_in, 3))
    cloud[:, 2] -= 5.65  # box centre 4 m above a camera 1.65 m above the road
    outliers = rng.uniform([-20, -20, -7.5], [20, 20, 7.5], (n_out, 3))
    return np.vstack([cloud, outliers])


def _bench_qpc(args) -> int:
    import cv2

    from ..neighbors import search_blocks
    from ..qpc import QPCConfig, chunk

    cv2.setNumThreads(1)  # OpenCV's own parallel loops off: the refine's threads are its kNN row blocks only

    config = QPCConfig()
    cloud = synthetic_street_cloud(args.points, np.random.default_rng(0))
    threads = search_blocks(len(cloud), config.threads)  # the default's kNN threads for this cloud
    configs = [replace(config, threads=threads)] + ([replace(config, threads=1)] if threads > 1 else [])
    timed = _time_refine(cloud, configs, args.repeat)  # the two take turns, call by call
    default, refined, stats = timed[0]
    one = timed[-1][0]
    report = {"synthetic": {"points_before": int(len(cloud)), "points_after": int(len(refined)),
                            "after_outliers": stats["after_outliers"], "after_densify": stats["after_densify"],
                            "threads": stats["knn_threads"], **default,
                            "one_thread": one,
                            "timing": "per call, after one untimed warm-up call of each, the default and the "
                                      "one-thread calls taking turns; threads: the kNN search's (the default, "
                                      "QPCConfig.threads=0: the cores this process may use), one_thread: "
                                      "the same with QPCConfig.threads=1; refine_ms: wall-clock median of the "
                                      "timed calls, refine_cpu_ms: the process's CPU time (all threads; less "
                                      "sensitive to other jobs on the machine), stage_ms: medians, "
                                      "page_faults_per_call: the process's minor page faults during a call, median "
                                      "(the returned cloud's own pages are most of them)"},
              "config": config.to_dict(), "target_refine_ms": 50.0,
              "target_note": "compared with synthetic.refine_ms (the default threads)", "qpcs": [],
              "machine": {"cpus": os.cpu_count(),
                          "load_average_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None}}
    shown = (cloud, refined, "synthetic street cloud")
    if args.seq:
        import cv2

        from ..kitti import load_sequence
        from .tracker import VisualOdometry

        cv2.setNumThreads(1)
        seq = load_sequence(args.seq)
        vo = VisualOdometry(seq.calib.K)
        for i in range(len(seq)):
            vo.track(seq.image(i))
        for q in chunk(vo.result(), config):
            report["qpcs"].append({"frames": list(q.frames), "points_before": q.raw_points,
                                   "points_after": int(len(q.points)), "refine_ms": q.refine_ms,
                                   "after_outliers": q.stats["after_outliers"]})
            if shown[2] == "synthetic street cloud":
                shown = (None, q.points, f"KITTI {seq.name} QPC, frames {q.frames[0]}-{q.frames[1]}")
    write_json(args.json, report)
    _plot_qpc(shown, args.png or str(Path(args.json).with_suffix(".png")))
    s = report["synthetic"]
    print(f"refine {s['points_before']} -> {s['points_after']} points in {s['refine_ms']:.1f} ms on {s['threads']} "
          f"thread(s) (min {s['refine_ms_min']:.1f}, CPU {s['refine_cpu_ms']:.1f}; outliers "
          f"{s['stage_ms']['outlier_ms']:.1f}, densify {s['stage_ms']['densify_ms']:.1f}, "
          f"voxel {s['stage_ms']['voxel_ms']:.1f} ms); one thread {s['one_thread']['refine_ms']:.1f} ms "
          f"(min {s['one_thread']['refine_ms_min']:.1f}); {len(report['qpcs'])} QPCs from the sequence")
    return 0


def _time_refine(cloud: np.ndarray, configs: list, repeat: int) -> list[tuple[dict, np.ndarray, dict]]:
    """Median timings of ``refine(cloud, config)`` for each of ``configs`` over ``repeat`` calls each, after an
    untimed warm-up call of each (first-call costs: imports, the workspace growing, the kNN threads starting), and
    each one's last cloud and stats. The calls take turns (one of each config, ``repeat`` rounds), so that a burst
    of other load on the host falls on all of them alike and a side-by-side comparison stays fair."""
    from ..qpc import refine

    for config in configs:
        refine(cloud, config)
    rec = [{"times": [], "cpu": [], "runs": [], "faults": [], "refined": None} for _ in configs]
    for _ in range(max(1, repeat)):
        for config, r in zip(configs, rec):
            f0 = _minor_faults()
            c0 = time.process_time()
            refined, stats = refine(cloud, config)
            r["cpu"].append((time.process_time() - c0) * 1e3)
            if f0 is not None:
                r["faults"].append(_minor_faults() - f0)
            r["times"].append(stats["refine_ms"])
            r["runs"].append(stats)
            r["refined"] = refined
    out = []
    for r in rec:
        stage = {k: float(np.median([s[k] for s in r["runs"]])) for k in ("outlier_ms", "densify_ms", "voxel_ms")}
        timings = {"refine_ms": float(np.median(r["times"])), "refine_ms_min": float(np.min(r["times"])),
                   "refine_cpu_ms": float(np.median(r["cpu"])), "refine_cpu_ms_min": float(np.min(r["cpu"])),
                   "stage_ms": stage, "repeat": len(r["times"]),
                   "page_faults_per_call": float(np.median(r["faults"])) if r["faults"] else None}
        out.append((timings, r["refined"], r["runs"][-1]))
    return out


def _minor_faults() -> int | None:
    """The process's minor page faults so far (None where ``resource`` is missing: not a POSIX system)."""
    try:
        import resource
    except ImportError:
        return None
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt


def _plot_qpc(shown, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    before, after, title = shown
    cols = 2 if before is not None else 1
    fig, axes = plt.subplots(1, cols, figsize=(6 * cols, 6), squeeze=False)
    panels = ([("before refine", before)] if before is not None else []) + [("after refine", after)]
    for ax, (name, pts) in zip(axes[0], panels):
        ax.scatter(pts[:, 0], pts[:, 1], c=pts[:, 2], s=0.3, cmap="viridis")
        ax.set_title(f"{name}: {len(pts)} points")
        ax.set_aspect("equal")
        ax.set_xlim(-20, 20)
        ax.set_ylim(-20, 20)
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
