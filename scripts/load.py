"""Load and churn test of the demo server with websocket clients acting as browser tabs.

Two modes (both by default), against a :class:`app.server.DemoServer` started in this process:

* **drag**: ``--clients`` tabs on the writing task, each dragging its via-points at ``--rate`` Hz
  for ``--duration`` s (gestures of one second: DragStart, updates, DragEnd; every client its own
  path). Checks: no WARNING or ERROR record in the server's log and no error in any page;
  isolation (every client's last ``/traj/main/adapted`` equals a headless replay of that tab's
  own action log, every recorded move is a position that client sent, the final via-points are
  its last ones); server RSS growth (target < 50 MB). Prints p50 / p99 of the update latency
  (drag message sent -> next ``/adapted`` points received) and the rate each client held.
* **churn**: ``--churn`` tabs connecting and disconnecting (some before their tab is ready, some
  in the middle of a drag), ``--concurrency`` at a time. Checks: no tab, session or IK cache
  left on the server, no ``TabApp`` / ``Session`` object alive, threads back to the baseline
  (viser's bounded thread pool aside), RSS growth (measured after the same churn once as a
  warm-up).

Usage: ``python scripts/load.py [--clients 8] [--rate 20] [--duration 60] [--churn 50]
[--mode drag|churn|both]``. Exit status 0 when every check passes, 1 otherwise.
"""

from __future__ import annotations

import argparse
import gc
import logging
import os
import sys
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from app.wsclient import BrowserClient, is_points_update

RSS_LIMIT_MB = 50.0
_IS_ADAPTED = is_points_update("/main/adapted")


def trimmed_rss_mb() -> float:
    """RSS after a garbage collection and glibc's ``malloc_trim(0)`` (free heap pages go back
    to the system, so what remains is memory still in use, not the allocator's reserve)."""
    gc.collect()
    try:
        import ctypes

        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass
    return rss_mb()


def rss_mb() -> float:
    """Resident set size of this process (MB), from ``/proc/self/status``."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    raise RuntimeError("no VmRSS in /proc/self/status")


class LogCapture(logging.Handler):
    """Collects every WARNING-or-worse record of any logger (the server runs in this process)."""

    def __init__(self) -> None:
        super().__init__(level=logging.WARNING)
        self.records: list[str] = []
        self._lock_ = threading.Lock()

    def emit(self, record: logging.LogRecord) -> None:
        with self._lock_:
            self.records.append(f"{record.levelname} {record.name}: {record.getMessage()}")

    def __enter__(self) -> LogCapture:
        logging.getLogger().addHandler(self)
        return self

    def __exit__(self, *exc: object) -> None:
        logging.getLogger().removeHandler(self)


class LoadClient(BrowserClient):
    """A browser tab that keeps only what a long run needs: GUI element creations (for
    :meth:`gui_uuid`), notifications, and the newest ``/main/adapted`` points with a counter."""

    def __init__(self, port: int, host: str = "127.0.0.1") -> None:
        self.n_adapted = 0
        self.adapted: np.ndarray | None = None  # (N - 1, 2, 3) float32 segments
        self.adapted_t = 0.0
        self.adapted_times: list[float] = []
        self.plot_vias: list[tuple[float, float, np.ndarray]] = []  # (time, last adapted t, ys)
        super().__init__(port, host)

    def _keep(self, t: float, msgs: list[dict[str, Any]]) -> None:
        for m in msgs:
            kind = str(m.get("type", ""))
            if _IS_ADAPTED(m):
                pts = m["props"]["points"] if "props" in m else m["updates"]["points"]
                self.adapted = np.asarray(pts, dtype=np.float32).reshape(-1, 2, 3)
                self.adapted_t = t
                self.adapted_times.append(t)
                self.n_adapted += 1
            elif kind == "GuiUpdateMessage" and "data" in m.get("updates", {}):
                col = np.asarray(m["updates"]["data"][-1], dtype=np.float64)
                vals = col[np.isfinite(col)]
                self.plot_vias.append((t, self.adapted_t, vals))
            elif (kind.startswith("Gui") and "props" in m) or kind.startswith("Notification"):
                self.messages.append((t, m))


def open_tab(srv: Any, timeout: float = 120.0) -> tuple[LoadClient, Any]:
    """Connect a client and return it with its server-side tab once the tab is idle."""
    before = set(srv.apps)
    c = LoadClient(srv.port)
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        new = set(srv.apps) - before
        if new:
            app = srv.apps[min(new)]
            if not app.wait_idle(max(1.0, t_end - time.monotonic())):
                raise TimeoutError("tab never got ready")
            return c, app
        time.sleep(0.02)
    c.close()
    raise TimeoutError("the server did not create a tab")


# ----------------------------------------------------------------------------- drag mode
@dataclass
class ClientResult:
    index: int
    sent: int = 0
    latencies_ms: list[float] = field(default_factory=list)
    elapsed: float = 0.0
    problems: list[str] = field(default_factory=list)
    sent_pos: dict[int, list[np.ndarray]] = field(default_factory=dict)
    start_pos: dict[int, np.ndarray] = field(default_factory=dict)
    sends: list[tuple[int, int, float]] = field(default_factory=list)  # (vid, index, time)
    late: int = 0  # ticks the client itself could not keep
    applied: int = 0
    t_start: float = 0.0


def drive(c: LoadClient, app: Any, index: int, rate: float, duration: float) -> ClientResult:
    """Drag this tab's via-points in one-second gestures at ``rate`` Hz for ``duration`` s.

    Open loop, as a browser: an update is sent every ``1 / rate`` s whatever the server does
    (the server applies the newest position when its worker is free). Client ``index`` follows
    its own Lissajous path. Latencies are matched afterwards (see :func:`match_latencies`).
    """
    res = ClientResult(index)
    s = app.session
    owner = str(app.client.client_id)
    vids = sorted(s.via)
    p0 = {vid: s.task.world("main", s.via[vid].y[None, :])[0].copy() for vid in vids}
    res.start_pos = p0
    per_gesture = max(2, round(rate))
    period = 1.0 / rate
    w1, w2, phi = 0.21 + 0.037 * index, 0.13 + 0.029 * index, 0.7 * index
    amp = 0.01 + 0.003 * index
    t_start = time.perf_counter()
    res.t_start = t_start
    t_next = t_start
    k = 0
    g = 0
    while time.perf_counter() - t_start < duration:
        vid = vids[g % len(vids)]
        g += 1
        for j in range(per_gesture):
            phase = "start" if j == 0 else ("end" if j == per_gesture - 1 else "update")
            d = amp * np.array([np.sin(w1 * k + phi), np.cos(w2 * k + phi), 0.0])
            pos = p0[vid] + d
            k += 1
            t0 = time.perf_counter()
            c.drag(f"/via/{vid}", pos, owner, phase)
            res.sent += 1
            res.sent_pos.setdefault(vid, []).append(pos)
            res.sends.append((vid, len(res.sent_pos[vid]) - 1, t0))
            t_next += period
            pause = t_next - time.perf_counter()
            if pause > 0:
                time.sleep(pause)
            else:
                res.late += 1
                t_next = time.perf_counter()
    res.elapsed = time.perf_counter() - t_start
    return res


def match_latencies(c: LoadClient, app: Any, res: ClientResult) -> None:
    """Drag in -> /adapted out for every position the server applied and showed.

    Each redraw sends the ``/adapted`` points and then the plots, whose via-point series hold
    the via-points' outputs exactly: a plot update carrying a sent position's output identifies
    that position, and the ``/adapted`` update received just before it belongs to the same
    redraw. Latency = its arrival - the position's send time. (viser drops superseded messages
    from its send buffer, so not every redraw reaches the client; those are not counted.)
    """
    s = app.session
    task = s.task
    key: dict[float, tuple[int, int]] = {}
    for vid, ps in res.sent_pos.items():
        for i, p in enumerate(ps):
            for v in task.from_world("main", p, s.via[vid].y):
                key.setdefault(float(v), (vid, i))
    send_t = {(vid, i): t for vid, i, t in res.sends}
    with c._cv:
        plots = [x for x in c.plot_vias if x[0] >= res.t_start]
    last: dict[int, int] = {}
    for _t_plot, t_adapted, vals in plots:
        hits = [key[float(v)] for v in vals if float(v) in key]
        for vid, i in hits:
            if i <= last.get(vid, -1) or t_adapted < send_t[(vid, i)]:
                continue
            last[vid] = i
            res.latencies_ms.append(1e3 * (t_adapted - send_t[(vid, i)]))
    res.applied = len(res.latencies_ms)


def check_isolation(c: LoadClient, app: Any, res: ClientResult) -> None:
    """Append to ``res.problems`` every way this tab's final state is not its own."""
    from app.session import replay_actions

    s = app.session
    task = s.task
    for vid, sent in res.sent_pos.items():
        mine = np.array([task.from_world("main", p, s.via[vid].y) for p in sent])
        # viser reports a DragStart with the gizmo's position before it: at first, the
        # via-point's own initial position (a round trip through world coordinates)
        first = task.from_world("main", res.start_pos[vid], s.via[vid].y)
        mine = np.vstack([first[None, :], mine])
        if not np.array_equal(s.via[vid].y, mine[-1]):
            res.problems.append(f"via-point {vid} is not at this client's last position")
        for a in s.log:
            if a["type"] == "move" and a["vid"] == vid:
                if np.min(np.max(np.abs(mine - np.asarray(a["y"])), axis=1)) > 1e-12:
                    res.problems.append(f"a recorded move of via-point {vid} was never sent")
                    break
    moved = {a["vid"] for a in s.log if a["type"] == "move"}
    if not moved <= set(res.sent_pos):
        res.problems.append(f"moves of via-points {sorted(moved - set(res.sent_pos))} not sent")
    replay = replay_actions({"actions": list(s.log)}).trajectories()["main"]
    world = task.world("main", replay)
    if c.adapted is None:
        res.problems.append("no /adapted points received")
        return
    got = np.concatenate([c.adapted[:, 0], c.adapted[-1:, 1]])
    err = float(np.max(np.abs(got - world)))
    if got.shape != world.shape or err > 1e-5:
        res.problems.append(f"page trajectory differs from the headless replay by {err:.3g} m")
    if app.errors:
        res.problems.append(f"page errors: {app.errors[:3]}")


def run_drag(srv: Any, clients: int, rate: float, duration: float) -> dict[str, Any]:
    """The drag mode (see the module docstring); returns figures and a list of failures."""
    tabs = [open_tab(srv) for _ in range(clients)]
    for _, app in tabs:
        app.playing = True  # as a browser: the robot moves along the trajectory meanwhile
    rss0 = trimmed_rss_mb()
    peak = [rss0]
    done = threading.Event()

    def sample() -> None:
        while not done.wait(0.5):
            peak[0] = max(peak[0], rss_mb())

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    with ThreadPoolExecutor(clients) as ex:
        futs = [ex.submit(drive, c, app, i, rate, duration) for i, (c, app) in enumerate(tabs)]
        results = [f.result() for f in futs]
    for _, app in tabs:
        app.wait_idle(60)
    time.sleep(0.3)  # the last /adapted frames reach the clients
    rss1_raw = rss_mb()
    rss1 = trimmed_rss_mb()
    done.set()
    for (c, app), r in zip(tabs, results, strict=True):
        match_latencies(c, app, r)
        check_isolation(c, app, r)
    lat = np.concatenate([r.latencies_ms for r in results]) if results else np.zeros(0)
    out = {
        "results": results,
        "rss0": rss0,
        "rss1": rss1,
        "rss1_raw": rss1_raw,
        "rss_peak": peak[0],
        "latency": lat,
        "applied": [len(app.drag_times) for _, app in tabs],
        "work_ms": np.concatenate([np.asarray(app.drag_times) for _, app in tabs]),
    }
    for c, _ in tabs:
        c.close()
    return out


# ----------------------------------------------------------------------------- churn mode
def _live(cls: type) -> int:
    return sum(1 for o in gc.get_objects() if type(o) is cls)


def _own_threads() -> list[str]:
    """Names of live threads other than viser's (bounded, reused) callback thread pool."""
    return sorted(
        t.name for t in threading.enumerate() if not t.name.startswith("ThreadPoolExecutor")
    )


def settle(srv: Any, baseline: list[str], timeout: float = 60.0) -> bool:
    """Wait until the server has no tab and the threads are back to ``baseline``."""
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if not srv.apps and not srv._ik and _own_threads() == baseline:
            return True
        time.sleep(0.1)
    return False


def app_of(srv: Any, c: LoadClient) -> Any | None:
    """The server-side tab of client ``c`` (matched by its GUI elements' uuids), or None."""
    try:
        uuid = c.gui_uuid("Save session", timeout=0.0)
    except KeyError:
        return None
    for app in list(srv.apps.values()):
        if app.g_save._impl.uuid == uuid:
            return app
    return None


def churn_one(srv: Any, i: int) -> None:
    """One tab: ``i % 3`` = 0 leaves before the tab is ready, 1 once it is ready, 2 in the
    middle of a drag (DragStart and updates, no DragEnd)."""
    c = LoadClient(srv.port)
    try:
        if i % 3 == 0:
            time.sleep(0.01 * (i % 7))
            return
        t_end = time.monotonic() + 120
        app = None
        while time.monotonic() < t_end:
            app = app_of(srv, c) if app is None else app
            if app is not None and app.ready.is_set() and c.n_adapted > 0:
                break
            time.sleep(0.02)
        if i % 3 == 2 and app is not None:
            owner = str(app.client.client_id)
            p = app.session.task.world("main", app.session.via[0].y[None, :])[0]
            c.drag("/via/0", p, owner, "start")
            for k in range(5):
                c.drag("/via/0", p + 0.002 * (k + 1), owner)
                time.sleep(0.02)
    finally:
        c.close()


def run_churn(srv: Any, n: int, concurrency: int) -> dict[str, Any]:
    """The churn mode (see the module docstring); returns figures."""
    from app.server import TabApp
    from app.session import Session

    # Warm-up: the same churn once (imports, caches, viser's pool threads, and the allocators'
    # per-thread arenas, which fill over many concurrent tabs, more so after other work in the
    # process), then the baseline: the measured cycles must not grow from there.
    with ThreadPoolExecutor(concurrency) as ex:
        list(ex.map(lambda i: churn_one(srv, i), range(n)))
    t_end = time.monotonic() + 60
    while srv.apps or any(n.startswith("ikmp-") for n in _own_threads()):
        if time.monotonic() > t_end:
            raise RuntimeError("the warm-up tab did not go away")
        time.sleep(0.1)
    time.sleep(1.0)
    baseline = _own_threads()
    rss0 = trimmed_rss_mb()
    t0 = time.perf_counter()
    with ThreadPoolExecutor(concurrency) as ex:
        list(ex.map(lambda i: churn_one(srv, i), range(n)))
    elapsed = time.perf_counter() - t0
    ok = settle(srv, baseline)
    t_end = time.monotonic() + 10.0  # a pool thread may still be finishing a callback
    while True:
        gc.collect()
        if (_live(TabApp) == 0 and _live(Session) == 0) or time.monotonic() > t_end:
            break
        time.sleep(0.2)
    return {
        "n": n,
        "elapsed": elapsed,
        "settled": ok,
        "apps": len(srv.apps),
        "ik": len(srv._ik),
        "tabapps_alive": _live(TabApp),
        "sessions_alive": _live(Session),
        "threads_base": baseline,
        "threads_now": _own_threads(),
        "pool_threads": sum(t.name.startswith("ThreadPoolExecutor") for t in threading.enumerate()),
        "rss0": rss0,
        "rss1_raw": rss_mb(),
        "rss1": trimmed_rss_mb(),
    }


# ----------------------------------------------------------------------------- main
def _q(a: np.ndarray, p: float) -> float:
    return float(np.percentile(a, p)) if len(a) else float("nan")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--clients", type=int, default=8, help="dragging tabs (default 8)")
    p.add_argument("--rate", type=float, default=20.0, help="drag updates per second (20)")
    p.add_argument("--duration", type=float, default=60.0, help="seconds of dragging (60)")
    p.add_argument("--churn", type=int, default=50, help="tabs connecting/disconnecting (50)")
    p.add_argument("--concurrency", type=int, default=5, help="churn tabs at a time (5)")
    p.add_argument("--mode", choices=("drag", "churn", "both"), default="both")
    p.add_argument("--rss-limit", type=float, default=RSS_LIMIT_MB, help="MB (default 50)")
    args = p.parse_args(argv)
    from threadpoolctl import threadpool_limits

    threadpool_limits(1)
    from app.server import DemoServer

    failures: list[str] = []
    with LogCapture() as logs, tempfile.TemporaryDirectory() as tmp:
        srv = DemoServer(port=0, meshes="collision", sessions_dir=Path(tmp))
        try:
            if args.mode in ("drag", "both"):
                failures += report_drag(run_drag(srv, args.clients, args.rate, args.duration), args)
            if args.mode in ("churn", "both"):
                failures += report_churn(run_churn(srv, args.churn, args.concurrency), args)
        finally:
            srv.stop()
        n_logged = len(logs.records)
        print(f"server log: {n_logged} WARNING/ERROR records")
        for r in logs.records[:10]:
            print("  " + r.splitlines()[0])
        if n_logged:
            failures.append(f"{n_logged} WARNING/ERROR records in the server log")
    if failures:
        print("FAILED:")
        for f in failures:
            print("  - " + f)
        return 1
    print("all checks passed")
    return 0


def report_drag(r: dict[str, Any], args: argparse.Namespace) -> list[str]:
    fails = []
    res: list[ClientResult] = r["results"]
    lat = r["latency"]
    print(
        f"drag: {len(res)} clients x {args.rate:g} Hz x {args.duration:g} s on the writing task "
        f"(MiKMP, one BLAS thread, {os.cpu_count()} cores)"
    )
    for x in res:
        print(
            f"  client {x.index}: {x.sent} updates sent ({x.sent / max(x.elapsed, 1e-9):.1f} Hz "
            f"held, {x.late} late ticks), {x.applied} new positions applied and shown, "
            f"{'isolated' if not x.problems else 'PROBLEMS: ' + '; '.join(x.problems)}"
        )
        fails += [f"client {x.index}: {p}" for p in x.problems]
    total = sum(x.sent for x in res)
    print(
        f"  updates: {total} sent, {sum(r['applied'])} applied by the workers (newest wins, the "
        f"rest superseded); server work per applied update p50 {_q(r['work_ms'], 50):.2f} ms"
    )
    print(
        f"  latency drag in -> /adapted out: p50 {_q(lat, 50):.1f} ms, p99 {_q(lat, 99):.1f} ms, "
        f"max {_q(lat, 100):.1f} ms ({len(lat)} applied positions)"
    )
    growth = r["rss1"] - r["rss0"]
    print(
        f"  RSS (after gc + malloc_trim): {r['rss0']:.1f} MB after connecting -> "
        f"{r['rss1']:.1f} MB after the run (growth {growth:+.1f} MB; untrimmed "
        f"{r['rss1_raw']:.1f} MB, peak {r['rss_peak']:.1f} MB) [target < {args.rss_limit:g} MB]"
    )
    if growth >= args.rss_limit:
        fails.append(f"RSS grew by {growth:.1f} MB")
    for x in res:
        if x.sent < 0.9 * args.rate * args.duration:
            fails.append(f"client {x.index} held {x.sent / x.elapsed:.1f} Hz, not {args.rate:g}")
    return fails


def report_churn(r: dict[str, Any], args: argparse.Namespace) -> list[str]:
    fails = []
    growth = r["rss1"] - r["rss0"]
    print(
        f"churn: {r['n']} tabs connected and disconnected ({args.concurrency} at a time; a third "
        f"before the tab was ready, a third mid-drag) in {r['elapsed']:.1f} s"
    )
    print(
        f"  left on the server: {r['apps']} tabs, {r['ik']} IK caches; alive: "
        f"{r['tabapps_alive']} TabApp, {r['sessions_alive']} Session objects"
    )
    print(
        f"  threads (viser's pool aside): {len(r['threads_base'])} before, "
        f"{len(r['threads_now'])} after; viser pool threads: {r['pool_threads']} (<= 32)"
    )
    print(
        f"  RSS (after gc + malloc_trim): {r['rss0']:.1f} -> {r['rss1']:.1f} MB (growth "
        f"{growth:+.1f} MB, {growth / max(r['n'], 1) * 1024:.0f} kB per tab; untrimmed "
        f"{r['rss1_raw']:.1f} MB) [target < {args.rss_limit:g} MB]"
    )
    if not r["settled"] or r["apps"] or r["ik"]:
        fails.append(f"leaked tabs: {r['apps']} tabs, {r['ik']} IK caches")
    if r["tabapps_alive"] or r["sessions_alive"]:
        fails.append(f"{r['tabapps_alive']} TabApp / {r['sessions_alive']} Session objects alive")
    if r["threads_now"] != r["threads_base"]:
        extra = sorted(set(r["threads_now"]) - set(r["threads_base"]))
        fails.append(f"threads leaked: {len(r['threads_now']) - len(r['threads_base'])} {extra}")
    if r["pool_threads"] > 32:
        fails.append(f"{r['pool_threads']} pool threads")
    if growth >= args.rss_limit:
        fails.append(f"RSS grew by {growth:.1f} MB")
    return fails


if __name__ == "__main__":
    raise SystemExit(main())
