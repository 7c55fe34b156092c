"""``voloc bench storage MAP.vlmap --json OUT [--plot PNG]``: what the map costs and what it keeps.

The benchmark decodes every segment of a ``.vlmap`` with the GPC decoder, compares it with the original
sub-map it was built from, and sets the map's size against three references. The JSON it writes:

``segments``
    number of segments benchmarked (all of the map's, or the first ``--limit``).
``raw_bytes``
    float32 xyz of the original 0.1 m-voxelised sub-maps: ``12 * sum(points per sub-map)``.
``map_bytes``
    **the whole .vlmap file size** (preamble, JSON header with its per-segment meta, segment table,
    descriptor section and compressed points; nothing is left out). With ``--limit`` the file's bytes are
    apportioned: each benchmarked segment's own points chunk plus an equal share (``1 / S`` of the map's S
    segments) of everything else in the file. ``map_breakdown`` lists the parts (preamble + header, the
    ``segments``, ``descriptors`` and ``points`` sections).
``ratio_vs_raw``
    ``raw_bytes / map_bytes``.
``chamfer_m``
    mean over the segments of the symmetric chamfer distance (metres, not squared;
    :func:`voloc.gpc.chamfer_distance`, the mean of both directions' mean nearest-point distance) between the
    decoded sub-map (the points stored in the file, i.e. after the file's quantization, run through the
    decoder) and the original sub-map.
``draco_bytes_at_same_chamfer``
    Google Draco (DracoPy, point-cloud mode, compression level 10, each sub-map its own buffer, quantization
    over its bounding box). The position quantization bits are searched (a walk of one bit at a time from an
    estimate, which brackets the map's chamfer between b - 1 and b bits; the mean chamfer decreases with the
    bits): ``draco`` gives the bytes and mean chamfer at both. The reported figure is the linear interpolation
    in (mean chamfer, bytes) between them at the map's chamfer, which is what a Draco map whose sub-maps use
    b - 1 or b bits in the right proportion costs on average; ``draco.bytes_at_bits`` (b bits, chamfer <= the
    map's) is the conservative figure. ``null`` (with ``draco.error``) where DracoPy is not installed
    (``pip install 'voloc[bench]'``) or ``--no-draco``.
``zstd_only_bytes``
    zstd level 19 of the **float32** raw xyz, each sub-map compressed on its own (as the map does).
    ``zstd_uint16_bytes`` adds the same for the xyz quantized to uint16 at the map's own step
    (byte planes, the map file's coding without the GPC): what quantization alone buys.
``encode_ms_per_submap``
    mean wall time of :meth:`voloc.gpc.GPCEncoder.encode` (grid pyramid + ONNX encoder) of an original
    sub-map, onnxruntime on one intra-op thread; ``encode_ms_per_submap_max`` the slowest.
``decode_ms_per_submap``
    mean wall time to read one segment from the file (digest check, zstd, dequantization;
    ``MapFile.segment_points``) and decode it with :class:`voloc.gpc.GPCDecoder` on one thread.

Per-segment figures (points, bytes of each representation, chamfer) are under ``per_segment``.

**The original sub-maps** are matched to the map's segments by segment id. They come from

- ``--submaps DIR``: a folder of ``*.npz`` sub-maps (``points`` (N, 3) relative to the box centre, ``center``,
  ``frame``, ``sequence``), as ``voloc build-map --submaps`` reads them; a file's segment id is its stem
  (``00012.npz`` -> 12), or, where the stems are not integers, its rank in sorted order;
- ``--source SEQ_DIR``: a KITTI-layout sequence, re-cut with :mod:`voloc.mapbuild` using the sub-map config
  stored in the map's ``meta.submap_config`` and, when it is the map's own source, its ``meta.poses`` (the cut
  is deterministic, so the ids and points are the same);
- neither: the map's ``meta.submaps`` folder, else its ``meta.source`` sequence, as ``voloc build-map`` recorded.

A segment whose original is missing is an error. As a check that the originals are the ones the map was built
from, the re-encoded xyz (1.0 m cell barycentres) must equal the stored ones within the file's quantization
step; a mismatch is reported as a warning and in ``originals_match``.
"""

from __future__ import annotations

import logging
import math
import os
import sys
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .argtypes import positive_int
from .atomic import write_json
from .errors import DatasetError, require
from .mapfile import DEFAULT_BOX_SIZE, MapFile, Segment

log = logging.getLogger("voloc.storagebench")

ZSTD_LEVEL = 19
DRACO_COMPRESSION_LEVEL = 10
DRACO_BITS_RANGE = (2, 24)
REQUIRED_KEYS = ("segments", "raw_bytes", "map_bytes", "ratio_vs_raw", "chamfer_m", "draco_bytes_at_same_chamfer",
                 "zstd_only_bytes", "encode_ms_per_submap", "decode_ms_per_submap")

DecodeFn = Callable[[np.ndarray, np.ndarray], np.ndarray]  # (xyz (Nc, 3), features (Nc, F)) -> points (M, 3)
EncodeFn = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]  # points (N, 3) -> (xyz, features)


# ------------------------------------------------------------------------------------------ original sub-maps


_HALF_BOX = np.asarray(DEFAULT_BOX_SIZE, np.float32) / 2


def submap_folder(folder: str | os.PathLike) -> Iterator[tuple[Segment, np.ndarray]]:
    """The sub-maps of a folder of ``*.npz`` files (``points`` relative to the box centre, ``center``, ``frame``,
    ``sequence``) in file-name order, as ``(Segment, points (N, 3) float32)``; the id is the file's integer stem
    (else its rank), a missing ``frame`` the file's rank (the drive's order, which the map's route follows), a
    missing ``sequence`` the folder's name. ``DatasetError`` naming the file when it cannot be read or its points
    lie outside the 40 x 40 x 15 m box around its centre (absolute coordinates, most often)."""
    folder = Path(folder)
    files = sorted(folder.glob("*.npz"))
    if not files:
        raise DatasetError("no *.npz sub-maps", folder)
    numeric = all(f.stem.isdigit() for f in files)
    for rank, f in enumerate(files):
        try:
            with np.load(f, allow_pickle=False) as d:
                points = np.asarray(d["points"], dtype=np.float32)
                center = np.asarray(d["center"], dtype=np.float64).reshape(3)
                frame = int(d["frame"]) if "frame" in d.files else rank
                sequence = str(d["sequence"]) if "sequence" in d.files else folder.name
        except (OSError, KeyError, ValueError) as exc:
            raise DatasetError(f"unreadable sub-map: {exc}", f) from None
        if points.ndim != 2 or points.shape[1] < 3:
            raise DatasetError(f"points must be (N, 3), got {points.shape}", f)
        with np.errstate(invalid="ignore"):
            excess = float(np.max(np.abs(points[:, :3]) - _HALF_BOX, initial=0.0, where=np.isfinite(points[:, :3])))
        if excess > 0.05:   # build_map refused it only when writing, after every sub-map was encoded
            box = " x ".join(f"{v:g}" for v in 2 * _HALF_BOX)
            raise DatasetError(f"points lie up to {excess:.1f} m outside the {box} m box around the centre (sub-map "
                               "points must be relative to their box centre)", f)
        yield Segment(id=int(f.stem) if numeric else rank, sequence=sequence, frame=frame,
                      center=tuple(center)), points[:, :3]


def _config_from_meta(meta: Mapping) -> "object":
    from .mapbuild import SubmapConfig

    stored = dict(meta.get("submap_config") or {})
    stored.pop("z_offset", None)
    fields = SubmapConfig.__dataclass_fields__
    kwargs = {k: (tuple(v) if isinstance(v, list) else v) for k, v in stored.items() if k in fields}
    return SubmapConfig(**kwargs)


def load_originals(mf: MapFile, ids: list[int], submaps: str | None = None,
                   source: str | None = None) -> dict[int, np.ndarray]:
    """The original sub-maps of the segment ids ``ids`` (module docstring: ``--submaps``, ``--source``, meta)."""
    meta = mf.header.get("meta") or {}
    if submaps is None and source is None:
        if meta.get("submaps") and Path(meta["submaps"]).is_dir():
            submaps = meta["submaps"]
        elif meta.get("source") and Path(meta["source"]).is_dir():
            source = meta["source"]
        else:
            raise DatasetError("the map records no readable sub-map folder or source sequence "
                               "(meta.submaps / meta.source); pass --submaps DIR or --source SEQ_DIR", mf.name)
    wanted = set(ids)
    found: dict[int, np.ndarray] = {}
    if submaps is not None:
        items = submap_folder(submaps)
    else:
        from .kitti import load_sequence
        from .mapbuild import submaps as cut

        same = meta.get("source") and Path(source).resolve() == Path(meta["source"]).resolve()
        poses = meta.get("poses") if same else None   # the recorded poses belong to the recorded sequence
        items = cut(load_sequence(source, poses=poses), _config_from_meta(meta))
    for segment, points in items:
        if segment.id in wanted:
            found[segment.id] = points
    missing = sorted(wanted - set(found))
    if missing:
        raise DatasetError(f"no original sub-map for segment ids {missing[:10]}"
                           f"{' ...' if len(missing) > 10 else ''}", submaps or source)
    return found


# --------------------------------------------------------------------------------------------------- figures


def map_bytes_breakdown(mf: MapFile) -> dict:
    """The file's bytes by part: ``preamble_header`` (magic ... header JSON), then each section's length."""
    info = mf.info()
    parts = {"preamble_header": int(info["sections"][0]["offset"]) if info["sections"] else int(info["file_bytes"])}
    for sec in info["sections"]:
        parts[sec["name"]] = int(sec["length"])
    parts["file"] = int(info["file_bytes"])
    return parts


def segment_chunk_bytes(mf: MapFile) -> np.ndarray:
    """(S,) stored (compressed) bytes of each segment's points chunk."""
    return np.asarray(mf._lengths, dtype=np.int64).copy()  # noqa: SLF001 - the table the reader verified


def zstd_bytes(data: bytes, level: int = ZSTD_LEVEL) -> int:
    import zstandard

    return len(zstandard.ZstdCompressor(level=level).compress(data))


def uint16_planes(points: np.ndarray, origin: np.ndarray, step: np.ndarray) -> bytes:
    """xyz quantized like the map file (uint16 codes at ``step`` from ``origin``) as byte planes."""
    q = np.clip(np.rint((points.astype(np.float64) - origin) / step), 0, 65535).astype("<u2")
    return np.ascontiguousarray(q.T).view(np.uint8).reshape(3, len(points), 2).transpose(0, 2, 1).tobytes()


@dataclass
class DracoResult:
    bits: int
    bytes: list[int]
    chamfer: list[float]

    @property
    def total(self) -> int:
        return int(sum(self.bytes))

    @property
    def mean_chamfer(self) -> float:
        return float(np.mean(self.chamfer))


def draco_at(originals: list[np.ndarray], bits: int, chamfer_fn) -> DracoResult:
    """Draco-encode each cloud at ``bits`` position bits, decode it and measure bytes and chamfer."""
    draco = require("DracoPy", "bench", "DracoPy")
    sizes, chamfers = [], []
    for pts in originals:
        buf = draco.encode(np.ascontiguousarray(pts, dtype=np.float32), quantization_bits=int(bits),
                           compression_level=DRACO_COMPRESSION_LEVEL)
        decoded = np.asarray(draco.decode(buf).points, dtype=np.float32).reshape(-1, 3)
        sizes.append(len(buf))
        chamfers.append(chamfer_fn(decoded, pts))
    return DracoResult(bits=int(bits), bytes=sizes, chamfer=chamfers)


def draco_search(originals: list[np.ndarray], target: float, chamfer_fn, start: int | None = None) -> dict:
    """Bracket ``target`` (mean chamfer) between b - 1 and b Draco position bits and interpolate the bytes."""
    lo_bits, hi_bits = DRACO_BITS_RANGE
    if start is None:  # uniform quantization over a ~40 m box: mean error ~ 0.5 step
        extent = float(np.median([np.ptp(p, axis=0).max() for p in originals]))
        start = round(math.log2(max(extent, 1e-3) / max(2.0 * target, 1e-6)))
    bits = int(min(max(start, lo_bits), hi_bits))
    cache: dict[int, DracoResult] = {}

    def at(b: int) -> DracoResult:
        if b not in cache:
            cache[b] = draco_at(originals, b, chamfer_fn)
            log.info("draco %d bits: %d bytes, chamfer %.4f m", b, cache[b].total, cache[b].mean_chamfer)
        return cache[b]

    if at(bits).mean_chamfer <= target:
        while bits > lo_bits and at(bits - 1).mean_chamfer <= target:
            bits -= 1
    else:
        while bits < hi_bits and at(bits).mean_chamfer > target:
            bits += 1
    good = at(bits)
    out = {"bits": bits, "bytes_at_bits": good.total, "chamfer_at_bits": good.mean_chamfer,
           "compression_level": DRACO_COMPRESSION_LEVEL, "evaluated_bits": sorted(cache)}
    if good.mean_chamfer > target:  # even the finest quantization is worse than the map
        out.update(bytes_at_same_chamfer=None, note=f"Draco at {bits} bits is still above the map's chamfer")
    elif bits == lo_bits or (bits - 1) not in cache:
        out.update(bytes_at_same_chamfer=float(good.total),
                   note=f"Draco at {lo_bits} bits is already below the map's chamfer")
    else:
        coarse = at(bits - 1)
        c0, c1 = coarse.mean_chamfer, good.mean_chamfer  # c1 <= target < c0
        t = (c0 - target) / (c0 - c1) if c0 > c1 else 1.0
        out.update(bytes_at_same_chamfer=float(coarse.total + t * (good.total - coarse.total)),
                   bits_below=bits - 1, bytes_at_bits_below=coarse.total, chamfer_at_bits_below=c0)
    out["per_segment_bytes_at_bits"] = good.bytes
    out["per_segment_chamfer_at_bits"] = good.chamfer
    return out


# ----------------------------------------------------------------------------------------------- the bench


def bench_storage(map_path: str | os.PathLike, originals: Mapping[int, np.ndarray], decode: DecodeFn,
                  encode: EncodeFn | None = None, *, draco: bool = True, limit: int | None = None,
                  chamfer_fn=None, zstd_level: int = ZSTD_LEVEL, progress: Callable[[str], None] | None = None
                  ) -> dict:
    """The storage benchmark of one map (module docstring); ``originals`` maps segment id -> (N, 3) points.

    ``decode`` rebuilds a sub-map from its stored compressed points; ``encode`` (optional) re-encodes an
    original, timed and checked against the stored xyz. Both are callables so that tests can pass stand-ins.
    """
    if chamfer_fn is None:
        from .gpc import chamfer_distance as chamfer_fn
    say = progress or (lambda msg: None)
    with MapFile.open(map_path) as mf:
        n_all = len(mf)
        rows = list(range(n_all if limit is None else min(int(limit), n_all)))
        segments = mf.segments
        breakdown = map_bytes_breakdown(mf)
        chunk = segment_chunk_bytes(mf)
        quant = mf.header["quantization"]["xyz"]
        origin, step = np.asarray(quant["origin"], dtype=np.float64), np.asarray(quant["step"], dtype=np.float64)
        shared = breakdown["file"] - int(chunk.sum())  # everything that is not a points chunk
        seg_map_bytes = chunk[rows] + shared / n_all

        per: list[dict] = []
        t_decode, t_encode, match = [], [], []
        for i in rows:
            seg = segments[i]
            if seg.id not in originals:
                raise DatasetError(f"no original sub-map for segment id {seg.id}", map_path)
            orig = np.asarray(originals[seg.id], dtype=np.float32)[:, :3]
            t0 = time.perf_counter()
            stored = mf.segment_points(i)
            decoded = np.asarray(decode(stored[:, :3], stored[:, 3:]), dtype=np.float32).reshape(-1, 3)
            t_decode.append(time.perf_counter() - t0)
            if encode is not None:
                t0 = time.perf_counter()
                xyz, _ = encode(orig)
                t_encode.append(time.perf_counter() - t0)
                ok = (len(xyz) == len(stored)
                      and np.all(np.abs(np.sort(np.asarray(xyz, np.float64), axis=0)
                                        - np.sort(stored[:, :3].astype(np.float64), axis=0)) <= step + 1e-5))
                match.append(bool(ok))
                if not ok:
                    log.warning("segment %s: the re-encoded original does not match the stored points "
                                "(is it the sub-map the map was built from?)", seg.id)
            chamfer = chamfer_fn(decoded, orig)
            per.append({"id": int(seg.id), "points": int(len(orig)), "compressed_points": int(len(stored)),
                        "decoded_points": int(len(decoded)), "raw_bytes": 12 * int(len(orig)),
                        "map_bytes": float(seg_map_bytes[len(per)]), "chunk_bytes": int(chunk[i]),
                        "zstd_bytes": zstd_bytes(orig.astype("<f4").tobytes(), zstd_level),
                        "zstd_uint16_bytes": zstd_bytes(uint16_planes(orig, origin, step), zstd_level),
                        "chamfer_m": float(chamfer)})
            say(f"segment {seg.id}: {len(orig)} points, chamfer {chamfer:.4f} m")

    raw_bytes = sum(p["raw_bytes"] for p in per)
    map_bytes = breakdown["file"] if len(rows) == n_all else float(seg_map_bytes.sum())
    chamfer_m = float(np.mean([p["chamfer_m"] for p in per]))
    result = {
        "segments": len(per),
        "raw_bytes": int(raw_bytes),
        "map_bytes": int(map_bytes) if len(rows) == n_all else float(map_bytes),
        "ratio_vs_raw": raw_bytes / map_bytes,
        "chamfer_m": chamfer_m,
        "draco_bytes_at_same_chamfer": None,
        "zstd_only_bytes": int(sum(p["zstd_bytes"] for p in per)),
        "encode_ms_per_submap": 1e3 * float(np.mean(t_encode)) if t_encode else None,
        "decode_ms_per_submap": 1e3 * float(np.mean(t_decode)),
        "zstd_uint16_bytes": int(sum(p["zstd_uint16_bytes"] for p in per)),
        "zstd_level": zstd_level,
        "zstd_only_input": "float32 xyz, each sub-map compressed on its own",
        "encode_ms_per_submap_max": 1e3 * float(np.max(t_encode)) if t_encode else None,
        "decode_ms_per_submap_max": 1e3 * float(np.max(t_decode)),
        "points_per_submap": float(np.mean([p["points"] for p in per])),
        "compressed_points_per_submap": float(np.mean([p["compressed_points"] for p in per])),
        "bits_per_point": 8 * map_bytes / max(sum(p["points"] for p in per), 1),
        "map_segments": n_all,
        "map_bytes_definition": "whole .vlmap file size" if len(rows) == n_all else
                                "own points chunks + 1/S of the rest of the file per segment",
        "map_breakdown": breakdown,
        "xyz_step_m": step.tolist(),
        "originals_match": (all(match) if match else None),
        "draco": None,
        "per_segment": per,
    }
    if draco:
        try:
            require("DracoPy", "bench", "DracoPy")
        except ImportError as exc:
            result["draco"] = {"error": str(exc)}
            log.warning("%s", exc)
        else:
            say("draco: searching the quantization bits")
            origs = [np.asarray(originals[segments[i].id], dtype=np.float32)[:, :3] for i in rows]
            found = draco_search(origs, chamfer_m, chamfer_fn)
            result["draco"] = found
            result["draco_bytes_at_same_chamfer"] = found["bytes_at_same_chamfer"]
            if found["bytes_at_same_chamfer"]:
                result["map_vs_draco"] = map_bytes / found["bytes_at_same_chamfer"]
            for p, b, c in zip(per, found["per_segment_bytes_at_bits"], found["per_segment_chamfer_at_bits"]):
                p["draco_bytes"], p["draco_chamfer_m"] = int(b), float(c)
    return result


def query_encode_timing(encode, submap: np.ndarray, n_points: int = 30_000, repeats: int = 11) -> dict:
    """The client's side of the GPC: pyramid + encoder on a ``n_points`` query-sized cloud (a random subset of
    a real sub-map, so its geometry is a street's), one thread; median and min of ``repeats`` calls."""
    rng = np.random.default_rng(0)
    cloud = submap[rng.choice(len(submap), size=min(n_points, len(submap)), replace=False)].astype(np.float32)
    encode(cloud)  # warm-up: onnxruntime allocates on the first call
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        encode(cloud)
        times.append(time.perf_counter() - t0)
    return {"encode_ms_query": 1e3 * float(np.median(times)), "encode_ms_query_min": 1e3 * float(np.min(times)),
            "query_points": int(len(cloud))}


def plot_storage(result: dict, path: str | os.PathLike) -> None:
    """Bytes per sub-map of raw / zstd / Draco / .vlmap (log scale) and the chamfer per sub-map."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    per = result["per_segment"]
    ids = [p["id"] for p in per]
    x = np.arange(len(per))
    series = [("raw float32", "raw_bytes"), (f"zstd-{result['zstd_level']} float32", "zstd_bytes"),
              ("zstd uint16", "zstd_uint16_bytes")]
    if per and "draco_bytes" in per[0]:
        series.append((f"Draco {result['draco']['bits']} bits", "draco_bytes"))
    series.append((".vlmap", "map_bytes"))
    fig, (ax0, ax1) = plt.subplots(2, 1, figsize=(max(6.0, 0.35 * len(per) + 3), 7), sharex=True)
    width = 0.8 / len(series)
    for k, (label, key) in enumerate(series):
        ax0.bar(x + (k - (len(series) - 1) / 2) * width, [p[key] for p in per], width, label=label)
    ax0.set_yscale("log")
    top = max(max(p[key] for p in per) for _, key in series) if per else 1.0
    ax0.set_ylim(top=30 * top)  # room for the legend above the bars
    ax0.set_ylabel("bytes per sub-map")
    ax0.set_title(f"{result['segments']} sub-maps: .vlmap {result['ratio_vs_raw']:.0f}x smaller than raw, "
                  f"chamfer {100 * result['chamfer_m']:.1f} cm")
    ax0.legend(fontsize=8, ncol=3, loc="upper center")
    ax1.plot(x, [100 * p["chamfer_m"] for p in per], "o-", label=".vlmap (GPC)")
    if per and "draco_chamfer_m" in per[0]:
        ax1.plot(x, [100 * p["draco_chamfer_m"] for p in per], "s--", label=f"Draco {result['draco']['bits']} bits")
    ax1.set_ylabel("chamfer (cm)")
    ax1.set_xlabel("segment id")
    ax1.set_xticks(x, [str(i) for i in ids], fontsize=7)
    ax1.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# ------------------------------------------------------------------------------------------------------ CLI


def register(bench) -> None:
    """Add ``storage`` to the ``voloc bench`` sub-parsers (``voloc.benchcli.bench_subparsers``)."""
    parser = bench.add_parser(
        "storage", help="map size vs raw / zstd / Draco and the chamfer of the decoded sub-maps",
        description=__doc__.split("\n\n")[1] if __doc__ else None)
    parser.add_argument("map", metavar="MAP.vlmap", help="map file (voloc build-map)")
    parser.add_argument("--json", required=True, metavar="OUT", help="JSON file to write")
    parser.add_argument("--plot", metavar="PNG", help="bytes per sub-map (log) and chamfer per sub-map")
    src = parser.add_mutually_exclusive_group()
    src.add_argument("--submaps", metavar="DIR", help="folder of the original *.npz sub-maps (id = file stem)")
    src.add_argument("--source", metavar="SEQ_DIR", help="KITTI-layout sequence to re-cut the originals from")
    parser.add_argument("--decoder", metavar="PATH", help="GPC decoder ONNX (default: gpc_decoder.onnx beside "
                                                          "the encoder)")
    parser.add_argument("--encoder", metavar="PATH", help="GPC encoder ONNX for the encode timing (default: the "
                                                          "map's encoder file name beside the decoder, else the "
                                                          "shipped one)")
    parser.add_argument("--limit", type=positive_int, metavar="N", help="only the first N segments")
    parser.add_argument("--no-draco", action="store_true", help="skip the Draco comparison")
    parser.set_defaults(func=_cli)


def _model_paths(args, header: dict) -> tuple[Path, Path]:
    from .errors import ModelError
    from .gpccli import default_encoder_path

    enc_name = ((header.get("models") or {}).get("gpc_encoder") or {}).get("file")
    if args.decoder:
        decoder = Path(args.decoder)
    else:
        folder = Path(args.encoder).parent if args.encoder else default_encoder_path().parent
        decoder = folder / "gpc_decoder.onnx"
    if args.encoder:
        encoder = Path(args.encoder)
    elif enc_name and (decoder.parent / enc_name).is_file():
        encoder = decoder.parent / enc_name
    else:
        encoder = default_encoder_path()
    for what, p in (("decoder", decoder), ("encoder", encoder)):
        if not p.is_file():
            raise ModelError(f"GPC {what} not found at {p}; pass --{what} PATH")
    return encoder, decoder


def _cli(args) -> int:
    from .gpc import GPCDecoder, GPCEncoder

    with MapFile.open(args.map) as mf:
        header = mf.header
        ids = [s.id for s in mf.segments]
    if args.limit is not None:
        ids = ids[: args.limit]
    encoder_path, decoder_path = _model_paths(args, header)
    decoder = GPCDecoder(decoder_path, threads=1)
    encoder = GPCEncoder(encoder_path, threads=1)
    stored_sha = ((header.get("models") or {}).get("gpc_encoder") or {}).get("sha256")
    if stored_sha and stored_sha != encoder.sha256:
        log.warning("encoder %s is not the one the map was built with (sha256 differs); the encode timing "
                    "and the originals check use it anyway", encoder_path)
    originals = _originals(args, ids)
    result = bench_storage(args.map, originals, decoder.decode, encoder.encode, draco=not args.no_draco,
                           limit=args.limit, progress=lambda m: print(m, file=sys.stderr))
    result.update(query_encode_timing(encoder.encode, next(iter(originals.values()))))
    result["models"] = {"encoder": str(encoder_path), "decoder": str(decoder_path),
                        "decoder_sha256": decoder.sha256, "encoder_sha256": encoder.sha256}
    result["map"] = str(args.map)
    write_json(args.json, result)
    if args.plot:
        plot_storage(result, args.plot)
    draco = result["draco_bytes_at_same_chamfer"]
    print(f"{result['segments']} sub-maps: map {result['map_bytes']:.0f} B, {result['ratio_vs_raw']:.1f}x vs raw, "
          f"chamfer {100 * result['chamfer_m']:.2f} cm, Draco at that chamfer "
          f"{'-' if draco is None else f'{draco:.0f} B'}, zstd float32 {result['zstd_only_bytes']} B; "
          f"encode {result['encode_ms_per_submap']:.0f} ms, decode {result['decode_ms_per_submap']:.0f} ms "
          f"per sub-map -> {args.json}")
    return 0


def _originals(args, ids: list[int]) -> dict[int, np.ndarray]:
    with MapFile.open(args.map) as mf:
        return load_originals(mf, ids, submaps=args.submaps, source=args.source)
