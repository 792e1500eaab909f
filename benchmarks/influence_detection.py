"""Offline influence detection (paper Sec. 5, supplementary C and E): how well does CAI find the states in which the
agent can move the object?

One command per environment::

    python benchmarks/influence_detection.py --env OneDSlide-v0 --out results/influence
    python benchmarks/influence_detection.py --env FetchPickAndPlace-v4 --out results/influence

``--noise-on inputs`` makes the observation noise of the robustness models hit the model input only (the target
stays the clean Δ achieved goal); give it its own ``--cache`` and ``--out``.

Stages (each cached, so an interrupted run resumes; ``--stages`` runs a subset):

* ``data``   -- DDPG+HER agents and labelled episodes (``benchmarks/influence_data.py``).
* ``models`` -- forward models (Table S1 offline setting) for every model seed and observation-noise level, trained on
  the train split with early stopping on the validation MSE (checked every 20 epochs, patience 10 checks); a
  checkpoint after every check lets a long training resume.
* ``eval``   -- scores on the clean test split: CAI for K ∈ {8, 16, 32, 64} and the predictive-entropy baseline (same
  model, K = 64 uniform actions); ROC-AUC and average precision on the whole test set and on its random-policy and
  agent parts. Scores are cached per model.
* ``report`` -- ``summary.json``, ``summary.md`` (tables, mean ± std over model seeds) and PNG figures in
  ``<out>/<env>/``.

``--smoke`` runs every stage at tiny sizes in seconds (a separate cache and output folder ``<out>/smoke``).
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import common
import numpy as np
import torch as th

K_VALUES = (8, 16, 32, 64)
HEADLINE_K = 64
NOISE_LEVELS = (0.0, 0.05, 0.10, 0.20)
SUBSETS = ("all", "random", "agent")
#: Object displacement per step (achieved-goal units, metres on Fetch) above which the object counts as moved.
MOVED_THRESHOLD = 1e-3


@dataclass
class ModelSettings:
    """The offline influence-evaluation network and optimiser of the paper's Table S1.

    :param hidden_sizes: Hidden layer widths.
    :param input_norm: Input BatchNorm without learnable parameters.
    :param min_var: Smallest predicted variance.
    :param max_var: Largest predicted variance.
    :param lr: Adam learning rate (β = (0.9, 0.999), supplementary E).
    :param batch_size: Minibatch size.
    :param max_epochs: Epoch cap (the paper: 3,000 on 1D-Slide, 2,000 on Fetch).
    :param eval_every: Epochs between validation checks.
    :param patience: Checks without a validation-MSE improvement before stopping.
    """

    hidden_sizes: tuple[int, ...]
    input_norm: bool
    min_var: float
    max_var: float
    lr: float
    batch_size: int
    max_epochs: int
    eval_every: int = 20
    patience: int = 10


def model_settings(env_id: str, smoke: bool = False) -> ModelSettings:
    """Table S1: 1D-Slide 4 × 128, no input normalisation, variance in [1e-6, 5], lr 3e-4, batch 1000; Fetch 3 × 256,
    input BatchNorm, lr 8e-4, batch 500 (variance in [1e-8, 200], the default of supplementary E). ReLU and spectral
    norm on every hidden layer and on the variance head in both."""
    if env_id == "OneDSlide-v0":
        s = ModelSettings((128,) * 4, False, 1e-6, 5.0, 3e-4, 1000, 3000)
    else:
        s = ModelSettings((256,) * 3, True, 1e-8, 200.0, 8e-4, 500, 2000)
    if smoke:
        s.max_epochs, s.eval_every, s.patience, s.batch_size = 4, 2, 1, 64
    return s


def log(message: str) -> None:
    """Time-stamped, flushed progress line."""
    common.log(message)


# ---------------------------------------------------------------------------------------------------------------------
# Data preparation


def transitions(
    data: dict[str, np.ndarray],
    goal_index: list[int],
    noise_std: np.ndarray | None = None,
    seed: int = 0,
    noisy_target: bool = True,
) -> dict[str, np.ndarray]:
    """Flatten episodes into model transitions; optionally add fixed Gaussian observation noise first.

    The noise (per dimension ``noise_std``) is drawn once for every observation ``s_0 … s_T`` of every episode; the
    noisy achieved goal is the noisy observation's goal dimensions, so input and target see the same noisy states.
    With ``noisy_target=False`` only the model input is noisy and the target is the clean Δ achieved goal.

    :return: ``obs`` (N, obs_dim), ``actions`` (N, act_dim), ``delta_goal`` (N, D) (unscaled), ``label``, ``contact``
        and ``source`` (N,).
    """
    obs = data["obs"].astype(np.float64)
    ag = data["achieved_goal"].astype(np.float64)
    if not np.allclose(obs[..., goal_index], ag, atol=1e-6):
        raise ValueError(f"achieved_goal is not obs[..., {goal_index}]: the noise model would be inconsistent")
    if noise_std is not None:
        rng = np.random.default_rng(seed)
        obs = obs + rng.normal(size=obs.shape) * noise_std
        if noisy_target:
            ag = obs[..., goal_index]
    n_ep, horizon = data["actions"].shape[:2]
    return {
        "obs": obs[:, :-1].reshape(n_ep * horizon, -1).astype(np.float32),
        "actions": data["actions"].reshape(n_ep * horizon, -1).astype(np.float32),
        "delta_goal": (ag[:, 1:] - ag[:, :-1]).reshape(n_ep * horizon, -1).astype(np.float32),
        "label": data["has_influence"].reshape(-1),
        "contact": data["is_contact"].reshape(-1),
        "source": np.repeat(data["source"], horizon),
    }


# ---------------------------------------------------------------------------------------------------------------------
# Models


def build_model(plan: common.DataPlan, settings: ModelSettings, obs_dim: int, act_dim: int) -> Any:
    """A ``CAIModel`` with the Table S1 settings."""
    from sb3_cai.influence import CAIModel

    return CAIModel(
        obs_dim,
        act_dim,
        len(plan.goal_obs_index),
        hidden_sizes=settings.hidden_sizes,
        activation="relu",
        input_norm=settings.input_norm,
        spectral_norm_hidden=True,
        spectral_norm_variance=True,
        min_var=settings.min_var,
        max_var=settings.max_var,
        target_scale=plan.target_scale,
    )


@th.no_grad()
def validation_mse(model: Any, val: dict[str, th.Tensor]) -> float:
    """Mean squared error of the predicted mean on the (scaled) validation targets, in eval mode."""
    model.eval()
    total = 0.0
    n = len(val["obs"])
    for start in range(0, n, 16_384):
        part = slice(start, start + 16_384)
        mean, _ = model(val["obs"][part], val["actions"][part])
        total += float(((mean - val["target"][part]) ** 2).mean(dim=1).sum())
    return total / n


def train_model(
    plan: common.DataPlan,
    settings: ModelSettings,
    train: dict[str, np.ndarray],
    val: dict[str, np.ndarray],
    seed: int,
    path: Path,
) -> dict[str, Any]:
    """Train one forward model with early stopping, resuming from ``<path>.ckpt`` if present; saves ``path``.

    Epochs are random permutations of the train split in minibatches of ``batch_size``; after every ``eval_every``
    epochs the validation MSE is computed, the best weights are kept, and training stops after ``patience`` checks
    without improvement or at ``max_epochs``. The best weights are saved with ``CAIModel.save``.

    :return: The training history (``checks``: epoch, validation MSE, train NLL), best epoch, wall-clock seconds.
    """
    from sb3_cai.influence import CAIModel, gaussian_nll

    scale = plan.target_scale

    def tensors(d: dict[str, np.ndarray]) -> dict[str, th.Tensor]:
        return {
            "obs": th.as_tensor(d["obs"]),
            "actions": th.as_tensor(d["actions"]),
            "target": th.as_tensor(d["delta_goal"]) * scale,
        }

    tr, va = tensors(train), tensors(val)
    th.manual_seed(seed)
    model = build_model(plan, settings, tr["obs"].shape[1], tr["actions"].shape[1])
    optimizer = th.optim.Adam(model.parameters(), lr=settings.lr, betas=(0.9, 0.999))
    generator = th.Generator().manual_seed(seed)
    state: dict[str, Any] = {"epoch": 0, "best_mse": math.inf, "best_epoch": 0, "bad_checks": 0, "checks": [], "wall_s": 0.0}
    best_state = {k: v.clone() for k, v in model.state_dict().items()}
    ckpt = path.with_suffix(".ckpt")
    n = len(tr["obs"])
    if ckpt.exists() and th.load(ckpt, weights_only=False)["state"].get("n_train", n) != n:
        ckpt.unlink()  # a checkpoint of training on other data
    if ckpt.exists():
        saved = th.load(ckpt, weights_only=False)
        model.load_state_dict(saved["model"])
        optimizer.load_state_dict(saved["optimizer"])
        generator.set_state(saved["generator"])
        best_state, state = saved["best_state"], saved["state"]
        log(f"  resuming {path.name} at epoch {state['epoch']}")
    state["n_train"] = n
    t0 = time.time() - state["wall_s"]
    while state["epoch"] < settings.max_epochs and state["bad_checks"] < settings.patience:
        model.train()
        nll_sum, n_batches = 0.0, 0
        for _ in range(settings.eval_every):
            order = th.randperm(n, generator=generator)
            for start in range(0, n, settings.batch_size):
                index = order[start : start + settings.batch_size]
                if len(index) < 2:  # BatchNorm needs two samples
                    continue
                mean, var = model(tr["obs"][index], tr["actions"][index])
                loss = gaussian_nll(mean, var, tr["target"][index])
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
                nll_sum += loss.item()
                n_batches += 1
            state["epoch"] += 1
        if not math.isfinite(nll_sum):
            raise RuntimeError(f"training diverged at epoch {state['epoch']} ({path.name})")
        mse = validation_mse(model, va)
        state["checks"].append({"epoch": state["epoch"], "val_mse": mse, "train_nll": nll_sum / max(n_batches, 1)})
        if mse < state["best_mse"]:
            state.update(best_mse=mse, best_epoch=state["epoch"], bad_checks=0)
            best_state = {k: v.clone() for k, v in model.state_dict().items()}
        else:
            state["bad_checks"] += 1
        state["wall_s"] = time.time() - t0
        log(f"  {path.stem} epoch {state['epoch']}: val MSE {mse:.4g} (best {state['best_mse']:.4g}), {state['wall_s']:.0f}s")
        th.save(
            {
                "model": model.state_dict(),
                "optimizer": optimizer.state_dict(),
                "generator": generator.get_state(),
                "best_state": best_state,
                "state": state,
            },
            ckpt,
        )
    model.load_state_dict(best_state)
    model.eval()
    model.save(path)
    history = {k: state[k] for k in ("best_epoch", "best_mse", "checks", "wall_s")}
    history["epochs"] = state["epoch"]
    history["stopped"] = "early" if state["bad_checks"] >= settings.patience else "max_epochs"
    history["n_train"], history["n_val"] = n, len(va["obs"])
    path.with_suffix(".json").write_text(json.dumps(history))
    # The checkpoint stays: a later run with a larger --max-epochs continues a model that hit the cap.
    assert isinstance(CAIModel.load(path), CAIModel)
    return history


def needs_training(path: Path, settings: ModelSettings, n_train: int, n_val: int) -> bool:
    """Whether the model at ``path`` must be (re)trained: it is missing, was trained on different data (the dataset
    grew since; then model and checkpoint are deleted), or stopped at a smaller epoch cap than now and can continue."""
    if not path.exists():
        return True
    history = json.loads(path.with_suffix(".json").read_text())
    if history.get("n_train", n_train) != n_train or history.get("n_val", n_val) != n_val:
        log(
            f"  {path.name} was trained on {history['n_train']}/{history['n_val']} train/val transitions, "
            f"now there are {n_train}/{n_val}: retraining"
        )
        for stale in (path, path.with_suffix(".ckpt"), path.with_suffix(".json")):
            stale.unlink(missing_ok=True)
        return True
    capped = history.get("stopped", "max_epochs") == "max_epochs" and history["epochs"] < settings.max_epochs
    return capped and path.with_suffix(".ckpt").exists()


def model_jobs(args: argparse.Namespace) -> list[tuple[float, int]]:
    """(noise level, seed) of every model: all seeds without noise, ``--noise-seeds`` seeds per noise level."""
    jobs = [(0.0, s) for s in range(args.seeds)]
    jobs += [(p, s) for p in NOISE_LEVELS[1:] for s in range(min(args.noise_seeds, args.seeds))]
    return jobs


def my_jobs(args: argparse.Namespace) -> list[tuple[float, int]]:
    """The share of :func:`model_jobs` this process trains and scores (``--shard I/N``: every N-th job from I)."""
    index, count = (int(x) for x in args.shard.split("/"))
    return model_jobs(args)[index::count]


def model_path(cache: Path, env_id: str, noise: float, seed: int) -> Path:
    """Where the model of (noise level, seed) is stored."""
    return cache / env_id / "models" / f"noise{round(noise * 100):02d}_s{seed}.pt"


def score_path(cache: Path, env_id: str, noise: float, seed: int) -> Path:
    """Where the test-split scores of one model are cached (next to the model)."""
    path = model_path(cache, env_id, noise, seed)
    return path.with_name(path.stem + "_scores.npz")


def subset_mask(source: np.ndarray, subset: str) -> np.ndarray:
    """The test steps of one of :data:`SUBSETS` (``source`` per step: 0 random policy, 1 agent; ``all``: every step)."""
    return np.ones(len(source), bool) if subset == "all" else source == SUBSETS.index(subset) - 1


def stage_models(args: argparse.Namespace, plan: common.DataPlan, settings: ModelSettings) -> None:
    """Train every missing model."""
    train_raw = common.load_split(args.cache, plan.env_id, "train")
    val_raw = common.load_split(args.cache, plan.env_id, "val")
    # Noise scale: each observation dimension's std over the train split (the paper used 10,000 agent episodes).
    obs_std = train_raw["obs"].reshape(-1, train_raw["obs"].shape[-1]).std(axis=0)
    noisy_target = args.noise_on == "states"
    for noise, seed in my_jobs(args):
        path = model_path(args.cache, plan.env_id, noise, seed)
        if not needs_training(
            path, settings, len(train_raw["actions"]) * plan.episode_length, len(val_raw["actions"]) * plan.episode_length
        ):
            continue
        score_path(args.cache, plan.env_id, noise, seed).unlink(missing_ok=True)  # scores of an older state of this model
        path.parent.mkdir(parents=True, exist_ok=True)
        std = obs_std * noise if noise > 0 else None
        train = transitions(train_raw, plan.goal_obs_index, std, seed=1_000 + seed, noisy_target=noisy_target)
        val = transitions(val_raw, plan.goal_obs_index, std, seed=2_000 + seed, noisy_target=noisy_target)
        log(f"{plan.env_id}: training model noise {noise:.2f} seed {seed} on {len(train['obs'])} transitions")
        history = train_model(plan, settings, train, val, seed, path)
        log(
            f"  done: {history['epochs']} epochs, best epoch {history['best_epoch']}, "
            f"val MSE {history['best_mse']:.3g}, {history['wall_s']:.0f}s"
        )


# ---------------------------------------------------------------------------------------------------------------------
# Scores and metrics


def metrics(labels: np.ndarray, scores: np.ndarray) -> dict[str, float]:
    """ROC-AUC and average precision (scikit-learn); NaN when only one class is present."""
    from sklearn.metrics import average_precision_score, roc_auc_score

    if labels.all() or not labels.any():
        return {"roc_auc": float("nan"), "ap": float("nan")}
    return {"roc_auc": float(roc_auc_score(labels, scores)), "ap": float(average_precision_score(labels, scores))}


def _n_scored(score_file: Path) -> int:
    with np.load(score_file) as z:
        return len(z["entropy"])


def stage_eval(args: argparse.Namespace, plan: common.DataPlan) -> None:
    """Score the clean test split with every model (cached as ``<model>_scores.npz``) and write ``metrics.json``."""
    from gymnasium import spaces

    from sb3_cai.influence import CAIModel, CAIScorer

    test = transitions(common.load_split(args.cache, plan.env_id, "test"), plan.goal_obs_index)
    # The privileged "did the object move?" reference: the size of the step's achieved-goal change (needs s_{t+1}).
    displacement = np.linalg.norm(test["delta_goal"].astype(np.float64), axis=1)
    np.savez_compressed(
        args.cache / plan.env_id / "test_labels.npz",
        label=test["label"],
        contact=test["contact"],
        source=test["source"],
        displacement=displacement,
    )
    action_space = spaces.Box(-1.0, 1.0, shape=(test["actions"].shape[1],), dtype=np.float32)
    for noise, seed in my_jobs(args):
        path = model_path(args.cache, plan.env_id, noise, seed)
        score_file = score_path(args.cache, plan.env_id, noise, seed)
        if (score_file.exists() and _n_scored(score_file) == len(test["label"])) or not path.exists():
            continue
        model = CAIModel.load(path)
        t0 = time.time()
        scores: dict[str, np.ndarray] = {}
        for k in K_VALUES if noise == 0 else (HEADLINE_K,):
            scores[f"cai_k{k}"] = CAIScorer(model, action_space, n_actions=k, seed=seed)(test["obs"])
        scores["entropy"] = CAIScorer(model, action_space, n_actions=HEADLINE_K, seed=seed).entropy(test["obs"])
        np.savez_compressed(score_file, **scores)  # type: ignore[arg-type]  # numpy's stub: **kwds vs allow_pickle
        log(f"{plan.env_id}: scored {path.name} in {time.time() - t0:.0f}s")
    # Metrics of every model scored so far (by any shard or sitting).
    results: list[dict[str, Any]] = []
    for noise, seed in model_jobs(args):
        path = model_path(args.cache, plan.env_id, noise, seed)
        score_file = score_path(args.cache, plan.env_id, noise, seed)
        if not score_file.exists() or _n_scored(score_file) != len(test["label"]):
            log(f"{plan.env_id}: {score_file.name} not there yet (or of another test set); left out of metrics.json")
            continue
        with np.load(score_file) as z:
            scores = {k: z[k] for k in z.files}
        history = json.loads(path.with_suffix(".json").read_text())
        for method, values in scores.items():
            for subset in SUBSETS:
                mask = subset_mask(test["source"], subset)
                results.append(
                    {
                        "noise": noise,
                        "seed": seed,
                        "method": method,
                        "subset": subset,
                        **metrics(test["label"][mask], values[mask]),
                        "best_epoch": history["best_epoch"],
                        "val_mse": history["best_mse"],
                    }
                )
    # Privileged references: did the gripper touch the object during this step, and how far did the object move?
    for method, reference in (("contact_flag", test["contact"].astype(float)), ("displacement", displacement)):
        for subset in SUBSETS:
            mask = subset_mask(test["source"], subset)
            results.append(
                {
                    "noise": 0.0,
                    "seed": -1,
                    "method": method,
                    "subset": subset,
                    **metrics(test["label"][mask], reference[mask]),
                }
            )
    out = args.out_env
    out.mkdir(parents=True, exist_ok=True)
    (out / "metrics.json").write_text(json.dumps(results, indent=1))


# ---------------------------------------------------------------------------------------------------------------------
# Report


def _agg(rows: list[dict[str, Any]], key: str) -> tuple[float, float, int]:
    values = np.array([r[key] for r in rows], dtype=float)
    values = values[np.isfinite(values)]
    if len(values) == 0:
        return float("nan"), float("nan"), 0
    return float(values.mean()), float(values.std()), len(values)


def _fmt(mean: float, std: float) -> str:
    return f"{mean:.3f} ± {std:.3f}"


def _cell(rows: list[dict[str, Any]], key: str) -> str:
    return _fmt(*_agg(rows, key)[:2])


def _figures(args: argparse.Namespace, plan: common.DataPlan, select: Any) -> None:
    """``curves.png`` (ROC and PR per test subset, one line per clean model seed) and ``k_noise.png``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from sklearn.metrics import precision_recall_curve, roc_curve

    out = args.out_env
    # Figures: ROC and PR per test subset, every clean seed as a line.
    labels = np.load(args.cache / plan.env_id / "test_labels.npz")
    fig, axes = plt.subplots(2, 3, figsize=(13, 8))
    colours = {f"cai_k{HEADLINE_K}": "tab:blue", "entropy": "tab:orange"}
    names = {f"cai_k{HEADLINE_K}": f"CAI (K={HEADLINE_K})", "entropy": "pred. entropy"}

    def draw(col: int, scores: np.ndarray, **style: Any) -> None:
        """ROC (top row) and PR (bottom row) curves of ``scores`` on the test subset of column ``col``."""
        mask = subset_mask(labels["source"], SUBSETS[col])
        y, s = labels["label"][mask], scores[mask]
        if y.all() or not y.any():
            return
        fpr, tpr, _ = roc_curve(y, s)
        prec, rec, _ = precision_recall_curve(y, s)
        axes[0, col].plot(fpr, tpr, **style)
        axes[1, col].plot(rec, prec, **style)

    for seed in range(args.seeds):
        score_file = score_path(args.cache, plan.env_id, 0.0, seed)
        if not score_file.exists():
            continue
        with np.load(score_file) as z:
            for method in colours:
                for col in range(len(SUBSETS)):
                    draw(col, z[method], color=colours[method], alpha=0.7, lw=1, label=names[method] if seed == 0 else None)
    if "displacement" in labels.files:  # the privileged "the object moved" reference, one line (no model)
        for col in range(len(SUBSETS)):
            draw(
                col, labels["displacement"], color="tab:gray", alpha=0.9, lw=1, ls="--", label="‖Δ achieved goal‖ (privileged)"
            )
    for col, subset in enumerate(SUBSETS):
        mask = subset_mask(labels["source"], subset)
        share = labels["label"][mask].mean() if mask.any() else float("nan")
        axes[0, col].plot([0, 1], [0, 1], "k:", lw=0.8)
        axes[0, col].set(
            title=f"ROC, test: {subset} ({share:.1%} positive)", xlabel="false positive rate", ylabel="true positive rate"
        )
        axes[1, col].axhline(share, color="k", ls=":", lw=0.8)
        axes[1, col].set(title=f"PR, test: {subset}", xlabel="recall", ylabel="precision", ylim=(0, 1.02))
        axes[0, col].legend(loc="lower right")
        axes[1, col].legend(loc="lower left")
    fig.suptitle(f"{plan.env_id}: influence detection, {args.seeds} model seeds")
    fig.tight_layout()
    fig.savefig(out / "curves.png", dpi=90)
    plt.close(fig)

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for subset, marker in (("all", "o"), ("random", "s"), ("agent", "^")):
        for metric, ls in (("roc_auc", "-"), ("ap", "--")):
            m = [_agg(select(noise=0.0, method=f"cai_k{k}", subset=subset), metric)[:2] for k in K_VALUES]
            axes[0].errorbar(
                K_VALUES,
                [v[0] for v in m],
                yerr=[v[1] for v in m],
                marker=marker,
                ls=ls,
                capsize=3,
                label=f"{metric} ({subset})",
            )
    axes[0].set(
        xscale="log", xticks=K_VALUES, xticklabels=[str(k) for k in K_VALUES], xlabel="K (sampled actions)", title="CAI vs K"
    )
    axes[0].minorticks_off()
    axes[0].legend(fontsize=7)
    for method, colour in colours.items():
        for metric, ls in (("roc_auc", "-"), ("ap", "--")):
            m = [_agg(select(noise=p, method=method, subset="all"), metric)[:2] for p in NOISE_LEVELS]
            axes[1].errorbar(
                [100 * p for p in NOISE_LEVELS],
                [v[0] for v in m],
                yerr=[v[1] for v in m],
                color=colour,
                marker="o",
                ls=ls,
                capsize=3,
                label=f"{names[method]} {metric}",
            )
    axes[1].set(xlabel="training observation noise (% of each dimension's std)", title="noise robustness (test clean, all)")
    axes[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "k_noise.png", dpi=90)
    plt.close(fig)


def moved_split_table(args: argparse.Namespace, plan: common.DataPlan) -> dict[str, Any]:
    """ROC-AUC / AP of CAI (K = 64), predictive entropy and the displacement on the test steps in which the object
    moved by more than ``MOVED_THRESHOLD`` and on those in which it did not (mean ± std over the clean model seeds).

    On FetchRotTable the turning table moves the block without the agent, so "the object moved" is no influence label
    there; the first row asks whether the score separates the agent's influence from that motion, the second whether
    it finds influence the agent did not exercise (the label is about what some action could do).

    :return: ``{"moved": …, "not moved": …}``; empty if the cached labels predate the displacement reference.
    """
    labels = np.load(args.cache / plan.env_id / "test_labels.npz")
    if "displacement" not in labels.files:
        return {}
    y, displacement = labels["label"], labels["displacement"]
    per_seed: list[dict[str, np.ndarray]] = []
    for seed in range(args.seeds):
        score_file = score_path(args.cache, plan.env_id, 0.0, seed)
        if score_file.exists():
            with np.load(score_file) as z:
                if len(z["entropy"]) == len(y):
                    per_seed.append({"cai": z[f"cai_k{HEADLINE_K}"], "entropy": z["entropy"]})
    table: dict[str, Any] = {}
    for name, mask in (("moved", displacement > MOVED_THRESHOLD), ("not moved", displacement <= MOVED_THRESHOLD)):
        entry: dict[str, Any] = {"share": float(mask.mean()), "positive_share": float(y[mask].mean()) if mask.any() else 0.0}
        for method in ("cai", "entropy"):
            rows = [metrics(y[mask], scores[method][mask]) for scores in per_seed]
            entry[method] = {k: _agg(rows, k)[:2] for k in ("roc_auc", "ap")}
        reference = metrics(y[mask], displacement[mask])
        entry["displacement"] = {k: (reference[k], 0.0) for k in ("roc_auc", "ap")}
        table[name] = entry
    return table


def stage_report(args: argparse.Namespace, plan: common.DataPlan) -> dict[str, Any]:
    """Tables (``summary.md``, ``summary.json``) and figures (``curves.png``, ``k_noise.png``)."""
    out = args.out_env
    rows = json.loads((out / "metrics.json").read_text())
    summary: dict[str, Any] = {"env": plan.env_id, "headline_k": HEADLINE_K, "tables": {}}
    summary["data"] = common.data_summary(args.cache, plan)  # the data the models and metrics are based on

    def select(**kw: Any) -> list[dict[str, Any]]:
        return [r for r in rows if all(r[k] == v for k, v in kw.items())]

    lines = [f"## {plan.env_id}", ""]
    # Headline table: CAI (K = 64) vs entropy vs contact flag, per test subset.
    lines += ["| method | test set | ROC-AUC | AP | seeds |", "|---|---|---|---|---|"]
    headline = {}
    for method, name in (
        (f"cai_k{HEADLINE_K}", f"CAI (K = {HEADLINE_K})"),
        ("entropy", "predictive entropy"),
        ("contact_flag", "contact flag (privileged)"),
        ("displacement", "object displacement ‖Δ achieved goal‖ (privileged)"),
    ):
        for subset in SUBSETS:
            sel = select(noise=0.0, method=method, subset=subset)
            auc, ap = _agg(sel, "roc_auc"), _agg(sel, "ap")
            headline[f"{method}/{subset}"] = {"roc_auc": auc[:2], "ap": ap[:2], "n": auc[2]}
            lines.append(f"| {name} | {subset} | {_fmt(*auc[:2])} | {_fmt(*ap[:2])} | {auc[2]} |")
    summary["tables"]["headline"] = headline
    # K sweep.
    lines += ["", "| K | ROC-AUC (all) | AP (all) | ROC-AUC (random) | AP (random) |", "|---|---|---|---|---|"]
    ksweep = {}
    for k in K_VALUES:
        a, r = select(noise=0.0, method=f"cai_k{k}", subset="all"), select(noise=0.0, method=f"cai_k{k}", subset="random")
        ksweep[k] = {
            "all": {"roc_auc": _agg(a, "roc_auc")[:2], "ap": _agg(a, "ap")[:2]},
            "random": {"roc_auc": _agg(r, "roc_auc")[:2], "ap": _agg(r, "ap")[:2]},
        }
        lines.append(f"| {k} | {_cell(a, 'roc_auc')} | {_cell(a, 'ap')} | {_cell(r, 'roc_auc')} | {_cell(r, 'ap')} |")
    summary["tables"]["k_sweep"] = ksweep
    # Noise robustness (train noisy, test clean).
    lines += [
        "",
        "| noise (× std) | CAI ROC-AUC | CAI AP | entropy ROC-AUC | entropy AP | seeds |",
        "|---|---|---|---|---|---|",
    ]
    noise_table = {}
    for p in NOISE_LEVELS:
        c, e = select(noise=p, method=f"cai_k{HEADLINE_K}", subset="all"), select(noise=p, method="entropy", subset="all")
        noise_table[p] = {
            "cai": {"roc_auc": _agg(c, "roc_auc")[:2], "ap": _agg(c, "ap")[:2]},
            "entropy": {"roc_auc": _agg(e, "roc_auc")[:2], "ap": _agg(e, "ap")[:2]},
            "n": len(c),
        }
        lines.append(
            f"| {p:.2f} | {_cell(c, 'roc_auc')} | {_cell(c, 'ap')} | {_cell(e, 'roc_auc')} | {_cell(e, 'ap')} | {len(c)} |"
        )
    summary["tables"]["noise"] = noise_table
    # Moved vs not moved: can the score tell the agent's influence apart from the object moving for other reasons?
    moved_table = moved_split_table(args, plan)
    if moved_table:
        summary["tables"]["moved_split"] = moved_table
        lines += [
            "",
            f"Test steps split by whether the object moved (‖Δ achieved goal‖ > {MOVED_THRESHOLD:g}):",
            "",
            "| steps | share of test steps | positive share | CAI ROC-AUC | CAI AP | entropy ROC-AUC | entropy AP "
            "| displacement ROC-AUC | displacement AP |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for name, entry in moved_table.items():
            cells = [
                f"{_fmt(*entry[m][k])}" if m != "displacement" else f"{entry[m][k][0]:.3f}"
                for m in ("cai", "entropy", "displacement")
                for k in ("roc_auc", "ap")
            ]
            lines.append(f"| {name} | {entry['share']:.3f} | {entry['positive_share']:.3f} | " + " | ".join(cells) + " |")
    # Model training.
    history_files = [(p, s, model_path(args.cache, plan.env_id, p, s).with_suffix(".json")) for p, s in model_jobs(args)]
    models = [json.loads(f.read_text()) | {"noise": p, "seed": s} for p, s, f in history_files if f.exists()]
    summary["models"] = [{k: m[k] for k in ("noise", "seed", "epochs", "best_epoch", "best_mse", "wall_s")} for m in models]
    lines += ["", "| noise | seed | epochs | best epoch | val MSE | train s |", "|---|---|---|---|---|---|"]
    lines += [
        f"| {m['noise']:.2f} | {m['seed']} | {m['epochs']} | {m['best_epoch']} | {m['best_mse']:.4g} | {m['wall_s']:.0f} |"
        for m in models
    ]
    (out / "summary.md").write_text("\n".join(lines) + "\n")
    (out / "summary.json").write_text(json.dumps(summary, indent=1))

    _figures(args, plan, select)
    return summary


# ---------------------------------------------------------------------------------------------------------------------


def environment_info() -> dict[str, Any]:
    """Versions of the libraries involved and the machine."""
    import gymnasium
    import sklearn
    import stable_baselines3

    info: dict[str, Any] = {
        "python": platform.python_version(),
        "torch": th.__version__,
        "torch_threads": th.get_num_threads(),
        "stable_baselines3": stable_baselines3.__version__,
        "gymnasium": gymnasium.__version__,
        "sklearn": sklearn.__version__,
        "numpy": np.__version__,
        "machine": platform.machine(),
        "processor": platform.processor(),
    }
    try:
        import gymnasium_robotics
        import mujoco

        info["gymnasium_robotics"] = gymnasium_robotics.__version__
        info["mujoco"] = mujoco.__version__
    except ImportError:
        pass
    return info


def main(argv: list[str] | None = None) -> int:
    """Command line; see the module docstring."""
    parser = argparse.ArgumentParser(description="CAI offline influence-detection benchmark")
    parser.add_argument("--env", default="OneDSlide-v0", choices=common.INFLUENCE_ENV_IDS)
    parser.add_argument("--out", default=Path("results/influence"), type=Path)
    parser.add_argument("--cache", default=Path("results/cache/influence"), type=Path)
    parser.add_argument("--stages", default="data,models,eval,report")
    parser.add_argument("--seeds", type=int, default=None, help="model seeds (default 5 on 1D-Slide, 3 on Fetch)")
    parser.add_argument(
        "--noise-seeds", type=int, default=None, help="seeds per noise level (default: as --seeds; 0: no noise models)"
    )
    parser.add_argument(
        "--noise-on",
        choices=("states", "inputs"),
        default="states",
        help="observation noise on the states (model input and target, the default) or on the model input only; "
        "use its own --cache and --out for 'inputs'",
    )
    parser.add_argument("--max-epochs", type=int, default=None, help="override the epoch cap of Table S1 training")
    parser.add_argument("--shard", default="0/1", help="I/N: train and score only every N-th model from the I-th")
    parser.add_argument("--smoke", action="store_true", help="tiny sizes, seconds; writes under <out>/smoke")
    args = parser.parse_args(argv)
    th.set_num_threads(1)
    if args.smoke:
        args.out, args.cache = args.out / "smoke", args.cache / "smoke"
    fetch = args.env.startswith("Fetch")
    args.seeds = args.seeds or (2 if args.smoke else 3 if fetch else 5)
    args.noise_seeds = args.seeds if args.noise_seeds is None else args.noise_seeds
    plan = common.make_plan(args.env, smoke=args.smoke)
    settings = model_settings(args.env, smoke=args.smoke)
    if args.max_epochs:
        settings.max_epochs = args.max_epochs
    args.out_env = args.out / args.env
    args.out_env.mkdir(parents=True, exist_ok=True)
    stages = args.stages.split(",")
    timings: dict[str, float] = {}
    for stage in stages:
        t0 = time.time()
        if stage == "data":
            common.build_all(args.cache, plan)
            (args.out_env / "data_summary.json").write_text(json.dumps(common.data_summary(args.cache, plan), indent=1))
            progress = [args.cache / args.env / f"agent_s{s}" / "progress.csv" for s in plan.agent_seeds()]
            for s, p in zip(plan.agent_seeds(), progress, strict=True):
                if p.exists():
                    (args.out_env / f"agent_s{s}_progress.csv").write_text(p.read_text())
        elif stage == "models":
            stage_models(args, plan, settings)
        elif stage == "eval":
            stage_eval(args, plan)
        elif stage == "report":
            stage_report(args, plan)
        else:
            raise SystemExit(f"unknown stage {stage!r}")
        timings[stage] = round(time.time() - t0, 1)
        log(f"{args.env}: stage {stage} took {timings[stage]}s")
    run_file = args.out_env / "run.json"
    previous = json.loads(run_file.read_text()) if run_file.exists() else {"sittings": []}
    previous["sittings"].append({"argv": sys.argv, "timings_s": timings, "finished": time.strftime("%Y-%m-%d %H:%M:%S")})
    previous.update(
        environment=environment_info(),
        plan=asdict(plan),
        model_settings=asdict(settings),
        seeds=args.seeds,
        noise_seeds=args.noise_seeds,
        noise_on=args.noise_on,
    )
    run_file.write_text(json.dumps(previous, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
