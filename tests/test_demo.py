"""``voloc demo`` end to end on a small drive (a 200 m loop, 0.8 laps): rendered once, cached, tracked."""

from __future__ import annotations

import json

import pytest

pytest.importorskip("embreex")

from voloc.demo import run_demo


def test_demo_renders_caches_and_tracks_a_small_loop(tmp_path, monkeypatch):
    monkeypatch.setenv("VOLOC_CACHE", str(tmp_path / "cache"))
    seen = []
    report = run_demo(tmp_path / "out", seed=2, loop_m=200.0, laps=0.8,
                      progress=lambda stage, done, total: seen.append(stage))
    assert "render world" in seen and "visual odometry" in seen
    summary = json.loads((tmp_path / "out" / "demo.json").read_text())
    assert summary["vo"]["tracked_fraction"] >= 0.95
    assert summary["vo"]["ate_percent"] < 2.0
    assert summary["vo"]["scale_error_percent"] < 10.0
    assert all(f.is_file() for f in report.files)
    # Second run: the world comes from the cache.
    seen.clear()
    again = run_demo(tmp_path / "out2", seed=2, loop_m=200.0, laps=0.8,
                     progress=lambda stage, done, total: seen.append(stage))
    assert "render world" not in seen
    assert "(cached)" in dict(again.rows)["world"]
