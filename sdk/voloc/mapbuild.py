"""Cut a LiDAR sequence into sub-maps: the map side's first stage (paper, Sec. IV-A; Wiesmann et al. 2021).

A sub-map is every point of the accumulated map inside an axis-aligned 40 x 40 x 15 m box around a key position
on the trajectory, voxelised at 0.1 m and stored relative to the box centre. Key positions are placed every 20 m
of travelled distance, starting with the first frame (a 69 m drive gives keys at 0, 20, 40 and 60 m).

**Vertical placement of the box.** The box centre is the key velodyne position raised by ``z_offset``:

    centre z = velodyne z - sensor_height + box_z / 2 - ground_margin = velodyne z + 3.92 m   (defaults)

with ``sensor_height`` = 1.73 m (KITTI's HDL-64E above the road) and ``ground_margin`` = 1.85 m: the road lies
1.85 m above the floor of the box and the centre 5.65 m above the road, which is KITTI's camera (1.65 m) + 4 m,
the box that ``voloc.qpc`` puts around the camera for query clouds ("key pose + 4 m" in the deep-compression
code). On the real 04 excerpt the LiDAR points span 2.9 m below to 2.6 m above the scanner (0.1 / 100
percentiles; the HDL-64E looks at most 2 degrees up), i.e. 1.2 m below the road to 4.3 m above it: well inside
the 1.85 m under and 13.15 m over the road that the box holds (the upper part is for the camera's view of
facades in query clouds and for hills).

**Accumulation** streams over the scans once and keeps memory bounded: from the poses alone it knows, for every
box, which scans can reach it (sensor within ``max_range`` of the box), so a box is open only from its first to
its last reaching scan, and is yielded (and forgotten) as soon as no later scan can add to it. Each open box holds
a sparse voxel hash at ``voxel`` m (sum of coordinates and count per voxel); each point is the barycentre of its
voxel. Points farther than ``max_range`` from their scanner and nearer than ``min_range`` (the car itself) are
dropped. ``max_range`` is 80 m: a wall beside the road is seen to ~2 m above the road from close by (the beams rise
2 degrees at most) and to its upper parts only from farther away, which a 50 m cut (the default until 2026-12-17;
the shipped GPC and aggregator were trained on such sub-maps) lost. On the validation twins 03 / 05 / 08 the
verified R@1 (re-rank 50) is 100 / 80.0 / 60.2 at 50 m, 100 / 87.3 / 65.2 at 80 m and 100 / 86.4 / 63.4 at 120 m
(the HDL-64E's reach); 80 m also makes smaller maps than 120 m (``tools/export/README.md``, "The whole map").

With ``revisits=True`` a box also takes the scans of a later pass through it (loops), which keeps the box open
until then; ``revisits=False`` uses only the pass that contains the key frame. A box that waits more than
``spill_after`` scans (100 by default, 10 s of KITTI) for its next pass is written to a temporary folder (~40 bytes
a voxel; ``spill_dir``, else ``$TMPDIR``: on a tmpfs that saves no memory) and read back when that pass begins, so
memory holds the boxes in reach and those about to be reached again. On KITTI 00's poses 160 boxes are open at
once with revisits (18 without), of which at most 49 are in reach of one scan; ``voloc bench mapbuild`` measured a
peak of 0.76 GB spilling against 2.3 GB all in memory (``README.md``, "Cutting sub-maps"). The voxel sums are
integers (fixed point, 2^-24 m), so a sub-map is the same to the bit however its scans are merged or spilled. Where
a spill cannot be written (disk full), the box stays in memory and spilling stops, with a warning.

Segments are yielded in the order they are completed (by their last reaching scan, which is key order on a
drive without loops); ``Segment.id`` is the key index, so ``sorted(..., key=lambda s: s[0].id)`` restores it.
"""

from __future__ import annotations

import logging
import math
import operator
import shutil
import tempfile
from collections.abc import Callable, Iterable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from .errors import DatasetError, SettingError
from .mapfile import MapWriteReport, Segment, unusable_points

log = logging.getLogger("voloc.mapbuild")

KITTI_SENSOR_HEIGHT = 1.73  # m, HDL-64E above the road on the KITTI car

ProgressFn = Callable[[int, int], None]  # (scans done, scans in total)
SPILL_AFTER = 100  # scans: a box whose next reaching scan is farther away waits on disk, not in memory
FIXED_POINT = 2.0 ** 24  # voxel sums in integer units of 2^-24 m: exact, so independent of the order of adding


@dataclass(frozen=True)
class SubmapConfig:
    """How a sequence is cut into sub-maps. ``asdict(config)`` is written next to every result."""

    box_size: tuple[float, float, float] = (40.0, 40.0, 15.0)
    key_spacing: float = 20.0  # m of travelled distance between key positions
    voxel: float = 0.1  # m
    max_range: float = 80.0  # m, points farther from their scanner are dropped (HDL-64E: up to 120 m)
    min_range: float = 3.0  # m, the car and its roof rack
    sensor_height: float = KITTI_SENSOR_HEIGHT
    ground_margin: float = 1.85  # m of box below the road
    revisits: bool = True
    min_points: int = 1  # boxes with fewer voxels are skipped (with a warning naming them)

    def __post_init__(self):
        if not (math.isfinite(self.max_range) and self.max_range > self.min_range):
            raise SettingError(f"max_range must be a finite number of metres above min_range "
                               f"({self.min_range:g}), got {self.max_range!r}")

    @property
    def z_offset(self) -> float:
        """Box centre z minus key velodyne z (3.92 m by default): puts the road ``ground_margin`` above the floor."""
        return -self.sensor_height + self.box_size[2] / 2 - self.ground_margin

    def to_dict(self) -> dict:
        return {**asdict(self), "z_offset": self.z_offset}


PRESETS: dict[str, SubmapConfig] = {
    "kitti": SubmapConfig(),
}


# ---------------------------------------------------------------------------------------------- key positions


def key_frames(positions: np.ndarray, spacing: float) -> np.ndarray:
    """Indices of the key frames: frame 0, then the first frame at or past each further ``spacing`` m travelled."""
    positions = np.asarray(positions, dtype=np.float64)
    if len(positions) == 0:
        return np.zeros(0, dtype=np.int64)
    travelled = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(positions, axis=0), axis=1))])
    marks = np.arange(0.0, travelled[-1] + 1e-9, spacing)
    return np.unique(np.searchsorted(travelled, marks - 1e-9, side="left")).astype(np.int64)


def box_centers(map_from_velo: np.ndarray, keys: np.ndarray, config: SubmapConfig) -> np.ndarray:
    """(K, 3) box centres in the map frame: key velodyne positions raised by ``config.z_offset``."""
    centers = np.asarray(map_from_velo, dtype=np.float64)[keys, :3, 3].copy()
    centers[:, 2] += config.z_offset
    return centers


def reach_mask(sensor_positions: np.ndarray, centers: np.ndarray, config: SubmapConfig) -> np.ndarray:
    """(n_frames, K) bool: scan i can put points into box k (its range sphere meets the box)."""
    half = np.asarray(config.box_size, dtype=np.float64) / 2
    gap = np.maximum(np.abs(sensor_positions[:, None, :] - centers[None, :, :]) - half, 0.0)
    return np.linalg.norm(gap, axis=2) <= config.max_range


def reach_span(reach: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per box of a (n_frames, K) ``reach_mask``: its first and last reaching scan (n and -1 where none); the
    cutter holds a box open from the first until the last."""
    n, seen = len(reach), reach.any(axis=0)
    return np.where(seen, reach.argmax(axis=0), n), np.where(seen, n - 1 - reach[::-1].argmax(axis=0), -1)


# -------------------------------------------------------------------------------------------- voxel accumulator


class _VoxelBox:
    """Sparse voxel hash of one box: per occupied voxel the sum of its points (box-relative, fixed point) and their
    count. Points wait in a buffer (float32) until it outgrows the hash (``merge_factor`` times its voxels, at
    least ``merge_min`` points); ``spill`` parks the hash in a file."""

    merge_factor, merge_min = 1, 1 << 19  # KITTI 00 (bench mapbuild): half the memory of 4x, 3% slower

    def __init__(self, center: np.ndarray, config: SubmapConfig):
        self.center = center
        self.half = np.asarray(config.box_size, dtype=np.float64) / 2
        self.voxel = config.voxel
        self.dims = np.ceil(2 * self.half / self.voxel).astype(np.int64)
        self.keys = np.zeros(0, dtype=np.int64)
        self.sums = np.zeros((0, 3), dtype=np.int64)  # FIXED_POINT units: a 40 m box's |x| < 2^29, so 2^34 points
        self.counts = np.zeros(0, dtype=np.int64)
        self._pending: list[tuple[np.ndarray, np.ndarray]] = []
        self._pending_n = 0
        self._spilled: Path | None = None

    def add(self, local: np.ndarray, origin: np.ndarray) -> None:
        """Add points given as ``local`` (n, 3) float32 offsets from ``origin`` (the scanner, map frame)."""
        self._restore()
        shift = (origin - self.center).astype(np.float32)
        hx, hy, hz = self.half.astype(np.float32)
        x, y, z = local[:, 0] + shift[0], local[:, 1] + shift[1], local[:, 2] + shift[2]
        inside = (np.abs(x) < hx) & (np.abs(y) < hy) & (np.abs(z) < hz)
        if not inside.any():
            return
        rel = np.stack([x[inside], y[inside], z[inside]], axis=1)
        idx = np.floor((rel + self.half.astype(np.float32)) / np.float32(self.voxel)).astype(np.int64)
        np.minimum(idx, self.dims - 1, out=idx)  # float rounding just below the far face
        keys = (idx[:, 0] * self.dims[1] + idx[:, 1]) * self.dims[2] + idx[:, 2]
        self._pending.append((keys, rel))
        self._pending_n += len(keys)
        if self._pending_n > max(self.merge_factor * len(self.keys), self.merge_min):  # amortised
            self._merge()

    def _merge(self) -> None:
        if not self._pending:
            return
        keys = np.concatenate([self.keys] + [k for k, _ in self._pending])
        fixed = [np.rint(p.astype(np.float64) * FIXED_POINT).astype(np.int64) for _, p in self._pending]
        sums = np.concatenate([self.sums] + fixed)
        counts = np.concatenate([self.counts, np.ones(self._pending_n, dtype=np.int64)])
        self._pending, self._pending_n = [], 0
        order = np.argsort(keys)
        keys = keys[order]
        first = np.empty(len(keys), dtype=bool)
        first[:1] = True
        np.not_equal(keys[1:], keys[:-1], out=first[1:])
        starts = np.flatnonzero(first)
        self.keys = keys[starts]
        self.sums = np.add.reduceat(sums[order], starts, axis=0)
        self.counts = np.add.reduceat(counts[order], starts)

    def points(self) -> np.ndarray:
        """(N, 3) float32 voxel barycentres relative to the box centre, in voxel-key order."""
        self._restore()
        self._merge()
        pts = self.sums / (FIXED_POINT * self.counts[:, None].astype(np.float64))
        return np.clip(pts, -self.half, self.half).astype(np.float32)

    def spill(self, path: Path) -> None:
        """Merge, write the hash to ``path`` and let go of it until the next ``add`` or ``points``. Where the file
        cannot be written the box is left as it was (in memory) and the OSError raised."""
        if self._spilled is not None:
            return
        self._merge()
        try:
            np.savez(path, keys=self.keys, sums=self.sums, counts=self.counts)
        except OSError:
            Path(path).unlink(missing_ok=True)
            raise
        self.keys, self.sums, self.counts = (np.zeros((0,) + a.shape[1:], a.dtype)
                                             for a in (self.keys, self.sums, self.counts))
        self._spilled = Path(path)

    def _restore(self) -> None:
        if self._spilled is None:
            return
        with np.load(self._spilled) as saved:
            self.keys, self.sums, self.counts = saved["keys"], saved["sums"], saved["counts"]
        self._spilled.unlink()
        self._spilled = None


# ------------------------------------------------------------------------------------------------- the stage


def submaps_from_scans(
    scan: Callable[[int], np.ndarray],
    map_from_velo: np.ndarray,
    sequence: str = "",
    config: SubmapConfig | None = None,
    progress: ProgressFn | None = None,
    spill_after: int | None = SPILL_AFTER,
    spill_dir: str | Path | None = None,
) -> Iterator[tuple[Segment, np.ndarray]]:
    """Sub-maps of a drive given ``scan(i)`` -> (N, >=3) points in velodyne frame i and (n, 4, 4) ``map_from_velo``.

    Yields ``(Segment, points)`` with points (N, 3) float32 relative to the box centre, each box as soon as it is
    complete (see the module docstring); boxes with fewer than ``config.min_points`` voxels are skipped with a
    warning. ``progress(done, total)`` is called after every scan. A box whose next reaching scan is more than
    ``spill_after`` scans away waits in a temporary folder (under ``spill_dir``, else the system's), removed when
    the generator ends; ``spill_after=None`` keeps every box in memory. The points are the same either way.
    """
    config = config or SubmapConfig()
    spill_after = _check_spill_after(spill_after)
    map_from_velo = np.asarray(map_from_velo, dtype=np.float64)
    if map_from_velo.ndim != 3 or map_from_velo.shape[1:] != (4, 4):
        raise ValueError(f"map_from_velo must be (n, 4, 4), got {map_from_velo.shape}")
    if not np.all(np.isfinite(map_from_velo)):
        raise ValueError("map_from_velo contains nan or inf")
    n = len(map_from_velo)
    sensors = map_from_velo[:, :3, 3]

    # 1. Key positions every key_spacing m of travel, boxes around them, and which scans reach which box.
    keys = key_frames(sensors, config.key_spacing)
    centers = box_centers(map_from_velo, keys, config)
    reach = reach_mask(sensors, centers, config) if len(keys) else np.zeros((n, 0), dtype=bool)
    if not config.revisits:
        reach = _same_pass(reach, keys)
    first, last = reach_span(reach)
    log.info("sequence %s: %d scans, %d key positions", sequence, n, len(keys))

    # 2. Stream the scans once: each goes into the open boxes it reaches; a box is emitted after its last scan,
    #    and waits on disk while its next pass is more than spill_after scans away.
    open_boxes: dict[int, _VoxelBox] = {}
    folder = _spill_folder(spill_dir) if spill_after is not None and len(keys) > 1 else None
    spilling = folder is not None
    try:
        for i in range(n):
            for k in np.flatnonzero(first == i):
                open_boxes[int(k)] = _VoxelBox(centers[k], config)
            targets = [k for k in open_boxes if reach[i, k]]
            if targets:
                local = _scan_local(scan(i), map_from_velo[i], config)
                for k in targets:
                    open_boxes[k].add(local, sensors[i])
            for k in np.flatnonzero(last == i):
                yield from _emit(int(k), open_boxes.pop(int(k)), keys, sequence, config)
            for k in targets if spilling else ():
                if k in open_boxes and not reach[i + 1, k] and np.argmax(reach[i + 1:, k]) >= spill_after:
                    try:
                        open_boxes[k].spill(folder / f"box{k}.npz")
                    except OSError as exc:   # those already on disk are read back as usual
                        log.warning("cannot spill sub-map %d to %s (%s): the boxes waiting for a revisit stay in "
                                    "memory from here on", k, folder, exc)
                        spilling = False
                        break
            if progress is not None:
                progress(i + 1, n)
    finally:
        if folder is not None:
            shutil.rmtree(folder, ignore_errors=True)


def window_cloud(scan: Callable[[int], np.ndarray], map_from_velo: np.ndarray, frames, center: np.ndarray,
                 config: SubmapConfig | None = None) -> np.ndarray:
    """The LiDAR of a stretch of drive as one box: the scans of ``frames`` accumulated (0.1 m voxels, as a
    sub-map) into the box around ``center`` (map frame). Returns (N, 3) float32 relative to the centre, map axes.
    This is the "LiDAR query" of a query window (the Retriever setting), cut exactly like the map's sub-maps."""
    config = config or SubmapConfig()
    map_from_velo = np.asarray(map_from_velo, dtype=np.float64)
    box = _VoxelBox(np.asarray(center, dtype=np.float64), config)
    for i in frames:
        box.add(_scan_local(scan(int(i)), map_from_velo[int(i)], config), map_from_velo[int(i), :3, 3])
    return box.points()


def submaps(seq, config: SubmapConfig | None = None, progress: ProgressFn | None = None,
            spill_after: int | None = SPILL_AFTER, spill_dir=None) -> Iterator[tuple[Segment, np.ndarray]]:
    """Sub-maps of a :class:`voloc.kitti.KittiSequence` (velodyne scans + poses + Tr): :func:`submaps_from_scans`."""
    if not seq.velodyne_paths:
        raise DatasetError("sequence has no Velodyne scans (velodyne/)", seq.seq_dir)
    yield from submaps_from_scans(seq.scan, seq.map_from_velo, seq.name, config, progress, spill_after, spill_dir)


# ---------------------------------------------------------------------------------------------------- helpers


def _scan_local(scan: np.ndarray, map_from_velo: np.ndarray, config: SubmapConfig) -> np.ndarray:
    """The scan's points within range, rotated into the map frame but still relative to the scanner (float32:
    small numbers, so no precision is lost far from the map origin). NaN and inf fail the range test."""
    scan = np.asarray(scan)
    x, y, z = (scan[:, d].astype(np.float32) for d in range(3))
    r2 = x * x + y * y + z * z
    keep = (r2 <= np.float32(config.max_range ** 2)) & (r2 >= np.float32(config.min_range ** 2))
    x, y, z = x[keep], y[keep], z[keep]
    rot = map_from_velo[:3, :3].astype(np.float32)
    out = np.empty((len(x), 3), dtype=np.float32)
    for d in range(3):  # three axpy's: much faster than a (n, 3) @ (3, 3) matmul in numpy
        out[:, d] = rot[d, 0] * x + rot[d, 1] * y + rot[d, 2] * z
    return out


def _check_spill_after(spill_after):
    if spill_after is None:
        return None
    try:
        value = None if isinstance(spill_after, bool) else operator.index(spill_after)
    except TypeError:
        value = None
    if value is None or value < 1:
        raise SettingError(f"spill_after must be a whole number of scans >= 1 or None, got {spill_after!r}")
    return value


def _spill_folder(spill_dir) -> Path:
    """A new folder (absolute) for the boxes waiting for a revisit, under ``spill_dir`` or the system's temp."""
    try:
        return Path(tempfile.mkdtemp(prefix="voloc-submaps-", dir=spill_dir)).resolve()
    except OSError as exc:
        where = spill_dir if spill_dir is not None else tempfile.gettempdir()
        raise DatasetError(f"cannot make a folder for the sub-maps waiting for a revisit ({exc.strerror}); pass "
                           "spill_dir or set TMPDIR to a writable folder", where) from exc


def _emit(k: int, box: _VoxelBox, keys: np.ndarray, sequence: str, config: SubmapConfig):
    points = box.points()
    segment = Segment(id=k, sequence=sequence, frame=int(keys[k]), center=tuple(box.center))
    if len(points) < config.min_points:
        log.warning("skipping sub-map %d (sequence %s, frame %d): %d points, fewer than %d",
                    k, sequence, segment.frame, len(points), config.min_points)
        return
    yield segment, points


def _same_pass(reach: np.ndarray, keys: np.ndarray) -> np.ndarray:
    """Keep, per box, only the contiguous run of reaching scans that contains its key frame."""
    out = np.zeros_like(reach)
    for k, key in enumerate(keys):
        col = reach[:, k]
        lo = key
        while lo > 0 and col[lo - 1]:
            lo -= 1
        hi = key
        while hi + 1 < len(col) and col[hi + 1]:
            hi += 1
        out[lo:hi + 1, k] = True
    return out


def collect(items: Iterable[tuple[Segment, np.ndarray]]) -> tuple[list[Segment], list[np.ndarray]]:
    """Gather an iterator of sub-maps into (segments, points) lists in id order."""
    pairs = sorted(items, key=lambda item: item[0].id)
    return [s for s, _ in pairs], [p for _, p in pairs]


# ------------------------------------------------------------------------------------------------- the map file

# Storage defaults: features snapped to the 16 levels the shipped GPC was trained with, coordinates at 1/32 m
# (trained with 1/64 m noise; 1/32 m adds ~1 mm of chamfer on the twins of 07/10 and takes them from 346x /
# 278x to 399x / 3xx against float32 xyz of the 0.1 m sub-maps).
DEFAULT_XYZ_STEP = 0.03125
DEFAULT_FEATURE_LEVELS = 16


def snap_features(features, levels: int) -> np.ndarray:
    """Features in [-1, 1] (the encoder's tanh) snapped to ``levels`` uniform values, ends included."""
    step = 2.0 / (levels - 1)
    return (np.round((np.clip(features, -1.0, 1.0) + 1.0) / step) * step - 1.0).astype(np.float32)


@dataclass
class BuiltMap:
    """What :func:`build_map` wrote (``report``: path, bytes, segments, points, skipped) and what it cost."""

    report: MapWriteReport
    raw_points: int             # voxels of the uncompressed sub-maps
    encode_seconds: float       # GPC encoder, all sub-maps
    describe_seconds: float     # aggregator, all sub-maps

    @property
    def raw_bytes(self) -> int:
        """The uncompressed sub-maps as float32 xyz (what the compression ratio is measured against)."""
        return 12 * self.raw_points


def build_map(items: Iterable[tuple[Segment, np.ndarray]], out, encoder, aggregator=None, *, map_id: str,
              xyz_step: float = DEFAULT_XYZ_STEP, feature_levels: int = DEFAULT_FEATURE_LEVELS,
              meta: dict | None = None, on_submap: Callable[[int], None] | None = None, views=None,
              on_view: Callable[[int], None] | None = None) -> BuiltMap:
    """Compress sub-maps into a ``.vlmap`` file: the map side after :func:`submaps` (``voloc build-map``).

    ``items`` yields ``(Segment, points)`` (points relative to the box centre); ``encoder`` is a
    :class:`voloc.gpc.GPCEncoder`; ``aggregator`` a :class:`voloc.aggregate.Aggregator` for the place
    descriptors, or None for a map without them. Each sub-map is (1) compressed by the encoder, (2) its features
    snapped to ``feature_levels`` (0 or 1: left to the file's 8-bit coding), (3) described by the aggregator from
    the points as the file will hold them (xyz on its ``xyz_step`` grid), then all are written in segment-id
    order. ``on_submap(count)`` is called after each sub-map. A sub-map with no points, or with NaN / inf, is
    skipped before it is encoded, with a warning that names it, and listed in ``report.skipped``. ``DatasetError``
    when ``items`` yields nothing usable.

    ``views`` (a :class:`voloc.camview.ViewConfig`) describes each sub-map by its camera view instead (what a
    camera driving the map's route would triangulate of it, compressed and described as a query is): the
    sub-maps are kept in a temporary folder until every box centre is known, then viewed along the drive in a
    second pass (``on_view(count)`` after each). A sub-map with no neighbour on its drive has no route to look
    along and keeps the descriptor of its points (logged).
    """
    import time

    from .aggregate import snap_to_map_grid
    from .mapfile import DEFAULT_BOX_SIZE, XYZ_LEVELS, write_map

    step = xyz_step or np.asarray(DEFAULT_BOX_SIZE, np.float64) / XYZ_LEVELS   # write_map's step for 0 / None

    def describe(xyz, features):   # on the grid the file codes the points on (from the box's corner)
        return aggregator.describe(*snap_to_map_grid(xyz, features, step,
                                                     feature_levels if feature_levels > 1 else 256))

    rows = []  # (segment, compressed points, descriptor or None, raw points)
    skipped = []  # (segment id, reason): sub-maps left out before encoding
    t_encode = t_describe = 0.0
    with tempfile.TemporaryDirectory(prefix="voloc-views-") as kept:
        for segment, points in items:
            reason = unusable_points(points)
            if reason is not None:
                log.warning("skipping sub-map %s (sequence %s, frame %s): %s", segment.id, segment.sequence,
                            segment.frame, reason)
                skipped.append((segment.id, reason))
                continue
            t0 = time.perf_counter()
            xyz, features = encoder.encode(points)
            t_encode += time.perf_counter() - t0
            if feature_levels > 1:
                features = snap_features(features, feature_levels)
            descriptor = None
            if aggregator is not None and views is None:
                t0 = time.perf_counter()
                descriptor = describe(xyz, features)
                t_describe += time.perf_counter() - t0
            elif aggregator is not None:
                np.save(Path(kept) / f"{len(rows)}.npy", np.asarray(points, np.float32))
            rows.append((segment, np.concatenate([xyz, features], axis=1), descriptor, int(len(points))))
            if on_submap is not None:
                on_submap(len(rows))
        if aggregator is not None and views is not None and rows:
            t0 = time.perf_counter()
            rows = _describe_views(rows, Path(kept), encoder, describe, views, on_view)
            t_describe += time.perf_counter() - t0
    if not rows:
        from .errors import DatasetError

        why = f" ({len(skipped)} skipped: no points, or NaN)" if skipped else ""
        raise DatasetError(f"no sub-maps to build a map from{why}",
                           (meta or {}).get("source") or (meta or {}).get("submaps") or out)
    rows.sort(key=lambda row: row[0].id)
    raw_points = [r[3] for r in rows]
    meta = {**(meta or {}), "feature_levels": feature_levels or None,
            "raw_points": {str(r[0].id): r[3] for r in rows},
            "encode_seconds": round(t_encode, 3), "describe_seconds": round(t_describe, 3)}
    models = {"gpc_encoder": {"file": encoder.path.name, "sha256": encoder.sha256}}
    if aggregator is not None:
        models["aggregator"] = {"file": aggregator.path.name, "sha256": aggregator.sha256}
        meta["descriptors_of"] = "camera views" if views is not None else "sub-maps"
        if views is not None:
            meta["view_config"] = views.to_dict()
    report = write_map(out, [r[0] for r in rows], [r[1] for r in rows],
                       descriptors=np.stack([r[2] for r in rows]) if aggregator is not None else None,
                       map_id=map_id, models=models, meta=meta, xyz_step=xyz_step or None, point_order="sorted",
                       feature_levels=feature_levels if feature_levels > 1 else None)
    report.skipped[:0] = skipped
    return BuiltMap(report, sum(raw_points), t_encode, t_describe)


def _describe_views(rows: list, kept: Path, encoder, describe, views, on_view) -> list:
    """``rows`` with each descriptor made from the sub-map's camera view (:func:`build_map`'s second pass)."""
    from .camview import drive_neighbours, view_cloud

    centres = np.array([r[0].center for r in rows])
    around = drive_neighbours([r[0].sequence for r in rows], [r[0].frame for r in rows], centres)
    out = []
    for i, ((segment, compressed, _, n_raw), (before, after)) in enumerate(zip(rows, around)):
        near = [centres[j] if j >= 0 else None for j in (before, after)]
        cloud = view_cloud(np.load(kept / f"{i}.npy"), centres[i], *near, config=views, key=segment.id)
        if len(cloud) < 3:
            log.warning("sub-map %d (%s frame %d): no camera view (%s); described by its points", segment.id,
                        segment.sequence, segment.frame, "no neighbour on its drive" if before < 0 and after < 0
                        else f"{len(cloud)} points in view")
            descriptor = describe(compressed[:, :3], compressed[:, 3:])
        else:
            xyz, features = encoder.encode(cloud)
            descriptor = describe(xyz, features)
        out.append((segment, compressed, descriptor, n_raw))
        if on_view is not None:
            on_view(i + 1)
    return out
