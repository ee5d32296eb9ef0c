"""Re-check every recorded split decision from the stored samples (Lemma 3.1).

For each iteration with split searches, the gradient is recomputed from the stored batch
with the same `gaps` code, the expansion procedure itself (`gaps.train.expand`) is run again
on it — same region ranking, same axis order, same candidate draws (the run's seed and the
iteration's search stream) — and every statistic of every search, the decision and the
post-split gradient are compared with the record. Expected: exact equality. The timing of the
attempts is re-derived too: the convergence statistic of every iteration is recomputed from
the recorded gradients, and attempts must happen exactly where the run's rules call for one.
Lemma 3.1 (left + right = parent, per trajectory) is checked for every candidate.

Records written before issue 11 used another numerical convention (a plain weighted-mean
baseline and the exactly-zero rule of the split test, `gaps.split_test`); the reader fills it in
for them, the recomputation uses it, and the report says which convention the record used.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from gaps.convergence import ConvergenceTest
from gaps.events import ListRecorder, SplitSearched
from gaps.optim import make_optimizer, scheduled_step
from gaps.pooling import WindowBatch
from gaps.split_search import candidate_gradients, region_steps
from gaps.train import expand

from recorders.platform_info import compare as compare_platforms
from recorders.platform_info import describe as describe_platform

from .rounding import ULP_BOUND, Discrepancy, RoundingSummary, compare_values
from .run import Recomputed, Run, recompute


Difference = Discrepancy  # the name callers used before values and decisions were told apart


@dataclass
class RecheckReport:
    path: str
    iterations: int = 0
    rederived: int = 0  # iterations whose gradient was recomputed from the stored batch
    unverifiable: list[int] = field(default_factory=list)  # iterations with searches but no stored batch
    searches: int = 0
    attempts: int = 0
    expansions: int = 0
    lemma_max_relative_error: float = 0.0
    convention: str = ""  # the record's numerical conventions (zero rule, baseline form), see gaps.split_test
    note: str = ""
    platform: str = ""  # what the record's platform means for exactness here (recorders.platform_info.compare)
    same_numerics: bool | None = None  # the record's numerical paths are this process's (None: not named)
    ulp_bound: float = ULP_BOUND
    differences: list[Discrepancy] = field(default_factory=list)  # decisions and values, in record order

    @property
    def rounding(self) -> RoundingSummary:
        return RoundingSummary.of(self.differences)

    @property
    def exact(self) -> bool:
        """Every decision and every recorded number reproduces bit for bit."""
        return not self.differences

    @property
    def ok(self) -> bool:
        """Every decision reproduces exactly and every value within `ulp_bound` ulps."""
        return self.rounding.within(self.ulp_bound)

    def as_dict(self) -> dict:
        return {
            "path": self.path, "ok": self.ok, "exact": self.exact, "iterations": self.iterations,
            "rederived_from_samples": self.rederived, "attempts_without_samples": self.unverifiable,
            "searches": self.searches, "attempts": self.attempts,
            "expansions": self.expansions, "lemma_max_relative_error": self.lemma_max_relative_error,
            "convention": self.convention, "note": self.note, "platform": self.platform,
            "same_numerics": self.same_numerics, "summary": self.rounding.sentence(self.ulp_bound),
            **self.rounding.as_dict(self.ulp_bound),
            "differences": [d.as_dict() for d in self.differences],
        }


LEMMA_TOLERANCE = 1e-10


def _compare(a, b, path: str, out: list[Discrepancy], iteration: int, what: str, kind: str | None = None) -> None:
    """Append every difference between recorded `a` and recomputed `b` (`replay.rounding`).
    A recorded None is a statistic the record's format did not have yet: not compared."""
    compare_values(a, b, path, iteration, what, out, kind)


def _walk_iterations(run: Run, report: RecheckReport) -> tuple[dict[int, int], dict[int, Recomputed]]:
    """Every iteration, in order: recompute the gradient from the stored batch, replay the
    optimizer update and the convergence statistic. Returns the iterations where the run's
    rules called for an expansion attempt (each with the first iteration of its convergence
    window), and the recomputed iterations that have searches."""
    c = run.config
    searched = {s.iteration for s in run.searches}
    splits = {s.iteration: s for s in run.splits}
    test = ConvergenceTest(c.convergence_window, c.convergence_threshold)
    optimizer = make_optimizer(c.optimizer, c.step_size, len(run.started.initial_params), c.adam_beta1, c.adam_beta2,
                               c.adam_eps)
    p = run.started.params_per_region
    expanding = c.algo == "gaps" and (c.max_splits is None or c.max_splits > 0)
    since, failures, n_splits, due_at = 0, 0, 0, {}
    previous_after = run.started.initial_params
    kept: dict[int, Recomputed] = {}
    for k in range(run.n_iterations):
        it = run.iteration(k)
        found: list[Discrepancy] = []

        def cmp(a, b, path, kind=None, _k=k, _found=found):
            _compare(a, b, path, _found, _k, "iteration", kind)

        if it.batch is None and run.config.split_window > 1:  # a pooled search may have kept it (/split/batch)
            it = replace(it, batch=run.batch(k))
        if it.batch is not None:  # (a record made with --record-batches searches or none keeps fewer)
            redone = recompute(run.started, it, run.partition_at(k))
            grad = redone.grad
            if k in searched:
                kept[k] = redone
            cmp(it.grad_mean, grad.mean, "gradient.mean")
            cmp(it.grad_per_trajectory, grad.per_trajectory, "gradient.per_trajectory")
            cmp(it.baseline, grad.baseline, "gradient.baseline")
            report.rederived += 1
        elif k in searched:
            report.unverifiable.append(k)
        cmp(previous_after, it.params_before, "parameters (previous params_after vs params_before)", "decision")
        stat = test.update(it.grad_mean, it.grad_per_trajectory)
        cmp(it.convergence_statistic, stat, "convergence statistic", "value")
        params = it.params_before
        split = splits.get(k)
        if split is not None:  # replication (the split's own check is in recheck())
            m = split.region
            params = np.concatenate([it.params_before, it.params_before[m * p:(m + 1) * p]])
            cmp(split.params_replicated, params, "split.params_replicated", "decision")
            optimizer.grow(np.arange(m * p, (m + 1) * p))
        elif not np.array_equal(it.grad_applied, it.grad_mean):
            found.append(Discrepancy(k, "iteration", "grad_applied", "decision",
                                     "differs from the gradient without a split"))
        optimizer.step_size = scheduled_step(c.step_size, c.step_schedule, k)
        cmp(it.step_size, optimizer.step_size, "step size", "decision")
        after = optimizer.step(params, it.grad_applied)
        cmp(it.params_after, after, "update (params_after)", "decision")
        cmp(it.optimizer_state, optimizer.state(), "optimizer state", "decision")
        previous_after = it.params_after
        report.differences.extend(found)
        report.iterations += 1
        due = test.converged() or (c.max_epoch_iterations is not None and k - since + 1 >= c.max_epoch_iterations)
        if not (expanding and due):
            continue
        due_at[k] = since
        if split is not None:
            n_splits, since = n_splits + 1, k + 1
            test.reset()
            if c.max_splits is not None and n_splits >= c.max_splits:
                expanding = False
        elif k in searched:
            failures, since = failures + 1, k + 1
            test.reset()
            if failures > c.expansion_retries:
                expanding = False
        else:
            break  # the record has no attempt where one was due: reported by the caller
    return due_at, kept


def recheck(run: Run) -> RecheckReport:
    """Re-run every recorded expansion attempt on its stored batch and compare."""
    report = RecheckReport(str(run.path), convention=run.started.split_test.convention)
    where = compare_platforms(run.platform, describe_platform())
    report.platform, report.same_numerics = where.sentence, where.same_numerics
    if run.metadata.get("gaps.run", {}).get("record_dtype") == "float32":
        report.note = ("this record stores states and actions in float32, so recomputed gradients differ by "
                       "rounding: exact re-checking needs a float64 record (the default)")
    c = run.config
    searches = run.searches
    report.searches = len(searches)
    by_iteration: dict[int, list[SplitSearched]] = {}
    for s in searches:
        by_iteration.setdefault(s.iteration, []).append(s)
    splits = {s.iteration: s for s in run.splits}
    due, recomputed = _walk_iterations(run, report)
    for k in sorted(set(by_iteration) ^ set(due)):
        what = "attempt without a due convergence test" if k in by_iteration else "no attempt where one was due"
        report.differences.append(Discrepancy(k, "attempt timing", "expansion attempt", "decision", what))
    for k, recorded in sorted(by_iteration.items()):
        report.attempts += 1
        redone = recomputed.get(k)
        if redone is None:  # a search past a stop the walk broke at, or without its batch
            if run.iteration(k).batch is None:
                continue
            redone = run.recompute(k)
        window = convergence_window(run, k, due.get(k, k))
        if window is None:  # a pooled search whose earlier batches the record does not hold
            report.unverifiable.append(k)
            continue
        found, lemma_error, expanded = check_attempt(run.started, redone, recorded, splits.get(k), window)
        report.lemma_max_relative_error = max(report.lemma_max_relative_error, lemma_error)
        report.expansions += expanded
        report.differences.extend(found)
    return report


def convergence_window(run: Run, k: int, since: int, window: int | None = None) -> list[WindowBatch] | None:
    """The earlier batches a pooled search at k pools by the run's rules (iterations since..k-1
    of the convergence window, at most `window` - 1 of them; default: the run's split_window),
    from the record; [] for single-batch runs, None if the record lacks one of them."""
    window = run.config.split_window if window is None else window
    if window <= 1 or run.config.algo != "gaps":
        return []
    out = []
    for j in range(max(since, k - window + 1), k):
        batch = run.batch(j)
        if batch is None:
            return None
        out.append(WindowBatch(j, batch, run.params_at(j)))
    return out


def check_attempt(started, redone: Recomputed, recorded: list[SplitSearched], recorded_split,
                  window: list[WindowBatch] | None = None) -> tuple[list[Discrepancy], float, int]:
    """Re-run the expansion attempt of one iteration on its stored batch (and, for a pooled run,
    the convergence window's earlier batches `window`) and compare it with the recorded searches
    and split. Returns (differences, Lemma 3.1 max relative error, 1 if it expanded else 0)."""
    c, p = started.config, started.params_per_region
    it, policy, grad = redone.iteration, redone.policy, redone.grad
    k, batch = it.iteration, it.batch
    found: list[Discrepancy] = []  # the gradient itself is compared per iteration

    def flag(path: str, detail: str) -> None:
        found.append(Discrepancy(k, "split search", path, "decision", detail))

    def cmp(a, b, path, kind=None):
        _compare(a, b, path, found, k, "split search", kind)

    regions = policy.partition.locate(batch.states[:, :-1])
    if not np.array_equal(regions[batch.alive], batch.regions[batch.alive]):
        flag("batch.regions", "stored region indices differ from the partition's")
    live = ListRecorder()
    # The test's settings from the config, not the record; its numerical conventions (zero rule,
    # baseline form) from the record, so that older records re-check under theirs.
    settings = replace(started.split_test, alpha=c.alpha, candidates=c.candidates, min_angles=c.min_angles,
                       test=c.split_test, correction=c.split_correction, window=c.split_window,
                       ess_floor=c.split_ess_floor)
    split = expand(policy, batch, grad, c, settings, it.epoch, k, p, live, window)
    redone_searches = live.of(SplitSearched)
    if len(redone_searches) != len(recorded):
        flag("searches", f"{len(recorded)} recorded vs {len(redone_searches)} recomputed")
    for a, b in zip(recorded, redone_searches):
        cmp(a, b, f"search {a.attempt}")
    expanded = 0
    if (split is None) != (recorded_split is None):
        flag("decision", f"{'a split' if recorded_split else 'no split'} recorded, "
                         f"{'a split' if split else 'no split'} recomputed")
    elif split is not None:
        result, post_grad, new_policy = split
        for name, a, b in (("region", recorded_split.region, result.region), ("axis", recorded_split.axis, result.axis),
                           ("threshold", recorded_split.threshold, result.threshold),
                           ("new_region", recorded_split.new_region, new_policy.n_regions - 1),
                           ("new_epoch", recorded_split.new_epoch, it.epoch + 1),
                           ("grad_left", recorded_split.grad_left, result.grad_left),
                           ("grad_right", recorded_split.grad_right, result.grad_right)):
            cmp(a, b, f"split.{name}")
        cmp(it.grad_applied, post_grad, "post-split gradient", "value")
        if not recorded_split.partition.equals(new_policy.partition):
            flag("split.partition", "the partition after the split differs")
        expanded = 1
    lemma = 0.0
    for s in recorded:  # Lemma 3.1 on the stored samples, every candidate
        r = s.result
        if len(r.thresholds) == 0:
            continue
        block = slice(r.region * p, (r.region + 1) * p)
        left, right = candidate_gradients(batch.states[:, :-1, r.axis], region_steps(batch, r.region),
                                          grad.step_terms[:, :, block], r.thresholds)
        parent = grad.per_trajectory[:, block]
        scale = max(np.abs(parent).max(), np.abs(left).max(), 1e-300)
        err = float(np.abs(left + right - parent[None]).max() / scale)
        lemma = max(lemma, err)
        if err > LEMMA_TOLERANCE:
            flag(f"search {s.attempt}: Lemma 3.1", f"left + right differs from the parent by {err:.3g} (relative)")
    return found, lemma, expanded
