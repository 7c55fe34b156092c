"""Place-recognition metrics: Recall@K of queries against a database of sub-maps, by position ground truth.

A query is a hit at K when one of its K nearest database descriptors (Euclidean distance) belongs to a sub-map
whose centre lies within ``radius_m`` (25 m) of the query's true position. Queries without any database entry
within the radius cannot be answered: they are skipped and counted. Recall@1% uses K = max(round(N / 100), 1)
for a database of N entries. Recalls are in percent.

Small benchmarks are noisy (the twins of KITTI 07 and 10 have 33 and 45 queries: one query is 3.0 and 2.2
points), so each result also carries the Wilson 95% interval of Recall@1 and its chance level, the Recall@1 a
random ranking would reach in expectation.
"""

from __future__ import annotations

import numpy as np

TRUE_POSITIVE_RADIUS_M = 25.0


def nearest(db_descriptors: np.ndarray, query_descriptors: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """(Q, k) indices and distances of the k nearest database rows to each query row, nearest first (ties by
    row, whatever k)."""
    db = np.asarray(db_descriptors, np.float32)
    q = np.asarray(query_descriptors, np.float32)
    k = min(k, len(db))
    d2 = (q * q).sum(1)[:, None] + (db * db).sum(1)[None, :] - 2.0 * q @ db.T
    if k < len(db):   # the rows up to the k-th smallest distance, ties included, in (distance, row) order
        kth = np.partition(d2, k - 1, axis=1)[:, k - 1]
        idx = np.array([_nearest_first(d, np.flatnonzero(d <= t))[:k] for d, t in zip(d2, kth)], np.intp)
    else:
        idx = np.argsort(d2, axis=1, kind="stable")
    idx = idx.reshape(len(q), k)
    return idx, np.sqrt(np.maximum(np.take_along_axis(d2, idx, axis=1), 0.0))


def _nearest_first(d: np.ndarray, rows: np.ndarray) -> np.ndarray:
    return rows[np.argsort(d[rows], kind="stable")]


def wilson_interval(hits: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """The Wilson score interval (percent) of a proportion of ``hits`` in ``n`` trials (95% for z = 1.96)."""
    if n <= 0:
        return 0.0, 100.0
    p = hits / n
    scale = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / scale
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / scale
    return 100.0 * max(float(centre - half), 0.0), 100.0 * min(float(centre + half), 1.0)


def recall_at_k(db_positions, db_descriptors, query_positions, query_descriptors, max_k: int = 25,
                radius_m: float = TRUE_POSITIVE_RADIUS_M, ranking: np.ndarray | None = None) -> dict:
    """Recall@1..max_k (percent), Recall@1%, the counts, per-query hits at 1, the Wilson 95% interval of
    Recall@1 and its chance level (the mean share of true entries in the database over the answered queries).
    ``first_true_rank`` gives each query's 1-based rank of its first true entry, None where the top k has none
    (``answerable`` says whether the database has one at all).

    ``ranking`` (Q, W) database indices per query replaces the descriptor search (for baselines with their
    own distance, such as Scan Context; -1 for no entry, after the ranked ones); a Recall@K with K > W that the
    database could answer (K <= N) is unknown and reported as None (the curve stops at W). ``ValueError`` naming the argument for descriptors or a
    ranking that do not fit the positions, non-finite descriptors or positions, and when no query has a database
    entry within the radius (query positions and database in different frames: no recall to report)."""
    db_pos = _positions(db_positions, "db_positions")
    q_pos = _positions(query_positions, "query_positions")
    n_db = len(db_pos)
    if n_db == 0 or len(q_pos) == 0:
        raise ValueError(f"need a database and queries, got {n_db} database entries and {len(q_pos)} queries")
    one_pct = max(int(round(n_db / 100.0)), 1)
    k_max = min(max(max_k, one_pct), n_db)
    if ranking is None:
        ranking, _ = nearest(*_descriptors(db_descriptors, query_descriptors, n_db, len(q_pos)), k_max)
    ranking = _ranking(ranking, len(q_pos), n_db)[:, :k_max]
    k_max = ranking.shape[1]
    dist = np.linalg.norm(q_pos[:, None, :] - db_pos[None, :, :], axis=2)
    answerable = (dist <= radius_m).any(axis=1)
    n = int(answerable.sum())
    if n == 0:
        raise ValueError(f"none of the {len(q_pos)} queries has a database entry within {radius_m:g} m (nearest "
                         f"{dist.min():.0f} m): are the query positions and the database in the same frame?")
    true_at = (dist[np.arange(len(q_pos))[:, None], ranking] <= radius_m) & (ranking >= 0)      # (Q, k_max)
    ranks = np.where(true_at.any(axis=1), true_at.argmax(axis=1) + 1, k_max + 1)
    first_hit = ranks[answerable]
    curve = [100.0 * float(np.mean(first_hit <= k)) for k in range(1, k_max + 1)]

    def at(k):   # Recall@k; K beyond the database is the whole database, beyond a narrow ranking unknown
        k = min(k, n_db)
        return curve[k - 1] if k <= k_max else None

    positives = (dist[answerable] <= radius_m).sum(axis=1)
    return {"n_database": n_db, "n_queries": n, "n_skipped": int(len(q_pos) - n),
            "recall_at_1": curve[0], "recall_at_5": at(5),
            "recall_at_1_ci95": list(wilson_interval(int(np.sum(first_hit <= 1)), n)),
            "chance_recall_at_1": 100.0 * float(np.mean(positives / n_db)),
            "recall_at_1pct": at(one_pct), "one_percent_k": one_pct,
            "curve": curve[:max_k], "hit_at_1": (true_at[:, 0] & answerable).tolist(),
            "answerable": answerable.tolist(),
            "first_true_rank": [int(r) if r <= k_max else None for r in ranks]}


def _positions(values, name: str) -> np.ndarray:
    pos = np.asarray(values, np.float64)
    if pos.ndim != 2 or pos.shape[1] != 3:
        raise ValueError(f"{name} must be (N, 3), got shape {pos.shape}")
    if not np.isfinite(pos).all():
        raise ValueError(f"{name} holds NaN or inf (row {int(np.flatnonzero(~np.isfinite(pos).all(1))[0])})")
    return pos


def _descriptors(db, query, n_db: int, n_q: int) -> tuple[np.ndarray, np.ndarray]:
    db, query = np.asarray(db, np.float32), np.asarray(query, np.float32)
    for name, d, rows in (("db_descriptors", db, n_db), ("query_descriptors", query, n_q)):
        if d.ndim != 2 or len(d) != rows:
            raise ValueError(f"{name} must have one row per position ({rows}), got shape {d.shape}")
        if not np.isfinite(d).all():
            raise ValueError(f"{name} holds NaN or inf (row {int(np.flatnonzero(~np.isfinite(d).all(1))[0])})")
    if db.shape[1] != query.shape[1]:
        raise ValueError(f"db_descriptors are {db.shape[1]}-d, query_descriptors {query.shape[1]}-d")
    return db, query


def _ranking(ranking, n_q: int, n_db: int) -> np.ndarray:
    r = np.asarray(ranking)
    if r.ndim != 2 or len(r) != n_q or r.shape[1] == 0 or not np.issubdtype(r.dtype, np.integer):
        raise ValueError(f"ranking must be (queries = {n_q}, >= 1) database indices, got {r.dtype} {r.shape}")
    if r.min() < -1 or r.max() >= n_db:
        raise ValueError(f"ranking holds indices outside the database's {n_db} rows ({r.min()}..{r.max()}; "
                         "-1 is no entry)")
    return r


def plot_recall_curves(curves: dict[str, list[float]], path, title: str = "Recall@K") -> None:
    """One line per method: Recall@K (percent) for K = 1..len(curve)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4.2), dpi=120)
    for name, curve in curves.items():
        ax.plot(range(1, len(curve) + 1), curve, marker="o", ms=3, label=f"{name} (@1 {curve[0]:.1f})")
    ax.set_xlabel("K (top candidates)")
    ax.set_ylabel("Recall@K (%)")
    ax.set_ylim(0, 101)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
