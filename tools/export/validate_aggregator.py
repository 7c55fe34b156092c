"""Recall@1 of aggregator checkpoints on a held-out twin's cached clouds: the figure that may choose a model.

    python tools/export/validate_aggregator.py --cache CACHE RUNS/a/last.pt RUNS/b/last.pt [--seq 03] [--json OUT]

Two measures per checkpoint, on the twin left out of training with ``train_aggregator.py --hold-out``:

- ``lidar_neighbour``: each LiDAR sub-map under a random yaw (cache variant 1) against the yaw-0 sub-maps of the
  same twin without itself, so a hit is a neighbouring sub-map (centres 20 m apart, true within 25 m; a sub-map
  with no other within 25 m is skipped); this is
  what LiDAR pre-training learns, measurable before any camera data exists.
- ``image``: the twin's refined VO query clouds (``qref``) against its yaw-0 sub-maps, as ``voloc eval-recall``
  does on the test twins (only where the cache holds ``qref-<seq>.npz``).
- ``casts`` (``--casts A,B``: two cache kinds holding two casts of the same pseudo query windows,
  ``make_pseudo_queries.py --cast 0`` and ``--cast 1``): cast B every 4th window (20 m at the default 5 m step)
  against every window of cast A. No domain gap at all, only the casts' ray jitter and depth noise: the
  descriptor's own power to tell places apart, with Scan Context on the same compressed xyz beside it
  (``casts_scan_context_recall_at_1``) as the bar a handcrafted descriptor sets.

Clouds are embedded whole (no point subsampling), as the runtime does. Never point ``--seq`` at 07 or 10 to choose
a model: they are the test twins.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from aggregator_data import CloudSet  # noqa: E402
from aggregator_model import Aggregator, load_checkpoint  # noqa: E402
from export_files import TEST_SEQUENCES, check_options  # noqa: E402
from train_aggregator import embed  # noqa: E402

from voloc.aggregate import aggregator_input  # noqa: E402
from voloc.atomic import write_json  # noqa: E402
from voloc.recall import TRUE_POSITIVE_RADIUS_M, recall_at_k  # noqa: E402


@torch.no_grad()
def descriptors(model, cs: CloudSet, variant: int) -> np.ndarray:
    road = getattr(model, "canonical", True) is False   # a road-frame model: its clouds turned by the caller
    clouds = [aggregator_input(c[:, :3], c[:, 3:]) for c in (cs.cloud(i, variant, road) for i in range(len(cs)))]
    return embed(model, clouds).numpy()


def load_casts(cache: Path, seq: str, kinds) -> tuple[CloudSet, CloudSet, np.ndarray]:
    """The two casts' caches of ``seq`` (kinds A, B) and the windows of B that are queries (every 4th)."""
    paths = [cache / f"{k}-{seq}.npz" for k in kinds]
    if len(paths) != 2 or not all(p.is_file() for p in paths):
        raise SystemExit(f"--casts {','.join(kinds)}: need two kinds with {cache}/<kind>-{seq}.npz each")
    a, b = (CloudSet(p) for p in paths)
    if len(a) != len(b) or not np.allclose(a.centres, b.centres):
        raise SystemExit(f"--casts {','.join(kinds)}: the two caches of {seq} are not casts of the same windows")
    return a, b, np.arange(0, len(b), 4)


def casts_probe(model, casts) -> dict:
    """The model's recall of cast B's query windows against all of cast A's (``casts``: :func:`load_casts`)."""
    a, b, pick = casts
    learnt = recall_at_k(a.centres, descriptors(model, a, 0), b.centres[pick], descriptors(model, b, 0)[pick])
    return {"casts_recall_at_1": round(learnt["recall_at_1"], 2), "casts_recall_at_5": round(learnt["recall_at_5"], 2),
            "casts_n": learnt["n_queries"]}


def casts_scan_context(casts) -> dict:
    """Scan Context's recall on the same casts' compressed xyz: the bar, the same for every checkpoint."""
    from voloc.scancontext import rank

    a, b, pick = casts
    sc = recall_at_k(a.centres, None, b.centres[pick], None, ranking=rank(
        [b.cloud(i, 0)[:, :3] for i in pick], [a.cloud(i, 0)[:, :3] for i in range(len(a))], 25))
    return {"casts_scan_context_recall_at_1": round(sc["recall_at_1"], 2)}


def validate(model, cache: Path, seq: str, casts=None) -> dict:
    model.eval()
    maps = CloudSet(cache / f"map-{seq}.npz")
    if maps.variants < 2:
        raise SystemExit(f"map-{seq}.npz has {maps.variants} yaw variant: the LiDAR queries need a second one "
                         "(aggregator_data.py --variants 3)")
    db = descriptors(model, maps, 0)
    q = descriptors(model, maps, 1)
    order = np.argsort(((q[:, None, :] - db[None, :, :]) ** 2).sum(-1), axis=1)
    n = len(order)
    ranking = order[order != np.arange(n)[:, None]].reshape(n, n - 1)  # a sub-map never answers itself
    gap = np.linalg.norm(maps.centres[:, None] - maps.centres[None], axis=2)
    np.fill_diagonal(gap, np.inf)
    has_neighbour = (gap <= TRUE_POSITIVE_RADIUS_M).any(axis=1)  # the others have no true answer: skipped
    lidar = recall_at_k(maps.centres, db, maps.centres[has_neighbour], q[has_neighbour],
                        ranking=ranking[has_neighbour])
    out = {"seq": seq, "lidar_neighbour_recall_at_1": round(lidar["recall_at_1"], 2),
           "lidar_neighbour_recall_at_5": round(lidar["recall_at_5"], 2), "lidar_n": lidar["n_queries"],
           "lidar_skipped": int(n - has_neighbour.sum())}
    qref = cache / f"qref-{seq}.npz"
    if qref.is_file():
        qs = CloudSet(qref)
        image = recall_at_k(maps.centres, db, qs.centres, descriptors(model, qs, 0))
        out.update(image_recall_at_1=round(image["recall_at_1"], 2), image_recall_at_5=round(image["recall_at_5"], 2),
                   image_n=image["n_queries"])
    if casts is not None:
        out.update(casts_probe(model, casts))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoints", nargs="+", type=Path)
    ap.add_argument("--cache", type=Path, required=True)
    ap.add_argument("--seq", default="03", help="the held-out twin (default 03)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--casts", default=None, metavar="A,B", help="two cache kinds with two casts of the same pseudo "
                    "query windows: also measure the two-casts probe (see above)")
    args = ap.parse_args(argv)
    check_options(ap, args, {"threads": (True, 1, True)})
    torch.set_num_threads(args.threads)
    if args.seq in TEST_SEQUENCES:
        raise SystemExit(f"--seq {args.seq} is a test twin: validate on the twin held out of training (03)")
    if not (args.cache / f"map-{args.seq}.npz").is_file():
        raise SystemExit(f"{args.cache / f'map-{args.seq}.npz'} not found: run aggregator_data.py for {args.seq}")
    casts = load_casts(args.cache, args.seq, args.casts.split(",")) if args.casts else None
    bar = casts_scan_context(casts) if casts is not None else {}   # once: it does not depend on the checkpoint
    results = []
    checkpoints = [load_checkpoint(Path(p), "checkpoint") for p in args.checkpoints]   # all read before any runs
    for path, ck in zip(args.checkpoints, checkpoints):
        model = Aggregator(**ck["config"])
        model.load_state_dict(ck["model"])
        rec = {"checkpoint": str(path), "step": ck.get("step"), **validate(model, args.cache, args.seq, casts), **bar}
        print(json.dumps(rec), flush=True)
        results.append(rec)
    if args.json:
        write_json(args.json, results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
