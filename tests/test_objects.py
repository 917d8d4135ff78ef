import numpy as np
import pytest

from workbench.core.geometry import make_pose, rotation_about
from workbench.core.metrics import add_error, adds_error
from workbench.core.objects import BUILTIN_NAMES, ModelError, builtin_model, load_model_folder, load_models


def test_builtin_models_are_scaled_and_have_points():
    for name in BUILTIN_NAMES:
        m1 = builtin_model(name, 1.0)
        m5 = builtin_model(name, 5.0)
        assert m1.points.shape == (2620, 3)
        assert 0.08 < m1.diameter < 0.35  # YCB-like sizes before scaling
        assert m5.diameter == pytest.approx(5 * m1.diameter, rel=0.05)


@pytest.mark.parametrize("name", ["box", "clamp"])
def test_discrete_symmetries_map_the_object_onto_itself(name):
    m = builtin_model(name)
    for R in m.symmetry.discrete_rotations():
        S = make_pose(R)
        adds = adds_error(S, np.eye(4), m.points)
        add = add_error(S, np.eye(4), m.points)
        assert adds < 0.05 * m.diameter, "symmetric pose must look the same (small ADD-S)"
        assert add > 0.2 * m.diameter, "but it is a different pose (large ADD)"


@pytest.mark.parametrize("name", ["can", "bowl"])
def test_continuous_symmetry(name):
    m = builtin_model(name)
    S = make_pose(rotation_about(m.symmetry.axis, 1.3))
    assert adds_error(S, np.eye(4), m.points) < 0.03 * m.diameter


def test_mug_handle_breaks_the_symmetry():
    from scipy.spatial import cKDTree

    m = builtin_model("mug")
    rotated = m.points @ rotation_about(m.symmetry.axis, np.pi).T
    d, _ = cKDTree(rotated).query(m.points)
    assert d.max() > 0.1 * m.diameter  # the handle's points find no partner: not symmetric
    assert np.median(d) < 0.02 * m.diameter  # while the body is


def test_ycb_models_load(ycbv_root):
    models = load_models(ycbv_root / "models", ["025_mug", "024_bowl", "051_large_clamp"])
    mug = models["025_mug"]
    assert mug.points.shape[1] == 3 and len(mug.points) >= 2620
    assert 0.1 < mug.diameter < 0.2
    assert mug.mesh is not None and len(mug.mesh.faces) > 10000
    # the mug's handle direction is found from its points: far from the axis
    f = np.asarray(mug.symmetry.feature)
    assert abs(np.linalg.norm(f) - 1) < 1e-9 and abs(f[2]) < 0.2
    assert models["051_large_clamp"].symmetry.adds and models["024_bowl"].symmetry.axis is not None


def test_missing_model_folder_is_a_clear_error(tmp_path):
    with pytest.raises(ModelError, match="points.xyz"):
        load_model_folder(tmp_path / "nothing")
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "points.xyz").write_text("1 2 x\n")
    with pytest.raises(ModelError, match="cannot read"):
        load_model_folder(tmp_path / "bad")


def test_models_load_from_ply_obj_or_points(tmp_path):
    import trimesh

    from workbench.core.objects import load_model_folder, load_models

    mesh = trimesh.creation.box(extents=[0.1, 0.2, 0.3])
    for name, fname in (("a", "model.ply"), ("b", "textured_simple.obj")):
        (tmp_path / name).mkdir()
        mesh.export(tmp_path / name / fname)
    (tmp_path / "c").mkdir()
    np.savetxt(tmp_path / "c" / "points.xyz", mesh.vertices)
    models = load_models(tmp_path)
    assert sorted(models) == ["a", "b", "c"]
    diag = float(np.linalg.norm([0.1, 0.2, 0.3]))
    half = np.array([0.05, 0.1, 0.15])
    for name in ("a", "b"):  # sampled on the surface: every point on the box, the diameter its diagonal
        pts = models[name].points
        assert len(pts) == 2620 and np.all(np.abs(pts).max(axis=0) <= half + 1e-6)  # OBJ keeps 8 digits
        assert np.all(np.isclose(np.abs(pts), half, atol=1e-6).any(axis=1))  # on a face, not inside
        assert models[name].diameter == pytest.approx(diag, rel=0.02)
    assert models["c"].diameter == pytest.approx(diag) and models["c"].mesh is None
    (tmp_path / "d").mkdir()
    with pytest.raises(Exception, match="neither points.xyz nor a mesh"):
        load_model_folder(tmp_path / "d")


@pytest.mark.parametrize("name", ["clamp", "box", "mug"])
def test_model_offset_registers_a_recentred_rotated_copy_and_rejects_another_object(name):
    """A dataset's copy of a training mesh in another frame (as BOP's ycbv models are YCB-Video's,
    re-centred) is registered onto the trained points. A shifted copy comes back within 1 % of
    its diameter at every point; a rotated one onto the same surface (exactly where the shape has no symmetry, up to
    a symmetry where it has: the box's flips, the clamp's mirror pose); the same frame gives the
    identity; another object gives None."""
    from scipy.spatial import cKDTree

    from workbench.core.objects import model_offset, sample_points

    m = builtin_model(name)
    trained = sample_points(m.mesh, 512, seed=1)
    dense = sample_points(m.mesh, 4000, seed=2)
    surface = cKDTree(sample_points(m.mesh, 40000, seed=3))  # fine enough that a flipped copy of `dense` lies on it
    shift = make_pose(None, np.array([0.01, -0.02, 0.005]))
    turn = make_pose(rotation_about(np.array([0.0, 0.0, 1.0]), 2.0) @ rotation_about(np.array([1.0, 0.0, 0.0]), 0.7), np.array([0.03, 0.0, -0.01]))
    for T_true, exact in ((shift, True), (turn, name == "mug")):
        copy = dense @ T_true[:3, :3].T + T_true[:3, 3]  # x_copy = T_true x_trained
        T, fit = model_offset(trained, copy, m.diameter)
        back = copy @ T[:3, :3].T + T[:3, 3]
        assert fit < 0.02 and surface.query(back)[0].mean() < 0.005 * m.diameter
        if exact:
            assert np.abs(back - dense).max() < 0.01 * m.diameter
    same, _ = model_offset(trained, dense, m.diameter)
    assert np.array_equal(same, np.eye(4))
    other = builtin_model("bowl")
    assert model_offset(trained, sample_points(other.mesh, 4000), m.diameter) is None
