"""The DFF reachability target and loss follow docs/design.md (h > 0 is a violation)."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th

from sb3_dcrl.common.buffers import DatasetConstraintReplayBuffer
from sb3_dcrl.common.feasibility import dff_loss, reachability_target
from sb3_dcrl.datasets import OfflineDataset

GAMMA = 0.9


def col(*values: float) -> th.Tensor:
    return th.tensor(values, dtype=th.float32)[:, None]


def test_terminal_target_is_the_immediate_cost() -> None:
    cost, next_cost = col(-0.1, 0.3), col(5.0, 5.0)
    next_f = th.tensor([[7.0, 8.0], [7.0, 8.0]])
    y = reachability_target(cost, next_cost, next_f, dones=col(1.0, 1.0), gamma_f=GAMMA)
    th.testing.assert_close(y, cost)


def test_timeout_bootstraps_like_a_non_terminal() -> None:
    """A time-out is not a termination: the buffer gives done = 0 and the target bootstraps."""
    n = 6
    obs = np.arange(n * 2, dtype=np.float32).reshape(n, 2)
    terminals = np.array([0, 0, 1, 0, 0, 0], bool)
    timeouts = np.array([0, 0, 0, 0, 0, 1], bool)
    data = OfflineDataset(obs, np.zeros((n, 1)), np.zeros(n), obs + 1, terminals, timeouts)
    from gymnasium import spaces

    buffer = DatasetConstraintReplayBuffer(
        data, spaces.Box(-100, 100, (2,)), spaces.Box(-1, 1, (1,)), device="cpu", constraint_kwargs={"epsilon": 0.1}
    )
    samples = buffer.get_samples(th.arange(n))
    np.testing.assert_array_equal(samples.dones[:, 0].numpy(), [0, 0, 1, 0, 0, 0])
    cost, next_cost = col(*[-0.1] * n), col(*[0.5] * n)
    y = reachability_target(cost, next_cost, th.zeros(n, 2), samples.dones, GAMMA)
    expected_bootstrap = (1 - GAMMA) * -0.1 + GAMMA * 0.5
    np.testing.assert_allclose(y[:, 0].numpy(), [expected_bootstrap] * 2 + [-0.1] + [expected_bootstrap] * 3, rtol=1e-6)


def test_bootstrap_takes_the_max_over_twins_and_next_cost() -> None:
    cost = col(-0.2, -0.2, -0.2)
    next_cost = col(-0.5, 0.4, -0.5)
    next_f = th.tensor([[0.1, 0.3], [-1.0, -2.0], [-0.6, -0.9]])
    y = reachability_target(cost, next_cost, next_f, col(0, 0, 0), GAMMA)
    # B' = max(h', F1', F2'): 0.3 (twin), 0.4 (cost), -0.5 (cost); then max(h, B').
    b = np.array([0.3, 0.4, -0.5])
    expected = (1 - GAMMA) * -0.2 + GAMMA * np.maximum(-0.2, b)
    np.testing.assert_allclose(y[:, 0].numpy(), expected, rtol=1e-6)


def test_target_is_at_least_the_current_cost() -> None:
    """A violation now (h > 0) can never be hidden by a feasible future (worst-case semantics)."""
    g = th.Generator().manual_seed(0)
    cost = th.randn(1000, 1, generator=g)
    y = reachability_target(cost, th.randn(1000, 1, generator=g), th.randn(1000, 2, generator=g), th.zeros(1000, 1), GAMMA)
    assert bool((y >= cost - 1e-6).all())


def test_dff_loss_lower_bound_only_acts_below_the_cost() -> None:
    target = col(0.0, 0.0)
    f = th.zeros(2, 2)
    policy_cost = col(0.5, -0.5)
    policy_f = th.tensor([[0.0, 1.0], [0.0, 0.0]], requires_grad=True)
    total, regression = dff_loss(f, target, policy_f, policy_cost, lower_bound_coef=1.0)
    assert regression.item() == pytest.approx(0.0)
    # Only F_1 of the first pair is below its cost 0.5: relu(0.5 - 0)^2 averaged over 4 entries, times 2 twins.
    assert total.item() == pytest.approx(0.25 / 4 * 2)
    total.backward()
    grad = policy_f.grad
    assert grad is not None and grad[0, 0] < 0 and grad[0, 1] == 0 and bool((grad[1] == 0).all())
