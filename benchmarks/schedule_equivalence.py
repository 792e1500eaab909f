"""Does the cheap model schedule (``cai-fast``: early stopping) prioritize the same episodes as the paper's schedule?

``cai-fast`` (see ``bench_overhead.py``) trains each model round only until the held-out NLL stops improving. Its cost
is measured there; this benchmark measures what it changes in what the agent sees: the replay priorities. Three models
are trained on the *same* replay buffer at the *same* rounds (episode 199, then every 100 episodes) with the same
minibatch mixture:

- ``full``: the paper's schedule (40,000 minibatches of 500 in the first round, then 10,000), model seed 0; its scores
  drive the run's rank prioritization (α = 1), as in a ``cai-prio`` run;
- ``early``: the same architecture and seed with early stopping (held-out NLL every 500 minibatches, patience 2);
- ``full-seed1``: the paper's schedule with model seed 1 — the reference for how much two equally good models differ.

After each round every stored transition is scored by each model (K = 32) and the benchmark reports the minibatches
each model ran, the ROC-AUC / average precision of its transition scores against the exact influence labels
(``cai_envs.InfluenceLabelWrapper``) and, between ``full`` and each other model, the Spearman correlation of the
episode scores, the overlap of the top-10 episodes and the total-variation distance between the two rank-priority
distributions (the share of sampled minibatch episodes that would change). If early stopping is harmless, ``early``
should differ from ``full`` no more than ``full-seed1`` does.

Settings as ``bench_overhead.py``: FetchPush-v4, one env, DDPG 3 × 256, 20 updates of 256 per episode, 200 warm-up
episodes, VecNormalize, model 4 × 256 tanh, target scale 50; ``torch.set_num_threads(1)``.

Usage::

    python benchmarks/schedule_equivalence.py --episodes 400 --json results/performance/schedule_equivalence.json
    python benchmarks/schedule_equivalence.py --smoke       # tiny sizes, seconds (used by the tests)
"""

import argparse
import json
import platform
import time
from typing import Any

import numpy as np
import torch as th
from cai_envs import InfluenceLabelWrapper
from common import compare_priorities, make_agent, make_env
from sklearn.metrics import average_precision_score, roc_auc_score
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.monitor import Monitor

from sb3_cai.buffers import CAIHerReplayBuffer
from sb3_cai.callbacks import CAIModelTrainingCallback
from sb3_cai.episodes import episode_cells
from sb3_cai.influence import buffer_data
from sb3_cai.schedule import CAITrainingSchedule

MODELS = ("full", "early", "full-seed1")


class LabelRecorder(BaseCallback):
    """Keeps ``info["has_influence"]`` of every step of the single env; with one env and no wrap-around, step ``t``
    is buffer row ``t`` and its label is about the stored observation of that row."""

    def __init__(self) -> None:
        super().__init__()
        self.labels: list[bool] = []

    def _on_step(self) -> bool:
        self.labels.append(bool(self.locals["infos"][0]["has_influence"]))
        return True


class Comparison(BaseCallback):
    """After every round of the ``full`` model, scores the whole buffer with each model and compares them."""

    def __init__(self, trainers: dict[str, CAIModelTrainingCallback], recorder: LabelRecorder) -> None:
        super().__init__()
        self.trainers = trainers
        self.recorder = recorder
        self.rounds: list[dict[str, Any]] = []

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        full = self.trainers["full"]
        if full.n_rounds == len(self.rounds):
            return
        buffer = full.buffer
        table = buffer.episode_scores()
        rows, envs = episode_cells(table.start_rows, table.env_indices, table.lengths, buffer.buffer_size)
        obs = buffer_data.gather_transitions(buffer, rows, envs)[0]
        labels = np.asarray(self.recorder.labels, dtype=bool)[rows]
        starts = np.cumsum(table.lengths) - table.lengths
        episode_scores: dict[str, np.ndarray] = {}
        record: dict[str, Any] = {
            "episodes": full.n_episodes,
            "transitions": int(rows.size),
            "positives": float(labels.mean()),
        }
        for name, trainer in self.trainers.items():
            assert trainer.scorer is not None
            scores = np.asarray(trainer.scorer(obs), dtype=np.float64)
            episode_scores[name] = np.add.reduceat(scores, starts)
            metrics = trainer.last_round_metrics
            record[name] = {
                "n_batches": float(metrics.get("n_batches", float("nan"))),
                "train_seconds": float(metrics.get("train_seconds", float("nan"))),
                "model_nll": float(metrics.get("model_nll", float("nan"))),
                "roc_auc": float(roc_auc_score(labels, scores)) if 0 < labels.sum() < labels.size else float("nan"),
                "average_precision": float(average_precision_score(labels, scores)) if labels.any() else float("nan"),
            }
        # The scorer's own randomness (fresh candidate actions): ``full`` against itself, scored a second time.
        assert full.scorer is not None
        again = np.add.reduceat(np.asarray(full.scorer(obs), dtype=np.float64), starts)
        record["full_rescored_vs_full"] = compare_priorities(episode_scores["full"], again)
        for name in self.trainers:
            if name != "full":
                record[f"{name}_vs_full"] = compare_priorities(episode_scores["full"], episode_scores[name])
        self.rounds.append(record)
        print(format_round(record), flush=True)


def format_round(record: dict[str, Any]) -> str:
    parts = [f"episode {record['episodes']:5d} ({record['transitions']} transitions, {record['positives']:.1%} positive)"]
    for name in MODELS:
        if name in record:
            r = record[name]
            parts.append(
                f"  {name:10s} {r['n_batches']:7.0f} batches {r['train_seconds']:6.1f} s  "
                f"ROC-AUC {r['roc_auc']:.3f}  AP {r['average_precision']:.3f}"
            )
    for key in ("full_rescored_vs_full", "early_vs_full", "full-seed1_vs_full"):
        if key in record:
            c = record[key]
            parts.append(
                f"  {key:22s} TV {c['tv_distance']:.3f}  Spearman {c['spearman']:.3f}  top-10 overlap {c['top_overlap']:.0%}"
            )
    return "\n".join(parts)


def run(episodes: int, smoke: bool, seed: int = 0) -> dict[str, Any]:
    """Train the agent and the three models; return the per-round comparison and the settings."""
    if smoke:
        schedule = CAITrainingSchedule(phases=[(0, 60, 0.0), (4, 30, 0.25)], first_round=2, train_every=2, batch_size=64)
        warmup, gradient_steps, agent_arch, model_arch, validation = 2, 2, (32, 32), (32, 32), (10, 100)
    else:
        schedule = CAITrainingSchedule.paper()
        warmup, gradient_steps, agent_arch, model_arch, validation = 200, 20, (256,) * 3, (256,) * 4, (500, 5_000)
    env = make_env(seed, wrap=lambda env: Monitor(InfluenceLabelWrapper(env)))
    model = make_agent(env, CAIHerReplayBuffer, warmup, gradient_steps, agent_arch, seed)

    def trainer(model_seed: int, early: bool) -> CAIModelTrainingCallback:
        return CAIModelTrainingCallback(
            schedule=schedule,
            model_kwargs=dict(hidden_sizes=model_arch, target_scale=50.0),
            round_settings=dict(early_stopping=early, validation_every=validation[0], validation_size=validation[1]),
            device="cpu",
            seed=model_seed,
        )

    trainers = {"full": trainer(0, False), "early": trainer(0, True), "full-seed1": trainer(1, False)}
    recorder = LabelRecorder()
    comparison = Comparison(trainers, recorder)
    # ``full`` goes last among the trainers: its rescore is the one the buffer keeps and samples by.
    callbacks = [recorder, trainers["early"], trainers["full-seed1"], trainers["full"], comparison]
    start = time.perf_counter()
    model.learn(episodes * 50, callback=callbacks)
    env.close()
    return {
        "settings": {"env": "FetchPush-v4", "episodes": episodes, "smoke": smoke, "seed": seed, "alpha": 1.0},
        "seconds": time.perf_counter() - start,
        "machine": {"platform": platform.platform(), "processor": platform.processor(), "torch": th.__version__},
        "rounds": comparison.rounds,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=500, help="training episodes (rounds at 199, 299, ...)")
    parser.add_argument("--seed", type=int, default=0, help="agent and env seed")
    parser.add_argument("--smoke", action="store_true", help="tiny sizes, a few episodes")
    parser.add_argument("--json", type=str, default=None, help="write the results here")
    args = parser.parse_args()
    th.set_num_threads(1)
    result = run(8 if args.smoke else args.episodes, args.smoke, args.seed)
    print(f"{result['seconds']:.0f} s")
    if args.json:
        with open(args.json, "w") as file:
            json.dump(result, file, indent=1)


if __name__ == "__main__":
    main()
