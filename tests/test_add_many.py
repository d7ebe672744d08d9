"""``add_via_points``: several desired points in one call, against the direct solve of eq. (1).

Batches of 2-4 points (drawn one after another against the eq. (5) model, so a later point of a
batch may replace an earlier one) mixed into random add / move / remove sequences; every model
must equal the direct solve as in tests/test_instant.py and tests/test_mixture.py. A batch must
also equal the same points added one at a time, and a refused batch must leave the model as it was.
"""

from __future__ import annotations

import re

import numpy as np
import pytest
from kmp_reference import (
    Eq5Model,
    OpGenerator,
    half_min_spacing,
    one_blas_thread,
    run_sequence,
    worst,
)
from numpy.testing import assert_allclose, assert_array_equal
from test_mixture import P, _checker, _problem

import ikmp
from ikmp import NotPositiveDefinite, instant
from ikmp.baselines import NullSpaceKMP, ProMP
from ikmp.pose import PoseKMP

_one_blas_thread = pytest.fixture(autouse=True)(one_blas_thread)


@pytest.fixture(params=["rule", "followed", "afresh"])
def products(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> str:
    """How a batch treats the kept query products: by the library's rule (at these sizes it
    computes them afresh), always followed through each update, always computed afresh."""
    if request.param != "rule":
        value = 0 if request.param == "followed" else 10**9
        monkeypatch.setattr(instant, "FOLLOWS_PER_RECOMPUTE", value)
    return str(request.param)


@pytest.mark.parametrize(("input_dim", "output_dim"), [(1, 2), (7, 3)])
def test_batches_equal_direct_solve(input_dim: int, output_dim: int, products: str) -> None:
    """400 operations, a third of them batches; iKMP and KMP against the direct solve."""
    rng, s, mu, sig, ref = _problem(30, input_dim, output_dim, seed=40 + input_dim)
    truth = Eq5Model(s, mu, sig)
    gen = OpGenerator(s, mu, [truth], rng)
    models = {"iKMP": ikmp.InstantKMP(ref, **P.kwargs()), "KMP": ikmp.KMP(ref, **P.kwargs())}
    log = run_sequence(models, truth, gen, P, 400, 40, rng, p_batch=0.3, p_batch_remove=0.2)
    bad = [f"op {c.n_ops} {c.name}: {c.comparison}" for c in log if not c.comparison.ok]
    assert not bad, "\n".join(bad[:10])
    print("worst", worst(log)[:2], gen.counts)
    # Batches exercised both outcomes of eq. (5), a point replacing one of its own batch included,
    # and batch removals every outcome of a removal.
    for kind in ("batch:replace_ref", "batch:replace_via", "batch:append"):
        assert gen.counts.get(kind, 0) >= 5, (kind, gen.counts)
    for kind in ("batchrm:restore", "batchrm:delete", "batchrm:hidden"):
        assert gen.counts.get(kind, 0) >= 3, (kind, gen.counts)


def test_mixture_batches_equal_product_of_local_direct_solves(products: str) -> None:
    n, M = 40, 4
    rng, s, mu, sig, ref = _problem(n, 1, 3, seed=44)
    mix = ikmp.MixtureKMP(ref, n_models=M, **P.kwargs())
    segs = [np.asarray(g) for g in mix.segments]
    zeta = half_min_spacing(s)
    truths = [Eq5Model(s[g], mu[g], sig[g], zeta) for g in segs]
    gen = OpGenerator(s, mu, truths, rng)
    log = run_sequence(
        {"MiKMP": mix},
        truths[0],
        gen,
        P,
        200,
        40,
        rng,
        _checker(mix, truths, s, P, rng),
        p_batch=0.3,
        p_batch_remove=0.2,
    )
    bad = [f"op {c.n_ops}: {c.comparison}" for c in log if not c.comparison.ok]
    assert not bad, "\n".join(bad)
    assert gen.counts.get("batch:append", 0) >= 5, gen.counts


def _points(ref: ikmp.ReferenceTrajectory, rng: np.random.Generator, k: int):
    """``k`` desired points: on reference inputs, between them, beyond the end, and one on the
    first (so that it replaces a point of its own batch)."""
    s = ref.s[:, 0]
    S = [s[5], 0.5 * (s[12] + s[13]), s[-1] + 0.4, s[20], s[5]][:k]
    M = ref.mu[[5, 12, -1, 20, 5]][:k] + 0.2 * rng.standard_normal((k, ref.output_dim))
    return np.array(S), M


@pytest.mark.parametrize(
    "make",
    [
        lambda ref: ikmp.KMP(ref, **P.kwargs()),
        lambda ref: ikmp.InstantKMP(ref, **P.kwargs()),
        lambda ref: ikmp.MixtureKMP(ref, n_models=3, **P.kwargs()),
        lambda ref: ikmp.MixtureKMP(ref, n_models=3, local="batch", **P.kwargs()),
    ],
    ids=["KMP", "iKMP", "MiKMP", "mixture of KMPs"],
)
def test_batch_equals_points_added_one_at_a_time(make) -> None:
    rng, s, mu, _, ref = _problem(30, 1, 2, seed=45)
    S, M = _points(ref, rng, 5)
    one, batch = make(ref), make(ref)
    first = one.add_via_point(S[0] - 0.3, M[0])  # ids continue after earlier points
    assert batch.add_via_point(S[0] - 0.3, M[0]) == first
    want = [one.add_via_point(x, m, 1e-9) for x, m in zip(S, M, strict=True)]
    refits = getattr(batch, "n_refits", 0)
    got = batch.add_via_points(S, M, 1e-9)
    assert got == want == list(range(first + 1, first + 6))
    if isinstance(batch, ikmp.KMP):
        assert batch.n_refits == refits + 1  # the batch model refits once for the batch
    if isinstance(batch, ikmp.InstantKMP):
        assert batch.n_refits == refits  # iKMP updates its inverses, never refits
        assert_array_equal(batch.active_set().s, one.active_set().s)
    q = np.linspace(s[0] - 0.5, s[-1] + 0.5, 37)
    m1, c1 = one.predict(q)
    m2, c2 = batch.predict(q)
    assert_allclose(m2, m1, rtol=1e-9, atol=1e-9 * np.ptp(mu))
    assert_allclose(c2, c1, rtol=1e-9, atol=1e-12)
    # Both keep working the same way: a drag and a removal of a batch point.
    for m in (one, batch):
        m.move_via_point(got[1], M[1] + 0.1)
        m.remove_via_point(got[3])
    assert_allclose(batch.predict_mean(q), one.predict_mean(q), rtol=1e-9, atol=1e-9)
    assert sorted(batch.via_points) == sorted(one.via_points)


@pytest.mark.parametrize(
    "make",
    [
        lambda ref: ikmp.KMP(ref, **P.kwargs(), zeta=1e-12),
        lambda ref: ikmp.InstantKMP(ref, **P.kwargs(), zeta=1e-12),
        lambda ref: ikmp.MixtureKMP(ref, n_models=3, **P.kwargs(), zeta=1e-12),
    ],
    ids=["KMP", "iKMP", "MiKMP"],
)
def test_refused_batch_leaves_the_model_as_it_was(make) -> None:
    rng, s, mu, _, ref = _problem(30, 1, 2, seed=46)
    m = make(ref)
    m.add_via_point(s[3], mu[3] + 0.1)
    q = np.linspace(s[0], s[-1], 23)
    before = m.predict(q)
    points = m.via_points
    S, M = _points(ref, rng, 3)
    bad_sigma = np.stack([1e-9 * np.eye(2), 1e-9 * np.eye(2), -np.eye(2)])
    cases = [
        ((S, M[:2]), "mu_bars must have shape (3, 2)"),
        ((S, M[:, :1]), "mu_bars must have shape (3, 2)"),
        ((S[:, None].repeat(2, axis=1), M), "s_bars has input dimension 2"),
        ((S, np.where(np.arange(3)[:, None] == 1, np.nan, M)), "mu_bars contains NaN"),
        ((S, M, bad_sigma), "sigma_bars[2] is not positive definite"),
        ((S, M, bad_sigma[:2]), "sigma_bars must have shape (3, 2, 2)"),
        ((S, M, -1.0), "sigma_bars must be a finite number > 0"),
        ((S, M, np.ones((3, 3))), "sigma_bars must have shape (2, 2)"),
        ((S, 1e200 * M), "mu_bars[0] values must be at most"),
        (([], np.empty((0, 2))), "s_bars is empty"),
    ]
    for args, msg in cases:
        with pytest.raises(ValueError, match=re.escape(msg)):
            m.add_via_points(*args)
    # A numerical refusal after some points of the batch were taken: two stiff points with
    # different means at inputs too close for double precision (the set is singular; zeta is
    # tiny here, so the second is appended rather than replacing the first).
    s0 = 0.5 * (s[7] + s[8])
    S2 = np.array([s[2], s0, s0 + 1e-8])
    M2 = np.stack([mu[2], mu[7], mu[7] + 5.0])
    with pytest.raises(NotPositiveDefinite, match="not positive definite"):
        m.add_via_points(S2, M2, 1e-16)
    after = m.predict(q)
    assert_array_equal(after[0], before[0])
    assert_array_equal(after[1], before[1])
    assert sorted(m.via_points) == sorted(points)
    assert m.add_via_point(s[4], mu[4]) == max(points) + 1  # no id was used up


def test_pose_model_batch_equals_one_at_a_time() -> None:
    demos = ikmp.datasets.transport(n_demos=5, n_samples=80, random_state=0)
    right = demos.right
    pa = PoseKMP.from_demos(right.inputs, right.outputs, n_points=40, kh=2.0)
    pb = PoseKMP.from_demos(right.inputs, right.outputs, n_points=40, kh=2.0)
    t = pa.reference.s[[5, 20, 33], 0]
    P0 = pa.reference_poses()[1][[5, 20, 33]]
    P0[:, :3] += 0.02
    want = [pa.add_via_point(ti, p) for ti, p in zip(t, P0, strict=True)]
    assert pb.add_via_points(t, P0) == want
    poses_a, _ = pa.predict(pa.reference.s)
    poses_b, _ = pb.predict(pb.reference.s)
    assert_allclose(poses_b, poses_a, rtol=1e-9, atol=1e-9)
    with pytest.raises(ValueError, match=r"pose_bars must have shape \(3, 7\)"):
        pb.add_via_points(t, P0[:2])


def test_baselines_take_batches() -> None:
    demos = ikmp.datasets.letter("G", n_demos=5, n_samples=100, random_state=0)
    ref = ikmp.ReferenceTrajectory.from_demos(demos.inputs, demos.outputs, n_points=60)
    s = ref.s[[10, 30, 50], 0]
    M = ref.mu[[10, 30, 50]] + 0.5
    a = ProMP(demos.inputs, demos.outputs, n_weights_per_dim=15)
    b = ProMP(demos.inputs, demos.outputs, n_weights_per_dim=15)
    want = [a.add_via_point(x, m) for x, m in zip(s, M, strict=True)]
    assert b.add_via_points(s, M) == want
    assert_array_equal(b.predict(ref.s)[0], a.predict(ref.s)[0])  # the same conditionings
    with pytest.raises(ValueError, match="time range"):
        b.add_via_points(np.array([s[0], 1e3]), M[:2])
    assert len(b.via_points) == 3  # unchanged by the refusal
    a.remove_via_point(want[0])
    a.remove_via_point(want[2])
    b.remove_via_points([want[0], want[2]])
    assert_array_equal(b.predict(ref.s)[0], a.predict(ref.s)[0])
    with pytest.raises(ValueError, match="unknown via-point id 0"):
        b.remove_via_points([want[1], 0])
    assert sorted(b.via_points) == [want[1]]
    ns = NullSpaceKMP(ref, kh=50.0, maxiter=50)
    ids = ns.add_via_points(s, M)
    assert ids == [0, 1, 2] and sorted(ns.via_points) == ids
    assert np.all(np.isfinite(ns.predict_mean(ref.s)))
    ns.remove_via_points([2, 0])
    assert sorted(ns.via_points) == [1]


@pytest.mark.parametrize("check_every", [1, 3])
def test_batches_with_the_drift_guard_due_after_a_drag(check_every: int) -> None:
    """The guard (every ``check_every`` operations) re-solves after drags; in a batch it runs
    once the coefficients are current again, and the model equals one fed point by point.
    (With 3, the guard falls due inside the batch, on the drag's pending re-solve.)"""
    _, s, mu, _, ref = _problem(30, 1, 2, seed=47)
    one = ikmp.InstantKMP(ref, **P.kwargs(), check_every=check_every)
    batch = ikmp.InstantKMP(ref, **P.kwargs(), check_every=check_every)
    S = np.array([s[-1] + 0.3, s[-1] + 0.6, 0.5 * (s[3] + s[4])])  # appends
    M = mu[[-1, -1, 3]] + 0.1
    for m in (one, batch):
        vid = m.add_via_point(s[10], mu[10] + 0.2)
        m.move_via_point(vid, mu[10] + 0.3)  # a drag: the guard re-solves at its next check
    want = [one.add_via_point(x, y) for x, y in zip(S, M, strict=True)]
    assert batch.add_via_points(S, M) == want
    for m in (one, batch):
        m.move_via_point(want[0], M[0] + 0.1)
    for vid in want[:2]:
        one.remove_via_point(vid)
    batch.remove_via_points(want[:2])
    q = np.linspace(s[0], s[-1] + 1.0, 29)
    for a, b in zip(batch.predict(q), one.predict(q), strict=True):
        assert_allclose(a, b, rtol=1e-9, atol=1e-9)
    assert batch._ops == one._ops  # every point counted as an operation


def test_remove_via_points_bad_ids_change_nothing() -> None:
    _, s, mu, _, ref = _problem(30, 1, 2, seed=48)
    for m in (ikmp.InstantKMP(ref, **P.kwargs()), ikmp.MixtureKMP(ref, n_models=3, **P.kwargs())):
        ids = m.add_via_points(s[[4, 9, 15]], mu[[4, 9, 15]] + 0.1)
        q = np.linspace(s[0], s[-1], 17)
        before = m.predict(q)
        for bad, msg in [
            ([ids[0], 99], "unknown via-point id 99"),
            ([ids[1], ids[1]], f"via-point id {ids[1]} is given twice"),
            ([True], "unknown via-point id True"),
            (ids[0], "vids must be a sequence"),
            ("01", "vids must be a sequence"),
            (np.array(ids[0]), "vids must be a sequence"),  # (0-d: once a TypeError)
        ]:
            with pytest.raises(ValueError, match=re.escape(msg)):
                m.remove_via_points(bad)
        m.remove_via_points([])  # nothing to remove: nothing changes
        for a, b in zip(m.predict(q), before, strict=True):
            assert_array_equal(a, b)
        m.remove_via_points(ids[::-1])
        assert not m.via_points


def test_a_long_batch_computes_the_query_products_afresh(monkeypatch: pytest.MonkeyPatch) -> None:
    """Past ``m / FOLLOWS_PER_RECOMPUTE`` points a batch drops the kept products (no update
    follows them) and the next prediction computes them; a short batch follows them. Both
    predict as the same points added one at a time."""
    rng, s, _, _, ref = _problem(150, 1, 3, seed=45)
    m = 150 * 3
    short = m // instant.FOLLOWS_PER_RECOMPUTE  # the longest batch that follows
    assert short >= 2
    q = np.linspace(s.min(), s.max(), 25)
    followed: list[int] = []
    orig = instant.appended_products

    def spy(*a: object, **k: object) -> object:
        followed.append(1)
        return orig(*a, **k)  # type: ignore[arg-type]

    monkeypatch.setattr(instant, "appended_products", spy)
    for k in (short, short + 1, 3 * short + 2):
        S = rng.uniform(s.min(), s.max(), k)
        Y = rng.standard_normal((k, 3))
        model, twin = (ikmp.InstantKMP(ref, **P.kwargs()) for _ in range(2))
        model.predict(q)  # products kept at q
        followed.clear()
        model.add_via_points(S, Y, 1e-6)
        assert len(followed) == (k if k == short else 0), (k, short, len(followed))
        for x, y in zip(S, Y, strict=True):
            twin.add_via_point(x, y, 1e-6)
        for a, b in zip(model.predict(q), twin.predict(q), strict=True):
            assert_allclose(a, b, rtol=1e-7, atol=1e-10)
