"""KMP / InstantKMP / MixtureKMP: eq. (1) on the reference, desired-point semantics, bad input.

The reference numbers come from tests/kmp_reference.py (a dense Cholesky solve written for the
tests); nothing here trusts the library's own numerics.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from kmp_reference import (
    Eq5Model,
    Params,
    check_models,
    compare,
    dense_matrix,
    direct_predict,
    one_blas_thread,
    order_floor,
    queries,
    sorted_rows,
    synthetic_reference,
)
from numpy.testing import assert_allclose, assert_array_equal

import ikmp

_one_blas_thread = pytest.fixture(autouse=True)(one_blas_thread)

P = Params(kh=2.0, lambda_mean=1.0, lambda_cov=0.4, alpha=1.5)


def _ref(n: int = 30, input_dim: int = 1, output_dim: int = 2, seed: int = 0):
    rng = np.random.default_rng(seed)
    s, mu, sig = synthetic_reference(n, input_dim, output_dim, rng)
    return rng, s, mu, sig, ikmp.ReferenceTrajectory(s[:, 0] if input_dim == 1 else s, mu, sig)


FACTORIES: dict[str, Callable[..., Any]] = {
    "KMP": lambda ref, **kw: ikmp.KMP(ref, **kw),
    "InstantKMP": lambda ref, **kw: ikmp.InstantKMP(ref, **kw),
    "MixtureKMP": lambda ref, **kw: ikmp.MixtureKMP(ref, n_models=3, **kw),
}
SINGLE = ["KMP", "InstantKMP"]


# ----------------------------------------------------------------------------- eq. (1)
@pytest.mark.parametrize("name", SINGLE)
@pytest.mark.parametrize(("input_dim", "output_dim"), [(1, 1), (1, 3), (7, 2), (7, 7)])
def test_reference_only_equals_direct_solve(name: str, input_dim: int, output_dim: int) -> None:
    rng, s, mu, sig, ref = _ref(40, input_dim, output_dim, seed=input_dim + output_dim)
    m = FACTORIES[name](ref, **P.kwargs())
    q = queries(s, [], rng)
    direct = direct_predict(s, mu, sig, q, P)
    c = compare(m.predict(q), direct, order_floor(s, mu, sig, q, P, rng), P.alpha)
    assert c.ok, str(c)
    # well conditioned: the plain rtol 1e-8 holds as well
    mean, cov = m.predict(q)
    assert_allclose(mean, direct[0], rtol=1e-8, atol=1e-8 * np.max(np.abs(direct[0])))
    assert_allclose(cov, direct[1], rtol=1e-8, atol=1e-8 * P.alpha)


@pytest.mark.parametrize("name", [*SINGLE, "MixtureKMP"])
def test_prediction_shapes_and_query_forms(name: str) -> None:
    _, _, _, _, ref = _ref(20, 1, 3)
    m = FACTORIES[name](ref, **P.kwargs())
    mean, cov = m.predict(np.linspace(0, 5, 7))
    assert mean.shape == (7, 3) and cov.shape == (7, 3, 3)
    assert_allclose(cov, np.swapaxes(cov, 1, 2), rtol=0, atol=1e-14)
    assert np.all(np.linalg.eigvalsh(cov) > 0)
    assert_allclose(m.predict_mean(np.linspace(0, 5, 7)), mean, rtol=1e-12, atol=1e-14)
    for q in (2.0, [2.0], np.array([[2.0]])):  # a scalar, (1,) and (1, 1)
        m1, c1 = m.predict(q)
        assert m1.shape == (1, 3) and c1.shape == (1, 3, 3)
        assert_allclose(m1[0], m.predict([[2.0]])[0][0], rtol=1e-12, atol=1e-14)
    _, s7, _, _, ref7 = _ref(20, 7, 2)
    m7 = FACTORIES[name](ref7, **P.kwargs())
    one, cov_one = m7.predict(s7[3])  # a single 7-D input
    assert one.shape == (1, 2) and cov_one.shape == (1, 2, 2)
    assert_allclose(one, m7.predict(s7[3:4])[0], rtol=1e-12, atol=1e-14)


# ----------------------------------------------------------------------------- desired points
@pytest.mark.parametrize("name", SINGLE)
@pytest.mark.parametrize("where", ["replace", "append"])
def test_remove_restores_reference_exactly(name: str, where: str) -> None:
    rng, s, mu, sig, ref = _ref(30, 1, 2)
    m = FACTORIES[name](ref, **P.kwargs())
    q = queries(s, [], rng)
    fresh = FACTORIES[name](ref, **P.kwargs()).predict(q)
    s_bar = s[7] if where == "replace" else s[-1] + 0.7
    ids = [m.add_via_point(s_bar, mu[7] + 1.0, 1e-9 * np.eye(2))]
    ids.append(m.add_via_point(s[12] + 1e-4, mu[12] - 0.5, 1e-4 * np.eye(2)))  # replaces 12
    ids.append(m.add_via_point(s_bar, mu[7] - 1.0))  # replaces the first desired point
    assert m.n_points == (30 if where == "replace" else 31)
    for vid in (ids[0], ids[2], ids[1]):  # a hidden point first, then the top ones
        m.remove_via_point(vid)
    act = m.active_set()
    assert m.n_points == 30
    assert_array_equal(sorted_rows(act.s, act.mu, act.sigma), sorted_rows(s, mu, sig))
    assert m.via_points == {}
    got = m.predict(q)
    c = compare(got, fresh, order_floor(s, mu, sig, q, P, rng), P.alpha)
    assert c.ok, str(c)


@pytest.mark.parametrize("name", [*SINGLE, "MixtureKMP"])
def test_move_changes_only_the_mean(name: str) -> None:
    rng, s, mu, sig, ref = _ref(30, 1, 2)
    m = FACTORIES[name](ref, **P.kwargs())
    vid = m.add_via_point(s[9], mu[9] + 0.5, 1e-9 * np.eye(2))
    other = m.add_via_point(s[-1] + 1.0, mu[-1], 1e-3 * np.eye(2))
    q = queries(s, [s[9], s[-1] + 1.0], rng)
    mean0, cov0 = m.predict(q)
    for k in range(5):
        m.move_via_point(vid, mu[9] + 0.5 + 0.3 * k * np.array([1.0, -2.0]))
    m.move_via_point(other, mu[-1] + 0.2)
    mean1, cov1 = m.predict(q)
    assert_array_equal(cov1, cov0)  # the covariance does not depend on the desired means
    assert np.max(np.abs(mean1 - mean0)) > 0.1
    assert_allclose(m.via_points[vid].mu, mu[9] + 0.5 + 1.2 * np.array([1.0, -2.0]))
    if name != "MixtureKMP":
        truth = Eq5Model(s, mu, sig)
        truth.add(0, s[9], mu[9] + 0.5 + 1.2 * np.array([1.0, -2.0]), 1e-9 * np.eye(2))
        truth.add(1, s[-1] + 1.0, mu[-1] + 0.2, 1e-3 * np.eye(2))
        log = check_models({name: m}, truth, P, rng, 7, [s[9], s[-1] + 1.0])
        assert all(c.comparison.ok for c in log), [str(c.comparison) for c in log]


@pytest.mark.parametrize("name", [*SINGLE, "MixtureKMP"])
def test_unknown_ids(name: str) -> None:
    _, s, mu, _, ref = _ref(20, 1, 2)
    m = FACTORIES[name](ref, **P.kwargs())
    vid = m.add_via_point(s[3], mu[3])
    m.remove_via_point(vid)
    for bad in (vid, vid + 1, -1, "0", 0.0, None):
        with pytest.raises(ValueError, match="unknown via-point id"):
            m.remove_via_point(bad)
        with pytest.raises(ValueError, match="unknown via-point id"):
            m.move_via_point(bad, mu[3])
    new = m.add_via_point(s[3], mu[3])
    assert new != vid  # ids are not reused


# ----------------------------------------------------------------------------- bad input
def _state(m: Any, q: np.ndarray) -> tuple[Any, ...]:
    mean, cov = m.predict(q)
    via = {k: (v.s.copy(), v.mu.copy(), v.sigma.copy()) for k, v in m.via_points.items()}
    return mean, cov, via, getattr(m, "n_points", None)


def _assert_same(a: tuple[Any, ...], b: tuple[Any, ...]) -> None:
    assert_array_equal(a[0], b[0])
    assert_array_equal(a[1], b[1])
    assert a[2].keys() == b[2].keys()
    for k in a[2]:
        for x, y in zip(a[2][k], b[2][k], strict=True):
            assert_array_equal(x, y)
    assert a[3] == b[3]


BAD_CALLS: list[tuple[str, str, tuple[Any, ...], str]] = [
    # (id, method, args, match); "V" is replaced by the live via-point id
    ("s nan", "add", (np.nan, [0.0, 0.0]), "s_bar contains NaN or inf"),
    ("s inf", "add", (np.inf, [0.0, 0.0]), "s_bar contains NaN or inf"),
    ("mu nan", "add", (1.0, [0.0, np.nan]), "mu_bar contains NaN or inf"),
    ("mu inf", "add", (1.0, [-np.inf, 0.0]), "mu_bar contains NaN or inf"),
    ("sigma nan", "add", (1.0, [0.0, 0.0], np.full((2, 2), np.nan)), "sigma_bar contains NaN"),
    ("sigma inf", "add", (1.0, [0.0, 0.0], np.diag([1.0, np.inf])), "sigma_bar contains NaN"),
    ("s two inputs", "add", ([1.0, 2.0], [0.0, 0.0]), "s_bar"),
    ("s 2-D", "add", ([[1.0, 2.0]], [0.0, 0.0]), "s_bar has input dimension 2"),
    ("mu dim", "add", (1.0, [0.0, 0.0, 0.0]), r"mu_bar must have shape \(2,\)"),
    ("mu dim 1", "add", (1.0, [0.0]), r"mu_bar must have shape \(2,\)"),
    ("sigma shape", "add", (1.0, [0.0, 0.0], np.eye(3)), r"sigma_bar must have shape \(2, 2\)"),
    ("sigma vec", "add", (1.0, [0.0, 0.0], [1.0, 1.0]), r"sigma_bar must have shape \(2, 2\)"),
    ("sigma asym", "add", (1.0, [0.0, 0.0], [[1.0, 0.5], [0.0, 1.0]]), "sigma_bar is not symm"),
    ("sigma neg", "add", (1.0, [0.0, 0.0], -np.eye(2)), "sigma_bar is not positive definite"),
    ("sigma indef", "add", (1.0, [0.0, 0.0], [[1.0, 2.0], [2.0, 1.0]]), "not positive definite"),
    ("sigma singular", "add", (1.0, [0.0, 0.0], [[1.0, 1.0], [1.0, 1.0]]), "not positive def"),
    ("sigma zero", "add", (1.0, [0.0, 0.0], 0.0), "sigma_bar must be a finite number > 0"),
    ("sigma negative scalar", "add", (1.0, [0.0, 0.0], -1e-9), "sigma_bar must be a finite"),
    ("s text", "add", ("a", [0.0, 0.0]), "s_bar must be numeric"),
    ("move nan", "move", ("V", [np.nan, 0.0]), "mu_bar contains NaN or inf"),
    ("move dim", "move", ("V", [0.0, 0.0, 1.0]), r"mu_bar must have shape \(2,\)"),
    ("move unknown", "move", (12345, [0.0, 0.0]), "unknown via-point id 12345"),
    ("remove unknown", "remove", (12345,), "unknown via-point id 12345"),
    ("predict nan", "predict", ([0.5, np.nan],), "s contains NaN or inf"),
    ("predict dim", "predict", ([[0.5, 0.5]],), "s has input dimension 2, expected 1"),
    ("predict_mean inf", "predict_mean", ([np.inf],), "s contains NaN or inf"),
]


@pytest.mark.parametrize("name", [*SINGLE, "MixtureKMP"])
@pytest.mark.parametrize(
    ("method", "args", "match"), [c[1:] for c in BAD_CALLS], ids=[c[0] for c in BAD_CALLS]
)
def test_bad_input_raises_and_leaves_model(
    name: str, method: str, args: tuple[Any, ...], match: str
) -> None:
    _, s, mu, _, ref = _ref(20, 1, 2)
    m = FACTORIES[name](ref, **P.kwargs())
    vid = m.add_via_point(s[5], mu[5] + 0.3, 1e-9 * np.eye(2))
    m.add_via_point(s[-1] + 0.5, mu[-1], 1e-3 * np.eye(2))
    q = np.linspace(-1.0, 6.0, 11)
    before = _state(m, q)
    args = tuple(vid if a == "V" else a for a in args) if method == "move" else args
    fn = {
        "add": m.add_via_point,
        "move": m.move_via_point,
        "remove": m.remove_via_point,
        "predict": m.predict,
        "predict_mean": m.predict_mean,
    }[method]
    with pytest.raises(ValueError, match=match):
        fn(*args)
    _assert_same(_state(m, q), before)
    # still usable afterwards, and the next id is fresh
    new = m.add_via_point(s[10], mu[10])
    assert new not in before[2]


@pytest.mark.parametrize("name", [*SINGLE, "MixtureKMP"])
def test_bad_input_seven_dimensional_inputs(name: str) -> None:
    _, s, mu, _, ref = _ref(20, 7, 3)
    m = FACTORIES[name](ref, **P.kwargs())
    m.add_via_point(s[4], mu[4])
    q = s[::3]
    before = _state(m, q)
    with pytest.raises(ValueError, match="s_bar has 6 values; expected one 7-D input"):
        m.add_via_point(s[4][:6], mu[4])
    with pytest.raises(ValueError, match="s_bar has input dimension 8"):
        m.add_via_point(np.append(s[4], 0.0)[None], mu[4])
    with pytest.raises(ValueError, match=r"s has input dimension 6, expected 7"):
        m.predict(s[:3, :6])
    with pytest.raises(ValueError, match=r"mu_bar must have shape \(3,\)"):
        m.add_via_point(s[4], mu[4][:2])
    _assert_same(_state(m, q), before)


@pytest.mark.parametrize("name", [*SINGLE, "MixtureKMP"])
@pytest.mark.parametrize(
    ("key", "value"),
    [
        (key, value)
        for key in ("kh", "lambda_mean", "lambda_cov", "alpha", "zeta")
        for value in (0.0, -1.0, np.nan, np.inf, -np.inf, "x")
        if (key, value) != ("zeta", np.inf)  # (zeta = inf: always replace the nearest point)
    ],
)
def test_bad_hyperparameters(name: str, key: str, value: Any) -> None:
    _, _, _, _, ref = _ref(12, 1, 2)
    kw = {**P.kwargs(), key: value}
    with pytest.raises(ValueError, match=key):
        FACTORIES[name](ref, **kw)


@pytest.mark.parametrize("name", [*SINGLE, "MixtureKMP"])
def test_reference_argument_checked(name: str) -> None:
    with pytest.raises(ValueError, match="ref must be a ReferenceTrajectory"):
        FACTORIES[name](np.zeros((5, 2)), **P.kwargs())


@pytest.mark.parametrize("name", [*SINGLE, "MixtureKMP"])
def test_tiny_sigma_bar_is_accepted(name: str) -> None:
    """sigma_bar = 1e-12 I (and a tiny full SPD matrix) must work, not be rejected as singular."""
    _, s, mu, _, ref = _ref(20, 1, 2)
    m = FACTORIES[name](ref, **P.kwargs())
    A = np.array([[2.0, 0.5], [0.5, 1.0]])
    m.add_via_point(s[4], mu[4] + 0.2, 1e-12 * np.eye(2))
    m.add_via_point(s[-1] + 1.0, mu[-1] - 0.2, 1e-13 * A)
    m.add_via_point(s[12], mu[12], 1e-12)  # scalar: c I
    mean = m.predict_mean(np.stack([s[4], s[-1] + 1.0, s[12]]))
    scale = float(np.max(np.ptp(mu, axis=0)))
    assert_allclose(mean, np.stack([mu[4] + 0.2, mu[-1] - 0.2, mu[12]]), atol=1e-3 * scale)
    assert np.all(np.isfinite(m.predict(np.linspace(0, 6, 5))[1]))


@pytest.mark.parametrize("name", [*SINGLE, "MixtureKMP"])
def test_numerically_singular_update_raises_and_keeps_model(name: str) -> None:
    """Two 1e-12 I points 1e-8 apart (kept apart by zeta = 1e-9) with conflicting means and
    lambda = 1e-4: K + lambda Sigma is singular to working precision. The add is refused with a
    ValueError naming the problem and the model is left as it was."""
    ref = _ref(20, 1, 2, seed=8)[-1]
    m, twin = (FACTORIES[name](ref, kh=0.5, lambda_mean=1e-4, zeta=1e-9) for _ in range(2))
    q = np.linspace(-1.0, 6.0, 11)
    for x in (m, twin):
        x.add_via_point(2.5, [0.0, 0.0], 1e-12 * np.eye(2))
        before = _state(x, q)
    with pytest.raises(ValueError, match="ill-conditioned"):
        m.add_via_point(2.5 + 1e-8, [5.0, 5.0], 1e-12 * np.eye(2))
    # As it was: what the model gives now is what its twin, never refused, gives (a prediction
    # refines its kept products in place, so the twin predicts again too).
    after = _state(m, q)
    _assert_same(after, _state(twin, q))
    assert after[2].keys() == before[2].keys()
    new = m.add_via_point(4.0, [1.0, 1.0], 1e-6 * np.eye(2))  # still usable
    assert set(m.via_points) == {*before[2], new}
    assert np.all(np.isfinite(m.predict(q)[1]))


@pytest.mark.parametrize("name", [*SINGLE, "MixtureKMP"])
def test_nearly_duplicate_points_equal_direct_solve(name: str) -> None:
    """Two 1e-12 I points 1e-8 apart with lambda = 1: solvable (condition ~1e13); every query,
    alone and in one batch, equals the direct solve within 100x the order floor (and the
    prediction at the pair is their average)."""
    rng, s, mu, sig, ref = _ref(20, 1, 2, seed=8)
    p = Params(kh=0.5, lambda_mean=1.0)
    m = (
        ikmp.MixtureKMP(ref, n_models=1, **p.kwargs(), zeta=1e-9)
        if name == "MixtureKMP"
        else (FACTORIES[name](ref, **p.kwargs(), zeta=1e-9))
    )
    truth = Eq5Model(s, mu, sig, 1e-9)
    for key, (sb, mb) in enumerate([(2.5, [0.0, 0.0]), (2.5 + 1e-8, [5.0, 5.0])]):
        m.add_via_point(sb, mb, 1e-12 * np.eye(2))
        truth.add(key, np.array([sb]), np.array(mb), 1e-12 * np.eye(2))
    assert_allclose(m.predict_mean(2.5)[0], [2.5, 2.5], atol=1e-2)
    S, M, Sg = truth.active()
    q = np.concatenate([s, np.linspace(-2.0, 7.0, 50)[:, None]])
    direct = direct_predict(S, M, Sg, q, p)
    floor = order_floor(S, M, Sg, q, p, rng, n_pairs=4)
    batch = m.predict(q)
    alone = [m.predict(q[i : i + 1]) for i in range(len(q))]
    alone_pred = (np.concatenate([a[0] for a in alone]), np.concatenate([a[1] for a in alone]))
    for got in (batch, alone_pred):
        c = compare(got, direct, floor, p.alpha)
        assert c.err_mean <= 100 * c.floor_mean, str(c)
        assert c.err_cov <= 100 * c.floor_cov, str(c)


@pytest.mark.parametrize("name", ["InstantKMP", "MixtureKMP"])
def test_nested_snapshot_restores_bit_exactly(name: str) -> None:
    """An outer snapshot (a caller changing several models all or nothing, e.g. both arms of
    ikmp.pose.DualArmPoseKMP) holds folds through the inner transactions of later changes: adds
    past max_rank, a removal that swaps blocks of the inverse, an append after that removal.
    Restoring it gives the model back bit for bit, and later results equal a twin's that never
    saw those changes."""
    _, s, mu, _, ref = _ref(30, 1, 2, seed=4)
    kw = dict(kh=2.0, lambda_mean=1.0, lambda_cov=2.0, max_rank=4)

    def make() -> Any:
        if name == "MixtureKMP":
            return ikmp.MixtureKMP(ref, n_models=3, **kw)
        return ikmp.InstantKMP(ref, **kw)

    m, twin = make(), make()
    q = np.linspace(-0.5, 5.5, 13)
    for model in (m, twin):
        model.add_via_point(s[5], mu[5] + 0.3, 1e-9)  # a replacement
        first = model.add_via_point(0.5 * (s[12] + s[13]), mu[12], 1e-9)  # an append
        model.add_via_point(s[20], mu[20] - 0.2, 1e-9)
        model.predict(q)
    before = _state(m, q)
    snap = m._snapshot()
    m.add_via_point(s[25], mu[25] + 0.1, 1e-9)
    m.add_via_point(0.5 * (s[2] + s[3]), mu[2], 1e-9)  # past max_rank: held, not folded
    m.remove_via_point(first)  # a block swap of the inverse (not the last slot)
    m.add_via_point(0.5 * (s[8] + s[9]), mu[8], 1e-6)  # appended into the swapped rows
    m.predict(q)
    m._restore(snap)
    _assert_same(_state(m, q), before)
    twin.predict(q)
    for model in (m, twin):
        model.add_via_point(s[17], mu[17] + 0.2, 1e-9)
        model.remove_via_point(first)
        model.add_via_point(0.5 * (s[26] + s[27]), mu[26], 1e-9)
    _assert_same(_state(m, q), _state(twin, q))


@pytest.mark.parametrize("seed", [6, 7])
@pytest.mark.parametrize("name", ["KMP", "InstantKMP", "MixtureKMP"])
def test_random_nested_transactions_equal_a_twin(name: str, seed: int) -> None:
    """A long random sequence: outer snapshots around 1-4 random changes (adds, appends, drags,
    removals; folds due inside), then restored or kept at random. A twin makes only the kept
    changes in the same nesting; both stay bit-identical throughout (predictions at the same
    queries after every step)."""
    rng, s, mu, _, ref = _ref(30, 1, 2, seed=seed)
    kw = dict(kh=2.0, lambda_mean=1.0, lambda_cov=2.0, max_rank=6)

    def make() -> Any:
        if name == "MixtureKMP":
            return ikmp.MixtureKMP(ref, n_models=3, **kw)
        if name == "KMP":
            return ikmp.KMP(ref, **{k: v for k, v in kw.items() if k != "max_rank"})
        return ikmp.InstantKMP(ref, **kw)

    m, twin = make(), make()
    q = np.linspace(-0.5, 5.5, 9)
    ids: list[int] = []  # live ids, the same in both

    def change(model: Any, op: tuple[Any, ...], live: list[int]) -> None:
        kind, *args = op
        if kind == "add":
            live.append(model.add_via_point(*args))
        elif kind == "move":
            model.move_via_point(live[args[0]], args[1])
        else:
            model.remove_via_point(live.pop(args[0]))

    def random_op(live: list[int]) -> tuple[Any, ...]:
        r = rng.uniform()
        if not live or (r < 0.5 and len(live) < 8):
            i = int(rng.integers(0, len(s) - 1))
            at = s[i] if rng.uniform() < 0.5 else 0.5 * (s[i] + s[i + 1])
            return ("add", at, mu[i] + rng.normal(0.0, 0.3, 2), 1e-9)
        j = int(rng.integers(0, len(live)))
        if r < 0.75:
            return ("move", j, mu[0] + rng.normal(0.0, 0.5, 2))
        return ("remove", j)

    kept = 0
    for _ in range(100):
        snap = m._snapshot()
        live = list(ids)
        ops = []
        for _ in range(int(rng.integers(1, 5))):
            ops.append(random_op(live))
            change(m, ops[-1], live)
        if rng.uniform() < 0.5:
            m._restore(snap)
        else:
            m._release(snap)
            replay = list(ids)
            twin_snap = twin._snapshot()  # the same nesting: folds fall due at the same time
            for op in ops:
                change(twin, op, replay)
            twin._release(twin_snap)
            assert replay == live
            ids = live
            kept += 1
        _assert_same(_state(m, q), _state(twin, q))
    assert 20 < kept < 80


@pytest.mark.parametrize("max_rank", [2, 3])
def test_mixture_failed_add_with_a_fold_due_restores_bit_exactly(
    monkeypatch: pytest.MonkeyPatch, max_rank: int
) -> None:
    """A desired point that makes one local model numerically singular (a stiff point 1e-8 from
    a stiff reference point of its own) while the others take it, each one update from folding
    its deferred terms into the dense part (held off during the add, see KMPBase._snapshot): the
    add is refused and every local model is left bit for bit as it was."""
    n = 24
    t = np.linspace(0.0, 5.0, n)
    mu = np.stack([np.sin(t), np.cos(t)], axis=1)
    sig = np.tile(1e-3 * np.eye(2), (n, 1, 1))
    sig[3] = 1e-12 * np.eye(2)
    ref = ikmp.ReferenceTrajectory(t, mu, sig)
    m = ikmp.MixtureKMP(ref, n_models=3, kh=20.0, lambda_mean=1e-4, zeta=1e-9, max_rank=max_rank)
    m.add_via_point(2.4, [0.0, 0.0], 1e-6 * np.eye(2))
    ranks = [w.rank for lm in m.models for w in (lm._Wm, lm._Wc)]
    q = np.linspace(-1.0, 6.0, 11)
    before = _state(m, q)
    from ikmp._inverse import SymmetricInverse

    held: list[int] = []
    orig = SymmetricInverse.fold_if_due  # every deferred term (add, append) passes here

    def spy(self):  # type: ignore[no-untyped-def]
        out = orig(self)
        if self.holds:
            held.append(self.rank)
        return out

    monkeypatch.setattr(SymmetricInverse, "fold_if_due", spy)
    with pytest.raises(ValueError, match="ill-conditioned"):
        m.add_via_point(t[3] + 1e-8, [5.0, 5.0], 1e-12 * np.eye(2))
    _assert_same(_state(m, q), before)
    # some local model took it and held a compression (due past max_rank / 2) or a fold
    assert held and max(held) > max_rank // 2, held
    assert [w.rank for lm in m.models for w in (lm._Wm, lm._Wc)] == ranks
    m.add_via_point(4.0, [1.0, 1.0], 1e-6 * np.eye(2))  # folds now, and stays exact
    assert all(w.rank <= max_rank for lm in m.models for w in (lm._Wm, lm._Wc))


def test_error_terms_bound_the_quadratic_forms() -> None:
    """ikmp.kmp.error_terms: every term bounds R^T P R from above, equals it at the points that
    matter, and is NaN where P is."""
    from ikmp.kmp import COV_ERROR_TOL, EXACT_SHARE, MAX_EXACT, error_terms

    rng = np.random.default_rng(4)
    Q, D, n = 3, 3, 200
    A = rng.standard_normal((n, D, D))
    P = A @ A.transpose(0, 2, 1) * rng.uniform(1.0, 1e9, n)[:, None, None]
    R = rng.standard_normal((Q, D, n, D)) * 1e-14
    R[:, :, :5] *= 1e5  # a few points that matter
    exact = np.einsum("qbia,iac,qbic->qbi", R, P, R)
    terms = error_terms(R, P, np.einsum("iaa->i", P))
    assert np.all(terms >= exact * (1 - 1e-12))
    big = (terms > COV_ERROR_TOL / EXACT_SHARE).any(axis=(0, 1))
    assert 5 <= big.sum() <= MAX_EXACT
    assert_allclose(terms[:, :, big], exact[:, :, big], rtol=1e-12)
    P[7] = np.nan
    assert np.isnan(error_terms(R, P, np.einsum("iaa->i", P))[:, :, 7]).all()


def _stiff_local_model() -> tuple[ikmp.InstantKMP, np.ndarray, float]:
    """A mixture's local model (the core benchmark's first quarter at N = 1000) and queries."""
    from ikmp.bench.core import HYPER, _query, core_reference

    full = core_reference(1000)
    ref = full.subset(np.arange(250))
    scale = float(np.linalg.norm(np.ptp(ref.mu, axis=0)))
    return ikmp.InstantKMP(ref, **HYPER), _query(full), scale


def test_stiff_correction_keeps_the_residual_exact() -> None:
    """KMPBase._stiff_correction: T changes only at the picked points of the picked queries, R
    is still k*^T - M T (checked against the dense matrix), and R vanishes at those points."""
    from ikmp.kernels import rbf
    from ikmp.kmp import COV_ERROR_TOL, STIFF_SHARE

    m, q, scale = _stiff_local_model()
    j = 120
    m.add_via_point(m.ref.s[j], m.ref.mu[j] + 0.01 * scale, 1e-9)
    act, D, lam = m.active_set(), 3, m.lambda_cov
    M = dense_matrix(act.s, act.sigma, m.kh, lam)
    kq = rbf(q, act.s, m.kh)
    Kt = np.kron(kq, np.eye(D))
    rng = np.random.default_rng(3)
    T = m._Wc.dot(Kt.T).T + 1e-9 * rng.standard_normal(Kt.shape)  # an inexact solve
    R = Kt - T @ M
    n = act.s.shape[0]
    terms = np.zeros((len(q), n))
    terms[1, j] = terms[3, j] = terms[3, 7] = 1.0  # queries 1 and 3 pick these points
    T0, R0 = T.copy(), R.copy()
    assert m._stiff_correction(np.array([1, 3]), terms[[1, 3]], T, R)
    changed = np.abs(T - T0).reshape(len(q), D, n, D).max(axis=(1, 3)) > 0
    want = np.zeros_like(changed)
    want[1, j] = want[3, j] = want[3, 7] = True
    assert_array_equal(changed, want)
    assert_allclose(R, Kt - T @ M, rtol=0, atol=1e-12)
    R4, R04 = R.reshape(len(q), D, n, D), R0.reshape(len(q), D, n, D)
    assert np.abs(R4[1, :, j]).max() <= 1e-12 * np.abs(R04[1, :, j]).max()  # alone: zeroed
    # two points at once (Jacobi): what remains is their coupling, k(s_j, s_7) ~ 1.7e-3
    assert np.abs(R4[3, :, [j, 7]]).max() <= 1e-2 * np.abs(R04[3, :, [j, 7]]).max()
    # too many dominant points: nothing is changed
    T1, R1 = T.copy(), R.copy()
    many = np.zeros((1, n))
    many[0, :9] = COV_ERROR_TOL  # > COV_ERROR_TOL / STIFF_SHARE at 9 > MAX_STIFF points
    assert STIFF_SHARE > 1
    assert not m._stiff_correction(np.array([0]), many, T, R)
    assert_array_equal(T, T1)
    assert_array_equal(R, R1)


def test_stiff_points_are_corrected_without_passes_and_match_the_direct_solve(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A local model through many stiff add / remove rounds (as in the mixture benchmark): the
    covariance solves whose bound a stiff point dominates are corrected by block Jacobi instead
    of refinement passes over W, and every covariance equals the direct solve within
    COV_ERROR_TOL plus its order floor."""
    from ikmp.kmp import COV_ERROR_TOL, KMPBase

    m, q, scale = _stiff_local_model()
    taken: list[bool] = []
    original = KMPBase._stiff_correction

    def spy(self: KMPBase, *a: Any) -> bool:
        taken.append(original(self, *a))
        return taken[-1]

    monkeypatch.setattr(KMPBase, "_stiff_correction", spy)
    m.predict(q)
    rng = np.random.default_rng(0)
    p = Params(kh=m.kh, lambda_mean=m.lambda_mean, lambda_cov=m.lambda_cov)
    worst = 0.0
    for it in range(40):
        j = int(rng.integers(0, 249))
        s = m.ref.s[j] if it % 2 else 0.5 * (m.ref.s[j] + m.ref.s[j + 1])
        vid = m.add_via_point(s, m.ref.mu[j] + 0.01 * scale, 1e-9)
        _, cov = m.predict(q)
        if it % 8 == 7:
            act = m.active_set()
            _, want = direct_predict(act.s, act.mu, act.sigma, q, p)
            floor = order_floor(act.s, act.mu, act.sigma, q, p, rng)[1]
            worst = max(worst, np.abs(cov - want).max() / (COV_ERROR_TOL + 100 * floor))
        m.remove_via_point(vid)
    assert sum(taken) >= 3, taken  # the path is exercised
    assert worst <= 1.0, worst


def test_covariance_error_bound() -> None:
    """The bound that decides extra covariance refinement (ikmp.kmp.COV_ERROR_TOL) holds: for the
    residual R of an approximate solve T ~ M^-1 k*^T, the exact error R^T M^-1 R of the corrected
    quadratic form is at most sum_i R_i^T (lambda Sigma_i)^-1 R_i. Checked on the core benchmark's
    reference with a stiff desired point; the predicted covariance equals the direct solve."""
    from ikmp.bench.core import HYPER, core_reference
    from ikmp.kernels import rbf
    from ikmp.kmp import COV_ERROR_TOL

    ref = core_reference(300)
    m = ikmp.InstantKMP(ref, **HYPER)
    j = 100
    m.add_via_point(ref.s[j], ref.mu[j] + 0.05, 1e-9)
    m.add_via_point(0.5 * (ref.s[200] + ref.s[201]), ref.mu[200], 1e-9)  # an append
    q = np.linspace(0.3, 9.7, 9)[:, None]
    act = m.active_set()
    lam, D = HYPER["lambda_cov"], 3
    M = dense_matrix(act.s, act.sigma, HYPER["kh"], lam)
    kq = rbf(q, act.s, HYPER["kh"])
    Kt = np.kron(kq, np.eye(D))  # (Q D, n D)
    T = m._Wc.dot(Kt.T).T  # the model's (unrefined) solve
    R = Kt - T @ M
    exact = np.einsum("rm,rm->r", R, np.linalg.solve(M, R.T).T)
    P = np.linalg.inv(lam * act.sigma)
    R4 = R.reshape(len(q) * D, -1, D)
    bound = np.einsum("ria,iac,ric->r", R4, P, R4)
    assert np.all(exact <= bound * (1 + 1e-6) + 1e-30), (exact, bound)
    print("bound", bound.max(), "exact", exact.max())
    # and the prediction equals the direct solve within the tolerance plus its order floor
    _, cov = m.predict(q)
    rng = np.random.default_rng(0)
    p = Params(kh=HYPER["kh"], lambda_mean=HYPER["lambda_mean"], lambda_cov=lam)
    _, want = direct_predict(act.s, act.mu, act.sigma, q, p)
    floor = order_floor(act.s, act.mu, act.sigma, q, p, rng)[1]
    print("cov error", np.abs(cov - want).max(), "order floor", floor)
    assert np.abs(cov - want).max() <= COV_ERROR_TOL + 100 * floor
