"""Query clouds for training and evaluating the aggregator: run our VO on camera twins and cut its QPCs.

    voloc sim twin 00 --no-lidar --seed 0 --out TWINS        # the camera twin of a LiDAR twin (same world)
    python tools/export/make_queries.py --twins TWINS --out QUERIES 00 05 06 ...

For every sequence: the VO runs once over the images (single thread; ``QUERIES/<seq>/vo.npz`` keeps the whole run,
so re-running skips it), then the run is cut into windows of 40 m every ``--step`` m of travel (5 m for training;
the benchmark's 20 m windows are the subset starting at multiples of 20 m). Each window is written as
``QUERIES/<seq>/q<start_cm>.npz`` with

- ``raw``: the cropped, gravity-aligned VO points around the box centre, before refinement (N, 3) float32;
- ``refined``: the same after :func:`voloc.qpc.refine` (outlier removal, densification, voxel de-dup);
- ``centre``: the ground-truth box centre in the map frame (the velodyne frame of the first scan): the camera
  position of the window's centre frame from the twin's pose file, raised by the QPC's 4 m;
- ``frame``, ``start_m``.

The ground truth is used for labels only (which sub-maps are positives); the clouds themselves come from the VO
with its own metric scale and gravity. A ``DONE`` file marks a finished sequence.
"""

from __future__ import annotations

import argparse
import io
import json
import sys
import time
from pathlib import Path

import numpy as np

from export_files import check_options

from voloc.atomic import write_atomic
from voloc.kitti import load_sequence
from voloc.qpc import QPCConfig, build_qpc, refine, travelled_distance, window_starts
from voloc.recallcli import run_vo_cached, true_centres


def cut_queries(seq, result, out: Path, step_m: float) -> dict:
    config = QPCConfig(step_m=step_m)
    dist = travelled_distance(result)
    written, empty = 0, 0
    for start in window_starts(float(dist[-1]), config):
        qpc = build_qpc(result, start, config, dist, refined=False)
        if qpc is None:
            empty += 1
            continue
        raw = qpc.points
        refined, _ = refine(raw, config)
        refined = refined[np.all(np.abs(refined) <= np.asarray(config.box_m) / 2, axis=1)]
        (centre,) = true_centres(seq, [qpc])
        buf = io.BytesIO()
        np.savez_compressed(buf, raw=raw.astype(np.float32), refined=refined.astype(np.float32),
                            centre=centre, frame=qpc.centre_frame, start_m=start)
        write_atomic(out / f"q{int(round(start * 100)):07d}.npz", [buf.getvalue()])
        written += 1
    return {"windows": written, "empty": empty, "step_m": step_m, "path_m": float(dist[-1])}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sequences", nargs="+")
    ap.add_argument("--twins", required=True, help="root of the camera twins (sequences/, poses/)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--step", type=float, default=5.0, help="m of travel between window starts (default 5)")
    args = ap.parse_args(argv)
    check_options(ap, args, {"step": (False, 0, False)})
    twins = Path(args.twins)
    missing = [n for n in args.sequences if not (twins / "sequences" / n).is_dir()
               or not (twins / "poses" / f"{n}.txt").is_file()]
    if missing:   # every name checked before the first VO run, which takes minutes
        have = sorted(p.name for p in (twins / "sequences").iterdir()) if (twins / "sequences").is_dir() else []
        ap.error(f"{' '.join(missing)}: no camera twin (sequences/NAME and poses/NAME.txt) in --twins {twins}"
                 + (f"; it has {' '.join(have)}" if have else ""))
    for name in args.sequences:
        out = Path(args.out) / name
        if (out / "DONE").is_file():
            done = json.loads((out / "DONE").read_text())
            if done.get("step_m", args.step) != args.step:
                raise SystemExit(f"{out}: cut every {done['step_m']:g} m, not --step {args.step:g}: "
                                 "choose another --out (or delete the folder)")
            print(f"{name}: done already")
            continue
        out.mkdir(parents=True, exist_ok=True)
        seq = load_sequence(twins / "sequences" / name, poses=twins / "poses" / f"{name}.txt")
        t0 = time.perf_counter()
        result = run_vo_cached(seq, out / "vo.npz", progress=lambda i, n: print(
            f"  {name}: frame {i}/{n} ({time.perf_counter() - t0:.0f} s)", flush=True))
        stats = cut_queries(seq, result, out, args.step)
        stats.update(sequence=name, frames=len(seq), tracked_fraction=result.tracked_fraction)
        (out / "DONE").write_text(json.dumps(stats, indent=2) + "\n")
        print(f"{name}: {stats}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
