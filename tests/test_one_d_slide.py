"""Tests of 1D-Slide (``OneDSlide-v0``): goal-env interface, reference dynamics, exact influence labels, rendering."""

import pickle
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from cai_envs.one_d_slide import (
    CONTACT_DISTANCE,
    DT,
    FRICTION,
    GRAVITY,
    MAX_AGENT_SPEED,
    WALL_X,
    OneDSlideEnv,
    has_influence,
    has_influence_batch,
    simulate,
    simulate_batch,
)
from gymnasium.utils.env_checker import check_env

# A copy of the reference implementation's transitions (see tests/data/README.md), kept in the repository so that
# the reproduction test always runs.
REFERENCE_DATA = Path(__file__).resolve().parent / "data" / "onedslide_reference_transitions.npz"

ENV_ID = "cai_envs:OneDSlide-v0"


def _reference() -> dict[str, np.ndarray]:
    with np.load(REFERENCE_DATA) as data:
        return {key: data[key] for key in data.files}


def _object_next_is_constant(states: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """For each state, whether the object's next state is the same under every action in ``actions`` (brute force)."""
    n_states, n_actions = len(states), len(actions)
    next_states, _ = simulate_batch(np.repeat(states, n_actions, axis=0), np.tile(actions, n_states))
    objects = next_states[:, 2:].reshape(n_states, n_actions, 2)
    return np.all(objects == objects[:, :1], axis=(1, 2))


def _rollout_states(n_episodes: int, seed: int, push_probability: float = 0.0) -> np.ndarray:
    """States (before each step) of episodes with uniform actions, a share of them full-throttle pushes."""
    rng = np.random.default_rng(seed)
    env = OneDSlideEnv()
    states = []
    for episode in range(n_episodes):
        env.reset(seed=seed + episode)
        for _ in range(30):
            states.append(env.get_state())
            action = 1.0 if rng.uniform() < push_probability else rng.uniform(-1.0, 1.0)
            env.step(np.array([action], dtype=np.float32))
    return np.array(states)


def _near_contact_states() -> np.ndarray:
    """Hand-made states just before, at and around contact, near the wall and near the object stop at +5."""
    states = []
    for obj_pos in (-3.0, -1.0, -0.65, -0.45, -0.3, 4.5, 4.9, 4.99, 5.0):
        for gap in (0.0, 1e-12, 1e-6, 0.01, 0.05, 0.1, 0.25, 0.5, 0.55, 0.6, 1.0):
            agent_pos = min(obj_pos - CONTACT_DISTANCE - gap, WALL_X)
            for agent_vel in (-5.0, -1.0, -0.5, -0.1, 0.0, 0.0735, 0.1, 0.5, 1.0, 2.5, 4.5, 5.0):
                for obj_vel in (0.0, 0.05, 0.1, 0.3, 1.0, 4.0):
                    states.append([agent_pos, agent_vel, obj_pos, obj_vel])
    return np.array(states)


# ---------------------------------------------------------------------------------------------------------------------
# Interface


@pytest.mark.filterwarnings("ignore:.*alternative render modes")  # the directly constructed env has no spec
def test_check_env() -> None:
    check_env(OneDSlideEnv(render_mode="rgb_array"), skip_render_check=False)
    env = gym.make(ENV_ID, render_mode="rgb_array")
    check_env(env.unwrapped, skip_render_check=False)
    assert env.spec is not None and env.spec.max_episode_steps == 30


def test_make_in_fresh_interpreter_without_sb3() -> None:
    code = (
        "import sys, gymnasium as gym\n"
        f"env = gym.make({ENV_ID!r})\n"
        "obs, info = env.reset(seed=0)\n"
        "obs, reward, terminated, truncated, info = env.step(env.action_space.sample())\n"
        "assert set(info) >= {'is_success', 'has_influence', 'is_contact'}, info\n"
        "assert not any(m.split('.')[0] in ('stable_baselines3', 'sb3_cai', 'torch') for m in sys.modules), 'heavy import'\n"
        "print('ok')\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "ok"


def test_never_terminates_and_truncates_at_30() -> None:
    env = gym.make(ENV_ID)
    env.reset(seed=3)
    for step in range(1, 31):
        _, reward, terminated, truncated, info = env.step(np.array([1.0], dtype=np.float32))
        assert terminated is False
        assert truncated == (step == 30)
        assert reward in (-1.0, 0.0)
        assert info["is_success"] == (reward == 0.0)


def test_seeding_is_reproducible_and_reset_distribution() -> None:
    def trajectory(seed: int) -> list[np.ndarray]:
        env = OneDSlideEnv()
        obs, _ = env.reset(seed=seed)
        observations = [obs["observation"], obs["desired_goal"]]
        env.action_space.seed(seed)
        for _ in range(30):
            obs, *_ = env.step(env.action_space.sample())
            observations.append(obs["observation"])
        return observations

    for first, second in zip(trajectory(7), trajectory(7), strict=True):
        np.testing.assert_array_equal(first, second)
    assert not np.array_equal(trajectory(7)[0], trajectory(8)[0])

    env = OneDSlideEnv()
    env.reset(seed=0)
    starts = []
    for _ in range(2000):
        obs, info = env.reset()
        starts.append([*obs["observation"], obs["desired_goal"][0]])
        assert info["is_success"] in (True, False)
    starts_array = np.array(starts)
    agent, agent_vel, obj, obj_vel, goal = starts_array.T
    assert np.all(agent_vel == 0) and np.all(obj_vel == 0)
    assert -4.9 <= agent.min() < -4.8 and -3.0 < agent.max() <= -2.9
    assert 1.0 <= (obj - agent).min() < 1.05 and 1.95 < (obj - agent).max() <= 2.0
    assert 0.5 <= goal.min() < 0.6 and 4.4 < goal.max() <= 4.5


def test_pickle_mid_episode_continues_identically() -> None:
    env = OneDSlideEnv(render_mode="rgb_array")
    env.reset(seed=11)
    for _ in range(5):
        env.step(np.array([0.9], dtype=np.float32))
    clone = pickle.loads(pickle.dumps(env))
    np.testing.assert_array_equal(clone.get_state(), env.get_state())
    assert clone.goal == env.goal
    for action in np.linspace(-1, 1, 10):
        a = np.array([action], dtype=np.float32)
        for left, right in zip(env.step(a), clone.step(a), strict=True):
            if isinstance(left, dict) and "observation" in left:
                for key in left:
                    np.testing.assert_array_equal(left[key], right[key])
            else:
                assert left == right
    # Same generator state too: the next reset is the same.
    np.testing.assert_array_equal(env.reset()[0]["observation"], clone.reset()[0]["observation"])


def test_subproc_vec_env() -> None:
    import multiprocessing

    from stable_baselines3.common.vec_env import SubprocVecEnv

    # fork when available (fast); the env itself must survive any start method, which the pickle test covers.
    start_method = "fork" if "fork" in multiprocessing.get_all_start_methods() else None
    vec_env = SubprocVecEnv([lambda: gym.make(ENV_ID) for _ in range(2)], start_method=start_method)
    try:
        vec_env.seed(0)
        obs = vec_env.reset()
        assert obs["observation"].shape == (2, 4)
        for _ in range(3):
            obs, rewards, _, infos = vec_env.step(np.ones((2, 1), dtype=np.float32))
        assert rewards.shape == (2,)
        assert all({"is_success", "has_influence", "is_contact"} <= set(info) for info in infos)
        # The call HER makes on a vectorized env: batched goals through env_method.
        batch = np.linspace(-5, 5, 7, dtype=np.float32)[:, None]
        rewards_batch = vec_env.env_method("compute_reward", batch, np.full_like(batch, 0.0), {}, indices=[0])[0]
        np.testing.assert_array_equal(rewards_batch, -(np.abs(batch[:, 0]) > 0.5).astype(np.float32))
    finally:
        vec_env.close()


def test_compute_reward_vectorized() -> None:
    env = OneDSlideEnv()
    achieved = np.array([[0.0], [0.4], [0.5], [0.6], [-0.6], [2.0]], dtype=np.float32)
    desired = np.zeros((6, 1), dtype=np.float32)
    rewards = env.compute_reward(achieved, desired, [{}] * 6)
    assert rewards.shape == (6,) and rewards.dtype == np.float32
    np.testing.assert_array_equal(rewards, [0, 0, 0, -1, -1, -1])
    # HER also calls it with a single goal against a batch, and with single goals.
    np.testing.assert_array_equal(env.compute_reward(achieved, np.array([0.0], dtype=np.float32), {}), rewards)
    single = env.compute_reward(np.array([1.0]), np.array([1.4]), {})
    assert single.shape == () and float(single) == 0.0
    with pytest.raises(ValueError):
        env.compute_reward(np.zeros((3, 2)), np.zeros((3, 2)), {})

    # The step reward and is_success agree with compute_reward on the returned observation.
    env.reset(seed=5)
    for _ in range(30):
        obs, reward, _, _, info = env.step(np.array([1.0], dtype=np.float32))
        assert reward == float(env.compute_reward(obs["achieved_goal"], obs["desired_goal"], info))
        assert info["is_success"] == (abs(float(obs["achieved_goal"][0]) - float(obs["desired_goal"][0])) <= 0.5)


def test_bad_input_raises() -> None:
    env = OneDSlideEnv()
    env.reset(seed=0)
    for action in (np.zeros(2), np.zeros((1, 1)), np.array([np.nan]), np.array([np.inf])):
        with pytest.raises(ValueError):
            env.step(action)
    for state in (np.zeros(3), np.zeros((1, 4)), np.array([0.0, np.nan, 1.0, 0.0])):
        with pytest.raises(ValueError):
            env.set_state(state)
        with pytest.raises(ValueError):
            has_influence(state)
        with pytest.raises(ValueError):
            simulate(state, 0.0)
    with pytest.raises(ValueError):
        env.set_state(np.zeros(4), goal=float("nan"))
    with pytest.raises(ValueError):
        simulate_batch(np.zeros((3, 4)), np.zeros(2))
    with pytest.raises(ValueError):
        OneDSlideEnv(render_mode="human")


# ---------------------------------------------------------------------------------------------------------------------
# Reference dynamics


def test_reproduces_reference_transitions() -> None:
    data = _reference()
    states, actions, next_states = data["state"], data["action"], data["next_state"]
    assert len(states) == 3600
    env = OneDSlideEnv()
    env.reset(seed=0)
    produced = np.empty_like(next_states)
    influence = np.empty(len(states), dtype=bool)
    contact = np.empty(len(states), dtype=bool)
    success = np.empty(len(states), dtype=bool)
    for i in range(len(states)):
        env.set_state(states[i], goal=float(data["goal"][i, 0]))
        obs, _, _, _, info = env.step(actions[i])
        produced[i] = obs["observation"]
        influence[i], contact[i], success[i] = info["has_influence"], info["is_contact"], info["is_success"]
    # float32 tolerance: the reference's internal state is finer than its float32 observations, so its next state is
    # reproduced to about one float32 ulp, not bit for bit.
    np.testing.assert_allclose(produced, next_states, rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(contact, data["is_contact"])
    np.testing.assert_array_equal(influence, data["has_influence"])
    np.testing.assert_array_equal(success, np.abs(next_states[:, 2] - data["goal"][:, 0]) <= 0.5)
    # The batched functions agree with the env.
    batch_next, batch_contact = simulate_batch(states, actions)
    np.testing.assert_array_equal(batch_next.astype(np.float32), produced)
    np.testing.assert_array_equal(batch_contact, contact)
    np.testing.assert_array_equal(has_influence_batch(states), influence)


def test_reference_data_is_consistent_with_reset_distribution() -> None:
    data = _reference()
    states = data["state"].reshape(120, 30, 4)
    np.testing.assert_array_equal(states[:, 1:], data["next_state"].reshape(120, 30, 4)[:, :-1])
    first = states[:, 0]
    assert np.all(first[:, [1, 3]] == 0)
    assert np.all((first[:, 0] >= -4.9) & (first[:, 0] <= -2.9))
    assert np.all((first[:, 2] - first[:, 0] >= 1.0 - 1e-6) & (first[:, 2] - first[:, 0] <= 2.0 + 1e-6))
    goals = data["goal"][:, 0]
    assert np.all((goals >= 0.5) & (goals <= 4.5))


def _reference_label(state: np.ndarray) -> bool:
    """The reference's label as its description says: contact under a = +-1 and an object velocity change > 1e-5."""
    for action in (-1.0, 1.0):
        next_state, contact = simulate(state, action)
        if contact and abs(next_state[3] - state[3]) > 1e-5:
            return True
    return False


def test_label_agrees_with_reference_rule_on_rollouts() -> None:
    states = _rollout_states(40, seed=100, push_probability=0.3)
    assert all(_reference_label(state) == has_influence(state) for state in states)


# ---------------------------------------------------------------------------------------------------------------------
# Ground-truth influence labels


def test_extreme_actions_are_sufficient_on_dense_action_grid() -> None:
    resets = []
    env = OneDSlideEnv()
    env.reset(seed=0)
    for _ in range(500):
        env.reset()
        resets.append(env.get_state())
    states = np.concatenate(
        [np.array(resets), _rollout_states(60, seed=1000, push_probability=0.4), _near_contact_states()], axis=0
    )
    assert len(states) > 5000
    constant = _object_next_is_constant(states, np.linspace(-1.0, 1.0, 201))
    labels = has_influence_batch(states)
    np.testing.assert_array_equal(labels, ~constant)
    assert labels.sum() > 300 and (~labels).sum() > 300  # both classes well represented


def test_label_matches_brute_force_with_random_actions() -> None:
    rng = np.random.default_rng(42)
    states = np.concatenate([_rollout_states(10, seed=7, push_probability=0.5), _near_contact_states()[::10]])[:400]
    actions = np.concatenate([[-1.0, 1.0], rng.uniform(-1.0, 1.0, size=500)])
    np.testing.assert_array_equal(has_influence_batch(states), ~_object_next_is_constant(states, actions))


def test_info_labels_and_purity() -> None:
    env = OneDSlideEnv()
    env.reset(seed=2)
    rng = np.random.default_rng(2)
    for _ in range(60):
        before = env.get_state()
        frozen = before.copy()
        label = env.has_influence(before)
        simulate(before, 1.0)
        np.testing.assert_array_equal(before, frozen)  # no mutation of the argument
        np.testing.assert_array_equal(env.get_state(), frozen)  # no side effect on the env
        action = np.array([1.0 if rng.uniform() < 0.5 else rng.uniform(-1, 1)], dtype=np.float32)
        expected_next, expected_contact = simulate(before, action)
        _, _, _, _, info = env.step(action)
        assert info["has_influence"] == label
        assert info["is_contact"] == expected_contact
        np.testing.assert_array_equal(env.get_state(), expected_next)
        if expected_contact and not label:
            # Contact without influence: the push cannot change anything (e.g. a stopped agent touching the object).
            assert np.array_equal(simulate(before, 1.0)[0][2:], simulate(before, -1.0)[0][2:])
        if env.get_state()[2] >= 4.9:
            env.reset()


def test_random_policy_positive_rate() -> None:
    env = gym.make(ENV_ID)
    env.action_space.seed(0)
    positives, contacts, successes, steps = 0, 0, 0, 0
    for episode in range(200):
        obs, _ = env.reset(seed=episode)
        truncated = False
        while not truncated:
            obs, _, terminated, truncated, info = env.step(env.action_space.sample())
            assert env.observation_space.contains(obs)
            assert not terminated
            positives += info["has_influence"]
            contacts += info["is_contact"]
            steps += 1
        successes += info["is_success"]
    assert steps == 200 * 30
    rate = positives / steps
    print(
        f"\n1D-Slide random policy (200 episodes, uniform actions): has_influence {rate:.2%} of {steps} steps, "
        f"is_contact {contacts / steps:.2%}, final success {successes / 200:.1%}"
    )
    assert 0.005 < rate < 0.15


# ---------------------------------------------------------------------------------------------------------------------
# Physics, state restore, rendering


def test_physics_sanity() -> None:
    friction_dv = FRICTION * GRAVITY * DT
    # Friction decelerates a free object at mu * g until it rests, and never reverses it.
    state = np.array([-4.0, 0.0, 0.0, 1.0])
    for step in range(1, 8):
        state, contact = simulate(state, 0.0)
        assert not contact
        assert state[3] == pytest.approx(max(1.0 - step * friction_dv, 0.0), abs=1e-12)
    assert state[3] == 0.0
    # The object stops at +5.
    state = np.array([-4.0, 0.0, 4.8, 5.0])
    state, _ = simulate(state, 0.0)
    assert state[2] == 5.0 and state[3] == 0.0
    # The agent cannot pass the wall, the object can.
    env = OneDSlideEnv()
    env.reset(seed=0)
    env.set_state(np.array([-4.0, 0.0, 3.0, 0.0]))
    for _ in range(40):
        env.step(np.array([1.0], dtype=np.float32))
        assert env.get_state()[0] <= WALL_X
    assert env.get_state()[0] == WALL_X and env.get_state()[1] == 0.0
    env.set_state(np.array([-0.8, 2.0, -0.55, 0.0]))
    _, _, _, _, info = env.step(np.array([0.0], dtype=np.float32))
    assert info["is_contact"] and env.get_state()[2] > WALL_X  # the object slides past the wall
    # The agent's speed is clipped at 5, and it stops at -5.
    state, _ = simulate(np.array([-3.0, 4.9, 3.0, 0.0]), 1.0)
    assert state[1] == MAX_AGENT_SPEED
    state, _ = simulate(np.array([-3.0, -4.9, 3.0, 0.0]), -1.0)
    assert state[1] == -MAX_AGENT_SPEED
    state, _ = simulate(np.array([-4.8, -4.0, 3.0, 0.0]), -1.0)
    assert state[0] == -5.0 and state[1] == 0.0
    # Impulse transfer: the object gets m_agent * v_agent / m_object, the agent is placed against it and stopped.
    state, contact = simulate(np.array([-2.3, 1.5, -2.0, 0.0]), 1.0)
    assert contact
    assert state[0] == pytest.approx(-2.0 - CONTACT_DISTANCE) and state[1] == 0.0
    assert state[3] == pytest.approx(2.0 * 2.0 - friction_dv)
    assert state[2] == pytest.approx(-2.0 + state[3] * DT)


def test_save_restore_is_exact() -> None:
    env = OneDSlideEnv()
    env.reset(seed=9)
    rng = np.random.default_rng(9)
    actions = [np.array([rng.choice([1.0, rng.uniform(-1, 1)])], dtype=np.float32) for _ in range(30)]
    for action in actions[:8]:
        env.step(action)
    snapshot, goal = env.get_state(), env.goal

    def continuation() -> list:
        results = []
        for action in actions[8:]:
            obs, reward, terminated, truncated, info = env.step(action)
            results.append((obs["observation"].tobytes(), obs["desired_goal"].tobytes(), reward, terminated, truncated, info))
        return results

    first = continuation()
    env.reset()  # a new goal and state in between
    env.set_state(snapshot, goal=goal)
    np.testing.assert_array_equal(env.get_state(), snapshot)
    assert env.goal == goal
    assert continuation() == first
    # get_state returns a copy; set_state copies its argument.
    env.get_state()[0] = 123.0
    snapshot[1] = 99.0
    assert env.get_state()[0] != 123.0
    env.set_state(snapshot)
    snapshot[0] = -1.0
    assert env.get_state()[0] != -1.0
    assert env.goal == goal  # goal=None keeps the goal


def test_render_rgb_array() -> None:
    env = OneDSlideEnv(render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert isinstance(frame, np.ndarray) and frame.dtype == np.uint8
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.shape[:2] == (env.render_height, env.render_width)
    env.set_state(env.get_state() + np.array([1.0, 0.0, 2.0, 0.0]))
    assert not np.array_equal(env.render(), frame)
    assert OneDSlideEnv().render() is None
