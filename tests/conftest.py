"""Shared fixtures: the real KITTI excerpts in ../shared/data/kitti (read at run time, never copied here)."""

from __future__ import annotations

from pathlib import Path

import pytest

KITTI_ROOT = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti"


@pytest.fixture(scope="session")
def kitti_root() -> Path:
    """Root of the real KITTI excerpts (``sequences/``, ``poses/``); skips the test where they are absent."""
    if not (KITTI_ROOT / "sequences").is_dir():
        pytest.skip(f"real KITTI excerpts not found at {KITTI_ROOT}")
    return KITTI_ROOT


EXPORT_DIR = Path(__file__).resolve().parents[1] / "tools" / "export"


@pytest.fixture(scope="session")
def untrained_gpc(tmp_path_factory):
    """An untrained GPC exported to ONNX (fp32 encoder, int8 encoder, decoder) with the project's own export
    code: ``(torch model, {"encoder", "encoder_int8", "decoder": path})``. Skips without torch and onnx."""
    import sys

    torch = pytest.importorskip("torch")
    pytest.importorskip("onnx")
    sys.path.insert(0, str(EXPORT_DIR))
    import export_gpc
    from gpc_model import GPCAutoencoder

    torch.set_num_threads(1)
    torch.manual_seed(0)
    model = GPCAutoencoder().eval()
    out = tmp_path_factory.mktemp("gpc_models")
    paths = {"encoder": out / "gpc_encoder.onnx", "encoder_int8": out / "gpc_encoder.int8.onnx",
             "decoder": out / "gpc_decoder.onnx"}
    export_gpc.export_encoder(model.encoder, paths["encoder"])
    export_gpc.quantize_encoder(paths["encoder"], paths["encoder_int8"])
    export_gpc.export_decoder(model.decoder, paths["decoder"])
    return model, paths
