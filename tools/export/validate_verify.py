"""Choose the geometric verifier's settings (``voloc.verify.VerifyConfig``) on validation twins, never on 07 / 10.

For each case (a camera twin, its map built with the aggregator under test, and its VO run) the image queries are
made as ``voloc eval-recall`` makes them, and for each settings variant this reports Recall@1 of the descriptor
alone, of verification over the whole map, and after re-ranking the descriptor's top K (and Recall@5 there).
Session 8 chose the shipped defaults with it on 03, 05 and 08 (every second query); the sum over the three of R@1
after re-ranking 25 picks.

Verified candidates are ranked as ``BevVerifier.rerank`` ranks them: by the fit's score + the variant's
``descriptor_weight`` x the descriptor cosine (ties in the descriptor's order; 0.2 by default since session 21,
so ``{"descriptor_weight": 0}`` is the fit alone, as the earlier sessions measured). Every sub-map is verified
and ``--k`` sets the re-ranking depths, so a variant may not set ``top_k`` or the screen (``screen_k``,
``screen_cell_m``, ``screen_yaw_step_deg``): those are refused rather than ignored.

    python tools/export/validate_verify.py --aggregator E/aggregator.int8.onnx \
        --case T/sequences/03 M/03.vlmap V/03/vo.npz --case T/sequences/05 M/05.vlmap V/05/vo.npz --every 2 \
        --variants '[{}, {"min_z_m": -4.0}, {"dilate_cells": 0}]' --json verify_validation.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from export_files import check_options
from voloc.aggregate import PlaceEncoder
from voloc.mapfile import MapFile
from voloc.recall import recall_at_k
from voloc.recallcli import query_windows, sequence_ranking
from voloc.route import SMOOTH_STEPS, Route
from voloc.atomic import write_json
from voloc.verify import BevVerifier, VerifyConfig


def score_matrix(verifier: BevVerifier, m: MapFile, clouds, qpcs, smooth: int = SMOOTH_STEPS,
                 path: bool = True, offset_m: float = 0.0) -> tuple[np.ndarray, list]:
    """(Q, S) verification scores of every query cloud against every segment of the map, and the alignments
    (with the map's route, curved in ``smooth`` pieces a link, which gates the fits when the variant sets
    ``route_gate_m``; the camera's path too unless ``path`` is False). ``offset_m`` moves every piece of the
    route sideways (to its left), as if the queries drove that far beside the map's drive (another lane)."""
    candidates = [verifier.candidate(m.segment_points(i)) for i in range(len(m.segments))]
    route = Route.from_segments(m.segments, smooth=smooth)
    if offset_m:
        d = route.ends - route.starts
        normal = np.column_stack([-d[:, 1], d[:, 0]]) / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
        route = Route(route.starts + offset_m * normal, route.ends + offset_m * normal)
    out, alignments = np.zeros((len(clouds), len(candidates))), []
    for r, (cloud, qpc) in enumerate(zip(clouds, qpcs)):
        q = verifier.query(cloud, qpc.stats["heading_box_rad"], qpc.path if path else None, qpc.free)
        alignments.append([verifier.align(q, c, centre, route) for c, centre in zip(candidates, m.centers)])
        out[r] = [a.score for a in alignments[-1]]
    return out, alignments


ROUTE_KEYS = ("route_smooth", "route_path", "route_offset_m")   # variant keys for the route, not VerifyConfig
# VerifyConfig keys this tool does not apply: it verifies every sub-map and re-ranks the depths of --k, no screen
UNUSED_KEYS = ("top_k", "screen_k", "screen_cell_m", "screen_yaw_step_deg")


def _config(variant: dict) -> dict:
    return {k: v for k, v in variant.items() if k not in ROUTE_KEYS}


def verified_ranking(s: np.ndarray, sim: np.ndarray, weight: float, top: np.ndarray | None = None) -> np.ndarray:
    """Candidates ordered as ``BevVerifier.rerank`` orders them: by fit score ``s`` + ``weight`` x descriptor cosine
    ``sim`` (both (Q, S)), best first, ties in the order given. ``top`` (Q, K): each query's candidates in the
    descriptor's order (default every sub-map, by row)."""
    if top is None:
        top = np.broadcast_to(np.arange(s.shape[1]), s.shape)
    rows = np.arange(len(s))[:, None]
    key = s[rows, top] + weight * sim[rows, top]
    return np.take_along_axis(top, np.argsort(-key, axis=1, kind="stable"), 1)


def evaluate(case, variants, ks, every: int, aggregator=None, sequence: bool = False) -> list[dict]:
    seq_dir, map_path, vo_cache = case
    encoder = PlaceEncoder(aggregator_path=aggregator)
    _, _, qpcs, truth = query_windows(seq_dir, vo_cache=vo_cache)
    qpcs, truth = qpcs[::every], truth[::every]
    clouds, descriptors = zip(*(encoder.encode(q.points) for q in qpcs))
    rows = []
    with MapFile.open(map_path) as m:
        centres = m.centers
        sim = np.array(descriptors) @ m.descriptors.T
        by_descriptor = np.argsort(-sim, axis=1, kind="stable")   # the same for every variant

        def r1(pick):   # Recall@1 of one answer per query, as voloc.recall (and eval-recall) counts it
            return recall_at_k(centres, None, truth, None, max_k=1, ranking=np.asarray(pick)[:, None])["recall_at_1"]

        for variant in variants:
            t0 = time.perf_counter()
            config = VerifyConfig(**_config(variant))
            s, alignments = score_matrix(BevVerifier(config), m, clouds, qpcs,
                                         variant.get("route_smooth", SMOOTH_STEPS), variant.get("route_path", True),
                                         variant.get("route_offset_m", 0.0))
            w = config.descriptor_weight
            row = {"case": str(seq_dir), "variant": variant, "queries": len(truth), "descriptor_weight": w,
                   "descriptor_r1": r1(sim.argmax(1)),
                   "verify_all_r1": r1(verified_ranking(s, sim, w, by_descriptor)[:, 0]),
                   "ms_per_pair": 1e3 * (time.perf_counter() - t0) / s.size}
            for k in ks:
                reranked = verified_ranking(s, sim, w, by_descriptor[:, :k])
                row[f"rerank{k}_r1"] = r1(reranked[:, 0])
                row[f"rerank{k}_r5"] = recall_at_k(centres, None, truth, None, max_k=5,
                                                   ranking=reranked[:, :5])["recall_at_5"]
                if sequence:   # the session's filter over the verified top k, the windows in drive order
                    ranked, _ = sequence_ranking(reranked, [[alignments[r][j] for j in o]
                                                            for r, o in enumerate(reranked)], qpcs)
                    row[f"sequence{k}_r1"] = r1(ranked[:, 0])
            rows.append(row)
            print(json.dumps(row), flush=True)
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--case", nargs=3, action="append", required=True, metavar=("SEQ_DIR", "MAP", "VO_CACHE"))
    p.add_argument("--variants", default="[{}]", help="JSON list of VerifyConfig keyword sets; route_smooth (pieces "
                   "per route link, Route.from_segments), route_path (false: no camera path) and route_offset_m (the "
                   "route moved sideways: queries from another lane) set the route gate")
    p.add_argument("--k", default="10,25", help="re-ranking depths (comma-separated)")
    p.add_argument("--every", type=int, default=1, help="use every n-th query window")
    p.add_argument("--sequence", action="store_true", help="also R@1 of voloc.verify.SequenceFilter over the "
                   "verified top K of each --k (all windows in drive order: needs --every 1)")
    p.add_argument("--aggregator", help="int8 aggregator of the queries (default: the shipped one); the maps "
                   "must have been built with its fp32 twin")
    p.add_argument("--json", required=True, metavar="OUT")
    args = p.parse_args(argv)
    check_options(p, args, {"every": (True, 1, True)})
    try:
        ks = [int(k) for k in args.k.split(",")]
    except ValueError:
        ks = []
    if not ks or min(ks) < 1:
        p.error(f"--k must be comma-separated whole numbers >= 1, got {args.k!r}")
    try:
        variants = json.loads(args.variants)
        [VerifyConfig(**_config(v)) for v in variants]
    except (ValueError, TypeError) as exc:
        sys.exit(f"--variants: {exc}")
    for v in variants:
        unused = [k for k in UNUSED_KEYS if k in v]
        if unused:
            sys.exit(f"--variants: {', '.join(unused)} in {json.dumps(v)} would change nothing here (every sub-map "
                     "is verified, --k sets the re-ranking depths, no screen is run): leave them out")
    if args.sequence and args.every != 1:
        sys.exit("--sequence chains consecutive windows: use it with --every 1")
    rows = [r for case in args.case for r in evaluate(case, variants, ks, args.every, args.aggregator, args.sequence)]
    sums = {}
    for r in rows:
        key = json.dumps(r["variant"], sort_keys=True)
        sums.setdefault(key, {k: 0.0 for k in r if k.endswith("_r1")})
        for k in sums[key]:
            sums[key][k] += r[k]
    for key, s in sums.items():
        print(f"{key}: " + "  ".join(f"{k} {v:.1f}" for k, v in s.items()))
    write_json(args.json, {"rows": rows, "sums": sums})
    return 0


if __name__ == "__main__":
    sys.exit(main())
