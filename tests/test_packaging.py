"""An installed voloc finds its models: pyproject.toml ships the top-level models/ as ``voloc.models`` and names
every package; ``voloc.modelpaths`` resolves $VOLOC_MODELS, then the installed models, then the checkout's."""

from __future__ import annotations

import fnmatch
import importlib.machinery
import logging
from pathlib import Path

import pytest

from voloc import modelpaths
from voloc.aggregate import AGGREGATOR_FILE, default_aggregator_path, models_dir
from voloc.gpccli import DEFAULT_ENCODER, default_encoder_path

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def pyproject() -> dict:
    tomllib = pytest.importorskip("tomllib")
    return tomllib.loads((REPO / "pyproject.toml").read_text())


def test_every_package_and_model_file_is_shipped(pyproject):
    setup = pyproject["tool"]["setuptools"]
    on_disk = {".".join(p.parent.relative_to(REPO / "sdk").parts)
               for p in (REPO / "sdk" / "voloc").rglob("__init__.py")}
    assert set(setup["packages"]) == on_disk | {"voloc.models"}
    assert setup["package-dir"]["voloc.models"] == "models" and (REPO / "models").is_dir()
    patterns = setup["package-data"]["voloc.models"]
    files = [p.name for p in (REPO / "models").iterdir() if p.is_file()]
    assert any(f.endswith(".onnx") for f in files)
    unshipped = [f for f in files if not any(fnmatch.fnmatch(f, pat) for pat in patterns)]
    assert not unshipped, f"models/ files that a wheel would leave out: {unshipped}"


def test_the_quick_start_extra_has_the_demo_server(pyproject):
    sim = " ".join(pyproject["project"]["optional-dependencies"]["sim"])
    assert "fastapi" in sim and "uvicorn" in sim and "tqdm" in sim


def test_installed_models_are_found_through_the_package(tmp_path, monkeypatch):
    installed = tmp_path / "site-packages" / "voloc" / "models"
    installed.mkdir(parents=True)
    (installed / DEFAULT_ENCODER).write_bytes(b"onnx")
    real_find_spec = modelpaths.importlib.util.find_spec

    def find_spec(name, *args):
        if name == modelpaths.MODELS_PACKAGE:
            spec = importlib.machinery.ModuleSpec(name, None, is_package=True)
            spec.submodule_search_locations = [str(installed)]
            return spec
        return real_find_spec(name, *args)

    monkeypatch.delenv(modelpaths.MODELS_ENV, raising=False)
    monkeypatch.setattr(modelpaths.importlib.util, "find_spec", find_spec)
    assert modelpaths.shipped_models_dir() == installed
    assert models_dir() == installed
    assert default_encoder_path() == installed / DEFAULT_ENCODER
    assert default_aggregator_path() == installed / AGGREGATOR_FILE  # missing: where it was expected


def test_a_source_checkout_falls_back_to_the_top_level_models(monkeypatch):
    if Path(modelpaths.__file__).resolve().parents[2] != REPO:
        pytest.skip("voloc is installed from a wheel here (as in CI), not run from this checkout")
    monkeypatch.delenv(modelpaths.MODELS_ENV, raising=False)
    monkeypatch.setattr(modelpaths.importlib.util, "find_spec", lambda name, *args: None)
    assert modelpaths.shipped_models_dir() == REPO / "models"
    assert default_encoder_path() == REPO / "models" / DEFAULT_ENCODER


def test_voloc_models_overrides_file_by_file(tmp_path, monkeypatch, caplog):
    monkeypatch.setenv(modelpaths.MODELS_ENV, str(tmp_path))
    (tmp_path / AGGREGATOR_FILE).write_bytes(b"onnx")
    assert models_dir() == tmp_path
    assert default_aggregator_path() == tmp_path / AGGREGATOR_FILE
    shipped = modelpaths.shipped_models_dir()
    with caplog.at_level(logging.WARNING, logger="voloc.models"):
        encoder = default_encoder_path()
    if shipped is not None and (shipped / DEFAULT_ENCODER).is_file():
        assert encoder == shipped / DEFAULT_ENCODER and "not in $VOLOC_MODELS" in caplog.text
    else:
        assert encoder == tmp_path / DEFAULT_ENCODER
    assert modelpaths.model_path("nothing.onnx") == tmp_path / "nothing.onnx"  # named where it was expected
