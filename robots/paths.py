"""Smooth test paths in the world frame: a figure-eight, a drag bump and a basket transport.

Poses are (T, 7): position (m) + unit quaternion w x y z. Bad arguments raise ``ValueError``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from robots._checks import count, finite_array, positive, real, real_array, unit_quaternions
from robots._rotations import DOWN_WXYZ, axis_angle_quat, quat_multiply, quat_to_matrix

BASKET_HALF_WIDTH = 0.15
"""Half the distance between the two grasps on the basket, metres."""


def figure_eight(
    n: int = 200,
    center: ArrayLike = (0.45, 0.0, 0.4),
    half_width: float = 0.2,
    half_height: float = 0.1,
    tilt: float = 0.15,
) -> NDArray[np.float64]:
    """A closed figure-eight in the y-z plane in front of an arm based at the origin.

    Parameters
    ----------
    n : number of poses.
    center : (3,) centre, metres.
    half_width, half_height : half extents along y and z, metres.
    tilt : amplitude (rad) of a smooth tool tilt about x, around the downward orientation.

    Returns
    -------
    (n, 7) poses.
    """
    n = count(n, "n", 1)
    c = finite_array(center, "center", (3,))
    half_width, half_height = (
        positive(half_width, "half_width"),
        positive(half_height, "half_height"),
    )
    tilt = real(tilt, "tilt")
    s = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    pos = c + np.stack([np.zeros(n), half_width * np.sin(s), half_height * np.sin(2.0 * s)], axis=1)
    quat = quat_multiply(axis_angle_quat([1.0, 0.0, 0.0], tilt * np.sin(s)), DOWN_WXYZ)
    return np.hstack([pos, quat])


def bump(
    poses: ArrayLike, index: int, shift: ArrayLike = (0.0, 0.0, 0.03), width: float = 8.0
) -> NDArray[np.float64]:
    """A copy of a path with a smooth bump: a drag of the via-point at ``index``.

    Positions move by ``shift * exp(-(t - index)^2 / (2 width^2))`` (t the pose index), so the
    via-point moves by ``shift`` (m) and the far parts of the path do not move at all (in float64).
    """
    out = real_array(poses, "poses")
    if out.ndim != 2 or out.shape[1] not in (3, 7) or len(out) == 0:
        raise ValueError(f"poses must have shape (T, 7) or (T, 3) with T >= 1, got {out.shape}")
    if not np.all(np.isfinite(out)):
        raise ValueError("poses contain NaN or inf")
    index = count(index, "index", -(2**62), 2**62)  # (any pose index, even off the path)
    dp = finite_array(shift, "shift", (3,))
    width = positive(width, "width")
    t = np.arange(len(out), dtype=float)
    g = np.exp(-0.5 * ((t - index) / width) ** 2)
    out[:, :3] += g[:, None] * dp
    return out


def _min_jerk(u: NDArray[np.float64]) -> NDArray[np.float64]:
    return u**3 * (10.0 - 15.0 * u + 6.0 * u * u)


def transport(
    n: int = 100,
    start: ArrayLike = (0.45, -0.05, 0.12),
    end: ArrayLike = (0.6, 0.05, 0.2),
    lift: float = 0.25,
    yaw: float = np.deg2rad(10.0),
) -> NDArray[np.float64]:
    """A basket carried from ``start`` to ``end`` (world, metres), lifted by ``lift`` on the way.

    Minimum-jerk timing; the basket yaws smoothly from ``-yaw`` to ``+yaw`` (rad) about z.

    Returns
    -------
    (n, 7) basket centre poses.
    """
    n = count(n, "n", 1)
    p0, p1 = finite_array(start, "start", (3,)), finite_array(end, "end", (3,))
    lift, yaw = real(lift, "lift"), real(yaw, "yaw")
    u = _min_jerk(np.linspace(0.0, 1.0, n))
    pos = p0 + u[:, None] * (p1 - p0)
    pos[:, 2] += lift * np.sin(np.pi * u)
    quat = axis_angle_quat([0.0, 0.0, 1.0], yaw * (2.0 * u - 1.0))
    return np.hstack([pos, quat])


def grasp_poses(
    basket: ArrayLike, half_width: float = BASKET_HALF_WIDTH
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """World TCP poses of the right and left hands holding a basket by its two sides.

    Each hand points down (tool z along the basket's -z) and closes its fingers along the
    basket's y axis; the right hand grasps at basket y = -half_width, the left at +half_width.

    Parameters
    ----------
    basket : (T, 7) basket centre poses, or (T, 3) positions (basket axes = world axes).

    Returns
    -------
    right, left : (T, 7) poses.
    """
    B = real_array(basket, "basket")
    if B.ndim != 2 or B.shape[1] not in (3, 7):
        raise ValueError(f"basket must have shape (T, 7) or (T, 3), got {B.shape}")
    if not np.all(np.isfinite(B)):
        raise ValueError("basket contains NaN or inf")
    half_width = positive(half_width, "half_width")
    if B.shape[1] == 3:
        B = np.hstack([B, np.tile([1.0, 0.0, 0.0, 0.0], (len(B), 1))])
    quat = unit_quaternions(B[:, 3:], "basket quaternion")
    side = quat_to_matrix(quat)[:, :, 1] * half_width  # basket y axis, world frame
    hand = quat_multiply(quat, DOWN_WXYZ)
    right = np.hstack([B[:, :3] - side, hand])
    left = np.hstack([B[:, :3] + side, hand])
    return right, left
