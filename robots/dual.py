"""Two Pandas side by side for the dual-arm basket transport."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from robots._checks import flag
from robots.panda import IKResult, Panda


def _translation(x: float, y: float, z: float) -> NDArray[np.float64]:
    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


RIGHT_BASE: NDArray[np.float64] = _translation(0.0, -0.3, 0.0)
"""Default world pose of the right arm base: y = -0.3 m, facing +x, on the floor (z = 0)."""
LEFT_BASE: NDArray[np.float64] = _translation(0.0, 0.3, 0.0)
"""Default world pose of the left arm base: y = +0.3 m, facing +x, on the floor (z = 0)."""


@dataclass(frozen=True)
class DualIKResult:
    """Joint paths of both arms (see ``IKResult``)."""

    right: IKResult
    left: IKResult

    @property
    def ok(self) -> NDArray[np.bool_]:
        """(T,) both arms within tolerance."""
        return self.right.ok & self.left.ok

    @property
    def all_ok(self) -> bool:
        """Every pose of both paths reached."""
        return self.right.all_ok and self.left.all_ok


class DualArm:
    """Right and left Pandas facing +x, 0.6 m apart; the basket is carried in front, between them.

    Parameters
    ----------
    right_base, left_base : (4, 4) world poses of the bases; None: ``RIGHT_BASE``, ``LEFT_BASE``.
    **panda_kwargs : passed to both ``Panda`` (orientation, tolerances, max_iter).

    Attributes
    ----------
    right, left : the two arms; all targets and poses are in the world frame.
    """

    def __init__(
        self,
        right_base: ArrayLike | None = None,
        left_base: ArrayLike | None = None,
        **panda_kwargs: Any,
    ) -> None:
        self.right = Panda(RIGHT_BASE if right_base is None else right_base, **panda_kwargs)
        self.left = Panda(LEFT_BASE if left_base is None else left_base, **panda_kwargs)

    @property
    def arms(self) -> tuple[Panda, Panda]:
        """(right, left)."""
        return self.right, self.left

    def fk(
        self, q_right: ArrayLike, q_left: ArrayLike
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """World TCP poses (7,) or (T, 7) of the right and left arms."""
        return self.right.fk(q_right), self.left.fk(q_left)

    def ik_path(
        self,
        right_poses: ArrayLike,
        left_poses: ArrayLike,
        q0_right: ArrayLike | None = None,
        q0_left: ArrayLike | None = None,
        position_only: bool = False,
        *,
        warm_start: bool = True,
    ) -> DualIKResult:
        """Joint paths of both arms through their world pose paths (see ``Panda.ik_path``).

        Parameters
        ----------
        right_poses, left_poses : (T, 7) or (T, 3) world targets, the same T for both.
        """
        # Validate everything first: a bad left input must not leave the right arm's cache moved.
        warm_start = flag(warm_start, "warm_start")
        R = self.right.targets(right_poses, position_only)
        L = self.left.targets(left_poses, position_only)
        if len(R) != len(L):
            raise ValueError(f"right and left paths differ in length: {len(R)} vs {len(L)}")
        self.right.check_q(q0_right, "q0_right")
        self.left.check_q(q0_left, "q0_left")
        return DualIKResult(
            self.right.ik_path(R, q0_right, warm_start=warm_start),
            self.left.ik_path(L, q0_left, warm_start=warm_start),
        )

    def clear_cache(self) -> None:
        """Forget both arms' previous solutions."""
        self.right.clear_cache()
        self.left.clear_cache()
