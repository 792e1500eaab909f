"""Influence detection on 1D-Slide in one page: does CAI find the states in which the agent can move the object?

1. Collect labelled episodes: ``info["has_influence"]`` is the environment's exact answer to "could some action change
   the object's next state from here?". Half of the episodes use uniform random actions, half a noisy "pusher" that
   accelerates towards the object with a random strength (a stand-in for a learning agent, so that contacts are common).
2. Train the CAI forward model ``p(Δ object position | state, action)`` with ``CAIModelTrainer``.
3. Score held-out states with CAI (K = 64 uniform actions) and with the predictive-entropy baseline of the same model,
   and compare both with the labels: ROC-AUC, average precision, ROC and precision-recall curves (saved as a PNG).

    python examples/influence_detection.py --out influence_example.png

The full benchmark (DDPG+HER agents, Table S1 settings, early stopping, seeds, K sweep, noise) is
``benchmarks/influence_detection.py``.
"""

import argparse

import gymnasium as gym
import matplotlib
import numpy as np
import torch as th
from sklearn.metrics import average_precision_score, precision_recall_curve, roc_auc_score, roc_curve

from sb3_cai.influence import CAIModel, CAIModelTrainer, CAIScorer

matplotlib.use("Agg")
import matplotlib.pyplot as plt


def collect(n_episodes: int, seed: int) -> dict[str, np.ndarray]:
    """Labelled transitions from ``n_episodes`` episodes of 1D-Slide (half random, half pusher)."""
    env = gym.make("cai_envs:OneDSlide-v0")
    rng = np.random.default_rng(seed)
    obs_list, act_list, delta_list, label_list = [], [], [], []
    for episode in range(n_episodes):
        obs, _ = env.reset(seed=seed + episode)
        push = episode % 2 == 1
        strength = rng.uniform(-0.2, 1.0)
        done = False
        while not done:
            if push:
                action = np.clip(rng.normal(strength, 0.3, size=1), -1, 1)
            else:
                action = rng.uniform(-1, 1, size=1)
            action = action.astype(np.float32)
            next_obs, _, terminated, truncated, info = env.step(action)
            obs_list.append(obs["observation"])
            act_list.append(action)
            delta_list.append(next_obs["achieved_goal"] - obs["achieved_goal"])
            label_list.append(info["has_influence"])  # about the state the step started from
            obs, done = next_obs, terminated or truncated
    return {
        "obs": np.array(obs_list),
        "actions": np.array(act_list),
        "delta_goal": np.array(delta_list),
        "label": np.array(label_list),
    }


def main() -> None:
    """Collect, train, score, plot."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--episodes", type=int, default=400, help="train episodes (the test set has as many)")
    parser.add_argument("--batches", type=int, default=4000, help="minibatches of model training")
    parser.add_argument("--out", default="influence_example.png")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    th.set_num_threads(1)
    th.manual_seed(args.seed)

    train = collect(args.episodes, seed=args.seed)
    test = collect(args.episodes, seed=args.seed + 100_000)
    print(f"train: {len(train['label'])} transitions, {train['label'].mean():.1%} with influence")

    # The offline-evaluation network of the paper's Table S1 for 1D-Slide.
    model = CAIModel(
        obs_dim=4,
        action_dim=1,
        target_dim=1,
        hidden_sizes=(128, 128, 128, 128),
        activation="relu",
        input_norm=False,
        spectral_norm_hidden=True,
        min_var=1e-6,
        max_var=5.0,
    )
    trainer = CAIModelTrainer(model, lr=3e-4, betas=(0.9, 0.999), batch_size=1000, seed=args.seed)
    fit = trainer.fit(train["obs"], train["actions"], train["delta_goal"], n_batches=args.batches)
    test_mse = trainer.evaluate(test["obs"], test["actions"], test["delta_goal"])["mse"]
    print(f"model: train NLL {fit['nll']:.3f}, test MSE {test_mse:.2e}")

    action_space = gym.spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
    scorer = CAIScorer(model, action_space, n_actions=64, seed=args.seed)
    scores = {"CAI (K=64)": scorer(test["obs"]), "predictive entropy": scorer.entropy(test["obs"])}

    fig, (ax_roc, ax_pr) = plt.subplots(1, 2, figsize=(10, 4))
    for name, score in scores.items():
        auc, ap = roc_auc_score(test["label"], score), average_precision_score(test["label"], score)
        print(f"{name:>20}: ROC-AUC {auc:.3f}, average precision {ap:.3f}")
        fpr, tpr, _ = roc_curve(test["label"], score)
        precision, recall, _ = precision_recall_curve(test["label"], score)
        ax_roc.plot(fpr, tpr, label=f"{name} (AUC {auc:.3f})")
        ax_pr.plot(recall, precision, label=f"{name} (AP {ap:.3f})")
    ax_roc.plot([0, 1], [0, 1], "k:", lw=0.8)
    ax_roc.set(xlabel="false positive rate", ylabel="true positive rate", title="ROC")
    ax_pr.axhline(test["label"].mean(), color="k", ls=":", lw=0.8)
    ax_pr.set(xlabel="recall", ylabel="precision", title="precision-recall", ylim=(0, 1.02))
    for ax in (ax_roc, ax_pr):
        ax.legend(loc="lower left" if ax is ax_pr else "lower right")
    fig.suptitle("1D-Slide: influence detection on held-out states")
    fig.tight_layout()
    fig.savefig(args.out, dpi=90)
    print(f"saved {args.out}")


if __name__ == "__main__":
    main()
