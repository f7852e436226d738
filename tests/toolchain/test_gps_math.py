"""GPS building blocks: linear-Gaussian fits and the KL-penalised LQG backward pass."""

import numpy as np

from toolchain.gps.lingauss import fit, gmm_prior
from toolchain.gps.lqg import backward

RNG = np.random.default_rng(0)


def _system(dx=2, du=1):
    A = np.array([[1.0, 0.1], [0.0, 1.0]])
    B = np.array([[0.005], [0.1]])
    return A, B, np.array([0.01, -0.02])


def test_fit_recovers_known_dynamics():
    A, B, f0 = _system()
    x = RNG.normal(size=(3000, 2))
    u = RNG.normal(size=(3000, 1))
    xn = x @ A.T + u @ B.T + f0 + 0.001 * RNG.normal(size=(3000, 2))
    lg = fit(x, u, xn)
    assert np.allclose(lg.F, np.hstack([A, B]), atol=2e-3)
    assert np.allclose(lg.f, f0, atol=2e-3)
    assert np.allclose(lg.sigma, 1e-6 * np.eye(2), atol=5e-6)


def test_gmm_prior_makes_tiny_samples_usable():
    from sklearn.mixture import GaussianMixture

    A, B, f0 = _system()
    x = RNG.normal(size=(2000, 2))
    u = RNG.normal(size=(2000, 1))
    xn = x @ A.T + u @ B.T + f0 + 0.001 * RNG.normal(size=(2000, 2))
    s = np.hstack([x, u, xn])
    gmm = GaussianMixture(4, covariance_type="full", random_state=0).fit(s)
    few = slice(0, 4)  # fewer points than dimensions: the plain fit is ill-posed
    prior = gmm_prior(gmm.means_, gmm.covariances_, gmm.predict_proba(s[few]))
    with_prior = fit(x[few], u[few], xn[few], prior)
    plain = fit(x[few], u[few], xn[few])
    truth = np.hstack([A, B])
    assert np.abs(with_prior.F - truth).max() < np.abs(plain.F - truth).max()
    assert np.abs(with_prior.F - truth).max() < 0.05


def _lqr_reference(A, B, Q, R, T):
    """Textbook finite-horizon LQR (Riccati recursion), gains u = K x."""
    P = np.zeros_like(Q)
    Ks = []
    for _ in range(T):
        K = -np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
        P = Q + A.T @ P @ (A + B @ K)
        P = 0.5 * (P + P.T)
        Ks.append(K)
    return Ks[::-1]


def _tile(a, n, t):
    return np.broadcast_to(a, (n, t, *a.shape)).copy()


def test_backward_without_kl_is_lqr():
    A, B, _ = _system()
    Q, R = np.diag([1.0, 0.1]), np.array([[0.01]])
    T = 20
    C = np.block([[Q, np.zeros((2, 1))], [np.zeros((1, 2)), R]])
    pol = backward(
        _tile(np.hstack([A, B]), 1, T),
        np.zeros((1, T, 2)),
        _tile(C, 1, T),
        np.zeros((1, T, 3)),
        np.zeros((1, T, 1, 2)),
        np.zeros((1, T, 1)),
        _tile(np.eye(1), 1, T),
        eta=0.0,
    )
    ref = _lqr_reference(A, B, Q, R, T)
    for t in range(T):
        assert np.allclose(pol.K[0, t], ref[t], atol=1e-8)
    assert np.allclose(pol.k, 0.0) and pol.regularised == 0


def test_large_kl_weight_returns_the_sampling_policy():
    A, B, f0 = _system()
    T, n = 10, 3
    C = np.diag([1.0, 0.1, 0.01])
    K_bar = RNG.normal(size=(n, T, 1, 2))
    k_bar = RNG.normal(size=(n, T, 1))
    S_bar = _tile(np.array([[0.04]]), n, T)
    pol = backward(
        _tile(np.hstack([A, B]), n, T),
        _tile(f0, n, T),
        _tile(C, n, T),
        np.zeros((n, T, 3)),
        K_bar,
        k_bar,
        S_bar,
        eta=1e7,
    )
    assert np.allclose(pol.K, K_bar, atol=1e-3)
    assert np.allclose(pol.k, k_bar, atol=1e-3)
    assert np.allclose(pol.cov, S_bar, rtol=1e-3)


def test_vectorised_equals_one_by_one_and_guards_indefinite_costs():
    T, n = 8, 4
    F = RNG.normal(scale=0.3, size=(n, T, 2, 3)) + np.hstack([np.eye(2), np.zeros((2, 1))])
    f = RNG.normal(size=(n, T, 2))
    C = _tile(np.diag([1.0, 1.0, 0.1]), n, T)
    c = RNG.normal(size=(n, T, 3))
    K_bar, k_bar, S_bar = np.zeros((n, T, 1, 2)), np.zeros((n, T, 1)), _tile(np.eye(1), n, T)
    all_at_once = backward(F, f, C, c, K_bar, k_bar, S_bar, eta=0.5)
    for i in range(n):
        one = backward(
            F[i : i + 1],
            f[i : i + 1],
            C[i : i + 1],
            c[i : i + 1],
            K_bar[i : i + 1],
            k_bar[i : i + 1],
            S_bar[i : i + 1],
            eta=0.5,
        )
        assert np.allclose(one.K[0], all_at_once.K[i]) and np.allclose(one.k[0], all_at_once.k[i])
    bad = C.copy()
    bad[..., 2, 2] = -5.0  # a cost that rewards large actions: Q_uu indefinite
    pol = backward(F, f, bad, c, K_bar, k_bar, S_bar, eta=0.0)
    assert pol.regularised > 0
    assert np.all(np.isfinite(pol.K)) and np.all(np.isfinite(pol.k))


def test_eta_bracketing_meets_the_kl_step_and_kl_falls_with_eta():
    from toolchain.gps.lqg import Problem, forward, kl_to_sampling, solve_eta, solve_eta_bisection

    A, B, f0 = _system()
    T, n = 10, 3
    F = _tile(np.hstack([A, B]), n, T)
    f = _tile(f0, n, T)
    dyn = _tile(1e-4 * np.eye(2), n, T)
    C = _tile(np.diag([1.0, 0.1, 0.01]), n, T)
    c = np.zeros((n, T, 3))
    K_bar, k_bar = np.zeros((n, T, 1, 2)), np.full((n, T, 1), 0.5)
    S_bar = _tile(np.array([[0.1]]), n, T)
    mu0 = RNG.normal(size=(n, 2))
    cov0 = _tile(0.01 * np.eye(2), n, 1)[:, 0]
    kls = []
    for eta in (0.01, 1.0, 100.0):
        pol = backward(F, f, C, c, K_bar, k_bar, S_bar, eta)
        mus, covs = forward(F, f, dyn, pol, mu0, cov0)
        kls.append(kl_to_sampling(pol, mus, covs, K_bar, k_bar, S_bar))
    assert np.all(kls[0] > kls[1]) and np.all(kls[1] > kls[2]) and np.all(kls[2] >= -1e-9)
    problem = Problem(F, f, dyn, C, c, K_bar, k_bar, S_bar, mu0, cov0)
    pol, eta, kl, _ = solve_eta(problem, step_kl=0.5)
    assert np.allclose(kl, 0.5, rtol=0.05), kl
    assert eta.shape == (n,)
    # the reference search (geometric bisection) finds the same weights
    _, eta_ref, kl_ref = solve_eta_bisection(problem, step_kl=0.5)
    assert np.allclose(kl_ref, 0.5, rtol=0.05) and np.allclose(eta, eta_ref, rtol=0.2)
