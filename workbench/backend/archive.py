"""Observations a fixed-lag back end is done with, kept compactly until the final estimate.

An observation leaves the live set when its camera has been marginalised and it is older than the
object's switch window: nothing re-checks it any more, but `choices.parquet`'s active_final and
mahalanobis still need its components at the final landmark estimate. Here it is a few numpy rows
(its components' poses, log-normalisers and an index into the shared square-root informations)
instead of Python and gtsam objects; full chunks go to .npz files in `spill_dir` when one is given
(the run folder), so resident memory does not grow with the sequence's length. Files are read back
with allow_pickle=False.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from workbench.backend.maxmix import MaxMixture

NONE = -1  # "no component" (chosen / active_online) in the int columns


def _opt(v: int | None) -> int:
    return NONE if v is None else int(v)


def _back(v: int) -> int | None:
    return None if v == NONE else int(v)


class ObservationArchive:
    def __init__(self, spill_dir: Path | None = None, chunk: int = 2000, keep: bool = True):
        self.spill_dir = spill_dir
        self.keep = keep  # False: count only (a run without tables needs no final choices)
        self.chunk = chunk
        self.objects: list[str] = []
        self._object_index: dict[str, int] = {}
        self._sqrt: list[np.ndarray] = []  # the distinct square-root informations (few: one per object and width)
        self._sqrt_index: dict[int, int] = {}  # id() of an array in _sqrt (kept alive there) -> its index
        self._files: list[Path] = []
        self._count = 0
        self._reset()

    def _reset(self) -> None:
        self._rows: list[tuple[int, int, int, int, int, int]] = []  # frame, camera, object, n, chosen, active_online
        self._poses: list[np.ndarray] = []  # (K, 4, 4) per observation
        self._log_norm: list[np.ndarray] = []
        self._sqrt_of: list[list[int]] = []

    def __len__(self) -> int:
        return self._count

    def add(self, frame: int, camera: int, obj: str, mixture: MaxMixture, chosen: int | None, active_online: int | None) -> None:
        self._count += 1
        if not self.keep:
            return
        o = self._object_index.setdefault(obj, len(self.objects))
        if o == len(self.objects):
            self.objects.append(obj)
        self._rows.append((frame, camera, o, mixture.n_hypotheses, _opt(chosen), _opt(active_online)))  # a null component: one more than n
        self._poses.append(np.stack([z.matrix() for z in mixture.measurements]))
        self._log_norm.append(mixture.log_norm)
        self._sqrt_of.append([self._sqrt_id(L) for L in mixture.sqrt_info])
        if self.spill_dir is not None and len(self._rows) >= self.chunk:
            self._spill()

    def _sqrt_id(self, L: np.ndarray) -> int:
        # MaxMixture already shares one array per distinct covariance: its identity is the key
        i = self._sqrt_index.get(id(L))
        if i is None:
            i = self._sqrt_index[id(L)] = len(self._sqrt)
            self._sqrt.append(L)
        return i

    def _pack(self) -> dict[str, np.ndarray]:
        sizes = np.array([len(p) for p in self._poses], dtype=np.int64)
        return {
            "rows": np.array(self._rows, dtype=np.int64).reshape(-1, 6),
            "offsets": np.concatenate([[0], np.cumsum(sizes)]),
            "poses": np.concatenate(self._poses) if self._poses else np.zeros((0, 4, 4)),
            "log_norm": np.concatenate(self._log_norm) if self._log_norm else np.zeros(0),
            "sqrt_of": np.concatenate([np.asarray(s, dtype=np.int64) for s in self._sqrt_of]) if self._sqrt_of else np.zeros(0, np.int64),
        }

    def _spill(self) -> None:
        self.spill_dir.mkdir(parents=True, exist_ok=True)
        path = self.spill_dir / f"chunk-{len(self._files):06d}.npz"
        np.savez(path, **self._pack())
        self._files.append(path)
        self._reset()

    def chunks(self) -> Iterator[dict[str, np.ndarray]]:
        if not self.keep and self._count:
            raise RuntimeError("this archive kept no observations (made with keep=False)")
        for path in self._files:
            with np.load(path, allow_pickle=False) as z:
                yield {k: z[k] for k in z.files}
        if self._rows:
            yield self._pack()

    def __iter__(self) -> Iterator[tuple[int, int, str, MaxMixture, int | None, int | None]]:
        """(frame, camera, object, mixture, chosen, active_online) of each archived observation, in
        the order they were added (one chunk in memory at a time)."""
        for c in self.chunks():
            off = c["offsets"]
            for i, (frame, camera, o, n, chosen, online) in enumerate(c["rows"].tolist()):
                a, b = off[i], off[i + 1]
                mix = MaxMixture.from_arrays(c["poses"][a:b], [self._sqrt[s] for s in c["sqrt_of"][a:b]], c["log_norm"][a:b], n)
                yield frame, camera, self.objects[o], mix, _back(chosen), _back(online)

    def remove_files(self) -> None:
        for path in self._files:
            path.unlink(missing_ok=True)
        self._files = []
        if self.spill_dir is not None and self.spill_dir.is_dir() and not any(self.spill_dir.iterdir()):
            self.spill_dir.rmdir()
