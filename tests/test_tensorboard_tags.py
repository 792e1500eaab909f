"""The TensorBoard tags of a short ``sb3-cai train`` run (read back from the event files) and their values.

Every tag asserted here is documented in ``docs/tensorboard.md``; the last test checks that the page lists them.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest
from helpers import TINY_RUN_OVERRIDES
from stable_baselines3.common.save_util import load_from_pkl
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from sb3_cai import cli
from sb3_cai.replay_diagnostics import action_saturation

REPO = Path(__file__).resolve().parents[1]
ENV = "OneDSlide-v0"

#: CAI rounds at episodes 10, 15 and 20; evaluation (3 episodes) at 10 and 20.
TINY = [*TINY_RUN_OVERRIDES, "eval.n_episodes=3"]

SB3_TAGS = {
    "rollout/ep_rew_mean",
    "rollout/ep_len_mean",
    "rollout/success_rate",
    "train/actor_loss",
    "train/critic_loss",
    "train/learning_rate",
    "time/fps",
}
EVAL_TAGS = {
    "eval/success_rate",
    "eval/mean_reward",
    "eval/train_episodes",
    "rollout/action_bound_share",
    "rollout/mean_abs_action",
}
EXPLORATION_TAGS = {"cai/active_action_share", "cai/random_action_share"}
ROUND_TAGS = {
    "cai/model_nll",
    "cai/model_mse",
    "cai/n_batches",
    "cai/round",
    "cai/episodes",
    "cai/train_seconds",
    "cai/rescore_seconds",
    "cai/n_rescored",
    "cai/score_mean",
    "cai/score_std",
    "cai/score_p50",
    "cai/score_p90",
    "cai/score_p99",
    "cai/score_max",
    "cai/episode_score_mean",
    "cai/top1pct_priority_mass",
    "cai/top10_priority_mass",
    "cai/n_episodes",
    "cai/n_scored_episodes",
    "cai/n_scored_transitions",
    "cai/roc_auc",
    "cai/average_precision",
    "cai/goal_moved_share",
    "cai/replay_goal_moved_share",
    "cai/replay_mean_age",
}
OPTIONAL_ROUND_TAGS = {"cai/replay_goal_moved_enrichment"}  # logged once the achieved goal has moved at all
RUNNER_TAGS = {"time/checkpoint_s"}
HISTOGRAMS = {"cai/score_hist", "cai/priority_hist"}


def _train(log_dir: Path, preset: str, episodes: int) -> EventAccumulator:
    argv = ["train", "--preset", preset, "--env", ENV, "--episodes", str(episodes), "--log-dir", str(log_dir)]
    argv += ["--no-progress-bar", "--run-name", preset]
    for item in TINY:
        argv += ["--set", item]
    assert cli.main(argv) == 0
    accumulator = EventAccumulator(str(log_dir / preset / "tb" / "run_1"), size_guidance={"scalars": 0, "histograms": 0})
    accumulator.Reload()
    return accumulator


@pytest.fixture(scope="module")
def cai_all_events(tmp_path_factory: pytest.TempPathFactory) -> EventAccumulator:
    return _train(tmp_path_factory.mktemp("tb"), "cai-all", 20)


def values(events: EventAccumulator, tag: str) -> np.ndarray:
    return np.array([event.value for event in events.Scalars(tag)], dtype=np.float64)


def test_cai_all_run_has_every_tag(cai_all_events: EventAccumulator) -> None:
    scalars = set(cai_all_events.Tags()["scalars"])
    expected = SB3_TAGS | EVAL_TAGS | EXPLORATION_TAGS | ROUND_TAGS | RUNNER_TAGS
    assert expected <= scalars, sorted(expected - scalars)
    allowed = ROUND_TAGS | OPTIONAL_ROUND_TAGS | EXPLORATION_TAGS
    assert {tag for tag in scalars if tag.startswith("cai/")} <= allowed  # nothing undocumented
    assert set(cai_all_events.Tags()["histograms"]) == HISTOGRAMS


def test_values_are_sane(cai_all_events: EventAccumulator) -> None:
    for tag in cai_all_events.Tags()["scalars"]:
        assert np.isfinite(values(cai_all_events, tag)).all(), tag
    for tag in ("rollout/success_rate", "eval/success_rate", "cai/active_action_share", "cai/random_action_share"):
        assert ((values(cai_all_events, tag) >= 0) & (values(cai_all_events, tag) <= 1)).all(), tag
    shares = ("cai/top1pct_priority_mass", "cai/top10_priority_mass", "cai/goal_moved_share", "cai/replay_goal_moved_share")
    for tag in ("cai/roc_auc", "cai/average_precision", *shares):
        assert ((values(cai_all_events, tag) >= 0) & (values(cai_all_events, tag) <= 1)).all(), tag
    for tag in ("cai/train_seconds", "cai/rescore_seconds", "cai/score_mean", "cai/score_p50", "time/checkpoint_s"):
        assert (values(cai_all_events, tag) >= 0).all(), tag
    p50, p90, p99, top = (values(cai_all_events, f"cai/score_{name}") for name in ("p50", "p90", "p99", "max"))
    assert (p50 <= p90).all() and (p90 <= p99).all() and (p99 <= top).all()
    assert (values(cai_all_events, "rollout/ep_len_mean") == 30).all()
    assert (values(cai_all_events, "rollout/ep_rew_mean") <= 0).all()  # extrinsic returns: the bonus is not in them
    # cai-all: random ε is 0; active actions start with the first round (about ε = 0.3 of the steps after it).
    assert (values(cai_all_events, "cai/random_action_share") == 0).all()
    assert values(cai_all_events, "cai/active_action_share").max() > 0.1


def test_round_tags_come_once_per_round(cai_all_events: EventAccumulator) -> None:
    rounds = cai_all_events.Scalars("cai/round")
    assert [event.value for event in rounds] == [1.0, 2.0, 3.0]  # the last round is written too (final dump)
    assert [event.value for event in cai_all_events.Scalars("cai/episodes")] == [10.0, 15.0, 20.0]
    assert (values(cai_all_events, "cai/n_batches") == 30).all()
    assert [event.step for event in cai_all_events.Scalars("cai/model_nll")] == [event.step for event in rounds]
    assert [event.step for event in cai_all_events.Scalars("eval/success_rate")] == [300, 600]
    assert values(cai_all_events, "cai/n_rescored").tolist() == [300.0, 450.0, 600.0]
    for tag in HISTOGRAMS:
        histograms = cai_all_events.Histograms(tag)
        assert len(histograms) == 3, tag
        assert all(math.isfinite(event.histogram_value.sum) and event.histogram_value.num > 0 for event in histograms)
    # The score histogram holds every stored transition; the priority histogram one entry per episode, summing to 1.
    assert [event.histogram_value.num for event in cai_all_events.Histograms("cai/score_hist")] == [300, 450, 600]
    priorities = cai_all_events.Histograms("cai/priority_hist")
    assert [event.histogram_value.num for event in priorities] == [10, 15, 20]
    assert all(abs(event.histogram_value.sum - 1.0) < 1e-4 for event in priorities)


def test_her_run_logs_no_model_tags(tmp_path: Path) -> None:
    events = _train(tmp_path, "her", 20)
    scalars = set(events.Tags()["scalars"])
    assert {tag for tag in scalars if tag.startswith("cai/")} == EXPLORATION_TAGS  # random ε only
    assert events.Tags()["histograms"] == []
    assert (values(events, "cai/active_action_share") == 0).all()
    random_share = values(events, "cai/random_action_share")
    assert 0.1 < random_share.mean() < 0.5  # random ε 0.3 after warm-up
    # The last evaluation runs in the callback of episode 20's final step, before SB3 stores that step: its action
    # figures are those of the 10 newest finished episodes then, episodes 10-19 (rows 270-569 of the one-env buffer).
    buffer = load_from_pkl(tmp_path / "her" / "checkpoint" / "replay_buffer.pkl")
    executed = np.abs(buffer.actions[9 * 30 : 19 * 30, 0].astype(np.float64))
    assert values(events, "rollout/action_bound_share")[-1] == pytest.approx(np.mean(executed >= 1 - 1e-3))
    assert values(events, "rollout/mean_abs_action")[-1] == pytest.approx(executed.mean())
    saturation = action_saturation(buffer, newest_episodes=10)
    assert 0 < saturation.mean_abs_action <= 1 and saturation.n_transitions == 10 * 30


def test_every_tag_is_documented() -> None:
    page = (REPO / "docs" / "tensorboard.md").read_text()
    documented = set(re.findall(r"`((?:rollout|train|eval|time|cai)/[a-z0-9_]+)`", page))
    expected = SB3_TAGS | EVAL_TAGS | EXPLORATION_TAGS | ROUND_TAGS | OPTIONAL_ROUND_TAGS | RUNNER_TAGS | HISTOGRAMS
    assert expected <= documented, sorted(expected - documented)
