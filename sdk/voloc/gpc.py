"""Geometry-Preserving Compressor (GPC): grid pyramid preprocessing and the ONNX encoder/decoder runtime.

The paper (Sec. III-C) compresses each sub-map with the grid-downsampling autoencoder of Wiesmann et al. (2021):
three KPConv blocks on grids of 0.1, 0.5 and 1.0 m; each compressed point is the barycentre of an occupied
1.0 m cell plus 3 learned features. The decoder rebuilds the points by spawning children with predicted offsets.

**Preprocessing** (:func:`build_pyramid`) is the one implementation used by training (``tools/export``) and by
the runtime alike; the ONNX graphs take its index arrays as inputs. Per level l (grid g_l):

- ``points[l]``: (n_l, 3) float32 barycentres of the input points in each occupied cell ``floor(p / g_l)``.
  The grids must nest (g_l / g_(l-1) an integer: 5 and 2 here), so the cells of a level are unions of cells of
  the level below and every barycentre is the exact (count-weighted) mean of the input points in its cell.
- ``neighbors[l]`` (levels 1, 2): (n_l, 27) int64, slot ``s = 9 (dx+1) + 3 (dy+1) + (dz+1)`` holds the point of
  the cell at offset (dx, dy, dz) in {-1, 0, 1}^3, or the shadow index n_l where that cell is empty; slot 13 is
  the point itself. These feed rigid KPConvs whose kernel points sit at the 27 offsets ("closest" aggregation).
- Cells are ordered hierarchically (by 1.0 m cell, then by 0.5 m cell inside it, then by 0.1 m cell), one sort
  for all levels. So ``points[0]`` is grouped by level-1 cell: the children of 0.5 m cell c are the contiguous rows
  ``[ends01[c - 1], ends01[c])`` (``ends01[-1] = n_0``); the first KPConv sums over them with a cumulative sum
  (exact and cheap: every 0.1 m point is used, no cap, no padding).
- ``pool12``: (n_2, 8) int64, slot ``4 dx + 2 dy + dz`` holds the 0.5 m child cell at that octant of the 1.0 m
  cell, shadow n_1 where empty.
- ``parents[l]``: (n_l,) int64, the index of the level-(l+1) cell holding point l (for upsampling); the
  encoder takes ``parents[0]``.

Neighbours come from cell adjacency rather than a k-d tree: a dense cell -> index table over the occupied
bounding box (a sorted-key search where that box is too large), which keeps a 30k-point query cloud within a few
milliseconds on one core. Shadow index n means "no point" (the graph pads its inputs with one zero row).

**Runtime**: :class:`GPCEncoder` ``encode(points) -> (xyz (Nc, 3), features (Nc, 3))`` and :class:`GPCDecoder`
``decode(xyz, features) -> points``, onnxruntime on the CPU with one intra-op thread (the client's budget).
"""

from __future__ import annotations

import hashlib
import logging
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from .errors import SettingError, require

log = logging.getLogger("voloc.gpc")

GRID_SIZES = (0.1, 0.5, 1.0)
PYRAMID_FORMAT = 1  # bump whenever build_pyramid's output changes: training caches are keyed by it
N_SLOTS = 27  # 3 x 3 x 3 cell offsets
SELF_SLOT = 13
ENCODER_INPUTS = ("points0", "points1", "points2", "parents0", "ends01", "neighbors1", "pool12", "neighbors2")
DECODER_INPUTS = ("xyz", "features", "neighbors")
_MAX_DENSE_CELLS = 1 << 22  # dense cell -> index tables up to 4 M cells (32 MB)
_SLOT_OFFSETS = np.array([(dx, dy, dz) for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1)],
                         dtype=np.int64)


@dataclass(frozen=True)
class PyramidConfig:
    """Grid sizes of the three levels (metres; each an integer multiple of the one below)."""

    grid_sizes: tuple[float, float, float] = GRID_SIZES

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class Pyramid:
    """The grid pyramid of one cloud: see the module docstring for every array."""

    points: tuple[np.ndarray, ...]
    counts: tuple[np.ndarray, ...]  # input points per cell, per level
    cells: tuple[np.ndarray, ...]  # integer cell coordinates, per level
    neighbors: dict[int, np.ndarray]
    ends01: np.ndarray
    pool12: np.ndarray
    parents: tuple[np.ndarray, np.ndarray]

    def feeds(self) -> dict[str, np.ndarray]:
        """The encoder graph's inputs by name."""
        return {"points0": self.points[0], "points1": self.points[1], "points2": self.points[2],
                "parents0": self.parents[0], "ends01": self.ends01, "neighbors1": self.neighbors[1],
                "pool12": self.pool12, "neighbors2": self.neighbors[2]}


# ------------------------------------------------------------------------------------------- preprocessing


def grid_subsample(points: np.ndarray, grid: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Barycentres of the points in each occupied cell ``floor(p / grid)``.

    Returns ``(barycentres (m, 3) float32, cells (m, 3) int64, inverse (n,))`` with cells in lexicographic
    order and ``inverse[i]`` the cell of point i.
    """
    points = _check_points(points)
    cells = np.floor(points.astype(np.float64) / grid).astype(np.int64)
    bary, cells, inverse, _, _ = _merge_cells(cells, points.astype(np.float64), np.ones(len(points)))
    return bary.astype(np.float32), cells, inverse


def build_pyramid(points: np.ndarray, config: PyramidConfig | None = None) -> Pyramid:
    """The three-level grid pyramid and its index arrays (module docstring), from (N, 3) points in metres."""
    config = config or PyramidConfig()
    points = _check_points(points)
    if len(points) == 0:
        raise ValueError("cannot build a pyramid of an empty cloud")
    g = config.grid_sizes
    ratios = [g[i + 1] / g[i] for i in range(len(g) - 1)]
    if len(g) != 3 or any(abs(r - round(r)) > 1e-6 or round(r) < 2 for r in ratios):
        raise SettingError(f"grid_sizes must be three nesting sizes (integer ratios >= 2), got {g}")

    r1, r2 = round(ratios[0]), round(ratios[1])
    sub_bits, oct_bits = int(r1 ** 3 - 1).bit_length(), int(r2 ** 3 - 1).bit_length()
    coord_bits = (63 - sub_bits - oct_bits) // 3

    # One sort does all three levels: a hierarchical key (1.0 m cell, octant of the 0.5 m cell in it, 0.1 m
    # sub-cell in that) orders the 0.1 m cells grouped by 0.5 m cell, grouped by 1.0 m cell.
    xyz = points.astype(np.float64)
    c0 = np.floor(xyz / g[0]).astype(np.int64)
    c1 = np.floor_divide(c0, r1)
    c2 = np.floor_divide(c1, r2)
    half = 1 << (coord_bits - 1)
    if c2.max() >= half or c2.min() < -half:
        raise ValueError(f"points lie more than {half * g[2]:.0f} m from the origin; recentre the cloud")
    sub = c0 - r1 * c1
    octant = c1 - r2 * c2
    k2 = c2 + half
    key = ((((k2[:, 0] << coord_bits) | k2[:, 1]) << coord_bits) | k2[:, 2]) << (oct_bits + sub_bits)
    key |= ((octant[:, 0] * r2 + octant[:, 1]) * r2 + octant[:, 2]) << sub_bits
    key |= (sub[:, 0] * r1 + sub[:, 1]) * r1 + sub[:, 2]
    order = np.argsort(key)
    key = key[order]

    starts0 = _group_starts(key)
    keys0 = key[starts0]
    sums0 = np.add.reduceat(xyz[order], starts0, axis=0)
    n0 = np.diff(np.append(starts0, len(key)))
    starts1 = _group_starts(keys0 >> sub_bits)
    keys1 = keys0[starts1]
    sums1 = np.add.reduceat(sums0, starts1, axis=0)
    n1 = np.add.reduceat(n0, starts1)
    starts2 = _group_starts(keys1 >> (sub_bits + oct_bits))
    sums2 = np.add.reduceat(sums1, starts2, axis=0)
    n2 = np.add.reduceat(n1, starts2)
    parent0 = np.cumsum(_first_flags(keys0 >> sub_bits)) - 1
    parent1 = np.cumsum(_first_flags(keys1 >> (sub_bits + oct_bits))) - 1
    ends01 = np.append(starts1[1:], len(keys0)).astype(np.int64)

    first_rows = order[starts0]
    cells0, cells1 = c0[first_rows], c1[first_rows[starts1]]
    cells2 = c2[first_rows[starts1[starts2]]]
    pool12 = np.full((len(starts2), r2 ** 3), len(starts1), dtype=np.int64)
    pool12[parent1, (keys1 >> sub_bits) & ((1 << oct_bits) - 1)] = np.arange(len(starts1))
    return Pyramid(points=tuple((s_ / n_[:, None]).astype(np.float32) for s_, n_ in
                                ((sums0, n0), (sums1, n1), (sums2, n2))),
                   counts=(n0.astype(np.int64), n1.astype(np.int64), n2.astype(np.int64)),
                   cells=(cells0, cells1, cells2),
                   neighbors={1: grid_neighbors(cells1), 2: grid_neighbors(cells2)}, ends01=ends01, pool12=pool12,
                   parents=(parent0.astype(np.int64), parent1.astype(np.int64)))


def _first_flags(sorted_keys: np.ndarray) -> np.ndarray:
    first = np.empty(len(sorted_keys), dtype=bool)
    first[:1] = True
    np.not_equal(sorted_keys[1:], sorted_keys[:-1], out=first[1:])
    return first


def _group_starts(sorted_keys: np.ndarray) -> np.ndarray:
    return np.flatnonzero(_first_flags(sorted_keys))


def grid_neighbors(cells: np.ndarray) -> np.ndarray:
    """(n, 27) int64: for each cell, the index of the cell at each of the 27 offsets, or n (shadow) if absent.

    ``cells`` are integer cell coordinates (n, 3); where two rows share a cell, lookups find one of them, and
    slot 13 (offset 0) is always the row itself.
    """
    cells = np.asarray(cells, dtype=np.int64).reshape(-1, 3)
    n = len(cells)
    if n == 0:
        return np.zeros((0, N_SLOTS), dtype=np.int64)
    lo = cells.min(axis=0) - 1
    dims = cells.max(axis=0) - lo + 2  # one empty cell of margin on each side: offsets stay inside
    lin = _linear(cells - lo, dims)
    offsets = _linear(_SLOT_OFFSETS, dims, signed=True)
    total = int(np.prod(dims))
    if total <= _MAX_DENSE_CELLS:
        table = np.full(total, n, dtype=np.int64)
        table[lin] = np.arange(n)
        out = np.take(table, lin[:, None] + offsets[None, :])
    else:  # huge sparse extent: binary search in the sorted keys
        out = np.full((n, N_SLOTS), n, dtype=np.int64)
        order = np.argsort(lin, kind="stable")
        keys = lin[order]
        for s, off in enumerate(offsets):
            want = lin + off
            j = np.minimum(np.searchsorted(keys, want), n - 1)
            out[:, s] = np.where(keys[j] == want, order[j], n)
    out[:, SELF_SLOT] = np.arange(n)
    return out


def _linear(cells: np.ndarray, dims: np.ndarray, signed: bool = False) -> np.ndarray:
    if not signed and np.prod(dims.astype(np.float64)) > 2**62:
        raise ValueError(f"cloud extent of {dims.tolist()} cells is too large")
    return (cells[..., 0] * dims[1] + cells[..., 1]) * dims[2] + cells[..., 2]


_PACK_BITS = 21
_PACK_OFFSET = 1 << (_PACK_BITS - 1)  # cell coordinates within +-2^20 (+-104 km at 0.1 m)


def _merge_cells(cells: np.ndarray, sums: np.ndarray, counts: np.ndarray):
    """Group rows by cell: (barycentres, unique cells in lexicographic order, inverse, summed coordinates,
    summed counts). One sort of packed 63-bit keys and one ``reduceat``."""
    if len(cells) and (cells.max() >= _PACK_OFFSET or cells.min() < -_PACK_OFFSET):
        raise ValueError(f"points span more than +-{_PACK_OFFSET} cells; recentre the cloud")
    c = cells + _PACK_OFFSET
    keys = (c[:, 0] << (2 * _PACK_BITS)) | (c[:, 1] << _PACK_BITS) | c[:, 2]
    order = np.argsort(keys)
    first = _first_flags(keys[order])
    starts = np.flatnonzero(first)
    inverse = np.empty(len(keys), dtype=np.int64)
    inverse[order] = np.cumsum(first) - 1
    merged_sums = np.add.reduceat(sums[order], starts, axis=0)
    merged_counts = np.add.reduceat(counts[order], starts)
    ucells = cells[order[starts]]
    return merged_sums / merged_counts[:, None], ucells, inverse, merged_sums, merged_counts


def _check_points(points: np.ndarray) -> np.ndarray:
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] < 3:
        raise ValueError(f"points must be (N, 3), got shape {points.shape}")
    points = points[:, :3]
    if not np.all(np.isfinite(points)):
        raise ValueError("points contain NaN or inf")
    return points


def decoder_neighbors(xyz: np.ndarray, grid: float = GRID_SIZES[-1]) -> np.ndarray:
    """The decoder's (Nc, 27) neighbour table: cell adjacency of the compressed points on the coarsest grid."""
    xyz = _check_points(xyz)
    return grid_neighbors(np.floor(xyz.astype(np.float64) / grid).astype(np.int64))


# ---------------------------------------------------------------------------------------------------- metric


def chamfer_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Symmetric chamfer distance in metres (not squared): mean over both directions of the nearest distance,
    ``(mean_a min_b |a - b| + mean_b min_a |a - b|) / 2``."""
    cKDTree = require("scipy.spatial", "bench", "scipy").cKDTree
    a = _check_points(a).astype(np.float64)
    b = _check_points(b).astype(np.float64)
    if len(a) == 0 or len(b) == 0:
        raise ValueError("chamfer distance of an empty cloud")
    d_ab, _ = cKDTree(b).query(a, k=1, workers=1)
    d_ba, _ = cKDTree(a).query(b, k=1, workers=1)
    return float((d_ab.mean() + d_ba.mean()) / 2)


# ---------------------------------------------------------------------------------------------------- runtime


def file_sha256(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _session(model_path: str | os.PathLike, threads: int):
    import onnxruntime as ort

    path = Path(model_path)
    if not path.is_file():
        from .errors import ModelError

        raise ModelError(f"model file not found: {path}")
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    try:
        return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own untyped errors for bad files
        from .errors import ModelError

        raise ModelError(f"cannot load ONNX model {path}: {exc}") from None


def _check_io(session, path, expected: tuple[str, ...]) -> None:
    names = tuple(i.name for i in session.get_inputs())
    if set(names) != set(expected):
        from .errors import ModelError

        raise ModelError(f"{path}: inputs {list(names)}, expected {list(expected)}")


class GPCEncoder:
    """The GPC encoder: a cloud (N, 3) in metres (a sub-map or a query cloud, relative to its box centre)
    -> compressed points: ``xyz`` (Nc, 3) float32, the 1.0 m-cell barycentres, and ``features`` (Nc, 3)."""

    def __init__(self, model_path: str | os.PathLike, threads: int = 1, config: PyramidConfig | None = None):
        self.path = Path(model_path)
        self.config = config or PyramidConfig()
        self._session = _session(self.path, threads)
        _check_io(self._session, self.path, ENCODER_INPUTS)
        self.sha256 = file_sha256(self.path)

    def encode_pyramid(self, pyramid: Pyramid) -> tuple[np.ndarray, np.ndarray]:
        (features,) = self._session.run(["features"], pyramid.feeds())
        return pyramid.points[2], np.asarray(features, dtype=np.float32)

    def encode(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.encode_pyramid(build_pyramid(points, self.config))


class GPCDecoder:
    """The GPC decoder: compressed points (xyz (Nc, 3), features (Nc, 3)) -> rebuilt points (Nc * U, 3)."""

    def __init__(self, model_path: str | os.PathLike, threads: int = 1):
        self.path = Path(model_path)
        self._session = _session(self.path, threads)
        _check_io(self._session, self.path, DECODER_INPUTS)
        self.sha256 = file_sha256(self.path)

    def decode(self, xyz: np.ndarray, features: np.ndarray) -> np.ndarray:
        xyz = np.ascontiguousarray(_check_points(xyz), dtype=np.float32)
        features = np.ascontiguousarray(features, dtype=np.float32)
        if features.ndim != 2 or len(features) != len(xyz):
            raise ValueError(f"features must be ({len(xyz)}, F), got shape {features.shape}")
        width = {i.name: i.shape for i in self._session.get_inputs()}["features"][-1]
        if isinstance(width, int) and features.shape[1] != width:
            raise ValueError(f"{self.path.name} takes {width} features per point, got {features.shape[1]}")
        if len(xyz) == 0:
            return np.zeros((0, 3), dtype=np.float32)
        feeds = {"xyz": xyz, "features": features, "neighbors": decoder_neighbors(xyz)}
        (points,) = self._session.run(["points"], feeds)
        return np.asarray(points, dtype=np.float32)
