"""A researcher's own objects, for recordings that have none of their own (a bag, a TUM RGB-D
sequence): the models (`--models DIR`) and each frame's boxes (`--boxes CSV`, keyed by stamp)."""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from workbench.core.options import option
from workbench.core.records import Detection, ObjectModel
from workbench.datasets.base import DatasetError

BOXES_HEADER = ("stamp", "class", "x1", "y1", "x2", "y2")  # then an optional score


@dataclass
class ObjectOptions:
    """The objects of a recording without curated ones; shared by the formats that take them."""

    models: Path | None = option(
        None,
        "--models",
        type=Path,
        help="the objects' models: a folder of PLY / OBJ / GLB files (names = classes), a folder of model folders, a YCB-Video or BOP root",
    )
    boxes: Path | None = option(
        None,
        "--boxes",
        type=Path,
        help="each frame's object boxes: a CSV 'stamp,class,x1,y1,x2,y2[,score]' (stamp in seconds, pixels), matched to the frame nearest in time",
    )


def load_model_set(path: Path) -> tuple[list[str], dict[str, ObjectModel]]:
    """The models of a YCB-Video root (models/<class>/, classes.txt), a BOP root (models/obj_*.ply +
    models_info.json), a folder of model folders, or a folder of PLY / OBJ files (names = stems):
    (class names in order, name -> model)."""
    from workbench.core.objects import ModelError, load_mesh_and_appearance, load_models, model_of, model_points
    from workbench.datasets.bop.dataset import is_bop_root, load_bop_models

    path = Path(path)
    if is_bop_root(path):
        models = load_bop_models(path)
        return list(models), models
    if (path / "models").is_dir() and (path / "classes.txt").is_file():  # a YCB-Video root
        from workbench.datasets.ycbv import read_classes

        classes = read_classes(path / "classes.txt")
        return classes, load_models(path / "models", classes)
    if not path.is_dir():
        raise ModelError(f"{path}: not a folder of models (a YCB-Video root, a BOP root, or a folder of PLY / OBJ files)")
    files = _mesh_files(path)
    if files:
        models = {}
        for f in files:
            mesh, appearance, problem = load_mesh_and_appearance(f)
            models[f.stem] = model_of(f.stem, model_points(mesh), mesh if len(mesh.faces) else None, appearance, problem)
        return list(models), models
    models = load_models(path)
    return list(models), models


def model_set_names(path: Path) -> list[str]:
    """The class names `load_model_set` gives the folder, read without loading a mesh (for choosing a
    front end before the dataset opens); [] where it is no model set."""
    from workbench.core.objects import model_folder_names
    from workbench.datasets.bop.dataset import bop_class_names, is_bop_root

    path = Path(path)
    if is_bop_root(path):
        return bop_class_names(path)
    if (path / "models").is_dir() and (path / "classes.txt").is_file():
        from workbench.datasets.ycbv import read_classes

        return read_classes(path / "classes.txt")
    if not path.is_dir():
        return []
    return [f.stem for f in _mesh_files(path)] or model_folder_names(path)


def _mesh_files(folder: Path) -> list[Path]:
    """The PLY / OBJ files directly in `folder` (a model set named by its files' stems)."""
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in (".ply", ".obj", ".glb", ".gltf") and p.is_file())


def nearest_index(sorted_vals: np.ndarray, queries: np.ndarray) -> np.ndarray:
    """Index (into sorted_vals, not empty) of each query's nearest value; a tie goes to the earlier."""
    i = np.clip(np.searchsorted(sorted_vals, queries), 1, len(sorted_vals) - 1) if len(sorted_vals) > 1 else np.zeros(len(queries), int)
    if len(sorted_vals) > 1:
        i = np.where(np.abs(sorted_vals[i - 1] - queries) <= np.abs(sorted_vals[i] - queries), i - 1, i)
    return i


@dataclass
class BoxTable:
    """Boxes keyed by stamp (seconds): `at(stamp, tolerance)` gives those of the nearest stamp."""

    stamps: np.ndarray  # (M,) sorted, unique
    boxes: list[list[Detection]]  # per stamp

    @classmethod
    def read(cls, path: Path, classes: list[str] | None = None) -> "BoxTable":
        """A boxes CSV (BOXES_HEADER, then an optional score); DatasetError naming the file and line."""
        path = Path(path)
        if not path.is_file():
            raise DatasetError(f"--boxes {path}: no such file")
        by_stamp: dict[float, list[Detection]] = {}
        with open(path, newline="", encoding="utf-8", errors="replace") as f:
            rows = csv.reader(f)
            header = [c.strip() for c in next(rows, [])]
            if tuple(header[:6]) != BOXES_HEADER:
                raise DatasetError(f"{path}:1: expected the header {','.join(BOXES_HEADER)}[,score], found {','.join(header)[:80]!r}")
            for lineno, row in enumerate(rows, 2):
                if not row or not "".join(row).strip():
                    continue
                stamp, det = _box_row(path, lineno, row, classes)
                by_stamp.setdefault(stamp, []).append(det)
        if not by_stamp:
            raise DatasetError(f"{path}: no boxes in it")
        stamps = np.array(sorted(by_stamp))
        return cls(stamps, [by_stamp[s] for s in stamps])

    def at(self, stamp: float, tolerance: float) -> list[Detection]:
        """The boxes of the stamp nearest `stamp`, if within `tolerance` seconds; else none."""
        j = int(nearest_index(self.stamps, np.array([stamp]))[0])
        return list(self.boxes[j]) if abs(self.stamps[j] - stamp) <= tolerance else []


def _box_row(path: Path, lineno: int, row: list[str], classes: list[str] | None) -> tuple[float, Detection]:
    where = f"{path}:{lineno}"
    if len(row) not in (6, 7):
        raise DatasetError(f"{where}: expected 6 or 7 columns (stamp,class,x1,y1,x2,y2[,score]), found {len(row)}")
    name = row[1].strip()
    if classes is not None and name not in classes:
        raise DatasetError(f"{where}: class {name!r} has no model (the models: {', '.join(classes[:12])})")
    try:
        v = [float(row[0]), *map(float, row[2:6])]
        score = float(row[6]) if len(row) == 7 else None
    except ValueError:
        raise DatasetError(f"{where}: not a number in {','.join(row)[:80]!r}") from None
    if not np.all(np.isfinite(v)) or (score is not None and not np.isfinite(score)):
        raise DatasetError(f"{where}: NaN or infinite value")
    x1, y1, x2, y2 = v[1:]
    if x2 <= x1 or y2 <= y1:
        raise DatasetError(f"{where}: an empty box ({x1:g},{y1:g})-({x2:g},{y2:g}): x2 > x1 and y2 > y1")
    return v[0], Detection(name, (x1, y1, x2, y2), score=score)
