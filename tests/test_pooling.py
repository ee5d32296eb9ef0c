"""Pooled split searches (issue 22): importance weights, ESS, the pooled tests, K = 1 unchanged."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.stats import norm

from conftest import assert_same

from gaps import Config, ConfigError, ListRecorder, train
from gaps.envs import make_env
from gaps.events import IterationDone, RunStarted, SplitSearched
from gaps.lqr_exact import expected_return_grad_offset
from gaps.partition import Partition
from gaps.policies import GaussianMean, PiecewisePolicy, Softmax
from gaps.pooling import (WindowBatch, batch_ess, effective_sample_size, pool_window, pooled_window_length,
                          window_ess)
from gaps.rollout import rollout
from gaps.split_search import evaluate_candidates, region_steps, sample_candidates
from gaps.gpomdp import estimate_gradient
from gaps.split_test import SplitTestSettings, angle_test, inner_product_test, split_test, weighted_angle_sums
from recorders.codec import encode_run_started

SIGMA = math.sqrt(0.1)


def _rng(*key: int) -> np.random.Generator:
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(2200, spawn_key=key)))


def _one_region(theta, dim: int = 1) -> PiecewisePolicy:
    theta = np.atleast_1d(np.asarray(theta, dtype=float))
    return PiecewisePolicy(Partition.whole_space(dim), theta.reshape(1, -1), GaussianMean(len(theta), SIGMA))


def _window(env, thetas, n: int, horizon: int, key: int) -> list[WindowBatch]:
    out = []
    for j, theta in enumerate(thetas):
        policy = _one_region(theta, env.state_dim)
        out.append(WindowBatch(j, rollout(env, policy, n, horizon, _rng(key, j)), policy.params))
    return out


# -- the weights ------------------------------------------------------------------------------

def test_log_weights_are_the_exact_gaussian_density_ratio():
    """log w_i = sum over the trajectory's alive steps of log N(a; theta_k[m], s^2) - log N(a; theta_j[m], s^2),
    against scipy's densities, with three regions and dead steps."""
    part = Partition.whole_space(1).split(0, 0, 0.0).split(0, 0, -1.0)
    rng = _rng(1)
    theta_k, theta_j = rng.standard_normal((3, 1)), rng.standard_normal((3, 1))
    policy = PiecewisePolicy(part, theta_k, GaussianMean(1, SIGMA))
    states = rng.standard_normal((40, 7, 1)) * 2
    regions = part.locate(states.reshape(-1, 1)).reshape(40, 7)
    actions = rng.standard_normal((40, 7, 1))
    alive = rng.random((40, 7)) < 0.8
    got = policy.trajectory_log_ratio(theta_j[None], np.zeros(40, dtype=np.int64), actions, regions, alive)
    want = np.where(alive, norm.logpdf(actions[..., 0], theta_k[regions, 0], SIGMA)
                    - norm.logpdf(actions[..., 0], theta_j[regions, 0], SIGMA), 0.0).sum(axis=1)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
    own = policy.trajectory_log_ratio(theta_k[None], np.zeros(40, dtype=np.int64), actions, regions, alive)
    assert not own.any()  # the searching policy's own trajectories weigh exactly 1


def test_log_weights_softmax():
    policy = PiecewisePolicy(Partition.whole_space(1), np.array([[0.7, -0.2]]), Softmax(3))
    other = np.array([[[-0.4, 0.9]]])
    actions = _rng(2).integers(0, 3, (25, 4, 1)).astype(float)
    regions = np.zeros((25, 4), dtype=np.int64)
    got = policy.trajectory_log_ratio(other, np.zeros(25, dtype=np.int64), actions, regions, np.ones((25, 4), bool))

    def log_p(theta):
        logits = np.array([*theta, 0.0])
        return logits - np.log(np.exp(logits).sum())

    want = (log_p([0.7, -0.2])[actions[..., 0].astype(int)] - log_p([-0.4, 0.9])[actions[..., 0].astype(int)]).sum(1)
    np.testing.assert_allclose(got, want, rtol=1e-12)


def test_pooled_gradient_is_unbiased_for_the_searching_policy():
    """Batches drawn at other means, weighted to theta_k: the weighted mean gradient agrees with the
    exact LQR gradient at theta_k (gaps.lqr_exact) within 4 standard errors; unweighted, the same
    pool misses it by more -- the comparison has teeth."""
    env, horizon, gamma = make_env("lqr1d"), 10, 0.9
    theta_k = -0.3
    thetas = [-0.3 + d for d in (0.25, -0.2, 0.15, 0.3, -0.25, 0.2, -0.1, 0.1, 0.05)]
    window = _window(env, thetas, 4000, horizon, 3)
    policy = _one_region(theta_k)
    own = rollout(env, policy, 4000, horizon, _rng(3, 99))
    pool = pool_window(policy, 9, own, window, 10, 1e-9, gamma, "gpomdp", "optimal", "centred")
    assert len(pool.info.iterations) == 10
    est = pool.region_terms(0, 1)
    exact = expected_return_grad_offset(env, np.zeros((1, 1)), [theta_k], SIGMA, horizon, gamma)
    w = pool.weights
    weighted = w[:, None] * est.per_trajectory
    se = weighted.std(axis=0, ddof=1) / math.sqrt(len(w))
    np.testing.assert_allclose(est.mean, weighted.mean(axis=0), rtol=1e-12)
    assert np.all(np.abs(est.mean - exact) < 4 * se), (est.mean, exact, se)
    unweighted = est.per_trajectory.mean(axis=0)
    assert np.all(np.abs(unweighted - exact) > 4 * se), (unweighted, exact, se)


# -- the effective sample size and the fallback ------------------------------------------------

def test_window_ess_is_kish_for_every_window_and_does_not_overflow():
    rng = _rng(4)
    lw = rng.standard_normal(5 * 30) * 0.7
    ess = window_ess(lw, 30)
    for length in range(1, 6):
        w = np.exp(lw[(5 - length) * 30:])
        assert ess[length - 1] == pytest.approx(w.sum() ** 2 / (w**2).sum(), rel=1e-12)
    shifted = window_ess(lw + 800.0, 30)  # exp(800) overflows; the ESS does not depend on the scale
    np.testing.assert_allclose(shifted, ess, rtol=1e-12)
    np.testing.assert_allclose(window_ess(lw - 900.0, 30), ess, rtol=1e-12)
    assert effective_sample_size(lw + 800.0) == pytest.approx(ess[-1], rel=1e-12)
    assert effective_sample_size(np.zeros(40)) == 40.0
    own = batch_ess(lw, 30)
    for b in range(5):
        w = np.exp(lw[b * 30:(b + 1) * 30])
        assert own[b] == pytest.approx(w.sum() ** 2 / (w**2).sum(), rel=1e-12)


def test_longest_window_above_the_floor():
    ess = np.array([100.0, 195.0, 240.0, 330.0])
    good = np.full(4, 100.0)
    assert pooled_window_length(ess, good, 100, 0.5) == 4  # 330 >= 0.5 x 400
    assert pooled_window_length(ess, good, 100, 0.9) == 2  # 195 >= 180, but 240 < 270 and 330 < 360
    assert pooled_window_length(ess, good, 100, 0.85) == 2  # 240 < 255, 330 >= 340 fails too
    assert pooled_window_length(np.array([100.0, 10.0, 20.0]), np.full(3, 100.0), 100, 0.5) == 1
    # a batch whose own weights degenerate ends the window there, whatever the pooled ESS says
    assert pooled_window_length(ess, np.array([100.0, 30.0, 100.0, 100.0]), 100, 0.5) == 2


def test_degenerate_weights_fall_back_and_say_so():
    """Earlier batches drawn far from theta_k: their weights degenerate, the ESS floor shortens the
    pool to the batches that pass it (at worst the own batch), and the pool records every ESS_L."""
    env = make_env("lqr1d")
    policy = _one_region(0.0)
    far = _window(env, [3.0, 2.5, 0.02, 0.01], 100, 10, 5)  # oldest first: two far, two near
    own = rollout(env, policy, 100, 10, _rng(5, 99))
    pool = pool_window(policy, 4, own, far, 5, 0.5, 0.9, "gpomdp", "optimal", "centred")
    assert pool.info.iterations.tolist() == [2, 3, 4]
    assert len(pool.info.window_ess) == 5 and pool.info.batch_ess[:2].max() < 5  # the two far batches
    assert pool.info.window_ess[4] > 0.5 * 500  # the pooled ESS alone would have kept them
    assert pool.info.ess == pool.info.window_ess[2] >= 0.5 * 300
    assert pool.batch.n == 300 and len(pool.weights) == 300
    everything_far = pool_window(policy, 2, own, far[:2], 3, 0.5, 0.9, "gpomdp", "optimal", "centred")
    assert everything_far.info.iterations.tolist() == [2] and everything_far.info.ess == 100.0
    assert np.all(everything_far.weights == 1.0)


# -- the tests on weighted samples -------------------------------------------------------------

def test_equal_weights_reduce_to_the_unweighted_tests():
    rng = _rng(6)
    left, right = rng.standard_normal((2, 30, 200, 2))
    zl, zr = rng.random((2, 30, 200)) < 0.1
    settings = SplitTestSettings(0.05, 30, 10, test="inner-product")
    a, angles = split_test(left, right, zl, zr, settings)
    b, angles_w = split_test(left, right, zl, zr, settings, weights=np.ones(200))
    np.testing.assert_array_equal(angles, angles_w)
    for name in ("n_angles", "valid", "n_left", "n_right", "inner_product", "inner_product_se", "inner_product_p"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    for name in ("resultant_length", "rayleigh_p", "mean_angle", "ci_low", "ci_high", "angle_p"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=1e-12, atol=1e-15, err_msg=name)


def test_weighted_resultant_and_effective_size():
    """The weighted mean resultant is |sum w e^{i theta}| / sum w and n becomes Kish's n_e."""
    rng = _rng(7)
    angles = rng.uniform(0, np.pi, (4, 50))
    angles[:, :5] = np.nan
    w = rng.uniform(0.2, 3.0, 50)
    cos, sin = (np.where(np.isnan(angles), 0.0, f(angles)) for f in (np.cos, np.sin))
    n_e, c, s = weighted_angle_sums(cos, sin, ~np.isnan(angles), w)
    ok = ~np.isnan(angles)
    for k in range(4):
        ww = w[ok[k]]
        z = (ww * np.exp(1j * angles[k, ok[k]])).sum()
        assert np.hypot(c[k], s[k]) / n_e[k] == pytest.approx(abs(z) / ww.sum(), rel=1e-12)
        assert n_e[k] == pytest.approx(ww.sum() ** 2 / (ww**2).sum(), rel=1e-12)
    a = angle_test(angles, 0.05, 10, w)
    assert a.n_angles.tolist() == [45] * 4  # support is the count of usable angles, not n_e


def test_weighted_rayleigh_test_keeps_its_level_under_uniformity():
    """Angles uniform on the circle, weights of a realistic spread (log-normal, sd 0.5): the weighted
    Rayleigh statistic 2 n_e Rbar^2 rejects at about alpha (chi^2_2 reference)."""
    rng = _rng(8)
    reps, n, alpha = 20000, 200, 0.05
    theta = rng.uniform(-np.pi, np.pi, (reps, n))
    w = np.exp(0.5 * rng.standard_normal((reps, n)))
    n_e, c, s = weighted_angle_sums(np.cos(theta), np.sin(theta), np.ones_like(theta, bool), w)
    rejected = np.exp(-(c**2 + s**2) / n_e) < alpha
    assert abs(rejected.mean() - alpha) < 4 * math.sqrt(alpha * (1 - alpha) / reps)


def test_weighted_inner_product_test_level_at_theta_zero():
    """Independent pairs whose weighted means are mu_l = 0, mu_r = 1 (theta = <mu_l, mu_r> = 0, the
    boundary of H0) with weights of a pool's spread: the weighted U-test rejects at most about alpha."""
    rng = _rng(9)
    reps, n, alpha = 4000, 500, 0.05
    w = np.exp(0.3 * rng.standard_normal((reps, n)) - 0.045)  # mean 1
    left = rng.standard_normal((reps, n, 1)) / np.sqrt(w)[..., None]
    right = 1.0 + rng.standard_normal((reps, n, 1))
    right = right / w[..., None]  # E[w * right] = 1 for every trajectory
    zeros = np.zeros((reps, n), bool)
    ip = inner_product_test(left * w[..., None], right * w[..., None], zeros, zeros)
    rate = float((ip.p_value < alpha).mean())
    assert rate < alpha + 4 * math.sqrt(alpha * (1 - alpha) / reps), rate


def test_a_pool_of_equal_policies_is_one_big_batch():
    """All window batches drawn by the searching policy itself: every weight is exactly 1, and the pooled
    search is the single-batch search of their concatenation (same candidates)."""
    env, gamma = make_env("lqr1d"), 0.9
    policy = _one_region(-0.5)
    window = _window(env, [-0.5] * 4, 100, 10, 10)
    own = rollout(env, policy, 100, 10, _rng(10, 99))
    settings = SplitTestSettings(0.05, 50, 10, test="inner-product", window=5)
    pool = pool_window(policy, 4, own, window, 5, 0.5, gamma, "gpomdp", "optimal", "centred")
    assert np.all(pool.weights == 1.0) and pool.info.ess == pytest.approx(500.0)

    scores = policy.step_scores(own.states[:, :-1], own.actions, own.regions)
    grad = estimate_gradient(scores, own.rewards, own.alive, gamma)
    steps = sample_candidates(region_steps(own, 0), gamma, 50, _rng(10, 100))
    pooled = evaluate_candidates(own, grad, 0, 1, 0, steps, settings, pool)
    big = pool.batch
    big_scores = policy.step_scores(big.states[:, :-1], big.actions, big.regions)
    big_grad = estimate_gradient(big_scores, big.rewards, big.alive, gamma)
    big_steps = steps + np.array([400, 0])  # the own batch is the pool's last
    single = evaluate_candidates(big, big_grad, 0, 1, 0, big_steps, settings)
    for name in ("n_angles", "valid", "n_left", "n_right", "inner_product", "inner_product_se", "p_adjusted"):
        np.testing.assert_array_equal(getattr(pooled.test, name), getattr(single.test, name), err_msg=name)
    np.testing.assert_allclose(pooled.norm_left, single.norm_left, rtol=1e-12)
    assert pooled.chosen == single.chosen
    if pooled.found:  # the update's gradient is the own batch's (Lemma 3.1 on the samples of the iteration)
        block = grad.mean[:1]
        np.testing.assert_allclose(pooled.grad_left + pooled.grad_right, block, rtol=1e-10)


# -- training ------------------------------------------------------------------------------------

POOLED = dict(env="lqr1d", algo="gaps", iterations=120, optimizer="adam", step_size=0.01, split_test="inner-product",
              max_splits=6, expansion_retries=20, max_epoch_iterations=15, eval_episodes=50, seed=2)


def test_window_one_changes_nothing():
    """--split-window 1 is the default and the paper's search: the same events, and a record whose
    RunStarted has exactly the bytes of a run that never heard of the setting."""
    base = {k: v for k, v in POOLED.items()}
    a, b = ListRecorder(), ListRecorder()
    train(Config(**base), a)
    train(Config(**base, split_window=1, split_ess_floor=0.5), b)
    assert len(a.events) == len(b.events)
    for i, (x, y) in enumerate(zip(a.events, b.events)):
        assert_same(x, y, f"event {i}")
    started = a.of(RunStarted)[0]
    recorded = encode_run_started(started, "<f8", 1)
    assert "split_window" not in json.loads(recorded.config_json)
    assert "split_ess_floor" not in json.loads(recorded.config_json)
    assert not {"window", "ess_floor", "weighting"} & set(json.loads(recorded.split_test_json))
    assert all(s.result.pool is None for s in a.of(SplitSearched))


def test_pooled_training_uses_the_window_of_the_epoch():
    """Every pooled search pools consecutive iterations ending at its own, none before the previous
    attempt (the window restarts there: a split, a new epoch, or a failed attempt), at most K."""
    live = ListRecorder()
    train(Config(**POOLED, split_window=10), live)
    searches = live.of(SplitSearched)
    assert len({s.iteration for s in searches}) >= 4
    attempts = sorted({s.iteration for s in searches})
    epochs = {e.iteration: e.epoch for e in live.of(IterationDone)}
    for s in searches:
        it = s.result.pool.iterations
        previous = max((a for a in attempts if a < s.iteration), default=-1)
        assert it[-1] == s.iteration and np.all(np.diff(it) == 1) and 1 <= len(it) <= 10
        assert it[0] > previous and all(epochs[j] == s.epoch for j in it)
        assert s.result.pool.trajectories == 100 * len(it)
        assert s.result.pool.ess <= 100 * len(it) + 1e-9
        assert len(s.result.chosen_angles) == 100 * len(it)
        assert s.settings.window == 10


def test_split_window_settings_are_checked():
    for bad in (dict(split_window=0), dict(split_ess_floor=0.0), dict(split_ess_floor=1.5)):
        with pytest.raises(ConfigError) as info:
            Config(env="lqr1d", **bad).validate()
        assert "\n" not in str(info.value)
    assert "split_window" in Config(env="lqr1d", split_window=5).to_dict()
