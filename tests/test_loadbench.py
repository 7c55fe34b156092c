"""``voloc bench load`` end to end on a tiny map (its figures are only meaningful at full size; here: it runs,
counts, writes its JSON and PNG, and the server answers every request)."""

from __future__ import annotations

import json

import pytest

pytest.importorskip("fastapi")
pytest.importorskip("uvicorn")
pytest.importorskip("matplotlib")

from voloc.cli import main  # noqa: E402


def test_bench_load_writes_json_and_png(tmp_path, capsys):
    out, png = tmp_path / "load.json", tmp_path / "load.png"
    assert main(["bench", "load", "--json", str(out), "--png", str(png), "--segments", "300", "--clients", "2",
                 "--duration", "1", "--workers", "1", "--client-procs", "1"]) == 0
    result = json.loads(out.read_text())
    for key in ("requests", "errors", "rps", "p50_ms", "p99_ms"):
        assert key in result
    assert result["requests"] > 0 and result["errors"] == 0 and result["segments"] == 300
    assert result["request_body_bytes"] == 268
    assert result["p50_ms"] <= result["p99_ms"]
    assert png.stat().st_size > 1000
    assert "req/s" in capsys.readouterr().out
