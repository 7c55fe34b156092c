"""``voloc demo``: the whole product on a small synthetic world, from rendering to localization.

1. **world**: a procedural road loop driven 1.25 times (so the start is revisited), rendered as KITTI's grey
   camera and HDL-64E LiDAR would have seen it; cached under ``$VOLOC_CACHE/demo`` (or ``~/.cache/voloc``);
2. **map**: its LiDAR cut into sub-maps (``voloc.mapbuild.submaps``), compressed by the shipped GPC encoder and
   described by the shipped aggregator (``voloc.mapbuild.build_map``, the code of ``voloc build-map``); cached
   beside the world as ``map.vlmap``, rebuilt when the models change;
3. **server**: ``voloc.server`` on a free loopback port, in a thread (FastAPI + uvicorn, in the ``sim`` extra);
4. **localize**: the camera drive goes once through the visual odometry and the query-cloud windows; each
   window is localized by three :class:`voloc.client.VOLocClient` s: ``descriptor`` (256 B int8 sent),
   ``qpc`` (the compressed query cloud sent; the server aggregates) and ``offline`` (the map file downloaded from
   the server into a temporary cache and searched on the device);
5. **report**: Recall@1/@5 with the 25 m rule of ``voloc.recall``, bytes per query, map size, timings per stage,
   whether the offline answers equal the online ones, and a PNG of the trajectory with the query windows found
   (green) and missed (red) over the sub-map centres.

Without FastAPI/uvicorn the server stage is skipped with a message and only the offline mode runs (on the map
file itself). Library code: :func:`run_demo` returns a :class:`DemoReport`; ``voloc demo`` prints it.
"""

from __future__ import annotations

import contextlib
import copy
import json
import logging
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from .atomic import write_json

log = logging.getLogger("voloc.demo")

DEMO_SEED = 7
DEMO_LOOP_M = 300.0
DEMO_LAPS = 1.25
MODES = ("descriptor", "qpc", "offline")
SESSION = "offline session"   # the offline results through a session's sequence filter (client.WindowSequence)
REPORTED = (*MODES, SESSION)   # the rows of the report, in order
STAGES = ("vo", "refine", "gpc", "aggregate", "request", "search")  # per query window, in pipeline order

Progress = Callable[[str, int, int], None]  # (stage, done, total)


def cache_dir() -> Path:
    """``$VOLOC_CACHE`` or ``~/.cache/voloc`` (the same root as the map cache)."""
    from .mapcache import default_cache_root

    return default_cache_root()


def demo_world_root(seed: int = DEMO_SEED, loop_m: float = DEMO_LOOP_M, laps: float = DEMO_LAPS) -> Path:
    """Where the demo's world (KITTI layout: ``sequences/loop``, ``poses/loop.txt``) and its maps are cached."""
    return cache_dir() / "demo" / f"loop-{seed}-{loop_m:g}m-{laps:g}laps"   # (300.9 m is not the 300 m world)


@dataclass
class DemoReport:
    rows: list[tuple[str, str]]                  # what the demo made, key -> one line
    table: list[tuple[str, ...]]                 # one row per localization mode (header first)
    files: list[Path]
    summary: dict = field(default_factory=dict)  # also written to demo.json


# ------------------------------------------------------------------------------------------------------ stages


def render_world(seed: int, loop_m: float, laps: float, progress: Progress | None = None) -> tuple[Path, bool, float]:
    """The demo world's sequence folder, rendered (camera + LiDAR) unless cached: ``(seq_dir, cached, seconds)``."""
    from .sim.trajectory import procedural_loop
    from .sim.twin import SimSpec, write_sequence

    root = demo_world_root(seed, loop_m, laps)
    seq_dir = root / "sequences" / "loop"
    if (seq_dir / "sim.json").is_file():
        return seq_dir, True, 0.0
    log.info("rendering the demo world into %s", root)
    t0 = time.perf_counter()
    write_sequence(SimSpec(procedural_loop(seed, loop_m, laps), seed), root, "loop", overwrite=True,
                   progress=(lambda d, n: progress("render world", d, n)) if progress else None)
    return seq_dir, False, time.perf_counter() - t0


def demo_map(seq, progress: Progress | None = None, *, encoder_path=None,
             aggregator_path=None) -> tuple[Path, bool, float]:
    """The map of the demo world built with the shipped models (as ``voloc build-map SEQ_DIR``), cached beside
    the world as ``map.vlmap``; ``map.key`` records the hashes of the models and the settings it was built with,
    so other models rebuild it. Returns ``(map_path, cached, seconds)``."""
    from .aggregate import Aggregator, default_aggregator_path
    from .atomic import write_atomic
    from .gpc import GPCEncoder, file_sha256
    from .gpccli import default_encoder_path
    from .mapbuild import DEFAULT_FEATURE_LEVELS, DEFAULT_XYZ_STEP, SubmapConfig, build_map, submaps

    encoder_path = Path(encoder_path or default_encoder_path())
    aggregator_path = Path(aggregator_path or default_aggregator_path(int8=False))
    config = SubmapConfig()
    key = json.dumps({"gpc_encoder": file_sha256(encoder_path), "aggregator": file_sha256(aggregator_path),
                      "submaps": config.to_dict(), "xyz_step": DEFAULT_XYZ_STEP,
                      "feature_levels": DEFAULT_FEATURE_LEVELS}, sort_keys=True)
    root = Path(seq.seq_dir).parents[1]
    path, key_file = root / "map.vlmap", root / "map.key"
    if path.is_file() and key_file.is_file() and key_file.read_text() == key:
        return path, True, 0.0
    key_file.unlink(missing_ok=True)  # the key goes last: a map without it is rebuilt
    t0 = time.perf_counter()
    scans = (lambda d, n: progress("build map", d, n)) if progress else None
    build_map(submaps(seq, config, progress=scans), path, GPCEncoder(encoder_path), Aggregator(aggregator_path),
              map_id="demo-loop", meta={"source": str(seq.seq_dir), "submap_config": config.to_dict()})
    write_atomic(key_file, [key.encode()])
    return path, False, time.perf_counter() - t0


@contextlib.contextmanager
def serve_on_loopback(map_path: Path, aggregator=None, timeout_s: float = 30.0):
    """The voloc map server for ``map_path`` on a free 127.0.0.1 port in a background thread; yields its URL."""
    from .server import create_app, serve_in_thread

    with serve_in_thread(create_app([map_path], aggregator=aggregator), timeout_s, name="voloc-demo-server") as url:
        yield url


def server_available() -> str | None:
    """None when the server's dependencies import, else why not (with the install hint)."""
    try:
        import fastapi  # noqa: F401
        import uvicorn  # noqa: F401
    except ImportError as exc:
        return f"{exc.name} is not installed (pip install 'voloc[sim]' or 'voloc[server]')"
    return None


@dataclass
class Query:
    """One query window of the drive and each mode's answer."""

    frames: tuple[int, int]
    centre_frame: int
    results: dict = field(default_factory=dict)   # mode -> LocalizationResult


def localize_drive(seq, clients: dict, progress: Progress | None = None) -> tuple[list[Query], object, float]:
    """The drive through the VO and the query-cloud windows once (the client session's stages); every window is
    localized by each client (``VOLocClient.query``). Returns the queries, the VO result and the VO seconds."""
    from .client import WindowSequence
    from .qpc import QPCStream
    from .vo import VisualOdometry, config_from_preset

    first = next(iter(clients.values()))
    vo = VisualOdometry(seq.calib.K, config_from_preset(first.config.vo_preset,
                                                        camera_height_m=first.config.camera_height_m))
    stream = QPCStream(vo)
    queries: list[Query] = []
    vo_s = 0.0

    # what a session (VOLocClient.localize, .session) answers offline: the same results through its filter
    sequence = WindowSequence(clients["offline"].config.top_k) if "offline" in clients else None

    def localize(qpc, vo_ms: float) -> None:
        q = Query(tuple(qpc.frames), qpc.centre_frame)
        for mode, client in clients.items():
            result = client.query(qpc)
            result.timings = {"vo": vo_ms, **result.timings}
            q.results[mode] = result
        if sequence is not None:
            q.results[SESSION] = copy.copy(q.results["offline"])
            sequence.apply(q.results[SESSION], qpc)
        queries.append(q)

    n = len(seq)
    window_vo_ms = 0.0
    for i in range(n):
        image = seq.image(i)
        t0 = time.perf_counter()
        qpc = stream.add(image)
        dt = time.perf_counter() - t0
        vo_s += dt
        window_vo_ms += 1e3 * dt
        if qpc is not None:
            localize(qpc, window_vo_ms - qpc.refine_ms)
            window_vo_ms = 0.0
        if progress:
            progress("localize", i + 1, n)
    while (qpc := stream.flush()) is not None:   # the windows still owed, then the partial one
        localize(qpc, window_vo_ms)
        window_vo_ms = 0.0
    return queries, vo.result(), vo_s


# ------------------------------------------------------------------------------------------------------ report


def score_queries(queries: list[Query], map_path: Path, truth: np.ndarray) -> dict:
    """Per mode: Recall@1/@5 (25 m rule), per-query hits, bytes and stage timings (medians); agreement."""
    from .mapfile import MapFile
    from .recall import recall_at_k

    with MapFile.open(map_path) as m:
        centers = np.array([s.center for s in m.segments], np.float64)
        row_of = {s.id: i for i, s in enumerate(m.segments)}
    out: dict = {}
    modes = [mode for mode in REPORTED if queries and mode in queries[0].results]
    for mode in modes:
        results = [q.results[mode] for q in queries]
        k = min(min(len(r.top_k) for r in results), 5)
        ranking = np.array([[row_of[c.segment_id] for c in r.top_k[:k]] for r in results])
        rec = recall_at_k(centers, None, truth, None, max_k=k, ranking=ranking)
        seen = {s for r in results for s in r.timings}
        stages = [s for s in STAGES if s in seen] + sorted(seen - set(STAGES))
        out[mode] = {
            "recall_at_1": rec["recall_at_1"], "recall_at_5": rec["recall_at_5"] if k >= 5 else None,
            "n_queries": rec["n_queries"], "n_skipped": rec["n_skipped"], "hit_at_1": rec["hit_at_1"],
            "bytes_sent_median": float(np.median([r.bytes_sent for r in results])),
            "bytes_sent_max": int(max(r.bytes_sent for r in results)),
            "bytes_received_median": float(np.median([r.bytes_received for r in results])),
            "timings_ms_median": {s: float(np.median([r.timings[s] for r in results if s in r.timings]))
                                  for s in stages},
            "top1": [r.segment_id for r in results],
        }
    if "offline" in out and "qpc" in out:
        # both verify the descriptor's shortlist against the map's points (voloc.verify): on the device offline,
        # on the server for a compressed query cloud; the same cloud must give the same answer
        ids = {mode: [[c.segment_id for c in q.results[mode].top_k] for q in queries] for mode in ("offline", "qpc")}
        same = [a == b for a, b in zip(ids["offline"], ids["qpc"])]
        out["offline_equals_qpc_top_k"] = f"{sum(same)}/{len(same)}"
    if "qpc" in out and "descriptor" in out:
        same = [q.results["qpc"].segment_id == q.results["descriptor"].segment_id for q in queries]
        out["qpc_equals_descriptor_top_1"] = f"{sum(same)}/{len(same)}"
    return out


def plot_hits(path: Path, map_centers: np.ndarray, trajectory_xy: np.ndarray, truth: np.ndarray,
              found: np.ndarray | None, hits: list[bool], title: str) -> None:
    """Top view of the map frame: the drive, the sub-map centres, each query window's true position in green
    (found at rank 1 within 25 m) or red (missed, with a line to the place it was matched to)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 7), dpi=110)
    ax.plot(trajectory_xy[:, 0], trajectory_xy[:, 1], "-", color="0.6", lw=1, label="drive (ground truth)")
    ax.scatter(map_centers[:, 0], map_centers[:, 1], marker="s", s=60, facecolors="none", edgecolors="tab:blue",
               label=f"sub-map centres ({len(map_centers)})")
    hits = np.asarray(hits, bool)
    if found is not None:
        for t, f, ok in zip(truth, found, hits):
            if not ok:
                ax.plot([t[0], f[0]], [t[1], f[1]], "-", color="tab:red", lw=0.8, alpha=0.7)
    ax.scatter(truth[hits, 0], truth[hits, 1], c="tab:green", s=36, zorder=3, label=f"query found ({hits.sum()})")
    ax.scatter(truth[~hits, 0], truth[~hits, 1], c="tab:red", s=36, zorder=3,
               label=f"query missed ({(~hits).sum()}), line to its match")
    ax.set_xlabel("x [m] (map frame)")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


# --------------------------------------------------------------------------------------------------- the demo


def run_demo(out_dir: Path, *, seed: int = DEMO_SEED, loop_m: float = DEMO_LOOP_M, laps: float = DEMO_LAPS,
             progress: Progress | None = None, server: bool = True) -> DemoReport:
    """Run the demo, writing its PNGs and ``demo.json`` into ``out_dir``. ``progress(stage, done, total)``;
    ``server=False`` skips the server and the online modes."""
    from .client import ClientConfig, VOLocClient
    from .kitti import load_sequence
    from .mapfile import MapFile
    from .qpc import QPCConfig
    from .sim.realism import lidar_stats, orb_stats
    from .vo import evaluate as vo_eval

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}

    # 1. The world (camera + LiDAR), rendered once.
    seq_dir, world_cached, timings["render_s"] = render_world(seed, loop_m, laps, progress)
    seq = load_sequence(seq_dir)
    meta = json.loads((seq_dir / "sim.json").read_text())
    sample = range(min(len(seq), 20))  # consecutive frames: the track ratio compares neighbours
    cam = orb_stats((seq.image(i) for i in sample), seq.calib.K)
    lid = lidar_stats(seq.scan(i) for i in sample)

    # 2. Its compressed map, built once per set of models.
    map_path, map_cached, timings["map_build_s"] = demo_map(seq, progress)
    with MapFile.open(map_path) as m:
        centers = np.array([s.center for s in m.segments], np.float64)
        map_info = {"segments": len(m), "bytes": map_path.stat().st_size, "map_id": m.map_id,
                    "raw_bytes": 12 * sum(m.header["meta"]["raw_points"].values()),
                    "compressed_points": int(m.point_counts.sum())}

    # 3. The server on loopback, 4. the drive localized in every mode.
    why_no_server = server_available() if server else "not asked for (server=False)"
    with contextlib.ExitStack() as stack:
        clients = {}
        if why_no_server is None:
            from .aggregate import Aggregator

            t0 = time.perf_counter()
            url = stack.enter_context(serve_on_loopback(map_path, aggregator=Aggregator()))
            timings["server_start_s"] = time.perf_counter() - t0
            map_url = f"{url}/v1/maps/{map_info['map_id']}"
            for mode in ("descriptor", "qpc"):
                clients[mode] = stack.enter_context(VOLocClient(map_url, mode=mode, camera=seq.calib.K))
            downloads = stack.enter_context(tempfile.TemporaryDirectory(prefix="voloc-demo-cache-"))
            t0 = time.perf_counter()
            clients["offline"] = stack.enter_context(VOLocClient(map_url, mode="offline", camera=seq.calib.K,
                                                                 config=ClientConfig(cache_dir=downloads)))
            timings["map_download_s"] = time.perf_counter() - t0
        else:
            log.warning("map server skipped: %s", why_no_server)
            clients["offline"] = stack.enter_context(VOLocClient(map_path, mode="offline", camera=seq.calib.K))
        queries, vo_result, vo_s = localize_drive(seq, clients, progress)
    timings["vo_s"] = vo_s

    # 5. The figures.
    map_from_cam = np.linalg.inv(seq.calib.Tr) @ seq.poses
    above = np.array([0.0, 0.0, QPCConfig().box_centre_above_camera_m])
    truth = np.array([map_from_cam[q.centre_frame, :3, 3] + above for q in queries]).reshape(-1, 3)
    scores = score_queries(queries, map_path, truth) if queries else {}
    metrics = vo_eval.evaluate_trajectory(vo_result.world_from_cam, seq.poses[:len(vo_result)])

    files = [seq_dir / "preview_map.png", seq_dir / "preview_camera.png", seq_dir / "preview_lidar.png"]
    vo_png = out_dir / "demo_vo_trajectory.png"
    vo_eval.plot_trajectory(vo_result.world_from_cam, seq.poses[:len(vo_result)], vo_png,
                            title=f"demo loop (seed {seed}): VO vs ground truth")
    files.append(vo_png)
    main_mode = "descriptor" if "descriptor" in scores else "offline"
    if queries:
        hits_png = out_dir / "demo_localization.png"
        found = np.array([q.results[main_mode].position for q in queries], np.float64)
        plot_hits(hits_png, centers, map_from_cam[:, :2, 3], truth, found, scores[main_mode]["hit_at_1"],
                  title=f"demo loop: {len(queries)} query windows, {main_mode} mode, "
                        f"Recall@1 {scores[main_mode]['recall_at_1']:.0f}% (25 m)")
        files.append(hits_png)

    c = meta["world"]
    per_query = scores.get(main_mode, {}).get("timings_ms_median", {})
    rows = [
        ("world", f"{loop_m:.0f} m loop x {laps:g} laps, seed {seed}"
                  + (" (cached)" if world_cached else f" (rendered in {timings['render_s']:.0f} s)")),
        ("content", f"{c['buildings']} buildings, {c['trees']} trees, {c['poles']} poles, {c['signs']} signs, "
                    f"{c['cars']} parked cars, {c['walls'] + c['fences'] + c['hedges']} walls/fences/hedges"),
        ("frames", f"{len(seq)} camera frames {seq.image_size[0]}x{seq.image_size[1]} + "
                   f"{len(seq.velodyne_paths)} LiDAR scans"),
        ("camera", f"{cam['median_keypoints']:.0f} ORB keypoints per frame, {100 * cam['track_ratio']:.0f}% of "
                   "matches consistent with the essential matrix"),
        ("lidar", f"{lid['median_points']:.0f} points per scan, {100 * lid['far_returns_fraction']:.1f}% beyond 40 m"),
        ("map", f"{map_info['segments']} sub-maps, {map_info['bytes'] / 1e3:.1f} KB "
                f"({map_info['raw_bytes'] / max(map_info['bytes'], 1):.0f}x smaller than float32 xyz of the sub-maps, "
                f"{map_info['raw_bytes'] / 1e6:.1f} MB)"
                + (" (cached)" if map_cached else f", built in {timings['map_build_s']:.0f} s")),
        ("server", f"on loopback, up in {timings['server_start_s']:.1f} s; map downloaded for offline use in "
                   f"{timings['map_download_s']:.2f} s" if why_no_server is None else f"skipped: {why_no_server}"),
        ("visual odometry", f"{len(vo_result)} frames at {len(vo_result) / max(vo_s, 1e-9):.1f} fps (with the "
                            f"query windows), tracked {100 * metrics['tracked_fraction']:.0f}%, ATE "
                            f"{_fmt(metrics['ate_rmse_m'], '.2f')} m ({_fmt(metrics['ate_percent'], '.2f')}% of "
                            f"{metrics['path_length_m']:.0f} m), scale error "
                            f"{_fmt(metrics['scale_error_percent'], '.1f')}%"),
        ("per query", ", ".join(f"{'VO (its 20 m of frames)' if stage == 'vo' else stage} {ms:.1f} ms"
                                for stage, ms in per_query.items()) + f" ({main_mode} mode, median)"),
    ]
    if "offline_equals_qpc_top_k" in scores:
        rows.append(("offline = online", f"verified top-k identical offline and in qpc mode for "
                                         f"{scores['offline_equals_qpc_top_k']} windows; verified top-1 = the "
                                         f"descriptor's (descriptor mode) for {scores['qpc_equals_descriptor_top_1']}"))
    table = [("mode", "queries", "recall@1", "recall@5", "bytes sent / query", "bytes received / query")]
    for mode in REPORTED:
        if mode in scores:
            s = scores[mode]
            sent = (f"{s['bytes_sent_median']:.0f}" if mode not in ("offline", SESSION)
                    else f"0 (map {map_info['bytes'] / 1e3:.1f} KB once)")
            table.append((mode, str(s["n_queries"]), f"{s['recall_at_1']:.1f}%",
                          "-" if s["recall_at_5"] is None else f"{s['recall_at_5']:.1f}%", sent,
                          f"{s['bytes_received_median']:.0f}"))

    summary = {"seed": seed, "world_cache": str(seq_dir.parents[1]), "world": c, "camera": cam, "lidar": lid,
               "vo": {k: v for k, v in metrics.items() if not isinstance(v, dict)},
               "map": {**map_info, "path": str(map_path), "cached": map_cached},
               "server": why_no_server or "loopback", "queries": len(queries),
               "truth": truth.round(2).tolist(), "localization": scores,
               "timings_s": {k: round(v, 3) for k, v in timings.items()}, "world_cached": world_cached}
    write_json(out_dir / "demo.json", summary, default=float)
    files.append(out_dir / "demo.json")
    return DemoReport(rows, table, files, summary)


def _fmt(value, spec: str) -> str:
    return "n/a" if value is None else format(value, spec)


# ---------------------------------------------------------------------------------------------------- the CLI


def register(subparsers) -> None:
    p = subparsers.add_parser("demo", help="the whole pipeline on a small synthetic world: render, map, serve, "
                                           "localize online and offline, report")
    p.add_argument("--out", type=Path, default=Path("voloc-demo"), help="folder for the PNGs and demo.json")
    p.add_argument("--seed", type=int, default=DEMO_SEED, help=f"world seed (default {DEMO_SEED})")
    p.add_argument("--no-server", action="store_true", help="skip the map server (offline mode only)")
    p.set_defaults(func=_cli)


def tqdm_progress():
    """A ``progress(stage, done, total)`` that draws one tqdm bar per stage, and a function closing them."""
    from tqdm import tqdm

    bars: dict = {}
    units = {"render world": "frame", "build map": "scan", "localize": "frame"}

    def progress(stage: str, done: int, total: int) -> None:
        bar = bars.get(stage)
        if bar is None:
            bar = bars[stage] = tqdm(total=total, desc=stage, unit=units.get(stage, "it"))
        bar.n = done
        bar.refresh()
        if done >= total:
            bar.close()

    def close() -> None:
        for bar in bars.values():
            bar.close()

    return progress, close


def optional_progress(wanted: bool = True):
    """``tqdm_progress()`` when ``wanted`` and tqdm is installed, else ``(None, a no-op close)``."""
    if wanted:
        try:
            return tqdm_progress()
        except ImportError:
            pass
    return None, lambda: None


def _cli(args) -> int:
    progress, close = tqdm_progress()
    t0 = time.perf_counter()
    try:
        report = run_demo(args.out, seed=args.seed, progress=progress, server=not args.no_server)
    finally:
        close()
    width = max(len(k) for k, _ in report.rows)
    print()
    for key, value in report.rows:
        print(f"  {key:<{width}}  {value}")
    print()
    widths = [max(len(row[i]) for row in report.table) for i in range(len(report.table[0]))]
    for n, row in enumerate(report.table):
        print("  " + "  ".join(cell.ljust(w) for cell, w in zip(row, widths)).rstrip())
        if n == 0:
            print("  " + "  ".join("-" * w for w in widths))
    print("  (recall: the top match's sub-map centre within 25 m of the window's true position)")
    print(f"\nfiles ({time.perf_counter() - t0:.0f} s in all):")
    for f in report.files:
        print(f"  {f}")
    seq_dir = Path(report.summary["world_cache"]) / "sequences" / "loop"
    map_path, map_id = report.summary["map"]["path"], report.summary["map"]["map_id"]
    print("\nnext, with the cached world and map (examples/ of the repository):")
    print(f"  voloc serve {map_path} --port 8000 &")
    print(f"  python examples/localize_online.py http://127.0.0.1:8000/v1/maps/{map_id} {seq_dir}")
    print(f"  python examples/localize_offline.py {map_path} {seq_dir}")
    return 0
