"""The whole-run projection of benchmarks/bench_overhead.py against a hand computation."""

import pytest
from helpers import load_benchmark

from sb3_cai.schedule import CAITrainingSchedule


def test_projection_matches_a_hand_computation() -> None:
    bench = load_benchmark("bench_overhead")
    # Rounds at episodes 1, 3 and 5 (first_round 2, every 2), 10 minibatches each until 4, then 4; schedule ends at 6.
    schedule = CAITrainingSchedule(phases=[(0, 10, 0.0), (4, 4, 0.0)], first_round=2, train_every=2, end=6, batch_size=8)
    sizes = bench.Sizes(
        episodes=4,
        warmup_episodes=1,
        gradient_steps=3,
        agent_arch=(8,),
        model_arch=(8,),
        schedule=schedule,
        validation_every=10,
        validation_size=10,
        rescore_newest=2,
        full_rescore_every=4,
    )
    her = {"episodes": 4, "agent_update_seconds": 9.0, "agent_updates": 9, "other_seconds": 8.0}  # 1 s/update, 2 s/episode
    cai = {
        "episodes": 4,
        "agent_update_seconds": 9.0,
        "agent_updates": 9,
        "other_seconds": 12.0,  # 3 s/episode
        "model_train_seconds": 10.0,
        "model_minibatches": 20,  # 0.5 s per minibatch
        "rescore_seconds": 1.0,
        "rescored_transitions": 100,  # 0.01 s per transition
    }
    fast = {**cai, "model_minibatches": 10, "model_train_seconds": 5.0}  # early stopping ran half of the 20 scheduled
    out = bench.project_full_budget({"her": her, "cai": cai, "cai-fast": fast}, sizes, budget=8, episode_steps=5)

    agent = 1.0 * (8 - 1) * 3  # (budget - warm-up) x gradient steps x 1 s
    assert out["her"]["total_s"] == pytest.approx(2.0 * 8 + agent)
    rounds = [1, 3, 5]  # round 7 is past the end
    batches = 10 + 10 + 4
    stored = [min((i + 1) * 5, 500_000) for i in rounds]  # 10, 20, 30 transitions
    expected_cai = 3.0 * 8 + agent + 0.5 * batches + 0.01 * sum(stored)
    assert out["cai"]["total_s"] == pytest.approx(expected_cai)
    assert out["cai"]["ratio"] == pytest.approx(expected_cai / (2.0 * 8 + agent))
    # cai-fast: half the minibatches; newest 2 episodes (10 transitions) between full rescores every 4 episodes.
    fast_stored = [10, 20, 10]  # episode 1: newest only; episode 3 (4 since the last full): full; episode 5: newest
    expected_fast = 3.0 * 8 + agent + 0.5 * 0.5 * batches + 0.01 * sum(fast_stored)
    assert out["cai-fast"]["total_s"] == pytest.approx(expected_fast)


def test_arms_are_put_on_the_baseline_clock() -> None:
    """An arm whose agent updates ran twice as slow (a slower host) has its other unit costs halved."""
    bench = load_benchmark("bench_overhead")
    her = {"episodes": 4, "agent_update_seconds": 9.0, "agent_updates": 9, "other_seconds": 8.0}
    slow = {
        "episodes": 4,
        "agent_update_seconds": 18.0,
        "agent_updates": 9,
        "other_seconds": 16.0,
        "model_train_seconds": 20.0,
        "model_minibatches": 20,
        "rescore_seconds": 2.0,
        "rescored_transitions": 100,
    }
    assert bench.host_speed_factors({"her": her, "cai": slow}) == {"her": 1.0, "cai": 2.0}
    schedule = CAITrainingSchedule(phases=[(0, 10, 0.0)], first_round=2, train_every=2, end=4, batch_size=8)
    sizes = bench.Sizes(4, 1, 3, (8,), (8,), schedule, 10, 10, 2, 4)
    out = bench.project_full_budget({"her": her, "cai": slow}, sizes, budget=4, episode_steps=5)
    agent = 1.0 * (4 - 1) * 3
    # On her's clock: 2 s per episode, 0.5 s per minibatch, 0.01 s per transition; rounds at episodes 1 and 3.
    assert out["cai"]["total_s"] == pytest.approx(2.0 * 4 + agent + 0.5 * 20 + 0.01 * (10 + 20))
