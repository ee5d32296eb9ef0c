"""Policy-gradient estimators: GPOMDP (eq. 2) and REINFORCE, with the optimal baseline (eq. 39).

Both are computed in *per-step* form, which is what makes the split search cheap:

    g_i = sum_t phi_{i,t},   phi_{i,t} = score_{i,t} * G_{i,t}

For GPOMDP, G_{i,t} = sum_{j >= t} (w_{i,j} - b_j) with w_{i,j} = gamma^j r_{i,j} is the
baselined reward-to-go (swap the two sums of eq. 39); for REINFORCE, G_{i,t} = R_i - b. The
baseline is per time step j (GPOMDP) and per parameter component h, computed from the batch:

    b_j^h = sum_i c_{i,j,h}^2 w_{i,j} / sum_i c_{i,j,h}^2,   c_{i,j} = sum_{t <= j} score_{i,t}

Baseline form (`baseline_form`, recorded in `SplitTestSettings.baseline_form`):

* ``centred`` (default): the same weighted mean, computed around a reference reward taken
  from the weighted set, w_ref = max_i {w_{i,j} : c_{i,j,h}^2 > 0}:

      b_j^h = w_ref + sum_i c^2 (w_{i,j} - w_ref) / sum_i c^2.

  Algebraically identical; but when every weighted trajectory has the same reward at step j
  (Minigolf's -1 per step), w - w_ref is exactly 0, so b = w exactly and w - b = 0 exactly: a
  trajectory seen only at such steps gets an exactly zero gradient, as in exact arithmetic.
  The plain quotient leaves a residue of about one ulp there, whose sign the split test would
  read as an angle of 0 or pi (issue 11).
* ``weighted-mean``: the plain quotient, as recorded before issue 11 (``gaps replay recheck``
  of older records uses it).

Steps after an episode ended (alive False) contribute nothing. Because the baseline of a
region's parameters is reused unchanged by its two children, re-binning the per-step terms
phi by split side gives left + right = parent exactly on the samples (Lemma 3.1).

`GradientEstimate.rounding_scale` bounds the float64 rounding error of any partial sum of the
per-step terms (used by the split test's zero rule, see `gaps.split_test`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

ESTIMATORS = ("gpomdp", "reinforce")
BASELINES = ("optimal", "none")
BASELINE_FORMS = ("centred", "weighted-mean")


@dataclass(frozen=True)
class GradientEstimate:
    mean: np.ndarray  # (D,)   the estimate of grad J
    per_trajectory: np.ndarray  # (N, D) g_i; mean = per_trajectory.mean(0)
    baseline: np.ndarray  # (H, D) for GPOMDP, (1, D) for REINFORCE
    step_terms: np.ndarray  # (N, H, D) phi; per_trajectory = step_terms.sum(1)
    # Inputs kept for `rounding_scale` (computed only when a split search asks for it).
    scores: np.ndarray | None = field(default=None, repr=False, compare=False)  # (N, H, D), 0 where dead
    discounted_rewards: np.ndarray | None = field(default=None, repr=False, compare=False)  # (N, H) w
    alive: np.ndarray | None = field(default=None, repr=False, compare=False)  # (N, H)
    estimator: str = field(default="gpomdp", repr=False, compare=False)

    @cached_property
    def rounding_scale(self) -> np.ndarray:
        """(N, H, D) M_{i,t,h} >= 0: the float64 error of a sum of phi_{i,t,h} over any set of
        steps t, relative to exact arithmetic on the same inputs, is at most gamma_n * (sum of
        M over those steps) for n = 2N + 4H + 16 (derivation: `gaps.split_test`).

        M_{i,t,h} = |score_{i,t,h}| * sum_{j >= t} (|w_{i,j}| + 3 W_j), W_j = max_i |w_{i,j}|
        (GPOMDP); for REINFORCE the sum runs over all j and W = max_i sum_j |w_{i,j}|.
        """
        if self.scores is None or self.discounted_rewards is None or self.alive is None:
            raise ValueError("this GradientEstimate was built without its inputs; rounding_scale needs them")
        a = np.abs(self.discounted_rewards)  # dead steps are 0
        if self.estimator == "gpomdp":
            per_step = np.where(self.alive, a + 3.0 * a.max(axis=0, initial=0.0)[None, :], 0.0)
            to_go = np.cumsum(per_step[:, ::-1], axis=1)[:, ::-1]
        else:
            total = a.sum(axis=1)
            to_go = np.broadcast_to((total + 3.0 * total.max(initial=0.0))[:, None], a.shape)
        return np.abs(self.scores) * to_go[..., None]

    def rounding_scale_block(self, block: slice, zero_rule: str) -> np.ndarray | None:
        """`rounding_scale` of a block of components, or None under the exact zero rule (which needs none)."""
        return None if zero_rule == "exact" else self.rounding_scale[:, :, block]


def _safe_ratio(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    out = np.zeros_like(num)
    np.divide(num, den, out=out, where=den > 0)
    return out


def _cumsum_steps(x: np.ndarray, reverse: bool = False) -> np.ndarray:
    """np.cumsum(x, axis=1) of (N, H, D), or the reverse (sums over t' >= t), C-contiguous.

    The same additions in the same order either way; for few steps and many components a
    loop over the steps is faster than numpy's accumulate along a middle axis, which runs one
    inner loop per (trajectory, component).
    """
    n, h, d = x.shape
    if h * 50 >= n * d:
        return np.cumsum(x, axis=1) if not reverse else np.ascontiguousarray(np.cumsum(x[:, ::-1], axis=1)[:, ::-1])
    out = np.empty_like(x)
    steps = range(h - 2, -1, -1) if reverse else range(1, h)
    before = 1 if reverse else -1
    first = h - 1 if reverse else 0
    out[:, first] = x[:, first]
    for t in steps:
        np.add(out[:, t + before], x[:, t], out=out[:, t])
    return out


def _reference(weights: np.ndarray, values: np.ndarray) -> np.ndarray:
    """max_i {values_i : weights_i > 0} over axis 0 (0 where nothing is weighted)."""
    ref = np.where(weights > 0, values, -np.inf).max(axis=0)
    return np.where(np.isfinite(ref), ref, 0.0)


def estimate_gradient(
    scores: np.ndarray,
    rewards: np.ndarray,
    alive: np.ndarray,
    gamma: float,
    estimator: str = "gpomdp",
    baseline: str = "optimal",
    baseline_form: str = "centred",
    weights: np.ndarray | None = None,
) -> GradientEstimate:
    """Gradient estimate from per-step scores (N, H, D), rewards (N, H) and alive (N, H).

    weights (N,) > 0: importance weights of trajectories drawn by other policies (a pooled split
    search, `gaps.pooling`). The baseline is then the importance-weighted one (c^2 times the
    weight in both sums), `mean` is the weighted mean sum_i w_i g_i / N, and `per_trajectory`
    and `step_terms` stay *unweighted* (g_i, phi_i): the caller weights them where it needs
    to, so that which side gradients are zero does not depend on the weights."""
    if baseline not in BASELINES:
        raise ValueError(f"unknown baseline {baseline!r}; choose one of {BASELINES}")
    if baseline_form not in BASELINE_FORMS:
        raise ValueError(f"unknown baseline form {baseline_form!r}; choose one of {BASELINE_FORMS}")
    n, h, d = scores.shape
    live = alive[..., None]
    # Masking where every step was taken would copy the same values: skip it then.
    all_alive = bool(alive.all())
    s = scores if all_alive else np.where(live, scores, 0.0)
    w = (rewards if all_alive else np.where(alive, rewards, 0.0)) * gamma ** np.arange(h)  # discounted rewards (N, H)
    centred = baseline_form == "centred"
    if estimator == "gpomdp":
        if baseline == "optimal":
            c2 = _cumsum_steps(s) ** 2  # (N, H, D)
            if not all_alive:
                c2 *= live
            if weights is not None:
                c2 *= weights[:, None, None]
            den = c2.sum(axis=0)
            if centred:
                ref = _reference(c2, w[..., None])  # (H, D)
                b = ref + _safe_ratio(np.einsum("nhd,nhd->hd", c2, w[..., None] - ref), den)
            else:
                b = _safe_ratio(np.einsum("nhd,nh->hd", c2, w), den)
        else:
            b = np.zeros((h, d))
        adv = w[..., None] - b if all_alive else np.where(live, w[..., None] - b, 0.0)
        to_go = _cumsum_steps(adv, reverse=True)
    elif estimator == "reinforce":
        ret = w.sum(axis=1)
        if baseline == "optimal":
            c2 = s.sum(axis=1) ** 2  # (N, D)
            if weights is not None:
                c2 *= weights[:, None]
            den = c2.sum(axis=0)
            if centred:
                ref = _reference(c2, ret[:, None])  # (D,)
                b = (ref + _safe_ratio((c2 * (ret[:, None] - ref)).sum(axis=0), den))[None, :]
            else:
                b = _safe_ratio((c2 * ret[:, None]).sum(axis=0), den)[None, :]
        else:
            b = np.zeros((1, d))
        to_go = (ret[:, None] - b)[:, None, :]
    else:
        raise ValueError(f"unknown estimator {estimator!r}; choose one of {ESTIMATORS}")
    phi = s * to_go
    per_traj = phi.sum(axis=1)
    mean = per_traj.mean(axis=0) if weights is None else (weights[:, None] * per_traj).mean(axis=0)
    return GradientEstimate(mean, per_traj, b, phi, s, w, alive, estimator)
