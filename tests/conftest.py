from __future__ import annotations

import os
from pathlib import Path

import pytest


def _share_the_cores() -> None:
    """Under pytest-xdist the workers share the cores: each worker, and every process it starts,
    gets its share of threads (OpenMP threads spinning on a core another worker needs slow both
    down many times over; STACK-NOTES)."""
    workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
    if workers > 1:
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
        for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "POLARS_MAX_THREADS"):
            os.environ.setdefault(var, str(max(1, cores // workers)))


_share_the_cores()  # before any test module imports torch

# the files by their summed test time (--durations=0, 2026-12-24), longest first: xdist's loadfile
# hands them out in this order, so the last file a worker starts is a short one (a file left out
# goes last: add it here by its measured time)
SLOW_FIRST = (
    "test_mhpe.py",
    "test_browser.py",
    "test_hardening.py",
    "test_run_lock.py",
    "test_detector.py",
    "test_compare_recording.py",
    "test_process.py",
    "test_rgbd_odometry.py",
    "test_docs.py",
    "test_batch.py",
    "test_textures.py",
    "test_failures.py",
    "test_recording.py",
    "test_mhpe_ycbv.py",
    "test_backends.py",
    "test_fixed_lag.py",
    "test_extending.py",
    "test_ycbv.py",
    "test_tum_rgbd.py",
    "test_bag.py",
    "test_degradation.py",
    "test_mhpe_engine.py",
    "test_layout.py",
    "test_mhpe_shipped.py",
    "test_fuzz.py",
    "test_spec.py",
)


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(SLOW_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: each file's own order kept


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


@pytest.fixture(scope="module")
def ray_instance():
    """One local Ray for a test module's in-process batches (a batch uses a Ray it finds running
    and leaves it so): each batch would otherwise start and stop its own, ~6 s each."""
    import ray

    ray.init(address="local", num_cpus=2, include_dashboard=False, object_store_memory=256 * 1024 * 1024, log_to_driver=False)
    yield
    ray.shutdown()
