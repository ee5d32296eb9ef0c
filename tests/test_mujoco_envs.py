"""The batched MuJoCo tasks against gymnasium's Swimmer-v4, HalfCheetah-v4 and Ant-v4, step by
step; start-state distributions; threads; clipping; presets; short GAPS runs in 8, 17 and 27
dimensions."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from gaps import Config, ConfigError, train
from gaps.envs import MUJOCO_ENVS, UnknownEnvironment, env_preset, make_env
from gaps.mujoco_envs import TASKS, MujocoBatchEnv, gymnasium_asset, load_model
from gaps.partition import Partition
from gaps.policies import GaussianMean, PiecewisePolicy
from gaps.rollout import rollout

gymnasium = pytest.importorskip("gymnasium")

DIMS = {"swimmer": (8, 2), "halfcheetah": (17, 6), "ant": (27, 8)}


def gym_env(name: str):
    """gymnasium's task, compiled as gymnasium compiles it, but with MuJoCo's warnings (HalfCheetah's
    deprecated settotalmass) dropped instead of appended to MUJOCO_LOG.TXT in the working
    directory, which `make test` left in the repository's root."""
    import mujoco  # noqa: PLC0415

    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(lambda message: None)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "-v4 is out of date"
            return gymnasium.make(TASKS[name].gym_id)
    finally:
        mujoco.set_mju_user_warning(previous)


def test_the_reference_tasks_leave_no_mujoco_log(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for name in MUJOCO_ENVS:
        gym_env(name).close()
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("name", MUJOCO_ENVS)
def test_matches_gymnasium_step_by_step(name):
    """Same start state (via set_state), same actions: same observations, rewards, terminations."""
    n, steps = 3, 60
    env = MujocoBatchEnv(name, threads=2)
    obs = env.reset(n, np.random.default_rng(10))
    # actions partly outside the box [-1, 1]: both sides get the clipped action (appendix C)
    actions = np.random.default_rng(11).normal(0.0, 1.2, size=(steps, n, env.action_dim))
    observations, rewards, terminated = [obs], [], []
    for t in range(steps):
        o, r, d = env.step(actions[t], None)
        observations.append(o), rewards.append(r), terminated.append(d)
    observations, rewards, terminated = np.array(observations), np.array(rewards), np.array(terminated)

    ended = 0
    for i in range(n):
        g = gym_env(name)
        g.reset(seed=12)
        g.unwrapped.set_state(env.initial_qpos[i], env.initial_qvel[i])
        np.testing.assert_array_equal(g.unwrapped._get_obs(), observations[0, i])
        for t in range(steps):
            o, r, term, trunc, _ = g.step(np.clip(actions[t, i], -1.0, 1.0))
            np.testing.assert_array_equal(o, observations[t + 1, i], err_msg=f"{name} episode {i} step {t}")
            assert abs(r - rewards[t, i]) <= 1e-12 * max(1.0, abs(r)), (name, i, t, r, rewards[t, i])
            assert term == terminated[t, i] and not trunc
            if term:
                ended += 1
                # the engine stops stepping an ended episode: frozen state, reward 0, still ended
                assert (observations[t + 1:, i] == observations[t + 1, i]).all()
                assert (rewards[t + 1:, i] == 0).all() and terminated[t:, i].all()
                break
        g.close()
    if name == "ant":
        assert ended >= 1  # these actions flip the ant: the healthy check is exercised
    else:
        assert ended == 0


@pytest.mark.parametrize("name", MUJOCO_ENVS)
def test_dimensions_bounds_and_start_distribution(name):
    env = make_env(name)
    assert (env.state_dim, env.action_dim) == DIMS[name] and env.discrete_actions == 0
    g = gym_env(name)
    assert g.observation_space.shape == (env.state_dim,)
    np.testing.assert_array_equal(env.action_low, g.action_space.low)
    np.testing.assert_array_equal(env.action_high, g.action_space.high)
    assert env.dt == g.unwrapped.dt
    np.testing.assert_array_equal(env.init_qpos, g.unwrapped.init_qpos)
    np.testing.assert_array_equal(env.init_qvel, g.unwrapped.init_qvel)
    g.close()
    n = 4000
    env.reset(n, np.random.default_rng(0))
    dq, dv = env.initial_qpos - env.init_qpos, env.initial_qvel - env.init_qvel
    assert np.abs(dq).max() <= 0.1 and abs(dq.std() - 0.2 / np.sqrt(12)) < 0.002
    if name == "swimmer":  # uniform qvel noise
        assert np.abs(dv).max() <= 0.1 and abs(dv.std() - 0.2 / np.sqrt(12)) < 0.002
    else:  # 0.1 * standard normal
        assert np.abs(dv).max() > 0.2 and abs(dv.std() - 0.1) < 0.002


def test_reset_uses_only_the_given_generator():
    before = np.random.get_state()[1].copy()
    a = make_env("ant").reset(5, np.random.default_rng(1))
    b = make_env("ant").reset(5, np.random.default_rng(1))
    c = make_env("ant").reset(5, np.random.default_rng(2))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    np.testing.assert_array_equal(np.random.get_state()[1], before)


def test_results_do_not_depend_on_the_thread_count_and_actions_are_clipped():
    policy = PiecewisePolicy(Partition.whole_space(17), np.full((1, 6), 0.5), GaussianMean(6, 1.0))
    batches = [rollout(MujocoBatchEnv("halfcheetah", threads=k), policy, 6, 30, np.random.default_rng(3)) for k in (1, 2)]
    for field in ("states", "actions", "rewards", "alive"):
        np.testing.assert_array_equal(getattr(batches[0], field), getattr(batches[1], field))
    assert np.abs(batches[0].actions).max() > 1  # drawn actions are recorded unclipped
    env = make_env("swimmer")
    env.reset(2, np.random.default_rng(4))
    far = env.step(np.array([[5.0, -7.0], [0.3, 2.0]]))
    env.reset(2, np.random.default_rng(4))
    box = env.step(np.array([[1.0, -1.0], [0.3, 1.0]]))
    for x, y in zip(far, box):
        np.testing.assert_array_equal(x, y)
    with pytest.raises(ValueError):
        MujocoBatchEnv("swimmer", threads=-1)


def test_presets_follow_appendix_c():
    expected = {  # iterations, H, gamma, GPOMDP step (Adam), GAPS step, GAPS optimizer
        "swimmer": (1000, 200, 0.995, 0.01, 0.001, "constant"),
        "halfcheetah": (1000, 100, 0.995, 0.01, 1.0, "adam"),
        "ant": (1500, 200, 0.995, 0.01, 0.0001, "constant"),
    }
    for name, values in expected.items():
        p = env_preset(name)
        assert (p.iterations, p.horizon, p.gamma, p.gpomdp_step, p.gaps_step, p.gaps_optimizer) == values
        c = Config(env=name).resolved()
        assert (c.iterations, c.horizon, c.gamma, c.step_size, c.optimizer, c.batch) == (*values[:3], values[4], values[5], 100)
        g = Config(env=name, algo="gpomdp").resolved()
        assert (g.step_size, g.optimizer) == (values[3], "adam")
    with pytest.raises(UnknownEnvironment, match="swimmer, halfcheetah, ant"):
        make_env("hopper")
    with pytest.raises(ConfigError, match="minigolf, swimmer, halfcheetah, ant"):
        Config(env="Swimmer-v4").resolved()
    with pytest.raises(ConfigError, match="threads"):
        Config(env="swimmer", threads=-2).resolved()


@pytest.mark.parametrize("name", MUJOCO_ENVS)
@pytest.mark.parametrize("algo", ["gaps", "gpomdp"])
def test_short_training_run(name, algo):
    result = train(Config(env=name, algo=algo, iterations=3, batch=8, horizon=20))
    assert len(result.J) == 3 and np.isfinite(result.J).all()
    assert result.policy.n_params == (DIMS[name][1] if algo == "gaps" else DIMS[name][0] * DIMS[name][1])


@pytest.mark.parametrize("name", MUJOCO_ENVS)
def test_gaps_splits_in_high_dimensions(name):
    """Forced expansion attempts: splits happen on axes of the 8/17/27-dim state, boxes are dS wide."""
    dim = DIMS[name][0]
    result = train(Config(env=name, iterations=8, batch=40, horizon=20, max_epoch_iterations=2,
                          expansion_retries=10, alpha=0.5, sigma=0.5, axis_order="shuffle", seed=2))
    assert result.n_splits >= 1, result.expansion_stopped
    low, high = result.policy.partition.boxes()
    assert low.shape == high.shape == (result.policy.n_regions, dim)
    env = make_env(name)
    states = env.reset(50, np.random.default_rng(0))
    regions = result.policy.partition.locate(states)
    inside = (low[regions] < states) & (states <= high[regions])
    assert inside.all()


def test_halfcheetah_model_is_gymnasiums_without_the_deprecation_warning_or_log_file(tmp_path, monkeypatch):
    import mujoco

    monkeypatch.chdir(tmp_path)
    path = gymnasium_asset("half_cheetah.xml")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # any MuJoCo warning would surface as a RuntimeWarning here
        ours = load_model(path)
    messages = []
    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(messages.append)
    try:
        reference = mujoco.MjModel.from_xml_path(path)  # as gymnasium compiles it (the attribute applied)
    finally:
        mujoco.set_mju_user_warning(previous)
    assert any("settotalmass" in m for m in messages)  # the warning we avoid
    arrays = [n for n in dir(reference) if not n.startswith("_") and isinstance(getattr(reference, n), np.ndarray)]
    assert len(arrays) > 100
    for name in arrays:
        np.testing.assert_array_equal(getattr(ours, name), getattr(reference, name), err_msg=name)
    assert list(tmp_path.iterdir()) == []  # no MUJOCO_LOG.TXT
