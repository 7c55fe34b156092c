"""The map's route (voloc.route) and the verifier's route gate: fits off the route, or across it, do not count."""

from __future__ import annotations

import numpy as np
import pytest

from voloc.mapfile import Segment
from voloc.route import Route
from voloc.verify import BevVerifier, VerifyConfig

from towns import crop, town  # noqa: E402  (tests/ is on sys.path)


def segments(*rows):
    return [Segment(i, seq, frame, (x, y, 4.0)) for i, (seq, frame, x, y) in enumerate(rows)]


def test_route_joins_consecutive_centres_of_each_sequence_in_frame_order():
    # listed out of order; sequence "b" is far away and has a gap of 60 m
    r = Route.from_segments(segments(("a", 20, 20.0, 0.0), ("a", 0, 0.0, 0.0), ("a", 40, 20.0, 20.0),
                                     ("b", 0, 500.0, 0.0), ("b", 10, 560.0, 0.0)), smooth=1)
    links = {(tuple(a), tuple(b)) for a, b in zip(r.starts, r.ends)}
    assert links == {((0.0, 0.0), (20.0, 0.0)), ((20.0, 0.0), (20.0, 20.0)),   # a: in frame order
                     ((500.0, 0.0), (500.0, 0.0)), ((560.0, 0.0), (560.0, 0.0))}  # b: too far apart, two points
    dist, direction = r.near([[10.0, 3.0], [24.0, 15.0], [-4.0, 3.0], [500.0, 2.0]])
    np.testing.assert_allclose(dist, [3.0, 4.0, 5.0, 2.0])
    np.testing.assert_allclose(direction[:3], [0.0, np.pi / 2, 0.0])
    assert np.isnan(direction[3])                      # a lone key position has no direction
    far, _ = r.near([[300.0, 300.0]], reach_m=10.0)    # nothing within reach: infinitely far
    assert far[0] == np.inf


def test_smoothed_route_follows_a_turn_that_the_chords_cut():
    """A drive along x, a quarter circle of 15 m radius to the left, then along y; key positions every 20 m of
    travel. The chords between them cut the corner by metres, the curve through them stays close."""
    s = np.linspace(0.0, 140.0, 1401)                       # travel, metres
    arc = 15.0 * np.pi / 2
    x = np.where(s < 50, s, np.where(s < 50 + arc, 50 + 15 * np.sin((s - 50) / 15), 65.0))
    y = np.where(s < 50, 0.0, np.where(s < 50 + arc, 15 - 15 * np.cos((s - 50) / 15), 15 + s - 50 - arc))
    drive = np.column_stack([x, y])
    keys = drive[::200]                                      # every 20 m
    rows = [("a", k, float(px), float(py)) for k, (px, py) in enumerate(keys)]
    chords = Route.from_segments(segments(*rows), smooth=1).near(drive)[0].max()
    curve = Route.from_segments(segments(*rows)).near(drive)[0].max()
    assert chords > 2.5 and curve < 1.5 and curve < chords / 2   # measured: 2.62 and 1.20
    assert len(Route.from_segments(segments(*rows))) == 4 * (len(keys) - 1)


def test_route_rejects_unpaired_or_non_finite_links():
    with pytest.raises(ValueError, match="as many"):
        Route([[0, 0], [1, 1]], [[2, 2]])
    with pytest.raises(ValueError, match="finite"):
        Route([[0, np.nan]], [[1, 1]])
    assert len(Route.from_segments([])) == 0


@pytest.mark.parametrize("field,value", [("route_gate_m", -1.0), ("route_gate_m", np.nan),
                                         ("route_heading_deg", 0.0), ("route_heading_deg", 200.0)])
def test_bad_route_settings_name_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        VerifyConfig(**{field: value})


def repeated_block():
    """A town block and its copy 30 m east, in one candidate centred between them at (100, 0): the copies sit
    at x = 85 and 115. The query sees one copy, unturned."""
    rng = np.random.default_rng(7)
    block = crop(town(seed=5), (0.0, 0.0))
    block = block[(np.abs(block[:, 0]) <= 9) & (np.abs(block[:, 1]) <= 18)]
    twin = block.copy()
    twin[:, 0] += 30.0
    candidate = np.concatenate([block, twin])
    candidate[:, 0] -= 15.0
    return block[rng.random(len(block)) < 0.5], candidate


def test_route_gate_keeps_the_copy_the_route_passes_and_its_heading():
    query, candidate = repeated_block()
    v = BevVerifier(VerifyConfig(route_gate_m=6.0, route_heading_deg=30.0))
    spectrum, centre = v.candidate(candidate), (100.0, 0.0, 4.0)
    ungated = v.align(v.query(query, heading=0.0), spectrum, centre)
    for x in (85.0, 115.0):   # whichever copy the route passes (east-west through it) is the fit
        route = Route([[x - 10.0, 0.0]], [[x + 10.0, 0.0]])
        a = v.align(v.query(query, heading=0.0), spectrum, centre, route)
        assert np.hypot(a.position[0] - x, a.position[1]) <= 1.5
        assert abs(np.rad2deg(a.yaw_rad)) <= 5.0
        assert a.score > 0.5                                       # (the box clips each copy on a different side)
        for pk in a.peaks:                                         # every kept fit is on the route
            assert route.near([pk[1:3]])[0][0] <= 6.0
    # a camera looking across the east-west route (heading 90 degrees in its box): the unturned fit is gone,
    # and what is left is turned so that the camera looks along the route
    route = Route([[105.0, 0.0]], [[125.0, 0.0]])
    across = v.align(v.query(query, heading=np.pi / 2), spectrum, centre, route)
    assert abs(np.rad2deg(np.abs((across.yaw_rad + np.pi / 2 + np.pi / 2) % np.pi - np.pi / 2))) <= 30.0 + 1e-6
    assert across.score < ungated.score - 0.2
    # without a heading only the distance gates: the unturned fit on the route's copy stays
    unknown = v.align(v.query(query), spectrum, centre, route)
    assert np.hypot(unknown.position[0] - 115.0, unknown.position[1]) <= 1.5


def test_route_gate_off_the_route_scores_zero_and_no_gate_changes_nothing():
    """A candidate the route passes nowhere near keeps its best fit, at score 0 (one peak: itself)."""
    query, candidate = repeated_block()
    far = Route([[400.0, 400.0]], [[420.0, 400.0]])
    plain = BevVerifier(VerifyConfig(route_gate_m=0.0))   # no gate: the route is ignored
    q, s = plain.query(query, heading=0.0), plain.candidate(candidate)
    ungated = plain.align(q, s, (100.0, 0.0, 4.0))
    assert plain.align(q, s, (100.0, 0.0, 4.0), far) == ungated
    v = BevVerifier(VerifyConfig(route_gate_m=6.0))
    a = v.align(v.query(query, heading=0.0), v.candidate(candidate), (100.0, 0.0, 4.0), far)
    assert a.score == 0.0 and ungated.score > 0.5
    assert (a.position, a.yaw_rad) == (ungated.position, ungated.yaw_rad)
    assert a.peaks == ((0.0, a.position[0], a.position[1], a.yaw_rad),)


def test_route_gate_checks_the_cameras_path_where_the_route_turns():
    """The route runs east to the copy at x = 115 and turns north there; the query's camera came from the west
    and turned left at its box centre. Only the copy at the corner takes the whole path; the heading alone
    (east at the centre) allows both."""
    query, candidate = repeated_block()
    route = Route([[60.0, 0.0], [115.0, 0.0]], [[115.0, 0.0], [115.0, 40.0]])
    path = np.array([[-15.0, 0.0], [-7.0, 0.0], [0.0, 0.0], [0.0, 7.0], [0.0, 15.0]])
    v = BevVerifier(VerifyConfig(route_gate_m=5.0))
    spectrum, centre = v.candidate(candidate), (100.0, 0.0, 4.0)
    heading_only = v.align(v.query(query, heading=0.0), spectrum, centre, route)
    with_path = v.align(v.query(query, heading=0.0, path=path), spectrum, centre, route)
    assert np.hypot(with_path.position[0] - 115.0, with_path.position[1]) <= 1.5
    assert abs(np.rad2deg(with_path.yaw_rad)) <= 5.0
    fits = [pk for pk in heading_only.peaks if abs(np.rad2deg(wrap(pk[3]))) <= 5.0]
    assert any(np.hypot(pk[1] - 85.0, pk[2]) <= 1.5 for pk in fits)    # the other copy passes the heading
    for pk in with_path.peaks:   # every fit kept puts the whole path on the route
        c, s = np.cos(pk[3]), np.sin(pk[3])
        placed = path @ np.array([[c, s], [-s, c]]) + pk[1:3]
        # checked on the grid's yaw and cells: the refined yaw turns the path's far end by up to half a step
        assert route.near(placed)[0].max() <= 5.0 + 0.71 + 15.0 * np.sin(np.deg2rad(5.0))
    with pytest.raises(ValueError, match="path"):
        v.query(query, path=[[0.0, np.nan]])


def wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def test_route_raster_matches_the_direct_distance_and_is_kept():
    r = Route.from_segments(segments(("a", 0, 0.0, 0.0), ("a", 1, 20.0, 0.0), ("a", 2, 33.0, 14.0),
                                     ("a", 3, 35.0, 33.0), ("b", 0, -30.0, 30.0)))
    ok, direction = r.within((10.0, 5.0), 30, 1.0, 4.0)
    i, j = np.meshgrid(np.arange(-30, 31), np.arange(-30, 31), indexing="ij")
    dist, nearest = r.near(np.column_stack([10.0 + i.ravel(), 5.0 + j.ravel()]))
    clear = np.abs(dist - 4.0) > 1e-6                        # cells exactly on the boundary may go either way
    np.testing.assert_array_equal(ok.ravel()[clear], (dist <= 4.0)[clear])
    inside = ok.ravel() & ~np.isnan(nearest)
    np.testing.assert_allclose(direction.ravel()[inside], nearest[inside], atol=1e-6)
    assert ok.sum() > 100
    assert r.within((10.0, 5.0), 30, 1.0, 4.0)[0] is ok       # kept, not recomputed
    with pytest.raises(ValueError):
        ok[0, 0] = True                                      # shared: read-only
