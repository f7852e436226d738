"""LQG backward pass with a KL penalty to the sampling policy (paper Sec. 5; ``docs/training.md``),
vectorised over N independent sub-trajectories of T steps.

Cost per step: 1/2 [x;u]^T C [x;u] + c^T [x;u]. Sampling policy p(u|x) = N(K_bar x + k_bar, S_bar).
The augmented cost is C / eta + (-log p_bar) (the KL-constrained form, no entropy bonus): the gains
are those of C + eta * (-log p_bar) — for eta = 0 plain LQR, for eta -> inf the sampling policy —
and the policy covariance is (Q_uu / eta)^-1, which is never wider than S_bar, so the KL budget is
spent on moving the mean. A Q_uu whose smallest eigenvalue is below 1e-3 of its mean diagonal (or
not positive) is shifted up to that floor and counted (``Policy.regularised``), never a silent
NaN; the GPS loop should respond by raising eta.

Shapes: ``[N, T, ...]``; dx states, du actions. Arrays that are the same for every point and step
(the cost's C, an isotropic S_bar, a zero K_bar) may be passed as ``np.broadcast_to`` views: they
are never materialised per point (``_shared``), which is what keeps 10,000 points x 20 steps in
memory.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)
class Policy:
    K: np.ndarray  # [N, T, du, dx]
    k: np.ndarray  # [N, T, du]
    cov: np.ndarray  # [N, T, du, du]
    regularised: int  # how many (n, t) needed Q_uu regularisation
    logdet_cov: np.ndarray | None = None  # [N, T] log det cov (from the backward pass)


def _shared(a: np.ndarray) -> np.ndarray | None:
    """``a[0, 0]`` when ``a [N, T, ...]`` is one array broadcast over points and steps, else None."""
    return a[0, 0] if a.ndim >= 2 and a.strides[0] == 0 and a.strides[1] == 0 else None


@dataclass(frozen=True, eq=False)
class SamplingPolicy:
    """p_bar(u|x) = N(K_bar x + k_bar, S_bar) with the inverse and log det of S_bar computed once
    (``P`` and ``logdet`` are ``[du, du]`` / scalar when S_bar is shared, else per point)."""

    K_bar: np.ndarray  # [N, T, du, dx]
    k_bar: np.ndarray  # [N, T, du]
    S_bar: np.ndarray  # [N, T, du, du]
    P: np.ndarray
    logdet: np.ndarray
    zero_gain: bool
    p_scalar: float | None  # P = p_scalar * I (an isotropic S_bar shared by all points)

    @classmethod
    def of(cls, K_bar: np.ndarray, k_bar: np.ndarray, S_bar: np.ndarray) -> SamplingPolicy:
        s0 = _shared(S_bar)
        if s0 is not None:
            P, logdet = np.linalg.inv(s0), np.linalg.slogdet(s0)[1]
        else:
            P, logdet = np.linalg.inv(S_bar), np.linalg.slogdet(S_bar)[1]
        k0 = _shared(K_bar)
        zero = k0 is not None and not np.any(k0)
        iso = s0 is not None and np.allclose(
            P, P[0, 0] * np.eye(len(P)), rtol=0, atol=1e-12 * abs(P[0, 0])
        )
        return cls(K_bar, k_bar, S_bar, P, logdet, zero, float(P[0, 0]) if iso else None)

    def P_at(self, t: int) -> np.ndarray:
        return self.P if self.P.ndim == 2 else self.P[:, t]


def _kl_cost_at(sp: SamplingPolicy, t: int, dx: int) -> tuple[np.ndarray, np.ndarray]:
    """Quadratic (C, c) of -log p_bar(u|x) over [x; u] at step t, up to a constant."""
    P = sp.P_at(t)
    k_bar = sp.k_bar[:, t]
    n, du = k_bar.shape
    cu = -(k_bar @ P) if P.ndim == 2 else -(P @ k_bar[..., None])[..., 0]
    C = np.zeros((n, dx + du, dx + du))
    if sp.zero_gain:
        C[:, dx:, dx:] = P
        return C, np.concatenate([np.zeros((n, dx)), cu], axis=-1)
    K = sp.K_bar[:, t]
    KtP = np.swapaxes(K, -1, -2) @ P
    C[:, :dx, :dx] = KtP @ K
    C[:, :dx, dx:] = -KtP
    C[:, dx:, :dx] = -np.swapaxes(KtP, -1, -2)
    C[:, dx:, dx:] = P
    cx = (KtP @ k_bar[..., None])[..., 0]
    return C, np.concatenate([cx, cu], axis=-1)


def _inverse_above_floor(
    Quu: np.ndarray, reg: float, eye_u: np.ndarray
) -> tuple[np.ndarray, np.ndarray, int]:
    """``Quu`` ``[N, du, du]`` inverted with its smallest eigenvalue held at a floor relative to
    the matrix's own scale, so a barely positive Q_uu cannot produce enormous gains that
    overflow V further back in time: the inverses, their log-determinants (of ``Quu``), and how
    many were lifted to the floor."""
    floor = np.maximum(reg, 1e-3 * np.abs(np.diagonal(Quu, axis1=1, axis2=2)).mean(axis=1))
    try:  # all above the floor (the usual case): a Cholesky factorisation says so, cheaply
        np.linalg.cholesky(Quu - floor[:, None, None] * eye_u)
        L = np.linalg.cholesky(Quu)
        return np.linalg.inv(Quu), 2.0 * np.log(np.diagonal(L, axis1=1, axis2=2)).sum(axis=1), 0
    except np.linalg.LinAlgError:  # some are not: lift their spectrum to the floor
        eig, vec = np.linalg.eigh(Quu)
        bad = eig.min(axis=1) < floor
        eig = eig + np.where(bad, floor - eig.min(axis=1), 0.0)[:, None]
        inv = (vec / eig[:, None, :]) @ np.swapaxes(vec, -1, -2)
        return inv, np.log(eig).sum(axis=1), int(bad.sum())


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
    sampling: SamplingPolicy | None = None,
) -> Policy:
    """Time-varying linear-Gaussian policy minimising cost + eta * KL(p || p_bar).

    Args:
        F: ``[N, T, dx, dx + du]``; f: ``[N, T, dx]`` dynamics x_{t+1} = F [x; u] + f.
        C: ``[N, T, D, D]``; c: ``[N, T, D]`` cost, D = dx + du.
        K_bar, k_bar, S_bar: ``[N, T, du, dx]``, ``[N, T, du]``, ``[N, T, du, du]`` sampling policy.
        eta: KL weight (>= 0), one for all or ``[N]``, one per sub-trajectory.
        sampling: ``SamplingPolicy.of(K_bar, k_bar, S_bar)`` if already computed (``solve_eta``).
    """
    n, t_len, dx, dxu = F.shape
    du = dxu - dx
    sp = sampling if sampling is not None else SamplingPolicy.of(K_bar, k_bar, S_bar)
    e = np.broadcast_to(np.asarray(eta, dtype=np.float64), (n,))
    e3, e2 = e[:, None, None], e[:, None]
    cov_scale = np.maximum(e, 1e-12)[:, None, None]
    log_scale = np.log(cov_scale[:, 0, 0])
    V = np.zeros((n, dx, dx))
    v = np.zeros((n, dx))
    K = np.zeros((n, t_len, du, dx))
    k = np.zeros((n, t_len, du))
    cov = np.zeros((n, t_len, du, du))
    logdet = np.zeros((n, t_len))
    regularised = 0
    ix, iu = slice(0, dx), slice(dx, dxu)
    eye_u = np.eye(du)
    diag_u = dx + np.arange(du)
    for t in range(t_len - 1, -1, -1):
        # gains come from C + eta * (-log p_bar); the covariance from its scaling C / eta - log p_bar
        Ft = F[:, t]
        FtT = np.swapaxes(Ft, -1, -2)
        Q = C[:, t] + FtT @ V @ Ft
        q = c[:, t] + (FtT @ (v + (V @ f[:, t][..., None])[..., 0])[..., None])[..., 0]
        if sp.zero_gain:  # -log p_bar only touches the u block: no D x D temporaries
            k_bar_t = sp.k_bar[:, t]
            if sp.p_scalar is not None:
                Q[:, diag_u, diag_u] += (e * sp.p_scalar)[:, None]
                q[:, iu] -= e2 * sp.p_scalar * k_bar_t
            else:
                P = sp.P_at(t)
                Q[:, iu, iu] += e3 * P
                q[:, iu] -= e2 * (k_bar_t @ P if P.ndim == 2 else (P @ k_bar_t[..., None])[..., 0])
        else:
            Ck, ck = _kl_cost_at(sp, t, dx)
            Q = Q + e3 * Ck
            q = q + e2 * ck
        Quu = 0.5 * (Q[:, iu, iu] + np.swapaxes(Q[:, iu, iu], -1, -2))
        Quu_inv, ld, lifted = _inverse_above_floor(Quu, reg, eye_u)
        regularised += lifted
        K[:, t] = -Quu_inv @ Q[:, iu, ix]
        k[:, t] = -(Quu_inv @ q[:, iu][..., None])[..., 0]
        cov[:, t] = cov_scale * Quu_inv  # Sigma_pi = (Q_uu / eta)^-1, never wider than S_bar
        logdet[:, t] = du * log_scale - ld
        Qxu = Q[:, ix, iu]
        V = Q[:, ix, ix] + Qxu @ K[:, t]
        V = 0.5 * (V + np.swapaxes(V, -1, -2))
        v = q[:, ix] + (Qxu @ k[:, t][..., None])[..., 0]
    return Policy(K, k, cov, regularised, logdet)


def forward(
    F: np.ndarray,
    f: np.ndarray,
    dyn_cov: np.ndarray,
    pol: Policy,
    mu0: np.ndarray,
    cov0: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Trajectory distribution under ``pol``: state means ``[N, T, dx]`` and covariances
    ``[N, T, dx, dx]`` (mu' = F [mu; K mu + k] + f, Sigma' = F Sigma_xu F^T + Sigma_dyn, written
    in closed loop: A Sigma A^T + F_u Sigma_pi F_u^T + Sigma_dyn with A = F_x + F_u K)."""
    n, t_len, dx, _ = F.shape
    mus = np.zeros((n, t_len, dx))
    covs = np.zeros((n, t_len, dx, dx))
    mu, cov = mu0.copy(), cov0.copy()
    for t in range(t_len):
        mus[:, t], covs[:, t] = mu, cov
        Fx, Fu = F[:, t, :, :dx], F[:, t, :, dx:]
        A = Fx + Fu @ pol.K[:, t]
        mu = (A @ mu[..., None])[..., 0] + (Fu @ pol.k[:, t][..., None])[..., 0] + f[:, t]
        cov = A @ cov @ np.swapaxes(A, -1, -2) + Fu @ pol.cov[:, t] @ np.swapaxes(Fu, -1, -2)
        cov = cov + dyn_cov[:, t]
        cov = 0.5 * (cov + np.swapaxes(cov, -1, -2))
    return mus, covs


def kl_to_sampling(
    pol: Policy,
    mus: np.ndarray,
    covs: np.ndarray,
    K_bar: np.ndarray,
    k_bar: np.ndarray,
    S_bar: np.ndarray,
    sampling: SamplingPolicy | None = None,
) -> np.ndarray:
    """Mean over time of E_x KL(p(u|x) || p_bar(u|x)) under the trajectory distribution, ``[N]``."""
    sp = sampling if sampling is not None else SamplingPolicy.of(K_bar, k_bar, S_bar)
    P = sp.P
    du = pol.k.shape[-1]
    dK = pol.K if sp.zero_gain else pol.K - K_bar
    dmu = (dK @ mus[..., None])[..., 0] + pol.k - k_bar
    logdet_cov = pol.logdet_cov if pol.logdet_cov is not None else np.linalg.slogdet(pol.cov)[1]
    if sp.p_scalar is not None:  # P = p I: traces and norms
        p = sp.p_scalar
        tr = p * np.trace(pol.cov, axis1=-2, axis2=-1)
        spread = p * np.einsum("...ij,...ij->...", dK, dK @ covs)
        mean = p * np.einsum("...i,...i->...", dmu, dmu)
        return 0.5 * (tr + spread + mean - du + sp.logdet - logdet_cov).mean(axis=1)
    if P.ndim == 2:
        tr = np.einsum("ij,...ji->...", P, pol.cov)
        PdK = P @ dK
        mean = np.einsum("...i,ij,...j->...", dmu, P, dmu)
    else:
        tr = np.einsum("...ij,...ji->...", P, pol.cov)
        PdK = P @ dK
        mean = np.einsum("nti,ntij,ntj->nt", dmu, P, dmu)
    spread = np.einsum("...ij,...ij->...", PdK, dK @ covs)  # tr(P dK Sigma dK^T)
    logdet = sp.logdet - logdet_cov
    return 0.5 * (tr + spread + mean - du + logdet).mean(axis=1)


@dataclass(frozen=True, eq=False)
class Problem:
    """N sub-trajectories' KL-penalised LQG problems (shapes in ``backward``): the dynamics
    x_{t+1} ~ N(F [x; u] + f, dyn_cov), the cost (C, c), the sampling policy (K_bar, k_bar,
    S_bar) and the start distribution N(mu0, cov0) (``[N, dx]``, ``[N, dx, dx]``)."""

    F: np.ndarray
    f: np.ndarray
    dyn_cov: np.ndarray
    C: np.ndarray
    c: np.ndarray
    K_bar: np.ndarray
    k_bar: np.ndarray
    S_bar: np.ndarray
    mu0: np.ndarray
    cov0: np.ndarray

    @functools.cached_property
    def sampling(self) -> SamplingPolicy:
        return SamplingPolicy.of(self.K_bar, self.k_bar, self.S_bar)

    def run(
        self, eta: float | np.ndarray
    ) -> tuple[Policy, np.ndarray, tuple[np.ndarray, np.ndarray]]:
        """The policy for KL weight ``eta``, its KL to the sampling policy ``[N]`` and its
        forward pass (state means and covariances)."""
        sp = self.sampling
        pol = backward(self.F, self.f, self.C, self.c, self.K_bar, self.k_bar, self.S_bar, eta,
                       sampling=sp)  # fmt: skip
        mus, covs = forward(self.F, self.f, self.dyn_cov, pol, self.mu0, self.cov0)
        kl = kl_to_sampling(pol, mus, covs, self.K_bar, self.k_bar, self.S_bar, sampling=sp)
        return pol, kl, (mus, covs)


def solve_eta(
    problem: Problem,
    step_kl: float,
    iterations: int = 14,
    eta_range: tuple[float, float] = (1e-4, 1e8),
    rtol: float = 0.05,
    eta0: float | np.ndarray = 0.03,
) -> tuple[Policy, np.ndarray, np.ndarray, tuple[np.ndarray, np.ndarray]]:
    """Per sub-trajectory, the eta whose policy's KL to the sampling policy is within ``rtol`` of
    ``step_kl``. The KL falls as eta grows; the root of log KL - log step_kl over log eta is
    found from ``eta0`` (a warm start) by stepping a decade at a time until it is bracketed, then
    by the Illinois variant of regula falsi: 5-7 backward/forward passes instead of the 17 of
    bisection (``solve_eta_bisection``, the reference). Every pass evaluates all points; a point
    within tolerance keeps its eta. A point not converged after ``iterations`` takes the middle
    of its bracket. Returns (policy, eta, kl, (state means, covariances) of the policy's forward
    pass, ``[n, T, dx]`` and ``[n, T, dx, dx]``)."""
    n = problem.F.shape[0]
    lo_x, hi_x = np.log(eta_range[0]), np.log(eta_range[1])
    target = np.log(step_kl)
    tol = np.log1p(rtol)

    def run(x: np.ndarray) -> tuple[Policy, np.ndarray, tuple[np.ndarray, np.ndarray]]:
        return problem.run(np.exp(x))

    x = np.clip(np.log(np.broadcast_to(np.asarray(eta0, dtype=np.float64), (n,))), lo_x, hi_x)
    a, b = np.full(n, np.nan), np.full(n, np.nan)  # log eta with the KL above / below the step
    fa, fb = np.full(n, np.nan), np.full(n, np.nan)
    kept = np.zeros(n, dtype=np.int8)  # Illinois: +1 a kept last time, -1 b kept
    active = np.ones(n, dtype=bool)
    pol, kl, states = run(x)
    for _ in range(iterations):
        gx = np.log(np.maximum(kl, 1e-300)) - target
        active &= np.abs(gx) > tol
        active &= ~(((x >= hi_x) & (gx > 0)) | ((x <= lo_x) & (gx < 0)))  # eta_range's end
        if not active.any():
            break
        up = active & (gx > 0)  # KL too large: eta too small, x is the new lower end
        dn = active & (gx <= 0)
        keep_a = dn & ~np.isnan(a)
        keep_b = up & ~np.isnan(b)
        a, fa = np.where(up, x, a), np.where(up, gx, fa)
        b, fb = np.where(dn, x, b), np.where(dn, gx, fb)
        fa = np.where(keep_a & (kept == 1), fa / 2, fa)
        fb = np.where(keep_b & (kept == -1), fb / 2, fb)
        kept = np.where(keep_a, 1, np.where(keep_b, -1, 0)).astype(np.int8)
        both = active & ~np.isnan(a) & ~np.isnan(b)
        with np.errstate(invalid="ignore", divide="ignore"):
            secant = b - fb * (b - a) / (fb - fa)
        step = np.where(np.isnan(b), a + np.log(10.0), b - np.log(10.0))
        x = np.where(both, secant, np.where(active, np.clip(step, lo_x, hi_x), x))
        pol, kl, states = run(x)
    return pol, np.exp(x), kl, states


def solve_eta_bisection(
    problem: Problem,
    step_kl: float,
    iterations: int = 16,
    eta_range: tuple[float, float] = (1e-4, 1e8),
) -> tuple[Policy, np.ndarray, np.ndarray]:
    """The reference search: geometric bisection (16 halvings of 12 decades)."""
    n = problem.F.shape[0]
    lo = np.full(n, eta_range[0])
    hi = np.full(n, eta_range[1])
    for _ in range(iterations + 1):
        eta = np.sqrt(lo * hi)
        pol, kl, _ = problem.run(eta)
        too_far = kl > step_kl
        lo = np.where(too_far, eta, lo)
        hi = np.where(too_far, hi, eta)
    return pol, eta, kl
