"""Minigolf: the dynamics and reward rules, early termination through the alive mask, known
policies' returns (../shared/REFERENCE.md), the preset, and a short GAPS run."""

from __future__ import annotations

import numpy as np
import pytest

from gaps import Config, train
from gaps.envs import Minigolf, env_preset, make_env
from gaps.partition import Partition
from gaps.policies import GaussianMean, LinearGaussian, PiecewisePolicy
from gaps.rollout import rollout
from gaps.split_search import region_steps, sample_candidates

GAMMA, H = 0.995, 200  # the preset (appendix C table 2; gamma of the public scripts)


def constant(theta: float, sigma: float) -> PiecewisePolicy:
    """A piecewise-constant policy with one region: a ~ N(theta, sigma^2)."""
    return PiecewisePolicy(Partition.whole_space(1), np.array([[theta]]), GaussianMean(1, sigma))


def monte_carlo(policy, episodes: int, seed: int) -> tuple[float, float]:
    returns = rollout(Minigolf(), policy, episodes, H, np.random.default_rng(seed)).returns(GAMMA)
    return float(returns.mean()), float(returns.std(ddof=1) / np.sqrt(episodes))


def test_reward_and_termination_are_decided_on_the_state_before_the_step():
    env = Minigolf()
    env.reset(5, np.random.default_rng(0))
    env._state = np.array([[3.0], [1e-9], [0.0], [-4.0], [-4.0001]])
    next_states, rewards, terminated = env.step(np.full((5, 1), 1.0), np.random.default_rng(1))
    assert rewards.tolist() == [-1.0, -1.0, 0.0, 0.0, -100.0]
    assert terminated.tolist() == [False, False, True, True, True]
    assert (next_states[:, 0] <= np.array([3.0, 1e-9, 0.0, -4.0, -4.0001])).all()


def test_putt_clipping_and_truncated_noise():
    env, d = Minigolf(), 5 / 7 * 0.131 * 9.81
    n = 100_000
    for a, clipped in [(100.0, 5.0), (-3.0, 1e-5), (2.0, 2.0)]:
        env.reset(n, np.random.default_rng(0))
        x0 = env._state[:, 0].copy()
        s, _, _ = env.step(np.full((n, 1), a), np.random.default_rng(1))
        env.reset(n, np.random.default_rng(0))
        s_clipped, _, _ = env.step(np.full((n, 1), clipped), np.random.default_rng(1))
        np.testing.assert_array_equal(s, s_clipped)
        rolled = x0 - s[:, 0]
        # u = a (1 + eps) with |eps| <= 1: the roll is at most (2a)^2 / 2d, and eps has std ~0.3
        assert rolled.min() >= 0 and rolled.max() <= (2 * clipped) ** 2 / (2 * d) * (1 + 1e-12)
        eps = np.sqrt(rolled * 2 * d) / clipped - 1
        assert np.abs(eps).max() <= 1 + 1e-9
        assert abs(eps.std() - 0.3) < 0.01 and abs(eps.mean()) < 0.01


def test_reset_draws_from_the_given_generator_only():
    before = np.random.get_state()[1].copy()
    a = Minigolf().reset(1000, np.random.default_rng(3))
    b = Minigolf().reset(1000, np.random.default_rng(3))
    np.testing.assert_array_equal(a, b)
    assert (a >= 0).all() and (a <= 20).all() and a.shape == (1000, 1)
    np.testing.assert_array_equal(np.random.get_state()[1], before)


def test_episodes_end_early_and_the_alive_mask_covers_everything_after():
    batch = rollout(Minigolf(), constant(1.5, 0.1), 500, H, np.random.default_rng(4))
    lengths = batch.alive.sum(axis=1)
    assert lengths.max() < H  # every ball reaches (or overshoots) the hole well within H
    # alive is a prefix of each trajectory, and rewards after the end are zero
    assert (batch.alive == (np.arange(H)[None, :] < lengths[:, None])).all()
    assert (batch.rewards[~batch.alive] == 0).all()
    last = batch.rewards[np.arange(batch.n), lengths - 1]
    assert set(np.unique(last)) <= {0.0, -100.0}  # the last step is the one in (or past) the hole
    assert (batch.states[np.arange(batch.n), lengths - 1, 0] <= 0).all()
    # split candidates are drawn only from steps that were taken
    steps = sample_candidates(region_steps(batch, 0), GAMMA, 5000, np.random.default_rng(5))
    assert batch.alive[steps[:, 0], steps[:, 1]].all()


def test_theta_zero_deterministic_is_exactly_minus_127():
    # a = 1e-5 after clipping: the ball never gets anywhere, -1 per step for all H steps
    J, se = monte_carlo(constant(0.0, 1e-12), 2000, 6)
    assert se == 0.0
    assert J == pytest.approx(-(1 - GAMMA**H) / (1 - GAMMA), rel=1e-12)
    assert J == pytest.approx(-127, abs=0.5)


# The REFERENCE figures (constant putt 1.5: about -8.2; best linear a = theta x: about -48.5;
# theta = 0: about -127) hold for gamma = 0.995, H = 200 and the public code's sigma = 0.1:
# measured here with 200000 episodes: -8.11 +- 0.01, -48.6 (theta ~ 0.58), -125.0. Without noise
# they are -8.02, about -71, -126.6; with the paper's sigma^2 = 0.1: -9.33, about -26.5, -110.8.
@pytest.mark.parametrize("sigma", [0.1, 1e-12])
def test_constant_putt_1_5_is_about_minus_8_2(sigma):
    J, se = monte_carlo(constant(1.5, sigma), 20_000, 7)
    assert abs(J - -8.2) <= 0.2 + 4 * se, (J, se)


def test_theta_zero_and_best_linear_with_the_public_codes_sigma():
    J0, se0 = monte_carlo(LinearGaussian(np.zeros((1, 1)), 0.1), 20_000, 8)
    assert abs(J0 - -127) <= 2.5 and abs(J0 - -125.0) <= 4 * se0 + 0.1, (J0, se0)
    J, se = monte_carlo(LinearGaussian(np.array([[0.58]]), 0.1), 20_000, 9)
    assert abs(J - -48.5) <= 1.0 + 4 * se, (J, se)


def test_preset_and_short_gaps_run():
    p = env_preset("minigolf")
    assert (p.iterations, p.horizon, p.gamma, p.gpomdp_step, p.gaps_step, p.gaps_optimizer) == (
        1000, 200, 0.995, 0.1, 0.01, "constant")
    env = make_env("minigolf")
    assert (env.state_dim, env.action_dim, env.discrete_actions) == (1, 1, 0)
    c = Config(env="minigolf", iterations=3, batch=8, horizon=20)
    assert c.resolved().gamma == 0.995 and c.resolved().optimizer == "constant"
    for algo in ("gaps", "gpomdp"):
        result = train(Config(env="minigolf", algo=algo, iterations=3, batch=8, horizon=20))
        assert len(result.J) == 3 and np.isfinite(result.J).all()


def test_gaps_splits_on_minigolf():
    # Forced expansion attempts on an easy-to-split start (theta = 0 everywhere).
    result = train(Config(env="minigolf", iterations=12, batch=100, horizon=50, max_epoch_iterations=3,
                          expansion_retries=10, seed=1))
    assert result.n_splits >= 1
    boxes = result.policy.partition.boxes()
    assert len(boxes) == result.policy.n_regions
