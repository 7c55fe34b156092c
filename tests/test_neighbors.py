"""The kNN search's thread plan (voloc.neighbors)."""

from __future__ import annotations

from voloc import neighbors


def test_search_blocks_never_exceed_the_threads_that_can_run():
    """The shared pool runs at most _MAX_THREADS at once (its workers and the caller): more blocks only queue, and
    the refine's ``knn_threads`` reported 9 for threads=16 on a 20k-point cloud."""
    assert neighbors.search_blocks(20_000, 16) == min(neighbors._MAX_THREADS, 20_000 // neighbors._MIN_ROWS_PER_THREAD)
    assert neighbors.search_blocks(10**6, 64) == neighbors._MAX_THREADS
    assert neighbors.search_blocks(100, 4) == 1 and neighbors.search_blocks(10**6, 3) == 3
