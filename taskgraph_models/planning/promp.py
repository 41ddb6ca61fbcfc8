"""Probabilistic movement primitives (Paraschos et al. 2013), numpy/scipy only (section IV-D).

A ProMP is a Gaussian over basis-function weights w ~ N(mu_w, Sigma_w); a trajectory is
y_t = Psi_t^T w + eps_y, eps_y ~ N(0, Sigma_y) (Paraschos eq. 1), so the whole trajectory is
Gaussian, tau ~ N(Phi mu_w, Phi Sigma_w Phi^T + Sigma_y) (eq. 2, the weights integrated out).
Here D dimensions (e.g. 7 = xyz + rotation vector + gripper) share one normalised RBF basis
over the phase z in [0, 1]; Sigma_w is the FULL (D*K, D*K) covariance, so dimensions covary.

Layouts (dimension-major, as movement_primitives): weights ``w[d*K + k]``; trajectories as
vectors ``tau[d*T + t]``; the block basis ``Phi = I_D kron Psi`` is (D*T, D*K).

Usage::

    promp = ProMP(7, n_weights_per_dim=10).imitate(Ts, Ys)  # Ys[i]: (T_i, 7)
    Y = promp.mean_trajectory(T)  # (len(T), 7)
    via = promp.condition_position(xyz, t=1.0, dims=[0, 1, 2])  # a NEW ProMP
    d = via.mahalanobis(rollout, T_rollout, dims=[0, 1, 2])
    samples = promp.sample_trajectories(T, 20, np.random.default_rng(0))  # (20, len(T), 7)
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from typing import Any

import numpy as np
from scipy.linalg import LinAlgError, cho_factor, cho_solve

from bimacs_pipeline.errors import FormatVersionError

PROMP_FORMAT_VERSION = 1


class ProMP:
    """A ProMP over ``n_dims`` dimensions with ``n_weights_per_dim`` RBFs each.

    Args:
        n_dims: D, the dimensions of a trajectory sample.
        n_weights_per_dim: K, basis functions per dimension, centres c_k = linspace(0, 1, K).
        basis_width: standard deviation of each Gaussian RBF in phase units (h = width**2);
            None: half the centre spacing, 0.5 / (K - 1).
        ridge: lambda of the per-demonstration ridge regression of the weights.
        sigma_w: variance added to the diagonal of the weight covariance (Sigma_w + sigma_w I),
            which keeps it positive definite with fewer demonstrations than weights.
        sigma_y: observation noise VARIANCE per dimension (Sigma_y = diag(sigma_y)); a float
            or D floats. Default conditioning accuracy and part of the trajectory covariance.
        jitter: relative diagonal jitter (times the mean diagonal) added when a Cholesky
            factorisation of a near-singular covariance fails; x10 per retry, 9 retries.
    """

    def __init__(
        self,
        n_dims: int,
        n_weights_per_dim: int = 10,
        *,
        basis_width: float | None = None,
        ridge: float = 1e-8,
        sigma_w: float = 1e-6,
        sigma_y: float | Sequence[float] = 1e-4,
        jitter: float = 1e-10,
    ) -> None:
        self.n_dims, self.n_weights_per_dim = int(n_dims), int(n_weights_per_dim)
        K = self.n_weights_per_dim
        self.basis_width = float(basis_width if basis_width is not None else 0.5 / max(K - 1, 1))
        self.ridge, self.sigma_w, self.jitter = float(ridge), float(sigma_w), float(jitter)
        self.sigma_y = np.broadcast_to(np.asarray(sigma_y, float), (self.n_dims,)).copy()
        self.centers = np.linspace(0.0, 1.0, K) if K > 1 else np.array([0.5])
        self.n_weights = self.n_dims * K
        self.weight_mean = np.zeros(self.n_weights)  # (D*K,)
        self.weight_cov = np.eye(self.n_weights)  # (D*K, D*K)
        self.n_demos = 0

    # ---------------------------------------------------------------- basis and phase
    @staticmethod
    def phase(T: np.ndarray) -> np.ndarray:
        """Map times to the phase z = (T - T[0]) / (T[-1] - T[0]) in [0, 1]."""
        T = np.asarray(T, dtype=float)
        if T.ndim != 1 or len(T) < 2 or T[-1] <= T[0]:
            raise ValueError("times must be 1-D and increasing to map them to a phase")
        return (T - T[0]) / (T[-1] - T[0])

    def _z(self, T: np.ndarray, normalize: bool) -> np.ndarray:
        return self.phase(T) if normalize else np.atleast_1d(np.asarray(T, dtype=float))

    def basis(self, z: np.ndarray) -> np.ndarray:
        """Normalised RBFs Psi (len(z), K), Paraschos sec. 2.1:
        b_k = exp(-(z - c_k)^2 / 2h), psi_k = b_k / sum_j b_j."""
        z = np.atleast_1d(np.asarray(z, dtype=float))
        logb = -((z[:, None] - self.centers[None]) ** 2) / (2.0 * self.basis_width**2)
        b = np.exp(logb - logb.max(axis=1, keepdims=True))  # stable for narrow widths
        return b / b.sum(axis=1, keepdims=True)  # (T, K)

    def block_basis(self, z: np.ndarray, dims: Sequence[int] | None = None) -> np.ndarray:
        """Phi = I_D kron Psi (D*T, D*K), rows of the selected ``dims`` only (sec. 2.1)."""
        Phi = np.kron(np.eye(self.n_dims), self.basis(z))  # (D*T, D*K)
        if dims is None:
            return Phi
        T = len(np.atleast_1d(z))
        rows = (np.asarray(dims)[:, None] * T + np.arange(T)[None]).ravel()  # dim-major
        return Phi[rows]  # (|dims|*T, D*K)

    # ---------------------------------------------------------------- learning
    def imitate(self, Ts: Sequence[np.ndarray], Ys: Sequence[np.ndarray]) -> ProMP:
        """Fit mu_w, Sigma_w from demonstrations of possibly different lengths.

        Each demonstration's times are mapped to the phase [0, 1]; its weights are the ridge
        solution W_i = (Psi^T Psi + lambda I)^-1 Psi^T Y_i per dimension; mu_w and Sigma_w
        are their maximum-likelihood mean and covariance (1/N) plus sigma_w I.
        """
        if len(Ts) != len(Ys) or not Ts:
            raise ValueError(f"need matching, non-empty Ts and Ys, got {len(Ts)} and {len(Ys)}")
        W = np.empty((len(Ts), self.n_weights))  # (N, D*K)
        for i, (T, Y) in enumerate(zip(Ts, Ys)):
            Y = np.asarray(Y, dtype=float)
            if Y.ndim != 2 or Y.shape != (len(T), self.n_dims):
                raise ValueError(f"demo {i}: Y {Y.shape} must be (len(T)={len(T)}, {self.n_dims})")
            Psi = self.basis(self.phase(T))  # (T_i, K)
            A = Psi.T @ Psi + self.ridge * np.eye(self.n_weights_per_dim)
            W[i] = np.linalg.solve(A, Psi.T @ Y).T.ravel()  # (K, D) -> dim-major (D*K,)
        self.weight_mean = W.mean(axis=0)
        centred = W - self.weight_mean
        self.weight_cov = centred.T @ centred / len(W) + self.sigma_w * np.eye(self.n_weights)
        self.n_demos = len(W)
        return self

    def from_weight_distribution(self, mean: np.ndarray, cov: np.ndarray) -> ProMP:
        """Set mu_w (D*K,) and Sigma_w (D*K, D*K) directly; returns self."""
        mean, cov = np.asarray(mean, float), np.asarray(cov, float)
        if mean.shape != (self.n_weights,) or cov.shape != (self.n_weights,) * 2:
            raise ValueError(f"expected ({self.n_weights},) and {(self.n_weights,) * 2}")
        self.weight_mean, self.weight_cov = mean.copy(), cov.copy()
        return self

    # ---------------------------------------------------------------- trajectory distribution
    def mean_trajectory(self, T: np.ndarray, normalize: bool = True) -> np.ndarray:
        """Mean trajectory (len(T), D). ``normalize=False``: T already holds phases."""
        Psi = self.basis(self._z(T, normalize))  # (T, K)
        return Psi @ self.weight_mean.reshape(self.n_dims, -1).T  # (T, K) @ (K, D)

    def cov_trajectory(
        self, T: np.ndarray, normalize: bool = True, noise: bool = False
    ) -> np.ndarray:
        """Covariance Phi Sigma_w Phi^T (D*T, D*T), dim-major; ``noise`` adds Sigma_y (eq. 2)."""
        z = self._z(T, normalize)
        Phi = self.block_basis(z)
        C = Phi @ self.weight_cov @ Phi.T
        if noise:
            C[np.diag_indices_from(C)] += np.repeat(self.sigma_y, len(z))
        return C

    def var_trajectory(self, T: np.ndarray, normalize: bool = True) -> np.ndarray:
        """Per-step, per-dimension variance (len(T), D) without Sigma_y, no (D*T)^2 matrix."""
        Psi = self.basis(self._z(T, normalize))  # (T, K)
        K = self.n_weights_per_dim
        blocks = self.weight_cov.reshape(self.n_dims, K, self.n_dims, K)
        diag = blocks[np.arange(self.n_dims), :, np.arange(self.n_dims)]  # (D, K, K)
        return np.maximum(np.einsum("tk,dkl,tl->td", Psi, diag, Psi), 0.0)

    def sample_trajectories(
        self, T: np.ndarray, n: int, rng: np.random.Generator, normalize: bool = True,
        noise: bool = False,
    ) -> np.ndarray:  # fmt: skip
        """``n`` trajectories (n, len(T), D) from w ~ N(mu_w, Sigma_w) (+ eps_y if ``noise``)."""
        Psi = self.basis(self._z(T, normalize))  # (T, K)
        W = rng.multivariate_normal(self.weight_mean, self.weight_cov, size=n)  # (n, D*K)
        Y = np.einsum("tk,ndk->ntd", Psi, W.reshape(n, self.n_dims, -1))  # (n, T, D)
        if noise:
            Y = Y + rng.standard_normal(Y.shape) * np.sqrt(self.sigma_y)
        return Y

    # ---------------------------------------------------------------- conditioning (sec. 2.2)
    def condition_position(
        self,
        y: np.ndarray,
        t: float = 0.0,
        dims: Sequence[int] | None = None,
        cov: float | np.ndarray | None = None,
    ) -> ProMP:
        """A NEW ProMP conditioned on observing ``y`` at phase ``t`` in the dimensions ``dims``.

        p(w | y*_t) ~ N(y*_t | H w, Sigma*) p(w) with H the rows of Psi_t^T for ``dims``;
        L = Sigma_w H^T (Sigma* + H Sigma_w H^T)^-1,
        mu_w' = mu_w + L (y*_t - H mu_w)     (eq. 5),
        Sigma_w' = Sigma_w - L H Sigma_w     (eq. 6).

        Args:
            y: observed values, one per dim in ``dims`` (all D if None).
            t: the phase in [0, 1] (0: start state, 1: end point, else a via point).
            dims: observed dimensions; None: all. Unobserved dims move via Sigma_w's
                cross-covariance.
            cov: Sigma*, the observation's covariance: a scalar variance, per-dim variances or
                a matrix; None: sigma_y of those dims.
        """
        dims = list(range(self.n_dims)) if dims is None else [int(d) for d in dims]
        y = np.atleast_1d(np.asarray(y, dtype=float))
        if y.shape != (len(dims),):
            raise ValueError(f"y {y.shape} must hold one value per observed dim {dims}")
        H = self.block_basis(np.array([t], float), dims)  # (|dims|, D*K)
        if cov is None:
            S_obs = np.diag(self.sigma_y[dims])
        else:
            c = np.asarray(cov, dtype=float)
            S_obs = c if c.ndim == 2 else np.diag(np.broadcast_to(c, (len(dims),)))
        SH = self.weight_cov @ H.T  # (D*K, |dims|)
        factor = self._cholesky(S_obs + H @ SH)
        L = cho_solve(factor, SH.T).T  # Sigma_w H^T S^-1, (D*K, |dims|)
        new = copy.deepcopy(self)
        new.weight_mean = self.weight_mean + L @ (y - H @ self.weight_mean)
        cov_new = self.weight_cov - L @ SH.T
        new.weight_cov = 0.5 * (cov_new + cov_new.T)  # exact symmetry against rounding
        return new

    # ---------------------------------------------------------------- scoring
    def _cholesky(self, C: np.ndarray) -> tuple[np.ndarray, bool]:
        """cho_factor of C; if that fails, of C + eps I, eps = jitter * mean(diag C), x10 per
        further failure (9 tries)."""
        scale = float(np.mean(np.diag(C)))
        scale = scale if scale > 0 else 1.0  # an all-zero covariance: absolute jitter
        jitter = 0.0
        for _ in range(10):
            try:
                return cho_factor(C + jitter * scale * np.eye(len(C)), lower=True)
            except LinAlgError:
                jitter = max(jitter * 10.0, self.jitter)
        raise LinAlgError(f"covariance not positive definite even with jitter {jitter:g}")

    def _gaussian(
        self, Y: np.ndarray, T: np.ndarray, dims: Sequence[int] | None, normalize: bool,
        extra_var: float = 0.0,
    ) -> tuple[np.ndarray, tuple[np.ndarray, bool]]:
        z = self._z(T, normalize)
        dims = list(range(self.n_dims)) if dims is None else [int(d) for d in dims]
        Y = np.asarray(Y, dtype=float)
        if Y.shape != (len(z), len(dims)):
            raise ValueError(f"Y {Y.shape} must be (len(T)={len(z)}, |dims|={len(dims)})")
        Phi = self.block_basis(z, dims)  # (|dims|*T, D*K)
        C = Phi @ self.weight_cov @ Phi.T
        # + Sigma_y (+ the estimate's own error variance)
        C[np.diag_indices_from(C)] += np.repeat(self.sigma_y[dims], len(z)) + extra_var
        r = Y.T.ravel() - Phi @ self.weight_mean  # dim-major residual
        return r, self._cholesky(C)

    def mahalanobis(self, Y: np.ndarray, T: np.ndarray, dims: Sequence[int] | None = None,
                    normalize: bool = True, extra_var: float = 0.0) -> float:  # fmt: skip
        """Mahalanobis distance sqrt(r^T C^-1 r) of trajectory Y (len(T), |dims|) under
        N(Phi mu_w, Phi Sigma_w Phi^T + Sigma_y + extra_var I), restricted to ``dims`` (all if
        None). ``extra_var`` is the variance of Y's own error where Y is an estimate (a model's
        predicted rollout), so that the distance measures disagreement beyond that error."""
        r, factor = self._gaussian(Y, T, dims, normalize, extra_var)
        return float(np.sqrt(max(r @ cho_solve(factor, r), 0.0)))

    def log_likelihood(self, Y: np.ndarray, T: np.ndarray, dims: Sequence[int] | None = None,
                       normalize: bool = True) -> float:  # fmt: skip
        """log N(Y; Phi mu_w, Phi Sigma_w Phi^T + Sigma_y) of the whole trajectory."""
        r, factor = self._gaussian(Y, T, dims, normalize)
        logdet = 2.0 * np.log(np.diag(factor[0])).sum()
        return float(-0.5 * (r @ cho_solve(factor, r) + logdet + len(r) * np.log(2 * np.pi)))

    # ---------------------------------------------------------------- persistence
    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (plain lists and numbers) with a format version."""
        return {
            "format_version": PROMP_FORMAT_VERSION,
            "n_dims": self.n_dims,
            "n_weights_per_dim": self.n_weights_per_dim,
            "basis_width": self.basis_width,
            "ridge": self.ridge,
            "sigma_w": self.sigma_w,
            "sigma_y": self.sigma_y.tolist(),
            "jitter": self.jitter,
            "n_demos": self.n_demos,
            "weight_mean": self.weight_mean.tolist(),
            "weight_cov": self.weight_cov.tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ProMP:
        """Inverse of :meth:`to_dict`; refuses another format version."""
        if d.get("format_version") != PROMP_FORMAT_VERSION:
            raise FormatVersionError(
                f"ProMP format version {d.get('format_version')!r}, this code reads "
                f"{PROMP_FORMAT_VERSION}"
            )
        promp = cls(
            d["n_dims"], d["n_weights_per_dim"], basis_width=d["basis_width"], ridge=d["ridge"],
            sigma_w=d["sigma_w"], sigma_y=d["sigma_y"], jitter=d["jitter"],
        )  # fmt: skip
        promp.from_weight_distribution(np.array(d["weight_mean"]), np.array(d["weight_cov"]))
        promp.n_demos = int(d["n_demos"])
        return promp
