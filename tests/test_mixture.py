"""MixtureKMP against the Gaussian product (eq. 17) of separately solved local direct solves.

Each local model's active set is followed by its own eq. (5) model (tests/kmp_reference.py), solved
densely, and the local predictions are fused by the reference's own ``gaussian_product``. The
accuracy floor of the fused prediction is measured the same way as for one model: the difference
between two fused direct solves whose local point orders differ.
"""

from __future__ import annotations

import numpy as np
import pytest
from kmp_reference import (
    Array,
    Checkpoint,
    Eq5Model,
    OpGenerator,
    Params,
    active_rows,
    apply_op,
    compare,
    direct_predict,
    gaussian_product,
    half_min_spacing,
    one_blas_thread,
    queries,
    run_sequence,
    sorted_rows,
    synthetic_reference,
    worst,
)
from numpy.testing import assert_allclose, assert_array_equal

import ikmp

_one_blas_thread = pytest.fixture(autouse=True)(one_blas_thread)

P = Params(kh=2.0, lambda_mean=1.0, lambda_cov=0.5, alpha=1.0)


def _problem(n: int, input_dim: int, output_dim: int, seed: int):
    rng = np.random.default_rng(seed)
    s, mu, sig = synthetic_reference(n, input_dim, output_dim, rng)
    ref = ikmp.ReferenceTrajectory(s[:, 0] if input_dim == 1 else s, mu, sig)
    return rng, s, mu, sig, ref


def fused_direct(
    truths: list[Eq5Model], q: Array, p: Params, rng: np.random.Generator | None = None
) -> tuple[Array, Array]:
    """Eq. (17) over the direct solves of every local set (in a random point order if ``rng``)."""
    means, covs = [], []
    for t in truths:
        s, mu, sig = t.active()
        if rng is not None:
            perm = rng.permutation(len(s))
            s, mu, sig = s[perm], mu[perm], sig[perm]
        m, c = direct_predict(s, mu, sig, q, p)
        means.append(m)
        covs.append(c)
    return gaussian_product(means, covs)


def fused_floor(
    truths: list[Eq5Model], q: Array, p: Params, rng: np.random.Generator
) -> tuple[float, float]:
    """Largest difference between fused direct solves in random local orders (two pairs)."""
    fm = fc = 0.0
    for _ in range(2):
        a, b = fused_direct(truths, q, p, rng), fused_direct(truths, q, p, rng)
        fm = max(fm, float(np.max(np.abs(a[0] - b[0]))))
        fc = max(fc, float(np.max(np.abs(a[1] - b[1]))))
    return fm, fc


def _checker(mix: ikmp.MixtureKMP, truths: list[Eq5Model], s: Array, p: Params, rng):
    """Checkpoints of a mixture: every local active set equals its eq. (5) model's; the fused
    prediction equals the fused direct solve at fresh queries and at one fixed query set (the same
    array at every checkpoint, so a prediction cache keyed on the queries is exercised)."""
    q_fixed = queries(s, [], np.random.default_rng(0))

    def check(n_ops: int, extra: list[Array]) -> list[Checkpoint]:
        for i, (local, t) in enumerate(zip(mix.models, truths, strict=True)):
            want = sorted_rows(*t.active())
            assert_array_equal(active_rows(local), want, err_msg=f"local model {i}, op {n_ops}")
        out = []
        for q in (queries(s, extra, rng), q_fixed):
            got = mix.predict(q)
            again = mix.predict(q)  # a repeated query gives the same numbers
            assert_array_equal(again[0], got[0])
            assert_array_equal(again[1], got[1])
            assert_allclose(mix.predict_mean(q), got[0], rtol=1e-12, atol=1e-12)
            floor = fused_floor(truths, q, p, rng)
            out.append(
                Checkpoint(n_ops, "MiKMP", compare(got, fused_direct(truths, q, p), floor, p.alpha))
            )
        return out

    return check


def _segments(mix: ikmp.MixtureKMP, n: int, division: str, n_models: int) -> list[Array]:
    segs = [np.asarray(g) for g in mix.segments]
    assert len(segs) == n_models
    if division == "uniform":
        for got, want in zip(segs, np.array_split(np.arange(n), n_models), strict=True):
            assert_array_equal(got, want)
    else:  # a partition of 0..N-1 with array_split's sizes, not the consecutive one
        assert_array_equal(np.sort(np.concatenate(segs)), np.arange(n))
        sizes = sorted(len(g) for g in segs)
        assert sizes == sorted(len(g) for g in np.array_split(np.arange(n), n_models))
        assert any(np.any(np.diff(g) != 1) for g in segs)
    return segs


@pytest.mark.parametrize("parallel", [False, True], ids=["serial", "parallel"])
@pytest.mark.parametrize("local", ["instant", "batch"])
@pytest.mark.parametrize("division", ["uniform", "random"])
def test_mixture_equals_product_of_local_direct_solves(
    division: str, local: str, parallel: bool
) -> None:
    n, M = 40, 4
    rng, s, mu, sig, ref = _problem(n, 1, 2, seed=21)
    mix = ikmp.MixtureKMP(
        ref,
        n_models=M,
        division=division,
        parallel=parallel,
        local=local,
        random_state=3,
        **P.kwargs(),
    )
    try:
        segs = _segments(mix, n, division, M)
        zeta = half_min_spacing(s)  # the mixture's zeta is that of the whole reference
        truths = [Eq5Model(s[g], mu[g], sig[g], zeta) for g in segs]
        gen = OpGenerator(s, mu, truths, rng)
        log = run_sequence(
            {"MiKMP": mix}, truths[0], gen, P, 200, 40, rng, _checker(mix, truths, s, P, rng)
        )
    finally:
        mix.close()
    assert len(log) == 10
    bad = [f"op {c.n_ops}: {c.comparison}" for c in log if not c.comparison.ok]
    assert not bad, "\n".join(bad)
    print("worst", worst(log))
    for kind in ("replace_ref", "replace_via", "append", "restore", "delete"):
        assert gen.counts.get(kind, 0) >= 5, (kind, gen.counts)


@pytest.mark.parametrize(
    ("input_dim", "output_dim", "p"),
    [
        (7, 3, P),
        (1, 3, Params(kh=0.2, lambda_mean=2.0)),  # the obstacle task's kh and lambda (M = 4)
    ],
)
def test_mixture_other_dimensions_and_paper_parameters(
    input_dim: int, output_dim: int, p: Params
) -> None:
    n, M = 40, 4
    rng, s, mu, sig, ref = _problem(n, input_dim, output_dim, seed=22)
    mix = ikmp.MixtureKMP(ref, n_models=M, **p.kwargs())
    segs = _segments(mix, n, "uniform", M)
    zeta = half_min_spacing(s)
    truths = [Eq5Model(s[g], mu[g], sig[g], zeta) for g in segs]
    gen = OpGenerator(s, mu, truths, rng, p_tiny=1.0 if p is not P else 0.5)
    log = run_sequence(
        {"MiKMP": mix}, truths[0], gen, p, 200, 50, rng, _checker(mix, truths, s, p, rng)
    )
    bad = [f"op {c.n_ops}: {c.comparison}" for c in log if not c.comparison.ok]
    assert not bad, "\n".join(bad)


def test_one_local_model_is_the_single_kmp() -> None:
    rng, s, mu, sig, ref = _problem(30, 1, 2, seed=23)
    mix = ikmp.MixtureKMP(ref, n_models=1, **P.kwargs())
    mix.add_via_point(s[5], mu[5] + 0.4)
    mix.add_via_point(s[-1] + 0.8, mu[-1] - 0.4, 1e-4 * np.eye(2))
    t = Eq5Model(s, mu, sig)
    t.add(0, s[5], mu[5] + 0.4, 1e-9 * np.eye(2))
    t.add(1, s[-1] + 0.8, mu[-1] - 0.4, 1e-4 * np.eye(2))
    q = queries(s, [s[5], s[-1] + 0.8], rng)
    got = mix.predict(q)
    want = direct_predict(*t.active(), q, P)
    assert_allclose(got[0], want[0], rtol=1e-8, atol=1e-8 * np.max(np.abs(want[0])))
    assert_allclose(got[1], want[1], rtol=1e-8, atol=1e-8)


def test_mixture_parallel_equals_serial() -> None:
    _, s, mu, _, ref = _problem(40, 1, 3, seed=24)
    q = np.linspace(-1, 6, 23)
    out = []
    for parallel in (False, True):
        mix = ikmp.MixtureKMP(ref, n_models=4, parallel=parallel, **P.kwargs())
        a = mix.add_via_point(s[3], mu[3] + 0.5)
        mix.add_via_point(s[20] + 0.01, mu[20] - 0.5, 1e-5 * np.eye(3))
        mix.move_via_point(a, mu[3] - 0.5)
        out.append(mix.predict(q))
        mix.close()
    assert_allclose(out[1][0], out[0][0], rtol=1e-12, atol=1e-12)
    assert_allclose(out[1][1], out[0][1], rtol=1e-12, atol=1e-14)


def test_random_division_is_seeded() -> None:
    _, _, _, _, ref = _problem(40, 1, 2, seed=25)
    segs = [
        [tuple(g) for g in ikmp.MixtureKMP(ref, 4, "random", random_state=rs, kh=1.0).segments]
        for rs in (7, 7, 8)
    ]
    assert segs[0] == segs[1]
    assert segs[0] != segs[2]


@pytest.mark.parametrize("n_models", [41, 0, -1, 2.5, True, "4"])
def test_bad_n_models(n_models: object) -> None:
    _, _, _, _, ref = _problem(40, 1, 2, seed=26)
    with pytest.raises(ValueError, match="n_models"):
        ikmp.MixtureKMP(ref, n_models=n_models, kh=1.0)  # type: ignore[arg-type]


def test_n_models_equal_to_n_works() -> None:
    _, s, mu, _, ref = _problem(12, 1, 2, seed=27)
    mix = ikmp.MixtureKMP(ref, n_models=12, kh=1.0)
    mix.add_via_point(s[4], mu[4])
    mean, cov = mix.predict(s)
    assert mean.shape == (12, 2) and np.all(np.isfinite(cov))


@pytest.mark.parametrize(("key", "value"), [("division", "blocks"), ("local", "gp")])
def test_bad_division_or_local(key: str, value: str) -> None:
    _, _, _, _, ref = _problem(20, 1, 2, seed=28)
    with pytest.raises(ValueError, match=key):
        ikmp.MixtureKMP(ref, n_models=2, kh=1.0, **{key: value})  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("local", "kw"), [("instant", {"foo": 1}), ("batch", {"max_rank": 4}), ("batch", {"x": 1})]
)
def test_unknown_local_parameters(local: str, kw: dict[str, int]) -> None:
    """Keywords the local models do not take: a ValueError naming them (not a TypeError)."""
    _, _, _, _, ref = _problem(20, 1, 2, seed=28)
    key = next(iter(kw))
    with pytest.raises(ValueError, match=f"unknown parameter\\(s\\) {key} for local='{local}'"):
        ikmp.MixtureKMP(ref, n_models=2, kh=1.0, local=local, **kw)  # type: ignore[arg-type]
    mix = ikmp.MixtureKMP(ref, n_models=2, kh=1.0, local=local)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=f"unknown parameter\\(s\\) {key}"):
        mix.clone(**kw)


def test_mixture_narrow_kernel_equals_product_of_local_direct_solves(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """kh = 20 on a 5 s reference: a desired point is decoupled (truncated kernel) from the far
    local models, which take the O(N D) append and deletion paths and skip refinement."""
    from ikmp._inverse import SymmetricInverse

    coupled: list[bool] = []
    orig = SymmetricInverse.append

    def spy(self, u, Gamma_inv):  # type: ignore[no-untyped-def]
        coupled.append(bool(np.any(u)))
        return orig(self, u, Gamma_inv)

    monkeypatch.setattr(SymmetricInverse, "append", spy)
    n, M = 60, 4
    p = Params(kh=20.0, lambda_mean=1.0, lambda_cov=0.5, alpha=1.0)
    rng, s, mu, sig, ref = _problem(n, 1, 3, seed=23)
    mix = ikmp.MixtureKMP(ref, n_models=M, **p.kwargs())
    segs = _segments(mix, n, "uniform", M)
    truths = [Eq5Model(s[g], mu[g], sig[g], half_min_spacing(s)) for g in segs]
    gen = OpGenerator(s, mu, truths, rng)
    check = _checker(mix, truths, s, p, rng)
    log = run_sequence({"MiKMP": mix}, truths[0], gen, p, 300, 50, rng, check)
    bad = [f"op {c.n_ops}: {c.comparison}" for c in log if not c.comparison.ok]
    assert not bad, "\n".join(bad)
    assert coupled.count(False) >= 20 and coupled.count(True) >= 20, coupled.count(False)
    assert max(max(m.residuals()) for m in mix.models) < 1e-7  # type: ignore[attr-defined]
    assert mix.n_refits <= 3 * M, mix.n_refits  # the builds, and the guard now and then
    for kind in ("replace_ref", "append", "restore", "delete"):
        assert gen.counts.get(kind, 0) >= 5, (kind, gen.counts)


def test_mixture_followed_products_after_every_operation() -> None:
    """Predictions at the same queries after every operation (a drag-and-drop session): the
    local models follow their covariance products through every update instead of recomputing
    them, and a held fold (a mixture's all-or-nothing add) keeps them. 150 operations, each
    prediction against the product of the local direct solves."""
    n, M = 40, 4
    rng, s, mu, sig, ref = _problem(n, 1, 3, seed=5)
    p = Params(kh=8.0, lambda_mean=1.0, lambda_cov=0.5)
    mix = ikmp.MixtureKMP(ref, n_models=M, **p.kwargs(), max_rank=12)
    segs = _segments(mix, n, "uniform", M)
    truths = [Eq5Model(s[g], mu[g], sig[g], half_min_spacing(s)) for g in segs]
    gen = OpGenerator(s, mu, truths, rng)
    q = queries(s, [], rng)
    ids: dict[int, int] = {}
    followed = 0
    for i in range(150):
        op = gen.next()
        apply_op(mix, op, ids)
        gen.commit(op)
        followed += sum(bool(m._valid_products()) for m in mix.models)  # type: ignore[attr-defined]
        c = compare(
            mix.predict(q), fused_direct(truths, q, p), fused_floor(truths, q, p, rng), p.alpha
        )
        assert c.ok, f"op {i} ({op.kind}): {c}"
    assert followed > 0.8 * 150 * M, followed


@pytest.mark.parametrize("mixture", [False, True])
def test_two_query_sets_in_turn_are_both_followed(
    monkeypatch: pytest.MonkeyPatch, mixture: bool
) -> None:
    """A plot's grid and a single query (the app's robot time) predicted in turn after every
    operation: both sets' products are kept and followed, so the grid's full residual is not
    recomputed after each single-query prediction; every prediction equals the direct solve."""
    from ikmp.kmp import KMPBase

    fresh = {"grid": 0}
    orig = KMPBase._cov_rhs_residual
    grid = np.linspace(0.05, 0.95, 9)[:, None]

    def spy(self, kq, T):  # type: ignore[no-untyped-def]
        if kq.shape[0] == grid.shape[0] and T.shape[0] == kq.shape[0] * self.output_dim:
            fresh["grid"] += 1
        return orig(self, kq, T)

    monkeypatch.setattr(KMPBase, "_cov_rhs_residual", spy)
    rng, s, mu, sig, ref = _problem(40, 1, 2, seed=23)
    p = Params(kh=4.0, lambda_mean=1.0, lambda_cov=0.5)
    model: ikmp.InstantKMP | ikmp.MixtureKMP
    if mixture:
        model = ikmp.MixtureKMP(ref, n_models=2, **p.kwargs())
        segs = _segments(model, 40, "uniform", 2)
        truths = [Eq5Model(s[g], mu[g], sig[g], half_min_spacing(s)) for g in segs]
    else:
        model = ikmp.InstantKMP(ref, **p.kwargs())
        truths = [Eq5Model(s, mu, sig)]
    gen = OpGenerator(s, mu, truths, rng)
    ids: dict[int, int] = {}
    n_ops = 80
    for i in range(n_ops):
        op = gen.next()
        apply_op(model, op, ids)
        gen.commit(op)
        one = rng.uniform(0.0, 1.0, (1, 1))
        for q in (grid, one):
            want, floor = fused_direct(truths, q, p), fused_floor(truths, q, p, rng)
            c = compare(model.predict(q), want, floor, p.alpha)
            assert c.ok, f"op {i} ({op.kind}): {c}"
    # Without the second kept set every grid prediction would recompute (n_ops per model).
    n_models = 2 if mixture else 1
    assert fresh["grid"] < 0.3 * n_ops * n_models, fresh


def test_queries_that_change_every_time_are_not_kept_beside() -> None:
    """A model driven by another's output (new queries at every prediction): only the newest
    set's products are kept, so updates do not follow sets no prediction will ask for again."""
    rng, *_, ref = _problem(30, 1, 2, seed=29)
    model = ikmp.InstantKMP(ref, kh=4.0, lambda_mean=1.0, lambda_cov=0.5)
    for _ in range(6):
        model.predict(rng.uniform(0.0, 1.0, (5, 1)))
        assert len(model._valid_products()) == 1
        model.add_via_point(rng.uniform(0.0, 1.0), rng.standard_normal(2), 1e-6)
    grid = np.linspace(0.1, 0.9, 7)[:, None]
    for _ in range(3):  # a recurring set next to the changing ones is kept
        model.predict(grid)
        model.predict(rng.uniform(0.0, 1.0, (5, 1)))
    assert len(model._valid_products()) == 2


def test_public_gaussian_product_equals_the_solves() -> None:
    """``ikmp.gaussian_product`` (eq. 17) against the product by solves, M = 3, Q = 5, D = 3."""
    rng = np.random.default_rng(71)
    M, Q, D = 3, 5, 3
    A = rng.standard_normal((M, Q, D, D))
    cov = A @ np.swapaxes(A, -1, -2) + 0.1 * np.eye(D)
    mean = rng.standard_normal((M, Q, D))
    got_mean, got_cov = ikmp.gaussian_product(mean, cov)
    want_mean, want_cov = gaussian_product(list(mean), list(cov))
    assert_allclose(got_mean, want_mean, rtol=1e-10, atol=1e-12)
    assert_allclose(got_cov, want_cov, rtol=1e-10, atol=1e-12)
    floored = ikmp.gaussian_product(mean, cov, floor=0.5)
    want = gaussian_product(list(mean), list(cov + 0.5 * np.eye(D)))
    assert_allclose(floored[0], want[0], rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize(
    ("change", "match"),
    [
        (lambda m, c, f: (m[..., :2], c, f), "cov must have shape"),
        (lambda m, c, f: (m[0], c, f), "mean must have shape \\(M, Q, D\\)"),
        (lambda m, c, f: (m, np.where(c > 0, np.nan, c), f), "cov contains NaN"),
        (lambda m, c, f: (m + np.inf, c, f), "mean contains NaN or inf"),
        (lambda m, c, f: (m, -c, f), "cov is not positive definite"),
        (lambda m, c, f: (m, c + np.triu(np.ones(3), 1), f), "cov is not symmetric"),
        (lambda m, c, f: (m, c, -1.0), "floor must be a finite number >= 0"),
        (lambda m, c, f: (m, c, np.nan), "floor must be"),
        (lambda m, c, f: (m, c, None), "floor"),
        (lambda m, c, f: (m, c, "a"), "floor must be a finite number"),
    ],
)
def test_public_gaussian_product_rejects_bad_input(change: object, match: str) -> None:
    mean = np.zeros((2, 4, 3))
    cov = np.tile(np.eye(3), (2, 4, 1, 1))
    with pytest.raises(ValueError, match=match):
        ikmp.gaussian_product(*change(mean, cov, 0.0))  # type: ignore[operator]
