"""Geometric verification: a query cut from a hand-built town, turned and shifted, is found again."""

from __future__ import annotations

import numpy as np
import pytest

from voloc.errors import SettingError
from voloc.index import Candidate
from voloc.verify import BevVerifier, SequenceFilter, VerifyConfig, verified_answers

from towns import GROUND, crop, repeated_block, town  # noqa: E402  (tests/ is on sys.path, as for loopback)


def test_align_recovers_shift_and_yaw_of_a_turned_sparse_query():
    world = town()
    rng = np.random.default_rng(1)
    truth_xy, yaw = np.array([7.0, -4.0]), np.deg2rad(130.0)
    query = crop(world, truth_xy, yaw)
    query = query[rng.random(len(query)) < 0.3]                                   # sparse, like a VO cloud
    query[:, :2] += rng.normal(0, 0.2, (len(query), 2)).astype(np.float32)       # and noisy
    v = BevVerifier()
    a = v.align(v.query(query), v.candidate(crop(world, (0.0, 0.0))), centre=(0.0, 0.0, 3.9))
    assert np.hypot(a.position[0] - truth_xy[0], a.position[1] - truth_xy[1]) <= 1.5
    assert a.position[2] == pytest.approx(3.9)
    assert abs((np.rad2deg(a.yaw_rad) - 130.0 + 180) % 360 - 180) <= 5.0
    assert a.score > 0.4   # ~3/4 of the query box lies inside the candidate's (the rest cannot match), less
    #                        the mean overlap of all placements


@pytest.mark.parametrize("yaw_step,margin", [(10.0, 0.1), (5.0, 0.2)])
def test_rerank_puts_the_true_place_first_among_distractors(yaw_step, margin):
    """The true place wins by a margin: at the default 10-degree steps the query's -75 degrees lies between two
    steps (measured: 0.58 against 0.43 for the runner-up), at 5 degrees on one (0.2 and more)."""
    world = town(seed=2)
    rng = np.random.default_rng(3)
    centres = [(x, y) for x in (-80.0, -40.0, 0.0, 40.0, 80.0) for y in (-60.0, 0.0, 60.0)]
    truth = 7  # (0, 0)
    query = crop(world, np.array(centres[truth]) + [5.0, 3.0], np.deg2rad(-75.0))
    query = query[rng.random(len(query)) < 0.25]
    order = rng.permutation(len(centres))                  # the descriptor's (here random) ranking
    cands = [Candidate(i, i, (*centres[i], 4.0), 1.0 - 0.01 * k) for k, i in enumerate(order)]
    ranked = BevVerifier(VerifyConfig(yaw_step_deg=yaw_step, descriptor_weight=0)).rerank(   # the fit alone
        query, cands, lambda row: crop(world, centres[row]))
    assert ranked[0][0].row == truth
    assert ranked[0][1].score > ranked[1][1].score + margin
    best = ranked[0][1].position
    assert np.hypot(best[0] - 5.0, best[1] - 3.0) <= 1.5
    scores = [a.score for _, a in ranked]
    assert scores == sorted(scores, reverse=True)


def _town_candidates(rng, cosine=None):
    """A sparse turned query of a town and its 15 sub-map candidates (descriptor cosines ``cosine``, else 0.5)."""
    world = town(seed=2)
    centres = [(x, y) for x in (-80.0, -40.0, 0.0, 40.0, 80.0) for y in (-60.0, 0.0, 60.0)]
    query = crop(world, np.array(centres[7]) + [5.0, 3.0], np.deg2rad(-75.0))
    query = query[rng.random(len(query)) < 0.25]
    cosine = np.full(len(centres), 0.5) if cosine is None else cosine(len(centres))
    cands = [Candidate(i, i, (*centres[i], 4.0), float(cosine[i])) for i in rng.permutation(len(centres))]
    return query, cands, lambda row: crop(world, centres[row])


def test_a_descriptor_weight_breaks_near_ties_of_the_fit_by_the_descriptor():
    """VerifyConfig.descriptor_weight: the same candidates and fits, ranked by score + w x cosine."""
    rng = np.random.default_rng(3)
    query, cands, points = _town_candidates(rng, lambda n: rng.uniform(0.0, 1.0, n))
    plain = BevVerifier(VerifyConfig(screen_k=0, descriptor_weight=0)).rerank(query, cands, points)
    for w in (0.0, 0.2, 5.0):
        ranked = BevVerifier(VerifyConfig(screen_k=0, descriptor_weight=w)).rerank(query, cands, points)
        fused = [a.score + w * c.score for c, a in ranked]
        assert fused == sorted(fused, reverse=True)
        assert {c.row: a.score for c, a in ranked} == {c.row: a.score for c, a in plain}   # the same fits
    assert [c.row for c, _ in BevVerifier(VerifyConfig(screen_k=0, descriptor_weight=0.0)).rerank(
        query, cands, points)] == [c.row for c, _ in plain]
    heavy = BevVerifier(VerifyConfig(screen_k=0, descriptor_weight=5.0)).rerank(query, cands, points)
    assert [c.row for c, _ in heavy] != [c.row for c, _ in plain]   # the weight does re-order
    assert VerifyConfig().descriptor_weight == 0.2   # on by default since session 21


def test_a_shift_weight_prefers_fits_that_keep_the_query_near_the_candidates_centre():
    """VerifyConfig.shift_weight: the same fits, ranked by score - s x |shift| / max_shift_m (opt-in)."""
    query, cands, points = _town_candidates(np.random.default_rng(5))
    plain = BevVerifier(VerifyConfig(screen_k=0, descriptor_weight=0)).rerank(query, cands, points)
    assert VerifyConfig().shift_weight == 0.0
    for s in (0.1, 3.0):
        ranked = BevVerifier(VerifyConfig(screen_k=0, descriptor_weight=0, shift_weight=s)).rerank(query, cands, points)
        fused = [a.score - s * np.hypot(*a.shift) / 22.0 for _, a in ranked]
        assert fused == sorted(fused, reverse=True)
        assert {c.row: a for c, a in ranked} == {c.row: a for c, a in plain}   # the same fits
    heavy = BevVerifier(VerifyConfig(screen_k=0, descriptor_weight=0, shift_weight=3.0)).rerank(query, cands, points)
    assert [c.row for c, _ in heavy] != [c.row for c, _ in plain]
    assert np.hypot(*heavy[0][1].shift) <= min(np.hypot(*a.shift) for _, a in plain[:3])


def test_road_alone_is_not_structure():
    """Points below min_z (the road) are ignored: a flat query scores 0 everywhere instead of matching all."""
    rng = np.random.default_rng(4)
    flat = np.column_stack([rng.uniform(-20, 20, (3000, 2)), np.full(3000, GROUND)]).astype(np.float32)
    v = BevVerifier()
    a = v.align(v.query(flat), v.candidate(crop(town(), (0.0, 0.0))))
    assert a.score == 0.0


@pytest.mark.parametrize("field,value", [("cell_m", 0.0), ("yaw_step_deg", -5.0), ("max_shift_m", float("nan")),
                                         ("top_k", 2.5), ("dilate_cells", -1), ("screen_k", -1),
                                         ("screen_cell_m", 0.0), ("screen_yaw_step_deg", float("inf")),
                                         ("descriptor_weight", -0.1), ("descriptor_weight", float("nan")),
                                         ("shift_weight", -1.0), ("shift_weight", float("inf")),
                                         ("min_z_m", float("nan")), ("min_z_m", None), ("top_k", float("inf")),
                                         ("top_k", float("nan")), ("screen_k", None), ("peaks", float("inf")),
                                         ("peaks", True), ("dilate_cells", None), ("dilate_cells", 1.5),
                                         ("route_heading_deg", "30"), ("route_heading_deg", float("nan")),
                                         ("route_gate_m", None), ("free_weight", float("inf")), ("cell_m", "1"),
                                         ("box_half_m", float("nan")), ("max_shift_m", "22"),
                                         ("yaw_step_deg", 7.0), ("yaw_step_deg", 25.0), ("yaw_step_deg", 720.0),
                                         ("screen_yaw_step_deg", 25.0), ("screen_yaw_step_deg", 360.0 / 7 + 1e-6)])
def test_bad_config_names_the_field(field, value):
    with pytest.raises(SettingError, match=f"VerifyConfig.{field} must"):   # a ValueError too
        VerifyConfig(**{field: value})


def test_yaw_steps_that_go_round_evenly_and_whole_counts_are_accepted():
    """A step that divides 360 gives 360 / step equally spaced yaws (the step from the last back to 0 one of them);
    a count given as a whole float is that integer (it slices the shortlist)."""
    for step in (5.0, 7.5, 10.0, 15.0, 22.5, 360.0 / 7):
        yaws = np.rad2deg(BevVerifier(VerifyConfig(yaw_step_deg=step, screen_k=0)).yaws)
        assert len(yaws) == round(360 / step)
        np.testing.assert_allclose(np.diff(np.append(yaws, 360.0)), step)
    config = VerifyConfig(top_k=3.0, screen_k=np.int64(0), peaks=2.0, dilate_cells=1.0)
    assert (config.top_k, config.screen_k, config.peaks, config.dilate_cells) == (3, 0, 2, 1)
    assert all(type(v) is int for v in (config.top_k, config.screen_k, config.peaks, config.dilate_cells))
    world = town()
    hits = [Candidate(i, i, (40.0 * i, 0.0, 4.0), 1.0) for i in range(5)]
    ranked, rest = BevVerifier(config).verify(crop(world, (0.0, 0.0)), hits, lambda row: crop(world, (40.0 * row, 0.0)))
    assert len(ranked) == 3 and len(rest) == 2 and ranked[0][0].row == 0


def test_a_fit_with_nothing_to_align_aligns_nothing():
    """A query with nothing above min_z (road, kerbs, cars), or a structured query on a candidate with nothing
    above it (an open field), has no fit: no placement beats the mean one. It aligns nothing (not the corner of
    the shifts, -22 m in x and y, that the argmax of a flat volume picks): score 0, the candidate's centre,
    and its answer entry has no aligned position, so a client reads it as unverified."""
    from voloc.client import Match

    rng = np.random.default_rng(5)
    low = np.column_stack([rng.uniform(-15, 15, (3000, 2)), rng.uniform(-4.2, -3.6, 3000)]).astype(np.float32)
    world = crop(town(), (0.0, 0.0))
    v = BevVerifier(VerifyConfig(screen_k=0))
    centre = (100.0, 200.0, 4.0)
    for query, candidate in ((low, world), (world, low), (low, low), (np.zeros((0, 3)), world)):
        a = v.align(v.query(query), v.candidate(candidate), centre)
        assert not a.aligned and a.score == 0.0
        assert a.position == centre and a.shift == (0.0, 0.0) and a.yaw_rad == 0.0
        assert a.peaks == ((0.0, 100.0, 200.0, 0.0),)    # no hypothesis for the SequenceFilter
    cands = [Candidate(7, 0, centre, 0.9), Candidate(8, 1, (300.0, 200.0, 4.0), 0.8)]
    points = {0: world, 1: low}
    ranked, rest = v.verify(world, cands, points.__getitem__)   # the first fits; the second has nothing to fit
    assert [c.row for c, _ in ranked] == [0, 1] and ranked[0][1].aligned and not ranked[1][1].aligned
    answers = verified_answers(ranked, rest)
    assert answers[0]["aligned_position"] == pytest.approx([100.0, 200.0, 4.0], abs=1.5)
    assert answers[0]["verify_score"] > 0.5 and answers[0]["aligned_peaks"]
    assert (answers[1]["aligned_position"], answers[1]["aligned_yaw"], answers[1]["aligned_peaks"],
            answers[1]["verify_score"]) == (None, None, [], 0.0)
    match = Match.from_dict(answers[1])
    assert match.aligned_position is None and match.aligned_yaw is None and match.aligned_peaks == ()
    for c, a in v.verify(low, cands, points.__getitem__)[0]:    # a flat query: nothing anywhere
        assert not a.aligned
    order, values, winner = SequenceFilter().rank([a.peaks for _, a in v.rerank(low, cands, points.__getitem__)])
    assert list(order) == [0, 1] and (values == -np.inf).all() and winner[0] == (0.0, 100.0, 200.0, 0.0)


@pytest.mark.parametrize("field,value", [("position_tol_m", float("nan")), ("yaw_tol_deg", float("nan")),
                                         ("position_tol_m", float("inf")), ("yaw_tol_deg", "15"),
                                         ("tol_growth", float("nan")), ("tol_growth", float("inf")),
                                         ("memory", float("inf")), ("memory", float("nan")), ("memory", 2.5),
                                         ("decay", float("nan")), ("gamma", float("nan")), ("gamma", None)])
def test_sequence_filter_refuses_non_finite_settings(field, value):
    """A NaN tolerance would agree with nothing and turn the filter off silently; an infinite memory raised an
    OverflowError."""
    with pytest.raises(SettingError, match=field):
        SequenceFilter(**{field: value})


def test_bad_cloud_shape_is_a_clear_error():
    with pytest.raises(ValueError, match="query cloud must be") as info:
        BevVerifier().query(np.zeros((10, 2)))
    assert not isinstance(info.value, SettingError)   # bad data, not a setting out of range


@pytest.mark.parametrize("cell,shift,dilate", [(1.0, 22.0, 1), (1.0, 22.0, 0), (1.0, 2.6, 2), (0.5, 10.0, 1),
                                                 (0.25, 4.0, 2), (2.0, 30.0, 1)])
def test_fft_overlap_equals_the_direct_count_at_every_shift(cell, shift, dilate):
    """No wrap-around: the FFT's overlap at every shift, the extreme ones included, equals a direct count of the
    query's cells that land on the candidate's dilated cells, for clouds that fill the box to its corners and a
    query turned by 45 degrees (its corners then reach box_half * sqrt(2))."""
    rng = np.random.default_rng(int(cell * 100 + shift + dilate))
    v = BevVerifier(VerifyConfig(cell_m=cell, max_shift_m=shift, dilate_cells=dilate))

    def cloud(n):
        xy = rng.uniform(-20, 20, (n, 2))
        xy[:4] = [[-20, -20], [-20, 19.99], [19.99, -20], [19.99, 19.99]]   # the corners, where a wrap would land
        return np.column_stack([xy, np.zeros(n)]).astype(np.float32)

    q, m = cloud(150), cloud(400)
    r, y = v.radius, int(np.argmin(np.abs(v.yaws - np.pi / 4)))      # at 45 degrees the corners reach 28.3 m
    dilated = v.candidate(m)[0]   # (with the free-space term) the dilated grid's, then the raw grid's
    fft = v._crop(np.fft.irfft2(v.query(q).spectra[y:y + 1] * dilated[None], s=(v.n, v.n)))[0]
    c, s = np.cos(v.yaws[y]), np.sin(v.yaws[y])
    turned = q[:, :2] @ np.array([[c, s], [-s, c]], np.float32)
    qc = np.unique(np.floor(turned / cell).astype(int), axis=0)
    mc = np.unique(np.floor(m[:, :2] / cell).astype(int), axis=0)
    grown = {(a + i, b + j) for a, b in mc for i in range(-dilate, dilate + 1) for j in range(-dilate, dilate + 1)}
    direct = np.array([[sum((a + dx, b + dy) in grown for a, b in qc) for dy in range(-r, r + 1)]
                       for dx in range(-r, r + 1)])
    np.testing.assert_allclose(fft, direct, atol=1e-2)


def test_query_points_beyond_the_grid_are_ignored():
    """A query cloud from the wire may reach beyond any box (here 35-85 m out); those points neither wrap around
    the grid nor dilute the score."""
    world = town(seed=8)
    v = BevVerifier()
    query = crop(world, (3.0, 2.0))
    far = np.column_stack([np.random.default_rng(9).uniform(25, 60, (500, 2)), np.zeros(500)]).astype(np.float32)
    candidate = v.candidate(crop(world, (0.0, 0.0)))
    a = v.align(v.query(query), candidate)
    b = v.align(v.query(np.vstack([query, far])), candidate)
    assert a == b


def test_verified_ranking_through_a_map_file(tmp_path):
    """eval-recall's path: a .vlmap of town crops whose descriptors rank the true place third; verification of
    the top 5 brings it first and aligns the query to it; entries beyond the top 5 keep the descriptor's order."""
    from voloc.mapfile import Segment, write_map
    from voloc.recall import recall_at_k
    from voloc.recallcli import verified_ranking

    world = town(seed=5)
    rng = np.random.default_rng(6)
    centres = [(40.0 * i - 100.0, 0.0) for i in range(6)]
    segments = [Segment(id=i, sequence="t", frame=i, center=(*c, 4.0)) for i, c in enumerate(centres)]
    points = [np.column_stack([crop(world, c), np.zeros((len(crop(world, c)), 3), np.float32)]) for c in centres]
    q_desc = np.eye(8, dtype=np.float32)[0]
    desc = np.stack([np.eye(8)[k] * 0.2 + q_desc * w for k, w in zip(range(1, 7), (0.9, 0.8, 0.7, 0.3, 0.2, 0.1))])
    desc = (desc / np.linalg.norm(desc, axis=1, keepdims=True)).astype(np.float32)   # row 0 best, row 5 worst
    write_map(tmp_path / "t.vlmap", segments, points, desc, map_id="t")
    truth = np.array([[centres[2][0] + 4.0, -2.0, 4.0]])   # 2 m beside the route (the centres, y = 0)
    query = crop(world, truth[0, :2], np.deg2rad(200.0))
    query = query[rng.random(len(query)) < 0.3]
    plain = VerifyConfig(top_k=5, screen_k=0)   # no screen: all 6 would be screened (the test below)
    ranking, alignments, ms = verified_ranking(tmp_path / "t.vlmap", [query], q_desc[None], plain)
    aligned = np.array([a[0].position for a in alignments])
    yaws = np.array([a[0].yaw_rad for a in alignments])
    assert ranking.shape == (1, 6) and sorted(ranking[0]) == list(range(6)) and ranking[0, 5] == 5
    assert ranking[0, 0] == 2 and ms.shape == (1,)
    assert np.hypot(*(aligned[0, :2] - truth[0, :2])) <= 1.5
    assert abs((np.rad2deg(yaws[0]) - 200.0 + 180) % 360 - 180) <= 5.0
    plain = recall_at_k(np.array([s.center for s in segments]), desc, truth, q_desc[None], radius_m=10.0)
    ours = recall_at_k(np.array([s.center for s in segments]), None, truth, None, ranking=ranking, radius_m=10.0)
    assert plain["recall_at_1"] == 0.0 and ours["recall_at_1"] == 100.0


def test_sequence_filter_prefers_hypotheses_that_agree_with_the_last_window():
    from voloc.verify import SequenceFilter

    f = SequenceFilter(gamma=0.5, position_tol_m=5.0, yaw_tol_deg=15.0)
    yaw = np.pi / 2   # the query box frame is turned 90 degrees to the map: box +x is map +y
    first = f.update([(0.0, 0.0), (100.0, 0.0)], [yaw, yaw], [0.5, 0.6], motion=None)
    np.testing.assert_allclose(first, [0.5, 0.6])                      # nothing to agree with yet
    # the VO moved the box 20 m along its +x, i.e. map +y: (0, 20) continues hypothesis 0; (100, 0) again is
    # where hypothesis 1 would have been without moving; (3, 21) at the wrong yaw agrees with nothing
    values = f.update([(0.0, 20.0), (100.0, 0.0), (3.0, 21.0)], [yaw, yaw, 0.0], [0.4, 0.55, 0.5], motion=(20, 0))
    np.testing.assert_allclose(values, [0.4 + 0.5 * 0.5, 0.55, 0.5])
    assert int(np.argmax(values)) == 0
    f.reset()
    np.testing.assert_allclose(f.update([(0.0, 40.0)], [yaw], [0.3], motion=(20, 0)), [0.3])
    with pytest.raises(ValueError, match="gamma"):
        SequenceFilter(gamma=1.0)
    with pytest.raises(ValueError, match="tolerances"):
        SequenceFilter(position_tol_m=0.0)


def test_yaw_is_refined_between_the_grid_steps():
    """Over random turns and shifts of sparse queries, the refined yaw is closer to the truth than even the nearest
    5-degree step could be, with the default 10-degree steps (measured on these 20 towns: median 0.92 degrees,
    against 1.35 for the nearest 5-degree step and 2.37 for the nearest 10-degree one; at 5-degree steps 0.66)."""
    rng = np.random.default_rng(0)
    v = BevVerifier()
    refined, nearest_step = [], []
    for k in range(20):
        world = town(seed=100 + k)
        turn, shift = rng.uniform(0, 360), rng.uniform(-6, 6, 2)
        q = crop(world, shift, np.deg2rad(turn))
        a = v.align(v.query(q[rng.random(len(q)) < 0.3]), v.candidate(crop(world, (0.0, 0.0))))
        refined.append(abs((np.rad2deg(a.yaw_rad) - turn + 180) % 360 - 180))
        nearest_step.append(abs((round(turn / 5) * 5 - turn + 180) % 360 - 180))
    assert np.median(refined) < 1.0 and np.median(refined) < np.median(nearest_step)


def test_peaks_are_distinct_fits_and_include_a_repeated_block():
    """A town block copied 30 m away: one candidate holds both copies, the best fit is one of them and the other
    is among the alignment's peaks (a grid of streets repeats itself like this)."""
    query, candidate = repeated_block()   # the copies at x = -15 and +15 of the box centre; the query sees one
    v = BevVerifier(VerifyConfig(peaks=4))
    a = v.align(v.query(query), v.candidate(candidate), centre=(100.0, 0.0, 4.0))
    assert 1 < len(a.peaks) <= 4
    assert a.peaks[0] == (a.score, a.position[0], a.position[1], a.yaw_rad)
    xy = np.array([pk[1:3] for pk in a.peaks])
    for x in (85.0, 115.0):   # both copies are fits, unturned
        fits = [pk for pk in a.peaks if np.hypot(pk[1] - x, pk[2]) <= 1.5 and abs(np.rad2deg(wrap(pk[3]))) <= 5.0]
        assert fits and fits[0][0] > 0.5
    for i in range(len(a.peaks)):   # no two peaks are one: 4 m or 15 degrees apart on the grid's steps, so at
        for j in range(i):          # least 10 degrees once each yaw is refined by up to half a 5-degree step
            assert (np.hypot(*(xy[i] - xy[j])) >= 4.0
                    or abs(np.rad2deg(wrap(a.peaks[i][3] - a.peaks[j][3]))) >= 10.0)
    scores = [pk[0] for pk in a.peaks]
    assert scores == sorted(scores, reverse=True)
    with pytest.raises(ValueError, match="peaks"):
        VerifyConfig(peaks=0)


def wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def test_sequence_filter_remembers_past_a_window_that_missed():
    """Window 2's right fit is missing (a wrong one wins there); window 3's right fit still gets support from window
    1, two windows back, with the VO's travel summed over both steps."""
    from voloc.verify import SequenceFilter

    f = SequenceFilter(gamma=0.5, position_tol_m=5.0, memory=3, decay=0.8, tol_growth=0.3)
    f.update([(0.0, 0.0)], [0.0], [0.6])                                   # right: the box at the map origin
    f.update([(500.0, 0.0)], [1.0], [0.7], motion=(20.0, 0.0))             # only a wrong fit
    values = f.update([(40.0, 1.0), (300.0, 0.0)], [0.0, 0.0], [0.5, 0.6], motion=(20.0, 0.0))
    np.testing.assert_allclose(values, [0.5 + 0.5 * 0.8 * 0.6, 0.6])       # one window older: decay once
    g = SequenceFilter(memory=1)                                           # the previous window only: no help
    g.update([(0.0, 0.0)], [0.0], [0.6])
    g.update([(500.0, 0.0)], [1.0], [0.7], motion=(20.0, 0.0))
    np.testing.assert_allclose(g.update([(40.0, 1.0)], [0.0], [0.5], motion=(20.0, 0.0)), [0.5])
    with pytest.raises(ValueError, match="memory"):
        SequenceFilter(memory=0)


def test_sequence_filter_rank_picks_a_candidates_second_peak():
    """``rank`` weighs every peak: a candidate whose second fit continues the last window's wins with that fit."""
    from voloc.verify import SequenceFilter

    f = SequenceFilter(gamma=0.7)
    f.rank([((0.6, 0.0, 0.0, 0.0),)])
    a = ((0.70, 300.0, 0.0, 0.0),)                                 # the best single fit, elsewhere
    b = ((0.65, 200.0, 0.0, 0.0), (0.5, 20.0, 0.5, 0.0))           # its second fit continues the last window
    order, values, winner = f.rank([a, b], motion=(20.0, 0.0))
    assert list(order) == [1, 0]
    np.testing.assert_allclose(values, [0.70, 0.5 + 0.7 * 0.6])
    assert winner[1] == (0.5, 20.0, 0.5, 0.0) and winner[0] == (0.70, 300.0, 0.0, 0.0)


def test_candidate_spectra_are_made_once_and_the_least_recently_used_go():
    from voloc.verify import CandidateSpectra

    world, reads = town(seed=3), []
    centres = {0: (0.0, 0.0), 1: (40.0, 0.0), 2: (0.0, 40.0)}

    def points(row):
        reads.append(row)
        return crop(world, centres[row])

    v = BevVerifier()
    cache = CandidateSpectra(v, points, size=2)
    np.testing.assert_array_equal(cache(0), v.candidate(crop(world, centres[0])))
    cache(1), cache(0), cache(2)          # 1 is now the least recently used of the two kept: it goes
    cache(0), cache(1)
    assert reads == [0, 1, 2, 1] and (cache.hits, cache.misses) == (2, 4)
    cands = [Candidate(i, i, (*centres[i], 4.0), 1.0) for i in (2, 0, 1)]
    query = crop(world, (40.0, 0.0), 0.5)
    assert ([(c.row, a) for c, a in v.rerank(query, cands, points, spectra=cache)]
            == [(c.row, a) for c, a in v.rerank(query, cands, points)])
    with pytest.raises(ValueError, match="size"):
        CandidateSpectra(v, points, size=0)


def test_the_screen_finds_the_true_place_the_descriptor_ranked_last():
    """A shortlist of 15 town crops with the true place last: verifying the descriptor's top 3 cannot find it;
    screening all 15 at 1.5 m and 15 degrees and verifying the screen's best 3 puts it first, aligned as the full
    verification would. Every candidate comes back once: the verified ones, then the screened-out ones, then
    those beyond the screen."""
    world = town(seed=2)
    rng = np.random.default_rng(3)
    centres = [(x, y) for x in (-80.0, -40.0, 0.0, 40.0, 80.0) for y in (-60.0, 0.0, 60.0)]
    truth = 7
    query = crop(world, np.array(centres[truth]) + [5.0, 3.0], np.deg2rad(-75.0))
    query = query[rng.random(len(query)) < 0.25]
    order = [i for i in rng.permutation(len(centres)) if i != truth] + [truth]
    hits = [Candidate(i, i, (*centres[i], 4.0), 1.0 - 0.01 * k) for k, i in enumerate(order)]
    points = lambda row: crop(world, centres[row])   # noqa: E731

    plain = BevVerifier(VerifyConfig(top_k=3, screen_k=0))
    assert plain.screener is None
    ranked, rest = plain.verify(query, hits, points)
    assert truth not in [c.row for c, _ in ranked] and [c.row for c in rest] == order[3:]

    screened = BevVerifier(VerifyConfig(top_k=3, screen_k=12))
    assert screened.config.depth == 12 and screened.screener.config.cell_m == 1.5
    hits = hits[-12:]                                          # the true place last of the 12 screened
    hits = hits + [Candidate(r, r, (0.0, 0.0, 4.0), 0.0) for r in (100, 101)]   # beyond the screen
    ranked, rest = screened.verify(query, hits, points)
    assert len(ranked) == 3 and ranked[0][0].row == truth
    assert [c.row for c in rest][-2:] == [100, 101]
    assert sorted(c.row for c in [c for c, _ in ranked] + rest) == sorted(c.row for c in hits)
    full = BevVerifier(VerifyConfig(top_k=3, screen_k=0)).rerank(query, [hits[11]], points)[0][1]
    assert ranked[0][1] == full
    assert np.hypot(full.position[0] - 5.0, full.position[1] - 3.0) <= 1.5
