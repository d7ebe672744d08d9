"""The deferred low-rank inverse: products and the in-place fold against dense arithmetic."""

from __future__ import annotations

import numpy as np
import pytest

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
    assert W._Ubuf.shape[1] <= 512
