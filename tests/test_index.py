"""Exact top-k search: ranking, ties, the position prior, batches equal to single queries, faiss parity."""

from __future__ import annotations

import numpy as np
import pytest

from voloc.index import DescriptorIndex


@pytest.fixture()
def index_data():
    rng = np.random.default_rng(0)
    desc = rng.normal(size=(500, 256))
    desc[200:210] = desc[3]  # ten exact duplicates of row 3
    centers = np.cumsum(rng.normal(0, 20, (500, 3)), axis=0)
    ids = np.arange(500) * 7 + 1000
    return desc, centers, ids


def test_ranks_by_cosine_with_ties_by_row(index_data):
    desc, centers, ids = index_data
    index = DescriptorIndex(desc, centers, ids)
    rng = np.random.default_rng(1)
    query = desc[42] + rng.normal(0, 0.3, 256)
    hits = index.search(query, top_k=5)
    assert hits[0].segment_id == ids[42] and hits[0].row == 42
    unit = desc / np.linalg.norm(desc, axis=1, keepdims=True)
    want = np.argsort(-(unit @ (query / np.linalg.norm(query))), kind="stable")[:5]
    assert [h.row for h in hits] == want.tolist()
    assert all(a.score >= b.score for a, b in zip(hits, hits[1:]))
    assert hits[0].position == tuple(centers[42])
    # 11 identical rows: the lowest rows win, in order, with equal scores.
    tied = index.search(desc[3] * 3.0, top_k=4)
    assert [h.row for h in tied] == [3, 200, 201, 202]
    assert len({h.score for h in tied}) == 1 and tied[0].score == pytest.approx(1.0)


def test_prior_keeps_only_segments_within_the_radius(index_data):
    desc, centers, ids = index_data
    index = DescriptorIndex(desc, centers, ids)
    hits = index.search(desc[42], top_k=50, prior=(centers[42], 60.0))
    assert hits[0].row == 42
    inside = set(np.flatnonzero(np.linalg.norm(centers - centers[42], axis=1) <= 60.0).tolist())
    assert {h.row for h in hits} == inside or len(hits) == 50 and {h.row for h in hits} <= inside
    assert index.search(desc[42], prior=(centers[42] + 1e6, 10.0)) == []


def test_batched_search_equals_one_query_at_a_time(index_data):
    desc, centers, ids = index_data
    index = DescriptorIndex(desc, centers, ids)
    rng = np.random.default_rng(2)
    queries = desc[:24] + rng.normal(0, 0.4, (24, 256))
    queries[5] = desc[3]  # a query whose best hits are all tied
    ks = [1, 5, 11, 30] * 6
    batched = index.search_many(queries, ks)
    assert batched == [index.search(q, k) for q, k in zip(queries, ks)]


def test_a_batched_answer_does_not_depend_on_what_the_other_queries_ask_for():
    """Near-duplicate rows tie in float32 and differ in float64: each query is shortlisted as deep as its own
    top_k asks (it was the deepest of the batch), so its answer is that of ``search`` alone."""
    for seed in (4, 5, 6):
        rng = np.random.default_rng(seed)
        base = rng.normal(size=64).astype(np.float32)
        base /= np.linalg.norm(base)
        dups = np.repeat(base[None], 30, axis=0)
        for r in range(30):
            cols = rng.integers(0, 64, 4)
            dups[r, cols] = np.nextafter(dups[r, cols], np.float32(np.sign(rng.normal())) * np.inf)
        index = DescriptorIndex(np.vstack([dups, rng.normal(size=(370, 64))]), np.zeros((400, 3)), np.arange(400))
        alone = index.search(base, 1)
        for other in (1, 22, 40):
            assert index.search_many(np.stack([base, base]), [1, other])[0] == alone
    with pytest.raises(ValueError, match="top_k must be"):
        index.search_many(np.stack([base]), 5.0)


def test_queries_far_from_unit_length_are_normalised_without_overflow(index_data):
    """A float32 norm overflowed near 1e19 (the query became zeros and matched rows 0, 1, 2) and underflowed for
    tiny queries (cosines of 3, or "all zeros")."""
    desc, centers, ids = index_data
    index = DescriptorIndex(desc, centers, ids)
    want = index.search(desc[17], 3)
    for scale in (3e19, 1e-23, 1e-30):
        got = index.search(desc[17] * scale, 3)
        assert [c.row for c in got] == [c.row for c in want]
        assert got[0].score == pytest.approx(want[0].score, abs=1e-6) and got[0].score <= 1.0 + 1e-6
    with pytest.raises(ValueError, match="float32's range"):
        index.search(desc[17] * 1e39)


def test_query_validation(index_data):
    desc, centers, ids = index_data
    index = DescriptorIndex(desc, centers, ids)
    for bad, message in [(np.ones(10), "10 values"), (np.full(256, np.nan), "NaN"), (np.zeros(256), "zeros")]:
        with pytest.raises(ValueError, match=message):
            index.search(bad)
    with pytest.raises(ValueError, match="top_k"):
        index.search(desc[0], top_k=0)


def test_faiss_backend_gives_the_same_answers(index_data):
    pytest.importorskip("faiss")
    desc, centers, ids = index_data
    exact = DescriptorIndex(desc, centers, ids, backend="numpy")
    fast = DescriptorIndex(desc, centers, ids, backend="faiss")
    assert fast.backend == "faiss"
    rng = np.random.default_rng(3)
    for q in desc[100:110] + rng.normal(0, 0.4, (10, 256)):
        assert fast.search(q, 5) == exact.search(q, 5)
