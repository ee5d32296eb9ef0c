"""A recorded run, opened for questions: metadata, iterations, epochs, policies, split searches.

`open_run(path)` uses the MCAP summary of a complete file to read only the chunks a question
needs (one chunk per iteration), so `policy_at(iteration=k)` of a long run decodes one
iteration. A file cut short by a crash has no summary; it is read front to back once instead
(every complete iteration), and `complete` is False with the reason in `problem`.
"""

from __future__ import annotations

import json

import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from mcap.exceptions import EndOfFile, McapError
from mcap.reader import SeekingReader

from gaps.events import IterationDone, RunEvaluated, RunFinished, RunStarted, SplitApplied, SplitSearched
from gaps.gpomdp import GradientEstimate, estimate_gradient
from gaps.partition import Partition
from gaps.policies import GaussianMean, LinearGaussian, PiecewisePolicy, Softmax
from gaps.pooling import WindowBatch
from recorders import codec
from recorders.mcap_reader import RECORD_SIZE_LIMIT, RecordingError, open_indexed, read_recording
from recorders.schema import ITERATION_TOPICS, REQUIRED_ITERATION_TOPICS, FormatError, log_time


@dataclass(frozen=True)
class Epoch:
    """Iterations first..last (inclusive) ran with one partition; an expansion ended it at `last`."""

    index: int
    first_iteration: int
    last_iteration: int
    partition: Partition | None
    ended_by_split: bool

    def __repr__(self) -> str:
        n = self.partition.n_regions if self.partition is not None else 0
        regions = "linear policy" if self.partition is None else f"{n} region{'s' if n != 1 else ''}"
        end = "ended by a split" if self.ended_by_split else "the last epoch"
        return f"Epoch({self.index}: iterations {self.first_iteration}..{self.last_iteration}, {regions}, {end})"


@dataclass(frozen=True)
class Recomputed:
    iteration: IterationDone
    policy: object  # LinearGaussian | PiecewisePolicy
    grad: GradientEstimate


def rebuild_policy(started: RunStarted, params: np.ndarray, partition: Partition | None):
    """The `gaps` policy object for flat parameters `params` under the run's policy family."""
    sigma = started.config.sigma
    if started.policy_kind == "linear":
        return LinearGaussian(np.asarray(params, dtype=float).reshape(started.action_dim, started.state_dim), sigma)
    if partition is None:
        raise RecordingError("a piecewise policy without a partition in the record")
    theta = np.asarray(params, dtype=float).reshape(-1, started.params_per_region)
    if theta.shape[0] != partition.n_regions:
        raise RecordingError(f"{theta.shape[0]} parameter rows for {partition.n_regions} regions")
    base = Softmax(started.discrete_actions) if started.base_family == "softmax" else GaussianMean(started.action_dim, sigma)
    return PiecewisePolicy(partition, theta, base)


def recompute(started: RunStarted, it: IterationDone, partition: Partition | None) -> Recomputed:
    """Iteration `it` as recorded, the policy that acted (under `partition`), and its gradient
    recomputed from the stored batch with the run's estimator and recorded baseline form."""
    if it.batch is None:
        raise RecordingError(f"iteration {it.iteration} has no stored batch (the record was made with "
                             "--record-batches searches or none); it cannot be recomputed from samples")
    policy = rebuild_policy(started, it.params_before, partition)
    b, c = it.batch, started.config
    scores = policy.step_scores(b.states[:, :-1], b.actions, b.regions)
    grad = estimate_gradient(scores, b.rewards, b.alive, c.gamma, c.estimator, c.baseline, started.split_test.baseline_form)
    return Recomputed(it, policy, grad)


class Run:
    """A recorded run. Data are properties (`config`, `n_iterations`, `epochs`, `expansions`,
    `searches`, `J`, `final_J`, `complete`); questions that take an argument or compute are
    methods (`iteration(k)`, `batch(k)`, `params_at(k)`, `policy_at(...)`, `recompute(k)`)."""

    def __init__(self, path: str | Path) -> None:
        try:
            self._open(Path(path))
        except FormatError as e:
            raise RecordingError(f"{path}: {e}") from None

    def _open(self, path: Path) -> None:
        self.path = path
        self._index = open_indexed(self.path)
        self._events = None
        self._searches: list[SplitSearched] | None = None
        if self._index is not None:
            self.complete, self.problem = True, ""
            decoders = {"/run/started": codec.decode_run_started, "/split/applied": codec.decode_split_applied,
                        "/run/evaluation": codec.decode_run_evaluation, "/run/finished": codec.decode_run_finished}
            events = [decoders[topic](msg) for topic, msg in self._index.messages(tuple(decoders))]
            try:
                with open(self.path, "rb") as f:
                    reader = SeekingReader(f, record_size_limit=RECORD_SIZE_LIMIT)
                    self.metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
            except (McapError, EndOfFile, struct.error, OSError, MemoryError, ValueError) as e:
                raise RecordingError(f"{self.path}: unreadable metadata ({type(e).__name__})") from None
            self.n_iterations = self._count_iterations()
        else:
            rec = read_recording(self.path)
            self.complete, self.problem, self.metadata = rec.complete, rec.problem, rec.metadata
            self._events = rec.events
            events = [e for e in rec.events if isinstance(e, (RunStarted, SplitApplied, RunEvaluated, RunFinished))]
            self.n_iterations = len(rec.iterations)
            self._iterations = {e.iteration: e for e in rec.iterations}
            self._search_batches = rec.search_batches
            self._wall_clock = rec.wall_clock
        started = [e for e in events if isinstance(e, RunStarted)]
        if not started:
            raise RecordingError(f"{self.path}: no /run/started message; not a GAPS recording")
        self.started: RunStarted = started[0]
        self.config = self.started.config
        # Splits decided at an iteration that did not complete are not part of the record.
        self.splits: list[SplitApplied] = [e for e in events if isinstance(e, SplitApplied) and e.iteration < self.n_iterations]
        finished = [e for e in events if isinstance(e, RunFinished)]
        self.finished: RunFinished | None = finished[0] if finished else None
        evaluations = [e for e in events if isinstance(e, RunEvaluated) and e.iterations <= self.n_iterations]
        self.evaluation: RunEvaluated | None = evaluations[-1] if evaluations else None  # /run/evaluation

    def _count_iterations(self) -> int:
        """Iterations present in full: the summary's counts, confirmed by reading the last ones
        (a second Ctrl-C can leave a counted but incomplete last iteration)."""
        counts = [self._index.message_count(t) for t in REQUIRED_ITERATION_TOPICS]
        if max(counts) > 0 and min(counts) == 0:
            missing = [t for t, c in zip(REQUIRED_ITERATION_TOPICS, counts) if c == 0]
            raise RecordingError(f"{self.path}: topic {missing[0]} is missing; not a complete GAPS recording")
        n = min(counts)
        while n > 0:
            found = {t for t, _ in self._index.messages(ITERATION_TOPICS, log_time(n - 1), log_time(n - 1) + 1)}
            if set(REQUIRED_ITERATION_TOPICS) <= found:
                break
            n -= 1
        return n

    def close(self) -> None:
        if self._index is not None:
            self._index.close()

    def __enter__(self) -> "Run":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        c = self.config
        state = "complete" if self.complete else "cut short"
        return (f"Run({self.path.name}: {c.algo} on {c.env}, seed {c.seed}, {self.n_iterations} iterations, "
                f"{len(self.splits)} expansions, {state})")

    # -- structure ---------------------------------------------------------------------------

    @property
    def platform(self) -> dict[str, str] | None:
        """The platform the record's latest part was computed on (`recorders.platform_info`);
        None for records made before records named theirs."""
        return self.metadata.get("gaps.platform")

    @property
    def platforms(self) -> list[tuple[int, dict[str, str]]]:
        """(first iteration, platform) of every part of the record: the original run and each
        `gaps resume` of it ({} where a part names no platform)."""
        try:
            resumed = json.loads(self.metadata.get("gaps.run", {}).get("resumed_from", "[]"))
        except (ValueError, RecursionError):
            resumed = []
        resumed = [r for r in resumed if isinstance(r, dict)] if isinstance(resumed, list) else []
        parts, start = [], 0
        for r in resumed:  # hand-edited metadata may hold anything: read what is plausible, never raise
            source = r.get("source_platform")
            parts.append((start, source if isinstance(source, dict) else {}))
            at = r.get("resumed_at_iteration")
            if isinstance(at, str) and at.isascii() and at.isdigit() and len(at) <= 18:
                at = int(at)
            if isinstance(at, int) and not isinstance(at, bool) and at >= 0:
                start = at
        parts.append((start, self.platform or {}))
        return parts

    @property
    def expansions(self) -> list[int]:
        """Iterations whose batch decided an expansion."""
        return [s.iteration for s in self.splits]

    @property
    def epochs(self) -> list[Epoch]:
        partitions = [self.started.partition] + [s.partition for s in self.splits]
        starts = [0] + [s.iteration + 1 for s in self.splits]
        ends = [s.iteration for s in self.splits] + [self.n_iterations - 1]
        return [
            Epoch(e, first, last, partitions[e], e < len(self.splits))
            for e, (first, last) in enumerate(zip(starts, ends))
        ]

    def partition_at(self, iteration: int) -> Partition | None:
        """The partition of the policy that collected batch `iteration` (n: the final policy)."""
        partition = self.started.partition
        for s in self.splits:
            if s.iteration < iteration:
                partition = s.partition
        return partition

    # -- per-iteration access ----------------------------------------------------------------

    def _check(self, k: int, allow_final: bool = False) -> None:
        top = self.n_iterations if allow_final else self.n_iterations - 1
        if not 0 <= k <= top:
            raise IndexError(f"iteration {k} is outside 0..{top} of {self.path.name}")

    def iteration(self, k: int) -> IterationDone:
        self._check(k)
        if self._index is None:
            return self._iterations[k]
        parts = {t: m for t, m in self._index.messages(ITERATION_TOPICS, log_time(k), log_time(k) + 1)}
        if not set(REQUIRED_ITERATION_TOPICS) <= set(parts):
            raise RecordingError(f"{self.path}: iteration {k} is incomplete in the record")
        return codec.decode_iteration(parts)

    def batch(self, k: int):
        """Batch k: its own /iteration/batch, or the copy a pooled search kept on /split/batch
        (--record-batches searches); None when the record kept neither."""
        own = self.iteration(k).batch
        return own if own is not None else self._search_batch(k)

    def _search_batch(self, k: int):
        if self._index is None:
            return self._search_batches.get(k)
        # written by a search at most split_window - 1 iterations later
        horizon = log_time(k + max(self.config.split_window, 1))
        for _, msg in self._index.messages(("/split/batch",), log_time(k), horizon):
            if int(msg.iteration) == k:
                return codec.decode_batch(msg, f"pooled batch of iteration {k}")
        return None

    def window_start(self, k: int) -> int:
        """The first iteration of the convergence window in which an attempt at k was made: the one
        after the previous attempt (a split or a failed attempt restarts the window), else 0."""
        return max((s.iteration + 1 for s in self.searches if s.iteration < k), default=0)

    def held_window(self, k: int, window: int) -> list[WindowBatch]:
        """The earlier batches a search at k with `window` would pool (oldest first, at most
        window - 1, all of k's convergence window) as far as the record holds them: the longest
        run of held batches ending at k - 1."""
        out = []
        for j in range(k - 1, max(self.window_start(k), k - window + 1) - 1, -1):
            batch = self.batch(j)
            if batch is None:
                break
            out.append(WindowBatch(j, batch, self.params_at(j)))
        return out[::-1]

    def window_batches(self, search: SplitSearched) -> list[WindowBatch] | None:
        """The earlier batches a recorded pooled search looked at (its available window, oldest
        first), with the parameters that drew them; None when the record does not hold all of them."""
        pool = search.result.pool
        if pool is None:
            return []
        out = []
        k = search.iteration
        for j in range(k - len(pool.window_ess) + 1, k):
            batch = self.batch(int(j))
            if batch is None:
                return None
            out.append(WindowBatch(int(j), batch, self.params_at(int(j))))
        return out

    def params_at(self, k: int) -> np.ndarray:
        """Flat parameters of the policy that collected batch k; k = n_iterations: the final ones."""
        self._check(k, allow_final=True)
        last = k == self.n_iterations
        if last and self.n_iterations == 0:
            return self.started.initial_params
        if self._index is None:
            it = self._iterations[k - 1] if last else self._iterations[k]
            return it.params_after if last else it.params_before
        at = k - 1 if last else k
        msgs = [m for _, m in self._index.messages(("/iteration/update",), log_time(at), log_time(at) + 1)]
        if not msgs:
            raise RecordingError(f"{self.path}: iteration {at} has no /iteration/update message")
        name = "params_after" if last else "params_before"
        return codec.decode_array(getattr(msgs[0], name), f"iteration {at}.{name}")

    def policy_at(self, iteration: int | None = None, epoch: int | None = None):
        """The policy that collected batch `iteration` (n_iterations: the final policy), or the
        converged policy of `epoch`: the one that acted when its expansion was decided (for the
        last epoch, the final policy). A `gaps` policy: `predict(states)` (one state or a batch),
        `act(states, rng)`, `params`, and `partition`/`theta` or `K`."""
        k = self.resolve(iteration, epoch)
        return rebuild_policy(self.started, self.params_at(k), self.partition_at(k))

    def recompute(self, k: int) -> "Recomputed":
        """Iteration k as recorded, the policy that acted, and its gradient recomputed from the
        stored batch with the run's estimator (the inputs of every re-check and what-if)."""
        return recompute(self.started, self.iteration(k), self.partition_at(k))

    def resolve(self, iteration: int | None = None, epoch: int | None = None) -> int:
        """The iteration index meant by iteration= or epoch= (exactly one of them)."""
        if (iteration is None) == (epoch is None):
            raise ValueError("give exactly one of iteration= and epoch=")
        if iteration is not None:
            self._check(iteration, allow_final=True)
            return iteration
        epochs = self.epochs
        if not 0 <= epoch < len(epochs):
            raise IndexError(f"epoch {epoch} is outside 0..{len(epochs) - 1} of {self.path.name}")
        return epochs[epoch].last_iteration if epochs[epoch].ended_by_split else self.n_iterations

    @property
    def searches(self) -> list[SplitSearched]:
        """Every recorded split search, in order (completed iterations only); decoded once."""
        if self._searches is None:
            self._searches = self._read_searches()
        return self._searches

    def _read_searches(self) -> list[SplitSearched]:
        if self._index is None:
            found = [e for e in self._events if isinstance(e, SplitSearched)]
        else:
            found = [codec.decode_split_search(m, self.started.split_test) for _, m in self._index.messages(("/split/search",))]
        return [s for s in found if s.iteration < self.n_iterations]

    @property
    def J(self) -> np.ndarray:
        """Batch mean return of every iteration, an array as `TrainResult.J` (from the cached `series()`)."""
        return self.series()["J"]

    def series(self) -> dict[str, np.ndarray]:
        """Per-iteration scalars, one array each (one pass over the record, cached): iteration,
        epoch, J, J_stderr, grad_norm, convergence_statistic, regions and parameters (of the
        policy that collected the batch), step_size, split (an expansion was decided there)."""
        if getattr(self, "_series", None) is None:
            rows, clock = [], []
            if self._index is None:
                rows = [self._iterations[k] for k in range(self.n_iterations)]
                get = lambda e, name: getattr(e, name)  # noqa: E731
                regions = [e.n_regions_before for e in rows]
                params = [len(e.params_before) for e in rows]
                clock = [(event, it, elapsed) for event, it, _, elapsed in self._wall_clock]
            else:
                for topic, m in self._index.messages(("/iteration/scalars", "/run/wall_clock")):
                    if topic == "/run/wall_clock":
                        clock.append((m.event, int(m.iteration), m.elapsed_s))
                    elif m.iteration < self.n_iterations:
                        rows.append(m)
                get = lambda m, name: getattr(m, name)  # noqa: E731
                regions = [m.n_regions_before for m in rows]
                params = [m.n_params_before for m in rows]
            split_at = set(self.expansions)
            self._series = {
                "iteration": np.array([int(get(r, "iteration")) for r in rows], dtype=np.int64),
                "epoch": np.array([int(get(r, "epoch")) for r in rows], dtype=np.int64),
                **{name: np.array([get(r, name) for r in rows], dtype=float)
                   for name in ("J", "J_stderr", "grad_norm", "convergence_statistic", "step_size")},
                "regions": np.array(regions, dtype=np.int64),
                "parameters": np.array(params, dtype=np.int64),
                "split": np.array([int(get(r, "iteration")) in split_at for r in rows], dtype=bool),
            }
            self._clock = clock
        return self._series

    def scalars(self):
        """`series()` as a pandas DataFrame, one row per iteration."""
        import pandas as pd  # noqa: PLC0415 - only this method needs pandas

        return pd.DataFrame(self.series())

    def wall_time(self) -> float:
        """Seconds spent training, from /run/wall_clock (summed over the processes of a resumed run)."""
        self.series()
        total, last = 0.0, 0.0
        for _, _, elapsed in self._clock:
            if elapsed < last:  # a new process (a resume) started its own clock
                total += last
            last = elapsed
        return total + last

    @property
    def final_J(self) -> float:
        if self.finished is not None:
            return self.finished.final_J
        if self.n_iterations == 0:
            return float("nan")
        return self.iteration(self.n_iterations - 1).J


def open_run(path: str | Path) -> Run:
    return Run(path)
