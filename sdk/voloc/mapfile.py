"""The map file (``.vlmap``): one self-describing file per map, with per-segment random access.

A map holds, for every segment (sub-map), its identity and centre, its 256-d place descriptor and its compressed
points (the GPC encoder's output: Nc x (xyz + F features)). Every byte that the reader uses is covered by a
SHA-256 digest, so a truncated, bit-flipped, wrong-magic or future-version file raises ``MapFormatError`` with
the reason, never another exception and never wrong data.

Layout (all integers little-endian)::

    offset  size  field
    0       8     magic b"VOLOCMAP"
    8       2     format version, uint16 (this reader: 1; a newer one is refused with a message saying so)
    10      2     flags, uint16, must be 0 (reserved)
    12      4     header length H, uint32 (at most 16 MiB)
    16      32    SHA-256 of bytes [0, 16) followed by the header, so magic, version, flags and H are covered too
    48      H     header: UTF-8 JSON (keys sorted), see below
    48+H    ...   the data area: sections ``segments``, ``descriptors``, ``points``, in that order, contiguous,
                  ending exactly at the end of the file (trailing or missing bytes are an error)

Header fields: ``format`` ("voloc map"), ``map_id``, ``created`` (ISO 8601 string or null; pass it to
``write_map`` for byte-reproducible files), ``frame``, ``box_size`` [x, y, z] metres, ``grid_sizes`` (GPC
levels), ``models`` ({name: {"file", "sha256", ...}}), ``counts`` (segments, points, descriptor_dim, features),
``descriptors`` (dtype, l2_normalised), ``quantization`` (below), ``meta`` (free JSON from the caller),
``writer`` and ``sections``: a list of {name, offset, length, sha256, codec, raw_length}. Section offsets count
from the start of the data area (not of the file), so the header never has to contain its own length.

Sections (each zstd-compressed; ``sha256`` is the digest of the stored, compressed bytes):

- ``segments`` (codec "zstd"): columnar JSON {id, sequence, frame, center, n_points, offset, length, sha256}:
  one entry per segment in each list. ``center`` is the box centre in the map frame (float64, exact through
  JSON); ``offset``/``length`` locate the segment's chunk inside the points section and ``sha256`` is the
  chunk's own digest. Chunks must tile the points section in order.
- ``descriptors`` (codec "zstd"): the (S, D) matrix, row-major, float32 or float16 as chosen at writing; D = 0
  (no descriptors yet) is allowed. Rows are stored as given (the aggregator's output is L2-normalised; the
  header's ``descriptors.l2_normalised`` says whether every row had unit norm within 1e-3). The reader always
  returns float32.
- ``points`` (codec "zstd-chunks"): one independently zstd-compressed chunk per segment, concatenated, so
  ``MapFile.segment_points(i)`` reads, verifies (chunk digest) and decompresses only that chunk. A chunk holds
  n_points * (6 + F) bytes: the uint16 xyz codes as byte planes (x low bytes, x high bytes, y low, ..., which
  zstd compresses better than interleaved points), then the uint8 feature codes, one channel after another.
  Header ``quantization.xyz.coding`` is "planes" (points in the writer's order) or "sorted-delta-x" (points
  sorted by their (x, y, z) codes and the x plane stored as differences; ``write_map(point_order="sorted")``,
  about 20 % smaller on city-like sub-maps, the order of the points is then not the caller's).
  The section's digest is checked by ``verify()``; reading one segment never touches the others.

Quantization (stated in the header, per map):

- xyz are relative to the box centre and coded as uint16 ``q = round((x - origin) / step)`` with
  origin = -box/2. The default step is box/65535 per axis: 40/65535 = 0.61 mm horizontally and
  15/65535 = 0.23 mm vertically, so the added error is at most step/2 (0.31 mm, 0.11 mm) plus float32 rounding
  of the result (< 2 um within the box). A coarser ``xyz_step`` may be passed (it must keep box/step <= 65535);
  coarse codes leave the high byte planes nearly constant, which zstd then removes almost for free.
- features are coded per channel as uint8 with offset = the channel's minimum over the map and
  step = (max - min)/255, so the added error is at most step/2 (a constant channel has step 0, exact). Features
  already snapped to L <= 256 uniform values over [-1, 1] (``write_map(feature_levels=L)``, what ``voloc
  build-map`` stores) are coded as their value's index, offset -1 and step 2/(L - 1): exact for any L.
- Points outside the box by more than step/2 are a caller bug and raise ``ValueError``; points within step/2
  outside it are clamped onto the box face (error still <= step/2).

Bad sub-maps: ``write_map`` skips a segment whose points are empty or contain NaN/inf, logging a warning on
``logging.getLogger("voloc.mapfile")`` that names it (id, sequence, frame, reason); its descriptor row is dropped
with it and the returned ``MapWriteReport`` lists it. If nothing usable remains, ``ValueError`` is raised and no
file is written. Other malformed input (shapes, duplicate ids, non-finite centres or descriptors) raises
``ValueError`` before anything is written.

Writing is atomic: the file is written to a temporary file in the target directory, flushed, fsync'ed and
renamed over ``path`` with ``os.replace``; on any failure the temporary file is removed and an existing file at
``path`` is left untouched.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import io
import json
import logging
import math
import os
import struct
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO, Mapping, Sequence

import numpy as np
import zstandard

from . import __version__
from .atomic import write_atomic
from .errors import MapFormatError, SettingError

log = logging.getLogger("voloc.mapfile")

MAGIC = b"VOLOCMAP"
FORMAT_VERSION = 1
PREAMBLE = struct.Struct("<8sHHI")  # magic, version, flags, header length
PREAMBLE_SIZE = PREAMBLE.size + 32  # + SHA-256 of preamble fields and header
MAX_HEADER_BYTES = 16 << 20

MAP_FRAME = "map: metric, z up, gravity-aligned; KITTI: velodyne frame of the first scan"
DEFAULT_BOX_SIZE = (40.0, 40.0, 15.0)
DEFAULT_GRID_SIZES = (0.1, 0.5, 1.0)
SECTION_NAMES = ("segments", "descriptors", "points")
XYZ_LEVELS = 65535  # uint16 codes 0..65535
FEATURE_LEVELS = 255  # uint8 codes 0..255
DESCRIPTOR_DTYPES = {"float32": np.dtype("<f4"), "float16": np.dtype("<f2")}
POINT_CODINGS = {"keep": "planes", "sorted": "sorted-delta-x"}  # write_map's point_order -> header xyz.coding
_SEGMENT_COLUMNS = ("id", "sequence", "frame", "center", "n_points", "offset", "length", "sha256")


@dataclass(frozen=True)
class Segment:
    """One sub-map: its id, the sequence and frame index of its key position, and its box centre in the map frame."""

    id: int
    sequence: str
    frame: int
    center: tuple[float, float, float]

    def __post_init__(self):
        center = np.asarray(self.center, dtype=np.float64).reshape(3)
        object.__setattr__(self, "center", tuple(float(c) for c in center))


@dataclass
class MapWriteReport:
    """What ``write_map`` wrote: the file, its size, the segments kept and those skipped (id, reason)."""

    path: Path
    bytes: int
    segments: int
    points: int
    skipped: list[tuple[int, str]] = field(default_factory=list)


# --------------------------------------------------------------------------------------------------- writing


def unusable_points(points) -> str | None:
    """Why a segment's points cannot be stored (or encoded): none, or NaN / inf in some; None when they can."""
    points = np.asarray(points)
    if len(points) == 0:
        return "no points"
    bad = int((~np.isfinite(points.astype(np.float64))).any(axis=1).sum())
    return f"NaN or inf in {bad} of {len(points)} points" if bad else None


def write_map(
    path: str | os.PathLike,
    segments: Sequence[Segment],
    points: Sequence[np.ndarray],
    descriptors: np.ndarray | None = None,
    *,
    map_id: str,
    models: Mapping[str, Mapping[str, Any]] | None = None,
    box_size: Sequence[float] = DEFAULT_BOX_SIZE,
    grid_sizes: Sequence[float] = DEFAULT_GRID_SIZES,
    meta: Mapping[str, Any] | None = None,
    created: str | None = None,
    frame: str = MAP_FRAME,
    xyz_step: float | Sequence[float] | None = None,
    descriptor_dtype: str = "float32",
    point_order: str = "keep",
    compression_level: int = 19,
    feature_levels: int | None = None,
) -> MapWriteReport:
    """Write a map file atomically and return what was written.

    ``points[i]`` is segment i's compressed sub-map, (Nc, 3 + F) with xyz relative to the box centre; F is the
    same for every segment. ``descriptors`` is (S, D) or None (D = 0). ``created`` defaults to the current UTC
    time; pass a fixed string for byte-reproducible files. Empty or NaN segments are skipped with a warning.
    ``point_order="sorted"`` stores each segment's points sorted by their quantized (x, y, z), with x
    delta-coded, which makes files smaller (~20 % on city-like sub-maps) but does not keep the input order.
    ``feature_levels=L`` (2..256) states that the features lie on L uniform values over [-1, 1] and codes them
    exactly (``ValueError`` naming the segment when one does not).
    """
    path = Path(path)
    if feature_levels is not None and not (isinstance(feature_levels, (int, np.integer))
                                           and 2 <= feature_levels <= FEATURE_LEVELS + 1):
        raise SettingError(f"feature_levels must be an integer in 2..{FEATURE_LEVELS + 1} or None, "
                           f"got {feature_levels!r}")
    if created is not None and not isinstance(created, str):
        raise SettingError(f"created must be an ISO 8601 string or None, got {created!r}")
    if not isinstance(map_id, str) or not map_id:
        raise SettingError(f"map_id must be a non-empty string, got {map_id!r}")
    if point_order not in POINT_CODINGS:
        raise SettingError(f"point_order must be one of {sorted(POINT_CODINGS)}, got {point_order!r}")
    if descriptor_dtype not in DESCRIPTOR_DTYPES:
        raise SettingError(f"descriptor_dtype must be one of {sorted(DESCRIPTOR_DTYPES)}, got {descriptor_dtype!r}")
    segments = list(segments)
    points = list(points)
    if not segments:
        raise ValueError("write_map needs at least one segment")
    if len(points) != len(segments):
        raise ValueError(f"{len(segments)} segments but {len(points)} point arrays")
    box = _positive_vector(box_size, "box_size")
    grids = [float(g) for g in grid_sizes]
    step = _xyz_step(box, xyz_step)
    origin = -box / 2
    desc = _check_descriptors(descriptors, len(segments))
    _check_segments(segments)

    # Keep the usable segments; an empty or non-finite sub-map is skipped with a warning naming it.
    n_features = None
    kept, skipped = [], []
    for i, (seg, pts) in enumerate(zip(segments, points)):
        pts = np.asarray(pts)
        if pts.ndim != 2 or pts.shape[1] < 3:
            raise ValueError(f"segment {seg.id}: points must be (N, 3 + F), got shape {pts.shape}")
        if n_features is None:
            n_features = pts.shape[1] - 3
        elif pts.shape[1] - 3 != n_features:
            raise ValueError(f"segment {seg.id}: {pts.shape[1] - 3} features, earlier segments have {n_features}")
        reason = unusable_points(pts)
        if reason is not None:
            log.warning("skipping segment %s (sequence %s, frame %s): %s", seg.id, seg.sequence, seg.frame, reason)
            skipped.append((seg.id, reason))
            continue
        kept.append(i)
    if not kept:
        raise ValueError(f"all {len(segments)} segments were skipped (empty or NaN); nothing to write")
    segments = [segments[i] for i in kept]
    points = [np.asarray(points[i], dtype=np.float64) for i in kept]
    desc = desc[kept]

    # Quantization: xyz on the box grid, features per channel over the whole map.
    for seg, pts in zip(segments, points):
        excess = np.max(np.abs(pts[:, :3]) - (box / 2 + step / 2))
        if excess > 0:
            raise ValueError(f"segment {seg.id}: points lie up to {excess:.4f} m outside the {box.tolist()} m box "
                             "(points must be relative to the box centre)")
    if n_features and feature_levels is not None:
        f_offset, f_step = np.full(n_features, -1.0), np.full(n_features, 2.0 / (feature_levels - 1))
        for seg, pts in zip(segments, points):
            index = (pts[:, 3:] + 1.0) / f_step
            off = np.abs(index - np.rint(index)).max(initial=0.0)
            if off > 1e-3 or index.min(initial=0.0) < -1e-3 or index.max(initial=0.0) > feature_levels - 1 + 1e-3:
                raise ValueError(f"segment {seg.id}: features are not on {feature_levels} uniform values over "
                                 f"[-1, 1] (up to {off:.3g} of a step off, range {pts[:, 3:].min():.4g}.."
                                 f"{pts[:, 3:].max():.4g})")
    elif n_features:
        feats = np.concatenate([p[:, 3:] for p in points])
        f_offset = feats.min(axis=0)
        f_step = (feats.max(axis=0) - f_offset) / FEATURE_LEVELS
    else:
        f_offset = f_step = np.zeros(0)

    compressor = zstandard.ZstdCompressor(level=compression_level, write_content_size=True)
    coding = POINT_CODINGS[point_order]
    chunks = [compressor.compress(_encode_points(p, origin, step, f_offset, f_step, coding)) for p in points]
    offsets = np.concatenate([[0], np.cumsum([len(c) for c in chunks])]).tolist()
    table = {
        "id": [int(s.id) for s in segments],
        "sequence": [s.sequence for s in segments],
        "frame": [int(s.frame) for s in segments],
        "center": [list(s.center) for s in segments],
        "n_points": [len(p) for p in points],
        "offset": offsets[:-1],
        "length": [len(c) for c in chunks],
        "sha256": [hashlib.sha256(c).hexdigest() for c in chunks],
    }
    seg_raw = _json_bytes(table)
    desc_stored = desc.astype(DESCRIPTOR_DTYPES[descriptor_dtype])
    desc_raw = desc_stored.tobytes()
    points_bytes = b"".join(chunks)
    blobs = [
        ("segments", "zstd", compressor.compress(seg_raw), len(seg_raw)),
        ("descriptors", "zstd", compressor.compress(desc_raw), len(desc_raw)),
        ("points", "zstd-chunks", points_bytes, sum(len(p) * (6 + n_features) for p in points)),
    ]
    sections, pos = [], 0
    for name, codec, data, raw_length in blobs:
        sections.append({"name": name, "offset": pos, "length": len(data), "sha256": hashlib.sha256(data).hexdigest(),
                         "codec": codec, "raw_length": raw_length})
        pos += len(data)

    norms = np.linalg.norm(desc_stored.astype(np.float64), axis=1) if desc.shape[1] else np.zeros(0)
    header = {
        "format": "voloc map",
        "map_id": map_id,
        "created": created if created is not None else _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "frame": frame,
        "box_size": box.tolist(),
        "grid_sizes": grids,
        "models": _check_models(models),
        "counts": {"segments": len(segments), "points": int(sum(len(p) for p in points)),
                   "descriptor_dim": int(desc.shape[1]), "features": int(n_features)},
        "descriptors": {"dtype": descriptor_dtype,
                        "l2_normalised": bool(desc.shape[1] > 0 and np.all(np.abs(norms - 1) < 1e-3))},
        "quantization": {
            "xyz": {"dtype": "uint16", "coding": coding, "origin": origin.tolist(), "step": step.tolist()},
            "features": {"dtype": "uint8", "offset": f_offset.tolist(), "step": f_step.tolist()},
        },
        "meta": _jsonable(dict(meta or {}), "meta"),
        "writer": f"voloc {__version__}",
        "sections": sections,
    }
    header_bytes = _json_bytes(header)
    if len(header_bytes) > MAX_HEADER_BYTES:
        raise ValueError(f"header is {len(header_bytes)} bytes, more than {MAX_HEADER_BYTES} (is meta too large?)")
    preamble = PREAMBLE.pack(MAGIC, FORMAT_VERSION, 0, len(header_bytes))
    digest = hashlib.sha256(preamble + header_bytes).digest()

    size = write_atomic(path, [preamble, digest, header_bytes] + [b[2] for b in blobs])
    return MapWriteReport(path=path, bytes=size, segments=len(segments), points=header["counts"]["points"],
                          skipped=skipped)


def _encode_points(pts: np.ndarray, origin, step, f_offset, f_step, coding: str) -> bytes:
    n = len(pts)
    q = np.clip(np.rint((pts[:, :3] - origin) / step), 0, XYZ_LEVELS).astype(np.int64)
    safe = np.where(f_step > 0, f_step, 1.0)
    fq = np.clip(np.rint((pts[:, 3:] - f_offset) / safe), 0, FEATURE_LEVELS).astype(np.uint8)
    if coding == "sorted-delta-x":
        order = np.lexsort((q[:, 2], q[:, 1], q[:, 0]))
        q, fq = q[order], fq[order]
        q[1:, 0] = np.diff(q[:, 0])  # non-negative: x is sorted
    planes = np.ascontiguousarray(q.T.astype("<u2")).view(np.uint8).reshape(3, n, 2).transpose(0, 2, 1)
    return planes.tobytes() + np.ascontiguousarray(fq.T).tobytes()


def _decode_points(raw: bytes, n: int, n_features: int, quant: tuple) -> np.ndarray:
    """Inverse of ``_encode_points``; ValueError when the codes are out of range (only a hostile writer)."""
    origin, step, f_offset, f_step, coding = quant
    buf = np.frombuffer(raw, dtype=np.uint8)
    planes = buf[: 6 * n].reshape(3, 2, n).astype(np.int64)
    q = planes[:, 0, :] | (planes[:, 1, :] << 8)
    if coding == "sorted-delta-x":
        q[0] = np.cumsum(q[0])
        if n and q[0, -1] > XYZ_LEVELS:
            raise ValueError("delta-coded x runs past the quantization range")
    out = np.empty((n, 3 + n_features), dtype=np.float32)
    out[:, :3] = (origin[:, None] + q * step[:, None]).T
    if n_features:
        fq = buf[6 * n:].reshape(n_features, n)
        out[:, 3:] = (f_offset[:, None] + fq * f_step[:, None]).T
    return out


def _positive_vector(values, name: str) -> np.ndarray:
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    if v.shape != (3,) or not np.all(np.isfinite(v)) or np.any(v <= 0):
        raise SettingError(f"{name} must be three positive finite numbers, got {values!r}")
    return v


def _xyz_step(box: np.ndarray, xyz_step) -> np.ndarray:
    if xyz_step is None:
        return box / XYZ_LEVELS
    step = np.broadcast_to(np.asarray(xyz_step, dtype=np.float64), (3,)).copy()
    if not np.all(np.isfinite(step)) or np.any(step <= 0):
        raise SettingError(f"xyz_step must be positive, got {xyz_step!r}")
    if np.any(box / step > XYZ_LEVELS + 1e-9):
        raise SettingError(f"xyz_step {step.tolist()} is too fine for uint16 over the box {box.tolist()} "
                           f"(minimum {(box / XYZ_LEVELS).tolist()})")
    return step


def _check_segments(segments: list[Segment]) -> None:
    seen = set()
    for s in segments:
        if not isinstance(s, Segment):
            raise ValueError(f"segments must be Segment objects, got {type(s).__name__}")
        if not isinstance(s.id, (int, np.integer)) or isinstance(s.id, bool):
            raise ValueError(f"segment id must be an int, got {s.id!r}")
        if not isinstance(s.frame, (int, np.integer)) or isinstance(s.frame, bool) or s.frame < 0:
            raise ValueError(f"segment {s.id}: frame must be a non-negative int, got {s.frame!r}")
        if not isinstance(s.sequence, str):
            raise ValueError(f"segment {s.id}: sequence must be a string, got {s.sequence!r}")
        if not all(math.isfinite(c) for c in s.center):
            raise ValueError(f"segment {s.id}: centre is not finite: {s.center}")
        if int(s.id) in seen:
            raise ValueError(f"duplicate segment id {s.id}")
        seen.add(int(s.id))


def _check_descriptors(descriptors, n: int) -> np.ndarray:
    if descriptors is None:
        return np.zeros((n, 0), dtype=np.float32)
    d = np.asarray(descriptors)
    if d.ndim != 2 or d.shape[0] != n:
        raise ValueError(f"descriptors must be ({n}, D), got shape {d.shape}")
    d = d.astype(np.float32)
    bad = np.flatnonzero(~np.isfinite(d).all(axis=1))
    if len(bad):
        raise ValueError(f"descriptors of segment rows {bad[:10].tolist()} are not finite")
    return d


def _check_models(models) -> dict:
    out = {}
    for name, entry in dict(models or {}).items():
        if not isinstance(name, str) or not isinstance(entry, Mapping):
            raise ValueError(f"models must map a name to a dict like {{'file': ..., 'sha256': ...}}, got {name!r}")
        sha = entry.get("sha256")
        if sha is not None and not _is_hex_digest(sha):
            raise ValueError(f"model {name}: sha256 must be 64 hex digits, got {sha!r}")
        out[name] = _jsonable(dict(entry), f"models[{name!r}]")
    return out


def _jsonable(obj, name: str):
    try:
        return json.loads(json.dumps(obj, allow_nan=False))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be JSON-serialisable without NaN: {exc}") from exc


def _json_bytes(obj) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False, ensure_ascii=False).encode("utf-8")


def _is_hex_digest(value) -> bool:
    return isinstance(value, str) and len(value) == 64 and all(c in "0123456789abcdef" for c in value)


# --------------------------------------------------------------------------------------------------- reading


def read_map(source: str | os.PathLike | bytes | bytearray | memoryview | BinaryIO) -> "MapFile":
    """Open a map from a path, from bytes or from a seekable binary file object (see ``MapFile``)."""
    if isinstance(source, (bytes, bytearray, memoryview)):
        return MapFile.from_bytes(source)
    if hasattr(source, "read") and hasattr(source, "seek"):
        return MapFile(source, name=getattr(source, "name", "<stream>"))
    return MapFile.open(source)


def verify_map(source) -> list[str]:
    """Every problem found in a map file (empty when it is good). A file that cannot be opened gives one problem."""
    try:
        with read_map(source) as m:
            return m.verify()
    except MapFormatError as exc:
        return [str(exc)]


class MapFile:
    """A map file opened for reading.

    Opening validates the magic, the version, the header digest, the section bounds, and reads and verifies
    the segment table and the descriptors. Points are read per segment on demand (``segment_points``), each
    chunk verified by its digest before it is decompressed. ``verify()`` checks every byte. Use as a context
    manager or call ``close()``. Reads are serialised by a lock, so one MapFile may be shared across threads.
    """

    def __init__(self, fileobj: BinaryIO, name: str = "<map>", *, owns: bool = False):
        self._f = fileobj
        self._owns = owns
        self.name = str(name)
        self._lock = threading.Lock()
        self._descriptors: np.ndarray | None = None
        try:
            self._load()
        except BaseException:
            self.close()
            raise

    @classmethod
    def open(cls, path: str | os.PathLike) -> "MapFile":
        return cls(open(path, "rb"), name=os.fspath(path), owns=True)

    @classmethod
    def from_bytes(cls, data: bytes | bytearray | memoryview, name: str = "<bytes>") -> "MapFile":
        return cls(io.BytesIO(bytes(data)), name=name, owns=True)

    def close(self) -> None:
        if self._owns and self._f is not None:
            self._f.close()
        self._f = None

    def __enter__(self) -> "MapFile":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __len__(self) -> int:
        return len(self._segments)

    # ---- public view

    @property
    def header(self) -> dict:
        """The header (a copy), as stored."""
        return json.loads(self._header_bytes)

    @property
    def format_version(self) -> int:
        return self._version

    @property
    def map_id(self) -> str:
        return self._header["map_id"]

    @property
    def segments(self) -> list[Segment]:
        return list(self._segments)

    @property
    def centers(self) -> np.ndarray:
        """(S, 3) float64 box centres in the map frame."""
        return self._centers.copy()

    @property
    def point_counts(self) -> np.ndarray:
        """(S,) number of compressed points of each segment."""
        return self._n_points.copy()

    @property
    def n_features(self) -> int:
        return self._n_features

    @property
    def descriptors(self) -> np.ndarray:
        """(S, D) float32 descriptors (D may be 0), verified against their digest."""
        if self._descriptors is None:
            self._descriptors = self._read_descriptors()
        return self._descriptors.copy()

    def index_of(self, segment_id: int) -> int:
        """The index (row) of a segment id; KeyError when the map has no such segment."""
        return self._index[int(segment_id)]

    def segment_points(self, i: int) -> np.ndarray:
        """(Nc, 3 + F) float32 compressed points of segment index i: xyz relative to the box centre + features.

        Reads and decompresses only this segment's chunk, after checking its SHA-256.
        """
        n_seg = len(self._segments)
        if not isinstance(i, (int, np.integer)) or isinstance(i, bool):
            raise TypeError(f"segment index must be an int, got {type(i).__name__}")
        if not -n_seg <= i < n_seg:
            raise IndexError(f"segment index {i} out of range for {n_seg} segments")
        i = int(i) % n_seg
        return self._decode_chunk(i, self._read(self._points_base + int(self._offsets[i]), int(self._lengths[i])))

    def _decode_chunk(self, i: int, data: bytes) -> np.ndarray:
        what = f"points of segment {self._segments[i].id} (index {i})"
        if hashlib.sha256(data).hexdigest() != self._digests[i]:
            raise self._error(f"{what}: sha256 mismatch (corrupted)")
        n = int(self._n_points[i])
        raw = self._decompress(data, n * (6 + self._n_features), what)
        try:
            return _decode_points(raw, n, self._n_features, self._quant)
        except ValueError as exc:
            raise self._error(f"{what}: {exc}") from None

    def info(self) -> dict:
        """A JSON-ready summary for ``voloc map info``."""
        h = self._header
        sequences: dict[str, int] = {}
        for s in self._segments:
            sequences[s.sequence] = sequences.get(s.sequence, 0) + 1
        return {
            "file": self.name,
            "file_bytes": self._size,
            "format_version": self._version,
            "map_id": h["map_id"],
            "created": h.get("created"),
            "frame": h.get("frame"),
            "box_size": h["box_size"],
            "grid_sizes": h.get("grid_sizes"),
            "counts": dict(h["counts"]),
            "sequences": sequences,
            "descriptors": dict(h["descriptors"]),
            "quantization": json.loads(json.dumps(h["quantization"])),
            "models": json.loads(json.dumps(h.get("models", {}))),
            "header_bytes": len(self._header_bytes),
            "sections": [
                {"name": s["name"], "offset": self._data_start + s["offset"], "length": s["length"],
                 "raw_length": s["raw_length"], "codec": s["codec"], "sha256": s["sha256"]}
                for s in self._sections
            ],
            "meta": json.loads(json.dumps(h.get("meta", {}))),
            "writer": h.get("writer"),
        }

    def verify(self) -> list[str]:
        """Re-read the whole file and check every digest and length; the problems found (empty when good)."""
        problems: list[str] = []
        try:
            with self._lock:
                self._f.seek(0, io.SEEK_END)
                size = self._f.tell()
            if size != self._size:
                problems.append(f"file size changed since it was opened: {self._size} -> {size} bytes")
                return problems
            head = self._read(0, PREAMBLE_SIZE + len(self._header_bytes))
            if head != self._head:
                problems.append("preamble or header changed since the file was opened")
        except MapFormatError as exc:
            return [str(exc)]
        for sec in self._sections:
            start = self._data_start + sec["offset"]
            if sec["name"] == "points":
                problems += self._verify_points(start, sec)
                continue
            try:
                data = self._read(start, sec["length"])
                if hashlib.sha256(data).hexdigest() != sec["sha256"]:
                    problems.append(f"section {sec['name']}: sha256 mismatch (corrupted)")
                    continue
                self._decompress(data, sec["raw_length"], f"section {sec['name']}")
            except MapFormatError as exc:
                problems.append(str(exc))
        if not problems:
            try:
                d = self._read_descriptors()
                if not np.all(np.isfinite(d)):
                    problems.append("descriptors contain NaN or inf")
            except MapFormatError as exc:
                problems.append(str(exc))
        return problems

    def _verify_points(self, start: int, sec: dict) -> list[str]:
        problems = []
        section_hash = hashlib.sha256()
        for i in range(len(self._segments)):
            try:
                data = self._read(start + int(self._offsets[i]), int(self._lengths[i]))
            except MapFormatError as exc:
                return problems + [str(exc)]
            section_hash.update(data)
            try:
                self._decode_chunk(i, data)
            except MapFormatError as exc:
                problems.append(str(exc))
        if section_hash.hexdigest() != sec["sha256"]:
            problems.append("section points: sha256 mismatch (corrupted)")
        return problems

    # ---- loading and validation

    def _error(self, message: str) -> MapFormatError:
        return MapFormatError(f"{self.name}: {message}")

    def _read(self, offset: int, n: int) -> bytes:
        with self._lock:
            if self._f is None:
                raise ValueError(f"{self.name}: map file is closed")
            self._f.seek(offset)
            data = self._f.read(n)
        if len(data) != n:
            raise self._error(f"truncated: wanted {n} bytes at offset {offset}, got {len(data)}")
        return data

    def _decompress(self, data: bytes, raw_length: int, what: str) -> bytes:
        try:
            declared = zstandard.frame_content_size(data)
            if declared != raw_length:
                raise self._error(f"{what}: zstd frame declares {declared} bytes, header says {raw_length}")
            raw = zstandard.ZstdDecompressor().decompress(data, max_output_size=raw_length)
        except zstandard.ZstdError as exc:
            raise self._error(f"{what}: zstd data is corrupted ({exc})") from None
        if len(raw) != raw_length:
            raise self._error(f"{what}: decompressed to {len(raw)} bytes, expected {raw_length}")
        return raw

    def _load(self) -> None:
        self._f.seek(0, io.SEEK_END)
        self._size = size = self._f.tell()
        self._f.seek(0)
        pre = self._f.read(PREAMBLE_SIZE)
        if len(pre) < len(MAGIC):
            if MAGIC.startswith(pre):
                raise self._error(f"truncated: {len(pre)} bytes, not even the magic")
            raise self._error("not a voloc map file (wrong magic)")
        magic = pre[: len(MAGIC)]
        if magic != MAGIC:
            raise self._error(f"not a voloc map file (magic {magic!r}, expected {MAGIC!r})")
        if len(pre) < PREAMBLE_SIZE:
            raise self._error(f"truncated: {len(pre)} bytes, the preamble alone is {PREAMBLE_SIZE}")
        _, version, flags, header_len = PREAMBLE.unpack(pre[: PREAMBLE.size])
        if version > FORMAT_VERSION:
            raise self._error(f"format version {version} is newer than this reader supports ({FORMAT_VERSION}); "
                              "upgrade voloc to read it")
        if version < 1:
            raise self._error(f"invalid format version {version}")
        if flags != 0:
            raise self._error(f"unknown flags 0x{flags:04x} in the preamble (corrupted or newer writer)")
        if header_len > MAX_HEADER_BYTES:
            raise self._error(f"header length {header_len} exceeds the limit of {MAX_HEADER_BYTES} bytes (corrupted)")
        if PREAMBLE_SIZE + header_len > size:
            raise self._error(f"truncated: header needs {PREAMBLE_SIZE + header_len} bytes, file has {size}")
        header_bytes = self._f.read(header_len)
        if len(header_bytes) != header_len:
            raise self._error("truncated while reading the header")
        if hashlib.sha256(pre[: PREAMBLE.size] + header_bytes).digest() != pre[PREAMBLE.size:]:
            raise self._error("header sha256 mismatch (corrupted)")
        self._version = version
        self._head = pre + header_bytes
        self._header_bytes = header_bytes
        self._data_start = PREAMBLE_SIZE + header_len
        try:
            header = json.loads(header_bytes.decode("utf-8"), parse_constant=_reject_constant)
        except (UnicodeDecodeError, ValueError, RecursionError) as exc:
            raise self._error(f"header is not valid JSON ({exc})") from None
        self._header = header
        self._validate_header(header)
        self._load_segments()

    def _validate_header(self, h) -> None:
        if not isinstance(h, dict):
            raise self._error("header is not a JSON object")
        if h.get("format") != "voloc map":
            raise self._error(f"header format is {h.get('format')!r}, expected 'voloc map'")
        _field(self, h, "map_id", str)
        box = _floats(self, h, "box_size", 3, positive=True)
        counts = _field(self, h, "counts", dict)
        n_seg = _field(self, counts, "segments", int, where="counts", minimum=0)
        _field(self, counts, "points", int, where="counts", minimum=0)
        dim = _field(self, counts, "descriptor_dim", int, where="counts", minimum=0)
        n_feat = _field(self, counts, "features", int, where="counts", minimum=0)
        if not isinstance(h.get("models", {}), dict):
            raise self._error("header field 'models' is not an object")
        desc = _field(self, h, "descriptors", dict)
        dtype = desc.get("dtype")
        if dtype not in DESCRIPTOR_DTYPES:
            raise self._error(f"unknown descriptor dtype {dtype!r}")
        quant = _field(self, h, "quantization", dict)
        qx = _field(self, quant, "xyz", dict, where="quantization")
        qf = _field(self, quant, "features", dict, where="quantization")
        if qx.get("dtype") != "uint16" or qf.get("dtype") != "uint8":
            raise self._error(f"unsupported quantization dtypes {qx.get('dtype')!r}/{qf.get('dtype')!r}")
        origin = _floats(self, qx, "origin", 3, where="quantization.xyz")
        step = _floats(self, qx, "step", 3, where="quantization.xyz", positive=True)
        f_offset = _floats(self, qf, "offset", n_feat, where="quantization.features")
        f_step = _floats(self, qf, "step", n_feat, where="quantization.features")
        if np.any(f_step < 0):
            raise self._error("quantization.features.step is negative")
        # Decoded values must be representable in float32 (a sane writer stays far inside this).
        if (np.any(np.abs(origin) > 1e30) or np.any(step > 1e30 / XYZ_LEVELS)
                or np.any(np.abs(f_offset) > 1e30) or np.any(f_step > 1e30 / FEATURE_LEVELS)):
            raise self._error("quantization range does not fit float32")
        coding = qx.get("coding")
        if coding not in POINT_CODINGS.values():
            raise self._error(f"unknown xyz coding {coding!r}")
        self._quant = (origin, step, f_offset, f_step, coding)
        self._box = box
        self._n_features = n_feat
        self._n_seg = n_seg
        self._dim = dim
        self._desc_dtype = DESCRIPTOR_DTYPES[dtype]

        sections = _field(self, h, "sections", list)
        if [s.get("name") if isinstance(s, dict) else None for s in sections] != list(SECTION_NAMES):
            raise self._error(f"sections must be {list(SECTION_NAMES)} in this order")
        pos = 0
        for s in sections:
            where = f"sections[{s['name']}]"
            off = _field(self, s, "offset", int, where=where, minimum=0)
            length = _field(self, s, "length", int, where=where, minimum=0)
            _field(self, s, "raw_length", int, where=where, minimum=0)
            if not _is_hex_digest(s.get("sha256")):
                raise self._error(f"{where}: sha256 is not 64 hex digits")
            expected_codec = "zstd-chunks" if s["name"] == "points" else "zstd"
            if s.get("codec") != expected_codec:
                raise self._error(f"{where}: unknown codec {s.get('codec')!r}")
            if off != pos:
                raise self._error(f"{where}: starts at {off}, expected {pos} (sections must be contiguous)")
            pos += length
        end = self._data_start + pos
        if end > self._size:
            raise self._error(f"truncated: sections end at byte {end}, file has {self._size}")
        if end < self._size:
            raise self._error(f"{self._size - end} unexpected bytes after the last section")
        self._sections = sections
        by_name = {s["name"]: s for s in sections}
        if by_name["descriptors"]["raw_length"] != n_seg * dim * self._desc_dtype.itemsize:
            raise self._error("descriptors: raw length does not match counts")
        if by_name["points"]["raw_length"] != counts["points"] * (6 + n_feat):
            raise self._error("points: raw length does not match counts")

    def _section_bytes(self, name: str) -> bytes:
        sec = next(s for s in self._sections if s["name"] == name)
        data = self._read(self._data_start + sec["offset"], sec["length"])
        if hashlib.sha256(data).hexdigest() != sec["sha256"]:
            raise self._error(f"section {name}: sha256 mismatch (corrupted)")
        return self._decompress(data, sec["raw_length"], f"section {name}")

    def _load_segments(self) -> None:
        raw = self._section_bytes("segments")
        try:
            table = json.loads(raw.decode("utf-8"), parse_constant=_reject_constant)
        except (UnicodeDecodeError, ValueError, RecursionError) as exc:
            raise self._error(f"segment table is not valid JSON ({exc})") from None
        if not isinstance(table, dict):
            raise self._error("segment table is not a JSON object")
        n = self._n_seg
        cols = {}
        for key in _SEGMENT_COLUMNS:
            col = table.get(key)
            if not isinstance(col, list) or len(col) != n:
                raise self._error(f"segment table column {key!r} is missing or does not have {n} entries")
            cols[key] = col
        ints = {k: _int_column(self, cols[k], k) for k in ("id", "frame", "n_points", "offset", "length")}
        if not all(isinstance(s, str) for s in cols["sequence"]):
            raise self._error("segment table: sequence must be strings")
        if not all(_is_hex_digest(d) for d in cols["sha256"]):
            raise self._error("segment table: sha256 must be 64 hex digits")
        try:
            centers = np.array(cols["center"], dtype=np.float64).reshape(n, 3)
        except (TypeError, ValueError):
            raise self._error("segment table: centre must be [x, y, z] numbers") from None
        if not np.all(np.isfinite(centers)):
            raise self._error("segment table: centre is not finite")
        if len(set(ints["id"])) != n:
            raise self._error("segment table: duplicate segment ids")
        if any(v < 0 for v in ints["frame"]) or any(v < 1 for v in ints["n_points"]):
            raise self._error("segment table: negative frame or empty segment")
        if sum(ints["n_points"]) != self._header["counts"]["points"]:
            raise self._error("segment table: point counts do not add up to counts.points")
        pos = 0
        for off, length in zip(ints["offset"], ints["length"]):
            if off != pos or length < 1:
                raise self._error("segment table: point chunks do not tile the points section")
            pos += length
        points_sec = self._sections[2]
        if pos != points_sec["length"]:
            raise self._error("segment table: point chunks do not fill the points section")
        self._points_base = self._data_start + points_sec["offset"]
        self._segments = tuple(
            Segment(id=i, sequence=s, frame=f, center=tuple(c))
            for i, s, f, c in zip(ints["id"], cols["sequence"], ints["frame"], centers.tolist())
        )
        self._index = {s.id: k for k, s in enumerate(self._segments)}
        self._centers = centers
        self._n_points = np.array(ints["n_points"], dtype=np.int64)
        self._offsets = np.array(ints["offset"], dtype=np.int64)
        self._lengths = np.array(ints["length"], dtype=np.int64)
        self._digests = list(cols["sha256"])
        self._descriptors = self._read_descriptors()

    def _read_descriptors(self) -> np.ndarray:
        raw = self._section_bytes("descriptors")
        d = np.frombuffer(raw, dtype=self._desc_dtype).reshape(self._n_seg, self._dim)
        return d.astype(np.float32)


def _reject_constant(name: str):
    raise ValueError(f"{name} is not allowed")


def _field(mf: MapFile, d: dict, key: str, kind: type, *, where: str = "header", minimum: int | None = None):
    if not isinstance(d, dict) or key not in d:
        raise mf._error(f"{where}: field {key!r} is missing")
    value = d[key]
    ok = isinstance(value, kind) and not (kind is int and isinstance(value, bool))
    if not ok:
        raise mf._error(f"{where}: field {key!r} should be {kind.__name__}, got {type(value).__name__}")
    if minimum is not None and value < minimum:
        raise mf._error(f"{where}: field {key!r} is {value}, below {minimum}")
    return value


def _floats(mf: MapFile, d: dict, key: str, n: int, *, where: str = "header", positive: bool = False) -> np.ndarray:
    values = _field(mf, d, key, list, where=where)
    if len(values) != n or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
        raise mf._error(f"{where}: field {key!r} should be {n} numbers")
    arr = np.array(values, dtype=np.float64)
    if not np.all(np.isfinite(arr)) or (positive and np.any(arr <= 0)):
        raise mf._error(f"{where}: field {key!r} has invalid values {values}")
    return arr


def _int_column(mf: MapFile, col: list, key: str) -> list[int]:
    if not all(isinstance(v, int) and not isinstance(v, bool) and -(2**62) < v < 2**62 for v in col):
        raise mf._error(f"segment table: column {key!r} must hold integers within int64")
    return col
