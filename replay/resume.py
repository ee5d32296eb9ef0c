"""Exact resume: continue a run from its record so that it ends as if never interrupted.

A record holds, per iteration, the parameters after the update, the optimizer state, the
gradients and the split decisions, and every iteration's samples come from their own seed
stream (`gaps.train.iteration_rng`). So the training state at the end of the last complete
iteration can be rebuilt from the record alone, and `gaps.train.train(config, recorder,
start=state)` then draws exactly the batches an uninterrupted run would have drawn.

What is rebuilt, and from what (nothing extra needs recording):

* policy: the last `params_after` under the partition after the record's splits;
* optimizer: the last recorded `optimizer_state` (Adam's m, v and step count);
* epoch, split iterations: the `/split/applied` messages;
* failed attempts, whether expansion stopped and why, the start of the convergence window:
  replayed from the iterations that hold `/split/search` messages (an attempt) and whether
  each split, under the config's `expansion_retries` and `max_splits`;
* convergence window: the test fed again with the recorded gradients of the window's
  iterations (at most `convergence_window` of them);
* step schedule: a function of the iteration index; returns so far: `/iteration/scalars`.

The continued record is written as a new file: one pass over the original copies the
messages of its complete prefix unchanged (bytes, log and publish times, chunked one
iteration per chunk) while collecting the state above; the incomplete last iteration and the
old `/run/evaluation` and `/run/finished` are left out, since the continued run writes its own.
Before anything continues, the last iteration is re-checked (its update replayed, its gradient
recomputed from the stored batch, its split decision re-derived): a record whose tail does not
re-check is refused. The new file replaces the original (atomic rename, in the same directory)
only once it holds every iteration the original held, so the original is never damaged: a
resume killed at any moment leaves either the original or a longer record in place.
"""

from __future__ import annotations

import hashlib
import json
import os
import struct
import time
from collections import deque
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

import numpy as np
from mcap.exceptions import EndOfFile, McapError
from mcap.records import Channel, Chunk, Message, Metadata
from mcap.stream_reader import StreamReader

from gaps.config import RECORDED_WHEN_CHANGED, Config, ConfigError
from gaps.envs import make_env
from gaps.events import IterationDone, RunStarted, SplitApplied, Tee
from gaps.optim import scheduled_step
from gaps.pooling import WindowBatch
from gaps.rollout import rollout
from gaps.train import (ROLLOUT_STREAM, TrainState, initial_state, iteration_rng, new_convergence_test, new_optimizer,
                        split_test_settings, train)
from recorders import codec
from recorders.mcap_reader import RECORD_SIZE_LIMIT, RecordCut, check_integrity, iter_records, open_indexed, open_mcap
from recorders.mcap_recorder import McapRecorder, git_state
from recorders.output import OutputBusy, OutputExists, OutputFile
from recorders.schema import (
    CLASSES,
    FORMAT_VERSION,
    ITERATION_TOPICS,
    NS_PER_ITERATION,
    REQUIRED_ITERATION_TOPICS,
    TOPICS,
    FormatError,
    log_time,
)

from recorders.platform_info import compare as compare_platforms
from recorders.platform_info import describe as describe_platform

from .recheck import _compare, check_attempt
from .rounding import ULP_BOUND, Discrepancy, RoundingSummary
from .run import rebuild_policy, recompute



class ResumeError(ValueError):
    """The record cannot be continued exactly; the message is one line for the user."""


class NotStarted(ResumeError):
    """A record of this project cut before its run began: it holds nothing to continue or to lose."""


class NothingToResume(Exception):
    """The record is complete: it finished all the iterations asked for."""


@dataclass
class _Group:
    """The messages recorded at one log_time: one iteration, or the run's start."""

    log_time: int
    messages: list[tuple[str, int, int, bytes]] = field(default_factory=list)  # topic, log, publish, data

    def of(self, topic: str) -> list[bytes]:
        return [m[3] for m in self.messages if m[0] == topic]

    @property
    def topics(self) -> set[str]:
        return {m[0] for m in self.messages}


def _groups(path: Path, metadata: dict):
    """Every message of the record in file order, grouped by log_time; CRC-checked. A cut (a
    crash: the file ends inside its last record) ends the groups; damage anywhere before the end
    is an error (`recorders.mcap_reader.iter_records` tells the two apart)."""
    topics: dict[int, str] = {}
    group: _Group | None = None
    with open_mcap(path) as stream:
        try:
            for record in iter_records(stream):
                if isinstance(record, Channel):
                    topics[record.id] = record.topic
                elif isinstance(record, Metadata):
                    metadata[record.name] = dict(record.metadata)
                elif isinstance(record, Message):
                    topic = topics.get(record.channel_id)
                    if topic not in TOPICS:
                        raise ResumeError(f"{path}: topic {topic!r} is not one this version writes; "
                                          "the record comes from a newer gaps-toolkit")
                    if group is None or record.log_time != group.log_time:
                        if group is not None:
                            yield group
                        group = _Group(record.log_time)
                    group.messages.append((topic, record.log_time, record.publish_time, record.data))
        except RecordCut:
            pass  # cut short (a crash): every record before the cut was read, and is intact
        except FormatError as e:  # (DamagedRecord among them) damage before the end: not a cut
            raise ResumeError(f"{path}: damaged, not just cut short: {e}; nothing was changed") from None
    if group is not None:
        yield group


def _compression(path: Path) -> str:
    """The compression of the record's first chunk (the continued record uses the same)."""
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f, skip_magic=False, emit_chunks=True, record_size_limit=RECORD_SIZE_LIMIT).records:
                if isinstance(record, Chunk):
                    return {"zstd": "zstd", "lz4": "lz4", "": "none"}.get(record.compression, "zstd")
        except (EndOfFile, McapError, ValueError, struct.error):
            pass
    return "zstd"


def _decode(topic: str, data: bytes):
    return CLASSES[TOPICS[topic]].FromString(data)


def file_digest(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return "sha256:" + h.hexdigest()


@dataclass
class Resumption:
    """A record copied up to its last complete iteration, and the state to continue from."""

    source: Path  # the original record
    path: Path  # where the continued record ends up
    config: Config  # the record's resolved config (iterations possibly raised)
    state: TrainState
    recorder: McapRecorder  # holds the copied prefix; feed it the continued run's events
    started: RunStarted
    kept_iterations: int  # complete iterations copied from the original
    notes: list[str]
    _source_lock: OutputFile | None = None  # with --out: holds the original's lock while we read it

    def publish(self) -> None:
        """Put the new record at its place: atomically over the original (it holds all of the
        original's iterations), or at --out."""
        self.recorder.sync()
        self.recorder.output.publish()

    def abandon(self) -> None:
        """Drop the new file (nothing of the original changes)."""
        self.recorder.close()  # an unpublished output is removed
        self.release()

    def release(self) -> None:
        """Release the original's lock (held until here with --out; otherwise until the recorder closes)."""
        if self._source_lock is not None:
            self._source_lock.close()
            self._source_lock = None


def prepare_resume(
    path: str | os.PathLike,
    *,
    iterations: int | None = None,
    out: str | os.PathLike | None = None,
    force: bool = False,
    command_line: list[str] | None = None,
) -> Resumption:
    """Copy the complete prefix of the record at `path`, rebuild the training state at its end
    and re-check its last iteration. With `out`, the continued record is written there and the
    original is left alone; otherwise it is written beside the original and replaces it on
    `publish()`. Raises ResumeError / RecordingError with one line for the user."""
    source = Path(path)
    if not source.is_file():
        raise ResumeError(f"{source}: no such record")
    target = Path(out) if out is not None else source
    in_place = target.resolve() == source.resolve()
    outputs: list[OutputFile] = []
    try:
        # One writer per record: in place, the replacement holds the original's lock until it is
        # closed; with --out the original is locked while it is read, and the new file is ours.
        if in_place:
            outputs.append(OutputFile.replace(source))
        else:
            outputs.append(OutputFile.create(target, force=force))
            outputs.append(OutputFile.replace(source))
        _refuse_finished(source, iterations)
        resumption = _copy_and_rebuild(source, outputs[0], iterations, command_line or [])
        resumption.path = target
        resumption._source_lock = None if in_place else outputs[1]
        return resumption
    except OutputBusy:
        for o in outputs:
            o.close()
        # (with --out the new file is taken first: if that worked, the original is the busy one)
        raise ResumeError(f"{source if in_place or outputs else target} is being written by another "
                          "process (locked); refusing to resume it") from None
    except OutputExists as e:
        for o in outputs:
            o.close()
        raise ResumeError(str(e)) from None
    except BaseException:
        for o in outputs:
            o.close()
        raise


def _refuse_finished(source: Path, iterations: int | None) -> None:
    """A complete record (it has a summary) that finished, or diverged: nothing to continue."""
    index = open_indexed(source)
    if index is None:
        return  # cut short: there is something to continue
    try:
        finished = [codec.decode_run_finished(m) for _, m in index.messages(("/run/finished",))]
        started = [m for _, m in index.messages(("/run/started",))]
    except FormatError as e:
        raise ResumeError(f"{source}: {e}") from None
    finally:
        index.close()
    if not finished or not started:
        return
    reason, done = finished[0].reason, finished[0].iterations
    if reason == "diverged":
        raise ResumeError(f"{source}: the run diverged ({finished[0].message}); continuing it would diverge again")
    wanted = iterations if iterations is not None else json.loads(started[0].config_json).get("iterations")
    if reason == "iterations" and isinstance(wanted, int) and wanted <= done:
        damage = check_integrity(source)
        if damage:
            raise ResumeError(f"{source}: damaged: {damage}; nothing was changed")
        raise NothingToResume(f"{source} is complete ({done} iterations); nothing to do "
                              "(--iterations N continues it further)")


def _check_config(started: RunStarted, started_message, source: Path) -> None:
    """Refuse records whose rules this version would not follow exactly."""
    recorded = json.loads(started_message.config_json)
    missing = {f.name for f in fields(Config)} - set(recorded) - set(RECORDED_WHEN_CHANGED)
    if missing:
        raise ResumeError(f"{source}: made by an older gaps-toolkit (its config lacks {', '.join(sorted(missing))}); "
                          "continuing it with this version would not be exact")
    if started.split_test != split_test_settings(started.config):
        raise ResumeError(f"{source}: its split-test conventions differ from this version's "
                          f"({started.split_test} recorded); continuing it would not be exact")


def _copy_and_rebuild(source: Path, output: OutputFile, iterations: int | None,
                      command_line: list[str]) -> Resumption:
    metadata: dict = {}
    groups = _groups(source, metadata)
    first = next(groups, None)
    if first is None or first.log_time != log_time(-1) or "/run/started" not in first.topics:
        if first is None and "gaps.run" in metadata:
            raise NotStarted(f"{source}: cut before the run began (no /run/started message)")
        raise ResumeError(f"{source}: no /run/started message; not a GAPS record, or cut before the run began")
    try:
        (started_data,) = first.of("/run/started")
        started_message = _decode("/run/started", started_data)
        started = codec.decode_run_started(started_message)
    except (FormatError, ValueError) as e:
        raise ResumeError(f"{source}: {e}") from None
    _check_config(started, started_message, source)
    config = started.config
    if iterations is not None:
        if iterations < 1:
            raise ResumeError(f"--iterations must be >= 1; got {iterations}")
        config = replace(config, iterations=iterations)
        try:
            config.validate()
        except ConfigError as e:
            raise ResumeError(str(e)) from None
    notes = []
    where = compare_platforms(metadata.get("gaps.platform"), describe_platform())
    if where.same_numerics is not True:
        notes.append(f"{where.sentence}; the continued iterations are computed with this machine's, so the record "
                     "equals an uninterrupted run on this machine only if that run computed the recorded iterations "
                     "the same (docs/reproducibility.md)")
    elif where.same_cpu is False:
        notes.append(where.sentence)
    record_dtype = {"<f8": "float64", "<f4": "float32"}.get(started_message.record_dtype, "float64")
    if record_dtype == "float32":
        notes.append("the record stores states and actions in float32: resuming is exact (it needs only "
                     "parameters, optimizer state and gradients, all float64), but the last iteration's gradient "
                     "cannot be re-derived from its rounded samples")

    compression = _compression(source)
    recorder = McapRecorder.continuing(output.path, seed=config.seed, record_dtype=record_dtype,
                                       compression=compression, record_batches=started_message.record_batches or "all",
                                       output=output)
    try:
        # The record starts as a live one does, with the metadata read before its first chunk, so
        # a cut anywhere in the continued record leaves a record that still resumes.
        for name, data in metadata.items():
            recorder.copy_metadata(name, data)
        state, kept = _copy(source, groups, first, started, config, recorder, notes)
        # The metadata again: the original's, with the resolved config and this resume appended to
        # resumed_from (written after the copied prefix, once the resume point is known; a record
        # resumed before has its latest metadata there too, so it is known only after the copy;
        # readers take the last record of a name).
        run_meta = metadata.get("gaps.run")
        if run_meta is None:
            raise ResumeError(f"{source}: no gaps.run metadata; not a GAPS record")
        entry = {
            "source_digest": file_digest(source), "resumed_at_iteration": kept,
            "command_line": " ".join(command_line), "unix_time_ns": time.time_ns(),
            "source_versions": metadata.get("gaps.versions", {}), "source_platform": metadata.get("gaps.platform", {}),
            **git_state(),
        }
        resumed_from = _earlier_resumes(run_meta.get("resumed_from", "[]")) + [entry]
        recorder.write_run_metadata({**run_meta, "config_json": json.dumps(config.to_dict(), sort_keys=True),
                                     "compression": compression, "resumed_from": json.dumps(resumed_from, sort_keys=True)})
    except BaseException:
        recorder.close()  # (the unpublished new file goes with it)
        raise
    return Resumption(source, output.path, config, state, recorder, replace(started, config=config), kept, notes)


def _copy(source: Path, groups, first: _Group, started: RunStarted, config: Config, recorder: McapRecorder,
          notes: list[str]) -> tuple[TrainState, int]:
    """Copy the start group and every complete iteration; rebuild the state at the end."""
    for topic, t, publish, data in first.messages:
        if topic == "/run/started" and config != started.config:  # --iterations raised: as a fresh run writes it
            old = _decode("/run/started", data)
            data = codec.encode_run_started(replace(started, config=config), old.record_dtype or "<f8", FORMAT_VERSION,
                                            old.record_batches or "all").SerializeToString(deterministic=True)
        recorder.copy_message(topic, t, publish, data)
    recorder.end_chunk(0)
    J: list[float] = []
    splits: list[SplitApplied] = []
    attempts: list[int] = []
    window = config.convergence_window
    gradients: deque[bytes] = deque(maxlen=window)
    updates: deque[bytes] = deque(maxlen=2)
    # (iteration, /iteration/batch or None, /iteration/update) of the last split_window iterations
    recent: deque[tuple[int, bytes | None, bytes]] = deque(maxlen=max(config.split_window, 1))
    last: _Group | None = None
    k = 0
    for group in groups:
        if group.log_time != log_time(k) or not set(REQUIRED_ITERATION_TOPICS) <= group.topics:
            _check_the_rest(source, k, group, groups)
            break  # the incomplete last iteration, or the old run's evaluation and end
        for topic, t, publish, data in group.messages:
            recorder.copy_message(topic, t, publish, data)
        recorder.end_chunk(k + 1)
        (scalars,) = group.of("/iteration/scalars")
        J.append(_decode("/iteration/scalars", scalars).J)
        gradients.extend(group.of("/iteration/gradient"))
        updates.extend(group.of("/iteration/update"))
        recent.append((k, next(iter(group.of("/iteration/batch")), None), group.of("/iteration/update")[0]))
        if group.of("/split/search"):
            attempts.append(k)
        splits.extend(codec.decode_split_applied(_decode("/split/applied", d)) for d in group.of("/split/applied"))
        last = group
        k += 1
    if k > config.iterations:
        raise ResumeError(f"{source} holds {k} iterations, more than the {config.iterations} asked for")
    env = make_env(config.env, threads=config.threads)
    if k == 0:
        return initial_state(config, env), 0
    state = _rebuild(started, config, k, J, splits, attempts, [_decode("/iteration/gradient", g) for g in gradients])
    state.window.extend(_redraw_window(started, config, env, state, recent, splits))
    recorder.continue_window(started, [(w.iteration, w.batch) for w in state.window])
    tail_window = _tail_window(started, config, k, attempts, recent, last)
    _check_tail(source, started, config, state, last, [_decode("/iteration/update", u) for u in updates], splits, notes,
                tail_window)
    return state, k


def _recent_params(recent, j: int) -> np.ndarray:
    (update,) = [u for i, _, u in recent if i == j]
    return codec.decode_update(_decode("/iteration/update", update), f"iteration {j}")["params_before"]


def _redraw_window(started: RunStarted, config: Config, env, state: TrainState, recent, splits) -> list[WindowBatch]:
    """The convergence window's batches the next pooled search will use (`TrainState.window`),
    drawn again from their seed streams with the recorded parameters that drew them: exact, and
    independent of what the record kept (--record-batches, --record-dtype float32)."""
    if config.algo != "gaps" or config.split_window <= 1 or not state.expanding:
        return []
    n = state.iteration
    out = []
    for j in range(max(state.since, n - config.split_window + 1), n):
        params = _recent_params(recent, j)
        policy = rebuild_policy(started, params, _partition_after(started, splits, j))
        batch = rollout(env, policy, config.batch, config.horizon, iteration_rng(config.seed, j, ROLLOUT_STREAM))
        out.append(WindowBatch(j, batch, params))
    return out


def _tail_window(started: RunStarted, config: Config, n: int, attempts: list[int], recent, last: _Group):
    """The earlier batches of a pooled attempt at the last complete iteration, from the record
    (their own /iteration/batch or the attempt's /split/batch); None if it lacks one."""
    if config.split_window <= 1 or not attempts or attempts[-1] != n - 1:
        return []
    since = attempts[-2] + 1 if len(attempts) > 1 else 0
    kept = {int(m.iteration): m for m in (_decode("/split/batch", d) for d in last.of("/split/batch"))}
    out = []
    for j in range(max(since, n - config.split_window), n - 1):
        (own,) = [b for i, b, _ in recent if i == j]
        msg = _decode("/iteration/batch", own) if own is not None else kept.get(j)
        if msg is None:
            return None
        out.append(WindowBatch(j, codec.decode_batch(msg, f"iteration {j}"), _recent_params(recent, j)))
    return out


def _check_the_rest(source: Path, k: int, group: _Group, rest) -> None:
    """After the last complete iteration (k - 1) a record holds only the run's end, at iteration
    k's log time, or -- its last group -- an incomplete iteration k. Messages of any other
    iteration there mean that iterations are missing from the middle: damaged, not cut."""
    for g in (group, *rest):
        if g.log_time != log_time(k) or (g is not group and g.topics & set(ITERATION_TOPICS)):
            raise ResumeError(f"{source}: damaged, not just cut short: iteration {k} is missing or incomplete, "
                              f"yet messages of iteration {g.log_time // NS_PER_ITERATION - 1} follow; "
                              "nothing was changed")


def _rebuild(started: RunStarted, config: Config, n: int, J: list[float], splits: list[SplitApplied],
             attempts: list[int], window_gradients: list) -> TrainState:
    """The state at the start of iteration n (see the module docstring)."""
    split_at = {s.iteration for s in splits}
    state = TrainState(iteration=n, policy=None, optimizer=None, convergence=new_convergence_test(config),
                       expanding=config.algo == "gaps" and (config.max_splits is None or config.max_splits > 0))
    for k in attempts:  # the expansion bookkeeping of train(), in order
        if not state.expanding:
            raise ResumeError(f"iteration {k}: an expansion attempt after expansion had stopped; the record "
                              "does not follow this version's rules")
        if k in split_at:
            state.split_iterations.append(k)
            state.epoch, state.since = state.epoch + 1, k + 1
            if config.max_splits is not None and len(state.split_iterations) >= config.max_splits:
                state.expanding, state.expansion_stopped = False, "max splits"
        else:
            state.failures, state.since = state.failures + 1, k + 1
            if state.failures > config.expansion_retries:
                state.expanding, state.expansion_stopped = False, "no valid split"
    if sorted(split_at) != state.split_iterations:
        raise ResumeError("a split without a recorded split search; the record is inconsistent")
    state.returns_history = list(J)
    # window_gradients are those of the last len(window_gradients) iterations; the window holds
    # the ones since its last restart.
    in_window = min(n - state.since, len(window_gradients))
    for g in window_gradients[len(window_gradients) - in_window:]:
        state.convergence.update(codec.decode_array(g.grad_mean), codec.decode_array(g.grad_per_trajectory))
    return state


def _partition_after(started: RunStarted, splits: list[SplitApplied], k: int):
    """The partition of the policy that collected batch k."""
    partition = started.partition
    for s in splits:
        if s.iteration < k:
            partition = s.partition
    return partition


def _check_tail(source: Path, started: RunStarted, config: Config, state: TrainState, last: _Group,
                updates: list, splits: list[SplitApplied], notes: list[str], window) -> None:
    """Re-check the last complete iteration; set the policy and optimizer of `state` from it."""
    n = state.iteration
    parts = {topic: _decode(topic, data) for topic, _, _, data in last.messages if topic in ITERATION_TOPICS}
    it = codec.decode_iteration(parts)
    found: list[Discrepancy] = []
    k = n - 1

    def cmp(a, b, path, kind=None):
        _compare(a, b, path, found, k, "iteration", kind)

    # The policy and optimizer after the last update.
    state.policy = rebuild_policy(started, it.params_after, _partition_after(started, splits, n))
    state.optimizer = new_optimizer(config, len(it.params_after))
    try:
        state.optimizer.load_state(it.optimizer_state, len(it.params_after))
    except ValueError as e:
        raise ResumeError(f"{source}: iteration {n - 1}: {e}") from None
    # Its update, replayed from the state before it.
    before = new_optimizer(config, len(it.params_before))
    if n >= 2:
        previous = codec.decode_update(updates[0], f"iteration {n - 2}")
        before.load_state(previous["optimizer_state"], len(it.params_before))
        cmp(previous["params_after"], it.params_before, "parameters (previous params_after vs params_before)", "decision")
    split = next((s for s in splits if s.iteration == n - 1), None)
    params = it.params_before
    if split is not None:
        p = started.params_per_region
        params = np.concatenate([params, params[split.region * p:(split.region + 1) * p]])
        before.grow(np.arange(split.region * p, (split.region + 1) * p))
    before.step_size = scheduled_step(config.step_size, config.step_schedule, n - 1)
    cmp(it.step_size, before.step_size, "step size", "decision")
    cmp(it.params_after, before.step(params, it.grad_applied), "update (params_after)", "decision")
    cmp(it.optimizer_state, before.state(), "optimizer state", "decision")
    if not last.of("/split/search"):  # (an attempt restarts the window after its statistic was recorded)
        cmp(it.convergence_statistic, state.convergence.statistic(), "convergence statistic", "value")
    # Its gradient and split decision, re-derived from the stored batch.
    if it.batch is not None and _float64_batch(it):
        redone = recompute(started, it, _partition_after(started, splits, n - 1))
        for name in ("mean", "per_trajectory", "baseline"):
            recorded = {"mean": it.grad_mean, "per_trajectory": it.grad_per_trajectory, "baseline": it.baseline}[name]
            cmp(recorded, getattr(redone.grad, name), f"gradient.{name}")
        searches = [codec.decode_split_search(_decode("/split/search", d), started.split_test)
                    for d in last.of("/split/search")]
        if searches and window is None:
            notes.append(f"iteration {n - 1}: the record lacks a batch its pooled search used: the search was not re-derived")
        elif searches:
            differences, _, _ = check_attempt(started, redone, searches, split, window)
            found.extend(differences)
    elif it.batch is None:
        notes.append(f"iteration {n - 1} has no stored batch: its gradient was not re-derived from samples")
    rounding = RoundingSummary.of(found)
    if not rounding.within(ULP_BOUND):
        worst = rounding.decisions[0] if rounding.decisions else rounding.worst
        raise ResumeError(f"{source}: the last complete iteration ({n - 1}) does not re-check ({worst.path}: "
                          f"{worst.detail}); refusing to continue it (gaps replay recheck shows every difference)")


def _earlier_resumes(text: str) -> list:
    """The record's resumed_from list; a damaged one (hand-edited: not JSON, not a list) is kept
    as it was, as one entry, so that continuing the record loses none of its history."""
    try:
        earlier = json.loads(text)
    except (ValueError, RecursionError):
        earlier = None
    return earlier if isinstance(earlier, list) else [{"unreadable_resumed_from": text}]


def _float64_batch(it: IterationDone) -> bool:
    return it.batch.states.dtype == np.float64 and it.batch.actions.dtype == np.float64


def resume(path: str | os.PathLike, *, iterations: int | None = None, out: str | os.PathLike | None = None,
           force: bool = False, recorder=None, command_line: list[str] | None = None):
    """Continue the run recorded at `path` to its end (or to `iterations`) and return the
    `gaps.train.TrainResult` of the whole run. Events of the continued part also go to
    `recorder` (e.g. a progress printer). Raises NothingToResume for a finished record."""
    res = prepare_resume(path, iterations=iterations, out=out, force=force, command_line=command_line)
    try:
        res.publish()
    except BaseException:
        res.abandon()
        raise
    try:
        sink = res.recorder if recorder is None else Tee(res.recorder, recorder)
        return train(res.config, sink, start=res.state)
    finally:
        res.recorder.close()
        res.release()
