"""C-step of GPS-SyNC (Alg. 2, lines 4-9): one GMM of reduced dynamics per class, a patched series of
local linear models for every sampled point's sub-trajectory, and its own KL-penalised LQG pass,
which gives the improved action u* at that point.

Cost (Eq. 15), on the reduced state's CoM velocity v (first three entries of x-breve):
l = (v - v* g)^T W (v - v* g), W = diag(1, 1, w_vertical), g the commanded direction in the frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from onboard.constants import REST_MAX_B, REST_MIN_B
from onboard.schema import Count, NonNegative, NonNegInt, Positive
from toolchain.gps.lingauss import condition
from toolchain.gps.lqg import Policy, Problem, solve_eta
from toolchain.gps.reduce import Samples


@dataclass(frozen=True)
class CStepConfig:
    components: Count = 6
    min_class_points: Count = 60
    t_sub: Count = 20
    v_star_m_s: Positive = 0.8
    w_vertical: NonNegative = 0.1
    sampling_std_b: Positive = 0.04  # the sampling policy's action noise, units of b
    step_kl: Positive = 2.0
    seed: NonNegInt = 0
    # the sampling policy p_bar the KL is measured to: "fixed" = N(u_applied, sampling_std_b^2 I);
    # "gmm" = the paper's surrogate (Eq. 13), u | x conditioned from each point's class mixture
    sampling: str = "fixed"
    gmm_max_iter: Count = 100  # EM iterations of the class GMMs at most
    # the model the improvement is computed under: "lqg", the paper's fitted local models (this
    # module), or "sim", the simulator itself from each start's restored state
    # (toolchain.gps.sim_cstep, beyond the paper; the sim_* settings are its)
    method: str = "lqg"
    sim_samples: Count = 16  # sequences per round
    sim_iterations: Count = 2  # rounds
    sim_std_b: Positive = 0.04  # their noise around the mean, units of b
    sim_smooth_steps: Positive = 3.0  # its smoothing over time, control steps (as the rollouts')
    sim_kl: Positive = 1.0  # the weights' KL from uniform, nats: the step's trust region
    # the S-step's targets from it: "start", each start's first improved action at its recorded
    # state; "trajectory", every step of the improved sequence at the state it reaches when run
    # (the states the improved behaviour visits, in the frame the policy would choose there)
    sim_labels: str = "start"

    def __post_init__(self) -> None:
        if self.sampling not in ("fixed", "gmm"):
            raise ValueError(f"cstep.sampling must be 'fixed' or 'gmm', got {self.sampling!r}")
        if self.method not in ("lqg", "sim"):
            raise ValueError(f"cstep.method must be 'lqg' or 'sim', got {self.method!r}")
        if self.sim_labels not in ("start", "trajectory"):
            raise ValueError(
                f"cstep.sim_labels must be 'start' or 'trajectory', got {self.sim_labels!r}"
            )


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
        g = GaussianMixture(
            k,
            covariance_type="full",
            reg_covar=1e-5,
            random_state=cfg.seed,
            max_iter=cfg.gmm_max_iter,
        ).fit(points)
        return ClassGmm(g.weights_, g.means_, g.covariances_)

    out: dict[int, ClassGmm] = {}
    everything: ClassGmm | None = None  # fitted only when a class needs it
    for xi in range(4):
        pts = s[samples.xi == xi]
        if len(pts) >= cfg.min_class_points:
            out[xi] = one(pts)
        else:
            everything = everything or one(s)
            out[xi] = everything
    return out


@dataclass(frozen=True, eq=False)
class LocalModels:
    """Each point's local linear-Gaussian model x' ~ N(F [x; u] + f, dyn) and, from the same
    moments, the sampling policy's surrogate u ~ N(K_bar x + k_bar, S_bar) (paper Eq. 13; None
    unless asked for)."""

    F: np.ndarray  # [m, dx, dx + du]
    f: np.ndarray  # [m, dx]
    dyn: np.ndarray  # [m, dx, dx]
    K_bar: np.ndarray | None = None  # [m, du, dx]
    k_bar: np.ndarray | None = None  # [m, du]
    S_bar: np.ndarray | None = None  # [m, du, du]

    def rows(self, r: np.ndarray) -> LocalModels:
        """The models of points ``r``."""

        def take(a: np.ndarray | None) -> np.ndarray | None:
            return None if a is None else a[r]

        return LocalModels(
            self.F[r], self.f[r], self.dyn[r], take(self.K_bar), take(self.k_bar), take(self.S_bar)
        )


def local_models(
    samples: Samples,
    gmms: dict[int, ClassGmm],
    idx: np.ndarray,
    reg: float = 1e-6,
    policy: bool = False,
) -> LocalModels:
    """Each point's model from its class GMM: the responsibility-weighted mixture moments,
    conditioned; with ``policy`` also the sampling policy's surrogate from the same moments."""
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
        moments = g.covs + np.einsum("ki,kj->kij", g.means, g.means)  # [K, D, D]
        second[sel] = (w @ moments.reshape(len(moments), -1)).reshape(-1, dim, dim)
    cov = second - np.einsum("ni,nj->nij", mu, mu)
    F, f, dyn = condition(mu, cov, dx, du, reg)
    if not policy:
        return LocalModels(F, f, dyn + reg * np.eye(dx))
    # u | x from the joint [x, u] block: K_bar = S_ux S_xx^-1, k_bar = mu_u - K_bar mu_x,
    # S_bar = S_uu - K_bar S_xx K_bar^T
    iu = slice(dx, dx + du)
    s_xx = cov[:, :dx, :dx] + reg * np.eye(dx)
    K_bar = np.swapaxes(np.linalg.solve(s_xx, np.swapaxes(cov[:, iu, :dx], -1, -2)), -1, -2)
    k_bar = mu[:, iu] - np.einsum("nij,nj->ni", K_bar, mu[:, :dx])
    S_bar = cov[:, iu, iu] - K_bar @ s_xx @ np.swapaxes(K_bar, -1, -2)
    S_bar = 0.5 * (S_bar + np.swapaxes(S_bar, -1, -2)) + 1e-6 * np.eye(du)
    return LocalModels(F, f, dyn + reg * np.eye(dx), K_bar, k_bar, S_bar)


def step_cost(x: np.ndarray, goal: np.ndarray, cfg: CStepConfig) -> np.ndarray:
    """Eq. 15 for reduced states ``[n, dx]`` and reduced goal directions ``[n, 2]``."""
    v = x[:, :3]
    target = cfg.v_star_m_s * np.concatenate([goal, np.zeros((len(goal), 1))], axis=1)
    e = v - target
    return e[:, 0] ** 2 + e[:, 1] ** 2 + cfg.w_vertical * e[:, 2] ** 2


def sub_trajectory_starts(samples: Samples, t_sub: int) -> np.ndarray:
    """Indices of the points that start a full sub-trajectory: ``t_sub`` consecutive steps of the
    same rollout."""
    n = len(samples.x)
    i = np.arange(max(0, n - t_sub + 1))
    last = i + t_sub - 1
    ok = (samples.rollout[last] == samples.rollout[i]) & (
        samples.step[last] == samples.step[i] + t_sub - 1
    )
    return i[ok]


def pick_starts(
    samples: Samples, cfg: CStepConfig, max_points: int | None, starts: np.ndarray | None = None
) -> np.ndarray:
    """A C-step's start points: ``starts`` (each must start a whole ``t_sub`` window) or every
    point that does, then a random ``max_points`` of them seeded by ``cfg.seed``."""
    T = cfg.t_sub
    if starts is not None:
        starts = np.asarray(starts, dtype=np.int64)
        if np.setdiff1d(starts, sub_trajectory_starts(samples, T)).size:
            raise ValueError(f"every start must begin {T} consecutive steps of one rollout")
    else:
        starts = sub_trajectory_starts(samples, T)
    if max_points is not None and starts.size > max_points:
        rng = np.random.default_rng(cfg.seed)
        starts = np.sort(rng.choice(starts, max_points, replace=False))
    return starts


@dataclass(frozen=True, eq=False)
class Chunk:
    """One chunk of the C-step's LQG problems, compact (picklable: worker processes solve
    chunks): the local models, goals and actions of the samples the chunk's sub-trajectories
    use, once each, and for every sub-trajectory step the row it uses."""

    F: np.ndarray  # [r, dx, dx + du] local models of the chunk's samples
    f: np.ndarray  # [r, dx]
    dyn: np.ndarray  # [r, dx, dx]
    goal: np.ndarray  # [r, 2] reduced commanded direction
    u: np.ndarray  # [r, du] the applied (sampling) action
    rows: np.ndarray  # [m, T] row of each sub-trajectory step
    mu0: np.ndarray  # [m, dx] the start states
    cfg: CStepConfig
    eta0: float
    K_bar: np.ndarray | None = None  # [r, du, dx] ("gmm" sampling policy)
    k_bar: np.ndarray | None = None  # [r, du]
    S_bar: np.ndarray | None = None  # [r, du, du]
    keep_policy: bool = False  # return the whole local policy (``ChunkResult.policy``)


@dataclass(frozen=True, eq=False)
class ChunkResult:
    u_star: np.ndarray  # [m, du] the improved action at each start
    precision: np.ndarray  # [m, du, du] Sigma_pi^-1 of the improved policy at the start
    eta: np.ndarray  # [m]
    kl: np.ndarray  # [m]
    cost_sampling: np.ndarray  # [m] expected cost per step under the sampling policy (models)
    cost_new: np.ndarray  # [m] ... under the improved policy
    regularised: int
    policy: Policy | None = None  # the improved local policy, when the chunk kept it


def _expected_cost(
    mus: np.ndarray, covs: np.ndarray, g: np.ndarray, cfg: CStepConfig
) -> np.ndarray:
    """Eq. 15's expectation under state means ``[m, T, dx]`` and covariances, mean over T."""
    W = np.array([1.0, 1.0, cfg.w_vertical])
    target = np.concatenate([cfg.v_star_m_s * g, np.zeros(g.shape[:2] + (1,))], axis=-1)
    e = mus[..., :3] - target
    var = np.diagonal(covs[..., :3, :3], axis1=-2, axis2=-1)
    return ((e * e + var) * W).sum(axis=-1).mean(axis=1)


def solve_chunk(ch: Chunk) -> ChunkResult:
    """Solve one chunk's sub-trajectories (``solve_eta``) and take the improved actions."""
    from toolchain.gps.lqg import forward

    cfg = ch.cfg
    F, f, dyn = ch.F[ch.rows], ch.f[ch.rows], ch.dyn[ch.rows]
    m, T, dx, D = F.shape
    du = D - dx
    W = np.array([1.0, 1.0, cfg.w_vertical])
    C0 = np.zeros((D, D))
    C0[:3, :3] = 2.0 * np.diag(W)
    C0[dx:, dx:] = 1e-6 * np.eye(du)
    C = np.broadcast_to(C0, (m, T, D, D))  # the same for every point and step: never copied
    g = ch.goal[ch.rows]
    c = np.zeros((m, T, D))
    c[..., :2] = -2.0 * W[:2] * cfg.v_star_m_s * g  # the target's vertical part is 0
    if ch.K_bar is not None and ch.k_bar is not None and ch.S_bar is not None:
        K_bar, k_bar, S_bar = ch.K_bar[ch.rows], ch.k_bar[ch.rows], ch.S_bar[ch.rows]
    else:
        K_bar = np.broadcast_to(np.zeros((du, dx)), (m, T, du, dx))
        k_bar = ch.u[ch.rows]
        S_bar = np.broadcast_to(cfg.sampling_std_b**2 * np.eye(du), (m, T, du, du))
    cov0 = np.broadcast_to(1e-6 * np.eye(dx), (m, dx, dx)).copy()
    problem = Problem(F, f, dyn, C, c, K_bar, k_bar, S_bar, ch.mu0, cov0)
    pol, eta, kl, (mus, covs) = solve_eta(problem, cfg.step_kl, eta0=ch.eta0)
    u_star = np.einsum("mij,mj->mi", pol.K[:, 0], ch.mu0) + pol.k[:, 0]
    precision = np.linalg.inv(pol.cov[:, 0])
    bar = Policy(np.asarray(K_bar), np.asarray(k_bar), np.asarray(S_bar), 0)
    mus_bar, covs_bar = forward(F, f, dyn, bar, ch.mu0, cov0)
    return ChunkResult(
        u_star,
        precision,
        eta,
        kl,
        _expected_cost(mus_bar, covs_bar, g, cfg),
        _expected_cost(mus, covs, g, cfg),
        pol.regularised,
        pol if ch.keep_policy else None,
    )


@dataclass(frozen=True, eq=False)
class Labels:
    """The states an improved sequence reaches, step by step, with the physical cable targets it
    commands there (the simulator C-step's ``sim_labels = "trajectory"``): the S-step pairs each
    with the policy's observation and writes the targets in the frame the policy chooses."""

    point: np.ndarray  # [n] row of the start point (into ``Improvement.starts``)
    node_pos: np.ndarray  # [n, 12, 3] m
    node_vel: np.ndarray  # [n, 12, 3] m/s
    rest: np.ndarray  # [n, 24] physical rest lengths before the step, m
    bar_omega: np.ndarray  # [n, 6, 3] rad/s
    goal: np.ndarray  # [n, 2] world commanded direction
    target_m: np.ndarray  # [n, 24] the physical rest-length targets commanded, m

    def rows(self, rows: np.ndarray) -> Labels:
        """The labels of the start points ``rows``, their ``point`` renumbered to match."""
        new = np.full(int(max(self.point.max(initial=-1), np.max(rows, initial=-1))) + 1, -1)
        new[rows] = np.arange(len(rows))
        keep = np.isin(self.point, rows)
        return Labels(
            new[self.point[keep]], self.node_pos[keep], self.node_vel[keep], self.rest[keep],
            self.bar_omega[keep], self.goal[keep], self.target_m[keep],
        )  # fmt: skip


@dataclass(frozen=True, eq=False)
class Improvement:
    """The C-step's output for the S-step (``improve``)."""

    starts: np.ndarray  # [m] sample index of each start point
    u_star: np.ndarray  # [m, 24] improved actions (reduced, units of b)
    precision: np.ndarray  # [m, 24, 24] Sigma_pi^-1 at each start
    stats: dict[str, float]
    cost_sampling: np.ndarray | None = None  # [m] predicted cost per step, sampling policy
    cost_new: np.ndarray | None = None  # [m] ... improved policy
    # with ``keep_policy``: the improved local policies u_t = K_t x_t + k_t + N(0, cov_t) of
    # each start's sub-trajectory, K [m, T, 24, dx], k [m, T, 24], cov [m, T, 24, 24]
    policy: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
    # the simulator C-step with ``sim_labels = "trajectory"``: the S-step's targets along each
    # start's improved run (``toolchain.gps.sim_cstep.Labels``) instead of ``u_star``
    labels: Labels | None = None


def _chunks(
    samples: Samples,
    gmms: dict[int, ClassGmm],
    cfg: CStepConfig,
    steps: np.ndarray,
    chunk_points: int,
    eta0: float,
    keep_policy: bool,
) -> list[Chunk]:
    """The LQG problems of the sub-trajectories ``steps`` ``[m, T]`` (sample indices), in
    chunks of ``chunk_points``, with the local models computed once per sample."""
    used = np.unique(steps)
    models = local_models(samples, gmms, used, policy=cfg.sampling == "gmm")
    chunks = []
    for lo in range(0, len(steps), chunk_points):
        st = steps[lo : lo + chunk_points]
        mine = np.unique(st)
        m = models.rows(np.searchsorted(used, mine))
        chunks.append(
            Chunk(
                m.F, m.f, m.dyn, samples.goal[mine], samples.u[mine], np.searchsorted(mine, st),
                samples.x[st[:, 0]], cfg, eta0, K_bar=m.K_bar, k_bar=m.k_bar, S_bar=m.S_bar,
                keep_policy=keep_policy,
            )
        )  # fmt: skip
    return chunks


def improve(
    samples: Samples,
    gmms: dict[int, ClassGmm],
    cfg: CStepConfig = CStepConfig(),
    max_points: int | None = None,
    workers: int = 1,
    chunk_points: int = 1000,
    eta0: float = 0.03,
    starts: np.ndarray | None = None,
    keep_policy: bool = False,
) -> Improvement:
    """Improved actions u* for every point that starts a full sub-trajectory (or a random
    ``max_points`` of them, seeded by ``cfg.seed``).

    The local models are computed once per sample (sub-trajectories overlap: with every point a
    start, each sample is in ``t_sub`` of them), then the LQG problems are solved in chunks of
    ``chunk_points``, on ``workers`` processes. ``eta0``: the KL weight the search starts from
    (the last iteration's median is a good one). The statistics include the expected cost per
    step under the local models for the sampling and the improved policies (the predicted
    improvement an adaptive step size compares with the next iteration's actual one).
    ``starts``: these start points (each must start a full sub-trajectory) instead;
    ``keep_policy``: also return each start's whole improved local policy
    (``Improvement.policy``; ``toolchain.research.realise`` runs them in the simulator).
    """
    du = samples.u.shape[1]
    T = cfg.t_sub
    starts = pick_starts(samples, cfg, max_points, starts)
    if starts.size == 0:
        return Improvement(starts, np.zeros((0, du)), np.zeros((0, du, du)), {"points": 0.0})
    steps = starts[:, None] + np.arange(T)[None]  # [m, T]
    chunks = _chunks(samples, gmms, cfg, steps, chunk_points, eta0, keep_policy)
    from toolchain.pool import map_plain

    results: list[ChunkResult] = map_plain(solve_chunk, chunks, workers)
    u_star = np.clip(np.concatenate([r.u_star for r in results]), REST_MIN_B, REST_MAX_B)
    eta = np.concatenate([r.eta for r in results])
    kl = np.concatenate([r.kl for r in results])
    stats = {
        "points": float(len(starts)),
        "eta_median": float(np.median(eta)),
        "kl_mean": float(kl.mean()),
        "regularised": float(sum(r.regularised for r in results)),
        "mean_change_b": float(np.abs(u_star - samples.u[starts]).mean()),
        "predicted_cost_sampling": float(np.concatenate([r.cost_sampling for r in results]).mean()),
        "predicted_cost_new": float(np.concatenate([r.cost_new for r in results]).mean()),
        "step_kl": cfg.step_kl,
    }
    precision = np.concatenate([r.precision for r in results])
    policy = None
    if keep_policy:
        kept = [r.policy for r in results if r.policy is not None]
        policy = (
            np.concatenate([p.K for p in kept]),
            np.concatenate([p.k for p in kept]),
            np.concatenate([p.cov for p in kept]),
        )
    return Improvement(
        starts,
        u_star,
        precision,
        stats,
        np.concatenate([r.cost_sampling for r in results]),
        np.concatenate([r.cost_new for r in results]),
        policy,
    )
