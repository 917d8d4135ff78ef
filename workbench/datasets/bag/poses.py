"""Poses over time: odometry and tf series sampled at frame stamps, and stamp pairing."""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from workbench.core.geometry import interpolate_pose
from workbench.datasets.bag.reader import ODOMETRY_MAX_GAP_S, _stamp_of, pose_matrix
from workbench.datasets.bag.topics import Topic
from workbench.datasets.user_objects import nearest_index

log = logging.getLogger("workbench.bag")


# --- poses: odometry and tf -----------------------------------------------------------------------


@dataclass
class PoseSeries:
    """Poses at stamps (ns, increasing), sampled at any stamp."""

    stamps: np.ndarray
    poses: np.ndarray

    @classmethod
    def of(cls, pairs: list[tuple[int, np.ndarray]]) -> "PoseSeries":
        pairs = sorted(pairs, key=lambda p: p[0])
        keep = [p for i, p in enumerate(pairs) if i == 0 or p[0] != pairs[i - 1][0]]  # one pose per stamp (the first)
        return cls(np.array([p[0] for p in keep], dtype=np.int64), np.array([p[1] for p in keep]).reshape(-1, 4, 4))

    def at(self, t: int, tolerance_ns: int) -> np.ndarray | None:
        """The pose at `t`: exact, interpolated between neighbours at most ODOMETRY_MAX_GAP_S apart,
        or the nearest end within `tolerance_ns`; None beyond."""
        s = self.stamps
        if not len(s):
            return None
        i = int(np.searchsorted(s, t))
        if i < len(s) and s[i] == t:
            return self.poses[i]
        if 0 < i < len(s) and s[i] - s[i - 1] <= ODOMETRY_MAX_GAP_S * 1e9:
            return interpolate_pose(self.poses[i - 1], self.poses[i], (t - s[i - 1]) / (s[i] - s[i - 1]))
        j = int(nearest_index(s, np.array([t]))[0])
        return self.poses[j] if abs(int(s[j]) - t) <= tolerance_ns else None


class TfTree:
    """The bag's tf: each child frame's parent, its static transform or its transforms over time."""

    def __init__(self, topics: list[Topic]):
        self.parent: dict[str, str] = {}
        self.static: dict[str, np.ndarray] = {}
        links: dict[str, list[tuple[int, np.ndarray]]] = {}
        self.damaged = self.conflicts = 0
        for topic in topics:
            static = topic.name.rstrip("/").endswith("tf_static")
            for _, msg in topic.messages:
                for tr in msg.transforms:
                    try:
                        child, parent = str(tr.child_frame_id).lstrip("/"), str(tr.header.frame_id).lstrip("/")
                        T, stamp = pose_matrix(tr.transform), _stamp_of(tr)
                    except Exception:
                        self.damaged += 1
                        continue
                    if self.parent.setdefault(child, parent) != parent or child == parent:
                        self.conflicts += 1  # tf gives a frame one parent: the first one stays
                        continue
                    if static:
                        self.static[child] = T
                    else:
                        links.setdefault(child, []).append((stamp, T))
        self.dynamic = {c: PoseSeries.of(v) for c, v in links.items() if c not in self.static}

    def frames(self) -> list[str]:
        return sorted(set(self.parent) | set(self.parent.values()))

    def root_pose(self, frame: str, t: int, tolerance_ns: int) -> tuple[str, np.ndarray] | None:
        """(the tree's root, frame's pose in it) at `t`; None where a link has no pose near `t`."""
        T, f, seen = np.eye(4), frame, set()
        while f in self.parent:
            if f in seen:
                return None  # a loop: no root
            seen.add(f)
            link = self.static.get(f)
            if link is None:
                link = self.dynamic[f].at(t, tolerance_ns) if f in self.dynamic else None
            if link is None:
                return None
            T, f = link @ T, self.parent[f]
        return f, T

    def root_of(self, frame: str) -> str | None:
        f, seen = frame, set()
        while f in self.parent and f not in seen:
            seen.add(f)
            f = self.parent[f]
        return None if f in seen else f

    def static_offset(self, ancestor: str, frame: str) -> np.ndarray | None:
        """frame's pose in `ancestor` through static transforms only (identity for the frame itself); None where there is no such chain."""
        T, f = np.eye(4), frame
        for _ in range(len(self.parent) + 1):
            if f == ancestor:
                return T
            if f not in self.static:
                return None
            T, f = self.static[f] @ T, self.parent[f]
        return None


# --- pairing --------------------------------------------------------------------------------------


def pair_stamps(a: list[int], b: list[int], tolerance_ns: int) -> np.ndarray:
    """For each stamp of `a`, the index in `b` of its partner (-1: none): the two are each other's
    nearest and at most `tolerance_ns` apart."""
    A, B = np.asarray(a, dtype=np.int64), np.asarray(b, dtype=np.int64)
    out = np.full(len(A), -1, dtype=np.int64)
    if not len(A) or not len(B):
        return out
    ob, oa = np.argsort(B, kind="stable"), np.argsort(A, kind="stable")
    ab = ob[nearest_index(B[ob], A)]  # a's nearest b
    ba = oa[nearest_index(A[oa], B)]  # b's nearest a
    mutual = (ba[ab] == np.arange(len(A))) & (np.abs(A - B[ab]) <= tolerance_ns)
    out[mutual] = ab[mutual]
    return out
