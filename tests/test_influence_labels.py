"""Tests of the exact influence labels: exact save/restore, no effect on the trajectory, brute-force agreement."""

import os
from collections.abc import Iterator

import gymnasium as gym
import gymnasium_robotics
import numpy as np
import pytest
from cai_envs.influence_labels import (
    DEFAULT_TOLERANCE,
    InfluenceLabelWrapper,
    counterfactual_object_positions,
    default_probe_actions,
    has_influence,
    probe_spread,
    restore,
    snapshot,
)
from helpers import run_benchmark_smoke

gym.register_envs(gymnasium_robotics)

ENV_IDS = ["FetchPickAndPlace-v4", "FetchPush-v4", "cai_envs:FetchRotTable-v0"]


def _approach_action(obs: dict[str, np.ndarray], rng: np.random.Generator) -> np.ndarray:
    """A noisy scripted approach to the object (so that contacts and positives occur)."""
    obj, grip = obs["achieved_goal"], obs["observation"][:3]
    target = obj + rng.normal(0.0, 0.03, 3)
    a = np.zeros(4)
    a[:3] = np.clip((target - grip) * rng.uniform(5, 20), -1, 1) + rng.normal(0, 0.3, 3)
    a[3] = rng.uniform(-1, 1)
    return np.clip(a, -1, 1)


def _visit_states(env: gym.Env, n_states: int, seed: int, episode_len: int = 50) -> Iterator[dict[str, np.ndarray]]:
    """Yield (with the env in that state) states of alternating scripted-approach and random episodes."""
    rng = np.random.default_rng(seed)
    episode, visited = 0, 0
    while True:
        obs, _ = env.reset(seed=seed * 1000 + episode)
        scripted = episode % 2 == 0
        episode += 1
        for _ in range(episode_len):
            yield obs
            visited += 1
            if visited >= n_states:
                return
            action = _approach_action(obs, rng) if scripted else rng.uniform(-1, 1, 4)
            obs, *_ = env.step(action)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_wrapper_does_not_change_trajectory(env_id: str) -> None:
    plain, labelled = gym.make(env_id), InfluenceLabelWrapper(gym.make(env_id))
    rng = np.random.default_rng(0)
    positives = contacts = 0
    for episode in range(2):
        oa, _ = plain.reset(seed=episode)
        ob, _ = labelled.reset(seed=episode)
        for _ in range(50):
            action = rng.uniform(-1, 1, 4) if episode == 0 else _approach_action(oa, rng)
            rng_before = labelled.unwrapped.np_random.bit_generator.state
            oa, ra, ta, tra, _ = plain.step(action)
            ob, rb, tb, trb, info = labelled.step(action)
            assert labelled.unwrapped.np_random.bit_generator.state == rng_before
            for key in oa:
                np.testing.assert_array_equal(oa[key], ob[key])
            assert (ra, ta, tra) == (rb, tb, trb)
            positives += info["has_influence"]
            contacts += info["is_contact"]
    # Goals of the next reset are the same too (np_random untouched by the probes).
    np.testing.assert_array_equal(plain.reset()[0]["desired_goal"], labelled.reset()[0]["desired_goal"])
    print(f"{env_id}: {positives} positives, {contacts} contacts in 100 steps")
    assert positives > 0 and contacts > 0


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_snapshot_restore_is_exact(env_id: str) -> None:
    env = gym.make(env_id)
    env.reset(seed=5)
    rng = np.random.default_rng(1)
    for _ in range(13):
        env.step(rng.uniform(-1, 1, 4))
    snap = snapshot(env)
    actions = rng.uniform(-1, 1, (20, 4))
    first = [env.step(a)[0] for a in actions] + [env.reset()[0]]
    restore(env, snap)
    second = [env.step(a)[0] for a in actions] + [env.reset()[0]]
    for x, y in zip(first, second, strict=True):
        for key in x:
            np.testing.assert_array_equal(x[key], y[key])
    # The pure counterfactual leaves the state unchanged.
    restore(env, snap)
    before = snapshot(env)
    positions = counterfactual_object_positions(env, default_probe_actions())
    assert positions.shape == (len(default_probe_actions()), 3)
    after = snapshot(env)
    assert before.rng_state == after.rng_state and before.python_state == after.python_state
    for name in ("qpos", "qvel", "act", "ctrl", "mocap_pos", "mocap_quat", "qacc_warmstart", "xpos", "time"):
        np.testing.assert_array_equal(getattr(before.data, name), getattr(after.data, name))


def _brute_force_check(env_id: str, n_states: int, n_random: int = 64, episode_len: int = 50) -> dict[str, float]:
    """Compare the wrapper's labels with a brute force over uniform random actions on visited states."""
    env = InfluenceLabelWrapper(gym.make(env_id))
    exact = InfluenceLabelWrapper(gym.make(env_id), screen_distance=None, early_exit=False, probe_cutoff=False)
    rng = np.random.default_rng(123)
    stats = {"states": 0, "brute_pos": 0, "probe_pos": 0, "miss": 0, "extra": 0, "screened": 0, "max_screened_spread": 0.0}
    for _ in _visit_states(env, n_states, seed=7, episode_len=episode_len):
        label = env.label()
        screened = env.last_probe_positions is None
        snap = snapshot(env, include_rng=False)
        restore(exact, snap)  # same model: run the full probe set from the identical state
        full = exact.label()
        assert label == full, "the contact screen, the probe cut-off or the early exit changed a label"
        brute = counterfactual_object_positions(env, rng.uniform(-1, 1, (n_random, 4)))
        brute_pos = has_influence(brute, DEFAULT_TOLERANCE)
        if screened:
            stats["screened"] += 1
            stats["max_screened_spread"] = max(stats["max_screened_spread"], probe_spread(brute))
        stats["states"] += 1
        stats["brute_pos"] += brute_pos
        stats["probe_pos"] += label
        stats["miss"] += brute_pos and not label
        stats["extra"] += label and not brute_pos
    stats["miss_rate"] = stats["miss"] / max(stats["brute_pos"], 1)
    print(f"{env_id}: {stats}")
    return stats


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_labels_agree_with_brute_force_fast(env_id: str) -> None:
    stats = _brute_force_check(env_id, n_states=40, n_random=32, episode_len=20)
    assert stats["brute_pos"] > 0
    assert stats["max_screened_spread"] == 0.0  # screened states: no random action moves the object at all
    assert stats["miss_rate"] <= 0.05


@pytest.mark.slow
@pytest.mark.parametrize("env_id", ENV_IDS)
def test_labels_agree_with_brute_force(env_id: str) -> None:
    stats = _brute_force_check(env_id, n_states=300)
    assert stats["brute_pos"] >= 30
    assert stats["max_screened_spread"] == 0.0
    assert stats["miss_rate"] <= 0.02


def test_rot_table_motion_is_not_influence() -> None:
    env = InfluenceLabelWrapper(gym.make("cai_envs:FetchRotTable-v0"))
    obs, _ = env.reset(seed=0)
    start = obs["achieved_goal"].copy()
    labels = []
    for _ in range(20):
        obs, *_, info = env.step(np.array([0.0, 0.0, 1.0, 0.0]))  # move up, away from the block
        labels.append(info["has_influence"])
    assert np.linalg.norm(obs["achieved_goal"] - start) > 0.05  # the table carried the block
    assert not any(labels)


def test_contact_and_influence_during_grasp() -> None:
    env = InfluenceLabelWrapper(gym.make("FetchPickAndPlace-v4"))
    obs, _ = env.reset(seed=0)
    infos = []
    for t in range(40):
        obj, grip = obs["achieved_goal"], obs["observation"][:3]
        target = obj + np.array([0, 0, 0.05]) if t < 12 else (obj if t < 20 else grip + np.array([0, 0, 0.05]))
        a = np.append(np.clip((target - grip) * 10, -1, 1), 1.0 if t < 18 else -1.0)
        obs, *_, info = env.step(a)
        infos.append(info)
    assert not infos[0]["has_influence"] and not infos[0]["is_contact"]
    assert any(i["is_contact"] for i in infos)
    # Holding the lifted block: every action moves it, so the label is positive.
    assert all(i["has_influence"] for i in infos[-5:])
    assert obs["achieved_goal"][2] > 0.45


def test_random_policy_positive_rate() -> None:
    """Positive rate of a random-policy FetchPickAndPlace dataset (paper: ~3.3 %); the slow test uses 200 episodes."""
    rate = _random_policy_rate(n_episodes=8)
    assert 0.0 <= rate < 0.15


@pytest.mark.slow
def test_random_policy_positive_rate_large() -> None:
    rate = _random_policy_rate(n_episodes=200)
    assert 0.005 < rate < 0.10


def _random_policy_rate(n_episodes: int) -> float:
    env = InfluenceLabelWrapper(gym.make("FetchPickAndPlace-v4"))
    env.action_space.seed(0)
    labels, contacts = [], []
    for episode in range(n_episodes):
        env.reset(seed=episode)
        for _ in range(50):
            *_, info = env.step(env.action_space.sample())
            labels.append(info["has_influence"])
            contacts.append(info["is_contact"])
    rate = float(np.mean(labels))
    contact_rate = float(np.mean(contacts))
    print(f"random-policy FetchPickAndPlace: {len(labels)} steps, positive rate {rate:.4f}, contact rate {contact_rate:.4f}")
    return rate


def test_probe_set_and_validation() -> None:
    probes = default_probe_actions()
    assert probes.shape == (23, 4)
    assert np.array_equal(probes[0], np.zeros(4))
    for axis in range(4):
        for sign in (1.0, -1.0):
            assert any(p[axis] == sign for p in probes)
    with pytest.raises(ValueError):
        InfluenceLabelWrapper(gym.make("FetchPush-v4"), probe_actions=np.zeros((1, 4)))
    with pytest.raises(ValueError):
        InfluenceLabelWrapper(gym.make("FetchReach-v4"))


def test_blocked_gripper_probes_are_deduplicated_exactly() -> None:
    """FetchPush ignores the gripper command: probes that differ only in it end bit-identically, so 15 distinct
    probes (zero first) give the labels of all 23."""
    env = InfluenceLabelWrapper(gym.make("FetchPush-v4"))
    probes = env.probe_actions
    assert probes.shape == (15, 4) and np.array_equal(probes[0], np.zeros(4))
    assert np.all(probes[:, 3] == 0) and len(np.unique(probes, axis=0)) == 15
    full = default_probe_actions()
    assert {tuple(p[:3]) for p in full} == {tuple(p[:3]) for p in probes}
    checked = 0
    for _ in _visit_states(env, 30, seed=5, episode_len=15):
        gripper_variants = full.copy()
        gripper_variants[:, 3] = 0.0
        np.testing.assert_array_equal(
            counterfactual_object_positions(env, full), counterfactual_object_positions(env, gripper_variants)
        )
        checked += 1
    assert checked == 30
    pick = InfluenceLabelWrapper(gym.make("FetchPickAndPlace-v4"))  # a working gripper keeps all 23
    assert pick.probe_actions.shape == (23, 4)


def test_probe_cutoff_counts_fewer_substeps_for_the_same_labels() -> None:
    """The cut-off saves simulated substeps (the labels are checked against the uncut full probe set above)."""
    cut = InfluenceLabelWrapper(gym.make("FetchPickAndPlace-v4"))
    uncut = InfluenceLabelWrapper(gym.make("FetchPickAndPlace-v4"), probe_cutoff=False)
    rng = np.random.default_rng(3)
    for episode in range(2):
        cut.reset(seed=episode)
        uncut.reset(seed=episode)
        for _ in range(40):
            action = rng.uniform(-1, 1, 4)
            assert cut.step(action)[-1]["has_influence"] == uncut.step(action)[-1]["has_influence"]
    assert uncut.n_probe_substeps == 20 * uncut.n_probe_steps  # every probe runs its 20 substeps
    assert cut.n_probe_substeps < 0.8 * uncut.n_probe_substeps


def test_benchmark_smoke() -> None:
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    out = run_benchmark_smoke("bench_labels.py", env=env)
    assert "ms per labelled step" in out.stdout
