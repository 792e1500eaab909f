"""Which forward model detects 1D-Slide influence from the data an RL run has at its first model rounds?

Trains CAI models on the first 200 or 400 random-policy episodes (or all 1,000 train episodes, half random, half a
trained agent) of the influence-detection data set, with the minibatch budget the 1D-Slide RL schedule gives them
by then (3,000, then 500 per 100 episodes), and reports ROC-AUC and average precision of CAI (K = 32) against the
exact labels of the 4,000 test episodes. Architectures: the RL (Fetch) network of the paper (4 × 256 Tanh, input
BatchNorm, variance in [1e-8, 200]) and the paper's 1D-Slide network (Table S1: 4 × 128 ReLU, spectral norm on every
layer, no input normalisation, variance in [1e-6, 5]), both with the RL optimiser (Adam 8e-4, β (0.9, 0.9), batch 500).
This is what the 1D-Slide presets' choice of model rests on (docs/results_sample_efficiency.md).

Needs the 1D-Slide data of ``benchmarks/influence_detection.py`` (``results/cache/influence/OneDSlide-v0``)::

    python benchmarks/influence_detection.py --env OneDSlide-v0 --out results/influence   # builds the data once
    python benchmarks/onedslide_rl_model.py --seeds 0 1
    python benchmarks/onedslide_rl_model.py --smoke      # tiny random-policy data and models, seconds (tests)
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from sklearn.metrics import average_precision_score, roc_auc_score

sys.path.insert(0, str(Path(__file__).resolve().parent))
import influence_data as idata

from sb3_cai.influence import CAIModel, CAIScorer
from sb3_cai.influence.trainer import CAIModelTrainer

ARCHITECTURES: dict[str, dict[str, Any]] = {
    "fetch-rl-4x256-tanh": {"hidden_sizes": (256,) * 4, "activation": "tanh"},
    "slide-4x128-relu-sn": {
        "hidden_sizes": (128,) * 4,
        "activation": "relu",
        "input_norm": False,
        "spectral_norm_hidden": True,
        "min_var": 1e-6,
        "max_var": 5.0,
    },
}
#: (training episodes, minibatches): what the 1D-Slide schedule has done after its first and third rounds, and 1,000.
BUDGETS = ((200, 3_000), (400, 4_000), (1_000, 3_000))


def transitions(data: dict[str, np.ndarray], episodes: np.ndarray) -> tuple[np.ndarray, ...]:
    """(observations, actions, Δ achieved goal, labels) of the given episodes, flattened."""
    obs = data["obs"][episodes, :-1].reshape(-1, data["obs"].shape[-1])
    actions = data["actions"][episodes].reshape(-1, data["actions"].shape[-1])
    goals = data["achieved_goal"][episodes]
    delta = (goals[:, 1:] - goals[:, :-1]).reshape(-1, goals.shape[-1])
    return obs, actions, delta, data["has_influence"][episodes].reshape(-1)


def smoke_data() -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Tiny labelled random-policy train (60 episodes) and test (40 episodes) sets of 1D-Slide."""
    env = idata.make_labelled_env("OneDSlide-v0")
    policy = idata.random_policy(env.action_space, seed=0)
    train, test = idata.rollout(env, [policy], 60, seed=1), idata.rollout(env, [policy], 40, seed=2)
    train["source"] = np.zeros(60, dtype=int)
    return train, test


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cache", type=Path, default=Path("results/cache/influence"))
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--smoke", action="store_true", help="tiny data and models (seconds)")
    args = parser.parse_args(argv)
    th.set_num_threads(1)
    budgets, architectures = BUDGETS, ARCHITECTURES
    if args.smoke:
        train, test = smoke_data()
        budgets = ((20, 30), (60, 40))
        architectures = {name: {**arch, "hidden_sizes": (16, 16)} for name, arch in ARCHITECTURES.items()}
        args.seeds = args.seeds[:1]
    else:
        train = idata.load_split(args.cache, "OneDSlide-v0", "train")
        test = idata.load_split(args.cache, "OneDSlide-v0", "test")
    test_obs, _, _, test_labels = transitions(test, np.arange(len(test["obs"])))
    random_episodes = np.flatnonzero(train["source"] == 0)
    space = spaces.Box(-1.0, 1.0, (train["actions"].shape[-1],), np.float32)
    print(f"{'episodes':>8s} {'minibatches':>11s} {'model':22s} seed {'ROC-AUC':>7s} {'AP':>6s} {'seconds':>7s}")
    for n_episodes, n_batches in budgets:
        chosen = random_episodes[:n_episodes] if n_episodes <= len(random_episodes) else np.arange(n_episodes)
        obs, actions, delta, _ = transitions(train, chosen)
        for name, arch in architectures.items():
            for seed in args.seeds:
                th.manual_seed(seed)
                model = CAIModel(obs.shape[1], actions.shape[1], delta.shape[1], target_scale=1.0, **arch)
                start = time.perf_counter()
                CAIModelTrainer(model, seed=seed).fit(obs, actions, delta, n_batches)
                scores = CAIScorer(model, space, n_actions=32, seed=0)(test_obs)
                print(
                    f"{n_episodes:8d} {n_batches:11d} {name:22s} {seed:4d} {roc_auc_score(test_labels, scores):7.3f} "
                    f"{average_precision_score(test_labels, scores):6.3f} {time.perf_counter() - start:7.0f}",
                    flush=True,
                )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
