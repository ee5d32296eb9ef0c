"""Events <-> protobuf messages. Encoding and decoding sit side by side so that they cannot drift."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np

from gaps.config import Config, ConfigError
from gaps.envs import make_env
from gaps.events import (
    IterationDone,
    RunEvaluated,
    RunFinished,
    RunStarted,
    SplitApplied,
    SplitSearched,
    SplitTestSettings,
)
from gaps.partition import Partition
from gaps.rollout import Batch
from gaps.pooling import PoolInfo
from gaps.split_search import SplitSearchResult
from gaps.split_test import SplitTest, legacy_settings

from .schema import CLASSES, FORMAT_VERSION, FormatError, decode_array, encode_array, index_dtype, set_array

_TEST_FIELDS = ("n_angles", "resultant_length", "rayleigh_statistic", "rayleigh_p", "mean_angle", "ci_low", "ci_high", "valid")
# Statistics added by issue 11, part 4: records written before lack them (they decode as None).
_NEW_TEST_FIELDS = ("angle_p", "n_left", "n_right", "inner_product", "inner_product_se", "inner_product_p", "p_adjusted")
_PARTITION_ARRAYS = ("axis", "threshold", "left", "right", "region")


def _arr(msg, name: str, where: str) -> np.ndarray:
    if not msg.HasField(name):
        raise FormatError(f"{where}: missing field {name}")
    return decode_array(getattr(msg, name), f"{where}.{name}")


# -- partition ------------------------------------------------------------------------------

def encode_partition(p: Partition):
    low, high = p.boxes()
    fields = {k: encode_array(v) for k, v in p.as_arrays().items()}
    return CLASSES["Partition"](
        state_dim=p.state_dim, n_regions=p.n_regions, low=encode_array(low), high=encode_array(high), **fields
    )


def decode_partition(msg, where: str = "partition") -> Partition:
    arrays = {k: _arr(msg, k, where) for k in _PARTITION_ARRAYS}
    n = len(arrays["axis"])
    if any(a.shape != (n,) for a in arrays.values()) or n == 0:
        raise FormatError(f"{where}: node arrays of different lengths")
    if any(arrays[k].dtype.kind != "i" for k in ("axis", "left", "right", "region")):
        raise FormatError(f"{where}: node indices are not integers")
    partition = Partition(state_dim=int(msg.state_dim), **arrays)
    try:
        partition.validate()
    except ValueError as e:
        raise FormatError(f"{where}: {e}") from None
    return partition


# -- events ---------------------------------------------------------------------------------

def encode_run_started(e: RunStarted, record_dtype: str, format_version: int, record_batches: str = "all"):
    msg = CLASSES["RunStarted"](
        format_version=format_version,
        config_json=json.dumps(e.config.to_dict(), sort_keys=True),
        env_name=e.env_name,
        algo=e.config.algo,
        seed=e.config.seed,
        state_dim=e.state_dim,
        action_dim=e.action_dim,
        discrete_actions=e.discrete_actions,
        policy_kind=e.policy_kind,
        base_family=e.base_family,
        params_per_region=e.params_per_region,
        sigma=e.config.sigma,
        initial_params=encode_array(e.initial_params),
        split_test_json=json.dumps(e.split_test.recorded(), sort_keys=True),
        record_dtype=record_dtype,
        record_batches=record_batches,
    )
    if e.partition is not None:
        msg.partition.CopyFrom(encode_partition(e.partition))
    return msg


def decode_run_started(msg) -> RunStarted:
    if msg.format_version > FORMAT_VERSION:
        raise FormatError(f"recording format {msg.format_version} is newer than this reader's {FORMAT_VERSION}; "
                          "upgrade gaps-toolkit")
    try:
        settings = json.loads(msg.config_json)
        if not isinstance(settings, dict):
            raise ValueError("config_json is not an object")
        config = Config.from_dict(settings)
        config.validate()  # also bounds the resources a replay of it would need
        recorded_test = json.loads(msg.split_test_json)
        if not isinstance(recorded_test, dict):
            raise ValueError("split_test_json is not an object")
        split_test = SplitTestSettings(**legacy_settings(recorded_test))  # older records: their convention
    except ConfigError as e:
        raise FormatError(f"run started: the recorded config is not valid here ({e}); "
                          "if it names unknown settings, the file comes from a newer gaps-toolkit") from None
    except (ValueError, TypeError, RecursionError) as e:
        raise FormatError(f"run started: unreadable config ({type(e).__name__}: {str(e)[:200]})") from None
    env = make_env(config.env, threads=1)
    if (msg.state_dim, msg.action_dim, msg.discrete_actions) != (env.state_dim, env.action_dim, env.discrete_actions):
        raise FormatError(f"run started: dimensions {msg.state_dim}/{msg.action_dim} do not match {config.env}")
    return RunStarted(
        config=config,
        env_name=msg.env_name,
        state_dim=int(msg.state_dim),
        action_dim=int(msg.action_dim),
        discrete_actions=int(msg.discrete_actions),
        policy_kind=msg.policy_kind,
        base_family=msg.base_family,
        params_per_region=int(msg.params_per_region),
        initial_params=_arr(msg, "initial_params", "run started"),
        partition=decode_partition(msg.partition, "run started.partition") if msg.HasField("partition") else None,
        split_test=split_test,
    )


def encode_batch(iteration: int, b: Batch, record_dtype: str):
    """An IterationBatch message (/iteration/batch, or /split/batch for a pooled search)."""
    batch = CLASSES["IterationBatch"](iteration=iteration)
    set_array(batch.states, b.states, record_dtype)
    set_array(batch.actions, b.actions, record_dtype)
    set_array(batch.rewards, b.rewards)
    set_array(batch.alive, b.alive)
    set_array(batch.regions, b.regions, index_dtype(b.regions))
    return batch


def decode_batch(msg, where: str) -> Batch:
    return Batch(*(_arr(msg, name, where) for name in ("states", "actions", "rewards", "alive")), _regions(msg, where))


def encode_iteration(e: IterationDone, record_dtype: str, with_batch: bool = True) -> dict[str, object]:
    """The per-iteration messages, keyed by topic (the batch only `with_batch`). Arrays are filled
    in place (`set_array`): this runs once per iteration, on the training thread. Regions are
    stored in the narrowest unsigned dtype that holds them (|u1 up to 255 regions); readers widen
    them to int64."""
    k = e.iteration
    messages = {"/iteration/scalars": CLASSES["IterationScalars"](
        iteration=k, epoch=e.epoch, J=e.J, J_stderr=e.J_stderr, grad_norm=e.grad_norm,
        convergence_statistic=e.convergence_statistic, n_regions_before=e.n_regions_before,
        n_regions_after=e.n_regions_after, n_params_before=len(e.params_before),
        n_params_after=len(e.params_after), step_size=e.step_size, seed_spawn_key=e.seed_spawn_key,
    )}
    if with_batch:
        messages["/iteration/batch"] = encode_batch(k, e.batch, record_dtype)
    gradient = messages["/iteration/gradient"] = CLASSES["IterationGradient"](iteration=k)
    set_array(gradient.grad_mean, e.grad_mean)
    set_array(gradient.grad_per_trajectory, e.grad_per_trajectory)
    set_array(gradient.baseline, e.baseline)
    update = messages["/iteration/update"] = CLASSES["IterationUpdate"](iteration=k)
    set_array(update.params_before, e.params_before)
    set_array(update.grad_applied, e.grad_applied)
    set_array(update.params_after, e.params_after)
    for name, v in sorted(e.optimizer_state.items()):
        state = update.optimizer_state.add(name=name)
        set_array(state.array, v)
    return messages


def decode_update(u, where: str) -> dict[str, object]:
    """The arrays of an IterationUpdate message."""
    return {
        "params_before": _arr(u, "params_before", where),
        "grad_applied": _arr(u, "grad_applied", where),
        "params_after": _arr(u, "params_after", where),
        "optimizer_state": {n.name: decode_array(n.array, f"{where}.optimizer_state.{n.name}") for n in u.optimizer_state},
    }


def decode_iteration(parts: dict[str, object]) -> IterationDone:
    """The IterationDone of an iteration's messages; without a /iteration/batch message (a record
    made with --record-batches searches or none) its batch is None."""
    s, g, u = (parts[t] for t in ("/iteration/scalars", "/iteration/gradient", "/iteration/update"))
    b = parts.get("/iteration/batch")
    where = f"iteration {s.iteration}"
    return IterationDone(
        iteration=int(s.iteration),
        epoch=int(s.epoch),
        seed_spawn_key=tuple(int(x) for x in s.seed_spawn_key),
        batch=None if b is None else decode_batch(b, where),
        grad_mean=_arr(g, "grad_mean", where),
        grad_per_trajectory=_arr(g, "grad_per_trajectory", where),
        baseline=_arr(g, "baseline", where),
        **decode_update(u, where),
        J=s.J,
        J_stderr=s.J_stderr,
        grad_norm=s.grad_norm,
        convergence_statistic=s.convergence_statistic,
        n_regions_before=int(s.n_regions_before),
        n_regions_after=int(s.n_regions_after),
        step_size=s.step_size,
    )


def _regions(batch, where: str) -> np.ndarray:
    """The batch's regions as int64, whatever integer dtype the record holds them in."""
    regions = _arr(batch, "regions", where)
    if regions.dtype.kind not in "iu":
        raise FormatError(f"{where}.regions: dtype {regions.dtype.str} is not an integer type")
    return regions.astype(np.int64, copy=False)


def encode_split_search(e: SplitSearched):
    r = e.result
    tests = {name: encode_array(getattr(r.test, name)) for name in _TEST_FIELDS + _NEW_TEST_FIELDS
             if getattr(r.test, name) is not None}
    if r.pool is not None:  # (a single-batch search writes none of these: its bytes are those of before)
        tests.update(pooled_iterations=encode_array(r.pool.iterations), pool_ess=r.pool.ess,
                     window_ess=encode_array(r.pool.window_ess), log_weights=encode_array(r.pool.log_weights),
                     batch_ess=encode_array(r.pool.batch_ess))
    return CLASSES["SplitSearch"](
        iteration=e.iteration, epoch=e.epoch, attempt=e.attempt, region_rank=e.region_rank, region=r.region,
        axis=r.axis, region_variance=e.region_variance, found=r.found, chosen=r.chosen, threshold=r.threshold,
        n_candidates=len(r.thresholds), n_valid=int(r.test.valid.sum()), alpha=e.settings.alpha,
        candidates_setting=e.settings.candidates, min_angles=e.settings.min_angles,
        candidate_steps=encode_array(r.candidate_steps), thresholds=encode_array(r.thresholds),
        norm_left=encode_array(r.norm_left), norm_right=encode_array(r.norm_right),
        grad_left=encode_array(r.grad_left), grad_right=encode_array(r.grad_right),
        chosen_angles=encode_array(r.chosen_angles), split_test=e.settings.test, correction=e.settings.correction,
        **tests,
    )


def decode_split_search(msg, settings: SplitTestSettings) -> SplitSearched:
    where = f"split search at iteration {msg.iteration}"
    test = SplitTest(**{name: _arr(msg, name, where) for name in _TEST_FIELDS},
                     **{name: _arr(msg, name, where) for name in _NEW_TEST_FIELDS if msg.HasField(name)})
    result = SplitSearchResult(
        region=int(msg.region), axis=int(msg.axis), candidate_steps=_arr(msg, "candidate_steps", where),
        thresholds=_arr(msg, "thresholds", where), test=test, norm_left=_arr(msg, "norm_left", where),
        norm_right=_arr(msg, "norm_right", where), chosen=int(msg.chosen), grad_left=_arr(msg, "grad_left", where),
        grad_right=_arr(msg, "grad_right", where), chosen_angles=_arr(msg, "chosen_angles", where),
        pool=_pool(msg, where),
    )
    if (msg.alpha, msg.candidates_setting, msg.min_angles) != (settings.alpha, settings.candidates, settings.min_angles):
        settings = replace(settings, alpha=msg.alpha, candidates=int(msg.candidates_setting), min_angles=int(msg.min_angles))
    if msg.split_test and (msg.split_test, msg.correction) != (settings.test, settings.correction):
        settings = replace(settings, test=msg.split_test, correction=msg.correction)
    return SplitSearched(int(msg.iteration), int(msg.epoch), int(msg.attempt), int(msg.region_rank),
                         msg.region_variance, result, settings)


def _pool(msg, where: str) -> PoolInfo | None:
    """The pool of a pooled search (issue 22), None for a single-batch one."""
    if not msg.HasField("pooled_iterations"):
        return None
    iterations = _arr(msg, "pooled_iterations", where)
    log_weights = _arr(msg, "log_weights", where)
    window_ess, batch_ess = _arr(msg, "window_ess", where), _arr(msg, "batch_ess", where)
    if (iterations.ndim != 1 or iterations.dtype.kind not in "iu" or log_weights.ndim != 1 or window_ess.ndim != 1
            or batch_ess.shape != window_ess.shape):
        raise FormatError(f"{where}: malformed pool (pooled_iterations, log_weights, window_ess, batch_ess)")
    if len(iterations) == 0 or len(window_ess) < len(iterations) or len(log_weights) % len(iterations):
        raise FormatError(f"{where}: pool of {len(iterations)} iterations with {len(log_weights)} weights and "
                          f"{len(window_ess)} window sizes")
    return PoolInfo(iterations.astype(np.int64, copy=False), float(msg.pool_ess), window_ess, log_weights, batch_ess)


def encode_split_applied(e: SplitApplied):
    return CLASSES["SplitApplied"](
        iteration=e.iteration, new_epoch=e.new_epoch, region=e.region, new_region=e.new_region, axis=e.axis,
        threshold=e.threshold, partition=encode_partition(e.partition),
        params_replicated=encode_array(e.params_replicated), grad_left=encode_array(e.grad_left),
        grad_right=encode_array(e.grad_right),
    )


def decode_split_applied(msg) -> SplitApplied:
    where = f"split applied at iteration {msg.iteration}"
    return SplitApplied(
        iteration=int(msg.iteration), new_epoch=int(msg.new_epoch), region=int(msg.region),
        new_region=int(msg.new_region), axis=int(msg.axis), threshold=msg.threshold,
        partition=decode_partition(msg.partition, where + ".partition"),
        params_replicated=_arr(msg, "params_replicated", where), grad_left=_arr(msg, "grad_left", where),
        grad_right=_arr(msg, "grad_right", where),
    )


def encode_partition_snapshot(first_iteration: int, epoch: int, partition: Partition | None, theta: np.ndarray):
    msg = CLASSES["PartitionSnapshot"](first_iteration=first_iteration, epoch=epoch, theta=encode_array(theta))
    if partition is not None:
        msg.partition.CopyFrom(encode_partition(partition))
    return msg


def encode_run_evaluation(e: RunEvaluated, seed: int):
    return CLASSES["RunEvaluation"](
        iterations=e.iterations, episodes=e.episodes, seed=seed, seed_spawn_key=list(e.seed_spawn_key), J=e.J,
        J_stderr=e.J_stderr, ci95_low=e.ci95_low, ci95_high=e.ci95_high,
    )


def decode_run_evaluation(msg) -> RunEvaluated:
    return RunEvaluated(
        iterations=int(msg.iterations), episodes=int(msg.episodes),
        seed_spawn_key=tuple(int(x) for x in msg.seed_spawn_key), J=msg.J, J_stderr=msg.J_stderr,
        ci95_low=msg.ci95_low, ci95_high=msg.ci95_high,
    )


def encode_run_finished(e: RunFinished):
    msg = CLASSES["RunFinished"](
        reason=e.reason, iterations=e.iterations, n_splits=e.n_splits, expansion_stopped=e.expansion_stopped,
        final_J=e.final_J, message=e.message, final_params=encode_array(e.final_params),
    )
    if e.partition is not None:
        msg.partition.CopyFrom(encode_partition(e.partition))
    return msg


def decode_run_finished(msg) -> RunFinished:
    return RunFinished(
        reason=msg.reason, iterations=int(msg.iterations), n_splits=int(msg.n_splits),
        expansion_stopped=msg.expansion_stopped, final_params=_arr(msg, "final_params", "run finished"),
        partition=decode_partition(msg.partition, "run finished.partition") if msg.HasField("partition") else None,
        final_J=msg.final_J, message=msg.message,
    )
