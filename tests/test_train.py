"""End-to-end training: GPOMDP and GAPS against the exact LQR optimum, events, seeding, errors."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import assert_same

from gaps import Config, ConfigError, ListRecorder, TrainingDiverged, train
from gaps.envs import make_env
from gaps.events import IterationDone, RunFinished, RunStarted, SplitApplied, SplitSearched
from gaps.lqr_exact import best_linear_policy, expected_return
from gaps.optim import Adam
from gaps.policies import GaussianMean, PiecewisePolicy
from gaps.rollout import rollout

# GAPS settings under which lqr1d reliably reaches 16 regions (see the closing note of the
# core issue): Adam as for GPOMDP, and failed expansion attempts retried instead of ending
# expansion (with the paper's stop rule, N = 100 runs often stop after 1-3 regions).
GAPS_LQR1D = dict(
    env="lqr1d", algo="gaps", iterations=2000, optimizer="adam", step_size=0.01,
    expansion_retries=1000, max_splits=15, seed=0,
)


@pytest.fixture(scope="module")
def gaps_lqr1d():
    rec = ListRecorder()
    result = train(Config(**GAPS_LQR1D), rec)
    return result, rec


def epoch_end_policies(result, rec) -> list[PiecewisePolicy]:
    """The converged policy of every epoch (the one that acted when the split was decided) + the final."""
    started = rec.of(RunStarted)[0]
    partitions = [started.partition] + [e.partition for e in rec.of(SplitApplied)]
    by_iteration = {e.iteration: e for e in rec.of(IterationDone)}
    base = GaussianMean(started.action_dim, result.config.sigma)
    policies = [
        PiecewisePolicy(partitions[e], by_iteration[s.iteration].params_before.reshape(-1, started.params_per_region), base)
        for e, s in enumerate(rec.of(SplitApplied))
    ]
    return policies + [result.policy]


@pytest.mark.parametrize("env_name", ["lqr1d", "lqr2d"])
def test_gpomdp_reaches_best_linear_policy(env_name):
    result = train(Config(env=env_name, algo="gpomdp", iterations=1000, seed=1))
    c = result.config
    env = make_env(env_name)
    _, best = best_linear_policy(env, c.sigma, c.horizon, c.gamma)
    final = expected_return(env, result.policy.K, c.sigma, c.horizon, c.gamma)
    assert final >= best * 1.02, (final, best)  # J < 0: within 2% of the optimum


def test_gaps_lqr1d_expands_improves_and_nears_the_optimum(gaps_lqr1d):
    result, rec = gaps_lqr1d
    c = result.config
    env = make_env("lqr1d")
    assert result.n_splits >= 5
    assert result.policy.n_params <= 16
    # Every epoch's converged policy, evaluated on common random numbers so that differences
    # between epochs are measured precisely.
    returns = [
        rollout(env, p, 20_000, c.horizon, np.random.default_rng(np.random.SeedSequence(7))).returns(c.gamma)
        for p in epoch_end_policies(result, rec)
    ]
    for before, after in zip(returns, returns[1:]):
        diff = after - before
        se = diff.std(ddof=1) / np.sqrt(len(diff))
        assert diff.mean() > -3 * se - 0.01 * abs(before.mean()), (diff.mean(), se)
    _, best = best_linear_policy(env, c.sigma, c.horizon, c.gamma)
    final = returns[-1]
    assert final.mean() + 3 * final.std(ddof=1) / np.sqrt(len(final)) >= best * 1.05, (final.mean(), best)


def test_event_stream_is_complete_and_consistent(gaps_lqr1d):
    result, rec = gaps_lqr1d
    events = rec.events
    assert isinstance(events[0], RunStarted) and isinstance(events[-1], RunFinished)
    iterations = rec.of(IterationDone)
    assert [e.iteration for e in iterations] == list(range(result.config.iterations))
    assert events[-1].iterations == result.config.iterations and events[-1].n_splits == result.n_splits
    p = 1
    for prev, nxt in zip(iterations, iterations[1:]):
        np.testing.assert_array_equal(prev.params_after, nxt.params_before)
    for split in rec.of(SplitApplied):
        it = iterations[split.iteration]
        # The split is announced before the IterationDone that closes its iteration.
        i_split, i_done = events.index(split), events.index(it)
        assert i_split < i_done and isinstance(events[i_split - 1], SplitSearched)
        assert it.n_regions_after == it.n_regions_before + 1
        m = split.region
        block = it.grad_mean[m * p:(m + 1) * p]
        # Lemma 3.1 on the samples: the children's gradients add up to the parent's.
        np.testing.assert_allclose(split.grad_left + split.grad_right, block, rtol=1e-10, atol=1e-10 * np.abs(block).max())
        expected = it.grad_mean.copy()
        expected[m * p:(m + 1) * p] = split.grad_left
        np.testing.assert_array_equal(it.grad_applied, np.concatenate([expected, split.grad_right]))
        # Replication: both children start from the parent's parameters.
        np.testing.assert_array_equal(split.params_replicated[:-p], it.params_before)
        np.testing.assert_array_equal(split.params_replicated[-p:], it.params_before[m * p:(m + 1) * p])
        assert len(it.params_after) == len(it.params_before) + p
        searched = [e for e in rec.of(SplitSearched) if e.iteration == split.iteration]
        assert searched[-1].result.found and not any(e.result.found for e in searched[:-1])
        assert searched[-1].result.threshold == split.threshold
        assert split.partition.n_regions == it.n_regions_after


def test_same_seed_same_run_different_seed_different_run():
    cfg = Config(env="lqr2d", algo="gaps", iterations=150, seed=0)
    a, b = ListRecorder(), ListRecorder()
    train(cfg, a)
    train(cfg, b)
    assert len(a.of(SplitApplied)) >= 1  # the comparison covers split searches too
    assert len(a.events) == len(b.events)
    for i, (x, y) in enumerate(zip(a.events, b.events)):
        assert_same(x, y, f"event {i} ({type(x).__name__})")
    c = ListRecorder()
    train(Config(env="lqr2d", algo="gaps", iterations=150, seed=1), c)
    first = lambda r: r.of(IterationDone)[0].batch.states
    assert not np.array_equal(first(a), first(c))


def test_expansion_stops_at_the_first_failure_by_default():
    # alpha tiny: no candidate can be valid, so the first attempt fails and nothing follows.
    rec = ListRecorder()
    result = train(Config(env="lqr1d", algo="gaps", iterations=100, alpha=1e-12, seed=0), rec)
    assert result.n_splits == 0 and result.expansion_stopped == "no valid split"
    searches = rec.of(SplitSearched)
    assert len(searches) == 1 and len({e.iteration for e in searches}) == 1
    rec = ListRecorder()
    result = train(Config(env="lqr1d", algo="gaps", iterations=100, alpha=1e-12, expansion_retries=2, seed=0), rec)
    assert len({e.iteration for e in rec.of(SplitSearched)}) == 3


def test_max_splits_is_respected():
    result = train(Config(env="lqr2d", algo="gaps", iterations=300, max_splits=2, seed=0))
    assert result.n_splits == 2 and result.expansion_stopped == "max splits"


def test_divergence_stops_with_the_iteration_named():
    rec = ListRecorder()
    cfg = Config(env="lqr1d", algo="gpomdp", optimizer="constant", step_size=1e6, iterations=50)
    with np.errstate(all="ignore"), pytest.raises(TrainingDiverged, match=r"iteration \d+"):
        train(cfg, rec)
    finished = rec.of(RunFinished)[0]
    assert finished.reason == "diverged"
    assert all(np.isfinite(e.params_before).all() for e in rec.of(IterationDone))


def test_interrupt_finishes_the_event_stream():
    class StopAt(ListRecorder):
        def record(self, event):
            super().record(event)
            if isinstance(event, IterationDone) and event.iteration == 4:
                raise KeyboardInterrupt

    rec = StopAt()
    with pytest.raises(KeyboardInterrupt):
        train(Config(env="lqr1d", algo="gaps", iterations=100), rec)
    finished = rec.events[-1]
    assert isinstance(finished, RunFinished) and finished.reason == "interrupted"
    assert finished.iterations == 5


@pytest.mark.parametrize(
    "settings, fragment",
    [
        (dict(batch=1), "batch"),
        (dict(horizon=0), "horizon"),
        (dict(sigma=0.0), "sigma"),
        (dict(sigma=-1.0), "sigma"),
        (dict(alpha=0.0), "alpha"),
        (dict(alpha=1.0), "alpha"),
        (dict(env="cartpole"), "unknown environment"),
        (dict(algo="ppo"), "algo"),
        (dict(step_size=-0.1), "step size"),
        (dict(gamma=1.5), "gamma"),
        (dict(env="two-state", algo="gpomdp"), "discrete actions"),
        (dict(candidates=0), "candidates"),
        (dict(batch=2.5), "batch must be int"),
        (dict(env=None), "env must be str"),
        (dict(adam_eps=float("inf")), "finite"),
        (dict(env="lqr5000d"), "not supported"),
        (dict(horizon=100_000_000), "GiB per iteration"),
        (dict(candidates=50_000_000), "GiB per iteration"),
        (dict(step_schedule="cosine"), "step_schedule"),
    ],
)
def test_invalid_settings_are_rejected_in_one_line(settings, fragment):
    with pytest.raises(ConfigError, match=fragment) as info:
        train(Config(**settings))
    assert "\n" not in str(info.value)


def test_adam_children_inherit_the_parents_moments():
    opt = Adam(0.1, 3)
    params = np.zeros(3)
    for g in ([1.0, -2.0, 0.5], [0.3, 0.1, -0.2]):
        params = opt.step(params, np.array(g))
    m, v = opt.m.copy(), opt.v.copy()
    opt.grow(np.array([1]))
    np.testing.assert_array_equal(opt.m, np.append(m, m[1]))
    np.testing.assert_array_equal(opt.v, np.append(v, v[1]))
    assert opt.t == 2
    # With the same gradient on parent and child copies, they move identically.
    params = opt.step(np.append(params, params[1]), np.array([0.2, 0.4, 0.1, 0.4]))
    assert params[1] == params[3]


def test_gaps_on_the_two_state_example_never_splits_per_trajectory():
    # One-step episodes visit one state each, so no trajectory has both a left and a right
    # gradient: every candidate is excluded by min_angles (documented edge case).
    rec = ListRecorder()
    result = train(Config(env="two-state", algo="gaps", iterations=30, seed=0), rec)
    assert result.n_splits == 0
    searches = rec.of(SplitSearched)
    assert searches and all((e.result.test.n_angles == 0).all() for e in searches)


def test_inverse_sqrt_step_schedule():
    rec = ListRecorder()
    train(Config(env="lqr1d", algo="gpomdp", iterations=5, step_size=0.02, step_schedule="inverse-sqrt"), rec)
    assert [e.step_size for e in rec.of(IterationDone)] == [0.02 / np.sqrt(k + 1) for k in range(5)]
