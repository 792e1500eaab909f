"""Tests of FetchRotTable: goal-env API, seeding, pickling, registration, and measured physics."""

import pickle
import subprocess
import sys

import gymnasium as gym
import gymnasium_robotics
import mujoco
import numpy as np
import pytest
from cai_envs.fetch_rot_table import (
    CYCLE_STEPS,
    DRIVE_STEPS,
    MOVE_STEPS,
    OBS_DIM,
    FetchRotTableEnv,
    rotation_schedule,
)
from cai_envs.fetch_rot_table_xml import OBJECT_HALF_SIZE, TABLE_CENTER, TABLE_RADIUS, TABLE_TOP_Z
from gymnasium.utils.env_checker import check_env

gym.register_envs(gymnasium_robotics)


@pytest.fixture(scope="module")
def env() -> FetchRotTableEnv:
    e = FetchRotTableEnv()
    yield e
    e.close()


def test_check_env_and_spaces(env: FetchRotTableEnv) -> None:
    check_env(env, skip_render_check=True)
    obs, _ = env.reset(seed=0)
    assert obs["observation"].shape == (OBS_DIM,)
    assert env.observation_space["observation"].shape == (OBS_DIM,)
    assert obs["achieved_goal"].shape == obs["desired_goal"].shape == (3,)
    assert env.action_space.shape == (4,)
    assert env.dt == pytest.approx(0.04)
    assert env.n_substeps == 20
    # Finger actuators first, table servo third; no new robot* joint.
    names = [mujoco.mj_id2name(env.model, mujoco.mjtObj.mjOBJ_ACTUATOR, i) for i in range(env.model.nu)]
    assert names == ["robot0:l_gripper_finger_joint", "robot0:r_gripper_finger_joint", "table0:servo"]
    robot_joints = [n for n in env._model_names.joint_names if n.startswith("robot")]
    assert len(robot_joints) == 15  # the stock Fetch arm, as in FetchPickAndPlace


def test_table_features_in_observation(env: FetchRotTableEnv) -> None:
    obs, _ = env.reset(seed=1)
    sched = rotation_schedule()
    for t in range(40):
        angle = env.table_angle
        o = obs["observation"]
        np.testing.assert_allclose(o[25:27], [np.sin(angle), np.cos(angle)])
        assert o[27] == pytest.approx(env.table_velocity * env.dt)
        assert o[28] == sched[t % CYCLE_STEPS]
        obs, *_ = env.step(env.action_space.sample())


def test_compute_reward_vectorized(env: FetchRotTableEnv) -> None:
    rng = np.random.default_rng(0)
    ag, dg = rng.normal(size=(7, 5, 3)) * 0.05, rng.normal(size=(7, 5, 3)) * 0.05
    r = env.compute_reward(ag, dg, {})
    assert r.shape == (7, 5)
    np.testing.assert_array_equal(r, -(np.linalg.norm(ag - dg, axis=-1) > 0.05).astype(np.float32))
    dense = FetchRotTableEnv(reward_type="dense")
    np.testing.assert_allclose(dense.compute_reward(ag, dg, {}), -np.linalg.norm(ag - dg, axis=-1))
    single = env.compute_reward(ag[0, 0], dg[0, 0], {})
    assert np.ndim(single) == 0


def _rollout(env: gym.Env, seed: int, n: int = 40) -> list[np.ndarray]:
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    out = [obs["observation"]]
    for _ in range(n):
        obs, *_ = env.step(env.action_space.sample())
        out.append(np.concatenate([obs["observation"], obs["desired_goal"]]))
    return out


def test_seeding_reproducible_and_pickle() -> None:
    a, b = FetchRotTableEnv(), FetchRotTableEnv()
    for x, y in zip(_rollout(a, 3), _rollout(b, 3), strict=True):
        np.testing.assert_array_equal(x, y)
    c = pickle.loads(pickle.dumps(a))
    for x, y in zip(_rollout(a, 4), _rollout(c, 4), strict=True):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(_rollout(a, 5)[0], _rollout(a, 6)[0])


def test_gym_make_without_import_in_subprocess() -> None:
    code = (
        "import gymnasium as gym\n"
        "env = gym.make('cai_envs:FetchRotTable-v0')\n"
        "obs, _ = env.reset(seed=0)\n"
        "n = 0\n"
        "while True:\n"
        "    obs, r, term, trunc, info = env.step(env.action_space.sample()); n += 1\n"
        "    if term or trunc: break\n"
        "print(n, obs['observation'].shape[0], gym.make('cai_envs:FetchRotTableDense-v0').unwrapped.reward_type)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.split()[-3:] == ["50", str(OBS_DIM), "dense"]


def test_rotation_cycle_with_zero_actions(env: FetchRotTableEnv) -> None:
    sched = rotation_schedule()
    assert sched.sum() == pytest.approx(np.pi / 4)
    assert np.all(sched[:DRIVE_STEPS] > 0) and np.all(sched[DRIVE_STEPS:] == 0)
    env.reset(seed=2)
    angles = [env.table_angle]
    for _ in range(2 * CYCLE_STEPS):
        env.step(np.zeros(4))
        angles.append(env.table_angle)
    deg = np.degrees(angles)
    for c in range(2):
        start = c * CYCLE_STEPS
        moved = deg[start + MOVE_STEPS] - deg[start]
        assert moved == pytest.approx(45.0, abs=1.5), moved
        still = np.abs(np.diff(deg[start + MOVE_STEPS : start + CYCLE_STEPS + 1])).max()
        assert still < 0.05, still
    # Every reset starts at phase 0, angle 0.
    env.reset(seed=3)
    assert env.phase == 0 and env.table_angle == 0.0


def test_block_is_carried_by_table(env: FetchRotTableEnv) -> None:
    env.reset(seed=0)
    radius, start_angle = 0.25, -0.6  # on the table, away from the gripper
    start = np.array(TABLE_CENTER[:2]) + radius * np.array([np.cos(start_angle), np.sin(start_angle)])
    qadr = env.model.jnt_qposadr[mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_JOINT, "object0:joint")]
    env.data.qpos[qadr : qadr + 2] = start
    mujoco.mj_forward(env.model, env.data)
    for _ in range(CYCLE_STEPS):
        obs, *_ = env.step(np.zeros(4))
    end = obs["achieved_goal"]
    moved = np.linalg.norm(end[:2] - start)
    print(f"block at r={radius}: moved {moved:.4f} m in the first cycle; table turned {np.degrees(env.table_angle):.2f} deg")
    assert moved == pytest.approx(0.19, abs=0.01)
    rigid = start_angle + env.table_angle
    expected = np.array(TABLE_CENTER[:2]) + radius * np.array([np.cos(rigid), np.sin(rigid)])
    np.testing.assert_allclose(end[:2], expected, atol=0.01)
    assert end[2] == pytest.approx(TABLE_TOP_Z + OBJECT_HALF_SIZE, abs=2e-3)


def test_goal_and_object_distribution(env: FetchRotTableEnv) -> None:
    n = 2000
    in_air = 0
    for seed in range(n):
        obs, _ = env.reset(seed=seed)
        goal, obj = obs["desired_goal"], obs["achieved_goal"]
        in_air += goal[2] > env.height_offset + 1e-9
        assert goal[2] <= env.height_offset + 0.45
        assert np.all(np.abs(goal[:2] - env.initial_gripper_xpos[:2]) <= 0.15)
        assert np.linalg.norm(obj[:2] - np.array(TABLE_CENTER[:2])) < TABLE_RADIUS - 0.04
        assert np.linalg.norm(obj[:2] - env.initial_gripper_xpos[:2]) >= 0.1
    rate = in_air / n
    sd = np.sqrt(0.9 * 0.1 / n)
    print(f"goals in the air: {rate:.3f} over {n} resets")
    assert abs(rate - 0.9) < 4 * sd


def _scripted_grasp(env: gym.Env, seed: int) -> float:
    """Open, move above the block, descend, close, lift; return how far the block rose."""
    obs, _ = env.reset(seed=seed)
    z0 = obs["achieved_goal"][2]
    stage, closed = 0, 0
    for _ in range(50):
        obj, grip = obs["achieved_goal"], obs["observation"][:3]
        a = np.zeros(4)
        if stage == 0:  # open, hover 6 cm above the block (it moves with the table: track it)
            target, a[3] = obj + np.array([0, 0, 0.06]), 1.0
            if np.linalg.norm((target - grip)[:2]) < 0.01 and abs(target[2] - grip[2]) < 0.02:
                stage = 1
        if stage == 1:  # descend
            target, a[3] = obj.copy(), 1.0
            if np.linalg.norm(target - grip) < 0.01:
                stage = 2
        if stage == 2:  # close
            target, a[3] = obj.copy(), -1.0
            closed += 1
            stage = 3 if closed >= 4 else 2
        if stage == 3:  # lift
            target, a[3] = grip + np.array([0, 0, 0.05]), -1.0
        a[:3] = np.clip((target - grip) * 10, -1, 1)
        obs, *_ = env.step(a)
    return float(obs["achieved_goal"][2] - z0)


def test_robot_can_grasp_and_lift(env: FetchRotTableEnv) -> None:
    rises = [_scripted_grasp(env, seed) for seed in range(3)]
    print("scripted grasp rises:", np.round(rises, 3))
    assert min(rises) > 0.05


def test_robot_stays_above_table_top(env: FetchRotTableEnv) -> None:
    env.reset(seed=1)
    fingers = [mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_GEOM, f"robot0:{s}_gripper_finger_link") for s in "lr"]
    lowest = np.inf
    for _ in range(25):
        env.step(np.array([0.0, 0.0, -1.0, 1.0]))
        for g in fingers:
            # Lowest point of the finger box (it hangs along world z: gripper rotated 90° about y).
            corner = np.abs(env.data.geom_xmat[g].reshape(3, 3)[2]) @ env.model.geom_size[g]
            lowest = min(lowest, env.data.geom_xpos[g][2] - corner)
    print(f"lowest finger point {lowest:.4f} m, table top {TABLE_TOP_Z} m")
    assert lowest > TABLE_TOP_Z - 0.005


def test_fifty_step_episodes() -> None:
    env = gym.make("FetchRotTable-v0")
    env.reset(seed=0)
    for t in range(50):
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        assert not term
        assert trunc == (t == 49)


def test_coexists_with_stock_fetch_envs() -> None:
    envs = [gym.make(i) for i in ("FetchPickAndPlace-v4", "FetchPush-v4", "cai_envs:FetchRotTable-v0")]
    for e in envs:
        obs, _ = e.reset(seed=0)
        for _ in range(5):
            obs, *_ = e.step(e.action_space.sample())
        assert np.all(np.isfinite(obs["observation"]))
    assert [e.observation_space["observation"].shape[0] for e in envs] == [25, 25, OBS_DIM]


def test_python_state_roundtrip(env: FetchRotTableEnv) -> None:
    env.reset(seed=0)
    for _ in range(7):
        env.step(np.zeros(4))
    state = env.get_python_state()
    assert state == {"phase": 7}
    env.set_python_state({"phase": 3})
    assert env.phase == 3 and env.next_delta() == rotation_schedule()[3]
    env.set_python_state(state)
    assert env.phase == 7
