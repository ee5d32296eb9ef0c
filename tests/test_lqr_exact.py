"""Checks of gaps.lqr_exact against Monte Carlo rollouts, a hand formula and optimality."""

from __future__ import annotations

import numpy as np
import pytest

from gaps.envs import LQR
from gaps.lqr_exact import best_linear_policy, expected_return, expected_return_grad, expected_return_grad_offset

SIGMA = np.sqrt(0.1)
H = 10
GAMMA = 0.9
N_MC = 200_000


def _rng(*key: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([20240607, *key]))


def _random_stable_gain(env: LQR, key: int) -> np.ndarray:
    """A seeded non-optimal gain with A + BK stable (spectral radius < 0.95), by rejection."""
    rng = _rng(99, key)
    while True:
        K = -0.4 * np.eye(env.action_dim, env.state_dim) + 0.3 * rng.standard_normal((env.action_dim, env.state_dim))
        if np.max(np.abs(np.linalg.eigvals(env.A + env.B @ K))) < 0.95:
            return K


def _mc_returns(env: LQR, K: np.ndarray, sigma: float, horizon: int, gamma: float, rng) -> np.ndarray:
    """Discounted returns of N_MC episodes, stepped with the env's own reset/step."""
    s = env.reset(N_MC, rng)
    G = np.zeros(N_MC)
    for t in range(horizon):
        a = s @ K.T + sigma * rng.standard_normal((N_MC, env.action_dim))
        s, r, _ = env.step(a, rng)
        G += gamma**t * r
    return G


def _cases():
    lqr1d, lqr2d = LQR(state_dim=1), LQR(state_dim=2)
    # Two states, one action: exercises a non-square K of shape (dA, dS) = (1, 2).
    under = LQR(state_dim=2, B=np.array([[0.9], [0.5]]), R=np.array([[1.0]]))
    return [
        ("lqr1d-K=-0.3", lqr1d, -0.3 * np.eye(1), GAMMA),
        ("lqr1d-random", lqr1d, _random_stable_gain(lqr1d, 9), GAMMA),
        ("lqr2d-K=-0.3I", lqr2d, -0.3 * np.eye(2), GAMMA),
        ("lqr2d-random", lqr2d, _random_stable_gain(lqr2d, 2), GAMMA),
        ("lqr2d-random-gamma1", lqr2d, _random_stable_gain(lqr2d, 3), 1.0),
        ("lqr1d-K=-0.3-gamma1", lqr1d, -0.3 * np.eye(1), 1.0),
        ("lqr2d-1action", under, _random_stable_gain(under, 4), GAMMA),
    ]


@pytest.mark.parametrize("idx", range(len(_cases())), ids=[c[0] for c in _cases()])
def test_monte_carlo_agrees_with_exact(idx):
    _, env, K, gamma = _cases()[idx]
    G = _mc_returns(env, K, SIGMA, H, gamma, _rng(idx))
    se = G.std(ddof=1) / np.sqrt(N_MC)
    exact = expected_return(env, K, SIGMA, H, gamma)
    assert abs(G.mean() - exact) < 4 * se


def test_horizon_one_hand_formula():
    for env in (LQR(state_dim=1), LQR(state_dim=2)):
        K = _random_stable_gain(env, 5)
        S0 = (25.0 / 3.0) * np.eye(env.state_dim)
        hand = -(np.trace(env.Q @ S0) + np.trace(env.R @ K @ S0 @ K.T) + SIGMA**2 * np.trace(env.R))
        for gamma in (0.9, 1.0):
            assert expected_return(env, K, SIGMA, 1, gamma) == pytest.approx(hand, rel=1e-13)


def test_flat_gain_accepted():
    env = LQR(state_dim=2)
    K = _random_stable_gain(env, 6)
    assert expected_return(env, K.ravel(), SIGMA, H, GAMMA) == expected_return(env, K, SIGMA, H, GAMMA)
    with pytest.raises(ValueError):
        expected_return(env, np.zeros(3), SIGMA, H, GAMMA)


def _fd_grad(env, K, h=1e-5):
    g = np.zeros_like(K)
    for i in np.ndindex(K.shape):
        E = np.zeros_like(K)
        E[i] = h
        g[i] = (expected_return(env, K + E, SIGMA, H, GAMMA) - expected_return(env, K - E, SIGMA, H, GAMMA)) / (2 * h)
    return g


def test_analytic_gradient_matches_finite_differences():
    env = LQR(state_dim=2, B=np.array([[0.9], [0.5]]), R=np.array([[1.0]]))
    K = _random_stable_gain(env, 7)
    np.testing.assert_allclose(expected_return_grad(env, K, SIGMA, H, GAMMA), _fd_grad(env, K), atol=1e-6)
    env = LQR(state_dim=2)
    K = _random_stable_gain(env, 8)
    np.testing.assert_allclose(expected_return_grad(env, K, SIGMA, H, GAMMA), _fd_grad(env, K), atol=1e-6)


@pytest.mark.parametrize("d", [1, 2])
def test_best_linear_policy_is_a_maximum(d):
    env = LQR(state_dim=d)
    K_star, J_star = best_linear_policy(env, SIGMA, H, GAMMA)
    assert J_star == expected_return(env, K_star, SIGMA, H, GAMMA)
    assert J_star > expected_return(env, np.zeros((d, d)), SIGMA, H, GAMMA)
    assert np.abs(_fd_grad(env, K_star)).max() < 1e-6
    rng = _rng(100, d)
    for _ in range(20):
        u = rng.standard_normal(K_star.shape)
        u *= 1e-3 / np.linalg.norm(u)
        assert expected_return(env, K_star + u, SIGMA, H, GAMMA) < J_star
        assert expected_return(env, K_star - u, SIGMA, H, GAMMA) < J_star
    if d == 1:
        assert -1.0 < K_star[0, 0] < 0.0


@pytest.mark.parametrize("d", [1, 2])
def test_constant_action_policy_return_and_gradient(d):
    """a = k0 + sigma eps (a one-region GAPS policy): J against Monte Carlo, dJ/dk0 against
    central finite differences of the exact J, and the offset-free case against K-only J."""
    env = LQR(state_dim=d)
    k0 = np.linspace(-0.7, 0.4, d)
    K = np.zeros((d, d))
    rng = _rng(50, d)
    s = env.reset(N_MC, rng)
    G = np.zeros(N_MC)
    for t in range(H):
        s, r, _ = env.step(k0 + SIGMA * rng.standard_normal((N_MC, d)), rng)
        G += GAMMA**t * r
    exact = expected_return(env, K, SIGMA, H, GAMMA, offset=k0)
    assert abs(G.mean() - exact) < 4 * G.std(ddof=1) / np.sqrt(N_MC)
    grad = expected_return_grad_offset(env, K, k0, SIGMA, H, GAMMA)
    eps = 1e-5
    fd = [(expected_return(env, K, SIGMA, H, GAMMA, offset=k0 + eps * e) -
           expected_return(env, K, SIGMA, H, GAMMA, offset=k0 - eps * e)) / (2 * eps) for e in np.eye(d)]
    np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-6)
    assert np.all(np.abs(grad) > 1.0)  # not a stationary point: the check has teeth
    Kr = _random_stable_gain(env, 11)
    assert expected_return(env, Kr, SIGMA, H, GAMMA, offset=np.zeros(d)) == expected_return(env, Kr, SIGMA, H, GAMMA)
    fd = [(expected_return(env, Kr, SIGMA, H, GAMMA, offset=k0 + eps * e) -
           expected_return(env, Kr, SIGMA, H, GAMMA, offset=k0 - eps * e)) / (2 * eps) for e in np.eye(d)]
    np.testing.assert_allclose(expected_return_grad_offset(env, Kr, k0, SIGMA, H, GAMMA), fd, rtol=1e-6, atol=1e-6)
