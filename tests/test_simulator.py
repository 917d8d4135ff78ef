import numpy as np

from workbench.core.geometry import inv, look_at, make_pose, rotation_about
from workbench.core.metrics import add_error, adds_error
from workbench.core.objects import builtin_models
from workbench.frontends.simulated import SimulatedFrontend, SimulatorConfig, feature_hidden

MODELS = builtin_models(scale=5.0)


def _mug_view(handle_towards_camera: bool) -> np.ndarray:
    """T_co of the mug (handle along its +x) seen from +x (handle visible) or from -x (hidden)."""
    eye = np.array([6.0 if handle_towards_camera else -6.0, 0.0, 1.5])
    return inv(look_at(eye, np.zeros(3)))


def _classify(fe, name, T_co, frame_index):
    m = MODELS[name]
    h = fe.hypotheses(frame_index, name, T_co)
    d = m.diameter
    near = [add_error(T, T_co, m.points) < 0.1 * d for T in h.poses]
    # symmetric look-alikes: same appearance (small ADD-S), another pose (large ADD)
    sym = [add_error(T, T_co, m.points) > 0.2 * d and adds_error(T, T_co, m.points) < 0.06 * d for T in h.poses]
    return h, near, sym


def test_mug_is_unambiguous_only_when_its_handle_faces_the_camera():
    fe = SimulatedFrontend(MODELS, SimulatorConfig(inclusion_rate=1.0))
    sym = MODELS["mug"].symmetry
    assert not feature_hidden(sym, _mug_view(True)) and feature_hidden(sym, _mug_view(False))
    n_sym_visible = n_sym_hidden = 0
    for k in range(30):
        _, _, s1 = _classify(fe, "mug", _mug_view(True), k)
        _, _, s2 = _classify(fe, "mug", _mug_view(False), k)
        n_sym_visible += sum(s1)
        n_sym_hidden += sum(s2)
    assert n_sym_visible == 0
    assert n_sym_hidden >= 30 * 2  # rotations about the axis while the handle is hidden


def test_box_and_clamp_get_their_flips():
    fe = SimulatedFrontend(MODELS, SimulatorConfig(inclusion_rate=1.0))
    T_co = make_pose(rotation_about([1, 1, 0], 0.7), [0.3, -0.2, 5.0])
    for name in ("box", "clamp"):
        counts = sum(sum(_classify(fe, name, T_co, k)[2]) for k in range(20))
        assert counts >= 20, name


def test_inclusion_rate_and_shuffle():
    T_co = make_pose(rotation_about([0, 1, 0], 0.4), [0.0, 0.0, 5.0])
    for rate in (0.0, 0.7, 1.0):
        fe = SimulatedFrontend(MODELS, SimulatorConfig(inclusion_rate=rate, seed=1))
        included, where = 0, []
        m = MODELS["can"]
        for k in range(300):
            h = fe.hypotheses(k, "can", T_co)  # near the truth only: no ADD-S needed (the slow nearest-neighbour part)
            near = [add_error(T, T_co, m.points) < 0.1 * m.diameter for T in h.poses]
            assert h.n == 5
            if any(near):
                included += 1
                where.append(int(np.argmax(near)))
        assert abs(included / 300 - rate) < 0.08, rate
        if rate > 0:
            assert len(set(where)) == 5  # shuffled: the near-truth one sits in every branch


def test_deterministic_for_a_seed():
    T_co = make_pose(t=[0, 0, 5.0])
    a = SimulatedFrontend(MODELS, SimulatorConfig(seed=4)).hypotheses(7, "box", T_co)
    b = SimulatedFrontend(MODELS, SimulatorConfig(seed=4)).hypotheses(7, "box", T_co)
    c = SimulatedFrontend(MODELS, SimulatorConfig(seed=5)).hypotheses(7, "box", T_co)
    assert np.array_equal(a.poses, b.poses) and not np.allclose(a.poses, c.poses)
