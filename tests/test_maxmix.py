import gtsam
import numpy as np
import pytest

from workbench.backend.maxmix import MaxMixture, NullHypothesis, component_factor, max_mixture_factor, se3_log, select_many
from workbench.core.geometry import exp_so3, make_pose

X = gtsam.symbol_shorthand.X
L = gtsam.symbol_shorthand.L
COV = np.diag([0.05**2] * 3 + [0.02**2] * 3)


def _values(T_wc, T_wo):
    v = gtsam.Values()
    v.insert(X(0), gtsam.Pose3(T_wc))
    v.insert(L(0), gtsam.Pose3(T_wo))
    return v


def _poses():
    T_wc = make_pose(exp_so3([0.1, -0.2, 0.3]), [0.5, -0.2, 1.0])
    T_wo = make_pose(exp_so3([-0.4, 0.1, 0.2]), [1.5, 0.7, 0.3])
    return T_wc, T_wo


def test_selects_the_most_likely_component():
    T_wc, T_wo = _poses()
    h = np.linalg.inv(T_wc) @ T_wo
    near = h @ make_pose(exp_so3([0.02, 0, 0]), [0.01, 0, 0])
    far = h @ make_pose(exp_so3([0.0, 2.0, 0]), [0.3, 0, 0])
    mix = MaxMixture(np.stack([far, near, far]), COV)
    assert mix.select(gtsam.Pose3(h)) == 1
    # a much larger weight on a far component cannot beat a near one by likelihood alone...
    mix_w = MaxMixture(np.stack([far, near]), COV, weights=np.array([0.99, 0.01]))
    assert mix_w.select(gtsam.Pose3(h)) == 1
    # ...but decides between two equally distant ones
    other = h @ make_pose(exp_so3([-0.02, 0, 0]), [-0.01, 0, 0])
    assert MaxMixture(np.stack([near, other]), COV, weights=np.array([0.2, 0.8])).select(gtsam.Pose3(h)) == 1


def test_error_and_jacobians_match_numerical_derivatives():
    T_wc, T_wo = _poses()
    h = np.linalg.inv(T_wc) @ T_wo
    Z = np.stack([h @ make_pose(exp_so3([0.05, -0.03, 0.02]), [0.02, 0.01, -0.03]), h @ make_pose(exp_so3([0, 3.0, 0]), [0.2, 0, 0])])
    covs = np.stack([COV, COV * 4])
    mix = MaxMixture(Z, covs, weights=np.array([0.3, 0.7]))
    f = max_mixture_factor(X(0), L(0), mix)
    v = _values(T_wc, T_wo)
    A, b = f.linearize(v).jacobian()
    assert A.shape == (7, 12) and b.shape == (7,)  # wrong shapes would crash gtsam
    e0 = f.unwhitenedError(v)
    assert np.allclose(-b, e0)
    # the constant row: sqrt(2 (c_j - c_min)) of the active component (0)
    c = -np.log([0.3, 0.7]) + 0.5 * np.array([np.linalg.slogdet(C)[1] for C in covs])
    assert e0[6] == pytest.approx(np.sqrt(2 * (c[0] - c.min())))
    eps = 1e-6
    num = np.zeros((7, 12))
    for k in range(12):
        d = np.zeros(6)
        d[k % 6] = eps
        vp = gtsam.Values(v)
        key = X(0) if k < 6 else L(0)
        vp.update(key, v.atPose3(key).retract(d))
        num[:, k] = (f.unwhitenedError(vp) - e0) / eps
    assert np.allclose(A, num, atol=1e-4)


def test_one_component_equals_a_between_factor():
    T_wc, T_wo = _poses()
    z = np.linalg.inv(T_wc) @ T_wo @ make_pose(exp_so3([0.1, 0.05, -0.02]), [0.05, -0.02, 0.04])
    v = _values(T_wc, T_wo)
    mm = max_mixture_factor(X(0), L(0), MaxMixture(z[None], COV))
    bf = gtsam.BetweenFactorPose3(X(0), L(0), gtsam.Pose3(z), gtsam.noiseModel.Gaussian.Covariance(COV))
    A1, b1 = mm.linearize(v).jacobian()
    A2, b2 = bf.linearize(v).jacobian()
    assert np.allclose(A1[:6], A2, atol=1e-9) and np.allclose(b1[:6], b2, atol=1e-9)
    assert np.allclose(A1[6], 0) and b1[6] == 0
    assert mm.error(v) == pytest.approx(bf.error(v), rel=1e-9)


def test_null_hypothesis_component():
    T_wc, T_wo = _poses()
    h = np.linalg.inv(T_wc) @ T_wo
    wrong = np.stack([h @ make_pose(exp_so3([0, 2.5, 0]), [0.5, 0, 0]), h @ make_pose(exp_so3([2.5, 0, 0]), [-0.5, 0, 0])])
    mix = MaxMixture(wrong, COV, null=NullHypothesis(weight=0.05, sigma_scale=30), null_measurement=h)
    assert mix.null_index == 2 and mix.select(gtsam.Pose3(h)) == 2
    mix_off = MaxMixture(wrong, COV)
    assert mix_off.null_index is None and len(mix_off.measurements) == 2


def test_isam2_switches_component_and_the_estimate_follows():
    """A landmark starts at hypothesis A; later, precise views put it at B. The first observation's
    max-mixture must switch to B (a plain Gaussian factor on A would drag the landmark away)."""
    A = make_pose(t=[2.0, 0.0, 0.0])
    B = make_pose(exp_so3([0, 0, 0.6]), [2.0, 0.8, 0.0])
    cam_sigma = gtsam.noiseModel.Isotropic.Sigma(6, 1e-4)

    def run(use_mixture: bool):
        p = gtsam.ISAM2Params()
        p.setRelinearizeThreshold(0.01)
        p.relinearizeSkip = 1
        isam = gtsam.ISAM2(p)
        g = gtsam.NonlinearFactorGraph()
        v = gtsam.Values()
        g.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(), cam_sigma))
        v.insert(X(0), gtsam.Pose3())
        mix = MaxMixture(np.stack([A, B]), COV)
        if use_mixture:
            g.add(max_mixture_factor(X(0), L(0), mix))
        else:
            g.add(gtsam.BetweenFactorPose3(X(0), L(0), gtsam.Pose3(A), gtsam.noiseModel.Gaussian.Covariance(COV)))
        v.insert(L(0), gtsam.Pose3(A))  # initialised at A
        isam.update(g, v)
        first = mix.select(gtsam.Pose3(isam.calculateEstimatePose3(L(0))))
        for k in range(1, 6):  # cameras at known poses that all see the landmark at B
            g = gtsam.NonlinearFactorGraph()
            v = gtsam.Values()
            T = make_pose(t=[0, -0.3 * k, 0])
            g.add(gtsam.PriorFactorPose3(X(k), gtsam.Pose3(T), cam_sigma))
            g.add(gtsam.BetweenFactorPose3(X(k), L(0), gtsam.Pose3(np.linalg.inv(T) @ B), gtsam.noiseModel.Gaussian.Covariance(COV)))
            v.insert(X(k), gtsam.Pose3(T))
            isam.update(g, v)
        for _ in range(3):
            isam.update()
        est = isam.calculateEstimatePose3(L(0)).matrix()
        return first, mix.select(gtsam.Pose3(est)), est

    first, last, est = run(True)
    assert (first, last) == (0, 1), "the active component must switch from A to B"
    assert np.linalg.norm(est[:3, 3] - B[:3, 3]) < 0.02
    _, _, est_plain = run(False)
    assert np.linalg.norm(est_plain[:3, 3] - B[:3, 3]) > 0.1  # the switch changed the estimate


def _random_pose(rng, angle: float) -> np.ndarray:
    axis = rng.normal(size=3)
    return make_pose(exp_so3(angle * axis / np.linalg.norm(axis)), rng.normal(size=3))


def test_batched_logmap_is_gtsams_and_gives_its_local_coordinates():
    """The switch re-checks use se3_log for Pose3.localCoordinates: angles from 0 to pi, the tiny
    ones and those next to pi (where the rotation's skew part loses its axis) included."""
    rng = np.random.default_rng(3)
    angles = np.concatenate([rng.uniform(0, np.pi, 2000), [0.0, 1e-13, 1e-7, np.pi - 1e-3, np.pi - 1e-6, np.pi - 0.011, np.pi - 0.009]])
    T = np.stack([_random_pose(rng, a) for a in angles])
    ref = np.array([gtsam.Pose3.Logmap(gtsam.Pose3(t)) for t in T])
    err = np.abs(se3_log(T) - ref).max(axis=1)
    assert err[angles < np.pi - 1e-2].max() < 1e-9  # beside pi the two formulas round differently (gtsam's uses the diagonal)
    assert err.max() < 1e-6
    Z, h = gtsam.Pose3(T[0]), gtsam.Pose3(T[1])
    assert np.allclose(Z.localCoordinates(h), se3_log(np.linalg.inv(T[0]) @ T[1]), atol=1e-9)


def test_batched_selection_is_each_mixtures_own():
    rng = np.random.default_rng(4)
    mixtures, rel = [], []
    for i in range(300):
        base = _random_pose(rng, rng.uniform(0, 3))
        Z = np.stack([base @ _random_pose(rng, 0.3) for _ in range(5)])
        Z[:, :3, 3] = base[:3, 3] + 0.05 * rng.normal(size=(5, 3))
        covs = np.stack([np.diag(rng.uniform(1e-4, 0.05, 6)) for _ in range(5)]) if i % 2 else COV
        null = NullHypothesis() if i % 3 == 0 else None  # six components: another batch
        mixtures.append(MaxMixture(Z, covs, rng.uniform(0.05, 1, 5), null=null))
        rel.append(base @ make_pose(exp_so3(0.2 * rng.normal(size=3)), 0.05 * rng.normal(size=3)))
    rel = np.stack(rel)
    want = [m.select(gtsam.Pose3(h)) for m, h in zip(mixtures, rel)]
    assert select_many(mixtures, rel).tolist() == want
    assert len(set(want)) > 3  # the poses spread over the components, not all one answer


def test_a_component_factor_is_the_max_mixture_factor_with_that_component_active():
    T_wc, T_wo = _poses()
    h = np.linalg.inv(T_wc) @ T_wo
    rng = np.random.default_rng(5)
    Z = np.stack([h @ make_pose(exp_so3(0.1 * rng.normal(size=3)), 0.03 * rng.normal(size=3)) for _ in range(4)])
    mix = MaxMixture(Z, np.stack([COV * s for s in (1, 2, 0.5, 3)]), weights=np.array([0.4, 0.3, 0.2, 0.1]))
    v = _values(T_wc, T_wo)
    j = mix.select(gtsam.Pose3(h))
    mm = max_mixture_factor(X(0), L(0), mix)
    one = component_factor(X(0), L(0), mix, j)
    assert np.allclose(one.whitenedError(v), mm.unwhitenedError(v)[:6], atol=1e-12)
    A1, _ = one.linearize(v).jacobian()
    A2, _ = mm.linearize(v).jacobian()
    assert np.allclose(A1, A2[:6], atol=1e-9)
    other = component_factor(X(0), L(0), mix, (j + 1) % 4)
    assert not np.allclose(other.whitenedError(v), mm.unwhitenedError(v)[:6])


def test_swapped_factors_make_the_custom_factors_choices_on_a_short_built_in_run():
    """The C++ between-factor swapped at each re-check against the Python factor that re-selects
    whenever iSAM2 relinearises it: the same run, the same choices (a difference only between
    equivalent poses of a symmetric object, whose turn about its axis nothing fixes), the same
    trajectory within 2 %. Longer runs: benchmarks/backend_growth.py."""
    from workbench.backend.params import MaxMixtureParams
    from workbench.core.metrics import adds_error
    from workbench.datasets.synthetic import SyntheticConfig, SyntheticDataset
    from workbench.frontends.simulated import SimulatorConfig
    from workbench.run.pipeline import run
    from workbench.run.spec import OutputSpec, RunSpec

    out = {}
    for factor in ("custom", "swap"):
        ds = SyntheticDataset(SyntheticConfig(frames=60, seed=1, render=False))
        spec = RunSpec(ds, "simulated", SimulatorConfig(seed=0), backends=("max-mixture",), seed=0, output=OutputSpec.none())
        spec.backend_options = {"max-mixture": MaxMixtureParams(factor=factor)}
        res = run(spec)
        b = res.backends["max-mixture"]
        out[factor] = (
            res.summary.backends["max-mixture"].ape_translation_rmse_m,
            list(b.observations()),
            [c.active_online for c in b.final_choices()],
            b.final_active(),
        )
    (ape_c, recs, online_c, final_c), (ape_s, _, online_s, final_s) = out["custom"], out["swap"]
    pairs = list(zip(recs, online_c, online_s)) + list(zip(recs, final_c, final_s))
    differ = [(r, a, b) for r, a, b in pairs if a != b]
    assert len(recs) > 200 and len(differ) <= 0.01 * len(pairs), len(differ)
    for r, a, b in differ:
        m = ds.models[r.object]
        assert adds_error(r.mixture.measurements[a].matrix(), r.mixture.measurements[b].matrix(), m.points) < 0.05 * m.diameter
    assert ape_s == pytest.approx(ape_c, rel=0.02)
