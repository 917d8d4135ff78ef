from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("WORKBENCH_SHARED", ROOT.parent / "shared"))
YCBV = SHARED / "data" / "ycbv"


@pytest.fixture(scope="session", autouse=True)
def _engine_cache(tmp_path_factory):
    """The MHPE front end's exported engine files (one per weights file: the tests make many) go
    to a temporary folder, not the user's cache."""
    if "WORKBENCH_CACHE" in os.environ:
        yield
        return
    os.environ["WORKBENCH_CACHE"] = str(tmp_path_factory.mktemp("engine-cache"))
    yield
    os.environ.pop("WORKBENCH_CACHE", None)


@pytest.fixture(scope="session")
def ycbv_root() -> Path:
    if not (YCBV / "classes.txt").is_file():
        pytest.skip(f"real YCB-Video data not found at {YCBV} (../shared/data/ycbv beside the checkout)")
    return YCBV


@pytest.fixture(scope="session")
def small_scene():
    from workbench.datasets.synthetic import SyntheticConfig, SyntheticDataset

    return SyntheticDataset(SyntheticConfig(frames=40, seed=3))
