"""The paper's task settings (Tables I-IV): every method on the same demos and desired points.

For each method and repetition a fresh model is built (not timed), then:

* **update**: the desired points of one event are added (writing: the three points, obstacle:
  the two points of one guidance event, transport: the three points) by one ``add_via_points``
  call: the paper's "update time", which for KMP and iKMP ends with one computation of
  ``alpha = (K + lambda_m Sigma)^-1 mu`` after the event's points (ProMP conditions on each
  point in turn, NS-KMP optimises once);
* **move**: one desired point's mean moved by 2 % of the trajectory scale (a drag), and back;
* **predict 1**: ``predict`` (mean and covariance) at one query, the paper's "prediction time";
* **predict N**: ``predict`` over the N reference inputs (the whole adapted trajectory).

Errors come from the final model of the last repetition, relative to the trajectory ``scale``
(diagonal of the reference mean's bounding box): the **adaptation error** is the distance from
the adapted mean to each desired point, the **shape error** the RMSE between the adapted mean and
the reference mean over reference inputs farther than 10 % of the input extent from every desired
input. All methods get ``sigma_bar = 1e-9 I``.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from .. import datasets
from ..baselines import NullSpaceKMP, ProMP
from ..instant import InstantKMP
from ..kmp import KMP
from ..mixture import MixtureKMP
from ..pose import PoseKMP
from ..reference import ReferenceTrajectory
from ._util import Progress, check, fmt_ratio, fmt_stat, fmt_time, md_table, ratio, stats, stopwatch

METHODS = (
    "ProMP",
    "NS-KMP",
    "KMP",
    "mixture of KMPs",
    "iKMP",
    "MiKMP",
    "MiKMP parallel",
)
TABLE_I_METHODS = ("KMP", "mixture of KMPs", "iKMP", "MiKMP")
SIGMA_BAR = 1e-9

#: The paper's published times (its machine: Python 3.9 on an i9-11900 for Table I, C++ on an
#: i5-11400 for Tables II-IV), seconds: (update, prediction); None where the paper gives none.
PAPER: dict[str, dict[str, tuple[float, float | None]]] = {
    "writing": {
        "ProMP": (2.57e-4, 3.86e-5),
        "NS-KMP": (2.82e-1, None),
        "KMP": (5.76e-1, 9.10e-4),
        "mixture of KMPs": (1.42e-1, 1.13e-3),
        "iKMP": (1.14e-2, 8.86e-4),
        "MiKMP": (4.76e-3, 1.11e-3),
    },
    "obstacle": {
        "KMP": (2.89, 2.11e-4),
        "iKMP": (2.27e-1, 2.13e-4),
        "MiKMP": (2.69e-2, 2.38e-3),
        "MiKMP parallel": (1.03e-2, 1.29e-3),
    },
    "transport-right": {
        "KMP": (13.44, 2.78e-4),
        "iKMP": (7.09e-1, 2.83e-4),
        "MiKMP": (9.38e-2, 2.58e-3),
        "MiKMP parallel": (3.98e-2, 2.48e-3),
    },
    "transport-left": {
        "KMP": (13.17, 2.92e-4),
        "iKMP": (4.82e-1, 2.93e-4),
        "MiKMP": (9.48e-2, 3.17e-3),
        "MiKMP parallel": (5.20e-2, 2.57e-3),
    },
}
PAPER_TABLE = {
    "writing": "Table I",
    "obstacle": "Table II",
    "transport-right": "Table III",
    "transport-left": "Table IV",
}


@dataclass
class Setting:
    """One task setting: a reference, its hyperparameters and its desired-point events."""

    name: str
    ref: ReferenceTrajectory
    hyper: dict[str, Any]
    events: list[list[tuple[np.ndarray, np.ndarray]]]
    promp_demos: tuple[list[np.ndarray], list[np.ndarray]] | None
    promp_weights: int = 20
    n_models: int = 4
    note: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def scale(self) -> float:
        return float(np.linalg.norm(np.ptp(self.ref.mu, axis=0)))

    @property
    def points(self) -> list[tuple[np.ndarray, np.ndarray]]:
        return [p for ev in self.events for p in ev]


def make_model(method: str, st: Setting) -> Any:
    """A fresh model of ``method`` for setting ``st``."""
    hy = st.hyper
    if method == "ProMP":
        if st.promp_demos is None:
            raise ValueError("ProMP takes time input only")
        return ProMP(st.promp_demos[0], st.promp_demos[1], n_weights_per_dim=st.promp_weights)
    if method == "NS-KMP":
        return NullSpaceKMP(st.ref, **hy)
    if method == "KMP":
        return KMP(st.ref, **hy)
    if method == "iKMP":
        return InstantKMP(st.ref, **hy)
    local: Literal["instant", "batch"] = "batch" if method == "mixture of KMPs" else "instant"
    parallel = method == "MiKMP parallel"
    return MixtureKMP(st.ref, n_models=st.n_models, local=local, parallel=parallel, **hy)


# ---------------------------------------------------------------------------- settings
def writing_settings(letters: tuple[str, ...] = ("A", "G"), n_points: int = 200) -> list[Setting]:
    """Table I: letters A and G, N = 200, D = 2, three desired points (time input)."""
    out = []
    for name in letters:
        demos = datasets.letter(name, n_demos=5, n_samples=200, random_state=0)
        ref = ReferenceTrajectory.from_demos(demos.inputs, demos.outputs, n_points=n_points)
        t0, t1 = float(ref.s[0, 0]), float(ref.s[-1, 0])
        scale = float(np.linalg.norm(np.ptp(ref.mu, axis=0)))
        dirs = np.array([[1.0, 0.0], [0.0, 1.0], [-0.7071, -0.7071]])
        pts = []
        for frac, d in zip((0.25, 0.5, 0.75), dirs, strict=True):
            t = t0 + frac * (t1 - t0)
            j = int(np.argmin(np.abs(ref.s[:, 0] - t)))
            pts.append((np.array([t]), ref.mu[j] + 0.1 * scale * d))
        out.append(
            Setting(
                name=f"writing-{name}",
                ref=ref,
                hyper={"kh": 50.0, "lambda_mean": 1.0},
                events=[pts],
                promp_demos=(demos.inputs, demos.outputs),
                note="desired points at 25/50/75 % of the time, 10 % of the scale off the mean",
            )
        )
    return out


def obstacle_setting(n_points: int = 100) -> Setting:
    """Table II: the 3-D figure-eight, N = 100, two guidance events of two desired points each.

    Event ``(t, dp)``: ``(t, p_t)`` and ``(t + 1 s, p_t + dp)`` with ``p_t`` the current adapted
    position (exact KMP, computed beforehand so that every method gets the same points); the
    paper's hyperparameters ``kh = 0.2``, ``lambda_m = lambda_c = 2``.
    """
    demos = datasets.figure_eight(n_demos=5, n_samples=200, random_state=0)
    ref = ReferenceTrajectory.from_demos(demos.inputs, demos.outputs, n_points=n_points)
    hyper = {"kh": 0.2, "lambda_mean": 2.0}
    guidance = [(3.0, np.array([0.0, 0.0, 0.05])), (6.5, np.array([0.0, -0.05, 0.0]))]
    kmp = KMP(ref, **hyper)
    events = []
    for t, dp in guidance:
        p_t = kmp.predict_mean([t])[0]
        ev = [(np.array([t]), p_t), (np.array([t + 1.0]), p_t + dp)]
        for s, mu in ev:
            kmp.add_via_point(s, mu, SIGMA_BAR)
        events.append(ev)
    return Setting(
        name="obstacle",
        ref=ref,
        hyper=hyper,
        events=events,
        promp_demos=(demos.inputs, demos.outputs),
        note="guidance 'up' 5 cm at t = 3 s and 'left' 5 cm at t = 6.5 s, delta_t = 1 s",
    )


def transport_settings(n_points: int = 100) -> list[Setting]:
    """Tables III-IV: the dual-arm transport of the bottom basket (three desired points each).

    Poses are learned in the tangent space of :class:`ikmp.pose.PoseKMP` (6-D outputs
    ``[p; log(q0^-1 q)]``, metres and radians); the left arm's input is the right arm's 7-D pose.
    Right arm: time -> pose, ``kh = 0.05`` (1/s^2), ``lambda = 10``; left arm: pose -> pose,
    ``kh = 10``, ``lambda = 0.1`` (the paper's lambdas; its kh are for its own units).
    """
    tr = datasets.transport(n_demos=5, n_samples=200, random_state=0)
    out = []
    right_hyper: dict[str, Any] = {"kh": 0.05, "lambda_mean": 10.0}
    right = PoseKMP.from_demos(tr.right.inputs, tr.right.outputs, n_points=n_points, **right_hyper)
    b = tr.bottom
    right_pts = [
        (np.array([tr.times["start"]]), tr.start["right"]),
        (np.array([tr.times["pick"]]), b["pick"]["right"]),
        (np.array([tr.times["place"]]), b["place"]["right"]),
    ]
    ch = right.chart
    out.append(
        Setting(
            name="transport-right",
            ref=right.model.ref,
            hyper=right_hyper,
            events=[[(s, ch.to_tangent(p)) for s, p in right_pts]],
            promp_demos=(tr.right.inputs, [ch.to_tangent(p) for p in tr.right.outputs]),
            note="right arm, time -> pose (6-D tangent outputs), bottom basket start/pick/place",
        )
    )
    left_hyper: dict[str, Any] = {"kh": 10.0, "lambda_mean": 0.1}
    left = PoseKMP.from_demos(tr.left.inputs, tr.left.outputs, n_points=n_points, **left_hyper)
    chl = left.chart
    left_pts = [
        (left.canonical_inputs(tr.start["right"])[0], tr.start["left"]),
        (left.canonical_inputs(b["pick"]["right"])[0], b["pick"]["left"]),
        (left.canonical_inputs(b["place"]["right"])[0], b["place"]["left"]),
    ]
    out.append(
        Setting(
            name="transport-left",
            ref=left.model.ref,
            hyper=left_hyper,
            events=[[(s, chl.to_tangent(p)) for s, p in left_pts]],
            promp_demos=None,
            note="left arm, right arm's 7-D pose -> pose (6-D tangent outputs); ProMP: time only",
        )
    )
    return out


# ---------------------------------------------------------------------------- running
def _errors(model: Any, st: Setting) -> dict[str, Any]:
    S = np.stack([s for s, _ in st.points])
    M = np.stack([m for _, m in st.points])
    scale = st.scale
    pred = model.predict_mean(S)
    adapt = np.linalg.norm(pred - M, axis=1) / scale
    ref = st.ref
    d = np.min(np.linalg.norm(ref.s[:, None, :] - S[None, :, :], axis=2), axis=1)
    window = 0.1 * float(np.linalg.norm(np.ptp(ref.s, axis=0)))
    mask = d > window
    full = model.predict_mean(ref.s)
    shape = float(np.sqrt(np.mean(np.sum((full[mask] - ref.mu[mask]) ** 2, axis=1)))) / scale
    return {
        "adaptation": [float(x) for x in adapt],
        "adaptation_max": float(adapt.max()),
        "shape_rmse": shape,
        "scale": scale,
    }


def _time_once(method: str, st: Setting, samples: dict[str, list[float]]) -> Any:
    """One repetition of ``method`` on ``st`` (a fresh model); appends to ``samples`` and
    returns the model."""
    model = make_model(method, st)
    ids = []
    for ev in st.events:
        S = np.stack([s for s, _ in ev])
        M = np.stack([mu for _, mu in ev])
        with stopwatch() as sw:
            got = model.add_via_points(S, M, SIGMA_BAR)
        samples["update"].append(sw.elapsed)
        ids.extend(got)
    mu0 = st.points[0][1]
    delta = 0.02 * st.scale * np.ones_like(mu0) / np.sqrt(mu0.size)
    for target in (mu0 + delta, mu0):
        with stopwatch() as sw:
            model.move_via_point(ids[0], target)
        samples["move"].append(sw.elapsed)
    q1 = st.ref.s[len(st.ref.s) // 3][None, :]
    for _ in range(5):
        with stopwatch() as sw:
            model.predict(q1)
        samples["predict_1"].append(sw.elapsed)
    with stopwatch() as sw:
        model.predict(st.ref.s)
    samples["predict_N"].append(sw.elapsed)
    return model


def _finish(method: str, model: Any, st: Setting, errors: dict, extra: dict) -> None:
    """Errors and counters of the last repetition's model, then close it."""
    errors[st.name] = _errors(model, st)
    if method == "NS-KMP" and model.last_result is not None:
        extra[st.name] = {
            "optimiser_iterations": int(model.last_result.nit),
            "optimiser_success": bool(model.last_result.success),
            "search_range": model.search_range,
        }
    if hasattr(model, "n_refits"):
        extra.setdefault(st.name, {})["n_refits"] = int(model.n_refits)


def run_task(
    task: str,
    settings: list[Setting],
    methods: tuple[str, ...],
    repeats: int,
    progress: bool = True,
) -> dict[str, Any]:
    """Run ``methods`` on ``settings`` (one paper table); returns the result dictionary.

    Interleaved: every repetition times each method once on each setting, so a change in the
    machine's load affects all methods alike and the ratios stay comparable.
    """
    skipped: dict[str, str] = {}
    run = []
    for method in methods:
        if method == "ProMP" and any(st.promp_demos is None for st in settings):
            skipped[method] = "time input only (the input here is a 7-D pose)"
        elif method == "ProMP" and importlib.util.find_spec("movement_primitives") is None:
            skipped[method] = "movement_primitives is not installed: pip install -e '.[baselines]'"
        else:
            run.append(method)
    keys = ("update", "move", "predict_1", "predict_N")
    samples: dict[str, dict[str, list[float]]] = {m: {k: [] for k in keys} for m in run}
    errors: dict[str, dict[str, Any]] = {m: {} for m in run}
    extra: dict[str, dict[str, Any]] = {m: {} for m in run}
    bar = Progress(repeats, task, enabled=progress)
    for rep in range(repeats):
        for st in settings:
            for method in run:
                model = _time_once(method, st, samples[method])
                if rep == repeats - 1:
                    _finish(method, model, st, errors[method], extra[method])
                if hasattr(model, "close"):
                    model.close()
        bar.step(f"repetition {rep + 1}")
    bar.close()
    results: dict[str, Any] = {
        m: {
            **{k: stats(samples[m][k]) for k in keys},
            "errors": errors[m],
            "extra": extra[m],
        }
        for m in run
    }
    kmp = results.get("KMP")
    for r in results.values():
        r["update_speedup_vs_KMP"] = ratio(kmp["update"], r["update"]) if kmp else None
        r["predict_1_vs_KMP"] = ratio(r["predict_1"], kmp["predict_1"]) if kmp else None
    paper_key = task if task in PAPER else None
    return {
        "task": task,
        "settings": [
            {
                "name": st.name,
                "N": st.ref.n_points,
                "I": st.ref.input_dim,
                "D": st.ref.output_dim,
                "hyper": st.hyper,
                "n_models": st.n_models,
                "desired_points": [{"s": s.tolist(), "mu": mu.tolist()} for s, mu in st.points],
                "events": len(st.events),
                "scale": st.scale,
                "note": st.note,
            }
            for st in settings
        ],
        "repeats": repeats,
        "methods": results,
        "skipped": skipped,
        "paper": {m: list(v) for m, v in PAPER.get(paper_key or "", {}).items()},
        "paper_table": PAPER_TABLE.get(task, ""),
    }


def task_checks(res: dict[str, Any]) -> list[dict]:
    """The issue's targets that a task run can decide."""
    out = []
    m = res["methods"]
    if res["task"] == "writing" and "ProMP" in m and "iKMP" in m:
        r = ratio(m["iKMP"]["update"], m["ProMP"]["update"])
        out.append(
            check(
                "iKMP adding the writing task's 3 points / ProMP conditioning",
                r,
                3.0,
                "<=",
                "time ratio, same run",
            )
        )
        r = ratio(m["iKMP"]["move"], m["ProMP"]["update"])
        out.append(
            check("iKMP move (drag) / ProMP conditioning", r, 1.0, "<", "time ratio, same run")
        )
    for name in ("KMP", "iKMP", "MiKMP"):
        if name in m:
            worst = max(e["adaptation_max"] for e in m[name]["errors"].values())
            out.append(
                check(
                    f"{name} adaptation error at sigma_bar = 1e-9 I ({res['task']})",
                    worst,
                    1e-3,
                    "<",
                    "max distance to a desired point / trajectory scale",
                )
            )
    return out


def markdown(res: dict[str, Any]) -> str:
    """The task's table: ours beside the paper's (its machine)."""
    m = res["methods"]
    paper = res.get("paper", {})
    names = ", ".join(f"{s['name']} (N={s['N']}, I={s['I']}, D={s['D']})" for s in res["settings"])
    unit = "per guidance event (2 points)" if res["task"] == "obstacle" else "all desired points"
    lines = [
        f"### {res['task']}: {names}",
        "",
        f"Update = adding {unit}; medians [quartiles] over {res['repeats']} repeats per setting; "
        f"errors relative to the trajectory scale; paper = {res.get('paper_table') or '-'} "
        "(its machine, for reference only).",
        "",
    ]
    rows = []
    for name, r in m.items():
        pu, pp = paper.get(name, (None, None))
        errs = r["errors"].values()
        rows.append(
            [
                name,
                fmt_stat(r["update"]),
                fmt_ratio(r["update_speedup_vs_KMP"]),
                fmt_stat(r["move"]),
                fmt_stat(r["predict_1"]),
                fmt_ratio(r["predict_1_vs_KMP"]),
                fmt_stat(r["predict_N"]),
                f"{max(e['adaptation_max'] for e in errs):.2e}",
                f"{max(e['shape_rmse'] for e in errs):.2e}",
                fmt_time(pu),
                fmt_time(pp),
            ]
        )
    header = [
        "method",
        "update",
        "KMP / it",
        "move",
        "predict 1",
        "it / KMP",
        "predict N",
        "adapt. err",
        "shape err",
        "paper update (its machine)",
        "paper predict (its machine)",
    ]
    lines.append(md_table(header, rows))
    for name, why in res.get("skipped", {}).items():
        lines.append(f"\n{name}: not run ({why}).")
    if "NS-KMP" in m:
        ns = m["NS-KMP"]
        worst = max(e["adaptation_max"] for e in ns["errors"].values())
        verdict = "passes through" if worst < 1e-3 else "does not pass through"
        box = [x.get("search_range") for x in ns["extra"].values() if "search_range" in x]
        lines.append(
            f"\nNS-KMP {verdict} the desired points (largest adaptation error {worst:.2e} of the "
            f"scale; optimiser box {box[0] if box else '?'} x scale)."
        )
    return "\n".join(lines)


SETTINGS: dict[str, Callable[[], list[Setting]]] = {
    "writing": writing_settings,
    "obstacle": lambda: [obstacle_setting()],
    "transport": transport_settings,
}
