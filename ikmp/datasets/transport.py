"""Synthetic demonstrations of the dual-arm basket transport task.

Scene (world frame, metres; x forward, z up, floor at z = 0), agreed with the robots package:

* right Panda base at ``(0, -0.3, 0)``, left Panda base at ``(0, +0.3, 0)``, both with identity
  rotation (facing +x);
* a two-level shelf in front of the robots (basket handles at x = 0.50; top level z = 0.38,
  bottom level z = 0.16) and a two-level cart closer to them (x = 0.40; upper level z = 0.40,
  lower level z = 0.20);
* the **top** basket goes from the top shelf to the lower cart level (demonstrated); the
  **bottom** basket goes from the bottom shelf to the upper cart level (not demonstrated: the
  robots must adapt to its pick and place poses).

The baskets are 0.30 m wide; each hand holds one side rim. Hand poses are the Panda TCP
(``panda_hand_tcp``): position plus unit quaternion ``(w, x, y, z)``. The hands start pointing
down (TCP rotation ``diag(1, -1, -1)``, the Panda's default) and grasp with the gripper tilted
60 degrees inwards, the right hand towards +y and the left hand towards -y, so the two hands'
orientations differ.

One demonstration: rest at the start pose, approach a pre-grasp pose beside the rim, close in,
hold (grasp), lift, carry along a smooth arc (the basket pitching and yawing slightly), lower onto
the place pose, hold (release), retreat sideways and up. While the basket is carried the hands are
rigidly coupled through it, which is what the left arm learns from the right arm's pose.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation, Slerp

from ._demos import Demos, FloatArray, RandomState, check_random_state
from .synthetic import (
    MAX_DURATION,
    _check_positive,
    _check_sizes,
    _check_variation,
    _smooth_noise,
)

__all__ = ["LEFT_BASE", "RIGHT_BASE", "TransportDemos", "transport"]

#: Base positions of the two Pandas in the world frame (metres); both bases have identity rotation.
RIGHT_BASE: FloatArray = np.array([0.0, -0.3, 0.0])
LEFT_BASE: FloatArray = np.array([0.0, 0.3, 0.0])

_HALF_WIDTH = 0.15  # hands at +-0.15 m from the basket centre along y
_GRASP_TILT = np.deg2rad(60.0)  # inward tilt of the gripper from pointing down
_DOWN = Rotation.from_matrix(np.diag([1.0, -1.0, -1.0]))  # TCP pointing down (Panda default)
_START = {"right": np.array([0.31, -0.30, 0.49]), "left": np.array([0.31, 0.30, 0.49])}
_BASKETS = {
    "top": {"pick": np.array([0.50, 0.0, 0.38]), "place": np.array([0.40, 0.0, 0.20])},
    "bottom": {"pick": np.array([0.50, 0.0, 0.16]), "place": np.array([0.40, 0.0, 0.40])},
}
_SIDE = {"right": -1.0, "left": 1.0}  # which side of the basket (sign of y) each hand holds
_LIFT = 0.07  # lift above the pick pose and approach height above the place pose (m)
_PREGRASP = np.array([0.0, 0.08, 0.05])  # outward (|y|) and upward offset of the pre-grasp pose

#: Nominal timeline as fractions of the duration: start of approach, pre-grasp, grasp (pick),
#: end of grasp hold, lift, mid-carry, above place, place, end of release hold, end of retreat.
_KEYS = np.array([0.04, 0.22, 0.30, 0.35, 0.45, 0.58, 0.72, 0.80, 0.85, 0.95])
_PICK, _PLACE = 2, 7


def _to_wxyz(rot: Rotation) -> FloatArray:
    """Quaternions ``(n, 4)`` (or ``(4,)``) in the order w, x, y, z."""
    q = np.asarray(rot.as_quat(), dtype=np.float64)  # scipy's order is x, y, z, w
    return np.asarray(np.roll(q, 1, axis=-1), dtype=np.float64)


def _canonical(q: FloatArray) -> FloatArray:
    """The representative of ``+-q`` with ``w >= 0`` (first non-zero component positive)."""
    for c in q:
        if abs(c) > 1e-12:
            return q if c > 0 else -q
    return q


def _continuous(q: FloatArray, reference: FloatArray) -> FloatArray:
    """Flip signs along a quaternion sequence ``(n, 4)`` so consecutive samples agree, starting in
    the hemisphere of ``reference``."""
    out = q.copy()
    prev = reference
    for n in range(len(out)):
        if np.dot(out[n], prev) < 0:
            out[n] = -out[n]
        prev = out[n]
    return out


def _grasp_rotation(arm: str, tilt: float) -> Rotation:
    # right hand: rotate the downward TCP about world x by +tilt (approach axis -> +y), left: -tilt
    return Rotation.from_rotvec([-_SIDE[arm] * tilt, 0.0, 0.0]) * _DOWN


def _pose(p: FloatArray, rot: Rotation) -> FloatArray:
    return np.concatenate([p, _canonical(_to_wxyz(rot))]) + 0.0  # + 0.0: no negative zeros


def _minjerk(x: FloatArray) -> FloatArray:
    x = np.clip(x, 0.0, 1.0)
    return np.asarray(10 * x**3 - 15 * x**4 + 6 * x**5, dtype=np.float64)


def _piecewise(
    t: FloatArray, knots: list[float], pos: list[FloatArray], rots: list[Rotation]
) -> tuple[FloatArray, Rotation]:
    """Point-to-point min-jerk motion through ``(knot time, position, rotation)`` keyframes; the
    pose is held before the first and after the last knot."""
    p = np.empty((len(t), 3))
    quats = np.empty((len(t), 4))
    for k in range(len(knots) - 1):
        lo, hi = knots[k], knots[k + 1]
        mask = (t >= lo) & (t <= hi) if k == 0 else (t > lo) & (t <= hi)
        if k == 0:
            mask |= t < lo
        if k == len(knots) - 2:
            mask |= t > hi
        a = _minjerk((t[mask] - lo) / (hi - lo))
        p[mask] = pos[k] + a[:, None] * (pos[k + 1] - pos[k])
        slerp = Slerp([0.0, 1.0], Rotation.concatenate([rots[k], rots[k + 1]]))
        quats[mask] = slerp(a).as_quat()
    return p, Rotation.from_quat(quats)


@dataclass(frozen=True, eq=False)
class TransportDemos:
    """Demonstrations and task poses of the dual-arm transport.

    Attributes
    ----------
    right : Demos
        Right arm: ``inputs`` ``(T_h, 1)`` time in seconds, ``outputs`` ``(T_h, 7)`` TCP pose
        ``(x, y, z, qw, qx, qy, qz)`` in the world frame (metres, unit quaternion).
    left : Demos
        Left arm: ``inputs`` ``(T_h, 7)`` the right arm's pose at the same instant (exactly
        ``right.outputs``), ``outputs`` ``(T_h, 7)`` the left arm's own TCP pose.
    start : dict
        ``{"right": (7,), "left": (7,)}`` nominal start poses.
    top, bottom : dict
        ``{"pick": {"right": (7,), "left": (7,), "basket": (7,)}, "place": {...}}``: nominal hand
        poses (and the basket centre's pose) when grasping and releasing each basket. For the left
        arm's desired points the input is the ``"right"`` pose and the output the ``"left"`` pose.
    times : dict
        ``{"start": 0.0, "pick": ..., "place": ...}`` nominal times (seconds) of the three events
        in the demonstrations, for the right arm's time-indexed desired points.
    right_base, left_base : (3,) arrays
        Base positions of the arms (metres); both bases have identity rotation.

    Quaternions of the nominal poses have ``w >= 0``. Quaternions in the demonstrations do not:
    see :func:`transport`.
    """

    right: Demos
    left: Demos
    start: dict[str, FloatArray]
    top: dict[str, dict[str, FloatArray]]
    bottom: dict[str, dict[str, FloatArray]]
    times: dict[str, float]
    right_base: FloatArray
    left_base: FloatArray

    def __repr__(self) -> str:
        return f"TransportDemos(right={self.right!r}, left={self.left!r}, times={self.times})"


def _task_poses() -> tuple[dict[str, FloatArray], dict[str, dict[str, dict[str, FloatArray]]]]:
    start = {arm: _pose(_START[arm], _DOWN) for arm in ("right", "left")}
    baskets: dict[str, dict[str, dict[str, FloatArray]]] = {}
    for basket, events in _BASKETS.items():
        baskets[basket] = {}
        for event, centre in events.items():
            poses = {
                arm: _pose(
                    centre + np.array([0.0, _SIDE[arm] * _HALF_WIDTH, 0.0]),
                    _grasp_rotation(arm, _GRASP_TILT),
                )
                for arm in ("right", "left")
            }
            poses["basket"] = np.concatenate([centre, [1.0, 0.0, 0.0, 0.0]])
            baskets[basket][event] = poses
    return start, baskets


_POSE_NAMES = ("x", "y", "z", "qw", "qx", "qy", "qz")
_POSE_UNITS = ("m", "m", "m", "1", "1", "1", "1")


def transport(
    n_demos: int = 5,
    n_samples: int = 200,
    random_state: RandomState = 0,
    *,
    duration: float = 20.0,
    variation: float = 1.0,
    sign_flips: bool = True,
) -> TransportDemos:
    """Demonstrations of the dual-arm transport of the top basket (see the module docstring).

    Parameters
    ----------
    n_demos : int
        Number of demonstrations (5 in the paper), at most ``MAX_DEMOS``.
    n_samples : int
        Samples per demonstration (all demonstrations have the same length), at most
        ``MAX_SAMPLES``; ``n_demos * n_samples`` is at most ``MAX_TOTAL_SAMPLES`` (see
        :mod:`ikmp.datasets.synthetic`).
    random_state : int, numpy.random.Generator or None
        Seed: the same seed gives the same demonstrations.
    duration : float
        Duration of a demonstration in seconds (time runs from 0 to ``duration``), at most
        ``MAX_DURATION``.
    variation : float
        Multiplier of the human-like variation: event timing (+-1.5 % of the duration), left/right
        timing lag, basket pick/place positions (~1 cm), grasp positions along the rim (~1 cm) and
        tilt (~3 deg), start poses, carry arc and basket pitch/yaw, smooth noise (~1.5 mm,
        ~0.5 deg). 0 gives identical demonstrations; at most ``MAX_VARIATION``.
    sign_flips : bool
        When True (default) the quaternions are stored the way recording software often delivers
        them, with arbitrary signs (``q`` and ``-q`` are the same orientation): every arm has at
        least one demonstration stored entirely as ``-q`` and, when ``n_demos >= 3``, one
        demonstration whose sign switches partway through. Learners must handle this ambiguity
        (e.g. align hemispheres before averaging); the left arm's *inputs* carry the right arm's
        flips too. When False every sequence is continuous and every quaternion lies in the
        hemisphere of the arm's nominal grasp orientation (a positive dot product with the
        quaternion of ``top["pick"][arm]``, whose ``w > 0``), so all demonstrations agree in sign.
        ``w`` itself is not kept >= 0: at the start the gripper points straight down, where ``w``
        is close to 0, and it starts with either sign.

    Returns
    -------
    TransportDemos
        Every hand position is within 0.75 m of its arm's base and at least 0.1 m above the floor.
    """
    n_demos, n_samples = _check_sizes(n_demos, n_samples)
    duration = _check_positive(duration, "duration", MAX_DURATION)
    v = _check_variation(variation)
    rng = check_random_state(random_state)
    start, baskets = _task_poses()
    t = np.linspace(0.0, duration, n_samples)
    right_out: list[FloatArray] = []
    left_out: list[FloatArray] = []
    deg = np.deg2rad(1.0)
    for _ in range(n_demos):
        keys = duration * (_KEYS + np.clip(rng.normal(0.0, 0.015 * v, _KEYS.size), -0.015, 0.015))
        pick = _BASKETS["top"]["pick"] + rng.normal(0.0, v, 3) * np.array([0.01, 0.01, 0.003])
        place = _BASKETS["top"]["place"] + rng.normal(0.0, v, 3) * np.array([0.01, 0.01, 0.003])
        arc = np.array([-0.03, 0.0, 0.04]) + rng.normal(0.0, 0.015 * v, 3)
        pitch, yaw = rng.normal(0.0, 4.0 * deg * v), rng.normal(0.0, 3.0 * deg * v)

        # basket centre during the carry: a clamped spline through lift, mid-arc and above-place
        up = np.array([0.0, 0.0, _LIFT])
        via = [pick, pick + up, 0.5 * (pick + place) + up + arc, place + up, place]
        carry_t = keys[3:8]
        centre_spline = CubicSpline(carry_t, np.vstack(via), axis=0, bc_type="clamped")
        angle_spline = CubicSpline(
            carry_t, [[0, 0], [0, 0], [pitch, yaw], [0, 0], [0, 0]], axis=0, bc_type="clamped"
        )

        poses: dict[str, FloatArray] = {}
        for arm in ("right", "left"):
            side = _SIDE[arm]
            lag = rng.normal(0.0, 0.004 * v) * duration if arm == "left" else 0.0
            grasp_y = rng.normal(0.0, 0.01 * v)  # where along the rim (basket x) the hand grasps
            tilt = _GRASP_TILT + rng.normal(0.0, 3.0 * deg * v)
            grasp_rot = _grasp_rotation(arm, tilt)
            # the hand's pose in the basket frame
            in_basket = np.array([grasp_y, side * _HALF_WIDTH, rng.normal(0.0, 0.003 * v)])
            start_p = _START[arm] + rng.normal(0.0, 0.015 * v, 3)
            start_rot = Rotation.from_rotvec(rng.normal(0.0, 3.0 * deg * v, 3)) * _DOWN
            pre = np.array([1.0, side, 1.0]) * _PREGRASP

            grasp_p = pick + in_basket
            approach_p, approach_r = _piecewise(
                t,
                [keys[0] + lag, keys[1] + lag, keys[2]],
                [start_p, grasp_p + pre, grasp_p],
                [start_rot, grasp_rot, grasp_rot],
            )
            release_p = place + in_basket
            retreat_p, retreat_r = _piecewise(
                t, [keys[8], keys[9] + lag], [release_p, release_p + pre], [grasp_rot, grasp_rot]
            )
            # hands during the carry: basket pose composed with the hand's pose in the basket
            ang = angle_spline(np.clip(t, carry_t[0], carry_t[-1]))
            basket_rot = Rotation.from_euler("ZY", ang[:, ::-1])
            carry_p = centre_spline(np.clip(t, carry_t[0], carry_t[-1])) + basket_rot.apply(
                in_basket
            )
            carry_r = basket_rot * grasp_rot

            pos = np.where((t < keys[3])[:, None], approach_p, carry_p)
            pos = np.where((t > keys[7])[:, None], retreat_p, pos)
            quat = _to_wxyz(carry_r)
            quat = np.where((t < keys[3])[:, None], _to_wxyz(approach_r), quat)
            quat = np.where((t > keys[7])[:, None], _to_wxyz(retreat_r), quat)

            # small smooth noise: hand tremor / compliance (1.5 mm, 0.5 deg)
            pos = pos + _smooth_noise(rng, n_samples, 3, 0.0015 * v)
            wobble = Rotation.from_rotvec(_smooth_noise(rng, n_samples, 3, 0.5 * deg * v))
            rot = wobble * Rotation.from_quat(np.roll(quat, -1, axis=1))
            quat = _continuous(_to_wxyz(rot), _canonical(_to_wxyz(grasp_rot)))
            poses[arm] = np.hstack([pos, quat])
        right_out.append(poses["right"])
        left_out.append(poses["left"])

    if sign_flips:
        _apply_sign_flips(right_out, rng)
        _apply_sign_flips(left_out, rng)
    times = [t.reshape(-1, 1) for _ in range(n_demos)]
    right = Demos(
        inputs=times,
        outputs=right_out,
        name="transport-right",
        input_names=("t",),
        output_names=_POSE_NAMES,
        input_units=("s",),
        output_units=_POSE_UNITS,
        description="right arm TCP pose over time, dual-arm top-basket transport (world frame)",
    )
    left = Demos(
        inputs=[p.copy() for p in right_out],
        outputs=left_out,
        name="transport-left",
        input_names=tuple(f"right_{n}" for n in _POSE_NAMES),
        output_names=_POSE_NAMES,
        input_units=_POSE_UNITS,
        output_units=_POSE_UNITS,
        description="left arm TCP pose given the right arm's TCP pose, dual-arm transport",
    )
    return TransportDemos(
        right=right,
        left=left,
        start=start,
        top=baskets["top"],
        bottom=baskets["bottom"],
        times={
            "start": 0.0,
            "pick": float(duration * _KEYS[_PICK]),
            "place": float(duration * _KEYS[_PLACE]),
        },
        right_base=RIGHT_BASE.copy(),
        left_base=LEFT_BASE.copy(),
    )


def _apply_sign_flips(demos: list[FloatArray], rng: np.random.Generator) -> None:
    """Store quaternions with arbitrary signs (in place).

    Demo 0 keeps the continuous sequence; with 3 or more demos one other demo switches sign
    partway through (between 25 % and 75 % of its samples); of the remaining demos each is
    negated entirely with probability 0.4, at least one always. A single demo is negated entirely.
    """
    n = len(demos)
    partial = 1 + int(rng.integers(n - 1)) if n >= 3 else -1
    candidates = [h for h in range(1, n) if h != partial] if n >= 2 else [0]
    whole = [h for h in candidates if rng.random() < 0.4]
    if not whole:
        whole = [candidates[int(rng.integers(len(candidates)))]]
    for h in whole:
        demos[h][:, 3:] *= -1.0
    if partial >= 0:
        cut = int(rng.integers(len(demos[partial]) // 4, 3 * len(demos[partial]) // 4 + 1))
        demos[partial][cut:, 3:] *= -1.0
