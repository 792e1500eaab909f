"""What an active action costs next to the env step it replaces the policy's action in.

Active exploration (``cai.active``) scores K = 32 candidate actions for the current state of every env at each step
where it acts (with probability ε = 0.3): one tiny batch through the forward model. This prints, side by side in one
process (medians of ``--repeats`` calls of the CPU time they take, torch on one thread):

- ``env_step``: one ``step()`` of the env (FetchPickAndPlace-v4 by default: 20 MuJoCo substeps);
- ``active_decision``: :meth:`~sb3_cai.callbacks.ActiveExplorationCallback.select_active` for ``n_envs`` states
  (candidates drawn, scored, argmax), with the paper's model (4 × 256 tanh, input BatchNorm), eager and with
  ``cai.active_compile`` (``torch.compile``; each number of states is compiled before the timing, its compile time
  printed);
- ``hidden_layers_floor``: the states' ``K`` rows through the model's hidden layers after the first (each a matrix
  product and the activation), the arithmetic that no implementation of the decision avoids;
- their ratio, and the expected share of a step, ``ε · active_decision / env_step``.

The measurements alternate in ``--rounds`` rounds and each figure is the median of its rounds' medians, so that a
change of the machine's speed during the run hits all of them alike.

Usage::

    python benchmarks/bench_active_exploration.py                    # FetchPickAndPlace-v4, n_envs 1 and 4
    python benchmarks/bench_active_exploration.py --json results/performance/active_exploration_compiled_run1.json
    python benchmarks/bench_active_exploration.py --smoke            # a few calls (used by the tests)
    python benchmarks/bench_active_exploration.py --no-compiled      # eager only (no C++ compiler needed)
"""

import argparse
import json
import platform
import time
from collections.abc import Callable
from functools import partial
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces

from sb3_cai.callbacks import ActiveExplorationCallback
from sb3_cai.influence.model import CAIModel
from sb3_cai.influence.scorer import CAIScorer
from sb3_cai.training import ensure_env_registered


def median_seconds(fn: Callable[[], Any], repeats: int, warmup: int = 20) -> float:
    """Median CPU time of the calling thread per ``fn()`` over ``repeats`` calls, after ``warmup`` calls: with torch on
    one thread the whole call runs in it, and CPU time, unlike wall clock, does not count the time other processes
    on the machine held the core."""
    for _ in range(warmup):
        fn()
    times = np.empty(repeats)
    for i in range(repeats):
        start = time.thread_time()
        fn()
        times[i] = time.thread_time() - start
    return float(np.median(times))


def hidden_layers_floor(model: CAIModel, rows: int) -> Callable[[], None]:
    """The arithmetic no implementation of a decision avoids: ``rows`` (states × K) through the model's hidden layers
    after the first (matrix product with bias, then the activation in place), without autograd."""
    layers = [(layer.weight.detach(), layer.bias.detach()) for layer in model.hidden[1:]]  # type: ignore[union-attr]
    x = th.rand(rows, layers[0][0].shape[1]) if layers else th.rand(rows, 1)

    def run() -> None:
        with th.inference_mode():
            for weight, bias in layers:
                th.addmm(bias, x, weight.t()).sigmoid_()

    return run


def measure(env_id: str, n_envs_list: list[int], repeats: int, eps: float, rounds: int, compiled: bool) -> dict[str, Any]:
    """The figures for one env (see the module docstring): ``rounds`` alternating rounds of every measurement, each
    figure the median of its rounds' medians."""
    env = gym.make(ensure_env_registered(env_id))
    obs, _ = env.reset(seed=0)

    def step() -> None:
        nonlocal obs
        obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            obs, _ = env.reset()

    obs_space, action_space = env.observation_space, env.action_space
    assert isinstance(obs_space, spaces.Dict) and isinstance(action_space, spaces.Box)
    obs_dim = int(np.prod(obs_space["observation"].shape))  # type: ignore[arg-type]
    action_dim = int(np.prod(action_space.shape))
    target_dim = int(np.prod(obs_space["achieved_goal"].shape))  # type: ignore[arg-type]
    th.manual_seed(0)
    model = CAIModel(obs_dim, action_dim, target_dim, target_scale=50.0).eval()  # at rest as in a run
    unit_box = spaces.Box(-1.0, 1.0, (action_dim,), np.float32)
    scorers = {"eager": CAIScorer(model, unit_box, seed=0)}
    if compiled:
        scorers["compiled"] = CAIScorer(model, unit_box, seed=0, compile_actions=True)
    callback = ActiveExplorationCallback(eps=eps, seed=0)
    rng = np.random.default_rng(0)
    states = {n_envs: rng.normal(size=(n_envs, obs_dim)).astype(np.float32) for n_envs in n_envs_list}
    compile_s: dict[str, float] = {}
    not_compiled = None
    if compiled:
        try:
            for n_envs in n_envs_list:  # each number of states compiles once, before anything is timed
                start = time.perf_counter()
                callback.select_active(scorers["compiled"], states[n_envs])
                compile_s[str(n_envs)] = time.perf_counter() - start
        except RuntimeError as error:  # no C++ compiler, say: the eager figures are still worth having
            not_compiled = str(error)
            del scorers["compiled"]
    env_steps: list[float] = []
    times: dict[tuple[str, int], list[float]] = {(mode, n): [] for mode in [*scorers, "floor"] for n in n_envs_list}
    for _ in range(rounds):  # alternating, so that a change of the machine's speed hits every figure alike
        env_steps.append(median_seconds(step, repeats))
        for n_envs in n_envs_list:
            for mode, scorer in scorers.items():
                decide = partial(callback.select_active, scorer, states[n_envs])
                times[mode, n_envs].append(median_seconds(decide, repeats))
            times["floor", n_envs].append(
                median_seconds(hidden_layers_floor(model, n_envs * scorers["eager"].n_actions), repeats)
            )
    env_step = float(np.median(env_steps))
    decisions: dict[str, dict[str, Any]] = {}
    for mode in scorers:
        for n_envs in n_envs_list:
            seconds = float(np.median(times[mode, n_envs]))
            decisions[str(n_envs) if mode == "eager" else f"{n_envs}, {mode}"] = {
                "active_decision_s": seconds,
                "rounds_s": times[mode, n_envs],
                "ratio_to_env_step": seconds / (env_step * n_envs),
                "expected_share_of_step": eps * seconds / (env_step * n_envs + eps * seconds),
                **({"compile_s": compile_s[str(n_envs)]} if mode == "compiled" else {}),
                **({"hidden_layers_floor_s": float(np.median(times["floor", n_envs]))} if mode == "eager" else {}),
            }
    result = {"env": env_id, "eps": eps, "env_step_s": env_step, "env_step_rounds_s": env_steps, "n_envs": decisions}
    if not_compiled is not None:
        result["not_compiled"] = not_compiled
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="FetchPickAndPlace-v4")
    parser.add_argument("--n-envs", nargs="+", type=int, default=[1, 4])
    parser.add_argument("--repeats", type=int, default=2_000)
    parser.add_argument("--eps", type=float, default=0.3, help="share of steps with an active action")
    parser.add_argument("--rounds", type=int, default=3, help="alternating rounds of every measurement")
    parser.add_argument(
        "--no-compiled", dest="compiled", action="store_false", help="leave out cai.active_compile (torch.compile)"
    )
    parser.add_argument("--json", default=None, help="write the figures here")
    parser.add_argument("--smoke", action="store_true", help="a few calls on 1D-Slide")
    args = parser.parse_args()
    th.set_num_threads(1)
    if args.smoke:
        args.env, args.repeats, args.rounds = "OneDSlide-v0", 20, 1
    result = measure(args.env, args.n_envs, args.repeats, args.eps, args.rounds, args.compiled)
    result["machine"] = {"processor": platform.processor() or platform.machine(), "torch": th.__version__}
    print(
        f"{result['env']}: env step {result['env_step_s'] * 1e6:.0f} µs "
        f"(median of {args.rounds} rounds of {args.repeats} calls)"
    )
    for n_envs, figures in result["n_envs"].items():
        compiled = f" (compiled in {figures['compile_s']:.1f} s)" if "compile_s" in figures else ""
        if "hidden_layers_floor_s" in figures:
            compiled = f"; the hidden layers after the first alone {figures['hidden_layers_floor_s'] * 1e6:.0f} µs"
        print(
            f"  n_envs {n_envs}: active decision {figures['active_decision_s'] * 1e6:.0f} µs = "
            f"{figures['ratio_to_env_step']:.2f} × the env steps; at ε = {args.eps} "
            f"{100 * figures['expected_share_of_step']:.1f} % of a step{compiled}"
        )
    if "not_compiled" in result:
        print(f"  compiled: not measured ({result['not_compiled']})")
    if args.json:
        with open(args.json, "w") as file:
            json.dump(result, file, indent=1)


if __name__ == "__main__":
    main()
