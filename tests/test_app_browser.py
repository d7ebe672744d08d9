"""The demo in a real browser: Debian's Chromium (software WebGL) driven by Playwright.

Kept few: software rendering is slow. Skipped only when Chromium is absent and CI is unset.
"""

from __future__ import annotations

import io
import time
from typing import Any

import numpy as np
import pytest

#: Screen position of a world point (viser world: z up), through the page's three.js camera.
PROJECT = """([x, y, z]) => {
  const m = window.__viserMutable, cam = m.camera, root = m.nodeRefFromName[''];
  cam.updateMatrixWorld(); root.updateMatrixWorld();
  const e = root.matrixWorld.elements, v = cam.matrixWorldInverse.elements;
  const p = cam.projectionMatrix.elements;
  const w = [0, 1, 2].map(i => e[i] * x + e[4 + i] * y + e[8 + i] * z + e[12 + i]);
  const c = [0, 1, 2].map(i => v[i] * w[0] + v[4 + i] * w[1] + v[8 + i] * w[2] + v[12 + i]);
  const h = [0, 1, 3].map(i => p[i] * c[0] + p[4 + i] * c[1] + p[8 + i] * c[2] + p[12 + i]);
  const r = m.canvas.getBoundingClientRect();
  return [r.left + (h[0] / h[2] + 1) / 2 * r.width, r.top + (1 - h[1] / h[2]) / 2 * r.height];
}"""

READY = """() => {
  const m = window.__viserMutable;
  if (!m || document.body.innerText.includes('Connecting')) return false;
  const names = Object.keys(m.nodeRefFromName);
  return names.includes('/traj/main/adapted') && names.includes('/via/1')
    && names.some(n => n.startsWith('/robots/main/') && n.includes('panda_link7'));
}"""


@pytest.fixture(scope="module")
def page(chromium: Any, demo_server: Any) -> Any:
    before = set(demo_server.apps)
    pg = chromium.new_page()
    pg.goto(f"http://127.0.0.1:{demo_server.port}")
    pg.wait_for_function(READY, timeout=120_000)
    new = set(demo_server.apps) - before
    assert len(new) == 1
    app = demo_server.apps[new.pop()]
    assert app.wait_idle(60)
    app.playing = False  # a still robot: fewer frames to render in software
    pg.app = app  # type: ignore[attr-defined]
    yield pg
    pg.close()


def test_page_loads_with_the_robot(page: Any) -> None:
    info = page.evaluate(
        """() => {
          const r = window.__viserMutable.nodeRefFromName;
          const meshes = Object.keys(r).filter(n => n.startsWith('/robots/main/'))
            .map(n => r[n]).filter(o => o && o.children && o.children.some(c => c.isMesh));
          let tris = 0;
          window.__viserMutable.scene.traverse(o => {
            if (o.isMesh && o.geometry && o.geometry.index) tris += o.geometry.index.count / 3;
          });
          return {meshNodes: meshes.length, triangles: tris, title: document.title};
        }"""
    )
    assert info["meshNodes"] >= 5 and info["triangles"] > 1000, info
    assert "Error" not in page.app.status.content


def test_screenshot_is_not_blank(page: Any) -> None:
    from PIL import Image

    # software rendering may need a few seconds for the first full frame
    t_end = time.monotonic() + 40
    while True:
        png = page.screenshot()
        img = np.asarray(Image.open(io.BytesIO(png)).convert("L"), dtype=np.float64)
        canvas = img[:, : int(img.shape[1] * 0.65)]  # the 3-D view, left of the control panel
        std, dark = float(canvas.std()), float(np.mean(canvas < 200))
        if (std > 10.0 and dark > 0.02) or time.monotonic() > t_end:
            break
        time.sleep(2.0)
    assert std > 10.0, (std, dark)
    assert dark > 0.02, (std, dark)  # robot, board and trajectories drawn


CHARTS = """() => {
  const reg = (window.__viserTestpoints || {}).uplots || {};
  return Object.values(reg).map(({chart}) => ({
    title: chart.root.querySelector('.u-title')?.textContent || '',
    min: chart.scales.y?.min, max: chart.scales.y?.max,
    n: chart.data[0].length, mean: Array.from(chart.data[2]).slice(0, 3),
  }));
}"""


def test_every_chart_has_a_finite_y_range_around_its_data(page: Any) -> None:
    """The uPlot charts (x and y of the letter): a finite y range holding the adapted mean. The
    via-point series is NaN but at its points, and uPlot's own range came out NaN from it:
    the charts were blank."""
    page.evaluate("() => document.querySelectorAll('.u-wrap').forEach(e => e.scrollIntoView())")
    page.wait_for_function(
        "() => Object.keys((window.__viserTestpoints||{}).uplots||{}).length >= 2", timeout=60_000
    )
    charts = page.evaluate(CHARTS)
    assert {c["title"] for c in charts} >= {"x", "y"}, charts
    mean = page.app.session.pred["main"].mean
    for c in charts:
        d = "xy".index(c["title"])
        assert np.isfinite(c["min"]) and np.isfinite(c["max"]) and c["min"] < c["max"], c
        assert c["min"] <= mean[:, d].min() and mean[:, d].max() <= c["max"], c
        assert c["n"] == len(mean)


def test_a_mouse_drag_on_a_gizmo_changes_the_trajectory(page: Any) -> None:
    app = page.app
    s = app.session
    v = s.via[1]
    y0 = v.y.copy()
    mean0 = s.pred["main"].mean.copy()
    p = s.task.world("main", v.y[None, :])[0]
    moved = False
    # grab the gizmo's in-plane arrows a little off its centre, drag 40 px with the real mouse
    for off in ([0.04, 0.0, 0.0], [0.0, 0.04, 0.0], [0.05, 0.0, 0.0], [0.0, 0.05, 0.0]):
        x, y = page.evaluate(PROJECT, [float(a) for a in p + np.array(off)])
        page.mouse.move(x, y)
        page.mouse.down()
        for k in range(1, 11):
            page.mouse.move(x + 4 * k, y + 3 * k)
            time.sleep(0.05)
        page.mouse.up()
        t_end = time.monotonic() + 10
        while time.monotonic() < t_end and not moved:
            moved = bool(np.abs(s.via[1].y - y0).max() > 1e-3)
            time.sleep(0.05)
        if moved:
            break
    assert moved, "no mouse drag moved the gizmo"
    assert app.wait_idle(30)
    assert np.abs(s.pred["main"].mean - mean0).max() > 1e-3
    assert any(a["type"] == "move" and a["vid"] == 1 for a in s.log)
    assert app.errors == []


#: The text input of the GUI field labelled ``label`` (scrolled into view), or null.
FIELD = """(label) => {
  const labels = Array.from(document.querySelectorAll('label'))
    .filter(e => e.textContent.trim() === label);
  for (const l of labels) {
    let n = l;
    while (n && !n.querySelector('input')) n = n.parentElement;
    const i = n && n.querySelector('input');
    if (i && i.getBoundingClientRect().height > 0) { i.scrollIntoView(); return i; }
  }
  return null;
}"""


def test_hyperparameters_typed_in_the_page_are_applied_as_typed(page: Any) -> None:
    """Real keystrokes (the page sends each one): lambda 0.05 and kh 1e-6 were applied as other
    values, every partial value refitting or being reset into the field."""
    app = page.app
    page.wait_for_function(f"() => ({FIELD})('kh') !== null", timeout=60_000)
    for label, typed, value in (("lambda", "0.05", 0.05), ("kh", "1e-6", 1e-6)):
        n0 = len(app.session.log)
        field = page.evaluate_handle(FIELD, label)
        field.click()
        page.keyboard.press("Control+A")
        page.keyboard.press("Delete")
        page.keyboard.type(typed, delay=100)
        t_end = time.monotonic() + 20
        params = app.session.params
        while time.monotonic() < t_end:
            params = app.session.params
            if (params.lam[0] if label == "lambda" else params.kh[0]) == value:
                break
            time.sleep(0.05)
        assert app.wait_idle(30)
        params = app.session.params
        assert (params.lam[0] if label == "lambda" else params.kh[0]) == value, params
        assert page.evaluate_handle(FIELD, label).evaluate("e => e.value") == typed
        refits = [a for a in app.session.log[n0:] if a["type"] == "params"]
        assert len(refits) == 1, refits  # none for the partial values
    assert app.session.params.lam[0] == 0.05 and app.errors == []


def test_exported_replay_plays_without_a_server(chromium: Any, connect: Any, tmp_path: Any) -> None:
    """A session that changes task (its replay draws two scenes) exported as HTML: the page
    plays without a server, on the task's view, and keeps playing after it loops."""
    c, app = connect()
    c.set_gui("Task", "obstacle")
    t_end = time.monotonic() + 90
    while app.session.task.name != "obstacle" and time.monotonic() < t_end:
        time.sleep(0.1)
    assert app.wait_idle(90) and app.session.task.name == "obstacle"
    i0 = c.count()
    c.click("Export replay as HTML")
    t_end = time.monotonic() + 120
    body = b""
    while time.monotonic() < t_end:
        msgs = [m for _, m in c.messages[i0:]]
        start = [m for m in msgs if m.get("type") == "FileTransferStartDownload"]
        if start:
            parts = [
                m
                for m in msgs
                if m.get("type") == "FileTransferPart"
                and m["transfer_uuid"] == start[0]["transfer_uuid"]
            ]
            body = b"".join(p["content"] for p in sorted(parts, key=lambda p: p["part_index"]))
            if len(body) == start[0]["size_bytes"]:
                break
        time.sleep(0.2)
    assert body, "no HTML export arrived"
    assert app.errors == []
    assert app.wait_idle(60) and app.scene.root == ""  # the live tab's names are plain again
    f = tmp_path / "replay.html"
    f.write_bytes(body)
    c.close()  # the page below talks to no server
    pg = chromium.new_page()
    try:
        pg.goto(f.as_uri())
        pg.wait_for_function(
            """() => { const r = window.__viserMutable && window.__viserMutable.nodeRefFromName;
                 return r && Object.keys(r).some(n => n.endsWith('/traj/main/adapted') && r[n])
                   && Object.keys(r).some(n => n.includes('/robots/main/') && r[n]); }""",
            timeout=120_000,
        )
        # The robot's hand and the cursor play on past the end of the recording (it loops):
        # the nodes the recording removed and added again at one time once vanished there.
        # it opens on the task's view (CAMERAS), not viser's default far one (3, 3, 3)
        cam = pg.evaluate("() => window.__viserMutable.camera.position.toArray()")
        assert float(np.linalg.norm(cam)) < 2.0, cam
        seen = []
        for _ in range(8):
            seen.append(pg.evaluate(HAND_AND_CURSOR))
            time.sleep(2.0)
        assert all(p is not None for p in seen), seen
        assert len({tuple(p[1]) for p in seen}) >= 4, seen  # the cursor moves
    finally:
        pg.close()


HAND_AND_CURSOR = """() => {
  const r = window.__viserMutable.nodeRefFromName;
  const live = s => Object.keys(r).find(k => k.endsWith(s) && r[k]);  // (the last scene's)
  const o = r[live('panda_hand_tcp')], c = r[live('/traj/cursor')];
  if (!o || !c) return null;
  o.updateWorldMatrix(true, false);
  const e = o.matrixWorld.elements;
  return [[e[12], e[13], e[14]], c.position.toArray()].map(v => v.map(x => +x.toFixed(3)));
}"""


def test_arrow_keys_guide_the_obstacle_task_and_the_console_stays_clean(
    chromium: Any, demo_server: Any
) -> None:
    """The arrow keys press the guidance buttons (a handler the page installs from an image's
    onload; its failing image once logged a console error on every load)."""
    errors: list[str] = []
    before = set(demo_server.apps)
    pg = chromium.new_page()
    pg.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    pg.on("pageerror", lambda e: errors.append(str(e)))
    try:
        pg.goto(f"http://127.0.0.1:{demo_server.port}")
        pg.wait_for_function(READY, timeout=120_000)
        app = demo_server.apps[(set(demo_server.apps) - before).pop()]
        assert app.wait_idle(60)
        app.post("task", lambda: app._open_task("obstacle", None))
        pg.wait_for_function(
            "() => Object.keys(window.__viserMutable.nodeRefFromName)"
            ".some(n => n.startsWith('/task/obstacles/'))",
            timeout=120_000,
        )
        assert app.wait_idle(60) and app.session.task.name == "obstacle"
        pg.wait_for_function("() => window.__ikmpKeys === 1", timeout=30_000)
        n = len(app.session.via)
        pg.mouse.click(300, 400)  # the 3-D view has the focus
        pg.keyboard.press("ArrowUp")
        t_end = time.monotonic() + 30
        while len(app.session.via) < n + 2 and time.monotonic() < t_end:
            time.sleep(0.1)
        assert len(app.session.via) == n + 2
        assert app.session.log[-1]["direction"] == "up"
    finally:
        pg.close()
    assert errors == [], errors
