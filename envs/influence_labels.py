"""Exact ground-truth influence labels for the MuJoCo Fetch environments, by counterfactual simulation.

"The agent has influence on the object in state s" means: some action moves the object to a different next position
than another action would (cai-method.md §4). A simulator can check this directly instead of guessing it from
distances and contact forces as the reference does: save the full simulator state, run one step for each of a fixed
set of probe actions, restore, and compare where the object ends up.

Exactness needs care (sb3-integration.md, "gymnasium-robotics Fetch"):

* only ``mujoco.mj_copyData`` restores a Fetch state bit-exactly: Fetch's mocap control reads *derived* quantities
  (``data.xpos``) left by the previous step, which ``mj_getState``/``mj_setState`` or qpos/qvel copies do not keep;
* Python-side state that ``step`` changes (FetchRotTable's phase counter) is saved too, through the env's
  ``get_python_state``/``set_python_state`` methods when it has them;
* the probes never touch ``np_random``, so a labelled run follows exactly the same trajectory as an unlabelled one.

The probes are compared with *each other*, not with the current position, so motion the agent does not cause (the
FetchRotTable table turning the object, a falling or sliding object) is not counted as influence.
"""

from dataclasses import dataclass
from typing import Any, SupportsFloat

import gymnasium as gym
import mujoco
import numpy as np

__all__ = [
    "DEFAULT_SCREEN_DISTANCE",
    "DEFAULT_TOLERANCE",
    "REMAINING_TRAVEL",
    "EnvSnapshot",
    "InfluenceLabelWrapper",
    "check_labelable_env",
    "counterfactual_object_positions",
    "default_probe_actions",
    "gripper_object_contact",
    "has_influence",
    "probe_spread",
    "restore",
    "snapshot",
]

#: Default tolerance (m) on the spread of the probes' next object positions. Measured numerical noise between probes
#: that do not touch the object is below 1e-9 m (docs/environments_fetch.md), while a touch that moves the object at
#: all moves it by well over 1e-3 m in almost every case, so 1e-4 m sits five orders of magnitude above the noise.
DEFAULT_TOLERANCE = 1e-4

#: Reach margin (m) of the contact screen: no robot geom moved more than 0.093 m (centre displacement + bounding
#: radius x rotation angle, an upper bound for every surface point) in one step over 3,000 random, corner and
#: bang-bang reversal steps of FetchPickAndPlace (docs/environments_fetch.md); 0.12 m leaves 29 % headroom, which
#: also covers the one-substep staleness of ``geom_xpos`` after ``mj_step``.
DEFAULT_SCREEN_DISTANCE = 0.12
#: Reach margins (m) of the probe cut-off: ``REMAINING_TRAVEL[s]`` bounds how far any point of a collidable robot geom can
#: still move, within the same env step, from its placement after ``s`` substeps (``geom_xpos`` after ``s`` calls of
#: ``mj_step``) to the placements the later collision passes of that step use. Worst case measured over random, corner
#: and reversal steps and the probes of visited states of FetchPickAndPlace, FetchPush and FetchRotTable
#: (``python benchmarks/robot_travel.py``, 60 episodes per env: 0.0798, 0.0705, 0.0585, 0.0438, 0.0278 and 0.0112 m after
#: 3, 6, 9, 12, 15 and 18 substeps), times 1.3 and rounded up to the millimetre (the contact screen's 0.12 m has the same
#: headroom over its 0.093 m). The keys are the substeps after which a probe is checked.
REMAINING_TRAVEL = {3: 0.104, 6: 0.092, 9: 0.077, 12: 0.057, 15: 0.037, 18: 0.015}
#: Extra speed (m/s) allowed to the object on top of its current speed when bounding how far it can move in a step
#: without the robot (gravity is added separately; the FetchRotTable table moves a block at < 0.45 m/s).
OBJECT_EXTRA_SPEED = 0.5

#: Names of the bodies that count as "gripper" for ``is_contact``.
GRIPPER_BODIES = ("robot0:gripper_link", "robot0:r_gripper_finger_link", "robot0:l_gripper_finger_link")
OBJECT_BODY = "object0"
OBJECT_JOINT = "object0:joint"


def default_probe_actions() -> np.ndarray:
    """Return the default probe set, shape ``(23, 4)``.

    * zero (the reference, first);
    * the gripper alone at -1 and +1;
    * each movement axis at -1 and +1, each with the gripper at -1 and at +1 (12): the extremes of every axis, and a
      push along an axis while the fingers open toward or close on the object;
    * the eight corners of the movement cube, the gripper alternating -1/+1: they reach furthest along every
      diagonal (no action in [-1, 1]^3 moves the gripper further along any direction than the corner on that
      side), catching touches the axis probes miss.

    With only zero and the ±1 axis extremes (9 probes), about 10 % of the states where some uniform random action
    moves the object were labelled negative; with this set the brute-force disagreement is the few tenths of a
    percent reported in docs/environments_fetch.md.
    """
    probes = [np.zeros(4), np.array([0.0, 0.0, 0.0, -1.0]), np.array([0.0, 0.0, 0.0, 1.0])]
    for axis in range(3):
        for sign in (1.0, -1.0):
            for grip in (-1.0, 1.0):
                a = np.zeros(4)
                a[axis], a[3] = sign, grip
                probes.append(a)
    corners = np.array(np.meshgrid([1.0, -1.0], [1.0, -1.0], [1.0, -1.0], indexing="ij")).reshape(3, -1).T
    for i, corner in enumerate(corners):
        probes.append(np.append(corner, -1.0 if i % 2 == 0 else 1.0))
    return np.array(probes)


@dataclass
class EnvSnapshot:
    """Everything needed to put a MuJoCo robot env back exactly where it was.

    :param data: a full copy of ``mjData`` (``mujoco.mj_copyData``), including derived quantities and warm starts.
    :param python_state: what the env's ``get_python_state()`` returned, or ``None`` if it has none.
    :param goal: the env's goal (unchanged by ``step``; kept so a snapshot also undoes a reset).
    :param rng_state: the ``np_random`` bit-generator state, or ``None`` when not requested.
    """

    data: mujoco.MjData
    python_state: dict[str, Any] | None
    goal: np.ndarray
    rng_state: dict[str, Any] | None


def snapshot(env: gym.Env, *, include_rng: bool = True, into: EnvSnapshot | None = None) -> EnvSnapshot:
    """Save the complete simulation state of a MuJoCo robot env (any wrappers are looked through).

    :param env: a gymnasium-robotics ``MujocoRobotEnv`` (Fetch) or FetchRotTable, wrapped or not.
    :param include_rng: also save ``np_random``'s state, so that a restore undoes resets too. Labelling leaves it out:
        the probes do not draw random numbers, and not restoring it keeps that claim testable.
    :param into: a snapshot to overwrite instead of allocating a new ``MjData`` (allocation costs more than the copy).
    """
    u: Any = env.unwrapped
    if into is None:
        data_copy = mujoco.MjData(u.model)
    else:
        data_copy = into.data
    mujoco.mj_copyData(data_copy, u.model, u.data)
    python_state = u.get_python_state() if hasattr(u, "get_python_state") else None
    rng_state = u.np_random.bit_generator.state if include_rng else None
    goal = np.array(u.goal, copy=True)
    if into is None:
        return EnvSnapshot(data=data_copy, python_state=python_state, goal=goal, rng_state=rng_state)
    into.python_state, into.goal, into.rng_state = python_state, goal, rng_state
    return into


def restore(env: gym.Env, snap: EnvSnapshot) -> None:
    """Put ``env`` back into the state saved by :func:`snapshot` (bit-exact).

    :param env: the env the snapshot was taken from (or one built from the same model).
    :param snap: the saved state.
    """
    u: Any = env.unwrapped
    mujoco.mj_copyData(u.data, u.model, snap.data)
    if snap.python_state is not None:
        u.set_python_state(snap.python_state)
    u.goal = snap.goal.copy()
    if snap.rng_state is not None:
        u.np_random.bit_generator.state = snap.rng_state


def _object_qpos_adr(model: mujoco.MjModel) -> int:
    joint_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, OBJECT_JOINT)
    if joint_id < 0:
        raise ValueError(f"the model has no joint {OBJECT_JOINT!r}: influence labels need an env with an object")
    return int(model.jnt_qposadr[joint_id])


#: What the wrapper uses of ``env.unwrapped`` besides ``model`` and ``data``: the step pieces of gymnasium-robotics'
#: ``MujocoRobotEnv`` (run one at a time by the probes) and the goal (saved by :func:`snapshot`).
ROBOT_ENV_ATTRIBUTES = ("n_substeps", "_set_action", "_mujoco_step", "_step_callback", "goal")
#: The envs the wrapper is made for (named in its errors).
SUPPORTED_ENVS = "FetchPickAndPlace-v4, FetchPush-v4, cai_envs:FetchRotTable-v0"


def check_labelable_env(env: gym.Env) -> None:
    """Raise ``TypeError`` in one line, naming what is missing, unless ``env`` is a gymnasium-robotics MuJoCo robot env
    with Fetch's 4-d action space (the object joint is checked when its address is looked up).

    :param env: the env to label, wrapped or not.
    """
    u: Any = env.unwrapped
    needs = f"InfluenceLabelWrapper needs a MuJoCo robot env of gymnasium-robotics with an object ({SUPPORTED_ENVS})"
    name = type(u).__name__
    if not isinstance(getattr(u, "model", None), mujoco.MjModel) or not isinstance(getattr(u, "data", None), mujoco.MjData):
        raise TypeError(f"{needs}: {name} has no MuJoCo model and data (env.unwrapped.model, env.unwrapped.data)")
    missing = [attr for attr in ROBOT_ENV_ATTRIBUTES if not hasattr(u, attr)]
    if missing:
        raise TypeError(f"{needs}: {name} lacks {', '.join(missing)} of gymnasium_robotics' MujocoRobotEnv")
    space = env.action_space
    if not isinstance(space, gym.spaces.Box) or space.shape != (4,):
        raise TypeError(f"{needs}: the action space of {name} is {space}, not Fetch's Box of shape (4,) (dx, dy, dz, gripper)")


def _simulate_step(u: Any, action: np.ndarray) -> None:
    """Advance the sim by one env step exactly as ``BaseRobotEnv.step`` does, without observation or reward."""
    a = np.clip(action, u.action_space.low, u.action_space.high)
    u._set_action(a)
    u._mujoco_step(a)
    u._step_callback()


def counterfactual_object_positions(
    env: gym.Env, actions: np.ndarray, snap: EnvSnapshot | None = None, qpos_adr: int | None = None
) -> np.ndarray:
    """Return the object's position after one step from the current state, for each action; state left unchanged.

    The position is the object's free-joint position after the step's last substep (the physical next state;
    ``achieved_goal`` reads ``site_xpos``, which MuJoCo computes before the last integration and so lags one 2 ms
    substep behind).

    :param env: the env (wrappers are looked through; ``env.unwrapped`` is simulated).
    :param actions: ``(n_probes, 4)`` actions, clipped to the action space as ``step`` does.
    :param snap: a scratch snapshot to reuse (saves an ``MjData`` allocation); its contents are overwritten.
    :param qpos_adr: cached qpos address of the object joint.
    :return: ``(n_probes, 3)`` positions.
    """
    u: Any = env.unwrapped
    adr = _object_qpos_adr(u.model) if qpos_adr is None else qpos_adr
    snap = snapshot(env, include_rng=False, into=snap)
    actions = np.asarray(actions, dtype=np.float64).reshape(-1, 4)
    out = np.empty((len(actions), 3))
    try:
        for i, a in enumerate(actions):
            if i > 0:
                restore(env, snap)
            _simulate_step(u, a)
            out[i] = u.data.qpos[adr : adr + 3]
    finally:
        restore(env, snap)
    return out


def has_influence(positions: np.ndarray, tolerance: float = DEFAULT_TOLERANCE) -> bool:
    """Decide influence from counterfactual next positions: some two probes end more than ``tolerance`` apart.

    :param positions: ``(n_probes, 3)`` from :func:`counterfactual_object_positions`.
    :param tolerance: metres; see :data:`DEFAULT_TOLERANCE`.
    """
    return bool(probe_spread(positions) > tolerance)


def probe_spread(positions: np.ndarray) -> float:
    """Largest Euclidean distance between any two probes' next object positions (metres)."""
    diff = positions[:, None, :] - positions[None, :, :]
    return float(np.sqrt(np.max(np.sum(diff * diff, axis=-1))))


def _body_geom_mask(model: mujoco.MjModel, body_names: tuple[str, ...]) -> np.ndarray:
    body_ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, n) for n in body_names]
    missing = [n for n, i in zip(body_names, body_ids, strict=True) if i < 0]
    if missing:
        raise ValueError(f"the model has no bodies {missing}")
    return np.isin(model.geom_bodyid, body_ids)


def gripper_object_contact(data: mujoco.MjData, gripper_geoms: np.ndarray, object_geoms: np.ndarray) -> bool:
    """Whether MuJoCo's current contact list has a gripper–object pair.

    :param data: the sim data (its contacts are those of the last ``mj_forward``/``mj_step`` collision pass).
    :param gripper_geoms: boolean mask over geoms of the gripper bodies.
    :param object_geoms: boolean mask over geoms of the object body.
    """
    if data.ncon == 0:
        return False
    pairs = data.contact.geom
    g1, g2 = pairs[:, 0], pairs[:, 1]
    return bool(np.any((gripper_geoms[g1] & object_geoms[g2]) | (gripper_geoms[g2] & object_geoms[g1])))


def _unique_rows_in_order(rows: np.ndarray) -> np.ndarray:
    """The distinct rows of ``rows``, each at its first position."""
    _, first = np.unique(rows, axis=0, return_index=True)
    return rows[np.sort(first)]


def _pair_table(mask_a: np.ndarray, mask_b: np.ndarray) -> np.ndarray:
    """Symmetric ``(ngeom, ngeom)`` table that is true for geom pairs with one geom in each mask."""
    table = np.zeros((mask_a.size, mask_a.size), dtype=bool)
    table[np.ix_(mask_a, mask_b)] = True
    table[np.ix_(mask_b, mask_a)] = True
    return table


def _contact_in_table(data: mujoco.MjData, pair_table: np.ndarray) -> bool:
    """Whether the current contact list has a pair marked in ``pair_table`` (one lookup; about twice as fast as
    :func:`gripper_object_contact`, which matters when it runs after every substep of every probe)."""
    if data.ncon == 0:
        return False
    pairs = data.contact.geom
    return bool(pair_table[pairs[:, 0], pairs[:, 1]].any())


def _robot_collision_geoms(model: mujoco.MjModel) -> np.ndarray:
    """Indices of the geoms of ``robot0:*`` bodies that take part in collisions."""
    names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, int(b)) or "" for b in model.geom_bodyid]
    robot = np.array([n.startswith("robot0:") for n in names])
    collides = (model.geom_contype | model.geom_conaffinity) > 0
    return np.flatnonzero(robot & collides)


class InfluenceLabelWrapper(gym.Wrapper):
    """Add exact ``info["has_influence"]`` and ``info["is_contact"]`` to every step of a Fetch env with an object.

    ``has_influence`` is about the state the step *started from*: before the real step, each probe action is
    simulated for one step from a bit-exact snapshot, and the label is positive when the probes' next object
    positions spread by more than ``tolerance`` (:func:`has_influence`). The state is restored before the real step,
    so observations, rewards and ``np_random`` are exactly those of the unwrapped env.

    Two shortcuts keep the cost down without changing any label:

    * *contact screen*: the only way the agent can affect the object within one step is a robot–object contact (the
      robot does not touch the table in FetchRotTable and cannot move the static PickAndPlace table). If every
      collidable robot geom's bounding sphere is farther from the object's than ``screen_distance`` plus the most
      the object itself can move in a step, no action can make contact, and the label is negative without
      simulating. Probes that make no contact give bit-identical object positions (measured), so this is the
      answer the probes would give. ``screen_distance=None`` switches the screen off.
    * *early exit*: the spread can only grow with more probes, so probing stops at the first pair that is more than
      ``tolerance`` apart.
    * *probe cut-off*: each probe after the first (zero) runs its substeps one ``mj_step`` at a time and watches the
      contact list; after substeps 3, 6, ..., 18 (the keys of :data:`REMAINING_TRAVEL`), a probe that has not touched
      the object yet and whose robot can no longer reach it within the step (the screen's test with
      :data:`REMAINING_TRAVEL` as margin) is stopped: without a robot–object contact in any collision pass of the
      step its object position is the no-contact one, which the zero probe already gave (when the zero probe itself
      touched the object, no probe is cut off). ``probe_cutoff=False`` switches it off.

    ``is_contact`` is whether a gripper geom (gripper link or a finger) and the object are in MuJoCo's contact list
    in any of the real step's substeps. The wrapper runs the substeps one ``mj_step`` at a time (bit-identical to
    ``mj_step(..., nstep=n)``) to see the contacts of each.

    Works on FetchPickAndPlace-v4, FetchPush-v4 and FetchRotTable, also inside ``gym.make``'s wrappers; any other env
    is refused at construction with a one-line error naming what it lacks (:func:`check_labelable_env`).

    :param env: the env to label.
    :param tolerance: metres; the default :data:`DEFAULT_TOLERANCE` is far above the measured numerical noise.
    :param probe_actions: ``(n, 4)`` probe actions; default :func:`default_probe_actions`. On an env with a blocked
        gripper (FetchPush) the gripper command is ignored by the env, so it is set to 0 and duplicates are dropped
        (15 distinct default probes instead of 23; same labels).
    :param screen_distance: reach margin of the contact screen in metres (:data:`DEFAULT_SCREEN_DISTANCE`), or
        ``None`` to always simulate the probes.
    :param early_exit: stop probing at the first pair of probes that disagree.
    :param probe_cutoff: stop a probe early once it can no longer touch the object (see above).
    """

    def __init__(
        self,
        env: gym.Env,
        tolerance: float = DEFAULT_TOLERANCE,
        probe_actions: np.ndarray | None = None,
        screen_distance: float | None = DEFAULT_SCREEN_DISTANCE,
        early_exit: bool = True,
        probe_cutoff: bool = True,
    ) -> None:
        check_labelable_env(env)
        super().__init__(env)
        u: Any = env.unwrapped
        self.tolerance = float(tolerance)
        self.probe_actions = default_probe_actions() if probe_actions is None else np.asarray(probe_actions, dtype=np.float64)
        if self.probe_actions.ndim != 2 or self.probe_actions.shape[1] != 4 or len(self.probe_actions) < 2:
            raise ValueError(f"probe_actions must have shape (n >= 2, 4), got {self.probe_actions.shape}")
        if getattr(u, "block_gripper", False):
            # FetchPush ignores the gripper command (_set_action zeroes it), so probes that differ only in it are the
            # same simulation: keep the first of each (the zero probe stays first).
            movement_only = np.column_stack((self.probe_actions[:, :3], np.zeros(len(self.probe_actions))))
            self.probe_actions = _unique_rows_in_order(movement_only)
        self.screen_distance = screen_distance
        self.early_exit = early_exit
        self.probe_cutoff = probe_cutoff
        model = u.model
        self._qpos_adr = _object_qpos_adr(model)
        self._obj_dof_adr = int(model.jnt_dofadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, OBJECT_JOINT)])
        self._gripper_geoms = _body_geom_mask(model, GRIPPER_BODIES)
        self._object_geoms = _body_geom_mask(model, (OBJECT_BODY,))
        self._object_geom_ids = np.flatnonzero(self._object_geoms)
        self._robot_geom_ids = _robot_collision_geoms(model)
        robot_geoms = np.zeros(model.ngeom, dtype=bool)
        robot_geoms[self._robot_geom_ids] = True
        self._robot_object_pairs = _pair_table(robot_geoms, self._object_geoms)
        self._gripper_object_pairs = _pair_table(self._gripper_geoms, self._object_geoms)
        # Contacts only matter up to the last cut-off check (probe 0 excepted, which always runs to the end).
        self._last_cutoff_substep = max(REMAINING_TRAVEL)
        self._robot_reach = model.geom_rbound[self._robot_geom_ids] + model.geom_margin[self._robot_geom_ids]
        self._object_reach = model.geom_rbound[self._object_geom_ids] + model.geom_margin[self._object_geom_ids]
        self._object_margin = model.geom_margin[self._object_geom_ids]
        self._scratch = snapshot(env, include_rng=False)
        #: Next object positions of the probes simulated for the last label (fewer rows after an early exit),
        #: or ``None`` when the screen decided it.
        self.last_probe_positions: np.ndarray | None = None
        #: Probes simulated so far (for cost accounting; a cut-off probe counts as one).
        self.n_probe_steps = 0
        #: Substeps simulated by the probes so far (for cost accounting).
        self.n_probe_substeps = 0

    def contact_impossible(self) -> bool:
        """The contact screen: ``True`` when no robot geom can reach the object within the coming step.

        A robot geom can touch the object only if its gap to the object is at most ``screen_distance`` (the most a
        robot surface point moves in a step) plus the object's own travel bound ``(|v| + OBJECT_EXTRA_SPEED) dt +
        g dt^2``. Bounding spheres (``geom_rbound`` + margin) rule out most geoms cheaply; the rest are measured
        with ``mj_geomDistance`` (exact for primitives, convex hull for meshes) minus the geoms' margins.
        """
        if self.screen_distance is None:
            return False
        u: Any = self.env.unwrapped
        return self._out_of_reach(self.screen_distance, u.dt)

    def _out_of_reach(self, robot_travel: float, seconds: float) -> bool:
        """Whether every collidable robot geom stays farther from the object than it and the object can close in
        ``seconds``, the robot moving at most ``robot_travel`` metres (see :meth:`contact_impossible`)."""
        u: Any = self.env.unwrapped
        model, data = u.model, u.data
        speed = float(np.linalg.norm(data.qvel[self._obj_dof_adr : self._obj_dof_adr + 3]))
        reach = robot_travel + (speed + OBJECT_EXTRA_SPEED) * seconds + 9.81 * seconds * seconds
        robot_xpos = data.geom_xpos[self._robot_geom_ids]
        for g, obj_reach, obj_margin in zip(self._object_geom_ids, self._object_reach, self._object_margin, strict=True):
            sphere_gaps = np.linalg.norm(robot_xpos - data.geom_xpos[g], axis=1) - self._robot_reach - obj_reach
            for k in np.flatnonzero(sphere_gaps <= reach):
                r = int(self._robot_geom_ids[k])
                gap = mujoco.mj_geomDistance(model, data, r, int(g), reach + 1.0, None)
                if gap - model.geom_margin[r] - obj_margin <= reach:
                    return False
        return True

    def _run_probe(self, action: np.ndarray, cutoff: bool) -> tuple[bool, bool]:
        """Simulate one probe step from the current state, substep by substep.

        :return: ``(finished, touched)``: ``finished`` is ``False`` when the probe was cut off (it cannot touch the
            object in this step any more and has not touched it, so its object position is the no-contact one);
            ``touched`` is whether a robot–object pair appeared in the contact list of any collision pass (with
            ``cutoff``, of the passes up to the last cut-off check: later ones cannot change the outcome).
        """
        u: Any = self.env.unwrapped
        model, data, n_substeps = u.model, u.data, u.n_substeps
        u._set_action(np.clip(action, u.action_space.low, u.action_space.high))
        touched = False
        watch_until = self._last_cutoff_substep if cutoff else n_substeps
        pairs = self._robot_object_pairs
        for substep in range(1, n_substeps + 1):
            mujoco.mj_step(model, data)
            if touched or substep > watch_until:
                continue
            touched = _contact_in_table(data, pairs)
            if (
                cutoff
                and not touched
                and substep in REMAINING_TRAVEL
                and self._out_of_reach(REMAINING_TRAVEL[substep], (n_substeps - substep + 1) * model.opt.timestep)
            ):
                self.n_probe_substeps += substep
                return False, False
        u._step_callback()
        self.n_probe_substeps += n_substeps
        return True, touched

    def label(self) -> bool:
        """Influence label of the current state (simulates the probes if needed; the state is left unchanged)."""
        if self.contact_impossible():
            self.last_probe_positions = None
            return False
        u: Any = self.env.unwrapped
        adr = self._qpos_adr
        snap = snapshot(self.env, include_rng=False, into=self._scratch)
        positions = np.empty((len(self.probe_actions), 3))
        n = n_finished = 0
        influence = False
        cutoff = False
        try:
            for i, a in enumerate(self.probe_actions):
                if i > 0:
                    restore(self.env, snap)
                finished, touched = self._run_probe(a, cutoff=cutoff)
                n = i + 1
                if i == 0:
                    # A cut-off probe ends where the zero probe did only if the zero probe touched nothing.
                    cutoff = self.probe_cutoff and not touched
                if not finished:
                    continue
                positions[n_finished] = u.data.qpos[adr : adr + 3]
                n_finished += 1
                if n_finished > 1:
                    newest = positions[n_finished - 1]
                    if np.sqrt(np.max(np.sum((positions[: n_finished - 1] - newest) ** 2, axis=1))) > self.tolerance:
                        influence = True
                        if self.early_exit:
                            break
        finally:
            restore(self.env, snap)
        self.n_probe_steps += n
        self.last_probe_positions = positions[:n_finished].copy()
        return influence

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        """Label the current state, then take the real step while watching contacts in every substep."""
        influence = self.label()
        u: Any = self.env.unwrapped
        model, data, n_substeps = u.model, u.data, u.n_substeps
        pairs = self._gripper_object_pairs
        contact = False

        def stepping_with_contacts(_action: Any) -> None:
            nonlocal contact
            for _ in range(n_substeps):
                mujoco.mj_step(model, data)
                if not contact:
                    contact = _contact_in_table(data, pairs)

        u._mujoco_step = stepping_with_contacts
        try:
            obs, reward, terminated, truncated, info = self.env.step(action)
        finally:
            del u._mujoco_step
        info = dict(info)
        info["has_influence"] = influence
        info["is_contact"] = contact
        return obs, reward, terminated, truncated, info
