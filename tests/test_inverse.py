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
