"""Exact top-k place search: a query descriptor against a map's (S, D) segment descriptors.

The aggregator's descriptors are L2-normalised, so the nearest neighbours in L2 distance are the largest cosine
similarities (``|a - b|^2 = 2 - 2 a.b`` for unit vectors) and one matrix-vector product ranks the whole map:
10,000 segments x 256 dimensions is 2.6 M multiply-adds, well under a millisecond in numpy. The score returned
is that cosine similarity in [-1, 1] (1 = identical). The query is normalised here, so a dequantised int8
descriptor (not exactly unit length) ranks the same as its float32 original up to quantization noise; map rows
are normalised when the index is built (an all-zero row never matches: score 0).

A position prior (centre in the map frame + radius in metres) keeps only the segments whose box centre lies
within the radius (3-D Euclidean distance); with none inside, the result is empty, not an error.

The shortlist found with float32 products is re-ranked with scores recomputed in float64, ties broken by the
segment's row in the map, so the server (which batches concurrent queries into one matrix product) and an
offline client (one query at a time) return the same list, in the same order, with the same scores.

For very large maps ``backend="faiss"`` (or "auto", which picks faiss from ``FAISS_MIN_SEGMENTS`` segments up
when it is importable) shortlists with an exact inner-product faiss index (same re-ranking; among more exact
ties than the shortlist holds, faiss may pick other rows); queries with a prior always run in numpy on the rows
inside the radius.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from .errors import SettingError

log = logging.getLogger("voloc.index")

FAISS_MIN_SEGMENTS = 200_000
RESCORE_MARGIN = 8  # candidates beyond top_k re-ranked exactly (see DescriptorIndex._finish)
BACKENDS = ("auto", "numpy", "faiss")


@dataclass(frozen=True)
class Candidate:
    """One search hit: the segment id, its row in the map, its box centre (map frame) and the cosine score."""

    segment_id: int
    row: int
    position: tuple[float, float, float]
    score: float

    def to_dict(self) -> dict:
        return {"segment_id": self.segment_id, "position": list(self.position), "score": self.score}


class DescriptorIndex:
    """Exact cosine top-k over the segment descriptors of one map.

    ``descriptors`` (S, D) float, ``centers`` (S, 3) box centres in the map frame, ``segment_ids`` (S,) ints.
    Immutable after construction and safe to share between threads.
    """

    def __init__(self, descriptors, centers, segment_ids, *, backend: str = "auto"):
        d = np.asarray(descriptors, dtype=np.float32)
        c = np.asarray(centers, dtype=np.float64)
        ids = np.asarray(segment_ids, dtype=np.int64)
        if d.ndim != 2:
            raise ValueError(f"descriptors must be (S, D), got shape {d.shape}")
        if c.shape != (len(d), 3) or ids.shape != (len(d),):
            raise ValueError(f"{len(d)} descriptors need centers ({len(d)}, 3) and segment_ids ({len(d)},), got "
                             f"{c.shape} and {ids.shape}")
        if not np.all(np.isfinite(d)):
            raise ValueError("descriptors contain NaN or inf")
        if backend not in BACKENDS:
            raise SettingError(f"backend must be one of {BACKENDS}, got {backend!r}")
        norms = np.linalg.norm(d, axis=1, keepdims=True)
        self._matrix = np.ascontiguousarray(d / np.where(norms > 0, norms, 1), dtype=np.float32)
        self._matrix.setflags(write=False)
        self._centers = c
        self._ids = ids
        self._faiss = None
        if backend == "faiss" or (backend == "auto" and len(d) >= FAISS_MIN_SEGMENTS):
            self._faiss = _faiss_index(self._matrix, required=backend == "faiss")
        self.backend = "faiss" if self._faiss is not None else "numpy"

    @classmethod
    def from_map(cls, mapfile, *, backend: str = "auto") -> "DescriptorIndex":
        """The index of an open ``voloc.mapfile.MapFile`` (its descriptors, centres and segment ids)."""
        return cls(mapfile.descriptors, mapfile.centers, [s.id for s in mapfile.segments], backend=backend)

    def __len__(self) -> int:
        return len(self._ids)

    @property
    def dim(self) -> int:
        return self._matrix.shape[1]

    def search(self, query, top_k: int = 5, *, prior=None) -> list[Candidate]:
        """The ``top_k`` best segments for ``query`` (D,), best first; ``prior`` is ``(center, radius)`` or
        ``voloc.wire.Prior`` (or None). ValueError when the query has the wrong length, is not finite or is zero."""
        q = self._check_query(query)
        top_k = _check_k(top_k)
        if prior is not None:
            rows = self.rows_within(prior)
            return self._finish(q, rows, self._matrix[rows] @ q, top_k)
        if self._faiss is not None:
            k = min(top_k + RESCORE_MARGIN, len(self._ids))
            sims, found = self._faiss.search(q[None, :], k)
            return self._finish(q, found[0].astype(np.int64), sims[0], top_k)
        return self._finish(q, None, self._matrix @ q, top_k)

    def search_many(self, queries, top_k) -> list[list[Candidate]]:
        """``search`` for a batch of queries (B, D) without priors, with one matrix product for all of them:
        the map's matrix is read once per batch instead of once per query (the search is bound by memory
        bandwidth once the matrix outgrows the cache). ``top_k`` is an int or one per query. Each result is
        identical to ``search`` of that query alone."""
        qs = np.asarray(queries, dtype=np.float32)
        if qs.ndim != 2:
            raise ValueError(f"queries must be (B, D), got shape {qs.shape}")
        if isinstance(top_k, (int, np.integer)):
            ks = [top_k] * len(qs)
        elif isinstance(top_k, (list, tuple, np.ndarray)):
            ks = list(top_k)
        else:
            raise SettingError(f"top_k must be a positive integer or one per query, got {top_k!r}")
        if len(ks) != len(qs):
            raise SettingError(f"{len(qs)} queries but {len(ks)} top_k values")
        if not len(qs):
            return []
        qs = np.stack([self._check_query(q) for q in qs])
        ks = [_check_k(k) for k in ks]
        out: list = [None] * len(qs)
        for k in sorted(set(ks)):   # each query shortlisted as deep as ``search`` would (top_k + the margin)
            js = [j for j, kj in enumerate(ks) if kj == k]
            for j, result in zip(js, self._search_batch(qs[js], k)):
                out[j] = result
        return out

    def _search_batch(self, qs: np.ndarray, k: int) -> list[list[Candidate]]:
        n = len(self._ids)
        kk = min(k + RESCORE_MARGIN, n)
        if self._faiss is not None:
            sims, found = self._faiss.search(qs, kk)
            return [self._finish(q, f.astype(np.int64), s, k) for q, f, s in zip(qs, found, sims)]
        scores = qs @ self._matrix.T  # (B, S): one row of scores per query
        if kk == n:
            return [self._finish(q, None, scores[j], k) for j, q in enumerate(qs)]
        # Shortlists of all queries in one partition; a query whose k-th score is tied with rows outside its
        # shortlist takes the careful path (ties by row), so the result stays that of ``search``.
        short = np.argpartition(scores, n - kk, axis=1)[:, n - kk:]  # (B, kk)
        out = []
        for j, q in enumerate(qs):
            row = scores[j]
            picked = row[short[j]]
            edge = picked.min()
            if np.count_nonzero(row == edge) != np.count_nonzero(picked == edge):
                out.append(self._finish(q, None, row, k))
            else:
                out.append(self._rank(q, short[j], k))
        return out

    def rows_within(self, prior) -> np.ndarray:
        """Rows (sorted) of the segments whose box centre lies within the prior's radius of its centre."""
        from .wire import make_prior

        center, radius = make_prior(prior)
        d2 = np.sum((self._centers - np.asarray(center)) ** 2, axis=1)
        return np.flatnonzero(d2 <= radius * radius)

    def _finish(self, q: np.ndarray, rows: np.ndarray | None, scores: np.ndarray, top_k: int) -> list[Candidate]:
        """Shortlist by the fast float32 scores, then rank the shortlist by scores recomputed in float64 row by
        row (ties by row). The fast scores differ in their last bits between a matrix-vector and a matrix-matrix
        product, or between machines; the recomputed ones do not depend on how the shortlist was found, so the
        server (batched) and an offline client (one query) return the same list with the same scores."""
        keys = np.arange(len(scores)) if rows is None else rows
        return self._rank(q, keys[_top_k_order(scores, keys, top_k + RESCORE_MARGIN)], top_k)

    def _rank(self, q: np.ndarray, short: np.ndarray, top_k: int) -> list[Candidate]:
        """The shortlisted rows ranked by float64 scores, ties by row, the best ``top_k``."""
        # Row by row (elementwise product, then numpy's pairwise sum along each row): unlike a BLAS product,
        # whose rounding depends on how many rows it is given and where each sits, this gives every row the same
        # score in any shortlist.
        exact = (self._matrix[short].astype(np.float64) * q.astype(np.float64)).sum(axis=1)
        order = np.lexsort((short, -exact))[:top_k]
        rows = short[order]
        return [Candidate(int(i), int(r), tuple(c), float(e)) for i, r, c, e in
                zip(self._ids[rows].tolist(), rows.tolist(), self._centers[rows].tolist(), exact[order].tolist())]

    def check_query(self, query) -> np.ndarray:
        """The query as a unit float32 vector; ValueError when it has the wrong length, is not finite or is 0."""
        return self._check_query(query)

    def _check_query(self, query) -> np.ndarray:
        # normalised in float64: a float32 norm overflows for values near 1e19 (the query became zeros and
        # matched rows 0, 1, 2) and underflows for tiny ones (cosines of 3)
        with np.errstate(over="ignore"):   # refused just below, by name
            q = np.asarray(query, dtype=np.float32)   # as it travels; beyond float32's range it is inf
        if q.ndim != 1 or q.shape[0] != self.dim:
            raise ValueError(f"descriptor has {q.size} values, this map's descriptors have {self.dim}")
        if not np.all(np.isfinite(q)):
            raise ValueError("descriptor contains NaN or inf (or values beyond float32's range)")
        q = q.astype(np.float64)
        scale = np.abs(q).max()
        if scale == 0:
            raise ValueError("descriptor is all zeros")
        q = q / scale   # then the norm cannot overflow or underflow
        return (q / np.linalg.norm(q)).astype(np.float32)


def _check_k(top_k) -> int:
    if isinstance(top_k, bool) or not isinstance(top_k, (int, np.integer)) or top_k < 1:
        raise SettingError(f"top_k must be a positive integer, got {top_k!r}")
    return int(top_k)


def _top_k_order(scores: np.ndarray, keys: np.ndarray, k: int) -> np.ndarray:
    """Positions in ``scores`` of the k largest, best first, ties by key (the row in the map)."""
    n = len(scores)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    k = min(k, n)
    if k < n:
        # Everything strictly above the k-th largest score, plus enough of the ties at it (lowest rows first).
        kth = np.partition(scores, n - k)[n - k]
        above = np.flatnonzero(scores > kth)
        tied = np.flatnonzero(scores == kth)
        tied = tied[np.argsort(keys[tied], kind="stable")][: k - len(above)]
        cand = np.concatenate([above, tied])
    else:
        cand = np.arange(n)
    return cand[np.lexsort((keys[cand], -scores[cand]))]


def _faiss_index(matrix: np.ndarray, required: bool):
    try:
        import faiss
    except ImportError:
        if required:
            from .errors import MissingDependencyError

            raise MissingDependencyError("faiss is needed for backend='faiss': pip install faiss-cpu") from None
        log.info("faiss not importable; exact search in numpy over %d segments", len(matrix))
        return None
    index = faiss.IndexFlatIP(matrix.shape[1])
    index.add(np.ascontiguousarray(matrix))
    return index
