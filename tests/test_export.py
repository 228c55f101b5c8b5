"""sb3_dcrl.export: the exported policy gives the actions of ``model.predict``."""

from __future__ import annotations

import importlib.util

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import SAC, TD3
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

from sb3_dcrl import DCRL_DFG
from sb3_dcrl.export import export_policy, load_exported

SMALL = {"policy_kwargs": {"net_arch": [32, 32]}, "batch_size": 64}


def _check_same_actions(model, exported, obs: np.ndarray, vec_normalize: VecNormalize | None = None) -> None:
    expected, _ = model.predict(vec_normalize.normalize_obs(obs) if vec_normalize is not None else obs, deterministic=True)
    with th.no_grad():
        actions = exported(th.as_tensor(obs, dtype=th.float32)).numpy()
    np.testing.assert_allclose(actions, expected, rtol=1e-5, atol=1e-5)


def test_dcrl_policy_torchscript_matches_predict(tmp_path, pendulum_data, pendulum_env) -> None:
    model = DCRL_DFG("MlpPolicy", pendulum_env, dataset=pendulum_data, seed=0, **SMALL)
    model.learn(30)
    path = export_policy(model, tmp_path / "dfg.pt")
    exported = load_exported(path)
    obs = pendulum_data.observations[:257]  # a batch size other than the traced one
    _check_same_actions(model, exported, obs)
    # Pendulum's actions lie in [-2, 2]: the scaling of the actor's [-1, 1] output is inside the module.
    with th.no_grad():
        squashed = model.actor(th.as_tensor(obs)).numpy()
        np.testing.assert_allclose(exported(th.as_tensor(obs)).numpy(), 2.0 * squashed, rtol=1e-5, atol=1e-6)
    # So is the observation normalisation (dataset mean / std): without it the actions differ.
    plain = DCRL_DFG("MlpPolicy", pendulum_env, dataset=pendulum_data, seed=0, **SMALL)
    plain.set_parameters(model.get_parameters())
    plain.policy.set_observation_normalization(np.zeros(3), np.ones(3))
    assert not np.allclose(plain.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0], atol=1e-3)
    # The model itself is untouched: still trainable, parameters still require gradients.
    assert all(p.requires_grad for p in model.policy.parameters())
    model.learn(5, reset_num_timesteps=False)


@pytest.mark.parametrize("algo", [TD3, SAC])
def test_sb3_models_with_vec_normalize(tmp_path, algo) -> None:
    venv = VecNormalize(DummyVecEnv([lambda: gym.make("Pendulum-v1")]), norm_reward=False)
    venv.reset()
    for _ in range(50):  # collect observation statistics
        venv.step(np.array([venv.action_space.sample()]))
    venv.training = False
    model = algo("MlpPolicy", venv, policy_kwargs={"net_arch": [16, 16]}, seed=0)
    path = export_policy(model, tmp_path / f"{algo.__name__}.pt", vec_normalize=venv)
    exported = load_exported(path)
    obs = np.random.default_rng(0).uniform(-1.0, 1.0, (33, 3)).astype(np.float32) * [1.0, 1.0, 8.0]
    _check_same_actions(model, exported, obs.astype(np.float32), vec_normalize=venv)


def test_bad_format_and_missing_onnx(tmp_path, pendulum_data, pendulum_env) -> None:
    model = DCRL_DFG("MlpPolicy", pendulum_env, dataset=pendulum_data, seed=0, **SMALL)
    with pytest.raises(ValueError, match="Unknown export format 'tflite'"):
        export_policy(model, tmp_path / "x.tfl", format="tflite")  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="needs an SB3 model"):
        export_policy(object(), tmp_path / "x.pt")  # type: ignore[arg-type]
    if importlib.util.find_spec("onnx") is None:
        with pytest.raises(ImportError, match="pip install onnx"):
            export_policy(model, tmp_path / "x.onnx")


@pytest.mark.parametrize("algo", ["DCRL_DFG", "TD3", "SAC"])
def test_torchscript_holds_the_actor_alone(tmp_path, pendulum_data, pendulum_env, algo) -> None:
    if algo == "DCRL_DFG":
        model = DCRL_DFG("MlpPolicy", pendulum_env, dataset=pendulum_data, seed=0, **SMALL)
    else:
        model = {"TD3": TD3, "SAC": SAC}[algo]("MlpPolicy", pendulum_env, policy_kwargs={"net_arch": [32, 32]}, seed=0)
    exported = load_exported(export_policy(model, tmp_path / "policy.pt"))
    names = [name for name, _ in exported.named_parameters()]
    assert names and all(name.startswith("policy.actor.") for name in names), names
    assert sum(p.numel() for p in exported.parameters()) == sum(p.numel() for p in model.policy.actor.parameters())
    # Only the actor's buffers besides the module's own (action bounds, VecNormalize statistics).
    assert not [name for name, _ in exported.named_buffers() if "critic" in name or "target" in name]
    full = sum(p.numel() for p in model.policy.parameters())
    assert sum(p.numel() for p in exported.parameters()) < full / 2
    # The model keeps all its networks.
    assert {"actor", "critic", "critic_target"} <= {name for name, _ in model.policy.named_children()}
    obs = np.random.default_rng(1).uniform(-1.0, 1.0, (17, 3)).astype(np.float32)
    _check_same_actions(model, exported, obs)


@pytest.mark.parametrize(
    ("name", "format", "message"),
    [
        ("x.tflite", None, "Unknown export suffix '.tflite'"),
        ("x", None, "Unknown export suffix ''"),
        ("x.tflite", "torchscript", "Unknown export suffix '.tflite'"),
        ("x.onnx", "torchscript", "suffix of onnx, but format='torchscript'"),
        ("x.pt", "onnx", "suffix of torchscript, but format='onnx'"),
    ],
)
def test_unknown_or_mismatched_suffix_is_refused(tmp_path, pendulum_data, pendulum_env, name, format, message) -> None:
    model = DCRL_DFG("MlpPolicy", pendulum_env, dataset=pendulum_data, seed=0, **SMALL)
    with pytest.raises(ValueError, match=message):
        export_policy(model, tmp_path / name, format=format)
    assert not (tmp_path / name).exists()


@pytest.mark.skipif(importlib.util.find_spec("onnxruntime") is None, reason="onnx / onnxruntime not installed")
def test_onnx_matches_predict(tmp_path, pendulum_data, pendulum_env) -> None:
    import onnxruntime

    model = DCRL_DFG("MlpPolicy", pendulum_env, dataset=pendulum_data, seed=0, **SMALL)
    model.learn(20)
    path = export_policy(model, tmp_path / "dfg.onnx")
    session = onnxruntime.InferenceSession(str(path))
    obs = pendulum_data.observations[:64]
    (actions,) = session.run(None, {"observation": obs})
    np.testing.assert_allclose(actions, model.predict(obs, deterministic=True)[0], rtol=1e-5, atol=1e-5)
