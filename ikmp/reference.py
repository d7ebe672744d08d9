"""The probabilistic reference trajectory ``L = {s_n, mu_n, Sigma_n}`` of KMP (Section II-A)."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike
from threadpoolctl import threadpool_limits

from ._validation import FloatArray, as_count, as_finite, as_inputs, as_spd
from .gmr import CONSTANT_SPREAD, GMR

#: Largest ``n_points`` of :meth:`ReferenceTrajectory.from_demos` (a KMP over more points would
#: not fit in memory anyway).
MAX_POINTS = 100_000
#: Largest magnitude of demonstration data: the GMM needs their variances.
MAX_ABS = 1e150


class ReferenceTrajectory:
    """A sequence of Gaussians over the output, indexed by input.

    Parameters
    ----------
    s : (N, I) array, or (N,) when I == 1
        Inputs (time in seconds, or any I-dimensional input).
    mu : (N, D) array
        Means of the output at each input.
    sigma : (N, D, D) array
        Covariances, symmetric positive definite.

    Attributes
    ----------
    s, mu, sigma : arrays of the shapes above (read only).
    """

    def __init__(self, s: ArrayLike, mu: ArrayLike, sigma: ArrayLike) -> None:
        s_ = as_inputs(s, "s")
        mu_ = as_finite(mu, "mu")
        if mu_.ndim == 1:
            mu_ = mu_[:, None]
        if mu_.ndim != 2:
            raise ValueError(f"mu must have shape (N, D), got {mu_.shape}")
        if mu_.shape[0] != s_.shape[0]:
            raise ValueError(f"s has {s_.shape[0]} points but mu has {mu_.shape[0]}")
        D = mu_.shape[1]
        if D == 0:
            raise ValueError("mu has no output columns (output dimension 0)")
        sig = as_finite(sigma, "sigma")
        if sig.ndim == 1 and D == 1:
            sig = sig.reshape(-1, 1, 1)
        if sig.ndim != 3 or sig.shape[0] != s_.shape[0]:
            raise ValueError(f"sigma must have shape ({s_.shape[0]}, {D}, {D}), got {sig.shape}")
        sig = as_spd(sig, "sigma", D, stacked=True)
        for a in (s_, mu_, sig):
            a.setflags(write=False)
        self.s: FloatArray = s_
        self.mu: FloatArray = mu_
        self.sigma: FloatArray = sig

    @property
    def n_points(self) -> int:
        """``N``, the number of points."""
        return int(self.s.shape[0])

    @property
    def input_dim(self) -> int:
        """``I``, the input dimension."""
        return int(self.s.shape[1])

    @property
    def output_dim(self) -> int:
        """``D``, the output dimension."""
        return int(self.mu.shape[1])

    def __len__(self) -> int:
        return self.n_points

    def __repr__(self) -> str:
        return f"ReferenceTrajectory(N={self.n_points}, I={self.input_dim}, D={self.output_dim})"

    def subset(self, index: ArrayLike) -> ReferenceTrajectory:
        """The reference restricted to the points ``index`` (integers in ``[-N, N)``, in that
        order, or a boolean mask of length ``N``)."""
        try:
            idx = np.asarray(index)
        except ValueError as exc:
            raise ValueError(f"index must be integers, got {exc}") from None
        if idx.dtype.kind == "b" and idx.shape == (self.n_points,):
            idx = np.flatnonzero(idx)
        elif idx.size == 0:
            idx = idx.astype(int)
        elif idx.dtype.kind not in "iu":
            raise ValueError(f"index must be integers or a mask of length {self.n_points}")
        if idx.size and (idx.min() < -self.n_points or idx.max() >= self.n_points):
            raise ValueError(f"index out of range for a reference of {self.n_points} points")
        return ReferenceTrajectory(self.s[idx], self.mu[idx], self.sigma[idx])

    @classmethod
    def from_demos(
        cls,
        inputs: Sequence[ArrayLike],
        outputs: Sequence[ArrayLike],
        n_points: int = 200,
        n_components: int = 8,
        random_state: int | None = 0,
        s_query: ArrayLike | None = None,
        reg_covar: float = 1e-6,
    ) -> ReferenceTrajectory:
        """Learn the reference from demonstrations with GMM/GMR.

        Parameters
        ----------
        inputs : list of (T_h, I) arrays (or (T_h,) for I == 1)
        outputs : list of (T_h, D) arrays
        n_points : int
            ``N``. For scalar input (time) the reference inputs are ``N`` evenly spaced values over
            the demonstrated range. For multi-dimensional input they are the phase-aligned mean of
            the demonstrations' inputs: each demo's input is resampled at ``N`` equally spaced
            phases (fractions of its length) and the demos are averaged point by point.
        n_components : int
            Gaussians of the joint GMM.
        random_state : int or None
            Seed of the EM fit.
        s_query : (N, I) array, optional
            Explicit reference inputs; overrides the rule above.
        reg_covar : float
            Ridge of the GMM covariances, relative to the data's per-column variance.
        """
        inputs, outputs = demo_list(inputs, "inputs"), demo_list(outputs, "outputs")
        if len(inputs) == 0 or len(inputs) != len(outputs):
            raise ValueError(
                f"inputs and outputs must hold as many demonstrations (>= 1), got {len(inputs)} "
                f"and {len(outputs)}"
            )
        n_points = as_count(n_points, "n_points", 2, MAX_POINTS)
        n_components = as_count(n_components, "n_components", 1)
        if isinstance(reg_covar, (bool, np.bool_)) or not (
            isinstance(reg_covar, (int, float, np.integer, np.floating))
            and np.isfinite(reg_covar)
            and reg_covar >= 0
        ):
            raise ValueError(f"reg_covar must be a finite number >= 0, got {reg_covar!r}")
        S_list, X_list, phase = [], [], []
        I = D = None
        for h, (s_h, x_h) in enumerate(zip(inputs, outputs, strict=True)):
            s_a = as_inputs(s_h, f"inputs[{h}]")
            x_a = as_finite(x_h, f"outputs[{h}]")
            if x_a.ndim == 1:
                x_a = x_a[:, None]
            if x_a.ndim != 2 or x_a.shape[1] == 0:
                raise ValueError(f"outputs[{h}] must have shape (T, D), D >= 1, got {x_a.shape}")
            if s_a.shape[0] != x_a.shape[0]:
                raise ValueError(
                    f"demo {h}: inputs have {s_a.shape[0]} samples but outputs {x_a.shape[0]}"
                )
            if s_a.shape[0] < 2:
                raise ValueError(f"demo {h} has {s_a.shape[0]} sample(s); at least 2 are needed")
            if I is None:
                I, D = s_a.shape[1], x_a.shape[1]
            elif s_a.shape[1] != I or x_a.shape[1] != D:
                raise ValueError(
                    f"demo {h} has input/output dimensions ({s_a.shape[1]}, {x_a.shape[1]}), "
                    f"demo 0 has ({I}, {D})"
                )
            for what, a in ((f"inputs[{h}]", s_a), (f"outputs[{h}]", x_a)):
                if np.max(np.abs(a)) > MAX_ABS:
                    raise ValueError(
                        f"{what} has values of magnitude {np.max(np.abs(a)):.3g}; from_demos "
                        f"supports |values| <= {MAX_ABS:g} (their variances must be finite): "
                        f"rescale the data"
                    )
            S_list.append(s_a)
            X_list.append(x_a)
            phase.append(np.linspace(0.0, 1.0, s_a.shape[0]))
        assert I is not None and D is not None
        S_all = np.concatenate(S_list)
        X = np.concatenate([S_all, np.concatenate(X_list)], axis=1)
        if s_query is not None:
            sq = as_inputs(s_query, "s_query", I)
        elif I == 1:
            sq = np.linspace(S_all.min(), S_all.max(), int(n_points))[:, None]
        else:
            grid = np.linspace(0.0, 1.0, int(n_points))
            sq = np.mean(
                [
                    np.stack([np.interp(grid, p, s_h[:, j]) for j in range(I)], axis=1)
                    for p, s_h in zip(phase, S_list, strict=True)
                ],
                axis=0,
            )
        # Columns scaled by powers of two (exact, so the fit is unchanged bit for bit): the GMR
        # standardises each column, and a variance of data below ~1e-154 would underflow to 0.
        mag = np.max(np.abs(X), axis=0)
        exponent = np.round(np.log2(np.where(mag > 0, mag, 1.0))).astype(np.int64)
        # An output column constant to rounding (its spread below CONSTANT_SPREAD of the largest
        # output magnitude, e.g. the tangent coordinates of a constant orientation: rounding
        # noise) keeps no scale of its own: the ridge it gets (reg_covar in the scaled
        # units) would be relative to that rounding, and a variance of the rounding squared left
        # K + lambda Sigma singular. It takes the largest scale of the other outputs.
        out = np.arange(X.shape[1]) >= I
        flat = out & (X.std(axis=0) <= CONSTANT_SPREAD * mag[out].max())
        if flat.any():
            others = exponent[out & ~flat]
            exponent[flat] = others.max() if others.size else 0
        c = np.ldexp(1.0, exponent)
        X = X / c
        # More components than distinct samples cannot be fitted (k-means warns and EM collapses).
        n_components = min(n_components, int(np.unique(X, axis=0).shape[0]))
        # Small dense problems: one BLAS thread (several threads on two busy cores were measured
        # to slow EM down by an order of magnitude).
        with threadpool_limits(1), np.errstate(all="ignore"):
            gmr = GMR(n_components, random_state, float(reg_covar))
            try:
                gmr.fit(X, I, np.concatenate(phase))
                mu, sigma = gmr.predict(sq / c[:I])
                cx = c[I:]
                mu, sigma = mu * cx, sigma * cx[:, None] * cx[None, :]
            except np.linalg.LinAlgError as exc:
                raise ValueError(
                    f"the GMM fit of the demonstrations failed ({exc}); increase reg_covar or "
                    f"decrease n_components"
                ) from None
        try:
            return cls(sq, mu, sigma)
        except ValueError as exc:
            raise ValueError(
                f"the GMR of the demonstrations is not a valid reference at s_query ({exc}): "
                f"s_query too far from the demonstrated inputs, or data too large or too small "
                f"for double precision"
            ) from None


def demo_list(demos: Any, name: str) -> list[Any]:
    """The demonstrations as a list (a sequence, an iterable or an (H, T, F) array)."""
    if isinstance(demos, (str, bytes)) or not isinstance(demos, Iterable):
        raise ValueError(
            f"{name} must be a list of arrays (one per demonstration), got {type(demos).__name__}"
        )
    return list(demos)


class OnReference:
    """A model built on a :class:`ReferenceTrajectory` (``self.ref``) and its dimensions."""

    ref: ReferenceTrajectory

    def _take_reference(self, ref: Any) -> None:
        if not isinstance(ref, ReferenceTrajectory):
            raise ValueError(f"ref must be a ReferenceTrajectory, got {type(ref).__name__}")
        self.ref = ref

    @property
    def input_dim(self) -> int:
        """``I``."""
        return self.ref.input_dim

    @property
    def output_dim(self) -> int:
        """``D``."""
        return self.ref.output_dim
