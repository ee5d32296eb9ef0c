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

from dataclasses import dataclass

import numpy as np

HALF_PI = np.pi / 2
UNIT_ROUNDOFF = 2.0**-53
ZERO_RULES = ("rounding-bound", "exact")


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
        angle = 2.0 * np.arctan2(np.linalg.norm(a - b, axis=-1), np.linalg.norm(a + b, axis=-1))
    return np.where(nonzero, angle, np.nan)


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


def angle_test(angles: np.ndarray, alpha: float, min_angles: int) -> AngleTest:
    """Appendix B on each row of `angles` (K, N); NaN entries are excluded trajectories."""
    angles = np.atleast_2d(angles)
    usable = ~np.isnan(angles)
    n = usable.sum(axis=1)
    c = np.where(usable, np.cos(angles), 0.0).sum(axis=1)
    s = np.where(usable, np.sin(angles), 0.0).sum(axis=1)
    r = np.hypot(c, s)
    # Equal angles have R = n exactly; summing cosines and sines can leave R a rounding error
    # below n, which arccos near 1 would turn into a spurious ~1e-8 interval width.
    equal = (n > 0) & (np.nanmax(np.where(usable, angles, -np.inf), axis=1, initial=-np.inf)
                       == np.nanmin(np.where(usable, angles, np.inf), axis=1, initial=np.inf))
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
    valid = (n >= min_angles) & (p < alpha) & defined & (ci_low > HALF_PI)
    return AngleTest(
        n_angles=n,
        resultant_length=np.where(n > 0, rbar, np.nan),
        rayleigh_statistic=np.where(n > 0, z, np.nan),
        rayleigh_p=np.where(n > 0, p, np.nan),
        mean_angle=np.where(n > 0, mean, np.nan),
        ci_low=ci_low,
        ci_high=ci_high,
        valid=valid,
    )
