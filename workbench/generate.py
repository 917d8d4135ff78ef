"""python -m workbench.generate synthetic --out DIR [--format ycbv|bop|tum|mcap|rosbag1] — write the built-in scene.

--format ycbv (default), YCB-Video's layout: DIR/data/0000/<frame>-{color,depth,label}.png,
-meta.mat, -box.txt; DIR/models/<class>/points.xyz and textured_simple.obj; classes.txt;
keyframe.txt; trajectories/ground_truth/0000.txt and trajectories/odometry/0000.txt (TUM).
`workbench.datasets.ycbv` reads it back.

--format bop, a BOP dataset (mm, as BOP is): scene 000000 of split test, models/, models_eval/,
classes.txt and trajectories/odometry/000000.txt (TUM, BOP has no odometry field), written by
`workbench.datasets.bop.export.write_bop_dataset`; `workbench.datasets.bop.dataset.BopDataset` reads it back.

--format tum, a TUM RGB-D sequence (rgb/, depth/ at 5000 per metre, rgb.txt, depth.txt,
groundtruth.txt, odometry.txt) with models/<class>.ply and boxes.csv for --models / --boxes,
written by `workbench.datasets.tum_rgbd.write_tum_rgbd`; the `tum-rgbd` format reads it back.

--format mcap / rosbag1, a robot recording (`workbench.datasets.bag_writer`): DIR/synthetic/ (a ROS 2
bag, MCAP storage) or DIR/synthetic.bag (ROS 1) and DIR/models/; `workbench.datasets.bag` reads it back.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

import cv2
import numpy as np
import scipy.io
from tqdm import tqdm

from workbench.core.errors import WorkbenchError
from workbench.core.geometry import inv
from workbench.datasets.synthetic import SyntheticConfig, SyntheticDataset
from workbench.datasets.tum import write_tum

VIDEO = "0000"
BOP_SCENE = 0
DEPTH_FACTOR = 1000.0  # millimetres: the scene is metres across, beyond uint16 at YCB's 1/10000 m


def write_models(ds: SyntheticDataset, root: Path) -> None:
    from workbench.core.objects import write_model_folders

    write_model_folders(ds.models, root / "models")  # with their print, where they have one
    (root / "classes.txt").write_text("\n".join(ds.classes) + "\n")


def write_frame(ds: SyntheticDataset, frame, root: Path) -> None:
    d = root / "data" / VIDEO
    fid = f"{frame.index + 1:06d}"
    cv2.imwrite(str(d / f"{fid}-color.png"), frame.rgb[:, :, ::-1])
    cv2.imwrite(str(d / f"{fid}-depth.png"), np.clip(np.rint(frame.depth * DEPTH_FACTOR), 0, 65535).astype(np.uint16))
    cv2.imwrite(str(d / f"{fid}-label.png"), frame.label.astype(np.uint8))
    names = [det.object for det in frame.detections]
    cls = np.array([[ds.classes.index(n) + 1] for n in names], dtype=np.uint8).reshape(-1, 1)
    poses = np.stack([frame.gt_object_poses[n][:3] for n in names], axis=2) if names else np.zeros((3, 4, 0))
    scipy.io.savemat(
        d / f"{fid}-meta.mat",
        {
            "cls_indexes": cls,
            "poses": poses,
            "intrinsic_matrix": ds.intrinsics.K,
            "factor_depth": np.array([[DEPTH_FACTOR]]),
            "rotation_translation_matrix": inv(frame.gt_camera_pose)[:3],
        },
    )
    with open(d / f"{fid}-box.txt", "w") as f:
        for det in frame.detections:
            f.write(f"{det.object} {det.box[0]:.2f} {det.box[1]:.2f} {det.box[2]:.2f} {det.box[3]:.2f}\n")


def generate(config: SyntheticConfig, root: Path, progress: bool = True) -> SyntheticDataset:
    config.render = True
    ds = SyntheticDataset(config)
    root = Path(root)
    (root / "data" / VIDEO).mkdir(parents=True, exist_ok=True)
    write_models(ds, root)
    stamps, poses = [], []
    for frame in tqdm(ds, total=len(ds), desc="generate", unit="frame", disable=not progress):
        write_frame(ds, frame, root)
        stamps.append(frame.timestamp)
        poses.append(frame.gt_camera_pose)
    (root / "keyframe.txt").write_text("".join(f"{VIDEO}/{k + 1:06d}\n" for k in range(len(ds))))
    write_tum(root / "trajectories" / "ground_truth" / f"{VIDEO}.txt", np.array(stamps), np.stack(poses))
    write_tum(root / "trajectories" / "odometry" / f"{VIDEO}.txt", np.array(stamps), ds.odometry_poses)
    return ds


def generate_bop(config: SyntheticConfig, root: Path, progress: bool = True) -> SyntheticDataset:
    from workbench.datasets.bop.export import write_bop_dataset

    config.render = True
    ds = SyntheticDataset(config)
    write_bop_dataset(ds, Path(root), scene=BOP_SCENE, progress=progress)
    return ds


def generate_tum(config: SyntheticConfig, root: Path, progress: bool = True):
    from workbench.datasets.tum_rgbd import write_tum_rgbd

    config.render = True
    return write_tum_rgbd(SyntheticDataset(config), Path(root), progress=progress)


def generate_videos(root: Path, seeds: list[int], frames: int) -> list[str]:
    """A YCB-Video root of built-in scenes, video k (0000, 0001, ...) of seed seeds[k], with
    trajectories/{ground_truth,odometry}/<video>.txt: a dataset to try a batch on."""
    root = Path(root)
    videos = []
    for k, seed in enumerate(seeds):
        one = root / f".seed{seed}"
        generate(SyntheticConfig(frames=frames, seed=seed), one, progress=False)  # writes video 0000; moved to its id below
        video = f"{k:04d}"
        (root / "data").mkdir(parents=True, exist_ok=True)
        (one / "data" / VIDEO).rename(root / "data" / video)
        for kind in ("ground_truth", "odometry"):
            (root / "trajectories" / kind).mkdir(parents=True, exist_ok=True)
            (one / "trajectories" / kind / f"{VIDEO}.txt").rename(root / "trajectories" / kind / f"{video}.txt")
        if k == 0:  # the built-in models and classes are the same for every seed
            (one / "models").rename(root / "models")
            (one / "classes.txt").rename(root / "classes.txt")
        shutil.rmtree(one)
        videos.append(video)
    (root / "keyframe.txt").write_text("".join(f"{v}/{i + 1:06d}\n" for v in videos for i in range(frames)))
    return videos


EPILOG = """examples:
  python -m workbench.generate synthetic --out /tmp/synthetic-ycbv                YCB-Video's layout (read back with process /tmp/synthetic-ycbv)
  python -m workbench.generate synthetic --format mcap --frames 100 --out /tmp/bag   a ROS 2 bag with images, depth, odometry and boxes
  python -m workbench.generate synthetic --format bop --models ../shared/data/ycbv/models --out /tmp/bop
"""


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m workbench.generate", description=__doc__.split("\n")[0], epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    what = p.add_argument_group("what to write and where")
    scene = p.add_argument_group("the scene")
    what.add_argument("scene", choices=["synthetic"], help="what to write: the built-in scene")
    what.add_argument("--out", type=Path, required=True, help="the folder to write the dataset into")
    what.add_argument(
        "--format",
        choices=["ycbv", "bop", "tum", "mcap", "rosbag1"],
        default="ycbv",
        help="YCB-Video's layout (default), a BOP dataset, a TUM RGB-D sequence, or a robot recording (workbench.datasets.bag_writer)",
    )
    scene.add_argument("--frames", type=int, default=SyntheticConfig.frames, help=f"frames to write (default {SyntheticConfig.frames})")
    scene.add_argument("--seed", type=int, default=0, help="the built-in scene's seed (default 0)")
    scene.add_argument("--models", type=Path, help="real YCB-Video models instead of the built-in shapes")
    args = p.parse_args(argv)
    import logging

    logging.getLogger("evo").setLevel(logging.WARNING)
    config = SyntheticConfig(frames=args.frames, seed=args.seed, models_dir=args.models)
    try:
        print(write_format(args.format, config, args.out))
    except WorkbenchError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


def write_format(fmt: str, config: SyntheticConfig, out: Path) -> str:
    """The built-in scene written in format `fmt` under `out`; what to tell the user (how to read it back)."""
    if fmt in ("mcap", "rosbag1"):  # a bag: DIR/synthetic (ROS 2, MCAP) or DIR/synthetic.bag, and DIR/models
        from workbench.datasets.bag_writer import generate_bag

        return f"wrote {out} (read it with: {generate_bag(config, out, fmt)[1]})"
    if fmt == "tum":
        tum = generate_tum(config, out)
        return (
            f"wrote {out}: {tum.frames} frames; {tum.depth_beyond:.1%} of the depth readings lie beyond the 13.1 m a TUM depth PNG holds: written as 0, no reading\n"
            f"read it with: python -m workbench.process {out} --intrinsics {tum.intrinsics} --models {tum.models} --boxes {tum.boxes} --odometry {tum.odometry}"
        )
    if fmt == "bop":
        generate_bop(config, out)
        odometry = out / "trajectories" / "odometry" / f"{BOP_SCENE:06d}.txt"
        return f"wrote {out} (read it with: python -m workbench.process {out} --scene {BOP_SCENE} --odometry {odometry})"
    generate(config, out)
    return f"wrote {out} (read it with: python -m workbench.process {out} --video {VIDEO})"


if __name__ == "__main__":
    sys.exit(main())
