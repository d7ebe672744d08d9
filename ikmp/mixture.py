"""Mixture of instant KMPs (Section IV): local models over segments of L, fused by eq. (16)-(17)."""

from __future__ import annotations

import inspect
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Literal, TypeVar

import numpy as np
from numpy.typing import ArrayLike

from ._blas import one_thread
from ._validation import FloatArray, as_finite, as_inputs, as_spd
from .instant import InstantKMP
from .kmp import KMP, KMPBase, build_model
from .reference import OnReference, ReferenceTrajectory
from .viapoints import ViaPoint, check_ids, copy_points, replace_threshold

T = TypeVar("T")


def product_weights(cov: FloatArray, floor: float = 0.0) -> tuple[FloatArray, FloatArray]:
    """The weights of eq. (17) for local covariances ``cov`` ``(M, Q, D, D)``.

    Returns ``A_m = Sigma* Sigma_m^-1`` ``(M, Q, D, D)`` (they sum to ``I``) and
    ``Sigma* = (sum_m Sigma_m^-1)^-1`` ``(Q, D, D)``. The fused mean is ``sum_m A_m mu_m``: a
    weighted average, which cannot overflow where the local means are finite (``Sigma_m^-1 mu_m``
    can). ``floor`` is added to every local variance (``Sigma_m + floor I``) so that a local
    covariance that is exactly singular at a stiff desired point still has a precision.
    """
    C = np.asarray(cov, dtype=np.float64)
    if floor > 0:
        C = C + floor * np.eye(C.shape[-1])
    P = np.linalg.inv(C)
    P = np.asarray(0.5 * (P + np.swapaxes(P, -1, -2)), dtype=np.float64)
    S = np.linalg.inv(P.sum(axis=0))
    cov_star = np.asarray(0.5 * (S + np.swapaxes(S, -1, -2)), dtype=np.float64)
    A: FloatArray = np.einsum("qij,mqjk->mqik", cov_star, P)
    return A, cov_star


def fuse_means(A: FloatArray, mean: FloatArray) -> FloatArray:
    """Eq. (17)'s mean ``sum_m A_m mu_m`` ``(Q, D)`` for local means ``(M, Q, D)``."""
    return np.einsum("mqij,mqj->qi", A, mean)


def gaussian_product(
    mean: ArrayLike, cov: ArrayLike, floor: float = 0.0
) -> tuple[FloatArray, FloatArray]:
    """Eq. (17): product of M Gaussians per query.

    Parameters
    ----------
    mean : (M, Q, D) array; cov : (M, Q, D, D) array of symmetric positive definite matrices.
    floor : float
        Variance (>= 0) added to every local covariance (see :func:`product_weights`).

    Returns
    -------
    mean : (Q, D), ``Sigma* sum_m Sigma_m^-1 mu_m``; cov : (Q, D, D), ``(sum_m Sigma_m^-1)^-1``.

    Raises ``ValueError`` for shapes that disagree, NaN or inf, covariances that are not
    symmetric positive definite, or a negative floor.
    """
    mu = as_finite(mean, "mean")
    if mu.ndim != 3:
        raise ValueError(f"mean must have shape (M, Q, D), got {mu.shape}")
    M, Q, D = mu.shape
    C = as_finite(cov, "cov")
    if C.shape != (M, Q, D, D):
        raise ValueError(f"cov must have shape (M, Q, D, D) = {(M, Q, D, D)}, got {C.shape}")
    C = as_spd(C.reshape(M * Q, D, D), "cov", D, stacked=True).reshape(M, Q, D, D)
    try:
        f = as_finite(floor, "floor")
    except ValueError:
        f = np.array(np.nan)
    if f.ndim or not f >= 0.0:
        raise ValueError(f"floor must be a finite number >= 0, got {floor!r}")
    A, cov_star = product_weights(C, float(f))
    return fuse_means(A, mu), cov_star


#: Variance floor of eq. (17) in units of ``alpha`` (the prior variance): far below any
#: covariance the model can resolve (``alpha * eps``-level), so it changes no result beyond
#: rounding, yet keeps the product defined at a stiff desired point (local covariance 0).
PRODUCT_FLOOR = 1e-15


class MixtureKMP(OnReference):
    """A mixture of (instant) KMPs: the reference split into ``n_models`` local models.

    Every local model receives every desired point (applying eq. (5) among its own points); the
    prediction is the Gaussian product (eq. 16-17) of the local predictions.

    Parameters
    ----------
    ref : ReferenceTrajectory
    n_models : int
        Number of local models ``M`` (at most ``N``).
    division : {"uniform", "random"}
        ``"uniform"`` splits ``L`` in order into consecutive parts as :func:`numpy.array_split`;
        ``"random"`` partitions it at random (seeded by ``random_state``).
    parallel : bool
        Run the local models on a thread pool (BLAS releases the GIL; slower than in turn on
        2 cores at the paper's sizes, see the README's known limits).
    local : {"instant", "batch"}
        :class:`~ikmp.InstantKMP` local models (MiKMP) or :class:`~ikmp.KMP` ones (the paper's
        "mixture of KMPs" baseline).
    random_state : int or None
    kh, lambda_mean, lambda_cov, alpha, zeta, **local_kw
        As for :class:`~ikmp.KMP`; ``zeta=None`` is computed on the whole reference.
    """

    def __init__(
        self,
        ref: ReferenceTrajectory,
        n_models: int = 4,
        division: Literal["uniform", "random"] = "uniform",
        parallel: bool = False,
        local: Literal["instant", "batch"] = "instant",
        random_state: int | None = None,
        *,
        kh: float,
        lambda_mean: float = 1.0,
        lambda_cov: float | None = None,
        alpha: float = 1.0,
        zeta: float | None = None,
        **local_kw: Any,
    ) -> None:
        self._take_reference(ref)
        if isinstance(n_models, bool) or not isinstance(n_models, (int, np.integer)):
            raise ValueError(f"n_models must be an integer, got {n_models!r}")
        if not 1 <= n_models <= ref.n_points:
            raise ValueError(
                f"n_models must be between 1 and the reference length N={ref.n_points}, "
                f"got {n_models}"
            )
        if division not in ("uniform", "random"):
            raise ValueError(f"division must be 'uniform' or 'random', got {division!r}")
        if local not in ("instant", "batch"):
            raise ValueError(f"local must be 'instant' or 'batch', got {local!r}")
        if random_state is not None and (
            isinstance(random_state, bool)
            or not isinstance(random_state, (int, np.integer))
            or random_state < 0
        ):
            raise ValueError(f"random_state must be None or an integer >= 0, got {random_state!r}")
        self.ref = ref
        self.n_models = int(n_models)
        self.division = division
        self.parallel = bool(parallel)
        self.local = local
        self.random_state = random_state
        zeta_ = replace_threshold(zeta, ref.s)
        self._params = dict(
            kh=kh,
            lambda_mean=lambda_mean,
            lambda_cov=lambda_cov,
            alpha=alpha,
            zeta=zeta_,
            **local_kw,
        )
        if division == "uniform":
            order = np.arange(ref.n_points)
        else:
            order = np.random.default_rng(random_state).permutation(ref.n_points)
        self.segments = [np.sort(p) for p in np.array_split(order, self.n_models)]
        cls: type[KMPBase] = InstantKMP if local == "instant" else KMP
        own = [p for p in inspect.signature(cls.__init__).parameters if p not in ("self", "ref")]
        unknown = sorted(set(local_kw) - set(own))
        if unknown:
            raise ValueError(
                f"unknown parameter(s) {', '.join(unknown)} for local={local!r} models; "
                f"expected some of {', '.join(own)}"
            )
        self._pool = ThreadPoolExecutor(self.n_models) if self.parallel else None
        # (clone's starting sets, one per local model: see clone)
        starts = self.__dict__.pop("_start_sets", None) or [None] * self.n_models
        self.models: list[KMPBase] = self._map(
            lambda part: build_model(cls, ref.subset(part[0]), self._params, part[1]),
            list(zip(self.segments, starts, strict=True)),
        )
        self._via: dict[int, ViaPoint] = {}
        self._next_id = 0
        # Eq. (17)'s weights at the last queries: the local covariances do not depend on the
        # desired means, so a drag re-fuses the local means with them (no covariance solve).
        self._weights: tuple[FloatArray, FloatArray, FloatArray] | None = None

    def _map(self, fn: Callable[[Any], T], items: list[Any]) -> list[T]:
        if self._pool is None:
            return [fn(x) for x in items]
        return list(self._pool.map(fn, items))

    def close(self) -> None:
        """Shut the thread pool down (if any)."""
        if self._pool is not None:
            self._pool.shutdown(wait=False)
            self._pool = None

    def __del__(self) -> None:
        pool = getattr(self, "_pool", None)
        if pool is not None:
            pool.shutdown(wait=False)

    # ------------------------------------------------------------------ properties
    @property
    def n_refits(self) -> int:
        """Refits done by the local models, summed."""
        return sum(m.n_refits for m in self.models)

    @property
    def via_points(self) -> dict[int, ViaPoint]:
        """The desired points by id (copies)."""
        return copy_points(self._via)

    def get_params(self) -> dict[str, Any]:
        """The constructor's arguments."""
        return {
            "n_models": self.n_models,
            "division": self.division,
            "parallel": self.parallel,
            "local": self.local,
            "random_state": self.random_state,
            **self._params,
        }

    def clone(self, **params: Any) -> MixtureKMP:
        """A new mixture with ``params`` overridden, carrying the same desired points and ids.

        With the same division of the reference (``n_models``, ``division``, ``random_state``)
        and ``zeta``, each local model starts from this one's point set, slot for slot (see
        :meth:`ikmp.KMP.clone`); otherwise eq. (5) is applied afresh, the points in id order.
        """
        kw = {**self.get_params(), **params}
        same = kw["n_models"] == self.n_models and kw["division"] == self.division
        if self.division == "random":
            same = same and kw["random_state"] == self.random_state
        if same and replace_threshold(kw["zeta"], self.ref.s) == self._params["zeta"]:
            new = MixtureKMP.__new__(MixtureKMP)
            new.__dict__["_start_sets"] = [m._set for m in self.models]  # (copied by build_model)
            new.__init__(self.ref, **kw)  # type: ignore[misc]
            new._via = dict(self._via)  # (points are not mutated: see _snapshot)
        else:
            new = MixtureKMP(self.ref, **kw)
            for vid, v in self._via.items():
                new._add(vid, v)
        new._next_id = self._next_id
        return new

    # ------------------------------------------------------------------ desired points
    @one_thread()
    def add_via_point(
        self, s_bar: ArrayLike, mu_bar: ArrayLike, sigma_bar: ArrayLike | None = None
    ) -> int:
        """Add a desired point to every local model; see :meth:`ikmp.KMP.add_via_point`."""
        point = self.models[0]._check_point(s_bar, mu_bar, sigma_bar)
        vid = self._next_id
        self._add(vid, point)
        self._next_id += 1
        return vid

    @one_thread()
    def add_via_points(
        self, s_bars: ArrayLike, mu_bars: ArrayLike, sigma_bars: ArrayLike | None = None
    ) -> list[int]:
        """Add several desired points to every local model at once; see
        :meth:`ikmp.KMP.add_via_points` (each local model solves once, after the last)."""
        points = self.models[0]._check_points(s_bars, mu_bars, sigma_bars)
        ids = list(range(self._next_id, self._next_id + len(points)))
        self._all_or_nothing(lambda m: m._add_many(ids, [p.copy() for p in points]))
        self._via.update(zip(ids, points, strict=True))
        self._next_id += len(points)
        return ids

    def _add(self, vid: int, point: ViaPoint) -> None:
        self._all_or_nothing(lambda m: m._add(vid, point.copy()))
        self._via[vid] = point

    def _all_or_nothing(self, change: Callable[[KMPBase], None], drag: bool = False) -> None:
        """Apply ``change`` to every local model, or to none: when one refuses (``ValueError``),
        those that took it are restored exactly (see :meth:`ikmp.KMP._snapshot`). A ``drag``
        leaves the local covariances, so eq. (17)'s weights stay valid."""

        def run(m: KMPBase) -> BaseException | None:
            try:
                change(m)
            except ValueError as exc:
                return exc
            return None

        snap = self._snapshot()  # (with eq. (17)'s weights, which hold for restored models)
        if not drag:
            self._weights = None
        try:
            errors = self._map(run, self.models)
        except BaseException:  # not a refusal (e.g. interrupted): keep what each model did
            self._release(snap)
            raise
        failed = [e for e in errors if e is not None]
        if failed:
            self._restore(snap)
            raise failed[0]
        self._release(snap)

    def _snapshot(self) -> dict[str, Any]:
        """Every local model's snapshot (:meth:`ikmp.KMP._snapshot`) and the mixture's own
        state: for a caller that changes the mixture and other models all or nothing (nests)."""
        return {
            "models": [m._snapshot() for m in self.models],
            "own": (dict(self._via), self._next_id, self._weights),  # points are not mutated
        }

    def _restore(self, snap: dict[str, Any]) -> None:
        """Undo every change since :meth:`_snapshot` returned ``snap``, bit for bit."""
        for m, s in zip(self.models, snap["models"], strict=True):
            m._restore(s)
        self._via, self._next_id, self._weights = snap["own"]

    def _release(self, snap: dict[str, Any]) -> None:
        """Keep the changes since :meth:`_snapshot` returned ``snap``."""
        for m, s in zip(self.models, snap["models"], strict=True):
            m._release(s)

    @one_thread()
    def move_via_point(self, vid: int, mu_bar: ArrayLike) -> None:
        """Move a desired point's mean in every local model."""
        self._check_id(vid)
        mu = self.models[0]._check_mean(mu_bar)
        self._all_or_nothing(lambda m: m.move_via_point(vid, mu), drag=True)
        v = self._via[vid]
        self._via[vid] = ViaPoint(v.s, mu, v.sigma, v.precision)  # new: snapshots share the old

    @one_thread()
    def remove_via_point(self, vid: int) -> None:
        """Remove a desired point from every local model."""
        self._check_id(vid)
        self._all_or_nothing(lambda m: m._remove(vid))
        del self._via[vid]

    @one_thread()
    def remove_via_points(self, vids: Sequence[int]) -> None:
        """Remove several desired points from every local model at once; see
        :meth:`ikmp.KMP.remove_via_points`."""
        ids = check_ids(vids, self._check_id)
        if not ids:
            return
        self._all_or_nothing(lambda m: m._remove_many(ids))
        for vid in ids:
            del self._via[vid]

    def _check_id(self, vid: int) -> None:
        if (
            isinstance(vid, (bool, np.bool_))
            or not isinstance(vid, (int, np.integer))
            or vid not in self._via
        ):
            raise ValueError(f"unknown via-point id {vid!r}")

    # ------------------------------------------------------------------ prediction
    @one_thread()
    def predict(self, s: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Fused mean ``(Q, D)`` and covariance ``(Q, D, D)`` of eq. (17)."""
        Sq = as_inputs(s, "s", self.input_dim)
        if self.n_models == 1:  # the product of one Gaussian is itself
            return self.models[0].predict(Sq)
        w = self._cached_weights(Sq)
        if w is not None:
            A, cov_star = w
            means = self._map(lambda m: m.predict_mean(Sq), self.models)
            return self._finite(fuse_means(A, np.stack(means))), cov_star.copy()
        preds = self._map(lambda m: m.predict(Sq), self.models)
        floor = PRODUCT_FLOOR * float(self._params["alpha"])
        with np.errstate(over="ignore", invalid="ignore"):
            A, cov_star = product_weights(np.stack([p[1] for p in preds]), floor)
        if not (np.all(np.isfinite(A)) and np.all(np.isfinite(cov_star))):
            raise ValueError("the Gaussian product of eq. (17) is not finite (overflow)")
        self._weights = (Sq.copy(), A, cov_star)
        mean = self._finite(fuse_means(A, np.stack([p[0] for p in preds])))
        return mean, cov_star.copy()

    @staticmethod
    def _finite(mean: FloatArray) -> FloatArray:
        if not np.all(np.isfinite(mean)):
            raise ValueError("the fused mean of eq. (17) overflows (desired means too large)")
        return mean

    def predict_mean(self, s: ArrayLike) -> FloatArray:
        """Fused mean ``(Q, D)``.

        Eq. (17) weighs the local means by the local precisions; those are cached per query set
        and stay valid across drags (:meth:`move_via_point`), so a drag costs the local means only.
        """
        return self.predict(s)[0]

    def _cached_weights(self, Sq: FloatArray) -> tuple[FloatArray, FloatArray] | None:
        if self._weights is None:
            return None
        S0, P, cov_star = self._weights
        if S0.shape != Sq.shape or not np.array_equal(S0, Sq):
            return None
        return P, cov_star
