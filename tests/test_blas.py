"""BLAS threads: one for updates and predictions, the process's for refits (ikmp._blas)."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from threadpoolctl import ThreadpoolController, threadpool_limits

import ikmp
from ikmp import _blas
from ikmp.kmp import KMPBase


def blas_threads() -> list[int]:
    libs = ThreadpoolController().select(user_api="blas").lib_controllers
    return [int(lib.num_threads) for lib in libs]


@pytest.fixture()
def two_threads() -> Iterator[None]:
    with threadpool_limits(2, user_api="blas"):
        if max(blas_threads()) < 2:
            pytest.skip("this BLAS cannot run two threads")
        yield


def reference(n: int = 60) -> ikmp.ReferenceTrajectory:
    t = np.linspace(0.0, 1.0, n)
    mu = np.stack([np.sin(3 * t), np.cos(2 * t)], axis=1)
    sigma = np.tile(1e-2 * np.eye(2), (n, 1, 1))
    return ikmp.ReferenceTrajectory(t, mu, sigma)


def record(monkeypatch: pytest.MonkeyPatch, cls: type, name: str) -> list[list[int]]:
    seen: list[list[int]] = []
    orig = getattr(cls, name)

    def wrapper(self: Any, *a: Any, **k: Any) -> Any:
        seen.append(blas_threads())
        return orig(self, *a, **k)

    monkeypatch.setattr(cls, name, wrapper)
    return seen


@pytest.mark.usefixtures("two_threads")
@pytest.mark.parametrize("cls", [ikmp.InstantKMP, ikmp.KMP])
def test_updates_use_one_thread_and_refits_the_process_threads(
    monkeypatch: pytest.MonkeyPatch, cls: type
) -> None:
    before = blas_threads()
    model = cls(reference(), kh=20.0, lambda_mean=1.0, lambda_cov=2.0)
    in_refine = record(monkeypatch, KMPBase, "_refine")
    in_factor = record(monkeypatch, KMPBase, "_factor")
    vid = model.add_via_point(0.3, [0.1, 0.2], 1e-6)
    model.move_via_point(vid, [0.2, 0.2])
    model.predict(np.linspace(0, 1, 7))
    model._refit()  # a refit outside an operation: the process's threads throughout
    model.remove_via_point(vid)
    assert blas_threads() == before
    assert in_refine and all(max(t) == 1 for t in in_refine[:-2])
    assert in_factor and all(t == before for t in in_factor)


@pytest.mark.usefixtures("two_threads")
def test_parallel_mixture_restores_thread_counts() -> None:
    before = blas_threads()
    model = ikmp.MixtureKMP(reference(), n_models=3, parallel=True, kh=20.0)
    try:
        for k in range(20):
            vid = model.add_via_point(0.05 * k, [0.0, 0.1 * k], 1e-6)
            model.predict(np.linspace(0, 1, 5))
            if k % 3:
                model.remove_via_point(vid)
        assert blas_threads() == before
    finally:
        model.close()


@pytest.mark.usefixtures("two_threads")
def test_set_update_threads() -> None:
    before = blas_threads()
    seen: list[list[int]] = []
    model = ikmp.InstantKMP(reference(), kh=20.0)
    orig = model._refine

    def spy(*a: Any, **k: Any) -> Any:
        seen.append(blas_threads())
        return orig(*a, **k)

    model._refine = spy  # type: ignore[method-assign]
    try:
        ikmp.set_update_threads(None)  # leave BLAS alone
        model.add_via_point(0.5, [0.0, 0.0])
        assert seen[-1] == before
        ikmp.set_update_threads(2)
        model.add_via_point(0.25, [0.0, 0.0])
        assert max(seen[-1]) == 2
    finally:
        ikmp.set_update_threads(1)
    model.add_via_point(0.75, [0.0, 0.0])
    assert max(seen[-1]) == 1
    assert blas_threads() == before


@pytest.mark.parametrize("bad", [0, -1, 1.5, True, "2"])
def test_set_update_threads_rejects_bad_values(bad: Any) -> None:
    with pytest.raises(ValueError, match="BLAS threads"):
        ikmp.set_update_threads(bad)
    assert _blas._threads == 1


@pytest.mark.usefixtures("two_threads")
def test_all_or_nothing_releases_with_one_thread(monkeypatch: pytest.MonkeyPatch) -> None:
    """The compressions a transaction held off run, at its release, with the update threads."""
    from ikmp._inverse import SymmetricInverse
    from ikmp.kmp import all_or_nothing

    before = blas_threads()
    model = ikmp.MixtureKMP(
        reference(), n_models=2, kh=20.0, lambda_mean=1.0, lambda_cov=2.0, max_rank=8
    )
    in_compress = record(monkeypatch, SymmetricInverse, "compress")

    def change() -> None:  # enough ranks held off that the release compresses
        for k in range(12):
            model.add_via_point(0.04 + 0.08 * k, [0.0, 0.1 * k], 1e-6)

    all_or_nothing([model], change)
    assert in_compress and all(max(t) == 1 for t in in_compress)
    assert blas_threads() == before
