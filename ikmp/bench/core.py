"""``python -m ikmp.bench core``: the core library's speed against a LAPACK Cholesky refit.

Every timing includes the first prediction that reflects the change (``predict`` at ``Q = 5``
query inputs, mean and covariance; ``predict_mean`` after a move, whose covariance does not
change), so work deferred to prediction is counted. The baseline refits the same matrices in the
same process: it builds ``K + lambda_m Sigma`` and ``K + lambda_c Sigma`` of the updated point set,
factors both with ``scipy.linalg.cho_factor`` (LAPACK ``potrf``) and answers the same queries with
``cho_solve`` (no explicit inverse: the cheapest exact refit). For a move only the mean matrix is
refit (the covariance does not change).
"""

from __future__ import annotations

import gc
import tracemalloc
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
from scipy.linalg import cho_factor, cho_solve

from .. import datasets
from .._blas import one_thread
from .._inverse import SymmetricInverse
from ..instant import InstantKMP
from ..kernels import rbf
from ..kmp import kmp_matrix
from ..mixture import MixtureKMP
from ..reference import ReferenceTrajectory
from . import tasks
from ._util import (
    Progress,
    check,
    check_memory,
    dense_bytes,
    fmt_ratio,
    fmt_stat,
    fmt_time,
    md_table,
    ratio,
    stats,
    stopwatch,
    timed,
)

D_CORE = 3
HYPER: dict[str, Any] = {"kh": 5.0, "lambda_mean": 1.0, "lambda_cov": 2.0}
N_QUERY = 5


def core_reference(n: int) -> ReferenceTrajectory:
    """A 3-D reference of length ``n``: the figure-eight demos (time 0-10 s) through GMR."""
    demos = datasets.figure_eight(n_demos=5, n_samples=200, random_state=0)
    return ReferenceTrajectory.from_demos(demos.inputs, demos.outputs, n_points=n)


def refit_predict(
    ref: ReferenceTrajectory,
    q: np.ndarray,
    kh: float,
    lam_m: float,
    lam_c: float,
    alpha: float = 1.0,
    mean_only: bool = False,
) -> tuple[np.ndarray, np.ndarray | None]:
    """The baseline: Cholesky refit of ``K + lambda Sigma`` and the prediction of eq. (1) at q."""
    s, mu, sigma = ref.s, ref.mu, ref.sigma
    n, D = mu.shape
    K = rbf(s, s, kh)
    cm = cho_factor(kmp_matrix(K, sigma, lam_m), lower=True, overwrite_a=True, check_finite=False)
    coef = cho_solve(cm, mu.reshape(-1), check_finite=False)
    del cm
    kq = rbf(q, s, kh)
    mean = kq @ coef.reshape(n, D)
    if mean_only:
        return mean, None
    cc = cho_factor(kmp_matrix(K, sigma, lam_c), lower=True, overwrite_a=True, check_finite=False)
    Q = q.shape[0]
    Ks = np.kron(kq, np.eye(D))  # (Q D, n D)
    X = cho_solve(cc, Ks.T, check_finite=False)
    quad = (Ks @ X).reshape(Q, D, Q, D)[np.arange(Q), :, np.arange(Q), :]
    cov = alpha * (np.eye(D)[None] - 0.5 * (quad + np.swapaxes(quad, 1, 2)))
    return mean, cov


def _query(ref: ReferenceTrajectory) -> np.ndarray:
    lo, hi = float(ref.s[0, 0]), float(ref.s[-1, 0])
    return np.linspace(lo, hi, N_QUERY + 2)[1:-1, None]


def _slots(n: int, repeats: int) -> list[int]:
    return [int(x) for x in np.linspace(0.1 * n, 0.9 * n, repeats)]


def replace_sweep(ns: list[int], repeats: int, progress: bool) -> list[dict[str, Any]]:
    """One via-point replace (+ first prediction) for iKMP, MiKMP (M = 4) and the refit."""
    out = []
    bar = Progress(len(ns), "core: replace", enabled=progress)
    for n in ns:
        check_memory(5 * dense_bytes(n, D_CORE), f"the replace benchmark at N={n}")
        ref = core_reference(n)
        q = _query(ref)
        scale = float(np.linalg.norm(np.ptp(ref.mu, axis=0)))
        row: dict[str, Any] = {"N": n, "D": D_CORE, "Q": N_QUERY, **HYPER}
        models: dict[str, Any] = {
            "iKMP": InstantKMP(ref, **HYPER),
            "MiKMP": MixtureKMP(ref, n_models=4, **HYPER),
        }
        refits0 = {k: m.n_refits for k, m in models.items()}
        samples: dict[str, list[float]] = {"iKMP": [], "MiKMP": [], "refit": []}
        diffs = []
        # Interleaved: each repetition times iKMP, MiKMP and the refit of the same point set, so
        # that a change in the machine's load affects all three alike.
        for j in _slots(n, repeats):
            s_bar, mu_bar = ref.s[j], ref.mu[j] + 0.01 * scale
            preds = {}
            active = None
            for label, model in models.items():
                with stopwatch() as sw:
                    vid = model.add_via_point(s_bar, mu_bar, 1e-9)
                    preds[label] = model.predict(q)
                samples[label].append(sw.elapsed)
                if label == "iKMP":
                    active = model.active_set()
                model.remove_via_point(vid)
            assert active is not None
            with stopwatch() as sw:
                mean, _ = refit_predict(
                    active, q, HYPER["kh"], HYPER["lambda_mean"], HYPER["lambda_cov"]
                )
            samples["refit"].append(sw.elapsed)
            diffs.append(float(np.max(np.abs(mean - preds["iKMP"][0]))) / scale)
            del active
        for label, model in models.items():
            row[f"{label}_refits_during_timing"] = int(model.n_refits - refits0[label])
            if hasattr(model, "close"):
                model.close()
        del models
        gc.collect()
        for label, xs in samples.items():
            row[label] = stats(xs)
        row["iKMP_vs_refit_max_mean_diff"] = max(diffs)
        row["speedup_iKMP"] = ratio(row["refit"], row["iKMP"])
        row["speedup_MiKMP"] = ratio(row["refit"], row["MiKMP"])
        row["MiKMP_vs_iKMP"] = ratio(row["iKMP"], row["MiKMP"])
        bar.step(f"N={n}")
        out.append(row)
    bar.close()
    return out


def _evict(buf: np.ndarray) -> None:
    """Stream a buffer larger than the caches through them (the same start for every method)."""
    buf += 1.0


_PASSES = ("dot", "rdot", "dot_kron_B")
CACHES = ("evicted", "warm")


@contextmanager
def _recorded_passes() -> Iterator[list[tuple[SymmetricInverse, str, Any]]]:
    """Record the products with an inverse's dense part ``B`` made inside the block.

    Entries are ``(inverse, method, argument)``: the kernel rows for ``dot_kron_B`` (their
    support decides which rows of ``B`` are read), the operand's shape for ``dot`` and ``rdot``.
    """
    log: list[tuple[SymmetricInverse, str, Any]] = []
    saved = {name: getattr(SymmetricInverse, name) for name in _PASSES}

    def spy(name: str, f: Any) -> Any:
        def g(self: SymmetricInverse, X: np.ndarray, *a: Any) -> Any:
            log.append((self, name, X.copy() if name == "dot_kron_B" else X.shape))
            return f(self, X, *a)

        return g

    try:
        for name, f in saved.items():
            setattr(SymmetricInverse, name, spy(name, f))
        yield log
    finally:
        for name, f in saved.items():
            setattr(SymmetricInverse, name, f)


@one_thread()
def _replay(log: list[tuple[SymmetricInverse, str, Any]]) -> None:
    """The recorded products again, alone (operands resized to the inverses' current size), with
    the thread count of the updates that made them."""
    for W, name, arg in log:
        if name == "dot_kron_B":
            n = W.size // D_CORE
            kq = arg[:, :n] if arg.shape[1] >= n else np.pad(arg, ((0, 0), (0, n - arg.shape[1])))
            W.dot_kron_B(kq, D_CORE)
        elif name == "dot":
            W.dot(np.ones((W.size, *arg[1:])))
        else:
            W.rdot(np.ones((arg[0], W.size)))


#: Size at which :func:`mixture_bench` is repeated by :func:`run`: local models of 10 points,
#: whose products cost next to nothing, so what is left is the fixed cost of an update (array
#: operations whatever the size), which the mixture pays in each local model.
FIXED_N = 40

#: Sizes of the mixture benchmark's adaptations: the desired mean's distance from the reference
#: mean, in units of the trajectory's extent (a nudge; a change a user drags or a task asks for).
MIXTURE_OFFSETS = (0.01, 0.1)


def _mixture_key(kind: str, offset: float, cache: str) -> str:
    return f"{kind}_{offset:g}_{cache}"


def mixture_bench(n: int, repeats: int, evict_n: int | None = None) -> dict[str, Any]:
    """MiKMP (M = 4) against iKMP adding a via-point (+ first prediction), both kinds of eq. (5).

    At a reference input (a replacement in iKMP and in one local model, appends in the others)
    and halfway between two (an append everywhere); desired means at :data:`MIXTURE_OFFSETS` of
    the extent from the reference (a larger change takes iKMP more refinement passes over its
    inverse); each timing either after the same cache eviction (``evicted``) or right after the
    previous one (``warm``). Beside them, the memory passes the replacements made: every product
    with an inverse's dense part that the update and its prediction made (recorded on an
    identical untimed update, :func:`_recorded_passes`), replayed alone after the same eviction:
    the ratio an implementation with no other cost would reach. The eviction streams a buffer
    sized for N = ``evict_n`` (default ``n``): the same one as a larger run's, for comparison.
    """
    check_memory(6 * dense_bytes(n, D_CORE), f"the mixture benchmark at N={n}")
    ref = core_reference(n)
    q = _query(ref)
    scale = float(np.linalg.norm(np.ptp(ref.mu, axis=0)))
    direction = np.ones(D_CORE) / np.sqrt(D_CORE)
    ik = InstantKMP(ref, **HYPER)
    mi = MixtureKMP(ref, n_models=4, **HYPER)
    big = np.zeros(min(2**25, max(2**20, 5 * dense_bytes(evict_n or n, D_CORE))))  # <= 256 MiB
    kinds = ("replace", "append")
    keys = [_mixture_key(k, o, c) for k in kinds for o in MIXTURE_OFFSETS for c in CACHES]
    samples: dict[str, list[float]] = {
        f"{who}_{key}": [] for who in ("iKMP", "MiKMP") for key in (*keys, "passes")
    }
    refits0 = (ik.n_refits, mi.n_refits)
    for j in _slots(n, repeats):
        for kind in kinds:
            s_bar = ref.s[j] if kind == "replace" else 0.5 * (ref.s[j] + ref.s[j + 1])
            for offset in MIXTURE_OFFSETS:
                mu_bar = ref.mu[j] + offset * scale * direction
                for cache in CACHES:
                    for label, model in (("iKMP", ik), ("MiKMP", mi)):
                        if cache == "evicted":
                            _evict(big)
                        else:  # the same update just before: its data in the caches
                            model.remove_via_point(model.add_via_point(s_bar, mu_bar, 1e-9))
                            model.predict(q)
                        with stopwatch() as sw:
                            vid = model.add_via_point(s_bar, mu_bar, 1e-9)
                            model.predict(q)
                        samples[f"{label}_{_mixture_key(kind, offset, cache)}"].append(sw.elapsed)
                        model.remove_via_point(vid)
        for label, model in (("iKMP", ik), ("MiKMP", mi)):
            with _recorded_passes() as log:
                vid = model.add_via_point(ref.s[j], ref.mu[j] + 0.01 * scale * direction, 1e-9)
                model.predict(q)
            _evict(big)
            with stopwatch() as sw:
                _replay(log)
            samples[f"{label}_passes"].append(sw.elapsed)
            model.remove_via_point(vid)
    res: dict[str, Any] = {"N": n, "D": D_CORE, "Q": N_QUERY, "offsets": MIXTURE_OFFSETS, **HYPER}
    res["refits_during_timing"] = [ik.n_refits - refits0[0], mi.n_refits - refits0[1]]
    mi.close()
    del ik, mi, big
    gc.collect()
    for key, xs in samples.items():
        res[key] = stats(xs)
    for key in (*keys, "passes"):
        res[f"ratio_{key}"] = ratio(res[f"iKMP_{key}"], res[f"MiKMP_{key}"])
    return res


def move_bench(n: int, repeats: int) -> dict[str, Any]:
    """``move_via_point`` + ``predict_mean`` (iKMP) against a mean-matrix Cholesky refit."""
    check_memory(4 * dense_bytes(n, D_CORE), f"the move benchmark at N={n}")
    ref = core_reference(n)
    q = _query(ref)
    scale = float(np.linalg.norm(np.ptp(ref.mu, axis=0)))
    m = InstantKMP(ref, **HYPER)
    j = n // 2
    vid = m.add_via_point(ref.s[j], ref.mu[j] + 0.01 * scale, 1e-9)
    m.move_via_point(vid, ref.mu[j])  # the first move refines and caches the column: not timed
    refits0 = m.n_refits
    samples = []
    for k in range(max(20, 10 * repeats)):
        target = ref.mu[j] + 0.01 * scale * np.sin(k + 1.0)
        with stopwatch() as sw:
            m.move_via_point(vid, target)
            m.predict_mean(q)
        samples.append(sw.elapsed)
    refits = m.n_refits - refits0
    active = m.active_set()
    del m
    gc.collect()
    rs = []
    for _ in range(repeats):
        with stopwatch() as sw:
            refit_predict(
                active, q, HYPER["kh"], HYPER["lambda_mean"], HYPER["lambda_cov"], mean_only=True
            )
        rs.append(sw.elapsed)
    res: dict[str, Any] = {
        "N": n,
        "D": D_CORE,
        "iKMP_move": stats(samples),
        "refit_mean": stats(rs),
        "iKMP_refits_during_timing": int(refits),
    }
    res["speedup"] = ratio(res["refit_mean"], res["iKMP_move"])
    return res


def memory_bench(n: int) -> dict[str, Any]:
    """Peak traced memory of building an iKMP at N (D = 3), one replace and one prediction."""
    one = dense_bytes(n, D_CORE)
    # Construction is a Cholesky refit (at most three dense matrices at once).
    check_memory(3 * one + 64 * n * D_CORE * 8, f"the memory benchmark at N={n}")
    ref = core_reference(n)
    q = _query(ref)
    hyper = {"kh": HYPER["kh"], "lambda_mean": HYPER["lambda_mean"]}  # one inverse
    gc.collect()
    scale = float(np.linalg.norm(np.ptp(ref.mu, axis=0)))
    updates = []
    tracemalloc.start()
    try:
        t_build, m = timed(lambda: InstantKMP(ref, **hyper))
        _, build_peak = tracemalloc.get_traced_memory()
        for j in (n // 3, 2 * n // 3):
            tracemalloc.reset_peak()
            r0 = m.n_refits
            with stopwatch() as sw:
                m.add_via_point(ref.s[j], ref.mu[j] + 0.01 * scale, 1e-9)
                m.predict(q)
            current, peak = tracemalloc.get_traced_memory()
            updates.append(
                {
                    "seconds": sw.elapsed,
                    "peak_bytes": peak,
                    "resident_bytes": current,
                    "peak_over_dense": peak / one,
                    "refits": int(m.n_refits - r0),
                }
            )
    finally:
        tracemalloc.stop()
    del m
    gc.collect()
    return {
        "N": n,
        "D": D_CORE,
        "lambda_mean_equals_lambda_cov": True,
        "dense_matrix_bytes": one,
        "build_peak_bytes": build_peak,
        "build_seconds": t_build,
        "updates": updates,
    }


def run(
    ns: list[int],
    move_n: int,
    mixture_n: int,
    memory_n: int | None,
    repeats: int,
    task_repeats: int,
    progress: bool = True,
    mixture_repeats: int | None = None,
    fixed_n: int | None = FIXED_N,
) -> dict[str, Any]:
    """The whole core benchmark (``mixture_repeats``: slots of the mixture benchmark, default
    ``repeats``; ``fixed_n``: the size at which it is repeated to show the fixed cost of an
    update, None skips it)."""
    all_n = sorted(set(ns) | {mixture_n})
    sweep = replace_sweep(all_n, repeats, progress)
    mixture = mixture_bench(mixture_n, mixture_repeats or repeats)
    fixed = mixture_bench(fixed_n, mixture_repeats or repeats, mixture_n) if fixed_n else None
    move = move_bench(move_n, repeats)
    writing = tasks.run_task(
        "writing", tasks.writing_settings(), tasks.TABLE_I_METHODS, task_repeats, progress
    )
    memory = memory_bench(memory_n) if memory_n else None
    by_n = {r["N"]: r for r in sweep}
    checks = []
    if 1000 in by_n:
        checks.append(
            check(
                "iKMP replace vs refit, N=1000", by_n[1000]["speedup_iKMP"], 20.0, ">=", "issue 2"
            )
        )
    if 2000 in by_n:
        checks.append(
            check(
                "iKMP replace vs refit, N=2000",
                by_n[2000]["speedup_iKMP"],
                50.0,
                ">",
                "paper's largest KMP/iKMP ratio, Table I",
            )
        )
        checks.append(
            check(
                "MiKMP replace vs refit, N=2000",
                by_n[2000]["speedup_MiKMP"],
                120.0,
                ">",
                "paper's KMP/MiKMP ratio, Table I",
            )
        )
    checks.append(
        check(f"iKMP move vs refit, N={move_n}", move["speedup"], 1000.0, ">=", "issue 2")
    )
    for kind, where in (("replace", "at a reference input"), ("append", "between two")):
        for offset in MIXTURE_OFFSETS:
            checks.append(
                check(
                    f"MiKMP (M=4) adding a via-point {where}, {offset:g} of the extent away, vs "
                    f"iKMP, N={mixture_n} (evicted caches)",
                    mixture[f"ratio_{_mixture_key(kind, offset, 'evicted')}"],
                    3.0,
                    ">=",
                    "issue 2",
                )
            )
    for name in ("KMP", "iKMP", "MiKMP"):
        worst = max(e["adaptation_max"] for e in writing["methods"][name]["errors"].values())
        checks.append(
            check(
                f"{name} adaptation error at sigma_bar = 1e-9 I (writing)",
                worst,
                1e-3,
                "<",
                "relative to the trajectory scale",
            )
        )
    return {
        "bench": "core",
        "replace": sweep,
        "mixture": mixture,
        "mixture_fixed_cost": fixed,
        "move": move,
        "writing_table_I": writing,
        "memory": memory,
        "checks": checks,
        "hyper": HYPER,
        "repeats": repeats,
    }


def _fixed_cost_line(fx: dict[str, Any]) -> str:
    """The mixture benchmark at :data:`FIXED_N` in one sentence: ranges over its four cells."""

    def span(who: str, cache: str) -> str:
        xs = [
            fx[f"{who}_{_mixture_key(k, o, cache)}"]["median"]
            for k in ("replace", "append")
            for o in fx["offsets"]
        ]
        return f"{fmt_time(min(xs))}-{fmt_time(max(xs))}"

    ratios = [
        fx[f"ratio_{_mixture_key(k, o, c)}"]
        for k in ("replace", "append")
        for o in fx["offsets"]
        for c in CACHES
    ]
    return (
        f"The same cells at N={fx['N']} (local models of {fx['N'] // 4} points, whose products "
        "cost next to nothing: the fixed cost of an update, paid once by iKMP and by each local "
        f"model of the mixture), medians: iKMP {span('iKMP', 'evicted')} evicted, "
        f"{span('iKMP', 'warm')} warm; MiKMP {span('MiKMP', 'evicted')} evicted, "
        f"{span('MiKMP', 'warm')} warm (iKMP / MiKMP {fmt_ratio(min(ratios))}-"
        f"{fmt_ratio(max(ratios))})."
    )


def markdown(res: dict[str, Any], writing: bool = True) -> str:
    """The core run as Markdown; ``writing=False`` leaves out its Table I rows (a report that
    also has the ``writing`` run, which repeats them beside the baselines)."""
    lines = [
        "### core: one via-point replace (+ first prediction at 5 queries), D = 3, "
        f"lambda_m = {HYPER['lambda_mean']:g}, lambda_c = {HYPER['lambda_cov']:g}, "
        f"kh = {HYPER['kh']:g}",
        "",
        "Refit = LAPACK Cholesky (cho_factor / cho_solve) of both matrices, same process; "
        "medians [quartiles].",
        "",
    ]
    rows = []
    for r in res["replace"]:
        rows.append(
            [
                r["N"],
                fmt_stat(r["refit"]),
                fmt_stat(r["iKMP"]),
                fmt_ratio(r["speedup_iKMP"]),
                fmt_stat(r["MiKMP"]),
                fmt_ratio(r["speedup_MiKMP"]),
                fmt_ratio(r["MiKMP_vs_iKMP"]),
                f"{r['iKMP_vs_refit_max_mean_diff']:.1e}",
                f"{r['iKMP_refits_during_timing']}/{r['MiKMP_refits_during_timing']}",
            ]
        )
    lines.append(
        md_table(
            [
                "N",
                "refit",
                "iKMP",
                "refit / iKMP",
                "MiKMP (M=4)",
                "refit / MiKMP",
                "iKMP / MiKMP",
                "iKMP-refit mean diff / scale",
                "refits in timing (iKMP/MiKMP)",
            ],
            rows,
        )
    )
    mx = res["mixture"]
    rows = []
    for kind, label in (
        ("replace", "at a reference input (eq. 5 replaces)"),
        ("append", "halfway between two (eq. 5 appends)"),
    ):
        for offset in mx["offsets"]:
            ev, wa = (_mixture_key(kind, offset, c) for c in CACHES)
            rows.append(
                [
                    label,
                    f"{offset:g}",
                    fmt_stat(mx[f"iKMP_{ev}"]),
                    fmt_stat(mx[f"MiKMP_{ev}"]),
                    fmt_ratio(mx[f"ratio_{ev}"]),
                    fmt_stat(mx[f"iKMP_{wa}"]),
                    fmt_stat(mx[f"MiKMP_{wa}"]),
                    fmt_ratio(mx[f"ratio_{wa}"]),
                ]
            )
    rows.append(
        [
            "the replacement's products with B alone (replayed)",
            "0.01",
            fmt_stat(mx["iKMP_passes"]),
            fmt_stat(mx["MiKMP_passes"]),
            fmt_ratio(mx["ratio_passes"]),
            "-",
            "-",
            "-",
        ]
    )
    n_cell = mx["iKMP_" + _mixture_key("replace", MIXTURE_OFFSETS[0], "warm")]["n"]
    lines += [
        "",
        f"MiKMP (M=4) against iKMP adding a via-point at N={mx['N']} (+ first prediction), "
        f"medians [quartiles] of {n_cell} samples per cell. Offset: the desired mean's "
        "distance from the reference mean, in units of the trajectory's extent. Evicted: each "
        "timing after the same cache eviction; warm: right after the same update. Refits "
        "during timing "
        f"{mx['refits_during_timing'][0]}/{mx['refits_during_timing'][1]}:",
        "",
        md_table(
            [
                "via-point",
                "offset",
                "iKMP (evicted)",
                "MiKMP (evicted)",
                "iKMP / MiKMP (evicted)",
                "iKMP (warm)",
                "MiKMP (warm)",
                "iKMP / MiKMP (warm)",
            ],
            rows,
        ),
    ]
    fx = res.get("mixture_fixed_cost")
    if fx:
        lines += ["", _fixed_cost_line(fx)]
    mv = res["move"]
    lines += [
        "",
        f"move_via_point + predict_mean at N={mv['N']}: iKMP {fmt_stat(mv['iKMP_move'])}, "
        f"mean-only Cholesky refit {fmt_stat(mv['refit_mean'])}: "
        f"{fmt_ratio(mv['speedup'])} (refits during timing: {mv['iKMP_refits_during_timing']}).",
    ]
    mem = res.get("memory")
    if mem:
        ups = "; ".join(
            f"replace {k + 1} + prediction: peak {u['peak_bytes'] / 2**20:.0f} MiB "
            f"({u['peak_over_dense']:.2f} dense matrices), {fmt_time(u['seconds'])}"
            + (f", {u['refits']} refit(s) by the guard" if u["refits"] else "")
            for k, u in enumerate(mem["updates"])
        )
        lines += [
            "",
            f"Memory (tracemalloc), iKMP at N={mem['N']}, D=3, lambda_m = lambda_c (one "
            f"inverse): one dense (ND)^2 matrix = {mem['dense_matrix_bytes'] / 2**20:.0f} MiB; "
            f"peak while building (Cholesky refit) {mem['build_peak_bytes'] / 2**20:.0f} MiB "
            f"in {fmt_time(mem['build_seconds'])}; {ups}.",
        ]
    if writing:
        lines += ["", tasks.markdown(res["writing_table_I"])]
    return "\n".join(lines)
