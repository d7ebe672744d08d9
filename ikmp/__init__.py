"""ikmp: instant kernelized movement primitives.

Learn a probabilistic reference trajectory from demonstrations (:class:`ReferenceTrajectory`),
then adapt it to desired points with :class:`KMP` (batch), :class:`InstantKMP` (incremental
block-inverse updates) or :class:`MixtureKMP` (local models fused by a Gaussian product).
Arrays are ``(n_samples, n_features)``; inputs ``(N, I)``, outputs ``(N, D)``, covariances
``(N, D, D)``.
"""

from __future__ import annotations

import importlib
from typing import Any

from ._blas import set_update_threads
from .instant import InstantKMP
from .kmp import KMP, KMPBase, NotPositiveDefinite
from .mixture import MixtureKMP, gaussian_product
from .reference import ReferenceTrajectory
from .viapoints import ViaPoint

__all__ = [
    "KMP",
    "InstantKMP",
    "KMPBase",
    "MixtureKMP",
    "NotPositiveDefinite",
    "ReferenceTrajectory",
    "ViaPoint",
    "datasets",
    "gaussian_product",
    "set_update_threads",
]
__version__ = "0.1.0"


def __getattr__(name: str) -> Any:
    # Submodules imported on first use, so that ``import ikmp`` stays light.
    if name in ("datasets", "bench", "baselines", "pose"):
        return importlib.import_module(f".{name}", __name__)
    raise AttributeError(f"module 'ikmp' has no attribute {name!r}")
