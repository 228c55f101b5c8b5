"""Normalised scores of DCRL against its PRDC ablation, behavior cloning and d3rlpy's offline RL peers.

For each dataset, algorithm and seed of a configuration: train for ``steps`` gradient steps,
evaluate every ``eval_every`` steps on ``eval_episodes`` episodes (reset seeds fixed per seed and
evaluation, the same for every algorithm), and report the D4RL-normalised score averaged over the
final ``final_evaluations`` evaluations, then mean ± std over the seeds.

    python -m sb3_dcrl.benchmark scores --quick --out runs/scores-quick
    python -m sb3_dcrl.benchmark scores --config cpu --out /work/data/scores --peer-python /work/venv-peers/bin/python
    python -m sb3_dcrl.benchmark scores --config cpu --out /work/data/scores --report-only --docs docs

Configurations (``--config``): ``quick`` (CI: toy car, in-package algorithms, a few hundred steps),
``cpu`` (the budget of the 2-core project machine), ``gpu`` (the paper's 1M steps), or a path to
a JSON file with the fields of :class:`ScoresConfig`. The peers (TD3+BC, PRDC, IQL, CQL, BCQ,
BEAR) run in a separate Python with d3rlpy, given by ``--peer-python`` or
``$SB3_DCRL_PEER_PYTHON`` (see :mod:`sb3_dcrl.benchmark.peers`); without one they are skipped.

Each run keeps its log in ``OUT/runs/<dataset>/<algo>/<budget>/seed<k>/`` (``evaluations.jsonl``;
``result.json`` once finished). A finished run with the same settings is never redone; an
unfinished one starts again from step 0. The report (``report.md``, ``scores.csv``,
``runs.csv``, ``results.json``, ``curves.png``) is built from these logs only.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import functools
import json
import os
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sb3_dcrl.benchmark import peers

#: Variable naming the Python that has d3rlpy (the peers' environment).
PEER_PYTHON_ENV = "SB3_DCRL_PEER_PYTHON"
#: Folder of the packaged configurations.
CONFIG_DIR = Path(__file__).parent / "configs"

#: In-package algorithms: label, class and the keyword arguments that define the variant.
IN_PACKAGE_ALGORITHMS: dict[str, dict[str, Any]] = {
    "dcrl_dfg": {"label": "DCRL-DFG", "class": "DCRL_DFG", "kwargs": {}},
    "dcrl_dfi": {"label": "DCRL-DFI", "class": "DCRL_DFI", "kwargs": {}},
    # DESIGN §3: lambda = 0 and the nearest-neighbour action term on is PRDC inside DCRL_DFG.
    "prdc_ablation": {
        "label": "PRDC ablation (DCRL-DFG, λ = 0, NN action)",
        "class": "DCRL_DFG",
        "kwargs": {"lambda_init": 0.0, "lambda_lr": 0.0, "nn_action_weight": 1.0},
    },
    "bc": {"label": "BC", "class": "BehaviorCloning", "kwargs": {}},
}
#: Every algorithm the benchmark knows, in the report's column order.
ALGORITHMS: tuple[str, ...] = (*IN_PACKAGE_ALGORITHMS, *peers.PEER_ALGORITHMS)


def algorithm_label(algo: str) -> str:
    """The report's name of an algorithm."""
    spec = IN_PACKAGE_ALGORITHMS.get(algo) or peers.PEER_ALGORITHMS[algo]
    return str(spec["label"])


@dataclass
class ScoresConfig:
    """One benchmark grid and its budget.

    :param name: short name, used in the report
    :param datasets: dataset specs (registered names such as ``hopper-medium-v5`` or paths)
    :param algorithms: keys of :data:`ALGORITHMS`
    :param seeds: training seeds
    :param steps: gradient steps per run
    :param eval_every: gradient steps between evaluations
    :param eval_episodes: episodes per evaluation
    :param final_evaluations: the score of a run is the mean over its last this many evaluations
    :param envs: Gymnasium id per dataset spec, where the dataset's name does not tell it
    :param algorithm_kwargs: extra keyword arguments per algorithm (in-package algorithms only)
    :param description: why this budget (printed in the report)
    """

    name: str
    datasets: list[str]
    algorithms: list[str]
    seeds: list[int]
    steps: int
    eval_every: int
    eval_episodes: int
    final_evaluations: int = 10
    envs: dict[str, str] = field(default_factory=dict)
    algorithm_kwargs: dict[str, dict[str, Any]] = field(default_factory=dict)
    description: str = ""

    def __post_init__(self) -> None:
        unknown = [a for a in self.algorithms if a not in ALGORITHMS]
        if unknown:
            raise ValueError(f"Unknown algorithms {unknown}: choose from {list(ALGORITHMS)}.")
        if self.steps < 1 or self.eval_every < 1 or self.steps % self.eval_every:
            raise ValueError(f"steps ({self.steps}) must be a positive multiple of eval_every ({self.eval_every}).")
        if not 1 <= self.final_evaluations <= self.steps // self.eval_every:
            raise ValueError(
                f"final_evaluations ({self.final_evaluations}) must lie in [1, {self.steps // self.eval_every}] "
                "(the number of evaluations of a run)."
            )
        if self.eval_episodes < 1 or not self.seeds or not self.datasets:
            raise ValueError("A configuration needs eval_episodes >= 1, seeds and datasets.")

    @property
    def budget(self) -> str:
        """Folder name of the budget, so that runs of different budgets never mix."""
        return f"steps{self.steps}-every{self.eval_every}-ep{self.eval_episodes}"


def load_config(spec: str | Path, **overrides: Any) -> ScoresConfig:
    """A packaged configuration by name (``quick``, ``cpu``, ``gpu``) or a JSON file; ``overrides`` replace fields."""
    path = Path(spec)
    if not path.is_file():
        path = CONFIG_DIR / f"scores-{spec}.json"
    if not path.is_file():
        names = sorted(p.stem.removeprefix("scores-") for p in CONFIG_DIR.glob("scores-*.json"))
        raise FileNotFoundError(f"No configuration {spec!r}: give a JSON file or one of {names}.")
    values = json.loads(path.read_text())
    values.update({k: v for k, v in overrides.items() if v is not None})
    return ScoresConfig(**values)


# ---------------------------------------------------------------------------------------------- datasets
@dataclass
class DatasetInfo:
    """What a run needs to know of a dataset without loading it twice."""

    spec: str
    label: str
    env_id: str
    hdf5: Path | None
    reference_scores: tuple[float, float]


def dataset_info(config: ScoresConfig, spec: str) -> DatasetInfo:
    """Label, env id, HDF5 file (if any, for the peers) and normalisation references of a dataset spec."""
    from sb3_dcrl.datasets.scores import env_id_for, reference_scores

    data = _load(spec)
    env_id = config.envs.get(spec) or data.metadata.get("env_id") or env_id_for(spec)
    return DatasetInfo(spec, dataset_label(spec), str(env_id), hdf5_path(spec), reference_scores(str(env_id), data.metadata))


def dataset_label(spec: str) -> str:
    """The report's name of a dataset spec: a file's stem, or the registered name itself."""
    path = Path(spec)
    return path.stem if path.suffix else spec


def hdf5_path(spec: str | Path) -> Path | None:
    """The HDF5 file behind a dataset spec (a path or a registered name), or None if it has none."""
    from sb3_dcrl.datasets.registry import registered_datasets

    path = Path(spec).expanduser()
    if path.suffix in (".hdf5", ".h5"):
        return path
    entry = registered_datasets().get(str(spec))
    path_of_entry = entry.path() if entry is not None else None
    return path_of_entry if path_of_entry is not None and path_of_entry.suffix in (".hdf5", ".h5") else None


@functools.lru_cache(maxsize=2)
def _load(spec: str) -> Any:
    """The dataset of a spec, kept for the next run on it (a toy car dataset is generated on each load)."""
    from sb3_dcrl.datasets.loaders import load_dataset

    return load_dataset(spec)


def peer_skip_reason(info: DatasetInfo, peer_python: str | None) -> str | None:
    """Why the d3rlpy peers cannot run on a dataset (None if they can)."""
    from sb3_dcrl.datasets.scores import task_family

    if peer_python is None:
        return f"no peer Python with d3rlpy (pass --peer-python or set ${PEER_PYTHON_ENV})"
    if info.hdf5 is None or not info.hdf5.is_file():
        return f"dataset {info.label!r} has no HDF5 file for d3rlpy to read"
    if task_family(info.env_id) is None:
        return f"env {info.env_id!r} is not a Gymnasium MuJoCo task (the peer environment lacks this package)"
    return None


#: What the peer runs import (``peers.py``; Gymnasium's MuJoCo tasks need imageio and mujoco).
PEER_IMPORTS = ("d3rlpy", "h5py", "mujoco", "gymnasium.envs.mujoco")


def check_peer_python(peer_python: str) -> None:
    """Fail before any training when the peer Python cannot run the peers, naming what it lacks."""
    code = "import " + ", ".join(PEER_IMPORTS)
    try:
        done = subprocess.run([peer_python, "-c", code], capture_output=True, text=True, timeout=300)
    except OSError as error:
        raise ValueError(f"the peer Python {peer_python!r} cannot be started: {error}") from error
    if done.returncode != 0:
        lines = [line for line in done.stderr.strip().splitlines() if line.strip()]
        raise ValueError(
            f"the peer Python {peer_python!r} cannot import what the d3rlpy peers need ({', '.join(PEER_IMPORTS)}): "
            f"{lines[-1] if lines else 'exit status ' + str(done.returncode)}. Install them in its environment, "
            "e.g. `pip install torch==2.13.0 d3rlpy==2.8.1 h5py mujoco imageio` (docs/benchmarks.md)."
        )


# ---------------------------------------------------------------------------------------------- runs
def run_dir(out: str | Path, config: ScoresConfig, label: str, algo: str, seed: int) -> Path:
    """Log folder of one run."""
    return Path(out) / "runs" / label / algo / config.budget / f"seed{seed}"


def constructor_defaults(class_name: str) -> dict[str, Any]:
    """The scalar default arguments of an in-package algorithm: a changed default makes stored runs stale."""
    import inspect

    from sb3_dcrl import DCRL_DFG, DCRL_DFI
    from sb3_dcrl.benchmark.bc import BehaviorCloning

    classes: dict[str, type] = {"DCRL_DFG": DCRL_DFG, "DCRL_DFI": DCRL_DFI, "BehaviorCloning": BehaviorCloning}
    cls = classes[class_name]
    defaults: dict[str, Any] = {}
    # A subclass passes its parent's arguments through **kwargs: the parent's defaults are its defaults too.
    for klass in reversed([k for k in cls.__mro__ if k in classes.values()]):
        defaults.update(
            (name, p.default)
            for name, p in inspect.signature(klass).parameters.items()
            if isinstance(p.default, (bool, int, float, str)) and not name.startswith("_")
        )
    defaults.update(getattr(cls, "fixed_arguments", {}))
    return defaults


def run_settings(config: ScoresConfig, info: DatasetInfo, algo: str, seed: int) -> dict[str, Any]:
    """Everything that defines a run (for in-package algorithms their defaults too); a stored run with other
    settings is redone."""
    spec = IN_PACKAGE_ALGORITHMS.get(algo) or peers.PEER_ALGORITHMS[algo]
    defaults = constructor_defaults(spec["class"]) if algo in IN_PACKAGE_ALGORITHMS else {}
    return {
        "dataset": info.label,
        "dataset_spec": info.spec,
        "env_id": info.env_id,
        "algo": algo,
        "seed": seed,
        "steps": config.steps,
        "eval_every": config.eval_every,
        "eval_episodes": config.eval_episodes,
        "hyperparameters": {**spec["kwargs"], **config.algorithm_kwargs.get(algo, {})},
        **({"defaults": defaults} if defaults else {}),
    }


def _make_in_package(algo: str, info: DatasetInfo, data: Any, seed: int, kwargs: dict[str, Any]) -> Any:
    import gymnasium as gym

    from sb3_dcrl import DCRL_DFG, DCRL_DFI
    from sb3_dcrl.benchmark.bc import BehaviorCloning

    env = gym.make(info.env_id)
    if algo == "bc":
        return BehaviorCloning(data, env.action_space, seed=seed, **kwargs)  # type: ignore[arg-type]
    cls = {"DCRL_DFG": DCRL_DFG, "DCRL_DFI": DCRL_DFI}[IN_PACKAGE_ALGORITHMS[algo]["class"]]
    return cls("MlpPolicy", env, dataset=data, seed=seed, verbose=0, **kwargs)


def train_in_package(
    config: ScoresConfig, info: DatasetInfo, algo: str, seed: int, folder: Path, bar: Any = None
) -> dict[str, Any]:
    """Train and evaluate one in-package run, writing its evaluations as they come; returns its summary."""
    import torch as th

    th.set_num_threads(1)
    kwargs = run_settings(config, info, algo, seed)["hyperparameters"]
    model = _make_in_package(algo, info, _load(info.spec), seed, kwargs)
    peers.reset_run(folder)
    train_seconds = 0.0
    for evaluation in range(config.steps // config.eval_every):
        start = time.perf_counter()
        if algo == "bc":
            model.learn(config.eval_every)
        else:
            model.learn(config.eval_every, reset_num_timesteps=evaluation == 0)
        train_seconds += time.perf_counter() - start

        def predict(obs: np.ndarray) -> np.ndarray:
            return model.predict(obs, deterministic=True)[0]

        returns = peers.evaluate_returns(predict, info.env_id, config.eval_episodes, peers.evaluation_seed(seed, evaluation))
        record = peers.append_evaluation(folder, (evaluation + 1) * config.eval_every, returns, train_seconds)
        _progress(bar, config.eval_every, record, info)
    return {"train_seconds": train_seconds}


def train_peer(
    config: ScoresConfig, info: DatasetInfo, algo: str, seed: int, folder: Path, peer_python: str, bar: Any = None
) -> dict[str, Any]:
    """Train and evaluate one d3rlpy run in the peer Python (a subprocess); returns its summary."""
    assert info.hdf5 is not None
    folder.mkdir(parents=True, exist_ok=True)
    command = [
        peer_python,
        str(Path(peers.__file__).resolve()),
        *("--algo", algo, "--dataset", str(info.hdf5), "--env", info.env_id, "--seed", str(seed)),
        *("--steps", str(config.steps), "--eval-every", str(config.eval_every)),
        *("--eval-episodes", str(config.eval_episodes), "--out", str(folder)),
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONWARNINGS": "ignore"}
    summary: dict[str, Any] = {}
    with (folder / "peer.log").open("w") as log:
        process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=log, text=True, env=env)
        assert process.stdout is not None
        for line in process.stdout:
            summary.update(parse_peer_line(line, lambda record: _progress(bar, config.eval_every, record, info)))
        if process.wait() != 0:
            raise RuntimeError(f"peer run failed (exit {process.returncode}); see {folder / 'peer.log'}")
    return summary


def parse_peer_line(line: str, on_evaluation: Any = None) -> dict[str, Any]:
    """Read one stdout line of the peer runner: an evaluation record (passed to ``on_evaluation``) or
    the final ``RESULT {...}`` summary (returned); other lines are ignored."""
    line = line.strip()
    if line.startswith("RESULT "):
        return dict(json.loads(line[len("RESULT ") :]))
    if line.startswith("{") and on_evaluation is not None:
        record = json.loads(line)
        if "step" in record and "returns" in record:
            on_evaluation(record)
    return {}


def _progress(bar: Any, steps: int, record: dict[str, Any], info: DatasetInfo) -> None:
    if bar is not None:
        low, high = info.reference_scores
        bar.update(steps)
        bar.set_postfix(step=record["step"], score=f"{100 * (np.mean(record['returns']) - low) / (high - low):.1f}")


def run_scores(
    config: ScoresConfig,
    out: str | Path,
    peer_python: str | None = None,
    progress: bool = True,
    failures: list[str] | None = None,
) -> list[dict[str, Any]]:
    """Run every (dataset, algorithm, seed) of ``config`` not finished yet in ``out``, then return all results.

    One run at a time (the benchmark is meant for a small machine). A failed run is reported and
    left unfinished; the others go on.

    :param config: the grid and budget
    :param out: results folder
    :param peer_python: Python with d3rlpy for the peers (default ``$SB3_DCRL_PEER_PYTHON``); None skips them
    :param progress: show a progress bar over the gradient steps still to run
    :param failures: a list that receives one line per failed run (the command line exits non-zero then)
    :return: the finished runs, as :func:`collect_results` reads them
    """
    from tqdm.auto import tqdm

    peer_python = peer_python or os.environ.get(PEER_PYTHON_ENV) or None
    out = Path(out)
    infos = [dataset_info(config, spec) for spec in config.datasets]
    todo, skipped = [], 0
    reasons = {info.label: peer_skip_reason(info, peer_python) for info in infos}
    if peer_python is not None and any(r is None for r in reasons.values()):
        if any(a in peers.PEER_ALGORITHMS for a in config.algorithms):
            check_peer_python(peer_python)
    for label, reason in reasons.items():
        if reason is not None and any(a in peers.PEER_ALGORITHMS for a in config.algorithms):
            print(f"[scores] skipping the d3rlpy peers on {label}: {reason}")
    # Seeds outermost: a grid stopped early still has every cell with at least one seed.
    for seed in config.seeds:
        for info in infos:
            for algo in config.algorithms:
                if algo in peers.PEER_ALGORITHMS and reasons[info.label] is not None:
                    continue
                folder = run_dir(out, config, info.label, algo, seed)
                done = peers.read_result(folder)
                if done is not None and done.get("settings") == run_settings(config, info, algo, seed):
                    skipped += 1
                    continue
                todo.append((info, algo, seed, folder))
    print(f"[scores] {config.name}: {len(todo)} runs to do, {skipped} already finished (reused) in {out}")
    failures = [] if failures is None else failures
    with tqdm(total=len(todo) * config.steps, unit="step", disable=not progress or not todo, smoothing=0.05) as bar:
        for info, algo, seed, folder in todo:
            bar.set_description(f"{info.label} {algo} seed {seed}")
            owner = claim_run(folder)
            if owner is not None:
                print(f"[scores] skipping {info.label} {algo} seed {seed}: process {owner} is running it")
                bar.update(config.steps)
                continue
            start = time.perf_counter()
            try:
                if algo in peers.PEER_ALGORITHMS:
                    assert peer_python is not None
                    summary = train_peer(config, info, algo, seed, folder, peer_python, bar)
                else:
                    summary = train_in_package(config, info, algo, seed, folder, bar)
            except Exception as error:  # one failed run must not stop the grid
                failures.append(f"{info.label} {algo} seed {seed}: {error}")
                print(f"[scores] FAILED {failures[-1]}")
                continue
            finally:
                release_run(folder)
            settings = run_settings(config, info, algo, seed)
            peers.write_result(
                folder,
                {
                    "settings": settings,
                    "reference_scores": list(info.reference_scores),
                    "wall_seconds": time.perf_counter() - start,
                    **summary,
                },
            )
    if failures:
        print("[scores] failed runs:\n  " + "\n  ".join(failures))
    return collect_results(out, config)


#: Marks a run folder while a process trains it: two processes on one run would mix their evaluations.
LOCK_FILE = "running.lock"


def claim_run(folder: Path) -> int | None:
    """Take the run folder for this process; returns ``None`` when taken, else the pid that holds it.

    A lock left by a process that no longer exists (killed, machine restarted) is taken over.
    """
    folder.mkdir(parents=True, exist_ok=True)
    lock = folder / LOCK_FILE
    for _ in range(2):
        try:
            handle = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            try:
                owner = int(lock.read_text().strip() or 0)
            except (OSError, ValueError):
                owner = 0
            if owner > 0 and owner != os.getpid() and _process_exists(owner):
                return owner
            lock.unlink(missing_ok=True)  # stale: its process is gone
            continue
        with os.fdopen(handle, "w") as stream:
            stream.write(str(os.getpid()))
        return None
    raise RuntimeError(f"could not take the lock {lock}")


def release_run(folder: Path) -> None:
    """Give the run folder back (see :func:`claim_run`)."""
    (folder / LOCK_FILE).unlink(missing_ok=True)


def _process_exists(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # it exists, owned by someone else
    return True


# ---------------------------------------------------------------------------------------------- report
def collect_results(out: str | Path, config: ScoresConfig) -> list[dict[str, Any]]:
    """The finished runs of ``config``'s budget under ``out``: settings, evaluations and normalised scores."""
    results = []
    for path in sorted((Path(out) / "runs").glob(f"*/*/{config.budget}/seed*/{peers.RESULT_FILE}")):
        result = json.loads(path.read_text())
        settings = result["settings"]
        if settings["dataset"] not in {dataset_label(s) for s in config.datasets}:
            continue
        if settings["algo"] not in config.algorithms or settings["seed"] not in config.seeds:
            continue
        low, high = result["reference_scores"]
        evaluations = peers.read_evaluations(path.parent)
        curve = [100.0 * (float(np.mean(e["returns"])) - low) / (high - low) for e in evaluations]
        if len(curve) < config.final_evaluations:
            continue
        results.append(
            {
                **settings,
                "steps_curve": [e["step"] for e in evaluations],
                "score_curve": curve,
                "final_score": float(np.mean(curve[-config.final_evaluations :])),
                "final_return": float(np.mean([np.mean(e["returns"]) for e in evaluations[-config.final_evaluations :]])),
                "train_seconds": float(evaluations[-1]["seconds"]),
            }
        )
    return results


def summarize(results: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Mean ± std over seeds of the final score, per (dataset, algorithm), in the config's order."""
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in results:
        groups.setdefault((r["dataset"], r["algo"]), []).append(r)
    rows = []
    for (dataset, algo), group in groups.items():
        scores = np.array([r["final_score"] for r in group])
        rows.append(
            {
                "dataset": dataset,
                "algo": algo,
                "label": algorithm_label(algo),
                "score_mean": float(scores.mean()),
                "score_std": float(scores.std()),
                "seeds": len(group),
                "steps": group[0]["steps"],
                "train_seconds_mean": float(np.mean([r["train_seconds"] for r in group])),
            }
        )
    order = {a: i for i, a in enumerate(ALGORITHMS)}
    return sorted(rows, key=lambda r: (r["dataset"], order[r["algo"]]))


def markdown_table(config: ScoresConfig, rows: Sequence[dict[str, Any]], seconds: bool = False) -> str:
    """Datasets × algorithms; each cell ``mean ± std (n = seeds)`` of the normalised score (the best in
    bold), or with ``seconds`` the mean training time of a run (evaluations excluded)."""
    datasets = list(dict.fromkeys(r["dataset"] for r in rows))
    algos = [a for a in config.algorithms if any(r["algo"] == a for r in rows)]
    cell = {(r["dataset"], r["algo"]): r for r in rows}
    lines = [
        "| dataset | " + " | ".join(algorithm_label(a) for a in algos) + " |",
        "|---|" + "---:|" * len(algos),
    ]
    for dataset in datasets:
        best = max((cell[(dataset, a)]["score_mean"] for a in algos if (dataset, a) in cell), default=np.nan)
        cells = []
        for algo in algos:
            r = cell.get((dataset, algo))
            if r is None:
                cells.append("not run")
                continue
            if seconds:
                cells.append(f"{r['train_seconds_mean']:.0f} s")
                continue
            text = f"{r['score_mean']:.1f} ± {r['score_std']:.1f} (n = {r['seeds']})"
            cells.append(f"**{text}**" if r["score_mean"] == best else text)
        lines.append(f"| {dataset} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def where_dcrl_loses(rows: Sequence[dict[str, Any]]) -> list[str]:
    """One line per dataset where the better DCRL variant scores below another algorithm."""
    lines = []
    for dataset in dict.fromkeys(r["dataset"] for r in rows):
        group = {r["algo"]: r for r in rows if r["dataset"] == dataset}
        dcrl = [group[a] for a in ("dcrl_dfg", "dcrl_dfi") if a in group]
        if not dcrl:
            continue
        best = max(dcrl, key=lambda r: r["score_mean"])
        above = sorted(
            (r for a, r in group.items() if a not in ("dcrl_dfg", "dcrl_dfi") and r["score_mean"] > best["score_mean"]),
            key=lambda r: -r["score_mean"],
        )
        if above:
            lines.append(
                f"- **{dataset}**: the better DCRL variant ({best['label']}, {best['score_mean']:.1f}) is below "
                + ", ".join(f"{r['label']} ({r['score_mean']:.1f})" for r in above)
                + "."
            )
    return lines


def hyperparameter_table(config: ScoresConfig) -> str:
    """Markdown table of each algorithm's settings in ``config``: in-package variants (their keyword
    arguments over the class defaults) and d3rlpy peers (the values of d3rlpy's reproduction scripts)."""
    lines = ["| algorithm | settings | where the defaults come from |", "|---|---|---|"]
    for algo in config.algorithms:
        if algo in IN_PACKAGE_ALGORITHMS:
            spec = IN_PACKAGE_ALGORITHMS[algo]
            values = {**spec["kwargs"], **config.algorithm_kwargs.get(algo, {})}
            source = f"`sb3_dcrl` defaults of `{spec['class']}`, with these keyword arguments"
        else:
            spec = peers.PEER_ALGORITHMS[algo]
            values = {**spec["kwargs"], **spec.get("encoders", {}), **spec.get("scalers", {})}
            if spec.get("cosine_actor_lr"):
                values["actor_lr_schedule"] = "cosine over the run"
            source = f"d3rlpy `{spec['source']}` (d3rlpy 2.x), `{spec['config']}`"
        text = ", ".join(f"{k} = {v}" for k, v in values.items()) or "class defaults"
        lines.append(f"| {algorithm_label(algo)} | {text} | {source} |")
    return "\n".join(lines)


def plot_curves(config: ScoresConfig, results: Sequence[dict[str, Any]], path: str | Path) -> None:
    """Learning curves: normalised score against gradient steps, mean ± std over seeds, one panel per dataset."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    datasets = list(dict.fromkeys(r["dataset"] for r in results))
    # At most three panels per row: a row of nine is unreadable.
    n_cols = min(3, max(1, len(datasets)))
    n_rows = max(1, -(-len(datasets) // n_cols))
    fig, axes = plt.subplots(n_rows, n_cols, figsize=(5.5 * n_cols, 4.2 * n_rows + 1.0), squeeze=False)
    for ax in axes.flat[len(datasets) :]:
        ax.set_visible(False)
    colors = plt.get_cmap("tab10")
    for ax, dataset in zip(axes.flat, datasets, strict=False):
        for i, algo in enumerate(ALGORITHMS):
            runs = [r for r in results if r["dataset"] == dataset and r["algo"] == algo]
            if not runs:
                continue
            curves = np.array([r["score_curve"] for r in runs])
            mean, std = curves.mean(0), curves.std(0)
            steps = np.array(runs[0]["steps_curve"])
            ax.plot(steps, mean, color=colors(i), label=algorithm_label(algo), lw=1.4)
            ax.fill_between(steps, mean - std, mean + std, color=colors(i), alpha=0.15)
        counts = sorted({sum(r["dataset"] == dataset and r["algo"] == a for r in results) for a in ALGORITHMS} - {0})
        ax.set_title(f"{dataset} (n = {'–'.join(str(c) for c in dict.fromkeys([counts[0], counts[-1]]))} seeds)")
        ax.set_xlabel("gradient steps")
        ax.set_ylabel("normalised score")
        ax.grid(alpha=0.3)
    # One legend under the panels: inside a panel it hides the curves.
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=min(4, max(1, len(labels))), fontsize=9, frameon=False)
    fig.suptitle(
        f"{config.name}: {config.steps} steps, evaluation every {config.eval_every} ({config.eval_episodes} episodes)"
    )
    legend_height = (0.12 + 0.03 * (len(labels) // 4)) / n_rows
    fig.tight_layout(rect=(0.0, legend_height, 1.0, 1.0))
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def stale_defaults(results: Sequence[dict[str, Any]]) -> list[str]:
    """One line per in-package run whose recorded class defaults differ from the current code's.

    Such a run is still reported (it finished, and its settings are stored with it), but it is not what the
    current defaults would give; running the grid command again redoes it.
    """
    lines = []
    current: dict[str, dict[str, Any]] = {}
    for result in results:
        algo = result["algo"]
        if algo not in IN_PACKAGE_ALGORITHMS:
            continue
        class_name = IN_PACKAGE_ALGORITHMS[algo]["class"]
        now = current.setdefault(class_name, constructor_defaults(class_name))
        then = result.get("defaults", {})
        changed = [f"{k} = {then[k]!r} (now {v!r})" for k, v in now.items() if k in then and then[k] != v]
        missing = [k for k in now if k not in then]
        if missing:
            shown = ", ".join(missing[:3]) + (f" and {len(missing) - 3} more" if len(missing) > 3 else "")
            changed.append(f"not recorded: {shown}")
        if changed:
            lines.append(f"- {result['dataset']} {algorithm_label(algo)} seed {result['seed']}: " + "; ".join(changed))
    return lines


def report_markdown(config: ScoresConfig, results: Sequence[dict[str, Any]], plot_name: str = "curves.png") -> str:
    """The report: budget, table, where DCRL loses and the curves, all from ``results``."""
    rows = summarize(results)
    losses = where_dcrl_loses(rows) or ["- nowhere in this table."]
    stale = stale_defaults(results)
    if stale:
        stale = [
            "",
            "Runs made with other class defaults than the current code's (they are in the table; the grid command "
            "redoes them):",
            "",
            *stale,
        ]
    return "\n".join(
        [
            f"**Configuration `{config.name}`**: {config.steps:,} gradient steps per run, an evaluation every "
            f"{config.eval_every:,} steps on {config.eval_episodes} episodes; the score of a run is the mean "
            f"D4RL-normalised score of its last {config.final_evaluations} evaluations; cells give mean ± std over "
            "the seeds (n = number of seeds). The best cell of each row is in bold.",
            "",
            config.description,
            "",
            markdown_table(config, rows),
            *stale,
            "",
            "Where DCRL loses (the better of DCRL-DFG and DCRL-DFI below another algorithm's mean):",
            "",
            *losses,
            "",
            f"![learning curves]({plot_name})",
            "",
            "Training time of a run (mean over its seeds; evaluations excluded, one torch thread):",
            "",
            markdown_table(config, rows, seconds=True),
            "",
            "Settings of each algorithm in this configuration:",
            "",
            hyperparameter_table(config),
            "",
        ]
    )


def write_report(
    config: ScoresConfig, results: Sequence[dict[str, Any]], out: str | Path, docs: str | Path | None = None
) -> Path:
    """Write ``report.md``, ``scores.csv`` (per cell), ``runs.csv`` (per run), ``results.json`` and
    ``curves.png`` into ``out``; with ``docs``, also ``docs/_static/scores-<name>.{md,png}`` for the docs page.

    :raises ValueError: when there are no finished runs to report
    """
    if not results:
        raise ValueError(f"No finished runs of configuration {config.name!r} ({config.budget}) in {out}.")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rows = summarize(results)
    with (out / "scores.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    run_fields = ["dataset", "algo", "seed", "steps", "eval_every", "eval_episodes", "final_score", "final_return"]
    run_fields.append("train_seconds")
    with (out / "runs.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=run_fields, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(results)
    (out / "results.json").write_text(
        json.dumps({"config": dataclasses.asdict(config), "cells": rows, "runs": list(results)}, indent=1)
    )
    plot_curves(config, results, out / "curves.png")
    report = out / "report.md"
    report.write_text(report_markdown(config, results))
    if docs is not None:
        static = Path(docs) / "_static"
        plot_curves(config, results, static / f"scores-{config.name}.png")
        (static / f"scores-{config.name}.md").write_text(report_markdown(config, results, f"scores-{config.name}.png"))
    return report


# ---------------------------------------------------------------------------------------------- CLI
def cli(argv: Sequence[str] | None = None) -> None:
    """Command line: ``python -m sb3_dcrl.benchmark scores [--quick] [--config NAME|FILE] [--out DIR] ...``."""
    parser = argparse.ArgumentParser(
        prog="python -m sb3_dcrl.benchmark scores", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--quick", action="store_true", help="the CI configuration (same as --config quick)")
    parser.add_argument("--config", default="cpu", help="quick, cpu, gpu or a JSON file (default cpu)")
    parser.add_argument("--out", type=Path, default=None, help="results folder (default runs/scores-<config>)")
    parser.add_argument("--peer-python", default=None, help=f"Python with d3rlpy (default ${PEER_PYTHON_ENV})")
    parser.add_argument("--datasets", nargs="+", default=None, help="override the configuration's datasets")
    parser.add_argument("--algorithms", nargs="+", default=None, choices=ALGORITHMS, help="override its algorithms")
    parser.add_argument("--seeds", type=int, nargs="+", default=None, help="override its seeds")
    parser.add_argument("--report-only", action="store_true", help="build the report from stored runs, train nothing")
    parser.add_argument("--docs", type=Path, default=None, help="also write docs/_static/scores-<config>.{md,png}")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    config = load_config(
        "quick" if args.quick else args.config, datasets=args.datasets, algorithms=args.algorithms, seeds=args.seeds
    )
    out = args.out or Path("runs") / f"scores-{config.name}"
    failures: list[str] = []
    if args.report_only:
        results = collect_results(out, config)
    else:
        results = run_scores(config, out, args.peer_python, progress=not args.no_progress, failures=failures)
    report = write_report(config, results, out, args.docs)
    print(report.read_text())
    print(f"[scores] report: {report}; per-cell CSV: {out / 'scores.csv'}; curves: {out / 'curves.png'}")
    if failures:
        # The report shows what finished; the exit status tells a script that some runs did not.
        raise SystemExit(f"[scores] {len(failures)} run(s) failed (listed above); run the command again to retry them.")


if __name__ == "__main__":
    cli(sys.argv[1:])
