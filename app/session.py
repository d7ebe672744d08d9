"""One browser tab's state: task, method, hyperparameters, desired points and the action log.

Every change goes through :meth:`Session.apply`, which validates the action completely, applies it
and records it with its time (seconds since the session started). A failing action raises
``ValueError`` with a message for the page and leaves the session as it was. The log is a complete
recipe: replaying it on a fresh session gives the same trajectories (see :mod:`app.replay`).

Session files are versioned JSON (``FORMAT``, ``VERSION``), written atomically (temporary file,
fsync, ``os.replace``) into a sessions folder under a safe name. A file holds at most
:data:`MAX_SESSION_BYTES`; a save that would write more is refused before anything is written, so
every file the app writes loads again. Uploaded demonstrations are recorded in the log as JSON
text, after :func:`app.tasks.prepare_writing_demos` (long demos subsampled, metadata cut), which
keeps each upload small. :func:`parse_session` checks every field's type (numbers are finite
floats or integers that fit a float, strings are strings, lists are lists) and raises
``ValueError`` naming the field.
"""

from __future__ import annotations

import contextlib
import copy
import datetime as _dt
import importlib.util
import json
import math
import os
import re
import stat
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

import ikmp
from ikmp import datasets
from ikmp.kmp import all_or_nothing

from . import tasks as T

FloatArray = NDArray[np.float64]

FORMAT = "ikmp-demo-session"
#: Session file format. 2: pose tracks are learned about their average position (files of
#: version 1 replay as they were recorded, without; see :class:`TrackModel`).
VERSION = 2
#: Largest session file read or written (bytes).
MAX_SESSION_BYTES = 32 * 2**20
#: Largest JSON text of recorded demonstrations :meth:`Session.apply` reads: an upload the server
#: loaded under ``ikmp.datasets.MAX_BYTES`` and wrote as JSON, which may be longer than its CSV
#: or NPY (a session file holds far less: it records the demos after subsampling).
MAX_DEMOS_TEXT_BYTES = 4 * datasets.MAX_BYTES
ACTIONS = (
    "task",
    "method",
    "params",
    "add",
    "move",
    "remove",
    "clear",
    "guidance",
    "basket",
    "perturb",
)


def _promp_available() -> bool:
    # ikmp.baselines.ProMP imports movement_primitives on first use: ask for the package itself.
    return importlib.util.find_spec("movement_primitives") is not None


METHODS: tuple[str, ...] = ("KMP", "iKMP", "MiKMP", "MiKMP parallel") + (
    ("ProMP",) if _promp_available() else ()
)
DEFAULT_METHOD = "MiKMP"
#: Largest displacement (m) of the transport's right hand by the perturbation.
MAX_PERTURB = 0.3


# ----------------------------------------------------------------------------- models
class TrackModel:
    """The model of one track under a method, with the desired points' model ids.

    ``predict`` returns outputs in the task's output space: (Q, D), or (Q, 7) poses.
    """

    def __init__(
        self,
        track: T.Track,
        method: str,
        kh: float,
        lam: float,
        n_models: int,
        center_poses: bool = True,
    ) -> None:
        if method not in METHODS:
            raise ValueError(f"unknown method {method!r}; methods: {', '.join(METHODS)}")
        self.track = track
        self.method = method
        ref = track.ref
        #: Outputs are learned about the reference's average output, not the origin: eq. (1)'s
        #: regularisation pulls the adapted mean towards 0 by an amount that grows with the
        #: outputs' distance from it (demos uploaded far from the origin came out off their own
        #: reference; a left hand whose input, the right hand, was moved off the demonstrations
        #: fell towards the world origin). For a pose track only its position is moved: ``offset``
        #: is over its poses ``[p; q]``, ``_t_offset`` over its chart's outputs ``[p; v]``.
        self.offset: FloatArray | float = 0.0
        self._t_offset: FloatArray | float = 0.0
        if not track.is_pose:
            self.offset = self._t_offset = np.asarray(ref.mu.mean(axis=0), dtype=np.float64)
        elif center_poses:  # (not for sessions of file version 1, which had none)
            c = np.asarray(ref.mu[:, :3].mean(axis=0), dtype=np.float64)
            self._t_offset = np.concatenate([c, np.zeros(ref.output_dim - 3)])
            self.offset = np.concatenate([c, np.zeros(4)])
        ref = ikmp.ReferenceTrajectory(ref.s, ref.mu - self._t_offset, ref.sigma)
        base: Any
        if method == "ProMP":
            if track.is_pose or not track.time_input:
                raise ValueError(
                    "ProMP takes time input and vector outputs only: not available "
                    "for the transport task"
                )
            from ikmp.baselines import ProMP

            outputs = [o - self.offset for o in track.demo_outputs]
            base = ProMP(track.demo_inputs, outputs, n_points=ref.n_points)
        elif method == "KMP":
            base = ikmp.KMP(ref, kh=kh, lambda_mean=lam)
        elif method == "iKMP":
            base = ikmp.InstantKMP(ref, kh=kh, lambda_mean=lam)
        else:
            n = min(n_models, ref.n_points)
            base = ikmp.MixtureKMP(
                ref, n, parallel=method == "MiKMP parallel", kh=kh, lambda_mean=lam
            )
        if track.is_pose:
            from ikmp.pose import PoseKMP

            pm = track.pose_model
            self.model: Any = PoseKMP(base, pm.chart, pm.input_q_ref)
        else:
            self.model = base

    def with_params(self, kh: float, lam: float, n_models: int) -> TrackModel:
        """The same method with new hyperparameters, carrying the desired points under the same
        ids (``clone``: the point set slot for slot, one refit, where adding the points again
        could place them otherwise by eq. 5); ProMP takes none of them."""
        new = copy.copy(self)  # (the track, method and offset are shared)
        kw: dict[str, Any] = {} if self.method == "ProMP" else {"kh": kh, "lambda_mean": lam}
        if self.method.startswith("MiKMP"):
            kw["n_models"] = min(n_models, self.track.ref.n_points)
        new.model = self.model.clone(**kw)
        return new

    def add(self, s: FloatArray, y: FloatArray) -> int:
        return int(self.model.add_via_point(s, y - self.offset))

    def add_many(self, S: FloatArray, Y: FloatArray) -> list[int]:
        """Several points, all or nothing, in one update (``add_via_points``)."""
        return [int(i) for i in self.model.add_via_points(S, Y - self.offset)]

    def move(self, mid: int, y: FloatArray) -> None:
        self.model.move_via_point(mid, y - self.offset)

    def remove_many(self, mids: list[int]) -> None:
        """Several points, all or nothing, in one update (``remove_via_points``)."""
        self.model.remove_via_points(mids)

    def remove(self, mid: int) -> None:
        self.model.remove_via_point(mid)

    def _base(self) -> Any:
        return self.model.model if self.track.is_pose else self.model

    def _canonical(self, S: FloatArray) -> FloatArray:
        if self.track.is_pose:
            return np.asarray(self.model.canonical_inputs(S), dtype=np.float64)
        return np.asarray(S, dtype=np.float64)

    def _out(self, mean: FloatArray) -> FloatArray:
        if self.track.is_pose:
            return np.asarray(self.model.chart.from_tangent(mean + self._t_offset))
        return mean + self.offset

    def predict(self, S: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Mean (Q, Dout) and standard deviation per output (Q, Dout) (0 for quaternions).

        A pose track is predicted in its chart's tangent space (the model's outputs) and mapped
        to poses; its standard deviations are those of the position.
        """
        mean, cov = self._base().predict(self._canonical(S))
        d = np.sqrt(np.maximum(np.diagonal(cov, axis1=1, axis2=2), 0.0))
        mean = self._out(mean)
        std = np.zeros_like(mean)
        std[:, : d.shape[1] if not self.track.is_pose else 3] = d[
            :, : 3 if self.track.is_pose else d.shape[1]
        ]
        return mean, std

    def predict_mean(self, S: FloatArray) -> FloatArray:
        """Mean (Q, Dout). A mixture reuses the fusion weights of eq. (17) of its last full
        prediction at the same queries (they do not depend on the desired means)."""
        base, Sc = self._base(), self._canonical(S)
        return self._out(np.asarray(base.predict_mean(Sc), dtype=np.float64))

    def close(self) -> None:
        base = getattr(self.model, "model", self.model)
        if hasattr(base, "close"):
            base.close()


# ----------------------------------------------------------------------------- state
@dataclass
class Via:
    """A desired point: its track, input ``s`` (I,), output ``y`` (D or 7,)."""

    track: str
    s: FloatArray
    y: FloatArray


@dataclass
class Prediction:
    """A track's current prediction at its query inputs."""

    S: FloatArray  # (Q, I)
    mean: FloatArray  # (Q, Dout)
    std: FloatArray  # (Q, Dout)


#: Actions that rebuild the models (the task's demos -> reference -> model fit); every other
#: action adapts the models in place (desired points added, moved, removed; the left arm's input).
BUILDS = ("task", "method", "params")


@dataclass
class Timing:
    """Wall-clock times of the last actions, in ms (what the readout shows)."""

    #: The last adaptation: an add, move, remove, ... of desired points (for a task, its last
    #: opening point). None after a rebuild that made none (a method or hyperparameter change).
    update_ms: float | None = None
    #: The last rebuild (:data:`BUILDS`): for a task, fitting the reference to the demos too.
    build_ms: float = 0.0
    #: The last prediction of every track at its query inputs.
    predict_ms: float = 0.0


@dataclass
class Change:
    """What an action changed, for the scene: ``kind`` in task/model/move/perturb/none."""

    kind: str
    vids: list[int] = field(default_factory=list)


brief = T.brief


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _finite(v: Any, what: str) -> float:
    """``v`` as a finite float; ``ValueError`` for a non-number, NaN, inf or a too-large int."""
    if not _is_number(v):
        raise ValueError(f"{what} must be a number, got {brief(v)}")
    try:
        f = float(v)
    except OverflowError:
        raise ValueError(f"{what} is too large ({brief(v)})") from None
    if not math.isfinite(f):
        raise ValueError(f"{what} is NaN or infinite")
    return f


def _floats(v: Any, what: str, n: int | None = None) -> FloatArray:
    if _is_number(v):
        v = [v]
    if not isinstance(v, (list, tuple)):
        raise ValueError(f"{what} must be a list of numbers, got {brief(v)}")
    if n is not None and len(v) != n:  # (before converting: a file may hold millions)
        raise ValueError(f"{what} must have {n} values, got {len(v)}")
    if not all(_is_number(x) for x in v):
        raise ValueError(f"{what} must be a list of numbers, got {brief(v)}")
    vals = []
    for x in v:
        try:
            vals.append(float(x))
        except OverflowError:
            raise ValueError(f"{what} contains a number too large ({brief(x)})") from None
    a = np.array(vals, dtype=np.float64)
    if n is not None and a.shape != (n,):
        raise ValueError(f"{what} must have {n} values, got {a.size}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{what} contains NaN or inf")
    return a


def _load_recorded_demos(text: str) -> tuple[datasets.Demos, str, str]:
    """Demonstrations from the JSON text of a task action: the demos as the writing task keeps
    them (:func:`app.tasks.prepare_writing_demos`), their JSON text (what the log records) and
    the note for the page. The task is built from the recorded text itself, so a replay of the
    log builds the same task bit for bit."""
    data = text.encode("utf-8", errors="surrogatepass")
    raw = datasets.load_demos(
        data, format="json", filename="demos.json", max_bytes=MAX_DEMOS_TEXT_BYTES
    )
    prepared, note = T.prepare_writing_demos(raw)
    if prepared is raw:
        return raw, text, note
    canon = datasets.dump_demos(prepared, "json")
    demos = datasets.load_demos(canon, format="json", filename="demos.json")
    return demos, canon.decode(), note


def prepare_upload(
    content: bytes, filename: str, max_bytes: int = datasets.MAX_BYTES
) -> tuple[str, str]:
    """An uploaded demonstration file as the ``demos`` text of a task action, and a note for the
    page ('' or what was subsampled, :func:`app.tasks.prepare_writing_demos`); ``ValueError``
    names the problem (a file over ``max_bytes`` too). The text is small whatever the file's
    size (at most ``app.tasks.MAX_UPLOAD_SAMPLES`` samples), so sessions holding uploads stay
    loadable."""
    try:
        d = datasets.load_demos(bytes(content), filename=filename or "upload", max_bytes=max_bytes)
    except ValueError as exc:  # (the page has no format= argument to pass)
        msg = str(exc).replace(" or pass format=", "").replace("; pass format= (one of", " (use")
        raise ValueError(msg) from None
    prepared, note = T.prepare_writing_demos(d)
    return datasets.dump_demos(prepared, "json").decode(), note


class Session:
    """Per-tab state (see the module docstring).

    Parameters
    ----------
    task : initial task name (its opening actions are applied and recorded).
    letter : initial letter of the writing task.
    method : initial method.
    record : record actions in :attr:`log`.
    """

    def __init__(
        self,
        task: str = "writing",
        letter: str = T.DEFAULT_LETTER,
        method: str = DEFAULT_METHOD,
        *,
        opening: bool = True,
        demos: str | None = None,
        t: float | None = None,
        version: int = VERSION,
    ) -> None:
        #: File format version the session's models follow (and its saves record).
        self.version = version
        self.t0 = time.monotonic()
        self.log: list[dict[str, Any]] = []
        self.method = DEFAULT_METHOD
        self.task: T.Task
        self.params: T.Params
        self.models: dict[str, TrackModel] = {}
        self.via: dict[int, Via] = {}
        self.mids: dict[int, int] = {}  # session vid -> model id
        self.next_vid = 0
        self.pred: dict[str, Prediction] = {}
        self.perturbation = np.zeros(3)
        self.timing = Timing()
        #: (task, lo, hi) of :func:`app.tasks.workspace_box`, for the task it was computed for.
        self._workspace: tuple[Any, FloatArray, FloatArray] | None = None
        self._opening_ms: float | None = None  # the last opening adaptation of a task action
        if method != DEFAULT_METHOD:
            self._check_method(method)
            self.method = method
        first: dict[str, Any] = {"type": "task", "task": task, "letter": letter, "opening": opening}
        if demos is not None:
            first["demos"] = demos
        self.apply(first, t=t)

    # ------------------------------------------------------------------ helpers
    def now(self) -> float:
        return time.monotonic() - self.t0

    def _check_method(self, method: Any) -> str:
        if not isinstance(method, str) or method not in METHODS:
            raise ValueError(f"unknown method {brief(method)}; methods: {', '.join(METHODS)}")
        return method

    def _build_models(
        self, task: T.Task, method: str, params: T.Params, vias: dict[int, Via]
    ) -> tuple[dict[str, TrackModel], dict[int, int]]:
        models: dict[str, TrackModel] = {}
        try:
            for i, (name, tr) in enumerate(task.tracks.items()):
                models[name] = TrackModel(
                    tr, method, params.kh[i], params.lam[i], params.n_models, self.version >= 2
                )
            mids = {}
            for vid in sorted(vias):
                v = vias[vid]
                mids[vid] = models[v.track].add(v.s, v.y)
        except Exception:
            for m in models.values():
                m.close()
            raise
        return models, mids

    def _swap_models(self, models: dict[str, TrackModel], mids: dict[int, int]) -> None:
        for m in self.models.values():
            if m not in models.values():
                m.close()
        self.models, self.mids = models, mids

    def track_query(self, name: str) -> FloatArray:
        """Query inputs of a track: the reference grid, or (left arm) the right arm's poses."""
        tr = self.task.tracks[name]
        if name == "left":
            P = self.pred["right"].mean.copy()
            P[:, :3] += self.perturbation
            return P
        return np.asarray(tr.ref.s)

    def mean_at(self, name: str, t: float) -> FloatArray:
        """The shown mean of time-input track ``name`` at time ``t`` (s), ``(Dout,)``.

        Linear between the two grid times around ``t`` (a pose's quaternion renormalised), from
        the prediction already made: asking the model for a new query set would change the
        products it keeps, so a replay (which records the point, not how it was placed) would no
        longer repeat the live computations bit for bit.
        """
        p = self.pred[name]
        grid = p.S[:, 0]
        k = int(np.clip(np.searchsorted(grid, t), 1, len(grid) - 1))
        w = float(np.clip((t - grid[k - 1]) / (grid[k] - grid[k - 1]), 0.0, 1.0))
        y = (1.0 - w) * p.mean[k - 1] + w * p.mean[k]
        if self.task.tracks[name].is_pose:
            y[3:] /= np.linalg.norm(y[3:])
        return np.asarray(y, dtype=np.float64)

    def refresh(self, full: bool = True) -> None:
        """Recompute every track's prediction (``full``: with covariances)."""
        t = time.perf_counter()
        for name in self.task.tracks:
            S = self.track_query(name)
            m = self.models[name]
            if full or name not in self.pred:
                mean, std = m.predict(S)
            else:
                mean, std = m.predict_mean(S), self.pred[name].std
            self.pred[name] = Prediction(S, mean, std)
        self.timing.predict_ms = 1e3 * (time.perf_counter() - t)

    def trajectories(self) -> dict[str, FloatArray]:
        """The adapted mean of every track at its query inputs, ``{track: (Q, Dout)}`` (after a
        full prediction)."""
        self.refresh(full=True)
        return {k: p.mean.copy() for k, p in self.pred.items()}

    def position_at(self, t: float) -> FloatArray:
        """World position of the main track's adapted mean at time ``t``."""
        m = self.models["main"]
        return self.task.world("main", m.predict_mean(np.array([[t]])))[0]

    # ------------------------------------------------------------------ actions
    def apply(
        self, action: dict[str, Any], *, record: bool = True, t: float | None = None
    ) -> Change:
        """Validate and apply one action; ``ValueError`` leaves the session unchanged."""
        if not isinstance(action, dict):
            raise ValueError("an action must be an object")
        kind = action.get("type")
        if not isinstance(kind, str) or kind not in ACTIONS:
            raise ValueError(f"unknown action {brief(kind)}")
        if t is not None:
            t = _finite(t, "action time t")
        handler = getattr(self, f"_do_{kind}")
        t_upd = time.perf_counter()
        change, recorded = handler(action)
        upd = 1e3 * (time.perf_counter() - t_upd)
        if record:
            for a in recorded:
                self.log.append({"t": round(self.now() if t is None else t, 4), **a})
        if t is not None and t > self.now():
            # A recorded time (a load or replay): the clock goes on from it, so that the actions
            # after a load are recorded after the loaded ones (a replay keeps their order).
            self.t0 = time.monotonic() - t
        self.refresh(full=change.kind != "move")
        if kind in BUILDS:
            self.timing.build_ms = upd
            self.timing.update_ms = self._opening_ms if kind == "task" else None
        else:
            self.timing.update_ms = upd
        return change

    def _do_task(self, a: dict[str, Any]) -> tuple[Change, list[dict[str, Any]]]:
        name = a.get("task")
        if not isinstance(name, str) or name not in T.TASKS:
            raise ValueError(f"unknown task {brief(name)}; tasks: {', '.join(T.TASKS)}")
        demos = None
        demos_text = ""
        note = ""
        letter = a.get("letter", T.DEFAULT_LETTER)
        if a.get("demos") is not None:
            if name != "writing":
                raise ValueError("demonstrations can be uploaded for the writing task only")
            if not isinstance(a["demos"], str):
                raise ValueError("demos must be a JSON text")
            demos, demos_text, note = _load_recorded_demos(a["demos"])
        elif name == "writing" and not isinstance(letter, str):
            raise ValueError("letter must be a string")
        task = T.make_task(
            name, letter if isinstance(letter, str) else T.DEFAULT_LETTER, demos, note
        )
        params = task.defaults
        method = self.method
        if method == "ProMP" and name == "transport":
            method = DEFAULT_METHOD
        models, mids = self._build_models(task, method, params, {})
        old = self.__dict__.copy()
        self._swap_models(models, mids)
        self.task, self.params, self.method = task, params, method
        self.via, self.next_vid, self.perturbation = {}, 0, np.zeros(3)
        self.pred = {}
        self._opening_ms = None
        rec: dict[str, Any] = {"type": "task", "task": name}
        if name == "writing":
            rec["letter"] = task.label
            if demos is not None:
                rec["demos"] = demos_text
        recorded = [rec]
        if a.get("opening", True):
            try:
                # Predicted after every step, as a replay of the recorded steps does: the models
                # cache products with their last queries, so the same calls give the same bits.
                self.refresh()
                for sub in task.opening():
                    t_sub = time.perf_counter()
                    _, r = getattr(self, f"_do_{sub['type']}")(sub)
                    self._opening_ms = 1e3 * (time.perf_counter() - t_sub)
                    recorded += r
                    self.refresh()
            except Exception:
                self.__dict__.update(old)
                raise
        return Change("task"), recorded

    def _do_method(self, a: dict[str, Any]) -> tuple[Change, list[dict[str, Any]]]:
        method = self._check_method(a.get("method"))
        models, mids = self._build_models(self.task, method, self.params, self.via)
        self._swap_models(models, mids)
        self.method = method
        return Change("model"), [{"type": "method", "method": method}]

    def _do_params(self, a: dict[str, Any]) -> tuple[Change, list[dict[str, Any]]]:
        raw = {k: a.get(k) for k in ("kh", "lam", "n_models")}
        params = T.check_params(raw, len(self.task.tracks), self.task.n_points, self.task.kh_ranges)
        models: dict[str, TrackModel] = {}
        try:  # each track's model with the new values, its points and ids carried over
            for i, (name, m) in enumerate(self.models.items()):
                models[name] = m.with_params(params.kh[i], params.lam[i], params.n_models)
        except Exception:
            for m in models.values():
                m.close()
            raise
        self._swap_models(models, dict(self.mids))
        self.params = params
        return Change("model"), [{"type": "params", **params.as_dict()}]

    def _check_track(self, name: Any) -> str:
        if not isinstance(name, str) or name not in self.task.tracks:
            raise ValueError(
                f"unknown track {brief(name)} for task {self.task.name}; tracks: "
                f"{', '.join(self.task.tracks)}"
            )
        return name

    def _check_vid(self, vid: Any) -> int:
        if isinstance(vid, bool) or not isinstance(vid, int) or vid not in self.via:
            raise ValueError(f"no via-point {brief(vid)}")
        return vid

    def _dims(self, track: str) -> tuple[int, int]:
        tr = self.task.tracks[track]
        D = 7 if tr.is_pose else tr.ref.output_dim
        return (7 if tr.is_pose and not tr.time_input else tr.ref.input_dim), D

    def _check_workspace(self, track: str, y: FloatArray) -> None:
        """Refuse a desired point outside :func:`app.tasks.workspace_box` of the task (a session
        file can hold any number; the page's drags stop at the box's edge)."""
        cached = self._workspace
        if cached is None or cached[0] is not self.task:
            cached = (self.task, *T.workspace_box(self.task))
            self._workspace = cached
        _, lo, hi = cached
        p = self.task.world(track, y[None, :])[0]
        if not np.all((p >= lo) & (p <= hi)):
            box = ", ".join(f"[{a:.3g}, {b:.3g}]" for a, b in zip(lo, hi, strict=True))
            raise ValueError(
                f"via-point position {brief(p.tolist())} is outside the task's workspace "
                f"({box} m: its reference and demonstrations, {T.WORKSPACE_MARGIN:g} m around)"
            )

    def _add_many(self, track: str, S: FloatArray, Y: FloatArray) -> list[int]:
        for y in Y:
            self._check_workspace(track, y)
        mids = self.models[track].add_many(S, Y)
        return [self._record(track, S[i].copy(), Y[i].copy(), m) for i, m in enumerate(mids)]

    def _record(self, track: str, s: FloatArray, y: FloatArray, mid: int) -> int:
        """The session's id for the point its track's model took as ``mid``."""
        vid = self.next_vid
        self.next_vid += 1
        self.via[vid] = Via(track, s, y)
        self.mids[vid] = mid
        return vid

    def _check_add(self, a: dict[str, Any], vid: int) -> tuple[str, FloatArray, FloatArray]:
        """Track, input ``s`` and output ``y`` of add action ``a``, whose point would take id
        ``vid``: every check of :meth:`_do_add` (the time range and the workspace too), without
        changing anything."""
        track = self._check_track(a.get("track", "main"))
        I, D = self._dims(track)
        s = _floats(a.get("s"), "via-point input s", I)
        y = _floats(a.get("y"), "via-point output y", D)
        tr = self.task.tracks[track]
        if tr.time_input:
            lo, hi = float(tr.ref.s[0, 0]), float(tr.ref.s[-1, 0])
            if not lo <= s[0] <= hi:
                raise ValueError(f"via-point time {s[0]:g} is outside [{lo:g}, {hi:g}] s")
        if "vid" in a and a["vid"] != vid:
            raise ValueError(
                f"via-point id {brief(a['vid'])} does not follow the log (expected {vid})"
            )
        self._check_workspace(track, y)
        return track, s, y

    def _do_add(self, a: dict[str, Any]) -> tuple[Change, list[dict[str, Any]]]:
        track, s, y = self._check_add(a, self.next_vid)
        vid = self._record(track, s, y, self.models[track].add(s, y))
        rec = {"type": "add", "vid": vid, "track": track, "s": s.tolist(), "y": y.tolist()}
        return Change("model", [vid]), [rec]

    def _do_move(self, a: dict[str, Any]) -> tuple[Change, list[dict[str, Any]]]:
        vid = self._check_vid(a.get("vid"))
        v = self.via[vid]
        y = _floats(a.get("y"), "via-point output y", len(v.y))
        self._check_workspace(v.track, y)
        self.models[v.track].move(self.mids[vid], y)
        v.y = y
        return Change("move", [vid]), [{"type": "move", "vid": vid, "y": y.tolist()}]

    def _do_remove(self, a: dict[str, Any]) -> tuple[Change, list[dict[str, Any]]]:
        vid = self._check_vid(a.get("vid"))
        v = self.via[vid]
        self.models[v.track].remove(self.mids[vid])
        del self.via[vid], self.mids[vid]
        return Change("model", [vid]), [{"type": "remove", "vid": vid}]

    def _do_clear(self, a: dict[str, Any]) -> tuple[Change, list[dict[str, Any]]]:
        by_track: dict[str, list[int]] = {}
        for vid in sorted(self.via, reverse=True):  # last added first, as one by one
            by_track.setdefault(self.via[vid].track, []).append(vid)
        for track, vids in by_track.items():  # one update per track (remove_via_points)
            self.models[track].remove_many([self.mids[v] for v in vids])
            for vid in vids:
                del self.via[vid], self.mids[vid]
        self.perturbation = np.zeros(3)
        return Change("model"), [{"type": "clear"}]

    def _do_guidance(self, a: dict[str, Any]) -> tuple[Change, list[dict[str, Any]]]:
        """The paper's guidance: desired points (t, p_t) and (t + delta_t, p_t + delta_p)."""
        if self.task.name != "obstacle":
            raise ValueError("guidance is part of the obstacle task")
        d = a.get("direction")
        if not isinstance(d, str) or d not in T.GUIDANCE:
            raise ValueError(f"unknown guidance {brief(d)}; one of {', '.join(T.GUIDANCE)}")
        t = float(_floats(a.get("at"), "guidance time 'at'", 1)[0])
        task = self.task
        assert isinstance(task, T.ObstacleTask)
        t_end = task.t_end
        if not 0.0 <= t < t_end:
            raise ValueError(f"guidance time {t:g} is outside [0, {t_end:g}) s")
        t2 = min(t + T.GUIDANCE_DT, t_end)
        p = self.position_at(t)
        p2 = p + T.GUIDANCE_DP * T.GUIDANCE[d]
        vids = self._add_many("main", np.array([[t], [t2]]), np.stack([p, p2]))  # all or nothing
        return Change("model", vids), [{"type": "guidance", "direction": d, "at": t}]

    def _do_basket(self, a: dict[str, Any]) -> tuple[Change, list[dict[str, Any]]]:
        """The sub-actions of :meth:`app.tasks.TransportTask.basket_actions`, a clear and desired
        points, with the points of each track added in one update (``add_via_points``).

        The same as the sub-actions one by one (the same ids in the same order), except that each
        track's model solves once, after its last point, and that every point is checked (as
        :meth:`_do_add` does) before anything changes. A refusal leaves the session exactly as
        it was, its models bit for bit (:func:`ikmp.kmp.all_or_nothing`).
        """
        if self.task.name != "transport":
            raise ValueError("baskets are part of the transport task")
        task = self.task
        assert isinstance(task, T.TransportTask)
        which = a.get("which")
        if not isinstance(which, str) or which not in ("top", "bottom"):
            raise ValueError(f"basket must be 'top' or 'bottom', got {brief(which)}")
        clear, *adds = task.basket_actions(which)
        assert clear == {"type": "clear"} and all(sub["type"] == "add" for sub in adds)
        # After the clear the points take ids next_vid, next_vid + 1, ... in order, as one by one.
        points = [self._check_add(sub, self.next_vid + i) for i, sub in enumerate(adds)]
        by_track: dict[str, list[int]] = {}  # the track's points, indices into points
        for i, (track, _, _) in enumerate(points):
            by_track.setdefault(track, []).append(i)
        mids: dict[str, list[int]] = {}

        def change() -> None:
            self._do_clear(clear)
            for track, idx in by_track.items():  # one update per track
                S = np.array([points[i][1] for i in idx])
                Y = np.array([points[i][2] for i in idx])
                mids[track] = self.models[track].add_many(S, Y)

        backup = (dict(self.via), dict(self.mids), self.next_vid, self.perturbation)
        # Every model of the transport task is a KMP model (TrackModel refuses ProMP for it),
        # which takes snapshots: on a refusal (ValueError) by any track, after the clear or the
        # other track's points, all_or_nothing restores every model exactly, caches included.
        try:
            all_or_nothing([m._base() for m in self.models.values()], change)
        except ValueError:
            self.via, self.mids, self.next_vid, self.perturbation = backup
            raise
        except Exception:
            # Last resort: an error that is not a refusal (e.g. an interrupted update) leaves the
            # models as far as they got (all_or_nothing restores on refusals only), and only a
            # rebuild brings back the previous points on consistent models (not bit for bit:
            # from scratch, not through the updates the points went through).
            self.via, self.next_vid, self.perturbation = backup[0], backup[2], backup[3]
            models, new_mids = self._build_models(self.task, self.method, self.params, self.via)
            self._swap_models(models, new_mids)
            raise
        for track, s, y in points:  # ids in the sub-actions' order
            self._record(track, s, y, mids[track].pop(0))
        return Change("model"), [{"type": "basket", "which": which}]

    def _do_perturb(self, a: dict[str, Any]) -> tuple[Change, list[dict[str, Any]]]:
        if self.task.name != "transport":
            raise ValueError("the hand perturbation is part of the transport task")
        delta = _floats(a.get("delta"), "perturbation delta", 3)
        # (a rounding above: a delta rescaled to the limit can come out 0.30000000000000004)
        if np.linalg.norm(delta) > MAX_PERTURB * (1.0 + 1e-12):
            raise ValueError(f"perturbation larger than {MAX_PERTURB:g} m")
        self.perturbation = delta
        return Change("perturb"), [{"type": "perturb", "delta": delta.tolist()}]

    # ------------------------------------------------------------------ files
    def to_json(self) -> dict[str, Any]:
        """The versioned session document (actions and the final trajectories)."""
        return {
            "format": FORMAT,
            "version": self.version,
            "saved_at": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            "task": self.log[0]["task"] if self.log else self.task.name,  # where replay starts
            "final_task": self.task.name,
            "actions": list(self.log),
            "final": {k: v.tolist() for k, v in self.trajectories().items()},
        }

    def shown_mean(self, name: str) -> FloatArray:
        """Track ``name``'s adapted mean as the scene shows it: the right arm's with the hand
        perturbation added to its positions (the pose the left arm's model takes as input)."""
        mean = self.pred[name].mean
        if name == "right" and self.perturbation.any():
            mean = mean.copy()
            mean[:, :3] += self.perturbation
        return mean

    def export_json(self) -> dict[str, Any]:
        """The adapted trajectories with their inputs and names, as shown (:meth:`shown_mean`;
        the transport task's hand perturbation, m, is recorded beside them)."""
        out: dict[str, Any] = {"task": self.task.name, "method": self.method, "tracks": {}}
        if self.task.name == "transport":
            out["perturbation"] = self.perturbation.tolist()
        for name, p in self.pred.items():
            tr = self.task.tracks[name]
            out["tracks"][name] = {
                "input": p.S.tolist(),
                "output_names": list(tr.output_names),
                "mean": self.shown_mean(name).tolist(),
                "std": p.std.tolist(),
            }
        return out

    def export_csv(self) -> str:
        """The adapted trajectories as CSV: the first track's input, then every track's mean as
        shown (:meth:`shown_mean`)."""
        names = list(self.pred)
        first = self.pred[names[0]]
        cols = ["t" if self.task.tracks[names[0]].time_input else "s"]
        blocks = [first.S[:, :1]]
        for n in names:
            prefix = "" if n == "main" else f"{n}_"
            cols += [prefix + c for c in self.task.tracks[n].output_names]
            blocks.append(self.shown_mean(n))
        data = np.hstack(blocks)
        lines = [",".join(cols)] + [",".join(f"{x:.9g}" for x in row) for row in data]
        return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------- file helpers
_SAFE = re.compile(r"[A-Za-z0-9][A-Za-z0-9._ -]{0,79}")


def safe_name(name: str) -> str:
    """A session file name (``.json`` added); ``ValueError`` for anything that could leave the
    folder ('..', '/', '\\', empty, odd characters such as a newline)."""
    if not isinstance(name, str):
        raise ValueError("session name must be text")
    n = name.strip()
    if n.endswith(".json"):
        n = n[:-5]
    if not n or ".." in n or "/" in n or "\\" in n or not _SAFE.fullmatch(n):
        raise ValueError(
            f"invalid session name {brief(name)}: at most 80 characters, starting with a letter "
            "or digit, of ASCII letters, digits, '.', '_', '-' and spaces (no '..' or '/')"
        )
    return n + ".json"


def atomic_write(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically: temporary file in the same folder, fsync, rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix="." + path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    with contextlib.suppress(OSError):  # make the rename durable
        dfd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)


def encode_session(doc: dict[str, Any]) -> bytes:
    """The bytes of session document ``doc``; ``ValueError`` when they would not load again (over
    :data:`MAX_SESSION_BYTES`, or anything :func:`parse_session` refuses), so a file the app
    writes always loads."""
    data = json.dumps(doc, indent=1).encode()
    if len(data) > MAX_SESSION_BYTES:
        acts = doc.get("actions", [])
        uploads = sum(1 for a in acts if isinstance(a, dict) and a.get("demos") is not None)
        why = f"; its log holds {uploads} uploaded demonstration sets" if uploads else ""
        raise ValueError(
            f"session too large to save ({len(data)} bytes; a session file holds at most "
            f"{MAX_SESSION_BYTES} bytes to load again){why}. Nothing was written: open the "
            "demo in a new tab for a fresh session"
        )
    parse_session(data)
    return data


def save_session(session: Session, folder: Path, name: str) -> tuple[Path, bytes]:
    """Write the session to ``folder/name.json`` atomically; returns the path and the bytes.
    ``ValueError`` (nothing written) for a bad name or a session that would not load again."""
    path = Path(folder) / safe_name(name)
    data = encode_session(session.to_json())
    atomic_write(path, data)
    return path, data


def read_session_file(path: Path | str, max_bytes: int = MAX_SESSION_BYTES) -> bytes:
    """The bytes of a session file: ``ValueError`` for anything but a regular file (a FIFO or a
    device such as /dev/zero) and for a file over ``max_bytes`` (at most ``max_bytes + 1`` bytes
    are read); ``OSError`` when it cannot be opened."""
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0)  # opening a FIFO must not wait
    fd = os.open(path, flags)
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise ValueError("not a regular file (FIFOs, devices and folders are refused)")
        if st.st_size > max_bytes:
            raise ValueError(
                f"session file too large ({st.st_size} bytes; the limit is {max_bytes})"
            )
        if hasattr(os, "set_blocking"):
            os.set_blocking(fd, True)
        chunks, n = [], 0
        while n <= max_bytes:
            b = os.read(fd, min(2**20, max_bytes + 1 - n))
            if not b:
                break
            chunks.append(b)
            n += len(b)
    finally:
        os.close(fd)
    data = b"".join(chunks)
    if len(data) > max_bytes:
        raise ValueError(f"session file too large (over {max_bytes} bytes)")
    return data


# Fields of each recorded action: name -> (kind, required). Kinds: "str", "bool", "int",
# "number" (finite), "numbers" (a number or a list of finite numbers).
_FIELDS: dict[str, dict[str, tuple[str, bool]]] = {
    "task": {
        "task": ("str", True),
        "letter": ("str", False),
        "demos": ("str", False),
        "opening": ("bool", False),
    },
    "method": {"method": ("str", True)},
    "params": {"kh": ("numbers", True), "lam": ("numbers", True), "n_models": ("int", False)},
    "add": {
        "vid": ("int", False),
        "track": ("str", False),
        "s": ("numbers", True),
        "y": ("numbers", True),
    },
    "move": {"vid": ("int", True), "y": ("numbers", True)},
    "remove": {"vid": ("int", True)},
    "clear": {},
    "guidance": {"direction": ("str", True), "at": ("number", True)},
    "basket": {"which": ("str", True)},
    "perturb": {"delta": ("numbers", True)},
}
_KIND_TEXT = {
    "str": "a string",
    "bool": "true or false",
    "int": "an integer",
    "number": "a number",
    "numbers": "a number or a list of numbers",
}


#: Most numbers in one field of a recorded action (inputs and outputs are at most 7-D, the
#: hyperparameters one per track).
MAX_FIELD_NUMBERS = 64


def _check_field(v: Any, kind: str, what: str) -> None:
    ok = True
    if kind == "str":
        ok = isinstance(v, str)
    elif kind == "bool":
        ok = isinstance(v, bool)
    elif kind == "int":
        ok = isinstance(v, int) and not isinstance(v, bool)
    elif kind == "number":
        _finite(v, what)
    elif kind == "numbers":  # as live actions are checked
        if isinstance(v, list) and len(v) > MAX_FIELD_NUMBERS:  # (before converting it)
            raise ValueError(
                f"{what} holds {len(v)} numbers; an action's field holds at most "
                f"{MAX_FIELD_NUMBERS}"
            )
        _floats(v if isinstance(v, list) else [v], what)
    if not ok:
        raise ValueError(f"{what} must be {_KIND_TEXT[kind]}, got {brief(v)}")


def _check_action(i: int, a: Any) -> None:
    if not isinstance(a, dict):
        raise ValueError(f"action {i}: an action must be an object, got {brief(a)}")
    kind = a.get("type")
    if not isinstance(kind, str) or kind not in ACTIONS:
        raise ValueError(f"action {i}: unknown action {brief(kind)}")
    if "t" in a:
        tt = a["t"]
        if not _is_number(tt):
            raise ValueError(f"action {i}: bad time {brief(tt)} (not a number)")
        try:
            ok = math.isfinite(float(tt))
        except OverflowError:
            ok = False
        if not ok:
            raise ValueError(f"action {i}: bad time {brief(tt)}")
    for key, (fk, required) in _FIELDS[kind].items():
        if key not in a:
            if required:
                raise ValueError(f"action {i} ({kind}): missing {key!r}")
            continue
        if kind == "task" and key == "demos" and a[key] is None:
            continue  # "no uploaded demos"
        _check_field(a[key], fk, f"action {i} ({kind}): {key!r}")


def _check_final(final: Any) -> None:
    """'final': null, or an object mapping track names to trajectories (non-empty lists of rows
    of equal length, of numbers; NaN allowed here: :func:`compare_final` reports it)."""
    if final is None:
        return
    if not isinstance(final, dict):
        raise ValueError("'final' must map tracks to trajectories")
    for k, rows in final.items():
        what = f"final trajectory {brief(k)}"
        if not isinstance(rows, list) or not rows:
            raise ValueError(f"{what} must be a non-empty list of rows, got {brief(rows)}")
        width = None
        for r, row in enumerate(rows):
            if not isinstance(row, list) or not row:
                raise ValueError(f"{what}: row {r} must be a non-empty list of numbers")
            if width is None:
                width = len(row)
            elif len(row) != width:
                raise ValueError(f"{what}: row {r} has {len(row)} values, row 0 has {width}")
            for c, x in enumerate(row):
                if not _is_number(x):
                    raise ValueError(f"{what}: row {r} value {c} is not a number ({brief(x)})")
                if isinstance(x, int):
                    try:
                        float(x)
                    except OverflowError:
                        raise ValueError(f"{what}: row {r} value {c} is too large") from None


def parse_session(data: bytes | str) -> dict[str, Any]:
    """Parse and check a session document; ``ValueError`` says what is wrong."""
    if isinstance(data, str):
        data = data.encode("utf-8", errors="surrogatepass")
    if len(data) > MAX_SESSION_BYTES:
        raise ValueError(
            f"session file too large ({len(data)} bytes; the limit is {MAX_SESSION_BYTES})"
        )
    try:
        doc = json.loads(data.decode("utf-8"))
    except RecursionError:
        raise ValueError("session file is not valid JSON (nested too deeply)") from None
    except ValueError as exc:  # JSONDecodeError, UnicodeDecodeError, a too-long integer
        raise ValueError(f"session file is not valid JSON ({exc})") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise ValueError(f"not an ikmp demo session (expected format {FORMAT!r})")
    ver = doc.get("version")
    if isinstance(ver, bool) or not isinstance(ver, int):
        raise ValueError(f"session version must be an integer, got {brief(ver)}")
    if ver > VERSION:
        raise ValueError(
            f"session file is from a newer version ({brief(ver)}); this app reads version {VERSION}"
        )
    if ver < 1:
        raise ValueError(f"unsupported session version {brief(ver)}")
    task = doc.get("task")
    if not isinstance(task, str) or task not in T.TASKS:
        raise ValueError(f"unknown task {brief(task)} in the session file")
    acts = doc.get("actions")
    if not isinstance(acts, list) or not acts:
        raise ValueError("session file has no actions")
    for i, a in enumerate(acts):
        _check_action(i, a)
    if acts[0]["type"] != "task":
        raise ValueError("the first action of a session must open its task")
    if acts[0]["task"] != task:
        first = acts[0]["task"]
        why = "an unknown task" if first not in T.TASKS else "another task"
        raise ValueError(
            f"the first action opens {why}, {brief(first)}, but the session file is of the "
            f"{task} task"
        )
    _check_final(doc.get("final"))
    return doc


def session_from_first(first: dict[str, Any], version: int = VERSION) -> Session:
    """The session a recording starts from: its first (task) action, without the opening (whose
    steps the recording holds as actions of their own); ``version``: the file's."""
    return Session(
        task=first["task"],
        letter=first.get("letter", T.DEFAULT_LETTER),
        opening=False,
        demos=first.get("demos"),
        t=first.get("t", 0.0),
        version=version,
    )


def replay_actions(doc: dict[str, Any]) -> Session:
    """A fresh session with every action of ``doc`` applied (no waiting); ``ValueError`` names the
    failing action. A ``doc`` without a version (e.g. ``{"actions": session.log}``) is of the
    current one."""
    acts = doc["actions"]
    try:
        s = session_from_first(acts[0], doc.get("version", VERSION))
    except ValueError as exc:
        raise ValueError(f"action 0 (task): {exc}") from None
    for i, a in enumerate(acts[1:], start=1):
        apply_recorded(s, a, i)
    return s


def apply_recorded(s: Session, a: dict[str, Any], i: int) -> Change:
    """Apply recorded action number ``i`` (a task action never re-applies its opening)."""
    body = {k: v for k, v in a.items() if k != "t"}
    if body.get("type") == "task":
        body["opening"] = False
    try:
        return s.apply(body, t=a.get("t", 0.0))
    except ValueError as exc:
        kind = a.get("type")
        raise ValueError(
            f"action {i} ({kind if isinstance(kind, str) else brief(kind)}): {exc}"
        ) from None


def compare_final(doc: dict[str, Any], session: Session, atol: float = 1e-7) -> float:
    """Largest difference between the recorded and the replayed trajectories; ``ValueError`` when
    the file records none, the tracks or shapes differ, or a trajectory holds NaN or inf (never a
    pass)."""
    final = doc.get("final")
    if not final:
        raise ValueError("the session file records no final trajectories")
    _check_final(final)
    got = session.trajectories()
    if set(final) != set(got):
        raise ValueError(f"tracks differ: file {sorted(final)}, replay {sorted(got)}")
    worst = 0.0
    for k, v in final.items():
        a = np.asarray(v, dtype=np.float64)
        if a.shape != got[k].shape:
            raise ValueError(f"track {k}: shape {a.shape} in the file, {got[k].shape} replayed")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"track {k}: the recorded trajectory contains NaN or inf")
        if not np.all(np.isfinite(got[k])):
            raise ValueError(f"track {k}: the replayed trajectory contains NaN or inf")
        worst = max(worst, float(np.max(np.abs(a - got[k]))))
    return worst
