"""Scene writing for one browser tab: demonstrations, reference band, adapted trajectory, via-point
gizmos, task props and the Panda robots.

Node names: ``/traj/demos`` (all demonstrations batched in one line-segments node),
``/traj/<track>/reference``, ``/traj/<track>/band``, ``/traj/<track>/adapted`` (the adapted mean),
``/via/<id>`` (one transform gizmo per desired point), ``/robots/<arm>`` (URDF), ``/task/...``.
Everything is written to the client's own scene (``client.scene``), so tabs never share nodes.
"""

from __future__ import annotations

import functools
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from . import tasks as T
from .session import Session
from .tasks import WORKSPACE_MARGIN, workspace_box  # noqa: F401 (re-exported)

FloatArray = NDArray[np.float64]

DEMO_COLOR = (150, 150, 150)
REF_COLOR = (70, 110, 200)
BAND_COLOR = (120, 160, 235)
ADAPTED_COLOR = (220, 40, 40)
LEFT_COLOR = (230, 130, 20)
HIT_COLOR = (255, 0, 0)
OBSTACLE_COLOR = (90, 90, 90)

#: Initial camera (position, look-at) per task, world frame, metres.
CAMERAS = {
    "writing": ((0.6, -0.44, 0.56), (0.47, 0.04, 0.14)),
    "obstacle": ((1.15, 0.3, 0.62), (0.5, 0.0, 0.38)),
    "transport": ((1.6, -0.5, 1.0), (0.35, 0.0, 0.25)),
}

#: yourdfpy models are shared by every tab; ``update_cfg`` mutates them, hence the lock.
URDF_LOCK = threading.Lock()

#: Scene coordinates are clipped to this many metres before the float32 cast (a point can only be
#: that far out when a loaded session put it there; the readout then flags its via-point).
SCENE_LIMIT = 1e4


@functools.cache
def load_urdf(kind: str = "visual") -> Any:
    """The Panda URDF (yourdfpy) with ``kind`` meshes ("visual" or "collision"), loaded once."""
    import yourdfpy

    import robots

    arm = robots.Panda()
    root: Path = arm.mesh_root

    def handler(fname: str) -> str:
        if fname.startswith("package://"):
            return str(root / fname[len("package://") :])
        return fname

    visual = kind == "visual"
    return yourdfpy.URDF.load(
        str(arm.urdf_path),
        build_scene_graph=visual,
        build_collision_scene_graph=not visual,
        load_meshes=visual,
        load_collision_meshes=not visual,
        filename_handler=handler,
    )


def _scene32(P: FloatArray) -> NDArray[np.float32]:
    """``P`` as float32 scene coordinates, clipped to :data:`SCENE_LIMIT` (no overflow to inf)."""
    P = np.asarray(P, dtype=np.float64)
    return np.clip(P, -SCENE_LIMIT, SCENE_LIMIT).astype(np.float32)


def segments(P: FloatArray) -> FloatArray:
    """Line segments ``(Q-1, 2, 3)`` joining consecutive points of ``P`` ``(Q, 3)``."""
    P = _scene32(P)
    return np.stack([P[:-1], P[1:]], axis=1)


def band_strip(
    P: FloatArray, std_world: FloatArray, k: float = 2.0
) -> tuple[NDArray[np.float32], NDArray[np.uint32]]:
    """A ribbon mesh of the +-k sigma band around the polyline ``P`` ``(Q, 3)``.

    The ribbon's width direction is in the curve's plane (normal to the tangent and to the
    direction of least spread of the curve); its half-width is ``k`` times the standard deviation
    along that direction (diagonal ``std_world`` ``(Q, 3)``, metres).
    """
    Q = len(P)
    P = np.clip(np.asarray(P, dtype=np.float64), -SCENE_LIMIT, SCENE_LIMIT)
    std_world = np.clip(np.asarray(std_world, dtype=np.float64), 0.0, SCENE_LIMIT)
    tang = np.gradient(P, axis=0)
    c = P - P.mean(axis=0)
    _, _, vt = np.linalg.svd(c, full_matrices=False)
    normal = vt[-1]
    w = np.cross(tang, normal)
    nrm = np.linalg.norm(w, axis=1, keepdims=True)
    w = np.where(nrm > 1e-12, w / np.maximum(nrm, 1e-12), 0.0)
    half = k * np.sqrt(np.sum((w * std_world) ** 2, axis=1, keepdims=True))
    verts = np.concatenate([P + half * w, P - half * w]).astype(np.float32)
    i = np.arange(Q - 1, dtype=np.uint32)
    faces = np.concatenate(
        [np.stack([i, i + 1, i + Q], axis=1), np.stack([i + 1, i + Q + 1, i + Q], axis=1)]
    ).astype(np.uint32)
    return verts, faces


class RobotView:
    """One Panda drawn with viser's ``ViserUrdf`` under ``<root>/robots/<name>``."""

    def __init__(
        self, client: Any, name: str, base: FloatArray, meshes: str, root: str = ""
    ) -> None:
        from viser.extras import ViserUrdf

        self.name = name
        self.root = client.scene.add_frame(
            f"{root}/robots/{name}", position=tuple(base[:3]), show_axes=False
        )
        urdf = load_urdf(meshes)
        with URDF_LOCK:
            self.urdf = ViserUrdf(
                client,
                urdf,
                root_node_name=f"{root}/robots/{name}",
                load_meshes=meshes == "visual",
                load_collision_meshes=meshes == "collision",
                collision_mesh_color_override=(0.85, 0.85, 0.9),
            )
        self.last: FloatArray | None = None

    def show(self, cfg: FloatArray) -> None:
        """Set the URDF joints (8,) (skipped when unchanged)."""
        if self.last is not None and np.array_equal(self.last, cfg):
            return
        with URDF_LOCK:
            self.urdf.update_cfg(cfg)
        self.last = cfg.copy()


class SceneView:
    """The scene of one tab for the session's current task.

    Parameters
    ----------
    client : viser ClientHandle.
    meshes : "visual" (full Panda meshes) or "collision" (light meshes).
    on_drag : called as ``on_drag(vid, position (3,), phase, gizmo handle)`` on viser's event
        loop, in the order of the messages, when a via-point gizmo moves (it must not block).
    on_perturb : called as ``on_perturb(position (3,), phase)`` for the transport hand gizmo.

    Attributes
    ----------
    workspace : ``(lo, hi)`` world box of :func:`workspace_box` for the current task.
    """

    def __init__(
        self,
        client: Any,
        meshes: str = "visual",
        on_drag: Callable[[int, FloatArray, str, Any], None] | None = None,
        on_perturb: Callable[[FloatArray, str], None] | None = None,
    ) -> None:
        self.client = client
        self.meshes = meshes
        self.on_drag = on_drag
        self.on_perturb = on_perturb
        self.adapted: dict[str, Any] = {}
        self.bands: dict[str, Any] = {}
        self.gizmos: dict[int, Any] = {}
        self.robots: dict[str, RobotView] = {}
        self.obstacles: list[Any] = []
        self.cursor: Any = None
        self.hand: Any = None
        self.task_name = ""
        self.hand_active = False  # the user is dragging the hand gizmo: do not move it
        self._nodes: list[Any] = []
        self.workspace = (np.full(3, -SCENE_LIMIT), np.full(3, SCENE_LIMIT))
        #: Prefix of every node name ("" in a live tab). A recorded replay that changes task
        #: draws each scene after the first under a new root: viser's player lost the nodes
        #: removed and added again under one name at one recorded time (see
        #: ``TabApp._export_html``).
        self.root = ""

    def clamp(self, p: FloatArray) -> tuple[FloatArray, bool]:
        """``p`` (3,) held inside :attr:`workspace`, and whether it had to be moved."""
        lo, hi = self.workspace
        p = np.asarray(p, dtype=np.float64)
        q = np.clip(p, lo, hi)  # finite: the caller refuses NaN and inf first
        return q, not np.array_equal(q, p)

    # ------------------------------------------------------------------ build
    def clear(self) -> None:
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # children go with their parents: double removes
            self._clear()

    def _clear(self) -> None:
        for h in [
            *self._nodes,
            *self.gizmos.values(),
            *self.adapted.values(),
            *self.bands.values(),
        ]:
            try:
                h.remove()
            except Exception:  # already gone with the client
                pass
        for r in self.robots.values():
            try:
                r.urdf.remove()
                r.root.remove()
            except Exception:
                pass
        self._nodes, self.gizmos, self.adapted, self.bands = [], {}, {}, {}
        self.robots, self.obstacles, self.cursor, self.hand = {}, [], None, None

    def build(self, session: Session, progress: Callable[[str], None] | None = None) -> None:
        """Draw everything for the session's task (replaces what was there)."""
        say = progress or (lambda _m: None)
        sc = self.client.scene
        task = session.task
        self.clear()
        self.task_name = task.name
        self.workspace = workspace_box(task)
        sc.set_up_direction("+z")
        cam = CAMERAS.get(task.name)
        if cam is not None:
            self.client.camera.position = cam[0]
            self.client.camera.look_at = cam[1]
        self._nodes.append(
            sc.add_grid(f"{self.root}/task/floor", width=2.0, height=2.0, plane="xy")
        )
        if isinstance(task, T.WritingTask):
            self._nodes.append(
                sc.add_box(
                    f"{self.root}/task/board",
                    color=(245, 245, 240),
                    dimensions=(0.42, 0.42, 0.01),
                    position=tuple(T.BOARD_CENTER - np.array([0, 0, 0.006])),
                )
            )
        elif isinstance(task, T.ObstacleTask):
            for i, (c, r) in enumerate(task.obstacles):
                h = sc.add_icosphere(
                    f"{self.root}/task/obstacles/{i}",
                    radius=r,
                    color=OBSTACLE_COLOR,
                    position=tuple(c),
                )
                self.obstacles.append(h)
                self._nodes.append(h)
        elif isinstance(task, T.TransportTask):
            for which, ev in task.baskets().items():
                col = (160, 110, 60) if which == "top" else (60, 120, 160)
                for key, c in ev.items():
                    self._nodes.append(
                        sc.add_box(
                            f"{self.root}/task/{which}_{key}",
                            color=col,
                            dimensions=(0.2, 0.3, 0.01),
                            position=tuple(c - np.array([0, 0, 0.05])),
                            wxyz=(1.0, 0.0, 0.0, 0.0),
                        )
                    )
        # demonstrations: one batched node
        segs = [segments(P) for P in task.demo_lines()]
        self._nodes.append(
            sc.add_line_segments(
                f"{self.root}/traj/demos", np.concatenate(segs), DEMO_COLOR, thickness=0.0015
            )
        )
        for name, tr in task.tracks.items():
            if tr.is_pose:
                ref_y = tr.pose_model.reference_poses()[1]
            else:
                ref_y = np.asarray(tr.ref.mu)
            self._nodes.append(
                sc.add_line_segments(
                    f"{self.root}/traj/{name}/reference",
                    segments(task.world(name, ref_y)),
                    REF_COLOR,
                    thickness=0.003,
                )
            )
        self.cursor = sc.add_icosphere(
            f"{self.root}/traj/cursor", radius=0.012, color=(20, 160, 60)
        )
        self._nodes.append(self.cursor)
        self.update_model(session)
        # robots last (the slow part)
        say("loading the Panda meshes")
        import robots

        if isinstance(task, T.TransportTask):
            for arm, base in (("right", robots.RIGHT_BASE), ("left", robots.LEFT_BASE)):
                self.robots[arm] = RobotView(self.client, arm, base[:3, 3], self.meshes, self.root)
            self.hand = sc.add_transform_controls(
                f"{self.root}/perturb/right_hand",
                scale=0.12,
                disable_rotations=True,
                depth_test=False,
            )
            if self.on_perturb is not None:
                cb = self.on_perturb

                @self.hand.on_update
                async def _(event: Any) -> None:
                    if event.phase == "start":
                        self.hand_active = True
                    elif event.phase == "end":
                        self.hand_active = False
                    cb(np.array(event.target.position, dtype=np.float64), event.phase)

            self._nodes.append(self.hand)
        else:
            self.robots["main"] = RobotView(
                self.client, "main", np.zeros(3), self.meshes, self.root
            )

    # ------------------------------------------------------------------ updates
    def _world_std(self, session: Session, name: str, std: FloatArray) -> FloatArray:
        task = session.task
        if isinstance(task, T.WritingTask):
            return np.abs(std[:, :2] * task._scale) @ np.abs(T.BOARD_AXES)
        return std[:, :3]

    def update_model(self, session: Session, vids: list[int] | None = None) -> None:
        """Redraw adapted means and bands, and sync gizmos with the session's desired points."""
        sc = self.client.scene
        task = session.task
        with self.client.atomic(), np.errstate(all="ignore"):
            for name, p in session.pred.items():
                P = task.world(name, session.shown_mean(name))  # (the hand's perturbation too)
                col = LEFT_COLOR if name == "left" else ADAPTED_COLOR
                self.adapted[name] = sc.add_line_segments(
                    f"{self.root}/traj/{name}/adapted", segments(P), col, thickness=0.006
                )
                verts, faces = band_strip(P, self._world_std(session, name, p.std))
                self.bands[name] = sc.add_mesh_simple(
                    f"{self.root}/traj/{name}/band",
                    verts,
                    faces,
                    color=BAND_COLOR,
                    opacity=0.35,
                    side="double",
                )
            # gizmos
            for vid in [v for v in self.gizmos if v not in session.via]:
                self.gizmos.pop(vid).remove()
            for vid, v in session.via.items():
                pos = tuple(float(x) for x in self.clamp(task.world(v.track, v.y[None, :])[0])[0])
                if vid in self.gizmos:
                    self.gizmos[vid].position = pos
                    continue
                g = sc.add_transform_controls(
                    f"{self.root}/via/{vid}",
                    scale=0.07,
                    disable_rotations=True,
                    active_axes=task.gizmo_axes,
                    depth_test=False,
                    position=pos,
                )
                if self.on_drag is not None:
                    self._bind(g, vid)
                self.gizmos[vid] = g

    def _bind(self, g: Any, vid: int) -> None:
        cb = self.on_drag
        assert cb is not None

        @g.on_update
        async def _(event: Any) -> None:  # in message order, on the event loop: only records
            cb(vid, np.array(event.target.position, dtype=np.float64), event.phase, g)

    def update_means(self, session: Session, moved: list[int] | None = None) -> None:
        """Fast path of a drag: new points of the adapted means (and the other gizmos' poses)."""
        task = session.task
        with self.client.atomic(), np.errstate(all="ignore"):
            for name in session.pred:
                h = self.adapted.get(name)
                if h is not None:
                    h.points = segments(task.world(name, session.shown_mean(name)))

    def show_frame(self, session: Session, k: int, qs: dict[str, FloatArray] | None) -> None:
        """Robot(s) and cursor at frame ``k`` of the adapted trajectory."""
        import robots

        p = session.pred.get("right" if "right" in session.pred else "main")
        if p is None:
            return
        k = int(np.clip(k, 0, len(p.mean) - 1))
        name = "right" if "right" in session.pred else "main"
        pos = session.task.world(name, session.shown_mean(name)[k : k + 1])[0]
        with self.client.atomic():
            if self.cursor is not None:
                self.cursor.position = tuple(pos)
            if self.hand is not None and not self.hand_active:
                self.hand.position = tuple(pos)
            if isinstance(session.task, T.ObstacleTask):
                hit = session.task.collisions(pos[None, :])[0]
                for i, (c, r) in enumerate(session.task.obstacles):
                    inside = np.linalg.norm(pos - c) < r + 0.02
                    self.obstacles[i].color = HIT_COLOR if (hit and inside) else OBSTACLE_COLOR
            if qs:
                arm = robots.Panda
                for name_, rv in self.robots.items():
                    q = qs.get(name_)
                    if q is not None and len(q):
                        rv.show(_urdf_cfg(arm, q[min(k, len(q) - 1)]))


def _urdf_cfg(_arm: Any, q: FloatArray) -> FloatArray:
    """The URDF's 8 actuated joints (7 arm joints + finger 1, half open)."""
    return np.concatenate([q, [0.04]])
