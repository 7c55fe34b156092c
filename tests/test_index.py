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
