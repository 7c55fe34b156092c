"""Query point clouds: the exact kNN search, refinement as the paper specifies, chunking by travelled distance,
the stream, the bench. No scipy: the references are brute force."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest

from voloc.neighbors import NeighborIndex, knn
from voloc.qpc import (QPCConfig, QPCStream, _distinct_pairs, _nearest_among, _spatial_order, _Workspace, build_qpc,
                       chunk, densify_midpoints, refine, release_workspace, remove_statistical_outliers,
                       voxel_deduplicate)
from voloc.vo import FrameStatus, MapPoints, VOResult


def _brute_distances(queries, points):
    return np.sqrt(((queries[:, None, :] - points[None, :, :]) ** 2).sum(axis=2))


def _brute_knn_self(points, k):
    d = _brute_distances(points, points)
    np.fill_diagonal(d, np.inf)
    idx = np.argsort(d, axis=1, kind="stable")[:, :k]
    return np.take_along_axis(d, idx, axis=1), idx


def _street_like(rng, n):
    """A plane, a wall, a dense cluster and scattered points: densities that differ by orders of magnitude."""
    plane = np.column_stack([rng.uniform(-20, 20, (n // 2, 2)), rng.normal(0, 0.02, n // 2)])
    wall = np.column_stack([rng.uniform(-20, 20, n // 4), np.full(n // 4, 8.0), rng.uniform(0, 10, n // 4)])
    cluster = rng.normal([3, 3, 1], 0.05, (n // 8, 3))
    rest = rng.uniform(-20, 20, (n - n // 2 - n // 4 - n // 8, 3))
    return np.vstack([plane, wall, cluster, rest])


# ----------------------------------------------------------------------------------------------------------------
# exact kNN (voloc.neighbors) against brute force


@pytest.mark.parametrize("offset", [0.0, 5000.0])
def test_knn_matches_brute_force(offset):
    rng = np.random.default_rng(10)
    pts = _street_like(rng, 2000) + offset  # far from the origin too: centred before the float32 conversion
    dist, idx = knn(pts, 20)
    ref_d, ref_i = _brute_knn_self(pts, 20)
    assert dist.shape == idx.shape == (2000, 20) and idx.dtype == np.int64
    assert not np.any(idx == np.arange(2000)[:, None])
    np.testing.assert_allclose(dist, ref_d, atol=1e-5, rtol=1e-5)
    # The neighbours found are at the reference distances (identical sets up to ties).
    np.testing.assert_allclose(np.linalg.norm(pts[idx] - pts[:, None], axis=2), ref_d, atol=1e-5, rtol=1e-5)
    assert np.mean(np.sort(idx, axis=1) == np.sort(ref_i, axis=1)) > 0.999


def test_knn_with_exact_duplicates_excludes_only_the_point_itself():
    rng = np.random.default_rng(11)
    pts = rng.uniform(0, 1, (300, 3))
    pts[100:110] = pts[5]  # eleven copies of one point
    dist, idx = knn(pts, 12)
    for i in [5, *range(100, 110)]:
        assert i not in idx[i]
        copies = {5, *range(100, 110)} - {i}
        assert set(idx[i, :10]) == copies and np.all(dist[i, :10] == 0)
    np.testing.assert_allclose(dist, _brute_knn_self(pts, 12)[0], atol=1e-6)
    # FLANN's whole answer (the ``out`` buffers) holds each point itself in column 0, even among copies
    d_out, i_out = np.empty((300, 13), np.float32), np.empty((300, 13), np.int32)
    d2, nbr = NeighborIndex(pts).query_self_sq(12, out=(d_out, i_out))
    np.testing.assert_array_equal(i_out[:, 0], np.arange(300))
    np.testing.assert_array_equal(d_out[:, 0], 0.0)
    np.testing.assert_array_equal(np.sqrt(d2), dist.astype(np.float32))


def test_neighbor_index_queries_and_row_subsets():
    rng = np.random.default_rng(12)
    pts = _street_like(rng, 1500)
    index = NeighborIndex(pts)
    queries = rng.uniform(-20, 20, (200, 3))
    d, i = index.query(queries, 7)
    ref = np.sort(_brute_distances(queries, pts), axis=1)[:, :7]
    np.testing.assert_allclose(d, ref, atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(pts[i] - queries[:, None], axis=2), ref, atol=1e-5)
    rows = np.array([3, 1400, 7, 7])
    d_rows, i_rows = index.query_self(9, rows=rows)
    d_all, i_all = index.query_self(9)
    np.testing.assert_array_equal(i_rows, i_all[rows])
    np.testing.assert_allclose(d_rows, d_all[rows])
    assert index.query_self(9, rows=np.zeros(0, np.int64))[0].shape == (0, 9)
    with pytest.raises(ValueError, match="k must be"):
        index.query_self(1500)
    with pytest.raises(ValueError, match="empty"):
        NeighborIndex(np.zeros((0, 3)))
    with pytest.raises(ValueError, match="NaN"):
        NeighborIndex(np.full((4, 3), np.nan))


def test_neighbor_index_from_columns_into_given_buffers():
    rng = np.random.default_rng(21)
    pts = _street_like(rng, 800)
    ref_d2, ref_idx = NeighborIndex(pts).query_self_sq(12)
    data = np.empty((800, 3), np.float32)
    d_out, i_out = np.empty((800, 13), np.float32), np.empty((800, 13), np.int32)
    index = NeighborIndex(np.ascontiguousarray(pts.T), columns=True, data_out=data)
    d2, idx = index.query_self_sq(12, out=(d_out, i_out))
    assert np.shares_memory(d2, d_out) and np.shares_memory(idx, i_out)
    np.testing.assert_array_equal(idx, ref_idx)
    np.testing.assert_array_equal(d2, ref_d2)
    # the whole rows: the point itself first, at distance 0
    np.testing.assert_array_equal(i_out[:, 0], np.arange(800))
    np.testing.assert_array_equal(d_out[:, 0], 0.0)
    np.testing.assert_array_equal(i_out[:, 1:], idx)
    with pytest.raises(ValueError, match="data_out"):
        NeighborIndex(pts, data_out=np.empty((800, 3)))
    with pytest.raises(ValueError, match="out must"):
        index.query_self_sq(12, out=(d_out[:, :12], i_out))
    with pytest.raises(ValueError, match=r"\(3, N\)"):
        NeighborIndex(pts, columns=True)
    with pytest.raises(ValueError, match="NaN"):
        NeighborIndex(np.array([[0.0, 1.0, np.inf, 2.0]] * 3), columns=True)


def test_nearest_among_allowed_points_matches_brute_force():
    rng = np.random.default_rng(13)
    pts = _street_like(rng, 1000)
    allowed = rng.random(1000) > 0.6  # most neighbours are excluded: the query has to grow
    rows = np.flatnonzero(allowed)[:50]
    _, got = _nearest_among(NeighborIndex(pts), rows, allowed, 10)
    d = _brute_distances(pts[rows], pts)
    d[:, ~allowed] = np.inf
    d[np.arange(len(rows)), rows] = np.inf
    ref = np.sort(d, axis=1)[:, :10]
    np.testing.assert_allclose(np.linalg.norm(pts[got] - pts[rows, None], axis=2), ref, atol=1e-5)
    assert allowed[got].all()


def _reference_refine(points, k=20, mu=2.0, voxel=0.1, k_den=None):
    """The paper's refinement in the plainest form: brute-force SOR, brute-force K nearest inliers, midpoints,
    voxel centroids with np.unique."""
    d, _ = _brute_knn_self(points, k)
    t = d.mean(axis=1)
    kept = points[t < t.mean() + mu * t.std()]
    _, idx = _brute_knn_self(kept, k if k_den is None else k_den)
    dense = np.vstack([kept, (0.5 * (kept[:, None, :] + kept[idx])).reshape(-1, 3)])
    q = np.floor((dense - dense.min(axis=0)) / voxel).astype(np.int64)
    _, inverse, counts = np.unique(q, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    centroids = np.stack([np.bincount(inverse, weights=dense[:, j]) for j in range(3)], axis=1) / counts[:, None]
    return centroids, dense.min(axis=0)


def _assert_same_voxels(out, ref, lo):
    """Match the centroids by voxel: the sets agree but for midpoints within float32 rounding of a voxel face."""
    keys_out = {tuple(k): c for k, c in zip(np.floor((out - lo) / 0.1).astype(int), out)}
    keys_ref = {tuple(k): c for k, c in zip(np.floor((ref - lo) / 0.1).astype(int), ref)}
    common = keys_out.keys() & keys_ref.keys()
    assert len(common) >= 0.998 * max(len(keys_out), len(keys_ref))
    diff = np.array([np.abs(keys_out[k] - keys_ref[k]).max() for k in common])
    assert np.mean(diff < 1e-4) > 0.998


def test_refine_matches_the_brute_force_reference():
    rng = np.random.default_rng(14)
    pts = _street_like(rng, 1500)
    pts[:40] = rng.uniform(-20, 20, (40, 3)) + [0, 0, 30]  # far outliers, some among inliers' neighbours
    out, stats = refine(pts, QPCConfig())
    ref, lo = _reference_refine(pts)
    _assert_same_voxels(out, ref, lo)
    assert stats["after_densify"] == stats["after_outliers"] * 21


@pytest.mark.parametrize("mu, k_den", [(0.3, 20), (2.0, 8), (0.5, 30)])
def test_refine_matches_the_reference_with_many_outliers_inside_and_other_k(mu, k_den):
    """A small mu marks points in the middle of the cloud as outliers: many inliers then have one among their
    neighbours and take the exact re-query among the inliers; a densification K below or above the outlier K
    takes a prefix of the one query or a longer query."""
    rng = np.random.default_rng(17)
    pts = _street_like(rng, 1200)
    out, stats = refine(pts, QPCConfig(outlier_mu=mu, densify_k=k_den))
    ref, lo = _reference_refine(pts, mu=mu, k_den=k_den)
    if mu < 1:
        assert stats["after_outliers"] < 0.9 * len(pts)
    assert stats["after_densify"] == stats["after_outliers"] * (k_den + 1)
    _assert_same_voxels(out, ref, lo)


def test_distinct_pairs_weigh_every_midpoint_as_the_full_densification_even_with_ties():
    """A lattice ties distances everywhere, the k-th neighbour's included: each unordered pair must still count
    exactly as often as it appears in the neighbour lists (twice when mutual, else once)."""
    from collections import Counter

    grid = np.stack(np.meshgrid(np.arange(9), np.arange(7), np.arange(4), indexing="ij"), -1).reshape(-1, 3)
    rng = np.random.default_rng(15)
    pts = np.vstack([grid.astype(float), rng.uniform(0, 8, (60, 3))])
    for k in (1, 6, 10):
        rows_d2, rows_nbr = np.empty((len(pts), k + 1), np.float32), np.empty((len(pts), k + 1), np.int32)
        _, nbr = NeighborIndex(pts).query_self_sq(k, out=(rows_d2, rows_nbr))  # whole rows: the point first
        keep = np.ones(len(pts), dtype=bool)
        full = Counter((min(i, j), max(i, j)) for i in range(len(pts)) for j in nbr[i].tolist())
        i1, j1, i2, j2 = _distinct_pairs(rows_d2, rows_nbr, keep)
        got = Counter()
        for w, (a, b) in [(1, (i1, j1)), (2, (i2, j2))]:
            for i, j in zip(a.tolist(), b.tolist()):
                got[(min(i, j), max(i, j))] += w
        assert got == full
        assert len(i1) + len(i2) < sum(full.values())  # and the mutual pairs' copies are not computed


def _long_street(rng, n):
    """A 2 km road: 20000 voxels along x, too many for the int16 voxel words (the mixed-radix keys instead)."""
    return np.column_stack([rng.uniform(0, 2000, n), rng.uniform(-6, 6, n), rng.normal(0, 0.02, n)])


@pytest.mark.parametrize("cloud", [_street_like, _long_street])
def test_refine_equals_the_full_densification_on_the_same_float32_grid(cloud):
    """Without outlier removal (mu huge), refine is exactly: K nearest neighbours, every midpoint in float32 voxel
    units from the points' corner, one centroid per voxel, in voxel-key order."""
    rng = np.random.default_rng(16)
    pts = cloud(rng, 3000)
    out, stats = refine(pts, QPCConfig(outlier_mu=1e9))
    assert stats["after_outliers"] == 3000
    _, idx = NeighborIndex(pts).query_self(20)
    lo = pts.min(axis=0)
    units = ((pts - lo) * (1.0 / 0.1)).astype(np.float32)
    dense = np.vstack([units, ((units[:, None, :] + units[idx]) * np.float32(0.5)).reshape(-1, 3)])
    keys = dense.astype(np.int64)
    _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    ref = np.stack([np.bincount(inverse, weights=dense[:, d].astype(np.float64)) for d in range(3)], axis=1)
    ref = ref / counts[:, None] * 0.1 + lo
    assert out.shape == ref.shape
    np.testing.assert_allclose(out, ref, rtol=0, atol=1e-9)


def test_refine_output_owns_its_memory_and_repeats_exactly_through_the_workspace():
    """The temporaries live in a per-thread workspace kept between calls; the results never do."""
    rng = np.random.default_rng(18)
    a, b = _street_like(rng, 3000), _street_like(rng, 1100) * 0.5 + 2.0
    out_a, stats_a = refine(a)
    first = out_a.copy()
    out_b, _ = refine(b)  # a smaller cloud through the same buffers
    out_a2, stats_a2 = refine(a)
    np.testing.assert_array_equal(out_a, first)  # not overwritten by the later calls
    np.testing.assert_array_equal(out_a2, first)
    assert not np.shares_memory(out_a, out_a2) and not np.shares_memory(out_a, out_b)
    assert out_a.flags.c_contiguous and out_a.dtype == np.float64
    assert {k: v for k, v in stats_a.items() if not k.endswith("_ms")} == \
        {k: v for k, v in stats_a2.items() if not k.endswith("_ms")}
    release_workspace()
    np.testing.assert_array_equal(refine(a)[0], first)


def test_neighbor_search_split_between_threads_gives_the_same_answer(monkeypatch):
    import voloc.neighbors as neighbors

    monkeypatch.setattr(neighbors, "_MIN_ROWS_PER_THREAD", 100)  # split even this small cloud
    monkeypatch.setattr(neighbors, "_MIN_ROWS_PER_CHUNK", 30)  # in more chunks than threads (4 per thread)
    pts = _street_like(np.random.default_rng(23), 1000)
    index = NeighborIndex(pts)
    want_d2, want_idx = index.query_self_sq(15, threads=1)
    for threads in (2, 3, 7):
        d_out, i_out = np.empty((1000, 16), np.float32), np.empty((1000, 16), np.int32)
        d2, idx = index.query_self_sq(15, out=(d_out, i_out), threads=threads)
        assert np.shares_memory(idx, i_out)
        np.testing.assert_array_equal(idx, want_idx)
        np.testing.assert_array_equal(d2, want_d2)
        np.testing.assert_array_equal(index.query_self_sq(15, threads=threads)[1], want_idx)  # into new arrays
    assert neighbors.resolve_threads(0) >= 1 and neighbors.resolve_threads(3) == 3
    with pytest.raises(ValueError, match="threads must be >= 0"):
        index.query_self_sq(15, threads=-1)


def test_neighbor_search_error_in_one_chunk_reaches_the_caller_after_every_chunk_stopped(monkeypatch):
    import threading
    import time

    import voloc.neighbors as neighbors

    monkeypatch.setattr(neighbors, "_MIN_ROWS_PER_THREAD", 100)
    monkeypatch.setattr(neighbors, "_MIN_ROWS_PER_CHUNK", 30)
    index = NeighborIndex(_street_like(np.random.default_rng(26), 1000))
    real, caller = index._index, threading.get_ident()
    running, calls, fail = [], [], []

    class Slow:  # FLANN's index; a pool thread's search takes 50 ms; asked to, the caller fails while one runs
        def knnSearch(self, q, k, idx, d2, params):
            me = threading.get_ident()
            calls.append(me)
            if me == caller and fail:
                fail.clear()
                deadline = time.monotonic() + 5.0
                while not any(t != caller for t in running) and time.monotonic() < deadline:
                    time.sleep(0.001)
                raise RuntimeError("chunk failed")
            running.append(me)
            try:
                time.sleep(0.05 if me != caller else 0.0)
                return real.knnSearch(q, k, idx, d2, params=params)
            finally:
                running.remove(me)

    index._index = Slow()
    want = real.knnSearch(index._data, 16, params=index._params)[0]
    got = index.query_self_sq(15, threads=2)[1]
    np.testing.assert_array_equal(got, want[:, 1:])
    assert len(calls) == 8  # 4 chunks per thread
    calls.clear()
    fail.append(True)
    with pytest.raises(RuntimeError, match="chunk failed"):
        index.query_self_sq(15, threads=2)
    assert running == []  # the pool's chunk in progress was waited for
    assert len(calls) < 8  # and no new chunk was started after the error (the pool's thread had time for one)


def test_available_cores_honour_a_cgroup_cpu_quota(monkeypatch, tmp_path):
    import voloc.neighbors as neighbors

    quota = tmp_path / "cpu.max"
    monkeypatch.setattr(neighbors, "_CGROUP_CPU_MAX", str(quota))
    monkeypatch.setattr(neighbors.os, "sched_getaffinity", lambda pid: set(range(6)), raising=False)
    assert neighbors.available_cores() == 6  # no quota file: the affinity mask
    quota.write_text("max 100000\n")
    assert neighbors.available_cores() == 6
    quota.write_text("150000 100000\n")  # 1.5 CPUs
    assert neighbors.available_cores() == 2 and neighbors.resolve_threads(0) == 2
    quota.write_text("20000 100000\n")
    assert neighbors.available_cores() == 1


def test_refine_is_the_same_on_any_number_of_threads(monkeypatch):
    import voloc.neighbors as neighbors

    monkeypatch.setattr(neighbors, "_MIN_ROWS_PER_THREAD", 200)
    pts = _street_like(np.random.default_rng(24), 3000)
    want, stats = refine(pts, QPCConfig(threads=1))
    assert stats["knn_threads"] == 1
    for threads in (0, 2, 5):
        got, stats = refine(pts, QPCConfig(threads=threads))
        np.testing.assert_array_equal(got, want)
        assert stats["knn_threads"] == (neighbors.search_blocks(3000, 0) if threads == 0 else threads)
    with pytest.raises(ValueError, match="QPCConfig.threads must be an integer >= 0, got -2"):
        refine(pts, QPCConfig(threads=-2))


def test_neighbor_search_in_a_forked_child_after_the_parent_used_the_threads(monkeypatch):
    """The parent's pool threads do not exist in a forked child: the child makes its own pool (no hang)."""
    import multiprocessing

    import voloc.neighbors as neighbors

    if "fork" not in multiprocessing.get_all_start_methods():
        pytest.skip("no fork on this system")
    monkeypatch.setattr(neighbors, "_MIN_ROWS_PER_THREAD", 100)
    pts = _street_like(np.random.default_rng(25), 600)
    want = NeighborIndex(pts).query_self_sq(8, threads=2)[1]  # the parent's pool has an idle thread now
    ctx = multiprocessing.get_context("fork")
    with ctx.Pool(1) as pool:  # a copied pool would count that thread as idle and hand the child's block to it
        got = pool.apply_async(_child_search, (pts,)).get(timeout=30)
    np.testing.assert_array_equal(got, want)


def _child_search(pts):
    import voloc.neighbors as neighbors

    neighbors._MIN_ROWS_PER_THREAD = 100
    return NeighborIndex(pts).query_self_sq(8, threads=2)[1]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="page-fault counts from getrusage (Linux)")
def test_refine_keeps_its_temporaries_between_calls():
    """The workspace's point: once it has grown, a refine page-faults in at most the cloud it returns, where
    fresh temporaries can fault in tens of MB on every call (glibc hands big freed blocks back to the system)."""
    import resource

    pts = _street_like(np.random.default_rng(22), 8000)
    refine(pts)
    refine(pts)
    f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    out, _ = refine(pts)
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0
    assert faults <= out.nbytes / 4096 + 64


def test_refine_in_threads_matches_serial():
    """One workspace per thread: concurrent refines (FLANN releases the GIL) do not share buffers."""
    from concurrent.futures import ThreadPoolExecutor

    clouds = [_street_like(np.random.default_rng(s), 1500 + 300 * s) for s in range(4)]
    serial = [refine(c)[0] for c in clouds]
    with ThreadPoolExecutor(4) as pool:
        parallel = list(pool.map(lambda c: refine(c)[0], clouds * 3))
    for got, want in zip(parallel, serial * 3):
        np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("n", [0, 1, 2, 5, 21, 22])
def test_refine_of_tiny_clouds(n):
    rng = np.random.default_rng(19)
    pts = rng.uniform(0, 2, (n, 3))
    out, stats = refine(pts)
    assert stats["input"] == n and out.shape[1] == 3 and np.isfinite(out).all()
    if n >= 2:
        assert len(out) > 0
        assert np.all(out >= pts.min(axis=0) - 1e-5) and np.all(out <= pts.max(axis=0) + 1e-5)  # float32 units


def test_refine_removes_outliers_from_the_smallest_cloud_that_has_k_neighbours():
    """At K + 1 points every point has its K neighbours among the others, so the outlier test runs (it was
    skipped there); at K points it cannot, and the cloud is kept whole."""
    rng = np.random.default_rng(23)
    k = QPCConfig().outlier_k
    for n, kept in ((k + 1, k), (k, k)):
        pts = rng.normal(0, 0.3, (n, 3))
        pts[0] = 30.0
        out, stats = refine(pts)
        assert stats["after_outliers"] == kept
        assert (out.max() > 29) == (n == k)


def test_spatial_order_is_a_permutation_that_keeps_neighbours_close():
    rng = np.random.default_rng(20)
    pts = rng.permutation(_street_like(rng, 5000))
    order = _spatial_order(np.ascontiguousarray(pts.T))
    np.testing.assert_array_equal(np.sort(order), np.arange(len(pts)))
    step = np.linalg.norm(np.diff(pts[order], axis=0), axis=1)
    assert np.median(step) < 0.1 * np.median(np.linalg.norm(np.diff(pts, axis=0), axis=1))
    for degenerate in (np.zeros((3, 4)), np.ones((3, 1))):  # no extent
        np.testing.assert_array_equal(np.sort(_spatial_order(degenerate)), np.arange(degenerate.shape[1]))


def test_workspace_reuses_named_buffers_and_keeps_within_its_cap():
    ws = _Workspace(1 << 20)
    a = ws.array("x", (10, 3), np.float64)
    b = ws.array("x", 50, np.int32)  # the same bytes, another dtype
    assert a.shape == (10, 3) and b.shape == (50,) and np.shares_memory(a, b)
    big = ws.array("y", 1 << 20, np.uint8)  # more than the cap allows: not kept
    assert big.shape == (1 << 20,) and not np.shares_memory(big, ws.array("y", 1 << 20, np.uint8))
    assert ws.nbytes <= 1 << 20
    r = ws.arange(100)
    np.testing.assert_array_equal(r, np.arange(100))
    assert not r.flags.writeable
    ws.clear()
    assert ws.nbytes == 0


def _plane_cloud(rng, n=2000):
    xy = rng.uniform(-10, 10, (n, 2))
    return np.column_stack([xy, rng.normal(0, 0.02, n)])


def test_statistical_outlier_removal_drops_planted_outliers():
    rng = np.random.default_rng(0)
    inliers = _plane_cloud(rng)
    outliers = rng.uniform(-10, 10, (20, 3))
    outliers[:, 2] = rng.choice([-1, 1], 20) * rng.uniform(3, 8, 20)  # well off the plane
    keep = remove_statistical_outliers(np.vstack([inliers, outliers]), k=20, mu=2.0)
    assert not keep[len(inliers):].any()
    assert keep[: len(inliers)].mean() > 0.97


def test_statistical_outlier_rule_is_mean_plus_mu_std_of_mean_knn_distance():
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(300, 3)) ** 3
    d, _ = _brute_knn_self(pts, 20)
    t = d.mean(axis=1)
    np.testing.assert_array_equal(remove_statistical_outliers(pts, 20, 2.0), t < t.mean() + 2 * t.std())


def test_densification_adds_the_midpoints_to_the_k_nearest_neighbours():
    rng = np.random.default_rng(2)
    pts = rng.uniform(0, 5, (60, 3))
    dense = densify_midpoints(pts, k=5)
    assert len(dense) == 60 * 6
    np.testing.assert_array_equal(dense[:60], pts)
    # Brute force: the midpoints of point 7 are those to its 5 nearest others.
    d = np.linalg.norm(pts - pts[7], axis=1)
    nearest = np.argsort(d)[1:6]
    expected = 0.5 * (pts[7] + pts[nearest])
    got = dense[60 + 7 * 5: 60 + 8 * 5]
    np.testing.assert_allclose(np.sort(got, axis=0), np.sort(expected, axis=0))


def test_voxel_deduplication_keeps_one_centroid_per_voxel():
    pts = np.array([[0.01, 0.01, 0.01], [0.05, 0.05, 0.05], [0.25, 0.0, 0.0], [0.26, 0.02, 0.0]])
    out = voxel_deduplicate(pts, 0.1)
    assert len(out) == 2
    np.testing.assert_allclose(sorted(out[:, 0]), [0.03, 0.255])


def test_refine_removes_outliers_densifies_and_deduplicates():
    rng = np.random.default_rng(3)
    inliers = _plane_cloud(rng, 3000)
    outliers = np.column_stack([rng.uniform(-10, 10, (30, 2)), rng.uniform(4, 7, 30)])
    out, stats = refine(np.vstack([inliers, outliers]), QPCConfig())
    assert stats["after_outliers"] <= 3000
    assert stats["after_densify"] == stats["after_outliers"] * 21
    assert stats["output"] == len(out) > 3 * 3000  # much denser, still one point per 0.1 m voxel
    assert np.all(out[:, 2] < 1.0)  # no planted outlier, nor a midpoint towards one, survives
    q = np.floor(out / 0.1).astype(int)
    assert len(np.unique(q, axis=0)) >= 0.95 * len(out)


def _straight_run(length_m=100.0, step_m=1.0):
    """A camera driving along +z of a KITTI-like world (y down), points on the road and two walls."""
    n = int(length_m / step_m) + 1
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 2, 3] = np.arange(n) * step_m
    rng = np.random.default_rng(4)
    keyframes = np.arange(0, n, 2)
    xyz, ref = [], []
    for j, f in enumerate(keyframes):
        z0 = poses[f, 2, 3]
        road = np.column_stack([rng.uniform(-5, 5, 40), np.full(40, 1.65), z0 + rng.uniform(5, 25, 40)])
        wall = np.column_stack([rng.choice([-8, 8], 40), rng.uniform(-6, 1.6, 40), z0 + rng.uniform(5, 25, 40)])
        xyz += [road, wall]
        ref += [np.full(80, j)]
    xyz = np.vstack(xyz)
    pts = MapPoints(xyz, np.full(len(xyz), 3), np.full(len(xyz), 0.5), np.concatenate(ref))
    return VOResult(poses, [FrameStatus.OK] * n, pts, keyframes, up_world=np.array([0.0, -1.0, 0.0]))


def test_chunking_by_travelled_distance_into_gravity_aligned_boxes():
    result = _straight_run(100.0)
    qpcs = chunk(result, QPCConfig())
    assert len(qpcs) == 4  # windows starting at 0, 20, 40, 60 m
    q = qpcs[1]
    assert q.frames == (20, 60) and q.centre_frame == 40
    # The box centre is 4 m above the centre camera (up is -y in the world frame).
    np.testing.assert_allclose(q.centre_world, [0, -4.0, 40.0])
    # z is up: the road (1.65 m below the camera) sits at z = -5.65 in the box frame.
    assert np.all(np.abs(q.points) <= [20, 20, 7.5])
    assert np.percentile(q.points[:, 2], 5) == pytest.approx(-5.65, abs=0.1)
    assert q.raw_points > 0 and len(q.points) > q.raw_points


class _FakeVO:
    """Replays a finished run frame by frame, as the tracker would grow it; its running distance is the result's
    times ``running_ahead`` (the real tracker's runs ahead of its result late in long drives)."""

    def __init__(self, full: VOResult, running_ahead: float = 1.0):
        self.full, self.n, self.ahead, self.results = full, 0, running_ahead, 0

    def track(self, frame):
        self.n += 1

    @property
    def travelled_m(self):
        return self.ahead * float(self.full.positions[self.n - 1, 2])

    def result(self):
        self.results += 1
        n = self.n
        keep = self.full.keyframes[self.full.keyframes < n]
        pts = self.full.points
        sel = pts.reference_keyframe < len(keep)
        return VOResult(self.full.world_from_cam[:n], self.full.status[:n],
                        MapPoints(pts.xyz[sel], pts.observations[sel], pts.reprojection_error[sel],
                                  pts.reference_keyframe[sel]), keep, up_world=self.full.up_world,
                        info=dict(self.full.info))


def test_stream_yields_a_qpc_whenever_a_window_completes():
    full = _straight_run(85.0)
    stream = QPCStream(_FakeVO(full))
    got = [(i, q) for i in range(len(full)) if (q := stream.add(None)) is not None]
    assert [i for i, _ in got] == [40, 60, 80]
    assert got[0][1].frames == (0, 40)
    reference = build_qpc(full, 0.0)
    assert len(got[0][1].points) == len(reference.points)
    assert stream.flush().frames == (60, 85)   # the last window, 25 of its 40 m
    assert stream.flush() is None


def test_stream_closes_windows_on_the_results_distance_not_the_trackers_running_one():
    full = _straight_run(85.0)
    vo = _FakeVO(full, running_ahead=1.1)
    stream = QPCStream(vo)
    got = [(i, q.frames) for i in range(len(full)) if (q := stream.add(None)) is not None]
    assert got == [(40, (0, 40)), (60, (20, 60)), (80, (40, 80))]   # whole windows, not cut at 37, 55, 73 m
    assert vo.results < 12   # the result is built to look a few times per window, not at every frame


def test_bench_qpc_command(tmp_path):
    from voloc.cli import main

    out = tmp_path / "bench.json"
    assert main(["bench", "qpc", "--json", str(out), "--points", "3000", "--repeat", "1"]) == 0
    report = json.loads(out.read_text())
    s = report["synthetic"]
    assert s["points_before"] == 3000 and s["points_after"] > s["points_before"]
    assert s["refine_ms"] > 0 and s["one_thread"]["refine_ms"] > 0
    assert s["threads"] == 1  # 3000 points: one block, the search stays on the calling thread
    assert (tmp_path / "bench.png").stat().st_size > 1000


def test_motion_between_windows_needs_one_continuous_vo_frame():
    from voloc.qpc import QPC, motion_between

    def window(centre, up=(0.0, 0.0, 1.0), segments=1):
        z = np.asarray(up, float) / np.linalg.norm(up)
        x = np.cross([0.0, 1.0, 0.0], z)
        x /= np.linalg.norm(x)
        g = np.stack([x, np.cross(z, x), z])   # gravity_from_world: rows are the box axes in the world
        return QPC(np.zeros((1, 3)), np.asarray(centre, float), g, (0, 1), np.array([0]), 1, 0.0,
                   {"vo_segments": segments})

    a = window((0.0, 0.0, 0.0))
    np.testing.assert_allclose(motion_between(a, window((3.0, 20.0, 0.5))), [3.0, 20.0])
    np.testing.assert_allclose(motion_between(a, window((0.0, 20.0, 0.0), up=(0.0, 0.02, 1.0))), [0.0, 20.0],
                               atol=0.05)                                  # 1.1 degrees of tilt: still one frame
    assert motion_between(a, window((0.0, 20.0, 0.0), up=(0.0, 0.1, 1.0))) is None       # 5.7 degrees
    assert motion_between(a, window((0.0, 20.0, 0.0), segments=2)) is None               # the VO restarted
    assert motion_between(a, window((0.0, 20.0, 0.0), segments=None)) is None            # across a restart
    assert motion_between(window((0.0, 0.0, 0.0), segments=None), window((0.0, 20.0, 0.0), segments=None)) is None
    assert motion_between(a, window((0.0, 500.0, 0.0))) is None                          # a jump, not travel


def test_qpc_keeps_the_camera_path_of_its_window_in_its_box_frame():
    """A straight 40 m window: five positions from one end to the other along the heading, through the centre."""
    from voloc.qpc import PATH_SAMPLES

    q = build_qpc(_straight_run(100.0), 20.0)
    assert q.path.shape == (PATH_SAMPLES, 2)
    c, s = np.cos(q.stats["heading_box_rad"]), np.sin(q.stats["heading_box_rad"])
    along = q.path @ np.array([c, s])                       # metres along the camera's heading
    across = q.path @ np.array([-s, c])
    np.testing.assert_allclose(along, [-20, -10, 0, 10, 20], atol=1.01)   # frames every metre
    np.testing.assert_allclose(across, 0, atol=1e-6)


def test_qpc_free_space_lies_between_the_walls_its_camera_saw():
    """The straight run's camera sees walls 8 m to either side, 5-25 m ahead of each keyframe: the cells it saw
    through are on the street between them, none beyond."""
    from voloc.freespace import raster_centres

    q = build_qpc(_straight_run(100.0), 20.0)
    assert q.free.shape == (80, 80) and q.free.dtype == bool
    centres = raster_centres(q.free)
    c, s = np.cos(q.stats["heading_box_rad"]), np.sin(q.stats["heading_box_rad"])
    across = centres @ np.array([-s, c])
    assert len(centres) > 300 and np.abs(across).max() < 8.0
    assert (across > 3).sum() > 50 and (across < -3).sum() > 50   # towards both walls


# ----------------------------------------------------------------------------------------------------------------
# re-initialisations, the stream's end, degenerate clouds, bad configs


def _run_with_a_reinit():
    """The straight 120 m run, lost over frames 50-54 and re-initialised from frame 55 as a second VO segment
    (the tracker's ``frame_segments``); ``info["segments"]``, the count so far, turns 2 at frame 55."""
    full = _straight_run(120.0)
    lost = np.arange(50, 55)
    full.world_from_cam[lost] = np.nan
    full.status = [FrameStatus.LOST if i in lost else s for i, s in enumerate(full.status)]
    full.info = {"segments": 2, "frame_segments": [0] * 50 + [-1] * 5 + [1] * (len(full) - 55)}
    return full


class _ReinitVO(_FakeVO):
    def result(self):
        r = super().result()
        r.info["segments"] = 1 if self.n <= 55 else 2
        return r


def test_windows_are_stamped_with_their_own_vo_segment_and_never_chained_across_a_reinit():
    """A window is stamped with its centre frame's VO segment (1, 2, ...), or None where its frames span the
    re-initialisation; motion chains only within one segment. The stamp was the segment count when the window was
    built: the stream's windows at 20 and 40 m (built after the re-init) and, cutting the finished run, every
    window got 2, and the motion was chained from before the gap to after it."""
    from voloc.qpc import motion_between

    full = _run_with_a_reinit()
    stream = QPCStream(_ReinitVO(full))
    streamed = [q for _ in range(len(full)) if (q := stream.add(None)) is not None]
    for qpcs in (streamed, chunk(full)):
        assert [q.stats["start_m"] for q in qpcs] == [0.0, 20.0, 40.0, 60.0, 80.0]
        assert [q.stats["vo_segments"] for q in qpcs] == [1, None, None, 2, 2]   # 20-60 and 40-80 m span it
        motions = [motion_between(a, b) for a, b in zip(qpcs, qpcs[1:])]
        assert motions[:3] == [None, None, None]
        np.testing.assert_allclose(motions[3], [0.0, 20.0], atol=1e-9)    # both after the re-init: chained
    assert full.frame_segments[[0, 49, 50, 54, 55, 120]].tolist() == [0, 0, -1, -1, 1, 1]
    # a run that does not say which frame lies in which segment chains nothing after a re-init
    full.info = {"segments": 2}
    assert [q.stats["vo_segments"] for q in chunk(full)] == [None] * 5
    # an imported (or one-segment) run: every pose in segment 0
    assert _straight_run(50.0).frame_segments.tolist() == [0] * 51


class _LaggingVO(_FakeVO):
    """The tracker's running distance 20 % short of its result's, as after a re-initialisation."""

    @property
    def travelled_m(self):
        return 0.8 * float(self.full.positions[self.n - 1, 2])


def test_stream_flush_gives_every_complete_window_still_waiting_then_the_partial_one():
    """With the running distance lagging, the complete windows at 140 and 160 m are still waiting at the end of
    the 210 m run; flush gives them, then the partial one (190-210 m), one per call, as chunk() cuts the final
    run. The window at 140 m has too few points (no QPC): flush goes on past it (a None there ended the flush)."""
    full = _straight_run(210.0)
    sparse = np.isin(full.points.reference_keyframe, np.flatnonzero((full.keyframes >= 130)
                                                                    & (full.keyframes <= 185)))
    full.points = MapPoints(full.points.xyz[~sparse], full.points.observations[~sparse],
                            full.points.reprojection_error[~sparse], full.points.reference_keyframe[~sparse])
    stream = QPCStream(_LaggingVO(full))
    streamed = [q.stats["start_m"] for _ in range(len(full)) if (q := stream.add(None)) is not None]
    assert streamed[-1] < 140.0
    flushed = []
    while (q := stream.flush()) is not None:
        flushed.append(q)
    cut = [q.stats["start_m"] for q in chunk(full)]
    assert 140.0 not in cut and cut[-1] == 160.0
    assert streamed + [q.stats["start_m"] for q in flushed] == cut + [180.0]
    assert flushed[-1].frames == (180, 210)
    assert stream.flush() is None and stream.flush_all() == []
    # flush_all: the same in one call
    stream = QPCStream(_LaggingVO(full))
    for _ in range(len(full)):
        stream.add(None)
    assert [q.stats["start_m"] for q in stream.flush_all()] == [q.stats["start_m"] for q in flushed]


def test_outlier_removal_keeps_a_cloud_whose_points_all_stand_alike():
    """Duplicated points (every neighbour distance 0) or a perfectly regular grid: the std of the mean distances
    is 0, no point stands out, all are kept (the strict rule t < mean + mu * std kept none: the cloud emptied)."""
    grid = np.stack(np.meshgrid(*[np.arange(4.0)] * 3), -1).reshape(-1, 3)   # 64 points, 1 m apart
    duplicated = np.repeat(grid, 25, axis=0)
    assert remove_statistical_outliers(duplicated).all()
    out, stats = refine(duplicated, QPCConfig(threads=1))
    assert stats["after_outliers"] == len(duplicated)
    np.testing.assert_allclose(out[np.lexsort(out.T[::-1])], grid[np.lexsort(grid.T[::-1])], atol=1e-6)
    assert remove_statistical_outliers(np.zeros((30, 3))).all()


def test_a_window_that_refines_to_too_few_points_gives_no_qpc():
    """Forty points in a 25 cm patch, or all on one spot: enough raw points for a window, but a handful after the
    de-duplication; no QPC (it went to the encoder with under min_points points, or none)."""
    rng = np.random.default_rng(8)
    for patch in (rng.uniform(0, 0.25, (200, 3)), np.zeros((200, 3))):
        run = _straight_run(60.0)
        sel = np.flatnonzero(run.points.reference_keyframe < 20)[:200]
        keep = np.isin(np.arange(len(run.points)), sel)
        xyz = run.points.xyz.copy()
        xyz[sel] = [0.0, -1.0, 25.0] + patch[:len(sel)]
        run.points = MapPoints(xyz[keep], run.points.observations[keep], run.points.reprojection_error[keep],
                               run.points.reference_keyframe[keep])
        assert build_qpc(run, 0.0, refined=False).raw_points == 200
        assert len(refine(build_qpc(run, 0.0, refined=False).points)[0]) < QPCConfig().min_points
        assert build_qpc(run, 0.0) is None
        assert chunk(run) == []


@pytest.mark.parametrize("field, value", [
    ("window_m", 0.0), ("window_m", -40.0), ("window_m", float("nan")), ("step_m", 0), ("step_m", -20.0),
    ("step_m", float("inf")), ("voxel_m", 0.0), ("voxel_m", -0.1), ("outlier_k", 0), ("outlier_k", 2.5),
    ("outlier_mu", -1.0), ("densify_k", -1), ("min_points", 0), ("threads", -1), ("threads", True),
    ("box_centre_above_camera_m", float("nan")), ("box_m", (40.0, 40.0)), ("box_m", (40.0, 0.0, 15.0)),
    ("box_m", "40"), ("box_m", 40.0), ("window_m", "40")])
def test_qpc_config_refuses_out_of_range_values_by_field_name(field, value):
    with pytest.raises(ValueError, match=f"QPCConfig.{field} must be"):
        QPCConfig(**{field: value})


def test_qpc_configs_of_every_caller_pass_and_later_changes_are_caught_before_use():
    """The configs the SDK and tools make (defaults, one thread, the tools' 5 and 40 m steps, no densification,
    a step longer than the window) pass; a field set to a bad value afterwards is refused where the config is
    used (a step of 0 cut windows for ever, a voxel of 0 divided by zero)."""
    from voloc.qpc import window_starts

    for cfg in (QPCConfig(), QPCConfig(threads=1), QPCConfig(step_m=5.0), QPCConfig(step_m=40.0),
                QPCConfig(densify_k=0), QPCConfig(step_m=60.0), QPCConfig(**QPCConfig().to_dict()),
                QPCConfig(box_m=[40, 40, 15], outlier_k=np.int64(20), voxel_m=np.float32(0.1))):
        cfg.validate()
    assert window_starts(100.0, QPCConfig(step_m=60.0)) == [0.0, 60.0]
    cfg = QPCConfig()
    cfg.step_m = 0.0
    with pytest.raises(ValueError, match="QPCConfig.step_m must be a finite number > 0, got 0.0"):
        window_starts(100.0, cfg)
    with pytest.raises(ValueError, match="QPCConfig.step_m"):
        QPCStream(_FakeVO(_straight_run(50.0)), cfg)
    cfg = QPCConfig()
    cfg.voxel_m = 0
    with pytest.raises(ValueError, match="QPCConfig.voxel_m"):
        refine(np.random.default_rng(0).normal(size=(100, 3)), cfg)
    with pytest.raises(ValueError, match="QPCConfig.voxel_m"):
        build_qpc(_straight_run(50.0), 0.0, cfg)
