"""Is a recorded split decision more than chance? Re-run the test under a null built from the samples.

For every recorded search, the per-trajectory left/right gradients of its recorded candidates
are recomputed from the stored batch (the same `gaps` code as training: `Run.recompute`, the
record's zero rule), and the recorded test (or another one) is re-run `draws` times on a null
version of them:

* ``sign-flip``: each trajectory's right gradient times a random sign, the same signs for
  every candidate of the search. E[s g_r] = 0, so <E g_l, E s g_r> = 0 for every candidate:
  the boundary of every test's null (no direction is preferred), with the dependence between
  candidates (they share trajectories) kept.
* ``permute``: the right gradients re-paired with a random permutation of the trajectories
  (the same for every candidate), which breaks the pairing of a trajectory's left and right
  gradients but keeps the marginals.

Per search: the observed number of valid candidates and its null distribution. For the run:
searches with a valid candidate, observed against expected under the null and a z-score
(searches are independent given the samples, so the null count is a sum of Bernoulli(p_s)),
valid candidates per tested candidate (observed and under the null), and for the splits that
were applied how often a null draw of the same search would have split too.

Randomness: search s uses SeedSequence(seed, spawn_key=(s,)), so the result is exact under a
given seed and does not depend on which other searches are analysed. Draws are evaluated in
chunks, all candidates and draws of a chunk at once (`gaps.split_test.decide`). The angle test
under sign flips takes a shortcut that changes nothing but the summation order: negating a
right gradient swaps the two norms of Kahan's angle formula exactly, so each trajectory has
just two possible angles, computed once, and the sums of their cosines and sines over a draw's
signs are one matrix product (their rounding differs from summing the drawn angles directly by
~1e-15 relative); the inner-product test takes its sums over trajectories the same way
(`inner_product_test(..., signs=)`). The permutation null is evaluated directly.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from gaps.pooling import pool_window
from gaps.split_search import side_gradients
from gaps.split_test import (
    CORRECTIONS,
    SPLIT_TESTS,
    SplitTestSettings,
    AngleTest,
    angle_statistics,
    decide,
    decision,
    inner_product_test,
    kahan_norms,
)

from .memory import refuse_if_too_large
from .run import Run

NULLS = ("sign-flip", "permute")
MAX_DRAWS = 100_000
CHUNK_ELEMENTS = 4_000_000  # draws x candidates x trajectories x P per chunk (~32 MB of float64)


@dataclass(frozen=True)
class SearchGradients:
    """The recomputed inputs of one recorded search's test (K candidates, N trajectories)."""

    left: np.ndarray  # (K, N, P), unweighted
    right: np.ndarray
    zero_left: np.ndarray  # (K, N) bool, by the record's zero rule
    zero_right: np.ndarray
    weights: np.ndarray | None = None  # (N,) importance weights of a pooled search (N: its pooled trajectories)


class MissingBatches(ValueError):
    """A pooled search whose earlier batches the record does not hold."""


def search_gradients(run: Run, search, recomputed=None) -> SearchGradients:
    """Left/right gradients of a recorded search's candidates, recomputed from its stored batch
    (a pooled search: from the batches it pooled, with their importance weights)."""
    redone = recomputed or run.recompute(search.iteration)
    batch, grad = redone.iteration.batch, redone.grad
    r, p = search.result, run.started.params_per_region
    rule = search.settings.zero_rule
    if r.pool is None:
        block = slice(r.region * p, (r.region + 1) * p)
        g = side_gradients(batch, grad.step_terms[:, :, block], grad.rounding_scale_block(block, rule), r.region,
                           r.axis, r.thresholds, rule)
        return SearchGradients(*g)
    earlier = run.window_batches(search)
    if earlier is None:
        raise MissingBatches(f"search at iteration {search.iteration} pooled iterations "
                             f"{r.pool.iterations[0]}..{search.iteration}, whose batches the record does not hold all of")
    c = run.config
    pool = pool_window(redone.policy, search.iteration, batch, earlier, len(earlier) + 1, search.settings.ess_floor,
                       c.gamma, c.estimator, c.baseline, search.settings.baseline_form)
    if not np.array_equal(pool.info.iterations, r.pool.iterations):
        raise MissingBatches(f"search at iteration {search.iteration}: the pool recomputed from the record differs "
                             "from the recorded one (gaps replay recheck shows why)")
    terms = pool.region_terms(r.region, p)
    g = side_gradients(pool.batch, terms.step_terms, terms.rounding_scale_block(slice(None), rule), r.region, r.axis,
                       r.thresholds, rule)
    return SearchGradients(*g, weights=pool.weights)


def null_valid_counts(g: SearchGradients, settings: SplitTestSettings, null: str, draws: int,
                      rng: np.random.Generator) -> np.ndarray:
    """(draws,) number of valid candidates in each null draw of one search."""
    if null not in NULLS:
        raise ValueError(f"unknown null {null!r}; choose one of {', '.join(NULLS)}")
    k, n, p = g.left.shape
    if k == 0:
        return np.zeros(draws, dtype=np.int64)
    refuse_if_too_large(8 * draws * n, f"{draws} draws x {n} trajectories", "ask for fewer --draws")  # (the transforms)
    if null == "sign-flip":
        transform = rng.choice(np.array([-1.0, 1.0]), size=(draws, n))
    else:
        transform = rng.permuted(np.tile(np.arange(n), (draws, 1)), axis=1)
    chunk = max(1, CHUNK_ELEMENTS // max(k * n * p, 1))  # draws at once: memory stays bounded at any --draws
    weighted = (g.left, g.right) if g.weights is None else (g.left * g.weights[:, None], g.right * g.weights[:, None])
    counts = np.empty(draws, dtype=np.int64)
    for start in range(0, draws, chunk):
        t = transform[start:start + chunk]
        d = len(t)
        if null == "sign-flip" and settings.test == "angles":
            counts[start:start + d] = decision(settings, _sign_flip_angle_test(g, settings, t > 0), None)[0].sum(axis=-1)
            continue
        if null == "sign-flip":
            ip = inner_product_test(*weighted, g.zero_left, g.zero_right, signs=t)
            counts[start:start + d] = decision(settings, None, ip)[0].sum(axis=-1)
            continue
        left = np.broadcast_to(g.left, (d, k, n, p))
        zero_left = np.broadcast_to(g.zero_left, (d, k, n))
        right = g.right[:, t].transpose(1, 0, 2, 3)  # (d, k, n, p): trajectory i gets t[i]'s
        zero_right = g.zero_right[:, t].transpose(1, 0, 2)
        if g.weights is not None:  # pair i weighs w_i; its right gradient keeps its own weight w_t[i]
            right = right * (g.weights[t] / g.weights[None, :])[:, None, :, None]
        counts[start:start + d] = decide(left, right, zero_left, zero_right, settings, g.weights).sum(axis=-1)
    return counts


def _sign_flip_angle_test(g: SearchGradients, settings: SplitTestSettings, keep: np.ndarray) -> AngleTest:
    """The angle test under sign flips (keep (D, N): the sign is +1), all draws at once: (D, K)."""
    difference, total, nonzero = kahan_norms(g.left, g.right)
    usable = nonzero & ~g.zero_left & ~g.zero_right  # (K, N)
    kept = 2.0 * np.arctan2(difference, total)  # the angle with +right, and with -right:
    flipped = 2.0 * np.arctan2(total, difference)
    cos_k, cos_f = np.where(usable, np.cos(kept), 0.0), np.where(usable, np.cos(flipped), 0.0)
    sin_k, sin_f = np.where(usable, np.sin(kept), 0.0), np.where(usable, np.sin(flipped), 0.0)
    support = np.broadcast_to(usable.sum(axis=1), (len(keep), len(usable)))
    if g.weights is not None:  # the weighted resultant and effective size (`weighted_angle_sums`)
        w = np.where(usable, g.weights, 0.0)
        cos_k, cos_f, sin_k, sin_f = (w * x for x in (cos_k, cos_f, sin_k, sin_f))
        total, squares = w.sum(axis=1), (w * w).sum(axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            n_e = np.where(total > 0, total * total / squares, 0.0)
            scale = np.where(total > 0, n_e / total, 0.0)
    e = keep.astype(float)  # (D, N)
    c = cos_f.sum(axis=1)[None, :] + e @ (cos_k - cos_f).T  # (D, K)
    s = sin_f.sum(axis=1)[None, :] + e @ (sin_k - sin_f).T
    chosen = np.where(keep[:, None, :], kept[None], flipped[None])  # (D, K, N)
    high = np.where(usable[None], chosen, -np.inf).max(axis=2)
    low = np.where(usable[None], chosen, np.inf).min(axis=2)
    equal = (support > 0) & (high == low)
    if g.weights is None:
        return angle_statistics(support, c, s, equal, settings.alpha, settings.min_angles)
    n = np.broadcast_to(n_e, c.shape)
    return angle_statistics(n, c * scale, s * scale, equal, settings.alpha, settings.min_angles, support=support)


@dataclass
class SearchCalibration:
    index: int  # the search in record order
    iteration: int
    attempt: int
    region: int
    axis: int
    candidates: int
    tested: int  # candidates with enough support for the test
    observed_valid: int
    recorded_valid: int  # the record's own count (differs when another test is calibrated)
    applied: bool  # this search's split was applied
    null_valid: np.ndarray = field(repr=False)  # (draws,)

    @property
    def null_found_rate(self) -> float:
        return float(np.mean(self.null_valid > 0))

    @property
    def null_p(self) -> float:
        """P_null(#valid >= observed): how often a null draw gives as many valid candidates."""
        return float(np.mean(self.null_valid >= self.observed_valid))

    def as_dict(self) -> dict:
        q = np.quantile(self.null_valid, [0.05, 0.5, 0.95]) if len(self.null_valid) else [np.nan] * 3
        return {
            "search": self.index, "iteration": self.iteration, "attempt": self.attempt, "region": self.region,
            "axis": self.axis, "candidates": self.candidates, "tested": self.tested,
            "observed_valid": self.observed_valid, "recorded_valid": self.recorded_valid, "applied": self.applied,
            "null_mean_valid": float(np.mean(self.null_valid)), "null_valid_q05_q50_q95": [float(x) for x in q],
            "null_found_rate": self.null_found_rate, "null_p": self.null_p,
        }


@dataclass
class Calibration:
    path: str
    null: str
    draws: int
    seed: int
    split_test: str
    correction: str
    alpha: float
    searches: list[SearchCalibration]

    def summary(self) -> dict:
        s = self.searches
        found = np.array([x.observed_valid > 0 for x in s], dtype=float)
        p_null = np.array([x.null_found_rate for x in s])
        expected = float(p_null.sum())
        sd = float(np.sqrt((p_null * (1 - p_null)).sum()))
        observed = float(found.sum())
        tested = sum(x.tested for x in s)
        valid = sum(x.observed_valid for x in s)
        null_valid = float(sum(np.mean(x.null_valid) for x in s))
        applied = [x for x in s if x.applied]
        return {
            "path": self.path, "null": self.null, "draws": self.draws, "seed": self.seed,
            "split_test": self.split_test, "correction": self.correction, "alpha": self.alpha,
            "searches": len(s), "searches_with_valid": int(observed), "null_expected": expected, "null_sd": sd,
            "z": (observed - expected) / sd if sd > 0 else (0.0 if observed == expected else float("inf")),
            "candidates_tested": tested, "valid": valid,
            "valid_rate": valid / tested if tested else float("nan"),
            "null_valid_rate": null_valid / tested if tested else float("nan"),
            "applied_splits": len(applied),
            "applied_null_split_rate": float(np.mean([x.null_found_rate for x in applied])) if applied else None,
            "applied_null_p": [x.null_p for x in applied],
        }

    def as_dict(self) -> dict:
        return {**self.summary(), "per_search": [x.as_dict() for x in self.searches]}


def calibrate(run: Run, null: str = "sign-flip", draws: int = 200, seed: int = 0, *, split_test: str | None = None,
              correction: str | None = None, alpha: float | None = None) -> Calibration:
    """Observed vs null valid candidates for every recorded search; the recorded test unless
    another one (split_test, correction, alpha) is asked for."""
    if null not in NULLS:
        raise ValueError(f"unknown null {null!r}; choose one of {', '.join(NULLS)}")
    if not 1 <= draws <= MAX_DRAWS:
        raise ValueError(f"draws must be in 1..{MAX_DRAWS}; got {draws}")
    if seed < 0:
        raise ValueError(f"seed must be >= 0; got {seed}")
    for name, value, choices in (("split test", split_test, SPLIT_TESTS), ("correction", correction, CORRECTIONS)):
        if value is not None and value not in choices:
            raise ValueError(f"{name} must be one of {', '.join(choices)}; got {value!r}")
    if alpha is not None and not 0 < alpha < 1:
        raise ValueError(f"alpha must be in (0, 1); got {alpha}")
    searches = run.searches
    applied = {(s.iteration, s.threshold) for s in run.splits}
    out: list[SearchCalibration] = []
    cache: dict[int, object] = {}
    for index, s in enumerate(searches):
        settings = replace(s.settings, test=split_test or s.settings.test, correction=correction or s.settings.correction,
                           alpha=s.settings.alpha if alpha is None else alpha)
        if s.iteration not in cache:
            cache = {s.iteration: run.recompute(s.iteration)}  # the searches of one iteration share it
        g = search_gradients(run, s, cache[s.iteration])
        observed = decide(g.left, g.right, g.zero_left, g.zero_right, settings, g.weights)
        tested = _tested(g, settings)
        rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence(seed, spawn_key=(index,))))
        counts = null_valid_counts(g, settings, null, draws, rng)
        out.append(SearchCalibration(
            index, s.iteration, s.attempt, s.result.region, s.result.axis, len(s.result.thresholds), tested,
            int(observed.sum()), int(s.result.test.valid.sum()),
            s.result.found and (s.iteration, s.result.threshold) in applied, counts))
    last = searches[-1].settings if searches else run.started.split_test
    return Calibration(str(run.path), null, draws, seed, split_test or last.test, correction or last.correction,
                       last.alpha if alpha is None else alpha, out)


def _tested(g: SearchGradients, settings: SplitTestSettings) -> int:
    """Candidates with the support the test needs (the denominator of the valid rates)."""
    if settings.test == "angles":
        support = (~(g.zero_left | g.zero_right)).sum(axis=1)
    else:
        support = np.minimum((~g.zero_left).sum(axis=1), (~g.zero_right).sum(axis=1))
    return int((support >= settings.min_angles).sum())


def plot_calibration(c: Calibration, path) -> None:
    """PNG: valid candidates per search, observed (dots; red: the record split at this search) against the
    null's 5-95% band and mean."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = c.searches
    x = np.arange(len(s))
    fig, ax = plt.subplots(figsize=(max(6.0, min(18.0, 0.12 * len(s) + 4)), 4), constrained_layout=True)
    if s:
        q = np.array([np.quantile(v.null_valid, [0.05, 0.5, 0.95]) for v in s])
        mean = np.array([np.mean(v.null_valid) for v in s])
        ax.bar(x, q[:, 2] - q[:, 0], bottom=q[:, 0], width=0.8, color="tab:gray", alpha=0.3, label="null 5-95%")
        ax.hlines(mean, x - 0.4, x + 0.4, color="tab:gray", lw=1.5, label="null mean")
        obs = np.array([v.observed_valid for v in s])
        applied = np.array([v.applied for v in s])
        ax.scatter(x[~applied], obs[~applied], s=14, color="tab:blue", label="observed", zorder=3)
        ax.scatter(x[applied], obs[applied], s=22, color="tab:red", label="observed; the record split here", zorder=4)
    d = c.summary()
    ax.set_xlabel("search (record order)")
    ax.set_ylabel("valid candidates")
    ax.xaxis.get_major_locator().set_params(integer=True)
    ax.set_xlim(-0.5, max(len(s), 1) - 0.5)
    ax.set_title(f"{c.split_test}/{c.correction}, alpha {c.alpha}, {c.null} null ({c.draws} draws, seed {c.seed})\n"
                 f"{d['searches_with_valid']} of {d['searches']} searches with a valid candidate; null expects "
                 f"{d['null_expected']:.1f}, z = {d['z']:+.2f}", fontsize=9)
    ax.legend(fontsize=8)
    fig.savefig(path, dpi=110)
    plt.close(fig)
