"""Swimmer-v4, HalfCheetah-v4 and Ant-v4, N episodes stepped at once on MuJoCo's batch engine.

The models are gymnasium's own XML assets, and every quantity follows gymnasium's -v4 source
(`gymnasium/envs/mujoco/{swimmer,half_cheetah,ant}_v4.py` with their default arguments):

* start states: `mj_resetData`, then qpos = qpos0 + U[-0.1, 0.1]^nq and qvel = qvel0 +
  U[-0.1, 0.1]^nv (Swimmer) or 0.1 N(0, 1)^nv (HalfCheetah, Ant), then `mj_forward` (gymnasium's
  `set_state`); the noise is drawn from the numpy Generator passed to `reset`;
* one step = `frame_skip` calls to `mj_step` with ctrl = the action (4 for Swimmer, 5 for the
  others); the engine's simulations are bit-identical to a loop over one MjData each;
* observations: qpos without the first 2 (Swimmer, Ant) or 1 (HalfCheetah) coordinates, then
  qvel: 8, 17 and 27 values (Ant-v4's contact forces are off by default);
* rewards: forward velocity (x of qpos[0] for Swimmer and HalfCheetah, of the torso's xpos for
  Ant, difference over dt = timestep * frame_skip) minus ctrl_cost_weight |a|^2 (1e-4, 0.1,
  0.5); Ant adds its healthy reward 1 (always paid, since it terminates when unhealthy);
* terminations: Ant only, when qpos/qvel are not all finite or qpos[2] leaves [0.2, 1.0];
  Swimmer and HalfCheetah never terminate (gymnasium's 1000-step time limit is a truncation,
  and the horizon here is at most what the caller rolls out).

One deliberate difference, from the paper's appendix C: the drawn action is clipped to the
action box ([-1, 1]) before it is applied *and* before the control cost (gymnasium charges the
cost on the unclipped action; MuJoCo clamps ctrl to the same box, so the dynamics agree).

Episodes that have terminated are not stepped again (their state is frozen, their reward 0,
`terminated` stays True); `gaps.rollout` masks those steps out anyway.
"""

from __future__ import annotations

import os
import re
import warnings
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class MujocoTask:
    """The constants of one gymnasium -v4 task (its constructor's defaults)."""

    name: str
    gym_id: str
    xml: str
    frame_skip: int
    ctrl_cost_weight: float
    excluded_positions: int  # leading qpos entries left out of the observation
    qvel_noise: str  # "uniform" (Swimmer) or "normal" (HalfCheetah, Ant)
    reset_noise_scale: float = 0.1
    forward_body: str | None = None  # None: x of qpos[0]; else the x of this body's xpos
    healthy_reward: float = 0.0
    healthy_z_range: tuple[float, float] | None = None  # terminate when qpos[2] leaves it


TASKS = {
    "swimmer": MujocoTask("swimmer", "Swimmer-v4", "swimmer.xml", 4, 1e-4, 2, "uniform"),
    "halfcheetah": MujocoTask("halfcheetah", "HalfCheetah-v4", "half_cheetah.xml", 5, 0.1, 1, "normal"),
    "ant": MujocoTask("ant", "Ant-v4", "ant.xml", 5, 0.5, 2, "normal", forward_body="torso",
                      healthy_reward=1.0, healthy_z_range=(0.2, 1.0)),
}


def gymnasium_asset(xml: str) -> str:
    """Path of one of the gymnasium package's MuJoCo model files."""
    import gymnasium  # noqa: PLC0415 - only the MuJoCo tasks need it

    return os.path.join(os.path.dirname(gymnasium.__file__), "envs", "mujoco", "assets", xml)


_TOTALMASS = re.compile(r'\s+settotalmass="([^"]+)"')


def load_model(path: str):
    """The compiled MjModel of an XML file, as MuJoCo compiles it, without MuJoCo's side effects.

    HalfCheetah's XML sets the deprecated compiler attribute `settotalmass`, for which MuJoCo
    prints a warning and appends it to MUJOCO_LOG.TXT in the working directory. The attribute is
    removed in memory and applied the way the warning itself says (`mj_setTotalmass` then
    `mj_setConst` on the compiled model: the same model, tested); any other MuJoCo warning during
    the compile becomes a Python RuntimeWarning instead of a log file.
    """
    import mujoco  # noqa: PLC0415 - LQR users need not load MuJoCo

    with open(path) as f:
        xml = f.read()
    total = _TOTALMASS.search(xml)
    messages: list[str] = []
    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(messages.append)
    try:
        if total is None:
            model = mujoco.MjModel.from_xml_path(path)
        else:
            model = mujoco.MjModel.from_xml_string(_TOTALMASS.sub("", xml, count=1))
            mujoco.mj_setTotalmass(model, float(total.group(1)))
            mujoco.mj_setConst(model, mujoco.MjData(model))
    finally:
        mujoco.set_mju_user_warning(previous)
    for message in messages:
        warnings.warn(f"MuJoCo: {message.strip()}", RuntimeWarning, stacklevel=2)
    return model


def default_threads() -> int:
    """All cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        return os.cpu_count() or 1


class MujocoBatchEnv:
    """A gymnasium -v4 MuJoCo task as a `gaps.envs.BatchEnv`, on `mujoco.batch.Batch`.

    threads: the batch's thread pool size; 0 (default) means all cores. Results do not depend
    on it (the engine is bit-identical to a plain MjData loop at any thread count).
    """

    discrete_actions = 0

    def __init__(self, task: MujocoTask | str, threads: int = 0) -> None:
        import mujoco  # noqa: PLC0415 - LQR users need not load MuJoCo

        self.task = TASKS[task] if isinstance(task, str) else task
        self.name = self.task.name
        self.threads = int(threads)
        if self.threads < 0:
            raise ValueError(f"threads must be >= 0 (0: all cores); got {threads}")
        self._mujoco = mujoco
        self.model = load_model(gymnasium_asset(self.task.xml))
        m = self.model
        self.nq, self.nv = m.nq, m.nv
        self.state_dim = m.nq - self.task.excluded_positions + m.nv
        self.action_dim = m.nu
        bounds = m.actuator_ctrlrange.copy()
        self.action_low, self.action_high = bounds[:, 0].copy(), bounds[:, 1].copy()
        self.dt = m.opt.timestep * self.task.frame_skip  # as gymnasium's MujocoEnv.dt
        self.init_qpos = m.qpos0.copy()  # gymnasium's init_qpos: MjData(model).qpos
        self.init_qvel = np.zeros(m.nv)
        self._body = -1 if self.task.forward_body is None else m.body(self.task.forward_body).id
        self._batch = None
        self._n = 0
        self.initial_qpos: np.ndarray | None = None  # the last reset's start state, (n, nq)
        self.initial_qvel: np.ndarray | None = None

    def memory_estimate(self, n: int) -> int:
        """Rough bytes of the engine for n episodes: state rows, bound outputs, per-thread MjData."""
        m, mj = self.model, self._mujoco
        row = mj.mj_stateSize(m, mj.mjtState.mjSTATE_INTEGRATION) + 3 * m.nbody  # + the bound xpos
        threads = self.threads or default_threads()
        return 8 * n * row + min(threads, n) * (m.narena + m.nbuffer)

    # -- the engine ---------------------------------------------------------------------------
    def _engine(self, n: int):
        """The batch for n simulations, made once per n (threads and per-thread data are reused)."""
        if self._batch is None or self._n != n:
            from mujoco import batch as mjbatch  # noqa: PLC0415

            self._batch = mjbatch.Batch(self.model, nsim=n, nthread=self.threads)
            self._n = n
            b = self._batch
            self._qpos, self._qvel, self._ctrl = b.bind("qpos"), b.bind("qvel"), b.bind("ctrl")
            self._xpos = b.bind("xpos") if self._body >= 0 else None
            offset, size = b._component(self._mujoco.mjtState.mjSTATE_QPOS)  # noqa: SLF001
            qvel_offset, _ = b._component(self._mujoco.mjtState.mjSTATE_QVEL)  # noqa: SLF001
            # qpos and qvel are adjacent in a state row, so the observation is one slice of it
            self._obs_slice = (
                slice(offset + self.task.excluded_positions, offset + size + self.nv)
                if qvel_offset == offset + size else None
            )
        return self._batch

    @property
    def engine(self):
        """The `mujoco.batch.Batch` of the current episodes (after `reset`)."""
        return self._batch

    def _observe(self) -> np.ndarray:
        if self._obs_slice is not None:
            return self._batch.state[:, self._obs_slice].copy()
        return np.concatenate([self._qpos[:, self.task.excluded_positions:], self._qvel], axis=1)

    def _forward_position(self) -> np.ndarray:
        if self._xpos is None:
            return self._qpos[:, 0].copy()
        return self._xpos[:, self._body, 0].copy()

    def _healthy(self) -> np.ndarray:
        low, high = self.task.healthy_z_range
        z = self._qpos[:, 2]
        if self._obs_slice is not None:  # qpos and qvel adjacent: one test over both
            start = self._obs_slice.start - self.task.excluded_positions
            finite = np.logical_and.reduce(np.isfinite(self._batch.state[:, start:self._obs_slice.stop]), axis=1)
        else:
            finite = np.isfinite(self._qpos).all(axis=1) & np.isfinite(self._qvel).all(axis=1)
        return finite & (low <= z) & (z <= high)

    # -- BatchEnv -----------------------------------------------------------------------------
    def reset(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """Start n episodes from gymnasium's start distribution, drawn from rng."""
        s = self.task.reset_noise_scale
        qpos = self.init_qpos + rng.uniform(-s, s, size=(n, self.nq))
        if self.task.qvel_noise == "uniform":
            qvel = self.init_qvel + rng.uniform(-s, s, size=(n, self.nv))
        else:
            qvel = self.init_qvel + s * rng.standard_normal((n, self.nv))
        return self.set_state(qpos, qvel)

    def set_state(self, qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
        """Start len(qpos) episodes at these states, as gymnasium's reset + set_state; returns obs."""
        qpos, qvel = np.asarray(qpos, dtype=float), np.asarray(qvel, dtype=float)
        n = len(qpos)
        if qpos.shape != (n, self.nq) or qvel.shape != (n, self.nv):
            raise ValueError(f"{self.name}: qpos {qpos.shape} / qvel {qvel.shape}; expected ({n}, {self.nq}) / "
                             f"({n}, {self.nv})")
        b = self._engine(n)
        b.reset(stage=self._mujoco.mjtStage.mjSTAGE_NONE)  # mj_resetData
        self._qpos[:] = qpos
        self._qvel[:] = qvel
        b.forward()  # mj_forward, as gymnasium's set_state
        self.initial_qpos, self.initial_qvel = qpos.copy(), qvel.copy()
        self._x = self._forward_position()
        self._done = np.zeros(n, dtype=bool)
        self._all_running = True
        return self._observe()

    def clip(self, actions: np.ndarray) -> np.ndarray:
        """The drawn action clipped to the action box (paper, appendix C)."""
        return np.asarray(actions).clip(self.action_low, self.action_high)

    def step(self, actions: np.ndarray, rng: np.random.Generator | None = None):
        """Step every running episode by frame_skip physics steps with the clipped actions."""
        b = self._batch
        if b is None:
            raise RuntimeError(f"{self.name}: step before reset")
        a = self.clip(np.asarray(actions, dtype=float))
        # Before the physics, which evicts the actions from the cache.
        ctrl_cost = self.task.ctrl_cost_weight * np.add.reduce(np.square(a), axis=1)
        if self._all_running:  # the common case, with no masking to do
            self._ctrl[:] = a
            b.step(nstep=self.task.frame_skip)
            x_after = self._forward_position()
            rewards = self._reward(x_after, ctrl_cost)
            self._x = x_after
            if self.task.healthy_z_range is not None:
                self._done = ~self._healthy()
                self._all_running = not self._done.any()
            return self._observe(), rewards, self._done.copy()
        running = ~self._done
        rewards = np.zeros(self._n)
        if running.any():
            self._ctrl[:] = a
            b.step(ids=np.flatnonzero(running).astype(np.int32), nstep=self.task.frame_skip)
            x_after = self._forward_position()
            rewards = np.where(running, self._reward(x_after, ctrl_cost), 0.0)
            self._x = np.where(running, x_after, self._x)
            if self.task.healthy_z_range is not None:
                self._done = self._done | ~self._healthy()
        return self._observe(), rewards, self._done.copy()

    def _reward(self, x_after: np.ndarray, ctrl_cost: np.ndarray) -> np.ndarray:
        """Forward velocity (+ healthy reward) - control cost, for every episode."""
        velocity = (x_after - self._x) / self.dt
        if self.task.healthy_z_range is not None:
            return velocity + self.task.healthy_reward - ctrl_cost
        return velocity - ctrl_cost
