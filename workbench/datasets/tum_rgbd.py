"""TUM RGB-D sequences (the `tum-rgbd` format): a folder with rgb/ and depth/ PNGs, rgb.txt and
depth.txt ('timestamp filename' per line, '#' comments), an optional groundtruth.txt (TUM
trajectory, the motion capture at its own rate), as the TUM benchmark ships them.

- Colour and depth are paired as the TUM tools' associate.py pairs them (`associate`): the closest
  stamp pairs first, greedily, each image used once, |difference| < --sync-tolerance (0.02 s),
  offset 0. A colour image without depth in that window is left out (counted, logged).
- Depth PNGs are uint16 at 5000 per metre (0 = no reading); they must be registered to the colour
  image (the same size).
- The ground truth is interpolated to each colour stamp (`interpolate_poses`: rotation slerp,
  translation linear) where the stamp lies within its span and its two samples are at most
  GT_MAX_GAP_S apart; elsewhere the frame has none (a frame warning, counted).
- Intrinsics: --intrinsics FX FY CX CY, else the Freiburg camera the folder's name names
  (freiburg1/2/3 or fr1/2/3: TUM's calibrated values; their lens distortion is not applied).
- Objects (TUM has none): --models DIR and --boxes CSV keyed by stamp
  (`workbench.datasets.user_objects`); without --models the sequence has no objects.
- --odometry FILE: a TUM trajectory matched to the frames by stamp (associate, the same tolerance);
  a frame it has no pose for is skipped. Without it the run estimates RGB-D odometry from the frames.
- Frame k: `timestamp` = its colour stamp, `image_id` = its position among the associated pairs
  (stable for the same files and tolerance; --frames only cuts the tail).

`write_tum_rgbd` writes the built-in scene in this layout (`python -m workbench.generate synthetic
--format tum`), with a models folder and a boxes CSV.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from workbench.core.geometry import interpolate_pose
from workbench.core.options import option
from workbench.core.records import CameraIntrinsics, Detection, Frame, SkippedFrame
from workbench.datasets.base import DatasetDefaults, DatasetError, FrameError
from workbench.datasets.tum import read_tum
from workbench.datasets.user_objects import BoxTable, ObjectOptions

log = logging.getLogger("workbench.tum_rgbd")

DEPTH_FACTOR = 5000.0  # depth PNG units per metre (TUM's)
DEPTH_MAX_M = 65535 / DEPTH_FACTOR  # 13.107 m: the largest depth a TUM depth PNG can hold
SYNC_TOLERANCE_S = 0.02  # associate.py's default max_difference
GT_MAX_GAP_S = 0.25  # ground truth is interpolated between samples at most this far apart (a motion-capture dropout beyond it: no ground truth)
# TUM's calibrated colour cameras (fx, fy, cx, cy), https://cvg.cit.tum.de/data/datasets/rgbd-dataset/file_formats
FREIBURG_INTRINSICS = {
    1: (517.3, 516.5, 318.6, 255.3),
    2: (520.9, 521.0, 325.1, 249.7),
    3: (535.4, 539.2, 320.1, 247.6),
}
ROS_DEFAULT_INTRINSICS = (525.0, 525.0, 319.5, 239.5)  # TUM's "ROS default"; also the built-in scene's camera
_FREIBURG_NAME = re.compile(r"(?:freiburg|fr)([123])(?![0-9])")


@dataclass
class TumRgbdOptions(ObjectOptions):
    intrinsics: tuple[float, float, float, float] | None = option(
        None,
        "--intrinsics",
        nargs=4,
        metavar=("FX", "FY", "CX", "CY"),
        help="tum-rgbd: the colour camera's intrinsics in pixels (default: the Freiburg camera the folder's name names, freiburg1/2/3)",
    )
    odometry: Path | None = option(None, "--odometry", type=Path, help="tum-rgbd: matched to the frames by stamp")
    sync_tolerance: float = option(
        SYNC_TOLERANCE_S,
        "--sync-tolerance",
        type=float,
        low=1e-6,
        high=1.0,
        bounds_text="the stamp tolerance must be above 0 and at most 1 s",
        help=f"stamps this close (seconds, default {SYNC_TOLERANCE_S}) are the same moment: colour-depth pairs, boxes, odometry",
    )

    def __post_init__(self) -> None:
        if self.intrinsics is not None:
            self.intrinsics = tuple(float(v) for v in self.intrinsics)


def is_tum_rgbd_root(path: Path) -> bool:
    return (path / "rgb.txt").is_file() and (path / "depth.txt").is_file()


# --- the list files and their association -------------------------------------------------


def read_list(path: Path) -> tuple[np.ndarray, list[str]]:
    """rgb.txt / depth.txt: (stamps (N,), file names relative to the sequence folder). DatasetError
    naming the file and line: not 'timestamp filename', a stamp that is not a finite number, or
    stamps that do not increase."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: no such file")
    stamps: list[float] = []
    names: list[str] = []
    last_line = 0
    with open(path, encoding="utf-8", errors="replace") as f:
        for lineno, line in enumerate(f, 1):
            text = line.strip()
            if not text or text.startswith("#"):
                continue
            parts = text.split()
            if len(parts) != 2:
                raise DatasetError(f"{path}:{lineno}: expected 'timestamp filename', found {len(parts)} fields in {text[:60]!r}")
            try:
                t = float(parts[0])
            except ValueError:
                raise DatasetError(f"{path}:{lineno}: the timestamp {parts[0][:40]!r} is not a number") from None
            if not np.isfinite(t):
                raise DatasetError(f"{path}:{lineno}: the timestamp is NaN or infinite")
            if stamps and t <= stamps[-1]:
                raise DatasetError(f"{path}:{lineno}: timestamp {parts[0]} is not after line {last_line}'s {stamps[-1]:.6f}: stamps must increase")
            stamps.append(t)
            names.append(parts[1])
            last_line = lineno
    if not stamps:
        raise DatasetError(f"{path}: lists no images")
    return np.array(stamps), names


def associate(first: np.ndarray, second: np.ndarray, max_difference: float = SYNC_TOLERANCE_S, offset: float = 0.0) -> list[tuple[int, int]]:
    """Index pairs (i, j), sorted by i, as the TUM tools' associate.py matches stamp lists: every
    pair with |first[i] - (second[j] + offset)| < max_difference, taken closest first (ties by
    first's then second's stamp), each stamp used once. Without its all-pairs list: the candidates
    come from a search in the sorted second list."""
    a = np.asarray(first, dtype=np.float64).reshape(-1)
    b = np.asarray(second, dtype=np.float64).reshape(-1)
    if not len(a) or not len(b):
        return []
    order = np.argsort(b + offset, kind="stable")
    bs = b[order] + offset
    lo = np.searchsorted(bs, a - max_difference, side="left")
    hi = np.searchsorted(bs, a + max_difference, side="right")
    counts = hi - lo
    ii = np.repeat(np.arange(len(a)), counts)
    start = np.repeat(np.cumsum(counts) - counts, counts)
    jj = order[np.repeat(lo, counts) + np.arange(len(ii)) - start]
    diff = np.abs(a[ii] - (b[jj] + offset))
    keep = diff < max_difference
    ii, jj, diff = ii[keep], jj[keep], diff[keep]
    used_a = np.zeros(len(a), bool)
    used_b = np.zeros(len(b), bool)
    matches = []
    for k in np.lexsort((b[jj], a[ii], diff)):
        i, j = int(ii[k]), int(jj[k])
        if not used_a[i] and not used_b[j]:
            used_a[i] = used_b[j] = True
            matches.append((i, j))
    return sorted(matches)


def interpolate_poses(stamps: np.ndarray, poses: np.ndarray, at: np.ndarray, max_gap: float = GT_MAX_GAP_S) -> list[np.ndarray | None]:
    """The pose at each stamp of `at`, between the trajectory's two samples around it (rotation
    slerp, translation linear); None outside the trajectory's span or between samples more than
    `max_gap` seconds apart. `stamps` increasing, `poses` (N, 4, 4)."""
    stamps = np.asarray(stamps, dtype=np.float64)
    out: list[np.ndarray | None] = []
    for t in np.asarray(at, dtype=np.float64).reshape(-1):
        if not stamps[0] <= t <= stamps[-1]:
            out.append(None)
            continue
        j = int(np.searchsorted(stamps, t, side="left"))
        if stamps[j] == t:
            out.append(np.array(poses[j], dtype=np.float64))
            continue
        i = j - 1
        if stamps[j] - stamps[i] > max_gap:
            out.append(None)
            continue
        out.append(interpolate_pose(poses[i], poses[j], (t - stamps[i]) / (stamps[j] - stamps[i])))
    return out


def freiburg_camera(folder: Path) -> int | None:
    """1, 2 or 3 where the folder's name names a Freiburg camera (rgbd_dataset_freiburg1_xyz, fr2_desk), else None."""
    m = _FREIBURG_NAME.search(Path(folder).resolve().name.lower())
    return int(m.group(1)) if m else None


# --- the reader ---------------------------------------------------------------------------


class TumRgbdDataset(DatasetDefaults):
    """A TUM RGB-D sequence as workbench Frames (see the module's docstring)."""

    absolute_stamps = True  # header stamps, epoch seconds: the recording's `timestamp` timeline

    has_object_truth = False  # TUM has objects only where --models / --boxes give them, never their true poses

    @property
    def has_boxes(self) -> bool:
        return self.boxes is not None

    def __init__(self, root: Path, options: TumRgbdOptions | None = None, frames: int | None = None, load_images: bool = True):
        self.root = root = Path(root)
        opts = options or TumRgbdOptions()
        if not root.is_dir():
            raise DatasetError(f"{root}: no such folder")
        if not is_tum_rgbd_root(root):
            raise DatasetError(f"{root}: not a TUM RGB-D sequence (expected rgb.txt and depth.txt inside)")
        self.name = f"tum-rgbd/{root.resolve().name}"
        self.load_images = load_images
        self.gt_landmarks: dict[str, np.ndarray] = {}  # TUM has no objects of its own
        self.tolerance = float(opts.sync_tolerance)
        if not (np.isfinite(self.tolerance) and self.tolerance > 0):
            raise DatasetError(f"--sync-tolerance {opts.sync_tolerance}: must be above 0 seconds")
        rgb_stamps, rgb_files = read_list(root / "rgb.txt")
        depth_stamps, depth_files = read_list(root / "depth.txt")
        pairs = associate(rgb_stamps, depth_stamps, self.tolerance)
        if not pairs:
            raise DatasetError(
                f"{root}: no colour image of rgb.txt has a depth image of depth.txt within {self.tolerance:g} s "
                f"(rgb.txt {rgb_stamps[0]:.6f}..{rgb_stamps[-1]:.6f}, depth.txt {depth_stamps[0]:.6f}..{depth_stamps[-1]:.6f}); --sync-tolerance to widen"
            )
        self.unpaired_rgb = len(rgb_stamps) - len(pairs)
        if self.unpaired_rgb:
            log.warning(
                "%s: %d of %d colour images have no depth image within %g s: left out (as associate.py does)",
                root,
                self.unpaired_rgb,
                len(rgb_stamps),
                self.tolerance,
            )
        self.stamps = np.array([rgb_stamps[i] for i, _ in pairs])
        self.rgb_files = [rgb_files[i] for i, _ in pairs]
        self.depth_stamps = np.array([depth_stamps[j] for _, j in pairs])
        self.depth_files = [depth_files[j] for _, j in pairs]
        n = len(pairs) if frames is None else min(len(pairs), max(0, int(frames)))
        self.ids = list(range(n))  # image_id = position among the associated pairs
        self.intrinsics = self._intrinsics(opts)
        self.odometry_noise = _file_odometry_noise()
        self._ground_truth()
        self._odometry(opts.odometry)
        self._objects(opts)

    def __len__(self) -> int:
        return len(self.ids)

    @property
    def has_odometry(self) -> bool:
        return self.odometry is not None

    # --- opening ----------------------------------------------------------------------

    def _intrinsics(self, opts: TumRgbdOptions) -> CameraIntrinsics:
        if opts.intrinsics is not None:
            if len(opts.intrinsics) != 4 or not all(np.isfinite(opts.intrinsics)):
                raise DatasetError(f"--intrinsics {' '.join(map(str, opts.intrinsics))}: give four finite numbers FX FY CX CY (pixels)")
            fx, fy, cx, cy = opts.intrinsics
            if fx <= 0 or fy <= 0:
                raise DatasetError(f"--intrinsics: the focal lengths must be positive (fx {fx:g}, fy {fy:g})")
        else:
            cam = freiburg_camera(self.root)
            if cam is None:
                raise DatasetError(
                    f"{self.root}: its name names no Freiburg camera (freiburg1, freiburg2, freiburg3), so the intrinsics are unknown: "
                    f"pass --intrinsics FX FY CX CY (e.g. the ROS default {' '.join(f'{v:g}' for v in ROS_DEFAULT_INTRINSICS)})"
                )
            fx, fy, cx, cy = FREIBURG_INTRINSICS[cam]
        w, h = self._image_size()
        return CameraIntrinsics(float(fx), float(fy), float(cx), float(cy), w, h)

    def _image_size(self) -> tuple[int, int]:
        """The colour images' size, from the first readable pair; its depth image must match it."""
        from workbench.datasets.images import (
            image_size,  # cv2: not imported to list the formats
        )

        for k in self.ids[:50]:
            size = image_size(self.root / self.rgb_files[k])
            if size is None:
                continue
            dpath = self.root / self.depth_files[k]
            dsize = image_size(dpath)
            if dsize is not None and dsize != size:
                raise DatasetError(
                    f"{dpath}: depth is {dsize[0]}x{dsize[1]}, the colour image {self.rgb_files[k]} {size[0]}x{size[1]}: "
                    "the depth images must be registered to the colour images (the same size)"
                )
            return size
        raise DatasetError(
            f"{self.root}: none of the first {min(50, len(self.ids))} colour images of rgb.txt is readable (missing or corrupt): the image size is unknown"
        )

    def _ground_truth(self) -> None:
        path = self.root / "groundtruth.txt"
        self.gt_poses: list[np.ndarray | None] = [None] * len(self.ids)
        self.has_camera_truth = path.is_file()
        self.gt_missing = 0
        if not self.has_camera_truth:
            log.info("%s: no groundtruth.txt: the run has no camera ground truth", self.root)
            return
        gt_stamps, gt = read_tum(path)
        self.gt_stamps = gt_stamps
        self.gt_poses = interpolate_poses(gt_stamps, gt, self.stamps[: len(self.ids)])
        self.gt_missing = sum(p is None for p in self.gt_poses)
        if self.gt_missing:
            log.warning(
                "%s: %d of %d frames lie outside groundtruth.txt's span (%.6f..%.6f) or in a gap over %g s: no ground truth for them",
                self.root,
                self.gt_missing,
                len(self.ids),
                gt_stamps[0],
                gt_stamps[-1],
                GT_MAX_GAP_S,
            )

    def _odometry(self, path: Path | None) -> None:
        self.odometry = None
        self.odometry_path = path
        if path is None:
            return
        stamps, poses = read_tum(Path(path))
        mine = self.stamps[: len(self.ids)]
        self.odometry = [None] * len(self.ids)
        for i, j in associate(mine, stamps, self.tolerance):
            self.odometry[i] = poses[j]
        missing = sum(p is None for p in self.odometry)
        if len(self.ids) and missing == len(self.ids):
            raise DatasetError(
                f"{path}: none of its {len(stamps)} stamps ({stamps[0]:.6f}..{stamps[-1]:.6f}) is within {self.tolerance:g} s of a frame's "
                f"colour stamp ({mine[0]:.6f}..{mine[-1]:.6f}): the odometry must be stamped with the sequence's rgb.txt stamps"
            )
        if missing:
            log.warning("%s: no pose within %g s of %d of the %d frames: those frames are skipped", path, self.tolerance, missing, len(self.ids))

    def _objects(self, opts: TumRgbdOptions) -> None:
        from workbench.core.objects import ModelError
        from workbench.datasets.user_objects import load_model_set

        self.boxes: BoxTable | None = None
        if opts.models is None:
            if opts.boxes is not None:
                raise DatasetError(f"--boxes {opts.boxes}: boxes need the objects' models (--models DIR)")
            self.classes, self.models = [], {}
            return
        try:
            self.classes, self.models = load_model_set(Path(opts.models))
        except ModelError as exc:
            raise DatasetError(str(exc)) from None
        if opts.boxes is not None:
            self.boxes = BoxTable.read(Path(opts.boxes), self.classes)
        else:
            log.warning("%s: --models without --boxes: the frames have no detections (the front ends get none to work on)", self.root)

    # --- frames -------------------------------------------------------------------------

    def __iter__(self) -> Iterator[Frame | SkippedFrame]:
        for k in self.ids:
            source = f"{self.root}/{self.rgb_files[k]}"
            if self.odometry is not None and self.odometry[k] is None:
                yield SkippedFrame(k, source, f"no pose in {self.odometry_path} within {self.tolerance:g} s of its stamp {self.stamps[k]:.6f}")
                continue
            try:
                yield self._frame(k, source)
            except FrameError as exc:
                yield SkippedFrame(k, source, str(exc))

    def _frame(self, k: int, source: str) -> Frame:
        K = self.intrinsics
        frame = Frame(index=k, image_id=k, timestamp=float(self.stamps[k]), source=source, intrinsics=K)
        frame.gt_camera_pose = self.gt_poses[k]
        if self.has_camera_truth and frame.gt_camera_pose is None:
            frame.warnings.append(f"no ground truth at {self.stamps[k]:.6f} (outside groundtruth.txt's span, or in a gap over {GT_MAX_GAP_S:g} s)")
        if self.odometry is not None:
            frame.odometry_pose = self.odometry[k]
        if self.load_images:
            from workbench.datasets.images import read_color, read_depth

            frame.rgb = _in_folder(read_color, self.root / self.rgb_files[k], K.width, K.height)
            frame.depth, warnings = _in_folder(read_depth, self.root / self.depth_files[k], K.width, K.height, DEPTH_FACTOR)
            frame.warnings.extend(warnings)
        if self.boxes is not None:
            frame.detections = _clipped(self.boxes.at(frame.timestamp, self.tolerance), K, frame.warnings)
        return frame


def _in_folder(reader, path: Path, *args):
    """An image reader whose FrameError names the file's folder too (rgb/…, depth/…)."""
    try:
        return reader(path, *args)
    except FrameError as exc:
        raise FrameError(f"{path.parent.name}/{exc}") from None


def _clipped(dets: list[Detection], K: CameraIntrinsics, warnings: list[str]) -> list[Detection]:
    """Boxes clipped to the image; one that is empty there is dropped, with a warning."""
    out = []
    for d in dets:
        x1, y1, x2, y2 = d.box
        c = (min(max(x1, 0.0), K.width), min(max(y1, 0.0), K.height), min(max(x2, 0.0), K.width), min(max(y2, 0.0), K.height))
        if c[2] - c[0] < 1.0 or c[3] - c[1] < 1.0:
            warnings.append(f"box of {d.object} is empty or outside the {K.width}x{K.height} image, dropped")
            continue
        if c != (x1, y1, x2, y2):
            warnings.append(f"box of {d.object} clipped to the image")
        out.append(Detection(d.object, c, d.visibility, d.score))
    return out


def _file_odometry_noise():
    from workbench.datasets.ycbv import (
        ORBSLAM3_NOISE,  # an odometry file is typically ORB-SLAM's: the sigmas measured on its YCB-Video runs
    )

    return ORBSLAM3_NOISE


def open_tum_rgbd(spec: str, opts, own: TumRgbdOptions | None) -> TumRgbdDataset:
    """The `tum-rgbd` dataset format (workbench.datasets.DATASETS)."""
    return TumRgbdDataset(Path(spec), own, frames=opts.frames, load_images=opts.images)


# --- the writer ---------------------------------------------------------------------------


@dataclass
class TumWriteReport:
    frames: int
    depth_beyond: float  # fraction of depth pixels with a reading beyond DEPTH_MAX_M, written as 0 (no reading)
    odometry: Path
    models: Path
    boxes: Path
    intrinsics: str  # FX FY CX CY, as --intrinsics takes them (the layout has no calibration file)


def write_tum_rgbd(
    ds, root: Path, frames: int | None = None, start: float = 1305031100.0, depth_offset: float = 0.004, progress: bool = False
) -> TumWriteReport:
    """The built-in scene (a `SyntheticDataset` that renders) in the TUM RGB-D layout: rgb/ and
    depth/ PNGs named by stamp, rgb.txt, depth.txt (each depth stamp `depth_offset` s after its
    colour stamp, as a Kinect's streams are), groundtruth.txt at the frames' stamps, odometry.txt
    (the scene's drifting odometry), models/<class>.ply and boxes.csv (the scene's detections). The
    colour stamps are `start` + the scene's own (k / fps), to the microsecond. Depth beyond what a
    TUM PNG holds (13.1 m: the built-in ground plane reaches farther) is written as 0, no reading.
    Only the first `frames` frames, where given (the scene's trajectory is still that of its length)."""
    import cv2
    from tqdm import tqdm

    from workbench.datasets.tum import write_tum

    root = Path(root)
    for sub in ("rgb", "depth", "models"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    import trimesh

    for name, model in ds.models.items():
        if model.mesh is None:
            trimesh.PointCloud(model.points).export(root / "models" / f"{name}.ply")
        else:  # its print as vertex colours (a texture sampled at the vertices): one flat folder holds no MTLs
            from workbench.core.objects import mesh_with_appearance

            mesh = mesh_with_appearance(model)
            if isinstance(mesh.visual, trimesh.visual.TextureVisuals):
                mesh.visual = mesh.visual.to_color()
            mesh.export(root / "models" / f"{name}.ply")
    n = len(ds) if frames is None else min(len(ds), int(frames))
    stamps, depth_stamps, gt = [], [], []
    beyond = total = 0
    boxes = ["stamp,class,x1,y1,x2,y2"]
    for k in tqdm(range(n), desc="generate", unit="frame", disable=not progress):
        frame = ds.frame(k)
        t = float(f"{start + frame.timestamp:.6f}")
        td = float(f"{t + depth_offset:.6f}")
        cv2.imwrite(str(root / "rgb" / f"{t:.6f}.png"), frame.rgb[:, :, ::-1])
        d = np.rint(frame.depth.astype(np.float64) * DEPTH_FACTOR)
        far = d > 65535
        beyond += int(far.sum())
        total += int((d > 0).sum())
        cv2.imwrite(str(root / "depth" / f"{td:.6f}.png"), np.where(far, 0, d).astype(np.uint16))
        stamps.append(t)
        depth_stamps.append(td)
        gt.append(frame.gt_camera_pose)
        boxes += [f"{t:.6f},{det.object},{det.box[0]:.2f},{det.box[1]:.2f},{det.box[2]:.2f},{det.box[3]:.2f}" for det in frame.detections]
    head = "# {} images\n# file: 'workbench built-in scene, seed {}'\n# timestamp filename\n"
    (root / "rgb.txt").write_text(head.format("color", ds.cfg.seed) + "".join(f"{t:.6f} rgb/{t:.6f}.png\n" for t in stamps))
    (root / "depth.txt").write_text(head.format("depth", ds.cfg.seed) + "".join(f"{t:.6f} depth/{t:.6f}.png\n" for t in depth_stamps))
    write_tum(root / "groundtruth.txt", np.array(stamps), np.stack(gt))
    write_tum(root / "odometry.txt", np.array(stamps), ds.odometry_poses[:n])
    (root / "boxes.csv").write_text("\n".join(boxes) + "\n")
    K = ds.intrinsics
    return TumWriteReport(
        n, beyond / max(1, total), root / "odometry.txt", root / "models", root / "boxes.csv", f"{K.fx:g} {K.fy:g} {K.cx:g} {K.cy:g}"
    )
