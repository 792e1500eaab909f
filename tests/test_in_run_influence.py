"""benchmarks/in_run_influence.py: the figures against brute force on a model with a known influence, and the smoke run."""

import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from helpers import load_benchmark
from scipy import stats
from sklearn.metrics import average_precision_score, roc_auc_score
from torch import nn

script = load_benchmark("in_run_influence")


class GainModel(nn.Module):
    """mean = obs[0] · action (the action's influence grows with the first observation dimension), var = 1."""

    obs_dim, action_dim = 2, 1

    def forward(self, obs: th.Tensor, action: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        mean = obs[:, :1] * action
        return mean, th.ones_like(mean)


def synthetic_episodes(rng: np.random.Generator, n_episodes: int = 40, n_steps: int = 6) -> dict[str, np.ndarray]:
    gain = rng.uniform(0, 1, (n_episodes, n_steps + 1))
    obs = np.stack([gain, rng.normal(size=gain.shape)], axis=-1).astype(np.float32)
    goals = np.zeros((n_episodes, n_steps + 1, 3), dtype=np.float32)
    rise = rng.uniform(0, 0.04, n_episodes)
    goals[:, 1:, 2] = rise[:, None] * np.linspace(0, 1, n_steps)[None]  # height rises to `rise` at the last step
    goals[:, 1:, 0] = np.cumsum(rng.random((n_episodes, n_steps)) < 0.3, axis=1) * 0.01  # moves 1 cm in ~30 % of steps
    return {"obs": obs, "achieved_goal": goals, "has_influence": gain[:, :-1] > 0.6}


def test_figures_against_brute_force() -> None:
    rng = np.random.default_rng(0)
    data = synthetic_episodes(rng)
    box = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
    figures = script.evaluate(GainModel(), box, data, rise_threshold=0.02, n_actions=16, seed=3)
    labels = data["has_influence"]
    gain = data["obs"][:, :-1, 0]
    # CAI grows with |gain| (the spread of the K predicted means) but is estimated from K random actions per state,
    # so recompute the scores the way the script does: same scorer, same seed.
    scorer = script.CAIScorer(GainModel(), box, n_actions=16, seed=3)
    scores = scorer(data["obs"][:, :-1].reshape(-1, 2)).reshape(gain.shape)
    assert stats.spearmanr(scores.ravel(), gain.ravel()).statistic > 0.9
    assert figures["step_roc_auc"] == pytest.approx(roc_auc_score(labels.ravel(), scores.ravel()))
    assert figures["step_average_precision"] == pytest.approx(average_precision_score(labels.ravel(), scores.ravel()))
    assert figures["step_roc_auc"] > 0.9
    assert figures["influence_share"] == pytest.approx(labels.mean())
    episode = scores.sum(axis=1)
    risen = data["achieved_goal"][:, -1, 2] >= 0.02
    moved = np.linalg.norm(np.diff(data["achieved_goal"], axis=1), axis=-1) >= 1e-3
    assert figures["risen_episode_share"] == pytest.approx(risen.mean())
    assert figures["episode_roc_auc_risen"] == pytest.approx(roc_auc_score(risen, episode))
    assert figures["episode_spearman_influence_steps"] == pytest.approx(stats.spearmanr(episode, labels.sum(1)).statistic)
    assert figures["episode_spearman_moved_steps"] == pytest.approx(stats.spearmanr(episode, moved.sum(1)).statistic)
    top = np.argsort(-episode)[:4]  # 10 % of 40 episodes
    assert figures["top_decile_risen_share"] == pytest.approx(risen[top].mean())
    assert figures["top_decile_influence_steps"] == pytest.approx(labels[top].sum(1).mean())
    assert figures["mean_moved_steps"] == pytest.approx(moved.sum(1).mean())
    unmoved_influence = labels & ~moved
    assert figures["mean_unmoved_influence_steps"] == pytest.approx(unmoved_influence.sum(1).mean())
    assert figures["top_decile_unmoved_influence_steps"] == pytest.approx(unmoved_influence[top].sum(1).mean())
    other_cause = moved & ~labels  # moved although the agent could not have moved it
    assert 0 < other_cause.sum() < moved.sum()
    assert figures["moved_share"] == pytest.approx(moved.mean())
    assert figures["moved_uninfluenced_share"] == pytest.approx(other_cause.mean())
    assert figures["moved_step_roc_auc"] == pytest.approx(roc_auc_score(labels[moved], scores[moved]))
    assert figures["moved_step_average_precision"] == pytest.approx(average_precision_score(labels[moved], scores[moved]))
    assert figures["episode_spearman_moved_uninfluenced_steps"] == pytest.approx(
        stats.spearmanr(episode, other_cause.sum(1)).statistic
    )
    assert figures["mean_moved_uninfluenced_steps"] == pytest.approx(other_cause.sum(1).mean())
    assert figures["top_decile_moved_uninfluenced_steps"] == pytest.approx(other_cause[top].sum(1).mean())
    mass = 1.0 / stats.rankdata(-episode)  # p ∝ 1/rank (no ties among continuous scores)
    mass /= mass.sum()
    assert figures["rank_replay_influence_share"] == pytest.approx((mass[:, None] * labels).sum() / labels.shape[1])
    assert figures["rank_replay_moved_uninfluenced_share"] == pytest.approx(
        (mass[:, None] * other_cause).sum() / labels.shape[1]
    )
    displacement = np.linalg.norm(np.diff(data["achieved_goal"], axis=1), axis=-1).sum(1)
    motion_mass = 1.0 / stats.rankdata(-displacement, method="average")
    motion_mass /= motion_mass.sum()
    assert figures["motion_rank_replay_influence_share"] == pytest.approx((motion_mass @ labels).sum() / labels.shape[1])
    assert figures["motion_rank_replay_moved_uninfluenced_share"] == pytest.approx(
        (motion_mass @ other_cause).sum() / labels.shape[1]
    )
    # The ranking favours the episodes with influence: their replay share exceeds the uniform one.
    assert figures["rank_replay_influence_share"] > labels.mean() + 0.05
    # Movement here is independent of the gain, so the scores separate influence within the moved steps as well.
    assert figures["moved_step_roc_auc"] > 0.9


def test_run_rejects_missing_policies_and_mixed_envs(tmp_path: Path) -> None:
    for name, env in (("a", "OneDSlide-v0"), ("b", "FetchPush-v4")):
        (tmp_path / name).mkdir()
        (tmp_path / name / "config.yaml").write_text(f"env: {env}\n")
    with pytest.raises(ValueError, match="trained on 'FetchPush-v4', not on 'OneDSlide-v0'"):
        script.run([tmp_path / "a", tmp_path / "b"], [], 0, 1, 0.2, 0.02, 0)
    with pytest.raises(ValueError, match="needs --policy-runs"):
        script.run([tmp_path / "a"], [], 2, 0, 0.2, 0.02, 0)
    with pytest.raises(FileNotFoundError, match="not a checkpointed CAI run"):
        script.load_cai_model(tmp_path / "a")


def test_smoke_trains_a_run_and_writes_json(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: Any) -> None:
    out = tmp_path / "out.json"
    png = tmp_path / "shares.png"
    monkeypatch.setattr(sys, "argv", ["in_run_influence.py", "--smoke", "--json", str(out), "--plot", str(png)])
    script.main()
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    written = json.loads(out.read_text())
    (figures,) = written["models"].values()
    assert figures["n_episodes"] == 8 and figures["n_steps"] == 8 * 30  # 1D-Slide: 30 steps per episode
    assert 0 <= figures["step_roc_auc"] <= 1 and 0 < figures["influence_share"] < 1
    assert figures["checkpoint_episodes"] == 20
    printed = capsys.readouterr().out
    assert printed.count("| OneDSlide-v0_cai-prio_s0 (20 episodes) |") == 2  # the influence and the motion table
    assert 0 <= figures["moved_uninfluenced_share"] <= figures["moved_share"] <= 1


def test_from_json_merges_checkpoints_of_one_run_and_rejects_mixed_envs(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: Any
) -> None:
    rng = np.random.default_rng(1)
    box = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
    paths = []
    for episodes in (500, 1000):
        figures = script.evaluate(GainModel(), box, synthetic_episodes(rng), rise_threshold=0.02, n_actions=8, seed=0)
        figures["checkpoint_episodes"] = float(episodes)
        paths.append(tmp_path / f"at{episodes}.json")
        paths[-1].write_text(json.dumps({"setup": {"env": "OneDSlide-v0"}, "models": {"run_s0": figures}}))
    png = tmp_path / "merged.png"
    monkeypatch.setattr(sys, "argv", ["in_run_influence.py", "--from-json", *map(str, paths), "--plot", str(png)])
    script.main()
    printed = capsys.readouterr().out
    assert "| run_s0 (500 episodes) |" in printed and "| run_s0 @ 1000 (1000 episodes) |" in printed
    assert png.read_bytes()[:4] == b"\x89PNG"
    other = json.loads(paths[0].read_text())
    other["setup"]["env"] = "FetchPush-v4"
    with pytest.raises(ValueError, match="one env"):
        script.merge_outputs([json.loads(paths[1].read_text()), other])
    old = json.loads(paths[0].read_text())
    del old["models"]["run_s0"]["rank_replay_influence_share"]
    with pytest.raises(ValueError, match=r"run_s0 lacks \['rank_replay_influence_share'\].*evaluate it again"):
        script.merge_outputs([old])
    with pytest.raises(ValueError, match="occurs twice"):
        script.merge_outputs([json.loads(paths[0].read_text())] * 3)


def test_tick_label_drops_the_checkpoint_suffix_and_breaks_at_underscores() -> None:
    label = script.tick_label("FetchRotTable-v0_cai-prio-fast_s1 @ 3000", 3000.0)
    assert label == "FetchRotTable-v0_\ncai-prio-fast_s1\n(3000 episodes)"
    # the lines put back together give the run name exactly
    assert "".join(label.split("\n")[:-1]) == "FetchRotTable-v0_cai-prio-fast_s1"
    assert script.tick_label("short_name", 1500.0) == "short_name\n(1500 episodes)"
    # a name without underscores stays whole, however long
    assert script.tick_label("a" * 30, 10.0) == "a" * 30 + "\n(10 episodes)"
