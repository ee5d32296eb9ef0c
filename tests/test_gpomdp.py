"""Checks of gaps.gpomdp.estimate_gradient.

* against naive references written here with explicit Python loops, following eq. 39 of the
  paper literally (the cumulative-score form sum_j c_ij (gamma^j r_ij - b_j), not the
  reward-to-go form the module uses), and the REINFORCE analogue;
* the alive mask: dead steps have no influence at all;
* components with zero cumulative score get baseline 0 and gradient 0 (no NaN);
* unbiasedness against the exact LQR gradient of gaps.lqr_exact.

All "relative" comparisons are relative to the largest magnitude of the reference array
(a norm-wise relative error), since individual entries can be the result of cancellation.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest

from gaps.envs import LQR
from gaps.gpomdp import _cumsum_steps, estimate_gradient
from gaps.lqr_exact import expected_return_grad
from gaps.policies import LinearGaussian
from gaps.rollout import rollout

N, H, D = 7, 5, 3
GAMMA = 0.9


def _rng(*key: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([31415, *key]))


def _assert_rel(actual, expected, rtol=1e-12):
    actual, expected = np.asarray(actual, dtype=float), np.asarray(expected, dtype=float)
    assert actual.shape == expected.shape
    assert np.all(np.isfinite(actual))
    scale = np.max(np.abs(expected), initial=0.0)
    err = np.max(np.abs(actual - expected), initial=0.0)
    assert err <= rtol * scale, f"max abs error {err:.3e} > {rtol:.0e} * {scale:.3e}"


# ---------------------------------------------------------------------------------------------
# Naive references: one list entry per (possibly truncated) episode, pure Python loops.
# ---------------------------------------------------------------------------------------------


def _episodes(scores, rewards, lengths):
    """Truncate each episode i to its first lengths[i] steps (lists of Python lists)."""
    return [
        ([[float(v) for v in scores[i, t]] for t in range(lengths[i])], [float(rewards[i, t]) for t in range(lengths[i])])
        for i in range(len(lengths))
    ]


def _cum_score(ep_scores, j, h):
    """c_{ijh} = sum_{t <= j} score_{ith}."""
    total = 0.0
    for t in range(j + 1):
        total += ep_scores[t][h]
    return total


def naive_gpomdp(episodes, horizon, dim, gamma, baseline):
    """Eq. 39 literally: b_j^h = sum_i c_ijh^2 gamma^j r_ij / sum_i c_ijh^2 (over episodes still
    running at j); g_i^h = sum_j c_ijh (gamma^j r_ij - b_j^h)."""
    b = np.zeros((horizon, dim))
    if baseline == "optimal":
        for j in range(horizon):
            for h in range(dim):
                num = den = 0.0
                for ep_scores, ep_rewards in episodes:
                    if j >= len(ep_rewards):
                        continue
                    c = _cum_score(ep_scores, j, h)
                    num += c * c * gamma**j * ep_rewards[j]
                    den += c * c
                b[j, h] = num / den if den > 0 else 0.0
    g = np.zeros((len(episodes), dim))
    for i, (ep_scores, ep_rewards) in enumerate(episodes):
        for h in range(dim):
            total = 0.0
            for j in range(len(ep_rewards)):
                c = _cum_score(ep_scores, j, h)
                total += c * (gamma**j * ep_rewards[j] - b[j, h])
            g[i, h] = total
    return g, b


def naive_reinforce(episodes, dim, gamma, baseline):
    """g_i^h = (sum_t s_ith)(R_i - b^h), b^h = sum_i (sum_t s_ith)^2 R_i / sum_i (sum_t s_ith)^2."""
    returns = []
    for _, ep_rewards in episodes:
        R = 0.0
        for t, r in enumerate(ep_rewards):
            R += gamma**t * r
        returns.append(R)
    totals = [[_cum_score(ep_scores, len(ep_scores) - 1, h) if ep_scores else 0.0 for h in range(dim)]
              for ep_scores, _ in episodes]
    b = np.zeros((1, dim))
    if baseline == "optimal":
        for h in range(dim):
            num = den = 0.0
            for i in range(len(episodes)):
                num += totals[i][h] ** 2 * returns[i]
                den += totals[i][h] ** 2
            b[0, h] = num / den if den > 0 else 0.0
    g = np.zeros((len(episodes), dim))
    for i in range(len(episodes)):
        for h in range(dim):
            g[i, h] = totals[i][h] * (returns[i] - b[0, h])
    return g, b


def _naive(estimator, episodes, horizon, dim, gamma, baseline):
    if estimator == "gpomdp":
        return naive_gpomdp(episodes, horizon, dim, gamma, baseline)
    return naive_reinforce(episodes, dim, gamma, baseline)


def _random_arrays(key):
    rng = _rng(1, key)
    scores = rng.standard_normal((N, H, D))
    rewards = rng.normal(-2.0, 1.5, size=(N, H))
    return scores, rewards


def _check_against_naive(est, episodes, estimator, baseline, gamma=GAMMA):
    g, b = _naive(estimator, episodes, H, D, gamma, baseline)
    _assert_rel(est.per_trajectory, g)
    _assert_rel(est.mean, g.mean(axis=0))
    assert est.baseline.shape == b.shape
    if baseline == "none":
        assert np.all(est.baseline == 0.0)
    else:
        _assert_rel(est.baseline, b)
    assert est.step_terms.shape == (N, H, D)
    _assert_rel(est.step_terms.sum(axis=1), est.per_trajectory, rtol=1e-14)
    _assert_rel(est.per_trajectory.mean(axis=0), est.mean, rtol=1e-14)


CASES = [("gpomdp", "optimal"), ("gpomdp", "none"), ("reinforce", "optimal"), ("reinforce", "none")]


@pytest.mark.parametrize("estimator,baseline", CASES)
@pytest.mark.parametrize("key", range(3))
def test_matches_naive_reference_full_episodes(estimator, baseline, key):
    scores, rewards = _random_arrays(key)
    alive = np.ones((N, H), dtype=bool)
    gamma = (GAMMA, 1.0, 0.5)[key]
    est = estimate_gradient(scores, rewards, alive, gamma, estimator, baseline)
    _check_against_naive(est, _episodes(scores, rewards, [H] * N), estimator, baseline, gamma)


def test_default_is_gpomdp_with_optimal_baseline():
    scores, rewards = _random_arrays(10)
    alive = np.ones((N, H), dtype=bool)
    est = estimate_gradient(scores, rewards, alive, GAMMA)
    _check_against_naive(est, _episodes(scores, rewards, [H] * N), "gpomdp", "optimal")


def test_optimal_baseline_differs_from_none():
    """Guard against a vacuous baseline: on random data the optimal baseline is not zero and
    changes the per-trajectory gradients (the mean too, since b is estimated from the batch)."""
    scores, rewards = _random_arrays(11)
    alive = np.ones((N, H), dtype=bool)
    for estimator in ("gpomdp", "reinforce"):
        opt = estimate_gradient(scores, rewards, alive, GAMMA, estimator, "optimal")
        none = estimate_gradient(scores, rewards, alive, GAMMA, estimator, "none")
        assert np.all(opt.baseline != 0.0)
        assert not np.allclose(opt.per_trajectory, none.per_trajectory)


@pytest.mark.parametrize("garbage", [1e30, -7e15, np.nan, np.inf])
@pytest.mark.parametrize("estimator,baseline", CASES)
def test_alive_mask_equals_truncated_episodes(estimator, baseline, garbage):
    """Episodes that ended early (alive[i, t:] False): the result equals the naive reference on
    the truncated episodes, and garbage at dead steps (scores and rewards) has no influence."""
    scores, rewards = _random_arrays(20)
    lengths = [5, 2, 1, 5, 3, 4, 2]  # every t has at least one live episode
    alive = np.arange(H)[None, :] < np.array(lengths)[:, None]
    dirty_scores, dirty_rewards = scores.copy(), rewards.copy()
    dirty_scores[~alive] = garbage
    dirty_rewards[~alive] = -garbage
    est = estimate_gradient(dirty_scores, dirty_rewards, alive, GAMMA, estimator, baseline)
    _check_against_naive(est, _episodes(scores, rewards, lengths), estimator, baseline)
    # Dead steps carry no per-step term.
    assert np.all(est.step_terms[~alive] == 0.0)
    # Same answer as with zeros at the dead steps.
    clean_scores, clean_rewards = scores.copy(), rewards.copy()
    clean_scores[~alive] = 0.0
    clean_rewards[~alive] = 0.0
    ref = estimate_gradient(clean_scores, clean_rewards, alive, GAMMA, estimator, baseline)
    np.testing.assert_array_equal(est.per_trajectory, ref.per_trajectory)
    np.testing.assert_array_equal(est.baseline, ref.baseline)


def test_alive_mask_time_with_no_live_episode_gets_zero_baseline():
    scores, rewards = _random_arrays(21)
    lengths = [3, 2, 1, 3, 3, 2, 1]  # nobody alive at t = 3, 4
    alive = np.arange(H)[None, :] < np.array(lengths)[:, None]
    scores[~alive] = 1e30
    rewards[~alive] = 1e30
    est = estimate_gradient(scores, rewards, alive, GAMMA, "gpomdp", "optimal")
    assert np.all(est.baseline[3:] == 0.0)
    _check_against_naive(est, _episodes(scores, rewards, lengths), "gpomdp", "optimal")


@pytest.mark.parametrize("estimator", ["gpomdp", "reinforce"])
def test_component_never_visited_gets_zero_baseline_and_gradient(estimator):
    """A parameter block of a region never visited: its score is 0 at every step, so its
    cumulative score is 0 everywhere; baseline and gradient must be exactly 0, not NaN."""
    scores, rewards = _random_arrays(30)
    scores[:, :, 1] = 0.0
    alive = np.ones((N, H), dtype=bool)
    with np.errstate(all="raise"):  # no 0/0 anywhere
        est = estimate_gradient(scores, rewards, alive, GAMMA, estimator, "optimal")
    for arr in (est.mean, est.per_trajectory, est.baseline, est.step_terms):
        assert np.all(np.isfinite(arr))
    assert np.all(est.baseline[:, 1] == 0.0)
    assert np.all(est.per_trajectory[:, 1] == 0.0)
    assert np.all(est.step_terms[:, :, 1] == 0.0)
    assert est.mean[1] == 0.0
    _check_against_naive(est, _episodes(scores, rewards, [H] * N), estimator, "optimal")


def test_component_visited_only_late_gets_zero_baseline_early():
    """Component 2 is only visited from t = 2 on: c_{ij} = 0 for j < 2 in every episode, so
    b_j = 0 there (no NaN), and the later baselines still follow eq. 39."""
    scores, rewards = _random_arrays(31)
    scores[:, :2, 2] = 0.0
    alive = np.ones((N, H), dtype=bool)
    with np.errstate(all="raise"):
        est = estimate_gradient(scores, rewards, alive, GAMMA, "gpomdp", "optimal")
    assert np.all(est.baseline[:2, 2] == 0.0)
    assert np.all(est.baseline[2:, 2] != 0.0)
    _check_against_naive(est, _episodes(scores, rewards, [H] * N), "gpomdp", "optimal")


@pytest.mark.parametrize("shape", [(100, 10, 1), (100, 10, 16), (7, 3, 50), (5, 1, 9), (100, 60, 8)])
def test_step_cumsum_is_numpys_bit_for_bit(shape):
    """Both ways of summing over steps (a loop over few steps, numpy's cumsum otherwise) give
    np.cumsum's values exactly, forwards and backwards, also for NaN and signed zeros."""
    x = np.random.default_rng(np.random.SeedSequence([5, *shape])).standard_normal(shape)
    x[x > 2.0], x[x < -2.5] = np.nan, -0.0
    for reverse, expected in ((False, np.cumsum(x, axis=1)), (True, np.cumsum(x[:, ::-1], axis=1)[:, ::-1])):
        got = _cumsum_steps(x, reverse=reverse)
        assert got.flags.c_contiguous
        np.testing.assert_array_equal(got, expected)
        np.testing.assert_array_equal(np.signbit(got), np.signbit(expected))


def test_unknown_estimator_raises():
    scores, rewards = _random_arrays(40)
    with pytest.raises(ValueError):
        estimate_gradient(scores, rewards, np.ones((N, H), dtype=bool), GAMMA, "ppo")


# ---------------------------------------------------------------------------------------------
# Unbiasedness against the exact LQR gradient.
# ---------------------------------------------------------------------------------------------

LQR_SIGMA = np.sqrt(0.1)
LQR_H = 10
LQR_GAMMA = 0.9
LQR_N = 100_000


@functools.lru_cache(maxsize=None)
def _lqr_samples(d: int):
    env = LQR(state_dim=d)
    policy = LinearGaussian(K=-0.3 * np.eye(d), sigma=LQR_SIGMA)
    batch = rollout(env, policy, LQR_N, LQR_H, _rng(100, d))
    scores = policy.step_scores(batch.states[:, :-1], batch.actions, batch.regions)
    exact = expected_return_grad(env, policy.K, LQR_SIGMA, LQR_H, LQR_GAMMA).ravel()
    return batch, scores, exact


@pytest.mark.parametrize("estimator,baseline", CASES)
@pytest.mark.parametrize("d", [1, 2])
def test_unbiased_on_lqr(d, estimator, baseline):
    batch, scores, exact = _lqr_samples(d)
    assert scores.shape == (LQR_N, LQR_H, d * d)
    est = estimate_gradient(scores, batch.rewards, batch.alive, LQR_GAMMA, estimator, baseline)
    se = est.per_trajectory.std(axis=0, ddof=1) / np.sqrt(LQR_N)
    z = (est.mean - exact) / se
    assert np.all(np.abs(z) < 4.0), f"z-scores {z}, exact {exact}, estimate {est.mean}, se {se}"
    # The test has power: the 4-sigma window is narrower than half the gradient's norm, so an
    # estimate off by a factor of 2 or of the wrong sign is caught (in lqr2d with K = -0.3 I the
    # off-diagonal entries of the exact gradient are 0 by symmetry, hence the norm).
    assert np.all(4.0 * se < 0.5 * np.linalg.norm(exact)), f"se {se} too large for exact {exact}"
