"""Independent reference for the core tests: a direct solve of eq. (1) and a model of eq. (5).

Nothing here imports the library's numerics. The direct solve builds ``K + lambda Sigma`` densely
from ``exp(-kh ||a - b||^2) (x) I_D`` and solves it with a Cholesky factorisation (scipy); the
adaptation rule is re-implemented as plain bookkeeping over slots.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import block_diag, cho_factor, cho_solve
from threadpoolctl import threadpool_limits

Array = NDArray[np.float64]


# --------------------------------------------------------------------------- test setup
def one_blas_thread() -> Iterator[None]:
    """Body of an autouse fixture: one BLAS thread while a test runs.

    The problems here are small (matrices of a few hundred rows); on a busy two-core machine a
    multi-threaded BLAS was measured to make them 5-10x slower (thread oversubscription).
    """
    with threadpool_limits(1):
        yield


# --------------------------------------------------------------------------- direct solve
def as_2d_inputs(s: Array) -> Array:
    """Inputs as ``(n, I)``; a 1-D array is ``n`` scalar inputs."""
    a = np.asarray(s, dtype=float)
    return a.reshape(-1, 1) if a.ndim <= 1 else a


def scalar_kernel(a: Array, b: Array, kh: float) -> Array:
    """``exp(-kh ||a_i - b_j||^2)`` by explicit broadcasting, ``(n, m)``."""
    a, b = as_2d_inputs(a), as_2d_inputs(b)
    d2 = np.sum((a[:, None, :] - b[None, :, :]) ** 2, axis=-1)
    return np.exp(-kh * d2)


def dense_matrix(s: Array, sigma: Array, kh: float, lam: float) -> Array:
    """``K + lambda Sigma`` of eqs. (3)-(4), ``(N D, N D)``."""
    D = sigma.shape[1]
    return np.kron(scalar_kernel(s, s, kh), np.eye(D)) + lam * block_diag(*sigma)


@dataclass(frozen=True)
class Params:
    """Hyperparameters of eq. (1)."""

    kh: float
    lambda_mean: float = 1.0
    lambda_cov: float | None = None
    alpha: float = 1.0

    @property
    def lam_c(self) -> float:
        """``lambda_c`` (``lambda_mean`` when ``lambda_cov`` is None)."""
        return self.lambda_mean if self.lambda_cov is None else self.lambda_cov

    def kwargs(self) -> dict[str, float | None]:
        """Constructor keywords of the library's models."""
        return {
            "kh": self.kh,
            "lambda_mean": self.lambda_mean,
            "lambda_cov": self.lambda_cov,
            "alpha": self.alpha,
        }


def direct_predict(
    s: Array, mu: Array, sigma: Array, query: Array, p: Params
) -> tuple[Array, Array]:
    """Eq. (1) by a dense Cholesky solve: mean ``(Q, D)`` and covariance ``(Q, D, D)``."""
    s, query = as_2d_inputs(s), as_2d_inputs(query)
    D = mu.shape[1]
    Q = query.shape[0]
    kstar = np.kron(scalar_kernel(query, s, p.kh), np.eye(D))  # (Q D, N D)
    Mm = dense_matrix(s, sigma, p.kh, p.lambda_mean)
    mean = (kstar @ cho_solve(cho_factor(Mm), mu.reshape(-1))).reshape(Q, D)
    Mc = Mm if p.lam_c == p.lambda_mean else dense_matrix(s, sigma, p.kh, p.lam_c)
    X = cho_solve(cho_factor(Mc), kstar.T)  # (N D, Q D)
    quad = np.einsum("qan,qbn->qab", kstar.reshape(Q, D, -1), X.T.reshape(Q, D, -1))
    cov = p.alpha * (np.eye(D)[None] - quad)
    return mean, cov


def order_floor(
    s: Array,
    mu: Array,
    sigma: Array,
    query: Array,
    p: Params,
    rng: np.random.Generator,
    n_pairs: int = 2,
) -> tuple[float, float]:
    """Difference between direct solves of the same set in random orders (mean, covariance).

    The largest max-abs difference over ``n_pairs`` pairs of random permutations: the accuracy
    floor of a direct solve of this problem in double precision.
    """
    fm = fc = 0.0
    for _ in range(n_pairs):
        pa, pb = rng.permutation(len(s)), rng.permutation(len(s))
        ma, ca = direct_predict(s[pa], mu[pa], sigma[pa], query, p)
        mb, cb = direct_predict(s[pb], mu[pb], sigma[pb], query, p)
        fm = max(fm, float(np.max(np.abs(ma - mb))))
        fc = max(fc, float(np.max(np.abs(ca - cb))))
    return fm, fc


def gaussian_product(means: list[Array], covs: list[Array]) -> tuple[Array, Array]:
    """Eq. (17) for stacks of predictions ``(Q, D)`` / ``(Q, D, D)`` per model, by solves."""
    Q, D = means[0].shape
    mean = np.empty((Q, D))
    cov = np.empty((Q, D, D))
    for q in range(Q):
        prec = sum(np.linalg.solve(c[q], np.eye(D)) for c in covs)
        info = sum(np.linalg.solve(c[q], m[q]) for m, c in zip(means, covs, strict=True))
        cov[q] = np.linalg.inv(prec)
        mean[q] = np.linalg.solve(prec, info)
    return mean, cov


# --------------------------------------------------------------------------- eq. (5)
class Ambiguous(Exception):
    """The desired point's nearest slot is tied, or its distance is at the threshold."""


@dataclass
class Slot:
    """One point of the updated reference: a base (reference index or None) and a stack of
    desired-point ids that replaced it, most recent last (the active one)."""

    base: int | None
    stack: list[int] = field(default_factory=list)


class Eq5Model:
    """Bookkeeping of the updated reference trajectory under eq. (5).

    A desired point replaces the nearest current point when strictly closer than ``zeta``
    (Euclidean distance of inputs) and is appended otherwise. Removing a desired point restores
    what it replaced (the point below it in its slot); a slot appended by a desired point goes away
    with its last desired point. ``zeta=None`` is half the smallest spacing between reference
    inputs.
    """

    def __init__(self, s: Array, mu: Array, sigma: Array, zeta: float | None = None) -> None:
        self.ref_s = as_2d_inputs(s).copy()
        self.ref_mu = np.array(mu, dtype=float)
        self.ref_sigma = np.array(sigma, dtype=float)
        self.zeta = half_min_spacing(self.ref_s) if zeta is None else float(zeta)
        self.slots: list[Slot] = [Slot(i) for i in range(len(self.ref_s))]
        self.points: dict[int, tuple[Array, Array, Array]] = {}
        # Caches of the current inputs and of the active ids (rebuilt after an add or remove).
        self._inputs: Array | None = None
        self._tops: set[int] | None = None

    # ------------------------------------------------------------------ contents
    def _content(self, slot: Slot) -> tuple[Array, Array, Array]:
        if slot.stack:
            return self.points[slot.stack[-1]]
        assert slot.base is not None
        return self.ref_s[slot.base], self.ref_mu[slot.base], self.ref_sigma[slot.base]

    def active(self) -> tuple[Array, Array, Array]:
        """The current ``(s, mu, sigma)`` arrays (in this model's own slot order)."""
        c = [self._content(sl) for sl in self.slots]
        return (
            np.array([x[0] for x in c]),
            np.array([x[1] for x in c]),
            np.array([x[2] for x in c]),
        )

    @property
    def n(self) -> int:
        """Current number of points."""
        return len(self.slots)

    def is_active(self, vid: int) -> bool:
        """Whether desired point ``vid`` is on top of its slot."""
        if self._tops is None:
            self._tops = {sl.stack[-1] for sl in self.slots if sl.stack}
        return vid in self._tops

    def _current_inputs(self) -> Array:
        if self._inputs is None:
            self._inputs = np.array([self._content(sl)[0] for sl in self.slots])
        return self._inputs

    # ------------------------------------------------------------------ the rule
    def target(self, s_bar: Array, margin: float = 1e-9) -> int | None:
        """Index of the slot that ``s_bar`` replaces, or None for an append.

        Raises :class:`Ambiguous` when the nearest slot is tied (within ``margin`` relative) or the
        nearest distance is within ``margin`` of ``zeta``: the library may then decide either way.
        """
        s_bar = np.asarray(s_bar, dtype=float).reshape(-1)
        s_now = self._current_inputs()
        d = np.sqrt(np.sum((s_now - s_bar[None, :]) ** 2, axis=1))
        order = np.argsort(d, kind="stable")
        r = int(order[0])
        tol = margin * max(1.0, self.zeta, float(d[r]))
        if abs(d[r] - self.zeta) <= tol:
            raise Ambiguous("distance at the threshold")
        if d[r] >= self.zeta:
            return None
        if len(d) > 1 and d[order[1]] - d[r] <= tol:
            raise Ambiguous("tie between nearest slots")
        return r

    def add(self, vid: int, s_bar: Array, mu_bar: Array, sigma_bar: Array) -> str:
        """Apply eq. (5); returns ``"replace_ref"``, ``"replace_via"`` or ``"append"``."""
        assert vid not in self.points
        s_bar = np.asarray(s_bar, dtype=float).reshape(-1)
        r = self.target(s_bar)
        self._inputs = self._tops = None
        self.points[vid] = (s_bar.copy(), np.array(mu_bar, dtype=float), np.array(sigma_bar))
        if r is None:
            self.slots.append(Slot(None, [vid]))
            return "append"
        kind = "replace_via" if self.slots[r].stack else "replace_ref"
        self.slots[r].stack.append(vid)
        return kind

    def move(self, vid: int, mu_bar: Array) -> None:
        """Change only the desired mean of ``vid``."""
        s, _, sigma = self.points[vid]
        self.points[vid] = (s, np.array(mu_bar, dtype=float), sigma)

    def remove(self, vid: int) -> str:
        """Undo desired point ``vid``; returns ``"hidden"`` (it was not active), ``"restore"``
        (the point below it is active again) or ``"delete"`` (its appended slot goes)."""
        self._inputs = self._tops = None
        for i, sl in enumerate(self.slots):
            if vid in sl.stack:
                kind = "restore" if sl.stack[-1] == vid else "hidden"
                sl.stack.remove(vid)
                if not sl.stack and sl.base is None:
                    del self.slots[i]
                    kind = "delete"
                break
        else:
            raise KeyError(vid)
        del self.points[vid]
        return kind


def half_min_spacing(s: Array) -> float:
    """Half the smallest distance between two distinct reference inputs."""
    s = as_2d_inputs(s)
    d = np.sqrt(np.sum((s[:, None, :] - s[None, :, :]) ** 2, axis=-1))
    d = d[np.triu_indices(len(s), 1)]
    d = d[d > 0]
    return 0.5 * float(d.min())


def sorted_rows(s: Array, mu: Array, sigma: Array) -> Array:
    """The set ``{(s_n, mu_n, Sigma_n)}`` as rows in a canonical (lexicographic) order."""
    n = len(s)
    rows = np.concatenate(
        [as_2d_inputs(s).reshape(n, -1), mu.reshape(n, -1), sigma.reshape(n, -1)], axis=1
    )
    return rows[np.lexsort(rows.T[::-1])]


# --------------------------------------------------------------------------- random operations
@dataclass
class Op:
    """One operation on the desired points: ``kind`` is ``"add"``, ``"move"`` or ``"remove"``.

    ``key`` is the test's own name for the desired point (the library's ids are mapped to it).
    """

    kind: str
    key: int
    s: Array | None = None
    mu: Array | None = None
    sigma: Array | None = None
    where: str = ""


class OpGenerator:
    """Random add / move / remove operations, replacements and appends included.

    Inputs of new desired points are drawn on reference inputs, between two consecutive reference
    inputs, on (or next to) an active desired point, and outside the reference (appends). Draws
    whose outcome under eq. (5) is ambiguous in any of ``models`` (a tie, or a distance at
    ``zeta``) are redrawn. Covariances are ``1e-9 I`` or a random SPD matrix.
    """

    def __init__(
        self,
        ref_s: Array,
        ref_mu: Array,
        models: list[Eq5Model],
        rng: np.random.Generator,
        max_live: int = 10,
        p_tiny: float = 0.5,
        outside: float = 6.0,
    ) -> None:
        self.s = as_2d_inputs(ref_s)
        self.mu = np.asarray(ref_mu, dtype=float)
        self.models = models
        self.rng = rng
        self.max_live = max_live
        self.p_tiny = p_tiny
        self.outside = outside
        self.extent = float(np.max(np.ptp(self.mu, axis=0)))
        steps = np.sqrt(np.sum(np.diff(self.s, axis=0) ** 2, axis=1))
        self.step = float(np.median(steps))
        self.live: dict[int, tuple[Array, Array]] = {}  # key -> (s, mu)
        self.next_key = 0
        self.counts: dict[str, int] = {}

    def _sigma(self, D: int) -> Array:
        if self.rng.random() < self.p_tiny:
            return 1e-9 * np.eye(D)
        A = self.rng.standard_normal((D, D))
        S = (A @ A.T / D + 0.1 * np.eye(D)) * 10.0 ** self.rng.uniform(-4, -2)
        return 0.5 * (S + S.T)

    def _outside(self) -> Array:
        n = len(self.s)
        end, nxt = (0, 1) if self.rng.random() < 0.5 else (n - 1, n - 2)
        out = self.s[end] - self.s[nxt]
        out /= np.linalg.norm(out)
        jitter = self.rng.standard_normal(out.shape) * 0.3
        direction = out + jitter - (jitter @ out) * out
        direction /= np.linalg.norm(direction)
        return self.s[end] + self.rng.uniform(1.0, self.outside) * self.step * direction

    def _candidate(self) -> tuple[Array, str]:
        n = len(self.s)
        u = self.rng.random()
        active = [k for k in self.live if self.models[0].is_active(k)]
        if u < 0.2:
            return self.s[self.rng.integers(n)].copy(), "on_ref"
        if u < 0.5:
            i = int(self.rng.integers(n - 1))
            f = self.rng.uniform(0.05, 0.95)
            return self.s[i] + f * (self.s[i + 1] - self.s[i]), "between"
        if u < 0.65 and active:
            return self.live[active[int(self.rng.integers(len(active)))]][0].copy(), "on_via"
        if u < 0.75 and self.live:
            keys = list(self.live)
            s0 = self.live[keys[int(self.rng.integers(len(keys)))]][0]
            return s0 + 1e-3 * self.step * self.rng.standard_normal(s0.shape), "near_via"
        return self._outside(), "outside"

    def _new_point(self) -> tuple[Array, str]:
        for _ in range(1000):
            s, where = self._candidate()
            try:
                for m in self.models:
                    m.target(s)
            except Ambiguous:
                continue
            return s, where
        raise RuntimeError("no unambiguous candidate found")

    def next(self) -> Op:
        """Draw the next operation (the caller applies it, then calls :meth:`commit`)."""
        n_live = len(self.live)
        u = self.rng.random()
        if n_live == 0 or (n_live < self.max_live and u < 0.45):
            op = self.next_add()
        else:
            keys = list(self.live)
            key = keys[int(self.rng.integers(len(keys)))]
            if u < 0.75:
                mu = self.live[key][1] + 0.1 * self.extent * self.rng.standard_normal(
                    self.mu.shape[1]
                )
                op = Op("move", key, mu=mu)
            else:
                op = Op("remove", key)
        return op

    def next_add(self) -> Op:
        """An "add" operation (a new desired point near the reference, or outside it)."""
        s, where = self._new_point()
        i = int(np.argmin(np.sum((self.s - s[None]) ** 2, axis=1)))
        D = self.mu.shape[1]
        mu = self.mu[i] + 0.3 * self.extent * self.rng.standard_normal(D)
        return Op("add", self.next_key, s, mu, self._sigma(D), where)

    def commit_counted(self, op: Op, prefix: str) -> None:
        """:meth:`commit`, also counting the eq. (5) outcomes of ``op`` as ``prefix + kind``."""
        before = dict(self.counts)
        self.commit(op)
        for kind, c in list(self.counts.items()):
            if c > before.get(kind, 0) and ":" not in kind:
                self.counts[prefix + kind] = self.counts.get(prefix + kind, 0) + 1

    def commit(self, op: Op) -> None:
        """Apply ``op`` to the eq. (5) models and the generator's own state."""
        self.counts[op.kind + ":" + op.where] = self.counts.get(op.kind + ":" + op.where, 0) + 1
        for m in self.models:
            if op.kind == "add":
                assert op.s is not None and op.mu is not None and op.sigma is not None
                kind = m.add(op.key, op.s, op.mu, op.sigma)
                self.counts[kind] = self.counts.get(kind, 0) + 1
            elif op.kind == "move":
                assert op.mu is not None
                m.move(op.key, op.mu)
            else:
                kind = m.remove(op.key)
                self.counts[kind] = self.counts.get(kind, 0) + 1
        if op.kind == "add":
            assert op.s is not None and op.mu is not None
            self.live[op.key] = (op.s.copy(), op.mu.copy())
            self.next_key += 1
        elif op.kind == "move":
            assert op.mu is not None
            self.live[op.key] = (self.live[op.key][0], op.mu.copy())
        else:
            del self.live[op.key]


def apply_batch(model: object, ops: list[Op], ids: dict[int, int]) -> None:
    """Apply several "add" ops as one ``add_via_points`` call (stacked covariances)."""
    S = np.stack([op.s for op in ops])  # type: ignore[misc]
    M = np.stack([op.mu for op in ops])  # type: ignore[misc]
    C = np.stack([op.sigma for op in ops])  # type: ignore[misc]
    got = model.add_via_points(S, M, C)  # type: ignore[attr-defined]
    assert got == sorted(got) and len(set(got)) == len(ops), got
    ids.update(zip((op.key for op in ops), got, strict=True))


def apply_op(model: object, op: Op, ids: dict[int, int]) -> None:
    """Apply ``op`` to a library model, mapping the test's keys to the model's ids in ``ids``."""
    if op.kind == "add":
        ids[op.key] = model.add_via_point(op.s, op.mu, op.sigma)  # type: ignore[attr-defined]
    elif op.kind == "move":
        model.move_via_point(ids[op.key], op.mu)  # type: ignore[attr-defined]
    else:
        model.remove_via_point(ids.pop(op.key))  # type: ignore[attr-defined]


# --------------------------------------------------------------------------- problems
def synthetic_reference(
    n: int, input_dim: int, output_dim: int, rng: np.random.Generator
) -> tuple[Array, Array, Array]:
    """A smooth synthetic reference: inputs (time over 5 s, or a 7-D curve), means and SPD
    covariances ``~1e-3`` that vary along it."""
    t = np.linspace(0.0, 1.0, n)
    if input_dim == 1:
        s = 5.0 * t[:, None]
    else:
        w = rng.uniform(0.3, 1.0, input_dim)
        ph = rng.uniform(0, 2 * np.pi, input_dim)
        amp = rng.uniform(0.5, 2.0, input_dim)
        s = amp * np.sin(np.pi * np.outer(t, w) + ph) + np.outer(t, rng.standard_normal(input_dim))
    W = rng.standard_normal((3, output_dim))
    mu = np.stack([np.sin(2 * np.pi * t * (k + 1) / 3 + k) for k in range(3)], axis=1) @ W
    L = 0.3 * rng.standard_normal((n, output_dim, output_dim))
    sig = (L @ np.swapaxes(L, 1, 2) + np.eye(output_dim)) * (
        1e-3 * (1.2 + np.sin(3 * t))[:, None, None]
    )
    return s, mu, 0.5 * (sig + np.swapaxes(sig, 1, 2))


def median_step(s: Array) -> float:
    """Median distance between consecutive reference inputs."""
    s = as_2d_inputs(s)
    return float(np.median(np.sqrt(np.sum(np.diff(s, axis=0) ** 2, axis=1))))


def queries(s: Array, extra: list[Array], rng: np.random.Generator, n: int = 12) -> Array:
    """Query inputs: perturbed reference inputs, both ends and beyond, and ``extra`` inputs."""
    s = as_2d_inputs(s)
    h = median_step(s)
    q = s[rng.integers(len(s), size=n)] + 0.4 * h * rng.standard_normal((n, s.shape[1]))
    beyond = np.stack([s[0] + 3 * (s[0] - s[1]), s[-1] + 3 * (s[-1] - s[-2])])
    parts = [q, s[[0, -1]], beyond]
    if extra:
        parts.append(np.array(extra).reshape(-1, s.shape[1]))
    return np.concatenate(parts)


@dataclass
class Comparison:
    """A model's prediction against the direct solve, with the order floor of that problem."""

    err_mean: float
    err_cov: float
    floor_mean: float
    floor_cov: float
    scale_mean: float
    scale_cov: float

    @property
    def bound_mean(self) -> float:
        """``max(1e-8 scale, 100 floor)`` for the mean."""
        return max(1e-8 * self.scale_mean, 100.0 * self.floor_mean)

    @property
    def bound_cov(self) -> float:
        """``max(1e-8 scale, 100 floor)`` for the covariance."""
        return max(1e-8 * self.scale_cov, 100.0 * self.floor_cov)

    @property
    def ok(self) -> bool:
        """Whether both errors are within their bounds."""
        return self.err_mean <= self.bound_mean and self.err_cov <= self.bound_cov

    def __str__(self) -> str:
        return (
            f"mean err {self.err_mean:.2e} (floor {self.floor_mean:.2e}, bound "
            f"{self.bound_mean:.2e}); cov err {self.err_cov:.2e} (floor {self.floor_cov:.2e}, "
            f"bound {self.bound_cov:.2e})"
        )


def compare(
    predicted: tuple[Array, Array],
    direct: tuple[Array, Array],
    floor: tuple[float, float],
    alpha: float,
) -> Comparison:
    """Errors of ``predicted`` (mean, cov) against ``direct``."""
    (m, c), (md, cd) = predicted, direct
    assert m.shape == md.shape and c.shape == cd.shape, (m.shape, c.shape, md.shape, cd.shape)
    return Comparison(
        float(np.max(np.abs(m - md))),
        float(np.max(np.abs(c - cd))),
        floor[0],
        floor[1],
        float(np.max(np.abs(md))),
        alpha,
    )


# --------------------------------------------------------------------------- sequences
@dataclass
class Checkpoint:
    """One comparison during a sequence: after ``n_ops`` operations, model ``name``."""

    n_ops: int
    name: str
    comparison: Comparison


def active_rows(model: object) -> Array:
    """The library model's active set as canonical rows (see :func:`sorted_rows`)."""
    ref = model.active_set()  # type: ignore[attr-defined]
    return sorted_rows(ref.s, ref.mu, ref.sigma)


def check_models(
    models: dict[str, object],
    truth: Eq5Model,
    p: Params,
    rng: np.random.Generator,
    n_ops: int,
    extra: list[Array] | None = None,
) -> list[Checkpoint]:
    """Compare every model with the direct solve of ``truth``'s active set.

    The library's active set must equal the eq. (5) model's (as a set of rows, exactly); the
    predictions are compared with the direct solve, with the order floor of the current set
    measured here, at fresh :func:`queries` (with the desired inputs ``extra``) and at the
    reference inputs (the same query values at every checkpoint, so that a cache keyed on the
    queries is exercised too).
    """
    s, mu, sigma = truth.active()
    want = sorted_rows(s, mu, sigma)
    for name, m in models.items():
        if hasattr(m, "active_set"):
            got = active_rows(m)
            assert got.shape == want.shape, (name, n_ops, got.shape, want.shape)
            np.testing.assert_array_equal(got, want, err_msg=f"{name} active set, op {n_ops}")
    out = []
    for q in (queries(truth.ref_s, extra if extra is not None else [], rng), truth.ref_s):
        direct = direct_predict(s, mu, sigma, q, p)
        floor = order_floor(s, mu, sigma, q, p, rng)
        for name, m in models.items():
            pred = m.predict(q)  # type: ignore[attr-defined]
            out.append(Checkpoint(n_ops, name, compare(pred, direct, floor, p.alpha)))
    return out


def run_sequence(
    models: dict[str, object],
    truth: Eq5Model,
    gen: OpGenerator,
    p: Params,
    n_ops: int,
    check_every: int,
    rng: np.random.Generator,
    check: object = None,
    p_batch: float = 0.0,
    p_batch_remove: float = 0.0,
) -> list[Checkpoint]:
    """Apply ``n_ops`` random operations to every model; compare every ``check_every`` and at
    the end. ``check(n_ops)`` (optional) returns further checkpoints (e.g. for a mixture).

    ``p_batch``: the probability that an operation is a batch of 2-4 additions applied by one
    ``add_via_points`` call (drawn one after another against the eq. (5) models, so a later
    point of a batch may replace an earlier one: counted as ``batch:<kind>`` in ``gen.counts``).
    ``p_batch_remove``: likewise for 2-3 removals by one ``remove_via_points`` call (in a random
    order; ``batchrm:<kind>``).
    """
    ids: dict[str, dict[int, int]] = {name: {} for name in models}
    log: list[Checkpoint] = []
    for i in range(1, n_ops + 1):
        if p_batch_remove and len(gen.live) >= 2 and rng.random() < p_batch_remove:
            keys = [int(x) for x in rng.permutation(list(gen.live))[: int(rng.integers(2, 4))]]
            for key in keys:
                gen.commit_counted(Op("remove", key), "batchrm:")
            for name, m in models.items():
                m.remove_via_points([ids[name].pop(key) for key in keys])  # type: ignore[attr-defined]
        elif p_batch and rng.random() < p_batch:
            batch: list[Op] = []
            for _ in range(int(rng.integers(2, 5))):
                if len(gen.live) >= gen.max_live:
                    break
                op = gen.next_add()
                gen.commit_counted(op, "batch:")
                batch.append(op)
            if batch:
                for name, m in models.items():
                    apply_batch(m, batch, ids[name])
        else:
            op = gen.next()
            for name, m in models.items():
                apply_op(m, op, ids[name])
            gen.commit(op)
        if i % check_every == 0 or i == n_ops:
            extra = [v[0] for v in gen.live.values()]
            if check is None:
                log += check_models(models, truth, p, rng, i, extra)
            else:
                log += check(i, extra)  # type: ignore[operator]
    return log


def worst(log: list[Checkpoint]) -> tuple[float, float, Checkpoint]:
    """The largest error / bound ratio in ``log`` (mean, covariance) and its checkpoint."""
    rm = max(c.comparison.err_mean / c.comparison.bound_mean for c in log)
    rc = max(c.comparison.err_cov / c.comparison.bound_cov for c in log)
    key = max(
        log,
        key=lambda c: max(
            c.comparison.err_mean / c.comparison.bound_mean,
            c.comparison.err_cov / c.comparison.bound_cov,
        ),
    )
    return rm, rc, key
