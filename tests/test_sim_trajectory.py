"""A twin's trajectory: revisits brought to one height (``voloc.sim.trajectory.level_revisits``)."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("scipy")

from voloc.sim.trajectory import (Trajectory, kitti_twin_trajectory, level_revisits, procedural_loop, revisit_conflicts,
                                  revisit_pairs)


def _drifted(traj: Trajectory, metres_per_metre: float) -> Trajectory:
    """The drive with a height error growing along it, as a ground truth's z drifts (attitudes untouched)."""
    poses = traj.map_from_velo.copy()
    poses[:, 2, 3] += metres_per_metre * traj.along_m
    return Trajectory(traj.name, poses, traj.cam_from_velo.copy())


def test_a_drive_whose_revisits_agree_is_left_as_it_is(kitti_root):
    loop = procedural_loop(seed=3, length_m=400.0, laps=1.3)   # hills by place: the revisit is at one height
    pairs = revisit_pairs(loop)
    assert len(pairs) > 50
    assert np.abs(revisit_conflicts(loop, pairs)).max() < 0.05   # frames 4 m apart on a hill: slope, not conflict
    assert level_revisits(loop) is loop
    real = kitti_twin_trajectory(kitti_root / "poses" / "04.txt", "04")   # a straight drive, no revisit
    recorded = kitti_twin_trajectory(kitti_root / "poses" / "04.txt", "04", level=False)
    np.testing.assert_array_equal(real.map_from_velo, recorded.map_from_velo)


def test_drifting_passes_are_brought_to_one_height_and_the_vehicle_follows_its_road():
    loop = procedural_loop(seed=3, length_m=400.0, laps=1.3)
    drifted = _drifted(loop, 0.005)          # 2 m apart when the loop comes round
    pairs = revisit_pairs(drifted)
    assert np.abs(revisit_conflicts(drifted, pairs)).min() > 1.5
    level = level_revisits(drifted)
    assert np.abs(revisit_conflicts(level, pairs)).max() < 0.1
    np.testing.assert_array_equal(level.positions[:, :2], drifted.positions[:, :2])   # only heights move
    # The vehicle follows its road: each pose is pitched by the slope the correction adds to the path there.
    along = drifted.along_m
    added = level.positions[:, 2] - drifted.positions[:, 2]
    inner = slice(5, len(along) - 5)
    path_slope = (added[10:] - added[:-10]) / (along[10:] - along[:-10])      # frames 5 either side
    f0, f1 = drifted.map_from_velo[:, :3, 0], level.map_from_velo[:, :3, 0]
    pitch_added = np.arcsin(f1[:, 2]) - np.arcsin(f0[:, 2])
    assert np.abs(path_slope).max() > 0.001                                    # the correction does climb
    np.testing.assert_allclose(np.degrees(pitch_added[inner]), np.degrees(np.arctan(path_slope)), atol=0.02)
    R1 = level.map_from_velo[:, :3, :3]
    np.testing.assert_allclose(np.einsum("nji,njk->nik", R1, R1), np.broadcast_to(np.eye(3), R1.shape), atol=1e-9)
