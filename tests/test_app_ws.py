"""The demo server driven by websocket clients that speak viser's protocol like a browser tab."""

from __future__ import annotations

import json
import re
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from numpy.testing import assert_allclose

from app.session import parse_session
from app.wsclient import is_points_update, wait_until

ROOT = Path(__file__).resolve().parent.parent


def _adapted_points(c: Any, start: int = 0, timeout: float = 20.0) -> tuple[int, np.ndarray]:
    i, _, m = c.wait_for(is_points_update("/main/adapted"), start=start, timeout=timeout)
    pts = m["props"]["points"] if m["type"] == "LineSegmentsMessage" else m["updates"]["points"]
    return i, np.asarray(pts, dtype=np.float32).reshape(-1, 2, 3)


def _drag_path(c: Any, app: Any, vid: int, offsets: list[np.ndarray], pause: float = 0.0) -> None:
    s = app.session
    v = s.via[vid]
    p0 = s.task.world(v.track, v.y[None, :])[0]
    owner = str(app.client.client_id)
    name = f"/via/{vid}"
    for k, d in enumerate(offsets):
        phase = "start" if k == 0 else ("end" if k == len(offsets) - 1 else "update")
        c.drag(name, p0 + d, owner, phase)
        if pause:
            time.sleep(pause)


def test_page_has_the_named_nodes(connect: Any) -> None:
    c, app = connect()
    names = {m.get("name") for _, m in c.messages if isinstance(m.get("name"), str)}
    assert "/traj/main/adapted" in names and "/traj/demos" in names
    assert {"/via/0", "/via/1", "/via/2"} <= names
    assert any(n.startswith("/robots/main") for n in names)
    assert app.errors == []


def test_a_drag_changes_adapted(connect: Any) -> None:
    c, app = connect()
    _, before = _adapted_points(c)
    i0 = c.count()
    offsets = [np.array([0.0, 0.0, 0.0]), np.array([0.02, 0.01, 0.0]), np.array([0.04, 0.02, 0.0])]
    v = app.session.via[1]
    p_end = app.session.task.world("main", v.y[None])[0] + offsets[-1]
    y_end = app.session.task.from_world("main", p_end, v.y)
    _drag_path(c, app, 1, offsets, pause=0.05)
    assert wait_until(lambda: np.allclose(app.session.via[1].y, y_end, atol=1e-9))
    assert app.wait_idle(20)

    def moved() -> bool:  # the newest /adapted the page has received (intermediate ones differ)
        with c._cv:
            ms = [m for _, m in c.messages[i0:] if is_points_update("/main/adapted")(m)]
        if not ms:
            return False
        m = ms[-1]
        pts = m["props"]["points"] if m["type"] == "LineSegmentsMessage" else m["updates"]["points"]
        return bool(
            np.abs(np.asarray(pts, dtype=np.float32).reshape(-1, 2, 3) - before).max() > 0.01
        )

    assert wait_until(moved, 20)
    # the gizmo is constrained to the board, the model follows the last position exactly
    s = app.session
    v = s.via[1]
    p = s.task.world("main", v.y[None, :])[0]
    i0v = int(np.argmin(np.abs(s.pred["main"].S[:, 0] - v.s[0])))
    assert_allclose(s.task.world("main", s.pred["main"].mean[i0v : i0v + 1])[0], p, atol=2e-3)
    assert [a["type"] for a in s.log[-2:]] == ["move", "move"]
    assert app.errors == []
    # the readout shows the drag's adaptation time, apart from the task's build time
    text = app.readout.content
    assert f"adaptation **{s.timing.update_ms:.2f} ms**" in text, text
    assert f"built in {s.timing.build_ms:.0f} ms" in text, text


def test_drags_never_queue_the_newest_wins(connect: Any) -> None:
    c, app = connect()
    n = 200
    offsets = [np.array([0.0005 * k, -0.0003 * k, 0.0]) for k in range(n)]
    s = app.session
    p0 = s.task.world("main", s.via[0].y[None, :])[0]
    target = p0 + offsets[-1]
    _drag_path(c, app, 0, offsets)

    def at_target() -> bool:
        return bool(np.allclose(s.task.world("main", s.via[0].y[None, :])[0], target, atol=1e-9))

    assert wait_until(at_target), "the last position sent was not applied"
    assert app.wait_idle(30)
    time.sleep(0.2)
    assert at_target()  # and nothing older was applied after it
    moves = [a for a in s.log if a["type"] == "move" and a["vid"] == 0]
    assert 1 <= len(moves) < n  # coalesced: the worker took the newest positions only


def test_two_tabs_are_isolated(connect: Any) -> None:
    c1, a1 = connect()
    c2, a2 = connect()
    y2 = {k: v.y.copy() for k, v in a2.session.via.items()}
    mean2 = a2.session.pred["main"].mean.copy()
    y1 = a1.session.via[2].y.copy()
    _drag_path(c1, a1, 2, [np.zeros(3), np.array([0.03, 0.0, 0.0])], pause=0.05)
    assert wait_until(lambda: np.abs(a1.session.via[2].y - y1).max() > 0.01)
    # tab 2 tries to move tab 1's gizmo with tab 1's owner id: ignored
    v1 = a1.session.via[2]
    c2.drag(
        "/via/2", a1.session.task.world("main", v1.y[None, :])[0] + 0.05, str(a1.client.client_id)
    )
    assert a1.wait_idle(20) and a2.wait_idle(20)
    time.sleep(0.3)
    assert {k: v.y.tolist() for k, v in a2.session.via.items()} == {
        k: v.tolist() for k, v in y2.items()
    }
    assert_allclose(a2.session.pred["main"].mean, mean2, atol=0)
    owner1 = str(a1.client.client_id)
    assert not [m for _, m in c2.messages if m.get("owner") == owner1]
    last2 = [m for _, m in c2.messages if is_points_update("/main/adapted")(m)][-1]
    pts = last2["props"]["points"] if "props" in last2 else last2["updates"]["points"]
    world2 = a2.session.task.world("main", mean2)
    assert_allclose(np.asarray(pts).reshape(-1, 2, 3)[:, 0], world2[:-1], atol=1e-6)
    assert np.abs(a1.session.via[2].y - y2[2]).max() > 0.01


def test_out_of_range_hyperparameter_gives_a_message(connect: Any) -> None:
    c, app = connect()
    before = (app.session.params, app.session.pred["main"].mean.copy(), len(app.session.log))
    i0 = c.count()
    c.set_gui("kh", -5.0)
    assert wait_until(lambda: bool(app.errors))
    assert app.wait_idle(20)
    assert wait_until(lambda: any("out of range" in n for n in c.notifications(i0)), 10)
    assert app.session.params == before[0] and len(app.session.log) == before[2]
    assert_allclose(app.session.pred["main"].mean, before[1], atol=0)
    # the field keeps what was typed (never written back while the user may be typing); the
    # panel says why it is not applied and which value the model keeps
    assert app.g_kh[0].value == "-5.0"
    assert "out of range [1e-06, 1e+06]" in app.g_params_msg.content
    assert "keeps kh = 20, lambda = 1, local models = 4" in app.g_params_msg.content
    c.set_gui("kh", "25")  # a valid value: applied, the message goes
    assert wait_until(lambda: app.session.params.kh[0] == 25.0, 20)
    assert app.wait_idle(20) and app.g_params_msg.content == ""


@pytest.mark.parametrize(
    "name, content, message",
    [
        ("nan.csv", b"demo,t,x,y\n0,0,0,0\n0,1,nan,1\n", "NaN"),
        ("short.csv", b"demo,t,x,y\n0,0,0,0\n", "sample"),
        ("wrongdim.npy", None, "2 output columns"),
        ("pickle.npy", b"\x80\x04\x95garbage-pickle", "upload rejected"),
        # refused before it is parsed (a large CSV kept the tab busy for most of a minute)
        ("huge.csv", b"HUGE", "limited to 16 MB"),
        # (it suggested passing format=, an argument of the library the page has not)
        ("demos.txt", b"demo,t,x,y\n0,0,0,0\n0,1,1,1\n", "use a .csv, .npy, .npz or .json name"),
    ],
)
def test_bad_demo_uploads_give_a_message(
    connect: Any, name: str, content: bytes | None, message: str
) -> None:
    import io

    if content == b"HUGE":  # 18.7 MB (built here: a parameter's bytes go into the test id)
        content = b"demo,t,x,y\n" + b"0,0.5,0.25,0.125\n" * 1_100_000
    if content is None:
        buf = io.BytesIO()
        np.save(buf, np.zeros((2, 20, 5)))  # time + 4 outputs
        content = buf.getvalue()
    c, app = connect()
    before = (app.session.task.label, app.session.pred["main"].mean.copy(), len(app.session.log))
    i0 = c.count()
    c.upload("Upload demos (CSV/NPY/JSON)", name, content)
    t_end = time.monotonic() + 20
    while time.monotonic() < t_end and not app.errors:
        time.sleep(0.05)
    assert app.wait_idle(20)
    assert wait_until(lambda: any(message in n for n in c.notifications(i0)), 10), (
        c.notifications(i0),
        app.errors,
    )
    assert app.session.task.label == before[0] and len(app.session.log) == before[2]
    assert_allclose(app.session.pred["main"].mean, before[1], atol=0)
    assert not any("format=" in n for n in c.notifications(i0))


def test_a_good_upload_switches_the_letter(connect: Any) -> None:
    from ikmp import datasets

    c, app = connect()
    d = datasets.letter("S", n_demos=3, random_state=4)
    rows = ["demo,t,x,y"]
    for h, (s, y) in enumerate(zip(d.inputs, d.outputs, strict=True)):
        rows += [f"{h},{a[0]:.6f},{b[0]:.6f},{b[1]:.6f}" for a, b in zip(s, y, strict=True)]
    c.upload("Upload demos (CSV/NPY/JSON)", "mine.csv", ("\n".join(rows) + "\n").encode())
    t_end = time.monotonic() + 30
    while time.monotonic() < t_end and app.session.task.label != "upload":
        time.sleep(0.05)
    assert app.wait_idle(30)
    assert app.session.task.label == "upload" and app.errors == []
    assert app.session.task.demos.n_demos == 3
    # The picker says so (it stayed at G, and picking G again then did nothing), and G opens.
    from app.server import UPLOADED_CHOICE

    assert app.g_letter.value == UPLOADED_CHOICE
    c.set_gui("Letter", "G")
    assert wait_until(lambda: app.session.task.label == "G", 30) and app.wait_idle(30)
    assert app.g_letter.value == "G" and UPLOADED_CHOICE not in app.g_letter.options


def _bad_session_bytes(kind: str, good: dict) -> bytes:
    if kind == "corrupt":
        return b'{"format": "ikmp-demo-session", "version": 1, "actions": ['
    if kind == "future":
        return json.dumps({**good, "version": 99}).encode()
    if kind == "task":
        return json.dumps({**good, "task": "juggling"}).encode()
    bad = json.loads(json.dumps(good))
    bad["actions"].append({"type": "move", "vid": 77, "y": [0, 0], "t": 99.0})
    return json.dumps(bad).encode()


@pytest.mark.parametrize(
    "kind, message",
    [
        ("corrupt", "not valid JSON"),
        ("future", "newer version"),
        ("task", "unknown task"),
        ("action", "no via-point"),
    ],
)
def test_bad_session_files_give_a_message(connect: Any, kind: str, message: str) -> None:
    c, app = connect()
    good = app.session.to_json()
    before = (app.session.pred["main"].mean.copy(), len(app.session.log), app.session)
    i0 = c.count()
    c.upload("Load session file", f"{kind}.json", _bad_session_bytes(kind, good))
    t_end = time.monotonic() + 20
    while time.monotonic() < t_end and not app.errors:
        time.sleep(0.05)
    assert app.wait_idle(20)
    assert wait_until(lambda: any(message in n for n in c.notifications(i0)), 10), (
        c.notifications(i0),
        app.errors,
    )
    assert app.session is before[2] and len(app.session.log) == before[1]
    assert_allclose(app.session.pred["main"].mean, before[0], atol=0)


def test_save_then_replay_reproduces_the_saved_trajectories(connect: Any, demo_server: Any) -> None:
    c, app = connect()
    y0 = app.session.via[0].y.copy()
    _drag_path(c, app, 0, [np.zeros(3), np.array([0.02, -0.02, 0.0])], pause=0.05)
    assert wait_until(lambda: np.abs(app.session.via[0].y - y0).max() > 0.05)
    c.set_gui("Method", "iKMP")
    assert wait_until(lambda: app.session.method == "iKMP")
    c.set_gui("Session name", "ws-test")
    assert wait_until(lambda: app.g_name.value == "ws-test")
    i0 = c.count()
    c.click("Save session")
    path = demo_server.sessions_dir / "ws-test.json"
    assert wait_until(path.exists)
    assert app.wait_idle(20)
    doc = parse_session(path.read_bytes())
    assert wait_until(
        lambda: any(m.get("type") == "FileTransferStartDownload" for _, m in c.messages[i0:]), 10
    )
    saved = {k: np.asarray(v) for k, v in doc["final"].items()}
    # change the tab, then replay the file in the tab
    y1 = app.session.via[1].y.copy()
    _drag_path(c, app, 1, [np.zeros(3), np.array([0.05, 0.05, 0.0])], pause=0.05)
    assert wait_until(lambda: np.abs(app.session.via[1].y - y1).max() > 0.05)
    assert app.wait_idle(20)
    assert np.abs(app.session.pred["main"].mean - saved["main"]).max() > 1e-3
    c.upload("Load session file", "ws-test.json", path.read_bytes())
    t_end = time.monotonic() + 30
    while time.monotonic() < t_end and "Session loaded" not in app.status.content:
        time.sleep(0.05)
    assert app.wait_idle(30)
    assert app.session.method == "iKMP"
    assert_allclose(app.session.trajectories()["main"], saved["main"], atol=1e-9)
    # in-browser replay (fast): same trajectories, and the tab says so
    c.set_gui("Replay speed", "16x")
    assert wait_until(lambda: app.g_speed.value == "16x")
    c.click("Replay this session")
    t_end = time.monotonic() + 60
    while time.monotonic() < t_end and "Replay done" not in app.status.content:
        time.sleep(0.1)
    assert "Replay done" in app.status.content, app.status.content
    assert_allclose(app.session.trajectories()["main"], saved["main"], atol=1e-9)
    assert app.errors == []


def test_csv_and_json_downloads(connect: Any) -> None:
    c, app = connect()
    i0 = c.count()
    c.click("Download CSV")
    c.click("Download JSON")

    def starts_() -> list:
        return [m for _, m in c.messages[i0:] if m.get("type") == "FileTransferStartDownload"]

    assert wait_until(lambda: len(starts_()) == 2)
    assert app.wait_idle(20)
    starts = [m for _, m in c.messages[i0:] if m.get("type") == "FileTransferStartDownload"]
    assert {m["filename"] for m in starts} == {"ikmp-writing.csv", "ikmp-writing.json"}
    parts = [m for _, m in c.messages[i0:] if m.get("type") == "FileTransferPart"]
    by_id = {m["transfer_uuid"]: m["content"] for m in parts}
    csv_id = next(m["transfer_uuid"] for m in starts if m["filename"].endswith(".csv"))
    rows = by_id[csv_id].decode().splitlines()
    assert rows[0] == "t,x,y" and len(rows) == 201


def _busy_port() -> tuple[socket.socket, int]:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen(1)
    return s, s.getsockname()[1]


def test_cli_busy_port_is_an_error() -> None:
    sock, port = _busy_port()
    try:
        r = subprocess.run(
            [sys.executable, "-m", "app", "--port", str(port)],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=60,
        )
    finally:
        sock.close()
    assert r.returncode == 2
    assert "already in use" in r.stderr


def test_cli_names_missing_demo_packages(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from app import __main__ as cli

    monkeypatch.setattr(cli, "DEMO_MODULES", ("viser", "no_such_module_ikmp"))
    assert cli.main(["--port", "0"]) == 2
    err = capsys.readouterr().err
    assert "no_such_module_ikmp" in err and 'pip install -e ".[demo]"' in err
    assert "viser," not in err  # installed modules are not named


def test_cli_warns_for_every_interface() -> None:
    s = socket.socket()
    s.bind(("0.0.0.0", 0))
    s.listen(1)
    port = s.getsockname()[1]
    try:
        r = subprocess.run(
            [sys.executable, "-m", "app", "--host", "0.0.0.0", "--port", str(port)],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=60,
        )
    finally:
        s.close()
    assert "every network interface" in r.stderr and r.returncode == 2


def _paused_obstacle_task(connect: Any) -> tuple[Any, Any]:
    """A tab on the obstacle task, its playback stopped (the frame stays where a test puts it)."""
    c, app = connect()
    c.set_gui("Task", "obstacle")
    assert wait_until(lambda: app.session.task.name == "obstacle", 60) and app.wait_idle(60)
    app.playing = False
    time.sleep(0.1)
    return c, app


def test_obstacle_task_guidance_buttons(connect: Any) -> None:
    c, app = connect()
    c.set_gui("Task", "obstacle")
    assert wait_until(lambda: app.session.task.name == "obstacle", 60)
    assert app.wait_idle(60)
    s = app.session
    task = s.task
    # the opening guidance clears the obstacles that the demonstrated path meets
    ref = task.tracks["main"].ref.mu
    assert task.collisions(np.asarray(ref)).any()
    assert not task.collisions(task.world("main", s.pred["main"].mean)).any()
    assert wait_until(lambda: "misses every obstacle" in app.readout.content, 10)
    app.playing = False
    time.sleep(0.1)
    app.frame = 50  # t = 5.05 s: no via-point at it or 1 s later
    n = len(s.via)
    c.click("Guide", "left")
    assert wait_until(lambda: len(app.session.via) == n + 2, 30)
    a = app.session.log[-1]
    assert a["type"] == "guidance" and a["direction"] == "left"
    assert app.errors == []


def test_guidance_onto_a_via_point_is_refused(connect: Any) -> None:
    """Guidance whose points fall at a via-point's time replaced it (eq. 5) with no message; its
    gizmo stayed on screen and moved nothing. It is refused, as a second add there is."""
    c, app = _paused_obstacle_task(connect)
    s = app.session
    times = {round(float(v.s[0]), 6): vid for vid, v in s.via.items()}
    app.frame = 20  # t = 2.02 s: the opening's point at 2 s is within zeta
    grid = s.pred["main"].S[:, 0]
    assert any(abs(grid[20] - tv) < 0.5 * np.min(np.diff(grid)) for tv in times)
    n, log = len(s.via), len(s.log)
    c.click("Guide", "down")
    assert wait_until(lambda: any("guidance down refused" in e for e in app.errors), 20)
    assert app.wait_idle(20) and len(app.session.via) == n and len(app.session.log) == log
    assert "its point at t = 2.02 s would replace via-point 0 (at t = 2 s)" in app.errors[-1]
    # Near a via-point but nearer a reference input: eq. (5) of iKMP replaces that input, not
    # the via-point, and the guidance goes through (it was refused). (Each local model of MiKMP
    # applies eq. (5) among its own points: those without that input would replace it.)
    c.set_gui("Method", "iKMP")
    assert wait_until(lambda: app.session.method == "iKMP", 30) and app.wait_idle(30)
    c.set_gui("Input time", 5.0)
    assert wait_until(lambda: abs(app.g_time.value - 5.0) < 1e-9)
    c.click("Add via-point at this time")
    assert wait_until(lambda: len(app.session.via) == n + 1, 20) and app.wait_idle(20)
    app.frame = 40  # t = 4.04 s; its second point at 5.04 s, 0.04 s from the via-point
    errors = len(app.errors)
    c.click("Guide", "up")
    assert wait_until(lambda: len(app.session.via) == n + 3, 20) and app.wait_idle(20)
    assert len(app.errors) == errors


def test_transport_basket_and_hand_perturbation(connect: Any) -> None:
    c, app = connect()
    c.set_gui("Task", "transport")
    assert wait_until(lambda: app.session.task.name == "transport", 90)
    assert app.wait_idle(90)
    s = app.session
    assert len(s.via) == 6 and {v.track for v in s.via.values()} == {"right", "left"}
    c.click("Transport", "bottom")
    assert wait_until(lambda: any(a.get("which") == "bottom" for a in app.session.log), 60)
    assert app.wait_idle(60)
    pick = s.task.demos_all.bottom["pick"]["right"][:3]
    k = int(np.argmin(np.abs(s.pred["right"].S[:, 0] - s.task.demos_all.times["pick"])))
    assert_allclose(s.pred["right"].mean[k, :3], pick, atol=5e-3)
    left0 = s.pred["left"].mean.copy()
    app.playing = False
    frame = app.frame
    p = s.pred["right"].mean[frame, :3] + np.array([0.0, 0.0, 0.04])
    owner = str(app.client.client_id)
    c.drag("/perturb/right_hand", p, owner, "start")
    c.drag("/perturb/right_hand", p, owner, "end")
    assert wait_until(lambda: abs(app.session.perturbation[2] - 0.04) < 1e-9, 30)
    assert app.wait_idle(30)
    # the left arm's model input is the perturbed right hand: its prediction responds
    assert np.abs(s.pred["left"].mean - left0).max() > 1e-3
    assert set(app.qs) == {"right", "left"}
    # the drawn right-hand path, its charts and the exports are the perturbed one (the scene
    # drew the plan without the perturbation once)
    shown = s.task.world("right", s.shown_mean("right"))
    assert_allclose(shown[frame], p, atol=1e-9)
    seg = np.asarray(app.scene.adapted["right"].points)
    assert_allclose(seg[:, 0], shown[:-1], atol=1e-6)
    right_z = app._plots[("right", 2)].data[2]
    assert_allclose(right_z, s.shown_mean("right")[:, 2], atol=1e-12)
    assert app.errors == [] and "held" not in app.status.content
    # A drag past the limit is held there, and the page says so (it was held silently).
    far = s.pred["right"].mean[frame, :3] + np.array([0.0, 0.0, 1.0])
    c.drag("/perturb/right_hand", far, owner, "start")
    c.drag("/perturb/right_hand", far, owner, "end")
    assert wait_until(lambda: abs(app.session.perturbation[2] - 0.3) < 1e-9, 30)
    assert app.wait_idle(30)
    assert "held 0.3 m from its planned pose at most (dragged 1.00 m)" in app.status.content
    assert app.errors == []
    # diagonally: clipped per axis then rescaled, the norm rounded past 0.3 and was refused
    diag = s.pred["right"].mean[frame, :3] + np.array([0.513, -0.665, -1.5])
    c.drag("/perturb/right_hand", diag, owner, "start")
    c.drag("/perturb/right_hand", diag, owner, "end")
    assert wait_until(lambda: app.session.perturbation[1] < -0.1, 30) and app.wait_idle(30)
    assert_allclose(np.linalg.norm(app.session.perturbation), 0.3, rtol=1e-12)  # at the limit
    assert app.errors == []


def test_export_replay_as_standalone_html(connect: Any) -> None:
    """The export replays the session in the tab: afterwards the pickers and fields show the
    session's method and kh (once those of its last task action, and the next edit of another
    field silently brought the shown kh back)."""
    c, app = connect()
    c.set_gui("Method", "KMP")
    assert wait_until(lambda: app.session.method == "KMP", 30) and app.wait_idle(30)
    c.set_gui("kh", "35")
    assert wait_until(lambda: app.session.params.kh == (35.0,), 30) and app.wait_idle(30)
    i0 = c.count()
    c.click("Export replay as HTML")

    def html_start() -> list:
        return [m for _, m in c.messages[i0:] if m.get("type") == "FileTransferStartDownload"]

    assert wait_until(lambda: bool(html_start()), 120)
    start = html_start()[0]
    assert start["filename"] == "ikmp-writing-replay.html"
    assert wait_until(
        lambda: (
            sum(
                len(m["content"])
                for _, m in c.messages[i0:]
                if m.get("type") == "FileTransferPart"
                and m["transfer_uuid"] == start["transfer_uuid"]
            )
            == start["size_bytes"]
        ),
        60,
    )
    body = b"".join(
        m["content"]
        for _, m in c.messages[i0:]
        if m.get("type") == "FileTransferPart" and m["transfer_uuid"] == start["transfer_uuid"]
    )
    assert body.lstrip().lower().startswith(b"<!doctype html") and len(body) > 100_000
    assert app.wait_idle(30) and app.errors == []
    # The page's camera went into the recording only: sent to the tab as its initial camera,
    # every later rebuild (a task switch) reset the view to the exported task's.
    sent = [m for _, m in c.messages[i0:] if str(m.get("type", "")).startswith("SetCamera")]
    assert not [m for m in sent if m.get("initial")], sent
    assert app.session.method == "KMP" and app.g_method.value == "KMP"
    assert app.session.params.kh == (35.0,) and app.g_kh[0].value == "35"


def test_cli_replay_opens_every_tab_on_the_replay(tmp_path: Path) -> None:
    from app.session import Session
    from app.wsclient import BrowserClient

    s = Session("writing", t=0.0)
    s.apply({"type": "move", "vid": 0, "y": (s.via[0].y + 0.1).tolist()}, t=0.2)
    s.apply({"type": "method", "method": "iKMP"}, t=0.4)
    f = tmp_path / "short.json"
    f.write_text(json.dumps(s.to_json()))
    final = np.asarray(s.to_json()["final"]["main"])
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "app",
            "--port",
            str(port),
            "--replay",
            str(f),
            "--meshes",
            "collision",
            "--sessions-dir",
            str(tmp_path / "sessions"),
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None
        lines = []
        for _ in range(40):  # viser prints its own banner first
            lines.append(proc.stdout.readline())
            if "ikmp-demo: serving" in lines[-1]:
                break
        assert f"serving the writing task at http://127.0.0.1:{port}" in lines[-1], lines
        c = BrowserClient(port)
        _, _, m = c.wait_for(
            lambda m: (
                m.get("type") == "GuiUpdateMessage"
                and "Replay done" in str(m.get("updates", {}).get("_markdown", ""))
            ),
            timeout=90,
        )
        text = m["updates"]["_markdown"]
        err = float(text.rsplit(" ", 1)[-1])
        assert err <= 1e-9, text
        c.close()
    finally:
        proc.terminate()
        proc.wait(timeout=20)
    assert final.shape == (200, 2)


def test_shipped_example_loads_from_the_saved_sessions_list(connect: Any) -> None:
    c, app = connect()
    assert "example-writing.json" in app.g_saved.options
    c.set_gui("Saved sessions", "example-writing.json")
    assert wait_until(lambda: app.g_saved.value == "example-writing.json")
    c.click("Load saved session")
    assert wait_until(lambda: "Session loaded" in app.status.content, 60), app.errors
    doc = parse_session((ROOT / "static" / "example-writing.json").read_bytes())
    assert_allclose(app.session.trajectories()["main"], np.asarray(doc["final"]["main"]), atol=1e-9)


def test_add_and_delete_a_via_point_from_the_page(connect: Any) -> None:
    c, app = connect()
    n = len(app.session.via)
    c.set_gui("Input time", 1.3)
    assert wait_until(lambda: abs(app.g_time.value - 1.3) < 1e-9)
    c.click("Add via-point at this time")
    assert wait_until(lambda: len(app.session.via) == n + 1, 20)
    vid = max(app.session.via)
    assert_allclose(app.session.via[vid].s, [1.3])
    assert wait_until(lambda: any(f"/via/{vid}" == m.get("name") for _, m in c.messages), 10)
    assert wait_until(lambda: any(o.startswith(f"{vid}:") for o in app.g_select.options), 20)
    label = next(o for o in app.g_select.options if o.startswith(f"{vid}:"))
    c.set_gui("Selected", label)
    assert wait_until(lambda: app.g_select.value == label)
    c.click("Delete selected")
    assert wait_until(lambda: vid not in app.session.via, 20)
    assert len(app.session.via) == n and app.errors == []
    # The selection is then none: it moved to another point, which a second click deleted.
    assert app.wait_idle(20) and app.g_select.value == "none"
    c.click("Delete selected")
    assert wait_until(lambda: any("no via-point selected" in e for e in app.errors), 20)
    assert len(app.session.via) == n
    # A selection does not outlive a rebuild: the next letter's point 0 has the same label.
    label0 = next(o for o in app.g_select.options if o.startswith("0:"))
    c.set_gui("Selected", label0)
    assert wait_until(lambda: app.g_select.value == label0)
    c.set_gui("Letter", "A")
    assert wait_until(lambda: app.session.task.label == "A", 30) and app.wait_idle(30)
    assert app.g_select.value == "none"


# ---------------------------------------------------------------------------- audit defects
def _params_actions(app: Any) -> list[dict]:
    return [a for a in app.session.log if a["type"] == "params"]


def test_hyperparameters_typed_keystroke_by_keystroke_apply_what_was_typed(connect: Any) -> None:
    """The page sends every keystroke: partial values ("0" of "0.05") are neither refused into
    the field nor applied; the value typed is applied once, exponents included."""
    c, app = connect()
    n0 = len(_params_actions(app))
    for text in ("", "0", "0.", "0.0", "0.05"):  # lambda 0.05 (was applied as another value)
        c.set_gui("lambda", text)
        time.sleep(0.06)
    for text in ("1", "1e", "1e-", "1e-3"):  # kh 1e-3 (NumberInput dropped the e)
        c.set_gui("kh", text)
        time.sleep(0.06)
    assert wait_until(lambda: app.session.params.lam[0] == 0.05, 20)
    assert app.wait_idle(20)
    assert app.session.params.kh[0] == 1e-3 and app.session.params.lam[0] == 0.05
    assert len(_params_actions(app)) == n0 + 1  # one refit for the whole edit
    assert app.g_lam[0].value == "0.05" and app.g_kh[0].value == "1e-3"  # never written back
    assert app.errors == [] and app.g_params_msg.content == ""
    # "100" typed key by key: one refit, at 100
    for text in ("1", "10", "100"):
        c.set_gui("kh", text)
        time.sleep(0.06)
    assert wait_until(lambda: app.session.params.kh[0] == 100.0, 20) and app.wait_idle(20)
    assert len(_params_actions(app)) == n0 + 2
    # a value left invalid: a message naming the range, the field keeps the text, nothing applied
    c.set_gui("kh", "1e")
    assert wait_until(lambda: "not a number" in app.g_params_msg.content, 20)
    assert "[1e-06, 1e+06]" in app.g_params_msg.content and app.g_kh[0].value == "1e"
    assert app.session.params.kh[0] == 100.0 and len(_params_actions(app)) == n0 + 2
    c.set_gui("kh", "1e2")  # the same value: nothing to refit, the message goes
    assert wait_until(lambda: app.g_params_msg.content == "", 20)
    assert len(_params_actions(app)) == n0 + 2


def _method_flood(doc: dict, n: int) -> bytes:
    """``doc`` with ``n`` method changes appended (a long file to load or replay)."""
    d = json.loads(json.dumps(doc))
    t = d["actions"][-1]["t"]
    for k in range(n):
        d["actions"].append(
            {"t": t + 0.01 * (k + 1), "type": "method", "method": ("KMP", "iKMP")[k % 2]}
        )
    d.pop("final", None)
    return json.dumps(d).encode()


def test_a_long_load_shows_progress_and_stops(connect: Any) -> None:
    c, app = connect()
    before = (app.session, len(app.session.log), app.session.pred["main"].mean.copy())
    i0 = c.count()
    data = _method_flood(app.session.to_json(), 600)
    n = len(json.loads(data)["actions"])
    c.upload("Load session file", "long.json", data)

    def progressed() -> bool:  # "loading k / n" with k > 1, long before the end
        ks = [int(m) for t in c.notifications(i0) for m in re.findall(rf"loading (\d+) / {n}", t)]
        return any(1 < k < n for k in ks)

    assert wait_until(progressed, 10), c.notifications(i0)
    c.click("Add via-point at this time")  # refused while loading, with a message
    assert wait_until(
        lambda: any("not done, the tab is loading" in n for n in c.notifications(i0)), 10
    )
    t0 = time.monotonic()
    c.click("Stop replay")
    assert app.wait_idle(10)
    assert time.monotonic() - t0 < 5.0
    assert "Loading stopped" in app.status.content and "unchanged" in app.status.content
    assert app.session is before[0] and len(app.session.log) == before[1]
    assert_allclose(app.session.pred["main"].mean, before[2], atol=0)
    c.click("Add via-point at this time")  # the tab works
    assert wait_until(lambda: len(app.session.log) == before[1] + 1, 20)


def test_stop_replay_keeps_every_action(connect: Any) -> None:
    """Drags and an add, Replay this session at 1x, Stop: the session is as before (it lost the
    actions not replayed yet and the truncated replay became the session)."""
    c, app = connect()
    for _ in range(3):
        y = app.session.via[1].y.copy()
        _drag_path(
            c,
            app,
            1,
            [np.zeros(3), np.array([0.01, 0.0, 0.0]), np.array([0.02, 0.0, 0.0])],
            pause=0.05,
        )
        assert wait_until(lambda y=y: np.abs(app.session.via[1].y - y).max() > 1e-3, 10)
        assert app.wait_idle(20)
    c.set_gui("Input time", 1.5)
    assert wait_until(lambda: abs(app.g_time.value - 1.5) < 1e-9)
    n_via = len(app.session.via)
    c.click("Add via-point at this time")
    assert wait_until(lambda: len(app.session.via) == n_via + 1, 20) and app.wait_idle(20)
    log0 = [dict(a) for a in app.session.log]
    traj0 = app.session.trajectories()["main"]
    c.set_gui("Replay speed", "1x")
    assert wait_until(lambda: app.g_speed.value == "1x")
    i0 = c.count()
    c.click("Replay this session")
    assert wait_until(
        lambda: any(re.search(rf"replaying [2-9] / {len(log0)}", n) for n in c.notifications(i0)),
        20,
    ), c.notifications(i0)
    c.click("Stop replay")
    assert app.wait_idle(30)
    assert "Replay stopped at action" in app.status.content, app.status.content
    assert "back as it was" in app.status.content
    assert app.session.log == log0
    assert_allclose(app.session.trajectories()["main"], traj0, atol=0)
    assert app.errors == []


def test_pickers_and_fields_show_what_the_session_uses(connect: Any) -> None:
    """A refused method pick, a method picked while a letter is being built, and a task pick
    and a kh typed during a replay: afterwards the pickers and fields show the session's values
    (the page once kept showing ProMP, MiKMP, or a kh the model never used)."""
    c, app = connect()
    letter = next(o for o in app.g_letter.options if not o.startswith("LASA") and o != "G")
    release, posted = _hold_worker(app)
    try:
        c.set_gui("Letter", letter)
        c.set_gui("Method", "KMP")
        assert wait_until(lambda: posted == ["letter", "method"], 30), posted
    finally:
        release.set()
        del app.post
    assert wait_until(lambda: app.session.task.label == letter, 60) and app.wait_idle(60)
    assert app.session.method == "KMP" and app.g_method.value == "KMP"
    c.set_gui("Task", "transport")
    assert wait_until(lambda: app.session.task.name == "transport", 90) and app.wait_idle(90)
    c.set_gui("Method", "ProMP")
    assert wait_until(lambda: any("ProMP" in e for e in app.errors), 30) and app.wait_idle(30)
    assert app.session.method == "KMP" and app.g_method.value == "KMP"
    c.set_gui("Task", "writing")
    assert wait_until(lambda: app.session.task.name == "writing", 60) and app.wait_idle(60)
    n = len(app.session.via)
    taken = [float(v.s[0]) for v in app.session.via.values()]
    free = [k / 10 for k in range(1, 19) if min(abs(k / 10 - x) for x in taken) > 0.05]
    for t in free[:3]:
        c.set_gui("Input time", t)
        assert wait_until(lambda t=t: abs(app.g_time.value - t) < 1e-9)
        c.click("Add via-point at this time")
        assert wait_until(lambda n=n: len(app.session.via) > n, 20), app.errors
        assert app.wait_idle(20)
        n = len(app.session.via)
        time.sleep(0.6)  # recorded 0.6 s apart: the replay at 1x takes that long
    kh = app.session.params.kh
    errors = len(app.errors)
    c.set_gui("Replay speed", "1x")
    assert wait_until(lambda: app.g_speed.value == "1x")
    c.click("Replay this session")
    assert wait_until(lambda: app._long == "replaying", 20)
    c.set_gui("Task", "obstacle")
    c.set_gui("kh", "33")
    assert wait_until(lambda: app._long is None, 60) and app.wait_idle(60)
    new = app.errors[errors:]
    assert any(e.startswith("task: not done, the tab is replaying") for e in new), new
    assert any(e.startswith("hyperparameters: not applied, the tab is replaying") for e in new)
    assert app.session.task.name == "writing" and app.g_task.value == "writing"
    assert app.session.params.kh == kh and app.g_kh[0].value == f"{kh[0]:.6g}"


def test_a_second_via_point_at_the_same_time_is_refused(connect: Any) -> None:
    """Add twice at one time: the second would replace the first (eq. 5), whose gizmo would
    then move nothing; it is refused with a message instead."""
    c, app = connect()
    c.set_gui("Input time", 1.0)
    assert wait_until(lambda: abs(app.g_time.value - 1.0) < 1e-9)
    n = len(app.session.via)
    c.click("Add via-point at this time")
    assert wait_until(lambda: len(app.session.via) == n + 1, 20) and app.wait_idle(20)
    vid = max(app.session.via)
    c.click("Add via-point at this time")
    assert wait_until(lambda: any("already at t = 1 s" in e for e in app.errors), 20), app.errors
    assert app.wait_idle(20) and len(app.session.via) == n + 1
    assert app.errors == [
        f"via-point {vid} is already at t = 1 s: drag it, or delete it first (a second one "
        "there would replace it, eq. 5)"
    ]


def test_a_drag_in_flight_is_not_applied_to_the_next_task(connect: Any) -> None:
    from app.session import Session

    c, app = connect()
    owner = str(app.client.client_id)
    s = app.session
    p = s.task.world("main", s.via[1].y[None])[0]
    c.drag("/via/1", p, owner, "start")
    c.drag("/via/1", p + np.array([0.01, 0.01, 0.0]), owner, "update")
    c.set_gui("Task", "obstacle")  # the drag goes on while the task is being built
    for k in range(5):
        c.drag("/via/1", p + np.array([0.01 + 0.005 * k, 0.01, 0.0]), owner, "update")
        time.sleep(0.05)
    c.drag("/via/1", p + np.array([0.04, 0.01, 0.0]), owner, "end")
    assert wait_until(lambda: app.session.task.name == "obstacle", 60) and app.wait_idle(60)
    time.sleep(0.2)
    assert app.wait_idle(20)
    fresh = Session("obstacle")
    assert_allclose(app.session.via[1].y, fresh.via[1].y, atol=0)  # not at the board's height
    k = max(i for i, a in enumerate(app.session.log) if a["type"] == "task")
    assert not [a for a in app.session.log[k:] if a["type"] == "move"]
    assert app.errors == []


def _hold_worker(app: Any) -> tuple[threading.Event, list[str]]:
    """Keep the tab's worker busy (on a command that waits for the returned event) and record
    what is posted from then on: picks sent meanwhile all wait in its queue, whatever the
    timing of the messages."""
    release, started = threading.Event(), threading.Event()

    def hold() -> None:
        started.set()
        release.wait(60)

    app.post("hold", hold)
    assert started.wait(60), "the worker never took the command"
    posted: list[str] = []
    post = app.post

    def recording(what: str, fn: Any) -> None:
        posted.append(what)
        post(what, fn)

    app.post = recording
    return release, posted


def test_quick_task_and_letter_picks_end_on_the_last(connect: Any) -> None:
    """Picks waiting in the queue coalesce: of three quick picks only the last is built."""
    c, app = connect()
    n0 = len(app.session.log)
    release, posted = _hold_worker(app)
    try:
        for task in ("obstacle", "transport", "writing"):
            c.set_gui("Task", task)
        assert wait_until(lambda: posted.count("task") == 3, 60), posted
    finally:
        release.set()
        del app.post
    assert app.wait_idle(120)
    picked = [a["task"] for a in app.session.log[n0:] if a["type"] == "task"]
    assert picked == ["writing"] and app.session.task.name == "writing", picked
    assert app.g_task.value == "writing"
    letters = [o for o in app.g_letter.options if not o.startswith("LASA") and o != "G"][:3]
    n1 = len(app.session.log)
    release, posted = _hold_worker(app)
    try:
        for letter in letters:
            c.set_gui("Letter", letter)
        assert wait_until(lambda: posted.count("letter") == 3, 60), posted
    finally:
        release.set()
        del app.post
    assert wait_until(lambda: app.session.task.label == letters[-1], 60) and app.wait_idle(60)
    built = [a["letter"] for a in app.session.log[n1:] if a["type"] == "task"]
    assert built == [letters[-1]], built
    assert app.g_letter.value == letters[-1] and app.errors == []


def test_a_replay_file_that_cannot_be_applied_leaves_working_tabs(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """``--replay`` with a well-formed file that cannot be applied (unknown letter), then with
    the file deleted: every tab says so and opens the default task, whose buttons work."""
    import logging

    from app.server import DemoServer
    from app.wsclient import BrowserClient

    bad = json.loads((ROOT / "static" / "example-writing.json").read_text())
    bad["actions"][0]["letter"] = "ZZZ"
    f = tmp_path / "bad.json"
    f.write_text(json.dumps(bad))
    caplog.set_level(logging.WARNING, logger="ikmp.app")
    srv = DemoServer(port=0, replay_file=f, sessions_dir=tmp_path / "s", meshes="collision")
    clients = []
    try:
        for why in ("unknown letter 'ZZZ'", "No such file"):
            before = set(srv.apps)
            c = BrowserClient(srv.port)
            clients.append(c)
            assert wait_until(lambda b=before: bool(set(srv.apps) - b), 30)
            app = srv.apps[(set(srv.apps) - before).pop()]
            assert app.wait_idle(60)
            assert any(why in e for e in app.errors), app.errors
            assert wait_until(lambda w=why, c=c: any(w in n for n in c.notifications()), 10)
            assert (
                app.session.task.name == "writing"
                and "opened the writing task" in app.status.content
            )
            n = len(app.session.via)
            c.click("Add via-point at this time")
            assert wait_until(lambda n=n, a=app: len(a.session.via) == n + 1, 20)
            assert app.wait_idle(20)
            f.unlink(missing_ok=True)  # the second tab finds no file
    finally:
        for c in clients:
            c.close()
        srv.stop()
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR], caplog.text


def test_a_stopped_startup_replay_lists_its_via_points(tmp_path: Path) -> None:
    """``--replay`` stopped early in a tab with no session before: the tab keeps the replayed
    part, and the Selected list holds its via-points (it stayed "none" once)."""
    from app.server import DemoServer
    from app.wsclient import BrowserClient

    f = ROOT / "static" / "example-writing.json"
    srv = DemoServer(port=0, replay_file=f, sessions_dir=tmp_path / "s", meshes="collision")
    c = BrowserClient(srv.port)
    try:
        assert wait_until(lambda: bool(srv.apps), 30)
        app = next(iter(srv.apps.values()))
        assert wait_until(lambda: app._long == "replaying" and app.session is not None, 60)
        assert wait_until(lambda: len(app.session.via) >= 2, 60)  # (its opening points)
        c.click("Stop replay")
        assert wait_until(lambda: app._long is None, 60) and app.wait_idle(60)
        assert "keeps the session up to that action" in app.status.content, app.status.content
        vids = sorted(app.session.via)
        assert app.g_select.options[0] == "none"
        assert vids and [int(o.split(":")[0]) for o in app.g_select.options[1:]] == vids
        assert sorted(app.scene.gizmos) == vids
    finally:
        c.close()
        srv.stop()


def test_saving_never_overwrites_without_being_asked(connect: Any, demo_server: Any) -> None:
    c1, a1 = connect()
    c2, a2 = connect()
    d = demo_server.sessions_dir
    for c in (c1, c2):
        c.set_gui("Session name", "same-name")
    assert wait_until(lambda: a1.g_name.value == a2.g_name.value == "same-name")
    c1.click("Save session")
    assert wait_until((d / "same-name.json").exists) and a1.wait_idle(20)
    first = (d / "same-name.json").read_bytes()
    c2.click("Save session")
    assert wait_until((d / "same-name-2.json").exists) and a2.wait_idle(20)
    assert (d / "same-name.json").read_bytes() == first
    assert "saved as same-name-2.json" in a2.status.content, a2.status.content
    assert "same-name-2.json" in a1.g_saved.options  # every tab's list is refreshed
    # a shipped example's name: saved under a free name, the example stays listed and loads
    c1.set_gui("Session name", "example-writing")
    assert wait_until(lambda: a1.g_name.value == "example-writing")
    c1.click("Save session")
    assert wait_until((d / "example-writing-2.json").exists) and a1.wait_idle(20)
    assert not (d / "example-writing.json").exists()
    assert {"example-writing.json", "example-writing-2.json"} <= set(a1.g_saved.options)
    # asked to: replaced
    c1.set_gui("Session name", "same-name")
    c1.set_gui("Replace a saved session of that name", True)
    assert wait_until(lambda: a1.g_replace.value is True and a1.g_name.value == "same-name")
    n_files = len(list(d.glob("*.json")))
    y = a1.session.via[0].y.copy()
    _drag_path(c1, a1, 0, [np.zeros(3), np.array([0.02, 0.0, 0.0])], pause=0.05)
    assert wait_until(lambda: np.abs(a1.session.via[0].y - y).max() > 1e-3) and a1.wait_idle(20)
    c1.click("Save session")
    assert wait_until(lambda: (d / "same-name.json").read_bytes() != first, 20)
    assert len(list(d.glob("*.json"))) == n_files
    # a saved session with an example's name (put there by hand) does not hide the example
    (d / "example-obstacle.json").write_bytes(first)
    assert "example-obstacle.json (shipped)" in a1._saved_names()
    (d / "example-obstacle.json").unlink()


def test_a_sessions_folder_that_is_a_file_gives_a_message(
    connect: Any, demo_server: Any, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    import logging

    c, app = connect()
    f = tmp_path / "not-a-folder"
    f.write_text("x")
    caplog.set_level(logging.WARNING, logger="ikmp.app")
    old = demo_server.sessions_dir
    demo_server.sessions_dir = f
    try:
        i0 = c.count()
        c.click("Save session")
        assert wait_until(lambda: bool(app.errors), 20) and app.wait_idle(20)
        assert "is a file, not a folder" in app.errors[-1], app.errors
        assert wait_until(
            lambda: any("is a file, not a folder" in n for n in c.notifications(i0)), 10
        )
        assert f.read_text() == "x"
    finally:
        demo_server.sessions_dir = old
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR], caplog.text
    assert "Traceback" not in caplog.text


@pytest.mark.parametrize("far", [1e6, 1e300])
def test_extreme_drags_stay_in_the_workspace(connect: Any, far: float) -> None:
    import warnings

    c, app = connect()
    owner = str(app.client.client_id)
    s = app.session
    lo, hi = app.scene.workspace
    i0 = c.count()
    p0 = s.task.world("main", s.via[1].y[None])[0]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        c.drag("/via/1", p0, owner, "start")
        c.drag("/via/1", (far, far, 0.15), owner, "update")
        c.drag("/via/1", (far, far, 0.15), owner, "end")
        assert wait_until(lambda: any("workspace" in n for n in c.notifications(i0)), 20)
        assert app.wait_idle(20)
        time.sleep(0.2)
    p = s.task.world("main", s.via[1].y[None])[0]
    assert np.all(p >= lo - 1e-9) and np.all(p <= hi + 1e-9), (p, lo, hi)
    assert_allclose(p[:2], hi[:2], atol=1e-9)  # at the edge, toward the drag
    assert np.all(np.isfinite(s.pred["main"].mean))
    _, pts = _adapted_points(c, start=i0)
    assert np.all(np.isfinite(pts)) and np.abs(pts).max() < 10.0
    # the gizmo is put back where the point was applied
    assert_allclose(np.asarray(app.scene.gizmos[1].position), p, atol=1e-6)
    assert not [w for w in caught if issubclass(w.category, RuntimeWarning)], [
        str(w.message) for w in caught
    ]
    assert app.errors == []
    assert hi[0] - lo[0] < 3.0  # a box around the board, not the whole world


def test_guidance_at_the_last_frame_is_applied_at_the_last_valid_time(connect: Any) -> None:
    c, app = _paused_obstacle_task(connect)
    s = app.session
    app.frame = len(s.pred["main"].S) - 1
    n = len(s.via)
    c.click("Guide", "up")
    assert wait_until(lambda: len(app.session.via) == n + 2, 20) and app.wait_idle(20)
    a = app.session.log[-1]
    assert a["type"] == "guidance" and a["at"] == float(s.pred["main"].S[-2, 0]) < s.task.t_end
    assert app.errors == [] and "the last frame" in app.status.content
    assert s.task.describe() and s.task.describe() in s.task.title  # the status line is not blank


def test_guidance_queued_behind_a_switch_to_transport_is_refused_quietly(
    connect: Any, caplog: pytest.LogCaptureFixture
) -> None:
    """A guidance click that waits behind a pick of the transport task (the buttons stay shown
    until the rebuild): a message, no traceback (a KeyError once)."""
    import logging

    c, app = connect()
    c.set_gui("Task", "obstacle")
    assert wait_until(lambda: app.session.task.name == "obstacle", 60) and app.wait_idle(60)
    release, posted = _hold_worker(app)
    try:
        c.set_gui("Task", "transport")
        c.click("Guide", "up")
        assert wait_until(lambda: posted == ["task", "guidance"], 30), posted
    finally:
        release.set()
        del app.post
    with caplog.at_level(logging.ERROR, logger="ikmp.app"):
        assert wait_until(lambda: app.session.task.name == "transport", 90)
        assert app.wait_idle(90)
    assert app.errors == ["guidance is part of the obstacle task"], app.errors
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR]


def test_malformed_gui_values_and_tab_close_are_quiet(
    connect: Any, demo_server: Any, caplog: pytest.LogCaptureFixture
) -> None:
    import logging
    import warnings

    c, app = connect()
    caplog.set_level(logging.WARNING, logger="ikmp.app")
    c.set_gui("Input time", None)  # viser: float(None) -> TypeError in an unawaited task
    c.set_gui("local models (MiKMP)", None)
    c.send("GuiUpdateMessage", uuid=c.gui_uuid("Input time"), updates={"no_such_prop": 1})
    assert wait_until(
        lambda: len([r for r in caplog.records if "malformed" in r.getMessage()]) == 3, 10
    ), caplog.text
    assert "Traceback" not in caplog.text
    n = len(app.session.via)
    c.click("Add via-point at this time")  # the tab works
    assert wait_until(lambda: len(app.session.via) == n + 1, 20) and app.wait_idle(20)
    app.playing = True
    time.sleep(0.3)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        c.close()
        assert wait_until(lambda: app not in demo_server.apps.values(), 10)
        time.sleep(0.5)  # the player ticks at 20 Hz
    assert not [w for w in caught if "closed connection" in str(w.message)], [
        str(w.message) for w in caught
    ]


def test_cli_server_log_stays_clean(tmp_path: Path) -> None:
    """The real server's stderr: a replay file deleted after startup, malformed GUI values and
    a tab closing give messages in the page, never a traceback or a warning in the log."""
    from app.wsclient import BrowserClient

    f = tmp_path / "gone.json"
    f.write_bytes((ROOT / "static" / "example-writing.json").read_bytes())
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    cmd = [sys.executable, "-m", "app", "--port", str(port), "--replay", str(f)]
    cmd += ["--meshes", "collision", "--sessions-dir", str(tmp_path / "s")]
    proc = subprocess.Popen(
        cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        assert proc.stdout is not None
        lines = [proc.stdout.readline()]
        while "ikmp-demo: serving" not in lines[-1] and len(lines) < 40 and lines[-1]:
            lines.append(proc.stdout.readline())  # viser prints its own banner first
        assert "ikmp-demo: serving" in lines[-1], lines
        f.unlink()
        c = BrowserClient(port)

        def body(m: dict) -> str:
            return str(m.get("props", {}).get("body", ""))

        c.wait_for(lambda m: "cannot replay" in body(m) and "No such file" in body(m), 60)
        c.wait_for(lambda m: m.get("name") == "/via/2", timeout=60)  # the default task opened
        c.set_gui("Input time", None)
        c.click("Add via-point at this time")
        c.wait_for(lambda m: m.get("name") == "/via/3", timeout=30)
        c.close()
        time.sleep(1.0)
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=20)
    assert "Traceback" not in err and "Warning:" not in err and "Task exception" not in err, err
    assert "ignored a malformed GuiUpdateMessage" in err  # one line, no traceback


def test_method_notes_for_promp(connect: Any) -> None:
    """With ProMP the hyperparameters were "applied" with no word that ProMP uses none of them,
    and a switch to the transport task turned the method into MiKMP silently."""
    from app.session import METHODS

    assert "ProMP" in METHODS  # (the test extra installs movement_primitives)
    c, app = connect()
    c.set_gui("Method", "ProMP")
    assert wait_until(lambda: app.session.method == "ProMP", 30) and app.wait_idle(30)
    c.set_gui("kh", "35")
    assert wait_until(lambda: app.session.params.kh == (35.0,), 30) and app.wait_idle(30)
    assert wait_until(lambda: "ProMP uses none of them" in app.status.content, 10)
    c.set_gui("Task", "transport")
    assert wait_until(lambda: app.session.task.name == "transport", 90) and app.wait_idle(90)
    assert app.session.method == "MiKMP"
    assert "ProMP takes time input and vector outputs only: this task runs MiKMP" in (
        app.status.content
    )
    assert app.errors == []


def test_uploads_in_other_units_adapt_alike(connect: Any) -> None:
    """Demos recorded 100 times larger (mm, say) adapted 13 times more weakly relative to the
    letter: lambda = 1 multiplies covariances in the data's units. An upload now sets lambda for
    the demos' size, as a recorded change (a replay repeats it)."""
    import io

    from ikmp import datasets

    d = datasets.letter("S", n_demos=4, random_state=4)
    rel = []
    for scale in (1.0, 100.0):
        c, app = connect()
        pairs = zip(d.inputs, d.outputs, strict=True)
        arr = np.stack([np.hstack([s, y * scale + 5 * scale]) for s, y in pairs])
        buf = io.BytesIO()
        np.save(buf, arr)
        c.upload("Upload demos (CSV/NPY/JSON)", "mine.npy", buf.getvalue())
        assert wait_until(lambda a=app: a.session.task.label == "upload", 30)
        assert app.wait_idle(30)
        s = app.session
        assert s.log[-1]["type"] == "params" and "for their size" in app.status.content
        ref, mean = s.task.tracks["main"].ref.mu, s.pred["main"].mean
        rel.append(np.median(np.linalg.norm(mean - ref, axis=1)) / np.max(np.ptp(ref, axis=0)))
        assert app.errors == []
        from app.session import compare_final, parse_session, replay_actions

        doc = parse_session(json.dumps(s.to_json()))
        assert compare_final(doc, replay_actions(doc)) == 0.0
    assert_allclose(rel[1], rel[0], rtol=1e-3)
