"""Gaussian mixture regression over demonstrations: the first stage of KMP (Section II-A).

The EM fit is scikit-learn's :class:`~sklearn.mixture.GaussianMixture` (full covariances,
initialised from consecutive phase bins of the demonstrations, as is usual for trajectories). The
conditioning is written here, vectorised over queries, because per-query conditioning objects
(``gmr`` 2.0.3) cost milliseconds each and the reference needs hundreds of them.
"""

from __future__ import annotations

import numpy as np
from scipy.special import logsumexp
from sklearn.mixture import GaussianMixture

from ._validation import FloatArray

#: Relative spread (standard deviation over the column's mean magnitude plus the largest spread
#: of any column) up to which a column counts as constant in :meth:`GMR.fit`: far above the
#: rounding level (1e-16), far below any spread a demonstration has.
CONSTANT_SPREAD = 1e-12


class GMR:
    """A Gaussian mixture over joint ``(input, output)`` samples, conditioned on the input.

    Parameters
    ----------
    n_components : int
        Number of Gaussians.
    random_state : int or None
        Seed of the EM fit.
    reg_covar : float
        Ridge added to every covariance, in units of the standardised data (columns are scaled to
        unit variance before the fit, so this is scale free; a constant column, one whose spread
        is at the rounding level, see :data:`CONSTANT_SPREAD`, is left in its own units).
    """

    def __init__(
        self, n_components: int = 8, random_state: int | None = 0, reg_covar: float = 1e-6
    ) -> None:
        self.n_components = n_components
        self.random_state = random_state
        self.reg_covar = reg_covar

    def fit(self, X: FloatArray, input_dim: int, phase: FloatArray | None = None) -> GMR:
        """Fit the joint density.

        Parameters
        ----------
        X : (n_samples, I + D) array
            Stacked ``[s, xi]`` samples of all demonstrations.
        input_dim : int
            ``I``, the number of leading input columns.
        phase : (n_samples,) array in [0, 1], optional
            Position of each sample along its demonstration; the initial means are the averages of
            ``n_components`` consecutive phase bins. Without it, k-means initialises the fit.
        """
        n, _dim = X.shape
        k = min(self.n_components, n)
        self.input_dim_ = input_dim
        self.offset_ = X.mean(axis=0)
        scale = X.std(axis=0)
        # A column whose spread is at the rounding level of the data is constant: standardised by
        # that spread, the ridge would be relative to rounding noise (the tangent coordinates of
        # a constant orientation, out of the chart), leaving a singular reference.
        tiny = CONSTANT_SPREAD * (np.abs(self.offset_) + scale.max(initial=0.0))
        self.scale_ = np.where(scale > tiny, scale, 1.0)
        Z = (X - self.offset_) / self.scale_
        means_init = None
        if phase is not None:
            bins = np.minimum((phase * k).astype(int), k - 1)
            counts = np.bincount(bins, minlength=k)
            if np.all(counts > 0):
                means_init = np.stack([Z[bins == j].mean(axis=0) for j in range(k)])
        gmm = GaussianMixture(
            n_components=k,
            covariance_type="full",
            reg_covar=self.reg_covar,
            means_init=means_init,
            random_state=self.random_state,
            max_iter=200,
        )
        gmm.fit(Z)
        self.weights_ = gmm.weights_
        self.means_ = gmm.means_
        self.covariances_ = gmm.covariances_
        # Precompute the conditioning terms of every component.
        i = input_dim
        S_ss = self.covariances_[:, :i, :i]
        S_xs = self.covariances_[:, i:, :i]
        S_xx = self.covariances_[:, i:, i:]
        L = np.linalg.cholesky(S_ss)
        self._L_ss = L
        self._log_norm = (
            np.log(self.weights_)
            - np.log(np.diagonal(L, axis1=1, axis2=2)).sum(axis=1)
            - 0.5 * i * np.log(2.0 * np.pi)
        )
        self._gain = np.linalg.solve(S_ss, np.swapaxes(S_xs, 1, 2)).transpose(0, 2, 1)  # (K, D, I)
        self._cond_cov = S_xx - self._gain @ np.swapaxes(S_xs, 1, 2)
        return self

    def predict(self, s: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Conditional mean and covariance of the output given the input.

        Parameters
        ----------
        s : (Q, I) array

        Returns
        -------
        mean : (Q, D) array
        cov : (Q, D, D) array
            The moment-matched mixture ``sum_k h_k (Sigma_k + mu_k mu_k^T) - mu mu^T``.
        """
        i = self.input_dim_
        zs = (s - self.offset_[:i]) / self.scale_[:i]
        diff = zs[:, None, :] - self.means_[None, :, :i]  # (Q, K, I)
        # Mahalanobis distances through the Cholesky factors, all components at once.
        sol = np.linalg.solve(self._L_ss[None], diff[..., None])[..., 0]
        log_p = self._log_norm[None, :] - 0.5 * np.sum(sol**2, axis=-1)  # (Q, K)
        h = np.exp(log_p - logsumexp(log_p, axis=1, keepdims=True))
        mu_k = self.means_[None, :, i:] + np.einsum("kdi,qki->qkd", self._gain, diff)
        mean = np.einsum("qk,qkd->qd", h, mu_k)
        second = np.einsum("qk,kde->qde", h, self._cond_cov) + np.einsum(
            "qk,qkd,qke->qde", h, mu_k, mu_k
        )
        cov = second - mean[:, :, None] * mean[:, None, :]
        cov = 0.5 * (cov + np.swapaxes(cov, 1, 2))
        sx = self.scale_[i:]
        return self.offset_[i:] + mean * sx, cov * sx[None, :, None] * sx[None, None, :]
