"""The baselines, ProMP (movement_primitives, real) and NS-KMP, behind the via-point interface."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

import ikmp
from ikmp.baselines import NullSpaceKMP, ProMP


@pytest.fixture(scope="module")
def demos() -> ikmp.datasets.Demos:
    return ikmp.datasets.letter("G", n_demos=5, n_samples=100, random_state=0)


@pytest.fixture(scope="module")
def ref(demos: ikmp.datasets.Demos) -> ikmp.ReferenceTrajectory:
    return ikmp.ReferenceTrajectory.from_demos(demos.inputs, demos.outputs, n_points=100)


def _targets(ref: ikmp.ReferenceTrajectory) -> tuple[list[float], np.ndarray]:
    s = [0.5, 1.0, 1.5]
    idx = [int(np.argmin(np.abs(ref.s[:, 0] - t))) for t in s]
    offsets = np.array([[0.2, 0.0], [0.0, 0.2], [-0.15, -0.15]])
    return s, ref.mu[idx] + offsets


# ---------------------------------------------------------------------------- ProMP
def test_promp_conditioning_moves_to_points(demos, ref):
    p = ProMP(demos, n_weights_per_dim=20)
    s, mus = _targets(ref)
    before = np.linalg.norm(p.predict_mean(s) - mus, axis=1)
    ids = [p.add_via_point(t, m, 1e-9) for t, m in zip(s, mus, strict=True)]
    assert ids == [0, 1, 2]
    after = np.linalg.norm(p.predict_mean(s) - mus, axis=1)
    assert np.all(after < 0.1 * before)
    scale = np.linalg.norm(np.ptp(ref.mu, axis=0))
    assert after.max() < 0.02 * scale
    mean, cov = p.predict(ref.s)
    assert mean.shape == (100, 2) and cov.shape == (100, 2, 2)
    assert_allclose(mean, p.predict_mean(ref.s), rtol=0, atol=1e-12)
    assert np.all(np.linalg.eigvalsh(cov) > -1e-12)
    assert set(p.via_points) == {0, 1, 2}


def test_promp_move_and_remove(demos, ref):
    p = ProMP(demos.inputs, demos.outputs, n_weights_per_dim=15)
    prior = p.predict_mean(ref.s)
    s, mus = _targets(ref)
    vid = p.add_via_point(s[0], mus[0], 1e-9)
    p.move_via_point(vid, mus[0] + [0.0, 0.1])
    assert_allclose(p.predict_mean([s[0]])[0], mus[0] + [0.0, 0.1], atol=0.02)
    p.remove_via_point(vid)
    assert_allclose(p.predict_mean(ref.s), prior, rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="unknown via-point id"):
        p.remove_via_point(vid)
    with pytest.raises(ValueError, match="unknown via-point id"):
        p.move_via_point(7, mus[0])


def test_promp_add_conditions_the_posterior_as_the_prior_on_all_points(demos, ref, monkeypatch):
    """An add conditions the current posterior once; the result is, bit for bit, the prior
    conditioned on every point in order (what a move or a removal recomputes)."""
    p = ProMP(demos, n_weights_per_dim=20)
    s, mus = _targets(ref)
    for t, m in zip(s, mus, strict=True):
        p.add_via_point(t, m, 1e-6)
    incremental = p.predict(ref.s)
    p._condition()  # from the prior, over all points
    again = p.predict(ref.s)
    for a, b in zip(incremental, again, strict=True):
        assert_allclose(a, b, rtol=0, atol=0)
    before = p.predict(ref.s)
    with pytest.raises(ValueError, match="sigma_bar"):
        p.add_via_point(s[0], mus[0], np.full((2, 2), np.nan))
    from movement_primitives.promp import ProMP as MPProMP

    def fails(self, *args, **kw):
        raise np.linalg.LinAlgError("Singular matrix")

    monkeypatch.setattr(MPProMP, "condition_position", fails)
    with pytest.raises(ValueError, match="ProMP conditioning failed: Singular matrix"):
        p.add_via_point(s[0], mus[0], 1e-6)
    monkeypatch.undo()
    for a, b in zip(p.predict(ref.s), before, strict=True):
        assert_allclose(a, b, rtol=0, atol=0)
    assert set(p.via_points) == {0, 1, 2}
    assert p.add_via_point(s[0], mus[0], 1e-6) == 3


def test_promp_does_not_modify_time_arrays(demos):
    p = ProMP(demos, n_weights_per_dim=10)
    t = np.linspace(0.2, 1.8, 9)
    t_copy = t.copy()
    p.predict(t)
    p.predict_mean(t)
    assert_allclose(t, t_copy, rtol=0, atol=0)
    inputs = [x.copy() for x in demos.inputs]
    ProMP(inputs, demos.outputs, n_weights_per_dim=10)
    for a, b in zip(inputs, demos.inputs, strict=True):
        assert_allclose(a, b, rtol=0, atol=0)


def test_promp_clone_and_params(demos, ref):
    p = ProMP(demos, n_weights_per_dim=12)
    s, mus = _targets(ref)
    for t, m in zip(s, mus, strict=True):
        p.add_via_point(t, m, 1e-9)
    q = p.clone(n_weights_per_dim=25)
    assert q.get_params()["n_weights_per_dim"] == 25
    assert p.get_params()["n_weights_per_dim"] == 12
    assert set(q.via_points) == set(p.via_points)
    assert q.add_via_point(1.2, mus[1], 1e-9) == 3
    assert_allclose(q.predict_mean(s), mus, atol=0.02)


def test_promp_bad_input(demos):
    d7 = ikmp.datasets.transport(n_demos=2, n_samples=40, random_state=0).left
    with pytest.raises(ValueError, match="time input only"):
        ProMP(d7.inputs, d7.outputs)
    p = ProMP(demos, n_weights_per_dim=10)
    with pytest.raises(ValueError, match="time range"):
        p.predict([5.0])
    with pytest.raises(ValueError, match="time range"):
        p.add_via_point(-1.0, [0.0, 0.0])
    with pytest.raises(ValueError, match="mu_bar"):
        p.add_via_point(1.0, [0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="NaN"):
        p.add_via_point(1.0, [np.nan, 0.0])
    with pytest.raises(ValueError, match="positive definite"):
        p.add_via_point(1.0, [0.0, 0.0], -np.eye(2))
    with pytest.raises(ValueError, match="n_weights_per_dim"):
        ProMP(demos, n_weights_per_dim=0)
    assert p.via_points == {}


@pytest.mark.filterwarnings("error")  # no overflow warnings, no LAPACK handed NaN
def test_promp_fit_failure_is_a_value_error(demos, monkeypatch):
    # the audit's case: |x|^2 overflows in the EM fit, which raised "SVD did not converge"
    with pytest.raises(ValueError, match=r"ProMP fit failed: .*too large.*rescale the data"):
        ProMP([demos.inputs[0]], [demos.outputs[0] * 1e200])
    with pytest.raises(ValueError, match=r"ProMP fit failed: .*max \|x\| = 1e\+200"):
        ProMP(demos.inputs, [np.full_like(x, 1e200) for x in demos.outputs])
    # large but representable outputs fit, to about the unscaled fit scaled (the EM's start and
    # stopping rule are not scale invariant)
    t = np.linspace(demos.inputs[0][0, 0], demos.inputs[0][-1, 0], 25)
    base = ProMP(demos, n_weights_per_dim=10)
    big = ProMP(demos.inputs, [x * 1e100 for x in demos.outputs], n_weights_per_dim=10)
    assert_allclose(big.predict_mean(t) / 1e100, base.predict_mean(t), rtol=0, atol=1e-4)
    # a fit that fails inside movement_primitives, or gives non-finite weights: ValueError too
    from movement_primitives.promp import ProMP as MPProMP

    def singular(self, *args, **kw):
        raise np.linalg.LinAlgError("SVD did not converge")

    with monkeypatch.context() as mp:
        mp.setattr(MPProMP, "imitate", singular)
        with pytest.raises(ValueError, match=r"ProMP fit failed \(LinAlgError: SVD did not"):
            ProMP(demos)

    def overflowed(self, *args, **kw):
        self.weight_mean = np.full_like(self.weight_mean, np.nan)

    with monkeypatch.context() as mp:
        mp.setattr(MPProMP, "imitate", overflowed)
        with pytest.raises(ValueError, match="weight distribution is not finite"):
            ProMP(demos)


def test_promp_degenerate_demos_fit_sensibly(demos):
    t = np.linspace(demos.inputs[0][0, 0], demos.inputs[0][-1, 0], 25)
    # one demonstration: its own trajectory, with a small covariance
    s0, x0 = demos.inputs[0][:, 0], demos.outputs[0]
    one = ProMP([demos.inputs[0]], [x0])
    mean, cov = one.predict(t)
    demo = np.stack([np.interp(t, s0, x0[:, j]) for j in range(2)], axis=1)
    assert np.abs(mean - demo).max() < 0.01 * np.ptp(x0)  # measured: 0.0035
    assert np.all(np.isfinite(cov)) and np.abs(cov).max() < 1e-5
    # constant demonstrations: the constant, with a vanishing covariance
    const = ProMP(demos.inputs, [np.ones_like(x) for x in demos.outputs])
    mean, cov = const.predict(t)
    assert_allclose(mean, 1.0, rtol=0, atol=1e-9)
    assert np.abs(cov).max() < 1e-9
    # conditioning works; the demos' prior is almost certain (covariance ~1e-11 against the
    # point's 1e-9), so Bayes moves it only part of the way
    assert const.add_via_point(1.0, [1.5, 1.0]) == 0
    mean, cov = const.predict(t)
    assert np.all(np.isfinite(mean)) and np.all(np.isfinite(cov))
    at = const.predict_mean([1.0])[0]
    assert 1.0 < at[0] < 1.5 and abs(at[1] - 1.0) < 1e-9


def test_baselines_reject_boolean_ids(demos, ref):
    p = ProMP(demos, n_weights_per_dim=10)
    m = NullSpaceKMP(ref, kh=50.0)
    for model in (p, m):
        ids = [model.add_via_point(0.5, ref.mu[25]), model.add_via_point(1.0, ref.mu[50])]
        assert ids == [0, 1]  # True == 1 would find id 1
        before = model.predict_mean(ref.s)
        for bad in (True, np.True_, False):
            with pytest.raises(ValueError, match=f"unknown via-point id {bad!r}"):
                model.remove_via_point(bad)
            with pytest.raises(ValueError, match=f"unknown via-point id {bad!r}"):
                model.move_via_point(bad, ref.mu[50] + 0.1)
        np.testing.assert_array_equal(model.predict_mean(ref.s), before)
        assert list(model.via_points) == ids


# ---------------------------------------------------------------------------- NS-KMP
def test_nskmp_moves_towards_points_without_passing(ref):
    kh = 50.0
    s, mus = _targets(ref)
    kmp = ikmp.KMP(ref, kh=kh)
    before = np.linalg.norm(kmp.predict_mean(s) - mus, axis=1)
    errs = []
    for box in (1.0, 10.0, 1000.0):
        m = NullSpaceKMP(ref, kh=kh, search_range=box)
        for t, mu in zip(s, mus, strict=True):
            m.add_via_point(t, mu, 1e-9)
        errs.append(np.linalg.norm(m.predict_mean(s) - mus, axis=1))
        assert m.last_result is not None
    # Towards the points, more so with a wider search box, ...
    assert np.all(errs[0] < before)
    assert errs[1].sum() < errs[0].sum() and errs[2].sum() < errs[1].sum()
    # ... but with the default box it does not pass through them (unlike KMP).
    scale = np.linalg.norm(np.ptp(ref.mu, axis=0))
    assert errs[1].max() > 1e-2 * scale
    ik = ikmp.InstantKMP(ref, kh=kh)
    for t, mu in zip(s, mus, strict=True):
        ik.add_via_point(t, mu, 1e-9)
    assert np.linalg.norm(ik.predict_mean(s) - mus, axis=1).max() < 1e-3 * scale


def test_nskmp_interface_and_null_space(ref):
    kh = 50.0
    m = NullSpaceKMP(ref, kh=kh, lambda_mean=1.0, lambda_cov=3.0)
    kmp = ikmp.KMP(ref, kh=kh, lambda_mean=1.0, lambda_cov=3.0)
    s, mus = _targets(ref)
    ids = [m.add_via_point(t, mu) for t, mu in zip(s, mus, strict=True)]
    mean, cov = m.predict(ref.s)
    assert mean.shape == (100, 2) and cov.shape == (100, 2, 2)
    assert_allclose(mean, m.predict_mean(ref.s), rtol=0, atol=1e-12)
    # The secondary command does not change the covariance: KMP's on the fixed reference.
    assert_allclose(cov, kmp.predict(ref.s)[1], rtol=1e-10, atol=1e-12)
    # The secondary term lives in the projector's range: small where the demos agree.
    k_mean = kmp.predict_mean(ref.s)
    assert np.abs(mean - k_mean).max() > 0.0
    here = m.predict_mean([s[0]])[0]
    new_target = mus[0] + 0.1
    m.move_via_point(ids[0], new_target)
    moved = m.predict_mean([s[0]])[0]
    assert np.linalg.norm(moved - new_target) < np.linalg.norm(here - new_target)
    c = m.clone(search_range=2.0)
    assert c.get_params()["search_range"] == 2.0 and set(c.via_points) == set(ids)
    for vid in ids:
        m.remove_via_point(vid)
    assert_allclose(m.predict_mean(ref.s), k_mean, rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="unknown via-point id"):
        m.remove_via_point(ids[0])
    with pytest.raises(ValueError, match="search_range"):
        NullSpaceKMP(ref, kh=kh, search_range=0.0)
    with pytest.raises(ValueError, match="kh"):
        NullSpaceKMP(ref, kh=-1.0)


def test_nskmp_multidimensional_input():
    rng = np.random.default_rng(0)
    s = rng.uniform(-1, 1, (40, 3))
    mu = np.column_stack([np.sin(s[:, 0]), np.cos(s[:, 1])])
    sigma = np.tile(0.01 * np.eye(2), (40, 1, 1))
    ref = ikmp.ReferenceTrajectory(s, mu, sigma)
    m = NullSpaceKMP(ref, kh=2.0)
    target = mu[5] + 0.05
    before = np.linalg.norm(ikmp.KMP(ref, kh=2.0).predict_mean(s[5]) - target)
    m.add_via_point(s[5], target, 1e-9)
    after = np.linalg.norm(m.predict_mean(s[5])[0] - target)
    assert after < before


@pytest.mark.filterwarnings("error")  # no overflow warnings
def test_nskmp_refuses_a_non_finite_objective_and_stays_as_it_was(demos, ref, monkeypatch):
    def state(m):
        return (
            m.predict(ref.s),
            m.last_result,
            m._next_id,
            m.via_points.keys(),
            m.secondary_amplitudes,
        )

    def same(a, b):
        for x, y in zip(a[0], b[0], strict=True):
            np.testing.assert_array_equal(x, y)
        assert a[1] is b[1] and a[2:4] == b[2:4]
        assert a[4].keys() == b[4].keys()
        for k in a[4]:
            np.testing.assert_array_equal(a[4][k], b[4][k])

    # the audit's case: a desired mean of 1e200 (its square overflows the objective)
    m = NullSpaceKMP(
        ikmp.ReferenceTrajectory.from_demos(demos.inputs, demos.outputs, n_points=60), kh=50.0
    )
    vid = m.add_via_point(0.5, [0.1, 0.2])
    before = state(m)
    with pytest.raises(ValueError, match="rescale the data"):
        m.add_via_point(1.0, [1e200, 0.0])
    with pytest.raises(ValueError, match="rescale the data"):
        m.move_via_point(vid, [1e200, 0.0])
    same(state(m), before)

    # a trajectory scale of 1e-10: a desired mean of 1e149 overflows the objective even though
    # the mean itself is accepted
    tiny = ikmp.ReferenceTrajectory(ref.s, ref.mu * 1e-10, ref.sigma)
    m = NullSpaceKMP(tiny, kh=50.0)
    vid = m.add_via_point(0.5, tiny.mu[25] * 1.1)
    before = state(m)
    with pytest.raises(ValueError, match=r"NS-KMP objective overflows.*rescale the data"):
        m.add_via_point(1.0, [1e149, 0.0])
    with pytest.raises(ValueError, match="NS-KMP objective overflows"):
        m.move_via_point(vid, [0.0, -1e149])
    same(state(m), before)

    # an optimiser that returns non-finite amplitudes: refused too
    import ikmp.baselines.nskmp as nskmp

    real = nskmp.minimize

    def broken(*args, **kw):
        res = real(*args, **kw)
        res.x = np.full_like(res.x, np.nan)
        return res

    monkeypatch.setattr(nskmp, "minimize", broken)
    with pytest.raises(ValueError, match="NS-KMP optimisation gave a non-finite result"):
        m.add_via_point(1.5, tiny.mu[80])
    same(state(m), before)
