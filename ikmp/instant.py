"""Instant KMP (Section III): the inverses of ``K + lambda Sigma`` updated, never recomputed.

A desired point changes one block row and column of ``K + lambda Sigma``. Removing the point it
replaces is the block downdate of eq. (12) (Proposition 1), adding it is the bordered inverse of
eq. (15); a replacement does both at one slot as a single symmetric rank-2D update of the inverse,
O(N^2 D^3) instead of the O(N^3 D^3) of a refit. Points are kept in slot order rather than
permuted to the end: the prediction does not depend on the order of ``L``. The rank-2D terms are
kept as a deferred low-rank correction of the inverse (:class:`~ikmp._inverse.SymmetricInverse`)
and folded into the dense matrix every few dozen updates, so an update reads the inverse once
instead of reading and rewriting it.

Accuracy. An explicit inverse updated in place is less accurate than a Cholesky solve when the
problem is ill-conditioned (a smooth kernel and ``sigma_bar = 1e-9 I``): removing a stiff point
subtracts two huge terms. Every solve through the inverse is therefore refined against the exact
``K + lambda Sigma`` (a product with the cached N x N scalar kernel matrix, never the dense
matrix), which brings predictions to the accuracy of a direct solve: one step, none when the
componentwise backward error is already at the rounding level of the residual
(:func:`ikmp.kmp.backward_tolerance`; an append solved by block elimination on the previous
solution, for a point the others barely see), more for an ill-conditioned set (see
:mod:`ikmp.kmp`). Because the inverse only has to precondition refinement, kernel values of a new
point too small to matter are dropped (:func:`kernel_support`, a residual of at most ~1e-13
added): an update reads only the rows of the inverse for the points the new one sees. A point
that none sees (a far local model of a mixture) is appended and deleted in O(N D): the inverse
gains or loses a diagonal block and the mean solve's exact residual is updated from the exact
kernel values (:func:`appended_residual`, :func:`deleted_residual`) instead of being recomputed
with the kernel cache. The covariance products of the last query sets
(:class:`~ikmp.kmp.QueryProducts`, :data:`~ikmp.kmp.KEEP_QUERY_SETS`) are carried through
every update by block elimination (:func:`appended_products`, :func:`deleted_products`), so a
prediction at the same queries (a plot, a drag) needs no product of the kernel cache with all
its columns.

Drift guard. Every ``check_every`` operations the model measures the relative residual
``||(K + lambda Sigma) W v - v|| / ||v||`` of each inverse ``W`` on a random probe ``v``, and every
update and prediction measures it on its own right-hand sides. When it exceeds
``max(max_residual_growth * rho_0, residual_floor)``, with ``rho_0`` its residual right after its
last refit, that inverse is refit by Cholesky (the other one, still within its bound, is kept:
one factorisation instead of two when the lambdas differ). Below that bound refinement converges
with rate ~ the residual (a residual past ``kmp.REFINE_MORE`` gets two more steps), so the
default floor 1e-4 leaves an error ~1e-12 relative while sparing ill-conditioned sets (tiny
``sigma_bar``) needless O(N^3) refits. A Schur complement (or downdated block) that is not
positive definite also falls back to a refit; both events are logged on the ``ikmp`` logger and
counted in ``n_refits``.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import numpy as np
import numpy.typing as npt
from numpy.typing import ArrayLike

from ._blas import one_thread, process_threads
from ._inverse import (
    NotPositiveDefinite,
    SymmetricInverse,
    chol_inv,
    padded_square,
    slack_points,
)
from ._validation import FloatArray, as_count, positive
from .kernels import rbf
from .kmp import MAX_FOLLOWS, KMPBase, QueryProducts, ill_conditioned, log
from .reference import ReferenceTrajectory
from .viapoints import Plan, ViaPoint


def _kron_T(k: FloatArray, X: FloatArray, D: int) -> FloatArray:
    """``(k (x) I_D)^T X`` for X of shape ``(n D, c)``: ``(D, c)``."""
    n = k.shape[0]
    return (k @ X.reshape(n, -1)).reshape(D, -1)


def replace_factors(
    W: SymmetricInverse, j: int, k: FloatArray, G: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Eq. (12) at slot ``j`` followed by eq. (15) at slot ``j``, as one rank-2D term.

    Parameters
    ----------
    W : the current inverse ``(K + lambda Sigma)^-1``, ``(n D, n D)``.
    j : slot whose block row and column are replaced.
    k : (n,) kernel values ``k(s_i, s_new)`` with ``k[j] = 0`` (``E = k (x) I_D``, eq. 14).
    G : (D, D) new diagonal block ``k(s, s) I + lambda Sigma_bar``.

    Returns
    -------
    U : (n D, 2 D) and C : (2 D, 2 D) with new inverse ``W + U C U^T``.

    With ``w = W[:, J]``, the downdate of eq. (12) is ``W' = W - w W_JJ^-1 w^T`` (zero in row and
    column ``J``); with ``u = W' E`` and the Schur complement ``Gamma = G - E^T u``, eq. (15) adds
    ``v Gamma^-1 v^T`` where ``v = u`` off ``J`` and ``-I`` on ``J``.
    """
    D = G.shape[0]
    J = slice(j * D, (j + 1) * D)
    w = W.columns(j, D)
    WJJ_inv = chol_inv(w[J], "the removed block of the inverse (eq. 12)")
    WE = W.dot_kron(k[None, :], D)[0].T  # (n D, D), one read of the inverse
    u = WE - w @ (WJJ_inv @ _kron_T(k, w, D).T)
    Gamma = G - _kron_T(k, u, D)
    Gamma_inv = chol_inv(Gamma, "the Schur complement (eq. 15)")
    v = u
    v[J] = -np.eye(D)
    U = np.concatenate([w, v], axis=1)
    C = np.zeros((2 * D, 2 * D))
    C[:D, :D] = -WJJ_inv
    C[D:, D:] = Gamma_inv
    return U, C


def append_factors(
    W: SymmetricInverse, k: FloatArray, G: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Eq. (15): ``u = A^-1 E`` and ``Gamma^-1`` with ``Gamma = G - F A^-1 E``, ``E = k (x) I``."""
    D = G.shape[0]
    if not k.any():  # a point the others do not see (truncated): u = 0, Gamma = G
        return np.zeros((W.size, D)), chol_inv(G, "the Schur complement (eq. 15)")
    u = W.dot_kron(k[None, :], D)[0].T
    return u, chol_inv(G - _kron_T(k, u, D), "the Schur complement (eq. 15)")


def _decoupled(w: FloatArray, J: slice) -> bool:
    """Whether block column ``w = W[:, J]`` of an inverse is zero off block ``J``."""
    return not (w[: J.start].any() or w[J.stop :].any())


def appended_residual(
    r: FloatArray,
    Mx_abs: FloatArray,
    coef: FloatArray,
    k: FloatArray,
    y: FloatArray,
    G: FloatArray,
    mu_bar: FloatArray,
) -> tuple[FloatArray, FloatArray]:
    """Residual ``b - M x`` and ``|M| |x|`` of ``x = [coef, y]`` after an append, in O(n D).

    ``M`` gains the border ``k (x) I_D`` (exact kernel values, ``k`` of shape ``(n,)``) and the
    diagonal block ``G``; ``r`` and ``Mx_abs`` are those of ``coef`` for the previous ``M``
    (computed exactly). Used when the truncated inverse couples the new point to no other
    (eq. 15 with ``u = 0``): the block elimination leaves ``coef`` as it was.
    """
    n, D = k.shape[0], y.shape[0]
    C = coef.reshape(n, D)
    r_old = r.reshape(n, D) - k[:, None] * y[None, :]
    r_new = mu_bar - k @ C - G @ y
    a_old = Mx_abs.reshape(n, D) + k[:, None] * np.abs(y)[None, :]
    a_new = k @ np.abs(C) + np.abs(G) @ np.abs(y)
    return np.concatenate([r_old.reshape(-1), r_new]), np.concatenate([a_old.reshape(-1), a_new])


def _without(n: int, j: int) -> npt.NDArray[np.intp]:
    """Slot order after deleting slot ``j`` of ``n`` (the last slot moves into ``j``)."""
    idx = np.arange(n)
    idx[j] = n - 1
    return idx[: n - 1]


def deleted_residual(
    r: FloatArray, Mx_abs: FloatArray, coef: FloatArray, k: FloatArray, j: int
) -> tuple[FloatArray, tuple[FloatArray, FloatArray]] | None:
    """``x`` = ``coef`` without slot ``j``, its residual and ``|M| |x|`` after the deletion, O(n D).

    ``k`` is the deleted point's exact coupling column (``k[j] = 0``); ``r`` and ``Mx_abs`` are
    those of ``coef`` before. None when the deleted point's terms dominate a row (subtracting
    them would cancel the digits of the rest): the caller then computes them.
    """
    n = k.shape[0]
    D = coef.shape[0] // n
    C = coef.reshape(n, D)
    t = k[:, None] * C[j][None, :]
    a = Mx_abs.reshape(n, D)
    if np.any(np.abs(t) > 0.5 * a):
        return None
    idx = _without(n, j)
    r_new = (r.reshape(n, D) + t)[idx].reshape(-1)
    a_new = (a - np.abs(t))[idx].reshape(-1)
    return C[idx].reshape(-1), (r_new, a_new)


def _kron_col(k: FloatArray, D: int) -> FloatArray:
    """``k (x) I_D`` as a dense ``(n D, D)`` array (a border of ``M``)."""
    E = np.zeros((k.shape[0], D, D))
    for a in range(D):
        E[:, a, a] = k
    return E.reshape(-1, D)


def appended_products(
    qp: QueryProducts,
    k: FloatArray,
    kq_new: FloatArray,
    Gamma_inv: FloatArray,
    G: FloatArray,
    W: SymmetricInverse,
    coupled: tuple[FloatArray, ...] | None = None,
    slot: int | None = None,
) -> QueryProducts:
    """The query products after a point is bordered onto ``M`` (eq. 15), O(Q n D^2).

    Block elimination on the kept ``T``: with ``u = W E~`` and ``Gamma`` of eq. (15) (``E~``
    the truncated coupling the inverse used), the new point's rows are
    ``tau^T = (k*_new^T - T E~) Gamma^-T`` and the others ``T - tau^T u^T``, as ``W_new k*^T``
    would give; the exact residual follows from ``M``'s new border ``k (x) I_D`` (exact kernel
    values) and diagonal block ``G``, and from ``M u`` (see :class:`~ikmp.kmp.QueryProducts`):
    ``R - tau^T (k (x) I)^T + tau^T (M u)^T`` for the old columns. Every term over all of ``T``
    is one matrix product (BLAS), so the cost stays that of reading ``T`` and ``R`` however
    many queries (a plot's hundreds).

    ``coupled``: ``(k~, u, M u)``, or None for a point the inverse couples to no other
    (``u = 0``). ``slot``: the slot the point takes after a deletion there
    (:func:`deleted_products` with ``keep_slot``), else it is appended.
    """
    Q, n = qp.kq.shape
    D = G.shape[0]
    T4 = qp.T.reshape(Q, D, n, D)
    rhs = kq_new[:, None, None] * np.eye(D)  # [q, b, a]: k*_new^T in the rows' layout
    if coupled is not None:
        kt, u, Mu = coupled
        rhs = rhs - kt @ T4  # [q, b, a] = sum_i kt_i T4[q, b, i, a]
    tau = rhs @ Gamma_inv.T  # [q, b, a] = (k*_new^T - T E~) Gamma^-T
    tf = tau.reshape(Q * D, D)
    E = _kron_col(k, D)
    m = n * D
    cols = m if slot is not None else m + D
    T = np.empty((Q * D, cols))
    R = np.empty((Q * D, cols))
    if coupled is not None:
        np.subtract(qp.T, tf @ u.T, out=T[:, :m])
        np.add(qp.R, tf @ (Mu - E).T, out=R[:, :m])
    else:
        T[:, :m] = qp.T
        np.subtract(qp.R, tf @ E.T, out=R[:, :m])
    # The new point's columns: k*_new^T - sum_i k_i T_i - tau G^T (T_i: the old columns after
    # the elimination; at `slot` itself k is 0, so the slot's old zeros do not enter).
    Rn = kq_new[:, None, None] * np.eye(D) - k @ T[:, :m].reshape(Q, D, n, D) - tau @ G.T
    c = slice(slot * D, (slot + 1) * D) if slot is not None else slice(m, m + D)
    T[:, c] = tf
    R[:, c] = Rn.reshape(Q * D, D)
    if slot is not None:
        kq = qp.kq.copy()
        kq[:, slot] = kq_new
    else:
        kq = np.concatenate([qp.kq, kq_new[:, None]], axis=1)
    return _followed(qp, kq, T, R, W)


def deleted_products(
    qp: QueryProducts,
    k: FloatArray,
    j: int,
    W: SymmetricInverse,
    coupled: tuple[FloatArray, ...] | None = None,
    keep_slot: bool = False,
) -> QueryProducts:
    """The query products after deleting slot ``j`` (eq. 12), O(Q n D^2).

    Block elimination on the kept ``T``: ``T_r - T_J W_JJ^-T w_r^T`` for the kept rows ``r``
    (``w = W[:, J]``), as the downdated inverse would give; the exact residual gains the deleted
    point's coupling ``k (x) I_D`` (``k[j] = 0``) times ``T_J`` and ``M_rr w_r`` times the
    correction (one matrix product for both). ``coupled``: ``(w, W_JJ^-1, M w)`` with ``w`` zero
    in block ``J``, or None for a point the inverse couples to no other. The last slot moves
    into ``j``, unless ``keep_slot`` (a replacement: slot ``j`` is left zero for
    :func:`appended_products`).
    """
    Q, n = qp.kq.shape
    D = qp.T.shape[0] // Q
    J = slice(j * D, (j + 1) * D)
    TJ = qp.T[:, J]  # (Q D, D)
    E = _kron_col(k, D)
    if coupled is not None:
        w, WJJ_inv, Mw = coupled
        Z = TJ @ WJJ_inv.T  # T_J W_JJ^-T
        T = qp.T - Z @ w.T
        R = qp.R + np.concatenate([TJ, Z], axis=1) @ np.concatenate([E, Mw], axis=1).T
    else:
        T = qp.T
        R = qp.R + TJ @ E.T
    if keep_slot:
        T = T.copy() if coupled is None else T
        T[:, J] = 0.0
        R[:, J] = 0.0
        return _followed(qp, qp.kq, T, R, W)
    last = n - 1
    m = last * D
    Tn = T[:, :m].copy()
    Rn = R[:, :m].copy()
    kq = qp.kq[:, :last].copy()
    if j != last:  # the last slot moves into j (eq. 9's permutation)
        L = slice(m, m + D)
        Tn[:, J] = T[:, L]
        Rn[:, J] = R[:, L]
        kq[:, j] = qp.kq[:, last]
    return _followed(qp, kq, Tn, Rn, W)


def _followed(
    qp: QueryProducts, kq: FloatArray, T: FloatArray, R: FloatArray, W: SymmetricInverse
) -> QueryProducts:
    """The products after one more followed update (``T``, ``R`` of shape ``(Q D, n D)``)."""
    return QueryProducts(qp.Sq, kq, T, R, W, W.version, qp.follows + 1, qp.recurring)


def kernel_support(k: FloatArray, max_trace: float, lam: float) -> FloatArray:
    """The kernel values ``k`` of a new point with those too small to matter set to zero.

    Far from its inputs the kernel underflows only beyond ``(745 / kh)^0.5``, so an update would
    read the whole inverse for values like 1e-40. Dropping ``|k_i| <= tau`` makes the updated
    inverse that of a matrix ``M~`` differing from ``M = K + lambda Sigma`` by a border of norm
    at most ``sqrt(n) tau``. Since ``M >= lambda blockdiag(Sigma)``, ``||M^-1|| <= 1 / (lambda
    sigma_min)`` with ``1 / sigma_min <= max_trace = max_i trace(Sigma_i^-1)`` (over the current
    points and the new one), and ``tau = TRUNCATION lambda sigma_min / sqrt(n)`` bounds the
    residual this adds, ``||I - M M~^-1||``, by ~``TRUNCATION``: far below the residual of the
    inverse itself (1e-10-1e-8 on these problems), which every solve is refined against (with
    the exact kernel).
    """
    if not (np.isfinite(max_trace) and max_trace > 0):
        return k
    tau = TRUNCATION * lam / (max_trace * np.sqrt(k.shape[0]))
    return np.where(np.abs(k) > tau, k, 0.0)


#: Bound on the residual a truncated kernel row adds to the inverse (see :func:`kernel_support`).
TRUNCATION = 1e-13

#: A batch of updates (``add_via_points``, ``remove_via_points``) of more than ``m /
#: FOLLOWS_PER_RECOMPUTE`` points (``m = n D``, the inverse's size) drops the kept query
#: products instead of following them through each update: following costs O(Q m) an update
#: (:func:`appended_products`, :func:`deleted_products`, with a large constant), computing them
#: afresh at the next prediction O(Q m^2) once. ``python scripts/bench_follow.py`` times both
#: sides of the threshold (Q = 5-200 queries).
FOLLOWS_PER_RECOMPUTE = 200


class InstantKMP(KMPBase):
    """KMP whose adaptations are incremental block-inverse updates (iKMP, Section III).

    Same parameters as :class:`~ikmp.KMP`, plus the drift guard (see the module docstring).

    Parameters
    ----------
    check_every : int
        Operations between two residual checks.
    max_residual_growth : float
        Refit when the residual grows this many times above its value after the last refit...
    residual_floor : float
        ... and above this absolute floor.
    max_rank : int
        Bound on the rank of the deferred correction: past ``max_rank / 2`` it is compressed
        to its numerical rank (changes that undo one another cancel) and folded into the dense
        inverse when more than ``max_rank / 2`` remains (every ``max_rank / 4D`` replacements
        that do not cancel); see :meth:`ikmp._inverse.SymmetricInverse.fold_if_due`.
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
        check_every: int = 50,
        max_residual_growth: float = 10.0,
        residual_floor: float = 1e-4,
        max_rank: int = 96,
    ) -> None:
        self.check_every = as_count(check_every, "check_every", 1)
        self.max_rank = as_count(max_rank, "max_rank", 0)
        self.max_residual_growth = positive(max_residual_growth, "max_residual_growth")
        self.residual_floor = positive(residual_floor, "residual_floor")
        self._ops = 0
        self._dirty = False
        self._moved = False
        self._rho0: tuple[float, float] = (0.0, 0.0)
        self._columns: dict[int, FloatArray] = {}
        #: (coef, version of W_m, r, |M| |coef|) of the last unrefined mean solve, else None.
        #: The count is that of updates the residual was carried through (see MAX_FOLLOWS).
        self._mres: tuple[FloatArray, int, FloatArray, FloatArray, int] | None = None
        self._Bmu: FloatArray
        self._Kbuf: FloatArray
        super().__init__(
            ref, kh=kh, lambda_mean=lambda_mean, lambda_cov=lambda_cov, alpha=alpha, zeta=zeta
        )

    def get_params(self) -> dict[str, object]:
        return {
            **super().get_params(),
            "check_every": self.check_every,
            "max_residual_growth": self.max_residual_growth,
            "residual_floor": self.residual_floor,
            "max_rank": self.max_rank,
        }

    def _snapshot(self) -> dict[str, Any]:
        snap = super()._snapshot()
        snap["instant"] = (
            self._Bmu.copy(),
            dict(self._columns),
            self._ops,
            self._dirty,
            self._moved,
            self._rho0,
            self._mres,
        )
        return snap

    def _restore(self, snap: dict[str, Any]) -> None:
        super()._restore(snap)
        self._Kbuf = self._K  # a new array: room to grow is made again on the next append
        Bmu, columns, self._ops, self._dirty, self._moved, self._rho0, self._mres = snap["instant"]
        self._Bmu, self._columns = Bmu, columns

    def _release(self, snap: dict[str, Any]) -> bool:
        qps = self._valid_products()
        version = self._Wc.version
        folded = super()._release(snap)
        if folded:
            self._Bmu = self._Wm.B @ self._set.mu.reshape(-1)
        if self._Wc.version != version:  # a fold rewrites W's parts, not W: the products hold
            qps = [replace(qp, version=self._Wc.version) for qp in qps]
        self._qps = qps
        return folded

    def _follow_products(
        self,
        plan: Plan,
        prepared: list[tuple[FloatArray, FloatArray]],
        supports: list[FloatArray],
        J: slice,
    ) -> tuple[FloatArray, ...] | None:
        """What the query products need from the system before an update (see
        :func:`appended_products` and :func:`deleted_products`): products of the covariance
        matrix ``M`` with the update's columns of the inverse, one kernel-cache product with
        ``D`` (``2 D`` for a replacement) columns instead of ``Q D`` at the next prediction.
        None when the inverse couples the point to no other."""
        X, Y = prepared[-1]
        D = J.stop - J.start
        lam = self.lambda_cov
        if plan.kind == "append":
            if not supports[-1].any():
                return None
            return (supports[-1], X, self._matvec(lam, X))
        if plan.kind == "delete":
            if _decoupled(X, J):
                return None
            w = X.copy()
            w[J] = 0.0
            return (w, Y, self._matvec(lam, w))  # Y = W_JJ^-1
        # A replacement: U = [w, v] and C = blockdiag(-W_JJ^-1, Gamma^-1) (replace_factors).
        wu = X.copy()
        wu[J] = 0.0
        M_wu = self._matvec(lam, wu)
        return (wu[:, :D], -Y[:D, :D], M_wu[:, :D], wu[:, D:], M_wu[:, D:])

    def _mean_residual(self) -> tuple[FloatArray, FloatArray] | None:
        """Exact ``(mu - M coef, |M| |coef|)`` of the current coefficients, when known."""
        c = self._mres
        if c is not None and c[0] is self._coef and c[1] == self._Wm.version:
            if c[4] < MAX_FOLLOWS:
                return c[2], c[3]
        return None

    # ------------------------------------------------------------------ guard
    def residuals(self) -> tuple[float, float]:
        """Relative residuals ``||M W v - v|| / ||v||`` of the mean and covariance inverses."""
        rng = self._rng()
        rho_m = self._probe(self._Wm, self.lambda_mean, rng)
        if self._Wc is self._Wm:
            return rho_m, rho_m
        return rho_m, self._probe(self._Wc, self.lambda_cov, rng)

    def _probe(self, W: SymmetricInverse, lam: float, rng: np.random.Generator) -> float:
        """``||M W v - v|| / ||v||`` on a random probe ``v`` (max norms)."""
        v = rng.standard_normal(W.size)
        r = self._matvec(lam, W.dot(v)) - v
        return float(np.max(np.abs(r)) / np.max(np.abs(v)))

    def _build_inverse(self, lam: float, slack: int = 0) -> SymmetricInverse:
        # Room for appended points before the buffer has to grow (a copy).
        W = super()._build_inverse(lam, slack_points(self._set.n) * self.output_dim)
        W.max_rank = self.max_rank
        return W

    def _kernel_matrix(self) -> FloatArray:
        # Room for appends, as in the inverses' buffers (made before the inverses: the copy
        # does not raise the peak memory of a refit).
        n = self._set.n
        self._Kbuf = padded_square(super()._kernel_matrix(), n + slack_points(n))
        return self._Kbuf[:n, :n]

    def _refit(self, which: tuple[int, ...] = (0, 1)) -> None:
        """Refit by Cholesky: both inverses, or only those in ``which`` (0 mean, 1 covariance)
        when the drift guard finds the other one still within its bound (one factorisation
        instead of two when the lambdas differ). One shared inverse is refit whole."""
        if len(which) == 2 or self._Wc is self._Wm:
            super()._refit()
            self._mean_inverse_renewed()
            self._rho0 = self.residuals()
            self._dirty = False
            return
        (w,) = which
        lam = self.lambda_cov if w else self.lambda_mean
        with process_threads():  # compute-bound, as super()._refit's factorisations
            try:
                W = self._build_inverse(lam)  # the kernel cache is exact: kept
            except NotPositiveDefinite as exc:
                raise ill_conditioned(exc, self._set) from None
        rho0 = list(self._rho0)
        rho0[w] = self._probe(W, lam, self._rng())
        if w:  # the kept query products were for the old inverse: they lapse
            self._Wc = W
        else:
            self._Wm, self._coef = W, self._mean_solve(W)
            self._mean_inverse_renewed()
        self._rho0 = (rho0[0], rho0[1])
        self.n_refits += 1

    def _mean_inverse_renewed(self) -> None:
        """What is kept for the mean inverse, after a refit made it afresh and solved the
        current means (so drags have nothing left to re-solve)."""
        self._Bmu = self._Wm.B @ self._set.mu.reshape(-1)
        self._columns.clear()
        self._moved = False

    def _bounds(self) -> list[float]:
        """Residual bounds of the mean and covariance inverses (see the module docstring)."""
        return [max(self.max_residual_growth * r0, self.residual_floor) for r0 in self._rho0]

    def _check(self, residual: float, which: int, what: str) -> bool:
        """Refit when ``residual`` (of inverse ``which``: 0 mean, 1 covariance) is past its bound.

        Returns True when it refit.
        """
        bound = self._bounds()[which]
        if residual <= bound:
            return False
        log.info("iKMP: residual %.3g of %s exceeds %.3g; refitting", residual, what, bound)
        self._refit((which,))
        return True

    @one_thread()
    def predict(self, s: ArrayLike) -> tuple[FloatArray, FloatArray]:
        mean, cov = super().predict(s)
        residual = self._cov_residual
        if self._cov_unresolved:
            # Refinement left an error bound past the tolerance: a loose bound (stiff points),
            # or a covariance inverse that no longer preconditions (drifted by updates that only
            # the mean solve's residual watches). A probe of it tells the two apart.
            residual = max(residual, self._probe(self._Wc, self.lambda_cov, self._rng()))
        if self._check(residual, 1, "the covariance solve"):
            mean, cov = super().predict(s)
        return mean, cov

    def _rng(self) -> np.random.Generator:
        """The probes' generator (seeded by the operation count: results are reproducible)."""
        return np.random.default_rng(self._ops)

    def _tick(self) -> None:
        """Count an operation; every ``check_every`` run the drift guard.

        The guard checks both inverses on a random probe (refit past the bound) and, after drags,
        re-solves the mean coefficients from the current means (drags accumulate rounding).
        """
        self._ops += 1
        if self._ops % self.check_every:
            return
        if self._dirty:
            rho = self.residuals()
            bound = self._bounds()
            past = tuple(w for w in (0, 1) if rho[w] > bound[w])
            if past:
                log.info(
                    "iKMP drift guard: residuals %.3g/%.3g exceed %.3g/%.3g; refitting",
                    rho[0],
                    rho[1],
                    bound[0],
                    bound[1],
                )
                self._refit(past)  # (a mean refit re-solves from the current means)
            self._dirty = False
        if self._moved:
            mu = self._set.mu.reshape(-1)
            self._coef = self._refine(self._Wm, self.lambda_mean, mu, self._coef)
            self._Bmu = self._Wm.B @ mu
            self._moved = False

    # ------------------------------------------------------------------ updates
    def _kernel_update(self, plan: Plan, k: FloatArray | None) -> None:
        """Bring the kernel cache up to date with ``plan``, in place (a view of a buffer).

        ``k``: the new point's kernel values against the current points (entry ``plan.slot`` is
        overwritten with 1); None for a deletion.
        """
        K = self._K
        n = K.shape[0]
        if plan.kind == "delete":
            j, last = plan.slot, n - 1
            if j != last:
                K[[j, last]] = K[[last, j]]
                K[:, [j, last]] = K[:, [last, j]]
            self._K = self._Kbuf[:last, :last]
            return
        assert k is not None
        if plan.kind == "replace":
            j = plan.slot
        else:
            if n + 1 > self._Kbuf.shape[0]:
                self._Kbuf = padded_square(K, n + 1 + slack_points(n + 1))  # as the inverses'
            self._K = K = self._Kbuf[: n + 1, : n + 1]
            j = n
            k = np.append(k, 1.0)
        K[j, :] = k
        K[:, j] = k
        K[j, j] = 1.0

    def _mats(self) -> list[tuple[SymmetricInverse, float]]:
        mats = [(self._Wm, self.lambda_mean)]
        if self._Wc is not self._Wm:
            mats.append((self._Wc, self.lambda_cov))
        return mats

    def _update(self, plan: Plan, point: ViaPoint | None, solve: bool = True) -> None:
        """``solve=False``: update the inverses only, leaving the mean coefficients (and the
        operation count) to :meth:`_in_turn` after the last of several updates."""
        if plan.kind == "none":
            self._set.commit(plan, point)
            if solve:
                self._tick()
            return
        D = self.output_dim
        j, J = plan.slot, slice(plan.slot * D, (plan.slot + 1) * D)
        mats = self._mats()
        with np.errstate(over="ignore", invalid="ignore"):  # non-finite results: checked below
            self._incremental(plan, point, D, j, J, mats, solve)

    def _in_turn(self, steps: list[tuple[int, ViaPoint | None]], removal: bool) -> None:
        """Several changes in turn (see :meth:`KMPBase._in_turn`): the inverses updated by eqs.
        (12) and (15) for each, the mean coefficients solved for once, after the last; then each
        change counted as an operation (the drift guard runs on current coefficients)."""
        if len(steps) == 1:  # the single update (its solve may follow the previous one's)
            vid, point = steps[0]
            if point is None:
                self._remove(vid)
            else:
                self._add(vid, point)
            return
        if len(steps) * FOLLOWS_PER_RECOMPUTE > self._Wc.size:
            self._qps = []  # computed afresh by the next prediction: cheaper than following
        for vid, point in steps:
            plan = self._set.plan_remove(vid) if point is None else self._set.plan_add(vid, point)
            self._update(plan, point, solve=False)
        mu = self._set.mu.reshape(-1)
        with np.errstate(over="ignore", invalid="ignore"):  # non-finite results: checked
            self._coef = self._refine(self._Wm, self.lambda_mean, mu, self._Wm_mu(mu))
            self._mres = None
            self._finish_update(removal)
        for _ in range(len(steps) - 1):
            self._tick()

    def _Wm_mu(self, mu: FloatArray) -> FloatArray:
        """``W_m mu`` from the kept dense product ``B mu`` (no pass over ``B``)."""
        Wm = self._Wm
        return self._Bmu + (Wm.U @ (Wm.S @ (Wm.U.T @ mu)) if Wm.rank else 0.0)

    def _incremental(
        self,
        plan: Plan,
        point: ViaPoint | None,
        D: int,
        j: int,
        J: slice,
        mats: list[tuple[SymmetricInverse, float]],
        solve: bool = True,
    ) -> None:
        try:  # everything that can fail, before any state changes
            prepared: list[tuple[FloatArray, FloatArray]] = []
            supports: list[FloatArray] = []
            if plan.kind != "delete":
                assert plan.s is not None and plan.sigma is not None
                k = rbf(self._set.s, plan.s[None, :], self.kh)[:, 0]
                if plan.kind == "replace":
                    k[j] = 0.0
                assert plan.precision is not None
                # (np.maximum: a NaN of either side propagates, so no truncation is made)
                max_trace = float(np.maximum(self._set.max_trace(), np.trace(plan.precision)))
                for W, lam in mats:
                    G = np.eye(D) + lam * plan.sigma  # k(s, s) = 1
                    kt = kernel_support(k, max_trace, lam)
                    supports.append(kt)
                    if plan.kind == "replace":
                        prepared.append(replace_factors(W, j, kt, G))
                    else:
                        prepared.append(append_factors(W, kt, G))
            else:
                for W, _ in mats:
                    w = W.columns(j, D)
                    WJJ_inv = chol_inv(w[J], "the removed block of the inverse (eq. 12)")
                    prepared.append((w, WJJ_inv))
        except NotPositiveDefinite as exc:
            log.warning("iKMP incremental update failed (%s); refitting", exc)
            self._columns.clear()
            super()._update(plan, point)  # commit + Cholesky refit
            return
        mu_old = self._set.mu.reshape(-1).copy()
        # What an update that couples the point to no other (in the truncated inverse) can
        # follow in O(n D): the mean solve's residual and the kept query products.
        mres, qps = self._mean_residual(), self._valid_products()
        coef_old = self._coef
        if plan.kind != "append":
            k_old = self._K[j, :].copy()  # the exact coupling column of the point leaving slot j
            k_old[j] = 0.0
            if plan.kind == "delete":
                k = k_old
        follow = self._follow_products(plan, prepared, supports, J) if qps else None
        self._kernel_update(plan, None if plan.kind == "delete" else k)
        self._set.commit(plan, point)
        self._columns.clear()
        mu = self._set.mu.reshape(-1)
        Wm = self._Wm
        Bmu = self._Bmu
        folded = False  # whether the mean inverse folded its correction into B
        bordered = True  # whether an append wrote its border into the mean inverse's B
        for W, (X, Y) in zip((m for m, _ in mats), prepared, strict=True):
            if plan.kind == "replace":
                f = W.add(X, Y)  # B unchanged unless folded
            elif plan.kind == "append":
                f, b = W.append(X, Y)  # B gains the border of eq. (15), or zero rows
                if W is Wm:
                    bordered = b
            else:
                BJ, f = W.delete(j, D, X, Y)
                if W is Wm and not f:  # B loses block J, block `last` moves into J (eq. 9)
                    Bmu = Bmu - BJ @ mu_old[J]
                    L = slice(len(Bmu) - D, len(Bmu))
                    Bmu[J] = Bmu[L]
                    Bmu = Bmu[: len(Bmu) - D]
            if W is Wm:
                folded = f
        if folded:
            Bmu = Wm.B @ mu
        elif plan.kind == "replace":
            Bmu = Bmu + Wm.B_columns(j, D) @ (mu[J] - mu_old[J])
        elif plan.kind == "append" and not bordered:  # B gained zero rows and columns
            Bmu = np.concatenate([Bmu, np.zeros(D)])
        elif plan.kind == "append":
            uG = prepared[0][0] @ prepared[0][1]  # B's new border is -u Gamma^-1, Gamma^-1
            mu_new = mu[len(mu_old) :]
            Bmu = np.concatenate([Bmu - uG @ mu_new, prepared[0][1] @ mu_new - uG.T @ mu_old])
        self._Bmu = Bmu
        Wc = self._Wc
        followed = []
        for qp in qps:
            if plan.kind == "delete":
                followed.append(deleted_products(qp, k, j, Wc, follow))
                continue
            assert plan.s is not None and plan.sigma is not None
            G = np.eye(D) + self.lambda_cov * plan.sigma
            kq_new = rbf(qp.Sq, plan.s[None, :], self.kh)[:, 0]
            Gamma_inv = prepared[-1][1] if plan.kind == "append" else prepared[-1][1][D:, D:]
            coupled = follow
            if plan.kind == "replace":  # eq. (12) at slot j, then eq. (15) into it
                assert follow is not None
                qp = deleted_products(qp, k_old, j, Wc, follow[:3], keep_slot=True)
                coupled = (supports[-1], *follow[3:])
            slot = j if plan.kind == "replace" else None
            followed.append(appended_products(qp, k, kq_new, Gamma_inv, G, Wc, coupled, slot))
        self._qps = followed
        self._dirty = True
        if not solve:
            self._mres = None  # (the coefficients are solved for after the last update)
            return
        if plan.kind == "append":
            # Block elimination of eq. (15) on the previous (refined) solution: y for the new
            # point, the old coefficients corrected by u y. Its error is that of u, ~ the
            # inverse's residual times |u y|: tiny for a point the others barely see (a far local
            # model of a mixture), where refinement then stops at once (see KMPBase._refine).
            u, Gamma_inv = prepared[0]
            assert plan.mu is not None and plan.sigma is not None
            y = Gamma_inv @ (plan.mu - _kron_T(supports[0], coef_old[:, None], D)[:, 0])
            x = np.concatenate([coef_old - u @ y, y])
            known = None
            if mres is not None and not supports[0].any():  # u = 0: coef_old unchanged
                G = np.eye(D) + self.lambda_mean * plan.sigma
                known = appended_residual(*mres, coef_old, k, y, G, plan.mu)
        else:
            known = None
            kept = None
            if plan.kind == "delete" and mres is not None and _decoupled(prepared[0][0], J):
                kept = deleted_residual(*mres, coef_old, k, j)
            if kept is not None:  # the old solution without slot j, its residual known
                x, known = kept
            else:
                x = self._Wm_mu(mu)
        may_stop = known is not None or plan.kind == "append"
        self._coef = self._refine(Wm, self.lambda_mean, mu, x, may_stop, known)
        if self._stopped is None:
            self._mres = None
        else:  # carried through one more update, or computed afresh from the kernel cache
            follows = self._mres[4] + 1 if known is not None and self._mres is not None else 0
            self._mres = (self._coef, Wm.version, *self._stopped, follows)
        self._finish_update(removal=point is None)

    def _finish_update(self, removal: bool) -> None:
        """The checks after the mean coefficients were solved for an update (or several)."""
        # A refusal below leaves the model changed: the caller's transaction restores it.
        if not (np.isfinite(self._coef).all() and math.isfinite(self._residual)):
            log.warning("iKMP incremental update is not finite (overflow); refitting")
            self._refit()
        elif not self._check(self._residual, 0, "the updated mean solve"):
            self._tick()
        self._check_conditioning(removal=removal)

    def _moved_back(self) -> None:
        """A refused :meth:`_update_mean` changed nothing: nothing to re-solve."""

    def _update_mean(self, slot: int, delta: FloatArray) -> None:
        """A drag: only ``mu`` changes, so ``alpha += (K + lambda Sigma)^-1[:, J] delta``.

        The column block ``J`` of the inverse is refined once after each change of the inverse
        and cached, so a drag costs O(N D^2) per update.
        """
        D = self.output_dim
        x = self._columns.get(slot)
        if x is None:
            J = slice(slot * D, (slot + 1) * D)
            x = self._Wm.columns(slot, D)
            B = np.zeros_like(x)
            B[J] = np.eye(D)
            R = B - self._matvec(self.lambda_mean, x)
            if self._check(float(np.max(np.abs(R))), 0, "a column of the mean inverse"):
                return  # the refit solved for the current means already
            x = x + self._Wm.dot(R)
            self._columns[slot] = x
        mu = self._set.mu.reshape(-1)
        with np.errstate(over="ignore", invalid="ignore"):
            coef = self._coef + x @ delta
            # A mean moved back from far away (|delta| >> |mu|) cancels most of the
            # coefficients' digits; an overflow leaves nothing: re-solve from the means then.
            if np.max(np.abs(delta)) > 1e3 * np.max(np.abs(mu)) or not np.all(np.isfinite(coef)):
                kept = self._stopped, self._residual
                coef = self._refine(self._Wm, self.lambda_mean, mu, self._Wm.dot(mu))
                if not np.all(np.isfinite(coef)):
                    self._stopped, self._residual = kept  # refused: the model as it was
                    raise NotPositiveDefinite(
                        "the solve of K + lambda Sigma overflowed (means too large for the "
                        "covariances): rescale the data"
                    )
                self._Bmu = self._Wm.B @ mu
            else:
                self._Bmu += self._Wm.B_columns(slot, D) @ delta
        self._coef = coef
        self._moved = True
        self._tick()
