"""C-step of GPS-SyNC (Alg. 2, lines 4-9): one GMM of reduced dynamics per class, a patched series of
local linear models for every sampled point's sub-trajectory, and its own KL-penalised LQG pass,
which gives the improved action u* at that point.

Cost (Eq. 15), on the reduced state's CoM velocity v (first three entries of x-breve):
l = (v - v* g)^T W (v - v* g), W = diag(1, 1, w_vertical), g the commanded direction in the frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from toolchain.gps.lingauss import condition
from toolchain.gps.lqg import solve_eta
from toolchain.gps.reduce import Samples


@dataclass(frozen=True)
class CStepConfig:
    components: int = 6
    min_class_points: int = 60
    t_sub: int = 20
    v_star_m_s: float = 0.8
    w_vertical: float = 0.1
    sampling_std_b: float = 0.04  # the sampling policy's action noise, units of b
    step_kl: float = 2.0
    seed: int = 0


@dataclass(frozen=True, eq=False)
class ClassGmm:
    weights: np.ndarray  # [K]
    means: np.ndarray  # [K, D]
    covs: np.ndarray  # [K, D, D]

    def responsibilities(self, s: np.ndarray) -> np.ndarray:
        """``[n, K]`` posterior component probabilities of points ``[n, D]``."""
        d = s[:, None, :] - self.means[None]
        inv = np.linalg.inv(self.covs)
        maha = np.einsum("nki,kij,nkj->nk", d, inv, d)
        logdet = np.linalg.slogdet(self.covs)[1]
        logp = np.log(self.weights + 1e-300) - 0.5 * (maha + logdet)
        logp -= logp.max(axis=1, keepdims=True)
        p = np.exp(logp)
        return p / p.sum(axis=1, keepdims=True)


def fit_class_gmms(samples: Samples, cfg: CStepConfig = CStepConfig()) -> dict[int, ClassGmm]:
    """One GMM per class xi; a class with too few points borrows the GMM of all points."""
    from sklearn.mixture import GaussianMixture

    s = np.concatenate([samples.x, samples.u, samples.x_next], axis=1)

    def one(points: np.ndarray) -> ClassGmm:
        k = max(1, min(cfg.components, len(points) // 20))
        g = GaussianMixture(k, covariance_type="full", reg_covar=1e-5, random_state=cfg.seed).fit(
            points
        )
        return ClassGmm(g.weights_, g.means_, g.covariances_)

    everything = one(s)
    out = {}
    for xi in range(4):
        pts = s[samples.xi == xi]
        out[xi] = one(pts) if len(pts) >= cfg.min_class_points else everything
    return out


def local_models(
    samples: Samples, gmms: dict[int, ClassGmm], idx: np.ndarray, reg: float = 1e-6
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each point's model from its class GMM: the responsibility-weighted mixture moments,
    conditioned. Returns F ``[m, dx, dx + du]``, f ``[m, dx]``, Sigma ``[m, dx, dx]``."""
    dx, du = samples.x.shape[1], samples.u.shape[1]
    s = np.concatenate([samples.x, samples.u, samples.x_next], axis=1)[idx]
    xi = samples.xi[idx]
    m, dim = s.shape
    mu = np.zeros((m, dim))
    second = np.zeros((m, dim, dim))
    for c, g in gmms.items():
        sel = np.flatnonzero(xi == c)
        if sel.size == 0:
            continue
        w = g.responsibilities(s[sel])
        mu[sel] = w @ g.means
        second[sel] = np.einsum(
            "nk,kij->nij", w, g.covs + np.einsum("ki,kj->kij", g.means, g.means)
        )
    cov = second - np.einsum("ni,nj->nij", mu, mu)
    F, f, dyn = condition(mu, cov, dx, du, reg)
    return F, f, dyn + reg * np.eye(dx)


def step_cost(x: np.ndarray, goal: np.ndarray, cfg: CStepConfig) -> np.ndarray:
    """Eq. 15 for reduced states ``[n, dx]`` and reduced goal directions ``[n, 2]``."""
    v = x[:, :3]
    target = cfg.v_star_m_s * np.concatenate([goal, np.zeros((len(goal), 1))], axis=1)
    e = v - target
    return e[:, 0] ** 2 + e[:, 1] ** 2 + cfg.w_vertical * e[:, 2] ** 2


def improve(
    samples: Samples,
    gmms: dict[int, ClassGmm],
    cfg: CStepConfig = CStepConfig(),
    max_points: int | None = None,
) -> tuple[np.ndarray, np.ndarray, dict[str, float]]:
    """Improved actions u* for every point that starts a full sub-trajectory (or a random
    ``max_points`` of them, seeded by ``cfg.seed``: the LQG passes cost about 40 ms per point).

    Returns (indices of those points, u* ``[m, 24]``, statistics).
    """
    dx, du = samples.x.shape[1], samples.u.shape[1]
    T = cfg.t_sub
    n = len(samples.x)
    # a start point needs T consecutive steps of the same rollout after it
    ok = np.array(
        [
            i + T <= n
            and samples.rollout[i + T - 1] == samples.rollout[i]
            and samples.step[i + T - 1] == samples.step[i] + T - 1
            for i in range(n)
        ]
    )
    starts = np.flatnonzero(ok)
    if max_points is not None and starts.size > max_points:
        rng = np.random.default_rng(cfg.seed)
        starts = np.sort(rng.choice(starts, max_points, replace=False))
    if starts.size == 0:
        return starts, np.zeros((0, du)), {"points": 0.0}
    steps = starts[:, None] + np.arange(T)[None]  # [m, T]
    F, f, dyn = local_models(samples, gmms, steps.ravel())
    m = len(starts)
    F, f, dyn = F.reshape(m, T, dx, dx + du), f.reshape(m, T, dx), dyn.reshape(m, T, dx, dx)
    D = dx + du
    W = np.diag([1.0, 1.0, cfg.w_vertical])
    C = np.zeros((m, T, D, D))
    C[:, :, :3, :3] = 2.0 * W
    C[:, :, dx:, dx:] = 1e-6 * np.eye(du)
    g = samples.goal[steps]  # [m, T, 2]
    target = cfg.v_star_m_s * np.concatenate([g, np.zeros((m, T, 1))], axis=-1)
    c = np.zeros((m, T, D))
    c[:, :, :3] = -2.0 * np.einsum("ij,mtj->mti", W, target)
    K_bar = np.zeros((m, T, du, dx))
    k_bar = samples.u[steps]
    S_bar = np.broadcast_to(cfg.sampling_std_b**2 * np.eye(du), (m, T, du, du)).copy()
    mu0 = samples.x[starts]
    cov0 = np.broadcast_to(1e-6 * np.eye(dx), (m, dx, dx)).copy()
    pol, eta, kl = solve_eta(F, f, dyn, C, c, K_bar, k_bar, S_bar, mu0, cov0, cfg.step_kl)
    u_star = np.einsum("mij,mj->mi", pol.K[:, 0], mu0) + pol.k[:, 0]
    u_star = np.clip(u_star, 0.25, 0.75)
    stats = {
        "points": float(m),
        "eta_median": float(np.median(eta)),
        "kl_mean": float(kl.mean()),
        "regularised": float(pol.regularised),
        "mean_change_b": float(np.abs(u_star - samples.u[starts]).mean()),
    }
    return starts, u_star, stats
