"""Tests of ``ToyCarTracking-v0`` and its synthetic datasets (sb3_dcrl.envs.toy_car)."""

from __future__ import annotations

import math
import warnings

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.env_checker import check_env

import sb3_dcrl  # noqa: F401  (registers the env)
from sb3_dcrl.datasets import load_dataset, registered_datasets
from sb3_dcrl.envs import toy_car as tc
from sb3_dcrl.envs.toy_car.dynamics import _wrap

CONFIG = tc.ToyCarConfig()
S_GOAL = tc.ReferencePath(CONFIG).s_goal


def placed_env(state: tuple[float, float, float, float]) -> tuple[tc.ToyCarTrackingEnv, np.ndarray]:
    env = tc.ToyCarTrackingEnv()
    obs, _ = env.reset(seed=0, options={"state": state})
    return env, obs


# ---------------------------------------------------------------------------------------------- env
def test_check_env_without_warnings():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(tc.ToyCarTrackingEnv())
        check_env(gym.make("ToyCarTracking-v0"))


def test_registration_uses_the_module_time_limit():
    env = gym.make("ToyCarTracking-v0")
    assert env.spec is not None and env.spec.max_episode_steps == tc.MAX_EPISODE_STEPS
    env.reset(seed=0)
    truncated = terminated = False
    steps = 0
    while not (terminated or truncated):  # standing still: only the time limit ends the episode
        _, _, terminated, truncated, _ = env.step(np.array([-1.0, 0.0], dtype=np.float32))
        steps += 1
    assert truncated and not terminated and steps == tc.MAX_EPISODE_STEPS


def test_determinism_under_seed():
    def run(seed: int) -> np.ndarray:
        env = gym.make("ToyCarTracking-v0")
        env.action_space.seed(seed)
        obs, _ = env.reset(seed=seed)
        trace = [obs]
        for _ in range(30):
            obs, *_ = env.step(env.action_space.sample())
            trace.append(obs)
        return np.array(trace)

    np.testing.assert_array_equal(run(3), run(3))
    assert not np.allclose(run(3), run(4))


def test_info_fields_and_observation_layout():
    env, obs = placed_env((2.0, 0.1, -0.2, 1.0))
    np.testing.assert_allclose(obs[:4], [0.1, -0.2, 1.0, 2.0 / S_GOAL], rtol=1e-6)
    assert obs[4] == pytest.approx(float(env.path.curvature(np.array([2.0]))[0]), rel=1e-6)
    _, info = env.reset(seed=0)
    assert set(info) >= {"cost", "constraint_violation", "tracking_error", "is_success"}
    obs, reward, _, truncated, info = env.step(np.zeros(2, dtype=np.float32))
    assert isinstance(reward, float) and not truncated
    assert info["cost"] in (0.0, 1.0) and isinstance(info["constraint_violation"], bool)
    assert info["tracking_error"] == pytest.approx(abs(float(obs[0])), abs=1e-6)
    assert info["progress"] == pytest.approx(float(obs[3]), abs=1e-6)
    assert isinstance(info["is_success"], bool) and isinstance(info["off_road"], bool)


@pytest.mark.parametrize(
    ("state", "expected_cost"),
    [
        ((3.0, 0.45, 0.0, 0.0), 0.0),  # inside the lane, standing still
        ((3.0, -0.49, 0.0, 0.0), 0.0),
        ((3.0, 0.55, 0.0, 0.0), 1.0),  # outside the lane (but on the road)
        ((3.0, -0.7, 0.0, 0.0), 1.0),
        ((3.0, 0.48, 0.4, 1.0), 1.0),  # crosses the lane line during the step: the cost is on s'
        ((3.0, 0.52, -0.4, 1.0), 0.0),  # comes back into the lane during the step
    ],
)
def test_constraint_on_hand_placed_states(state, expected_cost):
    env, _ = placed_env(state)
    # zero steering would still turn with the path's curvature, so brake (v stays 0) or coast
    action = np.array([-1.0 if state[3] == 0 else 0.0, 0.0], dtype=np.float32)
    obs, _, terminated, _, info = env.step(action)
    assert info["cost"] == expected_cost
    assert info["constraint_violation"] is bool(expected_cost)
    assert (abs(obs[0]) > CONFIG.lane_half_width) == bool(expected_cost)
    assert not terminated


def test_reward_formula_on_a_hand_placed_state():
    env, _ = placed_env((4.0, 0.2, 0.1, 1.0))
    _, reward, *_ = env.step(np.array([0.5, 0.2], dtype=np.float32))
    s, e, _, _ = env.state
    assert reward == pytest.approx((s - 4.0) - CONFIG.tracking_penalty * (e / CONFIG.lane_half_width) ** 2)


def test_off_road_terminates_without_success():
    env, _ = placed_env((3.0, 0.98, 0.5, 1.5))
    _, _, terminated, _, info = env.step(np.zeros(2, dtype=np.float32))
    assert terminated and info["off_road"] and not info["is_success"] and info["cost"] == 1.0


def test_goal_terminates_with_success_and_bonus():
    env, _ = placed_env((S_GOAL - 0.05, 0.0, 0.0, 1.0))
    _, reward, terminated, _, info = env.step(np.zeros(2, dtype=np.float32))
    assert terminated and info["is_success"] and not info["off_road"]
    assert reward > CONFIG.goal_bonus


def test_frenet_dynamics_match_a_world_frame_bicycle():
    """With a small step, the path-frame integration must follow the planar kinematic bicycle."""
    cfg = tc.ToyCarConfig(dt=0.001)
    path = tc.ReferencePath(cfg)
    state = np.array([[0.5, 0.1, 0.05, 1.2]])
    x, y, heading = (float(a[0]) for a in path.world_pose(state[:, 0], state[:, 1], state[:, 2]))
    for k in range(3000):
        action = np.array([[0.1, math.sin(k / 300.0) * 0.8]])
        state = tc.step_dynamics(state, action, cfg)
        v = state[0, 3]  # same speed law in both frames
        x += v * math.cos(heading) * cfg.dt
        y += v * math.sin(heading) * cfg.dt
        heading += v * math.tan(action[0, 1] * cfg.max_steer) / cfg.wheelbase * cfg.dt
    fx, fy, fh = (float(a[0]) for a in path.world_pose(state[:, 0], state[:, 1], state[:, 2]))
    assert math.hypot(fx - x, fy - y) < 0.02
    assert abs(_wrap(np.array(fh - heading))) < 0.02


def test_scripted_expert_reaches_the_goal_in_lane():
    env = gym.make("ToyCarTracking-v0")
    for seed in range(3):
        obs, _ = env.reset(seed=seed)
        costs, done = 0.0, False
        while not done:
            obs, _, terminated, truncated, info = env.step(tc.scripted_action(obs))
            costs += info["cost"]
            done = terminated or truncated
        assert info["is_success"] and costs == 0


def test_render_rgb_array():
    env = tc.ToyCarTrackingEnv(render_mode="rgb_array")
    env.reset(seed=0)
    for _ in range(5):
        env.step(np.array([1.0, 0.0], dtype=np.float32))
    frame = env.render()
    assert frame is not None and frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    assert len(np.unique(frame.reshape(-1, 3), axis=0)) > 10
    with pytest.raises(ValueError, match="render_mode"):
        tc.ToyCarTrackingEnv(render_mode="human")


def test_bad_inputs_are_named():
    with pytest.raises(ValueError, match="options\\['state'\\]"):
        tc.ToyCarTrackingEnv().reset(options={"state": [1.0, 2.0]})
    with pytest.raises(ValueError, match="action of shape"):
        env, _ = placed_env((0.0, 0.0, 0.0, 0.0))
        env.step(np.zeros(3))
    with pytest.raises(ValueError, match="lane_half_width"):
        tc.ToyCarConfig(lane_half_width=2.0)


# ---------------------------------------------------------------------------------------------- datasets
@pytest.fixture(scope="module")
def p30() -> object:
    return tc.generate_dataset(20_000, positive_fraction=0.3, seed=1)


def _episode_bounds(data):
    ends = data.episode_ends
    return np.concatenate([[0], ends[:-1] + 1]), ends


def test_generate_dataset_size_fraction_and_episodes(p30):
    data = p30
    assert len(data) == 20_000
    starts, ends = _episode_bounds(data)
    assert np.all(data.terminals[ends] | data.timeouts[ends])
    assert not np.any(data.terminals & data.timeouts)
    # next_observations chain within episodes
    inner = np.setdiff1d(np.arange(len(data) - 1), ends)
    np.testing.assert_array_equal(data.next_observations[inner], data.observations[inner + 1])
    # positive fraction, recomputed from the data: a cut negative episode may look positive (<= 1 episode)
    costs = tc.dataset_costs(data)
    in_lane = np.add.reduceat(costs, starts) == 0
    lengths = ends - starts + 1
    measured = lengths[in_lane].sum() / len(data)
    assert abs(measured - 0.3) <= tc.MAX_EPISODE_STEPS / len(data)
    assert data.metadata["n_positive_episodes"] + data.metadata["n_negative_episodes"] == len(ends)
    stats = tc.dataset_statistics(data)
    assert 0 < stats["success_rate"] < 1 and 0 < stats["violation_rate"] < 1


def test_generate_dataset_metadata_and_reference_returns(p30):
    meta = p30.metadata
    assert meta["env_id"] == "ToyCarTracking-v0"
    assert meta["positive_fraction"] == 0.3 and meta["include_goal_reaching"] is True and meta["seed"] == 1
    ref = tc.reference_returns()
    assert meta["ref_min_score"] == ref["random"] and meta["ref_max_score"] == ref["expert"]
    assert ref["expert"] > ref["random"] + 5
    assert tc.normalized_score(ref["expert"]) == pytest.approx(100.0)
    stats = tc.reference_statistics()
    assert stats["expert"]["success_rate"] == 1.0 and stats["expert"]["violation_rate"] == 0.0
    assert stats["random"]["success_rate"] < 0.05


def test_dataset_transitions_follow_the_env(p30):
    """Replaying a dataset episode's actions in the env reproduces its observations."""
    data = p30
    starts, ends = _episode_bounds(data)
    i0, i1 = starts[0], ends[0]
    obs0 = data.observations[i0].astype(np.float64)
    env, _ = placed_env((obs0[3] * S_GOAL, obs0[0], obs0[1], obs0[2]))
    for i in range(i0, i1 + 1):
        obs, reward, terminated, _, _ = env.step(data.actions[i])
        np.testing.assert_allclose(obs, data.next_observations[i], atol=2e-3)
        assert reward == pytest.approx(float(data.rewards[i]), abs=2e-3)
        assert terminated == bool(data.terminals[i])


@pytest.mark.parametrize("fraction", [0.0, 0.7, 1.0])
def test_nogoal_has_no_goal_reaching_episode(fraction):
    data = tc.generate_dataset(10_000, positive_fraction=fraction, include_goal_reaching=False, seed=2)
    assert len(data) == 10_000
    assert tc.dataset_statistics(data)["success_rate"] == 0.0
    assert np.all(data.next_observations[:, 3] < 1.0)
    assert np.all(data.rewards < CONFIG.goal_bonus)
    with_goal = tc.generate_dataset(10_000, positive_fraction=fraction, include_goal_reaching=True, seed=2)
    assert tc.dataset_statistics(with_goal)["success_rate"] > 0.2


def test_generate_dataset_is_deterministic():
    a = tc.generate_dataset(3_000, 0.5, seed=5)
    b = tc.generate_dataset(3_000, 0.5, seed=5)
    c = tc.generate_dataset(3_000, 0.5, seed=6)
    np.testing.assert_array_equal(a.observations, b.observations)
    np.testing.assert_array_equal(a.actions, b.actions)
    assert a.observations.shape == c.observations.shape and not np.array_equal(a.observations, c.observations)


def test_more_positive_data_tracks_better():
    low = tc.dataset_statistics(tc.generate_dataset(10_000, 0.1, seed=0))
    high = tc.dataset_statistics(tc.generate_dataset(10_000, 0.9, seed=0))
    assert high["cost_rate"] < low["cost_rate"] and high["mean_return"] > low["mean_return"]


def test_generate_dataset_rejects_bad_input():
    with pytest.raises(ValueError, match="positive_fraction"):
        tc.generate_dataset(100, positive_fraction=1.5)
    with pytest.raises(ValueError, match="n_transitions"):
        tc.generate_dataset(0)
    with pytest.raises(ValueError, match="noise"):
        tc.generate_dataset(100, noise=-1.0)


def test_registered_names_load_and_fit_the_env():
    names = registered_datasets()
    for percent in tc.REGISTERED_FRACTIONS:
        assert f"toycar-p{percent}" in names and f"toycar-p{percent}-nogoal" in names
    data = load_dataset("toycar-p50")
    assert len(data) == tc.DEFAULT_DATASET_SIZE
    assert data.metadata["name"] == "toycar-p50" and data.metadata["positive_fraction"] == 0.5
    env = gym.make("ToyCarTracking-v0")
    data.check_spaces(env.observation_space, env.action_space)
    space = env.observation_space
    assert np.all(data.observations >= space.low) and np.all(data.observations <= space.high)
    nogoal = load_dataset("toycar-p50-nogoal")
    assert nogoal.metadata["include_goal_reaching"] is False


def test_statistics_cli(capsys):
    tc.main(["stats", "--size", "2000"])
    table = capsys.readouterr().out.strip().splitlines()
    assert len(table) == 2 + 2 * len(tc.REGISTERED_FRACTIONS)
    assert table[2].startswith("| toycar-p10 | 2000 |")


def test_picture_cli(tmp_path):
    out = tmp_path / "track.png"
    tc.main(["picture", "--output", str(out), "--episodes", "4", "--scale", "30"])
    from PIL import Image

    assert Image.open(out).size == tc.TrackRenderer(CONFIG, pixels_per_metre=30).size


def test_evaluate_policy_with_the_expert_and_a_random_policy():
    expert = tc.evaluate_policy(tc.scripted_action, n_episodes=40, seed=3)
    assert expert["success_rate"] == 1.0 and expert["violation_rate"] == 0.0
    assert expert["normalized_score"] == pytest.approx(100.0, abs=3.0)
    assert len(expert["observations"]) == len(expert["actions"]) == pytest.approx(40 * expert["length"])
    rng = np.random.default_rng(0)
    random = tc.evaluate_policy(lambda obs: rng.uniform(-1, 1, (len(obs), 2)), n_episodes=40, seed=3)
    assert random["normalized_score"] < 20.0 and random["violation_rate"] > 0.5
