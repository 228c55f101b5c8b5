"""Time the parts of one DCRL_DFG gradient step against SB3 TD3's (docs/benchmarks.md, throughput).

    python docs/scripts/step_parts.py

Random Hopper-sized data (11-dim states, 3-dim actions, 20 000 pairs: the search is cheap), batch 256,
256x256 networks, one torch thread. Each part is timed alone, 100 repetitions after 10 of warm-up.
"""

from __future__ import annotations

import time

import gymnasium as gym
import numpy as np
import torch as th
import torch.nn.functional as F
from stable_baselines3 import TD3
from stable_baselines3.common.logger import configure

from sb3_dcrl import DCRL_DFG
from sb3_dcrl.benchmark.throughput import fill_replay_buffer
from sb3_dcrl.common.feasibility import dff_loss
from sb3_dcrl.datasets import OfflineDataset


def timed(fn, reps: int = 100) -> float:
    for _ in range(10):
        fn()
    start = time.perf_counter()
    for _ in range(reps):
        fn()
    return (time.perf_counter() - start) / reps * 1e3


def main() -> None:
    th.set_num_threads(1)
    env = gym.make("Hopper-v5")
    rng = np.random.default_rng(0)
    n = 20_000
    obs = rng.normal(size=(n, 11)).astype(np.float32)
    timeouts = np.zeros(n, dtype=bool)
    timeouts[999::1000] = True
    data = OfflineDataset(
        obs, rng.uniform(-1, 1, (n, 3)).astype(np.float32), rng.normal(size=n).astype(np.float32),
        np.roll(obs, -1, 0), np.zeros(n, dtype=bool), timeouts,
    )  # fmt: skip
    model = DCRL_DFG("MlpPolicy", env, dataset=data, seed=0, prefetch=False)
    td3 = TD3("MlpPolicy", env, buffer_size=n, batch_size=256, policy_kwargs={"net_arch": [256, 256]}, seed=0)
    fill_replay_buffer(td3.replay_buffer, data)  # type: ignore[arg-type]
    for algo in (model, td3):
        algo.set_logger(configure(None, []))
    batch = model.replay_buffer.sample(256)  # type: ignore[union-attr]
    critic = model.critic
    n_q = critic.n_critics
    y = th.rand(256, 1)
    with th.no_grad():
        policy_actions, next_actions, dff_next = model._policy_and_target_actions(batch.observations, batch.observations)

    def prepare() -> None:
        model._policy_and_target_actions(batch.observations, batch.next_observations)

    def target_pass() -> None:
        model._target_values(batch.next_observations, next_actions, dff_next)

    def critic_update() -> None:
        values = critic.all_values(batch.observations, batch.actions)
        policy_f = critic.all_values(batch.observations, policy_actions, slice(n_q, None))
        loss = F.mse_loss(values[:, :n_q], y.expand(-1, n_q)) + dff_loss(values[:, n_q:], y, policy_f, y, 1.0)[0]
        critic.optimizer.zero_grad()
        loss.backward()
        critic.optimizer.step()

    def actor_update() -> None:
        model._actor_step(batch, model.constraint, th.zeros(256, dtype=th.long))

    def full_step() -> None:
        model._train_step(256)

    def td3_critic() -> None:
        with th.no_grad():
            target_q = th.cat(td3.critic_target(batch.next_observations, td3.actor_target(batch.next_observations)), 1)
        loss = sum(F.mse_loss(q, target_q.min(1, keepdim=True).values) for q in td3.critic(batch.observations, batch.actions))
        td3.critic.optimizer.zero_grad()
        loss.backward()  # type: ignore[union-attr]
        td3.critic.optimizer.step()

    def td3_actor() -> None:
        loss = -td3.critic.q1_forward(batch.observations, td3.actor(batch.observations)).mean()
        td3.actor.optimizer.zero_grad()
        loss.backward()
        td3.actor.optimizer.step()

    parts = {
        "DCRL_DFG policy + target actions": prepare,
        "DCRL_DFG target members at s'": target_pass,
        "DCRL_DFG critic + DFF update": critic_update,
        "DCRL_DFG actor update (every 2nd step)": actor_update,
        "DCRL_DFG whole step, inline search": full_step,
        "TD3 target + critic update": td3_critic,
        "TD3 actor update (every 2nd step)": td3_actor,
    }
    for name, fn in parts.items():
        print(f"{name:42s} {timed(fn):6.2f} ms")


if __name__ == "__main__":
    main()
