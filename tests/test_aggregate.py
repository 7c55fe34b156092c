"""The aggregator's contract, its shipped models (golden descriptors), the training rules and the recall metric."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from voloc.aggregate import Aggregator, aggregator_input, default_aggregator_path, snap_to_map_grid
from voloc.aggregate import reference_cloud as golden_input
from voloc.errors import ModelError
from voloc.recall import nearest, recall_at_k, wilson_interval
from voloc.scancontext import distances, rank, scan_context

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools" / "export"))

from aggregator_data import rotate_crop  # noqa: E402
from aggregator_tuples import (info_nce, negative_mask, partners, pick_places, quadruplet_loss,  # noqa: E402
                               second_negative)

MODELS = ROOT / "models"


# ------------------------------------------------------------------------------------------------ the loss


def unit(v):
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def test_quadruplet_loss_zero_when_margins_are_met():
    a = unit([1, 0, 0])
    p = np.stack([unit([1, 0.05, 0]), unit([1, 0, 0.05])])
    n = np.stack([unit([-1, 0, 0]), unit([0, -1, 0])])
    s = unit([0, 0, 1])
    assert quadruplet_loss(a, p, n, s) == pytest.approx(0.0)


def test_quadruplet_loss_uses_the_hardest_positive_and_negative():
    a = np.array([0.0, 0.0])
    p = np.array([[0.1, 0.0], [0.4, 0.0]])           # hardest positive: 0.4
    n = np.array([[0.0, 0.6], [0.0, 2.0]])           # hardest negative: 0.6
    s = np.array([0.0, 1.0])                          # nearest negative to s: 0.4 away
    expected = max(0.4 - 0.6 + 0.5, 0) + max(0.4 - 0.4 + 0.2, 0)
    assert quadruplet_loss(a, p, n, s) == pytest.approx(expected)
    assert quadruplet_loss(a, p, n, s, alpha=0.1, beta=0.0) == pytest.approx(0.0)


def test_pair_averaged_loss():
    a = np.array([0.0, 0.0])
    p = np.array([[0.1, 0.0], [0.4, 0.0]])
    n = np.array([[0.0, 0.6], [0.0, 2.0]])
    s = np.array([0.0, 1.0])                          # d(s, n) = 0.4, 1.0
    first = np.mean([max(dp - dn + 0.5, 0) for dp in (0.1, 0.4) for dn in (0.6, 2.0)])
    second = np.mean([max(dp - dn + 0.2, 0) for dp in (0.1, 0.4) for dn in (0.4, 1.0)])
    assert quadruplet_loss(a, p, n, s, lazy=False) == pytest.approx(first + second)
    assert quadruplet_loss(a, p, n, s, lazy=False) < quadruplet_loss(a, p, n, s)


def test_info_nce_on_hand_built_unit_vectors():
    t = 0.07
    a = unit([1, 0, 0])
    p = np.stack([unit([1, 0, 0]), unit([0, 1, 0])])            # cosines 1 and 0
    n = np.stack([unit([-1, 0, 0]), unit([0, 0, 1])])           # cosines -1 and 0
    pos, neg = np.exp([1 / t, 0.0]), np.exp([-1 / t, 0.0])
    assert info_nce(a, p, n, t) == pytest.approx(np.log(pos.sum() + neg.sum()) - np.log(pos.sum()))
    far = np.stack([unit([-1, 0, 0]), unit([-1, 0.1, 0])])
    assert info_nce(a, p, far, t) < info_nce(a, p, n, t) < info_nce(a, p, np.stack([a, a]), t)
    assert info_nce(a, p[:1], np.stack([unit([-1, 0, 0])] * 3), t) == pytest.approx(np.log1p(3 * np.exp(-2 / t)))
    torch = pytest.importorskip("torch")                        # the same on tensors, with a gradient
    x = torch.tensor(n, requires_grad=True)
    v = info_nce(torch.tensor(a), torch.tensor(p), x, t)
    v.backward()
    assert float(v.detach()) == pytest.approx(info_nce(a, p, n, t)) and x.grad[1].norm() > 0


def test_tuple_rules_respect_20_and_50_m():
    centres = np.c_[np.arange(0, 200, 5.0), np.zeros(40), np.zeros(40)]   # one cloud every 5 m on a line
    worlds = np.array(["00"] * 40)
    worlds[-5:] = "05"                                                   # the last five live in another world
    pos, neg = partners("00", centres[10], worlds, centres, exclude=10)
    d = np.abs(centres[:, 0] - 50.0)
    assert set(pos) == {i for i in range(35) if 0 < d[i] < 20}
    assert set(neg) == {i for i in range(40) if i >= 35 or d[i] > 50}
    assert 10 not in pos and 10 not in neg
    assert not set(pos) & set(neg)
    between = [i for i in range(35) if 20 <= d[i] <= 50]
    assert between and not set(between) & (set(pos) | set(neg))


def _cache_file(path, seq_centres, variants=2, seed=0):
    rng = np.random.default_rng(seed)
    n = len(seq_centres)
    sizes = rng.integers(5, 20, n * variants)
    np.savez(path, points=rng.normal(size=(sizes.sum(), 6)).astype(np.float32),
             offsets=np.r_[0, np.cumsum(sizes)], centres=np.asarray(seq_centres, float),
             keys=np.arange(n) * 500, frames=np.arange(n), variants=variants)


def test_training_pool_joins_several_query_kinds_by_world(tmp_path):
    pytest.importorskip("torch")
    from train_aggregator import Pool

    _cache_file(tmp_path / "qref-00.npz", [[0, 0, 0], [5, 0, 0]])
    _cache_file(tmp_path / "qref-05.npz", [[0, 0, 0]], seed=1)
    _cache_file(tmp_path / "pqref-00.npz", [[1, 0, 0], [60, 0, 0], [90, 0, 0]], seed=2)
    pool = Pool(tmp_path, "qref,pqref", ["00", "05"])
    assert len(pool) == 6 and pool.kind == "qref,pqref"
    assert list(pool.world) == ["00", "00", "05", "00", "00", "00"]     # a pseudo cloud lives in its twin's world
    np.testing.assert_array_equal(pool.centres[:, 0], [0, 5, 0, 1, 60, 90])
    x = pool.cloud(3, np.random.default_rng(0), max_points=640)
    assert x.shape[1] == 6 and np.isfinite(x).all()
    with pytest.raises(SystemExit, match="nope"):
        Pool(tmp_path, "nope", ["00"])
    with pytest.raises(SystemExit, match="pqreff"):                       # one kind of a pool missing
        Pool(tmp_path, "qref,pqreff", ["00", "05"])


def test_a_pooled_database_keeps_lidar_clouds_at_their_scale(tmp_path):
    """Only query clouds get the VO's scale jitter; a map,view pool (both made from LiDAR) gets none, and a
    query pool beside it does."""
    pytest.importorskip("torch")
    from aggregator_data import CloudSet
    from train_aggregator import Pool

    for kind, seed in (("map", 0), ("view", 1), ("qref", 2)):
        _cache_file(tmp_path / f"{kind}-00.npz", [[0, 0, 0], [5, 0, 0]], seed=seed)
    db = Pool(tmp_path, "map,view", ["00"])
    assert len(db) == 4 and [cs.kind for cs in db.sets] == ["map", "view"]
    for j, (kind, i) in enumerate([("map", 0), ("map", 1), ("view", 0), ("view", 1)]):
        raw = CloudSet(tmp_path / f"{kind}-00.npz").cloud(i, 0)
        want = aggregator_input(raw[:, :3], raw[:, 3:])
        np.testing.assert_allclose(db.cloud(j, np.random.default_rng(j), 640, variant=0), want, rtol=1e-6)
    q = Pool(tmp_path, "qref", ["00"])
    raw = CloudSet(tmp_path / "qref-00.npz").cloud(0, 0)
    plain = aggregator_input(raw[:, :3], raw[:, 3:])
    scale = q.cloud(0, np.random.default_rng(0), 640, variant=0)[:, :3] / plain[:, :3]
    assert np.ptp(scale) < 1e-5 and 0.95 <= scale.mean() <= 1.05 and abs(scale.mean() - 1.0) > 1e-4


def test_two_casts_probe_scores_a_descriptor_against_the_same_windows(tmp_path):
    torch = pytest.importorskip("torch")
    from validate_aggregator import casts_probe, casts_scan_context, load_casts

    class MeanOfFeatures(torch.nn.Module):   # a descriptor that tells these random clouds apart
        def forward(self, x, valid):
            w = valid[..., None].to(x.dtype)
            return (x[..., 3:] * w).sum(1) / w.sum(1)

    centres = [[5.0 * i, 0, 0] for i in range(40)]          # windows every 5 m along a 200 m drive
    _cache_file(tmp_path / "pa-00.npz", centres, seed=3)
    with np.load(tmp_path / "pa-00.npz") as d:             # cast B: the same windows, a little noise
        b = dict(d)
    b["points"] = b["points"] + np.random.default_rng(4).normal(0, 0.01, b["points"].shape).astype(np.float32)
    np.savez(tmp_path / "pb-00.npz", **b)
    casts = load_casts(tmp_path, "00", ("pa", "pb"))
    out = casts_probe(MeanOfFeatures(), casts)
    assert out["casts_n"] == 10 and out["casts_recall_at_1"] == 100.0    # every 4th window of B is a query
    assert 0.0 <= casts_scan_context(casts)["casts_scan_context_recall_at_1"] <= 100.0
    b["points"] = np.random.default_rng(5).normal(size=b["points"].shape).astype(np.float32)  # other places
    np.savez(tmp_path / "pc-00.npz", **b)
    assert casts_probe(MeanOfFeatures(), load_casts(tmp_path, "00", ("pa", "pc")))["casts_recall_at_1"] < 50.0
    _cache_file(tmp_path / "pd-00.npz", centres[:-1], seed=6)
    with pytest.raises(SystemExit, match="not casts of the same windows"):
        load_casts(tmp_path, "00", ("pa", "pd"))


# --------------------------------------------------------------------------------------------- the recall


def test_in_batch_negatives_follow_the_50_m_rule_and_worlds():
    worlds = np.array(["a", "a", "a", "b"])
    centres = np.array([[0.0, 0, 0], [30.0, 0, 0], [60.0, 0, 0], [0.0, 0, 0]])
    neg = negative_mask(worlds, centres, worlds, centres)
    assert not neg[0, 1] and neg[0, 2] and neg[0, 3]   # 30 m: neither; 60 m: negative; other world: negative
    assert not neg.diagonal().any()
    assert (neg == neg.T).all()


def test_batch_places_are_far_apart_within_each_world():
    rng = np.random.default_rng(0)
    # two worlds along a line, a cloud every 5 m
    worlds = np.repeat(["a", "b"], 200)
    centres = np.zeros((400, 3))
    centres[:, 0] = np.tile(np.arange(200) * 5.0, 2)
    bank = rng.normal(size=(400, 8))
    eligible = np.ones(400, bool)
    eligible[:10] = False
    for hard in (0.0, 1.0):
        places = pick_places(worlds, centres, 8, rng, eligible=eligible, bank=bank, hard_fraction=hard)
        assert len(places) == 8 and eligible[places].all()
        assert set(worlds[places]) == {"a", "b"}
        for w in ("a", "b"):
            c = centres[places[worlds[places] == w]]
            d = np.linalg.norm(c[:, None] - c[None], axis=2)
            assert (d[~np.eye(len(c), dtype=bool)] > 50).all()


def test_second_negative_is_far_from_the_anchor_and_its_negatives():
    rng = np.random.default_rng(0)
    worlds = np.array(["a"] * 5 + ["b"])
    centres = np.array([[0.0, 0, 0], [100, 0, 0], [130, 0, 0], [200, 0, 0], [10, 0, 0], [0, 0, 0]])
    neg = negative_mask(worlds, centres, worlds, centres)
    # anchor 0, negatives 1 and 2: cloud 3 (100 m from 1, 70 m from 2) and the other world's 5 are far from all
    for _ in range(20):
        s = second_negative(0, np.array([1, 2]), neg, rng)
        assert s in (3, 5) and neg[0, s] and neg[1, s] and neg[2, s]
    # negatives 1 and 3: only the other world's cloud is far from all (2 is 30 m from 1)
    assert second_negative(0, np.array([1, 3]), neg, rng) == 5
    only_near = np.zeros_like(neg)
    assert second_negative(0, np.array([], dtype=int), only_near, rng) is None


def test_recall_on_a_hand_built_case():
    db_pos = np.c_[np.arange(0, 100, 20.0), np.zeros(5), np.zeros(5)]            # 0, 20, 40, 60, 80 m
    db_desc = np.eye(5, 8)
    q_pos = np.array([[1.0, 0, 0], [41.0, 0, 0], [79.0, 0, 0], [500.0, 0, 0]])
    # query 0 points at its own sub-map; query 1 at sub-map 4 first (wrong), sub-map 2 second; query 2 at
    # sub-map 1 (wrong) then 0 (wrong) then 4; query 3 has no sub-map within 25 m.
    q_desc = np.array([db_desc[0], 0.9 * db_desc[4] + 0.4 * db_desc[2], 0.9 * db_desc[1] + 0.5 * db_desc[0]
                       + 0.3 * db_desc[4], db_desc[3]])
    r = recall_at_k(db_pos, db_desc, q_pos, q_desc, max_k=5)
    assert (r["n_database"], r["n_queries"], r["n_skipped"]) == (5, 3, 1)
    assert r["recall_at_1"] == pytest.approx(100 / 3)
    assert r["curve"][1] == pytest.approx(200 / 3)
    assert r["curve"][2] == pytest.approx(100.0)
    assert r["one_percent_k"] == 1 and r["recall_at_1pct"] == r["recall_at_1"]
    # chance: 2, 3 and 2 of the 5 sub-maps are within 25 m of the answered queries
    assert r["chance_recall_at_1"] == pytest.approx(100 * 7 / 15)
    # per query: ranks 1, 2, 3 of the first true entry; the unanswerable query has none
    assert r["first_true_rank"] == [1, 2, 3, None]
    assert r["answerable"] == [True, True, True, False]
    assert recall_at_k(db_pos, db_desc, q_pos, q_desc, max_k=2)["first_true_rank"] == [1, 2, None, None]
    lo, hi = r["recall_at_1_ci95"]
    assert lo < 100 / 3 < hi and (lo, hi) == pytest.approx(wilson_interval(1, 3))


def test_wilson_interval_against_known_values():
    assert wilson_interval(0, 10) == pytest.approx((0.0, 27.75), abs=0.01)    # the textbook 0 of 10
    lo, hi = wilson_interval(9, 33)
    assert (lo, hi) == pytest.approx((15.06, 44.21), abs=0.01)
    assert wilson_interval(10, 10)[1] == pytest.approx(100.0) and wilson_interval(10, 10)[0] == pytest.approx(72.25, abs=0.01)


def test_recall_with_an_external_ranking_and_bad_input():
    db_pos = np.zeros((3, 3))
    r = recall_at_k(db_pos, None, np.zeros((2, 3)), None, max_k=3, ranking=np.array([[0, 1, 2], [2, 1, 0]]))
    assert r["recall_at_1"] == 100.0
    far = recall_at_k(db_pos, None, np.array([[0, 0, 0], [90.0, 0, 0]]), None, max_k=2,
                      ranking=np.array([[0, 1, 2], [2, 1, 0]]))
    assert far["first_true_rank"] == [1, None]   # the second query's truth is nowhere (nothing within 25 m)
    with pytest.raises(ValueError, match="database"):
        recall_at_k(np.zeros((0, 3)), np.zeros((0, 4)), np.zeros((1, 3)), np.zeros((1, 4)))


def test_recall_refuses_input_that_would_score_plausibly_and_wrongly():
    """Descriptors that do not match the positions (they broadcast), NaN descriptors (an index-order ranking
    that still scores), rankings out of the database, and no answerable query at all (a real-looking 0 %)."""
    db_pos = np.c_[np.arange(0, 100, 20.0), np.zeros(5), np.zeros(5)]
    db_desc, q_pos = np.eye(5, 8), db_pos + 1.0
    for db, q, named in ((db_desc, db_desc[:1], "query_descriptors"), (db_desc[:3], db_desc, "db_descriptors"),
                         (db_desc, np.full((5, 8), np.nan), "NaN"), (db_desc, np.eye(5, 6), "8-d")):
        with pytest.raises(ValueError, match=named):
            recall_at_k(db_pos, db, q_pos, q)
    for ranking, named in ((np.zeros((4, 3), int), "queries = 5"), (np.full((5, 2), 5), "outside"),
                           (np.zeros((5, 2)), "indices")):
        with pytest.raises(ValueError, match=named):
            recall_at_k(db_pos, None, q_pos, None, ranking=ranking)
    with pytest.raises(ValueError, match="none of the 5 queries has a database entry within 25 m"):
        recall_at_k(db_pos, db_desc, q_pos + 1000.0, db_desc)
    with pytest.raises(ValueError, match="query_positions holds NaN"):
        recall_at_k(db_pos, db_desc, np.full((5, 3), np.nan), db_desc)


def test_recall_from_a_ranking_narrower_than_k_reports_the_unknown_recalls_as_none():
    """A ranking of 3 columns on a database of 1000 entries cannot say R@5 or R@1% (K = 10); on a database of 3,
    R@5 is R@3 (the whole database)."""
    rng = np.random.default_rng(0)
    db_pos = np.c_[np.arange(1000) * 60.0, np.zeros(1000), np.zeros(1000)]
    truth = rng.integers(0, 1000, 6)
    ranking = np.c_[truth, rng.integers(0, 1000, (6, 2))]
    ranking[0] = [1 if truth[0] != 1 else 2, 3 if truth[0] != 3 else 4, truth[0]]   # found at rank 3
    r = recall_at_k(db_pos, None, db_pos[truth], None, ranking=ranking)
    assert r["one_percent_k"] == 10 and r["recall_at_5"] is None and r["recall_at_1pct"] is None
    assert len(r["curve"]) == 3 and r["curve"][2] == 100.0 and r["recall_at_1"] == pytest.approx(500 / 6)
    small = recall_at_k(db_pos[:3], None, db_pos[:3], None, ranking=np.array([[2, 1, 0], [1, 0, 2], [2, 0, 1]]))
    assert small["recall_at_5"] == 100.0 and small["recall_at_1"] == pytest.approx(200 / 3)


def test_nearest_breaks_ties_by_row_for_any_k():
    db = np.ones((300, 4), np.float32)
    q = np.ones((1, 4), np.float32)
    for k in (1, 25, 300):
        np.testing.assert_array_equal(nearest(db, q, k)[0][0], np.arange(k))
    db[7] = 2.0
    assert 7 not in nearest(db, q, 299)[0][0] and nearest(db, q, 300)[0][0][-1] == 7


# -------------------------------------------------------------------------------------------- Scan Context


def street(seed: int, n: int = 6000) -> np.ndarray:
    rng = np.random.default_rng(seed)
    ground = np.c_[rng.uniform(-20, 20, (n, 2)), np.full(n, -5.6)]
    walls = []
    for _ in range(6):
        x0, y0, h = rng.uniform(-18, 18), rng.uniform(-18, 18), rng.uniform(3, 12)
        walls.append(np.c_[x0 + rng.uniform(0, 6, 800), np.full(800, y0), rng.uniform(-5.6, -5.6 + h, 800)])
    return np.concatenate([ground] + walls)


def test_scan_context_finds_the_same_place_under_any_yaw():
    places = [street(s) for s in range(6)]
    yaw = 2.0
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    queries = [p @ rot.T for p in places]
    assert rank(queries, places, 1)[:, 0].tolist() == list(range(6))
    sc = scan_context(places[0])
    assert sc.shape == (20, 60) and sc.max() <= 15.0 and sc.min() >= 0.0
    assert distances(sc, sc[None])[0] == pytest.approx(0.0, abs=1e-9)


def test_scan_context_ranks_an_empty_query_nowhere():
    """An empty window compares with nothing: its row is -1 (it counted as a hit on sub-map 0 in database order)."""
    places = [street(s) for s in range(4)]
    ranking = rank([np.zeros((0, 3)), places[2]], places, 3)
    assert ranking[0].tolist() == [-1, -1, -1] and ranking[1, 0] == 2
    assert np.isinf(distances(scan_context(np.zeros((0, 3))), np.stack([scan_context(p) for p in places]))).all()
    pos = np.c_[np.arange(4) * 100.0, np.zeros(4), np.zeros(4)]
    r = recall_at_k(pos, None, pos[[0, 2]], None, max_k=3, ranking=ranking)
    assert r["hit_at_1"] == [False, True] and r["first_true_rank"] == [None, 1]
    with pytest.raises(ValueError, match="at least one cloud"):
        rank([places[0]], [], 3)


# ---------------------------------------------------------------------------------------- the contract


def test_aggregator_input_contract():
    xyz = np.array([[20.0, -20.0, 7.5], [0.0, 10.0, -3.75]], np.float32)
    feat = np.array([[0.5, -0.5, 1.0], [0.0, 0.1, -1.0]], np.float32)
    x = aggregator_input(xyz, feat)
    assert x.dtype == np.float32 and x.shape == (2, 6)
    np.testing.assert_allclose(x[:, :3], [[1, -1, 1], [0, 0.5, -0.5]])
    np.testing.assert_array_equal(x[:, 3:], feat)
    sx, sf = snap_to_map_grid(np.array([[0.01, 0.02, -0.04]]), np.array([[0.05, -0.99, 0.7]]))
    np.testing.assert_allclose(sx, [[0.0, 0.03125, -0.03125]])
    np.testing.assert_allclose(sf, [[0.0666667, -1.0, 0.7333333]], atol=1e-6)


def test_missing_model_is_a_clear_error(tmp_path):
    with pytest.raises(ModelError, match="not found"):
        Aggregator(tmp_path / "nothing.onnx")


# ---------------------------------------------------------------------------------- the shipped models


def golden():
    path = MODELS / "aggregator_golden.json"
    assert path.is_file(), "models/aggregator_golden.json is missing (tools/export/export_aggregator.py)"
    return json.loads(path.read_text())


@pytest.mark.parametrize("name, atol", [("aggregator.onnx", 1e-5), ("aggregator.int8.onnx", 1e-4)])
def test_shipped_models_reproduce_their_golden_descriptors(name, atol):
    g = golden()
    agg = Aggregator(MODELS / name)
    assert agg.sha256 == g[name]["sha256"]
    d = agg.describe(*golden_input(g["input"]["n"], g["input"]["seed"]))
    assert d.shape == (256,) and abs(np.linalg.norm(d) - 1.0) < 1e-4
    np.testing.assert_allclose(d, g[name]["descriptor"], atol=atol)


def test_int8_and_fp32_models_agree_on_real_like_clouds():
    fp32 = Aggregator(default_aggregator_path(int8=False))
    int8 = Aggregator(default_aggregator_path(int8=True))
    for n, seed in ((200, 1), (2500, 2)):
        xyz, feat = golden_input(n, seed)
        assert float(fp32.describe(xyz, feat) @ int8.describe(xyz, feat)) > 0.9999
    with pytest.raises(ValueError, match="empty"):
        int8.describe(np.zeros((0, 3)), np.zeros((0, 3)))
    with pytest.raises(ValueError, match="NaN"):
        int8.describe(np.full((5, 3), np.nan), np.zeros((5, 3)))


def test_features_must_pair_with_the_points_and_fit_the_model():
    """(350, 6) features for 700 points were reshaped into (700, 3) and described; 2 features per point gave a raw
    onnxruntime error."""
    agg = Aggregator(default_aggregator_path(int8=True))
    xyz, feat = golden_input(700, 3)
    assert agg.n_features == 3
    with pytest.raises(ValueError, match=r"features must be \(700, F\)"):
        agg.describe(xyz, feat.reshape(350, 6))
    with pytest.raises(ValueError, match="takes 3 features per point, got 2"):
        agg.describe(xyz, feat[:, :2])
    with pytest.raises(ValueError, match=r"xyz must be \(N, 3\)"):
        agg.describe(xyz.reshape(-1, 6), feat)


def _street(rng, width, n=900):
    """A street along x: a road plane 5.6 m below the box centre and two facades ``width`` m to either side."""
    road = np.c_[rng.uniform(-18, 18, n // 2), rng.uniform(-width, width, n // 2), np.full(n // 2, -5.6)]
    walls = np.c_[rng.uniform(-18, 18, n // 2), rng.choice([-1, 1], n // 2) * width, rng.uniform(-5.6, 3, n // 2)]
    pts = np.r_[road, walls]
    return pts[np.hypot(pts[:, 0], pts[:, 1]) < 19.5]                  # stays inside the box under any yaw


@pytest.mark.parametrize("int8", [False, True])
def test_shipped_model_is_blind_to_the_query_yaw(int8):
    # A VO query comes in the VO's own yaw; the model turns every cloud to its principal axis first, so a street
    # turned about the box centre gives the same descriptor, and a narrower street a different one.
    rng = np.random.default_rng(3)
    xyz = _street(rng, 8.0)
    feat = rng.uniform(-1, 1, (len(xyz), 3)).astype(np.float32)
    agg = Aggregator(default_aggregator_path(int8=int8))
    d0 = agg.describe(xyz, feat)
    for yaw in (0.4, np.pi / 2, 2.5, np.pi, -2.0):
        turned = rotate_crop(xyz, yaw)                                   # the cache's yaw variants, same turn
        assert len(turned) == len(xyz)
        assert float(d0 @ agg.describe(turned, feat)) > 0.9999
    narrow = _street(rng, 3.0)
    assert float(d0 @ agg.describe(narrow, rng.uniform(-1, 1, (len(narrow), 3)).astype(np.float32))) < 0.99


def test_requantize_remakes_the_shipped_int8_file_from_the_fp32_graph(tmp_path):
    """The shipped int8 aggregator is reproducible from the shipped fp32 one (export_aggregator --requantize),
    and the re-quantization rewrites only the int8 lines of the model card's aggregator section."""
    pytest.importorskip("torch")
    pytest.importorskip("onnx")
    import shutil

    import export_aggregator   # tools/export is on sys.path (above)

    for name in ("aggregator.onnx", "MODEL_CARD.md"):
        shutil.copy(MODELS / name, tmp_path / name)
    card = (tmp_path / "MODEL_CARD.md").read_text()
    report = export_aggregator.requantize(tmp_path, [])
    assert report["clouds"] == 3 and report["cosine_fp32_int8_min"] > 0.9999
    made = Aggregator(tmp_path / "aggregator.int8.onnx")
    assert made.sha256 == golden()["aggregator.int8.onnx"]["sha256"]
    remade, shipped = json.loads((tmp_path / "aggregator_golden.json").read_text()), golden()
    assert remade.keys() == shipped.keys() and remade["input"] == shipped["input"]
    for name, atol in (("aggregator.onnx", 1e-5), ("aggregator.int8.onnx", 1e-4)):   # as the golden test: the
        assert remade[name]["sha256"] == shipped[name]["sha256"]           # last float digits follow the CPU
        np.testing.assert_allclose(remade[name]["descriptor"], shipped[name]["descriptor"], atol=atol)
    after = (tmp_path / "MODEL_CARD.md").read_text()
    aggregator_at = card.index("## Aggregator")
    assert after[:aggregator_at] == card[:aggregator_at]   # the GPC's section untouched
    assert f"| `aggregator.int8.onnx` | {made.path.stat().st_size} | `{made.sha256}` |" in after
    assert after.count("\n") == card.count("\n")
    export_aggregator.requantize(tmp_path, [])   # again: the same file, the same card
    assert (tmp_path / "MODEL_CARD.md").read_text() == after
    with pytest.raises(SystemExit, match="aggregator.onnx"):
        export_aggregator.requantize(tmp_path / "nothing", [])


def test_a_checkpoint_made_from_the_shipped_onnx_gives_its_descriptors(tmp_path):
    """export_aggregator --to-checkpoint: a fine-tune can start from the shipped weights (checkpoints are scratch)."""
    torch = pytest.importorskip("torch")
    pytest.importorskip("onnx")
    import export_aggregator
    from aggregator_model import Aggregator as TorchAggregator

    path = export_aggregator.checkpoint_from_onnx(MODELS / "aggregator.onnx", tmp_path / "from_onnx.pt")
    state = torch.load(path, weights_only=False)
    model = TorchAggregator(**state["config"])
    model.load_state_dict(state["model"])
    model.eval()
    xyz, features = golden_input()
    with torch.no_grad():
        mine = model(torch.from_numpy(aggregator_input(xyz, features))[None])[0].numpy()
    shipped = Aggregator(MODELS / "aggregator.onnx").describe(xyz, features)
    assert float(mine @ shipped) > 0.99999
    with pytest.raises(SystemExit, match="do not match"):
        export_aggregator.checkpoint_from_onnx(MODELS / "aggregator.onnx", tmp_path / "x.pt", {"fourier": 4})


def test_a_soup_of_checkpoints_is_their_weight_average_and_refuses_another_architecture(tmp_path):
    """export_aggregator --checkpoint A B: the exported weights are the mean of the runs' weights."""
    torch = pytest.importorskip("torch")
    import export_aggregator
    from aggregator_model import Aggregator as TorchAggregator

    paths = []
    for seed, config in ((0, {"fourier": 6}), (1, {"fourier": 6}), (2, {"fourier": 4})):
        torch.manual_seed(seed)
        model = TorchAggregator(**config)
        paths.append(tmp_path / f"s{seed}.pt")
        torch.save({"model": model.state_dict(), "step": 200, "config": model.config, "args": {"seed": seed}},
                   paths[-1])
    soup = export_aggregator.average_checkpoints(paths[:2])
    a, b = (torch.load(p, weights_only=False)["model"] for p in paths[:2])
    for name, value in soup["model"].items():
        assert torch.allclose(value, (a[name] + b[name]) / 2, atol=1e-7), name
    assert any(not torch.equal(soup["model"][k], a[k]) for k in a)
    assert soup["step"] == 400 and soup["args"] == [{"seed": 0}, {"seed": 1}]
    TorchAggregator(**soup["config"]).load_state_dict(soup["model"])   # loads as one model
    with pytest.raises(SystemExit, match="s2.pt"):
        export_aggregator.average_checkpoints(paths)
