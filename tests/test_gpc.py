"""GPC preprocessing against brute-force references, the chamfer metric, the ONNX runtime, and (where torch is
installed) ONNX vs torch parity and ``voloc build-map`` end to end with a tiny randomly initialised model."""

from __future__ import annotations


import numpy as np
import pytest

from voloc import gpc
from voloc.errors import ModelError

GRIDS = (0.1, 0.5, 1.0)


def scene(seed=0, n=20_000):
    """Ground, a wall and a tree-like blob, plus points on cell faces and negative coordinates."""
    rng = np.random.default_rng(seed)
    ground = np.c_[rng.uniform(-12, 12, (n, 2)), rng.normal(-1.7, 0.03, n)]
    wall = np.c_[rng.uniform(-12, 12, n // 2), rng.normal(6.0, 0.02, n // 2), rng.uniform(-1.7, 3, n // 2)]
    blob = rng.normal([3, -4, 1.5], 0.8, (n // 4, 3))
    faces = np.round(rng.uniform(-5, 5, (200, 3)), 1)  # exactly on 0.1 m (and some 0.5 / 1.0 m) cell faces
    return np.concatenate([ground, wall, blob, faces]).astype(np.float32)


def brute_cells(points, grid):
    """{cell: (mean, count)} by a Python dict, the reference for grid subsampling."""
    groups = {}
    cells = np.floor(points.astype(np.float64) / grid).astype(np.int64)
    for c, p in zip(map(tuple, cells), points.astype(np.float64)):
        groups.setdefault(c, []).append(p)
    return {c: (np.mean(v, axis=0), len(v)) for c, v in groups.items()}


# --------------------------------------------------------------------------------------- preprocessing


def test_grid_subsample_matches_brute_force():
    pts = scene(1, 3000)
    bary, cells, inverse = gpc.grid_subsample(pts, 0.5)
    ref = brute_cells(pts, 0.5)
    assert len(bary) == len(ref)
    for b, c in zip(bary, map(tuple, cells)):
        assert b == pytest.approx(ref[c][0], abs=1e-5)
    assert np.array_equal(cells[inverse], np.floor(pts.astype(np.float64) / 0.5).astype(np.int64))


def test_pyramid_levels_match_brute_force():
    pts = scene(2, 4000)
    pyr = gpc.build_pyramid(pts)
    for level, grid in enumerate(GRIDS):
        ref = brute_cells(pts, grid)
        assert len(pyr.points[level]) == len(ref)
        for p, c, n in zip(pyr.points[level], map(tuple, pyr.cells[level]), pyr.counts[level]):
            assert p == pytest.approx(ref[c][0], abs=1e-5)  # barycentre of the *input* points of the cell
            assert n == ref[c][1]
    # parents: the coarser cell that holds each cell; the level-0 rows are grouped by level-1 cell
    assert np.array_equal(np.floor_divide(pyr.cells[0], 5), pyr.cells[1][pyr.parents[0]])
    assert np.array_equal(np.floor_divide(pyr.cells[1], 2), pyr.cells[2][pyr.parents[1]])
    assert np.all(np.diff(pyr.parents[0]) >= 0)
    starts = np.r_[0, pyr.ends01[:-1]]
    for c in range(len(pyr.points[1])):
        assert np.all(pyr.parents[0][starts[c]:pyr.ends01[c]] == c)
    assert pyr.ends01[-1] == len(pyr.points[0])


def test_pool12_octants_match_brute_force():
    pyr = gpc.build_pyramid(scene(3, 4000))
    n1 = len(pyr.points[1])
    assert pyr.pool12.shape == (len(pyr.points[2]), 8)
    expected = np.full_like(pyr.pool12, n1)
    for j, (c1, parent) in enumerate(zip(pyr.cells[1], pyr.parents[1])):
        dx, dy, dz = c1 - 2 * pyr.cells[2][parent]
        expected[parent, 4 * dx + 2 * dy + dz] = j
    assert np.array_equal(pyr.pool12, expected)


def brute_neighbors(cells):
    """Every pair of cells compared: slot of j in row i where |cell_j - cell_i| <= 1 on every axis."""
    n = len(cells)
    out = np.full((n, 27), n, dtype=np.int64)
    d = cells[None, :, :] - cells[:, None, :]  # (i, j, 3)
    i, j = np.nonzero(np.all(np.abs(d) <= 1, axis=2))
    slot = 9 * (d[i, j, 0] + 1) + 3 * (d[i, j, 1] + 1) + (d[i, j, 2] + 1)
    out[i, slot] = j
    return out


@pytest.mark.parametrize("level", [1, 2])
def test_neighbors_match_brute_force(level):
    pyr = gpc.build_pyramid(scene(4, 1500))
    cells = pyr.cells[level]
    assert np.array_equal(pyr.neighbors[level], brute_neighbors(cells))
    assert np.array_equal(pyr.neighbors[level][:, 13], np.arange(len(cells)))


def test_neighbors_sparse_fallback_matches_dense():
    rng = np.random.default_rng(5)
    near = np.unique(rng.integers(-3, 3, (150, 3)), axis=0)
    far = near + np.array([4000, -3000, 900])  # bounding box of ~10^10 cells: the sorted-key path
    cells = np.concatenate([near, far])
    got = gpc.grid_neighbors(cells)
    assert np.array_equal(got, brute_neighbors(cells))
    dense = gpc.grid_neighbors(near)
    assert np.array_equal(got[:len(near)], np.where(dense == len(near), len(cells), dense))


def test_pyramid_rejects_bad_input():
    with pytest.raises(ValueError, match="empty"):
        gpc.build_pyramid(np.zeros((0, 3), np.float32))
    bad = scene(6, 100)
    bad[5, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        gpc.build_pyramid(bad)
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        gpc.build_pyramid(np.zeros((10, 2)))
    with pytest.raises(ValueError, match="nesting"):
        gpc.build_pyramid(scene(6, 100), gpc.PyramidConfig(grid_sizes=(0.1, 0.25, 1.0)))


def test_pyramid_is_fast_enough_for_a_query_cloud():
    """30k points: the preprocessing must leave most of the 30 ms budget to the encoder (loose bound: CI noise)."""
    pts = scene(7, 20_000)[:30_000]
    gpc.build_pyramid(pts)
    assert min(_timed(gpc.build_pyramid, pts) for _ in range(5)) < 0.05


def _timed(fn, *args):
    import time

    t0 = time.perf_counter()
    fn(*args)
    return time.perf_counter() - t0


def test_chamfer_distance_matches_brute_force():
    rng = np.random.default_rng(8)
    a, b = rng.normal(size=(300, 3)), rng.normal(size=(200, 3)) + 0.1
    d = np.linalg.norm(a[:, None] - b[None], axis=2)
    assert gpc.chamfer_distance(a, b) == pytest.approx((d.min(1).mean() + d.min(0).mean()) / 2)
    assert gpc.chamfer_distance(a, a) == 0.0


def test_runtime_rejects_missing_or_wrong_models(tmp_path):
    with pytest.raises(ModelError, match="not found"):
        gpc.GPCEncoder(tmp_path / "nope.onnx")
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"not an onnx model")
    with pytest.raises(ModelError, match="cannot load"):
        gpc.GPCDecoder(junk)


def test_decoder_refuses_features_of_another_width_by_name():
    """The shipped decoder takes 3 features per point; 2 gave a raw onnxruntime InvalidArgument."""
    from pathlib import Path

    decoder = gpc.GPCDecoder(Path(__file__).resolve().parents[1] / "models" / "gpc_decoder.onnx")
    with pytest.raises(ValueError, match="takes 3 features per point, got 2"):
        decoder.decode(np.zeros((4, 3), np.float32), np.zeros((4, 2), np.float32))


# ------------------------------------------------------------------------------- ONNX (needs torch to export)


@pytest.fixture(scope="module")
def exported(untrained_gpc):
    return untrained_gpc


def test_onnx_matches_torch(exported):
    import torch
    from gpc_model import ENCODER_INPUTS, pyramid_tensors

    model, paths = exported
    encoder, encoder8 = gpc.GPCEncoder(paths["encoder"]), gpc.GPCEncoder(paths["encoder_int8"])
    decoder = gpc.GPCDecoder(paths["decoder"])
    for pts in (scene(9, 8000), scene(10, 2000)[::3]):  # two sizes: the axes are dynamic
        pyr = gpc.build_pyramid(pts)
        with torch.no_grad():
            feeds = pyramid_tensors(pyr)
            f_torch = model.encoder(*(feeds[k] for k in ENCODER_INPUTS))
            fine, _ = model.decoder(feeds["points2"], f_torch, feeds["neighbors2"])
        xyz, f32 = encoder.encode(pts)
        _, f8 = encoder8.encode(pts)
        assert np.array_equal(xyz, pyr.points[2])
        assert f32.shape == (len(pyr.points[2]), 3)
        assert np.abs(f32 - f_torch.numpy()).max() < 1e-4
        assert np.abs(f8 - f_torch.numpy()).max() < 0.15  # int8 weights, dynamic int8 activations
        decoded = decoder.decode(xyz, f_torch.numpy())
        assert decoded.shape == (len(xyz) * 128, 3)
        assert np.abs(decoded - fine.numpy()).max() < 1e-4
        # the int8 encoder changes the decoded geometry only a little
        assert gpc.chamfer_distance(decoder.decode(xyz, f8), decoded) < 0.02


def test_build_map_cli_end_to_end(exported, tmp_path, monkeypatch):
    from test_mapbuild import drive, make_scans, street

    from voloc.cli import main
    from voloc.kitti import Calib, write_sequence_meta, write_velodyne
    from voloc.mapfile import MapFile

    _, paths = exported
    rng = np.random.default_rng(11)
    world = street(rng, n=60_000, length=50.0)
    map_from_velo = drive(31)
    tr = np.eye(4)
    p0 = np.array([[700, 0, 600, 0], [0, 700, 180, 0], [0, 0, 1, 0]], dtype=np.float64)
    seq_dir = write_sequence_meta(tmp_path, "05", Calib(P={"P0": p0}, Tr=tr), None, map_from_velo)
    scans = make_scans(world, map_from_velo, rng, per_scan=3000)
    for i in range(31):
        write_velodyne(seq_dir / "velodyne" / f"{i:06d}.bin", scans(i))
    out = tmp_path / "map.vlmap"
    assert main(["build-map", str(seq_dir), "--out", str(out), "--encoder", str(paths["encoder_int8"]),
                 "--no-progress"]) == 0
    assert main(["map", "verify", str(out)]) == 0
    with MapFile.open(out) as m:
        assert [s.id for s in m.segments] == [0, 1]
        assert m.n_features == 3
        assert m.header["models"]["gpc_encoder"]["sha256"] == gpc.file_sha256(paths["encoder_int8"])
        assert m.header["meta"]["submap_config"]["voxel"] == 0.1
        pts = m.segment_points(0)
        assert np.all(np.abs(pts[:, :3]) <= [20, 20, 7.5])
    assert main(["build-map", str(seq_dir), "--out", str(out), "--encoder", str(paths["encoder_int8"]),
                 "--no-progress"]) == 1  # exists, no --force
