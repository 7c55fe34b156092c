"""The query's free space: the cells its camera saw through, and what they cost a fit that fills them."""

from __future__ import annotations

import numpy as np
import pytest

from voloc.freespace import FREE_CELL_M, free_raster, raster_centres
from voloc.verify import BevVerifier, VerifyConfig


def test_a_ray_frees_the_cells_up_to_its_margin_and_no_further():
    point, camera = np.array([[10.0, 0.25, 0.0]]), np.array([[0.0, 0.25, -4.0]])
    free = free_raster(point, camera, half_m=20.0, cell_m=0.5, margin_m=2.0)
    assert free.shape == (80, 80)
    i, j = np.nonzero(free)
    assert set(j) == {40}                                    # y in [0, 0.5)
    x = (i - 40) * 0.5
    assert x.min() == 0.0 and x.max() == 7.5 and len(i) == 16   # x from the camera to 8 m: 2 m short of 10 m
    low = free_raster(np.array([[10.0, 0.25, -4.0]]), camera)   # rays to the road (below min_z) are not traced
    assert not low.any()
    assert not free_raster(point, np.array([[9.0, 0.25, 0.0]])).any()   # a ray shorter than its margin


def test_raster_centres_are_the_set_cells_in_the_box_frame():
    free = np.zeros((80, 80), bool)
    free[0, 0] = free[40, 41] = True
    np.testing.assert_allclose(raster_centres(free), [[-19.75, -19.75], [0.25, 0.75]])
    with pytest.raises(ValueError, match="square"):
        raster_centres(np.zeros((80, 40), bool))
    with pytest.raises(ValueError, match="pair up"):
        free_raster(np.zeros((3, 3)), np.zeros((2, 3)))


def street():
    """Houses along both sides (y = +-8 m) of a 40 m street, seen from a camera 10 m behind each point."""
    rng = np.random.default_rng(0)
    x = np.arange(-20, 20, 0.25)
    walls = np.vstack([np.column_stack([x, np.full_like(x, s * 8.0), rng.uniform(-3, 3, len(x))]) for s in (-1, 1)])
    cameras = np.column_stack([walls[:, 0] - 10.0, np.zeros(len(walls)), np.full(len(walls), -4.0)])
    trees = np.column_stack([np.repeat(x, 5), np.tile([-2.0, -1.0, 0.0, 1.0, 2.0], len(x)),
                             rng.uniform(-3, 3, 5 * len(x))])
    return walls.astype(np.float32), free_raster(walls, cameras), trees.astype(np.float32)


def test_structure_where_the_camera_saw_through_costs_the_fit():
    """The right stretch's map misses the last 10 m of its houses; a look-alike has all of them but also a row of
    trees down the road, where the query's camera saw through. The overlap alone prefers the look-alike
    (measured: 0.72 against 0.81); the free-space term turns that (0.75 against 0.54)."""
    walls, free, trees = street()
    right, wrong = walls[walls[:, 0] < 10], np.vstack([walls, trees])
    assert free[:, 36:44].sum() > 400 and not free[:, [23, 24, 56]].any()   # the road is free, the houses not
    scores = {}
    for weight in (0.0, VerifyConfig().free_weight):
        v = BevVerifier(VerifyConfig(free_weight=weight))
        q = v.query(walls, free=free)
        scores[weight] = [v.align(q, v.candidate(c)).score for c in (right, wrong)]
    assert scores[0.0][1] > scores[0.0][0] + 0.05
    assert scores[0.2][0] > scores[0.2][1] + 0.15
    v = BevVerifier()
    plain = v.query(walls)                     # no free space known: the overlap alone, as with weight 0
    assert [v.align(plain, v.candidate(c)).score for c in (right, wrong)] == pytest.approx(scores[0.0], abs=1e-6)


def test_free_space_is_read_at_its_own_cell_size():
    """A raster of 1 m cells (40 a side) covers the same box as the default 0.5 m one."""
    walls, free, trees = street()
    coarse = free.reshape(40, 2, 40, 2).any(axis=(1, 3))
    v = BevVerifier()
    wrong = v.candidate(np.vstack([walls, trees]))
    fine_score = v.align(v.query(walls, free=free), wrong).score
    coarse_score = v.align(v.query(walls, free=coarse, free_cell_m=2 * FREE_CELL_M), wrong).score
    assert coarse_score == pytest.approx(fine_score, abs=0.05)
    with pytest.raises(ValueError, match="free_weight"):
        VerifyConfig(free_weight=-0.1)


@pytest.mark.parametrize("field,value", [("cell_m", 0.0), ("cell_m", -0.5), ("cell_m", float("nan")),
                                         ("half_m", float("nan")), ("half_m", -5.0), ("half_m", None),
                                         ("margin_m", -1.0), ("margin_m", float("nan")),
                                         ("min_z_m", float("nan")), ("min_z_m", "-3.5")])
def test_bad_raster_settings_name_the_parameter(field, value):
    """No ZeroDivisionError or numpy shape error, and no silently empty raster (a NaN height drops every ray)."""
    with pytest.raises(ValueError, match=f"free_raster's {field} must"):
        free_raster(np.array([[10.0, 0.0, 0.0]]), np.zeros((1, 3)), **{field: value})


@pytest.mark.parametrize("cell", [0.0, -0.5, float("nan"), float("inf")])
def test_a_raster_is_read_at_a_positive_cell_size_only(cell):
    """A negative cell mirrored the free space through the box centre, zero put it all there, NaN dropped it."""
    free = np.zeros((80, 80), bool)
    free[60:70, 40] = True
    with pytest.raises(ValueError, match="cell_m must"):
        raster_centres(free, cell)
    with pytest.raises(ValueError, match="free_cell_m must"):
        BevVerifier().query(np.zeros((0, 3)), free=free, free_cell_m=cell)


@pytest.mark.parametrize("cell", [0.5, 0.25, 0.1])
def test_a_ray_frees_every_cell_it_runs_along_at_fine_cells_too(cell):
    """Samples at most half a cell apart: a ray along a row of cells frees all of them up to its margin (at 0.1 m
    cells the fixed 0.25 m step freed 32 of the 80); at the default 0.5 m cells the step is 0.25 m as before."""
    free = free_raster(np.array([[10.0, 0.05, 0.0]]), np.array([[0.0, 0.05, 0.0]]), cell_m=cell)
    side = free.shape[0]
    i, j = np.nonzero(free)
    assert set(j) == {side // 2} and sorted(i - side // 2) == list(range(int(np.ceil(8.0 / cell))))
