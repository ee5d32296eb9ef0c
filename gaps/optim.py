"""Gradient-ascent optimizers whose state can grow with the parameter vector.

When GAPS splits region m, the right child's parameters are appended (see `Partition.split`);
`grow(rows_from)` appends the optimizer state of the listed parameter entries, so the
children start from the parent's Adam moments. The step count is shared.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

OPTIMIZERS = ("adam", "constant")
STEP_SCHEDULES = ("constant", "inverse-sqrt")


def scheduled_step(step_size: float, schedule: str, iteration: int) -> float:
    """eta_k: constant, or eta / sqrt(k + 1) (the optimizer's step size, Adam's learning rate)."""
    if schedule == "constant":
        return step_size
    if schedule == "inverse-sqrt":
        return step_size / float(np.sqrt(iteration + 1))
    raise ValueError(f"unknown step schedule {schedule!r}; choose one of {STEP_SCHEDULES}")


@dataclass
class ConstantStep:
    step_size: float
    kind: str = "constant"

    def step(self, params: np.ndarray, grad: np.ndarray) -> np.ndarray:
        return params + self.step_size * grad

    def grow(self, copy_from: np.ndarray) -> None:
        pass

    def state(self) -> dict[str, np.ndarray]:
        return {}

    def load_state(self, state: dict[str, np.ndarray], n_params: int) -> None:
        if state:
            raise ValueError(f"a constant step has no state; got {sorted(state)}")


@dataclass
class Adam:
    """Adam (Kingma & Ba) for ascent: theta += lr * m_hat / (sqrt(v_hat) + eps)."""

    step_size: float
    n_params: int
    beta1: float = 0.9
    beta2: float = 0.999
    eps: float = 1e-8
    kind: str = "adam"
    m: np.ndarray = field(init=False)
    v: np.ndarray = field(init=False)
    t: int = field(init=False, default=0)

    def __post_init__(self) -> None:
        self.m = np.zeros(self.n_params)
        self.v = np.zeros(self.n_params)

    def step(self, params: np.ndarray, grad: np.ndarray) -> np.ndarray:
        self.t += 1
        self.m = self.beta1 * self.m + (1 - self.beta1) * grad
        self.v = self.beta2 * self.v + (1 - self.beta2) * grad**2
        m_hat = self.m / (1 - self.beta1**self.t)
        v_hat = self.v / (1 - self.beta2**self.t)
        return params + self.step_size * m_hat / (np.sqrt(v_hat) + self.eps)

    def grow(self, copy_from: np.ndarray) -> None:
        """Append state entries copied from the parameter entries `copy_from`."""
        self.m = np.append(self.m, self.m[copy_from])
        self.v = np.append(self.v, self.v[copy_from])
        self.n_params = len(self.m)

    def state(self) -> dict[str, np.ndarray]:
        return {"m": self.m.copy(), "v": self.v.copy(), "t": np.array(self.t)}

    def load_state(self, state: dict[str, np.ndarray], n_params: int) -> None:
        """Continue from `state()` as recorded (the inverse of `state`)."""
        if set(state) != {"m", "v", "t"}:
            raise ValueError(f"Adam state needs m, v and t; got {sorted(state)}")
        m, v, t = (np.asarray(state[k]) for k in ("m", "v", "t"))
        if m.shape != (n_params,) or v.shape != (n_params,) or t.shape != () or t.dtype.kind not in "iu":
            raise ValueError(f"Adam state of shapes m {m.shape}, v {v.shape}, t {t.shape} for {n_params} parameters")
        self.m, self.v, self.t, self.n_params = m.astype(float), v.astype(float), int(t), n_params


def make_optimizer(kind: str, step_size: float, n_params: int, beta1: float, beta2: float, eps: float):
    if kind == "adam":
        return Adam(step_size, n_params, beta1, beta2, eps)
    if kind == "constant":
        return ConstantStep(step_size)
    raise ValueError(f"unknown optimizer {kind!r}; choose one of {OPTIMIZERS}")
