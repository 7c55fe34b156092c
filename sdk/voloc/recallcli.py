"""``voloc eval-recall`` (the place-recognition benchmark) and ``voloc bench query`` (per-query cost).

eval-recall: the database is the map file's sub-maps and descriptors; the queries are the QPCs our VO makes from
the camera images of a sequence (40 m windows every 20 m), each refined, compressed by the int8 GPC encoder and
aggregated by the int8 aggregator on one thread, against the map's fp32 descriptors. The truth of a query is the
window's centre-frame camera from the sequence's pose file, raised 4 m (the QPC box convention), in the map
frame. Baselines in the same run, on the same database: the fp32 aggregator on the same compressed queries; the
LiDAR of each query window (``--lidar SEQ_DIR``, a LiDAR recording of the same drive), compressed and aggregated
(the Retriever setting); and Scan Context on that LiDAR query against the uncompressed sub-maps (``--submaps
DIR``, as written by ``tools/export/make_submaps.py``, else cut from ``--lidar``).
"""

from __future__ import annotations

import logging
import os
import sys
import time
from pathlib import Path

import numpy as np

from .atomic import write_json

log = logging.getLogger("voloc.recall")


def register(subparsers) -> None:
    p = subparsers.add_parser("eval-recall", help="Recall@K of a sequence's image queries against a map")
    p.add_argument("--map", required=True, metavar="MAP.vlmap", help="map with descriptors (voloc build-map)")
    p.add_argument("--queries", required=True, metavar="SEQ_DIR", help="camera sequence (image_0/, calib.txt)")
    p.add_argument("--poses", help="pose file of the query drive (default: SEQ_DIR/../../poses/XX.txt)")
    p.add_argument("--json", required=True, metavar="OUT")
    p.add_argument("--plot", metavar="PNG", help="Recall@K curves (K = 1..25) of the method and the baselines")
    p.add_argument("--lidar", metavar="SEQ_DIR", help="LiDAR of the same drive (velodyne/) for the baselines")
    p.add_argument("--submaps", metavar="DIR", help="uncompressed sub-maps (*.npz) for Scan Context")
    p.add_argument("--vo-cache", metavar="FILE.npz", help="reuse (or write) the VO run of the query sequence (a "
                                                           "run over other frames is refused)")
    p.add_argument("--unrefined", action="store_true", help="skip the QPC refinement (ablation)")
    p.add_argument("--aggregator", help="int8 aggregator (default: models/aggregator.int8.onnx)")
    p.add_argument("--aggregator-fp32", help="fp32 aggregator (default: models/aggregator.onnx)")
    p.add_argument("--verify-k", type=int, default=None, metavar="K",
                   help="also re-rank the descriptor's top K by geometric verification against the map's compressed "
                   "points (voloc.verify; default: 50; 0: off)")
    p.add_argument("--screen-k", type=int, default=None, metavar="K",
                   help="first screen the descriptor's top K by a coarse verification (1.5 m cells, 15-degree "
                   "yaws) and verify its best --verify-k (default: VerifyConfig's; 0 or <= --verify-k: no screen)")
    p.add_argument("--route-gate", type=float, default=None, metavar="M",
                   help="verification keeps only fits within M metres of the map's route, the camera along it "
                   "(voloc.route; default: VerifyConfig's; 0: off)")
    p.add_argument("--free-weight", type=float, default=None, metavar="W",
                   help="verification charges W a cell for the map's structure where the query's camera saw through "
                   "(voloc.freespace; default: VerifyConfig's; 0: off)")
    p.add_argument("--descriptor-weight", type=float, default=None, metavar="W",
                   help="verification ranks its candidates by fit score + W x descriptor cosine (a tie-breaker; "
                   "default: VerifyConfig's, 0.2; 0: the fit alone)")
    p.add_argument("--shift-weight", type=float, default=None, metavar="S",
                   help="... less S x the fit's shift from the candidate's centre / 22 m (opt-in; default 0)")
    p.add_argument("--client", action="store_true",
                   help="also run what an app gets: VOLocClient offline on the map, the frames streamed through a "
                   "session (each window's cloud holds only what the VO had when it closed), with and without the "
                   "session's sequence filter (client defaults; not with --route-gate / --free-weight)")
    p.set_defaults(func=_eval_recall)

    from .benchcli import bench_subparsers

    q = bench_subparsers(subparsers).add_parser("query", help="refine + GPC + aggregate time per query cloud "
                                                "(and the geometric verification of the top 50 after it)")
    q.add_argument("--json", required=True, metavar="OUT")
    q.add_argument("--png", metavar="PNG", help="plot (default: OUT with .png)")
    q.add_argument("--seq", metavar="SEQ_DIR", help="camera sequence whose QPCs are timed (default: a synthetic "
                   "street cloud of --points points)")
    q.add_argument("--vo-cache", metavar="FILE.npz")
    q.add_argument("--points", type=int, default=20000)
    q.add_argument("--repeat", type=int, default=5, help="timed passes over the clouds")
    q.set_defaults(func=_bench_query)


# ----------------------------------------------------------------------------------------------------- queries


def map_from_cam(seq) -> np.ndarray:
    """(n, 4, 4) camera-0 poses of a sequence in the map frame (``inv(Tr) @ pose``; identity Tr where absent)."""
    tr = seq.calib.Tr if seq.calib.Tr is not None else np.eye(4)
    return np.linalg.inv(tr) @ seq.poses


def true_centres(seq, qpcs) -> np.ndarray:
    """(Q, 3) the true box centre of each QPC: its centre frame's camera in the map frame, raised like the QPC."""
    from .qpc import QPCConfig

    poses = map_from_cam(seq)
    up = np.array([0.0, 0.0, QPCConfig().box_centre_above_camera_m])
    return np.array([poses[q.centre_frame, :3, 3] + up for q in qpcs]).reshape(-1, 3)


def frames_fingerprint(seq) -> str:
    """SHA-256 of a sequence's frame count and its first and last images: what ties a VO cache to the frames
    it was made from (two renders of one drive in different worlds share names and counts, not pixels)."""
    import hashlib

    h = hashlib.sha256(str(len(seq)).encode())
    for i in sorted({0, len(seq) - 1}):
        h.update(np.ascontiguousarray(seq.image(i)).tobytes())
    return h.hexdigest()


def run_vo_cached(seq, vo_cache=None, progress=None):
    """Our VO over a sequence on one thread, read from / written to ``vo_cache`` (``.npz``) when given.
    ``progress(frame, frames)`` is called every 500 frames. A cache made from other frames (another frame count,
    or other first / last images when it recorded them) is refused with ``DatasetError`` naming it; a run of
    several VO segments from before voloc recorded each frame's segment is run again and replaced."""
    import cv2

    from .vo import VisualOdometry, config_from_preset
    from .vo.io import load_result, save_result

    if vo_cache and Path(vo_cache).is_file():
        result = load_result(vo_cache)
        made_from = result.info.get("frames_sha256")
        if len(result.world_from_cam) != len(seq) or (made_from is not None and made_from != frames_fingerprint(seq)):
            from .errors import DatasetError

            raise DatasetError(f"the VO cache holds a run over other frames ({len(result.world_from_cam)} frames"
                               f"{'' if made_from is None else ', other images'}) than {seq.seq_dir} "
                               f"({len(seq)} frames); delete it or name another --vo-cache", vo_cache)
        if result.frame_segments is not None:
            return result
        # A run of several VO segments saved before voloc recorded each frame's segment (session 21): its later
        # segments start at the world origin, and its windows cannot tell their segments apart. Run it again.
        log.warning("%s: a VO run of %s segments from an older voloc (its later segments misplaced); running the "
                    "VO again and replacing it", vo_cache, result.info.get("segments"))
    cv2.setNumThreads(1)
    vo = VisualOdometry(seq.calib.K, config_from_preset("kitti"))
    for i in range(len(seq)):
        vo.track(seq.image(i))
        if progress is not None and i % 500 == 0:
            progress(i, len(seq))
    result = vo.result()
    if vo_cache:
        result.info["frames_sha256"] = frames_fingerprint(seq)
        save_result(vo_cache, result)
    return result


def query_windows(seq_dir, poses=None, vo_cache=None, refined: bool = True, need_truth: bool = True):
    """The QPCs of a camera sequence and their true box centres in the map frame (None with ``need_truth=False``
    and no pose file: a benchmark that only times the clouds)."""
    from .kitti import load_sequence
    from .qpc import QPCConfig, build_qpc, travelled_distance, window_starts

    seq = load_sequence(seq_dir, poses=poses)
    if seq.poses is None and need_truth:
        from .errors import DatasetError

        raise DatasetError("the query sequence needs a pose file for the ground truth (--poses)", seq_dir)
    result = run_vo_cached(seq, vo_cache)
    config = QPCConfig(threads=1)  # query_ms is one thread's
    dist = travelled_distance(result)
    qpcs = [q for s in window_starts(float(dist[-1]), config)
            if (q := build_qpc(result, s, config, dist, refined=refined)) is not None]
    return seq, result, qpcs, true_centres(seq, qpcs) if seq.poses is not None else None


def lidar_queries(lidar_dir, qpcs, truth) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """The LiDAR of every query window, around the true centre, in the vehicle's heading (a LiDAR query), and
    the sensor's path through it in the same frame (as ``QPC.path``: ``PATH_SAMPLES`` (x, y) positions)."""
    from .kitti import load_sequence
    from .mapbuild import window_cloud
    from .qpc import PATH_SAMPLES

    seq = load_sequence(lidar_dir)
    m = seq.map_from_velo
    out, paths = [], []
    for q, centre in zip(qpcs, truth):
        cloud = window_cloud(seq.scan, m, range(q.frames[0], q.frames[1] + 1), centre)
        yaw = np.arctan2(m[q.centre_frame, 1, 0], m[q.centre_frame, 0, 0])
        c, s = np.cos(-yaw), np.sin(-yaw)
        turn = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], np.float32)
        out.append((cloud @ turn.T).astype(np.float32))
        frames = np.linspace(q.frames[0], q.frames[1], PATH_SAMPLES).round().astype(int)
        paths.append(((m[frames, :3, 3] - np.asarray(centre)[:3]) @ turn.T.astype(np.float64))[:, :2])
    return out, paths


def _eval_recall(args) -> int:
    from .aggregate import Aggregator, PlaceEncoder, default_aggregator_path
    from .errors import MapFormatError
    from .mapfile import MapFile
    from .recall import plot_recall_curves, recall_at_k
    from .route import Route
    from .verify import BevVerifier, CandidateSpectra, VerifyConfig, wrap_angle

    verify_k = VerifyConfig().top_k if args.verify_k is None else args.verify_k
    if verify_k < 0:
        print(f"voloc: error: --verify-k must be >= 0, got {verify_k}", file=sys.stderr)
        return 2
    if args.submaps and not args.lidar:
        print("voloc: error: --submaps is the Scan Context baseline's database, which runs on the LiDAR query: "
              "pass --lidar SEQ_DIR too", file=sys.stderr)
        return 2
    chosen = {"route_gate_m": args.route_gate, "free_weight": args.free_weight, "screen_k": args.screen_k,
              "descriptor_weight": args.descriptor_weight, "shift_weight": args.shift_weight}
    if args.client and (args.verify_k is not None or any(v is not None for v in chosen.values())):
        print("voloc: error: --client runs the client with its own defaults; leave out --route-gate, --free-weight, "
              "--screen-k, --descriptor-weight, --shift-weight and --verify-k", file=sys.stderr)
        return 2
    try:
        verify_config = VerifyConfig(top_k=verify_k, **{k: v for k, v in chosen.items() if v is not None})
    except ValueError as exc:
        print(f"voloc: error: --route-gate / --free-weight / --screen-k / --descriptor-weight / --shift-weight: "
              f"{exc}", file=sys.stderr)
        return 2
    with MapFile.open(args.map) as m:
        db_desc = m.descriptors
        db_pos = np.array([s.center for s in m.segments], np.float64)
        route = Route.from_segments(m.segments)   # one for every verified ranking below: its rasters are kept
    if db_desc.shape[1] == 0:
        raise MapFormatError(f"{args.map}: the map has no descriptors; build it with `voloc build-map` and the "
                             "shipped aggregator")
    encoder = PlaceEncoder(aggregator_path=args.aggregator)
    fp32 = Aggregator(args.aggregator_fp32 or default_aggregator_path(int8=False))
    t0 = time.perf_counter()
    seq, result, qpcs, truth = query_windows(args.queries, args.poses, args.vo_cache, refined=not args.unrefined)
    vo_s = time.perf_counter() - t0
    if not qpcs:
        print(f"voloc: error: the VO made no query clouds from {args.queries}", file=sys.stderr)
        return 1
    q_int8, q_fp32, times, compressed_queries = [], [], [], []
    for q in qpcs:
        t = time.perf_counter()
        compressed, d = encoder.encode(q.points)
        times.append(1e3 * (time.perf_counter() - t) + q.refine_ms)
        q_int8.append(d)
        compressed_queries.append(compressed)
        q_fp32.append(fp32.describe(compressed[:, :3], compressed[:, 3:]))
    try:
        main = recall_at_k(db_pos, db_desc, truth, np.array(q_int8))
    except ValueError as exc:   # e.g. no window near any sub-map: poses or map of another drive
        from .errors import DatasetError

        raise DatasetError(f"cannot score the queries against {args.map}: {exc}", args.queries) from exc
    fp = recall_at_k(db_pos, db_desc, truth, np.array(q_fp32))
    curves = {"ours (image query, int8)": main["curve"], "ours fp32": fp["curve"]}
    out = {"n_database": main["n_database"], "n_queries": main["n_queries"], "n_skipped": main["n_skipped"],
           "recall_at_1": main["recall_at_1"], "recall_at_5": main["recall_at_5"],
           "recall_at_1pct": main["recall_at_1pct"], "lidar_query_recall_at_1": None,
           "scan_context_recall_at_1": None, "fp32_recall_at_1": fp["recall_at_1"],
           "query_ms": float(np.median(times))}
    details = {"map": str(args.map), "queries": str(args.queries), "refined": not args.unrefined,
               "vo_tracked_fraction": result.tracked_fraction, "vo_seconds": round(vo_s, 1),
               "one_percent_k": main["one_percent_k"], "recall_at_1_ci95": main["recall_at_1_ci95"],
               "chance_recall_at_1": main["chance_recall_at_1"],
               "query_ms_note": "median per QPC, one thread: refine + GPC encode + map-grid snap + int8 aggregate "
               "(VO excluded)",
               "aggregator": encoder.aggregator.path.name, "aggregator_sha256": encoder.aggregator.sha256,
               "fp32_aggregator": fp32.path.name, "curves": curves, "hit_at_1": main["hit_at_1"],
               "truth_rank": main["first_true_rank"], "truth": truth.round(2).tolist()}
    if args.lidar:
        from .scancontext import rank

        clouds, lidar_paths = lidar_queries(args.lidar, qpcs, truth)
        lidar_compressed, lq = zip(*(encoder.encode(c) for c in clouds))
        lq = np.array(lq)
        lr = recall_at_k(db_pos, db_desc, truth, lq)
        out["lidar_query_recall_at_1"] = lr["recall_at_1"]
        details["lidar_query_recall_at_1_ci95"] = lr["recall_at_1_ci95"]
        curves["LiDAR query (GPC + aggregator)"] = lr["curve"]
        sub_pos, sub_clouds = _uncompressed_submaps(args.submaps, args.lidar)
        sc = recall_at_k(sub_pos, None, truth, None, ranking=rank(clouds, sub_clouds, 25))
        out["scan_context_recall_at_1"] = sc["recall_at_1"]
        details["scan_context_recall_at_1_ci95"] = sc["recall_at_1_ci95"]
        curves["Scan Context (LiDAR, raw sub-maps)"] = sc["curve"]
        details["scan_context_database"] = sc["n_database"]
    if verify_k:
        box_heading = np.array([q.stats["heading_box_rad"] for q in qpcs])   # the camera's, in each box frame
        hints = {"headings": box_heading, "paths": [q.path for q in qpcs], "frees": [q.free for q in qpcs],
                 "route": route}
        ranking, alignments, ms = verified_ranking(args.map, compressed_queries, np.array(q_int8), verify_config,
                                                   **hints)
        aligned = np.array([a[0].position for a in alignments])
        yaws = np.array([a[0].yaw_rad for a in alignments])
        seq_ranking, seq_fits = sequence_ranking(ranking, alignments, qpcs)
        with MapFile.open(args.map) as shared:   # the untimed rankings share the candidates' spectra
            kept = CandidateSpectra(BevVerifier(verify_config), shared.segment_points, size=len(shared.segments))
            fp32_ranking, *_ = verified_ranking(args.map, compressed_queries, np.array(q_fp32), verify_config,
                                                spectra=kept, **hints)   # the fp32 model's shortlist, the same way
            lranking = None if not args.lidar else verified_ranking(   # the LiDAR query's, cut along the vehicle
                args.map, lidar_compressed, lq, verify_config, headings=np.zeros(len(lq)), paths=lidar_paths,
                route=route, spectra=kept)[0]
        fp32_verified = recall_at_k(db_pos, None, truth, None, ranking=fp32_ranking)
        sr = recall_at_k(db_pos, None, truth, None, ranking=seq_ranking)
        curves["ours + verification + sequence filter"] = sr["curve"]
        vr = recall_at_k(db_pos, None, truth, None, ranking=ranking)
        curves[f"ours + verification of the top {verify_k}"] = vr["curve"]
        hit = np.array(vr["hit_at_1"])
        err = np.linalg.norm(aligned[:, :2] - truth[:, :2], axis=1)
        centre_err = np.linalg.norm(db_pos[ranking[:, 0], :2] - truth[:, :2], axis=1)
        axis = map_from_cam(seq)[[q.centre_frame for q in qpcs], :3, 2]   # the true optical axes
        true_heading = np.arctan2(axis[:, 1], axis[:, 0])

        def heading_err(yaw):   # degrees between the camera heading so aligned (map = yaw + box) and the truth
            return np.rad2deg(np.abs(wrap_angle(yaw + box_heading - true_heading)))

        heading_err_verified = heading_err(yaws)
        seq_hit = np.array(sr["hit_at_1"])
        seq_err = np.linalg.norm(seq_fits[:, 1:3] - truth[:, :2], axis=1)
        seq_heading_err = heading_err(seq_fits[:, 3])
        out.update({"verified_recall_at_1": vr["recall_at_1"], "verified_recall_at_5": vr["recall_at_5"],
                    "verified_recall_at_1pct": vr["recall_at_1pct"], "verify_k": verify_k,
                    "fp32_verified_recall_at_1": fp32_verified["recall_at_1"],
                    "verify_ms": float(np.median(ms)),
                    "sequence_recall_at_1": sr["recall_at_1"], "sequence_recall_at_5": sr["recall_at_5"]})
        if lranking is not None:   # the same verification of the LiDAR query's shortlist: what better clouds give
            lvr = recall_at_k(db_pos, None, truth, None, ranking=lranking)
            out["lidar_query_verified_recall_at_1"] = lvr["recall_at_1"]
            curves[f"LiDAR query + verification of the top {verify_k}"] = lvr["curve"]
        details.update({"verified_recall_at_1_ci95": vr["recall_at_1_ci95"], "verified_hit_at_1": vr["hit_at_1"],
                        "verified_truth_rank": vr["first_true_rank"],
                        "verified_answer_centre_error_m": centre_err.round(1).tolist(),
                        "verified_position_error_m": err.round(2).tolist(),
                        "sequence_recall_at_1_ci95": sr["recall_at_1_ci95"],
                        "sequence_position_error_m_median": float(np.median(seq_err[seq_hit]))
                        if seq_hit.any() else None,
                        "sequence_heading_error_deg_median": float(np.median(seq_heading_err[seq_hit]))
                        if seq_hit.any() else None,
                        "sequence_note": "the drive's windows in order, each verified answer re-ordered by "
                        "voloc.verify.SequenceFilter over the peaks of its verified candidates (past windows only)",
                        "verify_config": verify_config.to_dict(),
                        "verified_position_error_m_median": float(np.median(err[hit])) if hit.any() else None,
                        "verified_centre_error_m_median": float(np.median(centre_err[hit])) if hit.any() else None,
                        "verified_heading_error_deg_median": float(np.median(heading_err_verified[hit]))
                        if hit.any() else None,
                        "verified_heading_error_deg_p90": float(np.percentile(heading_err_verified[hit], 90))
                        if hit.any() else None,
                        "verify_ms_note": "median per query, one thread: query grids + candidate grids from the "
                        "map's compressed points + alignment of each of the top K"})
    if args.client:
        t = time.perf_counter()
        client = client_recall(args.map, args.queries, map_from_cam(seq))
        out.update({k: v for k, v in client.items() if k != "details"})
        details.update(client["details"], client_seconds=round(time.perf_counter() - t, 1))
    out["details"] = details
    write_json(args.json, out)
    if args.plot:
        plot_recall_curves(curves, args.plot, title=f"{Path(args.map).stem}: Recall@K, {main['n_queries']} queries")

    def pct(v):
        return "-" if v is None else f"{v:.2f}"

    verified = (f"  verified (top {out['verify_k']}) R@1 {out['verified_recall_at_1']:.2f} R@5 "
                f"{pct(out['verified_recall_at_5'])} in {out['verify_ms']:.0f} ms, with the sequence filter R@1 "
                f"{out['sequence_recall_at_1']:.2f}" if "verify_k" in out else "")
    lo, hi = main["recall_at_1_ci95"]
    print(f"{main['n_queries']} queries ({main['n_skipped']} skipped) against {main['n_database']} sub-maps: "
          f"R@1 {out['recall_at_1']:.2f} (95% {lo:.1f}-{hi:.1f}, chance {main['chance_recall_at_1']:.1f})  "
          f"R@5 {pct(out['recall_at_5'])}  R@1% {pct(out['recall_at_1pct'])}  fp32 R@1 {out['fp32_recall_at_1']:.2f}  "
          f"LiDAR R@1 {pct(out['lidar_query_recall_at_1'])}  Scan Context R@1 {pct(out['scan_context_recall_at_1'])}  "
          f"query {out['query_ms']:.1f} ms{verified}")
    verified_ranks = "verified_truth_rank" in details
    ranks = details["verified_truth_rank" if verified_ranks else "truth_rank"]
    off = details.get("verified_answer_centre_error_m") or [None] * len(ranks)
    missed = [f"{i} ({'-' if r is None else r}{'' if m is None else f', {m:.0f} m'})"
              for i, (r, ok, m) in enumerate(zip(ranks, main["answerable"], off)) if ok and r != 1]
    if missed:   # the windows the answer gets wrong and where their truth ranks ('-': not in the ranking's top 25)
        more = f" and {len(missed) - 12} more (the JSON's details)" if len(missed) > 12 else ""
        print(f"  missed at 1{' after verification' if verified_ranks else ''}, window (rank of its truth"
              f"{', how far the answer is' if verified_ranks else ''}): {', '.join(missed[:12])}{more}")
    if args.client:
        print(f"client ({out['client_windows']} windows as a session makes them): R@1 {pct(out['client_recall_at_1'])}"
              f" R@5 {pct(out['client_recall_at_5'])}, with the sequence filter R@1 "
              f"{pct(out['client_session_recall_at_1'])} R@5 {pct(out['client_session_recall_at_5'])}")
    return 0


def client_recall(map_path, seq_dir, cams: np.ndarray) -> dict:
    """Recall@1/5 of what an app gets from ``VOLocClient(map_path, mode="offline")``: the camera frames of
    ``seq_dir`` streamed through a session, so each window's cloud holds only the points the VO had when the
    window closed (the benchmark above builds every window from one finished VO run), answered with the client's
    defaults, once without and once with the session's sequence filter. The truth of a window is the camera
    (``cams``: (n, 4, 4) in the map frame) halfway along the window's true travel; a match counts within 25 m."""
    from .client import ClientConfig, VOLocClient
    from .mapfile import MapFile
    from .recall import TRUE_POSITIVE_RADIUS_M

    with MapFile.open(map_path) as m:
        centres = {s.id: np.asarray(s.center, np.float64) for s in m.segments}
    positions = cams[:, :3, 3]
    travel = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(positions, axis=0), axis=1))]
    out = {}
    for key, sequence_filter in (("client", False), ("client_session", True)):
        with VOLocClient(map_path, mode="offline", config=ClientConfig(sequence_filter=sequence_filter)) as client:
            results = client.localize_all(seq_dir)
        hits = np.zeros((len(results), 2), dtype=bool)
        for i, r in enumerate(results):
            f0, f1 = r.frames if r.frames is not None else (0, 0)
            middle = min(int(np.searchsorted(travel, (travel[f0] + travel[f1]) / 2)), len(positions) - 1)
            d = [np.linalg.norm(centres[m.segment_id][:2] - positions[middle, :2]) for m in r.top_k]
            hits[i] = [any(x <= TRUE_POSITIVE_RADIUS_M for x in d[:k]) for k in (1, 5)]
        out[f"{key}_recall_at_1"] = float(100 * hits[:, 0].mean()) if len(hits) else None
        out[f"{key}_recall_at_5"] = float(100 * hits[:, 1].mean()) if len(hits) else None
        verify = [r.timings["verify"] for r in results if "verify" in r.timings]
        out[f"{key}_verify_ms"] = float(np.median(verify)) if verify else None   # spectra kept, as an app's
        if not sequence_filter:   # the filter re-orders answers, not windows: the same windows both times
            frames = [r.frames for r in results]
    out["client_windows"] = len(frames)
    out["details"] = {"client_windows_frames": frames, "client_note": "VOLocClient offline, its defaults; "
                      "client_session_*: with the session's sequence filter, as VOLocClient.localize answers"}
    return out


def verified_ranking(map_path, queries, descriptors, config, max_k: int = 25, headings=None, paths=None,
                     frees=None, route=None, spectra=None):
    """The descriptor ranking (Q, <= max_k) with its first ``config.top_k`` entries (a ``VerifyConfig``)
    re-ordered by ``voloc.verify`` (with the map's route and each query's camera heading and path in its box
    frame, ``headings`` and ``paths``, and free space, ``frees``, when given), their alignments (per query, the
    ``k`` ``Alignment`` in the new order) and the verification time per query (ms). ``route``: the map's
    ``voloc.route.Route`` when the caller has it already (its rasters are kept for the next call). ``spectra``:
    a ``voloc.verify.CandidateSpectra`` of this map and ``config`` that the caller keeps across calls; without it
    every query makes its candidates' spectra from their points (what ``verify_ms`` times)."""
    from .index import DescriptorIndex
    from .mapfile import MapFile
    from .route import Route
    from .verify import BevVerifier

    verifier = BevVerifier(config)
    headings = [None] * len(queries) if headings is None else headings
    paths = [None] * len(queries) if paths is None else paths
    frees = [None] * len(queries) if frees is None else frees
    with MapFile.open(map_path) as m:
        index = DescriptorIndex.from_map(m, backend="numpy")
        route = Route.from_segments(m.segments) if route is None else route
        depth = min(max(max_k, config.depth, round(len(index) / 100)), len(index))   # R@1% needs 1% of the map
        ranking, alignments, ms = [], [], []
        for q, d, heading, path, free in zip(queries, descriptors, headings, paths, frees):
            hits = index.search(d, depth)
            t = time.perf_counter()
            ranked, rest = verifier.verify(q, hits, m.segment_points, spectra, route=route, heading=heading,
                                           path=path, free=free)
            ms.append(1e3 * (time.perf_counter() - t))
            ranking.append([c.row for c, _ in ranked] + [c.row for c in rest])
            alignments.append([a for _, a in ranked])
    return np.array(ranking), alignments, np.array(ms)


def sequence_ranking(ranking, alignments, qpcs) -> tuple[np.ndarray, np.ndarray]:
    """The verified ranking of a drive's windows, in drive order, re-ordered by ``voloc.verify.SequenceFilter``
    over every peak of each window's verified candidates, as the client's session does; and the fit each window
    answers with, (Q, 4) (score, x, y, yaw), as a session reports it."""
    from .qpc import motion_between
    from .verify import SequenceFilter

    filt, out, fits, previous = SequenceFilter(), [], [], None
    for row, aligned, q in zip(ranking, alignments, qpcs):
        motion = None if previous is None else motion_between(previous, q)
        order, _, winner = filt.rank([a.peaks for a in aligned], motion)
        out.append(list(np.asarray(row)[:len(aligned)][order]) + list(row[len(aligned):]))
        fits.append(winner[order[0]])
        previous = q
    return np.array(out), np.array(fits, dtype=np.float64).reshape(-1, 4)


def _uncompressed_submaps(folder, lidar_dir):
    from .kitti import load_sequence
    from .mapbuild import submaps
    from .storagebench import submap_folder

    items = submap_folder(folder) if folder else submaps(load_sequence(lidar_dir))
    pos, clouds = [], []
    for segment, points in items:
        pos.append(segment.center)
        clouds.append(points)
    return np.array(pos, np.float64), clouds


# ------------------------------------------------------------------------------------------------------- bench


def _bench_query(args) -> int:
    import cv2

    from .aggregate import PlaceEncoder
    from .qpc import QPCConfig, refine
    from .verify import BevVerifier

    if args.repeat < 1 or args.points < 1:
        print(f"voloc: error: --repeat and --points must be >= 1, got {args.repeat} and {args.points}",
              file=sys.stderr)
        return 2
    cv2.setNumThreads(1)
    verifier = BevVerifier()
    k = verifier.config.top_k
    one_core = QPCConfig(threads=1)  # the whole query on one core, the refine's kNN search too
    encoder = PlaceEncoder(threads=1)
    if args.seq:
        _, _, qpcs, _ = query_windows(args.seq, vo_cache=args.vo_cache, refined=False, need_truth=False)
        clouds = [q.points for q in qpcs]
        hints = [(q.stats["heading_box_rad"], q.path, q.free) for q in qpcs]
    else:
        from .vo.cli import synthetic_street_cloud

        clouds = [synthetic_street_cloud(args.points, np.random.default_rng(0))]
        band = np.zeros((80, 80), bool)   # free space: the street's 10 m between its houses
        band[:, 30:50] = True
        hints = [(0.0, np.column_stack([np.linspace(-20, 20, 5), np.zeros(5)]), band)]
    # the route gate's work: a straight route through n candidates 20 m apart, each with its own raster of the
    # route (made on a candidate's first use and kept, like its spectrum)
    from .route import Route

    def straight(n):
        centres = np.column_stack([20.0 * np.arange(n), np.zeros(n), np.zeros(n)])
        ends = (centres[:-1, :2], centres[1:, :2]) if n > 1 else (centres[:, :2], centres[:, :2])
        return centres, Route(*ends)

    centres, kept_route = straight(k)
    # the screen before it on maps larger than k (VerifyConfig.screen_k): as many candidates on a longer route
    screener, n_screen = verifier.screener, verifier.config.screen_k if verifier.screener is not None else 0
    if screener is not None:
        screen_centres, screen_route = straight(n_screen)
    stages = {"refine": [], "gpc": [], "aggregate": [], "total": [], "verify": [], "verify_cached": []}
    if screener is not None:
        stages["screen_cached"] = []
    sizes = []
    for _ in range(args.repeat):
        for c, (heading, path, free) in zip(clouds, hints):
            t0 = time.perf_counter()
            refined, _ = refine(c, one_core)
            refined = refined[np.all(np.abs(refined) <= [20.0, 20.0, 7.5], axis=1)]
            t1 = time.perf_counter()
            compressed = encoder.compress(refined)
            t2 = time.perf_counter()
            encoder.aggregator.describe(compressed[:, :3], compressed[:, 3:])
            t3 = time.perf_counter()
            # verification of the top k: the query's grids, then each candidate's grid (read from the map's
            # compressed points, here the query's own, which costs the same) and its alignment
            query, cold_route = verifier.query(compressed, heading, path, free), straight(k)[1]
            for centre in centres:
                verifier.align(query, verifier.candidate(compressed), centre, cold_route)
            t4 = time.perf_counter()
            # the same with the candidates' spectra already made (a server's, or a session's repeated candidates:
            # voloc.verify.CandidateSpectra)
            spectrum = verifier.candidate(compressed)
            t5 = time.perf_counter()
            query = verifier.query(compressed, heading, path, free)
            for centre in centres:
                verifier.align(query, spectrum, centre, kept_route)
            t6 = time.perf_counter()
            for name, v in zip(stages, (t1 - t0, t2 - t1, t3 - t2, t3 - t0, t4 - t3, t6 - t5)):
                stages[name].append(1e3 * v)
            if screener is not None:   # spectra and route rasters kept, as a session's or a server's
                spectrum = screener.candidate(compressed)
                t7 = time.perf_counter()
                query = screener.query(compressed, heading, path, free)
                for centre in screen_centres:
                    screener.align(query, spectrum, centre, screen_route)
                stages["screen_cached"].append(1e3 * (time.perf_counter() - t7))
            sizes.append((len(c), len(refined), len(compressed)))
    sizes = np.array(sizes)
    out = {"clouds": len(clouds), "repeat": args.repeat,
           "raw_points_median": int(np.median(sizes[:, 0])), "refined_points_median": int(np.median(sizes[:, 1])),
           "compressed_points_median": int(np.median(sizes[:, 2])),
           **{f"{k}_ms_median": float(np.median(v)) for k, v in stages.items()},
           **{f"{k}_ms_p90": float(np.percentile(v, 90)) for k, v in stages.items()},
           "targets": {"aggregate_ms": 25, "total_ms": 80}, "verify_k": k,
           "verify_note": "geometric verification of the top verify_k (voloc.verify), after the total; not in it; "
           "with the route gate (a straight route through the candidates, the window's heading and path) and "
           "the free-space term (the window's QPC.free); "
           "verify_cached: the same with the candidates' spectra and route rasters already made "
           "(voloc.verify.CandidateSpectra, voloc.route.Route.within); screen_cached: the coarse screen of "
           "screen_k candidates that chooses those k on a map of more than k sub-maps (VerifyConfig.screen_k), "
           "spectra and route rasters kept", "screen_k": n_screen,
           "aggregator": encoder.aggregator.path.name, "gpc_encoder": encoder.gpc.path.name,
           "load_average_1min": os.getloadavg()[0], "source": str(args.seq) if args.seq else f"synthetic {args.points}"}
    write_json(args.json, out)
    _plot_stages(stages, args.png or str(Path(args.json).with_suffix(".png")))
    print(f"per query: refine {out['refine_ms_median']:.1f} ms, GPC {out['gpc_ms_median']:.1f} ms, aggregate "
          f"{out['aggregate_ms_median']:.1f} ms, total {out['total_ms_median']:.1f} ms (median of "
          f"{len(stages['total'])}; targets 25 / 80 ms); verification of the top {k} {out['verify_ms_median']:.1f} ms "
          f"({out['verify_cached_ms_median']:.1f} ms with the candidates' spectra kept)"
          + (f"; a screen of {n_screen} before it {out['screen_cached_ms_median']:.1f} ms" if n_screen else ""))
    return 0


def _plot_stages(stages: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 3.6), dpi=120)
    ax.boxplot([stages[k] for k in stages], tick_labels=list(stages))
    ax.axhline(80, color="tab:red", ls="--", lw=1, label="total target 80 ms")
    ax.axhline(25, color="tab:orange", ls=":", lw=1, label="aggregate target 25 ms")
    ax.set_ylabel("ms per query cloud (one thread)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
