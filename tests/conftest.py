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
