"""Batched environments: N episodes stepped at once.

Every environment has the same small interface (`BatchEnv`): `reset(n, rng)` draws n start
states, `step(actions, rng)` advances all n episodes and returns next states, rewards
and a `terminated` mask. Rewards are computed on the state *before* the transition, as in the
paper's environments. Episodes that terminated keep being stepped by the caller with
arbitrary actions; `gaps.rollout` masks those steps out with its `alive` array.
"""

from __future__ import annotations

import difflib
import re
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from .mujoco_envs import MujocoBatchEnv


class BatchEnv(Protocol):
    """What `gaps.rollout` needs from an environment."""

    name: str
    state_dim: int
    action_dim: int
    discrete_actions: int  # 0 for continuous actions, else the number of discrete actions

    def reset(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """Start n episodes; returns states of shape (n, state_dim)."""
        ...

    def step(
        self, actions: np.ndarray, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Apply actions (n, action_dim); returns (next_states (n, dS), rewards (n,), terminated (n,))."""
        ...


@dataclass
class LQR:
    """Linear-quadratic regulator as in the research group's public code.

    s' = A s + B a, reward -(s'Qs + a'Ra) on the state before the transition, no noise, no
    clipping, s0 ~ U[-s0_bound, s0_bound]^d, episodes of exactly H steps.
    """

    state_dim: int = 1
    A: np.ndarray = field(default=None)  # type: ignore[assignment]
    B: np.ndarray = field(default=None)  # type: ignore[assignment]
    Q: np.ndarray = field(default=None)  # type: ignore[assignment]
    R: np.ndarray = field(default=None)  # type: ignore[assignment]
    s0_bound: float = 5.0
    discrete_actions: int = 0

    def __post_init__(self) -> None:
        d = self.state_dim
        eye = np.eye(d)
        self.A = 0.9 * eye if self.A is None else np.asarray(self.A, dtype=float)
        self.B = 0.9 * eye if self.B is None else np.asarray(self.B, dtype=float)
        self.Q = eye if self.Q is None else np.asarray(self.Q, dtype=float)
        self.R = eye if self.R is None else np.asarray(self.R, dtype=float)
        self.action_dim = self.B.shape[1] if self.B.ndim == 2 else -1
        expected = {"A": (d, d), "B": (d, self.action_dim), "Q": (d, d), "R": (self.action_dim, self.action_dim)}
        for key, shape in expected.items():
            if getattr(self, key).shape != shape or self.action_dim < 1:
                raise ValueError(f"LQR matrix {key} has shape {getattr(self, key).shape}; expected {shape} "
                                 f"for state_dim {d}")
        self.name = f"lqr{d}d"
        self._state: np.ndarray | None = None

    @property
    def s0_mean(self) -> np.ndarray:
        return np.zeros(self.state_dim)

    @property
    def s0_cov(self) -> np.ndarray:
        # Variance of U[-b, b] is (2b)^2 / 12.
        return np.eye(self.state_dim) * (2 * self.s0_bound) ** 2 / 12.0

    def reset(self, n: int, rng: np.random.Generator) -> np.ndarray:
        self._state = rng.uniform(-self.s0_bound, self.s0_bound, size=(n, self.state_dim))
        return self._state.copy()

    def step(self, actions, rng):
        s = self._state
        # Row-vector form: s' = s A' + a B'; reward uses s and a before the transition.
        rewards = -(np.add.reduce((s @ self.Q) * s, axis=1) + np.add.reduce((actions @ self.R) * actions, axis=1))
        self._state = s @ self.A.T + actions @ self.B.T
        return self._state.copy(), rewards, np.zeros(len(s), dtype=bool)


@dataclass
class TwoState:
    """The paper's section-5 example: two states, two actions, one-step episodes, gamma = 1.

    States are encoded as the scalar 0.0 (s1) and 1.0 (s2); actions as the index 0 (a1) or
    1 (a2). r(s1, a1) = r(s2, a2) = +1, r(s1, a2) = r(s2, a1) = -1, so with a policy that
    cannot tell the states apart the expected return is 0 for every parameter (eq. 8).
    The final state repeats the start state: the episode ends after its only step.
    """

    name: str = "two-state"
    state_dim: int = 1
    action_dim: int = 1
    discrete_actions: int = 2

    def reset(self, n: int, rng: np.random.Generator) -> np.ndarray:
        self._state = rng.integers(0, 2, size=(n, 1)).astype(float)
        return self._state.copy()

    def step(self, actions, rng):
        s = self._state[:, 0]
        a = actions[:, 0]
        rewards = np.where(s == a, 1.0, -1.0)
        return self._state.copy(), rewards, np.ones(len(s), dtype=bool)


@dataclass
class Minigolf:
    """Minigolf (Penner 2002; Tirinzoni et al. 2019), N balls putted at once.

    The state is the distance x to the hole, x0 ~ U[0, 20]. The drawn action (putt strength)
    is clipped to [1e-5, 5]; the ball gets speed u = a * putter_length * (1 + eps) with
    eps ~ N(0, 0.3^2) truncated to |eps| <= 1, and rolls u^2 / (2 d) towards (and past) the
    hole, d = 5/7 * friction * 9.81. Reward on the state *before* the step: x > 0 costs -1
    and the episode goes on; -4 <= x <= 0 (in the hole) gives 0 and the episode ends; x < -4
    (overshot) gives -100 and ends. Terminal states stay terminal (x never grows).
    """

    name: str = "minigolf"
    state_dim: int = 1
    action_dim: int = 1
    discrete_actions: int = 0
    min_pos: float = 0.0
    max_pos: float = 20.0
    min_action: float = 1e-5
    max_action: float = 5.0
    putter_length: float = 1.0
    friction: float = 0.131
    noise_std: float = 0.3
    hole_low: float = -4.0  # x in [hole_low, 0] is in the hole

    @property
    def deceleration(self) -> float:
        return 5.0 / 7.0 * self.friction * 9.81

    def reset(self, n: int, rng: np.random.Generator) -> np.ndarray:
        self._state = rng.uniform(self.min_pos, self.max_pos, size=(n, 1))
        return self._state.copy()

    def _putt_noise(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """eps ~ N(0, noise_std^2) truncated to [-1, 1], by redrawing the rejected ones."""
        eps = self.noise_std * rng.standard_normal(n)
        bad = np.abs(eps) > 1.0
        while bad.any():
            eps[bad] = self.noise_std * rng.standard_normal(int(bad.sum()))
            bad = np.abs(eps) > 1.0
        return eps

    def step(self, actions, rng):
        x = self._state[:, 0]
        a = np.clip(actions[:, 0], self.min_action, self.max_action)
        u = a * self.putter_length * (1.0 + self._putt_noise(len(x), rng))
        rewards = np.where(x > 0, -1.0, np.where(x < self.hole_low, -100.0, 0.0))
        terminated = x <= 0
        self._state = (x - u**2 / (2.0 * self.deceleration))[:, None]
        return self._state.copy(), rewards, terminated


@dataclass(frozen=True)
class EnvPreset:
    """Paper settings for one task (section 6 and appendix C, gamma from the public scripts)."""

    iterations: int  # appendix C table 2 ("Epoch")
    horizon: int
    gamma: float
    gpomdp_step: float  # appendix C table 3a (GPOMDP always uses Adam there)
    gaps_step: float  # table 3b
    gaps_optimizer: str
    eval_episodes: int = 10_000  # fresh episodes of the final evaluation (/run/evaluation)


_LQR_PRESET = EnvPreset(iterations=1000, horizon=10, gamma=0.9, gpomdp_step=0.01, gaps_step=0.001, gaps_optimizer="constant")
# Not in the paper: a small constant step for the section-5 example (one-step episodes, gamma = 1).
_TWO_STATE_PRESET = EnvPreset(iterations=200, horizon=1, gamma=1.0, gpomdp_step=0.1, gaps_step=0.1, gaps_optimizer="constant")
# Appendix C, tables 2 (iterations "Epoch", N = 100, H) and 3 (step sizes); gamma 0.995 from the
# public scripts (../shared/REFERENCE.md).
_PRESETS = {
    "minigolf": EnvPreset(iterations=1000, horizon=200, gamma=0.995, gpomdp_step=0.1, gaps_step=0.01, gaps_optimizer="constant"),
    "swimmer": EnvPreset(iterations=1000, horizon=200, gamma=0.995, gpomdp_step=0.01, gaps_step=0.001, gaps_optimizer="constant", eval_episodes=200),
    "halfcheetah": EnvPreset(iterations=1000, horizon=100, gamma=0.995, gpomdp_step=0.01, gaps_step=1.0, gaps_optimizer="adam", eval_episodes=200),
    "ant": EnvPreset(iterations=1500, horizon=200, gamma=0.995, gpomdp_step=0.01, gaps_step=0.0001, gaps_optimizer="constant", eval_episodes=200),
}
MUJOCO_ENVS = ("swimmer", "halfcheetah", "ant")  # gymnasium's Swimmer-v4, HalfCheetah-v4, Ant-v4

ENV_NAMES = ("lqr1d", "lqr2d", "lqr<k>d", "two-state", "minigolf", *MUJOCO_ENVS)
_LQR_NAME = re.compile(r"^lqr([1-9][0-9]*)d$")
MAX_LQR_DIM = 1000


class UnknownEnvironment(ValueError):
    pass


def nearest(name: str, options) -> str | None:
    """The option a mistyped `name` most likely meant (case aside, or by difflib), or None."""
    lowered = {o.lower(): o for o in options}
    if name.lower() in lowered:
        return lowered[name.lower()]
    close = difflib.get_close_matches(name.lower(), list(lowered), n=1, cutoff=0.6)
    return lowered[close[0]] if close else None


def did_you_mean(name: str, options) -> str:
    """'; did you mean 'x'?' for the option nearest a mistyped `name`, or '' when none is near."""
    if re.fullmatch(r"lqr[1-9][0-9]*", name.lower()) and "lqr1d" in options:  # lqr3 -> lqr3d
        return f"; did you mean {name.lower() + 'd'!r}?"
    match = nearest(name, options)
    return f"; did you mean {match!r}?" if match else ""


def _unknown(name: str) -> UnknownEnvironment:
    hint = did_you_mean(name, [n for n in ENV_NAMES if n != "lqr<k>d"])
    return UnknownEnvironment(f"unknown environment {name!r}{hint} (choose one of {', '.join(ENV_NAMES)})")


def make_env(name: str, threads: int = 0) -> BatchEnv:
    """Build an environment by name: 'lqr1d', 'lqr2d', any 'lqr<k>d', 'two-state', 'minigolf',
    'swimmer', 'halfcheetah' or 'ant'.

    threads: simulation threads of the MuJoCo tasks (0: all cores); the others ignore it.
    """
    m = _LQR_NAME.match(name)
    if m:
        if int(m.group(1)) > MAX_LQR_DIM:
            raise UnknownEnvironment(f"{name}: LQR dimensions above {MAX_LQR_DIM} are not supported")
        return LQR(state_dim=int(m.group(1)))
    if name == "two-state":
        return TwoState()
    if name == "minigolf":
        return Minigolf()
    if name in MUJOCO_ENVS:  # (gaps.mujoco_envs loads MuJoCo itself, only when a task is built)
        return MujocoBatchEnv(name, threads=threads)
    raise _unknown(name)


def env_preset(name: str) -> EnvPreset:
    if _LQR_NAME.match(name):
        return _LQR_PRESET
    if name == "two-state":
        return _TWO_STATE_PRESET
    if name in _PRESETS:
        return _PRESETS[name]
    raise _unknown(name)


def preset_table() -> str:
    """One line per named environment with its preset, for help texts."""
    named = {"lqr<k>d": _LQR_PRESET, "two-state": _TWO_STATE_PRESET, **_PRESETS}
    return "; ".join(
        f"{name}: {p.iterations} iterations, H={p.horizon}, gamma={p.gamma}, gpomdp adam {p.gpomdp_step:g}, "
        f"gaps {p.gaps_optimizer} {p.gaps_step:g}, {p.eval_episodes} evaluation episodes"
        for name, p in named.items()
    )
