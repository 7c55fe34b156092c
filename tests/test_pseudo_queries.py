"""Pseudo query clouds cast from a twin's world (tools/export/make_pseudo_queries.py): geometry and contract."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("embreex")

from voloc.qpc import QPCConfig, window_starts
from voloc.sim import world as W
from voloc.sim.render import Renderer
from voloc.sim.trajectory import kitti_camera, procedural_loop
from voloc.sim.world import build_world

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools" / "export"))

import make_pseudo_queries as mpq  # noqa: E402


@pytest.fixture(scope="module")
def loop():
    return procedural_loop(seed=5, length_m=300.0, laps=1.0)


@pytest.fixture(scope="module")
def world(loop):
    return build_world(5, loop)


def _camera(loop, i):
    return loop.map_from_velo[i] @ np.linalg.inv(loop.cam_from_velo)


def test_noiseless_points_lie_on_surfaces_in_view(loop, world):
    renderer = Renderer(world, threads=1)
    P0, size = kitti_camera("04")
    K = P0[:, :3]
    cam = _camera(loop, 40)
    pts = mpq.cast_window(renderer, cam[None], K, size, 20, np.random.default_rng(0), 40.0, 0.0)
    assert len(pts) > 100
    local = (pts - cam[:3, 3]) @ cam[:3, :3]            # camera frame: x right, y down, z forward
    assert local[:, 2].min() > 0
    uv = local[:, :2] / local[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2]
    assert (uv >= -1).all() and (uv <= np.array(size) + 1).all()
    rng_m = np.linalg.norm(pts - cam[:3, 3], axis=1)
    assert rng_m.max() < 40.0 and rng_m.min() > 1.0
    # Cast again towards each point: the first surface is at the point's distance (it is a visible hit).
    dirs = (pts - cam[:3, 3]) / rng_m[:, None]
    t, prim = renderer.cast(np.broadcast_to(cam[:3, 3], dirs.shape), dirs)
    assert (prim >= 0).all()
    np.testing.assert_allclose(t, rng_m, atol=2e-3)


def test_materials_are_kept_by_their_probability(loop, world, monkeypatch):
    renderer = Renderer(world, threads=1)
    P0, size = kitti_camera("04")
    cam = _camera(loop, 40)
    keep = np.zeros(12, np.float32)
    keep[W.GROUND] = 1.0
    monkeypatch.setattr(mpq, "KEEP", keep)
    pts = mpq.cast_window(renderer, cam[None], P0[:, :3], size, 20, np.random.default_rng(1), 40.0, 0.0)
    dirs = pts - cam[:3, 3]
    _, prim = renderer.cast(np.broadcast_to(cam[:3, 3], dirs.shape), dirs / np.linalg.norm(dirs, axis=1)[:, None])
    assert len(pts) > 50 and set(np.unique(world.material[prim])) == {W.GROUND}


def test_depth_noise_grows_with_the_square_of_the_distance(loop, world):
    renderer = Renderer(world, threads=1)
    P0, size = kitti_camera("04")
    cam = _camera(loop, 40)
    args = (renderer, cam[None], P0[:, :3], size, 10)
    exact = mpq.cast_window(*args, np.random.default_rng(2), 40.0, 0.0)
    noisy = mpq.cast_window(*args, np.random.default_rng(2), 40.0, 0.01)
    assert exact.shape == noisy.shape  # same rays and the same kept hits: only the depths differ
    d = np.linalg.norm(exact - cam[:3, 3], axis=1)
    err = np.linalg.norm(noisy - exact, axis=1)
    near, far = d < 10, d > 20
    assert near.sum() > 30 and far.sum() > 30
    np.testing.assert_allclose(np.sqrt(np.mean((err[far] / d[far] ** 2) ** 2)), 0.01, rtol=0.25)
    assert np.median(err[far]) > 4 * np.median(err[near])


def test_windows_have_the_query_contract(loop, world):
    queries = list(mpq.pseudo_queries(loop, world, np.random.default_rng(3), step=40.0))
    cfg = QPCConfig()
    assert len(queries) >= 5
    for q in queries:
        assert set(q) == {"start_m", "frame", "centre", "raw", "refined"}
        for key in ("raw", "refined"):
            assert q[key].dtype == np.float32 and q[key].shape[1] == 3
            assert (np.abs(q[key]) <= np.asarray(cfg.box_m) / 2 + 1e-4).all()
        assert len(q["refined"]) > len(q["raw"])  # the refine densifies
        # The true-centre convention of the benchmark (recallcli.true_centres): inv(Tr) @ pose, raised 4 m.
        cam = np.linalg.inv(loop.cam_from_velo) @ loop.kitti_poses[q["frame"]]
        np.testing.assert_allclose(q["centre"], cam[:3, 3] + [0, 0, cfg.box_centre_above_camera_m], atol=1e-9)
    _, dist = mpq.camera_track(loop)
    starts = [q["start_m"] for q in queries]
    assert starts[0] == 0.0 and set(starts) <= set(window_starts(float(dist[-1]), QPCConfig(step_m=40.0)))
    for q in queries:  # the centre frame is the one nearest the middle of its window
        assert abs(dist[q["frame"]] - (q["start_m"] + 20.0)) <= np.abs(dist - (q["start_m"] + 20.0)).min() + 1e-9


def test_cli_writes_what_the_cache_reads(tmp_path, loop):
    from aggregator_data import _sources

    from voloc.kitti import write_poses

    write_poses(tmp_path / "poses" / "77.txt", loop.kitti_poses)
    argv = ["77", "--poses", str(tmp_path / "poses"), "--out", str(tmp_path / "pseudo"), "--step", "40"]
    assert mpq.main(argv) == 0
    done = json.loads((tmp_path / "pseudo" / "77" / "DONE").read_text())
    assert done["windows"] >= 5 and done["windows"] + done["empty"] == len(list(mpq.window_starts(
        float(mpq.camera_track(loop)[1][-1]), QPCConfig(step_m=40.0))))
    clouds = list(_sources("qref", "77", tmp_path / "submaps", tmp_path / "pseudo"))
    raws = list(_sources("qraw", "77", tmp_path / "submaps", tmp_path / "pseudo"))
    assert len(clouds) == len(raws) == done["windows"]
    key, centre, frame, points = clouds[1]
    assert key == 4000 and centre.shape == (3,) and points.shape[1] == 3 and len(points) > len(raws[1][3])
    with pytest.raises(SystemExit, match="88.txt"):
        mpq.main(["88", "--poses", str(tmp_path / "poses"), "--out", str(tmp_path / "pseudo")])
    # a second cast (the two-casts probe): the same windows, other rays and noise
    assert mpq.main([*argv[:4], str(tmp_path / "cast1"), "--step", "40", "--cast", "1"]) == 0
    assert json.loads((tmp_path / "cast1" / "77" / "DONE").read_text())["config"]["cast"] == 1
    other = list(_sources("qref", "77", tmp_path / "submaps", tmp_path / "cast1"))
    assert [c[0] for c in other] == [c[0] for c in clouds]
    for (_, c0, f0, p0), (_, c1, f1, p1) in zip(clouds, other):
        np.testing.assert_array_equal(c0, c1)
        assert f0 == f1 and (len(p0) != len(p1) or not np.array_equal(p0, p1))
