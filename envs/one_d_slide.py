"""1D-Slide: an agent pushes an object along a line into a goal zone (Seitzer et al., 2021, supplementary B.1).

The dynamics and constants are those of the reference implementation's ``OneDSlide-v1`` (dt 0.1, action x 5), see
``docs/environments.md``. The whole simulation is the pure function :func:`simulate_batch` (state -> next state);
:meth:`OneDSlideEnv.step` and the ground-truth influence label both call it, so the label is an exact counterfactual
of the very dynamics the agent experiences, with no side effect on the environment.
"""

from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces

__all__ = [
    "OneDSlideEnv",
    "has_influence",
    "has_influence_batch",
    "render_frame",
    "simulate",
    "simulate_batch",
]

#: Half-open world: positions of both bodies stay in [WORLD_LOW, WORLD_HIGH].
WORLD_LOW = -5.0
WORLD_HIGH = 5.0
#: The agent's centre cannot pass this x (the wall does not stop the object).
WALL_X = -0.5
AGENT_SIZE = 0.2
OBJECT_SIZE = 0.2
AGENT_MASS = 1.0
OBJECT_MASS = 0.5
FRICTION = 0.15
GRAVITY = 9.81
DT = 0.1
#: An action in [-1, 1] is a force of ``action * ACTION_SCALE`` on the agent.
ACTION_SCALE = 5.0
MAX_AGENT_SPEED = 5.0
#: Bound on the object's speed in every state reachable from reset: an object can only be hit while it is no
#: faster than the agent can be (<= MAX_AGENT_SPEED; it only slows down between hits, and the agent, placed against
#: it at the last hit, must cover at least the object's distance), and a hit adds at most
#: AGENT_MASS / OBJECT_MASS * MAX_AGENT_SPEED. This bounds the observation space.
MAX_OBJECT_SPEED = MAX_AGENT_SPEED * (1.0 + AGENT_MASS / OBJECT_MASS)
#: The bodies touch when their centres are this close (sum of the half sizes).
CONTACT_DISTANCE = 0.5 * (AGENT_SIZE + OBJECT_SIZE)
#: Velocity an object loses per step to friction (mu * g * dt).
FRICTION_DELTA_V = FRICTION * GRAVITY * DT
#: Success iff the object's centre is within this distance of the goal.
GOAL_THRESHOLD = 0.5
#: Reset distribution: agent = AGENT_START + U(-1, 1), object = agent + OBJECT_OFFSET + U(-0.5, 0.5), both at rest.
AGENT_START = -3.9
AGENT_START_RANGE = 1.0
OBJECT_OFFSET = 1.5
OBJECT_OFFSET_RANGE = 0.5
#: Goal distribution: GOAL_CENTRE + U(-GOAL_RANGE, GOAL_RANGE).
GOAL_CENTRE = 2.5
GOAL_RANGE = 2.0

#: Indices into the state vector [agent_pos, agent_vel, obj_pos, obj_vel].
AGENT_POS, AGENT_VEL, OBJECT_POS, OBJECT_VEL = 0, 1, 2, 3
STATE_DIM = 4


def _as_states(states: Any, name: str = "state") -> np.ndarray:
    """Return ``states`` as a float64 array of shape (N, 4), raising a ValueError for anything else."""
    array = np.asarray(states, dtype=np.float64)
    if array.ndim != 2 or array.shape[1] != STATE_DIM:
        raise ValueError(f"{name} must have shape (N, {STATE_DIM}), got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} must be finite, got {array}")
    return array


def _as_state(state: Any) -> np.ndarray:
    """Return ``state`` as a float64 array of shape (4,), raising a ValueError for anything else."""
    array = np.asarray(state, dtype=np.float64)
    if array.shape != (STATE_DIM,):
        raise ValueError(f"state must have shape ({STATE_DIM},) = [agent_pos, agent_vel, obj_pos, obj_vel], got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"state must be finite, got {array}")
    return array


def _as_action(action: Any) -> float:
    """Return a single action (a scalar or shape (1,)) as a float, raising a ValueError for anything else."""
    array = np.asarray(action, dtype=np.float64)
    if array.shape not in ((), (1,)):
        raise ValueError(f"action must be a scalar or have shape (1,), got shape {array.shape}")
    value = float(array.reshape(()))
    if not np.isfinite(value):
        raise ValueError(f"action must be finite, got {value}")
    return value


def simulate_batch(states: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Advance a batch of 1D-Slide states by one step: the whole physics of the environment, as a pure function.

    In order (the reference's order, which the reference data confirm):

    1. agent velocity += action * ACTION_SCALE / AGENT_MASS * DT, clipped to +-MAX_AGENT_SPEED
       (the action is first clipped to [-1, 1]);
    2. agent position += velocity * DT;
    3. contact if the agent reaches or passes the object, judged from the side it was on before the move (from the
       left: new agent position >= obj_pos - CONTACT_DISTANCE; from the right, mirrored; agent_pos == obj_pos counts
       as the left). On contact the agent's full impulse goes to the object
       (obj_vel += AGENT_MASS * agent_vel / OBJECT_MASS), and the agent is placed against the object's position at
       the start of the step and stopped;
    4. friction: a moving object loses FRICTION_DELTA_V of speed, never reversing (for the rightward velocities of
       every reachable state this is the reference's ``v <- max(v - mu g dt, 0)``);
    5. object position += velocity * DT; the object stops (velocity 0) at +5 (and, unreachably, at -5);
    6. the agent stops (velocity 0) at the wall x = -0.5 and at -5; the wall does not affect the object.

    Arithmetic is float64; the reference's float32 observations are reproduced to float32 precision.

    :param states: (N, 4) states [agent_pos, agent_vel, obj_pos, obj_vel]; any finite state is accepted, so that
        counterfactual queries and :meth:`OneDSlideEnv.set_state` can use states the env would not reach itself.
    :param actions: (N,) or (N, 1) actions; clipped to [-1, 1] like the action space.
    :return: the (N, 4) float64 next states, and the (N,) bool contact flags of the step.
    """
    states = _as_states(states)
    n_states = states.shape[0]
    actions = np.asarray(actions, dtype=np.float64)
    if actions.shape not in ((n_states,), (n_states, 1)):
        raise ValueError(f"actions must have shape ({n_states},) or ({n_states}, 1), got {actions.shape}")
    actions = actions.reshape(n_states)
    if not np.all(np.isfinite(actions)):
        raise ValueError("actions must be finite")
    return _simulate_unchecked(states, actions)


def _simulate_unchecked(states: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`simulate_batch` on validated (N, 4) float64 states and (N,) finite float64 actions."""
    # np.minimum/np.maximum rather than np.clip: same values, much less overhead on the tiny arrays of a step.
    actions = np.minimum(np.maximum(actions, -1.0), 1.0)

    agent_pos = states[:, AGENT_POS]
    agent_vel = states[:, AGENT_VEL]
    obj_pos = states[:, OBJECT_POS]
    obj_vel = states[:, OBJECT_VEL]

    # 1-2: the agent accelerates and moves.
    agent_vel = np.minimum(np.maximum(agent_vel + actions * ACTION_SCALE / AGENT_MASS * DT, -MAX_AGENT_SPEED), MAX_AGENT_SPEED)
    new_agent_pos = agent_pos + agent_vel * DT

    # 3: contact, judged from the side the agent was on; the agent is placed against the object and stopped.
    from_left = agent_pos <= obj_pos
    touch_left = obj_pos - CONTACT_DISTANCE
    touch_right = obj_pos + CONTACT_DISTANCE
    is_contact = np.where(from_left, new_agent_pos >= touch_left, new_agent_pos <= touch_right)
    obj_vel = np.where(is_contact, obj_vel + AGENT_MASS * agent_vel / OBJECT_MASS, obj_vel)
    new_agent_pos = np.where(is_contact, np.where(from_left, touch_left, touch_right), new_agent_pos)
    agent_vel = np.where(is_contact, 0.0, agent_vel)

    # 4: friction decelerates a moving object by mu * g * dt, down to rest.
    obj_vel = np.where(obj_vel > 0.0, np.maximum(obj_vel - FRICTION_DELTA_V, 0.0), np.minimum(obj_vel + FRICTION_DELTA_V, 0.0))

    # 5: the object moves and stops at the end of the world.
    new_obj_pos = obj_pos + obj_vel * DT
    obj_stopped = (new_obj_pos >= WORLD_HIGH) | (new_obj_pos <= WORLD_LOW)
    new_obj_pos = np.minimum(np.maximum(new_obj_pos, WORLD_LOW), WORLD_HIGH)
    obj_vel = np.where(obj_stopped, 0.0, obj_vel)

    # 6: the agent stops at the wall (and at -5); it never gets past the wall.
    agent_stopped = (new_agent_pos >= WALL_X) | (new_agent_pos <= WORLD_LOW)
    new_agent_pos = np.minimum(np.maximum(new_agent_pos, WORLD_LOW), WALL_X)
    agent_vel = np.where(agent_stopped, 0.0, agent_vel)

    next_states = np.stack([new_agent_pos, agent_vel, new_obj_pos, obj_vel], axis=1)
    return next_states, is_contact


def simulate(state: np.ndarray, action: np.ndarray | float) -> tuple[np.ndarray, bool]:
    """One step of the 1D-Slide physics from ``state`` under ``action``, without touching any environment.

    :param state: (4,) state [agent_pos, agent_vel, obj_pos, obj_vel].
    :param action: a scalar or a (1,) array; clipped to [-1, 1].
    :return: the (4,) float64 next state and whether the agent touched the object during the step.
    """
    next_states, is_contact = simulate_batch(_as_state(state)[None], np.array([_as_action(action)]))
    return next_states[0], bool(is_contact[0])


def has_influence_batch(states: np.ndarray) -> np.ndarray:
    """Ground-truth "the agent has causal influence on the object in s": batched :func:`has_influence`.

    :param states: (N, 4) states.
    :return: (N,) bool labels.
    """
    states = _as_states(states)
    n_states = states.shape[0]
    extremes, _ = _simulate_unchecked(np.concatenate([states, states]), np.repeat([1.0, -1.0], n_states))
    return _differs(extremes[:n_states], extremes[n_states:])


def _differs(pushed: np.ndarray, pulled: np.ndarray) -> np.ndarray:
    """Whether the object's next state (position or velocity) differs between two (N, 4) batches of next states."""
    return (pushed[:, OBJECT_POS] != pulled[:, OBJECT_POS]) | (pushed[:, OBJECT_VEL] != pulled[:, OBJECT_VEL])


def has_influence(state: np.ndarray) -> bool:
    """Whether some action in [-1, 1] changes the object's next state (position or velocity) from ``state``.

    Computed exactly by counterfactual simulation (:func:`simulate_batch`, no side effect) of the two extreme
    actions: the label is ``object_next(+1) != object_next(-1)`` (bitwise, in float64).

    Why the extremes suffice: the new agent position is non-decreasing in the action (every operation in steps 1-2 of
    :func:`simulate_batch` is, also in floating point), so the actions that make contact form an interval reaching
    +1 (or -1 from the right). Without contact the object's next state does not depend on the action; with contact it
    is non-decreasing in the agent's velocity (impulse, friction, the stop at +5). If the agent is not already
    overlapping the object when the step starts, contact implies an agent velocity towards the object, so the
    contact outcomes lie on the far side of the no-contact outcome and the object's next state is monotone over the
    whole action range; then it is constant over [-1, 1] iff it is equal at -1 and +1. Every state reachable from
    :meth:`OneDSlideEnv.reset` satisfies this precondition (the agent is placed exactly ``CONTACT_DISTANCE`` from
    the object on contact). For a state set by hand with the agent overlapping the object, the label is still
    the ±1 test of the reference, which may then miss an influence that only intermediate actions have.

    The reference labels "contact under a = +1 or -1 and an object velocity change > 1e-5"; on its 3,600 published
    transitions the two labels agree everywhere (they can only differ for changes below 1e-5).

    :param state: (4,) state [agent_pos, agent_vel, obj_pos, obj_vel].
    :return: the label, for the state a step *starts* from.
    """
    return bool(has_influence_batch(_as_state(state)[None])[0])


class OneDSlideEnv(gym.Env[dict[str, np.ndarray], np.ndarray]):
    """1D-Slide as a gymnasium goal environment (reference id ``OneDSlide-v1``; here ``OneDSlide-v0``).

    An agent (mass 1) and an object (mass 0.5) on the line [-5, 5]. The agent accelerates with ``action * 5``; a wall
    at x = -0.5 stops the agent but not the object, so the agent must hit the object hard enough for it to slide
    into the goal zone (``|obj - goal| <= 0.5``) against friction. Rewards are sparse (-1 / 0) and the episode never
    terminates (HER needs that); ``gym.make("cai_envs:OneDSlide-v0")`` truncates after 30 steps. A directly
    constructed env never truncates itself.

    Observations: ``observation`` = [agent_pos, agent_vel, obj_pos, obj_vel], ``achieved_goal`` = [obj_pos],
    ``desired_goal`` = [goal], all float32 (the env keeps its state in float64).

    ``info`` of every step: ``is_success`` (after the step), ``has_influence`` (the exact ground-truth label of the
    state the step started from, see :func:`has_influence`) and ``is_contact`` (contact during this step).

    :param render_mode: ``None`` or ``"rgb_array"`` (drawn into a numpy array; no GUI dependency).
    :param render_width: width in pixels of rendered frames.
    :param render_height: height in pixels of rendered frames.
    """

    metadata: dict[str, Any] = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, render_mode: str | None = None, render_width: int = 600, render_height: int = 120) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}")
        if render_width < 10 or render_height < 10:
            raise ValueError(f"render size must be at least 10 x 10 pixels, got {render_width} x {render_height}")
        self.render_mode = render_mode
        self.render_width = int(render_width)
        self.render_height = int(render_height)

        self.action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self.observation_space: spaces.Dict = spaces.Dict(  # type: ignore[assignment]
            {
                "observation": spaces.Box(
                    low=np.array([WORLD_LOW, -MAX_AGENT_SPEED, WORLD_LOW, -MAX_OBJECT_SPEED], dtype=np.float32),
                    high=np.array([WALL_X, MAX_AGENT_SPEED, WORLD_HIGH, MAX_OBJECT_SPEED], dtype=np.float32),
                    dtype=np.float32,
                ),
                "achieved_goal": spaces.Box(WORLD_LOW, WORLD_HIGH, shape=(1,), dtype=np.float32),
                "desired_goal": spaces.Box(WORLD_LOW, WORLD_HIGH, shape=(1,), dtype=np.float32),
            }
        )
        self._state = np.zeros(STATE_DIM, dtype=np.float64)
        self._goal = GOAL_CENTRE

    # ----------------------------------------------------------------------------------------------------------------
    # Pure functions of the dynamics, also reachable from an instance (``env.unwrapped.simulate(...)``).
    simulate = staticmethod(simulate)
    has_influence = staticmethod(has_influence)

    # ----------------------------------------------------------------------------------------------------------------
    @property
    def goal(self) -> float:
        """The current episode's goal position of the object."""
        return float(self._goal)

    def get_state(self) -> np.ndarray:
        """Return a copy of the full physical state [agent_pos, agent_vel, obj_pos, obj_vel] (float64).

        Together with :attr:`goal` this is everything a step depends on, so ``set_state(get_state(), goal)`` restores
        the environment exactly (the random generator only matters for the next reset).
        """
        return self._state.copy()

    def set_state(self, state: np.ndarray, goal: float | None = None) -> None:
        """Overwrite the physical state (and optionally the goal) exactly, e.g. to restore a snapshot or to replay data.

        :param state: (4,) finite [agent_pos, agent_vel, obj_pos, obj_vel]; copied, stored as float64.
        :param goal: the new goal; ``None`` keeps the current one.
        """
        new_state = _as_state(state).copy()
        if goal is not None:
            new_goal = _as_action(goal)  # same validation: a finite scalar or (1,)
            self._goal = new_goal
        self._state = new_state

    @staticmethod
    def compute_reward(
        achieved_goal: np.ndarray, desired_goal: np.ndarray, info: dict[str, Any] | list[dict[str, Any]] | None
    ) -> np.ndarray:
        """Sparse reward ``-1[|achieved - desired| > 0.5]``, vectorized over leading dimensions (as HER calls it).

        :param achieved_goal: (1,) or (B, 1) object positions.
        :param desired_goal: (1,) or (B, 1) goals, broadcastable against ``achieved_goal``.
        :param info: ignored (the reward depends on the goals only); accepted for the goal-env interface.
        :return: float32 rewards of shape ``achieved_goal.shape[:-1]`` (a 0-d array for a single goal).
        """
        achieved = np.asarray(achieved_goal)
        desired = np.asarray(desired_goal)
        if achieved.ndim == 0 or desired.ndim == 0 or achieved.shape[-1] != 1 or desired.shape[-1] != 1:
            raise ValueError(f"goals must have shape (1,) or (B, 1), got {achieved.shape} and {desired.shape}")
        distance = np.abs(achieved[..., 0] - desired[..., 0])
        return -(distance > GOAL_THRESHOLD).astype(np.float32)

    # ----------------------------------------------------------------------------------------------------------------
    def _get_obs(self) -> dict[str, np.ndarray]:
        return {
            "observation": self._state.astype(np.float32),
            "achieved_goal": np.array([self._state[OBJECT_POS]], dtype=np.float32),
            "desired_goal": np.array([self._goal], dtype=np.float32),
        }

    def _is_success(self, obs: dict[str, np.ndarray]) -> bool:
        # Judged on the float32 observation, so that it agrees with the reward HER recomputes from stored goals.
        return bool(self.compute_reward(obs["achieved_goal"], obs["desired_goal"], None) == 0.0)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[dict[str, np.ndarray], dict]:
        """Start an episode: agent = -3.9 + U(-1, 1), object = agent + 1.5 + U(-0.5, 0.5), both at rest; goal = 2.5 + U(-2, 2).

        :param seed: seeds the environment's generator (as gymnasium does: only when given).
        :param options: unused.
        :return: the observation and ``{"is_success": ...}``.
        """
        super().reset(seed=seed)
        agent_pos = AGENT_START + self.np_random.uniform(-AGENT_START_RANGE, AGENT_START_RANGE)
        obj_pos = agent_pos + OBJECT_OFFSET + self.np_random.uniform(-OBJECT_OFFSET_RANGE, OBJECT_OFFSET_RANGE)
        self._goal = float(GOAL_CENTRE + self.np_random.uniform(-GOAL_RANGE, GOAL_RANGE))
        self._state = np.array([agent_pos, 0.0, obj_pos, 0.0], dtype=np.float64)
        obs = self._get_obs()
        return obs, {"is_success": self._is_success(obs)}

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], SupportsFloat, bool, bool, dict[str, Any]]:
        """Advance the physics by one step (see :func:`simulate_batch`).

        :param action: shape (1,) (a scalar is accepted too), finite; clipped to [-1, 1].
        :return: observation, reward (-1 or 0), terminated (always False), truncated (always False; the TimeLimit
            of the registered env truncates), info with ``is_success``, ``has_influence`` and ``is_contact``.
        """
        value = _as_action(action)
        # One batched simulation: the two counterfactual extremes (the label of the current state) and the real step.
        next_states, contacts = _simulate_unchecked(np.tile(self._state, (3, 1)), np.array([1.0, -1.0, value]))
        influence = bool(_differs(next_states[0:1], next_states[1:2])[0])
        self._state, is_contact = next_states[2].copy(), bool(contacts[2])
        obs = self._get_obs()
        reward = float(self.compute_reward(obs["achieved_goal"], obs["desired_goal"], None))
        info = {"is_success": reward == 0.0, "has_influence": influence, "is_contact": is_contact}
        return obs, reward, False, False, info

    # ----------------------------------------------------------------------------------------------------------------
    def render(self) -> np.ndarray | None:
        """Draw the current state into an (H, W, 3) uint8 array (``render_mode="rgb_array"``), else return None.

        White background, grey track, the goal zone in red, the wall as a dashed line, the agent as a black square
        and the object as a green square (as in the paper's Fig. S1).
        """
        if self.render_mode != "rgb_array":
            return None
        return render_frame(self._state, self._goal, self.render_width, self.render_height)


def render_frame(state: np.ndarray, goal: float, width: int = 600, height: int = 120) -> np.ndarray:
    """Draw a 1D-Slide state into an RGB array, without any graphics library.

    :param state: (4,) state.
    :param goal: the goal position (drawn as the success zone goal +- 0.5).
    :param width: frame width in pixels.
    :param height: frame height in pixels.
    :return: (height, width, 3) uint8 frame.
    """
    state = _as_state(state)
    frame = np.full((height, width, 3), 255, dtype=np.uint8)
    pixels_per_unit = width / (WORLD_HIGH - WORLD_LOW)

    def to_px(x: float) -> int:
        return int(np.clip(round((x - WORLD_LOW) * pixels_per_unit), 0, width - 1))

    ground = int(height * 0.7)
    box = max(2, round(AGENT_SIZE * pixels_per_unit))
    # Goal zone, then the track.
    frame[int(height * 0.15) : ground, to_px(goal - GOAL_THRESHOLD) : to_px(goal + GOAL_THRESHOLD) + 1] = (255, 200, 200)
    frame[ground : ground + 2, :] = (120, 120, 120)
    # The wall as a dashed vertical line.
    wall = to_px(WALL_X)
    for top in range(int(height * 0.1), ground, 6):
        frame[top : min(top + 3, ground), max(wall - 1, 0) : wall + 1] = (60, 60, 60)

    def draw_box(x: float, colour: tuple[int, int, int]) -> None:
        centre = to_px(x)
        left = max(centre - box // 2, 0)
        frame[ground - box : ground, left : left + box] = colour

    draw_box(float(state[OBJECT_POS]), (40, 170, 60))
    draw_box(float(state[AGENT_POS]), (0, 0, 0))
    return frame
