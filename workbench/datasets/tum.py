"""TUM trajectory files (`t tx ty tz qx qy qz qw`), read with line-numbered errors, written by evo."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from workbench.core.geometry import QuaternionError, inv, pose_from_quat
from workbench.datasets.base import DatasetError


def read_tum(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(timestamps (N,), poses T (N, 4, 4)). Raises DatasetError naming the file and line."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: trajectory file does not exist")
    stamps, poses = [], []
    with open(path, encoding="utf-8", errors="replace") as f:
        for lineno, line in enumerate(f, 1):
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            parts = line.replace(",", " ").split()
            if len(parts) != 8:
                raise DatasetError(f"{path}:{lineno}: expected 8 numbers 't tx ty tz qx qy qz qw', found {len(parts)}")
            try:
                v = np.array([float(p) for p in parts])
            except ValueError:
                raise DatasetError(f"{path}:{lineno}: not a number in {line[:60]!r}") from None
            if not np.all(np.isfinite(v)):
                raise DatasetError(f"{path}:{lineno}: NaN or infinite value")
            try:
                poses.append(pose_from_quat(v[[7, 4, 5, 6]], v[1:4]))
            except QuaternionError as exc:
                raise DatasetError(f"{path}:{lineno}: {exc}") from None
            stamps.append(v[0])
    if not poses:
        raise DatasetError(f"{path}: no poses in trajectory file")
    stamps = np.array(stamps)
    if np.any(np.diff(stamps) <= 0):
        bad = int(np.argmax(np.diff(stamps) <= 0)) + 2
        raise DatasetError(f"{path}: timestamps must increase (pose {bad} is not after pose {bad - 1})")
    return stamps, np.stack(poses)


def to_evo(stamps: np.ndarray, poses: np.ndarray):
    from evo.core.trajectory import PoseTrajectory3D

    return PoseTrajectory3D(poses_se3=[np.asarray(T) for T in poses], timestamps=np.asarray(stamps, dtype=float))


def write_tum(path: Path, stamps: np.ndarray, poses: np.ndarray) -> None:
    from evo.tools import file_interface

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    file_interface.write_tum_trajectory_file(str(path), to_evo(stamps, poses))


def relative_motions(poses: np.ndarray) -> np.ndarray:
    """Between consecutive poses: T_{k-1}^-1 T_k, shape (N-1, 4, 4)."""
    return np.einsum("nij,njk->nik", inv(poses[:-1]), poses[1:])
