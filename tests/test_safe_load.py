"""Safe load: a saved model is rebuilt without unpickling, and a crafted zip's payload never runs."""

from __future__ import annotations

import base64
import io
import json
import os
import zipfile
from pathlib import Path

import cloudpickle
import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.utils import LinearSchedule

from sb3_dcrl import DCRL_DFG
from sb3_dcrl.common.save_util import UnsafeLoadError, load_safe, safe_custom_objects

SMALL = {"policy_kwargs": {"net_arch": [16, 16]}, "batch_size": 32}


class _Payload:
    """Unpickling this creates the folder ``marker``: harmless proof that the pickle ran."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return (os.makedirs, (self.marker,))


def _pickled(obj: object) -> str:
    return base64.b64encode(cloudpickle.dumps(obj)).decode()


def _rewrite_data(source: Path, target: Path, edit) -> Path:
    """Copy the zip ``source`` to ``target`` with its ``data`` JSON changed by ``edit(data)``."""
    with zipfile.ZipFile(source) as archive, zipfile.ZipFile(target, "w") as out:
        for entry in archive.namelist():
            content = archive.read(entry)
            if entry == "data":
                data = json.loads(content)
                edit(data)
                content = json.dumps(data).encode()
            out.writestr(entry, content)
    return target


@pytest.fixture(scope="module")
def saved(tmp_path_factory, pendulum_data) -> tuple[Path, DCRL_DFG]:
    model = DCRL_DFG("MlpPolicy", gym.make("Pendulum-v1"), dataset=pendulum_data, seed=0, **SMALL)
    model.learn(10)
    path = tmp_path_factory.mktemp("safe") / "model.zip"
    model.save(path)
    return path, model


def _same_predictions(a, b, obs: np.ndarray) -> None:
    np.testing.assert_allclose(a.predict(obs, deterministic=True)[0], b.predict(obs, deterministic=True)[0], rtol=1e-6)


def test_safe_load_gives_the_saved_model(saved, pendulum_data) -> None:
    path, model = saved
    env = gym.make("Pendulum-v1")
    for loaded in (
        DCRL_DFG.load(path, env=env, safe=True),
        load_safe(DCRL_DFG, path),
        DCRL_DFG.load(str(path)[:-4], safe=True),
    ):
        _same_predictions(model, loaded, pendulum_data.observations[:50])
        assert loaded.observation_space == model.observation_space
        assert loaded.action_space == model.action_space
        assert loaded.policy_class is type(model.policy)
        assert loaded.learning_rate == model.learning_rate
        assert loaded.policy_kwargs == model.policy_kwargs
        assert loaded.epsilon_ == model.epsilon_
    # A file object works too, and is left where it was.
    buffer = io.BytesIO(path.read_bytes())
    _same_predictions(model, DCRL_DFG.load(buffer, safe=True), pendulum_data.observations[:5])
    # The loaded model trains on once a dataset is attached.
    loaded = DCRL_DFG.load(path, env=env, safe=True)
    loaded.set_dataset(pendulum_data)
    loaded.learn(3)


def test_safe_load_rebuilds_schedules_and_policy_classes(tmp_path, pendulum_data) -> None:
    model = DCRL_DFG(
        "MlpPolicy",
        gym.make("Pendulum-v1"),
        dataset=pendulum_data,
        learning_rate=LinearSchedule(1e-3, 1e-4, 0.5),
        policy_kwargs={"net_arch": [8], "activation_fn": th.nn.Tanh, "optimizer_class": th.optim.AdamW},
        batch_size=16,
    )
    model.save(tmp_path / "m.zip")
    objects = safe_custom_objects(DCRL_DFG, tmp_path / "m.zip")
    assert {"policy_kwargs", "learning_rate", "lr_schedule", "policy_class"} <= set(objects)
    loaded = DCRL_DFG.load(tmp_path / "m.zip", safe=True)
    assert loaded.policy_kwargs["activation_fn"] is th.nn.Tanh
    assert loaded.policy_kwargs["optimizer_class"] is th.optim.AdamW
    assert isinstance(loaded.actor.optimizer, th.optim.AdamW)
    for progress in (1.0, 0.7, 0.2):
        assert loaded.lr_schedule(progress) == pytest.approx(model.lr_schedule(progress))
    _same_predictions(model, loaded, pendulum_data.observations[:20])


def test_crafted_zip_runs_its_payload_under_plain_load_only(tmp_path, saved) -> None:
    path, _ = saved
    marker = tmp_path / "payload_ran"

    def plant(data: dict) -> None:  # in an entry SB3 pickles anyway, with its readable fields kept
        data["ep_info_buffer"][":serialized:"] = _pickled(_Payload(marker))

    crafted = _rewrite_data(path, tmp_path / "crafted.zip", plant)
    loaded = DCRL_DFG.load(crafted, safe=True)
    assert not marker.exists()
    assert loaded.ep_info_buffer is None
    # The crafted file is real: SB3's plain load runs the payload.
    DCRL_DFG.load(crafted)
    assert marker.is_dir()


@pytest.mark.parametrize("key", ["policy_class", "observation_space", "lr_schedule", "train_freq"])
def test_payload_in_a_rebuilt_entry_never_runs(tmp_path, saved, pendulum_data, key) -> None:
    path, model = saved
    marker = tmp_path / "payload_ran"

    def plant(data: dict) -> None:
        data[key][":serialized:"] = _pickled(_Payload(marker))

    loaded = DCRL_DFG.load(_rewrite_data(path, tmp_path / "crafted.zip", plant), safe=True)
    assert not marker.exists()
    _same_predictions(model, loaded, pendulum_data.observations[:10])


def test_unknown_pickled_entry_is_refused(tmp_path, saved) -> None:
    path, _ = saved
    marker = tmp_path / "payload_ran"

    def plant(data: dict) -> None:
        data["evil"] = {":type:": "<class 'object'>", ":serialized:": _pickled(_Payload(marker))}

    crafted = _rewrite_data(path, tmp_path / "crafted.zip", plant)
    with pytest.raises(UnsafeLoadError, match=r"cannot rebuild 'evil' \(a pickled object\) without unpickling"):
        DCRL_DFG.load(crafted, safe=True)
    assert not marker.exists()
    # A caller's own replacement is used as given.
    assert DCRL_DFG.load(crafted, safe=True, custom_objects={"evil": 1}).evil == 1  # type: ignore[attr-defined]
    assert not marker.exists()


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda d: d["policy_class"].update({"__module__": "os"}), "not one of the algorithm's policy classes"),
        (lambda d: d["action_space"].update({":type:": "<class 'gymnasium.spaces.discrete.Discrete'>"}), "only Box"),
        (lambda d: d["action_space"].update({"low": "[-2. ... -2.]"}), "pass env="),
        (
            lambda d: d.update({"learning_rate": {":type:": "<class 'function'>", ":serialized:": "AA=="}}),
            "not a constant, linear or float schedule",
        ),
        (
            lambda d: d.update(
                {"policy_kwargs": {":type:": "<class 'dict'>", ":serialized:": "AA==", "activation_fn": "<class 'os.system'>"}}
            ),
            "not a torch.nn activation",
        ),
        (
            lambda d: d.update({"policy_kwargs": {":type:": "<class 'dict'>", ":serialized:": "AA==", "x": "{'a': 1}"}}),
            "stored only as the text",
        ),
    ],
)
def test_entries_that_cannot_be_rebuilt_are_refused(tmp_path, saved, edit, message) -> None:
    path, _ = saved
    crafted = _rewrite_data(path, tmp_path / "crafted.zip", edit)
    with pytest.raises(UnsafeLoadError, match=message):
        DCRL_DFG.load(crafted, safe=True)


def test_summarised_bounds_come_from_the_env(tmp_path, saved, pendulum_data) -> None:
    path, model = saved
    crafted = _rewrite_data(path, tmp_path / "crafted.zip", lambda d: d["observation_space"].update({"low": "[-1. ... -8.]"}))
    loaded = DCRL_DFG.load(crafted, env=gym.make("Pendulum-v1"), safe=True)
    assert loaded.observation_space == model.observation_space
    with pytest.raises(UnsafeLoadError, match="pass env="):  # an env of another shape does not stand in
        DCRL_DFG.load(crafted, env=gym.make("MountainCarContinuous-v0"), safe=True)


def test_tensor_file_with_a_pickle_is_refused(tmp_path, saved) -> None:
    path, _ = saved
    marker = tmp_path / "payload_ran"
    crafted = tmp_path / "crafted.zip"
    buffer = io.BytesIO()
    th.save({"x": _Payload(marker)}, buffer)
    with zipfile.ZipFile(path) as archive, zipfile.ZipFile(crafted, "w") as out:
        for entry in archive.namelist():
            out.writestr(entry, buffer.getvalue() if entry == "pytorch_variables.pth" else archive.read(entry))
    with pytest.raises(UnsafeLoadError, match=r"pytorch_variables.pth holds more than tensors"):
        DCRL_DFG.load(crafted, safe=True)
    assert not marker.exists()


def test_load_safe_refuses_classes_without_a_safe_mode(saved) -> None:
    from stable_baselines3 import TD3

    with pytest.raises(TypeError, match=r"TD3\.load has no safe mode"):
        load_safe(TD3, saved[0])


def test_not_a_model(tmp_path) -> None:
    (tmp_path / "x.zip").write_bytes(b"not a zip")
    with pytest.raises(UnsafeLoadError, match="is not a zip file"):
        DCRL_DFG.load(tmp_path / "x.zip", safe=True)
    with zipfile.ZipFile(tmp_path / "y.zip", "w") as archive:
        archive.writestr("other", b"")
    with pytest.raises(UnsafeLoadError, match="no 'data' entry"):
        DCRL_DFG.load(tmp_path / "y.zip", safe=True)


def test_safe_load_of_dcrl_dfi(tmp_path, pendulum_data) -> None:
    from sb3_dcrl import DCRL_DFI

    model = DCRL_DFI(
        "MlpPolicy",
        gym.make("Pendulum-v1"),
        dataset=pendulum_data,
        seed=0,
        batch_size=32,
        rollout_freq=5,
        rollout_batch_size=20,
        rollout_horizon=2,
        policy_kwargs={"net_arch": [16]},
        dynamics_kwargs={"n_members": 2, "n_elites": 1, "hidden_sizes": (16,), "termination": None},
        dynamics_fit_kwargs={"max_epochs": 1, "progress_bar": False},
    )
    model.learn(6)
    model.save(tmp_path / "dfi.zip")
    loaded = DCRL_DFI.load(tmp_path / "dfi.zip", safe=True)
    assert type(loaded) is DCRL_DFI
    _same_predictions(model, loaded, pendulum_data.observations[:30])
    obs, actions = pendulum_data.observations[:30], pendulum_data.actions[:30]
    np.testing.assert_allclose(loaded.feasibility(obs, actions), model.feasibility(obs, actions), rtol=1e-6)


@pytest.mark.slow
def test_docs_examples_run(tmp_path, monkeypatch) -> None:
    """The Python blocks of docs/save_load.md, in order, in one namespace."""
    from conftest import run_doc_blocks

    monkeypatch.chdir(tmp_path)
    namespace = run_doc_blocks("save_load.md", 2)
    assert isinstance(namespace["model"], DCRL_DFG)
