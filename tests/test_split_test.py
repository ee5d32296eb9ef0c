"""Checks of gaps.split_test (Appendix B, "Statistics on Angles") against independent references.

The references here never call the module's helpers: angles come from arccos of a normalised
dot product or from a cos/sin construction, circular statistics from scipy.stats or complex
exponentials, and the confidence interval (eqs. 35-37) from a plain-Python scalar
implementation written from the paper's formulas, with the chi^2_1 quantile taken from the
standard-library normal distribution (chi^2_{1;alpha} = z_{alpha/2}^2).
"""

from __future__ import annotations

import math
from statistics import NormalDist

import numpy as np
import pytest
from scipy import stats

from gaps.split_test import angle_test, angles_between


def _rng(*key: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([31415, *key]))


# --------------------------------------------------------------------------------------------
# Independent scalar reference for Appendix B (eqs. 32-37), following the paper literally.
# --------------------------------------------------------------------------------------------


def _chi2_1(alpha: float) -> float:
    """Upper alpha quantile of chi^2 with 1 dof: the square of the two-sided normal quantile."""
    return NormalDist().inv_cdf(1.0 - alpha / 2.0) ** 2


def _ref_mean(C: float, S: float) -> float:
    """Eq. 35 with arctan in [-pi/2, pi/2], then the paper's conversion into [0, pi]."""
    if C > 0:
        m = math.atan(S / C)
    elif C < 0:
        m = math.pi + math.atan(S / C)
    else:  # C == 0: tan^-1(S / 0) = +-pi/2
        m = math.copysign(math.pi / 2, S)
    if m < 0:
        m = -m
    if m > math.pi:
        m = m - math.pi
    return m


def _ref_ci(angles, alpha: float):
    """(mean, d, branch) with the interval mean +- d of eq. 36 or 37 (None if undefined)."""
    vals = [a for a in angles if not math.isnan(a)]
    n = len(vals)
    C = 0.0
    S = 0.0
    for a in vals:
        C += math.cos(a)
        S += math.sin(a)
    R = math.sqrt(C * C + S * S)
    chi = _chi2_1(alpha)
    mean = _ref_mean(C, S)
    if R / n <= 2.0 / 3.0:
        branch = "small"
        inner = 2.0 * n * (2.0 * R * R - n * chi) / (R * R * (4.0 * n - chi))  # eq. 36
        if inner < 0:
            return mean, None, branch
        arg = math.sqrt(inner)
    else:
        branch = "large"
        inner = n * n - (n * n - R * R) * math.exp(chi / n)  # eq. 37
        if inner < 0:
            return mean, None, branch
        arg = math.sqrt(inner) / R
    if arg > 1.0:
        return mean, None, branch
    return mean, math.acos(arg), branch


# --------------------------------------------------------------------------------------------
# angles_between
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("dim", range(2, 9))
def test_angles_between_matches_arccos_of_normalised_dot(dim):
    rng = _rng(1, dim)
    u = rng.standard_normal((3, 400, dim)) * rng.uniform(0.1, 10.0, (3, 400, 1))
    v = rng.standard_normal((3, 400, dim)) * rng.uniform(0.1, 10.0, (3, 400, 1))
    cos = np.einsum("kni,kni->kn", u, v) / (np.sqrt((u * u).sum(-1)) * np.sqrt((v * v).sum(-1)))
    ok = np.abs(cos) < 0.99  # well-conditioned for arccos
    assert ok.mean() > 0.8
    got = angles_between(u, v)
    assert got.shape == (3, 400)
    np.testing.assert_allclose(got[ok], np.arccos(cos[ok]), rtol=0, atol=1e-10)
    assert np.all((got >= 0) & (got <= np.pi))


def test_angles_between_1d_is_exactly_zero_or_pi():
    rng = _rng(2)
    mag_u = 10.0 ** rng.uniform(-8, 8, 2000)
    mag_v = 10.0 ** rng.uniform(-8, 8, 2000)
    sign_u = rng.choice([-1.0, 1.0], 2000)
    sign_v = rng.choice([-1.0, 1.0], 2000)
    u = (sign_u * mag_u)[:, None]
    v = (sign_v * mag_v)[:, None]
    got = angles_between(u, v)
    same = sign_u == sign_v
    assert same.any() and (~same).any()
    assert np.all(got[same] == 0.0)
    assert np.all(got[~same] == np.pi)


def test_angles_between_nan_where_a_vector_is_zero():
    u = np.array([[0.0, 0.0, 0.0], [1.0, 2.0, 3.0], [0.0, 0.0, 0.0], [1.0, -1.0, 0.5]])
    v = np.array([[1.0, 2.0, 3.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [2.0, 0.5, -1.0]])
    got = angles_between(u, v)
    assert np.isnan(got[:3]).all()
    assert np.isfinite(got[3])
    # 1-D zero gradients too (a trajectory that never visited one side).
    got1 = angles_between(np.array([[0.0], [2.0], [-3.0]]), np.array([[5.0], [0.0], [-1.0]]))
    assert np.isnan(got1[:2]).all() and got1[2] == 0.0


@pytest.mark.parametrize("t", [1e-12, 1e-9, 1e-7, 1e-5])
def test_angles_between_accurate_near_parallel_and_antiparallel(t):
    """Exact orthonormal axes, so the only rounding is in cos t, sin t and the scalings."""
    rng = _rng(3, int(-math.log10(t)))
    for dim in (2, 3, 6):
        for _ in range(20):
            i, j = rng.choice(dim, size=2, replace=False)
            e1 = np.zeros(dim)
            e2 = np.zeros(dim)
            e1[i] = rng.choice([-1.0, 1.0])
            e2[j] = rng.choice([-1.0, 1.0])
            r1, r2 = rng.uniform(0.5, 20.0, 2)
            u = r1 * e1
            v_par = r2 * (math.cos(t) * e1 + math.sin(t) * e2)
            v_anti = -v_par  # angle pi - t
            got = angles_between(np.stack([u, u]), np.stack([v_par, v_anti]))
            assert abs(got[0] - t) <= 1e-15
            assert abs(got[1] - (np.pi - t)) <= 1e-15
    # The naive formula cannot resolve this (documents why Kahan's formula is used).
    if t <= 1e-9:
        u = np.array([1.0, 0.0])
        v = np.array([math.cos(t), math.sin(t)])
        naive = np.arccos(np.clip(u @ v / (np.linalg.norm(u) * np.linalg.norm(v)), -1, 1))
        assert abs(naive - t) > 0.01 * t


def test_angles_between_near_parallel_random_rotation():
    """Same as above in a random orthonormal frame (frame rounding ~1e-16 enters)."""
    rng = _rng(4)
    for dim in (3, 5, 8):
        q, _ = np.linalg.qr(rng.standard_normal((dim, dim)))
        e1, e2 = q[:, 0], q[:, 1]
        for t in (1e-10, 1e-8, 1e-6):
            u = 3.0 * e1
            v = 0.7 * (math.cos(t) * e1 + math.sin(t) * e2)
            got = angles_between(np.stack([u, u]), np.stack([v, -v]))
            assert abs(got[0] - t) < 1e-14
            assert abs(got[1] - (np.pi - t)) < 1e-14


def test_angles_between_tiny_nonzero_vectors():
    got = angles_between(np.array([[1e-170, 0.0]]), np.array([[-1e-170, 0.0]]))
    assert got[0] == np.pi


# --------------------------------------------------------------------------------------------
# angle_test: statistics against scipy / direct computations
# --------------------------------------------------------------------------------------------


def _folded_vonmises(rng, mu, kappa, size):
    """Angles in [0, pi] as angles between vectors are: |wrap(vonmises)|."""
    a = stats.vonmises.rvs(kappa, loc=mu, size=size, random_state=rng)
    a = (a + np.pi) % (2 * np.pi) - np.pi
    return np.abs(a)


def test_mean_resultant_and_rayleigh_against_references():
    rng = _rng(10)
    rows = []
    for k in range(60):
        mu = rng.uniform(0.2, 3.0)
        kappa = rng.choice([0.3, 1.0, 3.0, 10.0])
        rows.append(_folded_vonmises(rng, mu, kappa, 150))
    angles = np.array(rows)
    # NaN entries are excluded trajectories.
    angles[rng.random(angles.shape) < 0.1] = np.nan
    t = angle_test(angles, alpha=0.05, min_angles=5)
    for k in range(len(angles)):
        row = angles[k][~np.isnan(angles[k])]
        n = len(row)
        assert t.n_angles[k] == n
        cm = stats.circmean(row, high=2 * np.pi, low=0.0)
        assert 0.0 <= t.mean_angle[k] <= np.pi
        # circmean is in [0, 2pi); for angles in [0, pi] the mean direction is in [0, pi].
        diff = (t.mean_angle[k] - cm + np.pi) % (2 * np.pi) - np.pi
        assert abs(diff) < 1e-10
        rbar = abs(np.mean(np.exp(1j * row)))
        assert t.resultant_length[k] == pytest.approx(rbar, rel=1e-12, abs=1e-14)
        z = 2.0 * (n * rbar) ** 2 / n
        assert t.rayleigh_statistic[k] == pytest.approx(z, rel=1e-11)
        assert t.rayleigh_p[k] == pytest.approx(stats.chi2.sf(z, df=2), rel=1e-10, abs=1e-300)


@pytest.mark.parametrize("alpha", [0.05, 0.1])
def test_rayleigh_p_value_calibrated_under_uniform_null(alpha):
    K, n = 4000, 200
    angles = _rng(11, int(alpha * 100)).uniform(0.0, 2 * np.pi, size=(K, n))
    t = angle_test(angles, alpha=alpha, min_angles=1)
    frac = np.mean(t.rayleigh_p < alpha)
    assert abs(frac - alpha) < 4 * math.sqrt(alpha * (1 - alpha) / K)
    # And the p-values are roughly uniform overall.
    assert stats.kstest(t.rayleigh_p, "uniform").pvalue > 1e-4


def test_rayleigh_rejects_angles_uniform_on_half_circle():
    """Property of the paper's procedure, expected behaviour (not a bug).

    Angles between vectors lie in [0, pi], so they are never uniform on the circle: angles
    uniform on [0, pi] have mean resultant length 2/pi, and the Rayleigh test (whose null is
    uniformity on the full circle) rejects almost surely for large n. The uniformity test alone
    therefore says little; the confidence-interval condition does the real work.
    """
    angles = _rng(12).uniform(0.0, np.pi, size=(50, 200))
    t = angle_test(angles, alpha=0.05, min_angles=1)
    # Rbar has standard deviation ~ sqrt(1/(2n)) = 0.05 around 2/pi.
    assert abs(t.resultant_length.mean() - 2 / np.pi) < 0.02
    assert np.all(t.resultant_length > 0.45)
    assert np.all(t.rayleigh_p < 1e-15)  # p = exp(-n Rbar^2) <= exp(-200 * 0.45^2)
    np.testing.assert_allclose(t.mean_angle, np.pi / 2, atol=0.4)
    assert not t.valid.any()  # mean near pi/2: the CI cannot lie in (pi/2, pi]


# --------------------------------------------------------------------------------------------
# Confidence interval (eqs. 36-37)
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("alpha", [0.05, 0.1])
def test_ci_matches_scalar_reference_both_branches(alpha):
    rng = _rng(20, int(alpha * 100))
    rows, refs = [], []
    n_max = 200
    while len(rows) < 120:
        n = int(rng.integers(15, n_max + 1))
        mu = rng.uniform(0.9, 2.2)
        kappa = rng.choice([0.8, 1.5, 2.5, 4.0, 15.0])
        a = _folded_vonmises(rng, mu, kappa, n)
        if len(rows) % 2:  # mix in angles uniform on [0, pi] to reach Rbar <= 2/3 (eq. 36)
            mix = rng.random(n) < rng.uniform(0.3, 0.9)
            a = np.where(mix, rng.uniform(0.0, np.pi, n), a)
        mean, d, branch = _ref_ci(a.tolist(), alpha)
        if d is None or mean - d <= 0.0 or mean + d >= np.pi:
            continue  # keep cases where clipping does not act
        rows.append(np.concatenate([a, np.full(n_max - n, np.nan)]))
        refs.append((mean, d, branch, n))
    branches = [r[2] for r in refs]
    assert branches.count("small") >= 20 and branches.count("large") >= 20
    t = angle_test(np.array(rows), alpha=alpha, min_angles=1)
    for k, (mean, d, _, n) in enumerate(refs):
        assert t.n_angles[k] == n
        assert abs(t.mean_angle[k] - mean) < 1e-12
        assert abs(t.ci_low[k] - (mean - d)) < 1e-12
        assert abs(t.ci_high[k] - (mean + d)) < 1e-12


@pytest.mark.parametrize("kappa", [2.0, 8.0])
def test_ci_coverage_von_mises(kappa):
    """The approximate 95% interval covers the true mean about 95% of the time.

    (Observed: ~0.975 for kappa = 2, where many rows use the conservative eq. 36; ~0.955 for
    kappa = 8.)
    """
    mu, n, K, alpha = 2.0, 60, 3000, 0.05
    angles = stats.vonmises.rvs(kappa, loc=mu, size=(K, n), random_state=_rng(21, int(kappa)))
    t = angle_test(angles, alpha=alpha, min_angles=1)
    covered = (t.ci_low <= mu) & (mu <= t.ci_high)  # NaN bounds count as not covered
    assert abs(covered.mean() - (1 - alpha)) < 0.03


# --------------------------------------------------------------------------------------------
# Edge cases (module docstring)
# --------------------------------------------------------------------------------------------


def test_all_pi_is_valid_zero_width_at_pi():
    t = angle_test(np.full((1, 40), np.pi), alpha=0.05, min_angles=10)
    assert t.n_angles[0] == 40
    assert t.resultant_length[0] == pytest.approx(1.0, abs=1e-15)
    assert t.mean_angle[0] == pytest.approx(np.pi, abs=1e-15)
    assert t.ci_low[0] == pytest.approx(np.pi, abs=1e-15)
    assert t.ci_high[0] == pytest.approx(np.pi, abs=1e-15)
    assert t.valid[0]


def test_all_zero_is_invalid():
    t = angle_test(np.zeros((1, 40)), alpha=0.05, min_angles=10)
    assert t.resultant_length[0] == pytest.approx(1.0)
    assert t.mean_angle[0] == 0.0
    assert not t.valid[0]


def test_1d_mixture_of_pi_and_zero():
    angles = np.array([np.pi] * 30 + [0.0] * 10)
    alpha = 0.05
    mean, d, branch = _ref_ci(angles.tolist(), alpha)
    assert branch == "small" and d is not None
    t = angle_test(angles[None, :], alpha=alpha, min_angles=10)
    assert t.resultant_length[0] == pytest.approx(0.5, abs=1e-15)
    assert t.mean_angle[0] == pytest.approx(np.pi, abs=1e-15)
    assert mean == pytest.approx(np.pi, abs=1e-15)
    assert t.ci_low[0] == pytest.approx(mean - d, abs=1e-12)
    assert t.ci_high[0] == pytest.approx(np.pi, abs=1e-15)  # mean + d folded back to pi
    assert t.rayleigh_p[0] == pytest.approx(math.exp(-10.0), rel=1e-12)  # R = 20, n = 40
    assert t.valid[0]


def test_nan_entries_excluded():
    rng = _rng(30)
    base = _folded_vonmises(rng, 2.6, 6.0, 80)
    with_nan = np.concatenate([base[:50], [np.nan] * 7, base[50:], [np.nan] * 3])
    perm = rng.permutation(len(with_nan))
    t1 = angle_test(with_nan[perm][None, :], alpha=0.05, min_angles=5)
    t0 = angle_test(base[None, :], alpha=0.05, min_angles=5)
    assert t1.n_angles[0] == 80
    for name in ("resultant_length", "rayleigh_statistic", "rayleigh_p", "mean_angle", "ci_low", "ci_high"):
        assert getattr(t1, name)[0] == pytest.approx(getattr(t0, name)[0], rel=1e-12, abs=1e-14), name
    assert t1.valid[0] == t0.valid[0]


def test_too_few_angles_invalid():
    angles = np.full((1, 40), np.pi)
    angles[0, 12:] = np.nan  # 12 usable angles, all pi: otherwise valid
    assert angle_test(angles, alpha=0.05, min_angles=12).valid[0]
    t = angle_test(angles, alpha=0.05, min_angles=13)
    assert t.n_angles[0] == 12
    assert not t.valid[0]


def test_equal_angles_nd_zero_width():
    t = angle_test(np.full((1, 40), 2.5), alpha=0.05, min_angles=10)
    assert t.mean_angle[0] == pytest.approx(2.5, abs=1e-14)
    assert t.ci_low[0] == pytest.approx(2.5, abs=1e-12)
    assert t.ci_high[0] == pytest.approx(2.5, abs=1e-12)
    assert t.valid[0]
    t1 = angle_test(np.full((1, 40), 1.0), alpha=0.05, min_angles=10)
    assert t1.mean_angle[0] == pytest.approx(1.0, abs=1e-14)
    assert not t1.valid[0]


def test_equal_angles_zero_width_for_any_value():
    t = angle_test(np.full((1, 5), 1.9), alpha=0.05, min_angles=1)
    assert abs(t.ci_high[0] - t.ci_low[0]) < 1e-12


def test_all_nan_row():
    angles = np.array([[np.nan] * 10, [np.pi] * 10])
    t = angle_test(angles, alpha=0.05, min_angles=1)
    assert t.n_angles[0] == 0
    for name in ("resultant_length", "rayleigh_statistic", "rayleigh_p", "mean_angle", "ci_low", "ci_high"):
        assert np.isnan(getattr(t, name)[0]), name
    assert not t.valid[0]
    assert t.valid[1]  # the other row is unaffected


def test_empty_input():
    t = angle_test(np.empty((0, 25)), alpha=0.05, min_angles=1)
    for name in ("n_angles", "resultant_length", "rayleigh_statistic", "rayleigh_p", "mean_angle",
                 "ci_low", "ci_high", "valid"):
        assert getattr(t, name).shape == (0,), name


def test_invalid_when_ci_low_below_half_pi():
    # 20 angles at 1.7 - 0.5 and 20 at 1.7 + 0.5: mean 1.7 > pi/2, R/n = cos 0.5 (eq. 37).
    angles = np.array([1.2] * 20 + [2.2] * 20)
    alpha = 0.05
    mean, d, branch = _ref_ci(angles.tolist(), alpha)
    assert branch == "large"
    t = angle_test(angles[None, :], alpha=alpha, min_angles=10)
    assert t.mean_angle[0] == pytest.approx(1.7, abs=1e-12)
    assert t.mean_angle[0] > np.pi / 2
    assert t.rayleigh_p[0] < 1e-10
    assert np.isfinite(t.ci_low[0]) and t.ci_low[0] == pytest.approx(mean - d, abs=1e-12)
    assert t.ci_low[0] < np.pi / 2
    assert not t.valid[0]


def test_invalid_when_rayleigh_not_significant():
    # 58 angles pi, 42 zeros: R = 16, n = 100, p = exp(-2.56) ~ 0.077.
    angles = np.array([[np.pi] * 58 + [0.0] * 42])
    t05 = angle_test(angles, alpha=0.05, min_angles=10)
    assert t05.rayleigh_p[0] == pytest.approx(math.exp(-2.56), rel=1e-12)
    assert t05.rayleigh_p[0] >= 0.05
    # The interval alone would pass: defined and inside (pi/2, pi].
    mean, d, _ = _ref_ci(angles[0].tolist(), 0.05)
    assert d is not None and t05.ci_low[0] == pytest.approx(mean - d, abs=1e-12)
    assert t05.ci_low[0] > np.pi / 2
    assert not t05.valid[0]
    # At alpha = 0.1 the same sample is significant and valid.
    assert angle_test(angles, alpha=0.1, min_angles=10).valid[0]


def test_angles_between_huge_vectors():
    got = angles_between(np.array([[1e200, 0.0]]), np.array([[-1e200, 1e200]]))
    assert got[0] == pytest.approx(3 * np.pi / 4, abs=1e-15)
