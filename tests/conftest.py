"""Shared test fixtures."""

from __future__ import annotations

import nudgeseg  # noqa: F401  (before numpy: pins OpenBLAS's kernels, nudgeseg/_process.py)

# isort: split
import os
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"
YCB_DIR = SHARED / "data" / "ycb"
FLOW_DIR = SHARED / "data" / "flow"


@pytest.fixture(scope="session")
def ycb_dir() -> Path:
    """The nine YCB scans in ../shared/data/ycb (read from there, never committed)."""
    if not YCB_DIR.is_dir():
        pytest.skip(f"YCB objects not found at {YCB_DIR}")
    return YCB_DIR
