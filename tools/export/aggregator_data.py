"""Cached compressed clouds for the aggregator: sub-maps and query clouds through the shipped GPC encoder.

    python tools/export/aggregator_data.py --submaps SUBMAPS --queries QUERIES --out CACHE 00 01 ... [--variants 3]

For each sequence and kind, ``CACHE/<kind>-<seq>.npz`` holds every cloud in ``variants`` versions, each rotated
by a yaw about its box centre, cropped back to the 40 x 40 x 15 m box, compressed by the int8 GPC encoder and
snapped to the map file's grid (:func:`voloc.aggregate.snap_to_map_grid`), i.e. exactly what a map file or a
device would feed the aggregator. Variant 0 has yaw 0 (a sub-map's map frame; a query's own VO frame, whose yaw
is arbitrary w.r.t. the map anyway); the other variants have a random yaw (seeded by sequence, cloud, variant).

Kinds: ``map`` (LiDAR sub-maps), ``view`` (their camera views, ``voloc.camview``: variant v is the view made
with seed v, then turned by the variant's yaw), ``qraw`` (VO query clouds, cropped, not refined), ``qref``
(refined).
Arrays: ``points`` (sum M, 6) float32 (xyz m + 3 features), ``offsets`` (n * variants + 1,), ``centres`` (n, 3)
map frame, ``keys`` (n,) sub-map ids or window starts (cm), ``frames`` (n,), ``variants``.
Re-running skips the files that exist.
"""

from __future__ import annotations

import argparse
import functools
import io
import sys
import time
import zlib
from pathlib import Path

import numpy as np

from export_files import check_options

from voloc.aggregate import snap_to_map_grid
from voloc.atomic import write_atomic
from voloc.camview import ViewConfig, drive_neighbours, view_cloud
from voloc.gpc import GPCEncoder
from voloc.gpccli import default_encoder_path

HALF = np.array([20.0, 20.0, 7.5])
KINDS = ("map", "view", "qraw", "qref")
SUBMAP_KINDS = ("map", "view")   # made from the sub-map folder; the others from the query folder


def rotate_crop(points: np.ndarray, yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    r = np.asarray(points, np.float64) @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]).T
    return r[np.all(np.abs(r) <= HALF, axis=1)]


def variant_yaw(seq: str, key: int, variant: int, kind: str) -> float:
    if variant == 0:
        return 0.0
    seed = zlib.crc32(f"{kind}/{seq}/{key}/{variant}".encode())
    return float(np.random.default_rng(seed).uniform(0.0, 2.0 * np.pi))


def _sources(kind: str, seq: str, submaps: Path, queries: Path):
    """(key, centre, frame, points) of every cloud of this kind and sequence; for ``view`` the points are a
    function of the variant (its camera views' seed)."""
    if kind == "map":
        for f in sorted((submaps / seq).glob("*.npz")):
            with np.load(f) as d:
                yield int(f.stem), d["center"], int(d["frame"]), d["points"]
    elif kind == "view":   # every centre first: a view looks along the drive to the neighbouring keys
        files = sorted((submaps / seq).glob("*.npz"))
        heads = []
        for f in files:
            with np.load(f) as d:
                heads.append((int(f.stem), d["center"], int(d["frame"])))
        centres = np.array([h[1] for h in heads]).reshape(-1, 3)
        around = drive_neighbours([seq] * len(heads), [h[2] for h in heads], centres)
        for f, (key, centre, frame), (before, after) in zip(files, heads, around):
            with np.load(f) as d:
                points = d["points"]
            near = [centres[i] if i >= 0 else None for i in (before, after)]
            yield key, centre, frame, lambda v, p=points, c=centre, n=near, k=key: view_cloud(
                p, c, *n, config=ViewConfig(seed=v), key=k)
    else:
        field = "raw" if kind == "qraw" else "refined"
        for f in sorted((queries / seq).glob("q*.npz")):
            with np.load(f) as d:
                yield int(f.stem[1:]), d["centre"], int(d["frame"]), d[field]


def build(kind: str, seq: str, submaps: Path, queries: Path, out: Path, variants: int, encoder: GPCEncoder) -> Path:
    path = out / f"{kind}-{seq}.npz"
    if path.is_file():
        return path
    clouds, offsets, centres, keys, frames = [], [0], [], [], []
    t0 = time.perf_counter()
    for key, centre, frame, points in _sources(kind, seq, submaps, queries):
        for v in range(variants):
            local = rotate_crop(points(v) if callable(points) else points, variant_yaw(seq, key, v, kind))
            if len(local) < 3:
                c = np.zeros((0, 6), np.float32)
            else:
                xyz, feat = encoder.encode(local)
                xyz, feat = snap_to_map_grid(xyz, feat)
                c = np.concatenate([xyz, feat], axis=1)
            clouds.append(c)
            offsets.append(offsets[-1] + len(c))
        centres.append(centre)
        keys.append(key)
        frames.append(frame)
    if not keys:
        where = submaps / seq if kind in SUBMAP_KINDS else queries / seq
        raise SystemExit(f"no {kind} clouds for sequence {seq} in {where}")
    buf = io.BytesIO()
    np.savez(buf, points=np.concatenate(clouds).astype(np.float32), offsets=np.array(offsets, np.int64),
             centres=np.array(centres, np.float64), keys=np.array(keys, np.int64), frames=np.array(frames, np.int64),
             variants=variants)
    write_atomic(path, [buf.getvalue()])
    print(f"{path.name}: {len(keys)} clouds x {variants} variants, {offsets[-1] / len(clouds):.0f} compressed "
          f"points each, {time.perf_counter() - t0:.0f} s", flush=True)
    return path


class CloudSet:
    """One cache file in memory: ``cloud(i, v)`` -> (M, 6) float32."""

    def __init__(self, path: Path):
        with np.load(path) as d:
            self.points, self.offsets = d["points"], d["offsets"]
            self.centres, self.keys, self.frames = d["centres"], d["keys"], d["frames"]
            self.variants = int(d["variants"])
        name = Path(path).stem
        self.kind, self.seq = name.split("-", 1)
        self.path = Path(path)

    @functools.cached_property
    def road(self) -> np.ndarray | None:
        """(n, variants) the drive's direction at each cloud in each variant's frame (``road_frame``): sub-maps
        from their key positions, query clouds from the sidecar ``<kind>-<seq>.road.npy`` (``query_roads.py``);
        None for a query cache without one. A linked cache file's yaws are those of the file it links to. Made on
        first use: only road-frame runs read it."""
        from road_frame import submap_road_angles

        real = self.path.resolve()
        kind, seq = real.stem.split("-", 1)
        if kind in SUBMAP_KINDS:
            base = submap_road_angles(self.centres, self.frames)
        else:
            side = real.with_name(real.stem + ".road.npy")
            if not side.is_file():
                return None
            base = np.load(side)
            if len(base) != len(self.keys):
                raise SystemExit(f"{side}: {len(base)} road angles for {len(self.keys)} clouds")
        yaws = np.array([[variant_yaw(seq, int(k), v, kind) for v in range(self.variants)] for k in self.keys])
        return base[:, None] + yaws

    def __len__(self) -> int:
        return len(self.keys)

    def road_angle(self, i: int, v: int) -> float:
        """Cloud ``i``'s road direction in variant ``v``'s frame; ``SystemExit`` naming the cache without any."""
        if self.road is None:
            raise SystemExit(f"no road angles for {self.kind}-{self.seq} (run query_roads.py for its query clouds)")
        return float(self.road[i, v])

    def cloud(self, i: int, v: int = 0, road: bool = False) -> np.ndarray:
        """Cloud ``i`` in variant ``v``; ``road``: turned into its road frame (``road_frame.to_road_frame``)."""
        j = i * self.variants + v
        c = self.points[self.offsets[j]:self.offsets[j + 1]]
        if not road:
            return c
        from road_frame import to_road_frame

        return to_road_frame(c, self.road_angle(i, v))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sequences", nargs="+")
    ap.add_argument("--submaps", required=True)
    ap.add_argument("--queries", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--kinds", default=",".join(KINDS))
    ap.add_argument("--variants", type=int, default=3)
    ap.add_argument("--encoder", default=None, help="GPC encoder (default: the shipped int8 one)")
    args = ap.parse_args(argv)
    kinds = [k.strip() for k in args.kinds.split(",") if k.strip()]
    if unknown := [k for k in kinds if k not in KINDS]:
        ap.error(f"--kinds {','.join(unknown)}: not one of {', '.join(KINDS)}")
    check_options(ap, args, {"variants": (True, 1, True)})
    for flag, folder, used in (("--submaps", args.submaps, set(kinds) & set(SUBMAP_KINDS)),
                               ("--queries", args.queries, set(kinds) - set(SUBMAP_KINDS))):
        if used and not Path(folder).is_dir():
            ap.error(f"{flag} {folder}: no such folder (read for --kinds {','.join(sorted(used))})")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    encoder = GPCEncoder(args.encoder or default_encoder_path(), threads=1)
    for seq in args.sequences:
        for kind in kinds:
            src = Path(args.submaps if kind in SUBMAP_KINDS else args.queries) / seq
            if kind not in SUBMAP_KINDS and not (src / "DONE").is_file():
                print(f"{kind}-{seq}: no finished query folder {src}, skipped", flush=True)
                continue
            build(kind, seq, Path(args.submaps), Path(args.queries), out, args.variants, encoder)
    return 0


if __name__ == "__main__":
    sys.exit(main())
