"""Policy-gradient estimators: GPOMDP (eq. 2) and REINFORCE, with the optimal baseline (eq. 39).

Both are computed in *per-step* form, which is what makes the split search cheap:

    g_i = sum_t phi_{i,t},   phi_{i,t} = score_{i,t} * G_{i,t}

For GPOMDP, G_{i,t} = sum_{j >= t} (gamma^j r_{i,j} - b_{j}) is the baselined reward-to-go
(swap the two sums of eq. 39); for REINFORCE, G_{i,t} = R_i - b. The baseline is per time step
j (GPOMDP) and per parameter component, computed from the batch itself:

    b_j^h = sum_i c_{i,j,h}^2 gamma^j r_{i,j} / sum_i c_{i,j,h}^2,   c_{i,j} = sum_{t <= j} score_{i,t}

Steps after an episode ended (alive False) contribute nothing. Because the baseline of a
region's parameters is reused unchanged by its two children, re-binning the per-step terms
phi by split side gives left + right = parent exactly on the samples (Lemma 3.1).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

ESTIMATORS = ("gpomdp", "reinforce")
BASELINES = ("optimal", "none")


@dataclass(frozen=True)
class GradientEstimate:
    mean: np.ndarray  # (D,)   the estimate of grad J
    per_trajectory: np.ndarray  # (N, D) g_i; mean = per_trajectory.mean(0)
    baseline: np.ndarray  # (H, D) for GPOMDP, (1, D) for REINFORCE
    step_terms: np.ndarray  # (N, H, D) phi; per_trajectory = step_terms.sum(1)


def _safe_ratio(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    out = np.zeros_like(num)
    np.divide(num, den, out=out, where=den > 0)
    return out


def estimate_gradient(
    scores: np.ndarray,
    rewards: np.ndarray,
    alive: np.ndarray,
    gamma: float,
    estimator: str = "gpomdp",
    baseline: str = "optimal",
) -> GradientEstimate:
    """Gradient estimate from per-step scores (N, H, D), rewards (N, H) and alive (N, H)."""
    if baseline not in BASELINES:
        raise ValueError(f"unknown baseline {baseline!r}; choose one of {BASELINES}")
    n, h, d = scores.shape
    live = alive[..., None]
    s = np.where(live, scores, 0.0)
    w = np.where(alive, rewards, 0.0) * gamma ** np.arange(h)  # discounted rewards (N, H)
    if estimator == "gpomdp":
        if baseline == "optimal":
            c2 = np.cumsum(s, axis=1) ** 2  # (N, H, D)
            c2 *= live
            b = _safe_ratio(np.einsum("nhd,nh->hd", c2, w), c2.sum(axis=0))
        else:
            b = np.zeros((h, d))
        adv = np.where(live, w[..., None] - b, 0.0)
        to_go = np.cumsum(adv[:, ::-1], axis=1)[:, ::-1]
    elif estimator == "reinforce":
        ret = w.sum(axis=1)
        if baseline == "optimal":
            c2 = s.sum(axis=1) ** 2  # (N, D)
            b = _safe_ratio((c2 * ret[:, None]).sum(axis=0), c2.sum(axis=0))[None, :]
        else:
            b = np.zeros((1, d))
        to_go = (ret[:, None] - b)[:, None, :]
    else:
        raise ValueError(f"unknown estimator {estimator!r}; choose one of {ESTIMATORS}")
    phi = s * to_go
    per_traj = phi.sum(axis=1)
    return GradientEstimate(per_traj.mean(axis=0), per_traj, b, phi)
