"""Poses: learning and predicting 7-D poses (position + unit quaternion) with any ikmp model.

Conventions
-----------
A pose is ``[x, y, z, qw, qx, qy, qz]``: metres, then a unit quaternion in the order
**w, x, y, z**. Quaternions use the Hamilton product: ``p * q`` is the rotation ``R(p) R(q)`` (as
``scipy.spatial.transform.Rotation``'s ``r1 * r2``). A rotation vector ``v = theta u`` (radians,
unit axis ``u``) is the quaternion ``exp(v) = (cos(theta / 2), sin(theta / 2) u)``; ``log`` is
its inverse, returning the shortest rotation vector (``|v| <= pi``). ``q`` and ``-q`` are the same
orientation.

Outputs: learning in a tangent space
------------------------------------
KMP predicts a Gaussian over ``R^D``. :class:`PoseKMP` does not learn the 4 quaternion components;
it learns 6-D outputs ``[p; v]`` with ``v = log(q0^-1 * q)``, the rotation from a base orientation
``q0`` (the mean orientation of the demonstrations, :func:`mean_quaternion`) to ``q``, expressed in
``q0``'s frame. A prediction ``[p; v]`` maps back to ``[p; q0 * exp(v)]``. This is better than
learning ``q`` in ``R^4`` and renormalising the prediction:

* The covariances live in the 3-D space of rotations (rad^2), as they should: a 4x4 covariance of
  a unit quaternion has a radial direction with no physical meaning, and a via-point's ``sigma_bar``
  would have to say something about it.
* No constraint is violated, so nothing needs repairing: every ``v`` in ``R^3`` is a unit quaternion
  ``exp(v)`` by construction (``cos^2 + sin^2 = 1``). A kernel-weighted sum of unit quaternions is
  not unit (it shrinks between demos or via-points), and renormalising it moves the orientation by
  an amount that depends on how much it shrank.
* The q/-q ambiguity is removed before learning: every orientation is first sign-aligned to
  ``q0``'s hemisphere (:func:`align_signs`), so ``q`` and ``-q`` give the same ``v``.
  Demonstrations stored as ``-q``, or switching sign midway (as ``ikmp.datasets.transport`` does
  on purpose), and via-points given as ``-q``, all learn and predict the same thing. In ``R^4``
  they would average to ~0.
* One fixed chart keeps eq. (1) linear in the outputs: the reference, the desired points and every
  local model of a mixture live in the same coordinates, so KMP, the instant updates (eqs. 12, 15)
  and the Gaussian product of eq. (17) apply unchanged. Charts that move with the prediction
  (Riemannian KMP variants) need iterations per query and would break the instant updates.

The limit: one chart around ``q0``. It is exact at ``q0`` and distorts distances as the angle from
``q0`` grows (by ``(theta / 2) / sin(theta / 2)`` across the radial direction: 1.05 at 60 degrees,
1.43 at 162), and it wraps at ``pi``: two orientations close to each other but on either side of the
rotation by ``pi`` from ``q0`` get tangent vectors near ``+pi u`` and ``-pi u``. Demonstrated and
desired orientations farther than :data:`MAX_CHART_ANGLE` (162 degrees) from ``q0`` are therefore
a ``ValueError`` (:meth:`TangentChart.angle` tells how far they are); the transport demonstrations
stay within about 60 degrees of their mean. Predictions are unit quaternions everywhere: ``exp`` is
smooth on all of ``R^3``, so a prediction that goes beyond ``pi`` stays continuous.

Predicted covariances are ``(6, 6)`` over ``[p; v]`` (m^2, m rad, rad^2) in the chart's coordinates;
``frame="local"`` expresses the rotation part as a perturbation ``delta`` of the predicted
orientation, ``q = q_mean * exp(delta)``, to first order (:func:`right_jacobian`). Via-point
covariances ``sigma_bar`` are given in the chart's coordinates (for a desired orientation at angle
``theta`` from ``q0``, ``c I`` in the chart is ``c`` along its axis and ``c (sin(theta / 2) /
(theta / 2))^2`` across it in the local frame: within 10 % up to 60 degrees).

Inputs: 7-D poses
-----------------
The dual-arm task's left arm takes the right arm's pose as input. As in the paper, the input is the
7-D ``[p; q]`` and the kernel is Euclidean on it, after :func:`canonicalize_pose_inputs`: the
quaternion part is normalised and sign-aligned to a reference orientation (the mean orientation of
the demonstrations' inputs). Without it, ``q`` and ``-q`` (the same orientation) are at distance 2,
farther apart than any two different orientations. For unit quaternions with ``q1 . q2 >= 0``
(true when both are within 90 degrees of the reference), ``||q1 - q2|| = 2 sin(theta / 4) ~
theta / 2`` with ``theta`` their relative rotation angle: the kernel sees half the rotation angle
in radians next to the position in metres. The alignment is discontinuous only for orientations at
``pi`` from the reference (demonstrated and desired input orientations are held to
:data:`MAX_CHART_ANGLE` from it too; the transport's right-arm poses stay within 55 degrees).

The dual-arm task
-----------------
:class:`DualArmPoseKMP` chains two pose models as in the paper's Section VI-C: the right arm
learns time -> pose, the left arm the right arm's pose -> its own pose, and a prediction feeds the
right arm's predicted mean poses to the left model. A desired point of the task is a pair; moving
its right pose is a drag for the right arm and a new input for the left arm.
:func:`transport_desired_points` gives the start, pick and place points of a
``ikmp.datasets.transport`` task.

Non-unit quaternions given by the user (poses, inputs, demonstrations) are normalised, however
large their finite components (the norm is taken without overflow); a quaternion with norm below
:data:`QUAT_NORM_MIN` (or NaN / inf) is a ``ValueError``.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Literal, NamedTuple

import numpy as np
from numpy.typing import ArrayLike

from ._validation import FloatArray, as_count, as_finite, as_inputs
from .instant import InstantKMP
from .kmp import KMP, KMPBase, all_or_nothing
from .mixture import MixtureKMP
from .reference import MAX_POINTS, ReferenceTrajectory, demo_list
from .viapoints import ViaPoint, check_ids

__all__ = [
    "MAX_CHART_ANGLE",
    "QUAT_NORM_MIN",
    "DualArmPoseKMP",
    "DualArmPrediction",
    "PoseKMP",
    "PoseViaPoint",
    "TangentChart",
    "align_signs",
    "canonicalize_pose_inputs",
    "make_continuous",
    "mean_quaternion",
    "quat_angle",
    "quat_conjugate",
    "quat_exp",
    "quat_log",
    "quat_multiply",
    "quat_normalize",
    "right_jacobian",
    "transport_desired_points",
]

#: Quaternions with a smaller norm are rejected as zero (they have no direction to normalise to).
QUAT_NORM_MIN = 1e-8

#: Largest rotation angle (radians, 0.9 pi = 162 degrees) accepted between a chart's base and a
#: demonstrated or desired orientation (outputs), or between the inputs' reference orientation and
#: a demonstrated or desired input orientation. ``log`` is discontinuous at pi: beyond this bound
#: a tiny change of the data could flip its tangent vector to the other side.
MAX_CHART_ANGLE = 0.9 * np.pi

#: Identity rotation ``(w, x, y, z)``.
IDENTITY: FloatArray = np.array([1.0, 0.0, 0.0, 0.0])

Model = KMPBase | MixtureKMP

_INPUT_REF = "the inputs' reference orientation (mean of the demonstrated inputs)"


# ---------------------------------------------------------------------------- validation helpers
def _last_dim(x: ArrayLike, name: str, dim: int, what: str) -> FloatArray:
    a = as_finite(x, name)
    if a.ndim == 0 or a.shape[-1] != dim:
        raise ValueError(f"{name} must have shape (..., {dim}) ({what}), got {a.shape}")
    return a


def _scaled(a: FloatArray) -> tuple[FloatArray, FloatArray, np.ndarray]:
    """Rows of ``a`` ``(..., k)`` scaled exactly by powers of two: ``(b, n, e)`` with
    ``a = b 2^e`` row by row, ``max |b| in [0.5, 1)`` (``b = 0`` for a zero row) and ``n = |b|``.

    ``|a| = n 2^e`` without the overflow of ``sum a^2`` (components of ~1.3e154 and more) or its
    underflow; and since scaling by a power of two is exact, ``b / n`` is bit-identical to
    ``a / |a|`` wherever the direct norm does not overflow or underflow.
    """
    _, e = np.frexp(np.max(np.abs(a), axis=-1))
    e = np.asarray(e)
    b = np.ldexp(a, -e[..., None])
    return b, np.linalg.norm(b, axis=-1), e


def quat_normalize(q: ArrayLike, name: str = "q") -> FloatArray:
    """Unit quaternions ``q / |q|``, ``(..., 4)``; ``ValueError`` for NaN/inf or zero norm.

    The norm is computed on the quaternion scaled by a power of two (exact), so any finite
    quaternion with a norm of at least :data:`QUAT_NORM_MIN` normalises, however large its
    components (``sum q_i^2`` itself overflows from ~1.3e154).
    """
    a = _last_dim(q, name, 4, "w, x, y, z")
    b, nb, e = _scaled(a)
    with np.errstate(over="ignore"):
        n = np.ldexp(nb, e)  # |q|; inf only past the largest double, which is not small
    small = n < QUAT_NORM_MIN
    if np.any(small):
        at = tuple(int(i) for i in np.argwhere(small)[0])
        where = f" at index {at}" if at else ""
        raise ValueError(
            f"{name} has a zero-norm quaternion{where} (norm {float(n[small][0]):.3g} "
            f"< {QUAT_NORM_MIN:g}): it is no orientation"
        )
    return np.asarray(b / nb[..., None], dtype=np.float64)


def _pose_array(x: ArrayLike, name: str) -> FloatArray:
    """Poses ``(..., 7)`` with their quaternion part normalised."""
    a = _last_dim(x, name, 7, "x, y, z, qw, qx, qy, qz")
    out = a.copy()
    out[..., 3:] = quat_normalize(a[..., 3:], f"{name} (quaternion part)")
    return out


def _canonical(q: FloatArray) -> FloatArray:
    """The sign of ``+-q`` whose first non-negligible component is positive (``w >= 0`` usually)."""
    nz = np.abs(q) > 1e-12
    first = np.argmax(nz, axis=-1)
    lead = np.take_along_axis(q, first[..., None], axis=-1)
    return np.asarray(np.where(lead < 0, -q, q), dtype=np.float64)


# ---------------------------------------------------------------------------- quaternion algebra
def quat_multiply(p: ArrayLike, q: ArrayLike) -> FloatArray:
    """Hamilton product ``p * q`` (rotation ``R(p) R(q)``), broadcasting over ``(..., 4)``.

    ``ValueError`` when the product of non-unit quaternions overflows.
    """
    a = _last_dim(p, "p", 4, "w, x, y, z")
    b = _last_dim(q, "q", 4, "w, x, y, z")
    w1, x1, y1, z1 = np.moveaxis(a, -1, 0)
    w2, x2, y2, z2 = np.moveaxis(b, -1, 0)
    with np.errstate(over="ignore", invalid="ignore"):
        out = np.stack(
            [
                w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
                w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
                w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
            ],
            axis=-1,
        )
    if not np.all(np.isfinite(out)):
        raise ValueError(
            "the quaternion product overflows (p and q too large for double precision): "
            "normalise them first (quat_normalize)"
        )
    return out


def quat_conjugate(q: ArrayLike) -> FloatArray:
    """``(w, -x, -y, -z)``, ``(..., 4)``: the inverse of a unit quaternion."""
    return _last_dim(q, "q", 4, "w, x, y, z") * np.array([1.0, -1.0, -1.0, -1.0])


def quat_log(q: ArrayLike) -> FloatArray:
    """Rotation vector ``theta u`` of unit quaternions, ``(..., 4) -> (..., 3)``, radians.

    ``q`` is normalised and taken with ``w >= 0``, so ``log(q) == log(-q)`` and ``|v| <= pi``. The
    angle is ``2 atan2(|q_xyz|, w)``: accurate near the identity (no ``arccos``) and near ``pi``.
    """
    u = quat_normalize(q)
    u = np.where(u[..., :1] < 0, -u, u)
    w, xyz = u[..., 0], u[..., 1:]
    n = np.linalg.norm(xyz, axis=-1)
    # 2 atan2(n, w) / n -> 2 / w as n -> 0; atan2 keeps full relative precision for tiny n.
    scale = np.where(n > 0, 2.0 * np.arctan2(n, w) / np.where(n > 0, n, 1.0), 2.0)
    return np.asarray(scale[..., None] * xyz, dtype=np.float64)


def quat_exp(v: ArrayLike) -> FloatArray:
    """Unit quaternions of rotation vectors, ``(..., 3) -> (..., 4)``.

    ``(cos(theta / 2), sin(theta / 2) / theta * v)`` with ``theta = |v|``; unit by construction.
    Up to one full turn (``theta <= 2 pi``) ``sin(theta / 2) / theta`` is evaluated through
    ``numpy.sinc``, exact at 0. Beyond, the quaternion is ``(cos h, sin h u)`` from the half angle
    ``h = theta / 2`` and the unit axis ``u``, both computed by exact power-of-two scaling: one
    angle for both parts (the ``sinc`` argument ``pi (theta / 2 pi)`` is rounded differently
    from ``theta / 2``, which for ``theta ~ 1e12`` already costs 2e-5 of unit norm) and no
    overflow of ``theta`` (``|v|^2`` overflows from ~1.3e154). So every finite ``v`` gives a
    unit quaternion, the exact ``exp`` of the given vector; note that for ``theta >> 1`` the
    orientation is ill-conditioned (a relative change ``eps`` of ``v`` turns it by about
    ``eps theta / 2``), so a rotation vector of, say, 1e16 rad determines no orientation beyond
    its own digits.
    """
    a = _last_dim(v, "v", 3, "rotation vector")
    b, nb, e = _scaled(a)
    with np.errstate(over="ignore"):
        th = np.ldexp(nb, e)  # |v| (inf past the largest double: the half-angle path below)
    turns = ~(th <= 2.0 * np.pi)
    small = np.where(turns, 0.0, th)
    s = 0.5 * np.sinc(small / (2.0 * np.pi))
    out = np.concatenate([np.cos(0.5 * small)[..., None], s[..., None] * a], axis=-1)
    if np.any(turns):
        h = np.ldexp(nb, e - 1)  # theta / 2, exact and finite for any finite v
        axis = b / np.where(nb > 0, nb, 1.0)[..., None]
        big = np.concatenate([np.cos(h)[..., None], np.sin(h)[..., None] * axis], axis=-1)
        out = np.where(turns[..., None], big, out)
    return np.asarray(out, dtype=np.float64)


def quat_angle(p: ArrayLike, q: ArrayLike) -> FloatArray:
    """Angle (radians, in ``[0, pi]``) of the rotation between orientations ``p`` and ``q``.

    Sign invariant (``q`` and ``-q`` agree); ``(..., 4), (..., 4) -> (...)``.
    """
    r = quat_multiply(quat_conjugate(quat_normalize(p, "p")), quat_normalize(q, "q"))
    return np.asarray(
        2.0 * np.arctan2(np.linalg.norm(r[..., 1:], axis=-1), np.abs(r[..., 0])), dtype=np.float64
    )


def align_signs(q: ArrayLike, ref: ArrayLike) -> FloatArray:
    """Flip ``q`` to ``-q`` where ``dot(q, ref) < 0`` (into ``ref``'s hemisphere).

    Parameters
    ----------
    q : (..., 4) quaternions (not normalised here).
    ref : (4,) or (..., 4) broadcastable reference(s).
    """
    a = _last_dim(q, "q", 4, "w, x, y, z")
    r = _last_dim(ref, "ref", 4, "w, x, y, z")
    # The sign of the dot product, on copies scaled by powers of two: no overflow for huge q.
    d = np.sum(_scaled(a)[0] * _scaled(r)[0], axis=-1, keepdims=True)
    return np.asarray(np.where(d < 0, -a, a), dtype=np.float64)


def make_continuous(q: ArrayLike, ref: ArrayLike | None = None) -> FloatArray:
    """Flip signs along a sequence ``(T, 4)`` so that consecutive samples have ``dot >= 0``.

    The first sample is put in ``ref``'s hemisphere when ``ref`` (4,) is given, else kept. Useful to
    clean a demonstration whose stored sign switches; the learner itself aligns every sample to the
    chart's base (:func:`align_signs`), which does not depend on the order of samples.
    """
    a = _last_dim(q, "q", 4, "w, x, y, z")
    if a.ndim != 2:
        raise ValueError(f"q must be a sequence of shape (T, 4), got {a.shape}")
    if a.shape[0] == 0:
        return a.copy()
    step = np.ones(a.shape[0])
    b = _scaled(a)[0]  # signs of dot products only: scaled by powers of two, no overflow
    if ref is not None:
        r = _last_dim(ref, "ref", 4, "w, x, y, z").reshape(4)
        step[0] = -1.0 if float(b[0] @ _scaled(r)[0]) < 0 else 1.0
    step[1:] = np.where(np.sum(b[1:] * b[:-1], axis=1) < 0, -1.0, 1.0)
    return np.asarray(np.cumprod(step)[:, None] * a, dtype=np.float64)


def mean_quaternion(q: ArrayLike, weights: ArrayLike | None = None) -> FloatArray:
    """Weighted mean orientation (Markley et al. 2007): top eigenvector of ``sum w_i q_i q_i^T``.

    Sign invariant in every ``q_i``. Returns a unit ``(4,)`` with its first non-negligible component
    positive (``w >= 0`` usually).

    Parameters
    ----------
    q : (n, 4) quaternions (normalised here).
    weights : (n,) non-negative weights, not all zero (only their ratios matter); default equal.

    Raises
    ------
    ValueError
        Bad shapes or values, or no unique mean (the top two eigenvalues tie, e.g. orientations
        spread evenly over 180 degrees).
    """
    a = _last_dim(q, "q", 4, "w, x, y, z")
    if a.ndim != 2:
        raise ValueError(f"q must have shape (n, 4), got {a.shape}")
    if a.shape[0] == 0:
        raise ValueError("q is empty: no quaternions to average")
    u = quat_normalize(a)
    if weights is None:
        w = np.ones(u.shape[0])
    else:
        w = as_finite(weights, "weights").reshape(-1)
        if w.shape[0] != u.shape[0]:
            raise ValueError(f"weights has {w.shape[0]} entries for {u.shape[0]} quaternions")
        if np.any(w < 0) or not np.any(w > 0):
            raise ValueError("weights must be non-negative and not all zero")
        # Only their ratios matter: scaled by a power of two (exact) so that their largest is
        # in [0.5, 1) and sum w_i q_i q_i^T cannot overflow (or underflow) however large they are.
        w = np.ldexp(w, -int(np.frexp(np.max(w))[1]))
    M = (u * w[:, None]).T @ u
    lam, V = np.linalg.eigh(M)
    if lam[-1] - lam[-2] <= 1e-10 * lam[-1]:
        raise ValueError("the mean orientation is not unique (the orientations spread too widely)")
    return _canonical(V[:, -1])


def right_jacobian(v: ArrayLike) -> FloatArray:
    """Right Jacobian of the rotation exponential, ``(..., 3) -> (..., 3, 3)``.

    ``exp(v + d) ~ exp(v) * exp(J_r(v) d)`` to first order in ``d``:
    ``J_r = I - (1 - cos t) / t^2 [v]x + (t - sin t) / t^3 [v]x^2``, ``t = |v|``. Beyond one full
    turn (``t > 2 pi``) it is evaluated on the unit axis ``u = v / t`` and the half angle
    ``h = t / 2``, ``I - sin^2 h / h [u]x + (1 - sin h cos h / h) [u]x^2``: the same matrix,
    without the overflow of ``t^3`` and ``|v|^2`` (or of ``t``) for huge ``v``.
    """
    a = _last_dim(v, "v", 3, "rotation vector")
    b, nb, e = _scaled(a)
    with np.errstate(over="ignore"):
        t = np.ldexp(nb, e)
    turns = ~(t <= 2.0 * np.pi)
    if np.any(turns):  # the axis form where t is large; the rows below are evaluated on u
        u = b / np.where(nb > 0, nb, 1.0)[..., None]
        a = np.where(turns[..., None], u, a)
        # In the half angle h = t / 2 (finite for any finite v, t itself may overflow):
        # (1 - cos t) / t = sin^2 h / h and 1 - sin t / t = 1 - sin h cos h / h.
        h = np.where(turns, np.ldexp(nb, e - 1), 1.0)
        c1_big = np.sin(h) ** 2 / h
        c2_big = 1.0 - np.sin(h) * np.cos(h) / h
        t = np.where(turns, 0.0, t)
    c1 = 0.5 * np.sinc(t / (2.0 * np.pi)) ** 2  # (1 - cos t) / t^2 = 2 sin^2(t/2) / t^2
    t2 = t * t
    safe = np.where(t < 1e-2, 1.0, t)
    series = 1.0 / 6.0 - t2 / 120.0 + t2 * t2 / 5040.0
    c2 = np.where(t < 1e-2, series, (safe - np.sin(safe)) / safe**3)
    if np.any(turns):
        c1 = np.where(turns, c1_big, c1)
        c2 = np.where(turns, c2_big, c2)
    x, y, z = np.moveaxis(a, -1, 0)
    zero = np.zeros_like(x)
    Kx = np.stack(
        [np.stack([zero, -z, y], -1), np.stack([z, zero, -x], -1), np.stack([-y, x, zero], -1)],
        axis=-2,
    )
    return np.asarray(
        np.eye(3) - c1[..., None, None] * Kx + c2[..., None, None] * (Kx @ Kx), dtype=np.float64
    )


def _check_within(ref: FloatArray, q: ArrayLike, name: str, what: str) -> None:
    """``ValueError`` naming the first orientation of ``q`` farther than MAX_CHART_ANGLE from
    ``ref``."""
    ang = quat_angle(ref, q)
    bad = ang > MAX_CHART_ANGLE
    if np.any(bad):
        at = tuple(int(i) for i in np.argwhere(bad)[0])
        where = f" at index {at}" if at else ""
        raise ValueError(
            f"{name} has an orientation{where} {np.degrees(ang[bad].flat[0]):.1f} degrees from "
            f"{what}; "
            f"at most {np.degrees(MAX_CHART_ANGLE):.0f} degrees are supported (the tangent chart "
            "wraps at 180 degrees)"
        )


def _renamed(exc: ValueError, names: dict[str, str]) -> ValueError:
    """``exc`` with the model's argument name it starts with (``mu_bar``, ``sigma_bars``, ...)
    replaced by the pose API's (``pose_bar``, ``left_poses``, ...)."""
    msg = str(exc)
    for old, new in sorted(names.items(), key=lambda kv: -len(kv[0])):
        if msg.startswith(old) and old != new:
            return ValueError(new + msg[len(old) :])
    return exc


def _model_keywords(model: str, model_kw: dict[str, Any]) -> None:
    """Refuse keywords the chosen model does not take (a ValueError naming them)."""
    cls: type[Any] = {"instant": InstantKMP, "batch": KMP, "mixture": MixtureKMP}[model]
    if model == "mixture":
        return  # (MixtureKMP names unknown local keywords itself)
    own = set(inspect.signature(cls.__init__).parameters) - {"self", "ref", "kh"}
    unknown = sorted(set(model_kw) - own)
    if unknown:
        raise ValueError(
            f"unknown parameter(s) {', '.join(unknown)} for model={model!r}; expected some of "
            f"{', '.join(sorted(own))}"
        )


# ---------------------------------------------------------------------------- tangent chart
@dataclass(frozen=True, eq=False)
class TangentChart:
    """The tangent space of orientations at a base ``q0``: ``q -> log(q0^-1 * q)``.

    Parameters
    ----------
    q0 : (4,) base orientation (normalised on construction).
    """

    q0: FloatArray

    def __post_init__(self) -> None:
        q0 = quat_normalize(self.q0, "q0")
        if q0.shape != (4,):
            raise ValueError(f"q0 must have shape (4,), got {q0.shape}")
        q0.setflags(write=False)
        object.__setattr__(self, "q0", q0)

    @classmethod
    def from_quaternions(cls, q: ArrayLike, weights: ArrayLike | None = None) -> TangentChart:
        """The chart at the (weighted) mean orientation of ``q`` (n, 4)."""
        return cls(mean_quaternion(q, weights))

    def log(self, q: ArrayLike) -> FloatArray:
        """``(..., 4) -> (..., 3)``: ``log(q0^-1 * q)``, ``q`` aligned to ``q0``'s hemisphere."""
        r = quat_multiply(quat_conjugate(self.q0), quat_normalize(q))
        return quat_log(r)  # quat_log takes w >= 0: the same as aligning q to q0 first

    def exp(self, v: ArrayLike) -> FloatArray:
        """``(..., 3) -> (..., 4)``: ``q0 * exp(v)``, unit, in ``q0``'s hemisphere if |v| <= pi."""
        return quat_multiply(self.q0, quat_exp(v))

    def angle(self, q: ArrayLike) -> FloatArray:
        """Angle (radians) from ``q0`` to ``q``, ``(..., 4) -> (...)``; keep it well below pi."""
        return quat_angle(self.q0, q)

    def check(self, q: ArrayLike, name: str = "q") -> None:
        """``ValueError`` when an orientation ``q`` (..., 4) is more than :data:`MAX_CHART_ANGLE`
        from ``q0`` (the chart cannot represent it reliably)."""
        _check_within(self.q0, q, name, "the chart's base orientation (mean of the demonstrations)")

    def to_tangent(self, poses: ArrayLike) -> FloatArray:
        """Poses ``(..., 7)`` to tangent coordinates ``[p; v]`` ``(..., 6)``."""
        P = _pose_array(poses, "poses")
        return np.concatenate([P[..., :3], self.log(P[..., 3:])], axis=-1)

    def from_tangent(self, x: ArrayLike) -> FloatArray:
        """Tangent coordinates ``(..., 6)`` to poses ``(..., 7)`` (unit quaternions)."""
        a = _last_dim(x, "x", 6, "x, y, z, v_x, v_y, v_z")
        return np.concatenate([a[..., :3], self.exp(a[..., 3:])], axis=-1)

    def local_covariance(self, x: ArrayLike, cov: ArrayLike) -> FloatArray:
        """Express a chart covariance ``(..., 6, 6)`` at ``x`` ``(..., 6)`` in the local frame.

        The rotation part becomes the covariance of ``delta`` in ``q = q_x * exp(delta)``
        (first order): ``J cov J^T`` with ``J = diag(I_3, J_r(v))``.
        """
        a = _last_dim(x, "x", 6, "x, y, z, v_x, v_y, v_z")
        C = as_finite(cov, "cov")
        if C.shape != (*a.shape, 6):
            raise ValueError(f"cov must have shape {(*a.shape, 6)}, got {C.shape}")
        J = np.zeros((*a.shape[:-1], 6, 6))
        J[..., :3, :3] = np.eye(3)
        J[..., 3:, 3:] = right_jacobian(a[..., 3:])
        with np.errstate(over="ignore", invalid="ignore"):
            out = J @ C @ np.swapaxes(J, -1, -2)
            out = 0.5 * (out + np.swapaxes(out, -1, -2))
        if not np.all(np.isfinite(out)):
            raise ValueError("the local covariance overflows (cov too large for double precision)")
        return np.asarray(out, dtype=np.float64)


def canonicalize_pose_inputs(s: ArrayLike, q_ref: ArrayLike, name: str = "s") -> FloatArray:
    """Pose inputs ``(..., 7)`` with the quaternion part normalised and aligned to ``q_ref`` (4,).

    ``[p; q]`` and ``[p; -q]`` map to the same input, so the Euclidean kernel sees them as one.
    ``name`` is the argument's name in error messages.
    """
    P = _pose_array(s, name)
    ref = quat_normalize(q_ref, "q_ref")
    P[..., 3:] = align_signs(P[..., 3:], ref)
    return P


# ---------------------------------------------------------------------------- the model
class PoseViaPoint(NamedTuple):
    """A desired pose: input ``s`` (I,) (canonicalised when it is a pose), ``pose`` (7,), and
    ``sigma`` (6, 6) in the chart's coordinates."""

    s: FloatArray
    pose: FloatArray
    sigma: FloatArray


ModelName = Literal["instant", "batch", "mixture"]


class PoseKMP:
    """A KMP model over poses: learns ``[p; log(q0^-1 q)]`` (6-D) and predicts 7-D poses.

    Build it with :meth:`from_demos`, or wrap a model already fitted on 6-D tangent outputs.

    Parameters
    ----------
    model : KMP, InstantKMP or MixtureKMP
        A model with output dimension 6 (``[p; v]`` in ``chart``'s coordinates).
    chart : TangentChart
        The orientation chart the outputs are expressed in.
    input_q_ref : (4,) array or None
        When given, inputs are 7-D poses canonicalised against this orientation
        (:func:`canonicalize_pose_inputs`); ``model`` must have input dimension 7.

    Attributes
    ----------
    model, chart, input_q_ref : as given.
    """

    def __init__(
        self, model: Model, chart: TangentChart, input_q_ref: ArrayLike | None = None
    ) -> None:
        if not isinstance(model, (KMPBase, MixtureKMP)):
            raise ValueError(
                f"model must be a KMP, InstantKMP or MixtureKMP, got {type(model).__name__}"
            )
        if model.output_dim != 6:
            raise ValueError(
                f"model must have 6-D outputs [p; v] (position + tangent rotation), got "
                f"{model.output_dim}"
            )
        if not isinstance(chart, TangentChart):
            raise ValueError(f"chart must be a TangentChart, got {type(chart).__name__}")
        self.model = model
        self.chart = chart
        self.input_q_ref: FloatArray | None = None
        if input_q_ref is not None:
            if model.input_dim != 7:
                raise ValueError(
                    f"pose inputs need a model with input dimension 7, got {model.input_dim}"
                )
            ref = quat_normalize(input_q_ref, "input_q_ref")
            if ref.shape != (4,):
                raise ValueError(f"input_q_ref must have shape (4,), got {ref.shape}")
            ref.setflags(write=False)
            self.input_q_ref = ref

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_demos(
        cls,
        inputs: Sequence[ArrayLike],
        poses: Sequence[ArrayLike],
        model: ModelName = "instant",
        n_points: int = 100,
        n_components: int = 8,
        random_state: int | None = 0,
        *,
        kh: float,
        pose_input: bool | None = None,
        **model_kw: Any,
    ) -> PoseKMP:
        """Learn a pose model from demonstrations.

        Parameters
        ----------
        inputs : list of (T_h, I) arrays ((T_h,) for time)
            Time, any input, or 7-D poses ``[p; q]`` (see ``pose_input``).
        poses : list of (T_h, 7) arrays
            Demonstrated poses; quaternion signs may be arbitrary, also within a demo.
        model : {"instant", "batch", "mixture"}
            :class:`~ikmp.InstantKMP`, :class:`~ikmp.KMP` or :class:`~ikmp.MixtureKMP`.
        n_points, n_components, random_state
            As for :meth:`ikmp.ReferenceTrajectory.from_demos` (``N``, GMM components, EM seed);
            ``random_state`` also seeds a mixture's random division.
        kh : float
            Kernel parameter, in 1 / (input unit)^2.
        pose_input : bool or None
            Treat inputs as 7-D poses and canonicalise them (:func:`canonicalize_pose_inputs`)
            against the mean orientation of the demonstrated inputs. ``None``: when ``I == 7``.
            The reference inputs are then the phase-aligned mean of the canonicalised inputs (as
            in ``ReferenceTrajectory.from_demos``) with their quaternion part normalised.
        **model_kw
            Further keywords of the model (``lambda_mean``, ``lambda_cov``, ``alpha``, ``zeta``,
            ``n_models``, ...).
        """
        if model not in ("instant", "batch", "mixture"):
            raise ValueError(f"model must be 'instant', 'batch' or 'mixture', got {model!r}")
        _model_keywords(model, model_kw)
        n_points = as_count(n_points, "n_points", 2, MAX_POINTS)
        inputs, poses = demo_list(inputs, "inputs"), demo_list(poses, "poses")
        if len(inputs) == 0 or len(inputs) != len(poses):
            raise ValueError(
                f"need as many input as pose demonstrations (>= 1), got {len(inputs)} and "
                f"{len(poses)}"
            )
        S_list: list[FloatArray] = []
        P_list: list[FloatArray] = []
        for h, (s_h, p_h) in enumerate(zip(inputs, poses, strict=True)):
            s_a = as_finite(s_h, f"inputs[{h}]")
            if s_a.ndim == 1:
                s_a = s_a[:, None]
            if s_a.ndim != 2:
                raise ValueError(f"inputs[{h}] must have shape (T, I), got {s_a.shape}")
            p_raw = as_finite(p_h, f"poses[{h}]")
            if p_raw.ndim != 2 or p_raw.shape[1] != 7:
                raise ValueError(
                    f"poses[{h}] must have shape (T, 7) (x, y, z, qw, qx, qy, qz), got "
                    f"{p_raw.shape}"
                )
            if S_list and s_a.shape[1] != S_list[0].shape[1]:
                raise ValueError(
                    f"demo {h} has input dimension {s_a.shape[1]}, demo 0 has {S_list[0].shape[1]}"
                )
            S_list.append(s_a)
            P_list.append(_pose_array(p_raw, f"poses[{h}]"))
        I = S_list[0].shape[1]
        if pose_input is None:
            pose_input = I == 7
        elif pose_input and I != 7:
            raise ValueError(f"pose_input=True needs 7-D inputs [p; q], got input dimension {I}")

        chart = TangentChart.from_quaternions(np.concatenate([p[:, 3:] for p in P_list]))
        for h, p in enumerate(P_list):
            chart.check(p[:, 3:], f"poses[{h}]")
        outs = [chart.to_tangent(p) for p in P_list]
        q_ref: FloatArray | None = None
        s_query: FloatArray | None = None
        if pose_input:
            S_list = [_pose_array(s, f"inputs[{h}]") for h, s in enumerate(S_list)]
            q_ref = mean_quaternion(np.concatenate([s[:, 3:] for s in S_list]))
            for h, s in enumerate(S_list):
                _check_within(q_ref, s[:, 3:], f"inputs[{h}]", _INPUT_REF)
            S_list = [canonicalize_pose_inputs(s, q_ref) for s in S_list]
            grid = np.linspace(0.0, 1.0, n_points)
            s_query = np.mean(
                [
                    np.stack(
                        [np.interp(grid, np.linspace(0.0, 1.0, len(s)), s[:, j]) for j in range(7)],
                        axis=1,
                    )
                    for s in S_list
                ],
                axis=0,
            )
            s_query[:, 3:] = quat_normalize(s_query[:, 3:], "mean input quaternion")
        ref = ReferenceTrajectory.from_demos(
            S_list,
            outs,
            n_points=n_points,
            n_components=n_components,
            random_state=random_state,
            s_query=s_query,
        )
        m: Model
        if model == "instant":
            m = InstantKMP(ref, kh=kh, **model_kw)
        elif model == "batch":
            m = KMP(ref, kh=kh, **model_kw)
        else:
            m = MixtureKMP(ref, random_state=random_state, kh=kh, **model_kw)
        return cls(m, chart, q_ref)

    # ------------------------------------------------------------------ properties
    @property
    def q0(self) -> FloatArray:
        """Base orientation ``(4,)`` of the output chart."""
        return self.chart.q0

    @property
    def pose_input(self) -> bool:
        """Whether inputs are 7-D poses (canonicalised)."""
        return self.input_q_ref is not None

    @property
    def input_dim(self) -> int:
        """``I``."""
        return self.model.input_dim

    @property
    def reference(self) -> ReferenceTrajectory:
        """The learned reference over ``[p; v]`` (6-D), before any desired point."""
        return self.model.ref

    @property
    def via_points(self) -> dict[int, PoseViaPoint]:
        """The desired poses by id (copies)."""
        return {
            k: PoseViaPoint(v.s, self.chart.from_tangent(v.mu), v.sigma)
            for k, v in self.model.via_points.items()
        }

    def reference_poses(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """The reference as poses: inputs (N, I), poses (N, 7), chart covariances (N, 6, 6)."""
        ref = self.reference
        return ref.s.copy(), self.chart.from_tangent(ref.mu), ref.sigma.copy()

    def canonical_inputs(self, s: ArrayLike, name: str = "s") -> FloatArray:
        """Inputs as the model sees them, ``(Q, I)``: pose inputs normalised and sign-aligned."""
        S = as_inputs(s, name, self.input_dim)
        if self.input_q_ref is not None:
            S = canonicalize_pose_inputs(S, self.input_q_ref, name)
        return S

    def clone(self, **params: Any) -> PoseKMP:
        """The same pose model with hyperparameters ``params`` changed (desired points kept)."""
        return PoseKMP(self.model.clone(**params), self.chart, self.input_q_ref)

    # ------------------------------------------------------------------ desired poses
    def _one_input(self, s_bar: ArrayLike, name: str = "s_bar") -> FloatArray:
        S = self.canonical_inputs(s_bar, name)
        if S.shape[0] != 1:
            raise ValueError(f"{name} must be a single input, got {S.shape[0]}")
        if self.input_q_ref is not None:
            _check_within(self.input_q_ref, S[0, 3:], name, _INPUT_REF)
        return S[0]

    def _tangent(self, pose_bar: ArrayLike, name: str = "pose_bar") -> FloatArray:
        P = _pose_array(pose_bar, name)
        if P.shape != (7,):
            raise ValueError(f"{name} must have shape (7,), got {P.shape}")
        self.chart.check(P[3:], name)
        return self.chart.to_tangent(P)

    def _check_point(
        self,
        s_bar: ArrayLike,
        pose_bar: ArrayLike,
        sigma_bar: ArrayLike | None,
        names: tuple[str, str, str] = ("s_bar", "pose_bar", "sigma_bar"),
    ) -> ViaPoint:
        """The desired point as the model takes it, ``[p; v]`` (6-D), validated by the model's own
        checks without changing anything; ``names``: the arguments' names in error messages."""
        s = self._one_input(s_bar, names[0])
        mu = self._tangent(pose_bar, names[1])
        base = self.model.models[0] if isinstance(self.model, MixtureKMP) else self.model
        try:
            return base._check_point(s, mu, sigma_bar)
        except ValueError as exc:  # s passed: the refusal names mu_bar (too large) or sigma_bar
            raise _renamed(exc, {"mu_bar": names[1], "sigma_bar": names[2]}) from None

    def add_via_point(
        self, s_bar: ArrayLike, pose_bar: ArrayLike, sigma_bar: ArrayLike | None = None
    ) -> int:
        """Add a desired pose.

        Parameters
        ----------
        s_bar : (I,) input (a scalar time when I == 1; a pose ``[p; q]`` for pose inputs).
        pose_bar : (7,) desired pose; the sign of its quaternion does not matter.
        sigma_bar : (6, 6) covariance over ``[p; v]`` (chart coordinates), or a scalar ``c`` for
            ``c I``; default ``1e-9 I``.

        Returns
        -------
        int
            The id for :meth:`move_via_point` and :meth:`remove_via_point`.
        """
        s = self._one_input(s_bar)
        mu = self._tangent(pose_bar)
        try:
            return self.model.add_via_point(s, mu, sigma_bar)
        except ValueError as exc:
            raise _renamed(exc, {"mu_bar": "pose_bar"}) from None

    def add_via_points(
        self,
        s_bars: ArrayLike,
        pose_bars: ArrayLike,
        sigma_bars: ArrayLike | None = None,
        names: tuple[str, str, str] = ("s_bars", "pose_bars", "sigma_bars"),
    ) -> list[int]:
        """Add several desired poses at once (one solve after the last, see
        :meth:`ikmp.KMP.add_via_points`).

        Parameters
        ----------
        s_bars : (k, I) inputs ((k,) for time).
        pose_bars : (k, 7) desired poses.
        sigma_bars : (k, 6, 6) chart covariances, one (6, 6) for all, or a scalar ``c``.
        names : the arguments' names in error messages.
        """
        S = self.canonical_inputs(s_bars, names[0])
        P = _pose_array(pose_bars, names[1])
        k = S.shape[0]
        if P.shape != (k, 7):
            raise ValueError(f"{names[1]} must have shape ({k}, 7) for {k} input(s), got {P.shape}")
        if self.input_q_ref is not None:
            _check_within(self.input_q_ref, S[:, 3:], names[0], _INPUT_REF)
        self.chart.check(P[:, 3:], names[1])
        try:
            return self.model.add_via_points(S, self.chart.to_tangent(P), sigma_bars)
        except ValueError as exc:
            raise _renamed(exc, {"mu_bars": names[1], "sigma_bars": names[2]}) from None

    def move_via_point(self, vid: int, pose_bar: ArrayLike) -> None:
        """Change only the desired pose (7,) of point ``vid``."""
        mu = self._tangent(pose_bar)
        try:
            self.model.move_via_point(vid, mu)
        except ValueError as exc:
            raise _renamed(exc, {"mu_bar": "pose_bar"}) from None

    def remove_via_point(self, vid: int) -> None:
        """Remove point ``vid``."""
        self.model.remove_via_point(vid)

    def remove_via_points(self, vids: Sequence[int]) -> None:
        """Remove several points at once (see :meth:`ikmp.KMP.remove_via_points`)."""
        self.model.remove_via_points(vids)

    # ------------------------------------------------------------------ prediction
    def predict(
        self, s: ArrayLike, frame: Literal["chart", "local"] = "chart"
    ) -> tuple[FloatArray, FloatArray]:
        """Predicted poses and their covariances.

        Parameters
        ----------
        s : (Q, I) queries ((Q,) for time; (7,) or (Q, 7) for pose inputs).
        frame : {"chart", "local"}
            Coordinates of the covariance: the chart's ``[p; v]``, or position plus the rotation
            perturbation ``delta`` of the predicted orientation, ``q = q_pred * exp(delta)``.

        Returns
        -------
        poses : (Q, 7) array, unit quaternions (in ``q0``'s hemisphere while ``|v| <= pi``)
        cov : (Q, 6, 6) array (m^2, m rad, rad^2)
        """
        if frame not in ("chart", "local"):
            raise ValueError(f"frame must be 'chart' or 'local', got {frame!r}")
        mean, cov = self.model.predict(self.canonical_inputs(s))
        if frame == "local":
            cov = self.chart.local_covariance(mean, cov)
        return self.chart.from_tangent(mean), cov

    def predict_mean(self, s: ArrayLike) -> FloatArray:
        """Predicted poses ``(Q, 7)`` (unit quaternions)."""
        return self.chart.from_tangent(self.model.predict_mean(self.canonical_inputs(s)))

    def __repr__(self) -> str:
        kind = type(self.model).__name__
        return (
            f"PoseKMP({kind}, I={self.input_dim}, pose_input={self.pose_input}, "
            f"q0={np.round(self.q0, 4).tolist()})"
        )


# ---------------------------------------------------------------------------- the dual-arm task
class DualArmPrediction(NamedTuple):
    """Poses ``(Q, 7)`` and chart covariances ``(Q, 6, 6)`` of both arms at ``Q`` times."""

    right: FloatArray
    right_cov: FloatArray
    left: FloatArray
    left_cov: FloatArray


@dataclass
class _Pair:
    right_id: int
    left_id: int
    right_pose: FloatArray


class DualArmPoseKMP:
    """The dual-arm transport of the paper's Section VI-C: two pose models in a chain.

    The right arm learns time -> its pose (``I = 1``); the left arm learns the right arm's pose ->
    its own pose (``I = 7``, pose inputs). A prediction at times ``t`` predicts the right arm's
    poses and feeds their means to the left model as inputs. A desired point of the task is a pair
    of desired points: ``(t, right pose)`` for the right arm and ``(right pose, left pose)`` for
    the left arm.

    The left arm's covariance is conditional on the right arm's predicted mean pose; the right
    arm's uncertainty is not propagated through it.

    Parameters
    ----------
    right : PoseKMP with time input (``input_dim == 1``).
    left : PoseKMP with pose inputs (``pose_input``).
    """

    def __init__(self, right: PoseKMP, left: PoseKMP) -> None:
        if not isinstance(right, PoseKMP) or not isinstance(left, PoseKMP):
            raise ValueError("right and left must be PoseKMP models")
        if right.input_dim != 1:
            raise ValueError(f"the right arm's model must have time input, got I={right.input_dim}")
        if not left.pose_input:
            raise ValueError("the left arm's model must take 7-D poses as input (pose_input)")
        self.right = right
        self.left = left
        self._pairs: dict[int, _Pair] = {}
        self._next_id = 0

    @classmethod
    def from_demos(
        cls,
        times: Sequence[ArrayLike],
        right_poses: Sequence[ArrayLike],
        left_poses: Sequence[ArrayLike],
        model: ModelName = "mixture",
        n_points: int = 100,
        n_components: int = 8,
        random_state: int | None = 0,
        *,
        kh_right: float = 1.0,
        kh_left: float = 10.0,
        right_kw: dict[str, Any] | None = None,
        left_kw: dict[str, Any] | None = None,
    ) -> DualArmPoseKMP:
        """Learn both arms from synchronous demonstrations.

        Parameters
        ----------
        times : list of (T_h,) or (T_h, 1) arrays, seconds.
        right_poses, left_poses : lists of (T_h, 7) arrays, the arms' poses at those times (any
            quaternion signs). The left arm's inputs are ``right_poses``.
        model, n_points, n_components, random_state
            As for :meth:`PoseKMP.from_demos`, for both arms. The default is the paper's choice:
            a mixture of 4 instant KMPs over ``N = 100`` points.
        kh_right : float
            Kernel parameter of the right arm, 1 / s^2 (default: length scale 1 s).
        kh_left : float
            Kernel parameter of the left arm over the right arm's canonicalised pose, in 1 / m^2
            for the position (the quaternion part counts ~half the angle in radians, see the
            module docstring; default: length scale ~0.3 m).
        right_kw, left_kw : dict
            Further model keywords per arm (``lambda_mean``, ``lambda_cov``, ``n_models``, ...).

        Notes
        -----
        The paper's values (right ``kh = 0.0015``, ``lambda = 10``; left ``kh = 0.04``,
        ``lambda = 0.1``) are in its own, unstated units. In seconds and metres on
        ``ikmp.datasets.transport`` they over-smooth: the right arm's mean misses its own
        reference by up to 0.23 m and 54 degrees, and the hands' distance while carrying the
        0.30 m basket drops to 0.18 m. The defaults here give 11 mm (iKMP; 27 mm MiKMP) and a
        carry distance of 0.29-0.33 m after adapting to the bottom basket.
        """
        for name, kw in (("right_kw", right_kw), ("left_kw", left_kw)):
            if kw is not None and not isinstance(kw, dict):
                raise ValueError(f"{name} must be a dict of model keywords, got {kw!r}")
            reserved = sorted(set(kw or {}) & {"kh", "pose_input", "model", "n_points"})
            if reserved:
                raise ValueError(
                    f"{name} may not set {', '.join(reserved)} (arguments of from_demos itself: "
                    f"kh_right / kh_left, model, n_points)"
                )
        times = demo_list(times, "times")
        right_poses = demo_list(right_poses, "right_poses")
        left_poses = demo_list(left_poses, "left_poses")
        n = len(times)
        if len(right_poses) != n or len(left_poses) != n:
            raise ValueError(
                f"need as many demonstrations of each kind, got {n} times, {len(right_poses)} "
                f"right and {len(left_poses)} left pose sequences"
            )
        right = PoseKMP.from_demos(
            times,
            right_poses,
            model,
            n_points,
            n_components,
            random_state,
            kh=kh_right,
            pose_input=False,
            **(right_kw or {}),
        )
        left = PoseKMP.from_demos(
            right_poses,
            left_poses,
            model,
            n_points,
            n_components,
            random_state,
            kh=kh_left,
            pose_input=True,
            **(left_kw or {}),
        )
        return cls(right, left)

    @classmethod
    def from_transport(cls, demos: Any, **kw: Any) -> DualArmPoseKMP:
        """Learn both arms from :func:`ikmp.datasets.transport` demonstrations (a
        ``TransportDemos``); ``kw`` as for :meth:`from_demos`."""
        _transport_demos(demos, ("right", "left"))
        for arm in (demos.right, demos.left):
            _transport_demos(arm, ("inputs", "outputs"))
        if demos.left.inputs[0].shape[-1] != 7:
            raise ValueError("the left arm's demonstrations must have 7-D pose inputs")
        if len(demos.left.inputs) != len(demos.right.outputs):
            raise ValueError("the left and right arms have different numbers of demonstrations")
        for h, (a, b) in enumerate(zip(demos.left.inputs, demos.right.outputs, strict=True)):
            same = np.shape(a) == np.shape(b)
            if same:
                A, B = _pose_array(a, "left inputs"), _pose_array(b, "right poses")
                same = np.allclose(A[:, :3], B[:, :3]) and bool(
                    np.all(np.abs(np.sum(A[:, 3:] * B[:, 3:], axis=1)) > 1.0 - 1e-9)
                )
            if not same:
                raise ValueError(f"demo {h}: the left arm's inputs are not the right arm's poses")
        return cls.from_demos(demos.right.inputs, demos.right.outputs, demos.left.outputs, **kw)

    def clone(
        self, right: dict[str, Any] | None = None, left: dict[str, Any] | None = None
    ) -> DualArmPoseKMP:
        """The same task with the arms' hyperparameters changed (``right``, ``left``: keyword
        dicts as for :meth:`PoseKMP.clone`); desired points and ids are kept."""
        for name, kw in (("right", right), ("left", left)):
            if kw is not None and not isinstance(kw, dict):
                raise ValueError(f"{name} must be a dict of hyperparameters, got {kw!r}")
        new = DualArmPoseKMP(self.right.clone(**(right or {})), self.left.clone(**(left or {})))
        new._pairs = {
            k: _Pair(p.right_id, p.left_id, p.right_pose.copy()) for k, p in self._pairs.items()
        }
        new._next_id = self._next_id
        return new

    # ------------------------------------------------------------------ desired points
    @property
    def via_points(self) -> dict[int, tuple[float, FloatArray, FloatArray]]:
        """Desired points by id: ``(t, right pose (7,), left pose (7,))``."""
        rv, lv = self.right.via_points, self.left.via_points
        return {
            k: (float(rv[p.right_id].s[0]), rv[p.right_id].pose, lv[p.left_id].pose)
            for k, p in self._pairs.items()
        }

    def add_via_point(
        self,
        t: float,
        right_pose: ArrayLike,
        left_pose: ArrayLike,
        sigma_right: ArrayLike | None = None,
        sigma_left: ArrayLike | None = None,
    ) -> int:
        """Desire ``right_pose`` at time ``t`` and ``left_pose`` when the right arm is at
        ``right_pose``; ``sigma_*`` as in :meth:`PoseKMP.add_via_point`. Returns an id.

        On a ``ValueError`` nothing changes, bit for bit: the arguments of both arms are
        validated before either arm changes, and a numerical refusal of the left arm (an
        ill-conditioned set) undoes the right arm's point too (:meth:`_both_or_neither`).
        """
        # Every argument of both arms is validated before either arm changes.
        R = _pose_array(right_pose, "right_pose")
        self.right._check_point(t, R, sigma_right, ("t", "right_pose", "sigma_right"))
        self.left._check_point(R, left_pose, sigma_left, ("right_pose", "left_pose", "sigma_left"))
        ids: list[int] = []

        def change() -> None:
            ids.append(self.right.add_via_point(t, R, sigma_right))
            ids.append(self.left.add_via_point(R, left_pose, sigma_left))

        self._both_or_neither(change)
        rid, lid = ids
        vid = self._next_id
        self._pairs[vid] = _Pair(rid, lid, R)
        self._next_id += 1
        return vid

    def add_via_points(
        self,
        ts: ArrayLike,
        right_poses: ArrayLike,
        left_poses: ArrayLike,
        sigma_right: ArrayLike | None = None,
        sigma_left: ArrayLike | None = None,
    ) -> list[int]:
        """Several points of :meth:`add_via_point` at once: times ``ts`` (k,), poses (k, 7) of
        each arm, covariances as in :meth:`PoseKMP.add_via_points`; each arm solves once, after
        its last point. Returns the ids; on a ``ValueError`` nothing changes, bit for bit (both
        arms' models are restored together, :meth:`_both_or_neither`)."""
        R = _pose_array(right_poses, "right_poses")
        got: list[list[int]] = []

        def change() -> None:
            names_r = ("ts", "right_poses", "sigma_right")
            got.append(self.right.add_via_points(ts, R, sigma_right, names_r))
            names_l = ("right_poses", "left_poses", "sigma_left")
            got.append(self.left.add_via_points(R, left_poses, sigma_left, names_l))

        self._both_or_neither(change)
        ids = []
        for rid, lid, pose in zip(*got, R, strict=True):
            self._pairs[self._next_id] = _Pair(rid, lid, pose.copy())
            ids.append(self._next_id)
            self._next_id += 1
        return ids

    def move_via_point(
        self, vid: int, right_pose: ArrayLike | None = None, left_pose: ArrayLike | None = None
    ) -> None:
        """Drag the desired poses of point ``vid`` (either or both; the time stays).

        A new right pose is a drag for the right arm (only its mean changes) but a new *input* for
        the left arm: its desired point is removed and added again (eq. 5 anew), keeping its left
        pose unless ``left_pose`` is given. On a ``ValueError`` nothing changes, bit for bit, as in
        :meth:`add_via_point`.
        """
        pair = self._check_id(vid)
        if right_pose is None:
            if left_pose is not None:
                self.left.model.move_via_point(
                    pair.left_id, self.left._tangent(left_pose, "left_pose")
                )
            return
        # Every argument of both arms is validated before either arm changes.
        new_right = _pose_array(right_pose, "right_pose")
        self.right._tangent(new_right, "right_pose")
        old_left = self.left.via_points[pair.left_id]
        new_left = old_left.pose if left_pose is None else left_pose
        self.left._check_point(
            new_right, new_left, old_left.sigma, ("right_pose", "left_pose", "sigma_left")
        )
        ids: list[int] = []

        def change() -> None:
            self.right.move_via_point(pair.right_id, new_right)
            # Removed first: eq. (5) places the new point against the set without the old one
            # (added first, a drag of under zeta stacked on the old point's slot, kept the
            # reference point it replaced replaced, and the pair of stiff points a zeta apart
            # made every small drag a refit).
            self.left.remove_via_point(pair.left_id)
            ids.append(self.left.add_via_point(new_right, new_left, old_left.sigma))

        self._both_or_neither(change)
        pair.left_id, pair.right_pose = ids[0], new_right

    def remove_via_point(self, vid: int) -> None:
        """Remove point ``vid`` from both arms (or, on a ``ValueError``, from neither)."""
        pair = self._check_id(vid)

        def change() -> None:
            self.right.remove_via_point(pair.right_id)
            self.left.remove_via_point(pair.left_id)

        self._both_or_neither(change)
        del self._pairs[vid]

    def remove_via_points(self, vids: Sequence[int]) -> None:
        """Remove several points from both arms at once (each arm solving once), or, on a
        ``ValueError``, from neither."""
        ids = check_ids(vids, self._check_id)
        pairs = [self._pairs[v] for v in ids]

        def change() -> None:
            self.right.remove_via_points([p.right_id for p in pairs])
            self.left.remove_via_points([p.left_id for p in pairs])

        if ids:
            self._both_or_neither(change)
        for vid in ids:
            del self._pairs[vid]

    def _both_or_neither(self, change: Callable[[], None]) -> None:
        """Run ``change`` of both arms' models all or nothing (:func:`ikmp.kmp.all_or_nothing`)."""
        all_or_nothing((self.right.model, self.left.model), change)

    def _check_id(self, vid: int) -> _Pair:
        if (
            isinstance(vid, (bool, np.bool_))
            or not isinstance(vid, (int, np.integer))
            or vid not in self._pairs
        ):
            raise ValueError(f"unknown via-point id {vid!r}")
        return self._pairs[vid]

    # ------------------------------------------------------------------ prediction
    def predict(
        self, t: ArrayLike, frame: Literal["chart", "local"] = "chart"
    ) -> DualArmPrediction:
        """Both arms at times ``t`` (Q,): the right arm's prediction, then the left arm's given
        the right arm's mean poses. Covariances as in :meth:`PoseKMP.predict`."""
        right, right_cov = self.right.predict(t, frame)
        left, left_cov = self.left.predict(right, frame)
        return DualArmPrediction(right, right_cov, left, left_cov)

    def predict_mean(self, t: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Right and left poses ``(Q, 7)`` at times ``t`` (Q,)."""
        right = self.right.predict_mean(t)
        return right, self.left.predict_mean(right)

    def __repr__(self) -> str:
        return f"DualArmPoseKMP(right={self.right!r}, left={self.left!r})"


def _transport_demos(demos: Any, need: tuple[str, ...]) -> None:
    """Refuse what is not a ``TransportDemos`` (of :func:`ikmp.datasets.transport`): an object
    without the attributes ``need``."""
    if not all(hasattr(demos, a) for a in need):
        raise ValueError(
            f"demos must be a TransportDemos (ikmp.datasets.transport), got {type(demos).__name__}"
        )


def transport_desired_points(
    demos: Any, basket: Literal["top", "bottom"] = "bottom"
) -> dict[str, tuple[float, FloatArray, FloatArray]]:
    """The paper's three desired points of a transport: ``{"start", "pick", "place"}`` to
    ``(t, right pose (7,), left pose (7,))`` from a ``TransportDemos`` (nominal times and poses).

    ``basket="bottom"`` is the transport that was not demonstrated (new pick and place poses).
    """
    if basket not in ("top", "bottom"):
        raise ValueError(f"basket must be 'top' or 'bottom', got {basket!r}")
    _transport_demos(demos, ("times", "start", basket))
    events = getattr(demos, basket)
    out: dict[str, tuple[float, FloatArray, FloatArray]] = {
        "start": (float(demos.times["start"]), demos.start["right"], demos.start["left"])
    }
    for ev in ("pick", "place"):
        out[ev] = (float(demos.times[ev]), events[ev]["right"], events[ev]["left"])
    return {
        k: (t, np.array(r, dtype=float), np.array(lp, dtype=float)) for k, (t, r, lp) in out.items()
    }
