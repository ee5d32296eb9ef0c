"""Typed training events and the `Recorder` protocol that receives them.

`gaps.train` emits, in this order:

    RunStarted
    for every iteration k:  [SplitSearched ...] [SplitApplied]  IterationDone(k)
    [RunEvaluated]          (when the run completed its iterations and eval_episodes > 0)
    RunFinished

IterationDone closes an iteration: a record that ends after IterationDone(k) holds every
complete iteration up to k. Events hold numpy arrays; recorders must not mutate them. The
algorithm never imports a recorder: files, viewers and progress printing live behind this
protocol (`recorders/`, `replay.cli`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, Union

import numpy as np

from .config import Config
from .partition import Partition
from .rollout import Batch
from .split_search import SplitSearchResult
from .split_test import SplitTestSettings  # recorded with RunStarted and every search


@dataclass(frozen=True)
class RunStarted:
    config: Config  # fully resolved
    env_name: str
    state_dim: int
    action_dim: int
    discrete_actions: int
    policy_kind: str  # "linear" or "piecewise"
    base_family: str  # "linear", "gaussian" or "softmax"
    params_per_region: int  # P (piecewise) or dA*dS (linear)
    initial_params: np.ndarray
    partition: Partition | None
    split_test: SplitTestSettings


@dataclass(frozen=True)
class IterationDone:
    iteration: int
    epoch: int  # epoch of the policy that collected the batch
    seed_spawn_key: tuple[int, ...]  # SeedSequence(config.seed, spawn_key=...) drew this batch
    batch: Batch
    grad_mean: np.ndarray  # (D,) estimate for the policy that acted
    grad_per_trajectory: np.ndarray  # (N, D)
    baseline: np.ndarray  # (H, D) or (1, D)
    params_before: np.ndarray  # (D,) the policy that acted
    grad_applied: np.ndarray  # (D',) the gradient of the update (post-split when a split happened)
    params_after: np.ndarray  # (D',)
    optimizer_state: dict[str, np.ndarray]  # after the update
    J: float  # mean discounted return of the batch
    J_stderr: float
    grad_norm: float
    convergence_statistic: float  # NaN until the window is full
    n_regions_before: int
    n_regions_after: int
    step_size: float  # eta of this iteration's update (after the step schedule)


@dataclass(frozen=True)
class SplitSearched:
    iteration: int
    epoch: int
    attempt: int  # index of this search within the iteration's expansion attempt
    region_rank: int  # 0 = region with the largest gradient variance
    region_variance: float
    result: SplitSearchResult
    settings: SplitTestSettings


@dataclass(frozen=True)
class SplitApplied:
    iteration: int
    new_epoch: int
    region: int  # split region; keeps its index for the left child
    new_region: int  # index of the right child
    axis: int
    threshold: float
    partition: Partition  # after the split
    params_replicated: np.ndarray  # parameters right after replication, before the update step
    grad_left: np.ndarray
    grad_right: np.ndarray


@dataclass(frozen=True)
class RunEvaluated:
    """The final policy on fresh episodes from its own seed stream (`gaps.train.evaluation_key`)."""

    iterations: int  # the policy after this many completed iterations
    episodes: int
    seed_spawn_key: tuple[int, ...]  # SeedSequence(config.seed, spawn_key=...) drew the episodes
    J: float  # mean discounted return
    J_stderr: float
    ci95_low: float  # J -+ 1.96 stderr
    ci95_high: float


@dataclass(frozen=True)
class RunFinished:
    reason: str  # "iterations", "diverged", "interrupted" or "error"
    iterations: int  # completed iterations
    n_splits: int
    expansion_stopped: str  # "", "no valid split", "max splits"
    final_params: np.ndarray
    partition: Partition | None
    final_J: float  # J of the last completed iteration (NaN if none)
    message: str = ""


Event = Union[RunStarted, IterationDone, SplitSearched, SplitApplied, RunEvaluated, RunFinished]


class Recorder(Protocol):
    """A sink for training events."""

    def record(self, event: Event) -> None: ...

    def close(self) -> None: ...


class NullRecorder:
    def record(self, event: Event) -> None:
        pass

    def close(self) -> None:
        pass


@dataclass
class ListRecorder:
    """Keeps every event in memory (tests, notebooks)."""

    events: list = field(default_factory=list)

    def record(self, event: Event) -> None:
        self.events.append(event)

    def close(self) -> None:
        pass

    def of(self, kind: type) -> list:
        return [e for e in self.events if isinstance(e, kind)]


class Tee:
    """Forwards every event to several recorders."""

    def __init__(self, *recorders: Recorder) -> None:
        self.recorders = recorders

    def record(self, event: Event) -> None:
        for r in self.recorders:
            r.record(event)

    def close(self) -> None:
        for r in self.recorders:
            r.close()
