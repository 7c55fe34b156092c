"""The map's route (voloc.route) and the verifier's route gate: fits off the route, or across it, do not count."""

from __future__ import annotations

import numpy as np
import pytest

from voloc.mapfile import Segment
from voloc.route import DIRECTION_BINS, Route, direction_bin, direction_bits
from voloc.verify import BevVerifier, VerifyConfig

from towns import crop, repeated_block, town  # noqa: E402  (tests/ is on sys.path)


def segments(*rows):
    return [Segment(i, seq, frame, (x, y, 4.0)) for i, (seq, frame, x, y) in enumerate(rows)]


def test_route_joins_consecutive_centres_of_each_sequence_in_frame_order():
    # listed out of order; sequence "b" is far away and has a gap of 60 m
    r = Route.from_segments(segments(("a", 20, 20.0, 0.0), ("a", 0, 0.0, 0.0), ("a", 40, 20.0, 20.0),
                                     ("b", 0, 500.0, 0.0), ("b", 10, 560.0, 0.0)), smooth=1)
    links = {(tuple(a), tuple(b)) for a, b in zip(r.starts, r.ends)}
    assert links == {((0.0, 0.0), (20.0, 0.0)), ((20.0, 0.0), (20.0, 20.0)),   # a: in frame order
                     ((20.0, 20.0), (20.0, 40.0)),                              # and on past its last centre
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
    assert len(Route.from_segments(segments(*rows))) == 4 * (len(keys) - 1) + 1   # + the reach past the end


def test_route_runs_on_past_the_drives_last_centre_only():
    """Key positions at 0, 20, 40 m along x: the drive began on the first and went on for up to 20 m past the
    last (one more step would have cut another sub-map), so the route reaches 60 m and not back before 0."""
    rows = [("a", 0, 0.0, 0.0), ("a", 10, 20.0, 0.0), ("a", 20, 40.0, 0.0)]
    dist, direction = Route.from_segments(segments(*rows)).near([[55.0, 1.0], [65.0, 0.0], [-5.0, 0.0]])
    np.testing.assert_allclose(dist, [1.0, 5.0, 5.0])
    np.testing.assert_allclose(direction[0], 0.0)
    np.testing.assert_allclose(Route.from_segments(segments(*rows), end_reach_m=0.0).near([[55.0, 1.0]])[0],
                               [np.hypot(15.0, 1.0)])
    for bad in (-1.0, np.nan):
        with pytest.raises(ValueError, match="end_reach_m"):
            Route.from_segments(segments(*rows), end_reach_m=bad)


def test_route_gate_keeps_the_drives_last_window_whose_camera_runs_past_the_last_centre():
    """The route's last centre is the copy at x = 115, the drive coming from the west; the query camera's path
    runs 15 m on past its box centre. Only with the reach past the route's end does the copy there keep a fit
    (the gate refused every point of it before: the path's far end lay 15 m beyond the route)."""
    query, candidate = repeated_block()
    rows = [("a", 0, 75.0, 0.0), ("a", 10, 95.0, 0.0), ("a", 20, 115.0, 0.0)]
    path = np.array([[-15.0, 0.0], [-7.0, 0.0], [0.0, 0.0], [7.0, 0.0], [15.0, 0.0]])
    v = BevVerifier(VerifyConfig(route_gate_m=5.0))
    spectrum, centre = v.candidate(candidate), (100.0, 0.0, 4.0)

    def fits_at_the_end(reach):
        a = v.align(v.query(query, heading=0.0, path=path), spectrum, centre,
                    Route.from_segments(segments(*rows), end_reach_m=reach))
        return [pk for pk in a.peaks if np.hypot(pk[1] - 115.0, pk[2]) <= 1.5 and abs(wrap(pk[3])) <= 0.1]

    assert not fits_at_the_end(0.0)
    kept = fits_at_the_end(20.0)
    assert kept and kept[0][0] > 0.5   # measured: 0.6 (the box clips the copy at 115 on its far side)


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


@pytest.mark.parametrize("field,value", [("max_link_m", float("nan")), ("max_link_m", -1.0), ("max_link_m", 0.0),
                                         ("max_link_m", None), ("smooth", -3), ("smooth", 0), ("smooth", 2.7),
                                         ("smooth", float("nan")), ("end_reach_m", float("nan"))])
def test_bad_route_building_settings_name_the_parameter(field, value):
    """A NaN max_link_m chained every gap (here 420 m) into the route; negative or fractional settings passed."""
    rows = [("a", i, 20.0 * i, 0.0) for i in range(4)] + [("a", 9, 500.0, 0.0)]
    with pytest.raises(ValueError, match=f"{field} must"):
        Route.from_segments(segments(*rows), **{field: value})
    assert len(Route.from_segments(segments(*rows), smooth=2.0)) == 3 * 2 + 1 + 1   # 2 pieces a link, reach, point


def test_near_of_no_points_is_empty_and_reach_must_be_a_distance():
    r = Route.from_segments(segments(*[("a", i, 20.0 * i, 0.0) for i in range(4)]))
    for route in (r, Route.from_segments([])):
        for reach in (np.inf, 30.0, 0.0):
            dist, direction = route.near(np.zeros((0, 2)), reach_m=reach)
            assert dist.shape == direction.shape == (0,)
    for reach in (float("nan"), -1.0, None):
        with pytest.raises(ValueError, match="reach_m"):
            r.near([[0.0, 0.0]], reach_m=reach)


def test_route_gate_keeps_the_copy_the_route_passes_and_its_heading():
    """The candidate (box centre at (100, 0)) holds a block at x = 85 and its copy at x = 115."""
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
                                     ("a", 3, 35.0, 33.0), ("b", 0, -15.0, 30.0)))
    ok, bins = r.within((10.0, 5.0), 30, 1.0, 4.0)   # the raster reaches past the route's ends on every side
    i, j = np.meshgrid(np.arange(-30, 31), np.arange(-30, 31), indexing="ij")
    dist, nearest = r.near(np.column_stack([10.0 + i.ravel(), 5.0 + j.ravel()]))
    clear = np.abs(dist - 4.0) > 1e-6                        # cells exactly on the boundary may go either way
    np.testing.assert_array_equal(ok.ravel()[clear], (dist <= 4.0)[clear])
    inside = ok.ravel() & ~np.isnan(nearest)
    bit = np.left_shift(np.uint64(1), direction_bin(nearest[inside]).astype(np.uint64))
    assert np.all(bins.ravel()[inside] & bit)               # the nearest link's direction is among the bits
    assert not np.any(bins.ravel()[~ok.ravel()])            # and cells beyond the distance hold none
    lone = ok.ravel() & np.isnan(nearest)                    # around the lone key position: every direction
    assert lone.any() and np.all(bins.ravel()[lone] == np.uint64((1 << DIRECTION_BINS) - 1))
    assert r.within((10.0, 5.0), 30, 1.0, 4.0)[0] is ok       # kept, not recomputed
    for a in (ok, bins):
        with pytest.raises(ValueError):
            a[0, 0] = 1                                      # shared: read-only


def test_direction_bits_match_either_way_within_the_tolerance():
    bits = direction_bits(np.deg2rad([0.0, 180.0, 100.0]), np.deg2rad(30.0))
    assert bits[0] == bits[1]                                  # a direction and its reverse
    for angle, expect in [(25.0, True), (-25.0, True), (155.0, True), (45.0, False), (90.0, False)]:
        b = np.uint64(1) << np.uint64(direction_bin(np.deg2rad(angle)))
        assert bool(bits[0] & b) == expect, angle
    assert not bits[2] & (np.uint64(1) << np.uint64(direction_bin(0.0)))


def test_route_gate_lets_a_fit_through_where_another_drive_crosses():
    """A route 3.5 m beside the true copy (the next lane) and a second drive crossing the candidate north-south
    right through it: the cells there are nearer the crossing road, but the east-west road is within the gate
    too, so the camera looking east still fits there."""
    query, candidate = repeated_block()
    path = np.column_stack([np.linspace(-15.0, 15.0, 5), np.zeros(5)])
    v = BevVerifier(VerifyConfig(route_gate_m=5.0))
    spectrum, centre = v.candidate(candidate), (100.0, 0.0, 4.0)
    along = Route([[60.0, 3.5]], [[140.0, 3.5]])
    crossing = Route([[60.0, 3.5], [85.0, -40.0]], [[140.0, 3.5], [85.0, 40.0]])
    for route in (along, crossing):
        a = v.align(v.query(query, heading=0.0, path=path), spectrum, centre, route)
        assert np.hypot(a.position[0] - 85.0, a.position[1]) <= 1.5 and a.score > 0.5


def test_route_gate_turns_the_fit_so_the_camera_runs_along_the_route():
    """The camera looks 34 degrees left of its box's x axis; the route runs east, so the allowed fits turn the box
    by about -34 degrees (the camera looking east) or +146 (looking west): the query, cut from an unturned world
    and turned by -34 degrees itself, fits at -34 and the gate keeps it."""
    world = town(seed=5)
    turn = np.deg2rad(-34.0)
    query = crop(world, (0.0, 0.0), turn)    # the box turned by -34 degrees: map = R(-34) box
    v = BevVerifier(VerifyConfig(route_gate_m=5.0, route_heading_deg=30.0))
    spectrum = v.candidate(crop(world, (0.0, 0.0)))
    east = Route([[-40.0, 0.0]], [[40.0, 0.0]])
    a = v.align(v.query(query, heading=np.deg2rad(34.0)), spectrum, (0.0, 0.0, 4.0), east)
    assert abs(np.rad2deg(wrap(a.yaw_rad - turn))) <= 5.0 and np.hypot(*a.position[:2]) <= 1.5
    north = Route([[0.0, -40.0]], [[0.0, 40.0]])   # a route across the camera's heading at the true fit
    b = v.align(v.query(query, heading=np.deg2rad(34.0)), spectrum, (0.0, 0.0, 4.0), north)
    assert abs(np.rad2deg(np.abs((b.yaw_rad + np.deg2rad(34.0) - np.pi / 2 + np.pi / 2) % np.pi - np.pi / 2))) \
        <= 30.0 + 5.0                                      # the fit kept faces north or south (refined yaw: +5)
    assert b.score < a.score


def test_sequence_filter_ignores_a_fit_the_route_gate_refused():
    """A candidate whose fits the gate refused (score 0) is ranked last and lends no support, even where its fit
    sits where the previous window's fit predicts."""
    from voloc.verify import SequenceFilter

    f = SequenceFilter()
    f.rank([((0.8, 0.0, 30.0, 0.0),)])
    order, values, winner = f.rank([((0.3, 50.0, 0.0, 0.0),), ((0.0, 20.0, 0.0, 0.0),)], motion=(20.0, 0.0))
    assert list(order) == [0, 1] and values[1] == -np.inf and winner[1] == (0.0, 20.0, 0.0, 0.0)
    _, values, _ = f.rank([((0.2, 40.0, 0.0, 0.0),), ((0.2, 40.0, 30.0, 0.0),)], motion=(20.0, 0.0))
    assert values[0] == pytest.approx(0.2)                    # where only the refused fit points: no support
    assert values[1] == pytest.approx(0.2 + 0.7 * 0.9 * 0.8)  # where the first window's fit points: support


def test_query_refuses_a_non_finite_heading_or_a_malformed_path():
    query, _ = repeated_block()
    v = BevVerifier()
    for kwargs in ({"heading": float("nan")}, {"heading": 0.0, "path": np.zeros((3, 3))},
                   {"heading": 0.0, "path": [[0.0, np.inf]]}):
        with pytest.raises(ValueError, match="heading|path"):
            v.query(query, **kwargs)
