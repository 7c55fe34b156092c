"""Scan Context (Kim and Kim, IROS 2018): a handcrafted LiDAR place descriptor, the benchmark's
LiDAR-to-LiDAR reference on uncompressed sub-maps.

A cloud around its box centre is binned in polar coordinates (``rings`` x ``sectors`` bins out to
``max_radius_m``); each bin keeps the height of its highest point above the box floor (0 where empty). Two
contexts are compared at every sector shift (the unknown yaw); the distance is the mean over the columns that
are non-empty in both of 1 - cosine similarity, minimised over the shifts. With a database of a few hundred
sub-maps the search is exhaustive, so the original's ring-key pre-selection is not needed.
"""

from __future__ import annotations

import numpy as np

RINGS, SECTORS, MAX_RADIUS_M = 20, 60, 20.0


def scan_context(points: np.ndarray, floor_z: float = -7.5, rings: int = RINGS, sectors: int = SECTORS,
                 max_radius_m: float = MAX_RADIUS_M) -> np.ndarray:
    """(rings, sectors) float32: the max height above ``floor_z`` per polar bin."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    r = np.hypot(p[:, 0], p[:, 1])
    keep = r < max_radius_m
    p, r = p[keep], r[keep]
    ring = np.minimum((r / max_radius_m * rings).astype(np.int64), rings - 1)
    theta = np.arctan2(p[:, 1], p[:, 0]) + np.pi
    sector = np.minimum((theta / (2 * np.pi) * sectors).astype(np.int64), sectors - 1)
    sc = np.zeros(rings * sectors)
    np.maximum.at(sc, ring * sectors + sector, np.maximum(p[:, 2] - floor_z, 0.0))
    return sc.reshape(rings, sectors).astype(np.float32)


def _unit_columns(sc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    norm = np.linalg.norm(sc, axis=-2, keepdims=True)
    return sc / np.maximum(norm, 1e-9), norm[..., 0, :] > 0


def distances(query: np.ndarray, database: np.ndarray) -> np.ndarray:
    """(S,) Scan Context distance of one (R, C) context to each of (S, R, C), minimised over column shifts;
    inf where no shift has a column non-empty in both (nothing to compare: an empty cloud matches nothing)."""
    q, q_ok = _unit_columns(np.asarray(query, np.float64))
    db, db_ok = _unit_columns(np.asarray(database, np.float64))
    best = np.full(len(db), np.inf)
    for shift in range(q.shape[1]):
        qs, qs_ok = np.roll(q, shift, axis=1), np.roll(q_ok, shift)
        both = db_ok & qs_ok[None, :]
        sim = np.einsum("rc,src->sc", qs, db)
        n = both.sum(axis=1)
        d = np.where(n > 0, ((1.0 - sim) * both).sum(axis=1) / np.maximum(n, 1), np.inf)
        best = np.minimum(best, d)
    return best


def rank(queries: list[np.ndarray], database: list[np.ndarray], k: int) -> np.ndarray:
    """(Q, k) database indices nearest first, for lists of clouds (each around its box centre); -1 after the
    entries a query can be compared with (all of an empty query's row: it is ranked nowhere, not in database
    order). ``ValueError`` for an empty database."""
    if len(database) == 0:
        raise ValueError("Scan Context needs a database of at least one cloud")
    db = np.stack([scan_context(c) for c in database])
    k = min(k, len(db))
    out = np.full((len(queries), k), -1, np.intp)
    for i, c in enumerate(queries):
        d = distances(scan_context(c), db)
        order = np.argsort(d, kind="stable")[:k]
        order = order[np.isfinite(d[order])]
        out[i, :len(order)] = order
    return out
