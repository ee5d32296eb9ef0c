"""The split test of Appendix B: do the left and right gradients point in opposite directions?

For one candidate split, each trajectory i gives a left gradient g_l_i and a right gradient
g_r_i (Lemma 3.1). Their angle theta_i in [0, pi] forms a sample of angles; the candidate is
*valid* when

1. at least ``min_angles`` trajectories give an angle (see "Edge cases");
2. the Rayleigh test rejects uniformity at level alpha. Its statistic 2 R^2 / n is, under the
   null, asymptotically chi^2 with **2** degrees of freedom (Mardia & Jupp, Directional Statistics). The
   paper's eq. 34 writes 1 degree of freedom; we use 2, so p = P(chi2_2 > 2R^2/n) = exp(-R^2/n);
3. the approximate 100(1 - alpha)% confidence interval of the von Mises mean direction (eqs.
   36-37, which use chi^2 with 1 degree of freedom, as in Zar's Biostatistical
   Analysis) lies in (pi/2, pi].

All functions work on K candidates at once: arrays of shape (K, N, P) in, (K,) out.

Edge cases (decided here, recorded with every search):

* A trajectory whose left or right gradient is exactly zero (typically it never visited that
  side of the split) has no angle; it is excluded, and ``n_angles`` counts what is left.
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
from scipy import stats

HALF_PI = np.pi / 2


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
    chi = stats.chi2.ppf(1.0 - alpha, df=1)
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
