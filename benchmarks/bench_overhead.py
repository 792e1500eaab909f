"""Wall-clock overhead of CAI over plain DDPG + HER, measured side by side in one process on one core.

Arms (same env, seeds and agent settings, run one after the other):

- ``her``: DDPG + ``HerReplayBuffer`` (the baseline);
- ``cai``: DDPG + ``CAIHerReplayBuffer`` (rank priorities) + ``CAIModelTrainingCallback`` with the paper's schedule
  (full rounds, full rescoring) + ``ActiveExplorationCallback`` (ε = 0.3);
- ``cai-fast``: as ``cai`` with early stopping on the held-out NLL and rescoring of the newest 1,000 episodes between
  full rescores every 1,000 episodes.

Time is split into agent updates (``model.train``, timed between ``on_rollout_end`` and the next
``on_rollout_start``), model training and rescoring (the training callback's own timers) and the rest (env steps,
action selection, storing and scoring new episodes). Per-episode seconds are reported as the mean over the run (which
includes the model rounds: the real overhead) and as the median (the per-step overhead only).

Settings follow the paper (spec §3, Table S3): FetchPush-v4, 50-step episodes, one env, 20 updates of 256 after every
episode, 200 warm-up episodes, DDPG 3 × 256, γ 0.98, τ 0.05, noise σ 0.2, VecNormalize; model 4 × 256 tanh, batch
500, rounds every 100 episodes from episode 199. ``torch.set_num_threads(1)``, deliberately: one core per run.

Usage::

    python benchmarks/bench_overhead.py                      # 400 episodes: rounds at 199, 299 and 399
    python benchmarks/bench_overhead.py --episodes 300 --arms her cai-fast --json out.json
    python benchmarks/bench_overhead.py --smoke              # tiny sizes, < 30 s (used by the tests)
"""

import argparse
import json
import os
import platform
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch as th
from common import make_agent, make_env
from stable_baselines3 import HerReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback

from sb3_cai.buffers import CAIHerReplayBuffer
from sb3_cai.callbacks import ActiveExplorationCallback, CAIModelTrainingCallback
from sb3_cai.schedule import CAITrainingSchedule, TrainingPhase

ARMS = ("her", "cai", "cai-fast")


@dataclass
class Sizes:
    """Everything that differs between the full benchmark and the smoke run."""

    episodes: int
    warmup_episodes: int
    gradient_steps: int
    agent_arch: tuple[int, ...]
    model_arch: tuple[int, ...]
    schedule: CAITrainingSchedule
    validation_every: int
    validation_size: int
    rescore_newest: int
    full_rescore_every: int


def full_sizes(episodes: int, batches_scale: float) -> Sizes:
    paper = CAITrainingSchedule.paper()
    phases = tuple(
        TrainingPhase(p.start_episode, max(1, round(p.n_batches * batches_scale)), p.recent_fraction) for p in paper.phases
    )
    return Sizes(
        episodes=episodes,
        warmup_episodes=200,
        gradient_steps=20,
        agent_arch=(256, 256, 256),
        model_arch=(256, 256, 256, 256),
        schedule=CAITrainingSchedule(phases=phases),
        validation_every=500,
        validation_size=5_000,
        rescore_newest=1_000,
        full_rescore_every=1_000,
    )


def smoke_sizes() -> Sizes:
    schedule = CAITrainingSchedule(phases=[(0, 40, 0.0), (4, 20, 0.25)], first_round=2, train_every=2, batch_size=64)
    return Sizes(
        episodes=4,
        warmup_episodes=2,
        gradient_steps=2,
        agent_arch=(32, 32),
        model_arch=(32, 32),
        schedule=schedule,
        validation_every=10,
        validation_size=100,
        rescore_newest=2,
        full_rescore_every=4,
    )


class Timer(BaseCallback):
    """Times agent updates (between rollout end and the next rollout start) and every episode's wall clock."""

    def __init__(self) -> None:
        super().__init__()
        self.agent_seconds = 0.0
        self.episode_seconds: list[float] = []
        self._rollout_end: float | None = None
        self._episode_start = time.perf_counter()

    def _on_training_start(self) -> None:
        self._episode_start = time.perf_counter()

    def _on_rollout_start(self) -> None:
        if self._rollout_end is not None:
            self.agent_seconds += time.perf_counter() - self._rollout_end
            self._rollout_end = None

    def _on_rollout_end(self) -> None:
        self._rollout_end = time.perf_counter()

    def _on_step(self) -> bool:
        if np.any(self.locals["dones"]):
            # The previous episode's time includes the agent update and any model round that followed it.
            now = time.perf_counter()
            self.episode_seconds.append(now - self._episode_start)
            self._episode_start = now
        return True


def run_arm(arm: str, sizes: Sizes, seed: int) -> dict[str, Any]:
    env = make_env(seed)
    episode_steps = 50
    buffer_class = HerReplayBuffer if arm == "her" else CAIHerReplayBuffer
    model = make_agent(env, buffer_class, sizes.warmup_episodes, sizes.gradient_steps, sizes.agent_arch, seed, episode_steps)
    timer = Timer()
    callbacks: list[BaseCallback] = [timer]
    training: CAIModelTrainingCallback | None = None
    if arm != "her":
        fast = arm == "cai-fast"
        training = CAIModelTrainingCallback(
            schedule=sizes.schedule,
            model_kwargs=dict(hidden_sizes=sizes.model_arch, target_scale=50.0),
            round_settings=dict(
                early_stopping=fast, validation_every=sizes.validation_every, validation_size=sizes.validation_size
            ),
            rescore_newest_only=sizes.rescore_newest if fast else None,
            full_rescore_every=sizes.full_rescore_every,
            device="cpu",
            seed=seed,
        )
        # Training first: a round fires in on_rollout_end before the timer's mark, so it is not counted as agent time.
        callbacks = [training, ActiveExplorationCallback(eps=0.3, seed=seed), timer]
    start, cpu_start = time.perf_counter(), time.process_time()
    model.learn(sizes.episodes * episode_steps, callback=callbacks)
    total, cpu = time.perf_counter() - start, time.process_time() - cpu_start
    episodes = len(timer.episode_seconds)
    result: dict[str, Any] = {
        "episodes": episodes,
        "total_seconds": total,
        # Process CPU time: robust to other load on a shared machine (wall-clock figures are not).
        "cpu_seconds": cpu,
        "mean_episode_cpu_seconds": cpu / max(episodes, 1),
        "mean_episode_seconds": total / max(episodes, 1),
        "median_episode_seconds": float(np.median(timer.episode_seconds)) if episodes else float("nan"),
        "agent_update_seconds": timer.agent_seconds,
        "model_train_seconds": training.train_seconds if training else 0.0,
        "rescore_seconds": training.rescore_seconds if training else 0.0,
        "agent_updates": int(model._n_updates),
        "model_minibatches": int(training.trainer.n_updates) if training and training.trainer else 0,
        "rescored_transitions": training.rescored_transitions if training else 0,
    }
    result["other_seconds"] = (
        total - result["agent_update_seconds"] - result["model_train_seconds"] - result["rescore_seconds"]
    )
    if training is not None:
        result["model_rounds"] = training.n_rounds
        result["last_round"] = {
            k: v
            for k, v in training.last_round_metrics.items()
            if "seconds" in k or "nll" in k or k in ("n_batches", "n_rescored")
        }
    env.close()
    return result


def host_speed_factors(results: dict[str, Any]) -> dict[str, float]:
    """Per arm, its seconds per agent update relative to the ``her`` arm's.

    Every arm does the same agent updates (same networks, batch size and buffer layout), so a factor other than 1
    means the machine itself ran at a different speed while that arm ran (a shared or virtualised host). Dividing an
    arm's times by its factor puts all arms on the ``her`` arm's clock. Prioritized sampling makes a CAI arm's update
    a little more expensive, not cheaper, so the correction, if anything, favours HER.
    """
    her = results["her"]
    per_update = her["agent_update_seconds"] / max(her["agent_updates"], 1)
    factors = {}
    for arm, r in results.items():
        arm_per_update = r["agent_update_seconds"] / max(r["agent_updates"], 1)
        factors[arm] = arm_per_update / per_update if per_update > 0 and arm_per_update > 0 else 1.0
    return factors


def project_full_budget(
    results: dict[str, Any], sizes: Sizes, budget: int, episode_steps: int = 50, buffer_size: int = 500_000
) -> dict[str, dict[str, float]]:
    """Extrapolate a whole run of ``budget`` episodes from the unit costs measured here.

    Unit costs: seconds per agent update, per env episode (action selection, env steps, storing; for the CAI arms
    also active exploration and scoring new episodes: their "other" time), per model minibatch and per rescored
    transition. Counts: ``(budget - warm-up) x gradient_steps`` updates; the schedule's minibatches summed over its rounds
    (for ``cai-fast`` scaled by the share of the scheduled minibatches its early stopping actually ran); per round a
    rescore of the whole buffer (``cai``) or of the newest ``rescore_newest`` episodes with a full rescore every
    ``full_rescore_every`` episodes (``cai-fast``); nothing after the schedule's end.

    Each arm's unit costs are first put on the ``her`` arm's clock (:func:`host_speed_factors`).

    :return: per arm, projected seconds (total and split) and the ratio to ``her``.
    """
    her = results["her"]
    per_update = her["agent_update_seconds"] / max(her["agent_updates"], 1)
    n_updates = max(budget - sizes.warmup_episodes, 0) * sizes.gradient_steps
    speed = host_speed_factors(results)
    schedule = sizes.schedule
    rounds = [i for i in schedule.round_episode_indices(budget) if schedule.n_batches(i) > 0]
    scheduled_so_far = sum(schedule.n_batches(i) for i in schedule.round_episode_indices(her["episodes"]))
    out: dict[str, dict[str, float]] = {}
    for arm, r in results.items():
        other = r["other_seconds"] / max(r["episodes"], 1) * budget / speed[arm]
        agent = per_update * n_updates
        model_s = rescore_s = 0.0
        if arm != "her":
            per_batch = r["model_train_seconds"] / max(r["model_minibatches"], 1) / speed[arm]
            per_state = r["rescore_seconds"] / max(r["rescored_transitions"], 1) / speed[arm]
            share = r["model_minibatches"] / max(scheduled_so_far, 1) if arm == "cai-fast" else 1.0
            model_s = per_batch * share * sum(schedule.n_batches(i) for i in rounds)
            states = 0
            last_full = 0
            for i in rounds:
                stored = min((i + 1) * episode_steps, buffer_size)
                if arm == "cai-fast" and (i + 1) - last_full < sizes.full_rescore_every:
                    stored = min(stored, sizes.rescore_newest * episode_steps)
                else:
                    last_full = i + 1
                states += stored
            rescore_s = per_state * states
        total = other + agent + model_s + rescore_s
        out[arm] = {"total_s": total, "agent_s": agent, "model_s": model_s, "rescore_s": rescore_s, "other_s": other}
    for arm in out:
        out[arm]["ratio"] = out[arm]["total_s"] / out["her"]["total_s"]
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=400, help="training episodes per arm (>= 400 for 3 model rounds)")
    parser.add_argument("--arms", nargs="+", choices=ARMS, default=list(ARMS))
    parser.add_argument("--batches-scale", type=float, default=1.0, help="multiply the schedule's minibatches (1 = paper)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--smoke", action="store_true", help="tiny sizes, a few episodes (< 30 s)")
    parser.add_argument("--json", type=str, default=None, help="write the results here")
    parser.add_argument(
        "--recompute",
        type=str,
        default=None,
        metavar="JSON",
        help="no training: recompute the ratios and the projection from the measurements stored in JSON (rewritten)",
    )
    args = parser.parse_args()

    th.set_num_threads(1)  # one core per run, deliberately: the paper's runs were one process each
    results: dict[str, Any] = {}
    if args.recompute:
        with open(args.recompute) as file:
            stored = json.load(file)
        args.episodes, args.smoke = stored["settings"]["episodes"], stored["settings"]["smoke"]
        args.batches_scale, args.seed = stored["settings"]["batches_scale"], stored["settings"]["seed"]
        args.json = args.json or args.recompute
        results = {arm: stored[arm] for arm in ARMS if arm in stored}
    sizes = smoke_sizes() if args.smoke else full_sizes(args.episodes, args.batches_scale)
    arms = list(results) if results else list(args.arms)
    if "her" not in arms:
        arms = ["her", *arms]
    for arm in arms:
        if arm not in results:
            results[arm] = run_arm(arm, sizes, args.seed)
        r = results[arm]
        print(
            f"{arm:9s} {r['episodes']:5d} episodes  mean {r['mean_episode_seconds']:.3f} s/ep  "
            f"median {r['median_episode_seconds']:.3f} s/ep  | agent {r['agent_update_seconds']:.1f} s  "
            f"model {r['model_train_seconds']:.1f} s  rescore {r['rescore_seconds']:.1f} s  other {r['other_seconds']:.1f} s",
            flush=True,
        )
    her = results["her"]
    speed = host_speed_factors(results)
    ratios = {
        arm: {
            "mean": results[arm]["mean_episode_seconds"] / her["mean_episode_seconds"],
            "median": results[arm]["median_episode_seconds"] / her["median_episode_seconds"],
            "cpu": results[arm]["cpu_seconds"] / her["cpu_seconds"],
            "host_speed_factor": speed[arm],
            "mean_on_her_clock": results[arm]["mean_episode_seconds"] / speed[arm] / her["mean_episode_seconds"],
        }
        for arm in arms
        if arm != "her"
    }
    for arm, ratio in ratios.items():
        print(
            f"{arm}/her: {ratio['mean']:.2f}x (mean s/episode, incl. model rounds), {ratio['median']:.2f}x (median), "
            f"{ratio['cpu']:.2f}x (process CPU time); seconds per agent update {speed[arm]:.2f}x her's, "
            f"so {ratio['mean_on_her_clock']:.2f}x on her's clock"
        )
    budget = 20_000 if not args.smoke else 40
    projection = project_full_budget(results, sizes, budget)
    for arm, p in projection.items():
        print(
            f"projected {budget}-episode run, {arm:9s}: {p['total_s'] / 3600:.1f} h (agent {p['agent_s'] / 3600:.1f} h, "
            f"model {p['model_s'] / 3600:.1f} h, rescoring {p['rescore_s'] / 3600:.1f} h, other {p['other_s'] / 3600:.1f} h)"
            f" = {p['ratio']:.2f}x her"
        )
    first_cai = next(iter(ratios), None)
    output = {
        **results,
        "ratios": ratios,
        "projection": {"budget_episodes": budget, "arms": projection},
        "ratio_median_episode_seconds": ratios[first_cai]["median"] if first_cai else float("nan"),
        "ratio_mean_episode_seconds": ratios[first_cai]["mean"] if first_cai else float("nan"),
        "settings": {"episodes": sizes.episodes, "smoke": args.smoke, "batches_scale": args.batches_scale, "seed": args.seed},
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor(),
            "cpus": os.cpu_count(),
            "torch": th.__version__,
        },
    }
    if args.json:
        with open(args.json, "w") as file:
            json.dump(output, file, indent=2)


if __name__ == "__main__":
    main()
