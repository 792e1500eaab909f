"""The presets' model-training schedule and bonus clip, checked directly against the paper's numbers.

Every number here is written out from the sources, not read from :mod:`sb3_cai.config`: the spec
(/work/shared/spec/cai-method.md §3, "Model training schedule" and "Exploration bonus") and the paper's Table S4
(cai-supplementary.md): "Initial (200 Episodes) 40 000 Batches, ≤ 5 200 Episodes 10 000 Batches, ≤ 10 200 Episodes
5 000 Batches, > 10 200 Episodes No Training", "Train Model Every 100 Episodes", "Batch Size 500", and for the
exploration bonus "Maximum Bonus 2" with λ = 0.2.
"""

from typing import Any

import pytest

from sb3_cai.components import bonus_wrapper_kwargs, training_callback_kwargs
from sb3_cai.presets import ENV_SETTINGS, PRESETS, make_config
from sb3_cai.schedule import CAITrainingSchedule

EXPECTED_PRESETS = {
    "her",
    "cai-prio",
    "cai-prio-fast",
    "cai-prio-es",
    "cai-bonus",
    "cai-active",
    "cai-prio-bonus",
    "cai-prio-active",
    "cai-all",
    "cai-all-es",
    "cai-all-es-pipe",
    "cai-intrinsic",
    "her-per",
    "her-ebp",
}
FETCH_ENVS = ["FetchPush-v4", "FetchPickAndPlace-v4", "FetchRotTable-v0", "FetchRotTableDense-v0"]
EXPECTED_ENVS = {"OneDSlide-v0", *FETCH_ENVS}
#: Envs registered by cai_envs, also named with the module prefix (``gym.make`` imports the package then).
PREFIXED = {"OneDSlide-v0": "cai_envs:OneDSlide-v0", "FetchRotTable-v0": "cai_envs:FetchRotTable-v0"}

#: ``[first_episode, n_minibatches, recent_fraction]``: spec §3's table (25 % of the mass on the newest 100 episodes
#: from episode 1200 on) in the rows of Table S4.
PAPER_SCHEDULE = [[0, 40_000, 0.0], [200, 10_000, 0.0], [1_200, 10_000, 0.25], [5_200, 5_000, 0.25]]
#: "> 10 200 Episodes: No Training" (spec: "≥ 10200 no training, no rescoring").
PAPER_SCHEDULE_END = 10_200
PAPER_MAX_SCORE = 2.0
PAPER_BONUS_SCALE = 0.2
#: 1D-Slide has no RL runs in the paper: its schedule is scaled to the env (docs/presets.md: 3,000 minibatches in the
#: first round, then 500 per round), the end is the paper's (never reached in its 3,000-episode budget).
ONE_D_SLIDE_SCHEDULE = [[0, 3_000, 0.0], [200, 500, 0.0], [1_200, 500, 0.25]]

#: (schedule rows, schedule_end, max_score) per env. The same for every preset: a preset switches CAI components on,
#: it does not change the schedule or the clip. That includes ``cai-intrinsic``, which is *not* the paper's
#: intrinsic-motivation run: Table S4 (b) gives that run "Maximum Bonus 10" and "≤ 5 200 Episodes 20 000 Batches";
#: the preset keeps the bonus experiment's clip and the general schedule.
EXPECTED: dict[str, tuple[list[list[Any]], int, float]] = {
    "OneDSlide-v0": (ONE_D_SLIDE_SCHEDULE, 10_200, 2.0),
    "FetchPush-v4": (PAPER_SCHEDULE, PAPER_SCHEDULE_END, PAPER_MAX_SCORE),
    "FetchPickAndPlace-v4": (PAPER_SCHEDULE, PAPER_SCHEDULE_END, PAPER_MAX_SCORE),
    "FetchRotTable-v0": (PAPER_SCHEDULE, PAPER_SCHEDULE_END, PAPER_MAX_SCORE),
    "FetchRotTableDense-v0": (PAPER_SCHEDULE, PAPER_SCHEDULE_END, PAPER_MAX_SCORE),
}


def test_every_preset_and_env_is_checked() -> None:
    assert set(PRESETS) == EXPECTED_PRESETS
    assert set(ENV_SETTINGS) == EXPECTED_ENVS == set(EXPECTED)


@pytest.mark.parametrize("env_id", sorted(EXPECTED_ENVS))
@pytest.mark.parametrize("preset", sorted(EXPECTED_PRESETS))
def test_schedule_end_max_score_and_schedule_rows(preset: str, env_id: str) -> None:
    rows, end, max_score = EXPECTED[env_id]
    for name in (env_id, PREFIXED.get(env_id, env_id)):
        config = make_config(preset, name)
        cai = config["cai"]
        assert [list(row) for row in cai["schedule"]] == rows
        assert cai["schedule_end"] == end
        assert cai["max_score"] == max_score and cai["bonus_scale"] == PAPER_BONUS_SCALE
        # "Train Model Every 100 Episodes", the first round after episode index 199, minibatches of 500, the newest 100.
        assert (cai["first_round"], cai["train_every"], cai["model_batch_size"], cai["recent_episodes"]) == (
            200,
            100,
            500,
            100,
        )
        # What the components are built with.
        schedule = training_callback_kwargs(config)["schedule"]
        assert schedule["phases"] == rows and schedule["end"] == end
        bonus = bonus_wrapper_kwargs(config)
        if cai["bonus"]:
            assert bonus is not None and bonus["max_score"] == max_score and bonus["bonus_scale"] == PAPER_BONUS_SCALE
        else:
            assert bonus is None


def paper_round(episode_index: int) -> tuple[int, float]:
    """Minibatches and recent share of the round after ``episode_index``, read off spec §3's table."""
    if episode_index < 200:
        return 40_000, 0.0
    if episode_index < 1_200:
        return 10_000, 0.0
    if episode_index < 5_200:
        return 10_000, 0.25
    if episode_index < 10_200:
        return 5_000, 0.25
    return 0, 0.0


@pytest.mark.parametrize("env_id", FETCH_ENVS)
@pytest.mark.parametrize("preset", ["cai-prio", "cai-all-es"])
def test_rounds_of_a_fetch_run_follow_the_paper(preset: str, env_id: str) -> None:
    """Every round of a full Fetch run (30,000 episodes covers all budgets) has the paper's size."""
    config = make_config(preset, env_id)
    schedule = CAITrainingSchedule.from_dict(training_callback_kwargs(config)["schedule"])
    rounds = schedule.round_episode_indices(30_000)
    assert rounds[:3] == [199, 299, 399] and len(rounds) == 299
    sizes = [(schedule.n_batches(i), schedule.recent_fraction(i)) for i in rounds]
    assert sizes == [paper_round(i) for i in rounds]
    assert sum(n for n, _ in sizes) == 40_000 + 10 * 10_000 + 40 * 10_000 + 50 * 5_000
