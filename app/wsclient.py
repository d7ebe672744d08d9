"""A websocket client that talks to a viser server the way a browser tab does (tests, benchmark).

Client -> server: one binary frame per message, ``msgpack({"type": ClassName, **fields})``.
Server -> client: ``[8 B msgpack size][8 B compressed size][zstd msgpack][padding][buffers]``;
the msgpack holds ``messages`` whose numpy arrays are placeholders into the trailing buffers.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

import msgspec
import numpy as np
import viser
import zstandard
from websockets.sync.client import connect


def decode_frame(raw: bytes) -> list[dict[str, Any]]:
    """The messages of one server frame, arrays restored as numpy arrays."""
    n_comp = int.from_bytes(raw[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(raw[16 : 16 + n_comp])
    doc = msgspec.msgpack.decode(inner)
    buffers = []
    off = 16 + n_comp
    for length in doc.get("binaryBufferLengths", ()):
        off += (8 - off % 8) % 8
        buffers.append(raw[off : off + length])
        off += length

    def restore(v: Any) -> Any:
        if isinstance(v, dict):
            if "__binary_index" in v and "dtype" in v:
                return np.frombuffer(buffers[v["__binary_index"]], dtype=np.dtype(v["dtype"]))
            return {k: restore(x) for k, x in v.items()}
        if isinstance(v, list):
            return [restore(x) for x in v]
        return v

    return [restore(m) for m in doc.get("messages", ())]


class BrowserClient:
    """Connects to ``ws://host:port``, records every server message with its arrival time.

    Attributes
    ----------
    messages : list of (perf_counter time, message dict), in arrival order.
    client_id : the id the server gave this tab (from its first messages), or None.
    """

    def __init__(self, port: int, host: str = "127.0.0.1") -> None:
        self.ws = connect(
            f"ws://{host}:{port}",
            subprotocols=[f"viser-v{viser.__version__}"],  # type: ignore[list-item]
            max_size=None,
            open_timeout=20,
        )
        self.messages: list[tuple[float, dict[str, Any]]] = []
        self._cv = threading.Condition()
        self._closed = False
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        self.send_camera()

    def _read(self) -> None:
        try:
            for raw in self.ws:
                t = time.perf_counter()
                if isinstance(raw, str):
                    continue
                msgs = decode_frame(raw)
                with self._cv:
                    self._keep(t, msgs)
                    self._cv.notify_all()
        except Exception:
            pass
        finally:
            with self._cv:
                self._closed = True
                self._cv.notify_all()

    def _keep(self, t: float, msgs: list[dict[str, Any]]) -> None:
        """Store the messages of one frame received at ``t`` (called holding ``_cv``)."""
        self.messages.extend((t, m) for m in msgs)

    def send(self, type_: str, **fields: Any) -> None:
        self.ws.send(msgspec.msgpack.encode({"type": type_, **fields}))

    def send_camera(self) -> None:
        """The server ignores GUI input until a client has reported a camera."""
        self.send(
            "ViewerCameraMessage",
            wxyz=(1.0, 0.0, 0.0, 0.0),
            position=(1.5, 0.0, 1.0),
            fov=1.0,
            near=0.01,
            far=100.0,
            image_height=720,
            image_width=1280,
            look_at=(0.4, 0.0, 0.2),
            up_direction=(0.0, 0.0, 1.0),
        )

    # ------------------------------------------------------------------ helpers
    def wait_for(
        self, pred: Callable[[dict[str, Any]], bool], timeout: float = 30.0, start: int = 0
    ) -> tuple[int, float, dict[str, Any]]:
        """First message at index >= ``start`` satisfying ``pred``: (index, time, message)."""
        t_end = time.monotonic() + timeout
        i = start
        with self._cv:
            while True:
                while i < len(self.messages):
                    t, m = self.messages[i]
                    if pred(m):
                        return i, t, m
                    i += 1
                left = t_end - time.monotonic()
                if left <= 0 or self._closed:
                    raise TimeoutError("no matching message from the server")
                self._cv.wait(left)

    def count(self) -> int:
        with self._cv:
            return len(self.messages)

    def notifications(self, start: int = 0) -> list[str]:
        """``"title: body"`` of every notification shown since message index ``start``."""
        with self._cv:
            msgs = [m for _, m in self.messages[start:]]
        return [
            f"{m['props'].get('title')}: {m['props'].get('body')}"
            for m in msgs
            if m.get("type") in ("NotificationShowMessage", "NotificationUpdateMessage")
        ]

    def find(self, pred: Callable[[dict[str, Any]], bool]) -> list[dict[str, Any]]:
        with self._cv:
            return [m for _, m in self.messages if pred(m)]

    def gui_uuid(self, label: str, timeout: float = 10.0) -> str:
        """uuid of the latest GUI element with this label (waits for it to arrive)."""

        def is_it(m: dict[str, Any]) -> bool:
            return (
                m.get("type", "").startswith("Gui")
                and isinstance(m.get("props"), dict)
                and m["props"].get("label") == label
            )

        t_end = time.monotonic() + timeout
        while True:
            hits = self.find(is_it)
            if hits:
                return str(hits[-1]["uuid"])
            if time.monotonic() > t_end:
                raise KeyError(f"no GUI element {label!r}")
            time.sleep(0.02)

    def set_gui(self, label: str, value: Any) -> None:
        self.send("GuiUpdateMessage", uuid=self.gui_uuid(label), updates={"value": value})

    def click(self, label: str, value: Any = True) -> None:
        self.set_gui(label, value)

    def drag(
        self, name: str, position: tuple[float, float, float], owner: str, phase: str = "update"
    ) -> None:
        """One drag message for gizmo ``name`` (``phase``: start, update or end)."""
        if phase == "start":
            self.send("TransformControlsDragStartMessage", name=name, owner=owner)
        self.send(
            "TransformControlsUpdateMessage",
            name=name,
            wxyz=(1.0, 0.0, 0.0, 0.0),
            position=tuple(float(x) for x in position),
            owner=owner,
        )
        if phase == "end":
            self.send("TransformControlsDragEndMessage", name=name, owner=owner)

    def upload(self, label: str, filename: str, content: bytes) -> None:
        """Upload a file through the upload button ``label`` (one part)."""
        import uuid

        comp = self.gui_uuid(label)
        tid = uuid.uuid4().hex
        self.send(
            "FileTransferStartUpload",
            source_component_uuid=comp,
            transfer_uuid=tid,
            filename=filename,
            mime_type="application/octet-stream",
            part_count=1 if content else 0,
            size_bytes=len(content),
        )
        if content:
            self.send(
                "FileTransferPart",
                source_component_uuid=comp,
                transfer_uuid=tid,
                part_index=0,
                content=content,
            )

    def close(self) -> None:
        try:
            self.ws.close()
        except Exception:
            pass


def is_points_update(name_suffix: str) -> Callable[[dict[str, Any]], bool]:
    """Predicate: a message that (re)sends the points of a node whose name ends with
    ``name_suffix`` (a new line-segments node, or an update of its points)."""

    def pred(m: dict[str, Any]) -> bool:
        t = m.get("type")
        name = m.get("name", "")
        if not isinstance(name, str) or not name.endswith(name_suffix):
            return False
        if t == "LineSegmentsMessage":
            return True
        if t == "SceneNodeUpdateMessage":
            return "points" in m.get("updates", {})
        return False

    return pred


def wait_until(pred: Callable[[], bool], timeout: float = 30.0) -> bool:
    """Poll ``pred`` every 20 ms until it is true (True) or ``timeout`` seconds pass (False)."""
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if pred():
            return True
        time.sleep(0.02)
    return False


#: Flags for Debian's Chromium run headless as root (tests, screenshot script).
CHROMIUM_FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--enable-unsafe-swiftshader",
]
