"""The training and export tools (tools/export/): resume, exports that replace nothing before their checks pass,
model-card sections, the test twins kept out of training and selection, and the settings checks."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
MODELS = ROOT / "models"
sys.path.insert(0, str(ROOT / "tools" / "export"))

GPC_CARD = "## GPC (Geometry-Preserving Compressor)\n\nthe old GPC section\n\n"
AGGREGATOR_CARD = "## Aggregator (place descriptor)\n\nthe old aggregator section, kept as it is\n\n| x | y |\n"


# --------------------------------------------------------------------------------------------------- helpers


def _submap_folder(folder: Path, seq: str, seed: int, n_submaps: int = 2, config: dict | None = None) -> Path:
    """A make_submaps.py-like folder: ``n_submaps`` synthetic sub-maps (ground, two walls) and a DONE."""
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    for i in range(n_submaps):
        ground = np.c_[rng.uniform(-19, 19, (5000, 2)), rng.normal(-1.7, 0.03, 5000)]
        wall = np.c_[rng.uniform(-19, 19, 2000), np.full(2000, 6.0 + i), rng.uniform(-1.7, 3.0, 2000)]
        side = np.c_[np.full(1500, -9.0), rng.uniform(-19, 19, 1500), rng.uniform(-1.7, 4.0, 1500)]
        points = np.concatenate([ground, wall, side]).astype(np.float32)
        np.savez(folder / f"{i:05d}.npz", points=points, center=np.zeros(3), frame=i, sequence=seq)
    (folder / "DONE").write_text(json.dumps({"sequence": seq, **({"config": config} if config else {})}))
    return folder


def _gpc_args(data, out: Path, steps: int, *extra) -> list[str]:
    return ["--data", *map(str, data), "--out", str(out), "--steps", str(steps), "--no-pyramid-cache",
            "--threads", "1", "--log-every", "1000", "--feature-levels", "16", "--xyz-step", "0.015625",
            "--cache", str(out.parent / "cache"), *extra]


def _same_weights(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(np.array_equal(a[k].numpy(), b[k].numpy()) for k in a)


def _cloud_file(path: Path, n: int, variants: int, seed: int, step_m: float = 15.0) -> None:
    """An aggregator_data.py cache file: ``n`` clouds of 40 points along a straight drive, ``step_m`` apart."""
    rng = np.random.default_rng(seed)
    clouds = [np.c_[rng.uniform(-1, 1, (40, 3)) * [20, 20, 7.5], rng.uniform(-1, 1, (40, 3))].astype(np.float32)
              for _ in range(n * variants)]
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, points=np.concatenate(clouds), offsets=np.arange(0, 40 * len(clouds) + 1, 40),
             centres=np.c_[np.arange(n) * step_m, np.zeros(n), np.zeros(n)], keys=np.arange(n),
             frames=np.arange(n), variants=variants)


def _tiny_aggregator(path: Path, seed: int = 0):
    """A checkpoint of a tiny aggregator (train_aggregator.py --init, export_aggregator.py --checkpoint)."""
    import torch
    from aggregator_model import Aggregator as TorchAggregator

    torch.manual_seed(seed)
    model = TorchAggregator(dim=16, latents=4, heads=2, self_layers=1, blocks=1, tnet_dim=8, point_dim=16, fourier=2)
    torch.save({"model": model.state_dict(), "config": model.config, "step": 0, "args": {"seed": seed}}, path)
    return path


# --------------------------------------------------------------------------------------------------- model card


def test_a_card_section_is_replaced_in_place_and_the_others_kept():
    from export_files import card_span, with_card_section

    card = "# voloc models\n\n" + GPC_CARD + AGGREGATOR_CARD
    new = with_card_section(card, "## GPC", "## GPC (new)\n\nnew text\n", append=False)
    assert new == "# voloc models\n\n## GPC (new)\n\nnew text\n\n" + AGGREGATOR_CARD
    assert with_card_section(new, "## Aggregator", "## Aggregator (new)\n") == (
        "# voloc models\n\n## GPC (new)\n\nnew text\n\n## Aggregator (new)\n")
    # a card without the section: the GPC's goes before the first section, the aggregator's at the end
    assert with_card_section(AGGREGATOR_CARD, "## GPC", "## GPC (new)\n", append=False) == (
        "## GPC (new)\n\n" + AGGREGATOR_CARD)
    prose = "text that mentions ## Aggregator in a line\n"
    assert card_span(prose, "## Aggregator") == (len(prose), len(prose))   # a heading starts a line


def _agg_section(sha: str, text: str) -> str:
    return (f"## Aggregator (place descriptor)\n\nExported 2026-12-18T19:56:09+00:00 by the exporter.\n\n"
            f"| file | bytes | SHA-256 |\n|---|---|---|\n| `aggregator.onnx` | 10 | `{sha}` |\n\n{text}\n")


def test_a_replaced_card_section_keeps_its_history_and_becomes_its_newest_entry():
    from export_files import file_sha, split_history, with_card_section

    old_sha, new_sha = "a" * 64, "b" * 64
    hand_kept = "### The previous model (shipped 2026-12-14 to 2026-12-18)\n\nits card, as it was\n"
    old = _agg_section(old_sha, "### Selection\n\nold notes") + "\n" + hand_kept
    card = GPC_CARD + old + "\n## Later\n\nkept\n"
    assert file_sha(old, "aggregator.onnx") == old_sha and file_sha(old, "gpc_encoder.onnx") is None
    assert split_history(old)[1] == hand_kept

    new = with_card_section(card, "## Aggregator", _agg_section(new_sha, "new notes"), model_file="aggregator.onnx")
    start = new.index("## Aggregator")
    own, history = split_history(new[start:new.index("## Later")])
    assert "new notes" in own and "old notes" not in own and new.endswith("\n\n## Later\n\nkept\n")
    entries = history.split("### The previous model")[1:]
    assert len(entries) == 2   # the replaced text first (newest), then the hand-kept entry word for word
    assert entries[0].startswith(" (exported 2026-12-18, replaced ") and f"`{old_sha}`" in entries[0]
    assert "\n#### Selection\n\nold notes" in entries[0]   # its own subheadings one level down
    assert "### The previous model" + entries[1] == hand_kept + "\n"

    # the same model again (a re-export, a re-run): its text is replaced, no entry is added, history kept
    again = with_card_section(new, "## Aggregator", _agg_section(new_sha, "newer notes"), model_file="aggregator.onnx")
    assert again.count("### The previous model") == 2 and "newer notes" in again and "new notes" not in again
    # history=False: the old behaviour, the whole section replaced
    whole = with_card_section(new, "## Aggregator", _agg_section(new_sha, "x"), model_file="aggregator.onnx",
                              history=False)
    assert "### The previous model" not in whole
    assert whole == GPC_CARD + _agg_section(new_sha, "x") + "\n## Later\n\nkept\n"


# ---------------------------------------------------------------------------------------- aggregator_pipeline.sh


def _run_pipeline(tmp_path, data, env_extra=None):
    """aggregator_pipeline.sh with `python` and `voloc` replaced by shims that log their arguments: the commands
    the one-command reproduction would run, in order, without running them."""
    import os
    import subprocess

    bin_dir = tmp_path / "bin"
    bin_dir.mkdir(exist_ok=True)
    log = tmp_path / "commands.log"
    for name in ("python", "voloc"):
        shim = bin_dir / name
        shim.write_text(f'#!/usr/bin/env bash\necho "{name} $*" >> "{log}"\n')
        shim.chmod(0o755)
    env = {k: v for k, v in os.environ.items() if k != "POSES"}
    env.update(PATH=f"{bin_dir}:{os.environ['PATH']}", **(env_extra or {}))
    run = subprocess.run(["bash", str(ROOT / "tools/export/aggregator_pipeline.sh"), str(data)], env=env,
                         capture_output=True, text=True, timeout=60)
    return run, log.read_text().splitlines() if log.is_file() else []


def test_the_pipelines_row_long_trains_and_is_measured_on_80_m_sub_maps(tmp_path):
    data = tmp_path / "data"
    (data / "aggcache").mkdir(parents=True)
    (data / "aggcache" / "qref-05.npz").write_bytes(b"x")
    run, commands = _run_pipeline(tmp_path, data)   # no 80 m sub-maps and no POSES: refused, naming them
    assert run.returncode == 2 and "00 01 03 04 05 06 08 09 07 10" in run.stderr and "POSES" in run.stderr
    assert not any("train_aggregator.py" in c for c in commands)

    run, commands = _run_pipeline(tmp_path, data, {"POSES": str(tmp_path)})   # cut when missing
    cut = [c for c in commands if "make_submaps.py" in c]
    assert cut and f"--poses {tmp_path} --out {data}/submaps80 --sequences 00 01 03 04 05 06 08 09 07 10" in cut[0]
    assert "--max-range" not in cut[0] and "--recorded-heights" not in cut[0]   # as session 24 cut them

    for s in ("00", "01", "03", "04", "05", "06", "08", "09", "07", "10"):
        (data / "submaps80" / s).mkdir(parents=True, exist_ok=True)
        (data / "submaps80" / s / "DONE").write_text("{}")
    (tmp_path / "commands.log").unlink()
    run, commands = _run_pipeline(tmp_path, data)
    assert run.returncode == 0, run.stderr
    assert not any("make_submaps.py" in c for c in commands)
    assert (data / "aggcache80" / "qref-05.npz").resolve() == (data / "aggcache" / "qref-05.npz").resolve()
    train = {c.split("--out ")[1].split()[0].rsplit("/", 1)[1]: c for c in commands if "train_aggregator.py" in c}
    assert sorted(train) == ["base", "full", "long", "pretrain", "tl", "tl_combined"]
    assert f"--cache {data}/aggcache80 " in train["long"] and f"--init {data}/runs/full/last.pt" in train["long"]
    assert "--steps 2000" in train["long"] and "--queries qref" in train["long"]
    assert all(f"--cache {data}/aggcache " in c for row, c in train.items() if row != "long")
    built = [c for c in commands if c.startswith("voloc build-map")]
    assert [c for c in built if "/export/long/" in c] == [
        f"voloc build-map --submaps {data}/submaps80/{s} --out {data}/export/long/{s}.vlmap --aggregator "
        f"{data}/export/long/aggregator.onnx --force --no-progress" for s in ("07", "10")]
    assert all(f"{data}/submaps/" in c for c in built if "/export/long/" not in c)
    exported = [c for c in commands if "export_aggregator.py" in c and "runs/long/" in c]
    assert exported and exported[0].endswith(f"--cache {data}/aggcache80")


# --------------------------------------------------------------------------------------------------- export_gpc


def test_export_gpc_replaces_only_the_gpc_section_of_the_card(tmp_path):
    """export_gpc.py --out models must keep the card's ## Aggregator section (it rewrote the whole card)."""
    pytest.importorskip("torch")
    pytest.importorskip("onnx")
    import export_gpc

    out = tmp_path / "out"
    out.mkdir()
    (out / "MODEL_CARD.md").write_text(GPC_CARD + AGGREGATOR_CARD)
    assert export_gpc.main(["--random-init", "--out", str(out)]) == 0
    card = (out / "MODEL_CARD.md").read_text()
    assert card.endswith("\n\n" + AGGREGATOR_CARD) and card.count("## Aggregator") == 1
    assert card.startswith("## GPC (Geometry-Preserving Compressor)") and "the old GPC section" not in card
    for name in ("gpc_encoder.onnx", "gpc_encoder.int8.onnx", "gpc_decoder.onnx"):
        assert f"| `{name}` | {(out / name).stat().st_size} |" in card
    assert "a seeded synthetic scene" in card
    assert json.loads((out / "parity.json").read_text())["summary"]["points"] == 35000
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]   # no staging folder left beside


def test_export_gpc_takes_a_make_submaps_folder_for_parity_as_train_gpc_does(tmp_path):
    pytest.importorskip("torch")   # export_gpc imports it
    import export_gpc

    folder = _submap_folder(tmp_path / "S" / "05", "05", 0, n_submaps=3, config={"max_range": 80.0})
    clouds = export_gpc.parity_clouds([str(folder)], limit=2)
    assert len(clouds) == 2 and clouds[0].shape == (8500, 3)
    np.testing.assert_array_equal(clouds[1], np.load(folder / "00001.npz")["points"])
    assert export_gpc.clouds_from([str(folder)], 50.0) == "make_submaps.py sub-maps of 05 (cut at 80 m)"


def test_a_failed_gpc_export_leaves_the_output_folder_as_it_was(tmp_path, monkeypatch):
    pytest.importorskip("torch")
    pytest.importorskip("onnx")
    import export_gpc

    out = tmp_path / "out"
    out.mkdir()
    before = {}
    for name in ("gpc_encoder.onnx", "gpc_encoder.int8.onnx", "gpc_decoder.onnx", "parity.json", "MODEL_CARD.md"):
        (out / name).write_bytes(f"old {name}".encode())
        before[name] = f"old {name}".encode()

    def broken(*args, **kwargs):
        raise RuntimeError("parity check failed")

    monkeypatch.setattr(export_gpc, "parity", broken)
    with pytest.raises(RuntimeError, match="parity check failed"):
        export_gpc.main(["--random-init", "--out", str(out)])
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_the_documented_parity_command_reproduces_the_cards_clouds(kitti_root):
    """export_gpc.py --parity $K/sequences/04 cuts at 50 m by default, as the shipped card's parity was measured
    (the SDK's sub-maps are cut at 80 m since)."""
    pytest.importorskip("torch")
    import export_gpc

    from voloc import gpc

    card = (MODELS / "MODEL_CARD.md").read_text()
    clouds = export_gpc.parity_clouds([str(kitti_root / "sequences" / "04")])
    assert f"| points | {np.mean([len(c) for c in clouds]):.6g} |" in card
    assert f"| points_0.1m | {np.mean([len(gpc.build_pyramid(c).points[0]) for c in clouds]):.6g} |" in card


# --------------------------------------------------------------------------------------------------- export_aggregator


def test_export_aggregator_refuses_a_cache_without_parity_clouds_before_replacing_anything(tmp_path):
    pytest.importorskip("torch")
    pytest.importorskip("onnx")
    import export_aggregator

    ck = _tiny_aggregator(tmp_path / "tiny.pt")
    out = tmp_path / "out"
    out.mkdir()
    names = ("aggregator.onnx", "aggregator.int8.onnx", "aggregator_golden.json", "aggregator_parity.json")
    for name in names:
        (out / name).write_bytes(b"old")
    (out / "MODEL_CARD.md").write_text(GPC_CARD + AGGREGATOR_CARD)
    (tmp_path / "empty_cache").mkdir()
    with pytest.raises(SystemExit, match="--cache .*empty_cache.*map-07.npz"):
        export_aggregator.main(["--checkpoint", str(ck), "--out", str(out), "--cache", str(tmp_path / "empty_cache")])
    assert all((out / name).read_bytes() == b"old" for name in names)
    assert (out / "MODEL_CARD.md").read_text() == GPC_CARD + AGGREGATOR_CARD

    assert export_aggregator.main(["--checkpoint", str(ck), "--out", str(out)]) == 0   # seeded parity clouds
    golden = json.loads((out / "aggregator_golden.json").read_text())
    card = (out / "MODEL_CARD.md").read_text()
    assert card.startswith(GPC_CARD) and "the old aggregator section" not in card
    from voloc.gpc import file_sha256
    assert golden["aggregator.int8.onnx"]["sha256"] == file_sha256(out / "aggregator.int8.onnx")
    assert f"`{file_sha256(out / 'aggregator.onnx')}`" in card
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty_cache", "out", "tiny.pt"]


def test_export_aggregator_moves_the_replaced_models_card_into_its_history(tmp_path):
    pytest.importorskip("torch")
    pytest.importorskip("onnx")
    import export_aggregator

    from voloc.gpc import file_sha256

    out = tmp_path / "out"
    assert export_aggregator.main(["--checkpoint", str(_tiny_aggregator(tmp_path / "a.pt", seed=0)), "--out", str(out),
                                   "--notes", "model A's notes"]) == 0
    first = file_sha256(out / "aggregator.onnx")
    assert export_aggregator.main(["--checkpoint", str(_tiny_aggregator(tmp_path / "b.pt", seed=1)), "--out", str(out),
                                   "--notes", "model B's notes"]) == 0
    second = file_sha256(out / "aggregator.onnx")
    card = (out / "MODEL_CARD.md").read_text()
    own, history = card.split("### The previous model")
    assert first != second and f"`{second}`" in own and "model B's notes" in own and "model A's notes" not in own
    assert f"`{first}`" in history and "model A's notes" in history
    assert export_aggregator.main(["--checkpoint", str(tmp_path / "a.pt"), "--out", str(out), "--no-history"]) == 0
    assert "### The previous model" not in (out / "MODEL_CARD.md").read_text()


def test_a_failed_requantize_keeps_the_int8_file_and_the_card(tmp_path):
    pytest.importorskip("onnx")
    pytest.importorskip("torch")   # export_aggregator imports it
    import export_aggregator

    out = tmp_path / "out"
    out.mkdir()
    for name in ("aggregator.onnx", "aggregator.int8.onnx", "aggregator_golden.json", "MODEL_CARD.md"):
        shutil.copy(MODELS / name, out / name)
    with pytest.raises(Exception):
        export_aggregator.requantize(out, [tmp_path / "missing.vlmap"])
    for name in ("aggregator.int8.onnx", "aggregator_golden.json", "MODEL_CARD.md"):
        assert (out / name).read_bytes() == (MODELS / name).read_bytes(), name
    assert not (out / "aggregator_parity.json").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    export_aggregator.requantize(out, [])   # seeded clouds: the card says so, not "compressed sub-maps"
    line = next(x for x in (out / "MODEL_CARD.md").read_text().splitlines() if "re-quantized" in x)
    assert "on 3 seeded clouds" in line and "compressed sub-maps" not in line


def test_a_checkpoint_from_onnx_is_written_whole(tmp_path):
    torch = pytest.importorskip("torch")
    pytest.importorskip("onnx")
    import export_aggregator

    path = export_aggregator.checkpoint_from_onnx(MODELS / "aggregator.onnx", tmp_path / "from_onnx.pt")
    assert torch.load(path, weights_only=False)["args"] == {"from_onnx": str(MODELS / "aggregator.onnx")}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["from_onnx.pt"]


# --------------------------------------------------------------------------------------------------- train_gpc


def test_train_gpc_resumed_equals_an_uninterrupted_run(tmp_path, caplog):
    """3 steps, then --resume to 6: the weights of 6 steps in one run, bit for bit (the sample order and the
    quantization noise go on where they stopped); a checkpoint without the random states still resumes."""
    torch = pytest.importorskip("torch")
    import train_gpc

    data = _submap_folder(tmp_path / "S" / "05", "05", 0)
    assert train_gpc.main(_gpc_args([data], tmp_path / "whole", 6)) == 0
    assert train_gpc.main(_gpc_args([data], tmp_path / "split", 3)) == 0
    assert train_gpc.main(_gpc_args([data], tmp_path / "split", 6, "--resume")) == 0
    whole = torch.load(tmp_path / "whole" / "last.pt", weights_only=False)
    split = torch.load(tmp_path / "split" / "last.pt", weights_only=False)
    assert whole["step"] == split["step"] == 6
    assert _same_weights(whole["model"], split["model"])
    assert whole["rng"] == split["rng"] and torch.equal(whole["torch_rng"], split["torch_rng"])

    shutil.copytree(tmp_path / "split", tmp_path / "reseeded")
    old = torch.load(tmp_path / "split" / "last.pt", weights_only=False)   # as written before the states were
    del old["rng"], old["torch_rng"]
    torch.save(old, tmp_path / "split" / "last.pt")
    with caplog.at_level("WARNING", logger="train_gpc"):
        assert train_gpc.main(_gpc_args([data], tmp_path / "split", 8, "--resume")) == 0
    assert "no random states" in caplog.text
    # --reseed-on-resume resumes as before (the shipped GPC's second phase): the same weights
    assert train_gpc.main(_gpc_args([data], tmp_path / "reseeded", 8, "--resume", "--reseed-on-resume")) == 0
    legacy, reseeded = (torch.load(tmp_path / f / "last.pt", weights_only=False) for f in ("split", "reseeded"))
    assert legacy["step"] == reseeded["step"] == 8 and _same_weights(legacy["model"], reseeded["model"])


def test_train_gpc_keeps_the_test_twins_out_of_training_and_selection(tmp_path):
    pytest.importorskip("torch")
    import train_gpc

    train = _submap_folder(tmp_path / "S" / "05", "05", 0, n_submaps=1, config={"max_range": 80.0, "voxel": 0.1})
    test = _submap_folder(tmp_path / "S" / "07", "07", 1, n_submaps=1)
    renamed = _submap_folder(tmp_path / "S" / "ten", "10", 2, n_submaps=1)   # its DONE names the sequence
    with pytest.raises(SystemExit, match="--data .*07.* never trained on"):
        train_gpc.main(_gpc_args([train, test], tmp_path / "run", 1))
    with pytest.raises(SystemExit, match="--data .*ten"):
        train_gpc.main(_gpc_args([renamed], tmp_path / "run", 1))
    with pytest.raises(SystemExit, match="--val .*07.*--watch-val"):
        train_gpc.main(_gpc_args([train], tmp_path / "run", 1, "--val", str(test)))
    assert not (tmp_path / "run").exists()   # refused before anything was written
    # only watched: validated and logged, no best.pt; --no-pyramid-cache caches no validation pyramid either
    assert train_gpc.main(_gpc_args([train], tmp_path / "run", 2, "--val", str(test), "--watch-val",
                                    "--val-every", "1")) == 0
    log = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log if "val_chamfer_m" in r] == [1, 2]
    assert not (tmp_path / "run" / "best.pt").exists() and (tmp_path / "run" / "last.pt").is_file()
    assert not list((tmp_path / "cache").glob("pyramids-*"))
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    assert config["submap_config"] == {"max_range": 80.0, "voxel": 0.1}   # what the folder's DONE says
    assert config["val_submap_config"] is None                            # a DONE without a config


def test_the_pyramid_cache_tells_folders_of_the_same_name_apart(tmp_path):
    pytest.importorskip("torch")
    from train_gpc import load_sample

    a = _submap_folder(tmp_path / "S50" / "07", "07", 0, n_submaps=1) / "00000.npz"
    b = _submap_folder(tmp_path / "S80" / "07", "07", 1, n_submaps=1) / "00000.npz"
    cache = tmp_path / "cache"
    for f in (a, b, a, b):   # the second time from the cache
        cached, fresh = load_sample(f, 0, 0, cache), load_sample(f, 0, 0, None)
        assert all(np.array_equal(cached[k], fresh[k]) for k in fresh)
    assert len(list(cache.rglob("*.npz"))) == 2
    assert not np.array_equal(load_sample(a, 0, 0, cache)["points0"], load_sample(b, 0, 0, cache)["points0"])


# --------------------------------------------------------------------------------------------------- train_aggregator


@pytest.fixture()
def agg_cache(tmp_path):
    """Two training worlds (00, 01) of 40 sub-maps 15 m apart, and the test twin 07's map and eval queries."""
    cache = tmp_path / "cache"
    for k, seq in enumerate(("00", "01")):
        _cloud_file(cache / f"map-{seq}.npz", 40, 2, seed=k)
    _cloud_file(cache / "map-07.npz", 6, 1, seed=7, step_m=30.0)
    _cloud_file(cache / "eval" / "qref-07.npz", 6, 1, seed=8, step_m=30.0)
    return cache


class _Interrupted(Exception):
    pass


@pytest.mark.parametrize("mining", ["bank", "batch"])
def test_train_aggregator_interrupted_and_started_again_equals_an_uninterrupted_run(tmp_path, agg_cache,
                                                                                    monkeypatch, capsys, mining):
    """Interrupted after the step-3 checkpoint and started again: the weights of one uninterrupted 6-step run (the
    generators, the anchors' order and the descriptor bank, refreshed at step 0 and 4, come from last.pt)."""
    torch = pytest.importorskip("torch")
    import train_aggregator

    init = _tiny_aggregator(tmp_path / "init.pt")

    def args(out):
        return ["--cache", str(agg_cache), "--out", str(tmp_path / out), "--stage", "pretrain", "--init", str(init),
                "--steps", "6", "--save-every", "3", "--bank-every", "4", "--mining", mining, "--places", "8",
                "--batch", "2", "--max-points", "32", "--threads", "1"]

    assert train_aggregator.main(args("whole")) == 0
    save = train_aggregator.save_checkpoint

    def save_then_stop(path, model, opt, step, *rest):
        save(path, model, opt, step, *rest)
        if step == 3:
            raise _Interrupted

    monkeypatch.setattr(train_aggregator, "save_checkpoint", save_then_stop)
    with pytest.raises(_Interrupted):
        train_aggregator.main(args("split"))
    monkeypatch.setattr(train_aggregator, "save_checkpoint", save)
    assert train_aggregator.main(args("split")) == 0
    assert "resumed at step 3" in capsys.readouterr().out
    whole = torch.load(tmp_path / "whole" / "last.pt", weights_only=False)
    split = torch.load(tmp_path / "split" / "last.pt", weights_only=False)
    assert whole["step"] == split["step"] == 6
    assert _same_weights(whole["model"], split["model"])
    assert [r["loss"] for r in whole["history"]] == [r["loss"] for r in split["history"]]

    old = {k: v for k, v in split.items() if k not in ("rng", "torch_rng", "order", "banks", "running")}
    old["step"] = 3
    torch.save(old, tmp_path / "split" / "last.pt")   # a checkpoint written before: resumes, with a warning
    assert train_aggregator.main(args("split")) == 0
    assert "holds no random states" in capsys.readouterr().out


def test_the_monitor_reads_the_eval_query_clouds_in_pre_training(tmp_path, agg_cache, capsys):
    pytest.importorskip("torch")
    import train_aggregator

    init = _tiny_aggregator(tmp_path / "init.pt")
    argv = ["--cache", str(agg_cache), "--out", str(tmp_path / "run"), "--stage", "pretrain", "--init", str(init),
            "--steps", "10", "--monitor-every", "10", "--places", "8", "--max-points", "32", "--threads", "1"]
    assert train_aggregator.main(argv) == 0
    out = capsys.readouterr().out
    assert "eval/qref-10.npz not found" in out and "qref-07" not in out   # 10's files are missing, and said so
    history = json.loads(out.splitlines()[-2])
    assert set(history["monitor_recall_at_1"]) == {"07"}


def test_hold_out_names_are_normalised_and_unknown_ones_refused(tmp_path):
    pytest.importorskip("torch")
    import train_aggregator
    from train_aggregator import held_out

    assert held_out("") == [] and held_out("3") == ["03"] and held_out(" 03, 5 ") == ["03", "05"]
    for bad, name in (("07", "07"), ("03,5x", "5x"), ("3;5", "3;5")):
        with pytest.raises(SystemExit, match=f"--hold-out.*{name} not among the training twins"):
            held_out(bad)
    with pytest.raises(SystemExit, match="no training twin"):
        held_out(",".join(train_aggregator.TRAIN_SEQS))
    with pytest.raises(SystemExit, match="--hold-out '11'"):   # before the cache is read
        train_aggregator.main(["--cache", str(tmp_path / "none"), "--out", str(tmp_path / "o"), "--stage",
                               "pretrain", "--hold-out", "11"])


# --------------------------------------------------------------------------------------------------- validate_verify


def test_validate_verify_ranks_as_the_verifier_does_and_refuses_what_it_does_not_apply(tmp_path):
    import validate_verify

    from voloc.verify import VerifyConfig

    s = np.array([[0.50, 0.45, 0.10, 0.45]])
    sim = np.array([[0.10, 0.60, 0.90, 0.60]])
    assert validate_verify.verified_ranking(s, sim, 0.0).tolist() == [[0, 1, 3, 2]]
    assert validate_verify.verified_ranking(s, sim, 0.2).tolist() == [[1, 3, 0, 2]]   # 0.57, 0.57, 0.52, 0.28
    top = np.array([[2, 3, 1]])   # the descriptor's order: ties keep it
    assert validate_verify.verified_ranking(s, sim, 0.2, top).tolist() == [[3, 1, 2]]
    assert VerifyConfig().descriptor_weight > 0   # so the default variant {} now weighs the descriptor in
    for key in ("top_k", "screen_k", "screen_cell_m", "screen_yaw_step_deg"):
        with pytest.raises(SystemExit, match=f"--variants: {key} .*change nothing"):
            validate_verify.main(["--case", "S", "M", "V", "--variants", json.dumps([{}, {key: 2}]),
                                  "--json", str(tmp_path / "v.json")])
    assert not (tmp_path / "v.json").exists()


# ----------------------------------------------------------------------------------------------- make_pseudo_queries


def test_make_pseudo_queries_reuses_a_finished_folder_only_with_its_settings(tmp_path, capsys):
    pytest.importorskip("embreex")
    import make_pseudo_queries as mpq

    (tmp_path / "poses").mkdir()
    (tmp_path / "poses" / "04.txt").write_text("")
    folder = tmp_path / "P" / "04"
    folder.mkdir(parents=True)
    old = {"step": 5.0, "keyframe_every": 3, "grid_px": 34, "max_range": 40.0, "depth_noise": 0.004, "seed": 0}
    (folder / "DONE").write_text(json.dumps({"config": old}))   # before --cast and --recorded-heights were recorded
    base = ["04", "--poses", str(tmp_path / "poses"), "--out", str(tmp_path / "P")]
    assert mpq.main(base) == 0
    out = capsys.readouterr().out
    assert "done already" in out and "not checked" in out
    for extra, key in ((["--seed", "1"], "seed"), (["--cast", "1"], "cast"), (["--step", "20"], "step"),
                       (["--grid-px", "20"], "grid_px")):
        with pytest.raises(SystemExit, match=f"other settings .*'{key}'"):
            mpq.main(base + extra)
    (folder / "DONE").write_text(json.dumps({"config": {**old, "cast": 0, "recorded_heights": False}}))
    assert mpq.main(base) == 0
    with pytest.raises(SystemExit, match="recorded_heights"):
        mpq.main(base + ["--recorded-heights"])


def test_extra_worlds_join_the_training_pool_and_test_drives_are_refused(tmp_path, agg_cache, capsys):
    pytest.importorskip("torch")
    import shutil

    import train_aggregator
    from train_aggregator import extra_worlds

    assert extra_worlds("") == [] and extra_worlds(" 00s7, 05s7 ") == ["00s7", "05s7"]
    for bad in ("07s7", "10s3", "00", "x0s7"):   # test drives in any world, a plain twin, no twin's number
        with pytest.raises(SystemExit, match=f"--extra-worlds.*{bad} not a training twin's drive"):
            extra_worlds(bad)
    shutil.copy(agg_cache / "map-01.npz", agg_cache / "map-00s7.npz")   # 00's drive in another world
    init = _tiny_aggregator(tmp_path / "init.pt")
    argv = ["--cache", str(agg_cache), "--stage", "pretrain", "--init", str(init), "--steps", "1", "--places", "8",
            "--max-points", "32", "--threads", "1"]
    assert train_aggregator.main(argv + ["--out", str(tmp_path / "a"), "--extra-worlds", "00s7"]) == 0
    out = capsys.readouterr().out
    assert "pretrain: 120 anchors" in out   # 40 + 40 + the extra world's 40
    assert "map: no clouds of 02, 03, 04, 05, 06, 08, 09 in" in out
    config = json.loads((tmp_path / "a" / "config.json").read_text())
    assert config["train_sequences"][-1] == "00s7"
    # holding a twin out holds out its drive in every world
    held = ["--out", str(tmp_path / "b"), "--extra-worlds", "00s7", "--hold-out", "00"]
    assert train_aggregator.main(argv + held) == 0
    assert "pretrain: 40 anchors" in capsys.readouterr().out
    # a named extra world without a cache file is refused (the training twins without one are only named)
    with pytest.raises(SystemExit, match=r"--extra-worlds: no map clouds for 05s7 .*map-05s7\.npz"):
        train_aggregator.main(argv + ["--out", str(tmp_path / "c"), "--extra-worlds", "00s7,05s7"])


def test_finetune_names_the_twins_without_query_clouds(tmp_path, agg_cache, capsys):
    """Fine-tuning reads query clouds of only the twins that have them; the others are named, not dropped silently."""
    pytest.importorskip("torch")
    import shutil

    import train_aggregator

    shutil.copy(agg_cache / "map-00.npz", agg_cache / "qref-00.npz")   # queries where the sub-maps are
    init = _tiny_aggregator(tmp_path / "init.pt")
    argv = ["--cache", str(agg_cache), "--out", str(tmp_path / "ft"), "--stage", "finetune", "--init", str(init),
            "--steps", "1", "--places", "8", "--max-points", "32", "--threads", "1"]
    assert train_aggregator.main(argv) == 0
    out = capsys.readouterr().out
    assert "qref: no clouds of 01, 02, 03, 04, 05, 06, 08, 09 in" in out
    assert "finetune: 40 anchors (qref)" in out


# --------------------------------------------------------------------------------------------------- road frames


def test_road_angles_follow_the_drive_and_leave_a_lone_sub_map_to_its_principal_axis():
    from road_frame import path_angle, submap_road_angles, to_road_frame

    a = np.radians(30.0)
    along = np.c_[np.cos(a), np.sin(a), 0.0] * (20.0 * np.arange(4))[:, None]
    centres = np.concatenate([along, [[500.0, 500.0, 0.0]]])   # the last one: another pass, 500 m away
    shuffled = [2, 1, 3, 0, 4]                 # files in another order than the drive's: frames give its order
    angles = submap_road_angles(centres[shuffled], np.array(shuffled))
    assert np.allclose(angles[:4], a)
    assert np.allclose(submap_road_angles(centres[:4][::-1], np.arange(4)), a - np.pi)   # driven the other way
    assert np.isnan(angles[4])
    assert np.isclose(path_angle(np.array([[0.0, 0.0], [1.0, -1.0]])), -np.pi / 4)
    assert np.isnan(path_angle(np.zeros((5, 2))))
    road = np.c_[np.linspace(-15, 15, 31) * np.cos(a), np.linspace(-15, 15, 31) * np.sin(a), np.ones(31), np.ones(31)]
    turned = to_road_frame(road, a)
    assert np.allclose(turned[:, 1], 0.0, atol=1e-5) and np.allclose(turned[:, 2:], 1.0)   # along x; rest kept
    assert np.allclose(to_road_frame(road, np.nan)[:, 1], 0.0, atol=1e-5)   # no angle: the principal axis


def test_a_cache_in_road_frames_gives_every_yaw_variant_the_same_cloud(tmp_path):
    """The variants of aggregator_data.py are the cloud under seeded yaws; turned into the road frame they are one
    cloud again. A query cache needs query_roads.py's angles, and without them says so."""
    from aggregator_data import CloudSet, rotate_crop, variant_yaw

    rng = np.random.default_rng(0)
    base = [np.c_[rng.uniform(-8, 8, (50, 2)), rng.uniform(-3, 3, 50)] for _ in range(3)]
    centres = np.c_[np.arange(3) * 20.0, np.zeros(3), np.zeros(3)]   # a drive along +x
    for kind in ("map", "qref"):
        clouds = [np.c_[rotate_crop(b, variant_yaw("05", k, v, kind)), np.zeros((50, 3))]
                  for k, b in enumerate(base) for v in range(3)]
        np.savez(tmp_path / f"{kind}-05.npz", points=np.concatenate(clouds).astype(np.float32),
                 offsets=np.cumsum([0] + [len(c) for c in clouds]), centres=centres, keys=np.arange(3),
                 frames=np.arange(3), variants=3)
    maps = CloudSet(tmp_path / "map-05.npz")
    for i in range(3):
        assert all(np.allclose(maps.cloud(i, v, road=True)[:, :3], base[i], atol=1e-4) for v in range(3))
    queries = CloudSet(tmp_path / "qref-05.npz")
    with pytest.raises(SystemExit, match="query_roads.py"):
        queries.cloud(0, 1, road=True)
    np.save(tmp_path / "qref-05.road.npy", np.full(3, np.pi / 2))   # these windows' cameras drove along +y
    turned = CloudSet(tmp_path / "qref-05.npz").cloud(2, 2, road=True)[:, :3]
    assert np.allclose(turned, np.c_[base[2][:, 1], -base[2][:, 0], base[2][:, 2]], atol=1e-4)


def test_a_road_frame_run_keeps_the_model_unturned_and_refuses_queries_without_angles(tmp_path, agg_cache, capsys):
    torch = pytest.importorskip("torch")
    import shutil

    import train_aggregator

    init = _tiny_aggregator(tmp_path / "init.pt")
    argv = ["--cache", str(agg_cache), "--out", str(tmp_path / "pre"), "--stage", "pretrain", "--init", str(init),
            "--steps", "1", "--places", "8", "--max-points", "32", "--threads", "1", "--road-frame"]
    assert train_aggregator.main(argv) == 0
    ck = torch.load(tmp_path / "pre" / "last.pt", weights_only=False)
    assert ck["config"]["canonical"] is False   # the clouds come turned; the model's own axis turn is off
    shutil.copy(agg_cache / "map-00.npz", agg_cache / "qref-00.npz")
    argv[argv.index("pretrain")] = "finetune"
    argv[argv.index(str(tmp_path / "pre"))] = str(tmp_path / "ft")
    with pytest.raises(SystemExit, match="no road angles for qref-00"):
        train_aggregator.main(argv)
    import export_aggregator   # the runtime feeds clouds unturned: such a model is refused, nothing written

    with pytest.raises(SystemExit, match="road-frame model"):
        export_aggregator.main(["--checkpoint", str(tmp_path / "pre" / "last.pt"), "--out", str(tmp_path / "e")])
    assert not (tmp_path / "e").exists()


# --------------------------------------------------------------------------------------------------- bad input


def test_train_aggregator_refuses_another_runs_checkpoint_and_what_is_not_one(tmp_path, agg_cache):
    torch = pytest.importorskip("torch")
    import train_aggregator

    init = _tiny_aggregator(tmp_path / "init.pt")
    def argv(stage="pretrain", steps="2", threads="1"):
        return ["--cache", str(agg_cache), "--out", str(tmp_path / "run"), "--init", str(init), "--steps", steps,
                "--places", "8", "--max-points", "32", "--threads", threads, "--stage", stage]

    assert train_aggregator.main(argv()) == 0
    before = (tmp_path / "run" / "last.pt").read_bytes()
    with pytest.raises(SystemExit, match=r"last.pt is another run's \(--stage 'pretrain' then, 'finetune' now\)"):
        train_aggregator.main(argv(stage="finetune"))
    with pytest.raises(SystemExit, match=r"\(--steps 2 then, 4 now\)"):   # the cosine schedule spans --steps
        train_aggregator.main(argv(steps="4"))
    assert (tmp_path / "run" / "last.pt").read_bytes() == before
    assert train_aggregator.main(argv(threads="2")) == 0   # how fast it runs may change

    (tmp_path / "notes.pt").write_text("not a checkpoint")
    torch.save({"weights": 1}, tmp_path / "other.pt")
    for path, said in ((tmp_path / "notes.pt", "not a torch checkpoint"), (tmp_path / "missing.pt", "no such file"),
                       (tmp_path / "other.pt", r"not a train_aggregator.py checkpoint .*has \['weights'\]")):
        with pytest.raises(SystemExit, match=f"--init {path}: {said}"):
            train_aggregator.main(["--cache", str(agg_cache), "--out", str(tmp_path / "new"), "--init", str(path),
                                   "--stage", "pretrain", "--steps", "2", "--places", "8", "--threads", "1"])


_OUT_OF_RANGE = [   # (script, its arguments with TMP for a scratch folder, what it must say)
    ("train_gpc", ["--data", "TMP/D", "--out", "TMP/O", "--crop", "-1"],
     "--crop must be a finite number >= 0, got -1.0"),
    ("train_gpc", ["--data", "TMP/D", "--out", "TMP/O", "--widths", "16", "0", "32"],
     "--widths must be an integer >= 1, got 0"),
    ("train_gpc", ["--data", "TMP/D", "--out", "TMP/O", "--lr", "nan"], "--lr must be a finite number > 0, got nan"),
    ("train_gpc", ["--data", "TMP/D", "--out", "TMP/O", "--steps", "0"], "--steps must be an integer >= 1, got 0"),
    ("train_aggregator", ["--cache", "TMP/C", "--out", "TMP/O", "--stage", "pretrain", "--places", "1"],
     "--places must be an integer >= 2, got 1"),
    ("train_aggregator", ["--cache", "TMP/C", "--out", "TMP/O", "--stage", "pretrain", "--feature-dropout", "1.5"],
     "--feature-dropout must be a finite number in [0, 1], got 1.5"),
    ("train_aggregator", ["--cache", "TMP/C", "--out", "TMP/O", "--stage", "pretrain", "--max-points", "2"],
     "--max-points must be an integer >= 3, got 2"),
    ("train_aggregator", ["--cache", "TMP/C", "--out", "TMP/O", "--stage", "pretrain", "--threads", "0"],
     "--threads must be an integer >= 1, got 0"),
    ("make_pseudo_queries", ["04", "--poses", "TMP/P", "--out", "TMP/O", "--grid-px", "0"],
     "--grid-px must be an integer >= 1, got 0"),
    ("make_pseudo_queries", ["04", "--poses", "TMP/P", "--out", "TMP/O", "--depth-noise", "-0.1"],
     "--depth-noise must be a finite number >= 0, got -0.1"),
    ("validate_aggregator", ["TMP/c.pt", "--cache", "TMP/C", "--threads", "0"], "--threads must be an integer >= 1"),
    ("validate_verify", ["--case", "S", "M", "V", "--json", "TMP/o.json", "--every", "0"],
     "--every must be an integer >= 1, got 0"),
    ("validate_verify", ["--case", "S", "M", "V", "--json", "TMP/o.json", "--k", "10,x"],
     "--k must be comma-separated whole numbers >= 1, got '10,x'"),
    ("make_queries", ["05", "--twins", "TMP/T", "--out", "TMP/O", "--step", "0"],
     "--step must be a finite number > 0, got 0.0"),
    ("make_queries", ["05", "--twins", "TMP/T", "--out", "TMP/O", "--step", "inf"],
     "--step must be a finite number > 0, got inf"),
    ("make_submaps", ["--poses", "TMP/P", "--out", "TMP/O", "--workers", "0"],
     "--workers must be an integer >= 1, got 0"),
    ("export_gpc", ["--random-init", "--out", "TMP/O", "--max-range", "-5"],
     "--max-range must be a finite number > 0, got -5.0"),
    ("aggregator_data", ["00", "--submaps", "TMP", "--queries", "TMP", "--out", "TMP/O", "--variants", "0"],
     "--variants must be an integer >= 1, got 0"),
]


@pytest.mark.parametrize("script, argv, said", _OUT_OF_RANGE, ids=[f"{c[0]}{c[1][-2]}" for c in _OUT_OF_RANGE])
def test_the_tools_refuse_a_number_out_of_range_naming_the_option_before_any_work(script, argv, said, tmp_path,
                                                                                   capsys):
    pytest.importorskip("torch" if script in ("train_gpc", "train_aggregator", "validate_aggregator", "export_gpc")
                        else "numpy")
    if script == "make_pseudo_queries":
        pytest.importorskip("embreex")
    module = __import__(script)
    with pytest.raises(SystemExit) as info:
        module.main([a.replace("TMP", str(tmp_path)) for a in argv])
    assert info.value.code == 2 and said in capsys.readouterr().err
    assert not any(tmp_path.iterdir())   # refused before anything was made


def test_a_non_finite_loss_stops_training_before_the_weights_change(tmp_path, agg_cache, monkeypatch):
    torch = pytest.importorskip("torch")
    import train_aggregator

    init = _tiny_aggregator(tmp_path / "init.pt")
    argv = ["--cache", str(agg_cache), "--out", str(tmp_path / "run"), "--init", str(init), "--stage", "pretrain",
            "--steps", "4", "--save-every", "2", "--places", "8", "--max-points", "32", "--threads", "1"]
    real, calls = train_aggregator.batch_loss, []

    def nan_at_step_3(*args, **kwargs):
        calls.append(1)
        loss = real(*args, **kwargs)
        return loss * float("nan") if len(calls) == 3 else loss

    monkeypatch.setattr(train_aggregator, "batch_loss", nan_at_step_3)
    with pytest.raises(SystemExit, match="loss nan at step 3: stopped"):
        train_aggregator.main(argv)
    saved = torch.load(tmp_path / "run" / "last.pt", weights_only=False)
    assert saved["step"] == 2 and all(torch.isfinite(v).all() for v in saved["model"].values())


def test_train_gpc_does_not_overwrite_a_run_without_resume(tmp_path):
    pytest.importorskip("torch")
    import train_gpc

    data = _submap_folder(tmp_path / "S" / "05", "05", 0)
    assert train_gpc.main(_gpc_args([data], tmp_path / "run", 2)) == 0
    before = (tmp_path / "run" / "last.pt").read_bytes()
    with pytest.raises(SystemExit, match="run/last.pt exists: add --resume"):
        train_gpc.main(_gpc_args([data], tmp_path / "run", 1))
    assert (tmp_path / "run" / "last.pt").read_bytes() == before
    with pytest.raises(SystemExit):   # argparse: exit 2, the message on stderr
        train_gpc.main(_gpc_args([data], tmp_path / "other", 0))
    (tmp_path / "afile").write_text("")
    with pytest.raises(SystemExit, match="--cache .*afile: not a folder"):
        train_gpc.main(_gpc_args([data], tmp_path / "other", 1)[:-2] + ["--cache", str(tmp_path / "afile")])
    (tmp_path / "junk.pt").write_text("junk")
    import export_gpc

    with pytest.raises(SystemExit, match=f"--checkpoint {tmp_path / 'junk.pt'}: not a torch checkpoint"):
        export_gpc.main(["--checkpoint", str(tmp_path / "junk.pt"), "--out", str(tmp_path / "exported")])
    assert not (tmp_path / "exported").exists()


def test_the_data_scripts_check_every_name_before_the_first_long_step(tmp_path, capsys):
    import aggregator_data
    import make_queries
    import make_submaps

    poses = tmp_path / "poses"
    poses.mkdir()
    (poses / "00.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n")
    with pytest.raises(SystemExit):
        make_submaps.main(["--poses", str(poses), "--out", str(tmp_path / "S"), "--sequences", "00", "7"])
    assert "--sequences 7: no 7.txt in --poses" in capsys.readouterr().err and not (tmp_path / "S").exists()

    twins = tmp_path / "twins"
    (twins / "sequences" / "05").mkdir(parents=True)
    with pytest.raises(SystemExit):
        make_queries.main(["--twins", str(twins), "--out", str(tmp_path / "Q"), "05"])   # no poses/05.txt
    assert "05: no camera twin" in capsys.readouterr().err and not (tmp_path / "Q").exists()
    (twins / "poses").mkdir()
    (twins / "poses" / "05.txt").write_text("")
    (tmp_path / "Q" / "05").mkdir(parents=True)
    (tmp_path / "Q" / "05" / "DONE").write_text(json.dumps({"windows": 3, "step_m": 5.0}))
    with pytest.raises(SystemExit, match="cut every 5 m, not --step 20"):
        make_queries.main(["--twins", str(twins), "--out", str(tmp_path / "Q"), "--step", "20", "05"])

    for extra, said in ((["--kinds", "maps"], "--kinds maps: not one of map, view, qraw, qref"),
                        (["--kinds", "map", "--submaps", str(tmp_path / "none")], "--submaps .*none: no such folder")):
        argv = ["--submaps", str(tmp_path), "--queries", str(tmp_path), "--out", str(tmp_path / "C"), *extra, "00"]
        with pytest.raises(SystemExit):
            aggregator_data.main(argv)
        assert __import__("re").search(said, capsys.readouterr().err), said
    assert not (tmp_path / "C").exists()
