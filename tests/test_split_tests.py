"""Issue 11, part 4: the inner-product test, the angle test's p-value, Holm / BH, and the wiring
(training, record, recheck, what-if).

References are written here with loops (the U-statistic over all ordered pairs i != j, the
jackknife by recomputing U without each trajectory, Holm and Benjamini-Hochberg by their
textbook step-down / step-up rules), never with the module's vectorised formulas.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import record_run

import replay
from gaps import Config
from gaps.events import SplitSearched
from gaps.split_test import (
    SplitTestSettings,
    adjust_p_values,
    angle_test,
    angles_between,
    inner_product_test,
    split_test,
)


def _rng(*key: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([14142, *key]))


def _pairs(rng, k, n, p, mu_l, mu_r, rho):
    """k samples of n (g_l, g_r) pairs: g_r correlated with g_l, as on one trajectory."""
    z1, z2 = rng.standard_normal((k, n, p)), rng.standard_normal((k, n, p))
    return mu_l + z1, mu_r + rho * z1 + math.sqrt(1 - rho**2) * z2


def _none(k, n):
    return np.zeros((k, n), dtype=bool)


# --------------------------------------------------------------------------------------------
# The U-statistic and its jackknife variance
# --------------------------------------------------------------------------------------------


def _naive_u(left, right):
    n = len(left)
    total = 0.0
    for i in range(n):
        for j in range(n):
            if i != j:
                total += float(left[i] @ right[j])
    return total / (n * (n - 1))


def test_u_statistic_and_jackknife_match_loops():
    rng = _rng(1)
    k, n, p = 4, 12, 3
    left, right = rng.standard_normal((k, n, p)), rng.standard_normal((k, n, p))
    zero_l = rng.random((k, n)) < 0.2
    zero_r = rng.random((k, n)) < 0.2
    t = inner_product_test(left, right, zero_l, zero_r)
    for c in range(k):
        lc = np.where(zero_l[c, :, None], 0.0, left[c])
        rc = np.where(zero_r[c, :, None], 0.0, right[c])
        u = _naive_u(lc, rc)
        assert t.statistic[c] == pytest.approx(u, rel=1e-12, abs=1e-14)
        loo = [_naive_u(np.delete(lc, i, 0), np.delete(rc, i, 0)) for i in range(n)]
        var = (n - 1) / n * sum((x - np.mean(loo)) ** 2 for x in loo)
        assert t.stderr[c] == pytest.approx(math.sqrt(var), rel=1e-10)
        assert t.p_value[c] == pytest.approx(0.5 * math.erfc(-u / math.sqrt(var) / math.sqrt(2)), rel=1e-10)
        assert t.n_left[c] == n - zero_l[c].sum() and t.n_right[c] == n - zero_r[c].sum()


def test_u_statistic_is_unbiased():
    """E U = <mu_l, mu_r> even though g_l and g_r of one trajectory are correlated (i != j)."""
    rng = _rng(2)
    mu_l, mu_r = np.array([1.0, -0.5]), np.array([-0.3, 0.8])
    left, right = _pairs(rng, 20000, 20, 2, mu_l, mu_r, rho=0.7)
    t = inner_product_test(left, right, _none(20000, 20), _none(20000, 20))
    se = t.statistic.std() / math.sqrt(len(t.statistic))
    assert abs(t.statistic.mean() - mu_l @ mu_r) < 4 * se
    # The plain product of means is biased by the within-trajectory correlation: the test's
    # reason for excluding i = j.
    plain = np.einsum("kp,kp->k", left.mean(1), right.mean(1))
    assert abs(plain.mean() - mu_l @ mu_r) > 10 * se


@pytest.mark.parametrize("p,mu_l,mu_r,rho", [
    (1, [1.0], [0.0], 0.0), (1, [1.0], [0.0], -0.8), (1, [0.5], [0.0], -0.5),
    (2, [1.0, 0.0], [0.0, 1.0], -0.5), (3, [1.0, 0.5, 0.0], [0.0, 0.0, 1.0], 0.0),
])
def test_inner_product_test_level_under_h0(p, mu_l, mu_r, rho):
    """Synthetic batches where H0 holds on its boundary (<mu_l, mu_r> = 0): the rejection rate
    is at most alpha plus Monte-Carlo error. (Measured worst case in docs/algorithm.md: positive
    within-trajectory correlation in 2-D pushes it to ~0.067 at n = 100; not among these.)"""
    k, n, alpha = 4000, 100, 0.05
    left, right = _pairs(_rng(3, p), k, n, p, np.array(mu_l), np.array(mu_r), rho)
    assert abs(np.dot(mu_l, mu_r)) == 0.0
    t = inner_product_test(left, right, _none(k, n), _none(k, n))
    rate = np.mean(t.p_value < alpha)
    assert rate <= alpha + 3 * math.sqrt(alpha * (1 - alpha) / k), rate


def test_inner_product_test_rejects_when_opposite_and_not_when_aligned():
    k, n = 2000, 100
    left, right = _pairs(_rng(4), k, n, 1, np.array([0.5]), np.array([-0.5]), rho=-0.5)
    assert np.mean(inner_product_test(left, right, _none(k, n), _none(k, n)).p_value < 0.05) > 0.95
    left, right = _pairs(_rng(5), k, n, 1, np.array([0.3]), np.array([0.3]), rho=-0.5)
    assert np.mean(inner_product_test(left, right, _none(k, n), _none(k, n)).p_value < 0.05) < 0.001


def test_all_zero_gradients_are_not_tested():
    z = np.zeros((2, 10, 2))
    t = inner_product_test(z, z, _none(2, 10), _none(2, 10))
    assert np.all(np.isnan(t.p_value)) and np.all(t.statistic == 0.0)


# --------------------------------------------------------------------------------------------
# The angle test's p-value
# --------------------------------------------------------------------------------------------


def test_angle_p_value_is_the_smallest_level_that_passes():
    """valid at level a  <=>  p < a, for random angle samples (both CI branches, 1-D samples
    of 0 and pi, equal angles) and many levels; only levels within 1e-9 of p may disagree."""
    rng = _rng(6)
    rows = []
    for _ in range(300):
        n = int(rng.integers(10, 120))
        kind = rng.integers(3)
        if kind == 0:
            a = np.abs(((rng.vonmises(rng.uniform(1.4, 3.1), rng.choice([1.0, 3.0, 10.0]), n) + np.pi) % (2 * np.pi)) - np.pi)
        elif kind == 1:
            a = np.where(rng.random(n) < rng.uniform(0.5, 0.9), np.pi, 0.0)
        else:
            a = np.full(n, rng.uniform(1.0, np.pi))
        rows.append(np.concatenate([a, np.full(120 - n, np.nan)]))
    angles = np.array(rows)
    p = angle_test(angles, 0.05, 1).p_value
    checked = 0
    for level in np.concatenate([[1e-6, 1e-3, 0.01, 0.05, 0.1, 0.3, 0.6, 0.9], rng.uniform(0, 1, 40)]):
        valid = angle_test(angles, float(level), 1).valid
        clear = np.abs(p - level) > 1e-9 * max(level, 1e-300)
        np.testing.assert_array_equal(valid[clear], (p < level)[clear])
        checked += int(valid[clear].sum())
    assert checked > 100  # the equivalence is checked on valid and invalid candidates


# --------------------------------------------------------------------------------------------
# Holm and Benjamini-Hochberg
# --------------------------------------------------------------------------------------------


def _holm_rejects(p, alpha):
    tested = [(v, i) for i, v in enumerate(p) if np.isfinite(v)]
    tested.sort()
    m, out = len(tested), np.zeros(len(p), dtype=bool)
    for j, (v, i) in enumerate(tested):
        if v >= alpha / (m - j):
            break
        out[i] = True
    return out


def _bh_rejects(p, alpha):
    tested = sorted((v, i) for i, v in enumerate(p) if np.isfinite(v))
    m, out, last = len(tested), np.zeros(len(p), dtype=bool), -1
    for j, (v, _) in enumerate(tested):
        if v < alpha * (j + 1) / m:
            last = j
    for j in range(last + 1):
        out[tested[j][1]] = True
    return out


@pytest.mark.parametrize("key", range(5))
def test_holm_and_bh_match_their_step_rules(key):
    rng = _rng(7, key)
    p = np.concatenate([rng.uniform(0, 0.02, 5), rng.uniform(0, 1, 40), [np.nan] * 5])
    rng.shuffle(p)
    for alpha in (0.01, 0.05, 0.2):
        np.testing.assert_array_equal(adjust_p_values(p, "holm") < alpha, _holm_rejects(p, alpha))
        np.testing.assert_array_equal(adjust_p_values(p, "bh") < alpha, _bh_rejects(p, alpha))
    assert np.all(np.isnan(adjust_p_values(p, "holm")[np.isnan(p)]))
    np.testing.assert_array_equal(adjust_p_values(p, "none"), p)
    finite = np.isfinite(p)
    assert np.all(adjust_p_values(p, "holm")[finite] >= adjust_p_values(p, "bh")[finite])
    assert np.all(adjust_p_values(p, "bh")[finite] >= p[finite])


def test_holm_controls_the_family_wise_error_on_null_candidates():
    """50 correlated null candidates per search (p-values from overlapping samples): with Holm
    at most alpha of the searches find any valid candidate; without it, far more do."""
    rng = _rng(8)
    searches, k, n, alpha = 1000, 50, 100, 0.05
    x = rng.standard_normal((searches, n))
    weights = rng.random((k, n)) < 0.5  # each candidate: a random half of the trajectories
    z = (x @ weights.T.astype(float)) / np.sqrt(weights.sum(1))
    p = 0.5 * np.vectorize(math.erfc)(-z / math.sqrt(2))  # one-sided, uniform under the null
    any_none = np.mean((p < alpha).any(axis=1))
    any_holm = np.mean([(adjust_p_values(row, "holm") < alpha).any() for row in p])
    any_bh = np.mean([(adjust_p_values(row, "bh") < alpha).any() for row in p])
    assert any_none > 0.3
    assert any_holm <= alpha + 3 * math.sqrt(alpha * (1 - alpha) / searches)
    assert any_bh <= alpha + 3 * math.sqrt(alpha * (1 - alpha) / searches)  # all null: FDR = FWER


# --------------------------------------------------------------------------------------------
# split_test: the decision
# --------------------------------------------------------------------------------------------


def test_split_test_decisions_per_setting():
    rng = _rng(9)
    k, n = 30, 100
    mu = np.linspace(-0.6, 0.6, k)[:, None, None]
    left, right = _pairs(rng, k, n, 1, mu, -mu, rho=-0.3)
    zero_l = rng.random((k, n)) < 0.1
    zero_r = rng.random((k, n)) < 0.1
    base = SplitTestSettings(0.05, k, 10)
    t, angles = split_test(left, right, zero_l, zero_r, base)
    a = angle_test(np.where(zero_l | zero_r, np.nan, angles_between(left, right)), 0.05, 10)
    np.testing.assert_array_equal(t.valid, a.valid)  # angles without correction: Appendix B exactly
    np.testing.assert_array_equal(np.isnan(angles), zero_l | zero_r)
    ip = inner_product_test(left, right, zero_l, zero_r)
    t_ip, _ = split_test(left, right, zero_l, zero_r, SplitTestSettings(0.05, k, 10, test="inner-product"))
    np.testing.assert_array_equal(t_ip.valid, ip.p_value < 0.05)
    np.testing.assert_array_equal(t_ip.p_adjusted, ip.p_value)
    t_holm, _ = split_test(left, right, zero_l, zero_r, SplitTestSettings(0.05, k, 10, test="inner-product",
                                                                          correction="holm"))
    np.testing.assert_array_equal(t_holm.valid, adjust_p_values(ip.p_value, "holm") < 0.05)
    assert t_holm.valid.sum() < t_ip.valid.sum() and t_holm.valid.any()
    t_ah, _ = split_test(left, right, zero_l, zero_r, SplitTestSettings(0.05, k, 10, correction="holm"))
    np.testing.assert_array_equal(t_ah.valid, adjust_p_values(np.where(a.n_angles >= 10, a.p_value, np.nan),
                                                              "holm") < 0.05)
    # Support: fewer than min_angles trajectories on a side -> not tested.
    few = np.ones((k, n), dtype=bool)
    few[:, :5] = False
    t_few, _ = split_test(left, right, few, _none(k, n), SplitTestSettings(0.05, k, 10, test="inner-product"))
    assert not t_few.valid.any() and np.all(np.isnan(t_few.p_adjusted))


# --------------------------------------------------------------------------------------------
# Training, record, recheck, what-if
# --------------------------------------------------------------------------------------------

IP_HOLM = Config(env="lqr1d", algo="gaps", iterations=150, batch=300, optimizer="adam", step_size=0.01, max_splits=4,
                 split_test="inner-product", split_correction="holm", seed=0, eval_episodes=200)


@pytest.fixture(scope="module")
def ip_record(tmp_path_factory):
    path = tmp_path_factory.mktemp("ip") / "ip.mcap"
    return path, record_run(IP_HOLM, path)


def test_inner_product_training_records_and_rechecks(ip_record):
    path, live = ip_record
    searches = live.of(SplitSearched)
    assert searches and any(s.result.found for s in searches)
    for s in searches:
        assert s.settings.test == "inner-product" and s.settings.correction == "holm"
        t = s.result.test
        np.testing.assert_array_equal(t.valid, np.isfinite(t.p_adjusted) & (t.p_adjusted < IP_HOLM.alpha))
    run = replay.open(path)
    assert run.config.split_test == "inner-product" and run.started.split_test.test == "inner-product"
    recorded = run.searches
    assert recorded[0].settings.correction == "holm"
    np.testing.assert_array_equal(recorded[0].result.test.inner_product, searches[0].result.test.inner_product)
    report = replay.recheck(run)
    assert report.ok, report.differences[:5]


def test_recheck_notices_a_swapped_test(ip_record, tmp_path):
    """Decisions really depend on the test: re-deciding the same record with the angle test
    (what-if) flips some search."""
    path, _ = ip_record
    run = replay.open(path)
    flips = 0
    for i in range(len(run.searches)):
        w = replay.whatif(run, i)
        assert not w.flips.size and w.result.found == w.recorded.found  # recorded settings reproduce
        w2 = replay.whatif(run, i, split_test="angles", correction="none")
        assert w2.split_test == "angles" and w2.recorded_test == "inner-product"
        flips += int(w2.flips.size)
    assert flips > 0


def test_whatif_inner_product_on_an_angle_record(tmp_path):
    run = replay.open(replay.run.Path(__file__).resolve().parent.parent / "recordings" / "sample-lqr1d-gaps.mcap")
    w = replay.whatif(run, 0, split_test="inner-product", correction="bh")
    t = w.result.test
    np.testing.assert_array_equal(t.valid, np.isfinite(t.p_adjusted) & (t.p_adjusted < w.alpha))
    d = w.as_dict()
    assert d["split_test"] == "inner-product" and d["correction"] == "bh" and d["recorded_split_test"] == "angles"
    replay.plot_whatif(w, tmp_path / "w.png")
    assert (tmp_path / "w.png").stat().st_size > 1000
    with pytest.raises(ValueError):
        replay.whatif(run, 0, split_test="bogus")
