"""Checks of gaps.split_search: Lemma 3.1 on the samples, the vectorised candidate search
against naive loops, candidate sampling, region variances and the search result fields.

"Relative" tolerances are relative to the largest magnitude of the reference (parent) array.
"""

from __future__ import annotations

import numpy as np
import pytest

from gaps.envs import LQR
from gaps.gpomdp import GradientEstimate, estimate_gradient
from gaps.partition import Partition
from gaps.policies import GaussianMean, PiecewisePolicy
from gaps.rollout import Batch, rollout
from gaps.split_search import (
    candidate_gradients,
    evaluate_candidates,
    region_steps,
    region_variances,
    sample_candidates,
)
from gaps.split_test import SplitTestSettings, angle_test, angles_between

GAMMA = 0.9
SIGMA = np.sqrt(0.1)
N_LQR, H_LQR = 64, 10


def _rng(*key: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([27182, *key]))


def _assert_rel(actual, expected, scale=None, rtol=1e-12):
    actual, expected = np.asarray(actual, dtype=float), np.asarray(expected, dtype=float)
    assert actual.shape == expected.shape
    assert np.all(np.isfinite(actual))
    if scale is None:
        scale = np.max(np.abs(expected), initial=0.0)
    err = np.max(np.abs(actual - expected), initial=0.0)
    assert err <= rtol * scale, f"max abs error {err:.3e} > {rtol:.0e} * {scale:.3e}"


# ---------------------------------------------------------------------------------------------
# Fixtures: piecewise policies on LQR
# ---------------------------------------------------------------------------------------------


def _random_partition(d: int, n_splits: int, rng) -> Partition:
    """n_splits random axis-aligned splits, thresholds inside the (clipped) region boxes."""
    part = Partition.whole_space(d)
    while part.n_regions < n_splits + 1:
        region = int(rng.integers(part.n_regions))
        axis = int(rng.integers(d))
        low, high = part.boxes()
        lo, hi = max(low[region, axis], -4.0), min(high[region, axis], 4.0)
        if hi - lo < 0.5:
            continue
        part = part.split(region, axis, float(rng.uniform(lo + 0.1, hi - 0.1)))
    return part


def _lqr_case(d: int, key: int, n_splits: int = 3, estimator="gpomdp", baseline="optimal", theta_scale=1.0):
    rng = _rng(1, d, key)
    env = LQR(state_dim=d)
    part = _random_partition(d, n_splits, rng)
    theta = theta_scale * rng.standard_normal((part.n_regions, d))
    policy = PiecewisePolicy(part, theta, GaussianMean(d, SIGMA))
    batch = rollout(env, policy, N_LQR, H_LQR, rng)
    scores = policy.step_scores(batch.states[:, :-1], batch.actions, batch.regions)
    grad = estimate_gradient(scores, batch.rewards, batch.alive, GAMMA, estimator, baseline)
    return policy, batch, grad


def _block(region: int, p: int) -> slice:
    return slice(region * p, (region + 1) * p)


def _settings(alpha: float, min_angles: int, zero_rule: str = "rounding-bound") -> SplitTestSettings:
    return SplitTestSettings(alpha, 50, min_angles, zero_rule=zero_rule)


def _terms(phi: np.ndarray) -> GradientEstimate:
    """Arbitrary step terms as an estimate (no inputs: only the exact zero rule applies)."""
    per_trajectory = phi.sum(axis=1)
    return GradientEstimate(per_trajectory.mean(axis=0), per_trajectory, np.zeros((1, phi.shape[2])), phi)


# ---------------------------------------------------------------------------------------------
# Naive references
# ---------------------------------------------------------------------------------------------


def naive_candidate_gradients(coordinate, in_region, phi, thresholds):
    """Loop over candidates and trajectories: sum phi over in-region steps with s[axis] <= c
    (left) and > c (right)."""
    n, h, p = phi.shape
    k = len(thresholds)
    left = np.zeros((k, n, p))
    right = np.zeros((k, n, p))
    for a in range(k):
        c = thresholds[a]
        for i in range(n):
            for t in range(h):
                if not in_region[i, t]:
                    continue
                if coordinate[i, t] <= c:
                    left[a, i] += phi[i, t]
                else:
                    right[a, i] += phi[i, t]
    return left, right


def naive_selection(left, right, alpha, min_angles):
    """Angle test on the naive gradients and selection by argmax ||mean l|| + ||mean r||."""
    test = angle_test(angles_between(left, right), alpha, min_angles)
    best, best_score = -1, -np.inf
    for a in range(len(left)):
        if not test.valid[a]:
            continue
        score = np.linalg.norm(left[a].mean(axis=0)) + np.linalg.norm(right[a].mean(axis=0))
        if score > best_score:
            best, best_score = a, score
    return test.valid, best


# ---------------------------------------------------------------------------------------------
# Lemma 3.1
# ---------------------------------------------------------------------------------------------


def _thresholds_for(batch, in_region, axis, rng):
    x_all = batch.states[:, :-1, axis]
    x_in = x_all[in_region]
    visited = rng.choice(x_in, size=min(8, len(x_in)), replace=False) if len(x_in) else np.zeros(0)
    lo, hi = x_all.min(), x_all.max()
    arbitrary = rng.uniform(lo - 1.0, hi + 1.0, size=8)
    # Visited values in other regions too, and below-min / above-max / infinite thresholds.
    others = rng.choice(x_all.ravel(), size=4, replace=False)
    extremes = np.array([lo - 10.0, hi + 10.0, -np.inf, np.inf, lo, hi])
    if len(x_in):  # the region's own extreme values: everything right of / left of them
        extremes = np.concatenate([extremes, [x_in.min(), x_in.max()]])
    return np.concatenate([visited, arbitrary, others, extremes])


@pytest.mark.parametrize("d", [1, 3])
@pytest.mark.parametrize("key", range(2))
def test_lemma_3_1_left_plus_right_equals_parent(d, key):
    """Eq. 5 on the samples: for every region, axis and threshold, left + right = parent."""
    policy, batch, grad = _lqr_case(d, key)
    p = policy.params_per_region
    rng = _rng(2, d, key)
    visited_regions = 0
    for region in range(policy.n_regions):
        in_region = region_steps(batch, region)
        visited_regions += bool(in_region.any())
        block = _block(region, p)
        parent = grad.per_trajectory[:, block]
        for axis in range(d):
            thr = _thresholds_for(batch, in_region, axis, rng)
            left, right = candidate_gradients(batch.states[:, :-1, axis], in_region, grad.step_terms[:, :, block], thr)
            assert left.shape == right.shape == (len(thr), batch.n, p)
            _assert_rel(left + right, np.broadcast_to(parent, left.shape), scale=np.max(np.abs(parent), initial=0.0))
            # Thresholds below every value put everything right; above every value, left.
            below = thr < batch.states[:, :-1, axis].min()
            above = thr >= batch.states[:, :-1, axis].max()
            assert np.all(left[below] == 0.0) and np.all(right[above] == 0.0)
    assert visited_regions >= 2  # the partition is really piecewise on these samples


@pytest.mark.parametrize("d", [1, 3])
@pytest.mark.parametrize("key", range(2))
def test_lemma_3_1_eq4_matches_post_split_estimator(d, key):
    """Eq. 4 with no baseline: splitting the policy (parameters replicated), re-locating the same
    states and re-estimating gives, for the two children, exactly the search's left/right."""
    policy, batch, grad = _lqr_case(d, key, baseline="none")
    p = policy.params_per_region
    rng = _rng(3, d, key)
    checked = 0
    for region in range(policy.n_regions):
        in_region = region_steps(batch, region)
        low, high = policy.partition.boxes()
        for axis in range(d):
            x_in = batch.states[:, :-1, axis][in_region]
            if len(x_in) == 0:
                continue
            # Visited values strictly inside the box, not the largest (so both children get steps).
            inner = x_in[(x_in > low[region, axis]) & (x_in < high[region, axis]) & (x_in < x_in.max())]
            if len(inner) == 0:
                continue
            for c in rng.choice(inner, size=min(2, len(inner)), replace=False):
                new_policy = policy.split(region, axis, float(c))
                new_regions = new_policy.partition.locate(batch.states[:, :-1])
                new_scores = new_policy.step_scores(batch.states[:, :-1], batch.actions, new_regions)
                new_grad = estimate_gradient(new_scores, batch.rewards, batch.alive, GAMMA, "gpomdp", "none")
                left, right = candidate_gradients(
                    batch.states[:, :-1, axis], in_region, grad.step_terms[:, :, _block(region, p)], np.array([c])
                )
                scale = np.max(np.abs(grad.per_trajectory[:, _block(region, p)]))
                _assert_rel(new_grad.per_trajectory[:, _block(region, p)], left[0], scale=scale)
                _assert_rel(new_grad.per_trajectory[:, _block(new_policy.n_regions - 1, p)], right[0], scale=scale)
                # Both children are non-trivial, and the other regions' blocks are unchanged.
                assert np.any(left[0] != 0.0) and np.any(right[0] != 0.0)
                for other in range(policy.n_regions):
                    if other != region:
                        _assert_rel(new_grad.per_trajectory[:, _block(other, p)], grad.per_trajectory[:, _block(other, p)])
                checked += 1
    assert checked >= 2


# ---------------------------------------------------------------------------------------------
# Vectorised search versus naive loops
# ---------------------------------------------------------------------------------------------


def _random_batch(n, h, ds, da, m, key, ties=False):
    """A random Batch with holes in alive and random regions, and random step terms whose
    per-step sign depends on s[0] (so that left and right gradients tend to oppose)."""
    rng = _rng(4, key)
    states = rng.standard_normal((n, h + 1, ds))
    if ties:
        states = np.round(states * 2.0) / 2.0
    lengths = rng.integers(1, h + 1, size=n)
    alive = np.arange(h)[None, :] < lengths[:, None]
    regions = rng.integers(0, m, size=(n, h))
    rewards = np.where(alive, rng.standard_normal((n, h)), 0.0)
    actions = rng.standard_normal((n, h, da))
    batch = Batch(states, actions, rewards, alive, regions)
    direction = rng.standard_normal(m * da)
    sign = np.where(states[:, :-1, :1] <= 0.1, 1.0, -1.0)  # 0.1: rounded ties at 0 go left
    phi = sign * direction + 0.5 * rng.standard_normal((n, h, m * da))
    return batch, phi


def _compare_with_naive(batch, grad, region, p, axis, steps, alpha, min_angles, zero_rule="exact"):
    """The vectorised search against loops; with zero_rule rounding-bound, the bound must not
    swallow any genuinely non-zero side (the naive selection uses exact zeros)."""
    phi = grad.step_terms
    in_region = region_steps(batch, region)
    block = _block(region, p)
    thr = batch.states[steps[:, 0], steps[:, 1], axis]
    left, right = candidate_gradients(batch.states[:, :-1, axis], in_region, phi[:, :, block], thr)
    nl, nr = naive_candidate_gradients(batch.states[:, :-1, axis], in_region, phi[:, :, block], thr)
    scale = np.max(np.abs(nl + nr), initial=0.0)
    _assert_rel(left, nl, scale=scale)
    _assert_rel(right, nr, scale=scale)
    result = evaluate_candidates(batch, grad, region, p, axis, steps, _settings(alpha, min_angles, zero_rule))
    valid, chosen = naive_selection(nl, nr, alpha, min_angles)
    np.testing.assert_array_equal(result.test.valid, valid)
    assert result.chosen == chosen
    return int(valid.sum())


@pytest.mark.parametrize("ds,da", [(1, 1), (4, 3)])
@pytest.mark.parametrize("ties", [False, True])
def test_vectorised_search_equals_naive_on_random_data(ds, da, ties):
    n, h, m = 30, 8, 2
    batch, phi = _random_batch(n, h, ds, da, m, key=10 * ds + ties, ties=ties)
    rng = _rng(5, ds, ties)
    n_valid = 0
    for region in range(m):
        in_region = region_steps(batch, region)
        for axis in range(ds):
            steps = sample_candidates(in_region, GAMMA, 25, rng)
            n_valid += _compare_with_naive(batch, _terms(phi), region, da, axis, steps, alpha=0.3, min_angles=5)
    assert n_valid > 0, "no valid candidate: the comparison of selections is vacuous"


@pytest.mark.parametrize("d", [1, 4])
def test_vectorised_search_equals_naive_on_lqr(d):
    # theta = 0 in one region of a coarse partition: the linear optimum a = -k s wants opposite
    # actions on the two sides of 0, so valid candidates exist.
    rng = _rng(6, d)
    env = LQR(state_dim=d)
    part = Partition.whole_space(d)
    if d > 1:
        part = part.split(0, 1, 2.0)
    theta = np.zeros((part.n_regions, d))
    policy = PiecewisePolicy(part, theta, GaussianMean(d, SIGMA))
    batch = rollout(env, policy, N_LQR, H_LQR, rng)
    scores = policy.step_scores(batch.states[:, :-1], batch.actions, batch.regions)
    grad = estimate_gradient(scores, batch.rewards, batch.alive, GAMMA)
    n_valid = 0
    for region in range(policy.n_regions):
        in_region = region_steps(batch, region)
        for axis in range(d):
            steps = sample_candidates(in_region, GAMMA, 20, rng)
            n_valid += _compare_with_naive(batch, grad, region, d, axis, steps, alpha=0.3, min_angles=10,
                                           zero_rule="rounding-bound")
    assert n_valid > 0, "no valid candidate: the comparison of selections is vacuous"


# ---------------------------------------------------------------------------------------------
# Candidate sampling
# ---------------------------------------------------------------------------------------------


def _holey_batch(n=40, h=10, key=0):
    rng = _rng(7, key)
    lengths = rng.integers(0, h + 1, size=n)
    alive = np.arange(h)[None, :] < lengths[:, None]
    regions = rng.integers(0, 3, size=(n, h))
    regions[:, 4] = 0  # time index 4 never in region 1 (a hole in t)
    states = rng.standard_normal((n, h + 1, 2))
    return Batch(states, np.zeros((n, h, 2)), np.zeros((n, h)), alive, regions)


@pytest.mark.parametrize("gamma", [0.9, 1.0])
def test_sample_candidates_support_and_frequencies(gamma):
    batch = _holey_batch()
    in_region = region_steps(batch, 1)
    assert in_region.sum() > 50 and (~batch.alive & (batch.regions == 1)).any()
    k = 200_000
    steps = sample_candidates(in_region, gamma, k, _rng(8, int(gamma * 10)))
    assert steps.shape == (k, 2) and steps.dtype == np.int64
    # Only alive in-region steps are ever drawn.
    assert np.all(in_region[steps[:, 0], steps[:, 1]])
    assert np.all(batch.alive[steps[:, 0], steps[:, 1]])
    assert np.all(batch.regions[steps[:, 0], steps[:, 1]] == 1)
    # Time index t has probability n_t gamma^t / sum_t n_t gamma^t.
    h = in_region.shape[1]
    n_t = in_region.sum(axis=0)
    w = n_t * gamma ** np.arange(h)
    p_t = w / w.sum()
    counts = np.bincount(steps[:, 1], minlength=h)
    tol = 4.0 * np.sqrt(k * p_t * (1 - p_t))
    assert np.all(np.abs(counts - k * p_t) <= tol), (counts, k * p_t, tol)
    assert counts[4] == 0 and np.all(counts[n_t == 0] == 0)
    # Within a time index, the steps are equally likely (5 sigma per cell).
    cell = np.zeros(in_region.shape)
    np.add.at(cell, (steps[:, 0], steps[:, 1]), 1)
    p_cell = in_region * (gamma ** np.arange(h)) / w.sum()
    assert np.all(np.abs(cell - k * p_cell) <= 5.0 * np.sqrt(k * p_cell * (1 - p_cell)) + 1e-9)


def test_sample_candidates_gamma_one_is_uniform_over_steps():
    batch = _holey_batch(key=1)
    in_region = region_steps(batch, 2)
    k = 200_000
    steps = sample_candidates(in_region, 1.0, k, _rng(9))
    n_t = in_region.sum(axis=0)
    p_t = n_t / n_t.sum()
    counts = np.bincount(steps[:, 1], minlength=in_region.shape[1])
    assert np.all(np.abs(counts - k * p_t) <= 4.0 * np.sqrt(k * p_t * (1 - p_t)))


def test_empty_region_gives_no_candidates_and_no_choice():
    batch = _holey_batch(key=2)
    region = 2
    regions = np.where(batch.regions == region, 0, batch.regions)  # region 2 never visited
    batch = Batch(batch.states, batch.actions, batch.rewards, batch.alive, regions)
    in_region = region_steps(batch, region)
    assert not in_region.any()
    steps = sample_candidates(in_region, GAMMA, 50, _rng(10))
    assert steps.shape == (0, 2)
    p = 2
    phi = _rng(11).standard_normal((batch.n, batch.horizon, 3 * p))
    result = evaluate_candidates(batch, _terms(phi), region, p, 0, steps, _settings(0.3, 2, "exact"))
    assert result.chosen == -1 and not result.found and np.isnan(result.threshold)
    assert result.thresholds.shape == (0,) and result.candidate_steps.shape == (0, 2)
    assert result.norm_left.shape == (0,) and result.norm_right.shape == (0,)
    for field in ("n_angles", "resultant_length", "rayleigh_statistic", "rayleigh_p", "mean_angle",
                  "ci_low", "ci_high", "valid"):
        assert getattr(result.test, field).shape == (0,), field
    assert result.grad_left.shape == (0,) and result.grad_right.shape == (0,)
    assert result.chosen_angles.shape == (batch.n,) and np.all(np.isnan(result.chosen_angles))


def test_region_of_dead_steps_only_is_empty():
    """Steps after termination that a policy still 'located' in a region do not count."""
    batch = _holey_batch(key=3)
    regions = batch.regions.copy()
    regions[batch.alive & (regions == 1)] = 0  # region 1 appears only at dead steps
    assert (regions == 1).any()
    batch = Batch(batch.states, batch.actions, batch.rewards, batch.alive, regions)
    assert sample_candidates(region_steps(batch, 1), GAMMA, 10, _rng(12)).shape == (0, 2)


# ---------------------------------------------------------------------------------------------
# Region variances and the result fields
# ---------------------------------------------------------------------------------------------


def test_region_variances_is_sum_of_component_variances():
    rng = _rng(13)
    n, m, p = 17, 4, 3
    per_traj = rng.standard_normal((n, m * p)) * rng.uniform(0.1, 10.0, size=m * p)
    got = region_variances(per_traj, m, p)
    assert got.shape == (m,)
    expected = np.zeros(m)
    for region in range(m):
        for comp in range(p):
            col = per_traj[:, region * p + comp]
            mean = sum(col) / n
            expected[region] += sum((x - mean) ** 2 for x in col) / (n - 1)
    _assert_rel(got, expected)


@pytest.mark.parametrize("d", [1, 3])
def test_evaluate_candidates_fields(d):
    rng = _rng(14, d)
    env = LQR(state_dim=d)
    policy = PiecewisePolicy(Partition.whole_space(d), np.zeros((1, d)), GaussianMean(d, SIGMA))
    batch = rollout(env, policy, N_LQR, H_LQR, rng)
    scores = policy.step_scores(batch.states[:, :-1], batch.actions, batch.regions)
    grad = estimate_gradient(scores, batch.rewards, batch.alive, GAMMA)
    found = 0
    for axis in range(d):
        steps = sample_candidates(region_steps(batch, 0), GAMMA, 30, rng)
        result = evaluate_candidates(batch, grad, 0, d, axis, steps, _settings(0.3, 10))
        assert result.region == 0 and result.axis == axis
        np.testing.assert_array_equal(result.candidate_steps, steps)
        expected_thr = np.array([batch.states[i, t, axis] for i, t in steps])
        np.testing.assert_array_equal(result.thresholds, expected_thr)
        k = len(steps)
        assert result.norm_left.shape == result.norm_right.shape == result.test.valid.shape == (k,)
        assert result.chosen_angles.shape == (batch.n,)
        if not result.found:
            assert np.all(np.isnan(result.chosen_angles))
            continue
        found += 1
        assert result.test.valid[result.chosen]
        assert result.threshold == result.thresholds[result.chosen]
        block = grad.mean[_block(0, d)]
        scale = np.linalg.norm(block) + np.linalg.norm(result.grad_left) + np.linalg.norm(result.grad_right)
        _assert_rel(result.grad_left + result.grad_right, block, scale=scale)
        assert result.norm_left[result.chosen] == pytest.approx(np.linalg.norm(result.grad_left), rel=1e-14)
        # chosen_angles are the per-trajectory angles of the chosen candidate.
        left, right = candidate_gradients(
            batch.states[:, :-1, axis], region_steps(batch, 0), grad.step_terms[:, :, _block(0, d)],
            result.thresholds[result.chosen : result.chosen + 1],
        )
        np.testing.assert_allclose(result.chosen_angles, angles_between(left, right)[0], rtol=0, atol=1e-12)
        assert np.sum(~np.isnan(result.chosen_angles)) == result.test.n_angles[result.chosen]
    assert found > 0, "no candidate chosen: the field checks are vacuous"


@pytest.mark.parametrize("d", [1, 3])
def test_lemma_3_1_with_episodes_that_end_early(d):
    """Early termination: dead steps hold garbage; left + right still equals the parent exactly."""
    rng = _rng(9, d)
    n, h = 48, 10
    part = _random_partition(d, 3, rng)
    theta = rng.standard_normal((part.n_regions, d))
    policy = PiecewisePolicy(part, theta, GaussianMean(d, 0.5))
    states = rng.standard_normal((n, h + 1, d)) * 2.0
    lengths = rng.integers(1, h + 1, size=n)
    alive = np.arange(h)[None, :] < lengths[:, None]
    actions = rng.standard_normal((n, h, d))
    rewards = np.where(alive, -rng.random((n, h)), 1e30)  # garbage where dead
    regions = part.locate(states[:, :-1])
    batch = Batch(states, actions, np.where(alive, rewards, 0.0), alive, regions)
    scores = policy.step_scores(states[:, :-1], actions, regions)
    scores[~alive] = 1e30  # estimate_gradient must ignore dead steps entirely
    grad = estimate_gradient(scores, rewards, alive, 0.9)
    assert np.isfinite(grad.per_trajectory).all()
    for region in range(part.n_regions):
        block = _block(region, d)
        for axis in range(d):
            thresholds = np.concatenate([states[:, :-1, axis][alive], rng.uniform(-3, 3, 5)])
            left, right = candidate_gradients(states[:, :-1, axis], region_steps(batch, region),
                                              grad.step_terms[:, :, block], thresholds)
            _assert_rel(left + right, np.broadcast_to(grad.per_trajectory[:, block], left.shape))
