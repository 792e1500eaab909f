"""Cost of exact influence labels: median ms per labelled step vs an unlabelled step, on one core.

Three copies of each env step in the same loop with the same actions: plain, labelled (the defaults), and labelled
without the probe cut-off (``probe_cutoff=False``, the labels are the same), so that the columns are measured under the
same machine load. The target is 10 ms per labelled step on one core.

Usage::

    python benchmarks/bench_labels.py            # 20 random-policy episodes per env
    python benchmarks/bench_labels.py --smoke    # a few steps per env, for CI
    python benchmarks/bench_labels.py --policy approach   # scripted approaches (many near/positive states)

Pin to one core with ``taskset -c 0`` for clean numbers.
"""

import argparse
import json
import os

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import time  # noqa: E402

import gymnasium as gym  # noqa: E402
import gymnasium_robotics  # noqa: E402
import numpy as np  # noqa: E402
from cai_envs.influence_labels import InfluenceLabelWrapper  # noqa: E402

gym.register_envs(gymnasium_robotics)

ENV_IDS = ("FetchPickAndPlace-v4", "FetchPush-v4", "cai_envs:FetchRotTable-v0")


def _action(policy: str, obs: dict[str, np.ndarray], rng: np.random.Generator) -> np.ndarray:
    if policy == "random":
        return rng.uniform(-1, 1, 4)
    obj, grip = obs["achieved_goal"], obs["observation"][:3]
    a = np.zeros(4)
    a[:3] = np.clip((obj + rng.normal(0, 0.03, 3) - grip) * 10, -1, 1)
    a[3] = rng.uniform(-1, 1)
    return a


def bench(env_id: str, n_episodes: int, n_steps: int, policy: str) -> dict[str, float]:
    """Time plain and labelled steps of one env; return medians (ms), positive rate and screened fraction.

    :param env_id: gymnasium id.
    :param n_episodes: episodes to run.
    :param n_steps: steps per episode.
    :param policy: ``"random"`` (uniform actions) or ``"approach"`` (noisy scripted approach to the object).
    """
    plain, labelled = gym.make(env_id), InfluenceLabelWrapper(gym.make(env_id))
    uncut = InfluenceLabelWrapper(gym.make(env_id), probe_cutoff=False)
    rng = np.random.default_rng(0)
    t_plain, t_label, c_plain, c_label, c_uncut, positives, screened = [], [], [], [], [], 0, 0
    for episode in range(n_episodes):
        obs, _ = plain.reset(seed=episode)
        labelled.reset(seed=episode)
        uncut.reset(seed=episode)
        for _ in range(n_steps):
            action = _action(policy, obs, rng)
            c0, t0 = time.thread_time(), time.perf_counter()
            obs, *_ = plain.step(action)
            c1, t1 = time.thread_time(), time.perf_counter()
            *_, info = labelled.step(action)
            c2, t2 = time.thread_time(), time.perf_counter()
            *_, info_uncut = uncut.step(action)
            c3 = time.thread_time()
            if info_uncut["has_influence"] != info["has_influence"]:
                raise AssertionError(f"{env_id}: the probe cut-off changed a label (episode {episode})")
            t_plain.append(t1 - t0)
            t_label.append(t2 - t1)
            c_plain.append(c1 - c0)
            c_label.append(c2 - c1)
            c_uncut.append(c3 - c2)
            positives += info["has_influence"]
            screened += labelled.last_probe_positions is None
    n = len(t_plain)
    n_substeps = int(labelled.unwrapped.n_substeps)  # type: ignore[attr-defined]
    return {
        "steps": n,
        "plain_ms": 1e3 * float(np.median(t_plain)),
        "label_ms": 1e3 * float(np.median(t_label)),
        "label_mean_ms": 1e3 * float(np.mean(t_label)),
        "plain_cpu_ms": 1e3 * float(np.median(c_plain)),
        "label_cpu_ms": 1e3 * float(np.median(c_label)),
        "label_cpu_mean_ms": 1e3 * float(np.mean(c_label)),
        "uncut_cpu_mean_ms": 1e3 * float(np.mean(c_uncut)),
        "probes_per_step": labelled.n_probe_steps / n,
        "probe_substeps_per_step": labelled.n_probe_substeps / n / n_substeps,
        "uncut_substeps_per_step": uncut.n_probe_substeps / n / n_substeps,
        "positive_rate": positives / n,
        "screened": screened / n,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--smoke", action="store_true", help="a few steps per env (seconds)")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--policy", choices=("random", "approach"), default="random")
    parser.add_argument("--json", type=str, default=None, help="write the results here")
    args = parser.parse_args()
    n_episodes, n_steps = (1, 10) if args.smoke else (args.episodes, 50)
    print(f"policy={args.policy}, {n_episodes} episode(s) x {n_steps} steps per env, pid {os.getpid()}")
    print(
        f"{'env':26s} {'steps':>5s} | {'wall: plain':>11s} {'ms per labelled step':>20s} {'mean':>6s} |"
        f" {'cpu: plain':>10s} {'labelled':>8s} {'mean':>6s} {'no cut-off mean':>15s} |"
        f" {'probe steps':>11s} {'no cut-off':>10s} {'positives':>9s} {'screened':>8s}"
    )
    results = {}
    for env_id in ENV_IDS:
        r = results[env_id] = bench(env_id, n_episodes, n_steps, args.policy)
        print(
            f"{env_id:26s} {r['steps']:5d} | {r['plain_ms']:11.2f} {r['label_ms']:20.2f} {r['label_mean_ms']:6.2f} |"
            f" {r['plain_cpu_ms']:10.2f} {r['label_cpu_ms']:8.2f} {r['label_cpu_mean_ms']:6.2f}"
            f" {r['uncut_cpu_mean_ms']:15.2f} |"
            f" {r['probe_substeps_per_step']:11.2f} {r['uncut_substeps_per_step']:10.2f} {r['positive_rate']:9.2%}"
            f" {r['screened']:8.1%}"
        )
    print("ms = milliseconds per env step, medians unless 'mean'; wall = perf_counter, cpu = this thread's CPU time")
    print("labelled step = contact screen + probes (early exit, cut-off) + the real step with per-substep contact checks")
    print("probe steps = simulated probe substeps per labelled step / substeps per step; target: <= 10 ms per labelled step")
    if args.json:
        with open(args.json, "w") as file:
            json.dump({"policy": args.policy, "episodes": n_episodes, "steps_per_episode": n_steps, "results": results}, file)


if __name__ == "__main__":
    main()
