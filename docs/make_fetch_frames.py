"""Render FetchRotTable frames for docs/environments_fetch.md into docs/_static/.

Run with an offscreen GL backend: ``MUJOCO_GL=egl python docs/make_fetch_frames.py`` (EGL works on this machine;
osmesa is not installed). Writes ``fetch_rot_table_cycle.png`` (the table at phases 0, 10, 20 and 30 of a cycle, with
zero actions) and ``fetch_rot_table_grasp.png`` (a scripted grasp and lift while the table turns).
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

from pathlib import Path

import gymnasium as gym
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

OUT = Path(__file__).resolve().parent / "_static"


def _save(frames: list[np.ndarray], titles: list[str], path: Path) -> None:
    fig, axes = plt.subplots(1, len(frames), figsize=(3.2 * len(frames), 3.4))
    for ax, frame, title in zip(axes, frames, titles, strict=True):
        ax.imshow(frame)
        ax.set_title(title, fontsize=10)
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    print("wrote", path)


def main() -> None:
    """Render both figures."""
    OUT.mkdir(exist_ok=True)
    env = gym.make("cai_envs:FetchRotTable-v0", render_mode="rgb_array", width=360, height=360)
    env.reset(seed=3)
    frames, titles = [env.render()], ["step 0 (0°)"]
    for t in range(1, 31):
        env.step(np.zeros(4))
        if t in (10, 20, 30):
            frames.append(env.render())
            titles.append(f"step {t} ({np.degrees(env.unwrapped.table_angle):.0f}°)")
    _save(frames, titles, OUT / "fetch_rot_table_cycle.png")

    obs, _ = env.reset(seed=0)
    frames, titles = [], []
    stage, closed = 0, 0
    for t in range(40):
        obj, grip = obs["achieved_goal"], obs["observation"][:3]
        a = np.zeros(4)
        if stage == 0:
            target, a[3] = obj + np.array([0, 0, 0.06]), 1.0
            stage = 1 if np.linalg.norm((target - grip)[:2]) < 0.01 and abs(target[2] - grip[2]) < 0.02 else 0
        if stage == 1:
            target, a[3] = obj.copy(), 1.0
            stage = 2 if np.linalg.norm(target - grip) < 0.01 else 1
        if stage == 2:
            target, a[3] = obj.copy(), -1.0
            closed += 1
            stage = 3 if closed >= 4 else 2
        if stage == 3:
            target, a[3] = grip + np.array([0, 0, 0.05]), -1.0
        a[:3] = np.clip((target - grip) * 10, -1, 1)
        obs, *_ = env.step(a)
        if t in (0, 12, 22, 32):
            frames.append(env.render())
            titles.append(f"step {t + 1}")
    _save(frames, titles, OUT / "fetch_rot_table_grasp.png")
    env.close()


if __name__ == "__main__":
    main()
