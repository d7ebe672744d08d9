"""BLAS threads for the library's small products.

Incremental updates and predictions are matrix-vector products and thin matrix products: memory
bound, a millisecond or less each. On a machine with few cores a multi-threaded BLAS takes about
as long to wake its threads as such a product takes: ``python scripts/bench_threads.py`` on 2
cores (OpenBLAS 0.3.31; replace + prediction, N = 1000, D = 3) printed MiKMP 16.4 ms with one
thread and 27.4 ms with two, iKMP 35.8 and 36.8 ms. The models' public operations therefore run
with one BLAS thread (:func:`one_thread`), and the compute-bound work inside them (Cholesky
refits, folding the deferred correction into the inverse) with the threads the process had
(:func:`process_threads`).
:func:`set_update_threads` changes the number, or turns this off. threadpoolctl (already a
dependency of scikit-learn) does the switching; the nesting count is ours, so that the local
models of a parallel mixture share one switch.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import ContextDecorator, contextmanager
from typing import Any

_lock = threading.Lock()
_depth = 0
_saved: list[tuple[Any, int]] | None = None  # (library controller, the process's thread count)
_threads: int | None = 1
_libs: list[Any] | None = None


def set_update_threads(n: int | None) -> None:
    """BLAS threads for updates and predictions: an integer >= 1, or ``None`` to leave BLAS alone.

    The default is 1 (see the module docstring); factorisations always use the process's threads.
    """
    global _threads
    if n is not None and (isinstance(n, bool) or not isinstance(n, int) or n < 1):
        raise ValueError(f"the number of BLAS threads must be an integer >= 1 or None, got {n!r}")
    with _lock:
        if _depth:
            raise ValueError("set_update_threads cannot be called during an update")
        _threads = n


def _blas_libs() -> list[Any]:
    global _libs
    if _libs is None:
        from threadpoolctl import ThreadpoolController

        _libs = list(ThreadpoolController().select(user_api="blas").lib_controllers)
    return _libs


class _OneThread(ContextDecorator):
    """The switch of :func:`one_thread`: a plain context manager (no generator per use, so a
    nested use, e.g. a mixture's local models, costs a lock and a counter)."""

    def __enter__(self) -> None:
        global _depth, _saved
        with _lock:
            if _depth == 0 and _threads is not None:
                _saved = [(lib, int(lib.num_threads)) for lib in _blas_libs()]
                for lib, n in _saved:
                    if n != _threads:
                        lib.set_num_threads(_threads)
            _depth += 1

    def __exit__(self, *exc: object) -> None:
        global _depth, _saved
        with _lock:
            _depth -= 1
            if _depth == 0 and _saved is not None:
                for lib, n in _saved:
                    if n != _threads:
                        lib.set_num_threads(n)
                _saved = None


_ONE_THREAD = _OneThread()


def one_thread() -> _OneThread:
    """Run the block (or decorated function) with the update thread count; nested and
    concurrent uses share one switch."""
    return _ONE_THREAD


@contextmanager
def process_threads() -> Iterator[None]:
    """Inside :func:`one_thread`: the process's own thread counts, for compute-bound work."""
    with _lock:
        saved, threads = _saved, _threads
        if saved is not None:
            for lib, n in saved:
                lib.set_num_threads(n)
    try:
        yield
    finally:
        if saved is not None and threads is not None:
            with _lock:
                if _saved is saved:  # still inside the same outermost one_thread
                    for lib, _ in saved:
                        lib.set_num_threads(threads)
