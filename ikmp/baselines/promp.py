"""ProMP baseline (Paraschos et al., 2013) through ``movement_primitives``, behind the KMP
via-point interface.

The probabilistic movement primitive itself (basis functions, EM fit of the weight distribution,
Gaussian conditioning on a via-point) is ``movement_primitives.promp.ProMP`` (version 0.9.1, the
``baselines`` extra); this module only adapts it to the interface of :class:`ikmp.KMP`:
``add_via_point`` / ``move_via_point`` / ``remove_via_point`` / ``predict`` / ``predict_mean`` /
``clone`` / ``get_params``.

Time and phase. ProMP works on a phase in ``[0, 1]``. Each demonstration is mapped to phase by its
own start and end time, ``(t - t_h[0]) / (t_h[-1] - t_h[0])`` (the usual ProMP time
normalisation; ``movement_primitives`` divides by the last time itself). Queries and via-point
inputs are mapped by the demonstrated time range ``[t0, t1]`` (smallest start, largest end over
the demonstrations), the same range over which :meth:`ikmp.ReferenceTrajectory.from_demos` spaces
its reference inputs, so that both models see a desired point at the same instant. Inputs outside
``[t0, t1]`` are rejected: ``movement_primitives`` normalises a query array by its own maximum,
which leaves no public way to evaluate the basis beyond phase 1.

``movement_primitives`` divides the time array it is given in place
(``mean_trajectory`` / ``cov_trajectory``): this wrapper always passes fresh arrays.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from .._validation import FloatArray, as_finite, as_inputs, as_spd, as_vector, positive
from ..datasets import Demos
from ..datasets._demos import validate_demos
from ..kmp import DEFAULT_SIGMA_BAR
from ..reference import ReferenceTrajectory
from ..viapoints import ViaPoint, check_ids, check_points, copy_points


def _promp_class() -> Any:
    try:
        from movement_primitives.promp import ProMP as _MPProMP
    except ImportError as exc:  # pragma: no cover - the extra is part of the test install
        raise ImportError(
            "the ProMP baseline needs movement_primitives: pip install -e '.[baselines]'"
        ) from exc
    return _MPProMP


class ProMP:
    """ProMP trained on demonstrations, conditioned on desired points (time input only).

    Parameters
    ----------
    inputs : list of (T_h, 1) arrays (or (T_h,)), time in seconds; or a :class:`ikmp.datasets.Demos`
        (then ``outputs`` is omitted).
    outputs : list of (T_h, D) arrays
    n_weights_per_dim : int
        Gaussian basis functions per output dimension (``movement_primitives``' default is 10).
    n_iter : int
        Maximum EM iterations of ``movement_primitives.promp.ProMP.imitate``.
    min_delta : float
        EM stopping tolerance on the change of the weight mean.
    alpha : float
        Scale of the predicted covariance (as ``alpha`` of KMP; 1 gives ProMP's own covariance).
    n_points : int
        Length of :attr:`ref`, the prior mean and covariance sampled at evenly spaced times (for
        plots and for the shape error of the benchmarks).

    Raises
    ------
    ValueError
        Input dimension other than 1 (ProMP's basis functions are over time), bad demos, bad
        hyperparameters, or a fit that fails (outputs too large for double precision: rescale
        the data).

    Notes
    -----
    ``movement_primitives``' EM fit is not scale invariant: it starts from a unit observation
    variance and stops when the weight mean changes by less than the absolute ``min_delta``.
    Outputs far below unit scale (all-zero or ~1e-3 demonstrations) stop it after one iteration,
    with a covariance that does not shrink with the data; give outputs of about unit scale (or a
    ``min_delta`` scaled with them).
    """

    input_dim = 1

    def __init__(
        self,
        inputs: Sequence[ArrayLike] | Demos,
        outputs: Sequence[ArrayLike] | None = None,
        n_weights_per_dim: int = 20,
        *,
        n_iter: int = 100,
        min_delta: float = 1e-5,
        alpha: float = 1.0,
        n_points: int = 200,
    ) -> None:
        if isinstance(inputs, Demos):
            if outputs is not None:
                raise ValueError("give either a Demos object or inputs and outputs, not both")
            demos = inputs
            ins, outs = list(demos.inputs), list(demos.outputs)
        else:
            if outputs is None:
                raise ValueError("outputs are required when inputs are not a Demos object")
            ins, outs = validate_demos(inputs, outputs)
        if ins[0].shape[1] != 1:
            raise ValueError(
                f"ProMP takes time input only (I = 1), got input dimension {ins[0].shape[1]}"
            )
        for h, s in enumerate(ins):
            if np.any(np.diff(s[:, 0]) <= 0):
                raise ValueError(f"the times of demo {h} must be strictly increasing")
        for name, value in (
            ("n_weights_per_dim", n_weights_per_dim),
            ("n_iter", n_iter),
            ("n_points", n_points),
        ):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        if n_points < 2:
            raise ValueError(f"n_points must be >= 2, got {n_points}")
        self.n_weights_per_dim = int(n_weights_per_dim)
        self.n_iter = int(n_iter)
        self.min_delta = positive(min_delta, "min_delta")
        self.alpha = positive(alpha, "alpha")
        self.n_points = int(n_points)
        self._inputs = [s.copy() for s in ins]
        self._outputs = [x.copy() for x in outs]
        self.output_dim = int(outs[0].shape[1])
        self.t0 = float(min(s[0, 0] for s in ins))
        self.t1 = float(max(s[-1, 0] for s in ins))
        if not self.t1 > self.t0:
            raise ValueError("the demonstrations span no time")
        phases = [(s[:, 0] - s[0, 0]) / (s[-1, 0] - s[0, 0]) for s in ins]
        self._prior = self._fit(phases, outs)
        self._model = self._prior
        self._via: dict[int, ViaPoint] = {}
        self._next_id = 0
        s_ref = np.linspace(self.t0, self.t1, self.n_points)
        mean, cov = self._predict_with(self._prior, s_ref[:, None])
        cov = cov + 1e-12 * np.eye(self.output_dim)[None]  # ProMP's covariance may be singular
        try:
            #: The prior (unconditioned) ProMP sampled at ``n_points`` evenly spaced times.
            self.ref = ReferenceTrajectory(s_ref, mean, cov)
        except ValueError as exc:
            raise ValueError(f"ProMP fit failed: its prior at the reference times: {exc}") from None

    @classmethod
    def from_demos(
        cls,
        inputs: Sequence[ArrayLike] | Demos,
        outputs: Sequence[ArrayLike] | None = None,
        **params: Any,
    ) -> ProMP:
        """The same as the constructor (named like :meth:`ReferenceTrajectory.from_demos`)."""
        return cls(inputs, outputs, **params)

    # ------------------------------------------------------------------ interface
    @property
    def via_points(self) -> dict[int, ViaPoint]:
        """The desired points by id (copies)."""
        return copy_points(self._via)

    def get_params(self) -> dict[str, Any]:
        """The constructor's keyword arguments."""
        return {
            "n_weights_per_dim": self.n_weights_per_dim,
            "n_iter": self.n_iter,
            "min_delta": self.min_delta,
            "alpha": self.alpha,
            "n_points": self.n_points,
        }

    def clone(self, **params: Any) -> ProMP:
        """A new ProMP on the same demos with ``params`` overridden, carrying the same desired
        points under the same ids."""
        new = ProMP(self._inputs, self._outputs, **{**self.get_params(), **params})
        new._via = self.via_points
        new._next_id = self._next_id
        new._condition()
        return new

    def phase(self, s: ArrayLike, name: str = "s") -> FloatArray:
        """Phase in [0, 1] of times ``s`` ((Q,) or (Q, 1)), shape (Q,)."""
        S = as_inputs(s, name, 1)[:, 0]
        lo, hi = self.t0, self.t1
        tol = 1e-9 * (hi - lo)
        if np.any(S < lo - tol) or np.any(S > hi + tol):
            raise ValueError(
                f"{name} must lie in the demonstrated time range [{lo:g}, {hi:g}] (ProMP's phase)"
            )
        return np.clip((S - lo) / (hi - lo), 0.0, 1.0)

    def add_via_point(
        self, s_bar: ArrayLike, mu_bar: ArrayLike, sigma_bar: ArrayLike | None = None
    ) -> int:
        """Condition on ``xi(s_bar) ~ N(mu_bar, sigma_bar)``; returns its id.

        Parameters
        ----------
        s_bar : time (scalar, seconds) within the demonstrated range.
        mu_bar : (D,) desired mean.
        sigma_bar : (D, D) covariance, or a scalar ``c`` for ``c I``; default ``1e-9 I``.
        """
        point = self._check_point(s_bar, mu_bar, sigma_bar)
        vid = self._next_id
        try:  # the current posterior on one more point: one conditioning, as from the prior
            model = self._conditioned(self._model, point)
        except (np.linalg.LinAlgError, ValueError) as exc:
            raise ValueError(f"ProMP conditioning failed: {exc}") from None
        self._via[vid] = point
        self._model = model
        self._next_id += 1
        return vid

    def add_via_points(
        self, s_bars: ArrayLike, mu_bars: ArrayLike, sigma_bars: ArrayLike | None = None
    ) -> list[int]:
        """Condition on several desired points in turn (one conditioning each, as
        :meth:`add_via_point`), all or nothing; arguments as :meth:`ikmp.KMP.add_via_points`.
        Returns their ids."""
        points = check_points(self._check_point, 1, self.output_dim, s_bars, mu_bars, sigma_bars)
        model = self._model
        try:
            for point in points:
                model = self._conditioned(model, point)
        except (np.linalg.LinAlgError, ValueError) as exc:
            raise ValueError(f"ProMP conditioning failed: {exc}") from None
        ids = list(range(self._next_id, self._next_id + len(points)))
        self._via.update(zip(ids, points, strict=True))
        self._model = model
        self._next_id += len(points)
        return ids

    def move_via_point(self, vid: int, mu_bar: ArrayLike) -> None:
        """Change the desired mean of point ``vid`` and recondition."""
        self._check_id(vid)
        mu = as_vector(mu_bar, "mu_bar", self.output_dim)
        old = self._via[vid].mu
        self._via[vid].mu = mu
        try:
            self._condition()
        except (np.linalg.LinAlgError, ValueError) as exc:
            self._via[vid].mu = old
            self._condition()
            raise ValueError(f"ProMP conditioning failed: {exc}") from None

    def remove_via_point(self, vid: int) -> None:
        """Remove point ``vid`` and recondition the prior on the others."""
        self._check_id(vid)
        del self._via[vid]
        self._condition()

    def remove_via_points(self, vids: Sequence[int]) -> None:
        """Remove several points and recondition the prior on the others once."""
        ids = check_ids(vids, self._check_id)
        if ids:
            for vid in ids:
                del self._via[vid]
            self._condition()

    def predict(self, s: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Mean ``(Q, D)`` and covariance ``(Q, D, D)`` of the conditioned ProMP at times ``s``."""
        S = as_inputs(s, "s", 1)
        return self._predict_with(self._model, S)

    def predict_mean(self, s: ArrayLike) -> FloatArray:
        """Mean ``(Q, D)`` at times ``s``."""
        p = self.phase(s)
        # mean_trajectory normalises the array by its maximum, in place: append phase 1 so that
        # the maximum is 1 and the phases are used as they are; a fresh array every call.
        return np.asarray(self._model.mean_trajectory(np.append(p, 1.0)))[:-1]

    # ------------------------------------------------------------------ internals
    def _fit(self, phases: list[FloatArray], outs: list[FloatArray]) -> Any:
        """The EM fit of ``movement_primitives`` on the demonstrations (at their phases).

        Raises
        ------
        ValueError
            Outputs so large that the fit's sums of squares overflow (checked before fitting,
            so that LAPACK is not handed NaN), or a fit that fails or gives a non-finite weight
            distribution.
        """
        n_samples = sum(x.shape[0] for x in outs)
        big = max(float(np.max(np.abs(x))) for x in outs)
        # The EM sums squares of the outputs' differences (|y_t - 0.7 y_t+1|^2 <= 4 max|y|^2)
        # over all samples: that sum must be a finite double.
        limit = float(np.sqrt(np.finfo(np.float64).max / (4.0 * n_samples)))
        if big > limit:
            raise ValueError(
                f"ProMP fit failed: the demonstrated outputs are too large for double precision "
                f"(max |x| = {big:.3g}; the fit sums their squares, which overflows past "
                f"{limit:.3g} for {n_samples} samples): rescale the data"
            )
        model = _promp_class()(self.output_dim, self.n_weights_per_dim)
        try:
            with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
                model.imitate(
                    phases, [x.copy() for x in outs], n_iter=self.n_iter, min_delta=self.min_delta
                )
        except (np.linalg.LinAlgError, ValueError, FloatingPointError) as exc:
            raise ValueError(
                f"ProMP fit failed ({type(exc).__name__}: {exc}): the demonstrations may be "
                "too large or too degenerate for the EM fit; rescale the data"
            ) from None
        if not (np.all(np.isfinite(model.weight_mean)) and np.all(np.isfinite(model.weight_cov))):
            raise ValueError(
                "ProMP fit failed: the fitted weight distribution is not finite (the EM fit "
                "overflowed): rescale the data"
            )
        return model

    def _predict_with(self, model: Any, S: FloatArray) -> tuple[FloatArray, FloatArray]:
        p = self.phase(S)
        D, Q = self.output_dim, p.shape[0]
        mean = np.asarray(model.mean_trajectory(np.append(p, 1.0)))[:-1]
        cov = np.empty((Q, D, D))
        chunk = 64
        for q0 in range(0, Q, chunk):
            pc = p[q0 : q0 + chunk]
            n = pc.shape[0] + 1
            C = np.asarray(model.cov_trajectory(np.append(pc, 1.0))).reshape(D, n, D, n)
            idx = np.arange(n - 1)
            cov[q0 : q0 + n - 1] = C[:, idx, :, idx]  # fancy indices first: (n-1, D, D)
        cov = 0.5 * (cov + np.swapaxes(cov, 1, 2))
        return mean, self.alpha * cov

    def _condition(self) -> None:
        """Condition the prior on every desired point, in the order they were added (after a
        move or a removal: conditioning cannot be undone)."""
        model = self._prior
        for v in self._via.values():
            model = self._conditioned(model, v)
        self._model = model

    def _conditioned(self, model: Any, v: ViaPoint) -> Any:
        """``model`` conditioned on the desired point ``v`` (``movement_primitives``)."""
        t = float(self.phase(v.s, "s_bar")[0])
        model = model.condition_position(v.mu.copy(), y_cov=v.sigma.copy(), t=t, t_max=1.0)
        if not (np.all(np.isfinite(model.weight_mean)) and np.all(np.isfinite(model.weight_cov))):
            raise ValueError("the conditioned weight distribution is not finite")
        return model

    def _check_point(
        self, s_bar: ArrayLike, mu_bar: ArrayLike, sigma_bar: ArrayLike | None
    ) -> ViaPoint:
        s = as_inputs(s_bar, "s_bar", 1)
        if s.shape[0] != 1:
            raise ValueError(f"s_bar must be a single input, got {s.shape[0]}")
        self.phase(s, "s_bar")
        mu = as_vector(mu_bar, "mu_bar", self.output_dim)
        D = self.output_dim
        if sigma_bar is None:
            sigma = DEFAULT_SIGMA_BAR * np.eye(D)
        elif np.ndim(sigma_bar) == 0:
            sigma = positive(sigma_bar, "sigma_bar") * np.eye(D)
        else:
            sigma = as_spd(as_finite(sigma_bar, "sigma_bar"), "sigma_bar", D)
        return ViaPoint(s[0], mu, sigma)

    def _check_id(self, vid: int) -> None:
        if (
            isinstance(vid, (bool, np.bool_))
            or not isinstance(vid, (int, np.integer))
            or vid not in self._via
        ):
            raise ValueError(f"unknown via-point id {vid!r}")

    def __repr__(self) -> str:
        return (
            f"ProMP(D={self.output_dim}, n_weights_per_dim={self.n_weights_per_dim}, "
            f"via_points={len(self._via)})"
        )
