"""How far can the robot still move within the rest of an env step? The bounds behind the labels' contact screens.

``cai_envs.InfluenceLabelWrapper`` skips work where no robot geom can reach the object: before a step (the contact
screen, :data:`cai_envs.influence_labels.DEFAULT_SCREEN_DISTANCE`) and inside each probe after some substeps (the probe
cut-off, :data:`cai_envs.influence_labels.REMAINING_TRAVEL`). Both rest on measured worst cases, which this script
measures: for every env step of random, corner (bang-bang) and reversal actions, and of the label probes from visited
states, and for every substep ``s`` of the step, the largest travel of any point of any collidable ``robot0:*`` geom
between the geom placement seen after ``s`` ``mj_step`` calls and those seen after any later substep of the same step
(centre displacement + bounding radius x rotation angle; ``geom_xpos`` after ``mj_step`` is the placement the next
collision pass uses, so these are exactly the placements MuJoCo checks for contacts later in the step).

Usage::

    python benchmarks/robot_travel.py                   # 60 episodes x 50 steps per env, prints the table
    python benchmarks/robot_travel.py --episodes 4      # quick look
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import cai_envs
import gymnasium as gym
import gymnasium_robotics
import mujoco
import numpy as np
from cai_envs.influence_labels import _robot_collision_geoms, default_probe_actions, restore, snapshot

ENV_IDS = ("FetchPickAndPlace-v4", "FetchPush-v4", "FetchRotTable-v0")


def _rotation_angles(r0: np.ndarray, r1: np.ndarray) -> np.ndarray:
    """Rotation angle (rad) between two stacks of rotation matrices (G, 3, 3)."""
    relative = np.einsum("gij,gkj->gik", r1, r0)
    cosine = np.clip((np.trace(relative, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    return np.arccos(cosine)


def step_travel(u: Any, action: np.ndarray, geom_ids: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """Simulate one env step substep by substep; return ``travel[s]`` for s = 1..n_substeps (index 0 unused).

    ``travel[s]`` = max over later substeps k > s of the largest surface-point travel between the placements after
    ``s`` and ``k`` substeps (0 for the last substep).
    """
    u._set_action(np.clip(action, u.action_space.low, u.action_space.high))
    positions, rotations = [], []
    for _ in range(u.n_substeps):
        mujoco.mj_step(u.model, u.data)
        positions.append(u.data.geom_xpos[geom_ids].copy())
        rotations.append(u.data.geom_xmat[geom_ids].reshape(-1, 3, 3).copy())
    u._step_callback()
    n = u.n_substeps
    travel = np.zeros(n + 1)
    for s in range(1, n):
        best = 0.0
        for k in range(s + 1, n + 1):
            moved = np.linalg.norm(positions[k - 1] - positions[s - 1], axis=1)
            moved += radii * _rotation_angles(rotations[s - 1], rotations[k - 1])
            best = max(best, float(moved.max()))
        travel[s] = best
    return travel


def measure(env_id: str, episodes: int, seed: int = 0) -> np.ndarray:
    """Worst case of :func:`step_travel` over random, corner and reversal episodes plus the probes of visited states."""
    env = gym.make(env_id)
    u: Any = env.unwrapped
    geom_ids = _robot_collision_geoms(u.model)
    radii = u.model.geom_rbound[geom_ids]
    rng = np.random.default_rng(seed)
    probes = default_probe_actions()
    worst = np.zeros(u.n_substeps + 1)
    for episode in range(episodes):
        env.reset(seed=seed + episode)
        previous = np.zeros(4)
        for t in range(50):
            kind = episode % 3
            if kind == 0:
                action = rng.uniform(-1, 1, 4)
            elif kind == 1:
                action = rng.choice([-1.0, 1.0], 4)
            else:
                action = -previous if t % 2 else rng.choice([-1.0, 1.0], 4)
            previous = action
            if t % 10 == 5:  # the probes themselves, from this state
                snap = snapshot(env, include_rng=False)
                for probe in probes:
                    worst = np.maximum(worst, step_travel(u, probe, geom_ids, radii))
                    restore(env, snap)
            worst = np.maximum(worst, step_travel(u, action, geom_ids, radii))
    env.close()
    return worst


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=60)
    parser.add_argument("--envs", nargs="+", default=list(ENV_IDS))
    args = parser.parse_args(argv)
    gym.register_envs(gymnasium_robotics)
    gym.register_envs(cai_envs)
    overall: np.ndarray | None = None
    for env_id in args.envs:
        start = time.perf_counter()
        worst = measure(env_id, args.episodes)
        overall = worst if overall is None else np.maximum(overall, worst)
        cells = " ".join(f"{s}:{worst[s]:.4f}" for s in range(1, len(worst) - 1))
        print(f"{env_id:22s} ({time.perf_counter() - start:.0f} s) travel after substep s (m): {cells}", flush=True)
    assert overall is not None
    print("max over envs:", [round(float(v), 4) for v in overall[1:-1]])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
