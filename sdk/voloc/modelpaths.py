"""Where voloc finds its ONNX models: the one resolver that every stage (GPC encoder, aggregator, map builder,
server) asks.

A model file ``NAME`` is looked for, in order:

1. in ``$VOLOC_MODELS``, when it is set: a folder of models you exported or trained yourself;
2. in the models shipped with the package: the repository's top-level ``models/`` folder is installed as the
   package ``voloc.models`` (see ``[tool.setuptools]`` in pyproject.toml), found with ``importlib``;
3. in the top-level ``models/`` of a source checkout (``sdk/`` on ``sys.path``, or an editable install made
   before that mapping existed, where ``voloc.models`` cannot be imported).

A file missing from ``$VOLOC_MODELS`` is taken from the shipped models, with a warning in the log, so the
variable can override one model without copying the others. :func:`model_path` returns the first existing
candidate, else the path where the file was expected first (so the caller's "not found" error names it).
"""

from __future__ import annotations

import importlib.util
import logging
import os
from pathlib import Path

log = logging.getLogger("voloc.models")

MODELS_ENV = "VOLOC_MODELS"
MODELS_PACKAGE = "voloc.models"


def shipped_models_dir() -> Path | None:
    """The folder of the models that came with the installed package, or None where there is none."""
    try:
        spec = importlib.util.find_spec(MODELS_PACKAGE)
    except (ImportError, ValueError):
        spec = None
    if spec is not None and spec.submodule_search_locations:
        for location in spec.submodule_search_locations:
            if Path(location).is_dir():
                return Path(location)
    checkout = Path(__file__).resolve().parents[2] / "models"  # sdk/voloc/modelpaths.py -> the repository root
    return checkout if checkout.is_dir() else None


def models_dir() -> Path:
    """The folder models are looked for in first: ``$VOLOC_MODELS`` when set, else the shipped models."""
    if os.environ.get(MODELS_ENV):
        return Path(os.environ[MODELS_ENV])
    shipped = shipped_models_dir()
    return shipped if shipped is not None else Path(__file__).resolve().parent / "models"


def model_path(name: str) -> Path:
    """The file of model ``name`` (e.g. ``"gpc_encoder.int8.onnx"``) by the order of the module docstring."""
    override = Path(os.environ[MODELS_ENV]) if os.environ.get(MODELS_ENV) else None
    shipped = shipped_models_dir()
    candidates = [folder / name for folder in (override, shipped) if folder is not None]
    for path in candidates:
        if path.is_file():
            if override is not None and path.parent != override:
                log.warning("%s is not in $%s=%s; using the shipped %s", name, MODELS_ENV, override, path)
            return path
    return candidates[0] if candidates else models_dir() / name
