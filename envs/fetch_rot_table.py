"""FetchRotTable: FetchPickAndPlace on a round table that turns by 45° every 30 steps (Seitzer et al. 2021, B.3).

The table turns the object as well as the agent does, so an influence detector must tell the agent's effect on the
object from the table's (cai-method.md §4). The environment extends gymnasium-robotics' ``MujocoFetchEnv`` with a
generated MJCF scene (:mod:`cai_envs.fetch_rot_table_xml`) and a table servo driven from Python:

* the table is a cylinder (radius 0.38, half-height 0.2, mass 1) on a z hinge with damping 6, driven by a position
  servo (kp 300) whose target is set to *current angle + delta* before every step;
* delta follows a cycle of :data:`CYCLE_STEPS` = 30 steps: a ``|sin|`` bump over the first :data:`DRIVE_STEPS` = 20
  steps that sums to 45°, then zero; the table coasts to rest (inertia) by step 25 and stands still for 5 steps;
* every episode starts at phase 0; the phase counter is Python-side state and is part of
  :meth:`FetchRotTableEnv.get_python_state` (used by :func:`cai_envs.influence_labels.snapshot`);
* observation: the 25 FetchPickAndPlace dims, then ``sin(angle)``, ``cos(angle)``, ``angular velocity * dt`` and the
  delta the next step will apply (29 dims);
* goals: xy as in PickAndPlace, z on the table top for 10 % of the goals and raised by ``U(0, 0.45)`` for 90 %.
"""

import os
import tempfile
from typing import Any

import mujoco
import numpy as np
from cai_envs.fetch_rot_table_xml import OBJECT_HALF_SIZE, TABLE_ACTUATOR, TABLE_JOINT, TABLE_TOP_Z, build_fetch_rot_table_xml
from gymnasium.utils.ezpickle import EzPickle
from gymnasium_robotics.envs.fetch.fetch_env import MujocoFetchEnv

__all__ = [
    "CYCLE_STEPS",
    "DRIVE_STEPS",
    "MOVE_STEPS",
    "OBS_DIM",
    "ROTATION_PER_CYCLE",
    "FetchRotTableEnv",
    "rotation_schedule",
]

#: Steps of one rotation cycle: 25 moving (20 driven + 5 coasting) and 5 still.
CYCLE_STEPS = 30
#: Steps of the cycle in which the servo target leads the angle (the ``|sin|`` bump).
DRIVE_STEPS = 20
#: Steps of the cycle in which the table is meant to move (driven + coasting to rest).
MOVE_STEPS = 25
#: Sum of the per-step servo leads over one cycle: 45°.
ROTATION_PER_CYCLE = np.pi / 4
#: Size of the observation vector: 25 FetchPickAndPlace dims + 4 table dims.
OBS_DIM = 29
#: Probability that a goal is in the air (spec: 90 %).
AIR_GOAL_PROBABILITY = 0.9
#: Largest height of an air goal above the table top (as in PickAndPlace).
MAX_GOAL_HEIGHT = 0.45


def rotation_schedule() -> np.ndarray:
    """Return the per-step servo lead delta (radians) for each phase of a cycle, shape ``(CYCLE_STEPS,)``.

    The lead follows ``|sin|`` sampled at the mid-points of the first :data:`DRIVE_STEPS` steps (so no driven step
    has a zero lead) and is scaled to sum to :data:`ROTATION_PER_CYCLE`; it is zero for the rest of the cycle, where
    the servo holds the current angle and the table coasts to rest under its damping.
    """
    bump = np.abs(np.sin(np.pi * (np.arange(DRIVE_STEPS) + 0.5) / DRIVE_STEPS))
    schedule = np.zeros(CYCLE_STEPS)
    schedule[:DRIVE_STEPS] = ROTATION_PER_CYCLE * bump / bump.sum()
    return schedule


_SCHEDULE = rotation_schedule()


class FetchRotTableEnv(MujocoFetchEnv, EzPickle):
    """FetchPickAndPlace with a rotating round table; ids ``FetchRotTable-v0`` (sparse) and ``FetchRotTableDense-v0``.

    :param reward_type: ``"sparse"`` (-1 unless within 5 cm of the goal, else 0) or ``"dense"`` (-distance).
    :param kwargs: passed to ``MujocoFetchEnv`` (e.g. ``render_mode``, ``width``, ``height``).
    """

    def __init__(self, reward_type: str = "sparse", **kwargs: Any) -> None:
        self._phase = 0
        initial_qpos = {
            "robot0:slide0": 0.405,
            "robot0:slide1": 0.48,
            "robot0:slide2": 0.0,
            # Resting on the table top; the xy is resampled at every reset.
            "object0:joint": [1.25, 0.53, TABLE_TOP_Z + OBJECT_HALF_SIZE, 1.0, 0.0, 0.0, 0.0],
        }
        # MuJoCo compiles the model inside BaseRobotEnv.__init__, so the generated file is only needed until then.
        with tempfile.TemporaryDirectory(prefix="cai_fetch_rot_table_") as tmp:
            model_path = os.path.join(tmp, "fetch_rot_table.xml")
            with open(model_path, "w", encoding="utf-8") as f:
                f.write(build_fetch_rot_table_xml())
            MujocoFetchEnv.__init__(
                self,
                model_path=model_path,
                has_object=True,
                block_gripper=False,
                n_substeps=20,
                gripper_extra_height=0.2,
                target_in_the_air=True,
                target_offset=0.0,
                obj_range=0.15,
                target_range=0.15,
                distance_threshold=0.05,
                initial_qpos=initial_qpos,
                reward_type=reward_type,
                **kwargs,
            )
        EzPickle.__init__(self, reward_type=reward_type, **kwargs)

    # ------------------------------------------------------------------ table state

    @property
    def phase(self) -> int:
        """Steps taken since the last reset (the cycle position is ``phase % CYCLE_STEPS``)."""
        return self._phase

    @property
    def table_angle(self) -> float:
        """Current table angle in radians (unwrapped: it grows by about 45° per cycle)."""
        return float(self.data.qpos[self._table_qpos_adr])

    @property
    def table_velocity(self) -> float:
        """Current angular velocity of the table in rad/s."""
        return float(self.data.qvel[self._table_dof_adr])

    def next_delta(self) -> float:
        """Servo lead (radians) that the next step will apply."""
        return float(_SCHEDULE[self._phase % CYCLE_STEPS])

    def get_python_state(self) -> dict[str, Any]:
        """Return the Python-side state that ``step`` changes (MuJoCo's state lives in ``self.data``).

        Counterfactual probing (:mod:`cai_envs.influence_labels`) saves and restores it together with ``mjData``.
        """
        return {"phase": self._phase}

    def set_python_state(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`get_python_state` returned.

        :param state: a dict from :meth:`get_python_state`.
        """
        self._phase = int(state["phase"])

    # ------------------------------------------------------------------ RobotEnv hooks

    def _env_setup(self, initial_qpos: dict[str, Any]) -> None:
        # BaseRobotEnv calls _get_obs right after this to size the observation space, so the ids it needs go here.
        self._table_joint_id = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, TABLE_JOINT)
        self._table_qpos_adr = int(self.model.jnt_qposadr[self._table_joint_id])
        self._table_dof_adr = int(self.model.jnt_dofadr[self._table_joint_id])
        self._table_actuator_id = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_ACTUATOR, TABLE_ACTUATOR)
        self._phase = 0
        super()._env_setup(initial_qpos)
        # The settling block nudges the table during the setup steps; start every episode at angle 0, at rest.
        self.data.qpos[self._table_qpos_adr] = 0.0
        self.data.qvel[self._table_dof_adr] = 0.0
        self.data.ctrl[self._table_actuator_id] = 0.0
        mujoco.mj_forward(self.model, self.data)

    def _reset_sim(self) -> bool:
        self._phase = 0
        return bool(super()._reset_sim())

    def _set_action(self, action: np.ndarray) -> None:
        super()._set_action(action)
        self.data.ctrl[self._table_actuator_id] = self.data.qpos[self._table_qpos_adr] + _SCHEDULE[self._phase % CYCLE_STEPS]

    def _step_callback(self) -> None:
        super()._step_callback()
        self._phase += 1

    def _get_obs(self) -> dict[str, np.ndarray]:
        obs = super()._get_obs()
        angle = self.data.qpos[self._table_qpos_adr]
        table = np.array(
            [np.sin(angle), np.cos(angle), self.data.qvel[self._table_dof_adr] * self.dt, _SCHEDULE[self._phase % CYCLE_STEPS]]
        )
        obs["observation"] = np.concatenate([obs["observation"], table])
        return obs

    def _sample_goal(self) -> np.ndarray:
        goal = self.initial_gripper_xpos[:3] + self.np_random.uniform(-self.target_range, self.target_range, size=3)
        goal[2] = self.height_offset
        if self.np_random.uniform() < AIR_GOAL_PROBABILITY:
            goal[2] += self.np_random.uniform(0, MAX_GOAL_HEIGHT)
        return goal.copy()

    def compute_reward(self, achieved_goal: np.ndarray, goal: np.ndarray, info: Any) -> np.ndarray:
        """Vectorized reward: accepts single goals ``(3,)`` or batches ``(..., 3)``.

        :param achieved_goal: object position(s).
        :param goal: desired position(s), same shape.
        :param info: unused (kept for the GoalEnv/HER signature).
        """
        d = np.linalg.norm(np.asarray(achieved_goal) - np.asarray(goal), axis=-1)
        if self.reward_type == "sparse":
            return -(d > self.distance_threshold).astype(np.float32)
        return -d
