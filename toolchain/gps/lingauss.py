"""Linear-Gaussian dynamics x' = F [x; u] + f + w, w ~ N(0, Sigma), from samples (docs/platform-facts.md section 5).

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
    """NIW prior for a set of points from a fitted GMM (docs/platform-facts.md section 5).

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
    F, f, dyn = condition(mu, sigma, dx, du, reg)
    return LinearGaussian(F, f, dyn)


def condition(
    mu: np.ndarray, cov: np.ndarray, dx: int, du: int, reg: float = 1e-6
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Condition joint Gaussians over [x, u, x'] (``mu [..., D]``, ``cov [..., D, D]``) into
    x' = F [x; u] + f + N(0, Sigma): F = S_{x',xu} S_{xu}^-1, f = mu_x' - F mu_xu,
    Sigma = S_{x'x'} - F S_{xu} F^T; ``reg`` regularises the (x, u) block. Batched."""
    ixu, iy = slice(0, dx + du), slice(dx + du, dx + du + dx)
    s_xu = cov[..., ixu, ixu] + reg * np.eye(dx + du)
    F = np.swapaxes(np.linalg.solve(s_xu, np.swapaxes(cov[..., iy, ixu], -1, -2)), -1, -2)
    f = mu[..., iy] - np.einsum("...ij,...j->...i", F, mu[..., ixu])
    dyn = cov[..., iy, iy] - F @ s_xu @ np.swapaxes(F, -1, -2)
    return F, f, 0.5 * (dyn + np.swapaxes(dyn, -1, -2))
