"""Hostile and careless input (issue 6): property-based tests over the public library interface.

Every call below ends in one of two ways: a ``ValueError`` whose message names the offending
argument or problem, or a finite result that agrees with an independent dense direct solve of
eq. (1) (``tests/kmp_reference.py``). Any other exception (LinAlgError included), a numpy
floating-point or casting warning or an sklearn convergence warning (errors in this file), a
non-finite number or a hang (pytest-timeout) fails. A rejected call leaves the model
as it was: same desired points, same predictions.

The numerical recovery of the instant model (a Schur complement that is not positive definite, an
inverse drifted past the guard) is checked to refit and to log on the ``ikmp`` logger.

Hypothesis runs derandomised (fixed examples, no database) so that the suite is reproducible.
"""

from __future__ import annotations

import io
import json
import logging
import os
import re
import warnings
import zipfile
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from kmp_reference import (
    Ambiguous,
    Eq5Model,
    Params,
    compare,
    direct_predict,
    gaussian_product,
    order_floor,
    sorted_rows,
)

import ikmp
from ikmp import KMP, InstantKMP, MixtureKMP, ReferenceTrajectory
from ikmp.datasets import Demos, dump_demos, load_demos

pytestmark = [
    pytest.mark.timeout(60),
    # small dense problems: one BLAS thread (several on the busy 2-core machine are much slower)
    pytest.mark.usefixtures("one_blas_thread"),
    # numpy's floating-point and casting warnings (ComplexWarning is one) and sklearn's
    # convergence warning are failures here
    pytest.mark.filterwarnings("error::RuntimeWarning"),
    pytest.mark.filterwarnings("error::sklearn.exceptions.ConvergenceWarning"),
    pytest.mark.filterwarnings("error::numpy.exceptions.VisibleDeprecationWarning"),
]

#: Examples run per property (sized so that the file runs well under a minute on 2 busy cores).
EXAMPLES = {
    "reference": 500,
    "subset": 60,
    "from_demos": 150,
    "hyper": 400,
    "ops": 500,
    "mixture": 150,
    "queries": 300,
    "bytes": 800,
    "mutated": 500,
    "numeric": 300,
}
#: Input cases tried, per property (printed at the end of the run with ``-s``).
TRIED: dict[str, int] = {}
REJECTED: dict[str, int] = {}
REASONS: dict[str, dict[str, int]] = {}
#: Accepted results the direct solve could not check (it failed to factor the matrix).
UNVERIFIED: dict[str, int] = {"single": 0, "mixture": 0, "verified": 0}


def hsettings(key: str) -> Any:
    return settings(
        max_examples=EXAMPLES[key],
        derandomize=True,
        deadline=None,
        database=None,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    )


def count(key: str, rejected: Any) -> None:
    """Count a case; ``rejected`` is the ValueError (or a true value) when it was rejected."""
    TRIED[key] = TRIED.get(key, 0) + 1
    if rejected:
        REJECTED[key] = REJECTED.get(key, 0) + 1
        if isinstance(rejected, ValueError):
            msg = str(rejected)
            head, sep, tail = msg.partition(": ")
            if sep and len(head) < 40 and (head.startswith("<") or "." in head):
                msg = tail  # a file label
            reason = re.sub(r"[^A-Za-z_ '].*", "", msg)[:48].strip()
            REASONS.setdefault(key, {})[reason] = REASONS.get(key, {}).get(reason, 0) + 1


@pytest.fixture(scope="module", autouse=True)
def _report() -> Any:
    yield
    for key in sorted(TRIED):
        print(f"\n[hostile] {key}: {TRIED[key]} cases, {REJECTED.get(key, 0)} rejected")
        top = sorted(REASONS.get(key, {}).items(), key=lambda kv: -kv[1])[:6]
        print("    " + "; ".join(f"{n}x {r!r}" for r, n in top))
    print(f"\n[hostile] predictions compared with the direct solve: {UNVERIFIED}")


def outcome(
    names: tuple[str, ...], fn: Callable[..., Any], *args: Any, **kw: Any
) -> tuple[bool, Any]:
    """Run ``fn(*args, **kw)``; ``(True, ValueError)`` when it rejects the input with a message
    naming one of ``names`` (as a word), ``(False, result)`` otherwise. Any other exception
    propagates (and fails the test)."""
    try:
        return False, fn(*args, **kw)
    except ValueError as exc:
        if isinstance(exc, np.linalg.LinAlgError):  # a ValueError subclass, but not a message
            raise
        msg = str(exc)
        assert msg.strip(), "a ValueError without a message"
        pattern = r"(?<![A-Za-z_])(" + "|".join(re.escape(n) for n in names) + r")(?![A-Za-z_])"
        assert re.search(pattern, msg), f"message {msg!r} names none of {names}"
        return True, exc


# --------------------------------------------------------------------------- strategies
SPECIAL = (np.nan, np.inf, -np.inf, 1e300, -1e300, 1e-300, -1e-300, 0.0, 5e-324, 1e150, -1e150)
BAD_SCALARS: tuple[Any, ...] = (
    0,
    0.0,
    -1.0,
    -1e-300,
    np.nan,
    np.inf,
    -np.inf,
    "1.0",
    "abc",
    b"1",
    True,
    False,
    1 + 0j,
    np.complex128(2.0),
    None,
    object(),
    [1.0],
    np.array([1.0, 2.0]),
    np.float32(np.nan),
)
GOOD_SCALARS = (1e-300, 5e-324, 1e300, 1e150, 1e-150, 1e-9, 0.1, 1.0, 3.0, 30.0, 1e6)


def real(lo: float = -10.0, hi: float = 10.0) -> st.SearchStrategy[float]:
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


def element() -> st.SearchStrategy[float]:
    return st.one_of(real(), real(), real(), st.sampled_from(SPECIAL))


def corrupt(a: np.ndarray, how: str) -> Any:
    """The array ``a`` in a careless container or dtype."""
    if how == "list":
        return a.tolist()
    if how == "complex":
        return a.astype(complex) + 1j
    if how == "complex0":
        return a.astype(complex)
    if how == "bool":
        return a != 0
    if how == "str":
        return a.astype(str)
    if how == "object":
        out = a.astype(object)
        if out.size:
            out.flat[0] = None
        return out
    if how == "int":
        return np.round(np.nan_to_num(a, posinf=0, neginf=0) % 1000).astype(np.int64)
    if how == "float32":
        with np.errstate(over="ignore"):
            return a.astype(np.float32)
    if how == "ragged":
        return [[1.0], [1.0, 2.0]] if a.ndim else [[1.0, 2.0], [3.0]]
    return a


DTYPES = ("float", "float", "float", "float", "list", "complex", "complex0", "bool", "str")
DTYPES += ("object", "int", "float32", "ragged")


@st.composite
def arrays(draw: st.DrawFn, shape: tuple[int, ...], p_special: float = 0.1) -> np.ndarray:
    """Float arrays of ``shape``: mostly moderate values, some special ones."""
    n = int(np.prod(shape))
    if draw(st.floats(0, 1)) < p_special:
        vals = draw(st.lists(element(), min_size=n, max_size=n))
    else:
        vals = draw(st.lists(real(), min_size=n, max_size=n))
    return np.array(vals, dtype=float).reshape(shape)


@st.composite
def spd(draw: st.DrawFn, D: int) -> np.ndarray:
    """A covariance: SPD of various scales, or singular, near-singular, negative, asymmetric."""
    kind = draw(
        st.sampled_from(
            ("spd", "spd", "spd", "tiny", "huge", "singular", "near", "neg", "asym", "diag")
        )
    )
    A = draw(arrays((D, D), p_special=0.0))
    if kind == "singular":
        v = A[:, :1]
        return v @ v.T  # rank one (zero when v is zero)
    if kind == "near":
        v = A[:, :1]
        return v @ v.T + 1e-15 * np.eye(D)
    if kind == "neg":
        return -(A @ A.T) - np.eye(D)
    if kind == "asym":
        return A @ A.T + np.eye(D) + np.triu(np.ones((D, D)), 1)
    if kind == "diag":
        return np.diag(draw(st.lists(element(), min_size=D, max_size=D)))
    S = A @ A.T / max(D, 1) + 0.1 * np.eye(D)
    scale = {"spd": 1e-2, "tiny": 1e-300, "huge": 1e300}[kind]
    return S * scale


# --------------------------------------------------------------------------- helpers
def smooth_reference(n: int, I: int, D: int, seed: int) -> ReferenceTrajectory:
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 1.0, n)
    s = t[:, None] if I == 1 else np.stack([np.cos(2 * t + k) * (k + 1) for k in range(I)], 1)
    mu = np.stack([np.sin(3 * t + k) for k in range(D)], 1) + 0.1 * rng.standard_normal((n, D))
    L = 0.3 * rng.standard_normal((n, D, D))
    sig = 1e-2 * (L @ np.swapaxes(L, 1, 2) + np.eye(D))
    return ReferenceTrajectory(s, mu, 0.5 * (sig + np.swapaxes(sig, 1, 2)))


#: The reference of the single-model properties (8 points, time input, 2-D output) and queries
#: on it, between its points and beyond both ends.
REF = smooth_reference(8, 1, 2, seed=1)
QUERY = np.array([-0.5, 0.0, 0.13, 0.5, 0.77, 1.0, 1.6])[:, None]


def quiet(fn: Callable[[], Any]) -> Any:
    """The independent reference under ``errstate``: its own overflow (distances squared to inf,
    kernel 0) is the same rounding as the library's, not a library warning."""
    with np.errstate(over="ignore", under="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return fn()


def check_against_direct(
    pred: tuple[np.ndarray, np.ndarray],
    s: np.ndarray,
    mu: np.ndarray,
    sigma: np.ndarray,
    query: np.ndarray,
    p: Params,
) -> bool:
    """Assert ``pred`` is finite and agrees with the direct solve on ``(s, mu, sigma)``.

    Returns False (and checks only finiteness and symmetry) when the direct solve itself cannot
    factor the matrix in double precision: then no reference answer exists.
    """
    mean, cov = pred
    assert np.all(np.isfinite(mean)) and np.all(np.isfinite(cov)), "non-finite prediction"
    np.testing.assert_allclose(cov, np.swapaxes(cov, 1, 2), rtol=0, atol=1e-12 * p.alpha)
    try:
        direct = quiet(lambda: direct_predict(s, mu, sigma, query, p))
        floor = quiet(lambda: order_floor(s, mu, sigma, query, p, np.random.default_rng(0)))
    except (np.linalg.LinAlgError, ValueError):
        UNVERIFIED["single"] += 1
        return False
    if not (np.all(np.isfinite(direct[0])) and np.all(np.isfinite(direct[1]))):
        UNVERIFIED["single"] += 1
        return False
    c = compare(pred, direct, floor, p.alpha)
    assert c.ok, str(c)
    UNVERIFIED["verified"] += 1
    return True


def snapshot(model: Any, query: np.ndarray) -> tuple[Any, ...]:
    mean, cov = model.predict(query)
    vias = {k: (v.s.tolist(), v.mu.tolist(), v.sigma.tolist()) for k, v in model.via_points.items()}
    n = getattr(model, "n_points", None)
    return vias, n, mean, cov


def assert_unchanged(before: tuple[Any, ...], after: tuple[Any, ...], alpha: float) -> None:
    """A rejected call left the model as it was: same points, same predictions (bit-exact in
    every case these properties draw; 1e-11 relative allows a restore by refit, which rounds
    differently from the incremental state it replaces)."""
    assert before[0] == after[0], "the desired points changed after a rejected call"
    assert before[1] == after[1], "the number of points changed after a rejected call"
    scale = max(1.0, float(np.max(np.abs(before[2]))))
    np.testing.assert_allclose(after[2], before[2], rtol=0, atol=1e-11 * scale)
    np.testing.assert_allclose(after[3], before[3], rtol=0, atol=1e-11 * alpha)


# --------------------------------------------------------------------------- ReferenceTrajectory
@st.composite
def reference_args(draw: st.DrawFn) -> tuple[Any, Any, Any]:
    """Arguments of ReferenceTrajectory: half of them valid (values of any scale), the others
    with one problem (shape, special values, dtype, covariance)."""
    N = draw(st.integers(1, 6))
    I = draw(st.integers(1, 3))
    D = draw(st.integers(1, 3))
    scale = draw(st.sampled_from([1.0, 1.0, 1e300, 1e-300, 1e150, 0.0]))
    s = draw(arrays((N, I), p_special=0.0)) * scale
    mu = draw(arrays((N, D), p_special=0.0)) * draw(st.sampled_from([1.0, 1e300, 1e-300]))
    sigma = np.stack([draw(spd(D)) for _ in range(N)])
    if I == 1 and draw(st.booleans()):
        s = s[:, 0]
    args: list[Any] = [s, mu, sigma]
    problem = draw(st.sampled_from(["none", "shape", "special", "dtype", "empty"]))
    which = draw(st.integers(0, 2))
    if problem == "shape":
        shapes = [[(N, I + 1), (), (N, I, 1), (N + 1, I)], [(N + 1, D), (N, D, 1)]]
        shapes.append([(N, D), (N,), (N, D + 1, D + 1), (D, D), (N + 1, D, D)])
        args[which] = draw(arrays(draw(st.sampled_from(shapes[which]))))
    elif problem == "special":
        a = np.array(args[which], dtype=float)
        a.flat[draw(st.integers(0, a.size - 1))] = draw(st.sampled_from([np.nan, np.inf, -np.inf]))
        args[which] = a
    elif problem == "dtype":
        args[which] = corrupt(np.asarray(args[which]), draw(st.sampled_from(DTYPES)))
    elif problem == "empty":
        args = [np.zeros((0, I)), np.zeros((0, D)), np.zeros((0, D, D))]
    return args[0], args[1], args[2]


@hsettings("reference")
@given(reference_args())
def test_reference_trajectory_constructor(args: tuple[Any, Any, Any]) -> None:
    s, mu, sigma = args
    rejected, r = outcome(("s", "mu", "sigma"), ReferenceTrajectory, s, mu, sigma)
    count("ReferenceTrajectory", rejected and r)
    if rejected:
        return
    assert r.n_points >= 1
    for a in (r.s, r.mu, r.sigma):
        assert a.dtype == np.float64 and np.all(np.isfinite(a)) and not a.flags.writeable
    assert r.s.shape == (r.n_points, r.input_dim)
    assert r.mu.shape == (r.n_points, r.output_dim)
    assert r.sigma.shape == (r.n_points, r.output_dim, r.output_dim)
    # the values are the caller's, unchanged (no silent cast of complex, bool or strings)
    np.testing.assert_array_equal(r.s.reshape(-1), np.asarray(s, dtype=float).reshape(-1))
    np.testing.assert_array_equal(r.mu.reshape(-1), np.asarray(mu, dtype=float).reshape(-1))
    for a in (s, mu, sigma):
        assert np.asarray(a).dtype.kind in "iuf", (
            f"accepted an array of dtype {np.asarray(a).dtype}"
        )
    for S in r.sigma:
        scale = np.max(np.abs(S))
        np.linalg.cholesky(S / scale)


@hsettings("subset")
@given(
    index=st.one_of(
        st.lists(st.integers(-12, 12), max_size=6),
        st.lists(st.booleans(), min_size=8, max_size=8),
        st.sampled_from([[0.5], ["a"], [[1, 2]], [[1], [1, 2]], [True, False], None, "0"]),
    )
)
def test_reference_subset(index: Any) -> None:
    rejected, r = outcome(("index", "s"), REF.subset, index)
    count("ReferenceTrajectory.subset", rejected and r)
    if rejected:
        return
    idx = np.arange(REF.n_points)[np.asarray(index)]
    np.testing.assert_array_equal(r.s, REF.s[idx])
    np.testing.assert_array_equal(r.mu, REF.mu[idx])
    np.testing.assert_array_equal(r.sigma, REF.sigma[idx])


# --------------------------------------------------------------------------- from_demos
DEMO_PROBLEMS = (
    *("none",) * 6,
    "no_demos",
    "short",
    "scale",
    "special",
    "dtype",
    "container",
    "n_points",
    "n_components",
    "reg_covar",
    "s_query",
    "mismatch",
)


@st.composite
def demos_args(draw: st.DrawFn) -> dict[str, Any]:
    """Arguments of from_demos: valid demos of any scale (1e-300 ... 1e150, constant inputs or
    outputs), or demos with one problem."""
    H = draw(st.integers(1, 3))
    I = draw(st.integers(1, 2))
    D = draw(st.integers(1, 2))
    problem = draw(st.sampled_from(DEMO_PROBLEMS))
    s_scale = draw(st.sampled_from([1.0, 1.0, 1e-300, 1e150, 1e-150, 0.0, -1.0, 1e10]))
    x_scale = draw(st.sampled_from([1.0, 1.0, 1e-300, 1e150, 0.0, 1e-9]))
    if problem == "scale":
        s_scale, x_scale = draw(st.sampled_from([(1e300, 1.0), (1.0, 1e300), (1.0, -1e200)]))
    inputs, outputs = [], []
    for h in range(H):
        T = draw(st.sampled_from([2, 3, 8, 15]))
        if problem == "short" and h == 0:
            T = draw(st.sampled_from([0, 1]))
        t = np.linspace(0.0, 1.0, T)
        s = t[:, None] if I == 1 else np.stack([t, t**2], 1)
        x = np.stack([np.sin(3 * t + k + h) for k in range(D)], 1)
        inputs.append(s * s_scale)
        outputs.append(x * x_scale)
    if problem == "special":
        x = outputs[-1].copy()
        x.flat[draw(st.integers(0, x.size - 1))] = draw(st.sampled_from([np.nan, np.inf, -np.inf]))
        outputs[-1] = x
    elif problem == "dtype":
        k = draw(st.integers(0, H - 1))
        inputs[k] = corrupt(np.asarray(inputs[k]), draw(st.sampled_from(DTYPES)))
    elif problem == "mismatch":
        outputs[-1] = draw(st.sampled_from([outputs[-1][:-1], np.zeros((len(outputs[-1]), D + 1))]))
    kw: dict[str, Any] = {"inputs": inputs, "outputs": outputs, "n_points": 12, "n_components": 2}
    if problem == "no_demos":
        kw.update(inputs=[], outputs=[])
    elif problem == "container":
        kind = draw(st.sampled_from(["tuple", "int", "str", "gen", "ndarray", "fewer"]))
        if kind == "tuple":
            kw.update(inputs=tuple(inputs), outputs=tuple(outputs))
        elif kind == "int":
            kw.update(inputs=3, outputs=3)
        elif kind == "str":
            kw.update(inputs="abc", outputs="abc")
        elif kind == "gen":
            kw.update(inputs=(a for a in inputs), outputs=(b for b in outputs))
        elif kind == "fewer":
            kw.update(outputs=outputs[:-1])
        elif len({np.shape(a) for a in inputs}) == 1:
            kw.update(inputs=np.array(inputs), outputs=np.array(outputs))
    elif problem == "n_points":
        kw["n_points"] = draw(st.sampled_from([2, 1, 0, -3, 2.5, "10", True, 10**12, None]))
    elif problem == "n_components":
        kw["n_components"] = draw(st.sampled_from([1, 50, 0, -1, 1.5, True, "2", None]))
    elif problem == "reg_covar":
        kw["reg_covar"] = draw(st.sampled_from([0.0, 1e-300, 10.0, -1.0, np.nan, np.inf, "a"]))
    elif problem == "s_query":
        kw["s_query"] = draw(
            st.sampled_from([[0.5], [1e300], [np.nan], [1e10, -1e10], [[0.5, 0.5]], [], "x"])
        )
    return kw


@hsettings("from_demos")
@given(demos_args())
def test_from_demos(kw: dict[str, Any]) -> None:
    names = ("inputs", "outputs", "n_points", "n_components", "reg_covar", "s_query", "demo")
    rejected, r = outcome(names, ReferenceTrajectory.from_demos, **kw)
    count("ReferenceTrajectory.from_demos", rejected and r)
    if rejected:
        return
    assert isinstance(r, ReferenceTrajectory)
    for a in (r.s, r.mu, r.sigma):
        assert np.all(np.isfinite(a))
    ins = [np.asarray(a, dtype=float).reshape(len(a), -1) for a in kw["inputs"]]
    outs = np.concatenate([np.asarray(b, dtype=float).reshape(len(b), -1) for b in kw["outputs"]])
    if "s_query" not in kw:
        assert r.n_points == kw["n_points"]
        if r.input_dim == 1:  # evenly spaced over the demonstrated range
            S = np.concatenate(ins)
            grid = np.linspace(S.min(), S.max(), kw["n_points"])[:, None]
            np.testing.assert_allclose(r.s, grid, rtol=1e-12, atol=0)
    # the GMR mean stays near the demonstrations (a sanity bound, not an accuracy check)
    lo, hi = outs.min(axis=0), outs.max(axis=0)
    span = np.maximum(hi - lo, np.maximum(np.abs(lo), np.abs(hi)))
    assert np.all(r.mu >= lo - 3 * span) and np.all(r.mu <= hi + 3 * span)
    for S in r.sigma:
        np.linalg.cholesky(S / np.max(np.abs(S)))


# --------------------------------------------------------------------------- hyperparameters
HYPER = ("kh", "lambda_mean", "lambda_cov", "alpha", "zeta")
INSTANT_EXTRA = ("check_every", "max_residual_growth", "residual_floor", "max_rank")


@st.composite
def hyper_args(draw: st.DrawFn) -> tuple[type, dict[str, Any]]:
    """Constructor arguments: all valid (of any scale), or one of them bad."""
    cls = draw(st.sampled_from([KMP, InstantKMP]))
    good = st.one_of(real(0.01, 50), real(0.01, 50), st.sampled_from(GOOD_SCALARS))
    kw: dict[str, Any] = {name: draw(good) for name in HYPER}
    for name in ("lambda_cov", "zeta"):
        if draw(st.booleans()):
            kw[name] = None
    extra = INSTANT_EXTRA if cls is InstantKMP else ()
    bad = draw(st.sampled_from((*(None,) * 6, *HYPER, *extra)))
    if bad in INSTANT_EXTRA:
        kw[bad] = draw(st.sampled_from([0, -1, 1.5, True, np.nan, 0.0, "2", None]))
    elif bad is not None:
        kw[bad] = draw(st.sampled_from(BAD_SCALARS))
    elif cls is InstantKMP and draw(st.booleans()):
        kw.update(check_every=1, max_rank=draw(st.sampled_from([0, 1, 4])))
    return cls, kw


@hsettings("hyper")
@given(hyper_args())
def test_hyperparameters(args: tuple[type, dict[str, Any]]) -> None:
    cls, kw = args
    rejected, model = outcome((*HYPER, *INSTANT_EXTRA, "K"), cls, REF, **kw)
    count("KMP/InstantKMP hyperparameters", rejected and model)
    if rejected:
        return
    for name in HYPER:
        v = kw[name]
        if v is not None:
            assert isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0, (name, v)
    p = Params(float(kw["kh"]), float(kw["lambda_mean"]), kw["lambda_cov"], float(kw["alpha"]))
    pred = model.predict(QUERY)
    check_against_direct(pred, REF.s, REF.mu, REF.sigma, QUERY, p)
    np.testing.assert_array_equal(model.predict_mean(QUERY), pred[0])
    # clone with a bad or unknown parameter: a named ValueError, the original untouched
    name = "bogus" if len(kw) % 2 else ("kh", "lambda_mean", "alpha")[len(str(kw)) % 3]
    rejected, _ = outcome((name,), model.clone, **{name: -1.0})
    assert rejected
    np.testing.assert_array_equal(model.predict(QUERY)[0], pred[0])
    # a point on the data and one far away: still the direct solve (or a rejection that names
    # the ill-conditioned matrix, leaving the model unchanged)
    for s_bar, mu_bar, sigma_bar in ((REF.s[3], [0.5, -0.5], None), (1e3, [1.0, 1.0], 1e-3)):
        before = snapshot(model, QUERY)
        rejected, _ = outcome(("K",), model.add_via_point, s_bar, mu_bar, sigma_bar)
        if rejected:
            assert_unchanged(before, snapshot(model, QUERY), p.alpha)
        cur = model.active_set()
        check_against_direct(model.predict(QUERY), cur.s, cur.mu, cur.sigma, QUERY, p)


# --------------------------------------------------------------------------- via-point operations
def point_input(draw: st.DrawFn, ref: ReferenceTrajectory, vias: list[np.ndarray]) -> Any:
    """An input for a desired point: on the reference, between, at an earlier desired point's
    input (several points at the same input), far outside, huge, NaN/inf, misshapen, mistyped."""
    I = ref.input_dim
    kind = draw(
        st.sampled_from(
            [
                "on_ref",
                "between",
                "same_via",
                "same_via",
                "far",
                "huge",
                "special",
                "shape",
                "dtype",
            ]
        )
    )
    if kind == "on_ref":
        return ref.s[draw(st.integers(0, ref.n_points - 1))].copy()
    if kind == "between":
        i = draw(st.integers(0, ref.n_points - 2))
        f = draw(st.floats(0.05, 0.95))
        return ref.s[i] + f * (ref.s[i + 1] - ref.s[i])
    if kind == "same_via" and vias:
        return vias[draw(st.integers(0, len(vias) - 1))].copy()
    if kind in ("far", "same_via"):
        return ref.s[-1] + draw(st.sampled_from([3.0, 10.0, 1e3, -1e5]))
    if kind == "huge":
        return np.full(I, draw(st.sampled_from([1e300, -1e300, 1e150, 1e200, 1e-300])))
    if kind == "special":
        return np.full(I, draw(st.sampled_from([np.nan, np.inf, -np.inf])))
    if kind == "shape":
        return draw(st.sampled_from([np.zeros(I + 1), np.zeros((2, I)), np.zeros((1, 1, I)), []]))
    return corrupt(ref.s[0].copy(), draw(st.sampled_from(DTYPES)))


def point_mean(draw: st.DrawFn, D: int) -> Any:
    kind = draw(st.sampled_from(["ok", "ok", "ok", "huge", "special", "shape", "dtype"]))
    if kind == "ok":
        return draw(arrays((D,), p_special=0.0))
    if kind == "huge":
        return np.full(D, draw(st.sampled_from([1e300, -1e150, 1e100, 1e-300])))
    if kind == "special":
        return draw(arrays((D,), p_special=1.0))
    if kind == "shape":
        return draw(
            st.sampled_from([np.zeros(D + 1), np.zeros((D, 1, 2)), [], [[1.0], [1.0, 2.0]]])
        )
    return corrupt(np.ones(D), draw(st.sampled_from(DTYPES)))


def point_sigma(draw: st.DrawFn, D: int) -> Any:
    kind = draw(st.sampled_from(["none", "none", "matrix", "matrix", "scalar", "shape", "dtype"]))
    if kind == "none":
        return None
    if kind == "matrix":
        return draw(spd(D))
    if kind == "scalar":
        return draw(st.sampled_from((*GOOD_SCALARS, *BAD_SCALARS)))
    if kind == "shape":
        return draw(st.sampled_from([np.eye(D + 1), np.ones((1, D, D)), np.ones(D) * 1e-3]))
    return corrupt(np.eye(D) * 1e-3, draw(st.sampled_from(DTYPES)))


BAD_IDS = (-1, 10**6, True, False, "0", 0.0, None, 1.5, np.int64(10**6), [0])


@st.composite
def operations(draw: st.DrawFn, ref: ReferenceTrajectory) -> list[tuple[str, Any]]:
    """1-8 operations: add (any point), add several (``add_via_points``: 2-3 points as a list or
    stacked, one covariance for all or one each), move / remove (an earlier add, by its
    position), an unknown id, a query (valid or not)."""
    ops: list[tuple[str, Any]] = []
    vias: list[np.ndarray] = []
    n_adds = 0
    D = ref.output_dim

    def good(s: Any) -> bool:
        return isinstance(s, np.ndarray) and s.dtype == float and s.shape == (ref.input_dim,)

    for _ in range(draw(st.integers(1, 8))):
        kind = draw(
            st.sampled_from(
                [
                    *("add", "add", "add", "add_many"),
                    *("move", "remove", "remove_many", "bad_id", "predict"),
                ]
            )
        )
        if kind == "add":
            s = point_input(draw, ref, vias)
            if good(s):
                vias.append(s)
            ops.append(("add", (s, point_mean(draw, D), point_sigma(draw, D))))
            n_adds += 1
        elif kind == "add_many":
            k = draw(st.integers(2, 3))
            S, M = [], []
            for _ in range(k):
                s = point_input(draw, ref, vias)
                if good(s):
                    vias.append(s)
                S.append(s)
                M.append(point_mean(draw, D))
            sig: Any = point_sigma(draw, D)
            if draw(st.booleans()):  # one covariance each (a list: possibly ragged, hostile)
                sig = [point_sigma(draw, D) for _ in range(k)]
            if draw(st.booleans()) and all(good(s) for s in S):
                S = np.stack(S)
            ops.append(("add_many", (S, M, sig)))
            n_adds += k
        elif kind == "remove_many" and n_adds >= 2:
            # live points by position (possibly the same twice), sometimes with a careless id
            unique = draw(st.sampled_from([True, True, False]))
            which = draw(
                st.lists(st.integers(0, n_adds - 1), min_size=2, max_size=3, unique=unique)
            )
            extra = draw(st.sampled_from([*(None,) * len(BAD_IDS), *BAD_IDS]))
            ops.append(("remove_many", (which, extra)))
        elif kind in ("move", "remove") and n_adds:
            which = draw(st.integers(0, n_adds - 1))
            arg = point_mean(draw, ref.output_dim) if kind == "move" else None
            ops.append((kind, (which, arg)))
        elif kind == "bad_id":
            ops.append(
                (draw(st.sampled_from(["move_bad", "remove_bad"])), draw(st.sampled_from(BAD_IDS)))
            )
        else:
            q = draw(
                st.sampled_from(
                    ["ok", [[1e300]], [np.nan], np.zeros((0, 1)), "x", [1 + 1j], [[0.5, 0.5]]]
                )
            )
            ops.append(("predict", q))
    return ops


Verify = Callable[[Any, np.ndarray, "tuple[np.ndarray, np.ndarray]"], None]


def verify_single(p: Params) -> Verify:
    """Check a KMP / InstantKMP prediction against the direct solve on its active set."""

    def verify(model: Any, query: np.ndarray, pred: tuple[np.ndarray, np.ndarray]) -> None:
        cur = model.active_set()
        check_against_direct(pred, cur.s, cur.mu, cur.sigma, query, p)

    return verify


def verify_mixture(p: Params) -> Verify:
    """Check a MixtureKMP prediction: finite and equal to eq. (17) over direct solves of the
    local sets (where those solves and their product are finite)."""

    def verify(model: Any, query: np.ndarray, pred: tuple[np.ndarray, np.ndarray]) -> None:
        mean, cov = pred
        assert np.all(np.isfinite(mean)) and np.all(np.isfinite(cov)), "non-finite prediction"
        sets = [m.active_set() for m in model.models]
        try:
            local = [quiet(lambda c=c: direct_predict(c.s, c.mu, c.sigma, query, p)) for c in sets]
            gm, gc = quiet(lambda: gaussian_product([m for m, _ in local], [c for _, c in local]))
        except (np.linalg.LinAlgError, ValueError):
            UNVERIFIED["mixture"] += 1
            return
        if not (np.all(np.isfinite(gm)) and np.all(np.isfinite(gc))):
            UNVERIFIED["mixture"] += 1
            return
        scale = max(1.0, float(np.max(np.abs(gm))))
        np.testing.assert_allclose(mean, gm, rtol=0, atol=1e-6 * scale)
        np.testing.assert_allclose(cov, gc, rtol=0, atol=1e-6 * p.alpha)
        UNVERIFIED["verified"] += 1

    return verify


def run_operations(
    model: Any,
    ops: list[tuple[str, Any]],
    key: str,
    query: np.ndarray,
    verify: Verify,
    alpha: float = 1.0,
    track_eq5: bool = True,
) -> None:
    """Apply ``ops`` to ``model``. After each: a rejection leaves the model unchanged; the ids
    are the accepted adds minus the removes; the prediction passes ``verify``; and (for single
    models, while the rule's outcome is unambiguous) the active set is that of eq. (5)."""
    ref = model.ref
    eq5 = Eq5Model(ref.s, ref.mu, ref.sigma, zeta=model.zeta) if track_eq5 else None
    live: list[int] = []  # library ids of the accepted, not yet removed, points
    added: list[int | None] = []  # per added point: its id, or None when it was rejected

    def accepted(vid: int) -> None:
        nonlocal eq5
        added.append(vid)
        live.append(vid)
        if eq5 is not None:
            pt = model.via_points[vid]
            try:
                quiet(partial(eq5.add, vid, pt.s, pt.mu, pt.sigma))
            except Ambiguous:
                eq5 = None

    for kind, arg in ops:
        before = snapshot(model, query)
        if kind == "add":
            names = ("s_bar", "mu_bar", "sigma_bar", "K", "Schur", "overflow")
            rejected, res = outcome(names, model.add_via_point, *arg)
            if rejected:
                added.append(None)
            else:
                accepted(res)
        elif kind == "add_many":
            names = ("s_bars", "mu_bars", "sigma_bars", "K", "Schur", "overflow")
            rejected, res = outcome(names, model.add_via_points, *arg)
            k = len(arg[1])
            if rejected:
                added.extend([None] * k)
            else:
                assert len(res) == k and res == sorted(res), res
                for vid in res:
                    accepted(vid)
        elif kind == "remove_many":
            which, extra = arg
            # live points by position (repeats possible); with none left, an id never given
            vids: list[Any] = [live[w % len(live)] if live else -1 for w in which]
            if extra is not None:
                vids.append(extra)
            rejected, res = outcome(("id", "vids", "K", "Schur"), model.remove_via_points, vids)
            if not rejected:
                for vid in vids:
                    live.remove(vid)
                    if eq5 is not None:
                        eq5.remove(vid)
        elif kind in ("move", "remove"):
            which, mu = arg
            vid = added[which] if which < len(added) else None
            if vid is None or vid not in live:
                continue
            if kind == "move":
                rejected, res = outcome(("mu_bar", "overflow", "K"), model.move_via_point, vid, mu)
                if not rejected and eq5 is not None:
                    eq5.move(vid, np.asarray(mu, dtype=float).reshape(-1))
            else:
                rejected, res = outcome(("K", "Schur"), model.remove_via_point, vid)
                if not rejected:
                    live.remove(vid)
                    if eq5 is not None:
                        eq5.remove(vid)
        elif kind in ("move_bad", "remove_bad"):
            if kind == "move_bad":
                rejected, res = outcome(
                    ("id",), model.move_via_point, arg, np.zeros(ref.output_dim)
                )
            else:
                rejected, res = outcome(("id",), model.remove_via_point, arg)
            assert rejected, f"{kind} accepted the unknown id {arg!r}"
        else:
            q = query if isinstance(arg, str) and arg == "ok" else arg
            rejected, res = outcome(("s", "overflow"), model.predict, q)
            if not rejected:
                verify(model, np.asarray(q, dtype=float).reshape(-1, ref.input_dim), res)
        count(key, rejected and res)
        after = snapshot(model, query)
        if rejected:
            assert_unchanged(before, after, alpha)
        assert sorted(model.via_points) == sorted(live)
        if eq5 is not None:
            cur = model.active_set()
            np.testing.assert_array_equal(
                sorted_rows(cur.s, cur.mu, cur.sigma), sorted_rows(*eq5.active())
            )
        verify(model, query, (after[2], after[3]))


MODELS: dict[str, Callable[..., Any]] = {
    "KMP": KMP,
    "InstantKMP": InstantKMP,
    "InstantKMP(check_every=1, max_rank=2)": partial(InstantKMP, check_every=1, max_rank=2),
}


def ops_query(ref: ReferenceTrajectory) -> np.ndarray:
    return np.concatenate([ref.s[[0, -1]], ref.s[[0, -1]] + 0.3, ref.s[1:2] - 2.0, ref.s[2:3]])


@hsettings("ops")
@given(
    model_key=st.sampled_from(sorted(MODELS)),
    shape=st.sampled_from([(6, 1, 1), (8, 1, 2), (6, 2, 2), (5, 1, 3)]),
    kh=st.sampled_from([2.0, 20.0, 200.0]),
    zeta=st.sampled_from([None, None, 1e-12, 0.3]),
    data=st.data(),
)
def test_via_point_operations(
    model_key: str, shape: tuple[int, int, int], kh: float, zeta: Any, data: st.DataObject
) -> None:
    N, I, D = shape
    ref = smooth_reference(N, I, D, seed=N + I + D)
    model = MODELS[model_key](ref, kh=kh, zeta=zeta)
    ops = data.draw(operations(ref))
    key = f"{model_key} add/move/remove/predict"
    run_operations(model, ops, key, ops_query(ref), verify_single(Params(kh)))


# --------------------------------------------------------------------------- predict queries
@st.composite
def query_args(draw: st.DrawFn) -> Any:
    Q = draw(st.integers(0, 5))
    shape = draw(st.sampled_from([(Q, 1), (Q,), (), (Q, 2), (Q, 1, 1)]))
    q = draw(arrays(shape, p_special=0.3))
    return corrupt(q, draw(st.sampled_from(DTYPES)))


@hsettings("queries")
@given(q=query_args(), cls=st.sampled_from([KMP, InstantKMP]))
def test_predict_queries(q: Any, cls: type) -> None:
    model = cls(REF, kh=30.0)
    model.add_via_point(0.5, [1.0, -1.0])
    before = snapshot(model, QUERY)
    rejected, pred = outcome(("s",), model.predict, q)
    rejected_mean, mean = outcome(("s",), model.predict_mean, q)
    count("predict/predict_mean queries", rejected and pred)
    assert rejected == rejected_mean
    assert_unchanged(before, snapshot(model, QUERY), 1.0)
    if rejected:
        return
    qa = np.asarray(q, dtype=float).reshape(-1, 1)
    cur = model.active_set()
    assert pred[0].shape == (qa.shape[0], 2) and pred[1].shape == (qa.shape[0], 2, 2)
    check_against_direct(pred, cur.s, cur.mu, cur.sigma, qa, Params(30.0))
    np.testing.assert_array_equal(mean, pred[0])


# --------------------------------------------------------------------------- MixtureKMP
@hsettings("mixture")
@given(
    n_models=st.sampled_from([1, 2, 3, 8, 0, -1, 9, 1.5, True, "2", None, np.int64(2)]),
    local=st.sampled_from(["instant", "batch"]),
    division=st.sampled_from(["uniform", "random"]),
    parallel=st.sampled_from([False, False, True]),
    data=st.data(),
)
def test_mixture(
    n_models: Any, local: str, division: str, parallel: bool, data: st.DataObject
) -> None:
    rejected, model = outcome(
        ("n_models",), MixtureKMP, REF, n_models, division, parallel, local, 0, kh=30.0
    )
    count("MixtureKMP n_models", rejected and model)
    if rejected:
        return
    try:
        assert isinstance(n_models, (int, np.integer)) and not isinstance(n_models, bool)
        assert 1 <= n_models <= REF.n_points
        ops = data.draw(operations(REF))
        key = "MixtureKMP add/move/remove/predict"
        run_operations(model, ops, key, QUERY, verify_mixture(Params(30.0)), track_eq5=False)
    finally:
        model.close()


# --------------------------------------------------------------------------- load_demos
VALID = Demos(
    inputs=[np.linspace(0, 1, 5)[:, None], np.linspace(0, 1, 4)[:, None]],
    outputs=[np.arange(10.0).reshape(5, 2), np.arange(8.0).reshape(4, 2) - 3.0],
    name="valid",
)
VALID_BYTES = {fmt: dump_demos(VALID, fmt) for fmt in ("csv", "npz", "json")}
VALID_BYTES["npy"] = dump_demos(
    Demos(inputs=[x[:4] for x in VALID.inputs], outputs=[y[:4] for y in VALID.outputs]), "npy"
)


def check_loaded(load: Callable[[], Any], label: str) -> ValueError | None:
    """A load ends in a ValueError naming the file (or the bad argument), returned, or in valid
    demos (None is returned)."""
    rejected, demos = outcome((label, "format", "max_bytes", "input_dim"), load)
    if rejected:
        msg = str(demos)
        assert len(msg) < 2000, "an error message that dumps the file"
        return demos
    assert isinstance(demos, Demos)
    assert len(demos.inputs) == len(demos.outputs) >= 1
    for x, y in zip(demos.inputs, demos.outputs, strict=True):
        assert x.dtype == np.float64 and y.dtype == np.float64
        assert x.ndim == 2 and y.ndim == 2 and x.shape[0] == y.shape[0] >= 2
        assert np.all(np.isfinite(x)) and np.all(np.isfinite(y))
        assert x.shape[1] == demos.inputs[0].shape[1] and y.shape[1] == demos.outputs[0].shape[1]
    return None


@st.composite
def numeric_file(draw: st.DrawFn) -> tuple[str, bytes]:
    """A CSV or JSON file of random numbers: often valid (values of any magnitude), sometimes
    with NaN/inf, a demo shorter than 2 samples, a short row or no demos."""
    H = draw(st.integers(1, 3)) if draw(st.integers(0, 9)) else 0
    F = draw(st.integers(2, 4))
    scale = draw(st.sampled_from([1.0, 1.0, 1e300, 1e-300, 1e150, 5e-324]))
    bad = draw(st.sampled_from([None, None, None, None, "special", "short", "row"]))
    demos = []
    for h in range(H):
        T = 1 if bad == "short" and h == 0 else draw(st.integers(2, 5))
        demos.append([[draw(real()) * scale for _ in range(F)] for _ in range(T)])
    if demos and bad == "special":
        demos[-1][-1][-1] = draw(st.sampled_from([np.nan, np.inf, -np.inf]))
    if demos and bad == "row":
        demos[0][0] = demos[0][0][:-1]
    if draw(st.booleans()):
        lines = ["demo," + ",".join(f"c{k}" for k in range(F))]
        lines += [
            f"{h}," + ",".join(repr(v) for v in row) for h, d in enumerate(demos) for row in d
        ]
        return "csv", "\n".join(lines).encode()
    doc = {
        "inputs": [[row[:1] for row in d] for d in demos],
        "outputs": [[row[1:] for row in d] for d in demos],
    }
    return "json", json.dumps(doc).encode()


@hsettings("numeric")
@given(f=numeric_file(), named=st.booleans())
def test_load_demos_numeric_files(f: tuple[str, bytes], named: bool) -> None:
    fmt, data = f
    label = f"n.{fmt}" if named else "<bytes>"
    rejected = check_loaded(partial(load_demos, data, filename=label if named else None), label)
    count("load_demos numeric CSV/JSON", rejected)
    if not rejected:  # the numbers are the file's, exactly
        demos = load_demos(data, filename=label if named else None)
        if fmt == "json":
            doc = json.loads(data)
            np.testing.assert_array_equal(
                np.concatenate(demos.outputs), np.concatenate(doc["outputs"])
            )


@hsettings("bytes")
@given(
    data=st.one_of(
        st.binary(max_size=600),
        st.sampled_from(
            [b"\x93NUMPY", b"PK\x03\x04", b"{", b"[]", b"demo,t,x\n", b"\xff\xfe", b"   \n"]
        ).flatmap(lambda head: st.binary(max_size=200).map(lambda tail: head + tail)),
        st.text(max_size=300).map(lambda t: t.encode("utf-8", "surrogatepass")),
    ),
    filename=st.sampled_from([None, None, "a.csv", "a.npy", "a.npz", "a.json", "a.txt", ""]),
    fmt=st.sampled_from([None, None, None, "csv", "npy", "npz", "json", "CSV", ".json", "xml", 3]),
    input_dim=st.sampled_from([*(None,) * 10, 1, 2, 0, -1, True, 1.5, "1"]),
)
def test_load_demos_random_bytes(data: bytes, filename: Any, fmt: Any, input_dim: Any) -> None:
    rejected = check_loaded(
        lambda: load_demos(data, fmt, filename=filename, input_dim=input_dim, max_bytes=4096),
        filename or "<bytes>",
    )
    count("load_demos random bytes", rejected)


@st.composite
def mutated_file(draw: st.DrawFn) -> tuple[str, bytes]:
    fmt = draw(st.sampled_from(sorted(VALID_BYTES)))
    b = bytearray(VALID_BYTES[fmt])
    if fmt == "npz" and draw(st.booleans()):
        # rebuild the archive around one hostile member: the container stays a valid ZIP
        out = io.BytesIO()
        with zipfile.ZipFile(out, "w") as zf:
            name = draw(st.sampled_from(["demo_0.npy", "demo_1.npy", "input_dim.npy", "x.npy"]))
            zf.writestr("demo_0.npy", io.BytesIO(VALID_BYTES["npy"]).getvalue())
            member = draw(st.sampled_from(["npy", "pickle", "obj", "bool", "junk", "big"]))
            buf = io.BytesIO()
            if member == "npy":
                np.save(buf, draw(arrays((3, 3), p_special=0.5)))
            elif member == "pickle":
                np.save(buf, np.array([{"a": 1}], dtype=object), allow_pickle=True)
            elif member == "obj":
                buf.write(b"\x93NUMPY\x01\x00v\x00{'descr': '|O', 'fortran_order': False, ")
                buf.write(b"'shape': (2,), }" + b" " * 40 + b"\n" + b"\x00" * 16)
            elif member == "bool":
                np.save(buf, np.ones((3, 2), dtype=bool))
            elif member == "big":
                buf.write(b"\x93NUMPY\x01\x00v\x00{'descr': '<f8', 'fortran_order': False, ")
                buf.write(b"'shape': (100000000000, 3), }" + b" " * 26 + b"\n")
            else:
                buf.write(draw(st.binary(max_size=64)))
            if name != "demo_0.npy":
                zf.writestr(name, buf.getvalue())
        return "npz", out.getvalue()
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["flip", "truncate", "insert", "delete", "replace"]))
        if not b:
            break
        i = draw(st.integers(0, len(b) - 1))
        if op == "flip":
            b[i] ^= 1 << draw(st.integers(0, 7))
        elif op == "truncate":
            del b[i:]
        elif op == "insert":
            b[i:i] = draw(st.sampled_from([b",", b"nan", b"1e999", b"\n", b'"', b"\x00", b"-"]))
        elif op == "delete":
            del b[i : i + draw(st.integers(1, 8))]
        else:
            b[i] = draw(st.integers(0, 255))
    return fmt, bytes(b)


@hsettings("mutated")
@given(f=mutated_file(), via_path=st.booleans(), named=st.booleans())
def test_load_demos_mutated_files(f: tuple[str, bytes], via_path: bool, named: bool) -> None:
    fmt, data = f
    if via_path:
        path = Path(TMP) / f"mutated.{fmt if named else 'bin'}"
        path.write_bytes(data)
        rejected = check_loaded(
            lambda: load_demos(path, None if named else fmt, max_bytes=1 << 20), path.name
        )
    else:
        rejected = check_loaded(
            lambda: load_demos(data, filename=f"up.{fmt}" if named else None, max_bytes=1 << 20),
            f"up.{fmt}" if named else "<bytes>",
        )
    count("load_demos mutated files", rejected)


TMP = ""


@pytest.fixture(autouse=True)
def _tmp(tmp_path: Path) -> None:
    global TMP
    TMP = str(tmp_path)


def test_load_demos_valid_files_load() -> None:
    """The unmutated files load (the mutation test starts from good files)."""
    for fmt, data in VALID_BYTES.items():
        demos = load_demos(data, filename=f"x.{fmt}")
        assert len(demos.inputs) == 2 or fmt == "npy"
    assert json.loads(VALID_BYTES["json"])["name"] == "valid"


@pytest.mark.timeout(20)
def test_load_demos_paths_that_are_not_files(tmp_path: Path) -> None:
    """A FIFO (which would block a read forever), a directory, a missing file, a name with a NUL
    byte, a device: each a ValueError naming the file, at once."""
    fifo = tmp_path / "pipe.csv"
    os.mkfifo(fifo)
    (tmp_path / "folder.csv").mkdir()
    cases = [
        (fifo, "pipe.csv"),
        (tmp_path / "folder.csv", "folder.csv"),
        (tmp_path / "missing.csv", "missing.csv"),
        (str(tmp_path / "nul.csv") + "\x00", "nul.csv"),
        ("/dev/zero", "zero"),
    ]
    for path, label in cases:
        rejected, _ = outcome((label,), load_demos, path, "csv")
        assert rejected, path


# --------------------------------------------------------------------------- numerical recovery
def _records(caplog: pytest.LogCaptureFixture, pattern: str) -> list[logging.LogRecord]:
    return [r for r in caplog.records if r.name == "ikmp" and re.search(pattern, r.getMessage())]


def test_schur_complement_failure_is_refit_and_logged(caplog: pytest.LogCaptureFixture) -> None:
    """A Schur complement that is not positive definite in an incremental update (here: the kept
    inverse was corrupted, as drift would) falls back to a Cholesky refit, logged as a warning,
    and the prediction is that of the direct solve."""
    ref = smooth_reference(10, 1, 2, seed=3)
    model = InstantKMP(ref, kh=30.0, check_every=1000)
    model.add_via_point(0.25, [1.0, 0.0])
    # Corrupt the inverse: 3x too large makes k^T W k > 1 + lambda sigma for a new point near
    # the data, so the Schur complement of eq. (15) comes out negative.
    model._Wm.B[...] *= 3.0
    if model._Wm.rank:
        model._Wm.S[...] *= 3.0
    refits = model.n_refits
    caplog.set_level(logging.INFO, logger="ikmp")
    model.add_via_point(5.0 / 9.0 + 0.03, [0.0, 1.0], 1e-9)
    assert _records(caplog, r"(?i)schur|not positive definite"), [
        r.getMessage() for r in caplog.records
    ]
    assert any(r.levelno >= logging.WARNING for r in _records(caplog, r"(?i)refit"))
    assert model.n_refits == refits + 1
    cur = model.active_set()
    check_against_direct(model.predict(QUERY), cur.s, cur.mu, cur.sigma, QUERY, Params(30.0))


def test_drift_past_guard_is_refit_and_logged(caplog: pytest.LogCaptureFixture) -> None:
    """An inverse that drifted past the guard is refit at the next check and logged; the
    prediction afterwards is that of the direct solve."""
    ref = smooth_reference(10, 1, 2, seed=4)
    model = InstantKMP(ref, kh=30.0, check_every=2)
    vid = model.add_via_point(0.3, [1.0, 0.0])
    model._Wm.B[...] *= 1.0 + 1e-3  # drift: a relative residual of 1e-3 >> the floor 1e-6
    refits = model.n_refits
    caplog.set_level(logging.INFO, logger="ikmp")
    for k in range(2):
        model.move_via_point(vid, [1.0 + 0.1 * k, 0.0])
    assert _records(caplog, r"(?i)(drift|residual).*refitting"), [
        r.getMessage() for r in caplog.records
    ]
    assert model.n_refits == refits + 1
    assert max(model.residuals()) < 1e-6
    cur = model.active_set()
    check_against_direct(model.predict(QUERY), cur.s, cur.mu, cur.sigma, QUERY, Params(30.0))


def test_drift_of_the_covariance_inverse_is_caught_by_the_periodic_guard(
    caplog: pytest.LogCaptureFixture,
) -> None:
    """The periodic guard (random probe every ``check_every`` operations) sees drift that the
    mean solve cannot: a corrupted covariance inverse (lambda_cov != lambda_mean) is refit and
    logged as drift, and the covariance is that of the direct solve again."""
    ref = smooth_reference(10, 1, 2, seed=6)
    p = Params(30.0, 1.0, 2.0)
    model = InstantKMP(ref, kh=30.0, lambda_cov=2.0, check_every=1)
    model.add_via_point(0.3, [1.0, 0.0])
    model._Wc.B[...] *= 1.0 + 1e-3
    refits = model.n_refits
    caplog.set_level(logging.INFO, logger="ikmp")
    model.add_via_point(0.62, [0.0, 1.0], 1e-4)
    assert _records(caplog, r"(?i)drift guard.*refitting"), [r.getMessage() for r in caplog.records]
    assert model.n_refits == refits + 1
    cur = model.active_set()
    check_against_direct(model.predict(QUERY), cur.s, cur.mu, cur.sigma, QUERY, p)


def test_natural_schur_failure_recovers_or_rejects(caplog: pytest.LogCaptureFixture) -> None:
    """Stiff points appended at almost the same input (no corruption): the Schur complement of
    eq. (15) fails in double precision at some step, which is logged; every step ends in a point
    set equal to the direct solve (the refit recovered) or in a refusal that leaves the model
    unchanged (numerically singular)."""
    ref = smooth_reference(8, 1, 1, seed=5)
    caplog.set_level(logging.INFO, logger="ikmp")
    model = InstantKMP(ref, kh=5.0, zeta=1e-15)
    failures = refused = 0
    for k, (ds, sig) in enumerate([(0.0, 1e-9), (1e-9, 1e-12), (2e-9, 1e-15), (3e-9, 1e-300)]):
        before = snapshot(model, QUERY)
        refits = model.n_refits
        caplog.clear()
        rejected, _ = outcome(("K", "Schur"), model.add_via_point, 0.5 + ds, [float(k)], sig)
        schur = _records(caplog, r"(?i)schur complement.*refitting")
        failures += bool(schur)
        if schur:
            assert schur[0].levelno == logging.WARNING
        if rejected:
            refused += 1
            assert_unchanged(before, snapshot(model, QUERY), 1.0)
        elif schur:
            assert model.n_refits > refits  # recovered by a refit
        cur = model.active_set()
        assert check_against_direct(
            model.predict(QUERY), cur.s, cur.mu, cur.sigma, QUERY, Params(5.0)
        )
    assert failures >= 1 and refused >= 1, (failures, refused)


# --------------------------------------------------------------------------- MixtureKMP (lead)
def _mixture_ref() -> ReferenceTrajectory:
    t = np.linspace(0.0, 1.0, 8)
    mu = np.stack([np.sin(3 * t), np.cos(3 * t)], 1)
    return ReferenceTrajectory(t, mu, np.tile(1e-2 * np.eye(2), (8, 1, 1)))


def test_mixture_stiff_point_prediction() -> None:
    model = MixtureKMP(_mixture_ref(), n_models=2, kh=30.0)
    model.add_via_point(0.3, [1.0, -1.0], 1e-300)
    rejected, pred = outcome(("s", "sigma_bar", "singular"), model.predict, [0.3])
    if not rejected:
        np.testing.assert_allclose(pred[0], [[1.0, -1.0]], atol=1e-9)


def test_mixture_single_model_is_its_local_model() -> None:
    model = MixtureKMP(REF, n_models=1, kh=30.0)
    model.predict(QUERY)
    a = model.add_via_point(0.0, [0.0, 1.0])
    model.move_via_point(a, [0.0, 0.0])
    model.remove_via_point(a)
    b = model.add_via_point(0.0, [0.0, 0.0], [[6e-301, 5e-301], [5e-301, 6e-301]])
    model.predict(QUERY)
    model.move_via_point(b, [1.0, 1.0])
    np.testing.assert_allclose(
        model.predict(QUERY)[0], model.models[0].predict(QUERY)[0], rtol=0, atol=1e-9
    )


def test_mixture_huge_mean_prediction() -> None:
    model = MixtureKMP(_mixture_ref(), n_models=2, kh=30.0)
    with pytest.raises(ValueError, match="mu_bar values must be at most 1e"):
        model.add_via_point(0.5, [1e300, 0.0])  # beyond MAX_MEAN: products would overflow
    model.add_via_point(0.5, [1e150, 0.0])
    rejected, pred = outcome(("s", "overflow", "mu_bar"), model.predict, [0.5])
    if not rejected:  # both local models pass through the stiff point: so does the product
        np.testing.assert_allclose(pred[0][0, 0], 1e150, rtol=1e-6)


def test_public_names() -> None:
    """The interface these properties cover is the public one."""
    for name in ("KMP", "InstantKMP", "MixtureKMP", "ReferenceTrajectory"):
        assert hasattr(ikmp, name)


# --------------------------------------------------------------------------- all or nothing
def _letter_ref(n: int) -> ReferenceTrajectory:
    d = ikmp.datasets.letter("G", n_demos=5, random_state=0)
    return ReferenceTrajectory.from_demos(d.inputs, d.outputs, n_points=n)


def _state(model: Any, ref: ReferenceTrajectory) -> list[np.ndarray]:
    mean, cov = model.predict(ref.s[::3])
    return [mean, cov, model.predict_mean(ref.s)]


def _assert_same_bits(before: list[np.ndarray], after: list[np.ndarray]) -> None:
    for a, b in zip(before, after, strict=True):
        np.testing.assert_array_equal(a, b)


REFUSING = {
    "KMP": lambda ref: KMP(ref, kh=50.0, lambda_cov=2.0),
    "InstantKMP": lambda ref: InstantKMP(ref, kh=50.0, lambda_cov=2.0),
    "MixtureKMP": lambda ref: MixtureKMP(ref, n_models=4, kh=50.0, lambda_cov=2.0),
    "MixtureKMP(batch)": lambda ref: MixtureKMP(
        ref, n_models=4, kh=50.0, lambda_cov=2.0, local="batch"
    ),
}


@pytest.mark.parametrize("which", sorted(REFUSING))
@pytest.mark.parametrize("op", ["add", "move", "remove-replaced", "remove-appended"])
def test_a_refusal_leaves_the_model_bit_identical(
    which: str, op: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A refusal that comes after the update changed the model (here the conditioning check of
    the last local model, or its drag) restores every part of it, bit for bit; for a mixture,
    also the local models that had taken the change."""
    ref = _letter_ref(60)
    model = REFUSING[which](ref)
    ids = [model.add_via_point(float(ref.s[i, 0]), [0.1 * i, -0.2], 1e-9) for i in (5, 30, 52)]
    # Two points between reference inputs (appended); removing the first moves the last slot
    # into its place (eq. 9): a write inside the inverse that a restore must undo.
    h = 0.5 * float(ref.s[1, 0] - ref.s[0, 0])
    ids += [model.add_via_point(float(ref.s[i, 0]) + h, [0.3, 0.3], 1e-9) for i in (15, 45)]
    model.move_via_point(ids[0], [0.2, 0.1])
    before = _state(model, ref)
    locals_ = getattr(model, "models", [model])
    victim = locals_[-1]  # a mixture's other local models change first, then this one refuses
    calls = []

    def refuse(*args: Any, **kw: Any) -> None:
        calls.append(args)
        raise ikmp.NotPositiveDefinite("injected refusal")

    if op == "move":
        monkeypatch.setattr(victim, "_update_mean", refuse)
    else:
        monkeypatch.setattr(victim, "_check_conditioning", refuse)
    with pytest.raises(ValueError, match="injected refusal"):
        if op == "add":
            model.add_via_point(float(ref.s[40, 0]) + 0.004, [0.5, 0.5], 1e-9)
        elif op == "move":
            model.move_via_point(ids[1], [0.7, -0.7])
        elif op == "remove-replaced":
            model.remove_via_point(ids[2])
        else:
            model.remove_via_point(ids[3])
    assert calls, "the refusal was not reached"
    monkeypatch.undo()
    assert sorted(model.via_points) == ids
    _assert_same_bits(before, _state(model, ref))
    # ... and the model goes on: the same change now succeeds and matches a direct solve.
    fresh = REFUSING[which](ref)
    for vid in ids:
        v = model.via_points[vid]
        fresh.add_via_point(v.s, v.mu, v.sigma)
    np.testing.assert_allclose(_state(model, ref)[2], _state(fresh, ref)[2], atol=1e-9)


@pytest.mark.parametrize("seed", [0, 1])
def test_removals_back_through_accepted_sets_are_not_refused(seed: int) -> None:
    """Stiff points (sigma_bar = 1e-9 I) replacing every reference point of a smooth kernel
    bring K + lambda Sigma to the edge of the singularity check; removing them again in reverse
    order only goes back through sets that were accepted, and is never refused (the removal
    bound is looser than the addition bound). iKMP stays with the batch model throughout."""
    ref = _letter_ref(100)
    rng = np.random.default_rng(seed)
    idx, mus = rng.choice(100, 100, replace=False), rng.normal(0.0, 1.0, (100, 2))
    models = [InstantKMP(ref, kh=50.0), KMP(ref, kh=50.0)]
    ids = [[m.add_via_point(ref.s[i, 0], mus[k], 1e-9) for k, i in enumerate(idx)] for m in models]
    for step, (a, b) in enumerate(zip(ids[0][::-1], ids[1][::-1], strict=True)):
        models[0].remove_via_point(a)
        models[1].remove_via_point(b)
        if step % 10 == 9:
            fast, batch = (m.predict_mean(ref.s) for m in models)
            np.testing.assert_allclose(fast, batch, atol=1e-6 * np.abs(batch).max())
    assert not models[0].via_points and not models[1].via_points


@pytest.mark.parametrize(
    ("build", "match"),
    [
        (
            lambda: ReferenceTrajectory(
                np.zeros((5, 0)), np.zeros((5, 2)), np.tile(np.eye(2), (5, 1, 1))
            ),
            "no input columns",
        ),
        (
            lambda: ReferenceTrajectory(np.zeros(5), np.zeros((5, 0)), np.zeros((5, 0, 0))),
            "no output columns",
        ),
        (
            lambda: ReferenceTrajectory.from_demos([np.zeros((5, 0))], [np.zeros((5, 2))]),
            "no input columns",
        ),
        (
            lambda: ReferenceTrajectory.from_demos([np.linspace(0, 1, 5)], [np.zeros((5, 0))]),
            "D >= 1",
        ),
        (lambda: MixtureKMP(REF, kh=30.0, alpha=1e-305), "alpha .* between 1e-150 and 1e150"),
        (lambda: KMP(REF, kh=30.0, alpha=1e200), "alpha .* between 1e-150 and 1e150"),
        (lambda: MixtureKMP(REF, 2, "random", random_state=-1, kh=30.0), "random_state"),
        (lambda: MixtureKMP(REF, 2, random_state=True, kh=30.0), "random_state"),
    ],
)
def test_empty_dimensions_and_out_of_range_parameters(build: Callable[[], Any], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        build()


@pytest.mark.parametrize("cls", [KMP, InstantKMP, MixtureKMP])
def test_a_hidden_point_cannot_be_moved_beyond_the_largest_mean(cls: type) -> None:
    """A point replaced by a later one is hidden until that one goes; moving it where the solve
    would overflow is refused at once, not at the removal that would bring it back."""
    model = cls(REF, kh=30.0)
    a = model.add_via_point(0.5, [0.0, 0.0])
    c = model.add_via_point(0.5, [1.0, 1.0])  # replaces a (same input)
    with pytest.raises(ValueError, match="mu_bar values must be at most"):
        model.move_via_point(a, [1e308, 0.0])
    model.remove_via_point(c)
    np.testing.assert_allclose(model.predict_mean([0.5]), [[0.0, 0.0]], atol=1e-6)


@pytest.mark.parametrize("which", ["InstantKMP", "MixtureKMP"])
@pytest.mark.parametrize("op", ["add", "remove-appended"])
def test_a_refusal_leaves_no_trace_in_later_results(
    which: str, op: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Two copies of a model go through the same operations and predictions (two query sets, so
    that kept products are followed), one of them also through a refused change; every later
    result is bit-identical: the restore brings back the caches, not only the inverses."""
    ref = _letter_ref(60)
    twins = [REFUSING[which](ref), REFUSING[which](ref)]
    h = 0.5 * float(ref.s[1, 0] - ref.s[0, 0])
    grid, single = ref.s[::2], ref.s[17:18]
    ids: list[list[int]] = [[], []]
    for k, model in enumerate(twins):
        for i in (5, 30, 52):
            ids[k].append(model.add_via_point(float(ref.s[i, 0]) + h, [0.1 * i, -0.2], 1e-9))
            model.predict(grid)
            model.predict(single)
    victim = twins[0]
    local = getattr(victim, "models", [victim])[-1]

    def refuse(*args: Any, **kw: Any) -> None:
        raise ikmp.NotPositiveDefinite("injected refusal")

    monkeypatch.setattr(local, "_check_conditioning", refuse)
    with pytest.raises(ValueError, match="injected refusal"):
        if op == "add":
            victim.add_via_point(float(ref.s[40, 0]), [0.5, 0.5], 1e-9)
        else:
            victim.remove_via_point(ids[0][0])
    monkeypatch.undo()
    results: list[list[np.ndarray]] = [[], []]
    for k, model in enumerate(twins):
        for step in range(6):
            vid = model.add_via_point(float(ref.s[10 + 7 * step, 0]), [0.2, 0.1 * step], 1e-9)
            model.move_via_point(ids[k][1], [0.3 + 0.01 * step, -0.2])
            results[k] += [*model.predict(grid), *model.predict(single)]
            if step % 2:
                model.remove_via_point(vid)
    for a, b in zip(*results, strict=True):
        np.testing.assert_array_equal(a, b)
