"""Input checks shared by the arm models and the test paths: a wrong value is a ``ValueError``
that names the argument (never a ``TypeError``, a silent cast or NaN results)."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

MIN_QUAT_NORM = 0.1
"""Quaternions are normalised; a norm below this is rejected (orientation undefined)."""


def real_array(x: ArrayLike, name: str) -> NDArray[np.float64]:
    """``x`` as a float array: real numbers only (no booleans, complex numbers, strings or
    mappings)."""
    if isinstance(x, (dict, str, bytes)):
        raise ValueError(f"{name} must be an array of real numbers, got {type(x).__name__}")
    try:
        a = np.asarray(x)
    except (TypeError, ValueError):  # ragged nesting
        raise ValueError(f"{name} must be a rectangular array of real numbers") from None
    if a.dtype.kind not in "iuf":
        raise ValueError(f"{name} must hold real numbers, got dtype {a.dtype}")
    return np.array(a, dtype=float)


def finite_array(x: ArrayLike, name: str, shape: tuple[int | None, ...]) -> NDArray[np.float64]:
    """A finite real array of ``shape`` (None: any length along that axis)."""
    a = real_array(x, name)
    if a.ndim != len(shape) or any(
        s is not None and s != n for s, n in zip(shape, a.shape, strict=True)
    ):
        want = str(tuple("T" if s is None else s for s in shape)).replace("'", "")
        raise ValueError(f"{name} must have shape {want}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains NaN or inf")
    return a


def flag(x: object, name: str) -> bool:
    """A boolean (``True``/``False`` or a NumPy bool; a string such as "no" is not one)."""
    if not isinstance(x, (bool, np.bool_)):
        raise ValueError(f"{name} must be True or False, got {x!r}")
    return bool(x)


def _number(x: object, name: str) -> float:
    """A real number (no booleans, strings or other objects), not yet checked to be finite."""
    if isinstance(x, (bool, np.bool_)) or not isinstance(x, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} must be a number, got {x!r}")
    return float(x)


def real(x: object, name: str) -> float:
    """A finite real number."""
    v = _number(x, name)
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {x!r}")
    return v


def positive(x: object, name: str) -> float:
    """A finite real number > 0."""
    v = _number(x, name)
    if not (math.isfinite(v) and v > 0.0):
        raise ValueError(f"{name} must be a finite number > 0, got {x!r}")
    return v


def count(x: object, name: str, low: int, high: int | None = None) -> int:
    """An integer in ``[low, high]`` (no booleans or floats)."""
    if isinstance(x, (bool, np.bool_)) or not isinstance(x, (int, np.integer)):
        raise ValueError(f"{name} must be an integer, got {x!r}")
    if x < low or (high is not None and x > high):
        bound = f">= {low}" if high is None else f"between {low} and {high}"
        raise ValueError(f"{name} must be {bound}, got {x}")
    return int(x)


def unit_quaternions(quat: ArrayLike, name: str) -> NDArray[np.float64]:
    """Quaternions ``(..., 4)`` (w x y z) normalised; a norm below :data:`MIN_QUAT_NORM` is
    refused."""
    qa = real_array(quat, name)
    if qa.shape[-1:] != (4,):
        raise ValueError(f"{name} must have 4 components (w, x, y, z), got shape {qa.shape}")
    if not np.all(np.isfinite(qa)):
        raise ValueError(f"{name} contains NaN or inf")
    # The norm of the rescaled quaternion (components past 1e154 would overflow its square).
    scale = np.max(np.abs(qa), axis=-1, keepdims=True)
    safe = np.where(scale > 0.0, scale, 1.0)
    n = scale * np.linalg.norm(qa / safe, axis=-1, keepdims=True)
    if np.any(n < MIN_QUAT_NORM):
        raise ValueError(
            f"{name} has a quaternion of norm < {MIN_QUAT_NORM} (orientation undefined)"
        )
    return qa / n
