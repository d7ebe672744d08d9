"""The viser server: one :class:`TabApp` (session, scene, GUI, worker and player) per browser tab.

Threads per tab: viser's callbacks only *post* work; a **worker** applies it (so the session is
only ever touched by one thread) and a **player** moves the robot along the trajectory. Every GUI
and gizmo callback is an ``async def`` run in order on viser's event loop: it only records what
the user did (values are read at event time) and returns at once.

* Drags are never queued: each gizmo has a latest-value slot that a newer position overwrites,
  and the worker takes the newest positions when it is free. A drag belongs to one gizmo of one
  scene: a rebuild (task, letter, method, parameters, upload, load, replay) bumps a generation
  counter and discards the drags of the generation before, and a drag of a gizmo that was
  replaced (a new task's ``/via/1``) is dropped.
* Quick task, letter or method picks coalesce: a pick replaces a pick of the same kind still
  waiting in the queue.
* Hyperparameter fields are text fields (exponent notation: ``1e-3``) applied 0.5 s after the
  last keystroke; a value that is not (yet) valid gives a message and is never written back.
* Long operations (loading or replaying a session) show "loading / replaying k / n" and stop at
  the next action when *Stop replay* is pressed; other buttons are refused meanwhile. A stopped
  or failed replay of this session puts the session back as it was; a failed load leaves it as it
  was; a tab whose opening replay fails opens the default task.

Every error is caught in the worker and shown in the page (notification + status line); no
traceback reaches the browser or the log.
"""

from __future__ import annotations

import collections
import inspect
import json
import logging
import math
import os
import re
import threading
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from . import session as S
from . import tasks as T
from .scene import CAMERAS, WORKSPACE_MARGIN, SceneView
from .session import (
    MAX_PERTURB,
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
#: an image's onload; it only clicks the page's own "up/down/left/right" buttons).
GUIDANCE_KEYS = (
    "<small>Keys: arrow up / down / left / right (after a menu, click the 3-D view first).</small>"
    # (a valid 1x1 GIF whose onload installs the handler: a failing src logged a console error)
    '<img src="data:image/gif;base64,R0lGODlhAQABAIAAAAAAAP///yH5BAEAAAAALAAAAAABAAEAAAIBRAA7"'
    ' alt="" style="display:none" onload="'
    "if(!window.__ikmpKeys){window.__ikmpKeys=1;document.addEventListener('keydown',function(e){"
    "var m={ArrowUp:'up',ArrowDown:'down',ArrowLeft:'left',ArrowRight:'right'}[e.key];"
    "var t=e.target&&e.target.tagName;if(!m||t==='INPUT'||t==='TEXTAREA')return;"
    "var b=Array.prototype.find.call(document.querySelectorAll('button'),function(x){"
    "return x.textContent.trim()===m&&x.offsetParent!==null;});"
    'if(b){b.click();e.preventDefault();e.stopPropagation();}},true);}">'
)
PLAY_FPS = 20.0
#: Where a download arrives: viser offers each file as a link in a notification.
DOWNLOAD_LINK = "the browser saves it from the link in the notification (top left)"

#: Hyperparameter fields are applied this long after their last change (s): the page sends every
#: keystroke, and "0" on the way to "0.5" must neither refit nor be refused.
PARAMS_DEBOUNCE_S = 0.5
#: A field that is not (yet) a valid value is only complained about after this long without a
#: keystroke: a slow page may deliver "0" of "0.5" more than PARAMS_DEBOUNCE_S before the ".".
PARAMS_COMPLAIN_S = 1.5
#: Commands that rebuild the models or the scene: posting one discards the drags not yet applied.
REBUILDS = frozenset({"task", "letter", "method", "upload", "load", "replay", "html"})
#: The letter picker's entry while the writing task runs on uploaded demos.
UPLOADED_CHOICE = "(uploaded demos)"
#: Commands after which the pickers (and, after a load or replay, the hyperparameter fields)
#: show the session's values again: a pick refused or overtaken by another leaves none shown.
PICKS = frozenset({"task", "letter", "method", "upload", "open", "load", "replay", "html"})
#: A pick still waiting in the queue is replaced by a newer pick of the same group.
COALESCE = {"task": "task", "letter": "task", "method": "method"}
#: Largest demonstration upload read (bytes): the writing task subsamples long demonstrations
#: anyway (app.tasks.prepare_writing_demos), and parsing a larger file would keep the tab waiting.
UPLOAD_MAX_BYTES = 16 * 2**20
#: Shipped example sessions are listed under this suffix when a saved session has their name.
SHIPPED = " (shipped)"
NONE_SAVED = "(none saved yet)"
#: Progress notifications of long operations are updated at most this often (s).
PROGRESS_PERIOD = 0.25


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


def shipped_examples() -> list[str]:
    """File names of the shipped example sessions."""
    sd = static_dir()
    return sorted(p.name for p in sd.glob("example-*.json")) if sd is not None else []


def _ms(t0: float) -> float:
    return 1e3 * (time.perf_counter() - t0)


def _fmt(v: float) -> str:
    """A hyperparameter as shown in its field (6 significant digits, exponent when needed)."""
    return f"{v:.6g}"


def parse_param(label: str, text: Any, lo: float, hi: float) -> float:
    """The number typed in a hyperparameter field; ``ValueError`` names the field and the
    accepted range."""
    t = str(text).strip()
    rng = f"[{lo:g}, {hi:g}]"
    if not t:
        raise ValueError(f"{label} is empty: type a number in {rng}")
    try:
        v = float(t)
    except ValueError:
        raise ValueError(
            f"{label} = {T.brief(t, 40)} is not a number: type a number in {rng} (e.g. 0.5 or 1e-3)"
        ) from None
    if not (math.isfinite(v) and lo <= v <= hi):
        raise ValueError(f"{label} = {t} is out of range {rng}")
    return v


def _prepare_upload(content: bytes, name: str) -> tuple[str, str]:
    """An uploaded demonstration file as the JSON text of a task action, and a note."""
    return S.prepare_upload(content, name, UPLOAD_MAX_BYTES)


def _guard_handler(cb: Callable[..., Any]) -> Callable[..., Any]:
    """A viser message handler that logs one line instead of raising: viser casts a GUI value
    with ``float(value)``, and a ``null`` from a client raised ``TypeError`` in a task nobody
    awaited ("Task exception was never retrieved" and a traceback)."""

    def _say(message: Any, client_id: Any, exc: BaseException) -> None:
        why = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
        log.warning(
            "ignored a malformed %s from tab %s (%s)", type(message).__name__, client_id, why
        )

    if inspect.iscoroutinefunction(cb):

        async def guarded_async(client_id: Any, message: Any) -> None:
            try:
                await cb(client_id, message)
            except Exception as exc:
                _say(message, client_id, exc)

        guarded: Callable[..., Any] = guarded_async
    else:

        def guarded_sync(client_id: Any, message: Any) -> Any:
            try:
                return cb(client_id, message)
            except Exception as exc:
                _say(message, client_id, exc)
                return None

        guarded = guarded_sync
    guarded._ikmp_guarded = True  # type: ignore[attr-defined]
    return guarded


def guard_client_handlers(client: Any) -> None:
    """Wrap the message handlers of one tab's connection with :func:`_guard_handler`."""
    conn = getattr(client, "_websock_connection", None)
    handlers = getattr(conn, "_incoming_handlers", None)
    if not isinstance(handlers, dict):
        return
    for cbs in handlers.values():
        for k, cb in enumerate(cbs):
            if not getattr(cb, "_ikmp_guarded", False):
                cbs[k] = _guard_handler(cb)


class _Stopped(Exception):
    """A long operation was stopped by the user (or the tab closed)."""


class TabApp:
    """Everything of one tab (see the module docstring)."""

    def __init__(self, owner: DemoServer, client: Any) -> None:
        self.owner = owner
        self.client = client
        self._dead_writes: Any = None
        self._quiet_when_closed()  # first: the tab may close while it is being built
        self.session: Session | None = None
        self.scene = SceneView(client, owner.meshes, self._on_drag, self._on_perturb)
        self._cv = threading.Condition()
        self._commands: collections.deque[tuple[str, Callable[[], None]]] = collections.deque()
        #: vid -> (position, phase, gizmo handle, generation)
        self._drags: dict[int, tuple[FloatArray, str, Any, int]] = {}
        self._perturb: tuple[FloatArray, int, str] | None = None
        self._gen = 0  # bumped by every rebuild (see the module docstring)
        self._params_due: float | None = None  # when the edited hyperparameters are applied
        self._params_edit_t = 0.0  # time of the last keystroke in a hyperparameter field
        self._long: str | None = None  # "replaying" / "loading" while one runs
        self._stop = threading.Event()
        self._alive = True
        self._busy = False
        self.replaying = False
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
        self.dropped_drags = 0  # positions overwritten by a newer one before being applied
        self.discarded_drags = 0  # drags of a replaced gizmo or of an older generation
        self.errors: list[str] = []
        self.notices: list[str] = []
        self._clamped: set[int] = set()  # vids whose current drag was kept in the workspace
        self._param_msg: str | None = None
        self._param_note: Any = None
        self._param_fields: list[tuple[Any, str, float, str, tuple[float, float]]] = []
        #: Scenes drawn so far by the replay an HTML export records (None: not exporting).
        self._recorded_builds: int | None = None
        #: The y range of each chart, by (track, output): see _plot_y_range.
        self._plot_ranges: dict[tuple[str, int], tuple[float, float]] = {}
        self.ready = threading.Event()
        self._gui_task: list[Any] = []
        self._plots: dict[tuple[str, int], Any] = {}
        self._build_gui()
        guard_client_handlers(client)
        self._worker = threading.Thread(target=self._run, name="ikmp-worker", daemon=True)
        self._player = threading.Thread(target=self._play, name="ikmp-player", daemon=True)
        self._worker.start()
        self._player.start()
        if owner.replay_file is not None:
            self.post("replay", self._replay_startup_file)
        else:
            self.post("open", lambda: self._open_task(owner.task, T.DEFAULT_LETTER))

    # ------------------------------------------------------------------ plumbing
    def _bump(self) -> None:
        """A rebuild: drags, perturbations and hyperparameter edits not yet applied belong to
        what is being replaced (called holding ``_cv``)."""
        self._gen += 1
        self.discarded_drags += len(self._drags)
        self._drags = {}
        self._perturb = None
        self._params_due = None
        self._clamped = set()

    def post(self, what: str, fn: Callable[[], None]) -> None:
        """Queue a command for the worker (in order). A rebuild discards pending drags; a task,
        letter or method pick replaces a pick of its kind still waiting; while a session is
        being loaded or replayed, commands are refused with a message."""
        with self._cv:
            busy = self._long
            if busy is None:
                if what in REBUILDS:
                    self._bump()
                group = COALESCE.get(what)
                if group and self._commands and COALESCE.get(self._commands[-1][0]) == group:
                    self._commands[-1] = (what, fn)
                else:
                    self._commands.append((what, fn))
                self._cv.notify()
        if busy is not None:
            self.error(
                f"{what}: not done, the tab is {busy} a session (press Stop replay to stop it)"
            )
            if what in PICKS:
                self._show_session_values(fields=False)  # (the load or replay shows its own)

    def _on_drag(self, vid: int, pos: FloatArray, phase: str, handle: Any = None) -> None:
        with self._cv:
            if self._long is not None or self.replaying:
                self.discarded_drags += 1
                return
            old = self._drags.get(vid)
            if old is not None:
                self.dropped_drags += 1
                if old[1] == "end" and old[2] is handle:
                    phase = "end"  # keep the end of a drag (its full refresh)
            self._drags[vid] = (pos, phase, handle, self._gen)  # newest position wins
            self._cv.notify()

    def _on_perturb(self, pos: FloatArray, phase: str) -> None:
        with self._cv:
            if self._long is not None or self.replaying:
                return
            old = self._perturb
            if old is not None and old[2] == "end":
                phase = "end"  # keep the end of a drag (its full refresh)
            self._perturb = (pos, self._gen, phase)
            self._cv.notify()

    def _params_edited(self) -> None:
        """A hyperparameter field changed (event loop): apply after a pause in typing."""
        with self._cv:
            busy = self._long
            if busy is None:
                self._params_edit_t = time.monotonic()
                self._params_due = self._params_edit_t + PARAMS_DEBOUNCE_S
                self._cv.notify()
        if busy is not None:  # (the fields show the session's values when it ends)
            self.error(
                f"hyperparameters: not applied, the tab is {busy} a session (press Stop replay "
                "to stop it)"
            )

    def _stop_pressed(self) -> None:
        with self._cv:
            running = self._long
        if running is None:
            self.info("Nothing to stop: no session is being loaded or replayed")
            return
        self._stop.set()

    def _quiet_when_closed(self) -> None:
        """When the tab closes, its worker and player may still write a GUI value or two before
        they see it (viser runs the disconnect callbacks on its thread pool, after the
        connection is closed), and viser warned once per tab ("Queued a GuiUpdateMessage on a
        closed connection"). Those writes are expected and dropped: say so to viser for this
        tab's own connection, for the tab's whole life."""
        try:
            buf = self.client._websock_connection.get_message_buffer()
            self._dead_writes = buf.sanctioned_dead_writes()
            self._dead_writes.__enter__()
        except Exception:
            self._dead_writes = None

    def close(self) -> None:
        with self._cv:
            self._alive = False
            self._cv.notify_all()
        self._stop.set()
        if self.session is not None:
            for m in self.session.models.values():
                m.close()

    def idle(self) -> bool:
        """No pending or running work (for tests)."""
        with self._cv:
            return not (
                self._commands
                or self._drags
                or self._perturb is not None
                or self._params_due is not None
                or self._busy
            )

    def wait_idle(self, timeout: float = 30.0) -> bool:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            if self.ready.is_set() and self.idle():
                return True
            time.sleep(0.01)
        return False

    def _next_job(self) -> tuple[str, Any] | None:
        """The next piece of work (called holding ``_cv``): commands first, then the newest
        drags, then due hyperparameter edits."""
        if self._commands:
            return "cmd", self._commands.popleft()
        if self._drags or self._perturb is not None:
            drags, self._drags = self._drags, {}
            perturb, self._perturb = self._perturb, None
            return "drag", (drags, perturb)
        if self._params_due is not None and time.monotonic() >= self._params_due:
            self._params_due = None
            return "params", None
        return None

    def _run(self) -> None:
        while True:
            with self._cv:
                job = None
                while self._alive:
                    job = self._next_job()
                    if job is not None:
                        break
                    due = self._params_due
                    self._cv.wait(None if due is None else max(0.0, due - time.monotonic()))
                if not self._alive:
                    return
                self._busy = True
            assert job is not None
            try:
                kind, payload = job
                if kind == "cmd":
                    self._guarded(payload[0], payload[1])
                    if payload[0] in PICKS:
                        self._show_session_values(fields=payload[0] in ("load", "replay", "html"))
                elif kind == "params":
                    self._guarded("params", self._apply_params_from_gui)
                else:
                    drags, perturb = payload
                    if drags and not self.replaying:
                        self._guarded("drag", lambda d=drags: self._apply_drags(d))
                    if perturb is not None and not self.replaying:
                        self._guarded("perturb", lambda p=perturb: self._apply_perturb(*p))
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
        if self.session is None and self._alive and what != "fallback":
            # nothing works without a task: open the default one (the message stays shown)
            self._guarded("fallback", self._open_default)

    def _session(self) -> Session:
        s = self.session
        if s is None:
            raise ValueError("no task is open yet: pick a Task")
        return s

    def error(self, msg: str) -> None:
        """A red notification: the action was refused, nothing changed."""
        self.errors.append(msg)
        self._notify("Not applied", msg, f"**Error:** {msg}", "red")

    def notice(self, title: str, msg: str) -> None:
        """A yellow notification: done, but not quite as asked."""
        self.notices.append(msg)
        self._notify(title, msg, msg, "yellow")

    def _notify(self, title: str, msg: str, status: str, color: Literal["red", "yellow"]) -> None:
        try:
            self.status.content = status
            self.client.add_notification(  # (plain text: no Markdown in notifications)
                title,
                msg.replace("`", ""),
                color=color,
                auto_close_seconds=10.0,
                with_close_button=True,
            )
        except Exception:  # the tab closed meanwhile: nobody to tell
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
                "Upload demos (CSV/NPY/JSON)",
                hint=f"CSV columns demo,t,x,y; NPY (H, T, 3); at most {UPLOAD_MAX_BYTES >> 20} MB",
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
            self.g_replace = gui.add_checkbox(
                "Replace a saved session of that name",
                initial_value=False,
                hint="Off: a name in use is never overwritten; the session is saved under a "
                "free name (my-session-2, ...). Shipped examples are never replaced.",
            )
            self.g_save = gui.add_button("Save session")
            self.g_saved = gui.add_dropdown("Saved sessions", self._saved_names())
            self.g_load = gui.add_button("Load saved session")
            self.g_session_upload = gui.add_upload_button("Load session file", mime_type=".json")
            self.g_speed = gui.add_dropdown("Replay speed", REPLAY_SPEEDS, initial_value="4x")
            self.g_replay = gui.add_button("Replay this session")
            self.g_stop = gui.add_button(
                "Stop replay", hint="Stops a replay or the loading of a session"
            )
            self.g_html = gui.add_button("Export replay as HTML")
        self._bind_gui()

    def _user(self, fn: Callable[[Any], None]) -> Callable[[Any], Any]:
        """A GUI callback that ignores programmatic changes (event.client is None). It runs on
        viser's event loop, in the order of the events, and must only record what happened."""

        async def cb(event: Any) -> None:
            if event.client is None:
                return
            try:
                fn(event)
            except Exception:  # a callback must never raise into viser
                log.error("GUI callback failed:\n%s", traceback.format_exc())

        return cb

    def _bind_gui(self) -> None:
        U = self._user
        # every value is read here, at event time (a queued command runs later)
        self.g_task.on_update(
            U(lambda e: self.post("task", lambda v=str(e.target.value): self._open_task(v, None)))
        )
        self.g_letter.on_update(
            U(
                lambda e: (
                    None
                    if e.target.value == UPLOADED_CHOICE  # (the current demos: nothing to open)
                    else self.post(
                        "letter", lambda v=str(e.target.value): self._open_task("writing", v)
                    )
                )
            )
        )
        self.g_upload.on_upload(U(lambda e: self._upload_demos(e.target.value)))
        self.g_method.on_update(
            U(lambda e: self.post("method", lambda v=str(e.target.value): self._set_method(v)))
        )
        self.g_add.on_click(
            U(lambda e: self.post("add", lambda t=float(self.g_time.value): self._add_at(t)))
        )
        self.g_delete.on_click(
            U(
                lambda e: self.post(
                    "delete", lambda v=str(self.g_select.value): self._delete_selected(v)
                )
            )
        )
        self.g_clear.on_click(U(lambda e: self.post("clear", lambda: self._act({"type": "clear"}))))
        self.g_guidance.on_click(
            U(
                lambda e: self.post(
                    "guidance", lambda v=e.target.value, k=self.frame: self._guide(v, k)
                )
            )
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
        self.g_save.on_click(
            U(
                lambda e: self.post(
                    "save",
                    lambda n=str(self.g_name.value), r=bool(self.g_replace.value): self._save(n, r),
                )
            )
        )
        self.g_load.on_click(
            U(lambda e: self.post("load", lambda v=str(self.g_saved.value): self._load_saved(v)))
        )
        self.g_session_upload.on_upload(
            U(
                lambda e: self.post(
                    "load",
                    lambda f=e.target.value: self._load_bytes(bytes(f.content), f.name or "file"),
                )
            )
        )
        self.g_replay.on_click(
            U(
                lambda e: self.post(
                    "replay", lambda v=str(self.g_speed.value): self._replay_current(v)
                )
            )
        )
        self.g_stop.on_click(U(lambda e: self._stop_pressed()))
        self.g_html.on_click(U(lambda e: self.post("html", self._export_html)))

    def _kh_range(self, task: T.Task, i: int) -> tuple[float, float]:
        lo, hi = task.kh_ranges[i]
        return float(lo), float(hi)

    def _rebuild_task_gui(self) -> None:
        """Per-task widgets: hyperparameters, time slider range, plots, task folders."""
        s = self._session()
        gui = self.client.gui
        for h in self._gui_task:
            h.remove()
        self._gui_task = []
        self._plots = {}
        self._param_problem(None)
        task = s.task
        self.g_guidance_folder.visible = task.name == "obstacle"
        self.g_basket_folder.visible = task.name == "transport"
        self.g_letters_folder.visible = task.name == "writing"
        self.g_task.value = task.name
        self._show_letter(task)
        self.g_method.value = s.method
        with self.g_params_folder:
            self.g_kh: list[Any] = []
            self.g_lam: list[Any] = []
            # (handle, label, exact value, text shown, accepted range) of every text field
            self._param_fields = []
            for i, name in enumerate(task.tracks):
                suffix = "" if name == "main" else f" ({name})"
                lo, hi = self._kh_range(task, i)
                llo, lhi = float(T.LAM_RANGE[0]), float(T.LAM_RANGE[1])
                kh = gui.add_text(
                    f"kh{suffix}",
                    _fmt(s.params.kh[i]),
                    hint=f"Kernel parameter, 1 / (input unit)^2: a number in [{lo:g}, {hi:g}]; "
                    "exponents welcome (2e-3). Applied 0.5 s after you stop typing.",
                )
                lam = gui.add_text(
                    f"lambda{suffix}",
                    _fmt(s.params.lam[i]),
                    hint=f"lambda_m = lambda_c: a number in [{llo:g}, {lhi:g}]. Applied 0.5 s "
                    "after you stop typing.",
                )
                self.g_kh.append(kh)
                self.g_lam.append(lam)
                self._param_fields.append((kh, f"kh{suffix}", s.params.kh[i], kh.value, (lo, hi)))
                self._param_fields.append(
                    (lam, f"lambda{suffix}", s.params.lam[i], lam.value, (llo, lhi))
                )
                self._gui_task += [kh, lam]
            self.g_nm = gui.add_slider(
                "local models (MiKMP)",
                1,
                min(T.N_MODELS_RANGE[1], task.n_points // 4),
                1,
                s.params.n_models,
            )
            self._gui_task.append(self.g_nm)
            self.g_params_msg = gui.add_markdown("")
            self._gui_task.append(self.g_params_msg)
        for h in [*self.g_kh, *self.g_lam, self.g_nm]:
            h.on_update(self._user(lambda e: self._params_edited()))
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
                            uplot.Series(label="t"),  # (the left arm over the right's time)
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
                        scales={"x": uplot.Scale(time=False, auto=True)},  # (y: _update_plots)
                        title=title,
                        aspect=2.0,
                    )
                    self._plots[(name, d)] = h
                    self._plot_ranges.pop((name, d), None)
                    self._gui_task.append(h)
        self._update_plots()

    def _plot_x(self, name: str) -> FloatArray:
        s = self._session()
        tr = s.task.tracks[name]
        if tr.time_input:
            return np.asarray(tr.ref.s[:, 0], dtype=np.float64)
        right = s.task.tracks["right"]
        return np.asarray(right.ref.s[:, 0], dtype=np.float64)  # left: plotted over the time grid

    def _update_plots(self) -> None:
        """Every chart's data: reference, adapted mean as shown (:meth:`Session.shown_mean`),
        its +-2 sigma band and the via-points (NaN elsewhere); quaternion components of a
        via-point are drawn on the adapted mean's side (q and -q are the same rotation)."""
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
            shown = s.shown_mean(name)
            mean, sd = shown[:, d], p.std[:, d]
            via = np.full(len(x), np.nan)
            if tr.time_input:
                for v in s.via.values():
                    if v.track == name:
                        k = int(np.argmin(np.abs(x - v.s[0])))
                        y = v.y
                        if tr.is_pose and d >= 3 and float(y[3:] @ shown[k, 3:]) < 0.0:
                            y = -y
                        via[k] = y[d]
            cols = (ref, mean, mean - 2 * sd, mean + 2 * sd, via)
            self._plot_y_range((name, d), h, np.concatenate(cols))
            h.data = (x, *cols)

    def _plot_y_range(self, key: tuple[str, int], h: Any, ys: FloatArray) -> None:
        """A fixed y range for chart ``h`` around the finite values ``ys``, changed only when
        they leave it or fill under half of it (each change rebuilds the chart in the page).

        uPlot's own auto range starts from a series' first value and is NaN when that is NaN
        (the via-point series mostly is): every chart without a via-point at its first time
        came out blank.
        """
        fin = ys[np.isfinite(ys)]
        if not fin.size:
            return
        lo, hi = float(fin.min()), float(fin.max())
        span = max(hi - lo, 1e-6 * max(1.0, abs(lo), abs(hi)))
        old = self._plot_ranges.get(key)
        if old is not None and old[0] <= lo and hi <= old[1] and old[1] - old[0] <= 2.5 * span:
            return
        new = (lo - 0.1 * span, hi + 0.1 * span)
        self._plot_ranges[key] = new
        from viser import uplot

        h.scales = {
            "x": uplot.Scale(time=False, auto=True),
            "y": uplot.Scale(auto=False, range=new),
        }

    def _refresh_selected(self, keep: bool = True) -> None:
        """The Selected list of the session's via-points; ``keep``: the selection stays when its
        point does (else, or after a rebuild, none)."""
        s = self._session()

        def label(vid: int, v: Any) -> str:
            if s.task.tracks[v.track].time_input:
                return f"{vid}: {v.track} t={v.s[0]:.2f} s"
            return f"{vid}: {v.track} (at a right-arm pose)"  # (its input is a 7-D pose)

        # "none" first: a deleted point's entry gives way to no selection (viser takes the first
        # option), not to another point that the next "Delete selected" would remove.
        opts = ("none", *(label(vid, v) for vid, v in s.via.items()))
        current = self.g_select.value
        self.g_select.options = opts
        self.g_select.value = current if keep and current in opts else "none"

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
                "**clear**: the end-effector path misses every obstacle"
                if n == 0
                else f"**collision**: the end-effector path meets an obstacle in {n} of its steps"
            )
        self.readout.content = "  \n".join(parts)

    # ------------------------------------------------------------------ commands (worker)
    def _progress(self, title: str, body: str = "please wait") -> Any:
        try:
            return self.client.add_notification(title, body, loading=True, with_close_button=False)
        except Exception:
            return None

    def _install(
        self, session: Session, title: str, *, close_old: bool = True, note: Any = None
    ) -> None:
        """Make ``session`` current and redraw everything (with progress). ``close_old=False``
        keeps the previous session's models open (a replay that may be undone)."""
        own = note is None
        if own:
            note = self._progress(title)
        with self._cv:
            self._bump()
        try:
            old = self.session
            self.session = session
            if close_old and old is not None and old is not session:
                self._close_models(old, keep=session)
            k = self._recorded_builds
            if k is not None:  # (an export: each scene after the first under a new root)
                self.scene.root = f"/scene{k}" if k else ""
                self._recorded_builds = k + 1
            self.scene.build(session, progress=lambda m: self._note(note, m))
            self._rebuild_task_gui()
            self._after_model(full=True)
            self._refresh_selected(keep=False)  # (a label alike in the new session is not it)
        finally:
            if own and note is not None:
                note.remove()
        self.ready.set()

    @staticmethod
    def _close_models(s: Session, keep: Session | None = None) -> None:
        kept = list(keep.models.values()) if keep is not None else []
        for m in s.models.values():
            if not any(m is k for k in kept):
                m.close()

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
            try:
                note.body = body
            except Exception:
                pass

    def _open_task(self, name: str, letter: str | None) -> None:
        before = self.session.method if self.session is not None else None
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
        msg = s.task.describe() or f"The {name} task"
        if before is not None and before != s.method:
            msg += (
                f"  \n{before} takes time input and vector outputs only: this task runs {s.method}"
            )
        self.info(msg)

    def _open_default(self) -> None:
        """The tab's default task, on a fresh session (after a failed opening)."""
        msg = self.status.content
        self.session = None
        self._open_task(self.owner.task, T.DEFAULT_LETTER)
        self.info(f"{msg}  \nThe tab opened the {self.owner.task} task instead.")

    def _set_method(self, method: str) -> None:
        self._slow("Refitting", lambda: self._act({"type": "method", "method": method}))

    def _upload_demos(self, f: Any) -> None:
        """An uploaded demo file (event loop): refuse an oversized one at once, read and fit
        the rest in the worker with a progress notification; a bad file changes nothing."""
        content = bytes(f.content)
        name = str(f.name or "upload")
        if len(content) > UPLOAD_MAX_BYTES:
            self.error(
                f"upload rejected: {name} is {len(content) / 2**20:.1f} MB; demonstration "
                f"uploads are limited to {UPLOAD_MAX_BYTES >> 20} MB (the writing task keeps "
                "at most a few thousand samples anyway: subsample the file)"
            )
            return
        self.post("upload", lambda: self._apply_upload(content, name))

    def _apply_upload(self, content: bytes, name: str) -> None:
        s = self._session()
        note = self._progress(f"Reading {name}", f"{len(content) / 2**20:.1f} MB")
        try:
            try:
                text, extra = _prepare_upload(content, name)
            except ValueError as exc:
                raise ValueError(f"upload rejected: {exc}") from None
            except Exception as exc:  # anything the loader did not foresee
                raise ValueError(f"upload rejected: {type(exc).__name__}: {exc}") from None
            self._note(note, "fitting the reference to your demonstrations")
            s.apply({"type": "task", "task": "writing", "demos": text})
            # lambda for the demos' size (their units): a recorded change, so that a replay,
            # also of a session saved before, repeats what was computed
            lam = float(getattr(s.task, "sized_lambda", 1.0))
            sized = abs(lam - s.params.lam[0]) > 1e-3 * s.params.lam[0]
            if sized:
                self._note(note, "sizing lambda to your demonstrations")
                s.apply(
                    {
                        "type": "params",
                        "kh": list(s.params.kh),
                        "lam": [lam],
                        "n_models": s.params.n_models,
                    }
                )
        finally:
            if note is not None:
                note.remove()
        self._install(s, "Drawing your demonstrations")
        text = s.task.describe()
        if extra and extra not in text:
            text += f"; {extra}"
        if sized:
            text += f"; lambda = {lam:.3g} for their size (1 for the size of the synthetic letters)"
        self.info(f"Uploaded demonstrations: {text}")

    def _act(self, action: dict[str, Any]) -> None:
        s = self._session()
        change = s.apply(action)
        if change.kind == "task":
            self._install(s, "Drawing")
            return
        self._after_model(full=change.kind != "move")
        self._refresh_selected()
        self.info(f"{action['type']} applied")

    # ------------------------------------------------------------------ hyperparameters (worker)
    def _params_in_gui(self, s: Session) -> dict[str, Any]:
        """The hyperparameters the fields show; ``ValueError`` for a field that is not (yet) a
        valid number. A field left as it was shown gives the session's exact value."""
        kh, lam = [], []
        for j, (h, label, exact, shown, (lo, hi)) in enumerate(self._param_fields):
            text = str(h.value)
            v = exact if text.strip() == shown.strip() else parse_param(label, text, lo, hi)
            (kh if j % 2 == 0 else lam).append(v)
        return {"type": "params", "kh": kh, "lam": lam, "n_models": int(self.g_nm.value)}

    def _apply_params_from_gui(self) -> None:
        s = self._session()
        keeps = ", ".join(f"{label} = {exact:g}" for _, label, exact, _, _ in self._param_fields)
        keeps += f", local models = {s.params.n_models}"
        try:
            action = self._params_in_gui(s)
        except ValueError as exc:
            with self._cv:
                complain_at = self._params_edit_t + PARAMS_COMPLAIN_S
                if time.monotonic() < complain_at and self._params_due is None:
                    self._params_due = complain_at  # maybe still typing: look again then
                    return
            self._param_problem(f"{exc}. Not applied: the model keeps {keeps}")
            return
        new = (tuple(action["kh"]), tuple(action["lam"]), action["n_models"])
        if new == (tuple(s.params.kh), tuple(s.params.lam), s.params.n_models):
            self._param_problem(None)
            return
        with self._cv:
            self._bump()  # a refit: drags queued before it are for the old model
        try:
            self._slow("Refitting", lambda: self._act(action))
        except ValueError as exc:
            self._param_problem(f"{exc}. Not applied: the model keeps {keeps}")
            return
        self._param_problem(None)
        # what is applied now is what the fields show (fields: kh, lambda of each track)
        fields = []
        for j, (h, label, _exact, _shown, rng) in enumerate(self._param_fields):
            i = j // 2
            val = s.params.kh[i] if j % 2 == 0 else s.params.lam[i]
            fields.append((h, label, val, str(h.value), rng))
        self._param_fields = fields
        unused = {
            "ProMP": "ProMP uses none of them (its basis functions are fixed)",
            "KMP": "local models count for MiKMP only",
            "iKMP": "local models count for MiKMP only",
        }.get(s.method)
        self.info(
            "Hyperparameters applied: "
            + ", ".join(f"{f[1]} = {f[2]:g}" for f in fields)
            + f", local models = {s.params.n_models}"
            + (f"  \n({unused})" if unused else "")
        )

    def _show_letter(self, task: T.Task) -> None:
        """The letter picker at the writing task's letter; for uploaded demos, at an entry that
        says so (left at the old letter, that letter could not be picked again: no change)."""
        if task.name != "writing":
            return
        letters = tuple(T.letter_choices())
        uploaded = task.label == T.UPLOAD_NAME
        options = (UPLOADED_CHOICE, *letters) if uploaded else letters
        if tuple(self.g_letter.options) != options:
            self.g_letter.options = options
        value = UPLOADED_CHOICE if uploaded else task.label
        if value in options and self.g_letter.value != value:
            self.g_letter.value = value

    def _show_session_values(self, fields: bool) -> None:
        """Set the task, letter and method pickers to what the session uses, and with
        ``fields`` the hyperparameter fields too: after a pick that was refused, overtaken by a
        rebuild or made during a replay, the page shows what the model uses."""
        s = self.session
        if s is None or not self._alive:
            return
        if self.g_task.value != s.task.name:
            self.g_task.value = s.task.name
        self._show_letter(s.task)
        if self.g_method.value != s.method:
            self.g_method.value = s.method
        if not fields or len(self._param_fields) != 2 * len(s.params.kh):
            return
        shown = []
        for j, (h, label_j, _exact, _text, rng) in enumerate(self._param_fields):
            val = s.params.kh[j // 2] if j % 2 == 0 else s.params.lam[j // 2]
            text = _fmt(val)
            if str(h.value) != text:
                h.value = text
            shown.append((h, label_j, val, text, rng))
        self._param_fields = shown
        if int(self.g_nm.value) != s.params.n_models:
            self.g_nm.value = s.params.n_models
        self._param_problem(None)

    def _param_problem(self, msg: str | None) -> None:
        """Show (or clear) what is wrong with the hyperparameter fields, without touching them."""
        if msg == self._param_msg:
            return
        self._param_msg = msg
        if self._param_note is not None:
            try:
                self._param_note.remove()
            except Exception:
                pass
            self._param_note = None
        box = getattr(self, "g_params_msg", None)
        if box is not None:
            try:
                box.content = "" if msg is None else f"**⚠ {msg}**"
            except Exception:
                pass
        if msg is None:
            return
        self.errors.append(msg)
        try:
            self.status.content = f"**Error:** {msg}"
            self._param_note = self.client.add_notification(
                "Not applied", msg, color="red", auto_close_seconds=15.0, with_close_button=True
            )
        except Exception:
            pass

    # ------------------------------------------------------------------ via-points (worker)
    def _check_free(self, name: str, times: list[float], what: str = "") -> None:
        """Refuse a new point of track ``name`` at any of ``times`` that eq. (5) would make
        replace a via-point (hidden then, its gizmo dead) in the model or any local model."""
        s = self._session()
        for t in times:
            vid = self._displaced(s, name, float(t))
            if vid is None:
                continue
            at = float(s.via[vid].s[0])
            head = (
                f"{what}: its point at t = {t:.3g} s would replace via-point {vid} "
                f"(at t = {at:g} s)"
                if what
                else f"via-point {vid} is already at t = {at:g} s"
            )
            raise ValueError(
                f"{head}: drag it, or delete it first (a second one there would replace it, eq. 5)"
            )

    @staticmethod
    def _displaced(s: Session, name: str, t: float) -> int | None:
        """The via-point of track ``name`` that a new point at time ``t`` would replace by eq.
        (5) (the nearest current point of a model, when closer than its zeta), or None."""
        base = s.models[name]._base()
        models = getattr(base, "models", [base])  # a mixture's local models, each by its eq. (5)
        ids = {mid: vid for vid, mid in s.mids.items() if s.via[vid].track == name}
        for m in models:
            aset = getattr(m, "_set", None)
            if aset is None:  # ProMP: no eq. (5); a point within half a step counts as there
                zeta = 0.5 * float(np.min(np.diff(s.task.tracks[name].ref.s[:, 0])))
                near = [v for v, w in s.via.items() if w.track == name]
                hit = [v for v in near if abs(float(s.via[v].s[0]) - t) < zeta]
                return hit[0] if hit else None
            plan = aset.plan_add(-1, m._check_point(np.array([t]), aset.mu[0], None))
            if plan.kind == "replace":
                kind, i = aset.stacks[plan.slot][-1]
                if kind == "via" and i in ids:
                    return ids[i]
        return None

    def _add_at(self, t: float) -> None:
        s = self._session()
        name = "right" if "right" in s.task.tracks else "main"
        self._check_free(name, [t])
        y = s.mean_at(name, t)
        self._act({"type": "add", "track": name, "s": [t], "y": y.tolist()})

    def _delete_selected(self, sel: str) -> None:
        if sel == "none" or ":" not in sel:
            raise ValueError("no via-point selected")
        self._act({"type": "remove", "vid": int(sel.split(":")[0])})

    def _guide(self, direction: str, frame: int) -> None:
        s = self._session()
        if s.task.name != "obstacle":  # (a click queued behind a switch to another task)
            raise ValueError("guidance is part of the obstacle task")
        p = s.pred["main"]
        grid = p.S[:, 0]
        k = min(max(frame, 0), len(grid) - 1)
        t = float(grid[k])
        t_end = float(getattr(s.task, "t_end", grid[-1]))
        note = ""
        if t >= t_end:  # the last frame is the end: guide from the last time before it
            before = grid[grid < t_end]
            if len(before):
                t = float(before[-1])
                note = f" at t = {t:g} s (the last frame, {t_end:g} s, ends the motion)"
        # (the guidance's two points, as Session._do_guidance places them)
        self._check_free(
            "main", [t, min(t + T.GUIDANCE_DT, t_end)], f"guidance {direction} refused"
        )
        self._act({"type": "guidance", "direction": direction, "at": t})
        if note:
            self.info(f"guidance {direction} applied{note}")

    def _scrub(self, k: int) -> None:
        self.frame = k
        self._show_frame()

    # ------------------------------------------------------------------ drags (worker)
    def _apply_drags(self, drags: dict[int, tuple[FloatArray, str, Any, int]]) -> None:
        s = self.session
        if s is None:
            return
        t0 = time.perf_counter()
        moved, ends = [], False
        for vid, (pos, phase, handle, gen) in drags.items():
            v = s.via.get(vid)
            if gen != self._gen or v is None or self.scene.gizmos.get(vid) is not handle:
                self.discarded_drags += 1  # an older scene's gizmo, or removed meanwhile
                continue
            if not np.all(np.isfinite(pos)):
                self.error(f"via-point {vid}: the page sent a position that is not finite")
                continue
            p, clamped = self.scene.clamp(pos)
            if clamped and vid not in self._clamped:
                self._clamped.add(vid)
                lo, hi = self.scene.workspace
                box = ", ".join(f"{a} {lo[i]:.2f}..{hi[i]:.2f}" for i, a in enumerate("xyz"))
                self.notice(
                    "Kept in the workspace",
                    f"via-point {vid} stops at the edge of the workspace: at most "
                    f"{WORKSPACE_MARGIN:g} m beyond the task's reference ({box} m)",
                )
            y = s.task.from_world(v.track, p, v.y)
            s.apply({"type": "move", "vid": vid, "y": y.tolist()})
            moved.append(vid)
            if phase == "end":
                ends = True
                if vid in self._clamped:
                    self._clamped.discard(vid)
                    handle.position = tuple(float(x) for x in p)  # back inside, where applied
        if not moved:
            return
        if ends:
            s.refresh(full=True)
        self._after_model(full=ends, fast=not ends)
        self.drag_times.append(_ms(t0))

    def _apply_perturb(self, pos: FloatArray, gen: int, phase: str = "update") -> None:
        """The hand gizmo at ``pos``: the fast redraw while it moves, the full one (the left
        arm's band around its moved mean, the whole joint paths) when the drag ends."""
        s = self.session
        if s is None or "right" not in s.pred or gen != self._gen:
            return
        if not np.all(np.isfinite(pos)):
            raise ValueError("the page sent a hand position that is not finite")
        k = min(self.frame, len(s.pred["right"].mean) - 1)
        planned = s.pred["right"].mean[k, :3]
        wanted = pos - planned
        delta = np.clip(wanted, -MAX_PERTURB, MAX_PERTURB)
        if np.linalg.norm(delta) > MAX_PERTURB:
            delta *= MAX_PERTURB / np.linalg.norm(delta)
        s.apply({"type": "perturb", "delta": delta.tolist()})
        end = phase == "end"
        self._after_model(full=end, fast=not end)
        if end and np.linalg.norm(wanted - delta) > 1e-9:
            self.info(
                f"The hand is held {MAX_PERTURB:g} m from its planned pose at most (dragged "
                f"{float(np.linalg.norm(wanted)):.2f} m)"
            )

    # ------------------------------------------------------------------ scene refresh
    def _after_model(self, full: bool, fast: bool = False) -> None:
        """Redraw after a model change. ``fast`` (a drag update): only the adapted means, the
        plots and the IK of the displayed frame; the rest of the joint path is re-solved lazily
        (frame by frame by the player, or in full at the end of the drag)."""
        s = self._session()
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
        s = self._session()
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
            if not self._alive or not self.ready.is_set() or self.session is None:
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
        s = self._session()
        self.client.send_file_download(f"ikmp-{s.task.name}.csv", s.export_csv().encode())
        self.info(f"CSV sent: {DOWNLOAD_LINK}")

    def _download_json(self) -> None:
        s = self._session()
        data = json.dumps(s.export_json(), indent=1).encode()
        self.client.send_file_download(f"ikmp-{s.task.name}.json", data)
        self.info(f"JSON sent: {DOWNLOAD_LINK}")

    def _saved_names(self) -> tuple[str, ...]:
        """Sessions in the sessions folder, then the shipped examples (marked ``(shipped)``
        when a saved session has the same name)."""
        d = self.owner.sessions_dir
        try:
            names = sorted(p.name for p in d.glob("*.json") if p.is_file()) if d.is_dir() else []
        except OSError:
            names = []
        names += [n if n not in names else n + SHIPPED for n in shipped_examples()]
        return tuple(names) or (NONE_SAVED,)

    def _save(self, wanted: str, replace: bool) -> None:
        s = self._session()
        d = self.owner.sessions_dir
        name = safe_name(wanted)
        if os.path.lexists(d) and not d.is_dir():
            raise ValueError(
                f"cannot save: the sessions folder {d} is a file, not a folder (start the demo "
                "with --sessions-dir naming a folder); nothing was written"
            )
        with self.owner.save_lock:
            try:
                d.mkdir(parents=True, exist_ok=True)
                chosen = self.owner.free_session_name(name, replace)
                path, data = self._write_session(
                    s, d, chosen, reserve=not (replace and chosen == name)
                )
            except OSError as exc:
                raise ValueError(
                    f"cannot save to {d}: {exc.strerror or exc}; nothing was written"
                ) from None
        self.owner.refresh_saved_lists()
        if path.name in self.g_saved.options:
            self.g_saved.value = path.name
        self.client.send_file_download(path.name, data)
        msg = f"Saved to `{path}` ({len(s.log)} actions)"
        if chosen != name:
            why = "is a shipped example" if name in shipped_examples() else "is already saved"
            self.notice(
                "Saved under a free name", f"{msg}: {name} {why}, so it was saved as {chosen}"
            )
        else:
            self.info(msg)

    @staticmethod
    def _write_session(s: Session, d: Path, name: str, reserve: bool) -> tuple[Path, bytes]:
        """Write ``d/name`` (a new name is reserved first, so two tabs never share it)."""
        path = d / name
        if not reserve:
            return save_session(s, d, name)
        fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        os.close(fd)
        try:
            return save_session(s, d, name)
        except BaseException:
            try:
                if path.stat().st_size == 0:
                    path.unlink()
            except OSError:
                pass
            raise

    def _load_saved(self, value: str) -> None:
        if value == NONE_SAVED or not value:
            raise ValueError("no saved session selected")
        shipped = value.endswith(SHIPPED)
        name = safe_name(value[: -len(SHIPPED)] if shipped else value)
        user = self.owner.sessions_dir / name
        sd = static_dir()
        if not shipped and user.is_file():
            path = user
        elif sd is not None and name in shipped_examples():
            path = sd / name
        else:
            raise ValueError(f"no saved session {name!r}")
        try:
            data = S.read_session_file(path)
        except OSError as exc:
            raise ValueError(f"cannot read {path}: {exc.strerror or exc}") from None
        self._load_bytes(data, name)

    # ------------------------------------------------------------------ long operations
    def _begin_long(self, what: str) -> None:
        with self._cv:
            self._long = what
            self._stop.clear()
            self._bump()

    def _end_long(self) -> None:
        with self._cv:
            self._long = None
            self._bump()  # drags sent during the operation are for gizmos it replaced

    def _check_stop(self) -> None:
        if self._stop.is_set() or not self._alive:
            raise _Stopped

    def _load_bytes(self, data: bytes, source: str = "the session") -> None:
        """Load a session: its actions applied without waiting, with "loading k / n" and Stop;
        a bad file or a stop leaves the current session as it was."""
        doc = parse_session(data)
        acts = doc["actions"]
        n = len(acts)
        note = self._progress(f"Loading {source}", f"loading 1 / {n} (Stop replay stops)")
        self._begin_long("loading")
        s: Session | None = None
        try:
            try:
                s = session_from_first(acts[0], doc["version"])
            except ValueError as exc:
                raise ValueError(f"action 0 (task): {exc}") from None
            t_note = time.monotonic()
            for i in range(1, n):
                self._check_stop()
                apply_recorded(s, acts[i], i)
                if time.monotonic() - t_note > PROGRESS_PERIOD:
                    t_note = time.monotonic()
                    self._note(note, f"loading {i + 1} / {n} (Stop replay stops)")
                    self.info(f"Loading {source}: action {i + 1} / {n}")
            self._check_stop()
        except _Stopped:
            if s is not None:
                self._close_models(s, keep=self.session)
            self.info(
                f"Loading stopped before its end: your session is unchanged ({source} "
                "was not loaded)"
            )
            return
        except BaseException:
            if s is not None:
                self._close_models(s, keep=self.session)
            raise
        finally:
            self._end_long()
            if note is not None:
                note.remove()
        self._install(s, "Drawing the loaded session")
        self.info(f"Session loaded: {n} actions")

    def _replay_startup_file(self) -> None:
        """The ``--replay`` file (read when the tab opens; the default task if it cannot be)."""
        f = self.owner.replay_file
        assert f is not None
        try:
            data = S.read_session_file(f)
        except (OSError, ValueError) as exc:
            why = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
            raise ValueError(f"cannot replay {f}: {why}") from None
        self._replay_bytes(data, "1x", source=f.name)

    def _replay_current(self, speed: str) -> None:
        s = self._session()
        data = json.dumps(s.to_json()).encode()
        self._replay_bytes(data, speed)

    def _replay_bytes(
        self, data: bytes, speed: str, record: Any = None, source: str = "this session"
    ) -> bool:
        """Re-apply a session's actions in this tab at its recorded speed (or faster), showing
        "replaying k / n". Stop (or an action that fails) puts back the session the tab had
        before; a tab that had none keeps what was replayed (stop) or opens its default task
        (failure). Returns whether the replay ran to its end."""
        doc = parse_session(data)
        acts = doc["actions"]
        n = len(acts)
        factor = {"1x": 1.0, "4x": 4.0, "16x": 16.0}.get(speed)
        prev = self.session
        note = self._progress(f"Replaying {source}", f"replaying 1 / {n} (Stop replay stops)")
        self._begin_long("replaying")
        self.replaying = True
        s: Session | None = None
        done = 0
        try:
            try:
                s = session_from_first(acts[0], doc["version"])
            except ValueError as exc:
                raise ValueError(f"action 0 (task): {exc}") from None
            self._install(s, "Replaying", close_old=False, note=note)
            done = 1
            t_prev = float(acts[0].get("t", 0.0))
            t_note = 0.0
            for i in range(1, n):
                a = acts[i]
                self._check_stop()
                t_a = float(a.get("t", t_prev))
                dt = max(0.0, t_a - t_prev)
                t_prev = t_a
                if record is not None:
                    record.insert_sleep(min(dt, 5.0))
                elif factor is not None and self._stop.wait(min(dt / factor, 5.0)):
                    raise _Stopped
                change = apply_recorded(s, a, i)
                done = i + 1
                if change.kind == "task":
                    self._install(s, "Replaying", close_old=False, note=note)
                elif factor is not None or record is not None:
                    self._after_model(full=change.kind != "move", fast=change.kind == "move")
                if factor is not None or time.monotonic() - t_note > PROGRESS_PERIOD:
                    t_note = time.monotonic()
                    self._note(note, f"replaying {i + 1} / {n} (Stop replay stops)")
                    self.info(f"Replaying {source}: action {i + 1} / {n} ({a.get('type')})")
            self._check_stop()
            self._after_model(full=True)
            self._refresh_selected()
        except _Stopped:
            self._undo_replay(prev, s, f"Replay stopped at action {done} / {n}")
            return False
        except Exception as exc:
            msg = str(exc) if isinstance(exc, ValueError) else f"{type(exc).__name__}: {exc}"
            if not isinstance(exc, ValueError):
                log.error("replay failed:\n%s", traceback.format_exc())
            self._undo_replay(prev, s, None)
            self.error(f"replay of {source} failed: {msg}" + self._after_failure(prev))
            return False
        finally:
            self.replaying = False
            self._end_long()
            if note is not None:
                note.remove()
        if prev is not None and prev is not s:
            self._close_models(prev, keep=s)
        text = f"Replay done: {n} actions"
        if doc.get("final"):
            from .session import compare_final

            try:
                err = compare_final(doc, s)
                text += f"; largest difference from the recorded trajectories {err:.2e}"
            except ValueError as exc:
                text += f" (not compared with the file: {exc})"
        self.info(text)
        return True

    def _after_failure(self, prev: Session | None) -> str:
        if prev is not None:
            return "; your session is as it was before the replay"
        return f"; the tab opened the {self.owner.task} task instead"

    def _undo_replay(self, prev: Session | None, s: Session | None, stopped: str | None) -> None:
        """After a stopped or failed replay: the previous session back (or, without one, the
        replayed part when stopped, the default task when failed)."""
        if prev is not None:
            if self.session is not prev:
                self._install(prev, "Restoring your session")  # closes the replay's models
            elif s is not None:
                self._close_models(s, keep=prev)
            if stopped:
                self.info(
                    f"{stopped}: your session is back as it was before the replay "
                    f"({len(prev.log)} actions)"
                )
            return
        if stopped:
            if s is not None and self.session is s:
                self._after_model(full=True)  # (the replayed part: its points, plots, robot)
                self._refresh_selected()
                self.info(f"{stopped}: the tab keeps the session up to that action")
                return
        if s is not None:
            self._close_models(s)
        self.session = None
        self._open_task(self.owner.task, T.DEFAULT_LETTER)
        if stopped:
            self.info(f"{stopped}: the tab opened the {self.owner.task} task")

    def _export_html(self) -> None:
        """Replay this session while recording the tab's scene; send a standalone HTML page."""
        s = self._session()
        data = json.dumps(s.to_json()).encode()
        conn = self.client._websock_connection
        self.replaying_instant = True  # the player stays still while recording
        # The scene goes before the recording starts: a node removed and added again at the
        # same recorded time vanished in the page's player once it looped or was scrubbed
        # (the player hides nodes to restart and then applies that pair together).
        self.scene.clear()
        self._recorded_builds = 0
        rec = conn.get_message_serializer(
            filter=lambda m: getattr(m, "include_in_scene_serialization", False)
        )
        cam = CAMERAS.get(s.task.name)
        if cam is not None:  # the page opens on the task's view (else viser's far default)
            from viser import _messages as vm

            # Into the recording only (viser 1.1.1's serializer): sent to the live tab, an
            # initial camera becomes the view every later rebuild resets to (the next task's
            # camera was lost).
            for msg in (
                vm.SetCameraPositionMessage(tuple(cam[0]), initial=True),
                vm.SetCameraLookAtMessage(tuple(cam[1]), initial=True),
            ):
                rec._insert_message(msg)
        try:
            if not self._replay_bytes(data, "instant", record=rec):
                self.info(self.status.content + "  \nNo HTML exported.")
                return
            s2 = self._session()
            n = len(next(iter(s2.pred.values())).mean)
            self._solve_ik()
            for k in range(0, n, 2):  # one playback of the robot along the trajectory
                self.scene.show_frame(s2, k, self.qs)
                rec.insert_sleep(2.0 / PLAY_FPS)
        finally:
            self.replaying_instant = False
            self._recorded_builds = None
            html = rec.as_html() if hasattr(rec, "as_html") else None
            if self.scene.root and self.session is not None:  # the live scene: plain names again
                self.scene.root = ""
                self.scene.build(self.session)
                self._after_model(full=True)
        if html is None:
            raise ValueError("this viser version cannot export HTML")
        self.client.send_file_download(f"ikmp-{s.task.name}-replay.html", html.encode())
        self.info(f"Replay exported as a standalone HTML page: {DOWNLOAD_LINK}")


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
            parse_session(S.read_session_file(self.replay_file))  # fail early on a bad file
        self.sessions_dir = Path(sessions_dir)
        self.meshes = meshes
        self.apps: dict[int, TabApp] = {}
        self._lock = threading.Lock()
        self.save_lock = threading.Lock()  # choosing a free name and writing it: one tab at a time
        self._ik: dict[int, dict[str, Any]] = {}
        self._gone: set[int] = set()  # client ids that left before their tab was registered
        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.server.gui.set_panel_label("ikmp: instant KMP demo")
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(self._disconnect)

    @property
    def port(self) -> int:
        return int(self.server.get_port())

    def free_session_name(self, name: str, replace: bool = False) -> str:
        """``name`` (a :func:`safe_name`) when it may be written: not a shipped example's name,
        and not in the sessions folder unless ``replace``; otherwise the first free
        ``<stem>-2.json``, ``<stem>-3.json``, ... (a trailing ``-<k>`` of ``name`` is counted
        on from)."""
        shipped = set(shipped_examples())
        d = self.sessions_dir

        def taken(n: str) -> bool:
            return n in shipped or os.path.lexists(d / n)

        if name not in shipped and (replace or not taken(name)):
            return name
        stem = name[:-5]
        m = re.fullmatch(r"(.*?)-(\d+)", stem)
        base, k = (m.group(1), int(m.group(2)) + 1) if m and m.group(1) else (stem, 2)
        while True:
            tail = f"-{k}"
            cand = base[: 80 - len(tail)] + tail + ".json"
            if not taken(cand):
                return safe_name(cand)
            k += 1

    def refresh_saved_lists(self) -> None:
        """Every tab's "Saved sessions" list, after a save."""
        with self._lock:
            apps = list(self.apps.values())
        for app in apps:
            try:
                app.g_saved.options = app._saved_names()
            except Exception:  # a tab closing meanwhile
                pass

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
