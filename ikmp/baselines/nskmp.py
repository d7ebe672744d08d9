"""NS-KMP baseline (Silvério and Huang, ICRA 2023; reference [15] of the paper).

KMP's prediction has a *soft null-space projector*: with ``W = (K + lambda Sigma)^-1`` computed
once on the reference trajectory,

    N(s*) = k(s*, s*) I - k* W k*^T                                    (D, D)

is the KMP covariance of eq. (1) with ``alpha = 1`` and ``lambda_c = lambda``: close to zero where
the demonstrations agree (small ``Sigma``, many points), close to ``I`` far from them. NS-KMP keeps
the reference ``L`` fixed (desired points are *not* inserted into it, unlike eq. 5) and adds a
secondary command projected through it:

    xi(s*) = k* W mu  +  N(s*) u(s*),        u(s) = sum_m k(s, s_bar_m) c_m,

a smooth secondary command made of one kernel bump per desired point, with amplitudes ``c_m``
(D,) in output units. An external optimiser (``scipy.optimize.minimize``, L-BFGS-B) chooses the
``c_m`` to minimise the distance to the desired points,

    f(c) = sum_m ||xi(s_bar_m) - mu_bar_m||^2 / scale^2,

within the box ``|c| <= search_range * scale`` (the optimiser's sampling range; ``scale`` is the
diagonal of the reference mean's bounding box). Because the secondary objective only acts through
``N``, the trajectory moves towards the desired points by as much as the demonstrations' variance
allows within that range, and in general does not pass through them: the behaviour the paper
reports. Each objective evaluation is O(M^2 D^2) once ``N`` and the primary mean are evaluated at
the M desired inputs (O(M N^2 D^2) per update, no matrix inversion after construction).

Our reading of [15] is the formulation above (the text of [15] is not part of this project); the
optimiser, its objective and the box are the choices described in Section VI-A of the paper.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike
from scipy.optimize import minimize

from .._validation import FloatArray, as_inputs, kmp_hyperparameters, positive
from ..kernels import rbf
from ..kmp import KMP
from ..reference import OnReference, ReferenceTrajectory
from ..viapoints import ViaPoint, check_ids, copy_points


class NullSpaceKMP(OnReference):
    """NS-KMP: adaptation as a secondary objective through KMP's null-space projector.

    Parameters
    ----------
    ref : ReferenceTrajectory
        The probabilistic reference (any input dimension I, output dimension D).
    kh, lambda_mean, lambda_cov, alpha
        As for :class:`ikmp.KMP`. ``lambda_mean`` defines ``W`` and the projector; the predicted
        covariance uses ``lambda_cov`` (``None``: equal to ``lambda_mean``).
    search_range : float
        Half-width of the optimiser's box on each secondary amplitude, in units of the trajectory
        scale.
    maxiter : int
        Iteration cap of L-BFGS-B.
    tol : float
        ``ftol`` / ``gtol`` of L-BFGS-B (on the relative squared distance).

    Attributes
    ----------
    last_result : scipy.optimize.OptimizeResult or None
        The optimiser's report for the last update (iterations, success, final objective).
    """

    def __init__(
        self,
        ref: ReferenceTrajectory,
        *,
        kh: float,
        lambda_mean: float = 1.0,
        lambda_cov: float | None = None,
        alpha: float = 1.0,
        search_range: float = 10.0,
        maxiter: int = 500,
        tol: float = 1e-12,
    ) -> None:
        self._take_reference(ref)
        if isinstance(maxiter, bool) or not isinstance(maxiter, (int, np.integer)) or maxiter < 1:
            raise ValueError(f"maxiter must be an integer >= 1, got {maxiter!r}")
        self.kh, self.lambda_mean, self.lambda_cov, self.alpha = kmp_hyperparameters(
            kh, lambda_mean, lambda_cov, alpha
        )
        self._cov_follows_mean = lambda_cov is None  # (as in KMP.get_params)
        self.search_range = positive(search_range, "search_range")
        self.maxiter = int(maxiter)
        self.tol = positive(tol, "tol")
        # The primary model: KMP on the fixed reference; its covariance with alpha = 1 and
        # lambda_c = lambda_m is the projector N(s*).
        self._primary = KMP(ref, kh=self.kh, lambda_mean=self.lambda_mean, alpha=1.0)
        self._cov_model = (
            self._primary
            if self.lambda_cov == self.lambda_mean
            else KMP(ref, kh=self.kh, lambda_mean=self.lambda_cov, alpha=1.0)
        )
        ext = np.ptp(ref.mu, axis=0)
        self.scale = float(np.linalg.norm(ext)) if np.any(ext > 0) else 1.0
        self._via: dict[int, ViaPoint] = {}
        self._coef: dict[int, FloatArray] = {}
        self._next_id = 0
        self.last_result: Any = None

    # ------------------------------------------------------------------ properties
    @property
    def via_points(self) -> dict[int, ViaPoint]:
        """The desired points by id (copies)."""
        return copy_points(self._via)

    @property
    def secondary_amplitudes(self) -> dict[int, FloatArray]:
        """The optimised amplitudes ``c_m`` (D,) of the secondary command, by id."""
        return {k: v.copy() for k, v in self._coef.items()}

    def get_params(self) -> dict[str, Any]:
        """The constructor's keyword arguments."""
        return {
            "kh": self.kh,
            "lambda_mean": self.lambda_mean,
            "lambda_cov": None if self._cov_follows_mean else self.lambda_cov,
            "alpha": self.alpha,
            "search_range": self.search_range,
            "maxiter": self.maxiter,
            "tol": self.tol,
        }

    def clone(self, **params: Any) -> NullSpaceKMP:
        """A new model with ``params`` overridden, carrying the same desired points and ids."""
        new = NullSpaceKMP(self.ref, **{**self.get_params(), **params})
        new._commit(self.via_points)
        new._next_id = self._next_id
        return new

    # ------------------------------------------------------------------ desired points
    def add_via_point(
        self, s_bar: ArrayLike, mu_bar: ArrayLike, sigma_bar: ArrayLike | None = None
    ) -> int:
        """Add a desired point and re-optimise the secondary command; returns its id.

        ``sigma_bar`` is validated and kept (:attr:`via_points`) but NS-KMP's objective is the
        Euclidean distance, as in the paper's evaluation.

        Raises
        ------
        ValueError
            Bad arguments, or a desired mean so far from the reference that the objective or the
            optimiser's result is not finite (rescale the data); the model is then unchanged.
        """
        point = self._primary._check_point(s_bar, mu_bar, sigma_bar)
        vid = self._next_id
        self._commit({**self._via, vid: point})
        self._next_id += 1
        return vid

    def add_via_points(
        self, s_bars: ArrayLike, mu_bars: ArrayLike, sigma_bars: ArrayLike | None = None
    ) -> list[int]:
        """Add several desired points and re-optimise once; arguments as
        :meth:`ikmp.KMP.add_via_points`. Returns their ids; on a ``ValueError`` (as for
        :meth:`add_via_point`) the model is unchanged."""
        points = self._primary._check_points(s_bars, mu_bars, sigma_bars)
        ids = list(range(self._next_id, self._next_id + len(points)))
        self._commit({**self._via, **dict(zip(ids, points, strict=True))})
        self._next_id += len(points)
        return ids

    def move_via_point(self, vid: int, mu_bar: ArrayLike) -> None:
        """Change the desired mean of ``vid`` and re-optimise (warm-started); on a
        ``ValueError`` (as for :meth:`add_via_point`) the model is unchanged."""
        self._check_id(vid)
        v = self._via[vid]
        self._commit({**self._via, vid: self._primary._check_point(v.s, mu_bar, v.sigma)})

    def remove_via_point(self, vid: int) -> None:
        """Remove ``vid`` and re-optimise."""
        self._check_id(vid)
        self._commit({k: v for k, v in self._via.items() if k != vid})

    def remove_via_points(self, vids: Sequence[int]) -> None:
        """Remove several points and re-optimise once."""
        ids = set(check_ids(vids, self._check_id))
        if ids:
            self._commit({k: v for k, v in self._via.items() if k not in ids})

    def _check_id(self, vid: int) -> None:
        if (
            isinstance(vid, (bool, np.bool_))
            or not isinstance(vid, (int, np.integer))
            or vid not in self._via
        ):
            raise ValueError(f"unknown via-point id {vid!r}")

    # ------------------------------------------------------------------ the optimisation
    def _commit(self, via: dict[int, ViaPoint]) -> None:
        """Optimise the secondary command for the desired points ``via`` and make them the
        model's; nothing changes when the optimisation is refused (``ValueError``)."""
        self._coef, self.last_result = self._optimise(via)
        self._via = via

    def _optimise(self, via: dict[int, ViaPoint]) -> tuple[dict[int, FloatArray], Any]:
        """The amplitudes ``c_m`` by id and the optimiser's report for the desired points
        ``via``, warm-started from the current amplitudes; changes nothing.

        Raises
        ------
        ValueError
            The objective at the start or the optimiser's result is not finite: a desired mean
            too far from the reference (relative to the trajectory scale) for double precision.
        """
        ids = list(via)
        if not ids:
            return {}, None
        D = self.output_dim
        Sb = np.stack([via[i].s for i in ids])
        target = np.stack([via[i].mu for i in ids])  # (M, D)
        mu1, Nm = self._primary.predict(Sb)  # primary mean (M, D), projector (M, D, D)
        Kb = rbf(Sb, Sb, self.kh)  # (M, M)
        inv_s2 = 1.0 / self.scale**2
        with np.errstate(over="ignore", invalid="ignore"):
            r0 = mu1 - target
            f0 = inv_s2 * np.sum(r0 * r0)
        if not np.isfinite(f0):
            raise ValueError(
                "the NS-KMP objective overflows for these desired points (a desired mean too "
                f"far from the reference for double precision, trajectory scale {self.scale:.3g})"
                ": rescale the data"
            )

        def fun(x: FloatArray) -> tuple[float, FloatArray]:
            C = x.reshape(-1, D)
            U = Kb @ C  # u(s_bar_m), (M, D)
            r = r0 + np.einsum("mab,mb->ma", Nm, U)
            g_u = 2.0 * inv_s2 * np.einsum("mab,ma->mb", Nm, r)
            return float(inv_s2 * np.sum(r * r)), (Kb.T @ g_u).reshape(-1)

        x0 = np.concatenate([self._coef.get(i, np.zeros(D)) for i in ids])
        bound = self.search_range * self.scale
        with np.errstate(over="ignore", invalid="ignore"):  # a non-finite result: refused below
            res = minimize(
                fun,
                x0,
                jac=True,
                method="L-BFGS-B",
                bounds=[(-bound, bound)] * x0.size,
                options={"maxiter": self.maxiter, "ftol": self.tol, "gtol": self.tol},
            )
        if not (np.isfinite(res.fun) and np.all(np.isfinite(res.x))):
            raise ValueError(
                f"the NS-KMP optimisation gave a non-finite result (objective {res.fun:.3g}; "
                f"{res.message}): a desired mean too far from the reference for double "
                "precision; rescale the data"
            )
        C = res.x.reshape(-1, D)
        return {i: C[k].copy() for k, i in enumerate(ids)}, res

    # ------------------------------------------------------------------ prediction
    def _secondary(self, Sq: FloatArray) -> FloatArray:
        if not self._coef:
            return np.zeros((Sq.shape[0], self.output_dim))
        ids = list(self._coef)
        Sb = np.stack([self._via[i].s for i in ids])
        C = np.stack([self._coef[i] for i in ids])
        return rbf(Sq, Sb, self.kh) @ C

    def predict(self, s: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Mean ``(Q, D)`` (primary plus projected secondary) and covariance ``(Q, D, D)``.

        The covariance is KMP's (eq. 1) on the fixed reference: NS-KMP's secondary command
        does not change it.
        """
        Sq = as_inputs(s, "s", self.input_dim)
        mu1, Nm = self._primary.predict(Sq)
        mean = mu1 + np.einsum("qab,qb->qa", Nm, self._secondary(Sq))
        if self._cov_model is self._primary:
            cov = Nm
        else:
            cov = self._cov_model.predict(Sq)[1]
        return mean, self.alpha * cov

    def predict_mean(self, s: ArrayLike) -> FloatArray:
        """Mean ``(Q, D)`` (needs the projector at the queries)."""
        Sq = as_inputs(s, "s", self.input_dim)
        mu1, Nm = self._primary.predict(Sq)
        return mu1 + np.einsum("qab,qb->qa", Nm, self._secondary(Sq))

    def __repr__(self) -> str:
        return (
            f"NullSpaceKMP(N={self.ref.n_points}, D={self.output_dim}, kh={self.kh:g}, "
            f"search_range={self.search_range:g}, via_points={len(self._via)})"
        )
