from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("WORKBENCH_SHARED", ROOT.parent / "shared"))
YCBV = SHARED / "data" / "ycbv"


@pytest.fixture(scope="session")
def ycbv_root() -> Path:
    if not (YCBV / "classes.txt").is_file():
        pytest.skip(f"real YCB-Video data not found at {YCBV} (../shared/data/ycbv beside the checkout)")
    return YCBV


@pytest.fixture(scope="session")
def small_scene():
    from workbench.datasets.synthetic import SyntheticConfig, SyntheticDataset

    return SyntheticDataset(SyntheticConfig(frames=40, seed=3))
