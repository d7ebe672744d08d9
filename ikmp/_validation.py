"""Input checks shared by the library: every public entry point validates through here.

Each check raises a ``ValueError`` whose message names the offending argument and the problem.
"""

from __future__ import annotations

import math
from numbers import Real
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

#: Relative asymmetry ``||S - S^T|| / ||S||`` tolerated before a covariance is rejected.
SYMMETRY_RTOL = 1e-8


def _real_dtype(a: np.ndarray, name: str) -> None:
    """Reject dtypes whose conversion to float would be silent and wrong (complex, bool,
    strings, dates) and object arrays holding anything but real numbers."""
    kind = a.dtype.kind
    if kind == "O":
        bad = next(
            (e for e in a.flat if isinstance(e, (bool, np.bool_)) or not isinstance(e, Real)),
            None,
        )
        if bad is None:
            return
        raise ValueError(
            f"{name} must hold real numbers, got an element of type {type(bad).__name__}"
        )
    if kind == "c":
        raise ValueError(f"{name} must be real numbers, got complex values (dtype {a.dtype})")
    if kind == "b":
        raise ValueError(f"{name} must be real numbers, got booleans")
    if kind not in "iuf":
        raise ValueError(f"{name} must be numeric, got an array of dtype {a.dtype}")


def as_finite(x: ArrayLike, name: str) -> FloatArray:
    """Return ``x`` as a float64 array, rejecting NaN, inf and non-numeric input.

    Complex, boolean and string input is rejected rather than cast (a cast would drop the
    imaginary part or read text as numbers).
    """
    try:
        raw = np.asarray(x)
    except (TypeError, ValueError, OverflowError) as exc:
        raise ValueError(f"{name} must be numeric, got {type(x).__name__}: {exc}") from None
    _real_dtype(raw, name)
    try:
        a = np.array(raw, dtype=np.float64)
    except (TypeError, ValueError, OverflowError) as exc:
        raise ValueError(f"{name} must be numeric, got {type(x).__name__}: {exc}") from None
    if not np.isfinite(a).all():
        raise ValueError(f"{name} contains NaN or inf")
    return a


def positive(value: Any, name: str) -> float:
    """Return ``value`` as a float, rejecting anything that is not a finite real number > 0
    (booleans, strings, complex numbers and arrays included)."""
    if type(value) is float and math.isfinite(value) and value > 0.0:  # the common case
        return value
    if (
        isinstance(value, (bool, np.bool_, str, bytes))
        or np.iscomplexobj(value)
        or np.ndim(value) != 0
    ):
        raise ValueError(f"{name} must be a positive number, got {value!r}")
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a positive number, got {value!r}") from None
    if not np.isfinite(v) or v <= 0.0:
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    return v


def as_count(value: Any, name: str, low: int, high: int | None = None) -> int:
    """Return ``value`` as an int in ``[low, high]``, rejecting booleans, floats and strings."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name} must be an integer, got {value!r}")
    if value < low or (high is not None and value > high):
        bound = f">= {low}" if high is None else f"between {low} and {high}"
        raise ValueError(f"{name} must be {bound}, got {value}")
    return int(value)


def as_inputs(s: ArrayLike, name: str, input_dim: int | None = None) -> FloatArray:
    """Return inputs as ``(n, I)``.

    A scalar is one query. A 1-D array is ``n`` scalar inputs when ``input_dim`` is 1 (or unknown),
    and one ``I``-dimensional input when ``input_dim`` equals its length and is larger than 1.
    """
    a = as_finite(s, name)
    if a.ndim == 0:
        a = a.reshape(1, 1)
    elif a.ndim == 1:
        if input_dim is not None and input_dim > 1:
            if a.shape[0] != input_dim:
                raise ValueError(
                    f"{name} has {a.shape[0]} values; expected one {input_dim}-D input "
                    f"or an array of shape (n, {input_dim})"
                )
            a = a.reshape(1, input_dim)
        else:
            a = a.reshape(-1, 1)
    elif a.ndim != 2:
        raise ValueError(f"{name} must have shape (n, I), got {a.shape}")
    if a.shape[1] == 0:
        raise ValueError(f"{name} has no input columns (input dimension 0)")
    if input_dim is not None and a.shape[1] != input_dim:
        raise ValueError(f"{name} has input dimension {a.shape[1]}, expected {input_dim}")
    if a.shape[0] == 0:
        raise ValueError(f"{name} is empty")
    return a


def as_vector(x: ArrayLike, name: str, dim: int) -> FloatArray:
    """Return ``x`` as a ``(dim,)`` vector."""
    a = as_finite(x, name)
    a = a.reshape(-1) if a.ndim <= 1 else a
    if a.shape != (dim,):
        raise ValueError(f"{name} must have shape ({dim},), got {np.shape(x)}")
    return a


def as_spd(S: ArrayLike, name: str, dim: int, stacked: bool = False) -> FloatArray:
    """Return a symmetric positive definite ``(dim, dim)`` matrix (or ``(n, dim, dim)`` stack).

    Tiny but positive definite matrices (``1e-12 I``) are accepted; asymmetry beyond
    :data:`SYMMETRY_RTOL` (relative) is rejected, smaller asymmetry is symmetrised away.
    """
    a = as_finite(S, name)
    want = "(n, {0}, {0})" if stacked else "({0}, {0})"
    if (stacked and (a.ndim != 3 or a.shape[1:] != (dim, dim))) or (
        not stacked and a.shape != (dim, dim)
    ):
        raise ValueError(f"{name} must have shape {want.format(dim)}, got {a.shape}")
    aT = np.swapaxes(a, -1, -2)
    scale = np.max(np.abs(a), axis=(-2, -1), keepdims=True)
    if np.any(np.abs(a - aT) > SYMMETRY_RTOL * np.maximum(scale, np.finfo(float).tiny)):
        raise ValueError(f"{name} is not symmetric")
    a = 0.5 * (a + aT)
    # Cholesky on a rescaled copy: a tiny SPD matrix is still SPD.
    safe = np.maximum(scale, np.finfo(float).tiny)
    try:
        np.linalg.cholesky(a / safe)
    except np.linalg.LinAlgError:
        raise ValueError(f"{name} is not positive definite") from None
    return a


def kmp_hyperparameters(
    kh: Any, lambda_mean: Any, lambda_cov: Any, alpha: Any
) -> tuple[float, float, float, float]:
    """Validated ``(kh, lambda_mean, lambda_cov, alpha)`` of eq. (1), each a finite number > 0;
    ``lambda_cov=None`` is ``lambda_mean``."""
    lam_m = positive(lambda_mean, "lambda_mean")
    lam_c = lam_m if lambda_cov is None else positive(lambda_cov, "lambda_cov")
    a = positive(alpha, "alpha")
    if not 1e-150 <= a <= 1e150:
        raise ValueError(
            f"alpha (the scale of predicted covariances) must be between 1e-150 and 1e150, got "
            f"{a:g}: beyond, the precisions of eq. (17) overflow"
        )
    return positive(kh, "kh"), lam_m, lam_c, a
