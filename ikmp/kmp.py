"""Kernelized movement primitives: the prediction of eq. (1) and the batch model that refits.

:class:`KMPBase` holds what every KMP variant shares: the hyperparameters, the active set of
eq. (5), the inverses ``(K + lambda Sigma)^-1`` and the prediction of eq. (1). :class:`KMP` is the
batch baseline: every change rebuilds ``K + lambda Sigma`` (eqs. 2-4) and inverts it through a
LAPACK Cholesky factorisation. :class:`~ikmp.instant.InstantKMP` updates the same inverses
incrementally.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np
import numpy.typing as npt
from numpy.typing import ArrayLike
from scipy.linalg import lapack

from ._blas import one_thread, process_threads
from ._inverse import NotPositiveDefinite, SymmetricInverse, square_buffer
from ._validation import FloatArray, as_inputs, as_spd, as_vector, kmp_hyperparameters, positive
from .kernels import rbf
from .reference import OnReference, ReferenceTrajectory
from .viapoints import (
    ActiveSet,
    Plan,
    ViaPoint,
    check_ids,
    check_points,
    copy_points,
    replace_threshold,
)

log = logging.getLogger("ikmp")

#: Relative residual of a solve (before refinement) past which a point set is rejected as
#: numerically singular (see :meth:`KMPBase._check_conditioning`).
MAX_SOLVE_RESIDUAL = 1e-2

#: The same bound for the set a removal leaves. It is looser so that a removal back to a set an
#: addition was allowed to reach is not refused: the residual of a set measured with two inverses
#: (the updated one and a fresh Cholesky one) differs by the rounding of each, ~ its condition
#: number times eps. Refinement takes as many steps as the residual needs (see ``_refine``).
MAX_REMOVAL_RESIDUAL = 1e-1

#: Largest magnitude of a desired mean: beyond it, products of means overflow float64.
MAX_MEAN = 1e150

#: Relative residual of the mean solve past which refinement takes two more steps (an
#: ill-conditioned set: one step leaves an error of ~ the residual squared). Well-conditioned
#: sets, and the paper's sigma_bar = 1e-9 I points, measure up to ~1e-7.
REFINE_MORE = 1e-6

#: Bound on the error of a query's quadratic form ``k* M^-1 k*^T`` (in units of
#: ``k(s*, s*) = 1``) past which its covariance solve takes more refinement steps; see
#: :meth:`KMPBase._quadratic_form`. The bound is loose (tests/test_kmp.py::
#: test_covariance_error_bound prints it beside the exact error and the order floor, ~1e-15, of
#: a direct solve), so the tolerance sits above that floor.
COV_ERROR_TOL = 1e-12

#: A point whose term of that bound is past ``COV_ERROR_TOL / STIFF_SHARE`` is corrected by
#: :meth:`KMPBase._stiff_correction` (when at most :data:`MAX_STIFF` are, per query).
STIFF_SHARE = 16.0
MAX_STIFF = 8

#: The bound's terms evaluated exactly (not through ``trace(P_i)``): those whose trace form is
#: past ``COV_ERROR_TOL / EXACT_SHARE``, unless more than :data:`MAX_EXACT` (then all).
EXACT_SHARE = 1e3
MAX_EXACT = 64

#: Covariance of a desired point when none is given: the paper's choice for exact adaptation.
DEFAULT_SIGMA_BAR = 1e-9


def kmp_matrix(k: FloatArray, sigma: FloatArray, lam: float, slack: int = 0) -> FloatArray:
    """``K + lambda Sigma`` of eqs. (3)-(4), dense, ``(N D, N D)``.

    Parameters
    ----------
    k : (N, N) scalar kernel matrix ``k(s_i, s_j)``; sigma : (N, D, D) covariances; lam : lambda.
    slack : int
        Extra rows and columns, an identity block (so the inverse of the whole buffer holds the
        inverse of ``K + lambda Sigma`` in its top-left block, with room to grow).
    """
    n, D = sigma.shape[0], sigma.shape[1]
    m = n * D
    buf = square_buffer(m + slack)
    idx = np.arange(n)
    for a in range(D):
        buf[a:m:D, a:m:D] = k  # K (x) I_D, written through strided views: no temporary
        for b in range(D):
            buf[a:m:D, b:m:D][idx, idx] += lam * sigma[:, a, b]
    if slack:
        buf[m:, m:] = np.eye(slack)
    return buf


def _symmetrize_lower_to_upper(M: FloatArray, block: int = 512) -> None:
    """Copy the lower triangle of square ``M`` onto its upper triangle, in place, blockwise."""
    n = M.shape[0]
    for b0 in range(0, n, block):
        b1 = min(b0 + block, n)
        diag = M[b0:b1, b0:b1]
        diag[...] = np.tril(diag) + np.tril(diag, -1).T
        if b1 < n:
            M[b0:b1, b1:] = M[b1:, b0:b1].T


def spd_inverse(M: FloatArray) -> FloatArray:
    """Invert a symmetric positive definite matrix in place (LAPACK ``potrf`` + ``potri``).

    ``M`` is overwritten and returned as its inverse. Raises :class:`NotPositiveDefinite` when the
    Cholesky factorisation fails.
    """
    A = M.T  # Fortran-ordered view of the same memory; M is symmetric so A == M.
    c, info = lapack.dpotrf(A, lower=0, clean=0, overwrite_a=1)
    if info != 0:
        raise NotPositiveDefinite(
            f"K + lambda Sigma is not positive definite (Cholesky failed at column {info})"
        )
    inv, info = lapack.dpotri(c, lower=0, overwrite_c=1)
    if info != 0:
        raise NotPositiveDefinite(f"K + lambda Sigma is singular (potri info {info})")
    if not np.shares_memory(inv, M):  # LAPACK wrapper copied: bring the result back
        A[...] = inv
    # The upper triangle of the Fortran view is the lower triangle of M.
    _symmetrize_lower_to_upper(M)
    return M


def error_terms(R: FloatArray, P: FloatArray, trP: FloatArray) -> FloatArray:
    """Per point, bounds ``>= R_qbi^T P_i R_qbi`` for residual rows ``R`` ``(q, b, n, D)``.

    ``trace(P_i) |R_qbi|^2`` (``trP = trace(P_i)``, ``(n,)``; ``P_i`` positive semi-definite, so
    it bounds the form), replaced by the form itself where it is not negligible (past
    ``COV_ERROR_TOL /`` :data:`EXACT_SHARE`: the few stiff points a set has; every point when
    more than :data:`MAX_EXACT` are). Returns ``(q, b, n)``; NaN where ``P_i`` is.
    """
    terms = ((R * R) @ np.ones(R.shape[3])) * trP  # (a product: faster than a short-axis sum)
    big = np.flatnonzero((terms > COV_ERROR_TOL / EXACT_SHARE).any(axis=(0, 1)))
    if big.size > MAX_EXACT:
        big = np.arange(R.shape[2])
    if big.size:
        Rb = R[:, :, big]
        terms[:, :, big] = np.einsum("qbsa,sac,qbsc->qbs", Rb, P[big], Rb)
    return terms


def _extra_steps(residual: float) -> int:
    """Refinement steps after the first for a solve of relative residual ``residual``.

    Each step shrinks the error by ~ the residual: none below :data:`REFINE_MORE`, two up to
    :data:`MAX_SOLVE_RESIDUAL`, then enough to reach rounding level (at most 10). From 0.5 on
    refinement need not converge (a drifted inverse, which the guard replaces): two.
    """
    if not residual > REFINE_MORE:
        return 0
    if residual <= MAX_SOLVE_RESIDUAL or not residual < 0.5:
        return 2
    return min(10, math.ceil(math.log(1e-16) / math.log(residual)) - 1)


@one_thread()
def all_or_nothing(models: Sequence[Any], change: Callable[[], None]) -> None:
    """Run ``change`` (of ``models``) all or nothing: on a refusal (``ValueError``) every model is
    restored from its snapshot exactly as it was, bit for bit (:meth:`KMPBase._snapshot`; a
    mixture's snapshot is its local models'). Snapshots nest, so ``change`` may run further
    transactions of the same models.

    Runs with the update thread count (:func:`ikmp._blas.one_thread`), as the models' own
    operations do: the release compresses or folds what the snapshots held off, small products
    (a compression's ``eigh`` of ``r x r``, ``r`` ~ 100) that two BLAS threads on 2 cores made
    erratic (``python scripts/bench_basket.py --compare`` times the app's transport baskets,
    which run in one transaction, both ways).
    """
    snaps = [m._snapshot() for m in models]
    try:
        change()
    except ValueError:
        for m, snap in zip(models, snaps, strict=True):
            m._restore(snap)
        raise
    except BaseException:  # not a refusal (e.g. interrupted): keep what was done
        for m, snap in zip(models, snaps, strict=True):
            m._release(snap)
        raise
    for m, snap in zip(models, snaps, strict=True):
        m._release(snap)


def ill_conditioned(
    exc: NotPositiveDefinite, points: ActiveSet | None = None
) -> NotPositiveDefinite:
    """The error of a refit whose matrix is not positive definite, saying why that happens.

    With ``points`` holding no desired point, the reference alone is to blame: its covariances
    are too small for the kernel (``lambda Sigma`` does not regularise ``K``)."""
    if points is not None and not points.via:
        var = float(np.min(np.linalg.eigvalsh(points.sigma))) if points.n else float("nan")
        return NotPositiveDefinite(
            f"{exc}: the reference's covariances are too small for the kernel (smallest "
            f"variance {var:.3g}): increase lambda or rescale the outputs"
        )
    return NotPositiveDefinite(
        f"{exc}: the desired points make the problem ill-conditioned "
        "(e.g. conflicting points at the same input with tiny covariance)"
    )


def _relative(r: FloatArray, b: FloatArray) -> float:
    """``max|r| / max|b|`` (0 when both vanish)."""
    scale = float(np.abs(b).max()) if b.size else 0.0
    err = float(np.abs(r).max()) if r.size else 0.0
    return err / scale if scale > 0 else (0.0 if err == 0 else np.inf)


_EPS = float(np.finfo(np.float64).eps)


def backward_tolerance(m: int) -> float:
    """Componentwise backward error at which a solve of size ``m`` is not refined further.

    ``max(4, sqrt(m)) eps``: the rounding level of the residual ``b - M x`` itself, whose
    computed rows carry errors up to ``m eps (|M| |x| + |b|)`` (Higham's bound; ``sqrt(m) eps``
    typically), so refinement in working precision cannot bring the computed backward error
    reliably below it (LAPACK's ``xPORFS`` stops at ``eps`` or when a step no longer halves it).
    The solution is then exact for a matrix and right-hand side that differ from the true ones
    by that much relatively in every entry: better than a (normwise backward stable) Cholesky
    solve. Componentwise, not normwise: a desired mean many orders of magnitude above the others
    leaves the small rows' residuals invisible in a norm.
    """
    return max(4.0, math.sqrt(m)) * _EPS


def _backward_error(r: FloatArray, Mx_abs: FloatArray, b: FloatArray) -> float:
    """Oettli-Prager componentwise backward error ``max_i |r_i| / (|M| |x| + |b|)_i``."""
    den = Mx_abs + np.abs(b)
    with np.errstate(divide="ignore", invalid="ignore"):
        w = np.where(den > 0, np.abs(r) / den, np.where(r == 0, 0.0, np.inf))
    return float(w.max()) if w.size else 0.0


def _ndim(x: Any) -> int:
    """``np.ndim`` that returns -1 for ragged input (as_spd then names the problem)."""
    try:
        return int(np.ndim(x))
    except ValueError:
        return -1


def _finite_prediction(a: FloatArray) -> FloatArray:
    if not np.all(np.isfinite(a)):
        raise ValueError(
            "the prediction at s overflowed (means or alpha too large for double precision): "
            "rescale the data"
        )
    return a


@dataclass
class QueryProducts:
    """The covariance solves at some queries: what a prediction at the same queries reuses.

    ``T ~ (K + lambda_c Sigma)^-1 (kq (x) I_D)^T`` (``W_c`` times it, possibly refined) and its
    exact residual ``R = k*^T - (K + lambda_c Sigma) T``, both ``(Q D, n D)`` (rows ``(q, b)``,
    columns ``(i, a)``), valid while ``W`` is at ``version``: an update of ``W`` leaves them stale
    unless the model follows it (see :func:`ikmp.instant.appended_products`). ``follows`` counts
    the updates followed since ``R`` was last computed from the kernel cache: each adds its
    rounding to ``R``, so after :data:`MAX_FOLLOWS` the products are computed afresh.
    ``recurring``: whether these queries were asked for before (only such sets are kept beside a
    newer one, see :data:`KEEP_QUERY_SETS`).
    """

    Sq: FloatArray
    kq: FloatArray
    T: FloatArray
    R: FloatArray
    W: SymmetricInverse
    version: int
    follows: int = 0
    recurring: bool = False


#: Updates an exact residual is carried through (:class:`QueryProducts`, the mean solve's in
#: :mod:`ikmp.instant`) before it is computed afresh: each adds a rounding error of a few eps
#: (relative to the terms), so the carried residual stays at the rounding level.
MAX_FOLLOWS = 32

#: Query sets whose covariance products are kept and followed through updates, most recent
#: first: a plot's grid and a single query (e.g. the robot's current time, which a mixture's
#: mean needs the local covariances at) used in turn do not evict each other. Beside the
#: newest set only recurring ones are kept (queries asked for before, among the last
#: :data:`SEEN_QUERY_SETS`): queries that change every time (a model driven by another's
#: output, a new robot time) are not followed for nothing.
KEEP_QUERY_SETS = 2
SEEN_QUERY_SETS = 4


def _same_queries(qp: QueryProducts, Sq: FloatArray) -> bool:
    return qp.Sq.shape == Sq.shape and bool(np.array_equal(qp.Sq, Sq))


ModelT = TypeVar("ModelT", bound="KMPBase")


def build_model(
    cls: type[ModelT], ref: ReferenceTrajectory, params: dict[str, Any], start: ActiveSet | None
) -> ModelT:
    """``cls(ref, **params)``, started from a copy of the point set ``start`` (desired points
    in their slots, what each replaced kept beneath) instead of the bare reference: one refit."""
    model = cls.__new__(cls)
    if start is not None:
        model.__dict__["_start_set"] = start.copy()  # (taken by KMPBase.__init__)
    model.__init__(ref, **params)  # type: ignore[misc]
    return model


class KMPBase(OnReference):
    """Shared state and prediction of the KMP models.

    Parameters
    ----------
    ref : ReferenceTrajectory
        The probabilistic reference ``L`` (N points, input dim I, output dim D).
    kh : float
        Kernel parameter of ``k(a, b) = exp(-kh ||a - b||^2)``, in 1 / (input unit)^2.
    lambda_mean : float
        ``lambda_m`` of eq. (1), regularising the mean.
    lambda_cov : float or None
        ``lambda_c`` of eq. (1); ``None`` means equal to ``lambda_mean`` (one inverse is kept).
    alpha : float
        Scale of the predicted covariance in eq. (1).
    zeta : float or None
        Replacement threshold of eq. (5), in input units; ``None`` is half the smallest distance
        between two reference inputs, less :data:`ikmp.viapoints.ZETA_MARGIN` of it (see
        :func:`ikmp.viapoints.default_zeta`); ``inf`` replaces the nearest point always.
    """

    def __init__(
        self,
        ref: ReferenceTrajectory,
        *,
        kh: float,
        lambda_mean: float = 1.0,
        lambda_cov: float | None = None,
        alpha: float = 1.0,
        zeta: float | None = None,
    ) -> None:
        self._take_reference(ref)
        self.kh, self.lambda_mean, self.lambda_cov, self.alpha = kmp_hyperparameters(
            kh, lambda_mean, lambda_cov, alpha
        )
        self._cov_follows_mean = lambda_cov is None  # (get_params: clone(lambda_mean=...))
        self.zeta = replace_threshold(zeta, ref.s)
        # (clone's starting set, see build_model: this model's points slot for slot)
        start: ActiveSet | None = self.__dict__.pop("_start_set", None)
        self._set = ActiveSet(ref, self.zeta) if start is None else start
        self._next_id = 0
        self.n_refits = 0
        self._K: FloatArray
        self._Wm: SymmetricInverse
        self._Wc: SymmetricInverse
        self._coef: FloatArray
        self._residual = 0.0
        self._cov_residual = 0.0
        #: Whether the last prediction left a query's covariance error bound past
        #: :data:`COV_ERROR_TOL` after its refinement steps.
        self._cov_unresolved = False
        #: ``(r, |M| |x|)`` of the last solve that :meth:`_refine` returned unrefined, else None.
        self._stopped: tuple[FloatArray, FloatArray] | None = None
        #: The covariance products of the last query sets (see :class:`QueryProducts`), most
        #: recent first, at most :data:`KEEP_QUERY_SETS`.
        self._qps: list[QueryProducts] = []
        self._seen: list[FloatArray] = []  # the last query sets asked for (SEEN_QUERY_SETS)
        self._refit()
        self._check_conditioning()

    # ------------------------------------------------------------------ properties
    @property
    def n_points(self) -> int:
        """Current length of the (updated) reference trajectory."""
        return self._set.n

    @property
    def via_points(self) -> dict[int, ViaPoint]:
        """The desired points by id (copies), in the order they were added."""
        return copy_points(self._set.via)

    def active_set(self) -> ReferenceTrajectory:
        """The updated reference trajectory ``L`` of eq. (5) as it is now (slot order)."""
        return ReferenceTrajectory(self._set.s, self._set.mu, self._set.sigma)

    def get_params(self) -> dict[str, Any]:
        """The constructor's keyword arguments (``lambda_cov`` None when it was: equal to
        ``lambda_mean``, also in a clone with another ``lambda_mean``)."""
        return {
            "kh": self.kh,
            "lambda_mean": self.lambda_mean,
            "lambda_cov": None if self._cov_follows_mean else self.lambda_cov,
            "alpha": self.alpha,
            "zeta": self.zeta,
        }

    def clone(self, **params: Any) -> KMPBase:
        """A new model of the same class with ``params`` overridden, carrying the same desired
        points under the same ids (the live refit after a hyperparameter change).

        With the same ``zeta`` the new model starts from this one's point set, slot for slot
        (one refit): eq. (5) depends on the order the points came in (a point may hold an
        appended slot whose first occupant was removed since), so adding the points again could
        place them otherwise. A new ``zeta`` applies eq. (5) afresh, the points in id order.
        """
        unknown = sorted(set(params) - set(self.get_params()))
        if unknown:
            raise ValueError(
                f"unknown parameter(s) {', '.join(unknown)}; expected some of "
                f"{', '.join(self.get_params())}"
            )
        kw = {**self.get_params(), **params}
        same = replace_threshold(kw["zeta"], self.ref.s) == self.zeta
        new = build_model(type(self), self.ref, kw, self._set if same else None)
        if not same:
            for vid, v in self._set.via.items():
                new._add(vid, v.copy())
        new._next_id = self._next_id
        return new

    # ------------------------------------------------------------------ desired points
    def _check_point(
        self, s_bar: ArrayLike, mu_bar: ArrayLike, sigma_bar: ArrayLike | None
    ) -> ViaPoint:
        s = as_inputs(s_bar, "s_bar", self.input_dim)
        if s.shape[0] != 1:
            raise ValueError(f"s_bar must be a single input, got {s.shape[0]}")
        mu = self._check_mean(mu_bar)
        D = self.output_dim
        if (
            sigma_bar is None
            or type(sigma_bar) is float
            or isinstance(sigma_bar, (str, bytes))
            or _ndim(sigma_bar) == 0
        ):
            c = DEFAULT_SIGMA_BAR if sigma_bar is None else positive(sigma_bar, "sigma_bar")
            # c I and its inverse (c^-1 I: exact where finite; else left to ViaPoint.inverse)
            P = np.eye(D) / c if 1.0 / c < math.inf else None
            return ViaPoint(s[0], mu, c * np.eye(D), P)
        return ViaPoint(s[0], mu, as_spd(sigma_bar, "sigma_bar", D))

    def _check_mean(self, mu_bar: ArrayLike) -> FloatArray:
        mu = as_vector(mu_bar, "mu_bar", self.output_dim)
        if np.abs(mu).max() > MAX_MEAN:
            raise ValueError(
                f"mu_bar values must be at most {MAX_MEAN:g} in magnitude (float64 products of "
                "such means overflow): rescale the data"
            )
        return mu

    @one_thread()
    def add_via_point(
        self, s_bar: ArrayLike, mu_bar: ArrayLike, sigma_bar: ArrayLike | None = None
    ) -> int:
        """Add a desired point ``xi(s_bar) ~ N(mu_bar, sigma_bar)`` by the rule of eq. (5).

        Parameters
        ----------
        s_bar : (I,) input (a scalar when I == 1).
        mu_bar : (D,) desired mean.
        sigma_bar : (D, D) covariance, or a scalar ``c`` for ``c I``; default ``1e-9 I``.

        Returns
        -------
        int
            The id of the point, for :meth:`move_via_point` and :meth:`remove_via_point`.
        """
        point = self._check_point(s_bar, mu_bar, sigma_bar)
        vid = self._next_id
        self._transaction(lambda: self._add(vid, point))
        self._next_id += 1
        return vid

    @one_thread()
    def add_via_points(
        self, s_bars: ArrayLike, mu_bars: ArrayLike, sigma_bars: ArrayLike | None = None
    ) -> list[int]:
        """Add several desired points at once: the paper's update for a task's desired points.

        The same as :meth:`add_via_point` for each point in turn (eq. 5 applies to each against
        the points before it, so a later point may replace an earlier one), all or nothing, with
        the mean coefficients ``alpha`` of eq. (1) solved for once, after the last point (the batch
        model refits once; iKMP updates its inverses point by point, eqs. 12 and 15).

        Parameters
        ----------
        s_bars : (k, I) inputs ((k,) when I == 1).
        mu_bars : (k, D) desired means.
        sigma_bars : (k, D, D) covariances, one (D, D) covariance for all, or a scalar ``c`` for
            ``c I``; default ``1e-9 I``.

        Returns
        -------
        list of int
            The points' ids, in order.
        """
        points = self._check_points(s_bars, mu_bars, sigma_bars)
        ids = list(range(self._next_id, self._next_id + len(points)))
        self._transaction(lambda: self._add_many(ids, points))
        self._next_id += len(points)
        return ids

    def _check_points(
        self, s_bars: ArrayLike, mu_bars: ArrayLike, sigma_bars: ArrayLike | None
    ) -> list[ViaPoint]:
        return check_points(
            self._check_point, self.input_dim, self.output_dim, s_bars, mu_bars, sigma_bars
        )

    def _add(self, vid: int, point: ViaPoint) -> None:
        self._update(self._set.plan_add(vid, point), point)

    def _add_many(self, ids: list[int], points: list[ViaPoint]) -> None:
        """Desired points ``points`` under ids ``ids``, in turn (see :meth:`_in_turn`)."""
        self._in_turn(list(zip(ids, points, strict=True)), removal=False)

    def _in_turn(self, steps: list[tuple[int, ViaPoint | None]], removal: bool) -> None:
        """Changes made in turn, each planned by eq. (5) against the set the previous one left:
        ``(id, point)`` adds the point, ``(id, None)`` removes point ``id``; the mean
        coefficients are solved for once, after the last (the batch model refits once)."""
        for vid, point in steps:
            plan = self._set.plan_remove(vid) if point is None else self._set.plan_add(vid, point)
            self._set.commit(plan, point)
        self._refit()
        self._check_conditioning(removal=removal)

    def _transaction(self, change: Callable[[], None]) -> None:
        """Apply ``change`` all or nothing (see :func:`all_or_nothing`)."""
        all_or_nothing((self,), change)

    @one_thread()
    def move_via_point(self, vid: int, mu_bar: ArrayLike) -> None:
        """Change only the desired mean of point ``vid`` (a drag in output space)."""
        self._check_id(vid)
        mu = self._check_mean(mu_bar)
        old = self._set.via[vid].mu
        moved = self._set.move(vid, mu)
        if moved is not None:
            try:
                self._update_mean(*moved)
            except NotPositiveDefinite:
                self._set.move(vid, old)  # a rejected move leaves the model as it was
                self._moved_back()
                raise

    def _moved_back(self) -> None:
        """After a refused :meth:`_update_mean`: the batch model re-solves for the old means."""
        self._refit()

    @one_thread()
    def remove_via_point(self, vid: int) -> None:
        """Remove point ``vid``, restoring the reference point it replaced."""
        self._check_id(vid)
        self._transaction(lambda: self._remove(vid))

    def _remove(self, vid: int) -> None:
        self._update(self._set.plan_remove(vid), None)

    @one_thread()
    def remove_via_points(self, vids: Sequence[int]) -> None:
        """Remove several desired points at once: the same as :meth:`remove_via_point` for each
        in turn (each restores what it replaced), all or nothing, with ``alpha`` solved for once
        after the last (the batch model refits once). An empty sequence changes nothing."""
        ids = check_ids(vids, self._check_id)
        if ids:
            self._transaction(lambda: self._remove_many(ids))

    def _remove_many(self, ids: list[int]) -> None:
        """Desired points ``ids`` removed in turn (see :meth:`_in_turn`)."""
        self._in_turn([(vid, None) for vid in ids], removal=True)

    def _check_id(self, vid: int) -> None:
        if (
            isinstance(vid, (bool, np.bool_))
            or not isinstance(vid, (int, np.integer))
            or vid not in self._set.via
        ):
            raise ValueError(f"unknown via-point id {vid!r}")

    # ------------------------------------------------------------------ snapshots
    def _snapshot(self) -> dict[str, Any]:
        """The model's state before a change that may have to be undone bit-exactly.

        O(N D^2): the inverses are kept by reference with their deferred terms (an update
        replaces those and writes only outside the dense part ``B``), and folding the deferred
        terms into ``B`` is held off until :meth:`_release`; the kernel cache is recomputed on
        a restore (the same values: the kernel is evaluated elementwise). Snapshots nest: a
        caller's snapshot holds across the transactions of the changes it makes
        (:func:`all_or_nothing` over several models, e.g. both arms of
        :class:`ikmp.pose.DualArmPoseKMP`).
        """
        inverses = []
        for W in {id(self._Wm): self._Wm, id(self._Wc): self._Wc}.values():
            inverses.append((W, W.hold()))
        return {
            "set": self._set.copy(),
            "inverses": inverses,
            "Wm": self._Wm,
            "Wc": self._Wc,
            "coef": self._coef.copy(),
            "scalars": (self._next_id, self.n_refits, self._residual, self._cov_residual),
            # The caches, so that a refused change leaves later results bit-identical too.
            "caches": (list(self._qps), self._stopped),
        }

    def _restore(self, snap: dict[str, Any]) -> None:
        """Undo every change since :meth:`_snapshot` returned ``snap``."""
        self._set = snap["set"]
        self._K = rbf(self._set.s, self._set.s, self.kh)
        for W, state in snap["inverses"]:
            # Parts, a deletion's block swaps (the one write inside B while held) and version:
            # W is again what it was, so products kept for it hold again.
            W.restore(state)
        self._Wm, self._Wc = snap["Wm"], snap["Wc"]
        self._coef = snap["coef"]
        self._qps, self._stopped = snap["caches"]
        self._next_id, self.n_refits, self._residual, self._cov_residual = snap["scalars"]

    def _release(self, snap: dict[str, Any]) -> bool:
        """Keep the changes since :meth:`_snapshot`: fold what was held off.

        Returns True when the mean inverse folded its deferred terms into ``B``.
        """
        for W, _ in snap["inverses"]:
            W.release()
        folded = False
        for W in {id(self._Wm): self._Wm, id(self._Wc): self._Wc}.values():
            if W.fold_if_due():  # (not while an outer snapshot still holds it)
                folded = folded or W is self._Wm
        return folded

    # ------------------------------------------------------------------ updates (subclasses)
    def _update(self, plan: Plan, point: ViaPoint | None) -> None:
        """Apply a planned change: the batch model commits and refits.

        A refusal raises with the model half changed: callers run changes in a
        :meth:`_transaction` (or a mixture's), whose restore undoes them exactly.
        """
        self._set.commit(plan, point)
        self._refit()
        self._check_conditioning(removal=point is None)

    def _update_mean(self, slot: int, delta: FloatArray) -> None:
        self._refit()

    def _check_conditioning(self, removal: bool = False) -> None:
        """Reject a point set whose solve is inaccurate: the relative residual of the last mean
        solve (before refinement) past :data:`MAX_SOLVE_RESIDUAL` means ``K + lambda Sigma`` is
        numerically singular (condition number ~1e16) and no prediction would be reliable. The set
        a removal leaves has the looser bound :data:`MAX_REMOVAL_RESIDUAL`."""
        if not self._residual <= (MAX_REMOVAL_RESIDUAL if removal else MAX_SOLVE_RESIDUAL):
            raise NotPositiveDefinite(
                f"K + lambda Sigma is numerically singular (relative residual "
                f"{self._residual:.2g} of its solve): the desired points make the problem "
                "ill-conditioned (e.g. stiff points at almost the same input)"
            )

    def _build_inverse(self, lam: float, slack: int = 0) -> SymmetricInverse:
        M = kmp_matrix(self._K, self._set.sigma, lam, slack)
        return SymmetricInverse(spd_inverse(M), m=M.shape[0] - slack)

    def _refit(self) -> None:
        """Rebuild the kernel matrix and both inverses from the active set (Cholesky).

        O(N^3 D^3); the batch model does this on every change.
        """
        with process_threads():  # compute-bound: the process's BLAS threads
            self._factor()
        self._coef = self._mean_solve(self._Wm)
        self.n_refits += 1

    def _mean_solve(self, Wm: SymmetricInverse) -> FloatArray:
        """The mean coefficients ``(K + lambda_m Sigma)^-1 mu`` through a fresh inverse ``Wm``,
        refined; raises :class:`NotPositiveDefinite` when they overflow."""
        mu = self._set.mu.reshape(-1)
        with np.errstate(over="ignore", invalid="ignore"):
            coef = self._refine(Wm, self.lambda_mean, mu, Wm.dot(mu))
        if not np.all(np.isfinite(coef)):
            raise NotPositiveDefinite(
                "the solve of K + lambda Sigma overflowed (means too large for the covariances): "
                "rescale the data"
            )
        return coef

    def _kernel_matrix(self) -> FloatArray:
        """The scalar kernel matrix ``k(s_i, s_j)`` of the active set, ``(n, n)``."""
        return rbf(self._set.s, self._set.s, self.kh)

    def _factor(self) -> None:
        """The kernel matrix and both inverses of the active set (eqs. 2-4, Cholesky)."""
        self._K = self._kernel_matrix()
        try:
            Wm = self._build_inverse(self.lambda_mean)
            # Drop the old inverses before building the second one: at most three dense
            # (N D)^2 matrices exist at any time.
            self._Wm = self._Wc = Wm
            if self.lambda_cov != self.lambda_mean:
                self._Wc = self._build_inverse(self.lambda_cov)
        except NotPositiveDefinite as exc:
            raise ill_conditioned(exc, self._set) from None

    # ------------------------------------------------------------------ exact products
    def _matvec(self, lam: float, X: FloatArray) -> FloatArray:
        """``(K + lambda Sigma) X`` from the kernel cache, for X of shape (n D,) or (n D, m).

        O(n^2 D m); the dense ``(n D)^2`` matrix is never formed.
        """
        n, D = self._set.n, self.output_dim
        Xr = X.reshape(n, D, -1)
        sigma = self._set.sigma
        out = (self._K @ Xr.reshape(n, -1)).reshape(Xr.shape)
        out += lam * np.matmul(sigma, Xr)
        return out.reshape(X.shape)

    def _matvec_both(self, lam: float, x: FloatArray) -> tuple[FloatArray, FloatArray]:
        """``(K + lambda Sigma) x`` and ``|K + lambda Sigma| |x|`` for x of shape (n D,), reading
        the kernel cache once (the kernel is non-negative, so ``|K| = K``)."""
        n, D = self._set.n, self.output_dim
        X = x.reshape(n, D)
        XX = np.concatenate([X, np.abs(X)], axis=1)  # (n, 2 D)
        KX = self._K @ XX
        sigma = self._set.sigma
        Mx = KX[:, :D] + lam * np.matmul(sigma, X[:, :, None])[:, :, 0]
        Mx_abs = KX[:, D:] + lam * np.matmul(np.abs(sigma), XX[:, D:, None])[:, :, 0]
        return Mx.reshape(-1), Mx_abs.reshape(-1)

    def _cov_rhs_residual(self, kq: FloatArray, T: FloatArray) -> FloatArray:
        """``R = k*^T - (K + lambda_c Sigma) T`` in the layout of T, ``(Q D, n D)``.

        Row ``(q, b)`` of ``R`` is ``k*_qb - T_qb M`` (M is symmetric): one product with the
        kernel cache for all rows.
        """
        n, D = self._set.n, self.output_dim
        c = T.shape[0]
        Xr = np.ascontiguousarray(T.reshape(c, n, D).transpose(1, 2, 0))  # [i, a, (q, b)]
        MX = (self._K @ Xr.reshape(n, D * c)).reshape(n, D, c)
        MX += self.lambda_cov * np.matmul(self._set.sigma, Xr)
        R = -MX.transpose(2, 0, 1).reshape(c, n * D)
        R4 = R.reshape(kq.shape[0], D, n, D)
        for a in range(D):
            R4[:, a, :, a] += kq
        return R

    def _refine(
        self,
        W: SymmetricInverse,
        lam: float,
        b: FloatArray,
        x: FloatArray,
        may_stop: bool = False,
        known: tuple[FloatArray, FloatArray] | None = None,
    ) -> FloatArray:
        """One step of iterative refinement of ``x ~ (K + lambda Sigma)^-1 b`` with the inverse W.

        The residual is computed with the exact matrix, so the refined solution is as accurate as a
        direct Cholesky solve even where the inverse has drifted or the point set is
        ill-conditioned (tiny ``sigma_bar``). Cost: one pass over W plus O(n^2 D). The relative
        residual before refinement, ``max|b - M x| / max|b|``, is kept in ``_residual``: it
        measures how well W inverts M on this right-hand side. ``may_stop``: ``x`` may already be
        accurate (not a plain product with W); it is returned as is when its componentwise
        backward error is at the rounding level; ``known`` gives its residual ``b - M x`` and
        ``|M| |x|``, computed exactly by the caller (an O(n D) update of the previous solve's, see
        :mod:`ikmp.instant`). ``_stopped`` records those of a solution returned unrefined.
        """
        self._stopped = None
        if known is not None:
            r, Mx_abs = known
        elif may_stop:  # M x and |M| |x| in one pass over the kernel cache
            Mx, Mx_abs = self._matvec_both(lam, x)
            r = b - Mx
        else:
            r = b - self._matvec(lam, x)
        self._residual = _relative(r, b)
        if may_stop:
            if _backward_error(r, Mx_abs, b) <= backward_tolerance(b.shape[0]):
                self._stopped = (r, Mx_abs)
                return x  # as accurate as a Cholesky solve: refinement would not improve it
        x = x + W.dot(r)
        # Ill-conditioned set: refinement converges with rate ~ the residual; two more steps
        # bring the solution to the accuracy of a direct solve (at most 10 when the residual
        # is between MAX_SOLVE_RESIDUAL and MAX_REMOVAL_RESIDUAL).
        for _ in range(_extra_steps(self._residual)):
            x = x + W.dot(b - self._matvec(lam, x))
        return x

    # ------------------------------------------------------------------ prediction, eq. (1)
    def _kernel_row(self, Sq: FloatArray) -> FloatArray:
        return rbf(Sq, self._set.s, self.kh)

    @one_thread()
    def predict_mean(self, s: ArrayLike) -> FloatArray:
        """Mean of eq. (1), ``k* (K + lambda_m Sigma)^-1 mu``.

        Parameters
        ----------
        s : (Q, I) queries ((Q,) when I == 1).

        Returns
        -------
        (Q, D) array.
        """
        Sq = as_inputs(s, "s", self.input_dim)
        with np.errstate(over="ignore", invalid="ignore"):
            mean = self._kernel_row(Sq) @ self._coef.reshape(self._set.n, self.output_dim)
        return _finite_prediction(mean)

    @one_thread()
    def predict(self, s: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Mean and covariance of eq. (1).

        ``cov = alpha (k(s*, s*) I - k* (K + lambda_c Sigma)^-1 k*^T)``.

        Parameters
        ----------
        s : (Q, I) queries ((Q,) when I == 1).

        Returns
        -------
        mean : (Q, D) array
        cov : (Q, D, D) array
        """
        Sq = as_inputs(s, "s", self.input_dim)
        kq = self._kernel_row(Sq)
        n, D = self._set.n, self.output_dim
        Q = kq.shape[0]
        cov = np.empty((Q, D, D))
        self._cov_residual = 0.0
        self._cov_unresolved = False  # (set by _quadratic_form)
        chunk = max(1, int(2**21 // (D * n * D)))
        with np.errstate(over="ignore", invalid="ignore"):
            mean = kq @ self._coef.reshape(n, D)
            if Q <= chunk:  # one batch: its products are kept for the next predict
                qp = self._query_products(Sq, kq)
                cov[:] = self._quadratic_form(kq, qp.T, qp.R)
                others = [
                    p for p in self._valid_products() if p.recurring and not _same_queries(p, Sq)
                ]
                self._qps = [qp, *others][:KEEP_QUERY_SETS]
            else:
                for q0 in range(0, Q, chunk):
                    kc = kq[q0 : q0 + chunk]
                    T = self._Wc.dot_kron(kc, D).reshape(-1, n * D)
                    R = self._cov_rhs_residual(kc, T)
                    cov[q0 : q0 + chunk] = self._quadratic_form(kc, T, R)
            cov = self.alpha * (np.eye(D)[None] - cov)
        return _finite_prediction(mean), _finite_prediction(cov)

    def _query_products(self, Sq: FloatArray, kq: FloatArray) -> QueryProducts:
        """``T = W_c (kq (x) I)`` and its exact residual ``R`` at queries ``Sq``.

        Kept ones (:data:`KEEP_QUERY_SETS`) at the same queries, when the covariance inverse has
        not changed since or its changes were followed (:meth:`_valid_products`); else a product
        with ``W_c`` (over the rows the queries see) and the residual from the kernel cache.
        """
        for qp in self._valid_products():
            if _same_queries(qp, Sq) and np.array_equal(qp.kq, kq):
                qp.recurring = True
                return qp
        seen = any(s.shape == Sq.shape and np.array_equal(s, Sq) for s in self._seen)
        if not seen:
            self._seen = [Sq.copy(), *self._seen][:SEEN_QUERY_SETS]
        W, D = self._Wc, self.output_dim
        T = W.dot_kron(kq, D).reshape(kq.shape[0] * D, -1)
        R = self._cov_rhs_residual(kq, T)
        return QueryProducts(Sq.copy(), kq, T, R, W, W.version, recurring=seen)

    def _valid_products(self) -> list[QueryProducts]:
        """The kept query products that hold for the current covariance inverse."""
        W = self._Wc
        return [
            qp
            for qp in self._qps
            if qp.follows < MAX_FOLLOWS and qp.W is W and qp.version == W.version
        ]

    def _quadratic_form(self, kq: FloatArray, T: FloatArray, R: FloatArray) -> FloatArray:
        """``k* (K + lambda_c Sigma)^-1 k*^T`` per query, ``k* = kq[q] (x) I_D``, refined.

        ``T[(q, b), :] = (W k*^T)[:, b]`` (O(Q n^2 D^2)) and its exact residual ``R`` (see
        :meth:`_cov_rhs_residual`) are given; T and R are refined in place. One refinement step
        against the exact matrix is free (it needs no second pass over W, see the code). A query
        whose error bound is past :data:`COV_ERROR_TOL` first has its few dominant points
        corrected (:meth:`_stiff_correction`, no pass over W), then takes up to two refinement
        steps while the bound stays past it.
        """
        Q, n = kq.shape
        D = self.output_dim
        W, lam = self._Wc, self.lambda_cov
        self._cov_residual = max(self._cov_residual, _relative(R, kq))  # max|k*^T| = max|kq|
        # After the correction below, the error of query q's quadratic form is exactly
        # R_q^T M^-1 R_q, and since K (x) I is positive semi-definite, M >= lambda blockdiag(Sigma):
        # the error is at most sum_i R_qi^T (lambda Sigma_i)^-1 R_qi (error_terms). A query whose
        # bound is past COV_ERROR_TOL first has the points that dominate it corrected (no pass
        # over W), then takes a refinement step (one pass over W) while it stays past, at most
        # two; decided per query, so a result does not depend on the batch.
        P = self._set.precision / lam  # NaN where a covariance is singular: refine
        trP_i = np.einsum("iaa->i", P)
        trP = np.repeat(trP_i, D)  # per column (i, a) of R
        ill = np.arange(Q)
        corrected, steps = False, 0
        while True:
            rows = (ill[:, None] * D + np.arange(D)).reshape(-1)
            Rr = R if ill.size == Q else R[rows]
            # First the looser sum_i trace(P_i) |R_qi|^2 in one product (most queries stop
            # here), then the bound point by point for the queries that one does not clear.
            ill = ill[~(((Rr * Rr) @ trP).reshape(-1, D).max(axis=1) <= COV_ERROR_TOL)]
            if not ill.size:
                break
            terms = error_terms(R.reshape(Q, D, n, D)[ill], P, trP_i)
            keep = ~(terms.sum(axis=2).max(axis=1) <= COV_ERROR_TOL)
            ill, terms = ill[keep], terms[keep]
            if not ill.size:
                break
            if not corrected:
                corrected = True
                if self._stiff_correction(ill, terms.max(axis=1), T, R):
                    continue  # (the bound of those queries again)
            if steps == 2:
                self._cov_unresolved = True  # (iKMP then probes its covariance inverse)
                break
            steps += 1
            rows = (ill[:, None] * D + np.arange(D)).reshape(-1)
            T[rows] += W.rdot(R[rows])
            R[rows] = self._cov_rhs_residual(kq[ill], T[rows])
            # A step that grew the residual: W no longer preconditions (drifted), and the
            # drift guard of iKMP refits it on this residual.
            self._cov_residual = max(self._cov_residual, _relative(R, kq))
        # One more refinement step without reading W: for any T with R = k*^T - M T,
        # k* M^-1 k*^T = k* T + T^T R + R^T M^-1 R (for T = W k*^T, k* T + T^T R = k* (T + W R)).
        T4 = T.reshape(Q, D, n, D)
        out = np.matmul(kq[:, None, None, :], T4)[:, :, 0, :]  # [q, b, c] = k*_c . T_b
        T3 = T.reshape(Q, D, n * D)
        out += np.matmul(R.reshape(Q, D, n * D), T3.transpose(0, 2, 1))  # [q, b, c] = T_c . R_b
        return 0.5 * (out + out.transpose(0, 2, 1))

    def _stiff_correction(
        self, ill: npt.NDArray[np.intp], terms: FloatArray, T: FloatArray, R: FloatArray
    ) -> bool:
        """Block Jacobi at the points that dominate the error bound of queries ``ill``.

        A stiff desired point (``sigma_bar = 1e-9 I``) weighs its residual by ``1e9`` in the
        bound of :meth:`_quadratic_form`, while ``M^-1`` is far smaller there (the neighbours
        carry it), so the bound can pass the tolerance with an error far below it. For each such
        point ``i`` of query ``q`` (term ``terms[q, i]`` past ``COV_ERROR_TOL /``
        :data:`STIFF_SHARE`, at most :data:`MAX_STIFF` points) ``T_qi += R_qi M_ii^-1`` zeroes
        ``R_qi``, and ``R_q -= dT_qi (K_i. (x) I)`` keeps ``R`` exact: one kernel-cache row per
        point instead of a pass over ``W``, and a choice made per query. Returns whether any
        point was corrected.
        """
        n, D = self._set.n, self.output_dim
        pick = terms > COV_ERROR_TOL / STIFF_SHARE  # (q, i), per query
        if not pick.any() or pick.sum(axis=1).max() > MAX_STIFF:
            return False
        if not (T.flags.c_contiguous and R.flags.c_contiguous):  # (updated through views)
            return False
        slots = np.flatnonzero(pick.any(axis=0))
        K, lam, sigma = self._K, self.lambda_cov, self._set.sigma[slots]
        Mss = K[slots, slots][:, None, None] * np.eye(D) + lam * sigma
        Minv = np.linalg.inv(Mss)  # (S, D, D), symmetric positive definite blocks
        Q = T.shape[0] // D
        R4, T4 = R.reshape(Q, D, n, D), T.reshape(Q, D, n, D)
        # dT[q, b, s, :] = R[q, b, s, :] M_ss^-1 where query q picked s, else exactly 0
        dT = np.matmul(R4[ill][:, :, slots, None, :], Minv)[..., 0, :]
        dT *= pick[:, None, slots, None]
        Ks = K[slots].T  # (n, S)
        for q, d in zip(ill, dT, strict=True):  # d: [b, s, a]
            T4[q][:, slots] += d
            R4[q] -= Ks @ d  # [b, i, a] = sum_s K[s, i] d[b, s, a]
            R4[q][:, slots] -= lam * np.matmul(d[:, :, None, :], sigma)[:, :, 0, :]
        return True


class KMP(KMPBase):
    """Batch KMP: every change of the desired points rebuilds and re-inverts ``K + lambda Sigma``.

    The baseline of the paper's Tables I-IV; ``O(N^3 D^3)`` per change. Same parameters and methods
    as :class:`KMPBase`.
    """
