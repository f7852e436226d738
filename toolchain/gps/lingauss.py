"""Linear-Gaussian dynamics x' = F [x; u] + f + w, w ~ N(0, Sigma), from samples (REFERENCE.md §2).

With a normal-inverse-Wishart prior (mu0, Phi, m, n0) taken from a GMM of the same kind of data,
the sample covariance is pulled toward the prior before conditioning, which is what lets a few
points near a state give a usable local model.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)
class NiwPrior:
    """Normal-inverse-Wishart prior over the joint [x, u, x'] distribution."""

    mu0: np.ndarray  # [D]
    phi: np.ndarray  # [D, D]
    m: float
    n0: float


@dataclass(frozen=True, eq=False)
class LinearGaussian:
    F: np.ndarray  # [dx, dx + du]
    f: np.ndarray  # [dx]
    sigma: np.ndarray  # [dx, dx]


def gmm_prior(
    means: np.ndarray, covs: np.ndarray, resp: np.ndarray, strength: float = 1.0
) -> NiwPrior:
    """NIW prior for a set of points from a fitted GMM (REFERENCE.md §2).

    Args:
        means: ``[K, D]`` component means; covs: ``[K, D, D]``; resp: ``[N, K]`` responsibilities
            of the points of interest; strength: the prior's weight ``s``.
    """
    w = resp.mean(axis=0)
    w = w / w.sum()
    mu0 = w @ means
    d = means - mu0
    phi = strength * np.einsum("k,kij->ij", w, covs + np.einsum("ki,kj->kij", d, d))
    k, dim = means.shape
    n0 = strength * max(k - 2 - dim, 1) / max(k, 1)
    return NiwPrior(mu0, phi, strength, n0)


def fit(
    x: np.ndarray,
    u: np.ndarray,
    x_next: np.ndarray,
    prior: NiwPrior | None = None,
    reg: float = 1e-6,
) -> LinearGaussian:
    """Fit x' = F [x; u] + f from ``[N, dx]``, ``[N, du]``, ``[N, dx]`` samples.

    F = S_{x',xu} S_{xu}^-1, f = mean(x') - F mean([x; u]), Sigma = S_{x'x'} - F S_{xu} F^T, with S
    the (prior-conditioned) covariance; ``reg`` regularises the (x, u) block.
    """
    dx, du = x.shape[1], u.shape[1]
    s = np.concatenate([x, u, x_next], axis=1)
    n = len(s)
    mu = s.mean(axis=0)
    emp = np.cov(s, rowvar=False, bias=True) if n > 1 else np.zeros((s.shape[1], s.shape[1]))
    if prior is not None:
        d = (mu - prior.mu0)[:, None]
        sigma = (n * emp + prior.phi + (n * prior.m / (n + prior.m)) * (d @ d.T)) / (n + prior.n0)
    else:
        sigma = emp
    sigma = 0.5 * (sigma + sigma.T)
    i_xu = slice(0, dx + du)
    i_y = slice(dx + du, dx + du + dx)
    s_xu = sigma[i_xu, i_xu] + reg * np.eye(dx + du)
    s_yxu = sigma[i_y, i_xu]
    F = np.linalg.solve(s_xu, s_yxu.T).T
    f = mu[i_y] - F @ mu[i_xu]
    dyn = sigma[i_y, i_y] - F @ s_xu @ F.T
    return LinearGaussian(F, f, 0.5 * (dyn + dyn.T))
