"""The adaptation rule of eq. (5): which point of the reference a desired point replaces.

:class:`ActiveSet` holds the current reference ``L`` as slots. Each slot carries a stack: at the
bottom the reference point it started with (or nothing, for a slot a desired point appended), above
it the desired points that replaced it, most recent on top. The top is the active content. Removing
the top restores the one below it, so ``remove_via_point`` undoes ``add_via_point`` exactly, in any
order. A change is first *planned* (nothing mutates), the model updates its matrices, then the plan
is *committed*; a model that fails leaves the set as it was.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike

from ._inverse import NotPositiveDefinite, chol_inv
from ._validation import FloatArray, as_finite, as_inputs, positive
from .reference import ReferenceTrajectory


@dataclass
class ViaPoint:
    """A desired point ``(s_bar, mu_bar, Sigma_bar)``: input (I,), mean (D,), covariance (D, D).

    ``precision``: ``Sigma_bar^-1`` once known (kept with the point so that the local models of a
    mixture, and a removal restoring it, do not invert it again).
    """

    s: FloatArray
    mu: FloatArray
    sigma: FloatArray
    precision: FloatArray | None = field(default=None, repr=False, compare=False)

    def copy(self) -> ViaPoint:
        """An independent copy (the arrays copied)."""
        P = None if self.precision is None else self.precision.copy()
        return ViaPoint(self.s.copy(), self.mu.copy(), self.sigma.copy(), P)

    def inverse(self) -> FloatArray:
        """``Sigma_bar^-1`` (all NaN when singular to working precision, see :func:`precisions`),
        computed once."""
        if self.precision is None:
            self.precision = precisions(self.sigma[None])[0]
        return self.precision


def check_points(
    check_point: Callable[[FloatArray, FloatArray, Any], ViaPoint],
    input_dim: int,
    output_dim: int,
    s_bars: ArrayLike,
    mu_bars: ArrayLike,
    sigma_bars: ArrayLike | None,
) -> list[ViaPoint]:
    """Several desired points ``(k, I)``, ``(k, D)`` and ``(k, D, D)`` (or one covariance for
    all, or a scalar), each checked by a model's ``check_point(s, mu, sigma)``; the errors name
    the point (``mu_bars[2] ...``)."""
    S = as_inputs(s_bars, "s_bars", input_dim)
    k, D = S.shape[0], output_dim
    M = as_finite(mu_bars, "mu_bars")
    if M.shape != (k, D) and not (k == 1 and M.shape == (D,)):
        raise ValueError(f"mu_bars must have shape ({k}, {D}) for {k} input(s), got {M.shape}")
    M = M.reshape(k, D)
    try:
        stacked = sigma_bars is not None and np.ndim(sigma_bars) == 3
    except ValueError:  # ragged: the point's own check names the problem
        stacked = False
    if stacked and sigma_bars is not None:
        sig = as_finite(sigma_bars, "sigma_bars")
        if sig.shape[0] != k:
            raise ValueError(
                f"sigma_bars must have shape ({k}, {D}, {D}) for {k} input(s), got {sig.shape}"
            )
        sigmas: list[Any] = list(sig)
    else:
        sigmas = [sigma_bars] * k
    points = []
    for i in range(k):
        try:
            points.append(check_point(S[i], M[i], sigmas[i]))
        except ValueError as exc:
            msg = str(exc)
            for name, each in (("s_bar", True), ("mu_bar", True), ("sigma_bar", stacked)):
                if msg.startswith(name + " "):
                    msg = (f"{name}s[{i}]" if each else f"{name}s") + msg[len(name) :]
            raise ValueError(msg) from None
    return points


def check_ids(vids: Any, check_id: Callable[[Any], object]) -> list[int]:
    """Distinct known desired-point ids, in order, each checked by a model's ``check_id``."""
    if (
        isinstance(vids, (str, bytes, dict))
        or not hasattr(vids, "__iter__")
        or (isinstance(vids, np.ndarray) and vids.ndim == 0)  # (has __iter__, cannot iterate)
    ):
        raise ValueError(f"vids must be a sequence of via-point ids, got {vids!r}")
    out = list(vids)
    for vid in out:
        check_id(vid)
    seen: set[int] = set()
    for vid in out:
        if vid in seen:
            raise ValueError(f"via-point id {vid!r} is given twice")
        seen.add(vid)
    return [int(v) for v in out]


def copy_points(points: dict[int, ViaPoint]) -> dict[int, ViaPoint]:
    """Independent copies of desired points by id (what ``via_points`` properties return)."""
    return {k: v.copy() for k, v in points.items()}


@dataclass(frozen=True)
class Plan:
    """A planned change of the active set.

    ``kind`` is ``"replace"`` (slot ``slot`` gets new content ``s, mu, sigma``), ``"append"`` (a new
    last slot), ``"delete"`` (slot ``slot`` goes: the last slot moves into its place, then the set
    shrinks by one) or ``"none"`` (a hidden desired point changed: the active set does not).
    """

    kind: Literal["replace", "append", "delete", "none"]
    slot: int = -1
    s: FloatArray | None = None
    mu: FloatArray | None = None
    sigma: FloatArray | None = None
    vid: int = -1
    op: Literal["add", "remove"] = "add"
    #: ``sigma^-1`` (for "replace" and "append").
    precision: FloatArray | None = None


#: The default ``zeta`` is half the smallest spacing less this fraction of it, so that a point
#: halfway between the two closest inputs is appended (eq. 5 replaces only when strictly closer)
#: whatever the rounding of its input: on an evenly spaced grid every midpoint is such a tie.
ZETA_MARGIN = 1e-9


def default_zeta(s: FloatArray) -> float:
    """Half the smallest distance between two reference inputs, less :data:`ZETA_MARGIN` of it
    (the default threshold of eq. 5); ``inf`` when no two inputs differ (each desired point
    then replaces the nearest point)."""
    if s.shape[0] < 2:
        return np.inf
    if s.shape[1] == 1:
        with np.errstate(over="ignore"):  # inputs spanning more than the float range
            d = np.diff(np.sort(s[:, 0]))
        d = d[d > 0]
    else:
        from scipy.spatial import cKDTree

        dist, _ = cKDTree(s).query(s, k=2)
        d = dist[:, 1]
        d = d[d > 0]
    return 0.5 * (1.0 - ZETA_MARGIN) * float(d.min()) if d.size else np.inf


def replace_threshold(zeta: Any, s: FloatArray) -> float:
    """``zeta`` of eq. (5) for reference inputs ``s``: :func:`default_zeta` when None, else a
    number > 0 (``inf``: every desired point replaces the nearest point)."""
    if zeta is None:
        return default_zeta(s)
    if isinstance(zeta, (int, float, np.integer, np.floating)) and not isinstance(
        zeta, (bool, np.bool_)
    ):
        if float(zeta) == np.inf:
            return np.inf
    return positive(zeta, "zeta")


def precisions(sigma: FloatArray) -> FloatArray:
    """``Sigma_i^-1`` for covariances ``(n, D, D)``; all NaN when one is singular to working
    precision (every bound computed from them then fails, and the caller takes the safe path)."""
    if sigma.shape[0] == 1:  # a desired point's: LAPACK Cholesky (numpy's wrapper costs more)
        try:
            return chol_inv(sigma[0], "sigma")[None]
        except NotPositiveDefinite:
            return np.full(sigma.shape, np.nan)
    try:
        return np.asarray(np.linalg.inv(sigma), dtype=np.float64)
    except np.linalg.LinAlgError:
        return np.full(sigma.shape, np.nan)


class ActiveSet:
    """The current reference ``L`` after the desired points, with undo information.

    Parameters
    ----------
    ref : ReferenceTrajectory
    zeta : float
        Distance threshold of eq. (5): a desired point replaces the nearest current point when
        strictly closer than ``zeta`` (Euclidean distance of inputs), otherwise it is appended.

    ``s``, ``mu``, ``sigma`` are the points in slot order, ``precision`` the inverses of
    ``sigma`` (kept with them: the error bounds of :mod:`ikmp.kmp` and :mod:`ikmp.instant`).
    """

    def __init__(self, ref: ReferenceTrajectory, zeta: float) -> None:
        self.ref = ref
        self.zeta = zeta
        self.s = np.array(ref.s)
        self.mu = np.array(ref.mu)
        self.sigma = np.array(ref.sigma)
        self.precision = precisions(self.sigma)
        self.ref_precision = self.precision.copy()  # (read only: a removal restores from it)
        # Stack entries: ("ref", index into ref) or ("via", id). Each stack is an immutable tuple
        # (replaced, never modified), so a copy of the set is a shallow copy of this list.
        self.stacks: list[tuple[tuple[str, int], ...]] = [
            (("ref", i),) for i in range(ref.n_points)
        ]
        self.via: dict[int, ViaPoint] = {}
        self.slot_of: dict[int, int] = {}
        self._max_trace: float | None = None

    def max_trace(self) -> float:
        """``max_i trace(Sigma_i^-1)`` over the current points (NaN when a covariance is
        singular), kept through :meth:`commit` (recomputed only when the largest one goes)."""
        if self._max_trace is None:
            self._max_trace = float(np.einsum("iaa->i", self.precision).max(initial=0.0))
        return self._max_trace

    def copy(self) -> ActiveSet:
        """An independent copy (the reference itself is shared: it is read only)."""
        new = ActiveSet.__new__(ActiveSet)
        new.ref, new.zeta = self.ref, self.zeta
        new.s, new.mu, new.sigma = self.s.copy(), self.mu.copy(), self.sigma.copy()
        new.precision = self.precision.copy()
        new.ref_precision = self.ref_precision
        new.stacks = list(self.stacks)
        new.via = {k: ViaPoint(v.s, v.mu, v.sigma, v.precision) for k, v in self.via.items()}
        new.slot_of = dict(self.slot_of)
        new._max_trace = self._max_trace
        return new

    @property
    def n(self) -> int:
        """Current number of points."""
        return int(self.s.shape[0])

    def is_active(self, vid: int) -> bool:
        """Whether desired point ``vid`` is on top of its slot (in the active set)."""
        return self.stacks[self.slot_of[vid]][-1] == ("via", vid)

    def _content(
        self, entry: tuple[str, int]
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """``(s, mu, sigma, sigma^-1)`` of a stack entry."""
        kind, i = entry
        if kind == "ref":
            return self.ref.s[i], self.ref.mu[i], self.ref.sigma[i], self.ref_precision[i]
        v = self.via[i]
        return v.s, v.mu, v.sigma, v.inverse()

    def plan_add(self, vid: int, point: ViaPoint) -> Plan:
        """Eq. (5): replace the nearest current point when closer than zeta, else append."""
        with np.errstate(over="ignore"):  # a point beyond 1e154 is at distance inf: appended
            d2 = np.sum((self.s - point.s[None, :]) ** 2, axis=1) if self.n else np.empty(0)
        if d2.size:
            r = int(np.argmin(d2))
            if np.sqrt(d2[r]) < self.zeta:
                return Plan(
                    "replace", r, point.s, point.mu, point.sigma, vid, "add", point.inverse()
                )
        return Plan("append", self.n, point.s, point.mu, point.sigma, vid, "add", point.inverse())

    def plan_remove(self, vid: int) -> Plan:
        """Undo desired point ``vid``: restore what it replaced, or drop its slot."""
        slot = self.slot_of[vid]
        stack = self.stacks[slot]
        if stack[-1] != ("via", vid):
            return Plan("none", slot, vid=vid, op="remove")
        if len(stack) > 1:
            s, mu, sigma, P = self._content(stack[-2])
            return Plan("replace", slot, s, mu, sigma, vid, "remove", P)
        return Plan("delete", slot, vid=vid, op="remove")

    def commit(self, plan: Plan, point: ViaPoint | None = None) -> None:
        """Apply a plan made by :meth:`plan_add` (with its ``point``) or :meth:`plan_remove`."""
        vid = plan.vid
        if plan.op == "add":
            assert point is not None
            self.via[vid] = point
        if plan.kind == "replace":
            assert plan.s is not None and plan.mu is not None and plan.sigma is not None
            self.s[plan.slot] = plan.s
            self.mu[plan.slot] = plan.mu
            self.sigma[plan.slot] = plan.sigma
            assert plan.precision is not None
            self._trace_leaves(plan.slot, plan.precision)
            self.precision[plan.slot] = plan.precision
            if plan.op == "add":
                self.stacks[plan.slot] += (("via", vid),)
                self.slot_of[vid] = plan.slot
        elif plan.kind == "append":
            assert plan.s is not None and plan.mu is not None and plan.sigma is not None
            self.s = np.concatenate([self.s, plan.s[None]])
            self.mu = np.concatenate([self.mu, plan.mu[None]])
            self.sigma = np.concatenate([self.sigma, plan.sigma[None]])
            assert plan.precision is not None
            self._trace_leaves(None, plan.precision)
            self.precision = np.concatenate([self.precision, plan.precision[None]])
            self.stacks.append((("via", vid),))
            self.slot_of[vid] = plan.slot
        elif plan.kind == "delete":
            j, last = plan.slot, self.n - 1
            self._trace_leaves(j, None)
            if j != last:
                self.s[j], self.mu[j], self.sigma[j] = self.s[last], self.mu[last], self.sigma[last]
                self.precision[j] = self.precision[last]
                self.stacks[j] = self.stacks[last]
                for kind, i in self.stacks[j]:
                    if kind == "via":
                        self.slot_of[i] = j
            self.s, self.mu, self.sigma = self.s[:last], self.mu[:last], self.sigma[:last]
            self.precision = self.precision[:last]
            self.stacks.pop()
        if plan.op == "remove":
            if plan.kind != "delete":
                slot = self.slot_of[vid]
                self.stacks[slot] = tuple(e for e in self.stacks[slot] if e != ("via", vid))
            del self.via[vid]
            del self.slot_of[vid]

    def _trace_leaves(self, slot: int | None, new: FloatArray | None) -> None:
        """Keep :meth:`max_trace` through the precision at ``slot`` (None: appended) becoming
        ``new`` (None: deleted). NaN propagates; the comparisons are false for it."""
        m = self._max_trace
        if m is None:
            return
        if slot is not None and not float(np.trace(self.precision[slot])) < m:
            self._max_trace = None  # the largest (or a NaN) goes: recomputed when asked
        elif new is not None:
            self._max_trace = float(np.maximum(m, np.trace(new)))

    def move(self, vid: int, mu: FloatArray) -> tuple[int, FloatArray] | None:
        """Change the mean of ``vid``; return ``(slot, mu_new - mu_old)`` if it is active."""
        point = self.via[vid]
        delta = mu - point.mu
        point.mu = mu
        if not self.is_active(vid):
            return None
        slot = self.slot_of[vid]
        self.mu[slot] = mu
        return slot, delta
