"""The split test of Appendix B: do the left and right gradients point in opposite directions?

For one candidate split, each trajectory i gives a left gradient g_l_i and a right gradient
g_r_i (Lemma 3.1). Their angle theta_i in [0, pi] forms a sample of angles; the candidate is
*valid* when

1. at least ``min_angles`` trajectories give an angle (see "Zero gradients" and "Edge cases");
2. the Rayleigh test rejects uniformity at level alpha. Its statistic 2 R^2 / n is, under the
   null, asymptotically chi^2 with **2** degrees of freedom (Mardia & Jupp, Directional Statistics). The
   paper's eq. 34 writes 1 degree of freedom; we use 2, so p = P(chi2_2 > 2R^2/n) = exp(-R^2/n);
3. the approximate 100(1 - alpha)% confidence interval of the von Mises mean direction (eqs.
   36-37, which use chi^2 with 1 degree of freedom, as in Zar's Biostatistical
   Analysis) lies in (pi/2, pi]. The chi^2_1 upper-alpha quantile is 2 gammaincinv(1/2, 1 - alpha)
   (scipy.special): bit for bit what scipy.stats.chi2.ppf(1 - alpha, 1) returns, without the
   ~0.5-0.8 s import of scipy.stats (issue 13), so older records re-check exactly.

All functions work on K candidates at once: arrays of shape (K, N, P) in, (K,) out.

Zero gradients (``SplitTestSettings.zero_rule``, recorded with every run)
-------------------------------------------------------------------------

A trajectory whose left or right gradient is zero (typically it never visited that side of the
split) has no angle; it is excluded, and ``n_angles`` counts what is left. "Zero" means zero in
exact arithmetic on the same inputs, which float64 cannot always show: on Minigolf every step
costs -1, so wherever all weighted trajectories share a reward the baseline equals it and a
trajectory seen only at such steps has an exactly zero side gradient, while a plain float64
quotient leaves a residue of ~1e-15 whose sign would count as an angle of 0 or pi. Two rules:

* ``rounding-bound`` (default): a side gradient g (P components) is zero when every component
  satisfies |g_h| <= gamma_n * S_h, where S_h = sum over the side's steps t of M_{t,h}
  (`gaps.gpomdp.GradientEstimate.rounding_scale`),
  M_{t,h} = |score_{t,h}| * sum_{j >= t} (|w_j| + 3 W_j), w_j = gamma^j r_j,
  W_j = max_i |w_{i,j}|, gamma_n = n u / (1 - n u), u = 2^-53 and n = 2N + 4H + 16.
  Why this bounds the float64 error (standard floating-point error analysis, first order):
  the baseline b_j is a weighted mean of the w_{i,j} (both forms of `gaps.gpomdp`), computed with
  two sums over N trajectories, so |b_j - fl(b_j)| <= gamma_{2N+2} 3 W_j; the advantage
  w - b adds u (|w| + |b|); the reward-to-go is a sum of at most H advantages (gamma_H); the
  product with the score adds u; the side gradient is a running sum of at most H such
  products (gamma_H); the bound's own sums round by at most gamma_{2H+2}. Summing the gammas
  gives n <= 2N + 4H + 10; 16 leaves slack. The baseline weights c^2 are taken as computed
  (they only select which convex combination b is; where exact zeros arise -- equal rewards
  over the weighted set -- b does not depend on them). The M are prefix-summed in the same
  sorted pass as the gradients (`gaps.split_search`), so candidates stay vectorized. A side
  gradient that is genuinely non-zero but below this bound (relative size ~1e-13 of the
  magnitudes summed) cannot be told apart from rounding and is treated as zero.
* ``exact``: zero only when every component is exactly 0.0 (records before issue 11 used this
  rule with the ``weighted-mean`` baseline form; `recheck` re-derives them with it).

Since the ``centred`` baseline form makes equal rewards cancel exactly at the source, the two
rules agree on Minigolf-like batches with it; the bound also catches cancellations the source
fix cannot (e.g. scores 3, -1, -1, -1 at steps with the same reward-to-go).

Edge cases (decided here, recorded with every search):

* 1-D actions: gradients are scalars, so every angle is exactly 0 or pi. The statistics still
  apply (C = n_0 - n_pi, S = 0); with all angles pi, R = n, the interval has width 0 and the
  candidate is valid.
* Equal angles (R = n): eq. 37 gives a zero-width interval at that angle.
* The interval [mean - d, mean + d] is folded into [0, pi], since an angle between vectors
  past pi is the same as its reflection. With mean in [0, pi] and d in [0, pi/2] folding is
  clipping, so an interval that reaches pi counts as inside (pi/2, pi]: the closed end at pi
  is what lets 1-D actions ever be valid.
* Where eqs. 36-37 have no real solution (too few or too spread angles; the arccos argument
  is outside [0, 1]) the interval is undefined: bounds are NaN and the candidate is invalid.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from functools import lru_cache

import numpy as np

POOLED_WEIGHTING = ("trajectory i drawn at iteration j weighs w_i = pi_theta_k(tau_i) / pi_theta_j(tau_i) "
                    "(exact, unnormalized); angles: weighted resultant with n -> Kish ESS (sum w)^2 / sum w^2 "
                    "of the usable angles; inner-product: the pairs (w_i g_l_i, w_i g_r_i)")
POOLING_KEYS = ("window", "ess_floor", "weighting")
HALF_PI = np.pi / 2
UNIT_ROUNDOFF = 2.0**-53
ZERO_RULES = ("rounding-bound", "exact")
SPLIT_TESTS = ("angles", "inner-product")
CORRECTIONS = ("none", "holm", "bh")


@dataclass(frozen=True)
class SplitTestSettings:
    """What the split test did, recorded with the run (`RunStarted.split_test_json`).

    Records written before issue 11 lack `zero_rule` and `baseline_form`; the reader fills in
    their convention then (``exact``, ``weighted-mean``), see `legacy_settings`.
    """

    alpha: float
    candidates: int
    min_angles: int
    rayleigh_df: int = 2
    ci_chi2_df: int = 1
    ci_small_r_limit: float = 2.0 / 3.0
    excluded: str = "trajectories whose left or right gradient is zero up to its float64 rounding bound (zero_rule)"
    ci_fold: str = "interval clipped to [0, pi]; valid when ci_low > pi/2"
    candidate_sampling: str = "with replacement, P(step t) ~ gamma^t over alive steps inside the region"
    left_side: str = "s[axis] <= threshold"
    zero_rule: str = "rounding-bound"  # see ZERO_RULES and the module docstring
    rounding_bound: str = ("|g_h| <= gamma_n sum_side |score_t,h| sum_{j>=t} (|w_j| + 3 max_i |w_ij|), "
                           "gamma_n = n u / (1 - n u), u = 2^-53, n = 2N + 4H + 16")
    baseline_form: str = "centred"  # gaps.gpomdp.BASELINE_FORMS
    test: str = "angles"  # SPLIT_TESTS: which test decides validity (older records: angles)
    correction: str = "none"  # CORRECTIONS: control over the K candidates of a search
    # Pooled searches (issue 22; `gaps.pooling`): recorded only when window > 1, see `recorded`.
    window: int = 1  # batches of the convergence window a search pools (1: the paper's single batch)
    ess_floor: float = 0.5  # a pooled window needs ESS >= ess_floor x its trajectories
    weighting: str = POOLED_WEIGHTING

    def recorded(self) -> dict:
        """The settings as `RunStarted.split_test_json` holds them: the pooling keys only for a
        pooled run (window > 1), so that a single-batch run records exactly what it did before
        issue 22; a reader fills the defaults back in."""
        out = asdict(self)
        if self.window == 1:
            for key in POOLING_KEYS:
                del out[key]
        return out

    @property
    def legacy(self) -> bool:
        """The convention of records before issue 11 (exact-zero rule, plain weighted mean)."""
        return self.zero_rule == "exact" and self.baseline_form == "weighted-mean"

    @property
    def convention(self) -> str:
        return f"zero rule {self.zero_rule}, baseline form {self.baseline_form}" + (
            " (records before issue 11)" if self.legacy else "")


def legacy_settings(recorded: dict) -> dict:
    """Fill the keys an older `split_test_json` lacks with the convention it was written under."""
    out = dict(recorded)
    if "zero_rule" not in out:
        out["zero_rule"] = "exact"
        out.setdefault("rounding_bound", "")
    out.setdefault("baseline_form", "weighted-mean")
    return out


@lru_cache(maxsize=64)
def chi2_1_upper(alpha: float) -> float:
    """Upper-alpha quantile of chi^2 with 1 degree of freedom (= scipy.stats.chi2.ppf(1 - alpha, 1))."""
    # Imported here: scipy.special takes ~0.2 s to import, and only a split search needs it.
    from scipy.special import gammaincinv  # noqa: PLC0415

    return float(2.0 * gammaincinv(0.5, 1.0 - alpha))


def rounding_gamma(batch_size: int, horizon: int) -> float:
    """gamma_n = n u / (1 - n u) with n = 2N + 4H + 16 (module docstring)."""
    nu = (2 * batch_size + 4 * horizon + 16) * UNIT_ROUNDOFF
    return nu / (1.0 - nu)


def zero_sides(g: np.ndarray, scale: np.ndarray | None, rule: str, batch_size: int, horizon: int) -> np.ndarray:
    """(..., P) side gradients -> (...) bool: zero under `rule` (scale: their summed M, rounding-bound only)."""
    if rule == "exact":
        return ~(g != 0).any(axis=-1)
    if rule != "rounding-bound":
        raise ValueError(f"unknown zero rule {rule!r}; choose one of {ZERO_RULES}")
    return (np.abs(g) <= rounding_gamma(batch_size, horizon) * scale).all(axis=-1)


def angles_between(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """Angle in [0, pi] between left[..., i, :] and right[..., i, :]; NaN if either is zero.

    Uses Kahan's formula 2 atan2(| |v|u - |u|v |, | |v|u + |u|v |), accurate near 0 and pi
    where arccos of a normalised dot product is not.
    """
    if left.shape[-1] == 1:  # scalars: the angle is 0 or pi, exactly what the formula gives for them
        l, r = left[..., 0], right[..., 0]
        nonzero = (np.abs(l) > 0) & (np.abs(r) > 0)
        return np.where(nonzero, np.where((l > 0) == (r > 0), 0.0, np.pi), np.nan)
    difference, total, nonzero = kahan_norms(left, right)
    return np.where(nonzero, 2.0 * np.arctan2(difference, total), np.nan)


def kahan_norms(left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The two norms of Kahan's formula and where both vectors are non-zero. Negating `right`
    swaps the norms exactly, so the angle with -right is 2 atan2(total, difference)."""
    # The angle does not depend on the vectors' lengths: rescale each by its largest entry
    # first, so that norms neither underflow nor overflow.
    su = np.abs(left).max(axis=-1, keepdims=True, initial=0.0)
    sv = np.abs(right).max(axis=-1, keepdims=True, initial=0.0)
    nonzero = (su[..., 0] > 0) & (sv[..., 0] > 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        u, v = left / su, right / sv
        nu = np.linalg.norm(u, axis=-1)[..., None]
        nv = np.linalg.norm(v, axis=-1)[..., None]
        a, b = u * nv, v * nu
        return np.linalg.norm(a - b, axis=-1), np.linalg.norm(a + b, axis=-1), nonzero


@dataclass(frozen=True)
class AngleTest:
    """Statistics of the angle sample of each of K candidates (all arrays of shape (K,))."""

    n_angles: np.ndarray  # usable angles n
    resultant_length: np.ndarray  # mean resultant length R / n (eq. 33)
    rayleigh_statistic: np.ndarray  # 2 R^2 / n (eq. 34)
    rayleigh_p: np.ndarray  # P(chi2_2 > 2 R^2 / n)
    mean_angle: np.ndarray  # von Mises mean direction (eq. 35), in [0, pi]
    ci_low: np.ndarray  # folded confidence interval (eqs. 36-37), NaN where undefined
    ci_high: np.ndarray
    valid: np.ndarray  # bool
    p_value: np.ndarray  # smallest level at which the sample passes 2-3 (valid at alpha' iff p < alpha')


def angle_test(angles: np.ndarray, alpha: float, min_angles: int, weights: np.ndarray | None = None) -> AngleTest:
    """Appendix B on each row of `angles` (K, N); NaN entries are excluded trajectories.
    weights (N,): importance weights of a pooled search (`weighted_angle_sums`)."""
    angles = np.atleast_2d(angles)
    if weights is None:
        return angle_statistics(*angle_sums(angles), alpha, min_angles)
    n, cos, sin, equal = _angle_terms(angles)
    return angle_statistics(*weighted_angle_sums(cos, sin, ~np.isnan(angles), weights), equal, alpha, min_angles,
                            support=n)


def angle_sums(angles: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(n, C, S, equal) of each row of (K, N) angles (eq. 32): usable count, sums of cosines and
    sines, and whether all usable angles are equal."""
    n, cos, sin, equal = _angle_terms(angles)
    return n, cos.sum(axis=1), sin.sum(axis=1), equal


def _angle_terms(angles: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(n, cos, sin, equal): usable count, cosines and sines (0 where excluded), all usable equal."""
    usable = ~np.isnan(angles)
    n = usable.sum(axis=1)
    cos = np.where(usable, np.cos(angles), 0.0)
    sin = np.where(usable, np.sin(angles), 0.0)
    at_pi = angles == np.pi
    if not (usable & ~at_pi & (angles != 0.0)).any():  # 1-D actions: every angle is 0 or pi
        n_pi = at_pi.sum(axis=1)
        return n, cos, sin, (n > 0) & ((n_pi == 0) | (n_pi == n))
    equal = (n > 0) & (np.nanmax(np.where(usable, angles, -np.inf), axis=1, initial=-np.inf)
                       == np.nanmin(np.where(usable, angles, np.inf), axis=1, initial=np.inf))
    return n, cos, sin, equal


def weighted_angle_sums(cos: np.ndarray, sin: np.ndarray, usable: np.ndarray,
                        weights: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(n_e, C, S) of the importance-weighted angle sample of each row of (K, N) cosines and
    sines of angles (0 where not usable).

    The mean resultant becomes the weighted one, |sum_i w_i e^{i theta_i}| / sum_i w_i (the
    importance-sampling estimate of the resultant under the searching policy), and the sample
    size Kish's effective size n_e = (sum w)^2 / sum w^2 over the usable angles: under
    uniformity, with the weights held fixed, 2 |sum_i w_i e^{i theta_i}|^2 / sum_i w_i^2 =
    2 n_e Rbar^2 is chi^2_2 as 2 R^2 / n is unweighted. Returned scaled so that C, S and n_e
    enter `angle_statistics` in place of C, S and n (R = n_e Rbar); equal weights give n, C, S
    exactly as `angle_sums` up to rounding.
    """
    w = np.where(usable, weights, 0.0)
    total, squares = w.sum(axis=1), (w * w).sum(axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        n_e = np.where(total > 0, total * total / squares, 0.0)
        scale = np.where(total > 0, n_e / total, 0.0)
    return n_e, (w * cos).sum(axis=1) * scale, (w * sin).sum(axis=1) * scale


def angle_statistics(n: np.ndarray, c: np.ndarray, s: np.ndarray, equal: np.ndarray, alpha: float,
                     min_angles: int, support: np.ndarray | None = None) -> AngleTest:
    """Eqs. 33-37 and the decision from the sums of `angle_sums` (any shape). `support`: the count
    of usable angles when n is an effective size (a pooled search); recorded as n_angles and
    compared with min_angles."""
    support = n if support is None else support
    r = np.hypot(c, s)
    # Equal angles have R = n exactly; summing cosines and sines can leave R a rounding error
    # below n, which arccos near 1 would turn into a spurious ~1e-8 interval width.
    r = np.where(equal, n, r)
    chi = chi2_1_upper(alpha)
    with np.errstate(divide="ignore", invalid="ignore"):
        nf = n.astype(float)
        rbar = r / nf
        z = 2.0 * r**2 / nf
        p = np.exp(-(r**2) / nf)  # chi^2_2 survival function at z
        # Angles lie in [0, pi], so S >= 0 and atan2 already returns eq. 35 folded into [0, pi].
        mean = np.arctan2(s, c)
        arg_small = np.sqrt(2 * nf * (2 * r**2 - nf * chi) / (4 * nf - chi)) / r  # eq. 36
        arg_large = np.sqrt(nf**2 - (nf**2 - r**2) * np.exp(chi / nf)) / r  # eq. 37
        arg = np.where(rbar <= 2.0 / 3.0, arg_small, arg_large)
    # R can exceed n by rounding when all angles are equal; clip that, reject real overflow.
    defined = np.isfinite(arg) & (arg <= 1.0 + 1e-12) & (arg >= 0.0)
    half_width = np.where(defined, np.arccos(np.clip(arg, 0.0, 1.0)), np.nan)
    ci_low = np.maximum(mean - half_width, 0.0)
    ci_high = np.minimum(mean + half_width, np.pi)
    valid = (support >= min_angles) & (p < alpha) & defined & (ci_low > HALF_PI)
    p_value = np.maximum(p, _ci_level(nf, r, rbar, mean))
    return AngleTest(
        n_angles=support,
        resultant_length=np.where(n > 0, rbar, np.nan),
        rayleigh_statistic=np.where(n > 0, z, np.nan),
        rayleigh_p=np.where(n > 0, p, np.nan),
        mean_angle=np.where(n > 0, mean, np.nan),
        ci_low=ci_low,
        ci_high=ci_high,
        valid=valid,
        p_value=np.where(n > 0, p_value, np.nan),
    )


def _ci_level(n: np.ndarray, r: np.ndarray, rbar: np.ndarray, mean: np.ndarray) -> np.ndarray:
    """The smallest alpha at which the interval of eqs. 36-37 lies in (pi/2, pi].

    ci_low = mean - arccos(arg(chi)) > pi/2  <=>  arg(chi) > sin(mean) (for mean > pi/2), and arg
    decreases in chi = chi^2_{1;alpha}, so the condition holds exactly for chi < chi*:
      eq. 36 (R/n <= 2/3): chi* = 4 n R^2 cos^2(mean) / (2 n^2 - sin^2(mean) R^2)
      eq. 37:              chi* = n log((n^2 - sin^2(mean) R^2) / (n^2 - R^2))   (inf when R = n)
    and the level is P(chi^2_1 > chi*) = erfc(sqrt(chi* / 2)); 1 when mean <= pi/2.
    """
    from scipy.special import erfc  # noqa: PLC0415 (imported by the searches only, see chi2_1_upper)

    with np.errstate(divide="ignore", invalid="ignore"):
        sin2, cos2 = np.sin(mean) ** 2, np.cos(mean) ** 2
        small = 4 * n * r**2 * cos2 / (2 * n**2 - sin2 * r**2)
        large = np.where(r >= n, np.inf, n * np.log((n**2 - sin2 * r**2) / (n**2 - r**2)))
        chi_star = np.where(rbar <= 2.0 / 3.0, small, large)
        level = erfc(np.sqrt(np.maximum(chi_star, 0.0) / 2.0))
    return np.where(mean > HALF_PI, level, 1.0)


# --------------------------------------------------------------------------------------------
# The inner-product test (issue 11, part 4)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class InnerProductTest:
    """H0: <E g_l, E g_r> >= 0 against H1: < 0, for each of K candidates (arrays (K,))."""

    n_left: np.ndarray  # trajectories with a non-zero left gradient
    n_right: np.ndarray
    statistic: np.ndarray  # U = sum_{i != j} <g_l_i, g_r_j> / (n (n - 1)), unbiased for <E g_l, E g_r>
    stderr: np.ndarray  # jackknife standard error of U
    p_value: np.ndarray  # Phi(U / stderr), one-sided; NaN where stderr = 0


def inner_product_test(left: np.ndarray, right: np.ndarray, zero_left: np.ndarray, zero_right: np.ndarray,
                       signs: np.ndarray | None = None) -> InnerProductTest:
    """The U-statistic test on per-trajectory pairs (K, N, P); zero_* (K, N) mark zero sides.

    With column sums L = sum_i g_l_i, R = sum_i g_r_i and D_i = <g_l_i, g_r_i>:
    U = (<L, R> - sum_i D_i) / (n (n - 1)); the leave-one-out values are
    U_(-i) = (<L, R> - <g_l_i, R> - <L, g_r_i> + 2 D_i - sum_j D_j) / ((n - 1)(n - 2)), and the
    jackknife variance (n - 1)/n sum_i (U_(-i) - mean)^2 estimates Var U (biased upward, by the
    Efron-Stein inequality). docs/algorithm.md has the derivation and the assumptions.

    signs (D, N) of +-1: the test on D sign-flipped versions g_r_i -> signs[d, i] g_r_i at once
    (`replay.calibrate`); the results then have shape (D, K).
    """
    from scipy.special import ndtr  # noqa: PLC0415 (imported by the searches only, see chi2_1_upper)

    n = left.shape[1]
    if left.shape[-1] == 1 and signs is None:  # scalars: the same products and sums without einsum's loops
        l, r = np.where(zero_left, 0.0, left[..., 0]), np.where(zero_right, 0.0, right[..., 0])
        sum_l, sum_r = l.sum(axis=1), r.sum(axis=1)
        # (+ 0.0: einsum accumulates from +0.0, so its sum of one product turns -0.0 into 0.0)
        d = l * r + 0.0
        l_dot_sum_r = sum_l[:, None] * r + 0.0
        sum_d, flip = d.sum(axis=1), 1.0
        total = sum_r * sum_l + 0.0
        r_dot_l = l * sum_r[:, None] + 0.0
    else:
        left = np.where(zero_left[..., None], 0.0, left)
        right = np.where(zero_right[..., None], 0.0, right)
        sum_l = left.sum(axis=1)  # (K, P)
        d = np.einsum("knp,knp->kn", left, right)
        l_dot_sum_r = np.einsum("kp,knp->kn", sum_l, right)  # <L, g_r_i>
        if signs is None:
            sum_r, sum_d, flip = right.sum(axis=1), d.sum(axis=1), 1.0
        else:  # sums over i of signs * (g_r_i, D_i): matrix products over the trajectories
            sum_r, sum_d, flip = np.einsum("dn,knp->dkp", signs, right), signs @ d.T, signs[:, None, :]
        total = np.einsum("...kp,kp->...k", sum_r, sum_l)
        r_dot_l = np.einsum("knp,...kp->...kn", left, sum_r)  # <g_l_i, R>
    with np.errstate(divide="ignore", invalid="ignore"):
        u = (total - sum_d) / (n * (n - 1.0))
        loo = (total[..., None] - r_dot_l - flip * (l_dot_sum_r - 2.0 * d) - sum_d[..., None]) / ((n - 1.0) * (n - 2.0))
        var = (n - 1.0) / n * ((loo - loo.mean(axis=-1, keepdims=True)) ** 2).sum(axis=-1)
        se = np.sqrt(var)
        p = np.where(se > 0, ndtr(u / se), np.nan)
    return InnerProductTest((~zero_left).sum(axis=1), (~zero_right).sum(axis=1), u, se, p)


def adjust_p_values(p: np.ndarray, correction: str) -> np.ndarray:
    """Adjusted p-values over the candidates of one search, along the last axis (NaN: not tested).

    holm: step-down, controls the family-wise error at any dependence; bh: Benjamini-Hochberg
    step-up, controls the false discovery rate under independence or positive dependence
    (PRDS; nearby thresholds share most of their samples). m = the number of tested
    candidates. A candidate is valid when its adjusted p-value is below alpha.
    """
    p = np.asarray(p, dtype=float)
    if correction == "none":
        return p.copy()
    if correction not in CORRECTIONS:
        raise ValueError(f"unknown correction {correction!r}; choose one of {CORRECTIONS}")
    tested = np.isfinite(p)
    m = tested.sum(axis=-1, keepdims=True)
    order = np.argsort(np.where(tested, p, np.inf), axis=-1, kind="stable")  # untested last
    ranked = np.take_along_axis(p, order, axis=-1)
    rank = np.arange(1, p.shape[-1] + 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        if correction == "holm":
            adjusted = np.maximum.accumulate(np.where(rank <= m, (m - rank + 1) * ranked, -np.inf), axis=-1)
        else:
            scaled = np.where(rank <= m, m / rank * ranked, np.inf)
            adjusted = np.flip(np.minimum.accumulate(np.flip(scaled, -1), axis=-1), -1)
    adjusted = np.where(rank <= m, np.minimum(adjusted, 1.0), np.nan)
    out = np.empty_like(p)
    np.put_along_axis(out, order, adjusted, axis=-1)
    return out


def decision(settings: SplitTestSettings, a: AngleTest | None, ip: InnerProductTest | None):
    """(valid, p_adjusted) of the configured test and correction, candidates along the last axis."""
    if settings.test == "angles":
        p = np.where(a.n_angles >= settings.min_angles, a.p_value, np.nan)
    else:
        p = np.where(np.minimum(ip.n_left, ip.n_right) >= settings.min_angles, ip.p_value, np.nan)
    adjusted = adjust_p_values(p, settings.correction)
    if settings.test == "angles" and settings.correction == "none":
        return a.valid, adjusted
    return np.isfinite(adjusted) & (adjusted < settings.alpha), adjusted


def decide(left: np.ndarray, right: np.ndarray, zero_left: np.ndarray, zero_right: np.ndarray,
           settings: SplitTestSettings, weights: np.ndarray | None = None) -> np.ndarray:
    """Validity only, for (..., K, N, P) gradients (e.g. many null draws of one search at once):
    computes just the configured test; the correction runs over K within each leading index.
    weights (N,): the importance weights of a pooled search (unweighted gradients in)."""
    if settings.test not in SPLIT_TESTS:
        raise ValueError(f"unknown split test {settings.test!r}; choose one of {SPLIT_TESTS}")
    lead, (n, p) = left.shape[:-2], left.shape[-2:]
    flat = [x.reshape(-1, n, p) for x in (left, right)]
    zeros = [z.reshape(-1, n) for z in (zero_left, zero_right)]
    a = ip = None
    if settings.test == "angles":
        angles = np.where(zeros[0] | zeros[1], np.nan, angles_between(*flat))
        a = angle_test(angles, settings.alpha, settings.min_angles, weights)
        a = AngleTest(**{k: v.reshape(lead) for k, v in a.__dict__.items()})
    else:
        if weights is not None:
            flat = [x * weights[:, None] for x in flat]
        ip = inner_product_test(*flat, *zeros)
        ip = InnerProductTest(**{k: v.reshape(lead) for k, v in ip.__dict__.items()})
    return decision(settings, a, ip)[0]


@dataclass(frozen=True)
class SplitTest:
    """Per-candidate statistics of a search (arrays (K,)): every test's, and the decision.

    The angle fields are Appendix B's (`AngleTest`); `valid` is the decision of the test and
    correction the settings name. Records written before issue 11, part 4 lack the fields
    after `ci_high` but `valid`: they read as None.
    """

    n_angles: np.ndarray
    resultant_length: np.ndarray
    rayleigh_statistic: np.ndarray
    rayleigh_p: np.ndarray
    mean_angle: np.ndarray
    ci_low: np.ndarray
    ci_high: np.ndarray
    valid: np.ndarray  # bool: the decision
    angle_p: np.ndarray | None = None  # AngleTest.p_value
    n_left: np.ndarray | None = None  # InnerProductTest fields
    n_right: np.ndarray | None = None
    inner_product: np.ndarray | None = None
    inner_product_se: np.ndarray | None = None
    inner_product_p: np.ndarray | None = None
    p_adjusted: np.ndarray | None = None  # the deciding test's p-values after the correction


def split_test(left: np.ndarray, right: np.ndarray, zero_left: np.ndarray, zero_right: np.ndarray,
               settings: SplitTestSettings, weights: np.ndarray | None = None) -> tuple[SplitTest, np.ndarray]:
    """Every test on (K, N, P) left/right gradients; validity by `settings.test` and `.correction`.
    Returns the statistics and the (K, N) per-trajectory angles (NaN: excluded).

    Support: the angle test needs n_angles >= min_angles (trajectories with both sides
    non-zero), the inner-product test min(n_left, n_right) >= min_angles. With correction
    `none` the angle test's validity is Appendix B's exactly (`AngleTest.valid`); otherwise a
    candidate with support is valid when its adjusted p-value is below alpha.

    weights (N,) > 0: the importance weights of a pooled search (`gaps.pooling`), with the
    gradients unweighted. A positive weight does not change an angle; the angle test uses the
    weighted resultant with the effective sample size (`weighted_angle_sums`), the
    inner-product test the weighted pairs (w_i g_l_i, w_i g_r_i) -- independent pairs whose
    means are the searching policy's E g_l, E g_r, so U stays unbiased for <E g_l, E g_r>.
    """
    if settings.test not in SPLIT_TESTS:
        raise ValueError(f"unknown split test {settings.test!r}; choose one of {SPLIT_TESTS}")
    angles = np.where(zero_left | zero_right, np.nan, angles_between(left, right))
    a = angle_test(angles, settings.alpha, settings.min_angles, weights)
    if weights is not None:
        left, right = left * weights[:, None], right * weights[:, None]
    ip = inner_product_test(left, right, zero_left, zero_right)
    valid, adjusted = decision(settings, a, ip)
    return SplitTest(
        n_angles=a.n_angles, resultant_length=a.resultant_length, rayleigh_statistic=a.rayleigh_statistic,
        rayleigh_p=a.rayleigh_p, mean_angle=a.mean_angle, ci_low=a.ci_low, ci_high=a.ci_high, valid=valid,
        angle_p=a.p_value, n_left=ip.n_left, n_right=ip.n_right, inner_product=ip.statistic,
        inner_product_se=ip.stderr, inner_product_p=ip.p_value, p_adjusted=adjusted,
    ), angles
