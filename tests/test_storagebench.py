"""``voloc bench storage``: the JSON keys, the byte counts and the chamfer on hand-made maps whose "decoder" is
known exactly, the sub-map folder reader, the Draco search (when DracoPy is installed) and the command end to
end (when torch is installed to export an untrained GPC model)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import zstandard

from voloc import storagebench
from voloc.errors import DatasetError
from voloc.mapfile import Segment, write_map

pytest.importorskip("scipy")

STEP = 0.25  # m: a power of two, so the grid points below survive the map file's quantization exactly


def grid_cloud(seed: int, n: int = 600) -> np.ndarray:
    """Distinct points on a 1 m lattice (offset by the quantization origin's phase) inside the 40 x 40 x 15 box."""
    rng = np.random.default_rng(seed)
    cells = set()
    while len(cells) < n:
        cells.add((int(rng.integers(-19, 19)), int(rng.integers(-19, 19)), int(rng.integers(-6, 6))))
    return np.array(sorted(cells), dtype=np.float32)


@pytest.fixture
def hand_map(tmp_path):
    """A map whose stored 'compressed points' are the originals themselves (+ 3 zero features), the originals
    as a sub-map folder, and the originals by id."""
    ids = [3, 5, 8]
    originals = {i: grid_cloud(i, 400 + 100 * k) for k, i in enumerate(ids)}
    folder = tmp_path / "submaps"
    folder.mkdir()
    segments = []
    for i in ids:
        seg = Segment(id=i, sequence="xx", frame=10 * i, center=(float(i), 0.0, 1.0))
        segments.append(seg)
        np.savez(folder / f"{i:05d}.npz", points=originals[i], center=np.array(seg.center), frame=seg.frame,
                 sequence=seg.sequence)
    stored = [np.concatenate([originals[i], np.zeros((len(originals[i]), 3), np.float32)], axis=1) for i in ids]
    path = tmp_path / "hand.vlmap"
    write_map(path, segments, stored, map_id="hand", xyz_step=STEP, created="2026-01-01T00:00:00+00:00",
              meta={"submaps": str(folder)})
    return path, folder, originals


def identity_decoder(xyz, features):
    return xyz


def test_identity_decoder_gives_zero_chamfer_and_exact_bytes(hand_map):
    path, _, originals = hand_map
    result = storagebench.bench_storage(path, originals, identity_decoder, lambda p: (p, np.zeros_like(p)),
                                        draco=False)
    assert set(storagebench.REQUIRED_KEYS) <= set(result)
    n = sum(len(p) for p in originals.values())
    assert result["segments"] == 3
    assert result["raw_bytes"] == 12 * n
    assert result["map_bytes"] == path.stat().st_size
    assert result["ratio_vs_raw"] == pytest.approx(12 * n / path.stat().st_size)
    assert result["chamfer_m"] == 0.0
    assert result["originals_match"] is True
    zstd = sum(len(zstandard.ZstdCompressor(level=19).compress(originals[i].astype("<f4").tobytes()))
               for i in sorted(originals))
    assert result["zstd_only_bytes"] == zstd
    parts = result["map_breakdown"]
    assert parts["preamble_header"] + parts["segments"] + parts["descriptors"] + parts["points"] == parts["file"]
    assert sum(p["map_bytes"] for p in result["per_segment"]) == pytest.approx(result["map_bytes"])
    assert result["encode_ms_per_submap"] >= 0 and result["decode_ms_per_submap"] > 0
    assert result["draco_bytes_at_same_chamfer"] is None
    json.dumps(result)  # JSON-ready


def test_shifted_decoder_chamfer_is_the_shift(hand_map):
    path, _, originals = hand_map
    shift = np.array([0.05, 0.0, 0.0], np.float32)  # well under half the 1 m lattice: nearest = shifted twin
    result = storagebench.bench_storage(path, originals, lambda xyz, f: xyz + shift, draco=False)
    assert result["chamfer_m"] == pytest.approx(0.05, abs=1e-6)
    assert result["encode_ms_per_submap"] is None


def test_limit_apportions_the_file(hand_map):
    path, _, originals = hand_map
    full = storagebench.bench_storage(path, originals, identity_decoder, draco=False)
    part = storagebench.bench_storage(path, originals, identity_decoder, draco=False, limit=2)
    assert part["segments"] == 2 and part["map_segments"] == 3
    assert part["map_bytes"] == pytest.approx(sum(p["map_bytes"] for p in full["per_segment"][:2]))
    assert part["raw_bytes"] == sum(p["raw_bytes"] for p in full["per_segment"][:2])


def test_originals_from_folder_by_id(hand_map, tmp_path):
    path, folder, originals = hand_map
    from voloc.mapfile import MapFile

    with MapFile.open(path) as mf:
        got = storagebench.load_originals(mf, [3, 8])  # meta.submaps
        assert set(got) == {3, 8} and np.array_equal(got[8], originals[8])
        (folder / "00005.npz").unlink()
        with pytest.raises(DatasetError, match=r"segment ids \[5\]"):
            storagebench.load_originals(mf, [3, 5], submaps=str(folder))


def test_plot(hand_map, tmp_path):
    pytest.importorskip("matplotlib")
    path, _, originals = hand_map
    result = storagebench.bench_storage(path, originals, identity_decoder, draco=False)
    storagebench.plot_storage(result, tmp_path / "s.png")
    assert (tmp_path / "s.png").stat().st_size > 1000


def test_draco_search_brackets_the_target(hand_map):
    pytest.importorskip("DracoPy")
    from voloc.gpc import chamfer_distance

    _, _, originals = hand_map
    clouds = [originals[i] + np.float32(0.01) * np.random.default_rng(i).standard_normal(originals[i].shape,
                                                                                        np.float32)
              for i in sorted(originals)]
    target = 0.2
    found = storagebench.draco_search(clouds, target, chamfer_distance)
    assert found["chamfer_at_bits"] <= target < found["chamfer_at_bits_below"]
    assert found["bytes_at_bits_below"] <= found["bytes_at_same_chamfer"] <= found["bytes_at_bits"]
    # the reported chamfer is the one measured at that setting
    again = storagebench.draco_at(clouds, found["bits"], chamfer_distance)
    assert again.total == found["bytes_at_bits"]


@pytest.fixture(scope="module")
def untrained_models(untrained_gpc):
    """The folder holding the untrained encoder and decoder."""
    return untrained_gpc[1]["encoder"].parent


def test_cli_end_to_end(hand_map, tmp_path, untrained_models):
    from voloc.cli import main

    _, folder, originals = hand_map
    map_path, out, png = tmp_path / "m.vlmap", tmp_path / "bench.json", tmp_path / "bench.png"
    assert main(["build-map", "--submaps", str(folder), "--out", str(map_path), "--no-progress",
                 "--encoder", str(untrained_models / "gpc_encoder.onnx")]) == 0
    assert main(["bench", "storage", str(map_path), "--json", str(out), "--plot", str(png),
                 "--decoder", str(untrained_models / "gpc_decoder.onnx")]) == 0
    result = json.loads(out.read_text())
    assert set(storagebench.REQUIRED_KEYS) <= set(result)
    assert result["segments"] == 3 and result["originals_match"] is True
    assert result["raw_bytes"] == 12 * sum(len(p) for p in originals.values())
    assert result["map_bytes"] == map_path.stat().st_size
    assert result["chamfer_m"] > 0
    if result["draco"] and "error" not in result["draco"]:
        assert result["draco_bytes_at_same_chamfer"] is None or result["draco_bytes_at_same_chamfer"] > 0
    assert png.stat().st_size > 1000


def test_without_dracopy_the_figure_is_null_with_the_hint(hand_map, monkeypatch):
    from voloc.errors import MissingDependencyError

    def missing(module, extra, package=None):
        raise MissingDependencyError(f"{package or module} is needed for this feature: pip install 'voloc[{extra}]'")

    monkeypatch.setattr(storagebench, "require", missing)
    path, _, originals = hand_map
    result = storagebench.bench_storage(path, originals, identity_decoder, draco=True)
    assert result["draco_bytes_at_same_chamfer"] is None
    assert "voloc[bench]" in result["draco"]["error"]
