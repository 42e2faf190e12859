import gymnasium as gym
import numpy as np
from gymnasium.utils.env_checker import check_env

import llpl.sim.env  # noqa: F401  (registers llpl/PathTracking-v0)


def test_path_tracking_env_passes_gymnasiums_checker():
    env = gym.make("llpl/PathTracking-v0", track="dlc", max_steps=300)
    check_env(env.unwrapped, skip_render_check=True)


def test_env_reward_is_the_papers_and_zero_action_on_a_straight_keeps_zero_error():
    env = gym.make("llpl/PathTracking-v0", track="dlc", max_steps=200).unwrapped
    obs, _ = env.reset(seed=3)
    total = 0.0
    for _ in range(100):  # the first 50 m of the DLC are straight
        obs, r, term, trunc, info = env.step(np.zeros(1, dtype=np.float32))
        total += r
    assert abs(obs[0]) < 1e-3 and abs(obs[1]) < 1e-3
    assert -1e-4 < total <= 0.0


def test_a_non_finite_action_raises_and_does_not_advance_the_simulation():
    import pytest

    env = gym.make("llpl/PathTracking-v0", track="dlc", max_steps=200).unwrapped
    env.reset(seed=0)
    env.step(np.zeros(1, dtype=np.float32))
    s = env._sim.out.copy()
    for bad in (np.nan, np.inf):
        with pytest.raises(ValueError, match="action must be finite"):
            env.step(np.array([bad], dtype=np.float32))
    np.testing.assert_array_equal(env._sim.out, s)
    obs, r, term, trunc, info = env.step(np.zeros(1, dtype=np.float32))  # the episode goes on
    assert np.isfinite(r) and not term and not info["lost"]


def test_env_reward_is_eq21_on_the_command_sent_the_actor_critics_function():
    import pytest

    from llpl.baselines import actor_critic
    from llpl.sim.env import PathTrackingEnv, reward

    assert actor_critic.reward is reward
    env = PathTrackingEnv(track="dlc", max_steps=200)
    env.reset(seed=0)
    for a in (0.5, 2.0, -0.25):  # 2.0 is clipped to the steering limit
        _, r, *_ = env.step(np.array([a], dtype=np.float32))
        command, o = min(max(a, -1.0), 1.0) * env.limit, env._sim._obs
        assert r == pytest.approx(-(o.e_lat**2) - o.e_psi**2 - command**2, rel=1e-12)
        assert abs(env._sim.out[8]) < abs(command)  # the wheels lag the command: it is not their angle


def test_env_takes_a_sim_config_and_noise_in_it_makes_episodes_differ():
    from dataclasses import replace

    from llpl.sim.env import PathTrackingEnv
    from llpl.sim.rollout import SimConfig
    from llpl.sim.sensors import SensorConfig

    noisy = SimConfig(model="st", sensors=SensorConfig.field_grade())
    env = PathTrackingEnv(track="dlc", config=noisy)
    assert env.config is noisy
    assert not np.array_equal(env.reset(seed=1)[0], env.reset(seed=2)[0])
    quiet = PathTrackingEnv(track="dlc", model="st")
    assert quiet.config == SimConfig(model="st")
    np.testing.assert_array_equal(quiet.reset(seed=1)[0], quiet.reset(seed=2)[0])
    assert PathTrackingEnv(track="dlc", model="ks", config=noisy).config == replace(noisy, model="ks")


def test_bad_starts_actions_and_render_modes_are_refused_where_they_are_given():
    """A start beyond the 8 m of "lost" had reset normally and failed at the first step (and reset looped);
    a (2,) action used its first value; render_mode was a TypeError from gym.make."""
    import pytest

    env = gym.make("llpl/PathTracking-v0").unwrapped
    for offset in (9.0, -8.0, float("nan")):
        with pytest.raises(ValueError, match="lateral_offset must be finite and within \\+-8 m"):
            env.reset(seed=0, options={"lateral_offset": offset})
    obs, info = env.reset(seed=0, options={"lateral_offset": 1.0})
    assert info == {"s": info["s"], "lost": False, "diverged": False} and abs(obs[0] - 1.0) < 0.05
    for bad in (np.zeros(2, np.float32), np.zeros(0, np.float32)):
        with pytest.raises(ValueError, match="action must hold one value"):
            env.step(bad)
    *_, info = env.step(np.zeros(1, np.float32))
    assert set(info) == {"s", "lost", "diverged"} and not info["diverged"]
    with pytest.warns(UserWarning, match="not in the possible render_modes"):  # gymnasium's, then ours
        with pytest.raises(ValueError, match="renders nothing"):
            gym.make("llpl/PathTracking-v0", render_mode="rgb_array")
