"""What if a recorded split search had used other settings? Re-run it on its stored batch.

The search is re-run with the same `gaps` functions on the stored samples, with any of: another
significance level, another split test or multiple-testing correction, another candidate set (more sampled candidates, every visited state in the
region, an evenly spaced grid), another axis or another region. The report says which
decisions flip for the recorded candidates and where the chosen threshold moves.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from gaps.pooling import pool_window
from gaps.split_search import SplitSearchResult, evaluate_candidates, evaluate_thresholds, region_steps, sample_candidates
from gaps.split_test import CORRECTIONS, SPLIT_TESTS

from .memory import available, refuse_if_too_large
from .run import Run


@dataclass
class WhatIf:
    search_index: int
    iteration: int
    region: int
    axis: int
    alpha: float
    candidate_set: str
    recorded: SplitSearchResult
    result: SplitSearchResult
    flips: np.ndarray  # indices of recorded candidates whose validity flips (same candidates only)
    same_candidates: bool
    min_angles: int = 0  # candidates with fewer usable angles are not tested
    split_test: str = "angles"  # the what-if's test and correction
    correction: str = "none"
    recorded_test: str = "angles"  # the recorded search's
    recorded_correction: str = "none"
    window: int = 1  # the what-if's --split-window
    pooled_iterations: tuple[int, ...] = ()  # what the what-if pooled (empty: a single-batch search)
    window_note: str = ""  # when the record holds fewer batches than the window asks for

    def as_dict(self) -> dict:
        def side(r: SplitSearchResult) -> dict:
            return {
                "candidates": len(r.thresholds), "valid": int(r.test.valid.sum()), "found": r.found,
                "chosen_threshold": r.threshold if r.found else None,
                "selection_statistic": float(r.norm_left[r.chosen] + r.norm_right[r.chosen]) if r.found else None,
            }
        return {
            "search": self.search_index, "iteration": self.iteration, "region": self.region, "axis": self.axis,
            "alpha": self.alpha, "split_test": self.split_test, "correction": self.correction,
            "recorded_split_test": self.recorded_test, "recorded_correction": self.recorded_correction,
            "candidate_set": self.candidate_set, "split_window": self.window,
            "recorded_pooled_iterations": [] if self.recorded.pool is None else self.recorded.pool.iterations.tolist(),
            "pooled_iterations": list(self.pooled_iterations),
            "pool_ess": None if self.result.pool is None else self.result.pool.ess,
            "window_note": self.window_note, "recorded": side(self.recorded),
            "what_if": side(self.result), "same_candidates": self.same_candidates,
            "flipped_candidates": [int(i) for i in self.flips],
            "decision_flips": self.recorded.found != self.result.found,
            "threshold_moves": (self.recorded.found and self.result.found and self.recorded.threshold != self.result.threshold),
        }


def whatif(
    run: Run,
    search_index: int,
    *,
    alpha: float | None = None,
    split_test: str | None = None,
    correction: str | None = None,
    candidates: int | None = None,
    all_states: bool = False,
    grid: int | None = None,
    axis: int | None = None,
    region: int | None = None,
    seed: int = 0,
    window: int | None = None,
) -> WhatIf:
    """Re-run recorded search `search_index` (0-based, in record order) with changed settings.

    window: pool the last `window` batches of the search's convergence window (1: its own batch
    alone), as far as the record holds them (--record-batches all holds every batch;
    searches only those the recorded search pooled); default: the recorded run's."""
    searches = run.searches
    if not 0 <= search_index < len(searches):
        raise IndexError(f"search {search_index} is outside 0..{len(searches) - 1} ({len(searches)} searches recorded)")
    if sum(x is not None and x is not False for x in (candidates, grid, all_states or None)) > 1:
        raise ValueError("choose at most one of candidates, all_states and grid")
    s = searches[search_index]
    c = run.config
    k = s.iteration
    redone = run.recompute(k)
    batch, policy, grad = redone.iteration.batch, redone.policy, redone.grad
    if region is not None and not 0 <= region < policy.n_regions:
        raise ValueError(f"region {region} is outside 0..{policy.n_regions - 1} at iteration {k}")
    if axis is not None and not 0 <= axis < run.started.state_dim:
        raise ValueError(f"axis {axis} is outside 0..{run.started.state_dim - 1}")
    region = s.result.region if region is None else region
    axis = s.result.axis if axis is None else axis
    alpha = s.settings.alpha if alpha is None else alpha
    if not 0 < alpha < 1:
        raise ValueError(f"alpha must be in (0, 1); got {alpha}")
    p = run.started.params_per_region
    for name, value, choices in (("split test", split_test, SPLIT_TESTS), ("correction", correction, CORRECTIONS)):
        if value is not None and value not in choices:
            raise ValueError(f"{name} must be one of {', '.join(choices)}; got {value!r}")
    settings = replace(s.settings, alpha=alpha, test=split_test or s.settings.test,
                       correction=correction or s.settings.correction)
    window = c.split_window if window is None else window
    if window < 1:
        raise ValueError(f"split window must be >= 1; got {window}")
    pool, note = None, ""
    if window > 1:
        earlier = run.held_window(k, window)
        start = run.window_start(k)
        wanted = k - max(start, k - window + 1)
        if len(earlier) < wanted:
            note = (f"window {window} asks for iterations {k - wanted}..{k}; the record holds the batches of "
                    f"{k - len(earlier)}..{k} only")
        elif wanted < window - 1:
            note = f"the search's convergence window holds iterations {start}..{k} only ({wanted + 1} batches)"
        pool = pool_window(policy, k, batch, earlier, window, c.split_ess_floor, c.gamma, c.estimator, c.baseline,
                           s.settings.baseline_form)
        settings = replace(settings, window=window, ess_floor=c.split_ess_floor)
    else:
        settings = replace(settings, window=1)
    in_region = region_steps(batch, region)
    rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence(seed)))
    same_place = region == s.result.region and axis == s.result.axis
    trajectories = batch.n if pool is None else pool.batch.n  # (a pooled search holds the window's trajectories)
    if all_states:
        steps = np.argwhere(in_region).astype(np.int64)
        _refuse_what_does_not_fit(len(steps), trajectories, p, "--all-states")
        result = evaluate_candidates(batch, grad, region, p, axis, steps, settings, pool)
        label = f"all {len(steps)} visited states in the region"
    elif grid is not None:
        x = batch.states[:, :-1, axis][in_region]
        _refuse_what_does_not_fit(grid, trajectories, p, f"--grid {grid}")
        thresholds = np.linspace(x.min(), x.max(), grid + 1)[:-1] if len(x) else np.zeros(0)
        result = evaluate_thresholds(batch, grad, region, p, axis, thresholds, settings, pool=pool)
        label = f"grid of {grid} thresholds over the visited range"
    elif candidates is not None or not same_place:
        count = s.settings.candidates if candidates is None else candidates
        _refuse_what_does_not_fit(count, trajectories, p, f"--candidates {count}")
        steps = sample_candidates(in_region, c.gamma, count, rng)
        result = evaluate_candidates(batch, grad, region, p, axis, steps, settings, pool)
        label = f"{count} candidates sampled with seed {seed}"
    else:
        result = evaluate_candidates(batch, grad, region, p, axis, s.result.candidate_steps, settings, pool)
        label = "the recorded candidates"
    same = label == "the recorded candidates"
    flips = np.flatnonzero(result.test.valid != s.result.test.valid) if same else np.zeros(0, dtype=np.int64)
    pooled = () if pool is None else tuple(int(j) for j in pool.info.iterations)
    return WhatIf(search_index, k, region, axis, alpha, label, s.result, result, flips, same, s.settings.min_angles,
                  settings.test, settings.correction, s.settings.test, s.settings.correction, window, pooled, note)


BYTES_PER_CANDIDATE_TRAJECTORY = (60, 80)  # + per parameter of a region: a search's peak memory, measured


def _refuse_what_does_not_fit(candidates: int, trajectories: int, p: int, flag: str) -> None:
    """A search holds every candidate's per-trajectory left and right gradients and test terms at
    once (measured: 60 + 80 P bytes per candidate and trajectory, P parameters per region)."""
    per = trajectories * (BYTES_PER_CANDIDATE_TRAJECTORY[0] + BYTES_PER_CANDIDATE_TRAJECTORY[1] * p)
    have, _ = available()
    refuse_if_too_large(candidates * per, f"{flag} ({candidates} candidates x {trajectories} trajectories)",
                        f"at most about {max(have // per, 1)} candidates fit")


def plot_whatif(w: WhatIf, path) -> None:
    """PNG: the selection statistic along the thresholds, recorded vs what-if, and below it the CI
    lower bound of the mean angle (the angle test without correction, on both sides) or else the
    deciding p-values after the correction."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    by_angle = all((t, c) == ("angles", "none") for t, c in ((w.split_test, w.correction),
                                                            (w.recorded_test, w.recorded_correction)))
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(8, 6.5), sharex=True, constrained_layout=True)
    p_values = [r.test.p_adjusted for r in (w.recorded, w.result) if r.test.p_adjusted is not None]
    finite = np.concatenate([p[np.isfinite(p)] for p in p_values] + [np.ones(1)])
    p_floor = min(1e-3, 0.3 * max(float(finite.min()), 1e-300))
    below = -0.35 if by_angle else p_floor / 10  # where untested / undefined candidates are drawn, apart from the rest
    styles = (("recorded", w.recorded, dict(marker="o", s=46, facecolors="none", linewidths=1.3)),
              ("what-if", w.result, dict(marker="x", s=22, linewidths=1.0)))
    for name, r, style in styles:
        stat = r.norm_left + r.norm_right
        if by_angle:
            value = r.test.ci_low
            defined = (r.test.n_angles >= w.min_angles) & np.isfinite(value)
        else:  # records before issue 11, part 4 have no p-values: all drawn as untested
            value = r.test.p_adjusted if r.test.p_adjusted is not None else np.full(len(stat), np.nan)
            defined = np.isfinite(value)
            value = np.maximum(value, p_floor)
        colour = np.where(r.test.valid, "tab:green", np.where(defined, "tab:red", "tab:gray"))
        colour_kw = "edgecolors" if style.get("facecolors") == "none" else "c"
        top.scatter(r.thresholds, stat, **{colour_kw: colour}, **style,
                    label=f"{name}: {int(r.test.valid.sum())} valid, {int((~defined).sum())} untested or undefined")
        bottom.scatter(r.thresholds[defined], value[defined], **{colour_kw: colour[defined]}, **style)
        bottom.scatter(r.thresholds[~defined], np.full(int((~defined).sum()), below), **{colour_kw: "tab:gray"}, **style)
        if r.found:
            top.axvline(r.threshold, color="tab:red" if name == "what-if" else "tab:blue", ls="--", lw=1,
                        label=f"{name} split at {r.threshold:.4g}")
    x0 = bottom.get_xlim()[0]
    if by_angle:
        bottom.axhline(np.pi / 2, color="k", lw=0.8)
        bottom.axhline(below / 2, color="0.7", lw=0.6, ls=":")
        bottom.text(x0, np.pi / 2, " pi/2: valid above", va="bottom", fontsize=8)
        bottom.text(x0, below, f" fewer than {w.min_angles} angles, or interval undefined", va="bottom", fontsize=8,
                    color="0.4")
        bottom.set_ylim(below - 0.25, np.pi + 0.1)
        bottom.set_ylabel("CI lower bound of the mean angle")
    else:
        bottom.set_yscale("log")
        bottom.axhline(w.alpha, color="k", lw=0.8)
        bottom.axhline(p_floor / 3, color="0.7", lw=0.6, ls=":")
        bottom.text(x0, w.alpha, " alpha: valid below", va="bottom", fontsize=8)
        bottom.text(x0, below, " not tested (too little support)", va="bottom", fontsize=8, color="0.4")
        bottom.set_ylim(below / 3, 2.0)
        bottom.set_ylabel("p-value after the correction")
    top.set_ylabel("||g_left|| + ||g_right||")
    bottom.set_xlabel(f"threshold on axis {w.axis} (region {w.region})")
    def batches(pool_size: int) -> str:  # (a pooled search, --split-window)
        return f", {pool_size} batches" if pool_size > 1 else ""

    recorded_pool = 0 if w.recorded.pool is None else len(w.recorded.pool.iterations)
    top.set_title(f"search {w.search_index} at iteration {w.iteration}: alpha {w.alpha}, {w.candidate_set}\n"
                  f"circles recorded ({w.recorded_test}/{w.recorded_correction}{batches(recorded_pool)}), crosses "
                  f"what-if ({w.split_test}/{w.correction}{batches(len(w.pooled_iterations))})"
                  + ("\n" if recorded_pool > 1 or w.pooled_iterations else "; ")
                  + "green valid, red invalid, grey untested", fontsize=9)
    top.legend(fontsize=8)
    fig.savefig(path, dpi=110)
    plt.close(fig)
