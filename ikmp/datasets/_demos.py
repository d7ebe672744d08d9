"""The container of a set of demonstrations and its validation."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, TypeAlias

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

#: Most demonstrations a file may hold and a generator may make.
MAX_DEMOS = 10_000

#: Seed argument accepted by every generator (scikit-learn convention): an int seeds a fresh
#: ``numpy.random.default_rng``, a ``Generator`` is used as is, ``None`` draws fresh entropy.
RandomState: TypeAlias = int | np.random.Generator | None


def check_random_state(random_state: RandomState) -> np.random.Generator:
    """Return a ``numpy.random.Generator`` for ``random_state`` (int, Generator or None)."""
    if isinstance(random_state, np.random.Generator):
        return random_state
    if random_state is None or isinstance(random_state, (int, np.integer)):
        return np.random.default_rng(random_state)
    raise ValueError(
        f"random_state must be an int, a numpy.random.Generator or None, got {random_state!r}"
    )


def as_demo_array(a: ArrayLike, what: str, index: int) -> FloatArray:
    """Return one demonstration's inputs or outputs as a fresh float64 ``(T, n_features)`` array.

    A 1-D array is one feature (``(T,)`` -> ``(T, 1)``). Raises ``ValueError`` for non-numeric
    data (booleans included: ``True`` is not the number 1 in a demonstration), NaN/inf, a wrong
    number of axes or fewer than 2 samples.
    """
    try:
        raw = np.asarray(a)
    except (TypeError, ValueError, OverflowError) as exc:  # e.g. ragged nested lists
        raise ValueError(
            f"{what} of demo {index} is not a rectangular array of numbers ({exc})"
        ) from None
    if raw.dtype.kind == "b":
        raise ValueError(f"{what} of demo {index} must be real numbers, got booleans")
    if raw.dtype.kind not in "iuf":
        raise ValueError(
            f"{what} of demo {index} must be real numbers, got an array of dtype {raw.dtype}"
        )
    with np.errstate(over="ignore", invalid="ignore"):  # a huge longdouble becomes inf: refused
        arr = np.array(raw, dtype=np.float64)
    if arr.ndim == 1:
        arr = arr.reshape(-1, 1)
    if arr.ndim != 2:
        raise ValueError(
            f"{what} of demo {index} must be a 2-D array (n_samples, n_features), "
            f"got shape {arr.shape}"
        )
    if arr.shape[0] < 2:
        raise ValueError(
            f"demo {index} has {arr.shape[0]} sample(s): each demonstration needs at least 2 "
            f"samples"
        )
    if arr.shape[1] < 1:
        raise ValueError(f"{what} of demo {index} has no columns")
    if not np.all(np.isfinite(arr)):
        bad = int(np.argwhere(~np.isfinite(arr))[0, 0])
        raise ValueError(f"{what} of demo {index} contains NaN or inf (first at sample {bad})")
    return arr


def _demo_list(value: Any, what: str) -> list[Any]:
    """``value`` as a list of per-demonstration arrays: a list, tuple or other sequence, or an
    array whose first axis runs over the demonstrations (``(H, T, F)``)."""
    if isinstance(value, np.ndarray):
        if value.ndim == 0:
            raise ValueError(
                f"{what} must be a sequence of arrays (one per demonstration), got a 0-d array"
            )
        return list(value)
    if isinstance(value, (str, bytes)) or not isinstance(value, Sequence):
        raise ValueError(
            f"{what} must be a sequence of arrays (one per demonstration, e.g. a list), "
            f"got {type(value).__name__}"
        )
    return list(value)


def validate_demos(
    inputs: Sequence[ArrayLike], outputs: Sequence[ArrayLike]
) -> tuple[list[FloatArray], list[FloatArray]]:
    """Validate demonstrations and return them as lists of float64 arrays.

    Parameters
    ----------
    inputs : sequence of (T_h, I) arrays (or (T_h,) when I == 1)
    outputs : sequence of (T_h, D) arrays (or (T_h,) when D == 1)

    Raises
    ------
    ValueError
        ``inputs`` or ``outputs`` not a sequence (``None``, a generator), no demonstrations,
        differing numbers of input and output demos, NaN/inf, a demo shorter
        than 2 samples, inputs and outputs of one demo with different lengths, or input/output
        dimensions that differ across demos.
    """
    # a 3-D array (H, T, F) is accepted as H demos of equal length
    inputs, outputs = _demo_list(inputs, "inputs"), _demo_list(outputs, "outputs")
    if len(inputs) == 0:
        raise ValueError("no demonstrations: need at least one")
    if len(inputs) != len(outputs):
        raise ValueError(
            f"got {len(inputs)} input demonstrations but {len(outputs)} output demonstrations"
        )
    ins: list[FloatArray] = []
    outs: list[FloatArray] = []
    for h, (a, b) in enumerate(zip(inputs, outputs, strict=True)):
        x = as_demo_array(a, "inputs", h)
        y = as_demo_array(b, "outputs", h)
        if x.shape[0] != y.shape[0]:
            raise ValueError(
                f"demo {h} has {x.shape[0]} input samples but {y.shape[0]} output samples"
            )
        if h > 0 and x.shape[1] != ins[0].shape[1]:
            raise ValueError(
                f"input dimension differs across demos: demo {h} has {x.shape[1]}, "
                f"demo 0 has {ins[0].shape[1]}"
            )
        if h > 0 and y.shape[1] != outs[0].shape[1]:
            raise ValueError(
                f"output dimension differs across demos: demo {h} has {y.shape[1]}, "
                f"demo 0 has {outs[0].shape[1]}"
            )
        ins.append(x)
        outs.append(y)
    return ins, outs


def _check_names(names: Sequence[str], dim: int, what: str) -> tuple[str, ...]:
    """Column names or units: a sequence of ``dim`` strings, or empty."""
    if (
        isinstance(names, (str, bytes))
        or not isinstance(names, (Sequence, np.ndarray))
        or (isinstance(names, np.ndarray) and names.ndim != 1)
    ):
        raise ValueError(
            f"{what} must be a sequence of strings (e.g. a tuple), got {type(names).__name__}"
        )
    for n in names:
        if not isinstance(n, str):
            raise ValueError(f"{what} must hold strings, got an entry of type {type(n).__name__}")
    out = tuple(str(n) for n in names)
    if out and len(out) != dim:
        raise ValueError(f"{what} has {len(out)} entries but the data have {dim} columns")
    return out


@dataclass(frozen=True, eq=False)
class Demos:
    """A set of ``H`` demonstrations ``{(s_{n,h}, xi_{n,h})}``.

    Parameters
    ----------
    inputs : list of (T_h, I) float arrays
        Inputs ``s`` of each demonstration (time in seconds for time-driven tasks).
    outputs : list of (T_h, D) float arrays
        Outputs ``xi`` of each demonstration.
    name : str
        Short identifier, e.g. ``"letter-G"``.
    input_names, output_names : tuple of str
        Column names (empty when unknown), length ``I`` and ``D``.
    input_units, output_units : tuple of str
        Column units (empty when unknown), e.g. ``("s",)`` and ``("m", "m", "m")``.
    description : str
        One-line human-readable description.

    The arrays are validated and copied on construction (float64, finite, ``T_h >= 2``, equal
    dimensions across demos); ``ReferenceTrajectory.from_demos(demos.inputs, demos.outputs)``
    takes them as they are. Instances compare by identity (arrays have no single truth value).
    """

    inputs: list[FloatArray]
    outputs: list[FloatArray]
    name: str = "demos"
    input_names: tuple[str, ...] = field(default=())
    output_names: tuple[str, ...] = field(default=())
    input_units: tuple[str, ...] = field(default=())
    output_units: tuple[str, ...] = field(default=())
    description: str = ""

    def __post_init__(self) -> None:
        ins, outs = validate_demos(self.inputs, self.outputs)
        object.__setattr__(self, "inputs", ins)
        object.__setattr__(self, "outputs", outs)
        i_dim, o_dim = ins[0].shape[1], outs[0].shape[1]
        object.__setattr__(self, "name", str(self.name))
        for attr, dim in (
            ("input_names", i_dim),
            ("output_names", o_dim),
            ("input_units", i_dim),
            ("output_units", o_dim),
        ):
            object.__setattr__(self, attr, _check_names(getattr(self, attr), dim, attr))

    @property
    def n_demos(self) -> int:
        """Number of demonstrations ``H``."""
        return len(self.inputs)

    @property
    def input_dim(self) -> int:
        """Input dimension ``I``."""
        return int(self.inputs[0].shape[1])

    @property
    def output_dim(self) -> int:
        """Output dimension ``D``."""
        return int(self.outputs[0].shape[1])

    @property
    def lengths(self) -> tuple[int, ...]:
        """Number of samples ``T_h`` of each demonstration."""
        return tuple(int(x.shape[0]) for x in self.inputs)

    def __len__(self) -> int:
        return self.n_demos

    def joint(self) -> list[FloatArray]:
        """Each demonstration as one ``(T_h, I + D)`` array ``[inputs | outputs]``."""
        return [np.hstack([x, y]) for x, y in zip(self.inputs, self.outputs, strict=True)]

    def __repr__(self) -> str:
        return (
            f"Demos(name={self.name!r}, n_demos={self.n_demos}, input_dim={self.input_dim}, "
            f"output_dim={self.output_dim}, lengths={self.lengths})"
        )
