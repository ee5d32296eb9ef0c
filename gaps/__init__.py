"""GAPS (Gradient-based Adaptive Policy Search) and the GPOMDP baseline, vectorized over trajectories.

    from gaps import Config, train
    result = train(Config(env="lqr1d", algo="gaps", iterations=300, seed=0))

The algorithm emits typed events (`gaps.events`) to a `Recorder`; it does no file I/O and
prints nothing.

Importing `gaps` first pins numpy's and OpenBLAS's CPU-dependent kernels (`gaps.cpu_dispatch`),
so that a run computes the same bits on any x86-64 CPU; it has to happen before numpy loads.
"""

from . import cpu_dispatch as _cpu_dispatch

_cpu_dispatch.pin()  # noqa: E402 - before anything below imports numpy

from .config import Config, ConfigError
from .events import ListRecorder, NullRecorder, Recorder
from .train import TrainingDiverged, TrainResult, train

__all__ = ["Config", "ConfigError", "ListRecorder", "NullRecorder", "Recorder", "TrainResult", "TrainingDiverged", "train"]
