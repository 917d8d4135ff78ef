"""Textured models (issue 40 items 1-2): an ObjectModel keeps its print (an OBJ's map_Kd, a PLY's
vertex colours or TextureFile, a GLB's base colour texture), the renderer samples it per pixel, and
a texture that cannot be used is said, counted and rendered without."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image

from tests.incli import call
from workbench.core.geometry import make_pose, rotation_about
from workbench.core.objects import ModelError, load_mesh_and_appearance, load_model_folder, load_models
from workbench.core.records import MAX_TEXTURE_SIDE, CameraIntrinsics
from workbench.datasets.render import Renderer
from workbench.verify.appearance import masked_ncc

CAMERA = CameraIntrinsics(500.0, 500.0, 79.5, 59.5, 160, 120)
# the quadrants of the test texture as an image shows them (row 0 at the top): a v flip or a u
# mirror of the UVs puts the wrong colour in a corner
QUADRANTS = {"top-left": (220, 30, 30), "top-right": (30, 200, 40), "bottom-left": (30, 40, 220), "bottom-right": (230, 220, 30)}


def _quadrant_image(side: int = 64) -> np.ndarray:
    img = np.zeros((side, side, 3), np.uint8)
    h = side // 2
    img[:h, :h], img[:h, h:] = QUADRANTS["top-left"], QUADRANTS["top-right"]
    img[h:, :h], img[h:, h:] = QUADRANTS["bottom-left"], QUADRANTS["bottom-right"]
    return img


def _quad() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A 0.2 m square in the object's z = 0 plane, its UVs so that the image's top-left (x, y =
    -0.1 in a camera looking along +z with y down) shows the texture's top-left (v = 1)."""
    v = np.array([[-0.1, -0.1, 0], [0.1, -0.1, 0], [0.1, 0.1, 0], [-0.1, 0.1, 0]], float)
    uv = np.array([[0, 1], [1, 1], [1, 0], [0, 0]], float)
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    return v, uv, faces


def _write_textured_obj(folder: Path, image: np.ndarray | None = None, texture_name: str = "texture_map.png") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    v, uv, faces = _quad()
    lines = ["mtllib model.obj.mtl", "usemtl material_0"]
    lines += [f"v {a} {b} {c}" for a, b, c in v] + [f"vt {a} {b}" for a, b in uv]
    lines += [f"f {a + 1}/{a + 1} {b + 1}/{b + 1} {c + 1}/{c + 1}" for a, b, c in faces]
    (folder / "model.obj").write_text("\n".join(lines) + "\n")
    (folder / "model.obj.mtl").write_text(f"newmtl material_0\nKd 1 1 1\nmap_Kd {texture_name}\n")
    if image is not None:
        Image.fromarray(image).save(folder / texture_name)
    return folder / "model.obj"


def _render(mesh, appearance, ambient: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    r = Renderer(CAMERA, near=0.05, far=10.0)
    try:
        r.add_mesh(mesh, make_pose(np.eye(3), np.array([0, 0, 1.0])), (255, 255, 255), 1, appearance=appearance)
        rgb, _, label = r.render(np.eye(4), background=(0, 0, 0), ambient=ambient)
    finally:
        r.release()
    return rgb, label


def _corner_colours(rgb: np.ndarray) -> dict[str, np.ndarray]:
    # the quad spans 100 px at 1 m (f = 500): pixels 30-129 wide, 10-109 high; sample each quadrant's middle
    return {"top-left": rgb[35, 55], "top-right": rgb[35, 105], "bottom-left": rgb[85, 55], "bottom-right": rgb[85, 105]}


def _assert_quadrants(rgb: np.ndarray) -> None:
    for where, got in _corner_colours(rgb).items():
        assert np.abs(got.astype(int) - QUADRANTS[where]).max() <= 6, f"{where}: rendered {got.tolist()}, texture has {QUADRANTS[where]}"


def test_a_textured_obj_loads_with_its_map_and_renders_it_per_pixel(tmp_path):
    path = _write_textured_obj(tmp_path / "quad", _quadrant_image())
    mesh, look, problem = load_mesh_and_appearance(path)
    assert problem is None and look is not None and look.kind == "texture"
    assert look.texture.shape == (64, 64, 3) and look.uv.shape == (len(mesh.vertices), 2)
    rgb, label = _render(mesh, look)
    assert (label == 1).sum() > 9000  # the 100 x 100 px quad
    _assert_quadrants(rgb)
    # without its appearance the same mesh renders in the flat colour given
    flat, _ = _render(mesh, None)
    assert np.ptp(flat[label == 1].astype(int), axis=0).max() <= 2


def test_a_vertex_coloured_ply_loads_and_renders_its_colours(tmp_path):
    box = trimesh.creation.box(extents=(0.2, 0.2, 0.05))
    colours = np.where(box.vertices[:, :1] < 0, [[200, 30, 30, 255]], [[30, 30, 200, 255]]).astype(np.uint8)
    box.visual = trimesh.visual.ColorVisuals(box, vertex_colors=colours)
    (tmp_path / "box.ply").write_bytes(box.export(file_type="ply"))
    mesh, look, problem = load_mesh_and_appearance(tmp_path / "box.ply")
    assert problem is None and look is not None and look.kind == "vertex colours"
    rgb, label = _render(mesh, look)
    left, right = rgb[60, 40].astype(int), rgb[60, 120].astype(int)  # x < 0 red, x > 0 blue (the faces facing the camera)
    assert left[0] > 150 and left[2] < 60 and right[2] > 150 and right[0] < 60, (left, right)


def test_a_glb_loads_its_base_colour_texture_and_renders_it(tmp_path):
    v, uv, faces = _quad()
    material = trimesh.visual.material.PBRMaterial(baseColorTexture=Image.fromarray(_quadrant_image()))
    quad = trimesh.Trimesh(v, faces, visual=trimesh.visual.TextureVisuals(uv=uv, material=material), process=False)
    (tmp_path / "quad.glb").write_bytes(quad.export(file_type="glb"))
    mesh, look, problem = load_mesh_and_appearance(tmp_path / "quad.glb")
    assert problem is None and look is not None and look.kind == "texture"
    rgb, _ = _render(mesh, look)
    _assert_quadrants(rgb)


def test_a_large_texture_is_held_downsampled(tmp_path):
    big = np.kron(_quadrant_image(4), np.ones((1100, 1100, 1), np.uint8))  # 4400 x 4400
    mesh, look, _ = load_mesh_and_appearance(_write_textured_obj(tmp_path / "big", big))
    assert max(look.texture.shape[:2]) <= MAX_TEXTURE_SIDE and look.texture.shape[:2] == (1100, 1100)  # 4400 / 4
    _assert_quadrants(_render(mesh, look)[0])


@pytest.mark.parametrize("damage", ["missing", "garbage", "absurd"])
def test_a_broken_texture_is_said_naming_the_file_and_the_model_renders_untextured(tmp_path, damage):
    folder = tmp_path / "obj"
    path = _write_textured_obj(folder, None if damage == "missing" else _quadrant_image())
    if damage == "garbage":
        (folder / "texture_map.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"not an image" * 20)
    if damage == "absurd":
        Image.fromarray(np.zeros((1, 1, 3), np.uint8)).save(folder / "texture_map.png")
    mesh, look, problem = load_mesh_and_appearance(path)
    assert look is None and problem is not None and str(folder / "texture_map.png") in problem and "untextured" in problem
    assert {"missing": "missing", "garbage": "cannot read", "absurd": "absurd"}[damage] in problem
    with pytest.raises(ModelError, match="texture_map.png"):
        load_mesh_and_appearance(path, on_problem="error")
    rgb, label = _render(mesh, None)
    assert (label == 1).sum() > 9000


def test_a_run_counts_the_models_whose_texture_is_broken_in_its_summary(tmp_path):
    from workbench import process
    from workbench.datasets.synthetic import YCB_STAND_INS

    models = tmp_path / "models"
    for i, name in enumerate(YCB_STAND_INS.values()):
        box = trimesh.creation.box(extents=(0.08, 0.06, 0.1))
        (models / name).mkdir(parents=True)
        if i == 0:  # one textured, one whose map is missing, the rest plain
            _write_textured_obj(models / name, _quadrant_image())
        elif i == 1:
            _write_textured_obj(models / name, None)
        else:
            (models / name / "model.ply").write_bytes(box.export(file_type="ply"))
    out = call(
        process.main, "synthetic", "--models", models, "--frames", 3, "--frontend", "simulated", "--backend", "max-mixture",
        "--no-record", "--no-plots", "--out", tmp_path, "--name", "r",
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    summary = json.loads((tmp_path / "r" / "summary.json").read_text())
    names = list(YCB_STAND_INS.values())
    assert summary["models"]["textured"] == 1 and summary["models"]["untextured"] == 4
    assert list(summary["models"]["texture_problems"]) == [names[1]]
    assert any("without their texture" in w and names[1] in w for w in summary["warnings"])
    assert "without their texture" in out.stdout + out.stderr


def test_a_bop_model_written_with_its_texture_reads_back_with_it(tmp_path):
    from workbench.datasets.bop.inout import read_model_ply, write_model_ply

    mesh, look, _ = load_mesh_and_appearance(_write_textured_obj(tmp_path / "quad", _quadrant_image()))
    write_model_ply(tmp_path / "models" / "obj_000001.ply", mesh.vertices, mesh, look)
    assert (tmp_path / "models" / "obj_000001.png").is_file()
    _, mesh2, look2, problem = read_model_ply(tmp_path / "models" / "obj_000001.ply")
    assert problem is None and look2 is not None and look2.kind == "texture"
    _assert_quadrants(_render(mesh2, look2)[0])


# --- the shared real frames -----------------------------------------------------------------


def _ncc_at(renderer: Renderer, model, T_co: np.ndarray, frame, real_mask: np.ndarray) -> float:
    renderer.clear()
    renderer.add_mesh(model.mesh, T_co, (255, 255, 255), 1, appearance=model.appearance)
    rgb, _, label = renderer.render(np.eye(4), background=(0, 0, 0), ambient=0.6)
    return masked_ncc(rgb, frame.rgb, (label == 1) & real_mask)


def test_on_real_frames_the_true_pose_matches_the_image_better_than_any_180_degree_turn(ycbv_root):
    """Each textured model at YCB-Video's ground-truth pose, against the same model turned 180°
    about each of its axes: the print's correlation with the real image over the object's visible
    pixels is higher at the truth (median over the frames), for every textured class present."""
    from workbench.datasets.ycbv import YcbvDataset, read_classes

    classes = read_classes(ycbv_root / "classes.txt")
    models = load_models(ycbv_root / "models")
    scores: dict[str, list[list[float]]] = {}
    for video in ("0000", "0002", "0050"):
        ds = YcbvDataset(ycbv_root, video)
        renderer = Renderer(ds.intrinsics, near=0.05, far=20.0)
        for f in list(ds)[::5]:
            for name, T in f.gt_object_poses.items():
                if models[name].appearance is None:
                    continue
                real = f.label == classes.index(name) + 1
                turns = [T @ make_pose(rotation_about(axis, np.pi), np.zeros(3)) for axis in np.eye(3)]
                scores.setdefault(name, []).append([_ncc_at(renderer, models[name], P, f, real) for P in [T, *turns]])
        renderer.release()
    textured_present = {"003_cracker_box", "005_tomato_soup_can", "006_mustard_bottle", "008_pudding_box", "009_gelatin_box", "010_potted_meat_can"}
    assert textured_present <= set(scores), sorted(scores)
    for name, s in scores.items():
        med = np.nanmedian(np.array(s), axis=0)
        assert med[0] > med[1:].max(), f"{name}: NCC at the truth {med[0]:.3f}, turned 180° about x, y, z {np.round(med[1:], 3).tolist()}"


def test_a_model_folder_keeps_its_appearance_and_a_points_only_load_drops_it(ycbv_root):
    m = load_model_folder(ycbv_root / "models" / "003_cracker_box")
    assert m.appearance is not None and m.appearance.texture.shape == (2048, 2048, 3) and m.appearance_problem is None
    bare = load_model_folder(ycbv_root / "models" / "024_bowl")
    assert bare.appearance is None and "texture_map.png" in (bare.appearance_problem or "")
    pts_only = load_model_folder(ycbv_root / "models" / "003_cracker_box", load_mesh=False)
    assert pts_only.mesh is None and pts_only.appearance is None


# --- the appearance score (issue 40 item 4) ---------------------------------------------------


def _flips(T: np.ndarray) -> list[np.ndarray]:
    return [T @ make_pose(rotation_about(axis, np.pi), np.zeros(3)) for axis in np.eye(3)]


def test_the_appearance_score_prefers_the_true_pose_to_its_turns_on_renders(ycbv_root):
    """Training-scene renders of the textured YCB-Video models (their lighting, camera colour and
    sensor noise): the projected print at the true pose correlates with the render better than the
    same model turned 180° about each of its axes, in nearly every view."""
    from workbench.datasets.user_objects import load_model_set
    from workbench.frontends.mhpe.scenes import YCB_CAMERA, MeshScenes
    from workbench.verify.appearance import appearance_scores, coloured_surface

    classes, models = load_model_set(ycbv_root)
    textured = [c for c in classes if models[c].appearance is not None]
    scenes = MeshScenes(models, textured, seed=5)
    surfaces = {c: coloured_surface(models[c]) for c in textured}
    wins, total = 0, 0
    try:
        for s in scenes.samples(12):
            for k, name in enumerate(s.names):
                T = make_pose(s.R[k], s.t[k])
                sc, counts = appearance_scores(surfaces[name], np.stack([T, *_flips(T)]), s.image, s.depth, YCB_CAMERA)
                if counts[0] < 200 or not np.all(np.isfinite(sc)):
                    continue
                total += 3
                wins += int((sc[0] > sc[1:]).sum())
    finally:
        scenes.release()
    assert total >= 60 and wins / total > 0.9, (wins, total)


def test_the_appearance_score_prefers_the_true_pose_to_its_turns_on_real_frames(ycbv_root):
    """The shared real frames (every 4th of each video): per textured class present, the median
    score at the ground-truth pose is above the median at each 180° turn."""
    from workbench.datasets.ycbv import YcbvDataset
    from workbench.verify.appearance import appearance_scores, coloured_surface

    models = load_models(ycbv_root / "models")
    surfaces = {n: coloured_surface(m) for n, m in models.items() if m.appearance is not None}
    scores: dict[str, list] = {}
    for video in ("0000", "0002", "0050"):
        ds = YcbvDataset(ycbv_root, video)
        for f in list(ds)[::4]:
            for name, T in f.gt_object_poses.items():
                if name in surfaces:
                    scores.setdefault(name, []).append(appearance_scores(surfaces[name], np.stack([T, *_flips(T)]), f.rgb, f.depth, ds.intrinsics)[0])
    assert {"003_cracker_box", "005_tomato_soup_can", "008_pudding_box", "009_gelatin_box", "035_power_drill"} <= set(scores)
    for name, s in scores.items():
        med = np.nanmedian(np.array(s), axis=0)
        assert med[0] > med[1:].max(), f"{name}: {np.round(med, 3).tolist()}"


def test_written_model_folders_keep_the_print_and_read_back_with_it(tmp_path):
    """generate's and the bag writer's model folders (write_model_folders) and the TUM writer's PLY
    (vertex colours) carry a textured model's print: what is read back renders it."""
    import trimesh as tm

    from workbench.core.objects import mesh_with_appearance, model_of, write_model_folders

    mesh, look, _ = load_mesh_and_appearance(_write_textured_obj(tmp_path / "src", _quadrant_image()))
    model = model_of("quad", np.asarray(mesh.vertices), mesh, look)
    write_model_folders({"quad": model}, tmp_path / "models")
    back = load_model_folder(tmp_path / "models" / "quad")
    assert back.appearance is not None and back.appearance.kind == "texture"
    _assert_quadrants(_render(back.mesh, back.appearance)[0])
    coloured = mesh_with_appearance(model)
    coloured.visual = coloured.visual.to_color()
    (tmp_path / "quad.ply").write_bytes(coloured.export(file_type="ply"))
    m2, look2, _ = load_mesh_and_appearance(tmp_path / "quad.ply")
    assert look2 is not None and look2.kind == "vertex colours" and isinstance(m2, tm.Trimesh)


def test_a_run_scores_each_hypothesis_by_its_print_and_chooses_among_its_twins(ycbv_root, tmp_path):
    """The built-in scene with YCB-Video's models (two of the five stand-ins have their print),
    simulated hypotheses (which turn the truth to its look-alike twins): hypotheses.parquet's
    appearance_score is there for the textured classes only; where the print prefers a twin, the
    twin takes the hypothesis's place, and the best of five lands nearer the truth than with the
    twins kept as given (--twin-margin inf): measured 0.032 against 0.070 m mean ADD on these 12
    frames. The summary says what was scored and chosen."""
    import polars as pl

    from workbench import process

    def best_add(name: str, *extra) -> tuple[float, pl.DataFrame]:
        p = call(
            process.main, "synthetic", "--models", ycbv_root / "models", "--frames", 12, "--frontend", "simulated", "--backend", "max-mixture",
            "--no-record", "--no-plots", "--out", tmp_path, "--name", name, *extra,
        )  # fmt: skip
        assert p.returncode == 0, p.stderr
        h = pl.read_parquet(tmp_path / name / "hypotheses.parquet")
        printed = h.filter(pl.col("object").is_in(["003_cracker_box", "005_tomato_soup_can"]))
        return float(printed.group_by("frame", "object").agg(pl.col("add_m").min())["add_m"].mean()), h

    chosen, h = best_add("twins")
    kept, h_kept = best_add("kept", "--twin-margin", "inf")
    frac = dict(h.group_by("object").agg(pl.col("appearance_score").is_not_null().mean()).iter_rows())
    assert frac["003_cracker_box"] > 0.8 and frac["005_tomato_soup_can"] > 0.8 and frac["025_mug"] == 0.0, frac
    assert chosen < 0.7 * kept, (chosen, kept)
    assert (h["appearance_twin"].fill_null(0) > 0).sum() > 10 and (h_kept["appearance_twin"].fill_null(0) == 0).all()
    summary = json.loads((tmp_path / "twins" / "summary.json").read_text())
    check = summary["models"]["appearance_check"]
    assert check["models_with_print"] == ["003_cracker_box", "005_tomato_soup_can"] and check["frames_scored"] == 12
    assert check["twin_chosen"] == (h["appearance_twin"].fill_null(0) > 0).sum() and check["objects_reweighted"] == 0
    assert summary["stage_seconds"]["verify"] > 0


def test_with_icp_the_print_is_scored_at_the_refined_poses(ycbv_root, tmp_path):
    """With --icp the appearance check runs after ICP: each hypothesis's appearance_score in
    hypotheses.parquet is its print's score at the pose the table holds (refined, the twin chosen
    there), and its twin is recorded. Scored before ICP (the order until now), the scores were of
    the front end's poses and the refined hypotheses lost their twin columns."""
    import polars as pl

    from workbench import process
    from workbench.core.geometry import pose_from_quat
    from workbench.datasets.ycbv import YcbvDataset
    from workbench.verify.appearance import appearance_scores
    from workbench.verify.stage import AppearanceStage

    p = call(
        process.main, ycbv_root, "--video", "0050", "--frames", 2, "--icp", "--backend", "max-mixture",
        "--no-record", "--no-plots", "--out", tmp_path, "--name", "icp",
    )  # fmt: skip
    assert p.returncode == 0, p.stderr
    h = pl.read_parquet(tmp_path / "icp" / "hypotheses.parquet")
    ds = YcbvDataset(ycbv_root, "0050", frames=2)
    stage = AppearanceStage.for_models(ds.models)
    assert stage is not None
    compared = agree = 0
    for frame in ds:
        rows = h.filter(pl.col("frame") == frame.index)
        for (obj,), g in rows.group_by("object"):
            surf = stage.surface(obj)
            if surf is None:
                assert g["appearance_score"].null_count() == g.height  # an object without a print: no score
                continue
            g = g.sort("hypothesis")
            assert g["appearance_twin"].null_count() == 0, obj
            poses = np.stack([pose_from_quat(np.array(r[:4]), np.array(r[4:])) for r in g.select("qw", "qx", "qy", "qz", "tx", "ty", "tz").rows()])
            now = appearance_scores(surf, poses, frame.rgb, frame.depth, frame.intrinsics or ds.intrinsics)[0]
            table = g["appearance_score"].fill_null(np.nan).to_numpy()
            compared += len(now)
            agree += int(np.sum(np.isclose(now, table, atol=1e-4) | (np.isnan(now) & np.isnan(table))))
    assert compared >= 30 and agree >= 0.9 * compared, (agree, compared)
