"""When has the current policy space been optimized "until convergence" (Algorithm 1, line 2)?

A windowed signal-to-noise test on the gradient, restarted at every expansion:

    T = || mean of the last W gradient estimates ||^2  /  ( mean_k tr Cov_k / (N W) )

where tr Cov_k is the trace of the sample covariance of iteration k's per-trajectory gradients,
so the denominator estimates the variance that the window's mean gradient would have if the
true gradient were zero. At a stationary point E[T] is about 1; far from it T grows with the
squared gradient. The epoch is converged when it has run at least W iterations and
T <= threshold.

The window is a fixed number of the epoch's own iterations, so the test is equally strict in
every epoch (the public research code compared against a global iteration counter, which makes
the criterion weaker as training goes on).
"""

from __future__ import annotations

from collections import deque

import numpy as np


class ConvergenceTest:
    def __init__(self, window: int, threshold: float) -> None:
        self.window = window
        self.threshold = threshold
        self._grads: deque[np.ndarray] = deque(maxlen=window)
        self._noise: deque[float] = deque(maxlen=window)
        self._statistic = float("nan")  # of the current window (update computes it once)

    def reset(self) -> None:
        """Start a new epoch (the parameter vector changed shape)."""
        self._grads.clear()
        self._noise.clear()
        self._statistic = float("nan")

    def update(self, mean_grad: np.ndarray, per_trajectory: np.ndarray) -> float:
        """Add one iteration; returns T (NaN until the window is full)."""
        n = len(per_trajectory)
        self._grads.append(mean_grad)
        self._noise.append(float(per_trajectory.var(axis=0, ddof=1).sum()) / n)
        self._statistic = self._compute()
        return self._statistic

    def statistic(self) -> float:
        """T of the current window; NaN until it is full."""
        return self._statistic

    def _compute(self) -> float:
        if len(self._grads) < self.window:
            return float("nan")
        mean = np.mean(self._grads, axis=0)
        noise = np.mean(self._noise) / self.window
        if noise <= 0:
            return 0.0 if not mean.any() else float("inf")
        return float(mean @ mean / noise)

    def converged(self) -> bool:
        return bool(self._statistic <= self.threshold)  # NaN (window not full) compares False
