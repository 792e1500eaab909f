"""Tests of the exact influence labels: exact save/restore, no effect on the trajectory, brute-force agreement."""

import os
from collections.abc import Iterator

import gymnasium as gym
import gymnasium_robotics
import mujoco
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


def test_non_mujoco_env_is_refused_in_one_line() -> None:
    for env_id, lacking in [
        ("Pendulum-v1", "PendulumEnv has no MuJoCo model and data"),
        ("HalfCheetah-v5", "HalfCheetahEnv lacks n_substeps, _set_action, _mujoco_step, _step_callback, goal"),
        ("HandManipulateBlock-v1", "the action space of MujocoHandBlockEnv is Box(-1.0, 1.0, (20,), float32), not Fetch's"),
    ]:
        with pytest.raises(TypeError, match="needs a MuJoCo robot env of gymnasium-robotics with an object") as error:
            InfluenceLabelWrapper(gym.make(env_id))
        assert lacking in str(error.value) and "\n" not in str(error.value)


# ---------------------------------------------------------------------------------------------- the tolerance
# A FetchPush block pushed along +x by two probes that differ by eps in their x command ends ~0.032 * eps m apart (the
# push is linear in eps), so eps puts the probes' spread anywhere near the tolerance.


def _block_ahead(gap: float) -> gym.Env:
    """FetchPush with the gripper lowered to the block's height and at rest, and the block (at rest, not touching)
    put ``gap`` m ahead of the grip site along +x."""
    env = gym.make("FetchPush-v4")
    obs, _ = env.reset(seed=0)
    for _ in range(10):
        grip = obs["observation"][:3]
        down = np.array([grip[0], grip[1], obs["achieved_goal"][2]])
        obs, *_ = env.step(np.append(np.clip((down - grip) * 10, -1, 1), 0.0))
    for _ in range(5):
        obs, *_ = env.step(np.zeros(4))
    u = env.unwrapped
    joint = mujoco.mj_name2id(u.model, mujoco.mjtObj.mjOBJ_JOINT, "object0:joint")
    qpos, dof = u.model.jnt_qposadr[joint], u.model.jnt_dofadr[joint]
    u.data.qpos[qpos : qpos + 2] = obs["observation"][:2] + np.array([gap, 0.0])
    u.data.qvel[dof : dof + 6] = 0.0
    mujoco.mj_forward(u.model, u.data)
    return env


def _push_pair(eps: float) -> np.ndarray:
    return np.array([[1.0, 0.0, 0.0, 0.0], [1.0 - eps, 0.0, 0.0, 0.0]])


def _pair_with_spread(env: gym.Env, target: float) -> tuple[np.ndarray, float]:
    """Two push probes whose next object positions are ``target`` m apart (to about 0.1 %), and their spread."""
    eps = 1e-3
    for _ in range(3):  # secant steps on the (nearly linear) spread(eps)
        spread = probe_spread(counterfactual_object_positions(env, _push_pair(eps)))
        eps *= target / spread
    spread = probe_spread(counterfactual_object_positions(env, _push_pair(eps)))
    return _push_pair(eps), spread


@pytest.mark.parametrize("target, expected", [(1.2e-4, True), (0.8e-4, False)])
def test_default_tolerance_is_a_tenth_of_a_millimetre(target: float, expected: bool) -> None:
    """Pushes that move the block 1.2e-4 m and 0.8e-4 m apart are labelled positive and negative by default: the
    default tolerance lies between them (a tolerance 10 times larger or smaller gets one of them wrong)."""
    env = _block_ahead(gap=0.04)
    probes, spread = _pair_with_spread(env, target)
    assert spread == pytest.approx(target, rel=0.01)
    labelled = InfluenceLabelWrapper(env, probe_actions=probes)
    assert labelled.label() is expected
    _, *_, info = labelled.step(np.zeros(4))
    assert info["has_influence"] is expected and info["is_contact"] is False  # the zero action itself does not touch


def test_label_flips_exactly_at_the_tolerance() -> None:
    """Positive iff the probes' spread is strictly above the tolerance: the spread itself is negative, the next
    float below it positive."""
    env = _block_ahead(gap=0.04)
    probes, spread = _pair_with_spread(env, 1e-4)
    for early_exit in (True, False):
        at = InfluenceLabelWrapper(env, tolerance=spread, probe_actions=probes, early_exit=early_exit)
        assert at.label() is False
        assert at.last_probe_positions is not None and probe_spread(at.last_probe_positions) == spread
        below = InfluenceLabelWrapper(env, tolerance=float(np.nextafter(spread, 0.0)), probe_actions=probes)
        assert below.label() is True
    positions = counterfactual_object_positions(env, probes)
    assert not has_influence(positions, spread) and has_influence(positions, float(np.nextafter(spread, 0.0)))


def test_gentlest_touch_of_a_default_probe_is_above_the_tolerance() -> None:
    """Moving the block away until no default probe reaches it: the last gap at which one does still moves the block
    by 1e-4 to 1e-3 m, so the default tolerance labels every touch positive (a tolerance 10 times larger would not)."""
    touch, free = 0.04, 0.1
    spread_at: dict[float, float] = {}

    def spread(gap: float) -> float:
        if gap not in spread_at:
            spread_at[gap] = probe_spread(counterfactual_object_positions(_block_ahead(gap), default_probe_actions()))
        return spread_at[gap]

    assert spread(touch) > 0.0 and spread(free) == 0.0
    while free - touch > 1e-6:
        middle = 0.5 * (touch + free)
        if spread(middle) > 0.0:
            touch = middle
        else:
            free = middle
    assert 1e-4 < spread(touch) < 1e-3
    assert InfluenceLabelWrapper(_block_ahead(touch)).label() is True
    assert InfluenceLabelWrapper(_block_ahead(free)).label() is False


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
