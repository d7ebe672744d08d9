"""InstantKMP against the independent direct solve of eq. (1) (tests/kmp_reference.py).

Random add / move / remove sequences (replacements of reference points and of desired points,
appends, removals that restore, delete or reveal) are applied to InstantKMP and the batch KMP; the
active set must equal the eq. (5) model's exactly, and the predictions (mean and covariance, at
queries inside, at the ends of and beyond the reference, and at the desired inputs) must equal the
direct Cholesky solve of that set. "Equal" is ``max(1e-8 * scale, 100 * floor)`` where ``floor``
is the difference between two direct solves of the same set in different point orders, measured
at every checkpoint (see ``Comparison`` in kmp_reference).
"""

from __future__ import annotations

import logging

import numpy as np
import pytest
from kmp_reference import (
    Checkpoint,
    Eq5Model,
    OpGenerator,
    Params,
    apply_op,
    check_models,
    compare,
    direct_predict,
    one_blas_thread,
    order_floor,
    queries,
    run_sequence,
    synthetic_reference,
    worst,
)

import ikmp
from ikmp import NotPositiveDefinite

_one_blas_thread = pytest.fixture(autouse=True)(one_blas_thread)

#: The eq. (5) outcomes every long sequence must have exercised.
KINDS = ("replace_ref", "replace_via", "append", "restore", "delete", "hidden")


def _problem(n: int, input_dim: int, output_dim: int, seed: int):
    rng = np.random.default_rng(seed)
    s, mu, sig = synthetic_reference(n, input_dim, output_dim, rng)
    ref = ikmp.ReferenceTrajectory(s[:, 0] if input_dim == 1 else s, mu, sig)
    return rng, s, mu, sig, ref


def _assert_log(log: list[Checkpoint], names: set[str]) -> None:
    assert {c.name for c in log} == names
    bad = [f"op {c.n_ops} {c.name}: {c.comparison}" for c in log if not c.comparison.ok]
    rm, rc, key = worst(log)
    assert not bad, "\n".join(bad[:10])
    # The worst checkpoint, for the record (pytest -rP shows it).
    print(f"worst error/bound {rm:.3g} (mean) {rc:.3g} (cov) at op {key.n_ops}: {key.comparison}")


def _sequence(
    n: int,
    input_dim: int,
    output_dim: int,
    p: Params,
    n_ops: int,
    check_every: int,
    seed: int,
    p_tiny: float = 0.5,
    batch: bool = True,
    **instant_kw: float,
) -> tuple[list[Checkpoint], dict[str, int], dict[str, object]]:
    rng, s, mu, sig, ref = _problem(n, input_dim, output_dim, seed)
    truth = Eq5Model(s, mu, sig)
    gen = OpGenerator(s, mu, [truth], rng, p_tiny=p_tiny)
    models: dict[str, object] = {"iKMP": ikmp.InstantKMP(ref, **p.kwargs(), **instant_kw)}
    if batch:
        models["KMP"] = ikmp.KMP(ref, **p.kwargs())
    log = run_sequence(models, truth, gen, p, n_ops, check_every, rng)
    return log, gen.counts, models


# ----------------------------------------------------------------------------- 1,000 operations
@pytest.mark.parametrize("input_dim", [1, 7])
@pytest.mark.parametrize("output_dim", [2, 3, 7])
def test_thousand_operations_equal_direct_solve(input_dim: int, output_dim: int) -> None:
    """1,000 random operations, lambda_mean != lambda_cov, half the desired points 1e-9 I."""
    n = 30
    p = Params(kh=2.0, lambda_mean=1.0, lambda_cov=0.5, alpha=1.0)
    log, counts, _ = _sequence(
        n, input_dim, output_dim, p, 1000, 100, seed=10 * input_dim + output_dim
    )
    _assert_log(log, {"iKMP", "KMP"})
    assert len({c.n_ops for c in log}) == 10  # compared during the sequence, not only at the end
    for kind in KINDS:
        assert counts.get(kind, 0) >= 10, (kind, counts)


@pytest.mark.parametrize(
    ("name", "input_dim", "output_dim", "kh", "lam", "n_ops"),
    [
        # Obstacle task (Section VI-B): time input, 3-D positions.
        ("obstacle", 1, 3, 0.2, 2.0, 1000),
        # Dual-arm transport (Section VI-C): right arm time -> 7-D, left arm 7-D -> 7-D.
        ("transport right", 1, 7, 0.0015, 10.0, 300),
        ("transport left", 7, 7, 0.04, 0.1, 300),
    ],
)
def test_paper_hyperparameters(
    name: str, input_dim: int, output_dim: int, kh: float, lam: float, n_ops: int
) -> None:
    """The paper's kh / lambda with every desired point at sigma_bar = 1e-9 I (ill-conditioned:
    the order floor is far above 1e-8 here, and the guard has to refit)."""
    p = Params(kh=kh, lambda_mean=lam)
    n = 40 if output_dim == 3 else 25
    log, counts, models = _sequence(n, input_dim, output_dim, p, n_ops, 50, seed=3, p_tiny=1.0)
    _assert_log(log, {"iKMP", "KMP"})
    print(name, "iKMP refits", models["iKMP"].n_refits, counts)  # type: ignore[attr-defined]
    for kind in ("replace_ref", "append", "restore", "delete"):
        assert counts.get(kind, 0) >= 5, (kind, counts)


@pytest.mark.parametrize(
    "p",
    [
        Params(kh=1.0, lambda_mean=0.5, lambda_cov=None, alpha=1.0),  # one inverse
        Params(kh=1.0, lambda_mean=0.5, lambda_cov=0.5, alpha=1.0),  # equal, given explicitly
        Params(kh=1.0, lambda_mean=0.5, lambda_cov=3.0, alpha=1.0),
        Params(kh=1.0, lambda_mean=2.0, lambda_cov=0.2, alpha=7.5),
        Params(kh=1.0, lambda_mean=1.0, lambda_cov=None, alpha=0.02),
    ],
    ids=["none", "equal", "cov>mean", "cov<mean-alpha", "alpha-small"],
)
def test_lambdas_and_alpha(p: Params) -> None:
    log, _, models = _sequence(30, 1, 3, p, 300, 50, seed=5)
    _assert_log(log, {"iKMP", "KMP"})
    m = models["iKMP"]
    assert m.lambda_cov == p.lam_c  # type: ignore[attr-defined]
    # Both inverses are kept when the lambdas differ, one when they are equal.
    assert (m._Wc is m._Wm) == (p.lam_c == p.lambda_mean)  # type: ignore[attr-defined]


# ----------------------------------------------------------------------------- 100,000 operations
def test_hundred_thousand_operations_with_guard() -> None:
    """100,000 operations on N = 20, D = 2 with the drift guard on (its defaults); compared with
    the direct solve every 5,000 operations and at the end. One inverse (lambda_cov = None) to
    keep the run short; both inverses are covered by the 1,000-operation tests."""
    p = Params(kh=2.0, lambda_mean=1.0, alpha=1.0)
    rng, s, mu, sig, ref = _problem(20, 1, 2, seed=7)
    truth = Eq5Model(s, mu, sig)
    gen = OpGenerator(s, mu, [truth], rng)
    m = ikmp.InstantKMP(ref, **p.kwargs())
    log = run_sequence({"iKMP": m}, truth, gen, p, 100_000, 5_000, rng)
    assert len({c.n_ops for c in log}) == 20
    _assert_log(log, {"iKMP"})
    print("100k: refits", m.n_refits, gen.counts)
    for kind in KINDS:
        assert gen.counts.get(kind, 0) >= 1000, (kind, gen.counts)


def test_guard_refits_when_drift_is_large() -> None:
    """An ill-conditioned stream (smooth kernel, 1e-9 I desired points) makes the guard refit,
    and the model still equals the direct solve at every checkpoint."""
    p = Params(kh=0.01, lambda_mean=1.0)
    log, _, models = _sequence(30, 1, 2, p, 400, 20, seed=11, p_tiny=1.0, batch=False)
    _assert_log(log, {"iKMP"})
    assert models["iKMP"].n_refits > 1  # type: ignore[attr-defined]


def test_guard_refits_only_the_inverse_past_its_bound() -> None:
    """With lambda_mean != lambda_cov, an inverse past its bound is refit alone: the other one
    (and what is kept for it) stays the same object, and every prediction still equals the
    direct solve. The bounds are set so that the mean inverse is past its own after almost
    every update (first half), then the covariance one after almost every prediction."""
    p = Params(kh=2.0, lambda_mean=1.0, lambda_cov=0.5, alpha=1.0)
    rng, s, mu, sig, ref = _problem(30, 1, 3, seed=21)
    truth = Eq5Model(s, mu, sig)
    gen = OpGenerator(s, mu, [truth], rng)
    m = ikmp.InstantKMP(ref, **p.kwargs(), residual_floor=1e-300, max_residual_growth=1.0)
    m._rho0 = (m._rho0[0], 1.0)  # the covariance inverse's bound out of reach
    calls: list[tuple[tuple[int, ...], bool, bool]] = []
    refit = m._refit

    def spy(which: tuple[int, ...] = (0, 1)) -> None:
        Wm, Wc, refits = m._Wm, m._Wc, m.n_refits
        refit(which)
        assert m.n_refits == refits + 1
        if which == (0,):  # what is kept for the mean inverse is for the new one
            np.testing.assert_array_equal(m._Bmu, m._Wm.B @ m._set.mu.reshape(-1))
            assert not m._columns
        calls.append((which, m._Wm is Wm, m._Wc is Wc))

    m._refit = spy  # type: ignore[method-assign]

    def check(n_ops: int, extra: list[np.ndarray]) -> list[Checkpoint]:
        out = check_models({"iKMP": m}, truth, p, rng, n_ops, extra)
        if n_ops == 150:
            m._rho0 = (1.0, 1e-300)  # now the mean inverse's bound is out of reach, the other not
        return out

    log = run_sequence({"iKMP": m}, truth, gen, p, 300, 15, rng, check)
    _assert_log(log, {"iKMP"})
    partial = {w: (kept_m, kept_c) for w, kept_m, kept_c in calls if len(w) == 1}
    assert partial.get((0,)) == (False, True), calls  # the mean inverse alone, refit
    assert partial.get((1,)) == (True, False), calls  # the covariance inverse alone
    assert all(not (km or kc) for w, km, kc in calls if len(w) == 2), calls


# ----------------------------------------------------------------------------- Schur fallback
def test_schur_complement_not_pd_falls_back_to_refit(
    caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A forced NotPositiveDefinite in the incremental update: the model refits (logged, counted)
    and equals the direct solve."""
    import ikmp.instant as inst

    p = Params(kh=1.0, lambda_mean=1.0, lambda_cov=0.5)
    rng, s, mu, sig, ref = _problem(30, 1, 2, seed=2)
    m = ikmp.InstantKMP(ref, **p.kwargs())
    truth = Eq5Model(s, mu, sig)
    refits = m.n_refits
    name = "chol_inv" if hasattr(inst, "chol_inv") else "_chol_inv"
    real = getattr(inst, name)
    calls = {"n": 0}

    def failing(M: np.ndarray, what: str) -> np.ndarray:
        calls["n"] += 1
        if "Schur" in what:
            raise NotPositiveDefinite(f"{what} is not positive definite (forced by the test)")
        return real(M, what)

    s_app = np.array([s[-1, 0] + 0.5])  # append
    s_rep = np.array([s[4, 0]])  # replace
    with caplog.at_level(logging.WARNING, logger="ikmp"), monkeypatch.context() as mp:
        mp.setattr(inst, name, failing)
        for key, sb in enumerate((s_app, s_rep)):
            mu_b = np.array([0.3, -0.2]) + key
            sig_b = 1e-9 * np.eye(2)
            m.add_via_point(sb, mu_b, sig_b)
            truth.add(key, sb, mu_b, sig_b)
    assert calls["n"] >= 2
    assert m.n_refits >= refits + 2
    assert any("refit" in r.getMessage() for r in caplog.records)
    log = check_models({"iKMP": m}, truth, p, rng, 2, [s_app, s_rep])
    _assert_log(log, {"iKMP"})


def test_ill_conditioned_update_matches_direct_solve(caplog: pytest.LogCaptureFixture) -> None:
    """Tiny lambda and 1e-12 I desired points 1e-6 from reference points they do not replace:
    the Schur complement of eq. (15) is not positive definite to working precision, the model
    falls back to a refit (logged) and equals the direct solve."""
    p = Params(kh=0.05, lambda_mean=1e-6)
    rng, s, mu, sig, ref = _problem(25, 1, 2, seed=4)
    zeta = 1e-12  # nothing is replaced: points are appended next to reference points
    m = ikmp.InstantKMP(ref, **p.kwargs(), zeta=zeta)
    truth = Eq5Model(s, mu, sig, zeta)
    extra = []
    caplog.set_level(logging.WARNING, logger="ikmp")
    for key, i in enumerate((3, 10, 17)):
        sb = s[i] + 1e-6
        mu_b = mu[i] + 0.1
        m.add_via_point(sb, mu_b, 1e-12 * np.eye(2))
        truth.add(key, sb, mu_b, 1e-12 * np.eye(2))
        extra.append(sb)
    assert m.n_points == 28
    assert any("refit" in r.getMessage() for r in caplog.records)
    log = check_models({"iKMP": m}, truth, p, rng, 3, extra)
    _assert_log(log, {"iKMP"})


# ----------------------------------------------------------------------------- truncated kernels
@pytest.mark.parametrize(("input_dim", "kh"), [(1, 20.0), (7, 8.0)])
def test_narrow_kernel_truncated_updates_equal_direct_solve(
    monkeypatch: pytest.MonkeyPatch, input_dim: int, kh: float
) -> None:
    """A kernel narrow against the inputs' span: the updates drop the kernel values below the
    truncation bound (ikmp.instant.kernel_support), decoupled appends and deletions take the
    O(N D) paths, refinement stops early; the predictions still equal the direct solve."""
    import ikmp.instant as instant

    dropped: list[int] = []
    orig = instant.kernel_support

    def spy(k, max_trace, lam):  # type: ignore[no-untyped-def]
        out = orig(k, max_trace, lam)
        dropped.append(int(np.count_nonzero(k) - np.count_nonzero(out)))
        return out

    monkeypatch.setattr(instant, "kernel_support", spy)
    p = Params(kh=kh, lambda_mean=1.0, lambda_cov=0.5)
    log, counts, models = _sequence(60, input_dim, 3, p, 600, 100, seed=40 + input_dim)
    _assert_log(log, {"iKMP", "KMP"})
    assert sum(d > 0 for d in dropped) > 0.3 * len(dropped), "truncation was not exercised"
    # The inverses themselves, not only the refined predictions, are accurate (measured ~1e-9:
    # sigma_bar = 1e-9 I points; a wrong border or a loose truncation shows here).
    assert max(models["iKMP"].residuals()) < 1e-7  # type: ignore[attr-defined]
    assert models["iKMP"].n_refits <= 3  # type: ignore[attr-defined]  # the build, and the guard
    for kind in KINDS:
        assert counts.get(kind, 0) >= 5, (kind, counts)


# ----------------------------------------------------------------------------- decoupled points
def test_decoupled_points_follow_residual_and_products(monkeypatch: pytest.MonkeyPatch) -> None:
    """Points that the truncated inverse couples to no other (beyond the reference, far apart
    against the kernel): appending and deleting them follows the mean solve's exact residual
    and the last queries' covariance products in O(N D), without a product with the kernel
    cache; interleaved coupled updates (reference replacements) drop what they cannot follow.
    Every prediction at the fixed queries equals the direct solve, including a desired mean of
    1e150 (its terms dominate the residual's rows: the deletion recomputes them)."""
    from ikmp.kmp import KMPBase

    calls = {"matvec": 0, "cov": 0}
    for name, key in (("_matvec", "matvec"), ("_cov_rhs_residual", "cov")):
        orig = getattr(KMPBase, name)

        def spy(self, *a, _orig=orig, _key=key, **k):  # type: ignore[no-untyped-def]
            calls[_key] += 1
            return _orig(self, *a, **k)

        monkeypatch.setattr(KMPBase, name, spy)
    rng, s, mu, _, ref = _problem(40, 1, 3, seed=7)
    span = float(s[-1, 0] - s[0, 0])
    p = Params(kh=4000.0 / span**2, lambda_mean=1.0, lambda_cov=0.5)
    m = ikmp.InstantKMP(ref, **p.kwargs())
    q = np.concatenate([s[::7, 0], s[-1, 0] + span * np.array([0.2, 0.45, 0.7])])
    slots = s[-1, 0] + span * np.arange(0.2, 1.25, 0.125)  # beyond the reference, far apart
    live: dict[int, float] = {}
    fast = checked = 0
    for i in range(120):
        free = [x for x in slots if x not in live.values()]
        r = rng.random()
        if r < 0.1:  # a coupled update: a reference point replaced (and later restored)
            j = int(rng.integers(len(s)))
            vid = m.add_via_point(s[j, 0], mu[j] + 0.1 * rng.standard_normal(3), 1e-9)
            live[vid] = float(s[j, 0])
            coupled = True
        elif (r < 0.6 or not live) and free:
            x = float(free[rng.integers(len(free))])
            mean = 1e150 if i == 60 else 1.0
            vid = m.add_via_point(x, mean * rng.standard_normal(3), 10.0 ** rng.uniform(-9, -3))
            live[vid] = x
            coupled = False
        else:
            vid = list(live)[int(rng.integers(len(live)))]
            coupled = live.pop(vid) <= s[-1, 0]
            m.remove_via_point(vid)
        before = dict(calls)
        pred = m.predict(q)
        if not coupled and before == calls:
            fast += 1
        act = m.active_set()
        sa, ma, ca = act.s, act.mu, act.sigma
        floor = order_floor(sa, ma, ca, q, p, rng)
        c = compare(pred, direct_predict(sa, ma, ca, q, p), floor, p.alpha)
        assert c.ok, f"op {i}: {c}"
        checked += 1
    assert checked == 120
    # A desired mean of 1e150 next to the reference: its kernel value to the last reference
    # point (~1e-70) is dropped from the inverse, yet times 1e150 it dominates that row of the
    # exact residual, so the append is refined and the deletion recomputes the residual.
    for vid in list(live):
        m.remove_via_point(vid)
    m.predict(q)
    vid = m.add_via_point(s[-1, 0] + 0.2 * span, 1e150 * np.ones(3), 1e-9)
    for _ in range(2):
        act = m.active_set()
        want = direct_predict(act.s, act.mu, act.sigma, q, p)
        floor = order_floor(act.s, act.mu, act.sigma, q, p, rng)
        c = compare(m.predict(q), want, floor, p.alpha)
        assert c.ok, c
        if m.n_points > len(s):
            m.remove_via_point(vid)
    # Most decoupled operations took the O(N D) paths (not those right after a coupled one).
    assert fast > 50, fast
    assert m.n_refits == 1


def test_decoupled_updates_match_the_bordered_matrix() -> None:
    """The O(N D) updates of a solve's residual and of the query products, against residuals
    computed from the bordered (appended) or reduced (deleted) matrix itself, with couplings
    far from negligible (the formulas are exact; in use the couplings are truncated values)."""
    from ikmp._inverse import SymmetricInverse
    from ikmp.instant import (
        appended_products,
        appended_residual,
        deleted_products,
        deleted_residual,
    )
    from ikmp.kmp import QueryProducts

    rng = np.random.default_rng(3)
    n, D, Q, lam = 6, 2, 3, 0.7
    s = np.sort(rng.uniform(0, 3, n + 1))
    K = np.exp(-(np.subtract.outer(s, s) ** 2))
    A = rng.standard_normal((n + 1, D, D))
    sigma = A @ np.swapaxes(A, 1, 2) + 0.1 * np.eye(D)
    M = np.kron(K, np.eye(D))
    for i in range(n + 1):
        M[i * D : (i + 1) * D, i * D : (i + 1) * D] += lam * sigma[i]
    m0 = n * D
    Mo, G, k = M[:m0, :m0], M[m0:, m0:], K[n, :n]
    b = rng.standard_normal((n + 1) * D)
    coef = rng.standard_normal(m0)
    r, a = b[:m0] - Mo @ coef, np.abs(Mo) @ np.abs(coef)
    y = rng.standard_normal(D)
    x = np.concatenate([coef, y])
    got = appended_residual(r, a, coef, k, y, G, b[m0:])
    np.testing.assert_allclose(got[0], b - M @ x, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(got[1], np.abs(M) @ np.abs(x), rtol=1e-12)
    # Deleting slot j of the bordered set: the last slot (n) moves into j.
    j = 2
    idx = np.arange(n + 1)
    idx[j] = n
    idx = idx[:n]
    rows = (idx[:, None] * D + np.arange(D)).reshape(-1)
    Mr, br = M[np.ix_(rows, rows)], b[rows]
    kj = K[j].copy()
    kj[j] = 0.0
    out = deleted_residual(b - M @ x, np.abs(M) @ np.abs(x), x, kj, j)
    assert out is not None
    xr, (rr, ar) = out
    np.testing.assert_array_equal(xr, x[rows])
    np.testing.assert_allclose(rr, br - Mr @ xr, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(ar, np.abs(Mr) @ np.abs(xr), rtol=1e-12)
    # Query products: R = k*^T - M T in the (Q D, n D) layout, before and after.
    kq = rng.uniform(0, 1, (Q, n + 1))

    def rhs(kq_: np.ndarray) -> np.ndarray:
        return np.einsum("qi,ab->qbia", kq_, np.eye(D)).reshape(Q * D, -1)

    W = SymmetricInverse(np.eye(m0))
    T = rng.standard_normal((Q * D, m0))
    qp = QueryProducts(np.zeros((Q, 1)), kq[:, :n], T, rhs(kq[:, :n]) - T @ Mo, W, W.version)
    Gamma_inv = np.linalg.inv(G)
    new = appended_products(qp, k, kq[:, n], Gamma_inv, G, W)
    np.testing.assert_array_equal(new.kq, kq)
    Tn = new.T.reshape(Q, D, n + 1, D)[:, :, n]
    np.testing.assert_allclose(Tn, kq[:, n, None, None] * Gamma_inv.T[None], rtol=1e-14)
    np.testing.assert_allclose(new.R, rhs(kq) - new.T @ M, rtol=1e-12, atol=1e-12)
    dele = deleted_products(new, kj, j, W)
    np.testing.assert_array_equal(dele.kq, kq[:, idx])
    np.testing.assert_array_equal(dele.T, new.T[:, rows])
    np.testing.assert_allclose(dele.R, rhs(kq[:, idx]) - dele.T @ Mr, rtol=1e-12, atol=1e-12)
    # Coupled: any u and w (the formulas hold for any T; R must stay exact), Mu = M u.
    kt = k * (rng.random(n) < 0.6)
    u = rng.standard_normal((m0, D))
    new = appended_products(qp, k, kq[:, n], Gamma_inv, G, W, (kt, u, Mo @ u))
    np.testing.assert_allclose(new.R, rhs(kq) - new.T @ M, rtol=1e-12, atol=1e-12)
    w0 = rng.standard_normal(((n + 1) * D, D))
    w0[j * D : (j + 1) * D] = 0.0
    WJJ_inv = np.linalg.inv(sigma[0] + np.eye(D))
    dele = deleted_products(new, kj, j, W, (w0, WJJ_inv, M @ w0))
    np.testing.assert_allclose(dele.R, rhs(kq[:, idx]) - dele.T @ Mr, rtol=1e-12, atol=1e-12)
    # A replacement: deletion at slot j keeping the slot, then the new point bordered into it.
    mid = deleted_products(new, kj, j, W, (w0, WJJ_inv, M @ w0), keep_slot=True)
    s2 = s.copy()
    s2[j] = s[j] + 0.05
    K2 = np.exp(-(np.subtract.outer(s2, s2) ** 2))
    M2 = M.copy()
    Jb = slice(j * D, (j + 1) * D)
    M2[Jb, :] = np.kron(K2[j], np.eye(D))
    M2[:, Jb] = np.kron(K2[:, j : j + 1], np.eye(D))
    M2[Jb, Jb] += lam * sigma[0]
    k2 = K2[j].copy()
    k2[j] = 0.0
    u2 = rng.standard_normal(((n + 1) * D, D))
    u2[Jb] = 0.0
    kq2 = kq.copy()
    kq2[:, j] = rng.uniform(0, 1, Q)
    G2 = M2[Jb, Jb]
    rep = appended_products(mid, k2, kq2[:, j], np.linalg.inv(G2), G2, W, (k2, u2, M @ u2), j)
    np.testing.assert_array_equal(rep.kq, kq2)
    np.testing.assert_allclose(rep.R, rhs(kq2) - rep.T @ M2, rtol=1e-12, atol=1e-12)
    # A deleted point whose terms dominate a row is left to the caller (no cancellation).
    x_big = x.copy()
    x_big[j * D : (j + 1) * D] = 1e12
    assert deleted_residual(b - M @ x_big, np.abs(M) @ np.abs(x_big), x_big, kj, j) is None


@pytest.mark.parametrize(("input_dim", "kh"), [(1, None), (1, 20.0), (7, None)])
def test_followed_query_products_equal_direct_solve_after_every_operation(
    monkeypatch: pytest.MonkeyPatch, input_dim: int, kh: float | None
) -> None:
    """Predictions at the same queries after every operation: the covariance products are then
    followed through every replacement, append and deletion (block elimination, exact residual)
    rather than recomputed, 300 operations long. Every prediction equals the direct solve, and
    most were served by the followed products (no product of Q D columns with the kernel
    cache)."""
    from ikmp.kmp import KMPBase

    fresh = {"n": 0}
    orig = KMPBase._cov_rhs_residual

    def spy(self, kq, T):  # type: ignore[no-untyped-def]
        if T.shape[0] == kq.shape[0] * self.output_dim and kq.shape[0] > 1:
            fresh["n"] += 1  # the full residual at all queries (not a refined query's rows)
        return orig(self, kq, T)

    monkeypatch.setattr(KMPBase, "_cov_rhs_residual", spy)
    rng, s, mu, sig, ref = _problem(40, input_dim, 3, seed=11 + input_dim)
    truth = Eq5Model(s, mu, sig)
    gen = OpGenerator(s, mu, [truth], rng)
    p = Params(kh=kh or (2.0 if input_dim == 1 else 0.5), lambda_mean=1.0, lambda_cov=0.5)
    m = ikmp.InstantKMP(ref, **p.kwargs())
    q = queries(truth.ref_s, [], rng)
    ids: dict[int, int] = {}
    worst_ratio = 0.0
    changes = 0  # operations that change the inverse (a move does not)
    for i in range(300):
        op = gen.next()
        changes += op.kind != "move"
        apply_op(m, op, ids)
        gen.commit(op)
        sa, ma, ca = truth.active()
        c = compare(
            m.predict(q),
            direct_predict(sa, ma, ca, q, p),
            order_floor(sa, ma, ca, q, p, rng),
            p.alpha,
        )
        assert c.ok, f"op {i} ({op.kind}): {c}"
        worst_ratio = max(worst_ratio, c.err_cov / c.bound_cov)
    print(f"worst covariance error / bound {worst_ratio:.3g}; full residuals {fresh['n']} of 300")
    assert fresh["n"] < 60, fresh
    # ... and recomputed at least every MAX_FOLLOWS updates (rounding carried through no more).
    from ikmp.kmp import MAX_FOLLOWS

    assert fresh["n"] >= changes // (MAX_FOLLOWS + 1), (fresh, changes)


def test_appends_past_the_buffer_room_grow_it_and_stay_exact() -> None:
    """Appends past the buffers' room (``slack_points``: 4 points for 16) copy the inverses and
    the kernel cache into larger buffers with room for the grown set, several times over; every
    prediction on the way, and after each removal (deletions of slots of the grown buffers),
    equals the direct solve."""
    from ikmp._inverse import slack_points

    rng, s, _, _, ref = _problem(16, 1, 2, seed=11)
    p = Params(kh=0.8, lambda_mean=1.0, lambda_cov=2.0)
    m = ikmp.InstantKMP(ref, **p.kwargs())  # type: ignore[arg-type]
    assert slack_points(16) == 4

    def sizes() -> tuple[int, int, int]:
        return m._Wm._buf.shape[0], m._Wc._buf.shape[0], m._Kbuf.shape[0]  # type: ignore[attr-defined]

    def check(what: str) -> None:
        act = m.active_set()
        floor = order_floor(act.s, act.mu, act.sigma, q, p, rng)
        c = compare(m.predict(q), direct_predict(act.s, act.mu, act.sigma, q, p), floor, 1.0)
        assert c.ok, f"{what}: {c}"

    q = queries(s, [], rng)
    seen = {sizes()}
    ids = []
    for x in 0.5 * (s[:-1, 0] + s[1:, 0]):  # halfway between reference inputs: appends
        ids.append(m.add_via_point(x, rng.standard_normal(2), 10.0 ** rng.uniform(-6, -3)))
        seen.add(sizes())
        check(f"after {len(ids)} adds")
    assert m.n_points >= 16 + 12 and len(seen) >= 3  # the buffers grew, twice or more
    assert all(w == wc == 2 * k for w, wc, k in seen)  # the inverses' room follows the cache's
    for k in rng.permutation(len(ids)):
        m.remove_via_point(ids[k])
        check("after a removal")
    assert m.n_points == 16
    assert m.n_refits == 1  # the build only: a wrongly copied inverse makes the guard refit


def test_a_drifted_covariance_inverse_is_refit_before_it_answers() -> None:
    """Stiff points appended one by one with lambda_cov != lambda_mean: the covariance inverse
    drifts while only the mean solve's residual is watched on updates. A prediction whose
    refinement cannot bring a query's error bound under the tolerance probes that inverse and
    refits it: every step's covariance equals the direct solve (a variance of 2.1, above the
    prior alpha = 1, was returned once, and 40 such runs had errors up to 1e12 times KMP's)."""
    t = np.linspace(0.0, 5.0, 25)
    D = 3
    mu = np.stack([np.sin(t), np.cos(t), np.sin(2 * t)], axis=1)
    ref = ikmp.ReferenceTrajectory(t, mu, np.tile(1e-3 * np.eye(D), (25, 1, 1)))
    p = Params(kh=0.2, lambda_mean=1.0, lambda_cov=0.3)
    worst_ratio = 0.0
    for seed in range(2, 42):
        fast = ikmp.InstantKMP(ref, **p.kwargs())
        rng = np.random.default_rng(seed)
        for _ in range(10):
            x = round(float(rng.uniform(-0.5, 5.5)), 3)
            y = np.round(rng.normal(0.0, 2.0, D), 2)
            try:
                fast.add_via_point(x, y, 1e-12)
            except ValueError:  # numerically singular: refused, as the batch model does
                continue
            a = fast.active_set()
            cov = direct_predict(a.s, a.mu, a.sigma, t, p)[1]
            floor = order_floor(a.s, a.mu, a.sigma, t, p, np.random.default_rng(0), n_pairs=1)[1]
            err = float(np.abs(fast.predict(t)[1] - cov).max())
            worst_ratio = max(worst_ratio, err / max(floor, 1e-13))
    assert worst_ratio <= 100.0, worst_ratio
