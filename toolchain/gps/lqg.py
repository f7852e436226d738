"""LQG backward pass with a KL penalty to the sampling policy (REFERENCE.md §2; paper Sec. 5),
vectorised over N independent sub-trajectories of T steps.

Cost per step: 1/2 [x;u]^T C [x;u] + c^T [x;u]. Sampling policy p(u|x) = N(K_bar x + k_bar, S_bar).
The augmented cost is C / eta + (-log p_bar) (the KL-constrained form, no entropy bonus): the gains
are those of C + eta * (-log p_bar) — for eta = 0 plain LQR, for eta -> inf the sampling policy —
and the policy covariance is (Q_uu / eta)^-1, which is never wider than S_bar, so the KL budget is
spent on moving the mean. A Q_uu whose smallest eigenvalue is below 1e-3 of its mean diagonal (or
not positive) is shifted up to that floor and counted (``Policy.regularised``), never a silent
NaN; the GPS loop should respond by raising eta.

Shapes: ``[N, T, ...]``; dx states, du actions.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)
class Policy:
    K: np.ndarray  # [N, T, du, dx]
    k: np.ndarray  # [N, T, du]
    cov: np.ndarray  # [N, T, du, du]
    regularised: int  # how many (n, t) needed Q_uu regularisation


def _kl_cost(
    K_bar: np.ndarray, k_bar: np.ndarray, S_bar: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Quadratic (C, c) of -log p_bar(u|x) over [x; u], up to a constant."""
    P = np.linalg.inv(S_bar)  # [..., du, du]
    KtP = np.swapaxes(K_bar, -1, -2) @ P
    Cxx = KtP @ K_bar
    Cxu = -KtP
    Cuu = P
    top = np.concatenate([Cxx, Cxu], axis=-1)
    bot = np.concatenate([np.swapaxes(Cxu, -1, -2), Cuu], axis=-1)
    C = np.concatenate([top, bot], axis=-2)
    cx = (KtP @ k_bar[..., None])[..., 0]
    cu = -(P @ k_bar[..., None])[..., 0]
    return C, np.concatenate([cx, cu], axis=-1)


def backward(
    F: np.ndarray,
    f: np.ndarray,
    C: np.ndarray,
    c: np.ndarray,
    K_bar: np.ndarray,
    k_bar: np.ndarray,
    S_bar: np.ndarray,
    eta: float | np.ndarray,
    reg: float = 1e-6,
    kl_cost: tuple[np.ndarray, np.ndarray] | None = None,
) -> Policy:
    """Time-varying linear-Gaussian policy minimising cost + eta * KL(p || p_bar).

    Args:
        F: ``[N, T, dx, dx + du]``; f: ``[N, T, dx]`` dynamics x_{t+1} = F [x; u] + f.
        C: ``[N, T, D, D]``; c: ``[N, T, D]`` cost, D = dx + du.
        K_bar, k_bar, S_bar: ``[N, T, du, dx]``, ``[N, T, du]``, ``[N, T, du, du]`` sampling policy.
        eta: KL weight (>= 0), one for all or ``[N]``, one per sub-trajectory.
        kl_cost: ``_kl_cost(K_bar, k_bar, S_bar)`` if already computed (``solve_eta``).
    """
    n, t_len, dx, dxu = F.shape
    du = dxu - dx
    Ck, ck = kl_cost if kl_cost is not None else _kl_cost(K_bar, k_bar, S_bar)
    e = np.broadcast_to(np.asarray(eta, dtype=np.float64), (n,))
    e4, e3 = e[:, None, None, None], e[:, None, None]
    # gains come from C + eta * (-log p_bar); the covariance from its scaling C / eta - log p_bar
    Ct = C + e4 * Ck
    ct = c + e3 * ck
    cov_scale = np.maximum(e, 1e-12)[:, None, None]
    V = np.zeros((n, dx, dx))
    v = np.zeros((n, dx))
    K = np.zeros((n, t_len, du, dx))
    k = np.zeros((n, t_len, du))
    cov = np.zeros((n, t_len, du, du))
    regularised = 0
    ix, iu = slice(0, dx), slice(dx, dxu)
    for t in range(t_len - 1, -1, -1):
        Ft = F[:, t]
        FtT = np.swapaxes(Ft, -1, -2)
        Q = Ct[:, t] + FtT @ V @ Ft
        q = ct[:, t] + (FtT @ (v + (V @ f[:, t][..., None])[..., 0])[..., None])[..., 0]
        Quu = 0.5 * (Q[:, iu, iu] + np.swapaxes(Q[:, iu, iu], -1, -2))
        eig, vec = np.linalg.eigh(Quu)
        # floor for the smallest eigenvalue: relative to the matrix's own scale, so a barely
        # positive Q_uu cannot produce enormous gains that overflow V further back in time
        floor = np.maximum(reg, 1e-3 * np.abs(np.diagonal(Quu, axis1=1, axis2=2)).mean(axis=1))
        bad = eig.min(axis=1) < floor
        if bad.any():
            regularised += int(bad.sum())
            eig = eig + np.where(bad, floor - eig.min(axis=1), 0.0)[:, None]
        Quu_inv = (vec / eig[:, None, :]) @ np.swapaxes(vec, -1, -2)  # one eigh: check and inverse
        K[:, t] = -Quu_inv @ Q[:, iu, ix]
        k[:, t] = -(Quu_inv @ q[:, iu][..., None])[..., 0]
        cov[:, t] = cov_scale * Quu_inv  # Sigma_pi = (Q_uu / eta)^-1, never wider than S_bar
        Qxu = Q[:, ix, iu]
        V = Q[:, ix, ix] + Qxu @ K[:, t]
        V = 0.5 * (V + np.swapaxes(V, -1, -2))
        v = q[:, ix] + (Qxu @ k[:, t][..., None])[..., 0]
    return Policy(K, k, cov, regularised)


def forward(
    F: np.ndarray,
    f: np.ndarray,
    dyn_cov: np.ndarray,
    pol: Policy,
    mu0: np.ndarray,
    cov0: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Trajectory distribution under ``pol``: state means ``[N, T, dx]`` and covariances
    ``[N, T, dx, dx]`` (mu' = F [mu; K mu + k] + f, Sigma' = F Sigma_xu F^T + Sigma_dyn)."""
    n, t_len, dx, _ = F.shape
    mus = np.zeros((n, t_len, dx))
    covs = np.zeros((n, t_len, dx, dx))
    mu, cov = mu0.copy(), cov0.copy()
    for t in range(t_len):
        mus[:, t], covs[:, t] = mu, cov
        K, k = pol.K[:, t], pol.k[:, t]
        mu_u = (K @ mu[..., None])[..., 0] + k
        cxu = cov @ np.swapaxes(K, -1, -2)
        top = np.concatenate([cov, cxu], axis=-1)
        bot = np.concatenate([np.swapaxes(cxu, -1, -2), K @ cxu + pol.cov[:, t]], axis=-1)
        joint = np.concatenate([top, bot], axis=-2)
        Ft = F[:, t]
        mu = (Ft @ np.concatenate([mu, mu_u], axis=-1)[..., None])[..., 0] + f[:, t]
        cov = Ft @ joint @ np.swapaxes(Ft, -1, -2) + dyn_cov[:, t]
        cov = 0.5 * (cov + np.swapaxes(cov, -1, -2))
    return mus, covs


def kl_to_sampling(
    pol: Policy,
    mus: np.ndarray,
    covs: np.ndarray,
    K_bar: np.ndarray,
    k_bar: np.ndarray,
    S_bar: np.ndarray,
    S_bar_inv_logdet: tuple[np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """Mean over time of E_x KL(p(u|x) || p_bar(u|x)) under the trajectory distribution, ``[N]``.
    ``S_bar_inv_logdet``: (inverse, log-determinant) of ``S_bar`` if already computed."""
    P, logdet_bar = (
        S_bar_inv_logdet
        if S_bar_inv_logdet is not None
        else (np.linalg.inv(S_bar), np.linalg.slogdet(S_bar)[1])
    )
    dK = pol.K - K_bar
    dmu = (dK @ mus[..., None])[..., 0] + pol.k - k_bar
    du = pol.k.shape[-1]
    tr = np.trace(P @ pol.cov, axis1=-2, axis2=-1)
    spread = np.trace(P @ dK @ covs @ np.swapaxes(dK, -1, -2), axis1=-2, axis2=-1)
    mean = np.einsum("nti,ntij,ntj->nt", dmu, P, dmu)
    logdet = logdet_bar - np.linalg.slogdet(pol.cov)[1]
    return 0.5 * (tr + spread + mean - du + logdet).mean(axis=1)


def solve_eta(
    F: np.ndarray,
    f: np.ndarray,
    dyn_cov: np.ndarray,
    C: np.ndarray,
    c: np.ndarray,
    K_bar: np.ndarray,
    k_bar: np.ndarray,
    S_bar: np.ndarray,
    mu0: np.ndarray,
    cov0: np.ndarray,
    step_kl: float,
    iterations: int = 16,
    eta_range: tuple[float, float] = (1e-4, 1e8),
) -> tuple[Policy, np.ndarray, np.ndarray]:
    """Per sub-trajectory, the eta whose policy's KL to the sampling policy is closest to
    ``step_kl`` (geometric bisection; the KL falls as eta grows; 16 halvings of 12 decades
    leave eta within 0.05 %). Returns (policy, eta, kl)."""
    n = F.shape[0]
    lo = np.full(n, eta_range[0])
    hi = np.full(n, eta_range[1])
    kl_cost = _kl_cost(K_bar, k_bar, S_bar)  # the same for every eta
    inv_logdet = (np.linalg.inv(S_bar), np.linalg.slogdet(S_bar)[1])
    for _ in range(iterations):
        eta = np.sqrt(lo * hi)
        pol = backward(F, f, C, c, K_bar, k_bar, S_bar, eta, kl_cost=kl_cost)
        mus, covs = forward(F, f, dyn_cov, pol, mu0, cov0)
        too_far = kl_to_sampling(pol, mus, covs, K_bar, k_bar, S_bar, inv_logdet) > step_kl
        lo = np.where(too_far, eta, lo)  # too far from the sampling policy: larger eta
        hi = np.where(too_far, hi, eta)
    eta = np.sqrt(lo * hi)
    pol = backward(F, f, C, c, K_bar, k_bar, S_bar, eta, kl_cost=kl_cost)
    mus, covs = forward(F, f, dyn_cov, pol, mu0, cov0)
    return pol, eta, kl_to_sampling(pol, mus, covs, K_bar, k_bar, S_bar, inv_logdet)
