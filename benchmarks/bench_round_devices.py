"""What a CAI model round costs on the CPU and on a GPU (``cai.device``), and what that makes per training episode.

A round of the ``-es`` presets trains the forward model (4 × 256 Tanh, minibatches of 500, FetchPickAndPlace's sizes)
and rescores the buffer (K = 32 sampled actions per state). This script times, on each device in ``--devices``
(``cuda`` is skipped where torch sees no GPU), in one process:

- ``ms_per_minibatch``: one Adam step of :class:`~sb3_cai.influence.CAIModelTrainer` (median of ``--repeats`` timed
  blocks of ``--batches`` minibatches, after a warm-up block);
- ``us_per_transition``: :class:`~sb3_cai.influence.CAIScorer` on ``--states`` states (median of ``--repeats``);
- ``round_s_per_episode``: ``minibatches_per_episode × ms_per_minibatch + transitions_per_episode ×
  us_per_transition``, the model-round work a training episode carries. The defaults are FetchPickAndPlace's
  ``cai-all-es`` run: 45 minibatches per episode (the -es rounds' 45–48 % of the paper's 100 per episode) and 1,000
  rescored transitions per episode (newest 1,000 episodes every 100 episodes, a full rescore every 1,000): change
  them with ``--minibatches-per-episode`` and ``--transitions-per-episode``.

``--precision`` and ``--fused-adam`` are the trainer's ``precision`` and ``fused`` (``cai.model_precision``,
``cai.model_fused_adam``): ``--precision auto`` trains under bfloat16 autocast where the device has it natively (AVX-512
BF16 or AMX CPUs, recent GPUs) and in float32 elsewhere; the report says what each device used.

With the agent's own seconds per episode (``--agent-seconds``, default 0.7: the agent process of a pipelined
``cai-all-es`` run on 2 cores, docs/performance.md) it prints the pipelined run's bound ``max(agent, round)`` per
episode on each device: the pipeline hides the smaller of the two.

    python benchmarks/bench_round_devices.py --json round_devices.json        # cpu and, where there is one, cuda
    python benchmarks/bench_round_devices.py --smoke                          # seconds; run by the test suite
"""

from __future__ import annotations

import argparse
import json
import platform
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from bench_buffer_sampling import median_time
from gymnasium import spaces

from sb3_cai.influence import CAIModel, CAIModelTrainer, CAIScorer


def synchronized(fn: Callable[[], object], device: th.device) -> Callable[[], None]:
    """``fn`` followed by a device synchronization: CUDA kernels run asynchronously, and without the sync the clock
    would stop before they finish (each timed call then also starts on an idle device)."""

    def call() -> None:
        fn()
        if device.type == "cuda":
            th.cuda.synchronize(device)

    return call


def measure(device_name: str, args: argparse.Namespace) -> dict[str, float]:
    """The figures of one device (see the module docstring).

    :param device_name: ``cpu`` or ``cuda``.
    :param args: The command line.
    """
    device = th.device(device_name)
    rng = np.random.default_rng(0)
    n = args.transitions
    obs = rng.normal(size=(n, args.obs_dim)).astype(np.float32)
    actions = rng.uniform(-1.0, 1.0, size=(n, args.action_dim)).astype(np.float32)
    delta_goal = (0.01 * rng.normal(size=(n, args.target_dim))).astype(np.float32)
    th.manual_seed(0)
    model = CAIModel(args.obs_dim, args.action_dim, args.target_dim, hidden_sizes=tuple(args.hidden), target_scale=50.0)
    trainer = CAIModelTrainer(
        model, batch_size=args.batch_size, device=device, seed=0, precision=args.precision, fused=args.fused_adam
    )
    fit = synchronized(lambda: trainer.fit(obs, actions, delta_goal, args.batches), device)
    train = median_time(fit, args.repeats, warmup=1)
    model.eval()
    scorer = CAIScorer(model, spaces.Box(-1.0, 1.0, (args.action_dim,), np.float32), n_actions=args.n_actions, seed=0)
    states = obs[: args.states]
    score = median_time(synchronized(lambda: scorer(states), device), args.repeats, warmup=1)
    ms_per_minibatch = 1e3 * train / args.batches
    us_per_transition = 1e6 * score / states.shape[0]
    round_s = args.minibatches_per_episode * ms_per_minibatch / 1e3
    round_s += args.transitions_per_episode * us_per_transition / 1e6
    return {
        "precision": trainer.precision,
        "fused_adam": trainer.fused,
        "ms_per_minibatch": ms_per_minibatch,
        "us_per_transition": us_per_transition,
        "round_s_per_episode": round_s,
        "pipelined_bound_s_per_episode": max(args.agent_seconds, round_s),
        "synchronous_s_per_episode": args.agent_seconds + round_s,
    }


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Command line (see the module docstring).

    :param argv: Arguments (default ``sys.argv[1:]``).
    :return: The report, as printed and written with ``--json``.
    """
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--devices", nargs="+", default=["cpu", "cuda"], choices=["cpu", "cuda"])
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads (a run's worker has one core)")
    parser.add_argument("--obs-dim", type=int, default=25, help="FetchPickAndPlace: 25")
    parser.add_argument("--action-dim", type=int, default=4)
    parser.add_argument("--target-dim", type=int, default=3)
    parser.add_argument("--hidden", type=int, nargs="+", default=[256, 256, 256, 256])
    parser.add_argument("--batch-size", type=int, default=500)
    parser.add_argument(
        "--precision", default="float32", choices=["float32", "bfloat16", "auto"], help="the trainer's (cai.model_precision)"
    )
    parser.add_argument("--fused-adam", action="store_true", help="Adam's fused implementation (cai.model_fused_adam)")
    parser.add_argument("--n-actions", type=int, default=32, help="K of the scorer")
    parser.add_argument("--transitions", type=int, default=100_000, help="transitions the minibatches are drawn from")
    parser.add_argument("--batches", type=int, default=200, help="minibatches per timed block")
    parser.add_argument("--states", type=int, default=20_000, help="states per timed scoring call")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--minibatches-per-episode", type=float, default=45.0)
    parser.add_argument("--transitions-per-episode", type=float, default=1_000.0)
    parser.add_argument("--agent-seconds", type=float, default=0.7, help="the agent process's seconds per episode")
    parser.add_argument("--smoke", action="store_true", help="tiny sizes, seconds")
    parser.add_argument("--json", type=Path, help="write the report here")
    args = parser.parse_args(argv)
    if args.smoke:
        args.hidden, args.transitions, args.batches, args.states, args.repeats = [32, 32], 2_000, 5, 200, 1
    th.set_num_threads(args.threads)
    devices = [name for name in args.devices if name != "cuda" or th.cuda.is_available()]
    skipped = [name for name in args.devices if name not in devices]
    gpu = th.cuda.get_device_name(0) if "cuda" in devices else None
    print(
        f"torch {th.__version__}, {th.get_num_threads()} CPU threads, {platform.processor() or platform.machine()}"
        + (f", GPU {gpu}" if gpu else "")
        + (f"; skipped (no GPU): {', '.join(skipped)}" if skipped else "")
    )
    results = {name: measure(name, args) for name in devices}
    for name, figures in results.items():
        print(
            f"{name:5s} {figures['precision']:8s} {figures['ms_per_minibatch']:7.3f} ms per minibatch of {args.batch_size}  "
            f"{figures['us_per_transition']:7.2f} µs per rescored transition  "
            f"round work {figures['round_s_per_episode']:.3f} s per episode  "
            f"pipelined ≥ {figures['pipelined_bound_s_per_episode']:.3f}, synchronous "
            f"{figures['synchronous_s_per_episode']:.3f} s per episode (agent {args.agent_seconds} s)"
        )
    report: dict[str, Any] = {
        "torch": th.__version__,
        "cpu": platform.processor() or platform.machine(),
        "gpu": gpu,
        "settings": {key: value for key, value in vars(args).items() if key not in ("json", "smoke")},
        "devices": results,
    }
    if args.json:
        args.json.write_text(json.dumps(report, indent=1))
    return report


if __name__ == "__main__":
    main()
