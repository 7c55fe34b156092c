"""``voloc demo`` end to end on a small drive (a 150 m loop, 0.8 laps): rendered and mapped once, served on
loopback, localized online and offline; then the cached second run, the examples and the bandwidth benchmark
on the same world (its first 70 frames, to keep the VO runs short)."""

from __future__ import annotations

import json
import runpy
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("embreex")

from voloc.aggregate import default_aggregator_path
from voloc.demo import run_demo
from voloc.mapfile import MapFile

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
SMALL = dict(seed=2, loop_m=150.0, laps=0.8)


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    """The first run: ``(cache, out_dir, report, stages seen)``."""
    for int8 in (True, False):
        if not default_aggregator_path(int8).is_file():
            pytest.skip(f"no aggregator model at {default_aggregator_path(int8)} (set VOLOC_MODELS)")
    pytest.importorskip("fastapi")
    pytest.importorskip("uvicorn")
    root = tmp_path_factory.mktemp("demo")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("VOLOC_CACHE", str(root / "cache"))
        seen: list[str] = []
        report = run_demo(root / "out", progress=lambda stage, done, total: seen.append(stage), **SMALL)
    return root / "cache", root / "out", report, seen


@pytest.fixture(scope="module")
def short_drive(demo_run, tmp_path_factory):
    """The first 70 frames of the demo world as their own KITTI-layout sequence (links to the files), and the
    world's map: ``(seq_dir, map_path)``."""
    from voloc.kitti import read_poses, read_times, write_poses, write_times

    _, _, report, _ = demo_run
    src = Path(report.summary["world_cache"]) / "sequences" / "loop"
    root = tmp_path_factory.mktemp("short")
    seq = root / "sequences" / "loop"
    for sub in ("image_0", "velodyne"):
        (seq / sub).mkdir(parents=True)
        for f in sorted((src / sub).iterdir())[:70]:
            (seq / sub / f.name).symlink_to(f)
    (seq / "calib.txt").write_bytes((src / "calib.txt").read_bytes())
    write_times(seq / "times.txt", read_times(src / "times.txt")[:70])
    write_poses(root / "poses" / "loop.txt", read_poses(src.parents[1] / "poses" / "loop.txt")[:70])
    return seq, Path(report.summary["map"]["path"])


def test_demo_renders_maps_serves_and_localizes(demo_run):
    cache, out, report, seen = demo_run
    assert {"render world", "build map", "localize"} <= set(seen)
    summary = json.loads((out / "demo.json").read_text())
    assert summary["vo"]["tracked_fraction"] >= 0.95
    assert summary["vo"]["ate_percent"] < 2.0
    assert summary["vo"]["scale_error_percent"] < 10.0
    assert summary["server"] == "loopback" and summary["map"]["segments"] >= 5
    assert Path(summary["map"]["path"]).parent.parent == cache / "demo"  # the map is cached beside the world
    loc = summary["localization"]
    assert set(loc) >= {"descriptor", "qpc", "offline"}
    n = summary["queries"]
    assert n >= 4 and len(summary["truth"]) == n
    for mode in ("descriptor", "qpc", "offline"):
        assert 0.0 <= loc[mode]["recall_at_1"] <= loc[mode]["recall_at_5"] <= 100.0
        assert len(loc[mode]["hit_at_1"]) == n
    assert loc["descriptor"]["bytes_sent_max"] <= 300
    assert loc["descriptor"]["bytes_sent_max"] < loc["qpc"]["bytes_sent_median"] <= 30_000
    assert loc["offline"]["bytes_sent_max"] == 0
    assert loc["offline_equals_qpc_top_k"] == f"{n}/{n}"   # both verify the same cloud against the same map
    assert {"vo", "refine", "gpc", "aggregate", "request"} <= set(loc["descriptor"]["timings_ms_median"])
    assert {"search", "verify"} <= set(loc["offline"]["timings_ms_median"])
    # what VOLocClient.localize answers: the offline windows through a session's sequence filter, which does not
    # lose to the windows alone on this loop (measured 2026-12-16: 89.5% against 78.9%)
    assert len(loc["offline session"]["hit_at_1"]) == n
    assert loc["offline session"]["recall_at_1"] >= loc["offline"]["recall_at_1"]
    assert [row[0] for row in report.table] == ["mode", "descriptor", "qpc", "offline", "offline session"]
    assert all(f.is_file() for f in report.files)
    assert (out / "demo_localization.png").stat().st_size > 10_000


def test_demo_second_run_reuses_world_and_map(demo_run, tmp_path, monkeypatch):
    cache, _, first, _ = demo_run
    map_path = Path(first.summary["map"]["path"])
    built_at = map_path.stat().st_mtime_ns
    monkeypatch.setenv("VOLOC_CACHE", str(cache))
    seen: list[str] = []
    # Without the server: the offline mode alone, on the cached map file.
    again = run_demo(tmp_path, server=False, progress=lambda stage, done, total: seen.append(stage), **SMALL)
    assert "render world" not in seen and "build map" not in seen
    rows = dict(again.rows)
    assert "(cached)" in rows["world"] and "(cached)" in rows["map"]
    assert rows["server"].startswith("skipped")
    assert map_path.stat().st_mtime_ns == built_at
    assert set(again.summary["localization"]) == {"offline", "offline session"}
    # The same frames and the same map give the same answers offline as in the first run.
    assert again.summary["localization"]["offline"]["top1"] == first.summary["localization"]["offline"]["top1"]


def _run_example(name: str, argv: list[str], monkeypatch, capsys) -> str:
    monkeypatch.setattr(sys, "argv", [str(EXAMPLES / name), *map(str, argv)])
    runpy.run_path(str(EXAMPLES / name), run_name="__main__")
    return capsys.readouterr().out


def test_examples_run_against_the_demo_world(demo_run, short_drive, tmp_path, monkeypatch, capsys):
    from voloc.aggregate import Aggregator
    from voloc.demo import serve_on_loopback

    cache, _, _, _ = demo_run
    seq, map_path = short_drive
    monkeypatch.setenv("VOLOC_CACHE", str(tmp_path / "cache"))
    out = _run_example("localize_offline.py", [map_path, seq], monkeypatch, capsys)
    offline = [line for line in out.splitlines() if line.startswith("frames")]
    assert len(offline) >= 2 and "the drive ends near segment" in out
    out = _run_example("streaming.py", [map_path, seq], monkeypatch, capsys)
    streamed = [line for line in out.splitlines() if line.startswith(("frame ", "end of drive"))]
    assert len(streamed) == len(offline)
    with serve_on_loopback(map_path, aggregator=Aggregator()) as url:
        map_url = f"{url}/v1/maps/demo-loop"
        online = _run_example("localize_online.py", [map_url, seq], monkeypatch, capsys).splitlines()
        # same windows as offline; 268 B per query (the descriptor alone: the server cannot verify it)
        assert [line.split(":")[0] for line in online] == [line.split(":")[0] for line in offline]
        assert all("268 B sent" in line for line in online)
        # a compressed query cloud is verified on the server as offline on the device: the same segments
        qpc = _run_example("localize_online.py", [map_url, seq, "--qpc"], monkeypatch, capsys).splitlines()
        assert [line.split(" at ")[0] for line in qpc] == [line.split(" at ")[0] for line in offline]
        # the offline example downloads a map from a URL into the cache
        out = _run_example("localize_offline.py", [map_url, seq], monkeypatch, capsys)
        assert str(tmp_path / "cache") in out


def test_bandwidth_benchmark(short_drive, tmp_path):
    from voloc.bandwidthbench import plot_bandwidth, run_bandwidth
    from voloc.cli import main

    seq, map_path = short_drive
    result = run_bandwidth(seq, map_path, limit=2)
    assert result["queries"] == 2
    assert result["descriptor_int8_bytes"] == 268 and result["descriptor_f32_bytes"] == 1032
    assert result["descriptor_int8_bytes"] < result["qpc_bytes"] <= 30_000
    assert result["meets_targets"] == {"descriptor_int8_bytes": True, "qpc_bytes": True}
    # JPEG: ~40 frames of 1226 x 370 at quality 90; LiDAR: 12 bytes per 0.1 m voxel of the window
    assert result["jpeg_window_bytes"] > 40 * 20_000
    assert result["lidar_query_bytes"] > 100 * result["qpc_bytes"]
    assert result["per_query"]["lidar_query_bytes"]["max"] % 12 == 0
    assert result["raw_map_bytes"] > 50 * result["map_bytes"] > 0
    assert result["paper_query_bytes"]["LiDAR"] == 14_220_000
    png = tmp_path / "bw.png"
    plot_bandwidth(result, png)
    assert png.stat().st_size > 10_000
    out = tmp_path / "bw.json"
    assert main(["bench", "bandwidth", "--seq", str(seq), "--map", str(map_path), "--json", str(out),
                 "--limit", "1", "--no-progress"]) == 0
    saved = json.loads(out.read_text())
    assert saved["queries"] == 1 and set(saved) >= {"descriptor_int8_bytes", "descriptor_f32_bytes", "qpc_bytes",
                                                    "jpeg_window_bytes", "lidar_query_bytes", "map_bytes",
                                                    "raw_map_bytes"}
    assert main(["bench", "bandwidth", "--seq", str(seq), "--json", str(out)]) == 2  # --seq needs --map


def test_each_demo_world_has_its_own_cache_folder(monkeypatch, tmp_path):
    from voloc.demo import DEMO_LAPS, DEMO_LOOP_M, DEMO_SEED, demo_world_root

    monkeypatch.setenv("VOLOC_CACHE", str(tmp_path))
    assert demo_world_root().name == f"loop-{DEMO_SEED}-300m-{DEMO_LAPS:g}laps" and DEMO_LOOP_M == 300.0
    assert demo_world_root(7, 300.9, 1.25) != demo_world_root(7, 300.0, 1.25)   # int(300.9) reused the 300 m one


def test_jpeg_bytes_grow_with_quality():
    from voloc.bandwidthbench import jpeg_bytes

    image = (np.random.default_rng(0).random((120, 160)) * 255).astype(np.uint8)
    assert 0 < jpeg_bytes(image, 50) < jpeg_bytes(image, 90) < jpeg_bytes(image, 100)


def test_eval_recall_on_the_demo_world(demo_run, tmp_path, capsys):
    """The benchmark command end to end (VO, queries, the LiDAR and Scan Context baselines, verification) on the
    demo's world and map: every field of the contract, and verification does not lose to the descriptor alone
    (the demo loop measured 31.6% -> 78.9% on 2026-12-16)."""
    from voloc.cli import main

    _, _, report, _ = demo_run
    seq = Path(report.summary["world_cache"]) / "sequences" / "loop"
    out = tmp_path / "recall.json"
    argv = ["eval-recall", "--map", report.summary["map"]["path"], "--queries", str(seq), "--lidar", str(seq),
            "--json", str(out), "--plot", str(tmp_path / "recall.png"), "--verify-k", "25"]
    assert main(argv) == 0
    r = json.loads(out.read_text())
    assert {"n_database", "n_queries", "n_skipped", "recall_at_1", "recall_at_5", "recall_at_1pct",
            "lidar_query_recall_at_1", "scan_context_recall_at_1", "fp32_recall_at_1", "query_ms",
            "verified_recall_at_1", "verified_recall_at_5", "verify_k", "verify_ms",
            "lidar_query_verified_recall_at_1", "sequence_recall_at_1", "sequence_recall_at_5",
            "fp32_verified_recall_at_1"} <= set(r)
    # complete windows only (the demo's client also answers the last, partial one)
    assert 4 <= r["n_queries"] + r["n_skipped"] <= report.summary["queries"] and r["verify_k"] == 25
    for k in ("recall_at_1", "verified_recall_at_1", "lidar_query_recall_at_1", "scan_context_recall_at_1"):
        assert 0.0 <= r[k] <= 100.0
    assert r["recall_at_1"] <= r["recall_at_5"] and r["verified_recall_at_1"] <= r["verified_recall_at_5"]
    assert r["verified_recall_at_1"] >= r["recall_at_1"]
    assert abs(r["fp32_verified_recall_at_1"] - r["verified_recall_at_1"]) <= 100.0 / r["n_queries"]   # +- a query
    assert r["details"]["verified_position_error_m_median"] is None or \
        r["details"]["verified_position_error_m_median"] < r["details"]["verified_centre_error_m_median"] + 1.0
    d = r["details"]   # per window: how far the verified answer's sub-map and the aligned position are off
    centre, position = d["verified_answer_centre_error_m"], d["verified_position_error_m"]
    assert len(centre) == len(position) == len(d["verified_hit_at_1"])
    assert all(e <= 25.0 for e, hit in zip(centre, d["verified_hit_at_1"]) if hit)
    printed = capsys.readouterr().out   # each missed window with its truth's rank and how far the answer is
    with MapFile.open(report.summary["map"]["path"]) as m:
        centres = np.array([seg.center for seg in m.segments])
    truth = np.array(d["truth"])
    answerable = (np.linalg.norm(truth[:, None] - centres[None], axis=2) <= 25.0).any(axis=1)
    missed = [i for i, hit in enumerate(d["verified_hit_at_1"]) if answerable[i] and not hit]
    for i in missed[:12]:
        rank = d["verified_truth_rank"][i]
        assert f"{i} ({'-' if rank is None else rank}, {centre[i]:.0f} m)" in printed
    assert ("how far the answer is" in printed) == bool(missed)
    heading = r["details"]["verified_heading_error_deg_median"]   # 0.3 degrees on the twins of 07 / 10
    assert heading is not None and heading < 5.0
    if r["sequence_recall_at_1"] > 0:   # the fit a session answers with lands near the truth too
        assert r["details"]["sequence_position_error_m_median"] < r["details"]["verified_centre_error_m_median"] + 1.0
        assert r["details"]["sequence_heading_error_deg_median"] < 5.0
    assert (tmp_path / "recall.png").stat().st_size > 10_000
