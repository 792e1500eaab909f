"""How good is a training run's own CAI model, against exact influence labels, and what does its episode ranking favour?

The sample-efficiency runs train the forward model online, on the agent's own replay buffer, and rank episodes by
the sum of their CAI scores. This script takes the model of one or more checkpointed runs
(``RUN/checkpoint/cai_model.pt``, written by ``sb3-cai train``), collects fresh episodes with exact counterfactual
labels (Fetch: ``cai_envs.InfluenceLabelWrapper``; 1D-Slide labels its own steps) from behaviour policies — the
checkpointed agents of ``--policy-runs`` with Gaussian action noise, and uniform random actions — and reports:

* per step: ROC-AUC and average precision of the CAI score for ``has_influence`` (scikit-learn), the label's base
  rate;
* per episode (what rank prioritization sees): the Spearman correlation of the episode score (sum of its step scores)
  with the number of influence steps and with the number of moved-object steps, the ROC-AUC of the episode score for
  "the achieved goal rose by ``--rise-threshold``" (Fetch: the object was lifted), and the share of such episodes
  among the 10 % highest-scoring episodes against their share among all;
* where the object moves without the agent's influence (FetchRotTable: the turning table carries it), a second
  table: the step figures on the moved steps only (influence against movement by the other cause) and how the
  episode score ranks episodes by their number of moved-without-influence steps;
* what the paper's rank prioritization (p ∝ 1/rank of the episode score, α = 1) would replay of these episodes: the
  share of replayed steps with influence and with movement by another cause, against uniform replay's (the plain
  shares), and the same for a ranking by the episode's summed object displacement (a model-free motion signal). The
  pool is the evaluated episodes, not the run's buffer, so the concentration differs from the run's.

::

    python benchmarks/in_run_influence.py --model-runs results/sample_efficiency_pickandplace/runs/*cai* \\
        --policy-runs results/sample_efficiency_pickandplace/runs/FetchPickAndPlace-v4_her_s0 --episodes 200 \\
        --random-episodes 100 --json results/sample_efficiency_pickandplace/in_run_influence.json [--plot shares.png]
    python benchmarks/in_run_influence.py --from-json a.json b.json --plot shares.png   # earlier outputs side by side
    python benchmarks/in_run_influence.py --smoke     # seconds: a tiny 1D-Slide run, trained on the spot
"""

from __future__ import annotations

import argparse
import json
import pickle
import tempfile
from pathlib import Path
from typing import Any

import common
import gymnasium as gym
import numpy as np
import torch as th

from sb3_cai import CAIModel, CAIScorer
from sb3_cai.checkpoints import STATE_FILE
from sb3_cai.config import load_yaml
from sb3_cai.priorities import episode_priorities
from sb3_cai.training import CONFIG_FILE, agent_class, ensure_env_registered, make_vec_env

#: Object displacement per step (achieved-goal units) above which the object counts as moved.
MOVED_THRESHOLD = 1e-3


def checkpoint_episodes(run_dir: Path) -> int:
    """Episodes the run's checkpoint had trained (``checkpoint/state.json``)."""
    return int(json.loads((run_dir / "checkpoint" / STATE_FILE).read_text())["episodes_done"])


def load_cai_model(run_dir: Path) -> CAIModel:
    """The forward model of a run's checkpoint (``checkpoint/cai_model.pt``), on the CPU, in eval mode."""
    path = run_dir / "checkpoint" / "cai_model.pt"
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist: {run_dir} is not a checkpointed CAI run")
    state = th.load(path, map_location="cpu", weights_only=True)
    model = CAIModel.from_kwargs(state["model_kwargs"])
    model.load_state_dict(state["model_state"])
    return model.eval()


def load_policy(run_dir: Path, noise_std: float, seed: int) -> common.AgentPolicy:
    """The checkpointed agent of a run, on raw observations (its VecNormalize statistics), with Gaussian noise."""
    config = load_yaml(run_dir / CONFIG_FILE)
    checkpoint = run_dir / "checkpoint"
    env = make_vec_env(config)  # HER buffers need an env to load; the agent only acts on our raw observations below
    agent = agent_class(config).load(checkpoint / "model.zip", env=env, device="cpu")
    env.close()
    with open(checkpoint / "vecnormalize.pkl", "rb") as f:
        vecnorm = pickle.load(f)
    return common.AgentPolicy(agent, vecnorm.obs_rms, vecnorm.clip_obs, vecnorm.epsilon, noise_std, seed)


def collect(env_id: str, policies: list[common.Policy], n_episodes: int, seed: int) -> dict[str, np.ndarray]:
    """Labelled episodes, episode ``i`` with ``policies[i % len(policies)]`` (see ``common.rollout``)."""
    env = common.make_labelled_env(env_id)
    try:
        return common.rollout(env, policies, n_episodes, seed)
    finally:
        env.close()


def _auc(labels: np.ndarray, scores: np.ndarray) -> float:
    from sklearn.metrics import roc_auc_score

    return float(roc_auc_score(labels, scores)) if 0 < labels.sum() < labels.size else float("nan")


def evaluate(
    model: CAIModel,
    action_space: gym.spaces.Box,
    data: dict[str, np.ndarray],
    rise_threshold: float,
    n_actions: int = 32,
    seed: int = 0,
) -> dict[str, float]:
    """
    Step- and episode-level figures of one model on labelled episodes (see the module docstring).

    :param model: The forward model.
    :param action_space: The env's action space (the scorer's uniform actions).
    :param data: Output of :func:`collect`: ``obs`` (E, T+1, obs_dim), ``achieved_goal`` (E, T+1, goal_dim),
        ``has_influence`` (E, T).
    :param rise_threshold: Rise of the last achieved-goal coordinate above its first value that counts as lifted.
    :param n_actions: K of the scorer.
    :param seed: Seed of the scorer's actions.
    :return: Figures by name.
    """
    from scipy.stats import spearmanr
    from sklearn.metrics import average_precision_score

    obs, goals, labels = data["obs"], data["achieved_goal"], data["has_influence"].astype(bool)
    n_episodes, n_steps = labels.shape
    scorer = CAIScorer(model, action_space, n_actions=n_actions, seed=seed)
    scores = scorer(obs[:, :-1].reshape(n_episodes * n_steps, -1)).reshape(n_episodes, n_steps)
    displacement = np.linalg.norm(np.diff(goals, axis=1), axis=-1)  # (E, T): object displacement per step
    moved = displacement >= MOVED_THRESHOLD
    risen = goals[:, 1:, -1].max(axis=1) - goals[:, 0, -1] >= rise_threshold
    episode_scores = scores.sum(axis=1)
    top = np.argsort(-episode_scores, kind="stable")[: max(1, n_episodes // 10)]

    def spearman(values: np.ndarray) -> float:
        return float(spearmanr(episode_scores, values).statistic) if np.ptp(values) > 0 else float("nan")

    flat_labels, flat_scores, flat_moved = labels.ravel(), scores.ravel(), moved.ravel()
    other_cause = moved & ~labels
    mass = episode_priorities(episode_scores, "rank", 1.0)
    motion_mass = episode_priorities(displacement.sum(axis=1), "rank", 1.0)
    return {
        "n_episodes": float(n_episodes),
        "n_steps": float(labels.size),
        "influence_share": float(flat_labels.mean()),
        "step_roc_auc": _auc(flat_labels, flat_scores),
        "step_average_precision": float(average_precision_score(flat_labels, flat_scores))
        if flat_labels.any()
        else float("nan"),
        "episode_spearman_influence_steps": spearman(labels.sum(axis=1)),
        "episode_spearman_moved_steps": spearman(moved.sum(axis=1)),
        "risen_episode_share": float(risen.mean()),
        "episode_roc_auc_risen": _auc(risen, episode_scores),
        "top_decile_risen_share": float(risen[top].mean()),
        "top_decile_influence_steps": float(labels[top].sum(axis=1).mean()),
        "mean_influence_steps": float(labels.sum(axis=1).mean()),
        "top_decile_moved_steps": float(moved[top].sum(axis=1).mean()),
        "mean_moved_steps": float(moved.sum(axis=1).mean()),
        # Influence without movement: the agent could have changed the object, and the object stayed where it was.
        "top_decile_unmoved_influence_steps": float((labels & ~moved)[top].sum(axis=1).mean()),
        "mean_unmoved_influence_steps": float((labels & ~moved).sum(axis=1).mean()),
        # Movement without influence: something other than the agent moved the object (FetchRotTable: the table).
        "moved_share": float(moved.mean()),
        "moved_uninfluenced_share": float(other_cause.mean()),
        "moved_step_roc_auc": _auc(flat_labels[flat_moved], flat_scores[flat_moved]),
        "moved_step_average_precision": float(average_precision_score(flat_labels[flat_moved], flat_scores[flat_moved]))
        if flat_labels[flat_moved].any()
        else float("nan"),
        "episode_spearman_moved_uninfluenced_steps": spearman(other_cause.sum(axis=1)),
        "top_decile_moved_uninfluenced_steps": float(other_cause[top].sum(axis=1).mean()),
        "mean_moved_uninfluenced_steps": float(other_cause.sum(axis=1).mean()),
        # The paper's rank prioritization (p ∝ 1/rank of the episode score) applied to these episodes: the share of
        # the replayed steps with influence and with movement by another cause (uniform replay: the plain shares).
        "rank_replay_influence_share": float(mass @ labels.mean(axis=1)),
        "rank_replay_moved_uninfluenced_share": float(mass @ other_cause.mean(axis=1)),
        # The same ranking by a model-free motion signal, the episode's summed object displacement ‖Δ achieved goal‖.
        "motion_rank_replay_influence_share": float(motion_mass @ labels.mean(axis=1)),
        "motion_rank_replay_moved_uninfluenced_share": float(motion_mass @ other_cause.mean(axis=1)),
    }


def format_table(results: dict[str, dict[str, float]]) -> str:
    """:return: A Markdown table, one row per evaluated model."""
    lines = [
        "| model of run | steps (influence share) | step ROC-AUC / AP | episode score vs influence / moved steps "
        "(Spearman) | lifted episodes: share / ROC-AUC of the score / share in top 10 % | influence steps per episode: "
        "all / top 10 % | … of them with the object unmoved: all / top 10 % |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, f in results.items():
        lines.append(
            f"| {name} ({f['checkpoint_episodes']:.0f} episodes) | {f['n_steps']:.0f} ({f['influence_share']:.3f}) | "
            f"{f['step_roc_auc']:.3f} / "
            f"{f['step_average_precision']:.3f} | {f['episode_spearman_influence_steps']:.2f} / "
            f"{f['episode_spearman_moved_steps']:.2f} | {f['risen_episode_share']:.3f} / {f['episode_roc_auc_risen']:.3f} / "
            f"{f['top_decile_risen_share']:.3f} | {f['mean_influence_steps']:.1f} / {f['top_decile_influence_steps']:.1f} | "
            f"{f['mean_unmoved_influence_steps']:.1f} / {f['top_decile_unmoved_influence_steps']:.1f} |"
        )
    return "\n".join(lines)


def format_motion_table(results: dict[str, dict[str, float]]) -> str:
    """
    :return: A Markdown table of what the object's movement says, one row per evaluated model: the scores on the
        steps in which the object moved (influence against movement by another cause, e.g. FetchRotTable's table)
        and how the episode ranking treats episodes by their number of moved-without-influence steps.
    """
    lines = [
        "| model of run | moved steps / of them without influence (share of all steps) | step ROC-AUC / AP on the "
        "moved steps | episode score vs moved-without-influence steps (Spearman) | moved-without-influence steps per "
        "episode: all / top 10 % | replayed steps with influence / moved without it: uniform · rank by CAI · rank by "
        "displacement |",
        "|---|---|---|---|---|---|",
    ]
    for name, f in results.items():
        lines.append(
            f"| {name} ({f['checkpoint_episodes']:.0f} episodes) | {f['moved_share']:.3f} / "
            f"{f['moved_uninfluenced_share']:.3f} | {f['moved_step_roc_auc']:.3f} / {f['moved_step_average_precision']:.3f} | "
            f"{f['episode_spearman_moved_uninfluenced_steps']:.2f} | {f['mean_moved_uninfluenced_steps']:.1f} / "
            f"{f['top_decile_moved_uninfluenced_steps']:.1f} | {f['influence_share']:.3f} / "
            f"{f['moved_uninfluenced_share']:.3f} · {f['rank_replay_influence_share']:.3f} / "
            f"{f['rank_replay_moved_uninfluenced_share']:.3f} · {f['motion_rank_replay_influence_share']:.3f} / "
            f"{f['motion_rank_replay_moved_uninfluenced_share']:.3f} |"
        )
    return "\n".join(lines)


#: Figures that the motion table and the replay-share plot read (``--json`` outputs of earlier versions lack them).
MOTION_FIGURES = (
    "moved_share", "moved_uninfluenced_share", "moved_step_roc_auc", "moved_step_average_precision",
    "episode_spearman_moved_uninfluenced_steps", "mean_moved_uninfluenced_steps", "top_decile_moved_uninfluenced_steps",
    "rank_replay_influence_share", "rank_replay_moved_uninfluenced_share", "motion_rank_replay_influence_share",
    "motion_rank_replay_moved_uninfluenced_share",
)  # fmt: skip


def merge_outputs(outputs: list[dict[str, Any]]) -> dict[str, Any]:
    """
    Join earlier outputs of :func:`run` (e.g. one run's checkpoints evaluated one at a time) into one, for a table or
    plot side by side. A model name that occurs twice (the same run at two checkpoints) gets its episodes appended.

    :param outputs: Parsed ``--json`` files, all of one env.
    :return: ``{"setup": {"env": ..., "parts": [each setup]}, "models": {...}}``.
    """
    envs = {output["setup"]["env"] for output in outputs}
    if len(envs) != 1:
        raise ValueError(f"--from-json files must come from one env, got {sorted(envs)}")
    models: dict[str, dict[str, float]] = {}
    for output in outputs:
        for name, figures in output["models"].items():
            missing = [figure for figure in MOTION_FIGURES if figure not in figures]
            if missing:
                raise ValueError(
                    f"{name} lacks {missing}: its JSON was written by an earlier in_run_influence.py; evaluate it again"
                )
            key = name if name not in models else f"{name} @ {figures['checkpoint_episodes']:.0f}"
            if key in models:
                raise ValueError(f"{name} at {figures['checkpoint_episodes']:.0f} episodes occurs twice")
            models[key] = figures
    return {"setup": {"env": envs.pop(), "parts": [output["setup"] for output in outputs]}, "models": models}


def tick_label(name: str, checkpoint_episodes: float, width: int = 22) -> str:
    """
    A bar group's label: the run name without the ``" @ N"`` that tells checkpoints of one run apart (the episodes
    follow on their own line), broken at underscores into lines of at most ``width`` characters where it can be.

    :param name: Key of the model in :func:`run`'s output.
    :param checkpoint_episodes: Episodes the model's checkpoint had trained.
    :param width: Line length to aim for.
    :return: The multi-line label.
    """
    lines: list[str] = []
    for part in name.split(" @ ")[0].split("_"):
        if lines and len(lines[-1]) + 1 + len(part) <= width:
            lines[-1] += "_" + part
        else:
            if lines:
                lines[-1] += "_"
            lines.append(part)
    return "\n".join([*lines, f"({checkpoint_episodes:.0f} episodes)"])


def plot_replay_shares(results: dict[str, dict[str, float]], path: Path, title: str) -> None:
    """
    Bars of the share of replayed steps with the agent's influence and with movement by another cause, under uniform
    replay, the rank by the CAI episode score and the rank by summed displacement, one group per evaluated model.

    :param results: The ``models`` part of :func:`run`'s output.
    :param path: PNG to write.
    :param title: Figure title.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    orderings = (
        ("uniform", "influence_share", "moved_uninfluenced_share"),
        ("rank by CAI", "rank_replay_influence_share", "rank_replay_moved_uninfluenced_share"),
        ("rank by displacement", "motion_rank_replay_influence_share", "motion_rank_replay_moved_uninfluenced_share"),
    )
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), sharey=False)
    width = 0.8 / len(orderings)
    positions = np.arange(len(results))
    names = [tick_label(name, f["checkpoint_episodes"]) for name, f in results.items()]
    for ax, column, label in (
        (axes[0], 1, "replayed steps with the agent's influence"),
        (axes[1], 2, "replayed steps moved without influence"),
    ):
        for i, ordering in enumerate(orderings):
            values = [f[ordering[column]] for f in results.values()]
            bars = ax.bar(positions + (i - (len(orderings) - 1) / 2) * width, values, width, label=ordering[0])
            ax.bar_label(bars, fmt="%.2f", fontsize=7)
        ax.set_xticks(positions, names, fontsize=7)
        ax.set_ylabel("share")
        ax.set_ylim(0, 1.15 * ax.get_ylim()[1])
        ax.set_title(label, fontsize=9)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=len(orderings), fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def run(
    model_runs: list[Path],
    policy_runs: list[Path],
    episodes: int,
    random_episodes: int,
    noise_std: float,
    rise_threshold: float,
    seed: int,
) -> dict[str, Any]:
    """Collect the labelled episodes once and evaluate every model on them; returns the figures and the set-up."""
    config = load_yaml(model_runs[0] / CONFIG_FILE)
    env_id = config["env"]
    for run_dir in [*model_runs, *policy_runs]:
        other = load_yaml(run_dir / CONFIG_FILE)["env"]
        if other != env_id:
            raise ValueError(f"{run_dir} trained on {other!r}, not on {env_id!r} like {model_runs[0]}")
    ensure_env_registered(env_id)
    probe = gym.make(env_id)
    action_space = probe.action_space
    probe.close()
    assert isinstance(action_space, gym.spaces.Box)
    parts = []
    if episodes:
        if not policy_runs:
            raise ValueError("--episodes > 0 needs --policy-runs (the agents that act)")
        policies: list[common.Policy] = [load_policy(r, noise_std, seed + i) for i, r in enumerate(policy_runs)]
        parts.append(collect(env_id, policies, episodes, seed))
    if random_episodes:
        parts.append(collect(env_id, [common.random_policy(action_space, seed)], random_episodes, seed + 10_000))
    if not parts:
        raise ValueError("Nothing to evaluate: --episodes and --random-episodes are both 0")
    data = {key: np.concatenate([part[key] for part in parts]) for key in ("obs", "achieved_goal", "has_influence")}
    results = {}
    for run_dir in model_runs:
        results[run_dir.name] = evaluate(load_cai_model(run_dir), action_space, data, rise_threshold, seed=seed)
        results[run_dir.name]["checkpoint_episodes"] = float(checkpoint_episodes(run_dir))
    setup = {
        "env": env_id,
        "policy_runs": [str(r) for r in policy_runs],
        "policy_checkpoint_episodes": [checkpoint_episodes(r) for r in policy_runs],
        "episodes": episodes,
        "random_episodes": random_episodes,
        "noise_std": noise_std,
        "rise_threshold": rise_threshold,
        "seed": seed,
    }
    return {"setup": setup, "models": results}


def smoke() -> dict[str, Any]:
    """Train a tiny 1D-Slide CAI run (seconds) and evaluate its model on a few episodes of its own agent."""
    from sb3_cai.config import parse_overrides
    from sb3_cai.presets import make_config
    from sb3_cai.training import train

    overrides = [
        "episodes=20", "agent.warmup_episodes=5", "agent.gradient_steps=2", "agent.batch_size=64",
        "agent.net_arch=[32, 32]", "cai.hidden_sizes=[32, 32]", "cai.schedule=[[0, 30, 0.0]]", "cai.first_round=10",
        "cai.train_every=5", "cai.n_actions=8", "cai.model_batch_size=128", "eval.every_episodes=10", "progress_bar=false",
        "eval.n_episodes=2", "checkpoint.every_episodes=10",
    ]  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        config = make_config("cai-prio", "OneDSlide-v0", overrides=parse_overrides(overrides))
        run_dir = train(config, log_dir=tmp, verbose=0)
        return run([run_dir], [run_dir], episodes=4, random_episodes=4, noise_std=0.2, rise_threshold=0.5, seed=0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model-runs", type=Path, nargs="+", help="runs whose checkpointed CAI model is evaluated")
    parser.add_argument("--policy-runs", type=Path, nargs="*", default=[], help="runs whose agents collect the episodes")
    parser.add_argument("--episodes", type=int, default=200, help="episodes of the agents (alternating)")
    parser.add_argument("--random-episodes", type=int, default=100, help="episodes of uniform random actions")
    parser.add_argument("--noise", type=float, default=0.2, help="std of the Gaussian noise on the agents' actions")
    parser.add_argument("--rise-threshold", type=float, default=0.02, help="achieved-goal rise counted as lifted")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--json", type=Path, default=None, help="write the figures here")
    parser.add_argument("--plot", type=Path, default=None, help="write a PNG of the replay shares here")
    parser.add_argument("--from-json", type=Path, nargs="+", default=None,
                        help="evaluate nothing: print and plot the figures of earlier --json outputs (one env)")  # fmt: skip
    parser.add_argument("--smoke", action="store_true", help="tiny 1D-Slide run, seconds")
    args = parser.parse_args()
    th.set_num_threads(args.threads)
    if args.smoke:
        output = smoke()
    elif args.from_json:
        output = merge_outputs([json.loads(path.read_text()) for path in args.from_json])
    else:
        if not args.model_runs:
            parser.error("--model-runs is required (or --smoke, or --from-json)")
        model_runs = [r for r in args.model_runs if r.is_dir()]
        output = run(model_runs, [r for r in args.policy_runs if r.is_dir()], args.episodes, args.random_episodes,
                     args.noise, args.rise_threshold, args.seed)  # fmt: skip
    print(json.dumps(output["setup"]))
    print(format_table(output["models"]))
    print()
    print(format_motion_table(output["models"]))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(output, indent=1))
    if args.plot:
        plot_replay_shares(output["models"], args.plot, f"{output['setup']['env']}: what each ordering would replay")


if __name__ == "__main__":
    main()
