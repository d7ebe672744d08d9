"""The viser server: one :class:`TabApp` (session, scene, GUI, worker and player) per browser tab.

Threads per tab: viser's callbacks only *post* work; a **worker** applies it (so the session is
only ever touched by one thread) and a **player** moves the robot along the trajectory. Drags are
never queued: each gizmo has a latest-value slot that a newer position overwrites, and the worker
takes the newest positions when it is free. Every error is caught in the worker and shown in the
page (notification + status line); no traceback reaches the browser.
"""

from __future__ import annotations

import collections
import json
import logging
import threading
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from . import tasks as T
from .scene import SceneView
from .session import (
    METHODS,
    Session,
    apply_recorded,
    parse_session,
    safe_name,
    save_session,
    session_from_first,
)

FloatArray = NDArray[np.float64]
log = logging.getLogger("ikmp.app")

REPLAY_SPEEDS = ("1x", "4x", "16x", "instant")

#: Arrow keys press the guidance buttons (viser has no keyboard API: a tiny handler installed by
#: an image's onerror; it only clicks the page's own "up/down/left/right" buttons).
GUIDANCE_KEYS = (
    "<small>Keys: arrow up / down / left / right.</small>"
    '<img src="x:" alt="" style="display:none" onerror="'
    "if(!window.__ikmpKeys){window.__ikmpKeys=1;document.addEventListener('keydown',function(e){"
    "var m={ArrowUp:'up',ArrowDown:'down',ArrowLeft:'left',ArrowRight:'right'}[e.key];"
    "var t=e.target&&e.target.tagName;if(!m||t==='INPUT'||t==='TEXTAREA')return;"
    "var b=Array.prototype.find.call(document.querySelectorAll('button'),function(x){"
    "return x.textContent.trim()===m&&x.offsetParent!==null;});"
    'if(b){b.click();e.preventDefault();e.stopPropagation();}},true);}">'
)
PLAY_FPS = 20.0


def static_dir() -> Path | None:
    """The shipped ``static/`` folder (source checkout, or ``<prefix>/share/ikmp/static``)."""
    import sys

    for d in (
        Path(__file__).resolve().parent.parent / "static",
        Path(sys.prefix) / "share" / "ikmp" / "static",
    ):
        if d.is_dir():
            return d
    return None


def _ms(t0: float) -> float:
    return 1e3 * (time.perf_counter() - t0)


class TabApp:
    """Everything of one tab (see the module docstring)."""

    def __init__(self, owner: DemoServer, client: Any) -> None:
        self.owner = owner
        self.client = client
        self.session: Session | None = None
        self.scene = SceneView(client, owner.meshes, self._on_drag, self._on_perturb)
        self._cv = threading.Condition()
        self._commands: collections.deque[tuple[str, Callable[[], None]]] = collections.deque()
        self._drags: dict[int, tuple[FloatArray, str]] = {}
        self._perturb: FloatArray | None = None
        self._alive = True
        self._busy = False
        self.replaying = False
        self._stop_replay = False
        self.frame = 0
        self.playing = True  # as the Play checkbox
        self.qs: dict[str, FloatArray] = {}
        self._stale = np.zeros(0, dtype=bool)
        self._targets: dict[str, FloatArray] = {}
        self._ik_lock = threading.Lock()
        self._dirty = False
        self.replaying_instant = False
        self.ik_ok = True
        self.stats: dict[str, float] = {}
        self.drag_times: list[float] = []  # server-side ms per applied drag update
        self.dropped_drags = 0
        self.errors: list[str] = []
        self.ready = threading.Event()
        self._gui_task: list[Any] = []
        self._plots: dict[tuple[str, int], Any] = {}
        self._build_gui()
        self._worker = threading.Thread(target=self._run, name="ikmp-worker", daemon=True)
        self._player = threading.Thread(target=self._play, name="ikmp-player", daemon=True)
        self._worker.start()
        self._player.start()
        first = owner.replay_file
        if first is not None:
            self.post("replay", lambda: self._replay_bytes(first.read_bytes(), "1x"))
        else:
            self.post("open", lambda: self._open_task(owner.task, T.DEFAULT_LETTER))

    # ------------------------------------------------------------------ plumbing
    def post(self, what: str, fn: Callable[[], None]) -> None:
        """Queue a command for the worker (commands run in order; none is dropped)."""
        with self._cv:
            self._commands.append((what, fn))
            self._cv.notify()

    def _on_drag(self, vid: int, pos: FloatArray, phase: str) -> None:
        with self._cv:
            if vid in self._drags:
                self.dropped_drags += 1
            self._drags[vid] = (pos, phase)  # newest position wins
            self._cv.notify()

    def _on_perturb(self, pos: FloatArray, phase: str) -> None:
        with self._cv:
            self._perturb = pos
            self._cv.notify()

    def close(self) -> None:
        with self._cv:
            self._alive = False
            self._stop_replay = True
            self._cv.notify_all()
        if self.session is not None:
            for m in self.session.models.values():
                m.close()

    def idle(self) -> bool:
        """No pending or running work (for tests)."""
        with self._cv:
            return not (self._commands or self._drags or self._perturb is not None or self._busy)

    def wait_idle(self, timeout: float = 30.0) -> bool:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            if self.ready.is_set() and self.idle():
                return True
            time.sleep(0.01)
        return False

    def _run(self) -> None:
        while True:
            with self._cv:
                while self._alive and not (
                    self._commands or self._drags or self._perturb is not None
                ):
                    self._cv.wait()
                if not self._alive:
                    return
                cmd = self._commands.popleft() if self._commands else None
                drags: dict[int, tuple[FloatArray, str]] = {}
                perturb = None
                if cmd is None:
                    drags, self._drags = self._drags, {}
                    perturb, self._perturb = self._perturb, None
                self._busy = True
            try:
                if cmd is not None:
                    self._guarded(cmd[0], cmd[1])
                else:
                    if drags and not self.replaying:
                        self._guarded("drag", lambda d=drags: self._apply_drags(d))
                    if perturb is not None and not self.replaying:
                        self._guarded("perturb", lambda p=perturb: self._apply_perturb(p))
            finally:
                with self._cv:
                    self._busy = False

    def _guarded(self, what: str, fn: Callable[[], None]) -> None:
        try:
            fn()
        except ValueError as exc:
            self.error(str(exc))
        except Exception as exc:  # never a traceback in the browser: log it, show a message
            log.error("%s failed:\n%s", what, traceback.format_exc())
            self.error(f"{what} failed: {type(exc).__name__}: {exc}")

    def error(self, msg: str) -> None:
        self.errors.append(msg)
        self.status.content = f"**Error:** {msg}"
        try:
            self.client.add_notification(
                "Not applied", msg, color="red", auto_close_seconds=10.0, with_close_button=True
            )
        except Exception:
            pass

    def info(self, msg: str) -> None:
        self.status.content = msg

    # ------------------------------------------------------------------ GUI
    def _build_gui(self) -> None:
        gui = self.client.gui
        gui.configure_theme(control_width="large")
        self.status = gui.add_markdown("Starting...")
        self.readout = gui.add_markdown("")
        with gui.add_folder("Task"):
            self.g_task = gui.add_dropdown("Task", T.TASKS, initial_value=self.owner.task)
            self.g_method = gui.add_dropdown("Method", METHODS, initial_value="MiKMP")
        self.g_letters_folder = gui.add_folder("Letters (writing task)")
        with self.g_letters_folder:
            self.g_letter = gui.add_dropdown(
                "Letter", T.letter_choices(), initial_value=T.DEFAULT_LETTER
            )
            self.g_upload = gui.add_upload_button(
                "Upload demos (CSV/NPY/JSON)", hint="CSV columns demo,t,x,y; NPY (H, T, 3)"
            )
        self.g_params_folder = gui.add_folder("Hyperparameters (live refit)")
        with gui.add_folder("Via-points"):
            self.g_time = gui.add_slider("Input time", 0.0, 1.0, 0.01, 0.5)
            self.g_add = gui.add_button("Add via-point at this time")
            self.g_select = gui.add_dropdown("Selected", ("none",), initial_value="none")
            self.g_delete = gui.add_button("Delete selected")
            self.g_clear = gui.add_button("Clear all")
        self.g_guidance_folder = gui.add_folder("Guidance (obstacle task)")
        with self.g_guidance_folder:
            self.g_guidance = gui.add_button_group("Guide", ("up", "down", "left", "right"))
            gui.add_html(GUIDANCE_KEYS)
        self.g_basket_folder = gui.add_folder("Baskets (transport task)")
        with self.g_basket_folder:
            self.g_basket = gui.add_button_group("Transport", ("top", "bottom"))
            self.g_unperturb = gui.add_button("Reset hand perturbation")
        with gui.add_folder("Playback"):
            self.g_play = gui.add_checkbox("Play", initial_value=True)
            self.g_frame = gui.add_slider("Frame", 0, 199, 1, 0)
        self.g_plots_folder = gui.add_folder("Plots", expand_by_default=True)
        with gui.add_folder("Export and sessions", expand_by_default=False):
            self.g_csv = gui.add_button("Download CSV")
            self.g_json = gui.add_button("Download JSON")
            self.g_name = gui.add_text("Session name", "my-session")
            self.g_save = gui.add_button("Save session")
            self.g_saved = gui.add_dropdown("Saved sessions", self._saved_names())
            self.g_load = gui.add_button("Load saved session")
            self.g_session_upload = gui.add_upload_button("Load session file", mime_type=".json")
            self.g_speed = gui.add_dropdown("Replay speed", REPLAY_SPEEDS, initial_value="4x")
            self.g_replay = gui.add_button("Replay this session")
            self.g_stop = gui.add_button("Stop replay")
            self.g_html = gui.add_button("Export replay as HTML")
        self._bind_gui()

    def _user(self, fn: Callable[[Any], None]) -> Callable[[Any], None]:
        """A GUI callback that ignores programmatic changes (event.client is None)."""

        def cb(event: Any) -> None:
            if event.client is None:
                return
            fn(event)

        return cb

    def _bind_gui(self) -> None:
        U = self._user
        self.g_task.on_update(
            U(lambda e: self.post("task", lambda: self._open_task(self.g_task.value, None)))
        )
        self.g_letter.on_update(
            U(lambda e: self.post("letter", lambda: self._open_task("writing", e.target.value)))
        )
        self.g_upload.on_upload(U(lambda e: self._upload_demos(e.target.value)))
        self.g_method.on_update(
            U(
                lambda e: self.post(
                    "method",
                    lambda: self._slow(
                        "Refitting", lambda: self._act({"type": "method", "method": e.target.value})
                    ),
                )
            )
        )
        self.g_add.on_click(U(lambda e: self.post("add", self._add_here)))
        self.g_delete.on_click(U(lambda e: self.post("delete", self._delete_selected)))
        self.g_clear.on_click(U(lambda e: self.post("clear", lambda: self._act({"type": "clear"}))))
        self.g_guidance.on_click(
            U(lambda e: self.post("guidance", lambda v=e.target.value: self._guide(v)))
        )
        self.g_basket.on_click(
            U(
                lambda e: self.post(
                    "basket", lambda v=e.target.value: self._act({"type": "basket", "which": v})
                )
            )
        )
        self.g_unperturb.on_click(
            U(
                lambda e: self.post(
                    "perturb", lambda: self._act({"type": "perturb", "delta": [0.0, 0.0, 0.0]})
                )
            )
        )
        self.g_play.on_update(U(lambda e: setattr(self, "playing", bool(e.target.value))))
        self.g_frame.on_update(U(lambda e: self._scrub(int(e.target.value))))
        self.g_csv.on_click(U(lambda e: self.post("csv", self._download_csv)))
        self.g_json.on_click(U(lambda e: self.post("json", self._download_json)))
        self.g_save.on_click(U(lambda e: self.post("save", self._save)))
        self.g_load.on_click(U(lambda e: self.post("load", self._load_saved)))
        self.g_session_upload.on_upload(
            U(lambda e: self.post("load", lambda f=e.target.value: self._load_bytes(f.content)))
        )
        self.g_replay.on_click(U(lambda e: self.post("replay", self._replay_current)))
        self.g_stop.on_click(U(lambda e: setattr(self, "_stop_replay", True)))
        self.g_html.on_click(U(lambda e: self.post("html", self._export_html)))

    def _rebuild_task_gui(self) -> None:
        """Per-task widgets: hyperparameters, time slider range, plots, task folders."""
        s = self.session
        assert s is not None
        gui = self.client.gui
        for h in self._gui_task:
            h.remove()
        self._gui_task = []
        self._plots = {}
        task = s.task
        self.g_guidance_folder.visible = task.name == "obstacle"
        self.g_basket_folder.visible = task.name == "transport"
        self.g_letters_folder.visible = task.name == "writing"
        self.g_task.value = task.name
        if task.name == "writing" and task.label in self.g_letter.options:
            self.g_letter.value = task.label
        self.g_method.value = s.method
        with self.g_params_folder:
            self.g_kh: list[Any] = []
            self.g_lam: list[Any] = []
            for i, name in enumerate(task.tracks):
                suffix = "" if name == "main" else f" ({name})"
                kh = gui.add_number(f"kh{suffix}", s.params.kh[i], step=1e-4)
                lam = gui.add_number(f"lambda{suffix}", s.params.lam[i], step=1e-3)
                self.g_kh.append(kh)
                self.g_lam.append(lam)
                self._gui_task += [kh, lam]
            self.g_nm = gui.add_slider(
                "local models (MiKMP)",
                1,
                min(T.N_MODELS_RANGE[1], task.n_points // 4),
                1,
                s.params.n_models,
            )
            self._gui_task.append(self.g_nm)
        for h in [*self.g_kh, *self.g_lam, self.g_nm]:
            h.on_update(
                self._user(
                    lambda e: self.post(
                        "params", lambda: self._slow("Refitting", self._params_from_gui)
                    )
                )
            )
        t_end = float(getattr(task, "t_end", 1.0))
        self.g_time.max = t_end
        self.g_time.step = t_end / 200.0
        self.g_time.value = round(t_end / 2, 6)
        Q = len(next(iter(s.pred.values())).mean)
        self.g_frame.max = Q - 1
        from viser import uplot

        with self.g_plots_folder:
            for name, tr in task.tracks.items():
                for d, oname in enumerate(tr.output_names):
                    if tr.is_pose and d >= 3 and name == "left":
                        continue
                    title = oname if name == "main" else f"{name} {oname}"
                    x = self._plot_x(name)
                    z = np.zeros_like(x)
                    h = gui.add_uplot(
                        (x, z, z, z, z, z),
                        (
                            uplot.Series(label="t" if tr.time_input else "index"),
                            uplot.Series(label="reference", stroke="#4670c8", dash=(4.0, 4.0)),
                            uplot.Series(label="adapted", stroke="#dc2828", width=2),
                            uplot.Series(label="-2σ", stroke="rgba(120,160,235,0.6)"),
                            uplot.Series(label="+2σ", stroke="rgba(120,160,235,0.6)"),
                            uplot.Series(
                                label="via",
                                stroke="#111",
                                width=0,
                                points={"show": True, "size": 9, "fill": "#111"},
                            ),
                        ),
                        bands=(uplot.Band(series=(4, 3), fill="rgba(120,160,235,0.25)"),),
                        scales={"x": uplot.Scale(time=False, auto=True)},
                        title=title,
                        aspect=2.0,
                    )
                    self._plots[(name, d)] = h
                    self._gui_task.append(h)
        self._update_plots()

    def _plot_x(self, name: str) -> FloatArray:
        s = self.session
        assert s is not None
        tr = s.task.tracks[name]
        if tr.time_input:
            return np.asarray(tr.ref.s[:, 0], dtype=np.float64)
        right = s.task.tracks["right"]
        return np.asarray(right.ref.s[:, 0], dtype=np.float64)  # left: plotted over the time grid

    def _update_plots(self) -> None:
        s = self.session
        if s is None:
            return
        for (name, d), h in self._plots.items():
            tr = s.task.tracks[name]
            p = s.pred[name]
            x = self._plot_x(name)
            if tr.is_pose:
                ref = tr.pose_model.reference_poses()[1][:, d]
            else:
                ref = np.asarray(tr.ref.mu[:, d])
            if len(ref) != len(x):
                ref = np.full(len(x), np.nan)
            mean, sd = p.mean[:, d], p.std[:, d]
            via = np.full(len(x), np.nan)
            if tr.time_input:
                for v in s.via.values():
                    if v.track == name:
                        via[int(np.argmin(np.abs(x - v.s[0])))] = v.y[d]
            h.data = (x, ref, mean, mean - 2 * sd, mean + 2 * sd, via)

    def _refresh_selected(self) -> None:
        s = self.session
        assert s is not None
        opts = tuple(f"{vid}: {v.track} s={v.s[0]:.2f}" for vid, v in s.via.items()) or ("none",)
        self.g_select.options = opts

    def _readout(self, extra: dict[str, float] | None = None) -> None:
        s = self.session
        if s is None:
            return
        st = {**self.stats, **(extra or {})}
        upd = s.timing.update_ms
        parts = [
            f"**{s.method}** · adaptation **{'-' if upd is None else f'{upd:.2f} ms'}** · "
            f"prediction **{s.timing.predict_ms:.2f} ms**"
        ]
        line = f"built in {s.timing.build_ms:.0f} ms"
        if "ik_ms" in st:
            line += f" · IK {st['ik_ms']:.1f} ms · scene {st.get('scene_ms', 0.0):.1f} ms"
        parts.append(line)
        if not self.ik_ok:
            parts.append("⚠ some poses out of reach")
        if s.task.name == "obstacle" and "hits" in st:
            n = int(st["hits"])
            parts.append(
                "**clear**: the adapted path misses every obstacle"
                if n == 0
                else f"**collision**: the adapted path meets an obstacle at {n} points"
            )
        self.readout.content = "  \n".join(parts)

    # ------------------------------------------------------------------ commands (worker)
    def _progress(self, title: str) -> Any:
        try:
            return self.client.add_notification(
                title, "please wait", loading=True, with_close_button=False
            )
        except Exception:
            return None

    def _install(self, session: Session, title: str) -> None:
        """Make ``session`` current and redraw everything (with progress)."""
        note = self._progress(title)
        try:
            old = self.session
            self.session = session
            if old is not None and old is not session:
                for m in old.models.values():
                    if m not in session.models.values():
                        m.close()
            self.scene.build(session, progress=lambda m: self._note(note, m))
            self._rebuild_task_gui()
            self._after_model(full=True)
            self._refresh_selected()
        finally:
            if note is not None:
                note.remove()
        self.ready.set()

    def _slow(self, title: str, fn: Callable[[], None]) -> None:
        """Run ``fn`` with a progress notification (refits can take a while with KMP)."""
        note = self._progress(title)
        try:
            fn()
        finally:
            if note is not None:
                note.remove()

    def _note(self, note: Any, body: str) -> None:
        if note is not None:
            note.body = body

    def _open_task(self, name: str, letter: str | None) -> None:
        note = self._progress(f"Building the {name} task")
        try:
            if self.session is None:
                s = Session(task=name, letter=letter or T.DEFAULT_LETTER)
            else:
                s = self.session
                a: dict[str, Any] = {"type": "task", "task": name}
                if letter is not None:
                    a["letter"] = letter
                s.apply(a)
        finally:
            if note is not None:
                note.remove()
        self._install(s, f"Drawing the {name} task")
        self.info(s.task.describe())

    def _upload_demos(self, f: Any) -> None:
        """Validate an uploaded demo file now (in the callback thread), then switch in the
        worker; a bad file gives a message and changes nothing."""
        from ikmp import datasets

        try:
            d = datasets.load_demos(bytes(f.content), filename=f.name or "upload")
            T._check_writing_demos(d)
            text = datasets.dump_demos(d, "json").decode()
        except Exception as exc:  # ValueError from the loader; anything else is reported too
            self.post("upload", lambda m=str(exc): self.error(f"upload rejected: {m}"))
            return
        self.post("upload", lambda: self._apply_upload(text))

    def _apply_upload(self, text: str) -> None:
        s = self.session
        assert s is not None
        s.apply({"type": "task", "task": "writing", "demos": text})
        self._install(s, "Drawing your demonstrations")
        self.info(f"Uploaded demonstrations: {s.task.describe()}")

    def _act(self, action: dict[str, Any]) -> None:
        s = self.session
        if s is None:
            raise ValueError("the task is still loading")
        change = s.apply(action)
        if change.kind == "task":
            self._install(s, "Drawing")
            return
        self._after_model(full=change.kind != "move")
        self._refresh_selected()
        self.info(f"{action['type']} applied")

    def _params_from_gui(self) -> None:
        s = self.session
        assert s is not None
        try:
            self._act(
                {
                    "type": "params",
                    "kh": [h.value for h in self.g_kh],
                    "lam": [h.value for h in self.g_lam],
                    "n_models": int(self.g_nm.value),
                }
            )
        except ValueError:
            # put the widgets back to the session's values
            for i, h in enumerate(self.g_kh):
                h.value = s.params.kh[i]
            for i, h in enumerate(self.g_lam):
                h.value = s.params.lam[i]
            self.g_nm.value = s.params.n_models
            raise

    def _add_here(self) -> None:
        s = self.session
        assert s is not None
        t = float(self.g_time.value)
        name = "right" if "right" in s.task.tracks else "main"
        y = s.models[name].predict_mean(np.array([[t]]))[0]
        self._act({"type": "add", "track": name, "s": [t], "y": y.tolist()})

    def _delete_selected(self) -> None:
        sel = self.g_select.value
        if sel == "none":
            raise ValueError("no via-point selected")
        self._act({"type": "remove", "vid": int(sel.split(":")[0])})

    def _guide(self, direction: str) -> None:
        s = self.session
        assert s is not None
        p = s.pred["main"]
        t = float(p.S[min(self.frame, len(p.S) - 1), 0])
        self._act({"type": "guidance", "direction": direction, "at": t})

    def _scrub(self, k: int) -> None:
        self.frame = k
        self._show_frame()

    # ------------------------------------------------------------------ drags (worker)
    def _apply_drags(self, drags: dict[int, tuple[FloatArray, str]]) -> None:
        s = self.session
        if s is None:
            return
        t0 = time.perf_counter()
        moved = []
        for vid, (pos, _phase) in drags.items():
            v = s.via.get(vid)
            if v is None:
                continue  # removed meanwhile
            y = s.task.from_world(v.track, pos, v.y)
            s.apply({"type": "move", "vid": vid, "y": y.tolist()})
            moved.append(vid)
        if not moved:
            return
        ends = any(ph == "end" for _, ph in drags.values())
        if ends:
            s.refresh(full=True)
        self._after_model(full=ends, fast=not ends)
        self.drag_times.append(_ms(t0))

    def _apply_perturb(self, pos: FloatArray) -> None:
        s = self.session
        if s is None or "right" not in s.pred:
            return
        k = min(self.frame, len(s.pred["right"].mean) - 1)
        planned = s.pred["right"].mean[k, :3]
        delta = np.clip(pos - planned, -0.3, 0.3)
        if np.linalg.norm(delta) > 0.3:
            delta *= 0.3 / np.linalg.norm(delta)
        s.apply({"type": "perturb", "delta": delta.tolist()})
        self._after_model(full=False, fast=True)

    # ------------------------------------------------------------------ scene refresh
    def _after_model(self, full: bool, fast: bool = False) -> None:
        """Redraw after a model change. ``fast`` (a drag update): only the adapted means, the
        plots and the IK of the displayed frame; the rest of the joint path is re-solved lazily
        (frame by frame by the player, or in full at the end of the drag)."""
        s = self.session
        assert s is not None
        t0 = time.perf_counter()
        if fast:
            self.scene.update_means(s)
        else:
            self.scene.update_model(s)
        self._update_plots()
        scene_ms = _ms(t0)
        t1 = time.perf_counter()
        self._targets = self._ik_targets()
        if fast and self.qs:
            with self._ik_lock:
                self._stale[:] = True
            self._ensure_frame(self.frame)
        else:
            self._solve_ik()
        ik_ms = _ms(t1)
        stats = {"scene_ms": scene_ms, "ik_ms": ik_ms}
        if s.task.name == "obstacle":
            task = s.task
            assert isinstance(task, T.ObstacleTask)
            stats["hits"] = float(task.collisions(task.world("main", s.pred["main"].mean)).sum())
        self.stats = stats
        self._dirty = True  # the player redraws the robot and cursor
        self._readout()

    def _ik_targets(self) -> dict[str, FloatArray]:
        s = self.session
        assert s is not None
        if s.task.name == "transport":
            R = s.pred["right"].mean.copy()
            R[:, :3] += s.perturbation
            return {"right": R, "left": s.pred["left"].mean.copy()}
        return {"main": s.task.world("main", s.pred["main"].mean)}

    def _solve_ik(self) -> None:
        """The whole joint path(s), warm-started from the previous solution."""
        ik = self.owner.ik_for(self)
        tg = self._targets
        with self._ik_lock:
            if "right" in tg:
                res = ik["dual"].ik_path(tg["right"], tg["left"])
                self.qs = {"right": res.right.q.copy(), "left": res.left.q.copy()}
                self.ik_ok = res.all_ok
            else:
                r1 = ik["main"].ik_path(tg["main"], position_only=True)
                self.qs = {"main": r1.q.copy()}
                self.ik_ok = r1.all_ok
            self._stale = np.zeros(len(next(iter(self.qs.values()))), dtype=bool)

    def _ensure_frame(self, k: int) -> None:
        """IK of frame ``k`` alone when its joint values are stale (warm start: its old ones)."""
        ik = self.owner.ik_for(self)
        with self._ik_lock:
            if not self.qs or k >= len(self._stale) or not self._stale[k]:
                return
            for arm, q in self.qs.items():
                target = self._targets[arm][k : k + 1]
                if arm == "main":
                    r = ik["single"].ik_path(target, q0=q[k], position_only=True)
                else:
                    solver = ik["single_" + arm]
                    r = solver.ik_path(target, q0=q[k])
                q[k] = r.q[0]
            self._stale[k] = False

    def _show_frame(self) -> None:
        self._dirty = True

    def _play(self) -> None:
        period = 1.0 / PLAY_FPS
        while self._alive:
            time.sleep(period)
            if not self.ready.is_set() or self.session is None:
                continue
            s = self.session
            try:
                if self.playing and not self.replaying_instant:
                    n = len(next(iter(s.pred.values())).mean)
                    self.frame = (self.frame + 1) % n
                    self.g_frame.value = self.frame
                    self._dirty = True
                if self._dirty:
                    self._dirty = False
                    self._ensure_frame(self.frame)
                    with self._ik_lock:
                        qs = {k: v.copy() for k, v in self.qs.items()}
                    self.scene.show_frame(s, self.frame, qs)
            except Exception:
                log.debug("player frame skipped:\n%s", traceback.format_exc())

    # ------------------------------------------------------------------ export / sessions
    def _download_csv(self) -> None:
        s = self.session
        assert s is not None
        self.client.send_file_download(f"ikmp-{s.task.name}.csv", s.export_csv().encode())
        self.info("CSV sent")

    def _download_json(self) -> None:
        s = self.session
        assert s is not None
        data = json.dumps(s.export_json(), indent=1).encode()
        self.client.send_file_download(f"ikmp-{s.task.name}.json", data)
        self.info("JSON sent")

    def _saved_names(self) -> tuple[str, ...]:
        """Sessions in the sessions folder, then the shipped examples."""
        d = self.owner.sessions_dir
        names = sorted(p.name for p in d.glob("*.json")) if d.is_dir() else []
        sd = static_dir()
        if sd is not None:
            names += sorted(p.name for p in sd.glob("example-*.json") if p.name not in names)
        return tuple(names) or ("(none saved yet)",)

    def _save(self) -> None:
        s = self.session
        assert s is not None
        path, data = save_session(s, self.owner.sessions_dir, str(self.g_name.value))
        self.g_saved.options = self._saved_names()
        self.client.send_file_download(path.name, data)
        self.info(f"Saved to `{path}` ({len(s.log)} actions)")

    def _load_saved(self) -> None:
        name = safe_name(str(self.g_saved.value))
        path = self.owner.sessions_dir / name
        sd = static_dir()
        if not path.is_file() and sd is not None and name.startswith("example-"):
            path = sd / name
        if not path.is_file():
            raise ValueError(f"no saved session {name!r}")
        self._load_bytes(path.read_bytes())

    def _load_bytes(self, data: bytes) -> None:
        """Load a session (applied at once); a bad file leaves the current session as it was."""
        doc = parse_session(data)
        from .session import replay_actions

        s = replay_actions(doc)
        self._install(s, "Loading the session")
        self.info(f"Session loaded: {len(doc['actions'])} actions")

    def _replay_current(self) -> None:
        s = self.session
        assert s is not None
        data = json.dumps(s.to_json()).encode()
        self._replay_bytes(data, str(self.g_speed.value))

    def _replay_bytes(self, data: bytes, speed: str, record: Any = None) -> None:
        """Re-apply a session's actions in this tab at its recorded speed (or faster)."""
        doc = parse_session(data)
        acts = doc["actions"]
        factor = {"1x": 1.0, "4x": 4.0, "16x": 16.0}.get(speed)
        first = acts[0]
        self.replaying = True
        self._stop_replay = False
        try:
            s = session_from_first(first)
            self._install(s, "Replaying")
            t_prev = float(first.get("t", 0.0))
            for i, a in enumerate(acts[1:], start=1):
                if self._stop_replay or not self._alive:
                    self.info(f"Replay stopped at action {i}")
                    return
                dt = max(0.0, float(a.get("t", t_prev)) - t_prev)
                t_prev = float(a.get("t", t_prev))
                if record is not None:
                    record.insert_sleep(min(dt, 5.0))
                elif factor is not None:
                    time.sleep(min(dt / factor, 5.0))
                change = apply_recorded(s, a, i)
                if change.kind == "task":
                    self._install(s, "Replaying")
                else:
                    self._after_model(full=change.kind != "move", fast=change.kind == "move")
                self.info(f"Replaying: action {i + 1}/{len(acts)} ({a.get('type')})")
            self._after_model(full=True)
            self._refresh_selected()
            if doc.get("final"):
                from .session import compare_final

                err = compare_final(doc, s)
                self.info(
                    f"Replay done: {len(acts)} actions; largest difference from the "
                    f"recorded trajectories {err:.2e}"
                )
        finally:
            self.replaying = False

    def _export_html(self) -> None:
        """Replay this session while recording the tab's scene; send a standalone HTML page."""
        s = self.session
        assert s is not None
        data = json.dumps(s.to_json()).encode()
        conn = self.client._websock_connection
        self.replaying_instant = True  # the player stays still while recording
        rec = conn.get_message_serializer(
            filter=lambda m: getattr(m, "include_in_scene_serialization", False)
        )
        try:
            self._replay_bytes(data, "instant", record=rec)
            s2 = self.session
            assert s2 is not None
            n = len(next(iter(s2.pred.values())).mean)
            self._solve_ik()
            for k in range(0, n, 2):  # one playback of the robot along the trajectory
                self.scene.show_frame(s2, k, self.qs)
                rec.insert_sleep(2.0 / PLAY_FPS)
        finally:
            self.replaying_instant = False
            html = rec.as_html() if hasattr(rec, "as_html") else None
        if html is None:
            raise ValueError("this viser version cannot export HTML")
        self.client.send_file_download(f"ikmp-{s.task.name}-replay.html", html.encode())
        self.info("Replay exported as a standalone HTML page")


class DemoServer:
    """The viser server with one :class:`TabApp` per connected tab.

    Parameters
    ----------
    host, port : where to listen (port 0: any free port).
    task : the task a new tab opens on.
    replay_file : a session file every new tab replays (``--replay``).
    sessions_dir : folder of saved sessions.
    meshes : "visual" or "collision" Panda meshes.
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 8080,
        task: str = "writing",
        replay_file: Path | None = None,
        sessions_dir: Path | str = "sessions",
        meshes: str = "visual",
    ) -> None:
        import viser

        if task not in T.TASKS:
            raise ValueError(f"unknown task {task!r}; tasks: {', '.join(T.TASKS)}")
        if meshes not in ("visual", "collision"):
            raise ValueError("meshes must be 'visual' or 'collision'")
        self.task = task
        self.replay_file = Path(replay_file) if replay_file is not None else None
        if self.replay_file is not None:
            parse_session(self.replay_file.read_bytes())  # fail early on a bad file
        self.sessions_dir = Path(sessions_dir)
        self.meshes = meshes
        self.apps: dict[int, TabApp] = {}
        self._lock = threading.Lock()
        self._ik: dict[int, dict[str, Any]] = {}
        self._gone: set[int] = set()  # client ids that left before their tab was registered
        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.server.gui.set_panel_label("ikmp: instant KMP demo")
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(self._disconnect)

    @property
    def port(self) -> int:
        return int(self.server.get_port())

    def ik_for(self, app: TabApp) -> dict[str, Any]:
        """IK solvers of a tab (their warm-start caches are per tab)."""
        import robots

        key = id(app)
        with self._lock:
            if key not in self._ik:
                dual = robots.DualArm()
                ik = {
                    "main": robots.Panda(),
                    "single": robots.Panda(),
                    "dual": dual,
                    "single_right": robots.Panda(dual.right.base),
                    "single_left": robots.Panda(dual.left.base),
                }
                if not app._alive:  # closed tab still finishing a command: do not cache
                    return ik
                self._ik[key] = ik
            return self._ik[key]

    def _connect(self, client: Any) -> None:
        try:
            app = TabApp(self, client)
        except Exception:
            log.error("tab setup failed:\n%s", traceback.format_exc())
            return
        with self._lock:
            # viser runs the callbacks on a thread pool: the tab may have closed while it was
            # being built (its disconnect found nothing to remove)
            gone = client.client_id in self._gone
            self._gone.discard(client.client_id)
            if not gone:
                self.apps[client.client_id] = app
        if gone:
            self._close_app(app)

    def _disconnect(self, client: Any) -> None:
        with self._lock:
            app = self.apps.pop(client.client_id, None)
            if app is None:
                self._gone.add(client.client_id)
        if app is not None:
            self._close_app(app)

    def _close_app(self, app: TabApp) -> None:
        app.close()  # first: a closed tab no longer caches IK solvers (see ik_for)
        with self._lock:
            self._ik.pop(id(app), None)

    def stop(self) -> None:
        for app in list(self.apps.values()):
            app.close()
        self.server.stop()
