"""CAI over one episode (as in the paper's Fig. S4): the score rises exactly where the agent can move the object.

1. Collect episodes (half uniform random actions, half a scripted "pusher" / "picker", so that contacts are common)
   and train the CAI forward model ``p(Δ object position | state, action)`` on them (or load a saved one).
2. Run one episode in which the agent moves the object, score every state with CAI (K = 64 uniform actions) and plot
   CAI(s_t) over t, with the environment's exact labels: ``has_influence`` (of s_t, shaded) and ``is_contact``.

    python examples/cai_over_time.py --out cai_over_time.png                       # 1D-Slide
    python examples/cai_over_time.py --env FetchPickAndPlace-v4 --out fetch.png    # needs cai_envs.InfluenceLabelWrapper
    python examples/cai_over_time.py --smoke                                       # seconds
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path

import gymnasium as gym
import matplotlib
import numpy as np
import torch as th

matplotlib.use("Agg")
import cai_envs  # registers OneDSlide-v0
import matplotlib.pyplot as plt

from sb3_cai.influence import CAIModel, CAIModelTrainer, CAIScorer

Policy = Callable[[dict[str, np.ndarray], int], np.ndarray]


def make_env(env_id: str) -> gym.Env:
    """The env; Fetch envs get exact labels from ``cai_envs.InfluenceLabelWrapper`` (1D-Slide has them built in).

    :param env_id: ``OneDSlide-v0`` or a Fetch id.
    """
    env = gym.make(env_id)
    if env_id.startswith("Fetch"):
        env = cai_envs.InfluenceLabelWrapper(env)
    return env


def slide_pusher(rng: np.random.Generator) -> Policy:
    """1D-Slide: accelerate towards the object with a random strength, with noise."""
    strength = rng.uniform(0.2, 1.0)
    return lambda obs, t: np.clip(rng.normal(strength, 0.2, size=1), -1, 1)


def fetch_picker(rng: np.random.Generator) -> Policy:
    """Fetch: move above the object, descend with the gripper open, close it, carry the object to the goal."""
    grasp_height = rng.uniform(0.0, 0.01)

    def policy(obs: dict[str, np.ndarray], t: int) -> np.ndarray:
        grip, obj = obs["observation"][:3], obs["observation"][3:6]
        above = obj + np.array([0.0, 0.0, 0.06])
        if t < 12 and np.linalg.norm(grip[:2] - obj[:2]) > 0.01:
            target, finger = above, 1.0
        elif t < 20:
            target, finger = obj + np.array([0.0, 0.0, grasp_height]), 1.0 if t < 17 else -1.0
        else:
            target, finger = obs["desired_goal"], -1.0
        move = np.clip(10.0 * (target - grip) + rng.normal(0, 0.1, 3), -1, 1)
        return np.append(move, finger).astype(np.float32)

    return policy


def rollout(env: gym.Env, policy: Policy | None, seed: int) -> dict[str, np.ndarray]:
    """One episode: start-state observations, actions, Δ achieved goal, and the labels of each step.

    :param env: The env.
    :param policy: Chooses the action; ``None``: uniform random actions.
    :param seed: Reset seed.
    """
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    rows: dict[str, list[np.ndarray]] = {key: [] for key in ("obs", "actions", "delta", "influence", "contact", "goal_pos")}
    done, t = False, 0
    while not done:
        action = env.action_space.sample() if policy is None else policy(obs, t)
        next_obs, _, terminated, truncated, info = env.step(action)
        rows["obs"].append(obs["observation"])
        rows["actions"].append(np.asarray(action, dtype=np.float32))
        rows["delta"].append(next_obs["achieved_goal"] - obs["achieved_goal"])
        rows["influence"].append(np.array(info["has_influence"]))  # the label of the state the step started from
        rows["contact"].append(np.array(info["is_contact"]))  # contact during this step
        rows["goal_pos"].append(obs["desired_goal"])
        obs, done, t = next_obs, terminated or truncated, t + 1
    return {key: np.array(value) for key, value in rows.items()}


def collect(
    env: gym.Env, scripted: Callable[[np.random.Generator], Policy], n_episodes: int, seed: int
) -> dict[str, np.ndarray]:
    """Transitions of ``n_episodes`` episodes, every second one scripted.

    :param env: The env.
    :param scripted: Builds a scripted policy from a generator.
    :param n_episodes: Episodes.
    :param seed: Seed of the resets and the scripted policies.
    """
    rng = np.random.default_rng(seed)
    episodes = [rollout(env, scripted(rng) if i % 2 else None, seed + i) for i in range(n_episodes)]
    return {key: np.concatenate([episode[key] for episode in episodes]) for key in episodes[0]}


def train_or_load(env: gym.Env, env_id: str, args: argparse.Namespace) -> CAIModel:
    """The forward model: loaded from ``--model`` if the file exists, else trained and saved there.

    :param env: The env.
    :param env_id: Its id.
    :param args: The parsed arguments.
    """
    path = Path(args.model) if args.model else None
    if path is not None and path.exists():
        state = th.load(path, weights_only=True)
        model = CAIModel.from_kwargs(state["kwargs"])
        model.load_state_dict(state["weights"])
        print(f"loaded the model from {path}")
        return model
    fetch = env_id.startswith("Fetch")
    data = collect(env, fetch_picker if fetch else slide_pusher, args.episodes, seed=args.seed)
    print(f"{len(data['obs'])} transitions, {data['influence'].mean():.1%} of the states with influence")
    model = CAIModel(
        obs_dim=data["obs"].shape[1],
        action_dim=data["actions"].shape[1],
        target_dim=data["delta"].shape[1],
        hidden_sizes=(32, 32) if args.smoke else (256, 256, 256),
        target_scale=50.0 if fetch else 1.0,  # the paper's: Fetch positions change by millimetres per step
    )
    trainer = CAIModelTrainer(model, batch_size=128 if args.smoke else 500, seed=args.seed)
    fit = trainer.fit(data["obs"], data["actions"], data["delta"], n_batches=args.batches)
    print(f"trained {args.batches} minibatches: NLL {fit['nll']:.3f}, MSE {fit['mse']:.2e}")
    if path is not None:
        th.save({"kwargs": model.get_constructor_kwargs(), "weights": model.state_dict()}, path)
    return model


def plot(episode: dict[str, np.ndarray], scores: np.ndarray, env_id: str, out: str) -> None:
    """CAI(s_t) with the labels, above the object's (and agent's) positions.

    :param episode: The rollout.
    :param scores: CAI of each start state.
    :param env_id: For the title and the position panel.
    :param out: The PNG.
    """
    t = np.arange(len(scores))
    fig, (ax, ax_pos) = plt.subplots(2, 1, figsize=(8, 5.2), sharex=True, height_ratios=(3, 2))
    for step in np.flatnonzero(episode["influence"]):
        ax.axvspan(step - 0.5, step + 0.5, color="tab:orange", alpha=0.25, lw=0)
    ax.plot(t, scores, "o-", color="tab:blue", ms=3, label="CAI(s$_t$)")
    contact = np.flatnonzero(episode["contact"])
    ax.plot(contact, scores[contact], "x", color="k", ms=7, label="is_contact (step t touches)")
    ax.fill_between([], [], color="tab:orange", alpha=0.25, label="has_influence(s$_t$) (exact)")
    ax.set(ylabel="CAI score", title=f"{env_id}: CAI over one episode")
    ax.legend(loc="upper right", fontsize=8)
    if env_id.startswith("Fetch"):
        obs = episode["obs"]
        ax_pos.plot(t, np.linalg.norm(obs[:, 3:6] - obs[:, :3], axis=1), label="gripper-object distance (m)")
        ax_pos.plot(t, obs[:, 5] - obs[0, 5], label="object height above start (m)")
    else:
        obs = episode["obs"]
        ax_pos.plot(t, obs[:, 0], label="agent")
        ax_pos.plot(t, obs[:, 2], label="object")
        ax_pos.axhline(-0.5, color="k", ls="--", lw=0.8, label="wall (agent only)")
        ax_pos.plot(t, episode["goal_pos"][:, 0], ":", color="tab:red", label="goal")
        ax_pos.set_ylabel("position")
    ax_pos.set_xlabel("step t")
    ax_pos.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    """Collect, train (or load), run one episode, score, plot."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--env", default="OneDSlide-v0", help="OneDSlide-v0 or FetchPickAndPlace-v4 (FetchPush-v4)")
    parser.add_argument("--episodes", type=int, default=None, help="training episodes (1D-Slide 400, Fetch 400)")
    parser.add_argument("--batches", type=int, default=None, help="minibatches of model training (default 5,000)")
    parser.add_argument("--model", default=None, help="model file: loaded if it exists, else written after training")
    parser.add_argument("--episode-seed", type=int, default=12345, help="reset seed of the plotted episode")
    parser.add_argument("--out", default="cai_over_time.png")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--smoke", action="store_true", help="a few seconds: 10 episodes, 50 minibatches, tiny model")
    args = parser.parse_args(argv)
    th.set_num_threads(1)
    th.manual_seed(args.seed)
    args.episodes = args.episodes or (10 if args.smoke else 400)
    args.batches = args.batches or (50 if args.smoke else 5_000)
    if args.env.startswith("Fetch"):
        if not hasattr(cai_envs, "InfluenceLabelWrapper"):
            print("cai_envs.InfluenceLabelWrapper is not available: skipping the Fetch plot")
            return
        import gymnasium_robotics

        gym.register_envs(gymnasium_robotics)

    env = make_env(args.env)
    model = train_or_load(env, args.env, args)
    scorer = CAIScorer(model, env.action_space, n_actions=64, seed=args.seed)

    scripted = fetch_picker if args.env.startswith("Fetch") else slide_pusher
    rng = np.random.default_rng(args.episode_seed)
    episode = rollout(env, scripted(rng), seed=args.episode_seed)
    scores = np.asarray(scorer(episode["obs"].astype(np.float32)))
    influence = episode["influence"].astype(bool)
    print(f"episode: {influence.sum()} of {len(influence)} states with influence, {episode['contact'].sum()} contacts")
    if influence.any() and not influence.all():
        print(f"mean CAI with influence {scores[influence].mean():.3f}, without {scores[~influence].mean():.3f}")
    plot(episode, scores, args.env, args.out)
    print(f"saved {args.out}")


if __name__ == "__main__":
    main()
