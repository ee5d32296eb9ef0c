"""Issue 11, part 1: a side gradient that is zero in exact arithmetic is treated as zero.

The exact references here use `fractions.Fraction` on the very float64 inputs the code sees
(scores, discounted rewards w = fl(r gamma^t), states): baselines, rewards-to-go, per-step
terms and side sums are all computed exactly, with plain Python loops, never with this
project's helpers. Checked:

* the centred baseline makes equal rewards cancel exactly (b = w bit for bit), where the plain
  weighted mean of records before issue 11 leaves a residue;
* on Minigolf-like batches (constant -1 rewards) and on real Minigolf rollouts, every side
  gradient that is exactly zero is excluded from the angle test, and every exactly non-zero
  one is kept, while the legacy convention counts spurious angles;
* the rounding bound catches a cancellation the source fix cannot (scores 3, -1, -1, -1 at
  steps with the same reward-to-go) and keeps a tiny but genuinely non-zero gradient;
* the bound really bounds the float64 error (random batches, both estimators and forms);
* older records carry the legacy convention, re-check exactly under it, and say so.
"""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

import replay
from gaps.envs import Minigolf
from gaps.gpomdp import estimate_gradient
from gaps.partition import Partition
from gaps.policies import GaussianMean, PiecewisePolicy
from gaps.rollout import Batch, rollout
from gaps.split_search import candidate_gradients, evaluate_thresholds, region_steps
from gaps.split_test import SplitTestSettings, chi2_1_upper, legacy_settings, rounding_gamma, zero_sides

REPO = Path(__file__).resolve().parent.parent
LEGACY_LQR = REPO / "tests" / "data" / "legacy-lqr1d-gaps.mcap"  # written by the code before issue 11
LEGACY_MINIGOLF = REPO / "tests" / "data" / "legacy-minigolf-gaps.mcap"
CURRENT = SplitTestSettings(0.05, 50, 2)  # rounding-bound rule, centred baseline
LEGACY = replace(CURRENT, zero_rule="exact", baseline_form="weighted-mean")


def _rng(*key: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([16180, *key]))


# --------------------------------------------------------------------------------------------
# Exact reference (Fractions, loops; GPOMDP with the optimal baseline of eq. 39)
# --------------------------------------------------------------------------------------------


def exact_step_terms(scores, w, alive):
    """phi_{i,t,h} = s_{i,t,h} sum_{j >= t} (w_{i,j} - b_{j,h}), all in exact arithmetic."""
    n, h, d = scores.shape
    s = [[[Fraction(float(scores[i, t, k])) if alive[i, t] else Fraction(0) for k in range(d)] for t in range(h)]
         for i in range(n)]
    ww = [[Fraction(float(w[i, t])) if alive[i, t] else Fraction(0) for t in range(h)] for i in range(n)]
    c2 = [[[Fraction(0)] * d for _ in range(h)] for _ in range(n)]
    for i in range(n):
        for k in range(d):
            c = Fraction(0)
            for t in range(h):
                c += s[i][t][k]
                c2[i][t][k] = c * c if alive[i, t] else Fraction(0)
    b = [[Fraction(0)] * d for _ in range(h)]
    for t in range(h):
        for k in range(d):
            den = sum(c2[i][t][k] for i in range(n))
            if den > 0:
                b[t][k] = sum(c2[i][t][k] * ww[i][t] for i in range(n)) / den
    phi = [[[Fraction(0)] * d for _ in range(h)] for _ in range(n)]
    for i in range(n):
        for k in range(d):
            to_go = Fraction(0)
            for t in reversed(range(h)):
                if alive[i, t]:
                    to_go += ww[i][t] - b[t][k]
                phi[i][t][k] = s[i][t][k] * to_go
    return phi, b


def exact_sides(phi, coordinate, in_region, threshold):
    """Exact left / right sums per trajectory: lists of (N) lists of P Fractions."""
    n, h = in_region.shape
    d = len(phi[0][0])
    left = [[Fraction(0)] * d for _ in range(n)]
    right = [[Fraction(0)] * d for _ in range(n)]
    for i in range(n):
        for t in range(h):
            if in_region[i, t]:
                side = left if coordinate[i, t] <= threshold else right
                side[i] = [a + b for a, b in zip(side[i], phi[i][t])]
    return left, right


def _is_zero(vec) -> bool:
    return all(v == 0 for v in vec)


def _discounted(batch: Batch, gamma: float) -> np.ndarray:
    """w as the code forms it (the float64 inputs of the exact reference)."""
    return np.where(batch.alive, batch.rewards, 0.0) * gamma ** np.arange(batch.horizon)


def _one_region(theta: float) -> PiecewisePolicy:
    return PiecewisePolicy(Partition.whole_space(1), np.array([[theta]]), GaussianMean(1, 0.3))


def _minigolf_like_batch(key: int) -> tuple[Batch, np.ndarray]:
    """1-D, distance shrinking every step, reward -1 per step; three balls end in the hole at
    steps 2, 3, 4 (reward 0 there, then dead), the others are still rolling at H. After step 4
    every weighted trajectory has the same reward, so every side made only of later steps is
    exactly zero."""
    rng = _rng(1, key)
    n, h = 10, 12
    x0 = rng.uniform(10.0, 20.0, n)
    speed = rng.uniform(0.5, 1.5, n)
    states = (x0[:, None] - speed[:, None] * np.arange(h + 1))[..., None]
    alive = np.ones((n, h), dtype=bool)
    rewards = -np.ones((n, h))
    for i, end in enumerate((2, 3, 4)):
        alive[i, end + 1:] = False
        rewards[i, end] = 0.0
        rewards[i, end + 1:] = 0.0
    actions = rng.normal(0.0, 0.3, (n, h, 1))
    batch = Batch(states, actions, rewards, alive, np.zeros((n, h), dtype=np.int64))
    scores = _one_region(0.0).step_scores(states[:, :-1], actions, batch.regions)
    return batch, scores


def _check_against_exact(batch, scores, gamma, thresholds):
    """Per candidate: the exact count of trajectories with both sides non-zero, against the
    current and the legacy convention. Returns (#exact-zero sides, #legacy spurious angles)."""
    w = _discounted(batch, gamma)
    phi, _ = exact_step_terms(scores, w, batch.alive)
    in_region = region_steps(batch, 0)
    coordinate = batch.states[:, :-1, 0]
    current = estimate_gradient(scores, batch.rewards, batch.alive, gamma)
    legacy = estimate_gradient(scores, batch.rewards, batch.alive, gamma, baseline_form="weighted-mean")
    new = evaluate_thresholds(batch, current, 0, 1, 0, thresholds, CURRENT)
    old = evaluate_thresholds(batch, legacy, 0, 1, 0, thresholds, LEGACY)
    left_f, right_f = candidate_gradients(coordinate, in_region, current.step_terms, thresholds)
    zero_sides_seen, spurious = 0, 0
    for k, c in enumerate(thresholds):
        left, right = exact_sides(phi, coordinate, in_region, c)
        usable = [not _is_zero(l) and not _is_zero(r) for l, r in zip(left, right)]
        assert new.test.n_angles[k] == sum(usable), f"candidate {k}"
        spurious += int(old.test.n_angles[k]) - sum(usable)
        for i in range(batch.n):
            for side, got in ((left[i], left_f[k, i]), (right[i], right_f[k, i])):
                if _is_zero(side):
                    zero_sides_seen += 1
                    assert np.all(got == 0.0), "the centred baseline leaves exactly zero sides exactly zero"
    return zero_sides_seen, spurious


# --------------------------------------------------------------------------------------------
# Source fix: the centred baseline
# --------------------------------------------------------------------------------------------


def test_centred_baseline_equals_a_common_reward_exactly():
    batch, scores = _minigolf_like_batch(0)
    gamma = 0.995
    w = _discounted(batch, gamma)
    current = estimate_gradient(scores, batch.rewards, batch.alive, gamma)
    legacy = estimate_gradient(scores, batch.rewards, batch.alive, gamma, baseline_form="weighted-mean")
    common = np.arange(5, batch.horizon)  # steps where every alive trajectory has reward -1
    assert np.all(current.baseline[common, 0] == w[-1, common])
    assert np.all(current.per_trajectory[3:, 0] != 0.0)  # not vacuous: the early steps do count
    # The plain quotient does not reproduce the common reward at every such step.
    assert np.any(legacy.baseline[common, 0] != w[-1, common])
    # Both forms are the same weighted mean up to rounding.
    np.testing.assert_allclose(current.baseline, legacy.baseline, rtol=1e-14, atol=0)
    _, exact_b = exact_step_terms(scores, w, batch.alive)
    np.testing.assert_allclose(current.baseline[:, 0], [float(b[0]) for b in exact_b], rtol=1e-14, atol=0)


@pytest.mark.parametrize("key", range(3))
def test_minigolf_like_batch_exact_zeros_excluded(key):
    batch, scores = _minigolf_like_batch(key)
    x = batch.states[:, :-1, 0][batch.alive]
    thresholds = np.quantile(x, np.linspace(0.05, 0.95, 12))
    zero, spurious = _check_against_exact(batch, scores, 0.995, thresholds)
    assert zero > 0, "no exactly zero side: the check is vacuous"
    assert spurious > 0, "the legacy convention should count angles of exactly zero gradients here"


def test_real_minigolf_rollouts_exact_zeros_excluded():
    """Minigolf as it runs: constant putts of 1; balls that start far are still rolling at H."""
    env = Minigolf()
    batch = rollout(env, _one_region(1.0), 24, 14, _rng(4))
    assert (~batch.alive).any() and batch.alive[:, -1].any()
    scores = _one_region(1.0).step_scores(batch.states[:, :-1], batch.actions, batch.regions)
    x = batch.states[:, :-1, 0][batch.alive]
    thresholds = np.quantile(x, np.linspace(0.02, 0.6, 10))
    zero, spurious = _check_against_exact(batch, scores, 0.995, thresholds)
    assert zero > 0 and spurious > 0


# --------------------------------------------------------------------------------------------
# The rounding bound
# --------------------------------------------------------------------------------------------


def _cancellation_batch(last_score: float, key: int):
    """Trajectory 0 visits the left side at steps 0-3 with scores 3, -1, -1, last_score; every
    trajectory has reward -1 at steps 0-2, so the reward-to-go is the same at steps 0-3 and the
    exact left gradient is (3 - 1 - 1 + last_score) G. The later rewards differ (G != 0)."""
    rng = _rng(3, key)
    n, h = 8, 8
    rewards = np.concatenate([-np.ones((n, 3)), -rng.uniform(0.0, 3.0, (n, h - 3))], axis=1)
    alive = np.ones((n, h), dtype=bool)
    states = rng.uniform(1.0, 5.0, (n, h + 1, 1))
    states[0, :4, 0] = [-1.0, -0.9, -0.8, -0.7]  # trajectory 0: steps 0-3 left of 0, in this order
    scores = rng.standard_normal((n, h, 1))
    scores[0, :4, 0] = [3.0, -1.0, -1.0, last_score]
    batch = Batch(states, np.zeros((n, h, 1)), rewards, alive, np.zeros((n, h), dtype=np.int64))
    return batch, scores


def _left_of_zero(batch, scores, gamma=0.9):
    grad = estimate_gradient(scores, batch.rewards, batch.alive, gamma)
    terms = np.concatenate([grad.step_terms, grad.rounding_scale], axis=-1)
    left, _ = candidate_gradients(batch.states[:, :-1, 0], region_steps(batch, 0), terms, np.array([0.0]))
    phi, _ = exact_step_terms(scores, _discounted(batch, gamma), batch.alive)
    exact_left, _ = exact_sides(phi, batch.states[:, :-1, 0], region_steps(batch, 0), 0.0)
    return left[0, 0, 0], left[0, 0, 1], exact_left[0][0]


def test_rounding_bound_catches_a_cancellation_the_source_fix_cannot():
    found = 0
    for key in range(40):
        batch, scores = _cancellation_batch(-1.0, key)
        g, scale, exact = _left_of_zero(batch, scores)
        assert exact == 0
        if g == 0.0:
            continue  # this draw's rounding happened to cancel too
        found += 1
        assert abs(g) <= rounding_gamma(batch.n, batch.horizon) * scale
        assert zero_sides(np.array([g]), np.array([scale]), "rounding-bound", batch.n, batch.horizon)
        assert not zero_sides(np.array([g]), None, "exact", batch.n, batch.horizon)
    assert found >= 5, "float64 cancelled exactly in (almost) every draw: the check is vacuous"


def test_tiny_genuine_gradient_is_kept():
    batch, scores = _cancellation_batch(-1.0 + 2.0**-30, 0)
    g, scale, exact = _left_of_zero(batch, scores)
    assert exact != 0
    assert float(exact) == pytest.approx(g, rel=1e-6)
    bound = rounding_gamma(batch.n, batch.horizon) * scale
    assert bound < abs(g) / 100  # well above the bound
    assert not zero_sides(np.array([g]), np.array([scale]), "rounding-bound", batch.n, batch.horizon)


@pytest.mark.parametrize("form", ["centred", "weighted-mean"])
@pytest.mark.parametrize("key", range(3))
def test_rounding_scale_bounds_the_float_error(form, key):
    """|float side sum - exact side sum| <= gamma_n * summed scale, for every candidate, side,
    trajectory and component, on random batches with early ends and wildly scaled rewards."""
    rng = _rng(4, key)
    n, h, d = 9, 7, 2
    states = rng.standard_normal((n, h + 1, 1))
    alive = np.arange(h)[None, :] < rng.integers(1, h + 1, n)[:, None]
    rewards = np.where(alive, rng.standard_normal((n, h)) * 10.0 ** rng.uniform(-3, 3, (n, h)), 0.0)
    scores = rng.standard_normal((n, h, d)) * 10.0 ** rng.uniform(-2, 2, (n, h, d))
    batch = Batch(states, np.zeros((n, h, d)), rewards, alive, np.zeros((n, h), dtype=np.int64))
    gamma = 0.95
    grad = estimate_gradient(scores, rewards, alive, gamma, baseline_form=form)
    terms = np.concatenate([grad.step_terms, grad.rounding_scale], axis=-1)
    thresholds = np.quantile(states[:, :-1, 0], [0.1, 0.3, 0.5, 0.7, 0.9])
    left, right = candidate_gradients(states[:, :-1, 0], region_steps(batch, 0), terms, thresholds)
    phi, _ = exact_step_terms(scores, _discounted(batch, gamma), alive)
    g = rounding_gamma(n, h)
    worst = 0.0
    for k, c in enumerate(thresholds):
        sides = exact_sides(phi, states[:, :-1, 0], region_steps(batch, 0), c)
        for got, exact in zip((left[k], right[k]), sides):
            for i in range(n):
                for j in range(d):
                    err = abs(Fraction(float(got[i, j])) - exact[i][j])
                    assert err <= Fraction(g * float(got[i, d + j])), (k, i, j)
                    if got[i, d + j] > 0:
                        worst = max(worst, float(err) / float(got[i, d + j]))
    assert 0 < worst < g  # rounding does happen, and stays within the bound


# --------------------------------------------------------------------------------------------
# Settings, records, re-check
# --------------------------------------------------------------------------------------------


def test_chi2_quantile_is_scipy_stats_bit_for_bit_without_importing_it():
    alphas = np.concatenate([[0.05, 0.01, 0.1, 0.005, 0.2, 0.5], _rng(5).uniform(1e-6, 0.99, 500)])
    for a in alphas:
        assert chi2_1_upper(float(a)) == float(stats.chi2.ppf(1.0 - a, df=1)), a
    code = "import sys, gaps.train, gaps.split_test; print('scipy.stats' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"


def test_older_settings_decode_as_the_legacy_convention():
    old = {"alpha": 0.05, "candidates": 50, "min_angles": 10, "rayleigh_df": 2, "ci_chi2_df": 1,
           "ci_small_r_limit": 2 / 3, "excluded": "trajectories with an exactly zero left or right gradient",
           "ci_fold": "x", "candidate_sampling": "y", "left_side": "z"}
    s = SplitTestSettings(**legacy_settings(old))
    assert s.zero_rule == "exact" and s.baseline_form == "weighted-mean" and s.legacy
    assert "before issue 11" in s.convention
    new = json.loads(json.dumps(CURRENT.__dict__))
    assert SplitTestSettings(**legacy_settings(new)) == CURRENT and not CURRENT.legacy


def test_new_records_carry_the_current_convention(tmp_path):
    run = replay.open(REPO / "recordings" / "sample-lqr1d-gaps.mcap")
    assert run.started.split_test.zero_rule == "rounding-bound"
    assert run.started.split_test.baseline_form == "centred"
    report = replay.recheck(run)
    assert report.ok and "before issue 11" not in report.convention


@pytest.mark.parametrize("path", [LEGACY_LQR, LEGACY_MINIGOLF])
def test_older_records_recheck_exactly_under_their_convention(path):
    run = replay.open(path)
    assert run.started.split_test.legacy
    report = replay.recheck(run)
    assert report.ok, report.differences[:5]
    assert report.searches > 0 and "before issue 11" in report.convention


def test_the_legacy_convention_matters_on_the_minigolf_record():
    """Non-vacuous: re-running the old Minigolf record's searches under the current convention
    changes the number of usable angles of some candidates (spurious angles disappear)."""
    run = replay.open(LEGACY_MINIGOLF)
    changed = 0
    p = run.started.params_per_region
    for s in run.searches:
        redone = run.recompute(s.iteration)
        b = redone.iteration.batch
        scores = redone.policy.step_scores(b.states[:, :-1], b.actions, b.regions)
        grad = estimate_gradient(scores, b.rewards, b.alive, run.config.gamma)
        steps = s.result.candidate_steps
        res = evaluate_thresholds(b, grad, s.result.region, p, s.result.axis, s.result.thresholds,
                                  replace(s.settings, zero_rule="rounding-bound", baseline_form="centred"), steps)
        assert np.all(res.test.n_angles <= s.result.test.n_angles)
        changed += int((res.test.n_angles != s.result.test.n_angles).sum())
    assert changed > 0
