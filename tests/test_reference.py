"""ReferenceTrajectory and from_demos (GMM/GMR): shapes, inputs, accuracy, bad input."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from kmp_reference import one_blas_thread
from numpy.testing import assert_allclose, assert_array_equal

import ikmp

_one_blas_thread = pytest.fixture(autouse=True)(one_blas_thread)

N, D = 12, 2


def _arrays(seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    s = np.linspace(0.0, 1.0, N)
    mu = rng.standard_normal((N, D))
    A = rng.standard_normal((N, D, D))
    sig = A @ np.swapaxes(A, 1, 2) * 1e-2 + 1e-3 * np.eye(D)
    return s, mu, sig


def _demos(n_demos: int = 5, T: int = 200, seed: int = 0) -> tuple[list[Any], list[Any]]:
    """Noisy copies of (sin(pi t), t / 2) over t in [0, 2] s, with per-demo offsets."""
    rng = np.random.default_rng(seed)
    ins, outs = [], []
    for _ in range(n_demos):
        t = np.linspace(0.0, 2.0, T)
        x = np.stack([np.sin(np.pi * t), 0.5 * t], axis=1)
        x += 0.05 * rng.standard_normal(2) + 0.01 * rng.standard_normal((T, 2))
        ins.append(t)
        outs.append(x)
    return ins, outs


# ----------------------------------------------------------------------------- the container
def test_shapes_and_read_only() -> None:
    s, mu, sig = _arrays()
    ref = ikmp.ReferenceTrajectory(s, mu, sig)
    assert ref.s.shape == (N, 1) and ref.mu.shape == (N, D) and ref.sigma.shape == (N, D, D)
    assert (ref.n_points, ref.input_dim, ref.output_dim, len(ref)) == (N, 1, D, N)
    assert_array_equal(ref.s[:, 0], s)
    assert_array_equal(ref.mu, mu)
    for a in (ref.s, ref.mu, ref.sigma):
        with pytest.raises(ValueError):
            a[0] = 0.0  # read only
    s[0] = 99.0  # the container holds copies
    assert ref.s[0, 0] == 0.0
    ref7 = ikmp.ReferenceTrajectory(np.ones((N, 7)) * np.arange(N)[:, None], mu, sig)
    assert ref7.input_dim == 7
    sub = ref.subset([3, 1, 7])
    assert_array_equal(sub.mu, mu[[3, 1, 7]])
    assert_array_equal(sub.sigma, ref.sigma[[3, 1, 7]])


def test_one_dimensional_output_shapes() -> None:
    s = np.linspace(0, 1, N)
    ref = ikmp.ReferenceTrajectory(s, np.sin(s), np.full(N, 1e-2))
    assert ref.mu.shape == (N, 1) and ref.sigma.shape == (N, 1, 1)


def test_tiny_covariance_is_accepted() -> None:
    s, mu, _ = _arrays()
    ref = ikmp.ReferenceTrajectory(s, mu, np.tile(1e-12 * np.eye(D), (N, 1, 1)))
    assert_allclose(ref.sigma, 1e-12 * np.eye(D)[None].repeat(N, 0))


def _with(a: np.ndarray, idx: tuple[int, ...], value: float) -> np.ndarray:
    b = np.array(a, dtype=float)
    b[idx] = value
    return b


_S, _MU, _SIG = _arrays()
_ASYM = _SIG.copy()
_ASYM[4, 0, 1] += 0.1
_NEG = _SIG.copy()
_NEG[2] = -_NEG[2]
_SING = _SIG.copy()
_SING[6] = np.ones((D, D))

BAD_REFS = [
    ("s nan", (_with(_S, (3,), np.nan), _MU, _SIG), "s contains NaN or inf"),
    ("s inf", (_with(_S, (0,), np.inf), _MU, _SIG), "s contains NaN or inf"),
    ("mu nan", (_S, _with(_MU, (2, 1), np.nan), _SIG), "mu contains NaN or inf"),
    ("mu inf", (_S, _with(_MU, (2, 0), -np.inf), _SIG), "mu contains NaN or inf"),
    ("sigma nan", (_S, _MU, _with(_SIG, (1, 0, 0), np.nan)), "sigma contains NaN or inf"),
    ("mu rows", (_S, _MU[:-1], _SIG), "s has 12 points but mu has 11"),
    ("sigma rows", (_S, _MU, _SIG[:-1]), "sigma must have shape"),
    ("sigma not DxD", (_S, _MU, _SIG[:, :1, :1]), "sigma must have shape"),
    ("sigma 2-D", (_S, _MU, _SIG[:, 0]), "sigma must have shape"),
    ("sigma asym", (_S, _MU, _ASYM), "sigma is not symmetric"),
    ("sigma negative", (_S, _MU, _NEG), "sigma is not positive definite"),
    ("sigma singular", (_S, _MU, _SING), "sigma is not positive definite"),
    ("s empty", (np.empty(0), np.empty((0, D)), np.empty((0, D, D))), "empty"),
    ("s 3-D", (np.zeros((N, 1, 1)), _MU, _SIG), r"s must have shape \(n, I\)"),
    ("s text", (["a"] * N, _MU, _SIG), "s must be numeric"),
]


@pytest.mark.parametrize(("args", "match"), [b[1:] for b in BAD_REFS], ids=[b[0] for b in BAD_REFS])
def test_bad_reference(args: tuple[Any, ...], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        ikmp.ReferenceTrajectory(*args)


# ----------------------------------------------------------------------------- from_demos
def test_from_demos_time_input_evenly_spaced() -> None:
    ins, outs = _demos()
    ins[2] = ins[2] * 1.1  # a slower demo: the range is the union of the demonstrated ones
    ref = ikmp.ReferenceTrajectory.from_demos(ins, outs, n_points=150, n_components=6)
    assert (ref.n_points, ref.input_dim, ref.output_dim) == (150, 1, 2)
    assert ref.sigma.shape == (150, 2, 2)
    s = ref.s[:, 0]
    assert s[0] == 0.0
    assert s[-1] == pytest.approx(2.2, rel=1e-12)
    assert_allclose(np.diff(s), 2.2 / 149, rtol=1e-9)
    assert np.all(np.linalg.eigvalsh(ref.sigma) > 0)


def test_from_demos_five_by_two_hundred_matches_demo_mean() -> None:
    """5 demos x 200 points (the issue's size): the GMR mean follows the demos' mean and the
    covariance their spread (order of magnitude)."""
    ins, outs = _demos(5, 200)
    ref = ikmp.ReferenceTrajectory.from_demos(ins, outs, n_points=100, n_components=8)
    demo_mean = np.mean(outs, axis=0)
    want = np.stack([np.interp(ref.s[:, 0], ins[0], demo_mean[:, j]) for j in range(2)], axis=1)
    extent = float(np.max(np.ptp(demo_mean, axis=0)))  # 2 (the sine)
    err = np.abs(ref.mu - want)
    assert np.max(err) < 0.05 * extent, np.max(err)
    assert np.mean(err) < 0.005 * extent, np.mean(err)
    demo_var = np.var(np.array(outs), axis=0).mean(axis=0)
    gmr_var = np.median(ref.sigma[:, [0, 1], [0, 1]], axis=0)
    assert np.all(gmr_var > 0.3 * demo_var) and np.all(gmr_var < 3.0 * demo_var), (
        gmr_var,
        demo_var,
    )


def test_from_demos_is_seeded() -> None:
    ins, outs = _demos(3, 80)
    a = ikmp.ReferenceTrajectory.from_demos(ins, outs, n_points=30, random_state=4)
    b = ikmp.ReferenceTrajectory.from_demos(ins, outs, n_points=30, random_state=4)
    assert_array_equal(a.mu, b.mu)
    assert_array_equal(a.sigma, b.sigma)


def test_from_demos_seven_dimensional_inputs() -> None:
    """I = 7: the reference inputs are the phase-aligned mean of the demos' inputs; with demos
    of equal length sampled at the same phases that is their point-wise mean."""
    rng = np.random.default_rng(5)
    lengths = (120, 120, 120, 120)
    ins, outs = [], []
    for T in lengths:
        u = np.linspace(0.0, 1.0, T)
        x = np.stack([np.sin((j + 1) * u + 0.05 * rng.standard_normal()) for j in range(7)], 1)
        ins.append(x)
        outs.append(np.cos(x[:, :3]) + 0.01 * rng.standard_normal((T, 3)))
    ref = ikmp.ReferenceTrajectory.from_demos(ins, outs, n_points=120, n_components=5)
    assert (ref.n_points, ref.input_dim, ref.output_dim) == (120, 7, 3)
    assert_allclose(ref.s, np.mean(ins, axis=0), rtol=1e-12, atol=1e-12)
    # the GMR mean is close to the demos' mean output along that input
    assert np.max(np.abs(ref.mu - np.mean(outs, axis=0))) < 0.05
    # demos of different lengths: resampled at N phases, averaged
    ins2 = [ins[0], ins[1][::2]]
    ref2 = ikmp.ReferenceTrajectory.from_demos(ins2, [outs[0], outs[1][::2]], n_points=40)
    assert ref2.s.shape == (40, 7)
    assert_allclose(ref2.s[0], 0.5 * (ins[0][0] + ins[1][0]), rtol=1e-12)
    assert_allclose(ref2.s[-1], 0.5 * (ins[0][-1] + ins[1][-2]), rtol=1e-12)


def test_from_demos_explicit_query_inputs() -> None:
    ins, outs = _demos(3, 100)
    sq = np.array([0.1, 0.5, 1.7])
    ref = ikmp.ReferenceTrajectory.from_demos(ins, outs, s_query=sq)
    assert_array_equal(ref.s[:, 0], sq)
    assert ref.mu.shape == (3, 2)


def test_from_demos_then_models_work() -> None:
    ins, outs = _demos(5, 200)
    ref = ikmp.ReferenceTrajectory.from_demos(ins, outs, n_points=60)
    for m in (ikmp.KMP(ref, kh=5.0), ikmp.InstantKMP(ref, kh=5.0), ikmp.MixtureKMP(ref, kh=5.0)):
        m.add_via_point(1.0, [0.5, 0.5])
        assert_allclose(m.predict_mean(1.0)[0], [0.5, 0.5], atol=1e-3)


_T = np.linspace(0.0, 1.0, 30)
_X = np.stack([np.sin(_T), np.cos(_T)], axis=1)
BAD_DEMOS: list[tuple[str, dict[str, Any], str]] = [
    ("length 1", {"inputs": [_T[:1]], "outputs": [_X[:1]]}, "at least 2 are needed"),
    ("length 0", {"inputs": [_T, _T[:0]], "outputs": [_X, _X[:0]]}, r"inputs\[1\] is empty"),
    ("output dims", {"inputs": [_T, _T], "outputs": [_X, _X[:, :1]]}, "demo 1 has input/output"),
    (
        "input dims",
        {"inputs": [_T, np.stack([_T, _T], 1)], "outputs": [_X, _X]},
        "demo 1 has input/output",
    ),
    ("samples", {"inputs": [_T], "outputs": [_X[:-1]]}, "inputs have 30 samples but outputs 29"),
    ("counts", {"inputs": [_T], "outputs": [_X, _X]}, "as many demonstrations"),
    ("none", {"inputs": [], "outputs": []}, "as many demonstrations"),
    ("nan", {"inputs": [_T], "outputs": [_with(_X, (3, 1), np.nan)]}, r"outputs\[0\] contains NaN"),
    ("inf", {"inputs": [_with(_T, (3,), np.inf)], "outputs": [_X]}, r"inputs\[0\] contains NaN"),
    ("n_points", {"inputs": [_T], "outputs": [_X], "n_points": 1}, "n_points"),
    ("n_components", {"inputs": [_T], "outputs": [_X], "n_components": 0}, "n_components"),
]


@pytest.mark.parametrize(("kw", "match"), [b[1:] for b in BAD_DEMOS], ids=[b[0] for b in BAD_DEMOS])
def test_bad_demos(kw: dict[str, Any], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        ikmp.ReferenceTrajectory.from_demos(**kw)


@pytest.mark.parametrize("noise", [0.0, 1e-16])
def test_output_column_constant_to_rounding_keeps_a_usable_variance(noise: float) -> None:
    """A column constant up to rounding (a constant orientation's tangent coordinates come out
    of the chart as 1e-16 noise) was scaled to its own rounding: its variance came out near
    1e-36 and every model refused the reference as not positive definite."""
    rng = np.random.default_rng(0)
    t = np.linspace(0.0, 4.0, 60)
    for level in (0.5, 1e-15):  # a constant position, a tangent coordinate of ~0
        outs = [
            np.stack([np.sin(t + a), level + noise * rng.standard_normal(60)], axis=1)
            for a in (0.0, 0.1, 0.2)
        ]
        ref = ikmp.ReferenceTrajectory.from_demos([t] * 3, outs, n_points=30, n_components=4)
        # reg_covar (1e-6) in the scale of the varying output (sin: 2^0)
        assert_allclose(ref.sigma[:, 1, 1], 1e-6, rtol=1e-6)
        for cls in (ikmp.KMP, ikmp.InstantKMP):
            mean = cls(ref, kh=1.0).predict_mean(np.array([[1.0], [2.0]]))
            assert_allclose(mean[:, 1], level, rtol=1e-3, atol=1e-12)  # (kernel shrinkage)


def test_a_reference_too_precise_for_the_kernel_is_named() -> None:
    """A reference whose covariances cannot regularise K is refused as such (it was blamed on
    desired points, of which there were none)."""
    rng = np.random.default_rng(0)
    t = np.linspace(0.0, 4.0, 60)
    outs = [np.stack([np.sin(t + a), 1e-8 * rng.standard_normal(60)], 1) for a in (0, 0.1, 0.2)]
    ref = ikmp.ReferenceTrajectory.from_demos([t] * 3, outs, n_points=30, n_components=4)
    with pytest.raises(ValueError, match="reference's covariances are too small for the kernel"):
        ikmp.KMP(ref, kh=1.0)
