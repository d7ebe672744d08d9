"""A 7-dof Franka Panda (fingers locked) with warm-started CLIK inverse kinematics along paths."""

from __future__ import annotations

import functools
import math
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray
from scipy.linalg.lapack import dposv as _dposv

from robots._checks import count as _count
from robots._checks import flag as _flag
from robots._checks import positive as _positive
from robots._checks import real_array as _real
from robots._checks import unit_quaternions as _unit_quat
from robots._rotations import DOWN_WXYZ, matrix_to_quat, quat_angle, quat_to_matrix

TCP_FRAME = "panda_hand_tcp"
ARM_JOINTS = tuple(f"panda_joint{i}" for i in range(1, 8))
FINGER_JOINTS = ("panda_finger_joint1", "panda_finger_joint2")
FLIP_GUARD = 0.1
"""rad: a pose re-solved from the cache that lands further than this from its neighbour (in any
joint) is also solved from the neighbour, and the closer solution kept."""
#: Targets farther than this from the arm's base (m; the Panda reaches 0.855 m) are solved
#: towards the point at this distance in their direction: the nearest solution, found without
#: the solver's products overflowing for absurd targets (their ``ok`` is False either way).
FAR_TARGET = 2.0
#: World coordinates (m) from which a target is moved into the base frame in scaled form.
HUGE_COORDINATE = 1e150
#: Most restart seeds an arm takes (each is tried in turn on a first pose not reached).
MAX_RESTARTS = 1000


@functools.lru_cache(maxsize=1)
def _load() -> tuple[pin.Model, Path, Path, NDArray[np.float64]]:
    """The reduced 7-dof model, URDF path, mesh root and the SRDF "default" arm posture."""
    from example_robot_data.robots_loader import getModelPath

    robots_dir = Path(getModelPath("panda_description/urdf/panda.urdf")).resolve()
    urdf = robots_dir / "panda_description" / "urdf" / "panda.urdf"
    srdf = robots_dir / "panda_description" / "srdf" / "panda.srdf"
    full = pin.buildModelFromUrdf(str(urdf))
    pin.loadReferenceConfigurations(full, str(srdf), False)
    q_full = np.array(full.referenceConfigurations["default"])
    locked = [full.getJointId(name) for name in FINGER_JOINTS]
    model = pin.buildReducedModel(full, locked, q_full)
    names = [model.names[j] for j in range(1, model.njoints)]
    if tuple(names) != ARM_JOINTS or model.nq != 7:
        raise RuntimeError(f"unexpected Panda model joints {names}")
    q_default = np.array(model.referenceConfigurations["default"], dtype=float)
    # URIs are package://example-robot-data/robots/...: the package root is <prefix>/share.
    return model, urdf, robots_dir.parent.parent, q_default


@dataclass(frozen=True)
class IKResult:
    """Joint path solving a pose path.

    Attributes
    ----------
    q : (T, 7) joint angles, rad, always within the joint limits.
    ok : (T,) bool, both errors within the solver tolerances.
    position_error : (T,) TCP position error, metres.
    rotation_error : (T,) TCP rotation error, radians.
    pose : (T, 7) TCP pose reached, world frame, position + quaternion w x y z.
    iterations : (T,) solver iterations spent per pose (0: the start was already a solution).
    """

    q: NDArray[np.float64]
    ok: NDArray[np.bool_]
    position_error: NDArray[np.float64]
    rotation_error: NDArray[np.float64]
    pose: NDArray[np.float64]
    iterations: NDArray[np.int64]

    @property
    def all_ok(self) -> bool:
        """Every pose of the path reached within tolerance."""
        return bool(np.all(self.ok))


@dataclass
class _Cache:
    """The previous call's solutions."""

    q: NDArray[np.float64]  # (T, 7)
    pose: NDArray[np.float64]  # (T, 7) reached, world frame


def _spd_solve(A: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    """x = A^-1 b for a small symmetric positive definite A (LAPACK posv: ~1 us, numpy: ~5 us)."""
    _, x, info = _dposv(A, b)
    return x if info == 0 else np.linalg.lstsq(A, b, rcond=None)[0]


def _distances(d: NDArray[np.float64]) -> NDArray[np.float64]:
    """Row norms of ``d`` (T, 3) without overflow for huge (finite) entries; inf for a row with
    an infinite entry or a norm past the largest double."""
    scale = np.max(np.abs(d), axis=1)
    safe = np.where((scale > 0.0) & np.isfinite(scale), scale, 1.0)
    with np.errstate(over="ignore"):
        out = scale * np.linalg.norm(d / safe[:, None], axis=1)
    return np.where(np.isinf(scale), np.inf, out)


def _err(M: pin.SE3, Mdes: pin.SE3) -> float:
    """A scalar pose error, |log6(M^-1 Mdes)| (m and rad mixed)."""
    return float(np.linalg.norm(pin.log6(M.actInv(Mdes)).vector))


def _as_transform(base: ArrayLike | None, name: str = "base") -> NDArray[np.float64]:
    if base is None:
        return np.eye(4)
    T = _real(base, name)
    if T.shape != (4, 4):
        raise ValueError(f"{name} must be a 4x4 homogeneous transform, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{name} contains NaN or inf")
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0.0:
        raise ValueError(f"{name} rotation block is not a rotation matrix")
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0]):
        raise ValueError(f"{name} last row must be [0, 0, 0, 1]")
    return T


class Panda:
    """Franka Panda arm, 7 dof, fingers locked, TCP frame ``panda_hand_tcp``.

    Parameters
    ----------
    base : (4, 4) world pose of the arm base (``panda_link0``); None: identity.
    orientation : (4,) w x y z default world TCP orientation for position-only targets;
        None: pointing straight down (rotation diag(1, -1, -1) in the world frame).
    tol_position : convergence tolerance (and ``ok`` threshold) on the position error, metres.
    tol_rotation : convergence tolerance (and ``ok`` threshold) on the rotation error, radians.
    max_iter : solver iterations allowed per pose.
    restarts : when the first pose of a path is not reached from its start (nor, warm-started,
        from the start configuration), it is retried from this many fixed random configurations
        (the first one reached wins). Later poses are started from their neighbours (or the
        cache), so that joint paths stay continuous. A pose reached neither from there nor from
        the start configuration is out of reach, and the poses after it are solved from the
        start configuration first until one is reached (the nearest solutions of an unreachable
        stretch can leave the arm where the path does not lead back).

    Notes
    -----
    Calls are serialised by a lock: one arm may be shared by threads, but solves do not overlap.
    """

    nq = 7

    def __init__(
        self,
        base: ArrayLike | None = None,
        *,
        orientation: ArrayLike | None = None,
        tol_position: float = 1e-5,
        tol_rotation: float = 1e-4,
        max_iter: int = 100,
        restarts: int = 8,
    ) -> None:
        model, urdf, mesh_root, q_default = _load()
        self.model = model
        self.data = model.createData()
        self.frame_id = model.getFrameId(TCP_FRAME)
        self.urdf_path: Path = urdf
        self.mesh_root: Path = mesh_root
        self.joint_names: tuple[str, ...] = ARM_JOINTS
        self.lower = np.array(model.lowerPositionLimit, dtype=float)
        self.upper = np.array(model.upperPositionLimit, dtype=float)
        self.q_default = q_default.copy()
        self.base = _as_transform(base)
        self._oMb = pin.SE3(self.base[:3, :3].copy(), self.base[:3, 3].copy())
        self._bRo = self.base[:3, :3].T.copy()
        self._bpo = -self._bRo @ self.base[:3, 3]
        self._base_quat = matrix_to_quat(self.base[:3, :3])
        down = DOWN_WXYZ if orientation is None else orientation
        self.orientation = _unit_quat(down, "orientation")
        if self.orientation.shape != (4,):
            raise ValueError(f"orientation must have shape (4,), got {self.orientation.shape}")
        self.tol_position = _positive(tol_position, "tol_position")
        self.tol_rotation = _positive(tol_rotation, "tol_rotation")
        self.max_iter = _count(max_iter, "max_iter", 1)
        restarts = _count(restarts, "restarts", 0, MAX_RESTARTS)
        # Fixed seeds, so that results do not depend on the call history.
        rng = np.random.default_rng(0)
        self._restart_seeds = rng.uniform(self.lower + 0.2, self.upper - 0.2, (int(restarts), 7))
        self._cache: _Cache | None = None
        self._lock = threading.Lock()
        self._eye6 = np.eye(6)

    # ------------------------------------------------------------------ kinematics
    def fk(self, q: ArrayLike) -> NDArray[np.float64]:
        """TCP pose in the world frame.

        Parameters
        ----------
        q : (7,) or (T, 7) joint angles, rad.

        Returns
        -------
        (7,) or (T, 7) position (m) + unit quaternion w x y z.
        """
        qa = _real(q, "q")
        if qa.ndim not in (1, 2) or qa.shape[-1] != 7:
            raise ValueError(f"q must have shape (7,) or (T, 7), got {qa.shape}")
        if not np.all(np.isfinite(qa)):
            raise ValueError("q contains NaN or inf")
        Q = qa.reshape(-1, 7)
        out = np.empty((len(Q), 7))
        with self._lock:
            for i, qi in enumerate(Q):
                out[i] = self._fk_one(qi)
        return out[0] if qa.ndim == 1 else out

    def _fk_one(self, q: NDArray[np.float64]) -> NDArray[np.float64]:
        pin.forwardKinematics(self.model, self.data, q)
        bMf = pin.updateFramePlacement(self.model, self.data, self.frame_id)
        oMf = self._oMb * bMf
        return np.concatenate([oMf.translation, matrix_to_quat(oMf.rotation)])

    def clear_cache(self) -> None:
        """Forget the previous call's solutions: the next ``ik_path`` solves from scratch."""
        with self._lock:
            self._cache = None

    @property
    def base_pose(self) -> NDArray[np.float64]:
        """(7,) world pose of the base: position (m) + quaternion w x y z (e.g. a viser frame)."""
        return np.concatenate([self.base[:3, 3], self._base_quat])

    def urdf_cfg(self, q: ArrayLike, finger: float = 0.04) -> NDArray[np.float64]:
        """Joint values for the URDF's actuated joints (yourdfpy / ViserUrdf.update_cfg).

        Parameters
        ----------
        q : (7,) or (T, 7) arm joint angles, rad.
        finger : opening of each finger, metres, in [0, 0.04] (finger 2 mimics finger 1).

        Returns
        -------
        (8,) or (T, 8): the 7 arm joints, then ``panda_finger_joint1``.
        """
        qa = _real(q, "q")
        if qa.shape[-1:] != (7,) or qa.ndim > 2:
            raise ValueError(f"q must have shape (7,) or (T, 7), got {qa.shape}")
        if not np.all(np.isfinite(qa)):
            raise ValueError("q contains NaN or inf")
        f = _real(finger, "finger")
        if f.shape != () or not 0.0 <= float(f) <= 0.04:
            raise ValueError(f"finger opening must be a number in [0, 0.04] m, got {finger!r}")
        return np.concatenate([qa, np.full((*qa.shape[:-1], 1), float(f))], axis=-1)

    def check_q(self, q: ArrayLike | None, name: str = "q") -> NDArray[np.float64] | None:
        """Validated (7,) copy of q within the joint limits (None passes through)."""
        if q is None:
            return None
        qa = _real(q, name)
        if qa.shape != (7,):
            raise ValueError(f"{name} must have shape (7,), got {qa.shape}")
        if not np.all(np.isfinite(qa)):
            raise ValueError(f"{name} contains NaN or inf")
        out = np.flatnonzero((qa < self.lower) | (qa > self.upper))
        if len(out):
            raise ValueError(f"{name} outside the joint limits at joints {(out + 1).tolist()}")
        return qa

    # ------------------------------------------------------------------ inverse kinematics
    def targets(
        self, poses: ArrayLike, position_only: bool = False, orientation: ArrayLike | None = None
    ) -> NDArray[np.float64]:
        """Validated world targets (T, 7), quaternions normalised; see ``ik_path``."""
        position_only = _flag(position_only, "position_only")
        P = _real(poses, "poses")
        if P.ndim != 2 or P.shape[1] not in (3, 7) or len(P) == 0:
            raise ValueError(f"poses must have shape (T, 7) or (T, 3) with T >= 1, got {P.shape}")
        if not np.all(np.isfinite(P)):
            bad = np.flatnonzero(~np.all(np.isfinite(P), axis=1))
            raise ValueError(f"poses contain NaN or inf (rows {bad[:5].tolist()})")
        out = np.empty((len(P), 7))
        out[:, :3] = P[:, :3]
        if position_only or P.shape[1] == 3:
            quat = self.orientation
            if orientation is not None:
                quat = _unit_quat(orientation, "orientation")
            if quat.shape != (4,):
                raise ValueError(f"orientation must have shape (4,), got {quat.shape}")
            out[:, 3:] = quat
        else:
            if orientation is not None:
                raise ValueError("orientation is only used with position_only targets")
            out[:, 3:] = _unit_quat(P[:, 3:], "poses quaternion")
        return out

    def ik_path(
        self,
        poses: ArrayLike,
        q0: ArrayLike | None = None,
        position_only: bool = False,
        *,
        orientation: ArrayLike | None = None,
        warm_start: bool = True,
    ) -> IKResult:
        """Joint path through a TCP pose path (world frame), warm-started pose by pose.

        Parameters
        ----------
        poses : (T, 7) position (m) + quaternion w x y z (normalised here), or (T, 3) positions.
        q0 : (7,) start configuration for the first pose; given, the path is solved from scratch.
            None: the previous call's solutions when the path has the same length (and
            ``warm_start``), otherwise the SRDF "default" posture.
        position_only : use only the positions of ``poses``; the TCP keeps a fixed orientation,
            ``orientation`` or the arm's default (pointing down). (T, 3) poses imply it.
        orientation : (4,) w x y z world TCP orientation for position-only targets.
        warm_start : reuse the previous call's solution for the same index as start.

        Returns
        -------
        IKResult; unreachable poses have ``ok`` False and the nearest solution found.

        Notes
        -----
        From scratch, pose t starts from the solution of pose t-1 (pose 0 from ``q0``). With the
        cache, a previous solution that is still within tolerance of its new target is kept as
        it is (0 iterations); any other pose t starts from its previous solution shifted by the
        change just made to pose t-1's solution, and falls back to starting from pose t-1 if it
        lands more than ``FLIP_GUARD`` rad away from it.
        """
        warm_start = _flag(warm_start, "warm_start")
        target = self.targets(poses, position_only, orientation)
        qs = self.check_q(q0, "q0")
        with self._lock:
            cache = self._cache
            if q0 is not None or not warm_start or cache is None or len(cache.q) != len(target):
                cache = None
            res = self._solve_path(target, self.q_default if qs is None else qs, cache)
            self._cache = _Cache(res.q.copy(), res.pose.copy())
        return res

    # The solver works in the base frame: bMdes = base^-1 oMdes.
    def _solve_path(
        self, target: NDArray[np.float64], q_start: NDArray[np.float64], cache: _Cache | None
    ) -> IKResult:
        T = len(target)
        Q = np.empty((T, 7))
        pose = np.empty((T, 7))
        perr = np.empty(T)
        rerr = np.empty(T)
        iters = np.zeros(T, dtype=np.int64)
        done = np.zeros(T, dtype=bool)
        if cache is not None:
            # Exact errors of the previous solutions against the new targets, vectorised.
            pe = _distances(cache.pose[:, :3] - target[:, :3])
            re = quat_angle(cache.pose[:, 3:], target[:, 3:])
            done = (pe <= self.tol_position) & (re <= self.tol_rotation)
            Q[done], pose[done], perr[done], rerr[done] = (
                cache.q[done],
                cache.pose[done],
                pe[done],
                re[done],
            )
        todo = np.flatnonzero(~done)
        lo, hi = self.lower, self.upper
        if len(todo):
            bR = np.einsum("ij,tjk->tik", self._bRo, quat_to_matrix(target[todo, 3:]))
            bp = self._base_positions(target[todo, :3])
            fR = np.empty((len(todo), 3, 3))
            fp = np.empty((len(todo), 3))
        cq = None if cache is None else cache.q
        last = -2  # index solved just before, in this call
        lost = False  # since a pose out of reach (see below)
        for k, i in enumerate(todo.tolist()):
            bMdes = pin.SE3(bR[k], bp[k])
            lost = lost and not (i > 0 and done[i - 1])  # (a pose the cache kept was reached)
            if cq is None:
                seed = Q[i - 1] if i > 0 else q_start
            elif last == i - 1:
                # The previous call's solution for this index, moved as its neighbour just moved:
                # along a smoothly changed path this seed is nearly the solution.
                seed = np.minimum(np.maximum(cq[i] + (Q[i - 1] - cq[i - 1]), lo), hi)
            else:
                seed = cq[i]  # the neighbour kept its solution (or i == 0)
            if lost:
                # After a pose out of reach (below), from the start configuration first: the
                # nearest solutions of an unreachable stretch can leave the arm where the path
                # does not lead back (the elbow stretched, a joint pinned at its limit), and no
                # joint path through such a stretch is continuous anyway. Then, not reached
                # from there either, the nearest solution from the neighbour.
                q, bMf, n = self._solve(q_start, bMdes)
                if not self._reached(bMf, bMdes):
                    q2, M2, n2 = self._solve(seed, bMdes)
                    n += n2
                    if self._reached(M2, bMdes) or _err(M2, bMdes) < _err(bMf, bMdes):
                        q, bMf = q2, M2
                lost = not self._reached(bMf, bMdes)
            else:
                q, bMf, n = self._solve(seed, bMdes)
                if i == 0 and cq is not None and not self._reached(bMf, bMdes):
                    # The previous solution did not lead there: also as from scratch (the
                    # result for a reachable first pose does not depend on the previous call).
                    q1, M1, n1 = self._solve(q_start, bMdes)
                    n += n1
                    if _err(M1, bMdes) < _err(bMf, bMdes):
                        q, bMf = q1, M1
                if i == 0 and not self._reached(bMf, bMdes):
                    q, bMf, n = self._restart(q, bMf, n, bMdes)
                    lost = not self._reached(bMf, bMdes)
                elif i > 0 and not self._reached(bMf, bMdes):
                    # Not reached from the neighbour, nor from the start configuration: out of
                    # reach. Reached from the start only, the continuous (unreached) solution
                    # stays: e.g. a joint limit stops the arm, and says so.
                    q1, M1, n1 = self._solve(q_start, bMdes)
                    n += n1
                    lost = not self._reached(M1, bMdes)
            if cq is not None and i > 0 and abs(q - Q[i - 1]).max() > FLIP_GUARD:
                # Guard against a configuration flip: also try from the new neighbour.
                q_alt, M_alt, n_alt = self._solve(Q[i - 1], bMdes)
                n += n_alt
                if (
                    abs(q_alt - Q[i - 1]).max() < abs(q - Q[i - 1]).max()
                    and _err(M_alt, bMdes) <= _err(bMf, bMdes) + self.tol_position
                ):
                    q, bMf = q_alt, M_alt
            Q[i], iters[i], last = q, n, i
            fR[k], fp[k] = bMf.rotation, bMf.translation
        if len(todo):
            # Reached poses and exact errors in the world frame, vectorised.
            pose[todo, :3] = fp @ self.base[:3, :3].T + self.base[:3, 3]
            pose[todo, 3:] = matrix_to_quat(np.einsum("ij,tjk->tik", self.base[:3, :3], fR))
            with np.errstate(over="ignore"):  # (inf: an error past the largest double)
                perr[todo] = _distances(pose[todo, :3] - target[todo, :3])
            rerr[todo] = quat_angle(pose[todo, 3:], target[todo, 3:])
        ok = (perr <= self.tol_position) & (rerr <= self.tol_rotation)
        return IKResult(Q, ok, perr, rerr, pose, iters)

    def _base_positions(self, p: NDArray[np.float64]) -> NDArray[np.float64]:
        """World positions ``p`` (T, 3) in the base frame, those farther than
        :data:`FAR_TARGET` from the base moved to that distance in their direction.

        A row with huge (finite) entries, which the transform would overflow (a rotated base
        mixes them; a far base adds its own), is transformed scaled by its largest entry.
        """
        with np.errstate(over="ignore", invalid="ignore"):
            bp = p @ self._bRo.T + self._bpo
        scale = np.maximum(np.abs(p).max(axis=1), np.abs(self.base[:3, 3]).max())
        big = ~np.isfinite(bp).all(axis=1) | (scale > HUGE_COORDINATE)
        # Direction and norm in units of `scale` (entries at most 2), then the true norm capped.
        unit = np.where(big, scale, 1.0)
        u = bp.copy()
        u[big] = (p[big] / unit[big, None]) @ self._bRo.T
        u[big] -= (self.base[:3, 3] / unit[big, None]) @ self._bRo.T
        n = _distances(u)
        with np.errstate(divide="ignore", invalid="ignore"):
            factor = np.minimum(unit, FAR_TARGET / n)  # (n = 0: the base itself, factor inf)
            return np.where((n > 0)[:, None], u * factor[:, None], 0.0)

    def _reached(self, M: pin.SE3, Mdes: pin.SE3) -> bool:
        dp = M.translation - Mdes.translation
        w = pin.log3(M.rotation.T @ Mdes.rotation)
        return bool(dp @ dp <= self.tol_position**2 and w @ w <= self.tol_rotation**2)

    def _restart(
        self, q: NDArray[np.float64], bMf: pin.SE3, n: int, bMdes: pin.SE3
    ) -> tuple[NDArray[np.float64], pin.SE3, int]:
        """The first pose of a path did not converge from its start: retry from fixed seeds."""
        best = (_err(bMf, bMdes), q, bMf)
        for seed in self._restart_seeds:
            q_r, M_r, n_r = self._solve(seed, bMdes)
            n += n_r
            if self._reached(M_r, bMdes):
                return q_r, M_r, n
            best = min(best, (_err(M_r, bMdes), q_r, M_r), key=lambda b: b[0])
        return best[1], best[2], n

    def _solve(
        self, q: NDArray[np.float64], bMdes: pin.SE3
    ) -> tuple[NDArray[np.float64], pin.SE3, int]:
        """CLIK from q to bMdes (base frame): the reached q (or the nearest one), its pose, steps.

        Error e = log6(bMf^-1 bMdes), Jacobian Jlog6 * J (LOCAL), Levenberg-Marquardt damping
        lambda = 1e-8 + |e|^2 / 2 (Newton near the target, cautious far from it).
        """
        model, data, fid, local = self.model, self.data, self.frame_id, pin.LOCAL
        lo, hi, eye6 = self.lower, self.upper, self._eye6
        tp2, tr2 = self.tol_position**2, self.tol_rotation**2
        p_des = bMdes.translation
        best_q, best_M, best_cost = q, bMdes, math.inf
        stall = it = 0
        while True:
            # computeFrameJacobian alone would leave the placements stale: one FK pass for all.
            pin.computeJointJacobians(model, data, q)
            bMf = pin.updateFramePlacement(model, data, fid)
            fMd = bMf.actInv(bMdes)
            e = pin.log6(fMd).vector
            dp = p_des - bMf.translation
            w = e[3:]
            if dp @ dp <= tp2 and w @ w <= tr2:
                return q, bMf, it
            cost = e @ e
            stall = 0 if cost < 0.999 * best_cost else stall + 1
            if cost < best_cost:
                best_q, best_M, best_cost = q, bMf, cost  # bMf is a fresh copy
            if it >= self.max_iter or stall >= 10:
                return best_q, best_M, it
            it += 1
            Je = pin.Jlog6(fMd.inverse()) @ pin.getFrameJacobian(model, data, fid, local)
            lam = 1e-8 + 0.5 * cost
            dq = Je.T @ _spd_solve(Je @ Je.T + lam * eye6, e)
            qn = q + dq
            if (qn < lo).any() or (qn > hi).any():
                qn = self._limited_step(q, Je, e, lam, dq)
            if cost > 0.01:  # far from the target: at most 0.5 rad per joint and step
                step = abs(qn - q).max()
                if step > 0.5:
                    qn = q + (qn - q) * (0.5 / step)
            q = qn

    def _limited_step(
        self,
        q: NDArray[np.float64],
        Je: NDArray[np.float64],
        e: NDArray[np.float64],
        lam: float,
        dq: NDArray[np.float64],
    ) -> NDArray[np.float64]:
        """Pin joints that would cross a limit at that limit and re-solve the step for the rest."""
        lo, hi = self.lower, self.upper
        pinned = np.zeros(7, dtype=bool)
        for _ in range(7):
            qn = q + dq
            over = ((qn < lo) | (qn > hi)) & ~pinned
            if not over.any():
                break
            pinned |= over
            dq = np.where(pinned, np.clip(qn, lo, hi) - q, dq)
            free = ~pinned
            if not free.any():
                break
            Jf = Je[:, free]
            r = e - Je[:, pinned] @ dq[pinned]
            dq[free] = Jf.T @ _spd_solve(Jf @ Jf.T + lam * self._eye6, r)
        return np.clip(q + dq, lo, hi)
