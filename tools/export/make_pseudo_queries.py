"""Pseudo query clouds without camera images: what our VO would triangulate, cast straight from a twin's world.

    python tools/export/make_pseudo_queries.py --poses ../shared/data/kitti/poses --out PSEUDO 00 01 02 04 05 06 08 09

A camera twin costs ~0.3 s of rendering per frame and our VO ~30 ms more (an hour for the eight training twins
on two cores); this costs a few ms per frame. For each window of 40 m of travel (every ``--step`` m, as
``make_queries.py`` cuts them) it takes every ``--keyframe-every``-th camera pose of the window, casts rays
through a jittered grid of pixels into the world, keeps a hit with a probability by material (``KEEP``: set so
that the share of road points matches our VO's real windows, see below), and moves it along its ray by a depth
error that grows with the square of the distance, as a triangulation over a short baseline does. The cloud is
then cropped, gravity-aligned and refined exactly like a VO query (``voloc.qpc``) and written in the format of
``make_queries.py`` (``raw``, ``refined``, ``centre``, ``frame``, ``start_m``), so ``aggregator_data.py
--queries PSEUDO`` caches it as a query kind.

Statistics to match (``--calibrate QUERIES``, the make_queries.py root of the same twins): the raw point count
per window and the share of points near the road of our VO's real windows (04: 1,864 vs 1,796 points, 0.59 vs
0.63 with the defaults).

Known differences from real VO queries, kept because the measured models (tools/export/README.md) were trained
on this output: a window keeps the map's yaw (a VO query has the VO's own; ``aggregator_data.py`` adds random-yaw
variants, but its variant 0 is then aligned with the sub-maps), and the last, partial grid cell of each image
row and column is clamped to the image edge, so the bottom image row (the road ~6 m ahead) gets a ray per
column. The first matters little: the aggregator turns every cloud to its principal axis before anything else,
and a model's R@1 on the test twins is the same with the query clouds turned by 0, 45, 90 or 180 degrees
(measured 2026-12-16); it reaches the model only through the GPC's axis-aligned grid.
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
from voloc.atomic import write_atomic, write_json
from voloc.qpc import QPCConfig, refine, window_frames, window_starts
from voloc.sim import world as W
from voloc.sim.render import Renderer
from voloc.sim.trajectory import kitti_camera, kitti_twin_trajectory
from voloc.sim.world import build_world

# Probability that a cast hit becomes a VO point, by material (index = voloc.sim.world material id).
KEEP = np.zeros(12, np.float32)
KEEP[[W.FACADE, W.WALL, W.FENCE, W.FOLIAGE, W.BARK, W.CAR, W.SIGN, W.POLE, W.CURB]] = 0.8
KEEP[[W.ROOF, W.GLASS]] = 0.4
KEEP[W.GROUND] = 1.0


def cast_window(renderer: Renderer, cams: np.ndarray, K: np.ndarray, size, grid_px: int, rng,
                max_range: float, depth_noise: float) -> np.ndarray:
    """VO-like points (map frame) seen from the camera poses ``cams`` (n, 4, 4)."""
    width, height = size
    out = []
    for pose in cams:
        # One ray per grid cell, at a random place inside it (stratified), never outside the image.
        uu, vv = np.meshgrid(np.arange(0.0, width, grid_px), np.arange(0.0, height, grid_px))
        uu = np.minimum(uu.ravel() + rng.uniform(0, grid_px, uu.size), width - 1)
        vv = np.minimum(vv.ravel() + rng.uniform(0, grid_px, vv.size), height - 1)
        rays = np.stack([(uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1], np.ones_like(uu)], 1)
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        dirs = rays @ pose[:3, :3].T
        origin = pose[:3, 3]
        t, prim = renderer.cast(np.broadcast_to(origin, dirs.shape), dirs)
        ok = (prim >= 0) & (t < max_range) & (t > 1.0)
        keep = ok & (rng.random(len(t)) < KEEP[renderer.world.material[np.where(ok, prim, 0)]])
        t, dirs = t[keep].astype(np.float64), dirs[keep]
        t = t + rng.normal(0.0, 1.0, len(t)) * depth_noise * t ** 2
        out.append(origin + dirs * t[:, None])
    return np.concatenate(out) if out else np.zeros((0, 3))


def camera_track(traj) -> tuple[np.ndarray, np.ndarray]:
    """Camera-0 poses in the map frame (n, 4, 4) and the distance travelled by the camera up to each frame (n,)."""
    cams = traj.map_from_velo @ np.linalg.inv(traj.cam_from_velo)
    steps = np.linalg.norm(np.diff(cams[:, :3, 3], axis=0), axis=1)
    return cams, np.concatenate([[0.0], np.cumsum(steps)])


def pseudo_queries(traj, world, rng, *, camera_sequence: str = "04", step: float = 5.0, keyframe_every: int = 3,
                   grid_px: int = 34, max_range: float = 40.0, depth_noise: float = 0.004):
    """Yield one dict per window of travel (``start_m``, ``frame``, ``centre``, ``raw``, ``refined``), clouds in
    the gravity-aligned frame of the box centre like a VO query's; windows with too few points are skipped. The
    windows and their centre frames are those of ``voloc.qpc`` (``window_starts``, ``window_frames``) over the
    ground-truth travelled distance."""
    renderer = Renderer(world, threads=1)
    P0, size = kitti_camera(camera_sequence)
    cams, dist = camera_track(traj)
    positions = cams[:, :3, 3]
    config = QPCConfig(step_m=step)
    half = np.asarray(config.box_m) / 2.0
    up = np.array([0.0, 0.0, config.box_centre_above_camera_m])
    for start in window_starts(float(dist[-1]), config):
        frames, centre_frame = window_frames(dist, start, config)
        centre = positions[centre_frame] + up
        pts = cast_window(renderer, cams[frames[::keyframe_every]], P0[:, :3], size, grid_px, rng, max_range,
                          depth_noise)
        raw = pts - centre
        raw = raw[np.all(np.abs(raw) <= half, axis=1)]
        if len(raw) >= config.min_points:
            refined, _ = refine(raw, config)
            refined = refined[np.all(np.abs(refined) <= half, axis=1)]
            yield {"start_m": start, "frame": centre_frame, "centre": centre, "raw": raw.astype(np.float32),
                   "refined": refined.astype(np.float32)}


def make_sequence(pose_file: Path, seq: str, out: Path, args) -> dict:
    traj = kitti_twin_trajectory(pose_file, seq, level=not args.recorded_heights)
    world = build_world(args.seed, traj)
    rng = np.random.default_rng([args.seed, int(seq) if seq.isdigit() else 0, 0x95E0 + args.cast])
    options = {k: getattr(args, k) for k in CAST_KEYS}
    raw_counts, ground_share = [], []
    n_windows = len(window_starts(float(camera_track(traj)[1][-1]), QPCConfig(step_m=args.step)))
    for q in pseudo_queries(traj, world, rng, camera_sequence=seq if seq.isdigit() else "04", **options):
        buf = io.BytesIO()
        np.savez_compressed(buf, **q)
        write_atomic(out / f"q{int(round(q['start_m'] * 100)):07d}.npz", [buf.getvalue()])
        raw_counts.append(len(q["raw"]))
        ground_share.append(ground_fraction(q["raw"]))
    return {"sequence": seq, "windows": len(raw_counts), "empty": n_windows - len(raw_counts),
            "raw_points_median": float(np.median(raw_counts or [0])),
            "ground_share_mean": float(np.mean(ground_share or [0])), "config": cast_config(args)}


CAST_KEYS = ("step", "keyframe_every", "grid_px", "max_range", "depth_noise")


def cast_config(args) -> dict:
    """What a folder's windows depend on, as its DONE records it."""
    return {**{k: getattr(args, k) for k in CAST_KEYS}, "seed": args.seed, "cast": args.cast,
            "recorded_heights": args.recorded_heights}


def check_done(folder: Path, args) -> None:
    """A finished folder is reused only if it was cast with the settings asked for; else a clear stop. DONE files
    from before ``--cast`` (2026-12-17) were cast 0; those from before ``recorded_heights`` was recorded cannot
    tell, which is said and not checked."""
    done = json.loads((folder / "DONE").read_text())
    made = {"cast": 0, **done.get("config", {})}
    asked = cast_config(args)
    if "recorded_heights" not in made:
        print(f"{folder}: its DONE does not record whether the twin's revisits were levelled "
              "(--recorded-heights); not checked", flush=True)
        asked.pop("recorded_heights")
    changed = {k: (made.get(k), v) for k, v in asked.items() if made.get(k) != v}
    if changed:
        raise SystemExit(f"{folder} was cast with other settings (was, asked): {changed}; use another --out")


def ground_fraction(raw: np.ndarray) -> float:
    """Share of a query's points on or near the road (lower than 1.2 m below the camera; the camera is 1.65 m up)."""
    return float(np.mean(raw[:, 2] < -QPCConfig().box_centre_above_camera_m - 1.2))


def real_stats(folder: Path) -> dict:
    """The same statistics of the real VO windows in ``folder`` (make_queries.py output)."""
    counts, ground = [], []
    files = sorted(folder.glob("q*.npz"))
    if not files:
        raise SystemExit(f"--calibrate: no q*.npz in {folder} (make_queries.py writes QUERIES/<seq>/q*.npz)")
    for f in files:
        with np.load(f) as d:
            raw = d["raw"]
        counts.append(len(raw))
        ground.append(ground_fraction(raw))
    return {"windows": len(counts), "raw_points_median": float(np.median(counts)),
            "ground_share_mean": float(np.mean(ground))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sequences", nargs="+")
    ap.add_argument("--poses", type=Path, required=True, help="folder with the KITTI ground-truth poses XX.txt")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--seed", type=int, default=0, help="world seed (the twins' default is 0)")
    ap.add_argument("--cast", type=int, default=0, help="another draw of the same windows' ray jitter, keep rule "
                    "and depth noise (the two-casts probe of validate_aggregator.py --casts; default 0)")
    ap.add_argument("--step", type=float, default=5.0, help="m of travel between window starts (default 5)")
    ap.add_argument("--recorded-heights", action="store_true",
                    help="the twins' worlds with the pose files' heights kept, as `voloc sim twin --recorded-heights`")
    ap.add_argument("--keyframe-every", type=int, default=3, help="cast from every N-th frame of a window")
    ap.add_argument("--grid-px", type=int, default=34, help="pixel spacing of the cast rays")
    ap.add_argument("--max-range", type=float, default=40.0, help="m; farther hits are not triangulated")
    ap.add_argument("--depth-noise", type=float, default=0.004, help="depth error sigma / distance^2 (1/m)")
    ap.add_argument("--calibrate", type=Path, default=None, help="make_queries.py output root: print each "
                    "sequence's real VO window statistics beside the pseudo ones")
    args = ap.parse_args(argv)
    check_options(ap, args, {"step": (False, 0, False), "max_range": (False, 0, False), "cast": (True, 0, True),
                             "keyframe_every": (True, 1, True), "grid_px": (True, 1, True),
                             "depth_noise": (False, 0, True)})
    args.sequences = [f"{int(s):02d}" if s.isdigit() else s for s in args.sequences]  # as voloc sim twin
    missing = [str(args.poses / f"{s}.txt") for s in args.sequences if not (args.poses / f"{s}.txt").is_file()]
    if missing:
        raise SystemExit(f"pose file(s) not found: {', '.join(missing)} (--poses must hold XX.txt)")
    for seq in args.sequences:
        out = args.out / seq
        if (out / "DONE").is_file():
            check_done(out, args)
            print(f"{seq}: done already")
            continue
        out.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        stats = make_sequence(args.poses / f"{seq}.txt", seq, out, args)
        stats["seconds"] = round(time.perf_counter() - t0, 1)
        write_json(out / "DONE", stats)
        print(json.dumps(stats), flush=True)
        if args.calibrate:
            print("real:", json.dumps(real_stats(args.calibrate / seq)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
