"""The deferred low-rank inverse: products and the in-place fold against dense arithmetic."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

from ikmp._inverse import SymmetricInverse, padded_square


@pytest.mark.parametrize(("m", "cap", "block"), [(30, 30, 512), (45, 60, 512), (45, 60, 16)])
def test_fold_equals_dense_sum_and_leaves_the_slack_alone(m: int, cap: int, block: int) -> None:
    rng = np.random.default_rng(3)
    A = rng.standard_normal((m, m))
    buf = padded_square(A + A.T, cap)
    buf[m:, :] = rng.standard_normal((cap - m, cap))  # finite values past m (an old border)
    buf[:m, m:] = rng.standard_normal((m, cap - m))
    outside = (buf[m:, :].copy(), buf[:m, m:].copy())
    W = SymmetricInverse(buf, m=m, max_rank=10**6)
    dense = buf[:m, :m].copy()
    for r in (3, 6, 3):
        U = rng.standard_normal((m, r))
        S = rng.standard_normal((r, r))
        S = S + S.T
        W.add(U, S)
        dense += U @ S @ U.T
    X = rng.standard_normal((m, 4))
    np.testing.assert_allclose(W.dot(X), dense @ X, rtol=1e-12, atol=1e-12)
    version = W.version
    W.flush(block=block)
    assert W.rank == 0 and W.version != version
    np.testing.assert_allclose(W.B, dense, rtol=1e-13, atol=1e-12)
    np.testing.assert_array_equal(buf[m:, :], outside[0])
    np.testing.assert_array_equal(buf[:m, m:], outside[1])
    np.testing.assert_allclose(W.dot(X), dense @ X, rtol=1e-12, atol=1e-12)


def test_deferred_factor_written_in_place_and_sized_by_its_rank() -> None:
    """U lives in a buffer with room to grow: appends and adds write their own rows and columns
    (the products equal the dense sum after each), the buffer grows geometrically, and its width
    does not follow a huge max_rank (a fold turned off)."""
    rng = np.random.default_rng(5)
    D, m, cap = 3, 24, 60
    A = rng.standard_normal((m, m))
    A = A @ A.T + m * np.eye(m)
    W = SymmetricInverse(padded_square(A, cap), m=m, max_rank=10**6)
    dense = A.copy()
    for step in range(12):
        if step % 3 == 2:  # eq. (15): a border and the deferred u G u^T of the old rows
            u = rng.standard_normal((W.size, D))
            G = np.eye(D) * 2.0
            W.append(u, G)
            uG = u @ G
            dense = np.block([[dense + uG @ u.T, -uG], [-uG.T, G]])
        else:
            U = rng.standard_normal((W.size, D))
            S = np.diag(rng.uniform(0.5, 1.0, D))
            W.add(U, S)
            dense = dense + U @ S @ U.T
        X = rng.standard_normal((W.size, 2))
        np.testing.assert_allclose(W.dot(X), dense @ X, rtol=1e-12, atol=1e-10)
        k = rng.uniform(0.0, 1.0, (1, W.size // D))
        E = np.kron(k.T, np.eye(D))  # k (x) I_D, (m, D)
        np.testing.assert_allclose(W.dot_kron(k, D)[0].T, dense @ E, rtol=1e-12, atol=1e-10)
    assert W.rank == 12 * D  # every step added D columns
    assert W._Ubuf.shape[0] <= 512


def test_appends_past_the_room_keep_the_width_of_U() -> None:
    """Hundreds of appends, the inverse's buffer regrown every few: U's buffer gains rows with
    it but keeps its columns (they doubled on every regrowth once: 3-32 GiB asked for after a
    session file's 130-200 points)."""
    import ikmp

    n = 20
    s = np.linspace(0.0, 1.0, n)
    ref = ikmp.ReferenceTrajectory(s, np.sin(s)[:, None], np.full((n, 1, 1), 1e-2))
    m = ikmp.InstantKMP(ref, kh=5.0)
    growths = 0
    for k in range(300):
        cap = m._Wm._buf.shape[0]
        m.add_via_point(1.0 + 0.06 * (k + 1), [0.1], 1e-2)  # appended (beyond the reference)
        growths += m._Wm._buf.shape[0] > cap
    assert m.n_points == n + 300 and growths >= 10
    for W in (m._Wm, m._Wc):
        assert W._Ubuf.shape[0] <= 2 * (m.max_rank + 16), W._Ubuf.shape
        assert W._Ubuf.shape[1] == W._buf.shape[0]


def _dense_append(dense: np.ndarray, u: np.ndarray, G: np.ndarray) -> np.ndarray:
    uG = u @ G
    return np.block([[dense + uG @ u.T, -uG], [-uG.T, G]])


def _dense_delete(dense: np.ndarray, j: int, D: int) -> np.ndarray:
    """Eq. (12) at block j, then the last block moved into j (as SymmetricInverse.delete)."""
    m = dense.shape[0]
    J = slice(j * D, (j + 1) * D)
    w = dense[:, J]
    out = dense - w @ np.linalg.solve(dense[J, J], w.T)
    idx = np.arange(m // D)
    idx[j] = m // D - 1
    rows = (idx[: m // D - 1, None] * D + np.arange(D)).reshape(-1)
    return out[np.ix_(rows, rows)]


def test_appends_defer_their_border_while_the_strip_is_zero() -> None:
    """The strip right of B (columns past m) stays zero through appends, deletions, holds,
    restores and releases whenever the inverse says so; appends then write no column of B (the
    border is deferred as v G v^T, v = [u; -I]); a restore brings every state back bit for bit;
    products equal the dense inverse throughout."""
    rng = np.random.default_rng(11)
    D, m, cap = 2, 16, 40
    A = rng.standard_normal((m, m))
    A = A @ A.T + m * np.eye(m)
    W = SymmetricInverse(padded_square(np.linalg.inv(A), cap), m=m, max_rank=12)
    assert W._strip_zero
    dense = np.linalg.inv(A)
    deferred = bordered = 0
    for step in range(300):
        held = []
        for _ in range(int(rng.integers(0, 3))):  # nested holds
            held.append((W.hold(), dense.copy(), W._buf[: W.size, : W.size].copy()))
        for _ in range(int(rng.integers(1, 4))):
            n = W.size // D
            if rng.uniform() < 0.5 and n < cap // D - 1:
                u = rng.standard_normal((W.size, D)) * (rng.uniform() < 0.8) / W.size  # well posed
                G = np.eye(D) * rng.uniform(1.0, 2.0)
                zero = W._strip_zero
                before = W._buf[: W.size].copy()
                _, b = W.append(u, G)
                if zero and u.any():
                    assert not b
                    # no column of the old rows was written
                    assert_array_equal(W._buf[: W.size - D, : W.size - D], before[:, : W.size - D])
                deferred += not b
                bordered += b
                dense = _dense_append(dense, u, G)
            elif n > 2:
                j = int(rng.integers(0, n))
                W.delete(j, D)
                dense = _dense_delete(dense, j, D)
            if W._strip_zero:
                assert not W._buf[: W.size, W.size :].any(), step
            X = rng.standard_normal((W.size, 2))
            scale = np.abs(dense).max() * np.abs(X).max()
            np.testing.assert_allclose(W.dot(X), dense @ X, rtol=0, atol=1e-13 * scale)
        while held:
            state, d0, B0 = held.pop()
            if rng.uniform() < 0.5:
                W.restore(state)
                dense = d0
                assert W.size == B0.shape[0]
                if not W.holds:
                    assert_allclose(W.dense(), d0, rtol=0, atol=1e-13 * np.abs(d0).max())
            else:
                W.release()
            if W._strip_zero:
                assert not W._buf[: W.size, W.size :].any(), step
        np.testing.assert_allclose(W.dense(), dense, rtol=1e-8, atol=1e-8)
    assert deferred > 50 and bordered > 10, (deferred, bordered)


@pytest.mark.parametrize("n", [10, 266, 400, 798])
def test_buffers_are_zero_and_large_ones_start_on_a_huge_page(n: int) -> None:
    """ikmp._inverse.square_buffer: zero, C-contiguous, writable; from HUGE_FROM on it starts on
    a huge-page boundary (so every page it touches can be a huge one), as padded_square's."""
    from ikmp._inverse import HUGE_FROM, HUGE_PAGE, square_buffer

    buf = square_buffer(n)
    assert buf.shape == (n, n) and buf.dtype == np.float64
    assert buf.flags.c_contiguous and buf.flags.writeable
    assert not buf.any()
    align = HUGE_PAGE if buf.nbytes >= HUGE_FROM else 1
    assert buf.__array_interface__["data"][0] % align == 0
    buf[-1, -1] = 1.0  # the whole buffer is usable
    assert padded_square(np.ones((3, 3)), n).__array_interface__["data"][0] % align == 0


def test_compress_keeps_the_inverse_and_drops_what_cancels() -> None:
    """SymmetricInverse.compress: terms that undo one another leave no columns, the others keep
    theirs, W is unchanged to rounding; fold_if_due compresses first and folds only when the
    rank stays past max_rank / 2."""
    rng = np.random.default_rng(8)
    m, D = 60, 3
    A = rng.standard_normal((m, m))
    A = A @ A.T + m * np.eye(m)
    W = SymmetricInverse(padded_square(A, m + 6), m=m, max_rank=10**6)
    dense = A.copy()
    kept = []
    for _ in range(6):
        U = rng.standard_normal((m, D))
        S = np.diag(rng.uniform(0.5, 2.0, D))
        W.add(U, S)
        W.add(U, -S)  # undone
        V = rng.standard_normal((m, 1))
        W.add(V, np.eye(1))
        kept.append(V)
        dense = dense + V @ V.T
    assert W.rank == 6 * (2 * D + 1)
    version = W.version
    W.compress()
    assert W.rank == 6 and W.version != version
    assert_allclose(W.dot(np.eye(m)), dense, rtol=0, atol=1e-12 * np.abs(dense).max())
    assert_array_equal(W.B, A)  # B untouched
    # fold_if_due: past max_rank, compressed below half: no fold
    W.max_rank = 24
    for _ in range(3):
        U = rng.standard_normal((m, D))
        W.add(U, np.eye(D))  # fold_if_due runs inside add
        W.add(U, -np.eye(D))
    assert W.rank <= W.max_rank and not W.fold_if_due()
    assert_array_equal(W.B, A)
    # genuine rank: compressed, still past half, folded
    W.add(rng.standard_normal((m, 12)), np.eye(12))
    assert W.rank == 0
    assert not np.array_equal(W.B, A)
