"""Checks of gaps.policies: score functions, sampling, the paper's two-state example, splitting."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gaps.envs import TwoState
from gaps.gpomdp import estimate_gradient
from gaps.partition import Partition
from gaps.policies import GaussianMean, LinearGaussian, PiecewisePolicy, Softmax
from gaps.rollout import rollout


def _rng(*key: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([271828, *key]))


# Independent log-densities (no module code) --------------------------------------------------


def _log_gauss(a: np.ndarray, mean: np.ndarray, sigma: float) -> float:
    d = a.size
    return float(-0.5 * np.sum((a - mean) ** 2) / sigma**2 - d * math.log(sigma) - 0.5 * d * math.log(2 * math.pi))


def _log_softmax(theta: np.ndarray, a: int) -> float:
    logits = list(theta) + [0.0]
    m = max(logits)
    return logits[a] - (m + math.log(sum(math.exp(z - m) for z in logits)))


def _central_diff(f, x: np.ndarray, h: float = 1e-6) -> np.ndarray:
    g = np.zeros_like(x, dtype=float)
    for i in range(x.size):
        xp = x.astype(float).copy()
        xm = x.astype(float).copy()
        xp.flat[i] += h
        xm.flat[i] -= h
        g.flat[i] = (f(xp) - f(xm)) / (2 * h)
    return g


# Score functions -----------------------------------------------------------------------------


@pytest.mark.parametrize("dA", [1, 3])
def test_gaussian_mean_score_is_grad_log_density(dA):
    rng = _rng(1, dA)
    base = GaussianMean(action_dim=dA, sigma=0.7)
    theta = rng.standard_normal((20, dA))
    actions = rng.standard_normal((20, dA)) * 2
    got = base.score(theta, actions)
    assert got.shape == (20, dA)
    for i in range(20):
        fd = _central_diff(lambda th: _log_gauss(actions[i], th, 0.7), theta[i])
        np.testing.assert_allclose(got[i], fd, rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("n_actions", [2, 4])
def test_softmax_score_is_grad_log_softmax(n_actions):
    rng = _rng(2, n_actions)
    base = Softmax(n_actions=n_actions)
    assert base.n_params == n_actions - 1
    theta = rng.normal(0, 1.5, (30, n_actions - 1))
    actions = rng.integers(0, n_actions, (30, 1)).astype(float)
    assert len(np.unique(actions)) == n_actions
    got = base.score(theta, actions)
    assert got.shape == (30, n_actions - 1)
    for i in range(30):
        a = int(actions[i, 0])
        fd = _central_diff(lambda th: _log_softmax(th, a), theta[i])
        np.testing.assert_allclose(got[i], fd, rtol=1e-6, atol=1e-8)


def test_linear_gaussian_step_scores_is_grad_wrt_K_ravel():
    rng = _rng(3)
    dA, dS, N, H, sigma = 2, 3, 4, 5, 0.4
    K = rng.standard_normal((dA, dS))
    pol = LinearGaussian(K=K, sigma=sigma)
    states = rng.standard_normal((N, H, dS))
    actions = rng.standard_normal((N, H, dA))
    got = pol.step_scores(states, actions, np.zeros((N, H), dtype=np.int64))
    assert got.shape == (N, H, dA * dS)
    for i in range(N):
        for t in range(H):
            f = lambda flat: _log_gauss(actions[i, t], flat.reshape(dA, dS) @ states[i, t], sigma)
            fd = _central_diff(f, K.ravel())
            np.testing.assert_allclose(got[i, t], fd, rtol=1e-6, atol=1e-7)


def _partition_2d() -> Partition:
    p = Partition.whole_space(2).split(0, 0, 0.0)  # regions 0: s0<=0, 1: s0>0
    p = p.split(1, 1, 0.5)  # region 1: s0>0, s1<=0.5; new region 2: s0>0, s1>0.5
    return p.split(0, 1, -0.3)  # region 0: s0<=0, s1<=-0.3; new region 3: s0<=0, s1>-0.3


@pytest.mark.parametrize("base", [GaussianMean(action_dim=2, sigma=0.5), Softmax(n_actions=3)], ids=["gauss", "softmax"])
def test_piecewise_step_scores_dense_layout(base):
    rng = _rng(4, base.n_params)
    part = _partition_2d()
    M, P = part.n_regions, base.n_params
    theta = rng.standard_normal((M, P))
    pol = PiecewisePolicy(part, theta, base)
    N, H = 6, 7
    states = rng.normal(0, 1.5, (N, H, 2))
    regions = part.locate(states)
    assert len(np.unique(regions)) == M
    if isinstance(base, Softmax):
        actions = rng.integers(0, base.n_actions, (N, H, 1)).astype(float)
    else:
        actions = rng.standard_normal((N, H, base.action_dim))
    got = pol.step_scores(states, actions, regions)
    assert got.shape == (N, H, M * P)

    def logpi(flat, i, t):
        th = flat.reshape(M, P)[regions[i, t]]
        if isinstance(base, Softmax):
            return _log_softmax(th, int(actions[i, t, 0]))
        return _log_gauss(actions[i, t], th, base.sigma)

    for i in range(N):
        for t in range(H):
            m = regions[i, t]
            block = slice(m * P, (m + 1) * P)
            fd = _central_diff(lambda flat: logpi(flat, i, t), theta.ravel())
            np.testing.assert_allclose(got[i, t, block], fd[block], rtol=1e-6, atol=1e-8)
            others = np.ones(M * P, dtype=bool)
            others[block] = False
            assert np.all(got[i, t, others] == 0.0)
            assert np.all(fd[others] == 0.0)


# Sampling ------------------------------------------------------------------------------------


def test_softmax_sample_frequencies():
    theta = np.array([0.3, -1.2, 0.8])
    base = Softmax(n_actions=4)
    logits = np.append(theta, 0.0)
    probs = np.exp(logits) / np.exp(logits).sum()
    N = 200_000
    a = base.sample(np.tile(theta, (N, 1)), _rng(5))
    assert a.shape == (N, 1)
    assert set(np.unique(a)) <= {0.0, 1.0, 2.0, 3.0}
    counts = np.bincount(a[:, 0].astype(int), minlength=4)
    freq = counts / N
    assert np.all(np.abs(freq - probs) < 4 * np.sqrt(probs * (1 - probs) / N))


def test_softmax_two_actions_eq6():
    base = Softmax(n_actions=2)
    theta = 0.9
    N = 200_000
    a = base.sample(np.full((N, 1), theta), _rng(6))
    p1 = math.exp(theta) / (1 + math.exp(theta))  # pi(a1), eq. 6; a1 is index 0
    assert abs(np.mean(a[:, 0] == 0.0) - p1) < 4 * math.sqrt(p1 * (1 - p1) / N)


def test_gaussian_mean_sample_moments():
    base = GaussianMean(action_dim=3, sigma=0.6)
    theta = np.array([1.0, -2.0, 0.25])
    N = 200_000
    a = base.sample(np.tile(theta, (N, 1)), _rng(7))
    assert a.shape == (N, 3)
    assert np.all(np.abs(a.mean(0) - theta) < 4 * 0.6 / math.sqrt(N))
    assert np.all(np.abs(a.std(0) - 0.6) < 4 * 0.6 / math.sqrt(2 * N))


def test_linear_gaussian_act_mean_is_K_s():
    rng = _rng(8)
    K = np.array([[0.5, -1.0, 0.2], [1.5, 0.3, -0.7]])
    sigma = 0.3
    pol = LinearGaussian(K=K, sigma=sigma)
    base_states = rng.standard_normal((4, 3))
    reps = 50_000
    states = np.repeat(base_states, reps, axis=0)
    a, regions = pol.act(states, rng)
    assert a.shape == (4 * reps, 2)
    assert np.all(regions == 0)
    np.testing.assert_allclose(pol.mean_action(base_states), base_states @ K.T, rtol=0, atol=1e-15)
    means = a.reshape(4, reps, 2).mean(1)
    expected = np.einsum("ij,kj->ki", K, base_states)
    assert np.all(np.abs(means - expected) < 4 * sigma / math.sqrt(reps))
    stds = a.reshape(4, reps, 2).std(1)
    assert np.all(np.abs(stds - sigma) < 4 * sigma / math.sqrt(2 * reps))


# The paper's two-state example (section 5, eqs. 6-8) -----------------------------------------


def _sigmoid(x: float) -> float:
    return math.exp(x) / (1 + math.exp(x))


def _two_state_exact_gradient(policy: PiecewisePolicy) -> np.ndarray:
    """E[score * R] by enumeration of (state, action): uniform states, one step, gamma = 1."""
    s = np.array([0.0, 0.0, 1.0, 1.0])
    a = np.array([0.0, 1.0, 0.0, 1.0])
    reward = np.where(s == a, 1.0, -1.0)
    states = s.reshape(4, 1, 1)
    actions = a.reshape(4, 1, 1)
    regions = policy.partition.locate(states)
    scores = policy.step_scores(states, actions, regions)[:, 0, :]  # (4, D)
    # Probabilities from eq. 6 directly (independent of the module).
    th = policy.theta[regions[:, 0], 0]
    p_a1 = np.array([_sigmoid(x) for x in th])
    prob = np.where(a == 0.0, p_a1, 1.0 - p_a1)
    weight = 0.5 * prob * reward
    return (weight[:, None] * scores).sum(0)


@pytest.mark.parametrize("theta", [-2.0, -0.5, 0.0, 0.7, 3.0])
def test_two_state_exact_gradient_zero_before_split(theta):
    pol = PiecewisePolicy(Partition.whole_space(1), np.array([[theta]]), Softmax(2))
    g = _two_state_exact_gradient(pol)
    assert g.shape == (1,)
    assert abs(g[0]) < 1e-15


@pytest.mark.parametrize("theta", [-2.0, -0.5, 0.0, 0.7, 3.0])
def test_two_state_exact_gradient_after_split_eq8(theta):
    pol = PiecewisePolicy(Partition.whole_space(1), np.array([[theta]]), Softmax(2)).split(0, 0, 0.5)
    assert pol.partition.locate(np.array([[0.0], [1.0]])).tolist() == [0, 1]  # E1 = {s1}, E2 = {s2}
    np.testing.assert_array_equal(pol.theta, [[theta], [theta]])
    g = _two_state_exact_gradient(pol)
    d = math.exp(theta) / (1 + math.exp(theta)) ** 2  # sigma'(theta)
    np.testing.assert_allclose(g, [d, -d], rtol=1e-13, atol=1e-16)
    if theta == 0.0:
        np.testing.assert_allclose(g, [0.25, -0.25], rtol=0, atol=1e-16)


def test_two_state_exact_gradient_after_split_distinct_thetas():
    pol = PiecewisePolicy(Partition.whole_space(1).split(0, 0, 0.5), np.array([[0.4], [-1.3]]), Softmax(2))
    g = _two_state_exact_gradient(pol)
    d = lambda x: math.exp(x) / (1 + math.exp(x)) ** 2
    np.testing.assert_allclose(g, [d(0.4), -d(-1.3)], rtol=1e-13)


def _mc_gradient(pol: PiecewisePolicy, seed: int, n: int = 200_000):
    env = TwoState()
    batch = rollout(env, pol, n=n, horizon=1, rng=_rng(9, seed))
    scores = pol.step_scores(batch.states[:, :-1], batch.actions, batch.regions)
    est = estimate_gradient(scores, batch.rewards, batch.alive, gamma=1.0)
    se = est.per_trajectory.std(axis=0, ddof=1) / math.sqrt(n)
    return est.mean, se


def test_two_state_monte_carlo_gradient_before_and_after_split():
    unsplit = PiecewisePolicy(Partition.whole_space(1), np.array([[0.0]]), Softmax(2))
    g0, se0 = _mc_gradient(unsplit, 0)
    assert np.all(se0 > 0)
    assert np.all(np.abs(g0 - 0.0) < 4 * se0)
    split = unsplit.split(0, 0, 0.5)
    g1, se1 = _mc_gradient(split, 1)
    assert np.all(se1 > 0)
    assert np.all(np.abs(g1 - np.array([0.25, -0.25])) < 4 * se1)


# Splitting -----------------------------------------------------------------------------------


@pytest.mark.parametrize("base", [GaussianMean(action_dim=2, sigma=0.5), Softmax(n_actions=3)], ids=["gauss", "softmax"])
def test_split_replicates_parameters(base):
    rng = _rng(10, base.n_params)
    part = _partition_2d()
    M, P = part.n_regions, base.n_params
    theta = rng.standard_normal((M, P))
    pol = PiecewisePolicy(part, theta, base)
    region = 1  # the box 0 < s0, s1 <= 0.5
    new = pol.split(region, 0, 0.7)
    assert new.n_regions == M + 1 and new.theta.shape == (M + 1, P)
    np.testing.assert_array_equal(new.theta[:M], theta)  # earlier rows keep their meaning
    np.testing.assert_array_equal(new.theta[M], theta[region])
    np.testing.assert_array_equal(pol.theta, theta)  # the original is untouched
    states = rng.normal(0, 2.0, (5000, 2))
    r_old = part.locate(states)
    r_new = new.partition.locate(states)
    moved = r_new != r_old
    assert moved.any() and np.all(r_old[moved] == region) and np.all(r_new[moved] == M)
    # Same states, same noise: identical actions (theta' is equivalent to theta).
    a_old, _ = pol.act(states, _rng(11))
    a_new, _ = new.act(states, _rng(11))
    np.testing.assert_array_equal(a_old, a_new)
    np.testing.assert_array_equal(pol.mean_action(states), new.mean_action(states))
    assert new.with_params(new.params).theta.shape == (M + 1, P)


def test_linear_predict_and_repr():
    policy = LinearGaussian(np.array([[1.0, -2.0], [0.5, 0.0]]), 0.1)
    np.testing.assert_array_equal(policy.predict([1.0, 1.0]), [-1.0, 0.5])
    np.testing.assert_array_equal(policy.predict(np.eye(2)), [[1.0, 0.5], [-2.0, 0.0]])
    assert repr(policy) == "LinearGaussian(K=[[ 1. , -2. ], [ 0.5, 0. ]], sigma=0.1)"


def test_softmax_predict_is_the_most_probable_action():
    policy = PiecewisePolicy(Partition.whole_space(1).split(0, 0, 0.5), np.array([[2.0], [-2.0]]), Softmax(2))
    np.testing.assert_array_equal(policy.predict(np.array([[0.0], [1.0]])), [[0.0], [1.0]])
    assert "softmax over 2 actions" in repr(policy) and "Partition(2 regions" in repr(policy.partition)
