"""The voloc wire format: what a client sends to a map server, byte for byte, in one implementation that the
client (``voloc.transport``) and the server (``voloc.server``) both import.

Two request bodies, both little-endian binary, each starting with a 2-byte magic and a version byte so that a
server can refuse anything else with a message (``WireFormatError``, answered as HTTP 422).

**Descriptor request** (``POST /v1/localize``, ``Content-Type: application/vnd.voloc.descriptor``)::

    offset  size  field
    0       2     magic b"VD"
    2       1     version, 1
    3       1     dtype: 1 int8 (default), 2 float16, 3 float32
    4       1     flags: bit 0 = a position prior follows; other bits 0
    5       1     reserved, 0
    6       2     top_k, uint16, 1..MAX_TOP_K
    8       16    prior (only with flag bit 0): centre x, y, z and radius, float32, map frame, metres
    ..      4     scale, float32 (int8 only): value = code * scale
    ..      ...   the D values (int8, float16 or float32); D = what is left / item size

A 256-d int8 descriptor is 268 bytes (284 with a prior), float16 520 (536), float32 1032 (1048). int8 codes are
``round(v / scale)`` with ``scale = max|v| / 127``, so each value is off by at most scale/2; on a unit vector
the cosine to the original stays above 0.9999 in practice. :func:`as_sent` gives the descriptor exactly as the
server will decode it, which is what an offline search must use to return the same top-k as the server.

**Compressed query cloud** (``POST /v1/localize/qpc``, ``Content-Type: application/vnd.voloc.qpc``): the GPC
encoder's output, M points of xyz (metres, relative to the query box centre) + F features (3), quantized the
way the map file stores its segments (``voloc.mapfile``): xyz as uint16 codes on a grid of ``xyz_step`` (default
1/32 m, as ``voloc build-map``, on a grid aligned to multiples of the step), features as uint8 codes on
[-1, 1] in steps of 2/255 (per channel between minimum and maximum when one leaves [-1, 1]); points sorted
by their codes with x delta-coded, byte planes, one zstd frame. The aggregator treats the points as a set, so
their order is not kept. Points already snapped the way the map stores them (xyz to 1/32 m, features to 16
levels, ``voloc.aggregate.snap_to_map_grid``) arrive exactly as sent::

    offset  size  field
    0       2     magic b"VQ"
    2       1     version, 1
    3       1     flags: bit 0 = a position prior follows; bit 1 = features on the fixed grid
                  (value = code * 2/255 - 1), so the next two fields are left out; bit 2 = the camera's
                  heading and path follow; bit 3 = the query's free space follows
    4       2     top_k, uint16
    6       1     F, number of features (0..16)
    7       1     coding, 1 = mapfile "sorted-delta-x"
    8       4     M, number of points, uint32 (1..MAX_QPC_POINTS)
    12      12    xyz origin, 3 float32 (value = origin + code * step)
    24      12    xyz step, 3 float32
    36      4F    feature offsets, float32 (only without flag bit 1)
    ..      4F    feature steps, float32 (only without flag bit 1)
    ..      16    prior (only with flag bit 0), as above
    ..      4     heading (only with flag bit 2): the camera's, in the query box frame, float32 radians
    ..      1     K, path positions that follow (only with flag bit 2), uint8 0..MAX_PATH_POINTS
    ..      8K    the camera's path (only with flag bit 2): K (x, y) float32 metres in the query box frame
                  (the server's verifier checks its fits against the map's route with these: voloc.route)
    ..      1     S, cells a side of the free-space raster (only with flag bit 3), uint8 1..255
    ..      4     its cell, float32 metres (only with flag bit 3)
    ..      2     L, uint16, then L bytes: one zstd frame of the S x S bits (numpy packbits, row-major), the
                  cells the camera saw through in the query box frame, centred on the box (voloc.freespace);
                  ~0.3 KB (median 305 bytes on the twin of 07, at most 406)
    ..      ...   zstd frame (content size declared) of M * (6 + F) bytes

Measured on the GPC-compressed sub-maps of the twin of 07 (2081 points on average, snapped as the map stores
them): 5.9 KB per body on average, 7.9 KB at most (the points alone; a query's heading, path and free space
add ~0.35 KB: the twin of 07's query bodies are 5.4 KB, median, with them); on real KITTI 04 (3111 points,
8-bit features) 16.2 KB, at most 19.0 KB. Encoding takes about 5 ms (zstd level 19), decoding 0.4 ms. The
error added is at most step/2 per coordinate and half a code per feature.

Responses are JSON (see ``voloc.server``); this module only defines the request bodies.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import NamedTuple, Sequence

import numpy as np
import zstandard

from .errors import SettingError, WireFormatError
from .freespace import FREE_CELL_M
from .mapfile import XYZ_LEVELS, _decode_points, _encode_points

DESCRIPTOR_MEDIA_TYPE = "application/vnd.voloc.descriptor"
QPC_MEDIA_TYPE = "application/vnd.voloc.qpc"
WIRE_VERSION = 1
MAX_TOP_K = 100
MAX_QPC_POINTS = 1 << 20
MAX_QPC_FEATURES = 16
DEFAULT_QPC_XYZ_STEP = 1 / 32
DEFAULT_QPC_ZSTD_LEVEL = 19

DTYPES = {"int8": 1, "float16": 2, "float32": 3}
_DTYPE_NAMES = {code: name for name, code in DTYPES.items()}
_ITEM = {"int8": np.dtype("i1"), "float16": np.dtype("<f2"), "float32": np.dtype("<f4")}
_FLAG_PRIOR = 1
_FLAG_UNIT_FEATURES = 2
_FLAG_HEADING = 4
_FLAG_FREE = 8
_CODING_SORTED = 1

_DESC_HEAD = struct.Struct("<2sBBBBH")  # magic, version, dtype, flags, reserved, top_k
_QPC_HEAD = struct.Struct("<2sBBHBBI3f3f")  # magic, version, flags, top_k, F, coding, M, origin, step
_PRIOR = struct.Struct("<4f")
_HEADING = struct.Struct("<fB")   # heading, path length
_FREE = struct.Struct("<BfH")     # free-space raster side, cell, compressed length
MAX_PATH_POINTS = 16
_SCALE = struct.Struct("<f")


class Prior(NamedTuple):
    """A position prior: only segments whose box centre lies within ``radius`` metres (3-D distance) of
    ``center`` (map frame) are candidates."""

    center: tuple[float, float, float]
    radius: float


def make_prior(prior) -> Prior | None:
    """A ``Prior`` from None, a Prior, or a ``(center, radius)`` pair; ValueError when not finite or radius <= 0,
    also as the float32 values the wire sends (a radius beyond float32's range, or one that rounds to 0)."""
    if prior is None:
        return None
    try:
        center, radius = prior
        c = np.asarray(center, dtype=np.float64).reshape(3)
        r = float(radius)
    except (TypeError, ValueError, OverflowError):
        raise ValueError(f"prior must be (center [x, y, z], radius), got {prior!r}") from None
    with np.errstate(over="ignore"):   # as the wire sends them: NaN, inf and overflow are not finite there
        sent = np.append(c, r).astype(np.float32)
    if not np.all(np.isfinite(sent)) or sent[3] <= 0:   # a radius <= 0, or one that rounds to 0
        raise ValueError(f"prior centre must be finite and radius positive (as float32), got centre {c.tolist()} "
                         f"radius {r}")
    return Prior(tuple(float(v) for v in c), r)


@dataclass(frozen=True)
class DescriptorRequest:
    """A decoded descriptor request: the descriptor as float32 (exactly as sent), top_k, prior, wire dtype."""

    descriptor: np.ndarray
    top_k: int
    prior: Prior | None
    dtype: str


@dataclass(frozen=True)
class QPCRequest:
    """A decoded compressed-QPC request: xyz (M, 3) and features (M, F) float32, top_k, prior, and the camera's
    heading (radians) and path ((K, 2) metres) in the query box frame, and its free space (None when not
    sent)."""

    xyz: np.ndarray
    features: np.ndarray
    top_k: int
    prior: Prior | None
    heading: float | None = None
    path: np.ndarray | None = None
    free: np.ndarray | None = None       # (S, S) bool free-space raster of free_cell_m cells (voloc.freespace)
    free_cell_m: float | None = None


# ------------------------------------------------------------------------------------------------ descriptor


def encode_descriptor_request(descriptor, top_k: int = 5, prior=None, dtype: str = "int8") -> bytes:
    """The request body for ``descriptor`` (D,), finite; ``dtype`` "int8" (default), "float16" or "float32"."""
    if dtype not in DTYPES:
        raise SettingError(f"dtype must be one of {sorted(DTYPES)}, got {dtype!r}")
    v = _check_vector(descriptor)
    top_k = _check_top_k(top_k)
    prior = make_prior(prior)
    parts = [_DESC_HEAD.pack(b"VD", WIRE_VERSION, DTYPES[dtype], _FLAG_PRIOR if prior else 0, 0, top_k)]
    if prior is not None:
        parts.append(_PRIOR.pack(*prior.center, prior.radius))
    if dtype == "int8":
        codes, scale = _int8_codes(v)
        parts += [_SCALE.pack(scale), codes.tobytes()]
    else:
        with np.errstate(over="ignore"):
            sent = v.astype(_ITEM[dtype])
        if not np.all(np.isfinite(sent)):
            raise ValueError(f"descriptor has values beyond {dtype}'s range (largest {np.abs(v).max():.3g}); "
                             "send it as int8 or normalise it")
        parts.append(sent.tobytes())
    return b"".join(parts)


def decode_descriptor_request(body: bytes) -> DescriptorRequest:
    """Parse a descriptor request body; ``WireFormatError`` naming the field when anything is off."""
    body = bytes(body)
    if len(body) < _DESC_HEAD.size:
        raise WireFormatError(f"descriptor request is {len(body)} bytes, shorter than its {_DESC_HEAD.size}-byte "
                              "header")
    magic, version, dtype_code, flags, reserved, top_k = _DESC_HEAD.unpack_from(body)
    if magic != b"VD":
        raise WireFormatError(f"descriptor request: magic {magic!r}, expected b'VD'")
    if version != WIRE_VERSION:
        raise WireFormatError(f"descriptor request: wire version {version}, this server speaks {WIRE_VERSION}")
    dtype = _DTYPE_NAMES.get(dtype_code)
    if dtype is None:
        raise WireFormatError(f"descriptor request: unknown dtype code {dtype_code} (1 int8, 2 float16, 3 float32)")
    if flags & ~_FLAG_PRIOR or reserved:
        raise WireFormatError(f"descriptor request: unknown flags 0x{flags:02x} / reserved byte {reserved}")
    pos = _DESC_HEAD.size
    prior, pos = _read_prior(body, pos, flags, "descriptor request")
    _check_top_k(top_k, error=WireFormatError)
    scale = 1.0
    if dtype == "int8":
        if len(body) < pos + _SCALE.size:
            raise WireFormatError("descriptor request: int8 body ends before its scale")
        (scale,) = _SCALE.unpack_from(body, pos)
        pos += _SCALE.size
        if not math.isfinite(scale) or scale < 0:
            raise WireFormatError(f"descriptor request: int8 scale {scale} is not a finite non-negative number")
    item = _ITEM[dtype]
    payload = len(body) - pos
    if payload % item.itemsize:
        raise WireFormatError(f"descriptor request: {payload} payload bytes is not a whole number of {dtype} values")
    values = np.frombuffer(body, dtype=item, offset=pos).astype(np.float32)
    if dtype == "int8":
        values *= np.float32(scale)
    if not np.all(np.isfinite(values)):
        raise WireFormatError("descriptor request: descriptor contains NaN or inf")
    return DescriptorRequest(descriptor=values, top_k=int(top_k), prior=prior, dtype=dtype)


def as_sent(descriptor, dtype: str = "int8") -> np.ndarray:
    """The descriptor (float32) exactly as the server decodes it after sending it as ``dtype``."""
    return decode_descriptor_request(encode_descriptor_request(descriptor, 1, None, dtype)).descriptor


def descriptor_request_from_json(obj) -> DescriptorRequest:
    """The JSON form of a descriptor request, ``{"descriptor": [D numbers], "top_k": 5, "prior": {"center":
    [x, y, z], "radius": r}}`` (top_k and prior optional), validated like the binary form."""
    if not isinstance(obj, dict):
        raise WireFormatError("JSON request must be an object with a 'descriptor' list")
    unknown = set(obj) - {"descriptor", "top_k", "prior", "map_id"}
    if unknown:
        raise WireFormatError(f"JSON request: unknown fields {sorted(unknown)}")
    desc = obj.get("descriptor")
    if not isinstance(desc, list) or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in desc):
        raise WireFormatError("JSON request: 'descriptor' must be a list of numbers")
    try:
        values = np.asarray(desc, dtype=np.float64)
    except OverflowError:   # an integer beyond any float
        raise WireFormatError("JSON request: descriptor has a value out of range") from None
    with np.errstate(over="ignore"):
        values = values.astype(np.float32)
    if not np.all(np.isfinite(values)):
        raise WireFormatError("JSON request: descriptor contains NaN or inf, or a value beyond float32")
    top_k = obj.get("top_k", 5)
    if not isinstance(top_k, int) or isinstance(top_k, bool):
        raise WireFormatError(f"JSON request: top_k must be an integer, got {top_k!r}")
    _check_top_k(top_k, error=WireFormatError)
    prior = obj.get("prior")
    if prior is not None:
        if not isinstance(prior, dict) or set(prior) != {"center", "radius"}:
            raise WireFormatError("JSON request: 'prior' must be {\"center\": [x, y, z], \"radius\": metres}")
        try:
            prior = make_prior((prior["center"], prior["radius"]))
        except ValueError as exc:
            raise WireFormatError(f"JSON request: {exc}") from None
    return DescriptorRequest(descriptor=values, top_k=top_k, prior=prior, dtype="float32")


# ------------------------------------------------------------------------------------------------------- QPC


def encode_qpc_request(points, top_k: int = 5, prior=None, *, xyz_step: float = DEFAULT_QPC_XYZ_STEP,
                       level: int = DEFAULT_QPC_ZSTD_LEVEL, heading: float | None = None, path=None,
                       free=None, free_cell_m: float = FREE_CELL_M) -> bytes:
    """The request body for compressed query points (M, 3 + F): xyz in metres (relative to the query box centre,
    as the GPC encoder outputs them) then F features; finite, M >= 1. The step grows where the extent of the
    points would not fit uint16 codes. ``heading`` (radians) and ``path`` ((K, 2) metres, K <= MAX_PATH_POINTS):
    the camera's in the box frame (``QPC.stats["heading_box_rad"]``, ``QPC.path``), when known; a path needs a
    heading. ``free``: the query's free space (``QPC.free``, (S, S) bool, S <= 255, cells of ``free_cell_m``)."""
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] < 3 or len(pts) == 0:
        raise ValueError(f"points must be (M >= 1, 3 + F), got shape {pts.shape}")
    n, n_features = len(pts), pts.shape[1] - 3
    if n > MAX_QPC_POINTS or n_features > MAX_QPC_FEATURES:
        raise ValueError(f"{n} points with {n_features} features: the wire format allows {MAX_QPC_POINTS} points "
                         f"and {MAX_QPC_FEATURES} features")
    if not np.all(np.isfinite(pts)):
        raise ValueError("points contain NaN or inf")
    if not (xyz_step > 0 and math.isfinite(xyz_step)):
        raise SettingError(f"xyz_step must be positive, got {xyz_step}")
    top_k = _check_top_k(top_k)
    prior = make_prior(prior)
    if heading is not None and not math.isfinite(heading):
        raise ValueError(f"heading must be a finite angle in radians, got {heading!r}")
    if path is not None:
        path = np.asarray(path, dtype=np.float64)
        if (heading is None or path.ndim != 2 or path.shape[1] != 2 or len(path) > MAX_PATH_POINTS
                or not np.all(np.abs(path) < 1e30)):
            raise ValueError(f"path must be (K <= {MAX_PATH_POINTS}, 2) finite float32 (x, y) positions, sent with "
                             f"a heading; got shape {path.shape}")
    if free is not None:
        free = np.asarray(free)
        cell32 = float(np.float32(free_cell_m)) if abs(free_cell_m) < 3e38 else math.inf   # as it travels
        if (free.ndim != 2 or free.shape[0] != free.shape[1] or not 1 <= len(free) <= 255 or free.dtype != bool
                or not (cell32 > 0 and math.isfinite(cell32))):
            raise ValueError(f"free must be a square bool raster of 1..255 cells a side with a positive cell, got "
                             f"shape {free.shape} dtype {free.dtype} cell {free_cell_m!r}")
    lo, hi = pts[:, :3].min(axis=0), pts[:, :3].max(axis=0)
    step = np.maximum(np.float64(xyz_step), (hi - lo) / (XYZ_LEVELS - 2))
    # Origin and step travel as float32: quantize with the rounded values so both sides agree exactly.
    step = step.astype(np.float32).astype(np.float64)
    origin = (np.floor(lo / step) * step).astype(np.float32).astype(np.float64)
    unit_features = bool(n_features) and bool(np.all(np.abs(pts[:, 3:]) <= 1))
    if unit_features:
        # GPC features lie in [-1, 1]: the fixed grid of 2/255 (not sent, so not rounded to float32) holds the
        # 16 levels the map snaps them to exactly (every 17th code): the server describes what the client would.
        f_offset, f_step = _unit_feature_grid(n_features)
    else:
        f_offset = pts[:, 3:].min(axis=0).astype(np.float32).astype(np.float64)
        f_step = ((pts[:, 3:].max(axis=0) - f_offset) / 255).astype(np.float32).astype(np.float64)
    raw = _encode_points(pts, origin, step, f_offset, f_step, "sorted-delta-x")
    flags = ((_FLAG_PRIOR if prior else 0) | (_FLAG_UNIT_FEATURES if unit_features else 0)
             | (_FLAG_HEADING if heading is not None else 0) | (_FLAG_FREE if free is not None else 0))
    parts = [_QPC_HEAD.pack(b"VQ", WIRE_VERSION, flags, top_k, n_features, _CODING_SORTED, n, *origin, *step)]
    if not unit_features:
        parts += [f_offset.astype("<f4").tobytes(), f_step.astype("<f4").tobytes()]
    if prior is not None:
        parts.append(_PRIOR.pack(*prior.center, prior.radius))
    if heading is not None:
        k = 0 if path is None else len(path)
        parts.append(_HEADING.pack(math.remainder(heading, 2 * math.pi), k))
        if k:
            parts.append(path.astype("<f4").tobytes())
    if free is not None:
        bits = zstandard.ZstdCompressor(level=level, write_content_size=True).compress(np.packbits(free).tobytes())
        parts += [_FREE.pack(len(free), free_cell_m, len(bits)), bits]
    parts.append(zstandard.ZstdCompressor(level=level, write_content_size=True).compress(raw))
    return b"".join(parts)


def decode_qpc_request(body: bytes) -> QPCRequest:
    """Parse a compressed-QPC request body; ``WireFormatError`` naming the field when anything is off."""
    body = bytes(body)
    if len(body) < _QPC_HEAD.size:
        raise WireFormatError(f"QPC request is {len(body)} bytes, shorter than its {_QPC_HEAD.size}-byte header")
    magic, version, flags, top_k, n_features, coding, n, *rest = _QPC_HEAD.unpack_from(body)
    if magic != b"VQ":
        raise WireFormatError(f"QPC request: magic {magic!r}, expected b'VQ'")
    if version != WIRE_VERSION:
        raise WireFormatError(f"QPC request: wire version {version}, this server speaks {WIRE_VERSION}")
    if flags & ~(_FLAG_PRIOR | _FLAG_UNIT_FEATURES | _FLAG_HEADING | _FLAG_FREE):
        raise WireFormatError(f"QPC request: unknown flags 0x{flags:02x}")
    if coding != _CODING_SORTED:
        raise WireFormatError(f"QPC request: unknown point coding {coding}")
    _check_top_k(top_k, error=WireFormatError)
    if not 1 <= n <= MAX_QPC_POINTS or n_features > MAX_QPC_FEATURES:
        raise WireFormatError(f"QPC request: {n} points with {n_features} features is outside 1..{MAX_QPC_POINTS} "
                              f"points, 0..{MAX_QPC_FEATURES} features")
    origin = np.array(rest[:3], dtype=np.float64)
    step = np.array(rest[3:], dtype=np.float64)
    pos = _QPC_HEAD.size
    if flags & _FLAG_UNIT_FEATURES:
        f_offset, f_step = _unit_feature_grid(n_features)
    else:
        if len(body) < pos + 8 * n_features:
            raise WireFormatError("QPC request: body ends inside the feature quantization")
        f_offset = np.frombuffer(body, "<f4", n_features, pos).astype(np.float64)
        f_step = np.frombuffer(body, "<f4", n_features, pos + 4 * n_features).astype(np.float64)
        pos += 8 * n_features
    quant = np.concatenate([origin, step, f_offset, f_step])
    if not np.all(np.isfinite(quant)) or np.any(step <= 0) or np.any(f_step < 0):
        raise WireFormatError("QPC request: quantization origin/step are not finite, or a step is not positive")
    prior, pos = _read_prior(body, pos, flags, "QPC request")
    heading = path = None
    if flags & _FLAG_HEADING:
        if len(body) < pos + _HEADING.size:
            raise WireFormatError("QPC request: body ends inside the heading")
        heading, k = _HEADING.unpack_from(body, pos)
        pos += _HEADING.size
        if k > MAX_PATH_POINTS or len(body) < pos + 8 * k:
            raise WireFormatError(f"QPC request: a path of {k} positions (at most {MAX_PATH_POINTS}) does not fit")
        path = np.frombuffer(body, "<f4", 2 * k, pos).astype(np.float64).reshape(k, 2) if k else None
        pos += 8 * k
        if not math.isfinite(heading) or (path is not None and not np.isfinite(path).all()):
            raise WireFormatError(f"QPC request: heading {heading} or the camera path is not finite")
    free, free_cell, pos = _read_free(body, pos, flags)
    raw_length = n * (6 + n_features)
    frame = body[pos:]
    try:
        declared = zstandard.frame_content_size(frame)
        if declared != raw_length:
            raise WireFormatError(f"QPC request: zstd frame declares {declared} bytes, {n} points need {raw_length}")
        raw = zstandard.ZstdDecompressor().decompress(frame, max_output_size=raw_length)
    except zstandard.ZstdError as exc:
        raise WireFormatError(f"QPC request: zstd data is corrupted ({exc})") from None
    if len(raw) != raw_length:
        raise WireFormatError(f"QPC request: points decompress to {len(raw)} bytes, expected {raw_length}")
    try:
        pts = _decode_points(raw, n, n_features, (origin, step, f_offset, f_step, "sorted-delta-x"))
    except ValueError as exc:
        raise WireFormatError(f"QPC request: {exc}") from None
    if not np.all(np.isfinite(pts)):
        raise WireFormatError("QPC request: decoded points are not finite (quantization overflows float32)")
    return QPCRequest(xyz=np.ascontiguousarray(pts[:, :3]), features=np.ascontiguousarray(pts[:, 3:]),
                      top_k=int(top_k), prior=prior, heading=None if heading is None else float(heading), path=path,
                      free=free, free_cell_m=free_cell)


# --------------------------------------------------------------------------------------------------- helpers


def _unit_feature_grid(n_features: int) -> tuple[np.ndarray, np.ndarray]:
    """Offsets and steps of the fixed feature grid: [-1, 1] in 255 steps."""
    return np.full(n_features, -1.0), np.full(n_features, 2 / 255)


def _check_vector(descriptor) -> np.ndarray:
    v = np.asarray(descriptor, dtype=np.float64)
    if v.ndim != 1 or v.size == 0:
        raise ValueError(f"descriptor must be a non-empty 1-d vector, got shape {v.shape}")
    if not np.all(np.isfinite(v)):
        raise ValueError("descriptor contains NaN or inf")
    return v


def _int8_codes(v: np.ndarray) -> tuple[np.ndarray, float]:
    peak = float(np.max(np.abs(v)))
    if peak == 0:
        return np.zeros(v.shape, dtype=np.int8), 0.0
    scale = float(np.float32(peak / 127))
    codes = np.clip(np.rint(v / scale), -127, 127).astype(np.int8)
    return codes, scale


def _check_top_k(top_k, error: type[Exception] = SettingError) -> int:
    if isinstance(top_k, bool) or not isinstance(top_k, (int, np.integer)) or not 1 <= top_k <= MAX_TOP_K:
        raise error(f"top_k must be an integer in 1..{MAX_TOP_K}, got {top_k!r}")
    return int(top_k)


def _read_free(body: bytes, pos: int, flags: int) -> tuple[np.ndarray | None, float | None, int]:
    if not flags & _FLAG_FREE:
        return None, None, pos
    if len(body) < pos + _FREE.size:
        raise WireFormatError("QPC request: body ends inside the free-space header")
    side, cell, length = _FREE.unpack_from(body, pos)
    pos += _FREE.size
    if not side or not (math.isfinite(cell) and cell > 0) or len(body) < pos + length:
        raise WireFormatError(f"QPC request: free-space raster of {side} cells of {cell} m in {length} bytes does "
                              "not fit")
    want, frame = (side * side + 7) // 8, body[pos:pos + length]
    try:   # the declared size first: a frame that claims more would be decompressed in full before any check
        declared = zstandard.frame_content_size(frame)
        if declared != want:
            raise WireFormatError(f"QPC request: free-space raster declares {declared} bytes, {side} x {side} cells "
                                  f"need {want}")
        bits = zstandard.ZstdDecompressor().decompress(frame, max_output_size=want)
    except zstandard.ZstdError as exc:
        raise WireFormatError(f"QPC request: free-space raster is corrupted ({exc})") from None
    if len(bits) != want:
        raise WireFormatError(f"QPC request: free-space raster holds {len(bits)} bytes, {side} x {side} cells need "
                              f"{want}")
    free = np.unpackbits(np.frombuffer(bits, np.uint8), count=side * side).reshape(side, side).astype(bool)
    return free, float(cell), pos + length


def _read_prior(body: bytes, pos: int, flags: int, what: str) -> tuple[Prior | None, int]:
    if not flags & _FLAG_PRIOR:
        return None, pos
    if len(body) < pos + _PRIOR.size:
        raise WireFormatError(f"{what}: body ends inside the position prior")
    x, y, z, r = _PRIOR.unpack_from(body, pos)
    if not all(math.isfinite(v) for v in (x, y, z, r)) or r <= 0:
        raise WireFormatError(f"{what}: prior centre ({x}, {y}, {z}) radius {r} must be finite with radius > 0")
    return Prior((x, y, z), r), pos + _PRIOR.size


def descriptor_body_size(dim: int = 256, dtype: str = "int8", prior: bool = False) -> int:
    """Bytes of a descriptor request body of ``dim`` values (268 for 256-d int8 without a prior)."""
    return (_DESC_HEAD.size + (_PRIOR.size if prior else 0) + (_SCALE.size if dtype == "int8" else 0)
            + dim * _ITEM[dtype].itemsize)


__all__: Sequence[str] = (
    "DESCRIPTOR_MEDIA_TYPE", "QPC_MEDIA_TYPE", "MAX_TOP_K", "Prior", "make_prior", "DescriptorRequest",
    "QPCRequest", "encode_descriptor_request", "decode_descriptor_request", "as_sent",
    "descriptor_request_from_json", "encode_qpc_request", "decode_qpc_request", "descriptor_body_size",
)
