"""Textured models (issue 40): loading, rendering and the appearance score, timed on the shared data.

    .venv/bin/python benchmarks/textures.py [--repeats 15]

Prints: the time to load YCB-Video's 21 models with their maps (12 of them 4096², held 2048²);
one 640x480 render of video 0050 frame 1's five objects textured (trilinear mipmaps), with 4x
anisotropic filtering, and untextured, alternating in one run (medians); a training-scene view of
the textured set (render, colour and sensor randomisation); the appearance score of 5 objects x 5
hypotheses on that real frame (medians), with and without their look-alike twins.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.backends import machine  # noqa: E402

DATA = ROOT.parent / "shared" / "data" / "ycbv"


def _median_ms(fn, repeats: int) -> float:
    fn()
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return 1000 * float(np.median(out))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=15)
    args = ap.parse_args()
    from workbench.core.objects import load_models
    from workbench.datasets.render import Renderer
    from workbench.datasets.user_objects import load_model_set
    from workbench.datasets.ycbv import YcbvDataset
    from workbench.frontends.mhpe.scenes import MeshScenes
    from workbench.verify.appearance import appearance_scores, coloured_surface, twin_transforms

    print(f"machine: {machine()}")
    t = time.perf_counter()
    models = load_models(DATA / "models")
    print(f"load 21 models with their maps: {time.perf_counter() - t:.1f} s ({sum(m.appearance is not None for m in models.values())} textured)")
    ds = YcbvDataset(DATA, "0050")
    frame = next(iter(ds))
    r = Renderer(ds.intrinsics, near=0.05, far=20.0)

    def stage(textured: bool):
        r.clear()
        for i, (n, T) in enumerate(frame.gt_object_poses.items(), 1):
            r.add_mesh(models[n].mesh, T, (255, 255, 255), i, appearance=models[n].appearance if textured else None)

    times: dict[str, list[float]] = {"textured": [], "anisotropic x4": [], "untextured": []}
    for _ in range(3):  # alternating, so a slow moment of the shared machine hits all three
        for kind in times:
            stage(kind != "untextured")
            for d in r._meshes:
                if d.texture is not None:
                    d.texture.anisotropy = 4.0 if kind == "anisotropic x4" else 1.0
            times[kind].append(_median_ms(lambda: r.render(np.eye(4)), args.repeats // 3 + 1))
    print("render, 640x480, 5 objects: " + ", ".join(f"{k} {np.median(v):.1f} ms" for k, v in times.items()))
    r.release()
    classes, mesh_models = load_model_set(DATA)
    scenes = MeshScenes(mesh_models, classes, seed=3)
    gen = scenes.samples(10_000)
    print(f"training-scene view of the YCB-Video set (render, colour, depth noise): {_median_ms(lambda: next(gen), args.repeats):.0f} ms")
    scenes.release()
    rng = np.random.default_rng(0)
    names = [n for n in frame.gt_object_poses if models[n].appearance is not None]
    for count in (1000, 2000):
        surf = {n: coloured_surface(models[n], count) for n in names}
        poses = {n: frame.gt_object_poses[n] @ np.stack([np.eye(4)] * 5) for n in names}
        for n in names:
            poses[n][:, :3, 3] += rng.normal(0, 0.01, (5, 3))
        plain = _median_ms(lambda: [appearance_scores(surf[n], poses[n], frame.rgb, frame.depth, ds.intrinsics) for n in names], args.repeats)
        twins = {n: (poses[n][:, None] @ twin_transforms(models[n])[None]).reshape(-1, 4, 4) for n in names}
        with_twins = _median_ms(lambda: [appearance_scores(surf[n], twins[n], frame.rgb, frame.depth, ds.intrinsics) for n in names], args.repeats)
        k = sum(len(twins[n]) for n in names)
        print(
            f"appearance score, {count} samples a model: {len(names)} objects x 5 hypotheses {plain:.1f} ms; with their twins ({k} poses) {with_twins:.1f} ms"
        )
    # the run's stage as it runs: twins chosen, covariances carried over (5 objects' hypotheses a frame)
    from workbench.core.records import PoseHypotheses
    from workbench.verify.stage import AppearanceStage

    stage = AppearanceStage(models)
    base = {n: frame.gt_object_poses[n] @ np.stack([np.eye(4)] * 5) for n in names}
    cov = np.stack([np.diag([0.01, 0.01, 0.01, 1e-4, 1e-4, 1e-4])] * 5)

    def one_frame() -> None:
        stage(frame, [PoseHypotheses(n, base[n].copy(), np.full(5, 0.2), cov.copy(), np.full(5, 0.2)) for n in names], ds.intrinsics)

    print(
        f"the verify stage, {len(names)} objects x 5 hypotheses with their twins (1,000 samples): {_median_ms(one_frame, args.repeats):.1f} ms a frame"
    )


if __name__ == "__main__":
    main()
