"""The place descriptor: compressed points -> a 256-d, L2-normalised vector (the paper's aggregation module).

One contract, shared by training (``tools/export/train_aggregator.py`` imports :func:`aggregator_input`) and the
device: the GPC's compressed points of a sub-map or a query cloud, xyz in metres relative to the box centre,
are divided by the box half-size (20, 20, 7.5 m) and joined with their 3 GPC features into (N, 6) float32.
Nothing is padded; the ONNX graph takes (1, N, 6) with any N >= 1.

    agg = Aggregator()                                  # models/aggregator.int8.onnx
    d = agg.describe(xyz, features)                     # (256,) float32, unit norm
    enc = PlaceEncoder()                                # GPC encoder + aggregator
    compressed, d = enc.encode(points)                  # a raw cloud (N, 3) around its box centre

The map side stores its sub-maps' compressed points quantised (xyz on a 1/32 m grid, features on 16 levels);
:meth:`PlaceEncoder.encode` applies the same snapping to a query so both sides see the same kind of input.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .errors import ModelError
from .modelpaths import models_dir  # noqa: F401  (re-exported: where the models are looked for first)

BOX_HALF_M = np.array([20.0, 20.0, 7.5], dtype=np.float32)
DESCRIPTOR_DIM = 256
AGGREGATOR_FILE = "aggregator.int8.onnx"
AGGREGATOR_FP32_FILE = "aggregator.onnx"


def default_aggregator_path(int8: bool = True) -> Path:
    """The shipped aggregator (int8 or fp32), found by :func:`voloc.modelpaths.model_path` ($VOLOC_MODELS first)."""
    from .modelpaths import model_path

    return model_path(AGGREGATOR_FILE if int8 else AGGREGATOR_FP32_FILE)


def aggregator_input(xyz: np.ndarray, features: np.ndarray) -> np.ndarray:
    """(N, 3 + F) float32: xyz / box half-size, then the features. The one normalisation of the aggregator.
    ``ValueError`` unless xyz is (N, 3) and features (N, F): a (350, 6) array for 700 points was reshaped into
    (700, 3) and paired with the wrong points."""
    xyz = np.asarray(xyz, dtype=np.float32)
    features = np.asarray(features, dtype=np.float32)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ValueError(f"xyz must be (N, 3), got shape {xyz.shape}")
    if features.ndim != 2 or len(features) != len(xyz):
        raise ValueError(f"features must be ({len(xyz)}, F) for {len(xyz)} points, got shape {features.shape}")
    return np.concatenate([xyz / BOX_HALF_M, features], axis=1)


def snap_to_map_grid(xyz: np.ndarray, features: np.ndarray, xyz_step=1 / 32, feature_levels: int = 16,
                     origin=-BOX_HALF_M) -> tuple[np.ndarray, np.ndarray]:
    """What a map file keeps of compressed points: xyz on the grid of ``xyz_step`` m (a scalar or per axis) from
    the box's corner ``origin`` (as ``voloc.mapfile`` codes them), features on ``feature_levels`` values in
    [-1, 1] (the defaults of ``voloc build-map``; with 1/32 m the grid from the corner is the one from 0)."""
    o, step = np.asarray(origin, np.float64), np.asarray(xyz_step, np.float64)
    xyz = (o + np.round((np.asarray(xyz, np.float64) - o) / step) * step).astype(np.float32)
    step = 2.0 / (feature_levels - 1)
    f = np.round((np.clip(features, -1.0, 1.0) + 1.0) / step) * step - 1.0
    return xyz, f.astype(np.float32)


def map_grid(header: dict) -> dict:
    """``snap_to_map_grid``'s keywords for a map file's header: its xyz step and origin, and the feature levels
    it was built with (8-bit coding only: 256), so a query is snapped as the map's sub-maps were described."""
    xyz = header["quantization"]["xyz"]
    levels = (header.get("meta") or {}).get("feature_levels")
    return {"xyz_step": tuple(xyz["step"]), "origin": tuple(xyz["origin"]),
            "feature_levels": int(levels) if levels and int(levels) > 1 else 256}


def reference_cloud(n: int = 700, seed: int = 1234) -> tuple[np.ndarray, np.ndarray]:
    """A fixed street-like compressed cloud (ground, two facades; features in (-1, 1)): the input on which the
    shipped models' golden descriptors are pinned (``models/aggregator_golden.json``)."""
    rng = np.random.default_rng(seed)
    n_ground, n_facade = n // 2, n // 4
    n_back = n - n_ground - n_facade
    ground = np.c_[rng.uniform(-20, 20, (n_ground, 2)), np.full(n_ground, -5.6)]
    facade = np.c_[rng.uniform(-20, 20, n_facade), np.full(n_facade, 9.0), rng.uniform(-5.6, 6, n_facade)]
    back = np.c_[np.full(n_back, -12.0), rng.uniform(-20, 20, n_back), rng.uniform(-5.6, 2, n_back)]
    xyz = np.concatenate([ground, facade, back]).astype(np.float32)
    return xyz, np.tanh(rng.normal(0, 0.6, (len(xyz), 3))).astype(np.float32)


class Aggregator:
    """The ONNX aggregator on onnxruntime's CPU provider (``threads`` intra-op threads)."""

    def __init__(self, model_path: str | os.PathLike | None = None, threads: int = 1):
        from .gpc import _session, file_sha256

        self.path = Path(model_path) if model_path is not None else default_aggregator_path()
        if not self.path.is_file():
            raise ModelError(f"aggregator model not found at {self.path}; pass a path or set VOLOC_MODELS "
                             "(tools/export/export_aggregator.py writes one)")
        self._session = _session(self.path, threads)
        names = [i.name for i in self._session.get_inputs()]
        if names != ["points"]:
            raise ModelError(f"{self.path}: inputs {names}, expected ['points']")
        width = self._session.get_inputs()[0].shape[-1]
        self.n_features = width - 3 if isinstance(width, int) else None   # per point, after xyz
        self.sha256 = file_sha256(self.path)

    def describe(self, xyz: np.ndarray, features: np.ndarray) -> np.ndarray:
        """(256,) float32 unit descriptor of one cloud of compressed points (at least one point)."""
        if len(xyz) == 0:
            raise ValueError("cannot describe an empty cloud (no compressed points)")
        x = aggregator_input(xyz, features)
        if self.n_features is not None and x.shape[1] != 3 + self.n_features:
            raise ValueError(f"{self.path.name} takes {self.n_features} features per point, got {x.shape[1] - 3}")
        if not np.isfinite(x).all():
            raise ValueError("compressed points contain NaN or inf")
        (d,) = self._session.run(["descriptor"], {"points": x[None]})
        return np.asarray(d[0], dtype=np.float32)

    def describe_many(self, clouds) -> np.ndarray:
        """(S, 256) for an iterable of (M, 3 + F) compressed-point arrays (as ``MapFile.segment_points``)."""
        rows = [self.describe(c[:, :3], c[:, 3:]) for c in clouds]
        return np.stack(rows) if rows else np.zeros((0, DESCRIPTOR_DIM), np.float32)


class PlaceEncoder:
    """A cloud around its box centre -> (compressed points (M, 6), descriptor (256,)): GPC encoder, the map's
    quantisation, aggregator. The same object serves the map builder and the device."""

    def __init__(self, encoder_path=None, aggregator_path=None, threads: int = 1, grid: dict | None = None):
        from .gpc import GPCEncoder
        from .gpccli import default_encoder_path

        self.gpc = GPCEncoder(encoder_path or default_encoder_path(), threads=threads)
        self.aggregator = Aggregator(aggregator_path, threads=threads)
        self.grid = grid or {}   # snap_to_map_grid's keywords: a map's own quantization (map_grid), or the defaults

    def compress(self, points: np.ndarray) -> np.ndarray:
        xyz, features = self.gpc.encode(points)
        xyz, features = snap_to_map_grid(xyz, features, **self.grid)
        return np.concatenate([xyz, features], axis=1)

    def encode(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        compressed = self.compress(points)
        return compressed, self.aggregator.describe(compressed[:, :3], compressed[:, 3:])
