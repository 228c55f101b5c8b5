"""``feasibility()`` and ``state_feasibility()`` check their inputs as ``predict()`` does (and refuse NaN).

Both read one observation or a batch of them; a wrong observation size used to raise torch's
``shape '[-1, 5]' is invalid``, and NaN input returned NaN (neither feasible nor infeasible).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import sb3_dcrl

SMALL = {"policy_kwargs": {"net_arch": [16, 16]}, "batch_size": 32}


@pytest.fixture(scope="module", params=["DCRL_DFG", "DCRL_DFI"])
def model(request: pytest.FixtureRequest):
    """An untrained model on the toy car (5-dim observations, 2-dim actions in [-1, 1])."""
    algo_class = getattr(sb3_dcrl, request.param)
    return algo_class("MlpPolicy", gym.make("ToyCarTracking-v0"), dataset="toycar-p50", **SMALL)


@pytest.fixture(scope="module")
def batch(model):
    rng = np.random.default_rng(0)
    obs = np.stack([model.observation_space.sample() for _ in range(4)])
    return obs, rng.uniform(-1.0, 1.0, (4, 2)).astype(np.float32)


def test_one_pair_and_a_batch_agree(model, batch) -> None:
    obs, actions = batch
    values, states = model.feasibility(obs, actions), model.state_feasibility(obs)
    assert values.shape == states.shape == (4,) and np.isfinite(values).all() and np.isfinite(states).all()
    np.testing.assert_allclose(model.feasibility(obs[1], actions[1]), values[1:2], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(model.state_feasibility(obs[1]), states[1:2], rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("bad_shape", [(6,), (4, 6), (4, 5, 1), (20,)])
def test_wrong_observation_shape_is_refused(model, batch, bad_shape: tuple[int, ...]) -> None:
    obs = np.zeros(bad_shape, dtype=np.float32)
    match = rf"Unexpected observation shape \({', '.join(map(str, bad_shape))},?\): the observation space has shape \(5,\)"
    with pytest.raises(ValueError, match=match):
        model.state_feasibility(obs)
    with pytest.raises(ValueError, match=match):
        model.feasibility(obs, np.zeros((len(obs), 2)))


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_non_finite_observations_are_refused(model, batch, value: float) -> None:
    obs, actions = batch
    obs = obs.copy()
    obs[2, 3] = value
    with pytest.raises(ValueError, match=r"observations contain NaN or inf \(row 2\)"):
        model.feasibility(obs, actions)
    with pytest.raises(ValueError, match=r"observations contain NaN or inf \(row 2\)"):
        model.state_feasibility(obs)


def test_non_finite_actions_are_refused(model, batch) -> None:
    obs, actions = batch
    actions = actions.copy()
    actions[3, 0] = np.nan
    with pytest.raises(ValueError, match=r"actions contain NaN or inf \(row 3\)"):
        model.feasibility(obs, actions)


@pytest.mark.parametrize(
    ("actions", "match"),
    [
        (np.zeros((4, 3)), r"actions have dimension 3 \(shape \(4, 3\)\), the action space \(2,\) has 2"),
        (np.zeros(8), r"actions have dimension 8"),
        (np.zeros((3, 2)), r"3 actions for 4 observations"),
        (np.zeros(2), r"1 actions for 4 observations"),
    ],
)
def test_wrong_action_shape_is_refused(model, batch, actions: np.ndarray, match: str) -> None:
    obs, _ = batch
    with pytest.raises(ValueError, match=match):
        model.feasibility(obs, actions)
