"""Eq. (5) and exact adaptation: desired points with sigma_bar = 1e-9 I are passed.

The adaptation rule is checked against the independent bookkeeping of ``Eq5Model``
(tests/kmp_reference.py); the passing of desired points on real demonstrations (the figure-eight
of the obstacle task with the paper's kh = 0.2, lambda = 2) and on 7-D inputs (the left arm's
kh = 0.04, lambda = 0.1), at replace and append positions and outside the demonstrated inputs.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from kmp_reference import (
    Eq5Model,
    Params,
    direct_predict,
    half_min_spacing,
    one_blas_thread,
    sorted_rows,
    synthetic_reference,
)
from numpy.testing import assert_allclose, assert_array_equal

import ikmp
from ikmp import datasets

_one_blas_thread = pytest.fixture(autouse=True)(one_blas_thread)

MODELS = ["KMP", "InstantKMP", "MixtureKMP"]


def _model(name: str, ref: ikmp.ReferenceTrajectory, **kw: Any) -> Any:
    if name == "KMP":
        return ikmp.KMP(ref, **kw)
    if name == "InstantKMP":
        return ikmp.InstantKMP(ref, **kw)
    return ikmp.MixtureKMP(ref, n_models=4, **kw)


@pytest.fixture(scope="module")
def eight() -> ikmp.ReferenceTrajectory:
    demos = datasets.figure_eight()
    return ikmp.ReferenceTrajectory.from_demos(demos.inputs, demos.outputs, n_points=100)


# ----------------------------------------------------------------------------- passing points
@pytest.mark.parametrize("name", MODELS)
def test_desired_points_are_passed_figure_eight(name: str, eight: ikmp.ReferenceTrajectory) -> None:
    """Obstacle task: N = 100, D = 3, kh = 0.2, lambda = 2 (Section VI-B), three desired points
    (a replacement on a reference input, an append between two inputs, one after the end of the
    demonstrations) and one before the start; each passed within 1e-3 of the extent."""
    s, mu = eight.s[:, 0], eight.mu
    extent = float(np.max(np.ptp(mu, axis=0)))
    h = s[1] - s[0]
    m = _model(name, eight, kh=0.2, lambda_mean=2.0)
    rng = np.random.default_rng(0)
    points = [
        (s[30], mu[30] + 0.1 * extent * rng.standard_normal(3)),  # replaces point 30
        (s[61] + 0.5 * h, mu[61] + 0.1 * extent * rng.standard_normal(3)),  # appended
        (s[-1] + 1.5, mu[-1] + 0.05 * extent),  # after the demonstrations
        (s[0] - 0.7, mu[0] - 0.05 * extent),  # before them
    ]
    for sb, mb in points:
        m.add_via_point(sb, mb, 1e-9 * np.eye(3))
    if name != "MixtureKMP":
        assert m.n_points == 103  # one replacement, three appends
    got = m.predict_mean(np.array([p[0] for p in points]))
    want = np.array([p[1] for p in points])
    assert_allclose(got, want, rtol=0, atol=1e-3 * extent)
    # the covariance collapses at the desired points too
    cov = m.predict(np.array([p[0] for p in points]))[1]
    assert np.all(np.linalg.eigvalsh(cov) < 1e-3 * np.linalg.eigvalsh(m.predict(s[50])[1])[0, -1])


@pytest.mark.parametrize("name", MODELS)
def test_desired_points_are_passed_seven_dimensional_input(name: str) -> None:
    """Left arm of the transport task: I = 7, D = 7, kh = 0.04, lambda = 0.1."""
    rng = np.random.default_rng(1)
    s, mu, sig = synthetic_reference(60, 7, 7, rng)
    ref = ikmp.ReferenceTrajectory(s, mu, sig)
    extent = float(np.max(np.ptp(mu, axis=0)))
    m = _model(name, ref, kh=0.04, lambda_mean=0.1)
    outside = s[-1] + 2.0 * (s[-1] - s[-2])
    pts = [
        (s[10], mu[10] + 0.2 * extent),
        (0.5 * (s[40] + s[41]), mu[40] - 0.2 * extent),
        (outside, mu[-1] + 0.1 * extent),
    ]
    vids = [m.add_via_point(sb, mb, 1e-9 * np.eye(7)) for sb, mb in pts]
    S = np.array([p[0] for p in pts])
    assert_allclose(m.predict_mean(S), np.array([p[1] for p in pts]), atol=1e-3 * extent)
    # after a drag the moved point is passed, the others still are
    m.move_via_point(vids[1], mu[41])
    want = np.array([pts[0][1], mu[41], pts[2][1]])
    assert_allclose(m.predict_mean(S), want, atol=1e-3 * extent)


@pytest.mark.parametrize("name", MODELS)
def test_many_desired_points_passed_after_updates(name: str) -> None:
    """Ten 1e-9 I points added, half moved, three removed: the live ones are all passed."""
    rng = np.random.default_rng(2)
    s, mu, sig = synthetic_reference(50, 1, 2, rng)
    ref = ikmp.ReferenceTrajectory(s[:, 0], mu, sig)
    extent = float(np.max(np.ptp(mu, axis=0)))
    m = _model(name, ref, kh=2.0, lambda_mean=1.0, lambda_cov=0.3)
    idx = rng.choice(50, 10, replace=False)
    live = {}
    for k, i in enumerate(idx):
        sb = s[i] + (0.0 if k % 2 else 0.4 * (s[1] - s[0]))  # replace / append
        mb = mu[i] + 0.3 * extent * rng.standard_normal(2)
        live[m.add_via_point(sb, mb, 1e-9 * np.eye(2))] = (sb, mb)
    for vid in list(live)[::2]:
        mb = live[vid][1] + 0.2 * extent
        m.move_via_point(vid, mb)
        live[vid] = (live[vid][0], mb)
    for vid in list(live)[1:7:2]:
        m.remove_via_point(vid)
        del live[vid]
    S = np.array([v[0] for v in live.values()])
    assert_allclose(m.predict_mean(S), np.array([v[1] for v in live.values()]), atol=1e-3 * extent)


# ----------------------------------------------------------------------------- eq. (5)
def test_default_zeta_is_half_the_smallest_spacing() -> None:
    rng = np.random.default_rng(3)
    t = np.sort(rng.uniform(0, 5, 25))
    ref = ikmp.ReferenceTrajectory(t, np.sin(t)[:, None], np.full((25, 1, 1), 1e-3))
    # less a margin of 1e-9 of it (ZETA_MARGIN: midpoints append whatever the rounding)
    zeta = ikmp.KMP(ref, kh=1.0).zeta
    assert zeta == pytest.approx(half_min_spacing(t), rel=2e-9) and zeta < half_min_spacing(t)
    s7, mu7, sig7 = synthetic_reference(30, 7, 2, rng)
    ref7 = ikmp.ReferenceTrajectory(s7, mu7, sig7)
    assert ikmp.InstantKMP(ref7, kh=1.0).zeta == pytest.approx(half_min_spacing(s7), rel=2e-9)
    assert ikmp.KMP(ref, kh=1.0, zeta=0.3).zeta == 0.3


@pytest.mark.parametrize("name", MODELS)
def test_midpoints_of_an_even_grid_are_appended(name: str) -> None:
    """On an evenly spaced grid every midpoint is at distance zeta (half the spacing) from two
    inputs, up to rounding: each must be appended (rounding replaced about one in eight)."""
    for n, t1 in ((7, 1.0), (21, 1.0), (50, 10.0), (200, 2.0)):
        s = np.linspace(0.0, t1, n)
        ref = ikmp.ReferenceTrajectory(s, np.zeros((n, 1)), np.full((n, 1, 1), 0.01))
        m = _model(name, ref, kh=20.0 / t1**2)
        mids = 0.5 * (s[:-1] + s[1:])
        for i in range(0, n - 1, max(1, (n - 1) // 12)):
            vid = m.add_via_point(mids[i], [1.0], 1e-6)
            assert _points(m) == (n + 4 if name == "MixtureKMP" else n + 1), (n, i)
            m.remove_via_point(vid)


@pytest.mark.parametrize("name", ["KMP", "InstantKMP"])
def test_replace_only_when_strictly_closer_than_zeta(name: str) -> None:
    t = np.arange(10.0)  # zeta = 0.5 (given): exactly representable distances
    mu = np.stack([np.sin(t), np.cos(t)], axis=1)
    ref = ikmp.ReferenceTrajectory(t, mu, np.tile(1e-3 * np.eye(2), (10, 1, 1)))
    m = _model(name, ref, kh=0.5, zeta=0.5)
    assert m.zeta == 0.5
    m.add_via_point(3.5, [1.0, 1.0])  # distance == zeta: appended
    assert m.n_points == 11
    m.add_via_point(6.4990234375, [2.0, 2.0])  # closer than zeta to 6: replaces it
    assert m.n_points == 11
    act = m.active_set()
    assert 6.0 not in act.s[:, 0] and 6.4990234375 in act.s[:, 0]
    m.add_via_point(3.375, [0.0, 0.0])  # nearest: the appended 3.5 (0.125 < 0.5), replaced
    assert m.n_points == 11
    assert 3.5 not in m.active_set().s[:, 0]


@pytest.mark.parametrize("name", ["KMP", "InstantKMP"])
def test_stack_semantics_match_the_eq5_model(name: str) -> None:
    """Replacements of replacements, hidden removals and deletions of appended slots, in an
    order that exercises each case; the active set equals Eq5Model's after every step."""
    rng = np.random.default_rng(4)
    s, mu, sig = synthetic_reference(20, 1, 2, rng)
    ref = ikmp.ReferenceTrajectory(s[:, 0], mu, sig)
    m = _model(name, ref, kh=2.0)
    truth = Eq5Model(s, mu, sig, m.zeta)
    h = s[1, 0] - s[0, 0]
    ids: dict[int, int] = {}
    steps: list[tuple[str, int, Any]] = [
        ("add", 0, s[5]),  # replace_ref
        ("add", 1, s[5] + 0.1 * h),  # replace_via (of 0)
        ("add", 2, s[-1] + 3 * h),  # append
        ("add", 3, s[-1] + 3.2 * h),  # replace_via (of the appended 2)
        ("add", 4, s[5] - 0.1 * h),  # on top of 1
        ("remove", 1, None),  # hidden (4 is on top)
        ("remove", 2, None),  # hidden (3 is on top)
        ("remove", 4, None),  # restore: 0 is active again
        ("remove", 3, None),  # delete the appended slot
        ("remove", 0, None),  # restore the reference point
    ]
    expect = ["replace_ref", "replace_via", "append", "replace_via", "replace_via"]
    expect += ["hidden", "hidden", "restore", "delete", "restore"]
    for (kind, key, sb), want_kind in zip(steps, expect, strict=True):
        if kind == "add":
            mb = mu[0] + key
            ids[key] = m.add_via_point(sb, mb, 1e-6 * np.eye(2))
            got_kind = truth.add(key, sb, mb, 1e-6 * np.eye(2))
        else:
            m.remove_via_point(ids.pop(key))
            got_kind = truth.remove(key)
        assert got_kind == want_kind
        act = m.active_set()
        assert_array_equal(sorted_rows(act.s, act.mu, act.sigma), sorted_rows(*truth.active()))
    assert m.n_points == 20


def test_mixture_applies_eq5_within_each_local_model() -> None:
    """A desired point on a reference input replaces it only in the local model that owns it;
    every other local model appends it."""
    rng = np.random.default_rng(5)
    s, mu, sig = synthetic_reference(40, 1, 2, rng)
    ref = ikmp.ReferenceTrajectory(s[:, 0], mu, sig)
    for division in ("uniform", "random"):
        mix = ikmp.MixtureKMP(ref, 4, division, random_state=1, kh=2.0)
        mix.add_via_point(s[17], mu[17] + 1.0)
        owner = [17 in g for g in mix.segments]
        assert sum(owner) == 1
        for local, own, g in zip(mix.models, owner, mix.segments, strict=True):
            assert local.n_points == len(g) + (0 if own else 1)


def _points(m: Any) -> int:
    """Points of a model's updated reference (a mixture's, summed over its local models)."""
    return sum(x.n_points for x in m.models) if hasattr(m, "models") else int(m.n_points)


def _history(m: Any, s: np.ndarray, h: float) -> tuple[int, int]:
    """A history eq. (5) cannot replay: ``a`` is appended halfway between two inputs, ``b``
    (nearest to ``a``) replaces it, ``a`` goes: ``b`` holds an appended slot, though alone it
    would replace the reference input ``s[7]`` (0.45 h away, closer than zeta)."""
    a = m.add_via_point(s[7] + 0.5 * h, [1.0], 1e-3)
    b = m.add_via_point(s[7] + 0.45 * h, [-1.0], 1e-3)
    c = m.add_via_point(s[15], [0.5], 1e-3)  # replaces a reference point
    m.move_via_point(c, [0.7])
    m.remove_via_point(a)
    return b, c


CLONED = [*MODELS, "random mixture"]


def _cloned_model(name: str, ref: ikmp.ReferenceTrajectory, **kw: Any) -> Any:
    if name == "random mixture":
        return ikmp.MixtureKMP(ref, 3, "random", random_state=2, **kw)
    return _model(name, ref, **kw)


@pytest.mark.parametrize("name", CLONED)
def test_clone_carries_the_point_set_slot_for_slot(name: str) -> None:
    """``clone`` predicts as the model it copies (the same set, not the points added again in
    id order), with new hyperparameters as a model built with them that saw the same history,
    and a removal afterwards restores the same reference point in both."""
    n = 24
    s = np.linspace(0.0, 1.0, n)
    h = s[1] - s[0]
    ref = ikmp.ReferenceTrajectory(s, np.sin(3 * s)[:, None], np.full((n, 1, 1), 1e-2))
    q = np.linspace(-0.1, 1.1, 57)
    m = _cloned_model(name, ref, kh=50.0)
    b, c = _history(m, s, h)
    twin, smooth = m.clone(), m.clone(kh=20.0, lambda_mean=2.0)
    other = _cloned_model(name, ref, kh=20.0, lambda_mean=2.0)
    assert _history(other, s, h) == (b, c)
    assert _points(twin) == _points(m) == _points(other)
    assert twin.via_points.keys() == m.via_points.keys() == {b, c}
    for x, y in ((twin, m), (smooth, other)):
        mx, cx = x.predict(q)
        my, cy = y.predict(q)
        assert_allclose(mx, my, rtol=1e-9, atol=1e-12)
        assert_allclose(cx, cy, rtol=1e-9, atol=1e-12)
    truth = direct_predict(
        np.append(s, s[7] + 0.45 * h),
        np.append(np.where(s == s[15], 0.7, np.sin(3 * s)), -1.0)[:, None],
        np.append(np.where(s == s[15], 1e-3, 1e-2), 1e-3)[:, None, None],
        q,
        Params(kh=50.0),
    )
    if name in ("KMP", "InstantKMP"):  # (a mixture's own against its local solves elsewhere)
        assert_allclose(twin.predict(q)[0], truth[0], rtol=1e-8, atol=1e-10)
    for x in (twin, m):
        x.remove_via_point(b)  # its appended slot goes
        x.add_via_point(s[3], [0.2], 1e-3)  # the next id, in both
    assert twin.via_points.keys() == m.via_points.keys()
    assert_allclose(twin.predict_mean(q), m.predict_mean(q), rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("name", CLONED)
def test_clone_with_a_new_zeta_applies_eq5_afresh(name: str) -> None:
    """A new ``zeta`` (or a new division of a mixture) adds the points again in id order under
    eq. (5): ``b`` alone then replaces ``s[7]``."""
    n = 24
    s = np.linspace(0.0, 1.0, n)
    h = s[1] - s[0]
    ref = ikmp.ReferenceTrajectory(s, np.sin(3 * s)[:, None], np.full((n, 1, 1), 1e-2))
    q = np.linspace(0.0, 1.0, 31)
    m = _cloned_model(name, ref, kh=50.0)
    b, c = _history(m, s, h)
    new = m.clone(zeta=0.49 * h)
    fresh = _cloned_model(name, ref, kh=50.0, zeta=0.49 * h)
    fresh.add_via_point(s[7] + 0.45 * h, [-1.0], 1e-3)
    fresh.add_via_point(s[15], [0.7], 1e-3)
    assert new.via_points.keys() == {b, c}
    assert_allclose(new.predict_mean(q), fresh.predict_mean(q), rtol=1e-9, atol=1e-12)
    assert _points(new) == _points(fresh)
    if name == "random mixture":
        other = m.clone(random_state=5)  # another partition
        assert [len(g) for g in other.segments] == [8, 8, 8]
        part = ikmp.MixtureKMP(ref, 3, "random", random_state=5, kh=50.0)
        part.add_via_point(s[7] + 0.45 * h, [-1.0], 1e-3)
        part.add_via_point(s[15], [0.7], 1e-3)
        assert_allclose(other.predict_mean(q), part.predict_mean(q), rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("name", CLONED)
def test_a_reference_without_two_distinct_inputs(name: str) -> None:
    """One reference point, or all inputs equal: the default zeta is inf (each desired point
    replaces the nearest); the model, a mixture of such parts and their clones are built."""
    one = ikmp.ReferenceTrajectory([0.5], [[1.0, 2.0]], [0.1 * np.eye(2)])
    same = ikmp.ReferenceTrajectory(
        np.zeros(6), np.arange(12.0).reshape(6, 2), [0.1 * np.eye(2)] * 6
    )
    for ref in (one, same):
        if name in ("KMP", "InstantKMP") or ref is same:
            m = _cloned_model(name, ref, kh=1.0)
        else:
            m = ikmp.MixtureKMP(ref, 1, kh=1.0)
        assert m.get_params()["zeta"] == np.inf
        vid = m.add_via_point(0.25, [0.0, 0.0], 1e-6)
        assert_allclose(m.predict_mean([0.25]), [[0.0, 0.0]], atol=1e-4)
        twin = m.clone()
        assert_allclose(twin.predict_mean([0.25]), m.predict_mean([0.25]), atol=1e-12)
        before = m.predict_mean([0.0])
        twin.remove_via_point(vid)
        m.remove_via_point(vid)
        assert_allclose(twin.predict_mean([0.0]), m.predict_mean([0.0]), atol=1e-12)
        assert not np.allclose(before, m.predict_mean([0.0]))
    with pytest.raises(ValueError, match="zeta must be"):
        ikmp.KMP(one, kh=1.0, zeta=-np.inf)


@pytest.mark.parametrize("name", MODELS)
def test_via_points_property_is_a_copy(name: str) -> None:
    rng = np.random.default_rng(6)
    s, mu, sig = synthetic_reference(20, 1, 2, rng)
    m = _model(name, ikmp.ReferenceTrajectory(s[:, 0], mu, sig), kh=2.0)
    vid = m.add_via_point(s[3], mu[3] + 0.5, 1e-9 * np.eye(2))
    q = s[:, 0]
    before = m.predict(q)
    v = m.via_points[vid]
    assert_allclose(v.s, s[3]) and assert_allclose(v.mu, mu[3] + 0.5)  # type: ignore[func-returns-value]
    assert_allclose(v.sigma, 1e-9 * np.eye(2))
    v.mu[:] = 100.0
    v.s[:] = -5.0
    after = m.predict(q)
    assert_array_equal(after[0], before[0])
    assert_array_equal(after[1], before[1])
    assert_allclose(m.via_points[vid].mu, mu[3] + 0.5)


def test_max_precision_trace_kept_through_commits() -> None:
    """ActiveSet.max_trace (the truncation bound of ikmp.instant.kernel_support) equals a fresh
    max_i trace(Sigma_i^-1) after every add and remove of a long random sequence: stiff points
    (the largest trace) come and go, replaced and appended, and a singular covariance makes it
    NaN until that point goes."""
    from ikmp.viapoints import ActiveSet, ViaPoint

    rng = np.random.default_rng(11)
    n = 12
    s = np.linspace(0.0, 1.0, n)[:, None]
    ref = ikmp.ReferenceTrajectory(
        s, rng.standard_normal((n, 2)), np.tile(0.1 * np.eye(2), (n, 1, 1))
    )
    act = ActiveSet(ref, zeta=0.02)
    live: list[int] = []
    nan_seen = 0
    for vid in range(400):
        if live and rng.uniform() < 0.45:
            act.commit(act.plan_remove(live.pop(int(rng.integers(0, len(live))))))
        else:
            at = s[int(rng.integers(0, n))] + (0.0 if rng.uniform() < 0.5 else 0.5 / n)
            scale = 10.0 ** rng.uniform(-12, 0)
            sigma = scale * np.eye(2) if rng.uniform() > 0.03 else np.zeros((2, 2))
            point = ViaPoint(np.atleast_1d(at).astype(float), rng.standard_normal(2), sigma)
            act.commit(act.plan_add(vid, point), point)
            live.append(vid)
        fresh = float(np.einsum("iaa->i", act.precision).max(initial=0.0))
        got = act.copy().max_trace() if vid % 7 == 0 else act.max_trace()
        if np.isnan(fresh):
            nan_seen += 1
            assert np.isnan(got)
        else:
            assert got == fresh
    assert nan_seen > 0
