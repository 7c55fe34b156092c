"""Cut the LiDAR twins of KITTI sequences into sub-maps for training, without writing the scans.

Each sequence's world is built from its ground-truth trajectory, its HDL-64E scans are rendered by worker
processes in frame order and streamed straight into ``voloc.mapbuild.submaps_from_scans``; every sub-map is
saved as ``OUT/<seq>/<id>.npz`` (``points`` relative to the box centre, ``center``, ``frame``, ``sequence``),
the format ``train_gpc.py --data`` reads. A finished sequence gets ``OUT/<seq>/DONE`` (with the config and
timings) and is skipped on the next run, so the job can be interrupted and restarted.

    python tools/export/make_submaps.py --poses ../shared/data/kitti/poses --out /work/data/submaps \
        --sequences 00 01 02 03 04 05 06 08 09 07 10
"""

from __future__ import annotations

import argparse
import json
import logging
import multiprocessing as mp
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from export_files import check_options

from voloc.mapbuild import SubmapConfig, submaps_from_scans
from voloc.sim.trajectory import kitti_twin_trajectory
from voloc.sim.world import build_world

log = logging.getLogger("make_submaps")
_WORKER: dict = {}


def _init(world, traj):
    from voloc.sim.render import Renderer

    _WORKER.update(renderer=Renderer(world, threads=1), traj=traj)


def _scan(i: int) -> np.ndarray:
    return _WORKER["renderer"].lidar(_WORKER["traj"].map_from_velo[i], frame=i)


def cut_sequence(pose_file: Path, seq: str, out: Path, seed: int, workers: int, config: SubmapConfig,
                 recorded_heights: bool = False) -> dict:
    folder = out / seq
    if (folder / "DONE").is_file():
        done = json.loads((folder / "DONE").read_text())
        # folders cut before the revisits were levelled (2026-12-17, session 15) say nothing: recorded heights
        cut_with = {**done["config"], "seed": done["seed"], "recorded_heights": done.get("recorded_heights", True)}
        asked = {**json.loads(json.dumps(config.to_dict())), "seed": seed, "recorded_heights": recorded_heights}
        if cut_with != asked:
            changed = {k: (cut_with.get(k), v) for k, v in asked.items() if cut_with.get(k) != v}
            raise SystemExit(f"{folder} was cut with other settings (was, asked): {changed}; use another --out")
        return done
    tmp = out / f".{seq}.incomplete"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    t0 = time.time()
    traj = kitti_twin_trajectory(pose_file, seq, level=not recorded_heights)
    world = build_world(seed, traj)
    ctx = mp.get_context("fork")
    with ctx.Pool(workers, initializer=_init, initargs=(world, traj)) as pool:
        scans = pool.imap(_scan, range(len(traj)), chunksize=4)
        served = {"next": 0}

        def scan(i: int) -> np.ndarray:
            # submaps_from_scans asks for every scan once, in order; the pool renders ahead of it.
            assert i == served["next"], (i, served["next"])
            served["next"] += 1
            return next(scans)

        def progress(done, total):
            if done % 200 == 0 or done == total:
                log.info("%s: %d/%d scans (%.0f s)", seq, done, total, time.time() - t0)

        n = 0
        for segment, points in submaps_from_scans(scan, traj.map_from_velo, seq, config, progress):
            np.savez(tmp / f"{segment.id:05d}.npz", points=points, center=np.array(segment.center),
                     frame=segment.frame, sequence=segment.sequence)
            n += 1
        for _ in range(served["next"], len(traj)):  # drain scans nobody asked for (none reach a box)
            next(scans)
    info = {"sequence": seq, "seed": seed, "recorded_heights": recorded_heights, "scans": len(traj), "submaps": n,
            "seconds": time.time() - t0,
            "world": world.counts, "config": config.to_dict()}
    (tmp / "DONE").write_text(json.dumps(info, indent=2) + "\n")
    shutil.rmtree(folder, ignore_errors=True)
    os.replace(tmp, folder)
    return info


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--poses", type=Path, required=True, help="folder with the KITTI ground-truth poses XX.txt")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--sequences", nargs="+", default=["00", "01", "02", "03", "04", "05", "06", "08", "09"])
    ap.add_argument("--seed", type=int, default=0, help="world seed (the twins' default is 0)")
    ap.add_argument("--workers", type=int, default=max(1, (os.cpu_count() or 2) - 1))
    ap.add_argument("--max-range", type=float, default=SubmapConfig.max_range, metavar="M",
                    help=f"drop points farther than M from their scanner (default {SubmapConfig.max_range:g}; the "
                         "shipped GPC and aggregator were trained on sub-maps cut with 50)")
    ap.add_argument("--recorded-heights", action="store_true",
                    help="keep the pose files' heights where a drive revisits a road at another height, as "
                         "`voloc sim twin --recorded-heights` (the shipped models' training data)")
    args = ap.parse_args(argv)
    try:
        config = SubmapConfig(max_range=args.max_range)
    except ValueError as exc:
        ap.error(f"--max-range: {exc}")
    check_options(ap, args, {"workers": (True, 1, True)})
    missing = [seq for seq in args.sequences if not (args.poses / f"{seq}.txt").is_file()]
    if missing:   # every name checked before the first cut, which takes minutes to hours
        have = sorted(p.stem for p in args.poses.glob("*.txt")) if args.poses.is_dir() else []
        ap.error(f"--sequences {' '.join(missing)}: no {' / '.join(f'{s}.txt' for s in missing)} in --poses "
                 f"{args.poses} (" + (f"it has {' '.join(have)})" if have else "no pose files there)"))
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    for seq in args.sequences:
        info = cut_sequence(args.poses / f"{seq}.txt", seq, args.out, args.seed, args.workers, config,
                            args.recorded_heights)
        log.info("%s: %d sub-maps from %d scans in %.0f s", seq, info["submaps"], info["scans"], info["seconds"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
