"""A symmetric inverse kept as a dense matrix plus a deferred low-rank correction.

``W = B + U S U^T``: ``B`` is dense ``(m, m)``, ``U`` is ``(m, r)`` and ``S`` ``(r, r)`` (``B``
and ``S`` symmetric). Incremental updates append columns to ``U`` instead of rewriting ``B``;
every product with ``W`` is one read of ``B`` plus O(m r) work, and ``B`` absorbs the correction
(one gemm pass) once the rank passes ``max_rank``. ``U`` is the leading block of a buffer with
room for more rows and columns, so an update writes only its own (no copy of ``U``). The
arithmetic is that of applying each update at once; only the time it is applied differs, so a
stream of updates costs one read of ``B`` each instead of a read and a write.

``B`` is the leading ``(m, m)`` block of a larger buffer, so that a point can be appended (eq. 15)
or deleted (eq. 12) without copying the matrix: the bordered inverse of eq. (15) is ``B`` padded
with zero rows and columns plus a rank-``D`` term (the buffer's strip right of ``B`` is kept zero,
so an append writes no column of ``B``: a column touches every row, one cache line and page each),
and a deletion is a rank-``D`` downdate followed by a swap of two block rows and columns (the
dropped block zeroed). Neither term is needed for a point no other point sees (its kernel row
truncated to zero, see :func:`ikmp.instant.kernel_support`): such updates cost O(m D).
"""

from __future__ import annotations

import contextlib
import itertools
import math

import numpy as np
from scipy.linalg import blas, lapack

from ._blas import process_threads
from ._validation import FloatArray

#: Contiguous runs of nonzero kernel values past which :meth:`SymmetricInverse.dot_kron_B` reads
#: every row instead (one strided product per run and output dimension).
MAX_RUNS = 8

_versions = itertools.count()

#: Size ``m`` from which :meth:`SymmetricInverse.flush` uses the process's BLAS threads: on 2
#: cores, a mixture's local folds (m ~ 750) were faster on one thread and iKMP's at N = 1000
#: (m = 3000) on two.
PARALLEL_FOLD = 2048

#: ``(buffer, m, U's buffer, r, S, version, swaps recorded, strip zero)``: what
#: :meth:`SymmetricInverse.hold` returns and :meth:`SymmetricInverse.restore` brings back.
InverseState = tuple[FloatArray, int, FloatArray, int, FloatArray, int, int, bool]


class NotPositiveDefinite(ValueError):
    """A matrix that must be positive definite is not, to working precision."""


def chol_inv(M: FloatArray, what: str) -> FloatArray:
    """Inverse of a small SPD block through Cholesky (LAPACK ``potrf`` + ``potri``, no numpy
    linalg wrapper: these are D x D and called several times an update); raises
    :class:`NotPositiveDefinite`."""
    M = 0.5 * (M + M.T)
    if not math.isfinite(M.sum()):  # one reduction: NaN or inf somewhere
        raise NotPositiveDefinite(f"{what} is not positive definite (not finite)")
    c, info = lapack.dpotrf(M, lower=1)
    if info != 0:
        raise NotPositiveDefinite(f"{what} is not positive definite")
    inv, info = lapack.dpotri(c, lower=1)  # the lower triangle; the upper is potrf's zeros
    if info != 0:
        raise NotPositiveDefinite(f"{what} is not positive definite")
    out: FloatArray = inv + inv.T
    out.flat[:: out.shape[0] + 1] *= 0.5  # the diagonal was added twice
    return out


def _blockdiag(A: FloatArray, B: FloatArray) -> FloatArray:
    """``[[A, 0], [0, B]]`` for square A and B."""
    a, b = A.shape[0], B.shape[0]
    out = np.zeros((a + b, a + b))
    out[:a, :a] = A
    out[a:, a:] = B
    return out


#: Eigenvalues of the deferred correction dropped by :meth:`SymmetricInverse.compress`, relative
#: to its largest (a few units of rounding; 4e-16 left cancelled pairs' residues in tests).
COMPRESS_TOL = 1e-15

#: Most points of room kept in a buffer (see :func:`slack_points`).
MAX_SLACK_POINTS = 32


def slack_points(n: int) -> int:
    """Points of room kept past ``n`` points in an inverse's buffer (and a kernel cache's).

    Every product with an inverse reads its buffer's rows (the symmetric product its whole
    triangle), so ``s`` points of room make every update read about ``2 s / n`` more; an append
    past the room copies the buffer (``(n D)^2`` values) once per ``s`` appends. ``s ~ sqrt(n)``
    balances the two: between 4 and :data:`MAX_SLACK_POINTS`. (A fixed 32 made a mixture's
    local models of 50 points read buffers 2.7 times the size of their inverses.)
    """
    return int(min(MAX_SLACK_POINTS, max(4, math.ceil(math.sqrt(n)))))


#: Size of a transparent huge page (Linux x86-64 and arm64 with 4 KiB base pages).
HUGE_PAGE = 2 << 20

#: Buffers from this size on are aligned to huge pages (see :func:`square_buffer`).
HUGE_FROM = 1 << 18

#: numpy advises huge pages (``MADV_HUGEPAGE``, Linux) for allocations from this size on.
_NUMPY_HUGE = 4 << 20


def square_buffer(n: int) -> FloatArray:
    """A zero C-contiguous ``(n, n)`` float64 buffer, on whole huge pages when it is large.

    Every product with an inverse or a kernel cache streams through its buffer, and each 4 KiB
    page it spans costs an address translation (a page walk on a miss; nested, so dearer, in a
    virtual machine). numpy advises transparent huge pages for allocations from 4 MiB on, but
    only the whole 2 MiB-aligned pages inside an allocation can get them: part of a mixture's
    local inverse of 5 MB, none of its kernel cache (0.5 MB). From :data:`HUGE_FROM` on, the
    buffer is a view of a larger numpy allocation (at least 4 MiB: advised) starting on a huge
    page boundary, so every page it touches can be huge; the allocation's untouched margins
    (below 2 MiB past the rounded size) take no memory. Elsewhere the advice is ignored and
    this is an ordinary buffer.
    """
    nbytes = n * n * 8
    if nbytes < HUGE_FROM:
        return np.zeros((n, n))
    rounded = -(-nbytes // HUGE_PAGE) * HUGE_PAGE
    raw = np.empty(max(rounded + HUGE_PAGE, _NUMPY_HUGE), dtype=np.uint8)
    start = -raw.__array_interface__["data"][0] % HUGE_PAGE
    buf = raw[start : start + nbytes].view(np.float64).reshape(n, n)
    buf.fill(0.0)
    return buf


def padded_square(A: FloatArray, cap: int) -> FloatArray:
    """``A`` (square) copied into the top-left of a zero ``(cap, cap)`` buffer."""
    buf = square_buffer(cap)
    m = A.shape[0]
    buf[:m, :m] = A
    return buf


class SymmetricInverse:
    """``W = B + U S U^T`` (see the module docstring).

    Parameters
    ----------
    buf : (c, c) array, C-contiguous, owned (updated in place) from now on; ``B = buf[:m, :m]``.
    m : int or None
        Size of ``W``; ``None`` is the whole buffer.
    max_rank : int
        Rank of the deferred correction at which it is folded into ``B``.

    An append that outgrows the buffer copies it into one with room for
    :func:`slack_points` more points.
    """

    def __init__(self, buf: FloatArray, m: int | None = None, max_rank: int = 96) -> None:
        self._buf = buf
        self._m = buf.shape[0] if m is None else int(m)
        self.max_rank = max_rank
        #: ``U^T = _Ubuf[:r, :m]`` (row-major ``U^T``: a new column of ``U`` is one contiguous
        #: row, not a value in every row); rows and columns past those are scratch.
        self._Ubuf = np.empty((0, buf.shape[0]))
        self._r = 0
        self.S = np.empty((0, 0))
        #: Open :meth:`hold` calls (changes that may be undone, see ``KMPBase._snapshot``; they
        #: nest). While any is open nothing folds, ``B`` and ``U`` are written only outside the
        #: blocks they had, and the block swaps of :meth:`delete` are recorded in ``swaps``.
        self.holds = 0
        #: ``(buffer, U's buffer, m)`` of each open hold, innermost last.
        self._held: list[tuple[FloatArray, FloatArray, int]] = []
        #: ``(buf, j0, l0, D, m)`` for each swap of blocks ``j0:j0+D`` and ``l0:l0+D`` of
        #: ``buf[:m, :m]`` made while held; :meth:`restore` reverts those since its hold.
        self.swaps: list[tuple[FloatArray, int, int, int, int]] = []
        #: Changes with every change of ``W`` (unique across instances): caches of products
        #: with ``W`` kept elsewhere record the version they hold for.
        self.version = next(_versions)
        #: Whether the buffer's columns past ``m`` are zero in its first ``m`` rows (the strip
        #: right of ``B``): then :meth:`append` defers its border with the rest of eq. (15)
        #: instead of writing a column into every row of ``B``.
        self._strip_zero = not buf[: self._m, self._m :].any()
        #: Rank past which :meth:`fold_if_due` compresses next (None: ``max_rank / 2``).
        self._compress_at: int | None = None

    @property
    def U(self) -> FloatArray:
        """The deferred term's factor, a view ``(m, r)`` (the transpose of a row-major block)."""
        return self._Ubuf[: self._r, : self._m].T

    def hold(self) -> InverseState:
        """Hold folding off until :meth:`release`, and return the state :meth:`restore` brings
        back (O(1): while held, updates write inside the current ``B`` and ``U`` only by the
        recorded swaps). Holds nest."""
        self.holds += 1
        self._held.append((self._buf, self._Ubuf, self._m))
        return (
            self._buf,
            self._m,
            self._Ubuf,
            self._r,
            self.S,
            self.version,
            len(self.swaps),
            self._strip_zero,
        )

    def restore(self, state: InverseState) -> None:
        """Undo every change since :meth:`hold` returned ``state``, bit for bit, and end that
        hold."""
        self._buf, self._m, self._Ubuf, self._r, self.S, self.version, n_swaps, zero = state
        for buf, j0, l0, D, m in reversed(self.swaps[n_swaps:]):
            if buf is self._buf:  # (a buffer regrown since then left this one untouched)
                _swap_blocks(buf[:m, :m], slice(j0, j0 + D), slice(l0, l0 + D))
        del self.swaps[n_swaps:]
        self._strip_zero = False  # (a border written since, after a deletion, lies in it)
        if zero:
            self._clear_strip()
        self.holds -= 1
        self._held.pop()

    def release(self) -> None:
        """Keep the changes since the last :meth:`hold`; the last release allows folding again
        (the caller folds, see ``KMPBase._release``)."""
        self.holds -= 1
        self._held.pop()
        if not self.holds:
            self.swaps.clear()
            self._clear_strip()

    def _clear_strip(self) -> None:
        """Zero the strip right of ``B`` (one write per row, as one column write) when a
        deletion left data there, so that the next :meth:`append` writes no column."""
        if not self._strip_zero:
            self._buf[: self._m, self._m :] = 0.0
            self._strip_zero = True

    def _reserve(self, rows: int, cols: int) -> None:
        """Room in ``U``'s buffer for ``rows`` rows and ``cols`` columns (a copy when it grows)."""
        C, R = self._Ubuf.shape  # (columns of U, rows of U)
        if rows <= R and cols <= C:
            return
        # Columns for the rank a fold is due at (at most 256 more) and geometric growth beyond;
        # the same columns when only rows are wanted (an append past the inverse's room: the
        # width doubled on every such growth once, 2^k after k of them).
        width = C if cols <= C else max(cols, 2 * C, min(self.max_rank, 256) + 16)
        # (not a huge-page buffer: U is read r values a row, and the first update of a new model
        # would pay the fault of a fresh huge page)
        buf = np.empty((width, max(rows, R, self._buf.shape[0])))
        buf[: self._r, : self._m] = self._Ubuf[: self._r, : self._m]
        self._Ubuf = buf

    @property
    def B(self) -> FloatArray:
        """The dense part, a view ``(m, m)``."""
        return self._buf[: self._m, : self._m]

    @property
    def size(self) -> int:
        """``m``."""
        return self._m

    @property
    def rank(self) -> int:
        """Rank of the deferred correction."""
        return self._r

    # ------------------------------------------------------------------ products
    def dot(self, X: FloatArray) -> FloatArray:
        """``W X`` for X of shape (m,) or (m, k)."""
        if X.ndim == 1:
            # symv reads one triangle of the buffer: half the memory traffic of a gemv. The
            # buffer's rows and columns past m are finite and meet zeros of the padded vector.
            xp = np.zeros(self._buf.shape[0])
            xp[: self._m] = X
            out = blas.dsymv(1.0, self._buf.T, xp, lower=1)[: self._m]
        else:
            out = (np.ascontiguousarray(X.T) @ self.B).T  # row form: one fast pass over B
        if self.rank:
            out = out + self.U @ (self.S @ (self.U.T @ X))
        return out

    def rdot(self, R: FloatArray) -> FloatArray:
        """``R W`` for R of shape (k, m)."""
        out = R @ self.B
        if self.rank:
            out += ((R @ self.U) @ self.S) @ self.U.T
        return out

    def dot_kron(self, kq: FloatArray, D: int) -> FloatArray:
        """``W (kq[q] (x) I_D)`` for every row of kq, as an array ``(Q, D, m)``."""
        out = self.dot_kron_B(kq, D)
        if self.rank:
            Q, r = kq.shape[0], self.rank
            UT = self._Ubuf[:r, : self._m]
            # (k (x) I)^T U as (Q, D, r): rows (i, d) of U are UT[:, i D + d], so one product
            # kq @ UT[c].reshape(n, D) per column c of U (all in one batched matmul).
            KU = (kq @ UT.reshape(r, -1, D)).transpose(1, 2, 0)
            out += ((KU.reshape(Q * D, r) @ self.S) @ UT).reshape(Q, D, -1)
        return out

    def dot_kron_B(self, kq: FloatArray, D: int) -> FloatArray:
        """The dense part of :meth:`dot_kron`, ``B (kq[q] (x) I_D)``, ``(Q, D, m)``.

        With ``m = n D`` and B symmetric, row ``d`` of ``(k (x) I)^T B`` is ``k @ B[d::D]``: one
        read of ``B`` however many columns ``D`` (all ``d`` in one product, see the code). Only
        the rows of the points where some ``kq`` is nonzero are read (a kernel row truncated to
        its support, see :func:`ikmp.instant.kernel_support`), in contiguous runs of points.
        """
        Q, n = kq.shape
        nz = np.flatnonzero(kq[0] if Q == 1 else np.any(kq != 0.0, axis=0))
        if nz.size == n:
            runs = [(0, n)]
        elif nz.size and 4 * (nz[-1] + 1 - nz[0]) <= 5 * nz.size:
            # One run (time inputs; a replaced slot's zero inside): its few zero rows add 0.
            runs = [(int(nz[0]), int(nz[-1]) + 1)]
        else:
            cuts = np.flatnonzero(np.diff(nz) > 1) + 1
            runs = [(int(a[0]), int(a[-1]) + 1) for a in np.split(nz, cuts) if a.size]
            if len(runs) > MAX_RUNS:  # scattered support: one pass over every row
                runs = [(0, n)]
        # Rows a D : b D of the buffer are contiguous over its whole width c: as an array
        # (b - a, D c) they are one product, one sequential read (the columns past m are read
        # and dropped: at most room / m more bytes, against a strided read per dimension,
        # much slower on short rows).
        m, c = self._m, self._buf.shape[0]
        out: FloatArray | None = None
        for a, b in runs:
            rows = self._buf[a * D : b * D].reshape(b - a, D * c)
            part = (kq[:, a:b] @ rows).reshape(Q, D, c)[:, :, :m]
            out = np.array(part) if out is None else np.add(out, part, out=out)
        return np.zeros((Q, D, m)) if out is None else out

    def columns(self, j: int, D: int) -> FloatArray:
        """``W[:, J]`` for block ``J = j*D : (j+1)*D``, shape ``(m, D)`` (rows of B: contiguous)."""
        J = slice(j * D, (j + 1) * D)
        out = self.B[J, :].T.copy()
        if self.rank:
            out += self.U @ (self.S @ self.U[J].T)
        return out

    def B_columns(self, j: int, D: int) -> FloatArray:
        """``B[:, J]`` (the dense part only), shape ``(m, D)``."""
        return self.B[j * D : (j + 1) * D, :].T

    # ------------------------------------------------------------------ updates
    def add(self, U: FloatArray, S: FloatArray) -> bool:
        """``W += U S U^T`` (deferred). Returns True when this folded the correction into B."""
        self.version = next(_versions)
        m, r, k = self._m, self._r, U.shape[1]
        self._reserve(m, r + k)
        self._Ubuf[r : r + k, :m] = U.T
        self._r = r + k
        self.S = _blockdiag(self.S, S)
        return self.fold_if_due()

    def fold_if_due(self) -> bool:
        """Compress the deferred correction once its rank passes ``max_rank / 2`` (unless held),
        and fold it when that leaves more than ``max_rank / 2``; after a compression to rank
        ``k`` the next is due past ``k + max_rank / 2`` (at most ``max_rank``). A compression
        costs O(m r^2), so compressing at half the rank a fold is due at costs a quarter as much,
        twice as often. True when it folded (``B`` changed)."""
        half = self.max_rank // 2
        due = half if self._compress_at is None else self._compress_at
        if self.rank <= due or self.holds:
            return False
        if half:  # (max_rank 0 or 1: fold every update)
            self.compress()
        if half and self.rank <= half:
            self._compress_at = min(self.max_rank, self.rank + half)
            return False
        self.flush()
        return True

    def compress(self) -> None:
        """Re-express ``U S U^T`` with as few columns as its numerical rank, in O(m r^2).

        With ``U = Q R`` (Householder QR, LAPACK ``geqrf``) and ``R S R^T = V diag(lam) V^T``,
        the correction is ``(Q V) diag(lam) (Q V)^T`` (``Q V`` by ``ormqr``, Q never formed).
        Eigenvalues within :data:`COMPRESS_TOL` of the largest are dropped (rounding: terms that
        cancel leave such residues). Changes that undo one another (a point added and removed,
        a replacement restored) leave terms that cancel, so in a stream of such changes the
        correction keeps a small part of its columns and a fold (O(m^2 r), ``m / r`` times the
        cost) comes that much later. (Terms that cancel entirely leave their rounding, which
        this keeps: no cheap bound tells it from a small genuine term.) Nothing is done while
        held (a held state shares ``U``'s buffer).
        """
        r, m = self._r, self._m
        if not r or self.holds:
            return
        self.version = next(_versions)
        qr, tau, _, info = lapack.dgeqrf(np.asfortranarray(self.U))
        p = min(m, r)  # reflectors
        R = np.triu(qr[:p])  # (p, r), U = Q [R; 0]
        lam, V = np.linalg.eigh(R @ self.S @ R.T)
        big = np.abs(lam) > COMPRESS_TOL * float(np.abs(lam).max(initial=0.0))
        k = int(big.sum())
        C = np.zeros((m, k), order="F")
        C[: V.shape[0]] = V[:, big]
        QV, _, info2 = lapack.dormqr("L", "N", qr[:, :p], tau, C, max(1, k) * 64)
        if info or info2:
            raise NotPositiveDefinite("the deferred correction's QR failed")  # (not expected)
        self._Ubuf[:k, :m] = QV.T
        self._r = k
        self.S = np.diag(lam[big])

    def flush(self, block: int = 512) -> None:
        """Fold the deferred correction into ``B`` (one gemm pass, in row blocks, in place).

        Rows ``i:i+b`` of the buffer are C-contiguous over its whole width ``c``, so their
        transpose is a Fortran array BLAS updates in place (``C += U V^T``, no temporary); ``U``
        is padded with zeros to ``c`` rows, so the columns past ``m`` gain exact zeros (at most
        ``room / m`` more flops than the ``(m, m)`` block alone, and no temporary of the block's
        size to write and read again).
        """
        if not self.rank:
            return
        self.version = next(_versions)
        m, c = self._m, self._buf.shape[0]
        V = self.U @ self.S
        Up = np.zeros((c, self.rank))
        Up[:m] = self.U
        # O(m^2 r), compute-bound: on the process's BLAS threads when large enough to gain
        # (below, waking them costs more than they save, and they spin on after the fold).
        with process_threads() if m >= PARALLEL_FOLD else contextlib.nullcontext():
            for i in range(0, m, block):
                rows = self._buf[i : min(i + block, m)]
                out = blas.dgemm(
                    1.0, Up, V[i : i + block], beta=1.0, c=rows.T, trans_b=1, overwrite_c=1
                )
                if not np.shares_memory(out, rows):  # a BLAS wrapper that copied
                    rows[...] = out.T
        self._r = 0
        self.S = np.empty((0, 0))
        self._compress_at = None

    def append(self, u: FloatArray, Gamma_inv: FloatArray) -> tuple[bool, bool]:
        """Eq. (15): border ``W`` with ``D`` rows and columns, in place.

        ``[[W + u G u^T, -u G], [-G u^T, G]]`` with ``G = Gamma^-1`` is ``W`` padded with zeros
        plus ``v G v^T``, ``v = [u; -I]``: when the strip right of ``B`` is zero that whole term
        is deferred (``B`` gains zero rows, O(c D) written, no column); otherwise the border is
        written into ``B`` (a column into every row, O(m D)) and ``u G u^T`` is deferred. A point
        its kernel truncated away from every other (``u`` zero, see
        :func:`ikmp.instant.kernel_support`) writes ``G`` into ``B`` and defers nothing.

        Returns
        -------
        folded : whether the correction was folded into ``B``.
        bordered : whether ``B`` holds the border (else ``B``'s new rows are zero).
        """
        m, D = u.shape
        m2 = m + D
        self.version = next(_versions)
        if m2 > self._buf.shape[0]:
            self._buf = padded_square(self.B, m2 + slack_points(m2 // D) * D)
            self._strip_zero = True
        elif self.holds and (
            any(sw[0] is self._buf for sw in self.swaps)
            or any(b is self._buf and m < held_m for b, _, held_m in self._held)
        ):
            # A deletion since a hold shrank W or swapped blocks of this buffer: the rows written
            # now are a held state's (or are undone by its swap), so write into a copy.
            self._buf = self._buf.copy()
        coupled = bool(u.any())
        deferred = coupled and self._strip_zero
        rows = self._buf[m:m2]
        if deferred:
            rows[:] = 0.0  # (the strip past m2 stays zero)
        else:
            uG = u @ Gamma_inv
            if coupled or not self._strip_zero:  # (a zero strip holds a zero border already)
                self._buf[:m, m:m2] = -uG
            rows[:, :m] = -uG.T
            rows[:, m2:] = 0.0
            rows[:, m:m2] = Gamma_inv
        r = self._r
        if any(Ub is self._Ubuf and m < held_m for _, Ub, held_m in self._held):
            self._Ubuf = self._Ubuf.copy()  # (likewise: the rows written now are a held state's)
        self._reserve(m2, r + D if coupled else r)
        Ub = self._Ubuf
        Ub[:r, m:m2] = 0.0  # the new point's rows of the earlier terms
        self._m = m2
        if not coupled:
            return False, True
        # The deferred term (v G v^T or u G u^T): U and S gain D columns (written in place).
        Ub[r : r + D, :m] = u.T
        Ub[r : r + D, m:m2] = -np.eye(D) if deferred else 0.0
        self._r = r + D
        self.S = _blockdiag(self.S, Gamma_inv)
        return self.fold_if_due(), not deferred

    def delete(
        self, j: int, D: int, w: FloatArray | None = None, WJJ_inv: FloatArray | None = None
    ) -> tuple[FloatArray, bool]:
        """Eq. (12): drop block ``j`` in place; the last block moves into slot ``j``.

        ``W' = W - w W_JJ^-1 w^T`` (``w = W[:, J]``) is zero in block ``J``; swapping blocks ``j``
        and ``last`` (the permutation of eq. 9) and shrinking gives the inverse without slot ``j``.

        ``w`` (``columns(j, D)``) and ``WJJ_inv`` (``W_JJ^-1``) may be passed when already
        computed.

        Returns
        -------
        BJ : (m, D) copy of ``B[:, J]`` before the update (to update products with ``B``).
        folded : whether the correction was folded into ``B``.
        """
        J = slice(j * D, (j + 1) * D)
        self.version = next(_versions)
        if w is None:
            w = self.columns(j, D)
        if WJJ_inv is None:
            WJJ_inv = chol_inv(w[J], "the removed block of the inverse (eq. 12)")
        BJ = self.B_columns(j, D).copy()
        m = self._m
        last = m // D - 1
        # Rows J of W' are dropped below: only the kept rows of w enter the deferred term (none
        # for a point that nothing else sees, which then costs O(m D)).
        wk = w.copy()
        wk[J] = 0.0
        folded = self.add(wk, -WJJ_inv) if wk.any() else False
        L = slice(last * D, m)
        if j != last:
            # Undone by a restore: B's swap is recorded, U's buffer is copied. Otherwise block L
            # is dropped: it is zeroed instead of receiving block J (the strip stays zero).
            _swap_blocks(self.B, J, L, keep=bool(self.holds))
            if self.holds:
                self.swaps.append((self._buf, J.start, L.start, D, m))
                self._Ubuf = self._Ubuf.copy()
            U = self.U
            tmp = U[J].copy()
            U[J] = U[L]
            U[L] = tmp
        elif not self.holds:
            self._buf[:m, L] = 0.0
            self._buf[L, :m] = 0.0
        if self.holds:  # block L's data stays for a restore: cleared on the last release
            self._strip_zero = False
        self._m = m - D
        return BJ, folded

    def dense(self) -> FloatArray:
        """``W`` as a dense array (folds the correction first); for tests and small problems."""
        self.flush()
        return self.B


def _swap_blocks(B: FloatArray, J: slice, L: slice, keep: bool = True) -> None:
    """Swap rows ``J`` and ``L`` of ``B``, then its columns ``J`` and ``L`` (eq. 9), in place.

    ``keep=False``: block ``L`` is dropped, so its rows and columns are zeroed instead.
    """
    tmp = B[J, :].copy() if keep else None
    B[J, :] = B[L, :]
    if tmp is None:
        B[L, :] = 0.0
    else:
        B[L, :] = tmp
    tmp = B[:, J].copy() if keep else None
    B[:, J] = B[:, L]
    if tmp is None:
        B[:, L] = 0.0
    else:
        B[:, L] = tmp
