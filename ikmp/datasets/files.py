"""Loading and saving a user's demonstrations: CSV, NPY, NPZ and JSON, validated.

File layouts (``F = I + D`` columns per sample: the ``I`` input columns first, then the ``D``
output columns):

CSV
    UTF-8 text. A header row is required and its first column must be ``demo``; the remaining
    header cells name the ``F`` data columns. Every further row is one sample:
    ``demo, s_1..s_I, xi_1..xi_D``. The ``demo`` cell identifies the demonstration (any label,
    e.g. 0, 1, 2); the rows of one demonstration are contiguous and in time order; demonstrations
    are numbered in order of first appearance. Blank lines and lines starting with ``#`` are
    ignored. A data cell is a plain decimal literal in ASCII digits (``2``, ``-0.5``, ``.5``,
    ``1.5e-3``), spaces and tabs around it ignored; anything else Python's ``float`` would take
    (``nan``, ``inf``, ``1_000``, non-ASCII digits or spaces) is an error, as is a literal beyond
    the float64 range. Example (time input, 2-D output)::

        demo,t,x,y
        0,0.00,0.10,0.20
        0,0.01,0.11,0.21
        1,0.00,0.09,0.19
        ...

NPY
    One array of an integer or floating-point dtype (not bool, complex, string, bytes, datetime
    or object): ``(T, F)`` is a single demonstration, ``(H, T, F)`` is ``H`` demonstrations of
    equal length.

NPZ
    Arrays ``demo_0``, ``demo_1``, ... (numbered from 0 without gaps), each ``(T_h, F)``; optional
    metadata arrays ``input_dim`` (integer scalar), ``name``, ``description`` (string scalars),
    ``input_names``, ``output_names``, ``input_units``, ``output_units`` (1-D string arrays).
    Any other array is an error, and so is an array stored twice (``demo_0.npy`` and ``demo_0``
    are the same array). The ``demo_*`` arrays follow the NPY dtype rule. Members must not be
    encrypted; they are stored or compressed with deflate, bzip2 or lzma.
    :func:`save_demos` writes all the metadata.

JSON
    An object ``{"inputs": [...], "outputs": [...]}``: ``inputs[h]`` is demonstration ``h``'s
    inputs as a list of rows (``T_h`` lists of ``I`` numbers, or ``T_h`` numbers when ``I == 1``),
    ``outputs[h]`` likewise with ``D`` numbers per row. Optional keys: ``name``, ``description``,
    ``input_names``, ``output_names``, ``input_units``, ``output_units``. Any other key is an error,
    and so is a key given twice. The samples are JSON numbers: strings such as ``"1"``,
    ``true`` / ``false`` and ``null`` are errors, as are numbers beyond the float64 range
    (``1e400`` or a 400-digit integer).

For CSV, NPY and NPZ without an ``input_dim`` array the number of input columns comes from the
``input_dim`` argument, 1 (time) by default. Arrays are read with ``allow_pickle=False``; input is
capped at ``max_bytes`` (64 MiB by default, the decompressed size for NPZ), and so is the
data a file loads to (at most ``max_bytes // 2`` values, the most a text file of ``max_bytes``
can hold, ``0,`` each: float64 data of at most 4 ``max_bytes``). A file holds at most
:data:`~ikmp.datasets.MAX_DEMOS` demonstrations (an NPZ archive at
most that many ``demo_*`` arrays plus the metadata arrays) and a CSV file at most
:data:`MAX_CSV_COLUMNS` data columns. These caps are checked before the data are allocated: from
the NPY headers, while the CSV rows are read, and on the parsed JSON document (``json.loads``
itself still builds Python objects several times the size of the text). NaN and inf are errors
in every format, and metadata text must be valid Unicode (code points up to U+10FFFF, no
surrogates). Every problem raises ``ValueError`` with a message that starts with the file's name
and names the problem.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import os
import re
import stat
import tempfile
import zipfile
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import numpy as np

from ._demos import MAX_DEMOS, Demos, FloatArray

__all__ = ["FORMATS", "MAX_BYTES", "MAX_CSV_COLUMNS", "dump_demos", "load_demos", "save_demos"]

#: Supported file formats.
FORMATS = ("csv", "npy", "npz", "json")
#: Default cap on the size of a file (bytes); for NPZ it also caps the decompressed size, and
#: in every format the data loaded (at most ``max_bytes // VALUE_BYTES`` values).
MAX_BYTES = 64 * 2**20
#: Most data columns (``I + D``) of a CSV file: the csv module makes one string per cell.
MAX_CSV_COLUMNS = 100_000
#: Fewest bytes a value takes in a file (``0,`` in CSV): a file of ``max_bytes`` loads at most
#: ``max_bytes // VALUE_BYTES`` values, whatever its format.
VALUE_BYTES = 2
#: Values of a CSV demonstration gathered before they are stored as one float64 array.
_CSV_CHUNK = 2**14
#: Bytes of an NPZ member read for its NPY header (numpy refuses longer headers).
_NPY_HEAD = 2**16
#: Bytes of an NPZ member's data read at a time.
_READ_CHUNK = 2**20

_DESCRIBE = {
    "npy": "an NPY array",
    "npz": "a ZIP (NPZ) archive",
    "json": "JSON text",
    "csv": "plain text (CSV)",
    "binary": "unrecognised binary data",
}
_ARTICLE = {"csv": "a CSV", "npy": "an NPY", "npz": "an NPZ", "json": "a JSON"}
_META_STRINGS = ("input_names", "output_names", "input_units", "output_units")
_JSON_KEYS = {"inputs", "outputs", "name", "description", *_META_STRINGS}
#: The arrays an NPZ archive may hold besides demo_0, demo_1, ...
_NPZ_META = ("input_dim", "name", "description", *_META_STRINGS)
#: ZIP signature of the end of central directory record.
_ZIP_END = b"PK\x05\x06"
#: ZIP signatures of the ZIP64 end of central directory record and of its locator.
_ZIP64_END, _ZIP64_LOCATOR = b"PK\x06\x06", b"PK\x06\x07"
#: ZIP signature of a central directory entry.
_ZIP_ENTRY = b"PK\x01\x02"
#: A CSV data cell: a plain decimal literal in ASCII digits (no underscores, hex, NaN or inf).
_DECIMAL = re.compile(r"[+-]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")
#: CSV data cells joined by commas, each a plain decimal literal with spaces and tabs around.
_DECIMALS = re.compile(rf"[ \t]*{_DECIMAL.pattern}[ \t]*(?:,[ \t]*{_DECIMAL.pattern}[ \t]*)*")
_NONFINITE = re.compile(r"[+-]?(?:nan|inf|infinity)", re.IGNORECASE)
#: Compression methods that zipfile can read (others raise NotImplementedError).
_ZIP_METHODS = {
    zipfile.ZIP_STORED: "stored",
    zipfile.ZIP_DEFLATED: "deflate",
    zipfile.ZIP_BZIP2: "bzip2",
    zipfile.ZIP_LZMA: "lzma",
}


# --------------------------------------------------------------------------------------------
# Helpers
# --------------------------------------------------------------------------------------------


def _brief(exc: BaseException, limit: int = 200) -> str:
    """An exception's message cut to ``limit`` characters (some quote the file's bytes)."""
    text = str(exc)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _show(text: str, limit: int = 40) -> str:
    """``repr`` of a value read from the file, cut to ``limit`` characters (with the length)."""
    if len(text) <= limit:
        return repr(text)
    return f"{text[:limit]!r}... ({len(text)} characters)"


def _sniff(data: bytes) -> str:
    """Guess the format of ``data`` from its content: npy, npz, json, csv or binary."""
    if data.startswith(b"\x93NUMPY"):
        return "npy"
    if data.startswith((b"PK\x03\x04", b"PK\x05\x06")):
        return "npz"
    head = data[:4096]
    if b"\x00" in head:
        return "binary"
    # text in another encoding is still text: the CSV/JSON reader reports the encoding problem
    text = head.decode("utf-8", errors="replace")
    if text.lstrip("\ufeff \t\r\n").startswith(("{", "[")):
        return "json"
    return "csv"


def _format_of(format: str | None, filename: str | None, data: bytes, label: str) -> str:
    if format is not None:
        fmt = str(format).lower().lstrip(".")
        if fmt not in FORMATS:
            raise ValueError(f"unknown format {format!r}; expected one of {', '.join(FORMATS)}")
        return fmt
    if filename:
        ext = os.path.splitext(filename)[1].lower().lstrip(".")
        if ext in FORMATS:
            return ext
        raise ValueError(
            f"{label}: cannot tell the format from the file name (extension {ext or 'missing'!r}); "
            f"use a .csv, .npy, .npz or .json name or pass format="
        )
    sniffed = _sniff(data)
    if sniffed == "binary":
        raise ValueError(f"{label}: unrecognised content; pass format= (one of {FORMATS})")
    return sniffed


def _check_content(fmt: str, data: bytes, label: str) -> None:
    sniffed = _sniff(data)
    if sniffed != fmt:
        raise ValueError(
            f"{label} is not {_ARTICLE[fmt]} file: its content looks like {_DESCRIBE[sniffed]}"
        )


def _text(data: bytes, label: str, fmt: str) -> str:
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise ValueError(f"{label}: {fmt} file is not valid UTF-8 text ({exc})") from None


def _read_source(
    source: str | os.PathLike[str] | bytes | bytearray | memoryview,
    filename: str | None,
    max_bytes: int,
) -> tuple[bytes, str | None, str]:
    if isinstance(source, (bytes, bytearray, memoryview)):
        data = bytes(source)
        label = filename or "<bytes>"
        if len(data) > max_bytes:
            raise ValueError(_too_big(label, len(data), max_bytes))
        return data, filename, label
    if not isinstance(source, (str, os.PathLike)):
        raise ValueError(f"source must be a path or bytes, got {type(source).__name__}")
    path = os.fspath(source)
    label = filename or os.path.basename(path) or path
    try:
        # Non-blocking open, then a check on the opened file: a FIFO, socket or terminal would
        # block the read forever.
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
        with os.fdopen(fd, "rb") as fh:
            info = os.fstat(fh.fileno())
            if not stat.S_ISREG(info.st_mode):
                raise ValueError(f"{label}: not a regular file")
            if info.st_size > max_bytes:
                raise ValueError(_too_big(label, info.st_size, max_bytes))
            data = fh.read(max_bytes + 1)
    except OSError as exc:
        raise ValueError(f"{label}: cannot read the file ({exc.strerror or exc})") from None
    except ValueError as exc:
        if str(exc).startswith(f"{label}: "):
            raise
        raise ValueError(f"{label}: cannot read the file ({_brief(exc)})") from None  # e.g. NUL
    if len(data) > max_bytes:
        raise ValueError(_too_big(label, len(data), max_bytes))
    return data, filename or path, label


def _too_big(label: str, size: int, max_bytes: int) -> str:
    return f"{label}: file is too large ({size} bytes; the limit is max_bytes={max_bytes})"


def _split(
    joints: list[FloatArray], input_dim: int, label: str
) -> tuple[list[FloatArray], list[FloatArray]]:
    n_cols = joints[0].shape[1]
    for h, j in enumerate(joints):
        if j.shape[1] != n_cols:
            raise ValueError(
                f"{label}: demo {h} has {j.shape[1]} columns but demo 0 has {n_cols}: "
                f"all demonstrations must have the same dimensions"
            )
    if not 1 <= input_dim < n_cols:
        raise ValueError(
            f"{label}: input_dim={input_dim} does not fit the {n_cols} data columns "
            f"(need 1 <= input_dim < {n_cols}, leaving at least one output column)"
        )
    return [j[:, :input_dim] for j in joints], [j[:, input_dim:] for j in joints]


def _input_dim_arg(input_dim: int | None) -> int | None:
    if input_dim is None:
        return None
    if isinstance(input_dim, bool) or not isinstance(input_dim, (int, np.integer)) or input_dim < 1:
        raise ValueError(f"input_dim must be an integer >= 1, got {input_dim!r}")
    return int(input_dim)


def _numeric(arr: np.ndarray, what: str, label: str) -> FloatArray:
    """``arr`` as float64, if its dtype is integer or floating-point and its values finite.

    Booleans, complex numbers, strings, bytes, datetimes and timedeltas are refused rather than
    coerced (``True`` is not the number 1 in a demonstration).
    """
    if arr.dtype.kind not in "iuf":
        raise ValueError(
            f"{label}: {what} must hold real numbers (an integer or floating-point dtype), "
            f"got dtype {arr.dtype}"
        )
    if arr.size == 0:  # (2**40, 0, 3) takes no bytes but would be 2**40 demonstrations
        raise ValueError(f"{label}: {what} is empty (shape {arr.shape})")
    with np.errstate(over="ignore", invalid="ignore"):  # e.g. a huge longdouble becomes inf
        out = np.asarray(arr, dtype=np.float64)
    finite = np.isfinite(out)
    if not np.all(finite):
        where = tuple(int(i) for i in np.argwhere(~finite)[0])
        raise ValueError(
            f"{label}: {what} contains NaN or inf (first at index {where}: {out[where]})"
        )
    return out


def _meta_text(value: str, key: str, label: str) -> str:
    """A metadata string, refused if it cannot be written back as UTF-8 (a lone surrogate, from
    a JSON ``\\ud800`` escape or a UCS-4 NumPy string)."""
    try:
        value.encode("utf-8")
    except UnicodeEncodeError:
        raise ValueError(
            f"{label}: {key} is not valid Unicode text (it contains a lone surrogate)"
        ) from None
    return value


def _build(
    label: str,
    inputs: Sequence[Any],
    outputs: Sequence[Any],
    meta: dict[str, Any],
) -> Demos:
    try:
        return Demos(inputs=list(inputs), outputs=list(outputs), **meta)
    except ValueError as exc:
        raise ValueError(f"{label}: {exc}") from None


# --------------------------------------------------------------------------------------------
# Parsers
# --------------------------------------------------------------------------------------------


def _csv_cell(cell: str, label: str, lineno: int, name: str) -> float:
    """The value of one CSV data cell: a plain decimal literal, spaces and tabs around it ignored.

    Python's ``float`` accepts more (``1_000``, ``nan``, ``infinity``, non-ASCII digits and
    spaces); those are refused, as is a literal beyond the float64 range.
    """
    text = cell.strip(" \t")
    if _DECIMAL.fullmatch(text):
        value = float(text)
        if math.isfinite(value):
            return value
        raise ValueError(
            f"{label}: line {lineno}, column {name!r}: {_show(text)} is too large for a float64"
        )
    if _NONFINITE.fullmatch(text):
        raise ValueError(f"{label}: line {lineno}, column {name!r} is NaN or inf ({text!r})")
    raise ValueError(
        f"{label}: line {lineno}, column {name!r}: {_show(text)} is not a number (expected a "
        f"plain decimal literal such as 2, -0.5 or 1.5e-3)"
    )


def _too_many_demos(label: str, n: int | None) -> ValueError:
    held = f"{n} demonstrations" if n is not None else f"more than {MAX_DEMOS} demonstrations"
    return ValueError(f"{label}: the file holds {held}; the limit is MAX_DEMOS={MAX_DEMOS}")


def _too_many_values(label: str, n: int | None, max_bytes: int) -> ValueError:
    limit = max_bytes // VALUE_BYTES
    held = f"{n} values" if n is not None else f"more than {limit} values"
    return ValueError(
        f"{label}: the file holds {held}; the limit is max_bytes // {VALUE_BYTES} = {limit} "
        f"values (max_bytes={max_bytes})"
    )


#: A line of text with its line end (``\n``, ``\r\n`` or ``\r``, as ``io.StringIO`` splits).
_LINE = re.compile(r"[^\r\n]*(?:\r\n|\r|\n)|[^\r\n]+\Z")


class _CsvDemo:
    """The rows of one CSV demonstration, gathered into float64 arrays of about
    :data:`_CSV_CHUNK` values (a list of Python floats takes several times more memory)."""

    __slots__ = ("buf", "chunks", "width")

    def __init__(self, width: int) -> None:
        self.width = width
        self.chunks: list[FloatArray] = []
        self.buf: list[float] = []

    def add(self, row: list[float]) -> None:
        self.buf.extend(row)
        if len(self.buf) >= _CSV_CHUNK:
            self._flush()

    def _flush(self) -> None:
        if self.buf:
            self.chunks.append(np.array(self.buf, dtype=np.float64).reshape(-1, self.width))
            self.buf = []

    def array(self) -> FloatArray:
        self._flush()
        return self.chunks[0] if len(self.chunks) == 1 else np.concatenate(self.chunks)


def _csv_row(cells: list[str], names: list[str], label: str, lineno: int) -> list[float]:
    """The values of one CSV row's data cells (see :func:`_csv_cell`): one regular-expression
    match for the whole row, then ``float``; a row that fails is read cell by cell for the
    message."""
    if _DECIMALS.fullmatch(",".join(cells)):
        try:  # a quoted cell holding a comma matches but is no number: the slow path says so
            values = [float(c) for c in cells]
        except ValueError:
            pass
        else:
            if all(map(math.isfinite, values)):
                return values
    return [_csv_cell(cell, label, lineno, name) for name, cell in zip(names, cells, strict=True)]


def _parse_csv(
    data: bytes, label: str, input_dim: int | None, max_bytes: int
) -> tuple[list[FloatArray], list[FloatArray], dict[str, Any]]:
    """Parse a CSV file; the demonstration and value caps apply while reading, and the rows are
    read one at a time (no copy of the whole text beyond its decoded string)."""
    text = _text(data, label, "CSV")
    header: list[str] | None = None
    joints: list[FloatArray] = []
    current: _CsvDemo | None = None
    seen: set[str] = set()
    last: str | None = None
    n_values = 0
    max_values = max_bytes // VALUE_BYTES
    commas = 0  # in the lines of the row being read: more cells than columns allowed is an error

    def lines() -> Iterator[str]:
        nonlocal commas
        for lineno, match in enumerate(_LINE.finditer(text), start=1):
            line = match.group()
            if commas == 0 and line.lstrip().startswith("#"):
                yield line  # a comment row (skipped below): its commas are no cells
                continue
            commas += line.count(",")
            if commas > MAX_CSV_COLUMNS:
                raise ValueError(
                    f"{label}: line {lineno}: the row has more than {MAX_CSV_COLUMNS + 1} cells; "
                    f"the limit is MAX_CSV_COLUMNS={MAX_CSV_COLUMNS} data columns"
                )
            yield line

    reader = csv.reader(lines(), strict=True)
    try:
        for row in reader:
            commas = 0
            lineno = reader.line_num  # physical line where this row ends
            if (
                not row
                or (not row[0].strip() and all(not c.strip() for c in row))
                or row[0].lstrip().startswith("#")
            ):
                continue
            if header is None:
                header = [c.strip() for c in row]
                if header[0].lower() != "demo":
                    raise ValueError(
                        f"{label}: the first row must be a header whose first column is 'demo' "
                        f"(e.g. 'demo,t,x,y'), got {','.join(header)[:80]!r}"
                    )
                if len(header) < 3:
                    raise ValueError(
                        f"{label}: the header has {len(header)} columns; need 'demo', at least "
                        f"one input and one output column"
                    )
                continue
            if len(row) != len(header):
                raise ValueError(
                    f"{label}: line {lineno} has {len(row)} columns but the header has "
                    f"{len(header)}"
                )
            key = row[0].strip()
            if key != last:
                if key in seen:
                    raise ValueError(
                        f"{label}: line {lineno}: the rows of demo {key!r} are not contiguous"
                    )
                if len(seen) >= MAX_DEMOS:
                    raise _too_many_demos(label, None)
                if current is not None:
                    joints.append(current.array())
                current = _CsvDemo(len(header) - 1)
                seen.add(key)
                last = key
            n_values += len(header) - 1
            if n_values > max_values:
                raise _too_many_values(label, None, max_bytes)
            assert current is not None
            current.add(_csv_row(row[1:], header[1:], label, lineno))
    except csv.Error as exc:
        raise ValueError(f"{label}: malformed CSV ({exc})") from None
    if header is None:
        raise ValueError(f"{label}: the CSV file is empty (no header, no data)")
    if current is None:
        raise ValueError(f"{label}: the CSV file has a header but no data rows")
    joints.append(current.array())
    i_dim = 1 if input_dim is None else input_dim
    ins, outs = _split(joints, i_dim, label)
    names = header[1:]
    meta = {
        "input_names": tuple(names[:i_dim]),
        "output_names": tuple(names[i_dim:]),
    }
    return ins, outs, meta


def _npy_header(
    data: bytes, label: str, what: str, size: int | None = None
) -> tuple[tuple[int, ...], np.dtype[Any], bool, int]:
    """The shape, dtype, Fortran order and data offset an NPY header declares, refusing pickles,
    structured dtypes and headers that promise more data than the ``size`` bytes of the array
    hold (default ``len(data)``; ``data`` may be a prefix holding the header). Nothing is
    allocated for the array: the caps on a file's content are checked from the header."""
    f = io.BytesIO(data)
    fmt = np.lib.format
    try:
        version = fmt.read_magic(f)
        if version == (1, 0):
            shape, fortran, dtype = fmt.read_array_header_1_0(f)
        elif version == (2, 0):
            shape, fortran, dtype = fmt.read_array_header_2_0(f)
        else:
            raise ValueError(f"unsupported NPY format version {version}")
    except Exception as exc:  # numpy's header parser on untrusted bytes: any failure is "invalid"
        raise ValueError(f"{label}: {what} is not a valid NPY array ({_brief(exc)})") from None
    if dtype.hasobject or dtype.names is not None:
        raise ValueError(
            f"{label}: {what} has dtype {dtype}; only plain numeric (or string metadata) "
            f"arrays are accepted (no pickled objects, no structured arrays)"
        )
    count = math.prod(shape)
    if count and dtype.itemsize == 0:  # e.g. <U0: any number of elements in no bytes
        raise ValueError(
            f"{label}: {what} has dtype {dtype} with zero-size items ({count} of them)"
        )
    declared = count * dtype.itemsize
    follow = (len(data) if size is None else size) - f.tell()
    if declared > follow:
        raise ValueError(
            f"{label}: {what} is truncated: its header declares shape {shape} "
            f"({declared} bytes) but only {follow} bytes follow"
        )
    return tuple(int(n) for n in shape), dtype, bool(fortran), f.tell()


def _npy_load(data: bytes, label: str, what: str) -> np.ndarray:
    """Load an NPY array whose header :func:`_npy_header` accepted."""
    try:
        return np.asarray(np.load(io.BytesIO(data), allow_pickle=False))
    except Exception as exc:  # as in _npy_header (ValueError, EOFError, MemoryError, ...)
        raise ValueError(f"{label}: {what} is not a valid NPY array ({_brief(exc)})") from None


def _parse_npy(
    data: bytes, label: str, input_dim: int | None, max_bytes: int
) -> tuple[list[FloatArray], list[FloatArray], dict[str, Any]]:
    shape, _, _, _ = _npy_header(data, label, "the file")
    count = math.prod(shape)
    if count:  # an empty array is reported as such once loaded (it takes no memory)
        if len(shape) == 3 and shape[0] > MAX_DEMOS:
            raise _too_many_demos(label, shape[0])
        if count > max_bytes // VALUE_BYTES:  # (int8 data hold more values than that)
            raise _too_many_values(label, count, max_bytes)
    arr = _numeric(_npy_load(data, label, "the file"), "the array", label)
    if arr.ndim == 2:
        joints = [arr]
    elif arr.ndim == 3:
        joints = list(arr)
        if not joints:
            raise ValueError(f"{label}: the array holds no demonstrations (shape {arr.shape})")
    else:
        raise ValueError(
            f"{label}: the array has shape {arr.shape}; expected (T, I + D) for one "
            f"demonstration or (H, T, I + D) for H demonstrations"
        )
    ins, outs = _split(joints, 1 if input_dim is None else input_dim, label)
    return ins, outs, {}


def _zip_has_more_entries(data: bytes, limit: int) -> bool:
    """Whether ``zipfile`` would read more than ``limit`` central-directory entries from
    ``data``: the directory is found the way ``zipfile`` finds it and its entries are counted
    without building ``zipfile``'s objects for them. False when there is no readable directory
    (``zipfile`` then reports the problem)."""
    n = len(data)
    if n >= 22 and data[n - 22 : n - 18] == _ZIP_END and data[n - 2 :] == b"\x00\x00":
        end = n - 22
    else:
        end = data.rfind(_ZIP_END, max(n - 2**16 - 22, 0))
        if end < 0 or end + 22 > n:
            return False
    size = int.from_bytes(data[end + 12 : end + 16], "little")
    start = end - size
    locator = end - 20
    if locator >= 0 and data[locator : locator + 4] == _ZIP64_LOCATOR:
        record = locator - 56
        if record >= 0 and data[record : record + 4] == _ZIP64_END:
            size = int.from_bytes(data[record + 40 : record + 48], "little")
            start = record - size
    if start < 0 or size // 46 <= limit:  # an entry takes at least 46 bytes
        return False
    stop, pos, count = min(start + size, n), start, 0
    while pos + 46 <= stop and data[pos : pos + 4] == _ZIP_ENTRY and count <= limit:
        count += 1
        lengths = (int.from_bytes(data[pos + k : pos + k + 2], "little") for k in (28, 30, 32))
        pos += 46 + sum(lengths)
    return count > limit


def _npz_array(
    zf: zipfile.ZipFile,
    info: zipfile.ZipInfo,
    label: str,
    what: str,
    check: Callable[[tuple[int, ...], np.dtype[Any]], None] | None = None,
) -> np.ndarray:
    """Read one NPY member of an archive: its header first (checked, and by ``check``), then its
    data straight into the array, a chunk at a time (no copy of the member's bytes is held).
    The rest of the member is read too, so that its CRC is checked."""
    try:
        with zf.open(info) as fh:
            head = fh.read(min(info.file_size, _NPY_HEAD))
            shape, dtype, fortran, offset = _npy_header(head, label, what, info.file_size)
            if check is not None:
                check(shape, dtype)
            flat = np.empty(math.prod(shape), dtype=dtype)
            if flat.nbytes:
                buf = flat.view(np.uint8)
                part = head[offset : offset + buf.size]
                buf[: len(part)] = np.frombuffer(part, dtype=np.uint8)
                pos = len(part)
                while pos < buf.size:
                    chunk = fh.read(min(_READ_CHUNK, buf.size - pos))
                    if not chunk:
                        raise ValueError(f"{label}: {what} is truncated")
                    buf[pos : pos + len(chunk)] = np.frombuffer(chunk, dtype=np.uint8)
                    pos += len(chunk)
            while fh.read(_READ_CHUNK):  # to the end: zipfile checks the CRC there
                pass
    except ValueError as exc:
        if str(exc).startswith(f"{label}: "):
            raise
        raise ValueError(f"{label}: cannot read {info.filename!r} ({_brief(exc)})") from None
    except Exception as exc:  # BadZipFile (bad CRC), zlib.error, LZMAError, OSError (bz2)...
        raise ValueError(f"{label}: cannot read {info.filename!r} ({_brief(exc)})") from None
    try:
        return flat.reshape(shape[::-1]).T if fortran else flat.reshape(shape)
    except ValueError as exc:  # e.g. a dimension beyond what numpy allows
        raise ValueError(f"{label}: {what} is not a valid NPY array ({_brief(exc)})") from None


def _meta_checked(value: np.ndarray, key: str, label: str) -> np.ndarray:
    """A NumPy string array whose code points are all Unicode scalar values: ``str()`` of one
    beyond U+10FFFF raises SystemError, and a surrogate cannot be written back as UTF-8."""
    if value.size:
        codes = np.ascontiguousarray(value).reshape(-1).view(value.dtype.str[0] + "u4")
        beyond = codes > 0x10FFFF
        if np.any(beyond):
            raise ValueError(
                f"{label}: {key} is not valid Unicode text (code point "
                f"{int(codes[beyond][0]):#x} is beyond U+10FFFF)"
            )
        if np.any((codes >= 0xD800) & (codes <= 0xDFFF)):
            raise ValueError(
                f"{label}: {key} is not valid Unicode text (it contains a lone surrogate)"
            )
    return value


def _parse_npz(
    data: bytes, label: str, input_dim: int | None, max_bytes: int
) -> tuple[list[FloatArray], list[FloatArray], dict[str, Any]]:
    """Parse an NPZ archive: the member count, the demonstration and value caps and the lengths
    of the metadata arrays are checked before the arrays are loaded (from the NPY headers)."""
    limit = MAX_DEMOS + len(_NPZ_META)
    if _zip_has_more_entries(data, limit):
        raise ValueError(
            f"{label}: the NPZ archive has more than {limit} members; the limit is "
            f"MAX_DEMOS={MAX_DEMOS} demo arrays and {len(_NPZ_META)} metadata arrays"
        )
    try:
        zf = zipfile.ZipFile(io.BytesIO(data))
        infos = zf.infolist()
    except Exception as exc:  # untrusted bytes: BadZipFile, NotImplementedError (zip version)...
        raise ValueError(f"{label}: malformed NPZ archive ({_brief(exc)})") from None
    seen: dict[str, str] = {}
    for info in infos:
        key = info.filename[:-4] if info.filename.endswith(".npy") else info.filename
        if key in seen:
            raise ValueError(
                f"{label}: the NPZ archive holds array {key!r} more than once "
                f"(members {seen[key]!r} and {info.filename!r})"
            )
        seen[key] = info.filename
        if info.flag_bits & 0x1:
            raise ValueError(
                f"{label}: {info.filename!r} is encrypted; encrypted archives are not supported"
            )
        if info.compress_type not in _ZIP_METHODS:
            raise ValueError(
                f"{label}: {info.filename!r} uses unsupported compression method "
                f"{info.compress_type}; expected one of {', '.join(_ZIP_METHODS.values())}"
            )
    total = sum(i.file_size for i in infos)
    if total > max_bytes:
        raise ValueError(
            f"{label}: the archive decompresses to {total} bytes; the limit is "
            f"max_bytes={max_bytes}"
        )
    demos: dict[int, zipfile.ZipInfo] = {}
    metas: dict[str, zipfile.ZipInfo] = {}
    for info in infos:
        key = info.filename[:-4] if info.filename.endswith(".npy") else info.filename
        digits = key[5:]
        # ASCII digits only (str.isdigit accepts superscripts, which int() refuses) and a
        # length int() takes; no leading zeros (demo_01 is not demo_1).
        if (
            key.startswith("demo_")
            and 0 < len(digits) <= 18
            and digits.isascii()
            and digits.isdigit()
            and str(int(digits)) == digits
        ):
            demos[int(digits)] = info
        elif key in _NPZ_META:
            metas[key] = info
        else:
            raise ValueError(
                f"{label}: unexpected array {key!r} in the NPZ archive; expected demo_0, "
                f"demo_1, ... and optional {', '.join(_NPZ_META)}"
            )
    if not demos:
        raise ValueError(f"{label}: the NPZ archive has no demo_0, demo_1, ... arrays")
    if len(demos) > MAX_DEMOS:
        raise _too_many_demos(label, len(demos))
    if sorted(demos) != list(range(len(demos))):
        # The first index not present: at most len(demos) (not a range the file's numbers size).
        missing = next(h for h in range(len(demos) + 1) if h not in demos)
        raise ValueError(
            f"{label}: demonstrations must be numbered demo_0 ... demo_{len(demos) - 1} without "
            f"gaps; missing demo_{missing}"
        )
    joints: list[FloatArray] = []
    n_values = 0
    for h in range(len(demos)):
        key = f"demo_{h}"

        def check_demo(shape: tuple[int, ...], dtype: np.dtype[Any], key: str = key) -> None:
            nonlocal n_values
            if len(shape) != 2:
                raise ValueError(f"{label}: {key} has shape {shape}; expected (T, I + D)")
            n_values += math.prod(shape)
            if n_values > max_bytes // VALUE_BYTES:  # (int8 data hold more values than that)
                raise _too_many_values(label, n_values, max_bytes)

        joints.append(_numeric(_npz_array(zf, demos[h], label, key, check_demo), key, label))
    file_dim: int | None = None
    if "input_dim" in metas:

        def check_dim(shape: tuple[int, ...], dtype: np.dtype[Any]) -> None:
            if shape != () or dtype.kind not in "iu":
                raise ValueError(
                    f"{label}: input_dim must be an integer scalar, got an array of shape "
                    f"{shape} and dtype {dtype}"
                )

        file_dim = int(_npz_array(zf, metas["input_dim"], label, "input_dim", check_dim))
    if file_dim is not None and input_dim is not None and file_dim != input_dim:
        raise ValueError(
            f"{label}: the archive says input_dim={file_dim} but input_dim={input_dim} was passed"
        )
    i_dim = file_dim if file_dim is not None else (1 if input_dim is None else input_dim)
    ins, outs = _split(joints, i_dim, label)
    meta: dict[str, Any] = {}
    for key in ("name", "description"):
        if key in metas:

            def check_text(shape: tuple[int, ...], dtype: np.dtype[Any], key: str = key) -> None:
                if shape != () or dtype.kind != "U":
                    raise ValueError(f"{label}: {key} must be a string scalar")

            value = _npz_array(zf, metas[key], label, key, check_text)
            meta[key] = _meta_text(str(_meta_checked(value, key, label)), key, label)
    dims = {"input": ins[0].shape[1], "output": outs[0].shape[1]}
    for key in _META_STRINGS:
        if key in metas:
            dim = dims[key.split("_")[0]]

            def check_names(
                shape: tuple[int, ...], dtype: np.dtype[Any], key: str = key, dim: int = dim
            ) -> None:
                if len(shape) != 1 or (shape[0] and dtype.kind != "U"):
                    raise ValueError(f"{label}: {key} must be a 1-D array of strings")
                if shape[0] not in (0, dim):  # before a string is built for each entry
                    raise ValueError(
                        f"{label}: {key} has {shape[0]} entries but the data have {dim} columns"
                    )

            value = _meta_checked(_npz_array(zf, metas[key], label, key, check_names), key, label)
            meta[key] = tuple(_meta_text(str(v), key, label) for v in value)
    return ins, outs, meta


class _TooLarge:
    """A JSON number beyond the float64 range, kept as its text for the error message."""

    __slots__ = ("text",)

    def __init__(self, text: str) -> None:
        self.text = text


def _json_number(text: str) -> float | _TooLarge:
    """``parse_int`` / ``parse_float`` hook: every JSON number as a float, or :class:`_TooLarge`."""
    value = float(text)
    return _TooLarge(text) if math.isinf(value) else value


def _json_kind(value: Any) -> str:
    """How a JSON value that is not a number is named in error messages."""
    if isinstance(value, bool):
        return f"the boolean {str(value).lower()}"
    if value is None:
        return "null"
    if isinstance(value, str):
        return f"the string {_show(value)}"
    if isinstance(value, list):
        return "a list"
    if isinstance(value, dict):
        return "an object"
    return "a number"


def _json_demo(demo: Any, where: str, label: str) -> FloatArray:
    """One demonstration's inputs or outputs from JSON: a list of numbers (one column) or a list of
    equally long lists of numbers. Strings, booleans and null are refused, not coerced."""
    bad = f"{label}: {where} is not a rectangular array of numbers"
    if not isinstance(demo, list):
        raise ValueError(f"{bad}: expected a list of samples, got {_json_kind(demo)}")
    flat = not demo or not isinstance(demo[0], list)
    width = 1 if flat else len(demo[0])
    cells: Sequence[Any]
    for n, row in enumerate(demo):
        if flat:
            if isinstance(row, list):
                raise ValueError(f"{bad}: sample {n} is a list but sample 0 is a number")
            cells = (row,)
        else:
            if not isinstance(row, list):
                raise ValueError(f"{bad}: sample {n} is {_json_kind(row)} but sample 0 is a list")
            if len(row) != width:
                raise ValueError(
                    f"{bad}: sample {n} has {len(row)} values but sample 0 has {width}"
                )
            cells = row
        if all(type(v) is float for v in cells):  # the parse hooks made every number a float
            continue
        for j, v in enumerate(cells):
            if type(v) is float:
                continue
            at = f"sample {n}" if flat else f"sample {n}, column {j}"
            if isinstance(v, _TooLarge):
                raise ValueError(
                    f"{label}: {where}, {at}: the number {_show(v.text)} is too large for a float64"
                )
            raise ValueError(f"{bad}: {at} is {_json_kind(v)}, not a number")
    arr = np.array(demo, dtype=np.float64)
    finite = np.isfinite(arr)
    if not np.all(finite):
        first = [int(i) for i in np.argwhere(~finite)[0]]
        at = f"sample {first[0]}" + (f", column {first[1]}" if len(first) > 1 else "")
        raise ValueError(f"{label}: {where} contains NaN or inf ({at}: {arr[tuple(first)]})")
    return arr


def _json_values(demo: Any) -> int:
    """The number of values a JSON demonstration holds (the numbers in its samples;
    :func:`_json_demo` refuses a demonstration that is not rectangular)."""
    if not isinstance(demo, list) or not demo:
        return 0
    return sum(len(r) if isinstance(r, list) else 1 for r in demo)


def _parse_json(
    data: bytes, label: str, input_dim: int | None, max_bytes: int
) -> tuple[list[Any], list[Any], dict[str, Any]]:
    """Parse a JSON document. ``json.loads`` builds Python objects that take several times the
    file's size; the demonstration and value caps apply to them before the arrays are built."""
    text = _text(data, label, "JSON")
    repeated: list[str] = []

    def pairs(items: list[tuple[str, Any]]) -> dict[str, Any]:
        obj: dict[str, Any] = {}
        for k, v in items:
            if k in obj:
                repeated.append(k)
            obj[k] = v
        return obj

    try:
        # numbers are read as floats from their text: no int() (a 5000-digit integer is only too
        # large, not malformed) and no OverflowError later on
        doc = json.loads(
            text, parse_int=_json_number, parse_float=_json_number, object_pairs_hook=pairs
        )
    except (ValueError, RecursionError, MemoryError) as exc:  # RecursionError: deep nesting
        raise ValueError(f"{label}: malformed JSON ({_brief(exc)})") from None
    if repeated:
        raise ValueError(f"{label}: the JSON object has the key {repeated[0]!r} more than once")
    if not isinstance(doc, dict):
        raise ValueError(
            f'{label}: the JSON document must be an object {{"inputs": [...], "outputs": [...]}}, '
            f"got {type(doc).__name__}"
        )
    unknown = sorted(set(doc) - _JSON_KEYS)
    if unknown:
        raise ValueError(
            f"{label}: unexpected JSON key(s) {', '.join(map(repr, unknown))}; allowed: "
            f"{', '.join(sorted(_JSON_KEYS))}"
        )
    for key in ("inputs", "outputs"):
        if key not in doc:
            raise ValueError(f"{label}: the JSON object has no {key!r} list")
        if not isinstance(doc[key], list):
            raise ValueError(f"{label}: {key!r} must be a list of demonstrations")
    n_values = 0
    for key in ("inputs", "outputs"):
        if len(doc[key]) > MAX_DEMOS:
            raise _too_many_demos(label, len(doc[key]))
        n_values += sum(_json_values(demo) for demo in doc[key])
    if n_values > max_bytes // VALUE_BYTES:
        raise _too_many_values(label, n_values, max_bytes)
    arrays: dict[str, list[FloatArray]] = {"inputs": [], "outputs": []}
    for key in ("inputs", "outputs"):
        for h, demo in enumerate(doc[key]):
            arrays[key].append(_json_demo(demo, f"{key} of demo {h}", label))
    meta: dict[str, Any] = {}
    for key in ("name", "description"):
        if key in doc:
            if not isinstance(doc[key], str):
                raise ValueError(f"{label}: {key!r} must be a string")
            meta[key] = _meta_text(doc[key], repr(key), label)
    for key in _META_STRINGS:
        if key in doc:
            if not isinstance(doc[key], list) or not all(isinstance(v, str) for v in doc[key]):
                raise ValueError(f"{label}: {key!r} must be a list of strings")
            meta[key] = tuple(_meta_text(v, repr(key), label) for v in doc[key])
    ins, outs = arrays["inputs"], arrays["outputs"]
    if input_dim is not None and ins:
        first = ins[0]
        got = 1 if first.ndim == 1 else (first.shape[1] if first.ndim == 2 else -1)
        if got != input_dim:
            raise ValueError(
                f"{label}: the inputs have {got} columns but input_dim={input_dim} was passed"
            )
    return ins, outs, meta


# --------------------------------------------------------------------------------------------
# Public API
# --------------------------------------------------------------------------------------------


def load_demos(
    source: str | os.PathLike[str] | bytes | bytearray | memoryview,
    format: str | None = None,
    *,
    filename: str | None = None,
    input_dim: int | None = None,
    name: str | None = None,
    max_bytes: int = MAX_BYTES,
) -> Demos:
    """Load and validate demonstrations from a file or from its bytes (e.g. an upload).

    Parameters
    ----------
    source : path or bytes
        A file path, or the file's content as bytes.
    format : {"csv", "npy", "npz", "json"}, optional
        Default: from the extension of ``filename`` (or of the path); for bytes without a name,
        guessed from the content. The content must match the format.
    filename : str, optional
        The file's name, used for the format and in error messages (for uploaded bytes).
    input_dim : int, optional
        Number of input columns ``I`` (CSV, NPY, NPZ without metadata). Default 1 (time). For
        JSON and self-describing NPZ it is read from the file and, when given, checked.
    name : str, optional
        Name of the returned :class:`Demos` (default: the file's metadata, or its name).
    max_bytes : int
        Size cap of the file (and of the decompressed NPZ content), and of the float64 data it
        loads to (at most ``max_bytes // 2`` values).

    Returns
    -------
    Demos
        ``inputs`` ``(T_h, I)`` and ``outputs`` ``(T_h, D)`` float64 arrays.

    Raises
    ------
    ValueError
        Too large (the file, its data as float64, more than ``MAX_DEMOS`` demonstrations),
        empty, malformed, content not matching the format, NaN/inf, a demonstration
        shorter than 2 samples, dimensions that differ across demonstrations, a wrong number of
        columns, or an ``input_dim`` that leaves no output column. The message starts with the
        file's name.
    """
    if isinstance(max_bytes, bool) or not isinstance(max_bytes, (int, np.integer)) or max_bytes < 1:
        raise ValueError(f"max_bytes must be a positive integer, got {max_bytes!r}")
    i_dim = _input_dim_arg(input_dim)
    data, fname, label = _read_source(source, filename, int(max_bytes))
    fmt = _format_of(format, fname, data, label)
    if not data.strip():
        raise ValueError(f"{label}: the file is empty")
    _check_content(fmt, data, label)
    ins: Sequence[Any]
    outs: Sequence[Any]
    if fmt == "csv":
        ins, outs, meta = _parse_csv(data, label, i_dim, int(max_bytes))
    elif fmt == "npy":
        ins, outs, meta = _parse_npy(data, label, i_dim, int(max_bytes))
    elif fmt == "npz":
        ins, outs, meta = _parse_npz(data, label, i_dim, int(max_bytes))
    else:
        ins, outs, meta = _parse_json(data, label, i_dim, int(max_bytes))
    if name is not None:
        meta["name"] = str(name)
    elif "name" not in meta:
        meta["name"] = os.path.splitext(os.path.basename(fname))[0] if fname else "demos"
    return _build(label, ins, outs, meta)


def _default_names(names: tuple[str, ...], dim: int, prefix: str) -> list[str]:
    return list(names) if names else [f"{prefix}{j}" for j in range(dim)]


def dump_demos(demos: Demos, format: str) -> bytes:
    """Serialise demonstrations to the bytes of a ``format`` file (layouts: module docstring).

    NPY holds one array, so it needs demonstrations of equal length (saved as ``(H, T, I + D)``)
    and loses the metadata (pass ``input_dim`` when loading it). CSV keeps the column names.
    Floats are written exactly (17 significant digits in CSV).
    """
    if not isinstance(demos, Demos):
        raise ValueError(f"demos must be a Demos instance, got {type(demos).__name__}")
    fmt = str(format).lower().lstrip(".")
    if fmt not in FORMATS:
        raise ValueError(f"unknown format {format!r}; expected one of {', '.join(FORMATS)}")
    joints = demos.joint()
    # What load_demos would refuse is not written (a file that does not load back).
    if len(joints) > MAX_DEMOS:
        raise ValueError(
            f"{len(joints)} demonstrations cannot be written: a file holds at most "
            f"MAX_DEMOS={MAX_DEMOS}"
        )
    n_values = sum(j.size for j in joints)
    if n_values > MAX_BYTES // VALUE_BYTES:
        raise ValueError(
            f"{n_values} values cannot be written: load_demos takes at most max_bytes // "
            f"{VALUE_BYTES} = {MAX_BYTES // VALUE_BYTES} (max_bytes={MAX_BYTES}, the default)"
        )
    if fmt == "csv":
        buf = io.StringIO(newline="")
        writer = csv.writer(buf, lineterminator="\n")
        writer.writerow(
            [
                "demo",
                *_default_names(demos.input_names, demos.input_dim, "in"),
                *_default_names(demos.output_names, demos.output_dim, "out"),
            ]
        )
        for h, j in enumerate(joints):
            for row in j:
                buf.write(f"{h}," + ",".join(repr(float(v)) for v in row) + "\n")
        return buf.getvalue().encode("utf-8")
    if fmt == "npy":
        if len(set(demos.lengths)) != 1:
            raise ValueError(
                f"NPY holds one array, so all demonstrations must have the same length; got "
                f"lengths {demos.lengths}: use NPZ, CSV or JSON"
            )
        out = io.BytesIO()
        np.save(out, np.stack(joints), allow_pickle=False)
        return out.getvalue()
    if fmt == "npz":
        arrays: dict[str, np.ndarray] = {f"demo_{h}": j for h, j in enumerate(joints)}
        arrays["input_dim"] = np.array(demos.input_dim, dtype=np.int64)
        arrays["name"] = np.array(demos.name, dtype=np.str_)
        arrays["description"] = np.array(demos.description, dtype=np.str_)
        for key in _META_STRINGS:
            arrays[key] = np.array(list(getattr(demos, key)), dtype=np.str_)
        out = io.BytesIO()
        np.savez_compressed(out, allow_pickle=False, **arrays)
        return out.getvalue()
    doc = {
        "name": demos.name,
        "description": demos.description,
        "inputs": [x.tolist() for x in demos.inputs],
        "outputs": [y.tolist() for y in demos.outputs],
        **{key: list(getattr(demos, key)) for key in _META_STRINGS},
    }
    return json.dumps(doc, allow_nan=False).encode("utf-8")


def save_demos(demos: Demos, path: str | os.PathLike[str], format: str | None = None) -> None:
    """Write demonstrations to ``path`` atomically (temporary file in the same directory, then
    ``os.replace``). ``format`` defaults to the extension of ``path``; see :func:`dump_demos`."""
    target = os.fspath(path)
    if format is None:
        ext = os.path.splitext(target)[1].lower().lstrip(".")
        if ext not in FORMATS:
            raise ValueError(
                f"cannot tell the format from {target!r}; use a .csv, .npy, .npz or .json name "
                f"or pass format="
            )
        format = ext
    payload = dump_demos(demos, format)
    directory = os.path.dirname(os.path.abspath(target))
    fd, tmp = tempfile.mkstemp(dir=directory, prefix=f".{os.path.basename(target)}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(payload)
            fh.flush()
            os.fsync(fh.fileno())
        # mkstemp creates the file 0600: keep the mode of the file replaced, else rw-r--r--
        mode = os.stat(target).st_mode & 0o777 if os.path.exists(target) else 0o644
        os.chmod(tmp, mode)
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
