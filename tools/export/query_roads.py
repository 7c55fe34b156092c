"""Road angles of cached query clouds: the direction of each window's camera path in its box frame.

    python tools/export/query_roads.py --twins TWINS_CAM --queries QUERIES --cache CACHE 00 05 ... [--kinds qref,qraw]

For ``train_aggregator.py --road-frame``: re-cuts every window of ``QUERIES/<seq>/vo.npz`` (``make_queries.py``'s
VO run, not run again) to get its camera path, and writes ``CACHE/<kind>-<seq>.road.npy`` ((n,) radians, one per
cached cloud in the cache's order, variant 0's frame) beside each cache file (to the file a link points at).
"""

from __future__ import annotations

import argparse
import io
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from road_frame import path_angle  # noqa: E402

from voloc.atomic import write_atomic  # noqa: E402
from voloc.kitti import load_sequence  # noqa: E402
from voloc.qpc import QPCConfig, build_qpc, travelled_distance  # noqa: E402
from voloc.recallcli import run_vo_cached  # noqa: E402


def window_angles(twin_dir: Path, vo: Path, starts_m: np.ndarray) -> np.ndarray:
    seq = load_sequence(twin_dir)
    result = run_vo_cached(seq, vo)
    config, dist = QPCConfig(), travelled_distance(result)
    out = np.full(len(starts_m), np.nan)
    for n, start in enumerate(starts_m):
        q = build_qpc(result, float(start), config, dist, refined=False)
        if q is not None and q.path is not None:
            out[n] = path_angle(q.path)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sequences", nargs="+")
    ap.add_argument("--twins", required=True, type=Path, help="root of the camera twins (sequences/)")
    ap.add_argument("--queries", required=True, type=Path, help="make_queries.py's output (<seq>/vo.npz)")
    ap.add_argument("--cache", required=True, type=Path)
    ap.add_argument("--kinds", default="qref")
    args = ap.parse_args(argv)
    for seq in args.sequences:
        for kind in args.kinds.split(","):
            cache = (args.cache / f"{kind}-{seq}.npz").resolve()
            if not cache.is_file():
                raise SystemExit(f"{cache}: not found")
            with np.load(cache) as d:
                keys = d["keys"]
            angles = window_angles(args.twins / "sequences" / seq, args.queries / seq / "vo.npz", keys / 100.0)
            buf = io.BytesIO()
            np.save(buf, angles)
            write_atomic(cache.with_name(cache.stem + ".road.npy"), [buf.getvalue()])
            print(f"{kind}-{seq}: {len(angles)} windows, {int(np.isnan(angles).sum())} without a path", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
