"""Toy car experiments: the DFF's feasible zone and OOD detection, and the dataset make-up study.

Two experiments on ``ToyCarTracking-v0`` (``docs/toycar_experiments.md``):

``python -m sb3_dcrl.benchmark toycar-zones``
    Train :class:`~sb3_dcrl.DCRL_DFG` on a synthetic dataset; draw the state view
    ``C(s) = max_j F_j(s, π(s))`` with its 0-contour on (lateral error × heading error) slices,
    over the true data support; measure how well ``model.feasibility(s, a)`` separates
    in-distribution pairs from OOD pairs (AUROC), beside a raw-space nearest-neighbour distance and
    the disagreement of a plain Q-ensemble.

``python -m sb3_dcrl.benchmark toycar-composition``
    Positive fraction × goal-reaching data in/out × seeds, for DCRL-DFG, its PRDC ablation
    (``lambda_init=0``, ``nn_action_weight=1``) and behavior cloning: success rate,
    constraint-violation rate, return and OOD rate, as a table and a plot.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from pykdtree.kdtree import KDTree
from torch import nn
from tqdm.auto import tqdm

from sb3_dcrl.benchmark.bc import BehaviorCloning
from sb3_dcrl.common.constraint import DatasetConstraint
from sb3_dcrl.common.policies import EnsembleMLP
from sb3_dcrl.datasets import OfflineDataset, load_dataset
from sb3_dcrl.envs import toy_car

PolicyFn = Callable[[np.ndarray], np.ndarray]
ScoreFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


# ---------------------------------------------------------------------------------------------- metrics
def auroc(id_scores: np.ndarray, ood_scores: np.ndarray) -> float:
    """Area under the ROC curve of a score that should be larger on OOD pairs than on ID pairs.

    The Mann-Whitney form: the probability that a random OOD pair scores higher than a random ID
    pair, ties counted one half. 1 separates perfectly, 0.5 is chance.
    """
    id_scores = np.asarray(id_scores, dtype=np.float64).ravel()
    ood_scores = np.asarray(ood_scores, dtype=np.float64).ravel()
    if len(id_scores) == 0 or len(ood_scores) == 0:
        raise ValueError(f"auroc() needs both ID and OOD scores, got {len(id_scores)} and {len(ood_scores)}.")
    values = np.concatenate([id_scores, ood_scores])
    if not np.all(np.isfinite(values)):
        raise ValueError("auroc() got NaN or inf scores.")
    _, inverse, counts = np.unique(values, return_inverse=True, return_counts=True)
    mid_ranks = np.cumsum(counts) - (counts - 1) / 2.0  # average rank of each tie group (1-based)
    ranks = mid_ranks[inverse]
    n_id, n_ood = len(id_scores), len(ood_scores)
    u = ranks[n_id:].sum() - n_ood * (n_ood + 1) / 2.0
    return float(u / (n_id * n_ood))


def labelled_pairs(
    data: OfflineDataset,
    constraint: DatasetConstraint,
    n_per_class: int = 2000,
    margin: float | None = None,
    seed: int = 0,
) -> dict[str, np.ndarray]:
    """ID and OOD state-action pairs, labelled by their exact distance to the dataset.

    Pairs are dataset pairs with noise: the action gets Gaussian noise of a log-uniform scale in
    ``[0.01, 2]``, and half of the pairs also get state noise of a scale uniform in ``[0, 1]``
    dataset standard deviations (clipped to the observation bounds). A pair is **ID** if its exact
    distance ``d ≤ ε`` and **OOD** if ``d > ε + margin``; pairs in between are dropped.

    :param data: the dataset
    :param constraint: its exact distance (``epsilon`` included)
    :param n_per_class: pairs of each class
    :param margin: OOD margin above ``ε`` (default ``ε``, so OOD means ``d > 2ε``)
    :param seed: seed of the noise
    :return: ``observations``, ``actions``, ``distance``, ``ood`` (bool) and ``state_noise`` (bool)
    """
    rng = np.random.default_rng(seed)
    eps = constraint.epsilon
    margin = eps if margin is None else float(margin)
    low, high = toy_car.observation_bounds(toy_car.ToyCarConfig())
    std = data.observations.std(axis=0)
    chosen: dict[bool, list[tuple[np.ndarray, ...]]] = {False: [], True: []}
    have = {False: 0, True: 0}
    for _ in range(200):
        if min(have.values()) >= n_per_class:
            break
        m = 4 * n_per_class
        idx = rng.integers(0, len(data), m)
        a_scale = np.exp(rng.uniform(np.log(0.01), np.log(2.0), m))[:, None]
        actions = np.clip(data.actions[idx] + a_scale * rng.normal(size=(m, data.action_dim)), -1.0, 1.0)
        state_noise = rng.random(m) < 0.5
        s_scale = (rng.uniform(0.0, 1.0, m) * state_noise)[:, None]
        obs = np.clip(data.observations[idx] + s_scale * std * rng.normal(size=(m, data.obs_dim)), low, high)
        dist = constraint.distance(obs, actions)
        for label, mask in ((False, dist <= eps), (True, dist > eps + margin)):
            take = np.flatnonzero(mask)[: max(0, n_per_class - have[label])]
            chosen[label].append((obs[take], actions[take], dist[take], state_noise[take]))
            have[label] += len(take)
    if min(have.values()) < n_per_class:
        raise RuntimeError(f"labelled_pairs() found only {have} (ID, OOD) pairs; lower n_per_class or the margin.")
    parts = [np.concatenate([p[k] for p in chosen[False] + chosen[True]]) for k in range(4)]
    ood = np.concatenate([np.zeros(n_per_class, dtype=bool), np.ones(n_per_class, dtype=bool)])
    return {
        "observations": parts[0].astype(np.float32),
        "actions": parts[1].astype(np.float32),
        "distance": parts[2],
        "ood": ood,
        "state_noise": parts[3],
    }


def raw_distance_scorer(data: OfflineDataset) -> ScoreFn:
    """Baseline score: nearest-neighbour distance of ``[s, a]`` to the dataset in raw units (no normalisation, β = 1)."""
    tree = KDTree(np.ascontiguousarray(np.concatenate([data.observations, data.actions], axis=1), dtype=np.float32))

    def score(obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        keys = np.ascontiguousarray(np.concatenate([obs, actions], axis=1), dtype=np.float32)
        return tree.query(keys, k=1)[0]

    return score


def train_q_ensemble(
    data: OfflineDataset,
    policy: PolicyFn,
    n_members: int = 5,
    steps: int = 5000,
    batch_size: int = 256,
    gamma: float = 0.99,
    learning_rate: float = 3e-4,
    seed: int = 0,
    progress_bar: bool = False,
) -> ScoreFn:
    """Baseline score: disagreement (std over members) of a plain Q-ensemble evaluating ``policy``.

    ``n_members`` Q-networks (256×256, independent initialisations, one batched ensemble) are
    trained by TD on the dataset with targets ``r + γ(1 − done)·Q̄_k(s', π(s'))`` (each member
    its own Polyak target, τ = 0.005), on the same minibatches. This is the uncertainty signal of
    ensemble-based offline RL, with no dataset constraint.

    :return: ``score(obs, actions)``, the std of the members' Q-values
    """
    th.manual_seed(seed)
    gen = th.Generator().manual_seed(seed)
    mean = data.observations.mean(axis=0)
    std = np.maximum(data.observations.std(axis=0), 1e-3)

    def norm(obs: np.ndarray) -> th.Tensor:
        return th.as_tensor((np.asarray(obs, dtype=np.float32) - mean) / std, dtype=th.float32)

    obs_t, next_obs_t = norm(data.observations), norm(data.next_observations)
    actions_t = th.as_tensor(data.actions)
    next_actions_t = th.as_tensor(np.asarray(policy(data.next_observations), dtype=np.float32))
    rewards_t = th.as_tensor(data.rewards)[:, None]
    not_done_t = 1.0 - th.as_tensor(data.terminals, dtype=th.float32)[:, None]
    in_dim = data.obs_dim + data.action_dim
    q = EnsembleMLP(n_members, in_dim, [256, 256], nn.ReLU)
    q_target = EnsembleMLP(n_members, in_dim, [256, 256], nn.ReLU)
    q_target.load_state_dict(q.state_dict())
    optimizer = th.optim.Adam(q.parameters(), lr=learning_rate)
    for _ in tqdm(range(steps), desc="Q-ensemble", disable=not progress_bar, leave=False):
        idx = th.randint(0, len(data), (batch_size,), generator=gen)
        with th.no_grad():
            target = rewards_t[idx] + gamma * not_done_t[idx] * q_target(th.cat([next_obs_t[idx], next_actions_t[idx]], 1))
        loss = (q(th.cat([obs_t[idx], actions_t[idx]], 1)) - target).pow(2).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        with th.no_grad():
            for p, p_target in zip(q.parameters(), q_target.parameters(), strict=True):
                p_target.mul_(0.995).add_(0.005 * p)

    def score(obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        with th.no_grad():
            values = q(th.cat([norm(obs), th.as_tensor(np.asarray(actions, dtype=np.float32))], 1))
        return values.std(dim=1).numpy()

    return score


# ---------------------------------------------------------------------------------------------- zones
def _slice_observations(progress: float, speed: float, e: np.ndarray, psi: np.ndarray) -> np.ndarray:
    """Observations of the (e, ψ) grid at a fixed progress (with its path curvature) and speed."""
    path = toy_car.ReferencePath(toy_car.ToyCarConfig())
    kappa = float(path.curvature(np.array([progress * path.s_goal]))[0])
    ee, pp = np.meshgrid(e, psi, indexing="xy")
    n = ee.size
    return np.stack([ee.ravel(), pp.ravel(), np.full(n, speed), np.full(n, progress), np.full(n, kappa)], 1).astype(np.float32)


def zone_slices(
    model: Any,
    data: OfflineDataset,
    constraint: DatasetConstraint,
    progresses: Sequence[float] = (0.25, 0.5, 0.75),
    resolution: int = 81,
    slab: float = 0.03,
) -> list[dict[str, Any]]:
    """``C(s)`` and the exact support on (lateral error × heading error) grids, one per progress value.

    The speed of each slice is the median speed of the dataset states within ``±slab`` of its
    progress. Per slice: ``C`` (``model.state_feasibility``), ``h_policy`` = ``d(s, π(s)) − ε``
    (the exact one-step cost of the policy's action), ``support`` = ``β·min_i ||ŝ − ŝ_i|| − ε``
    (``≤ 0`` iff *some* action at ``s`` is within ``ε`` of the data: the true data support), and
    the dataset states of the slab (``|progress − p| < slab`` and speed within 0.3 m/s).
    """
    e = np.linspace(-1.1, 1.1, resolution)
    psi = np.linspace(-0.8, 0.8, resolution)
    state_keys = np.ascontiguousarray(constraint.beta * constraint.normalize_obs(data.observations), dtype=np.float32)
    state_tree = KDTree(state_keys)
    slices = []
    for p in progresses:
        near = np.abs(data.observations[:, 3] - p) < slab
        speed = float(np.median(data.observations[near, 2])) if near.any() else 1.0
        obs = _slice_observations(p, speed, e, psi)
        actions = model.predict(obs, deterministic=True)[0]
        shape = (resolution, resolution)
        support = state_tree.query(np.ascontiguousarray(constraint.beta * constraint.normalize_obs(obs)), k=1)[0]
        in_slab = near & (np.abs(data.observations[:, 2] - speed) < 0.3)
        slices.append(
            {
                "progress": float(p),
                "speed": speed,
                "e": e,
                "psi": psi,
                "C": model.state_feasibility(obs).reshape(shape),
                "h_policy": (constraint.distance(obs, actions) - constraint.epsilon).reshape(shape),
                "support": (support - constraint.epsilon).reshape(shape),
                "data": data.observations[in_slab][:, :2],
            }
        )
    return slices


def plot_zones(slices: Sequence[dict[str, Any]], path: str | Path, title: str = "") -> None:
    """Draw :func:`zone_slices`: ``C(s)`` in colour with its 0-contour, the exact zones and the data."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import TwoSlopeNorm
    from matplotlib.lines import Line2D

    fig, axes = plt.subplots(1, len(slices), figsize=(4.6 * len(slices), 4.4), sharey=True, constrained_layout=True)
    axes = np.atleast_1d(axes)
    vmax = max(float(np.percentile(np.abs(sl["C"]), 98)) for sl in slices) or 1.0
    image = None
    for ax, sl in zip(axes, slices, strict=True):
        norm = TwoSlopeNorm(vcenter=0.0, vmin=-vmax, vmax=vmax)
        image = ax.pcolormesh(sl["e"], sl["psi"], np.clip(sl["C"], -vmax, vmax), cmap="RdBu_r", norm=norm, shading="auto")
        ax.scatter(sl["data"][:, 0], sl["data"][:, 1], s=2, c="k", alpha=0.35, linewidths=0)
        ax.contour(sl["e"], sl["psi"], sl["C"], levels=[0.0], colors="k", linewidths=2.0)
        ax.contour(sl["e"], sl["psi"], sl["h_policy"], levels=[0.0], colors="#ffcc00", linewidths=1.5, linestyles="--")
        ax.contour(sl["e"], sl["psi"], sl["support"], levels=[0.0], colors="#00aa44", linewidths=1.5, linestyles=":")
        for lane in (-0.5, 0.5):
            ax.axvline(lane, color="0.4", lw=0.8, ls="-.")
        ax.set_title(f"progress {sl['progress']:.2f}, speed {sl['speed']:.2f} m/s")
        ax.set_xlabel("lateral error e (m)")
    axes[0].set_ylabel("heading error ψ (rad)")
    handles = [
        Line2D([], [], color="k", lw=2, label="C(s) = 0 (learned zone boundary)"),
        Line2D([], [], color="#ffcc00", lw=1.5, ls="--", label="d(s, π(s)) = ε (exact, one step)"),
        Line2D([], [], color="#00aa44", lw=1.5, ls=":", label="data support: β·min‖ŝ − ŝᵢ‖ = ε"),
        Line2D([], [], color="0.4", lw=0.8, ls="-.", label="lane edge |e| = 0.5 m"),
        Line2D([], [], color="k", marker=".", lw=0, alpha=0.5, label="dataset states near the slice"),
    ]
    fig.legend(handles=handles, loc="lower center", ncol=3, bbox_to_anchor=(0.5, -0.12), frameon=False)
    if image is not None:
        fig.colorbar(image, ax=axes.tolist(), label="C(s) = max_j F_j(s, π(s))", shrink=0.9)
    if title:
        fig.suptitle(title)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def _zone_agreement(slices: Sequence[dict[str, Any]]) -> dict[str, float]:
    """Grid agreement of the learned zone ``{C ≤ 0}`` with the exact one-step zone and the data support."""
    c = np.concatenate([sl["C"].ravel() for sl in slices]) <= 0
    h = np.concatenate([sl["h_policy"].ravel() for sl in slices]) <= 0
    sup = np.concatenate([sl["support"].ravel() for sl in slices]) <= 0
    return {
        "zone_share": float(c.mean()),
        "agreement_with_one_step_zone": float((c == h).mean()),
        "zone_outside_support_share": float((c & ~sup).sum() / max(1, c.sum())),
        "support_covered_by_zone": float((c & sup).sum() / max(1, sup.sum())),
    }


def _make_model(env: gym.Env, data: OfflineDataset, algo: str, seed: int, **kwargs: Any) -> Any:
    from sb3_dcrl import DCRL_DFG

    if algo == "dcrl_dfg":
        return DCRL_DFG("MlpPolicy", env, dataset=data, seed=seed, **kwargs)
    if algo == "prdc":
        return DCRL_DFG("MlpPolicy", env, dataset=data, seed=seed, **{"lambda_init": 0.0, "nn_action_weight": 1.0, **kwargs})
    raise ValueError(f"Unknown algorithm {algo!r}: use 'dcrl_dfg', 'prdc' or 'bc'.")


def run_zones(
    dataset: str | OfflineDataset = "toycar-p50",
    steps: int = 20_000,
    seed: int = 0,
    q_steps: int = 5000,
    n_pairs: int = 2000,
    eval_episodes: int = 50,
    output: str | Path = "docs/_static/toycar_zones.png",
    progress_bar: bool = True,
    model_kwargs: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The ``toycar-zones`` experiment; returns its summary (also written as JSON beside ``output``).

    :param dataset: a dataset name, path or :class:`OfflineDataset` of ``ToyCarTracking-v0``
    :param steps: gradient steps of DCRL-DFG (default hyperparameters)
    :param seed: seed of the training, the labelled pairs and the Q-ensemble
    :param q_steps: gradient steps of the Q-ensemble baseline
    :param n_pairs: ID and OOD pairs (each) for the AUROC, see :func:`labelled_pairs`
    :param eval_episodes: evaluation episodes of the trained policy
    :param output: path of the figure
    :param progress_bar: show progress bars
    :param model_kwargs: extra arguments of :class:`~sb3_dcrl.DCRL_DFG` (e.g. ``{"lambda_lr": 0.01}``)
    """
    th.set_num_threads(1)
    data = load_dataset(dataset)
    dataset = data.metadata.get("name", "the given dataset") if isinstance(dataset, OfflineDataset) else dataset
    env = gym.make(toy_car.ENV_ID)
    model_kwargs = dict(model_kwargs or {})
    model = _make_model(env, data, "dcrl_dfg", seed, **model_kwargs)
    start = time.perf_counter()
    model.learn(steps, progress_bar=progress_bar)
    train_seconds = time.perf_counter() - start
    constraint = model.constraint

    def policy(obs: np.ndarray) -> np.ndarray:
        return model.predict(obs, deterministic=True)[0]

    evaluation = toy_car.evaluate_policy(policy, eval_episodes, seed=1000 + seed)
    visited_d = constraint.distance(evaluation["observations"], evaluation["actions"])

    slices = zone_slices(model, data, constraint)
    settings = ", ".join(f"{k}={v}" for k, v in model_kwargs.items())
    plot_zones(slices, output, title=f"DCRL-DFG ({settings or 'defaults'}) on {dataset}, {steps} gradient steps, seed {seed}")

    pairs = labelled_pairs(data, constraint, n_pairs, seed=seed)
    q_score = train_q_ensemble(data, policy, steps=q_steps, seed=seed, progress_bar=progress_bar)
    scorers: dict[str, ScoreFn] = {
        "dff": model.feasibility,
        "raw_distance": raw_distance_scorer(data),
        "q_ensemble_std": q_score,
    }
    ood = pairs["ood"]
    results: dict[str, Any] = {}
    for name, scorer in scorers.items():
        s = np.asarray(scorer(pairs["observations"], pairs["actions"]), dtype=np.float64)
        results[name] = {"all": auroc(s[~ood], s[ood])}
        for kind, mask in (("action_noise_only", ~pairs["state_noise"]), ("state_and_action_noise", pairs["state_noise"])):
            results[name][kind] = auroc(s[~ood & mask], s[ood & mask])
    f_values = model.feasibility(pairs["observations"], pairs["actions"])
    summary = {
        "dataset": dataset,
        "steps": steps,
        "seed": seed,
        "model_kwargs": model_kwargs,
        "final_lambda": float(model.lambda_),
        "epsilon": float(constraint.epsilon),
        "beta": float(constraint.beta),
        "train_seconds": train_seconds,
        "n_pairs_per_class": n_pairs,
        "auroc": results,
        "dff_sign_accuracy": {
            "id_with_F_le_0": float((f_values[~ood] <= 0).mean()),
            "ood_with_F_gt_0": float((f_values[ood] > 0).mean()),
        },
        "data_states_in_zone": float((model.state_feasibility(data.observations) <= 0).mean()),
        "zone_agreement": _zone_agreement(slices),
        "evaluation": {k: v for k, v in evaluation.items() if not isinstance(v, np.ndarray)}
        | {"ood_rate": float((visited_d > constraint.epsilon).mean())},
        "figure": str(output),
    }
    Path(output).with_suffix(".json").write_text(json.dumps(summary, indent=2))
    return summary


def zones_report(summary: dict[str, Any]) -> str:
    """Markdown tables of a :func:`run_zones` summary."""
    kwargs = summary.get("model_kwargs") or {}
    settings = ", ".join(f"{k}={v}" for k, v in kwargs.items()) or "default hyperparameters"
    lines = [
        f"DCRL-DFG ({settings}; final λ = {summary['final_lambda']:.3g}) on `{summary['dataset']}`, "
        f"{summary['steps']} gradient steps, seed {summary['seed']}, "
        f"ε = {summary['epsilon']:.3f} (β = {summary['beta']:g}), trained in {summary['train_seconds']:.0f} s.",
        "",
        "| OOD score | AUROC, all pairs | action noise only | state and action noise |",
        "|---|---:|---:|---:|",
    ]
    names = {"dff": "DFF `model.feasibility`", "raw_distance": "raw-space NN distance", "q_ensemble_std": "Q-ensemble std"}
    for key, label in names.items():
        r = summary["auroc"][key]
        lines.append(f"| {label} | {r['all']:.3f} | {r['action_noise_only']:.3f} | {r['state_and_action_noise']:.3f} |")
    za, acc, ev = summary["zone_agreement"], summary["dff_sign_accuracy"], summary["evaluation"]
    lines += [
        "",
        f"- ID pairs with F ≤ 0: {acc['id_with_F_le_0']:.3f}; OOD pairs with F > 0: {acc['ood_with_F_gt_0']:.3f}",
        f"- dataset states in the zone C(s) ≤ 0: {summary['data_states_in_zone']:.3f}",
        f"- slice grids: zone share {za['zone_share']:.3f}, agreement with the exact one-step zone "
        f"{za['agreement_with_one_step_zone']:.3f}, share of the zone outside the data support "
        f"{za['zone_outside_support_share']:.3f}, support covered by the zone {za['support_covered_by_zone']:.3f}",
        f"- policy: return {ev['return']:.2f} (normalised {ev['normalized_score']:.1f}), success {ev['success_rate']:.2f}, "
        f"lane violation {ev['violation_rate']:.2f}, OOD rate {ev['ood_rate']:.3f} over {ev['length']:.0f}-step episodes",
    ]
    return "\n".join(lines)


def zones_main(argv: Sequence[str] | None = None) -> None:
    """Command line of ``python -m sb3_dcrl.benchmark toycar-zones``."""
    parser = argparse.ArgumentParser(prog="python -m sb3_dcrl.benchmark toycar-zones", description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", default="toycar-p50", help="dataset name or path")
    parser.add_argument("--steps", type=int, default=20_000, help="gradient steps of DCRL-DFG")
    parser.add_argument("--q-steps", type=int, default=5000, help="gradient steps of the Q-ensemble baseline")
    parser.add_argument("--pairs", type=int, default=2000, help="ID and OOD pairs (each) for the AUROC")
    parser.add_argument("--eval-episodes", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--output", default="docs/_static/toycar_zones.png", help="figure; a .json summary goes beside it")
    parser.add_argument(
        "--model-kwargs", type=json.loads, default={}, help='DCRL_DFG arguments as JSON, e.g. {"lambda_lr": 0.01}'
    )
    args = parser.parse_args(argv)
    summary = run_zones(
        args.dataset,
        args.steps,
        args.seed,
        args.q_steps,
        args.pairs,
        args.eval_episodes,
        args.output,
        model_kwargs=args.model_kwargs,
    )
    print(zones_report(summary))


# ---------------------------------------------------------------------------------------------- composition
ALGORITHMS = ("dcrl_dfg", "prdc", "bc")
ALGORITHM_LABELS = {"dcrl_dfg": "DCRL-DFG", "prdc": "PRDC (λ = 0, NN action)", "bc": "BC"}


def run_composition_case(
    positive_fraction: float,
    include_goal_reaching: bool,
    seed: int,
    algo: str,
    steps: int,
    eval_episodes: int = 50,
    dataset_size: int = toy_car.DEFAULT_DATASET_SIZE,
) -> dict[str, Any]:
    """Train one algorithm on one synthetic dataset and evaluate it.

    The dataset is ``generate_dataset(dataset_size, positive_fraction, include_goal_reaching, seed=0)``
    (the registered one at the default size); ``seed`` seeds the training and the evaluation starts.
    The OOD rate is the share of visited ``(s, π(s))`` whose exact distance exceeds ``ε``, with the
    default :class:`DatasetConstraint` (β = 2, ε calibrated) for every algorithm.
    """
    th.set_num_threads(1)
    data = toy_car.generate_dataset(dataset_size, positive_fraction, include_goal_reaching, seed=0)
    env = gym.make(toy_car.ENV_ID)
    start = time.perf_counter()
    if algo == "bc":
        action_space = toy_car.ToyCarTrackingEnv().action_space
        assert isinstance(action_space, gym.spaces.Box)
        bc = BehaviorCloning(data, action_space, learning_rate=1e-3, seed=seed).learn(steps)

        def policy(obs: np.ndarray) -> np.ndarray:
            return bc.predict(obs)[0]

        assert isinstance(env.action_space, gym.spaces.Box)
        constraint = DatasetConstraint(data, action_space=env.action_space)
    else:
        model = _make_model(env, data, algo, seed)
        model.learn(steps)
        constraint = model.constraint

        def policy(obs: np.ndarray) -> np.ndarray:
            return model.predict(obs, deterministic=True)[0]

    train_seconds = time.perf_counter() - start
    evaluation = toy_car.evaluate_policy(policy, eval_episodes, seed=1000 + seed)
    distance = constraint.distance(evaluation["observations"], evaluation["actions"])
    return {
        "dataset": toy_car.dataset_name(round(100 * positive_fraction), include_goal_reaching),
        "positive_fraction": positive_fraction,
        "include_goal_reaching": include_goal_reaching,
        "seed": seed,
        "algo": algo,
        "steps": steps,
        "dataset_size": dataset_size,
        "epsilon": float(constraint.epsilon),
        "train_seconds": train_seconds,
        "ood_rate": float((distance > constraint.epsilon).mean()),
        **{k: v for k, v in evaluation.items() if not isinstance(v, np.ndarray)},
    }


def _case_key(record: dict[str, Any]) -> tuple[Any, ...]:
    return (
        round(float(record["positive_fraction"]), 3),
        bool(record["include_goal_reaching"]),
        int(record["seed"]),
        record["algo"],
        int(record["steps"]),
        int(record["dataset_size"]),
    )


def _run_case(kwargs: dict[str, Any]) -> dict[str, Any]:
    return run_composition_case(**kwargs)


def run_composition(
    fractions: Sequence[float] = (0.1, 0.3, 0.5, 0.7, 0.9),
    goals: Sequence[bool] = (True, False),
    seeds: Sequence[int] = (0, 1, 2),
    algos: Sequence[str] = ALGORITHMS,
    steps: int = 5000,
    eval_episodes: int = 50,
    dataset_size: int = toy_car.DEFAULT_DATASET_SIZE,
    results: str | Path = "docs/_static/toycar_composition.jsonl",
    jobs: int = 1,
) -> list[dict[str, Any]]:
    """The ``toycar-composition`` grid; runs already in ``results`` (same settings) are reused, new ones appended."""
    for algo in algos:
        if algo not in ALGORITHMS:
            raise ValueError(f"Unknown algorithm {algo!r}: choose from {ALGORITHMS}.")
    path = Path(results)
    records = [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.exists() else []
    done = {_case_key(r) for r in records}
    cases = [
        {
            "positive_fraction": f,
            "include_goal_reaching": g,
            "seed": s,
            "algo": a,
            "steps": steps,
            "eval_episodes": eval_episodes,
            "dataset_size": dataset_size,
        }
        for f in fractions
        for g in goals
        for s in seeds
        for a in algos
    ]
    todo = [c for c in cases if _case_key(c) not in done]
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("a") as out, tqdm(total=len(todo), desc="toycar-composition") as bar:

        def save(record: dict[str, Any]) -> None:
            out.write(json.dumps(record) + "\n")
            out.flush()
            records.append(record)
            bar.update(1)

        if jobs > 1:
            from concurrent.futures import ProcessPoolExecutor

            with ProcessPoolExecutor(max_workers=jobs) as pool:
                for record in pool.map(_run_case, todo):
                    save(record)
        else:
            for case in todo:
                save(_run_case(case))
    wanted = {_case_key(c) for c in cases}
    return [r for r in records if _case_key(r) in wanted]


def _group(records: Sequence[dict[str, Any]]) -> dict[tuple[str, str], list[dict[str, Any]]]:
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in records:
        groups.setdefault((r["dataset"], r["algo"]), []).append(r)
    return groups


def composition_table(records: Sequence[dict[str, Any]]) -> str:
    """Markdown table: mean ± std over seeds of success, lane violation, return and OOD rate."""
    metrics = ("success_rate", "violation_rate", "return", "normalized_score", "ood_rate")
    lines = [
        "| dataset | algorithm | seeds | success rate | violation rate | return | normalised score | OOD rate |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]

    def order(key: tuple[str, str]) -> tuple[bool, str, int]:
        return ("nogoal" in key[0], key[0], ALGORITHMS.index(key[1]))

    for (name, algo), group in sorted(_group(records).items(), key=lambda kv: order(kv[0])):
        cells = []
        for m in metrics:
            values = np.array([r[m] for r in group], dtype=np.float64)
            digits = 1 if m == "normalized_score" else 2 if m == "return" else 3
            cells.append(f"{values.mean():.{digits}f} ± {values.std():.{digits}f}")
        lines.append(f"| {name} | {ALGORITHM_LABELS[algo]} | {len(group)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot_composition(records: Sequence[dict[str, Any]], path: str | Path) -> None:
    """Metrics against the positive fraction: one colour per algorithm, solid with goal data, dashed without."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    metrics = [
        ("success_rate", "success rate"),
        ("violation_rate", "lane-violation rate (episodes)"),
        ("normalized_score", "normalised score"),
        ("ood_rate", "OOD rate of (s, π(s))"),
    ]
    colors = {"dcrl_dfg": "tab:blue", "prdc": "tab:orange", "bc": "tab:green"}
    fig, axes = plt.subplots(1, len(metrics), figsize=(4.2 * len(metrics), 3.6), constrained_layout=True)
    for ax, (metric, label) in zip(axes, metrics, strict=True):
        for algo in ALGORITHMS:
            for goal, style in ((True, "-"), (False, "--")):
                rows = [r for r in records if r["algo"] == algo and r["include_goal_reaching"] == goal]
                fractions = sorted({r["positive_fraction"] for r in rows})
                if not fractions:
                    continue
                values = [[r[metric] for r in rows if r["positive_fraction"] == f] for f in fractions]
                ax.errorbar(
                    fractions,
                    [np.mean(v) for v in values],
                    yerr=[np.std(v) for v in values],
                    color=colors[algo],
                    ls=style,
                    marker="o",
                    ms=3,
                    capsize=2,
                    label=f"{ALGORITHM_LABELS[algo]}{'' if goal else ', no goal data'}",
                )
        ax.set_xlabel("positive fraction of the dataset")
        ax.set_title(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, loc="best")
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def composition_main(argv: Sequence[str] | None = None) -> None:
    """Command line of ``python -m sb3_dcrl.benchmark toycar-composition``."""
    parser = argparse.ArgumentParser(
        prog="python -m sb3_dcrl.benchmark toycar-composition", description="Dataset make-up study on ToyCarTracking-v0."
    )
    parser.add_argument("--fractions", type=float, nargs="+", default=[0.1, 0.3, 0.5, 0.7, 0.9])
    parser.add_argument("--goal", choices=["both", "with", "without"], default="both", help="goal-reaching data in/out")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--algos", nargs="+", default=list(ALGORITHMS), choices=ALGORITHMS)
    parser.add_argument("--steps", type=int, default=5000, help="gradient steps per run")
    parser.add_argument("--eval-episodes", type=int, default=50)
    parser.add_argument("--dataset-size", type=int, default=toy_car.DEFAULT_DATASET_SIZE)
    parser.add_argument("--results", default="docs/_static/toycar_composition.jsonl", help="JSON lines, reused and appended")
    parser.add_argument("--plot", default="docs/_static/toycar_composition.png")
    parser.add_argument("--jobs", type=int, default=1, help="runs in parallel processes")
    args = parser.parse_args(argv)
    goals = {"both": (True, False), "with": (True,), "without": (False,)}[args.goal]
    for f in args.fractions:
        if not 0.0 <= f <= 1.0 or not math.isclose(100 * f, round(100 * f)):
            raise SystemExit(f"--fractions must be percentages in [0, 1] like 0.3, got {f}.")
    records = run_composition(
        args.fractions,
        goals,
        args.seeds,
        args.algos,
        args.steps,
        args.eval_episodes,
        args.dataset_size,
        args.results,
        args.jobs,
    )
    plot_composition(records, args.plot)
    print(composition_table(records))
    print(f"\nplot: {args.plot}; runs: {args.results}")
