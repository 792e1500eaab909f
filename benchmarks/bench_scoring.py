"""Throughput of CAI scoring against a plain matmul workload of the same layer shapes.

Scores random states with the RL model (4 × 256 Tanh, action_dim 4, target_dim 3) at K sampled actions per state,
using all CPU cores on purpose, and times, in the same run, the bare matrix products of the same layers on the same
row batches (``torch.addmm`` on ``chunk × K`` rows, no activation, no KL). The ratio says how close scoring gets to the
machine's matmul speed. Median of several repeats, the workloads alternating so that all see the same machine load.

With more than one thread, both sides are timed in the two ways of using the cores: torch's intra-op threading (every
operation split over the threads) and chunk threads (whole chunks side by side, one torch thread each: what the
scorer does by default, ``CAIScorer(n_threads=None)``). The matmul baseline is the faster of its two, so the ratio is
against the best this machine does with these matrix products.

    python benchmarks/bench_scoring.py                      # 25- and 29-dim observations
    python benchmarks/bench_scoring.py --time-transitions 500000 --obs-dims 25
    python benchmarks/bench_scoring.py --smoke              # a few seconds, for the test-suite
"""

import argparse
import json
import os
import platform
import statistics
import time
from collections.abc import Callable, Sequence

import numpy as np
import torch as th
from common import make_model, matmul_workload, minor_page_faults
from gymnasium import spaces

from sb3_cai.influence import CAIModel, CAIScorer


def interleaved_medians(workloads: Sequence[Callable[[], object]], repeats: int) -> tuple[list[float], list[float]]:
    """
    Median wall-clock seconds of each workload, alternating them so that all see the same machine load, and the
    median number of minor page faults per call (fresh multi-MiB tensors can cost thousands; docs/performance.md).
    """
    for fn in workloads:  # warm-up (allocator, thread pool, kernels)
        fn()
    times: list[list[float]] = [[] for _ in workloads]
    faults: list[list[int]] = [[] for _ in workloads]
    for _ in range(repeats):
        for fn, bucket, fault_bucket in zip(workloads, times, faults, strict=True):
            first_fault = minor_page_faults()
            start = time.perf_counter()
            fn()
            bucket.append(time.perf_counter() - start)
            fault_bucket.append(minor_page_faults() - first_fault)
    return [statistics.median(bucket) for bucket in times], [float(statistics.median(bucket)) for bucket in faults]


def flops_per_state(model: CAIModel, n_actions: int) -> float:
    linear = [layer for layer in model.modules() if isinstance(layer, th.nn.Linear)]
    return 2.0 * n_actions * sum(layer.in_features * layer.out_features for layer in linear)


def bench_one(obs_dim: int, args: argparse.Namespace) -> dict[str, float]:
    model = make_model(obs_dim, args.action_dim, args.target_dim, tuple(args.hidden))
    space = spaces.Box(-1.0, 1.0, (args.action_dim,), dtype=np.float32)
    scorer = CAIScorer(model, space, n_actions=args.n_actions, seed=0, chunk_size=args.chunk_size)
    obs = np.random.default_rng(0).normal(size=(args.n_states, obs_dim)).astype(np.float32)
    threads, chunk = th.get_num_threads(), scorer.chunk_size
    workloads: dict[str, Callable[[], object]] = {
        "scorer": lambda: scorer(obs),
        "matmul": matmul_workload(model, args.n_states, chunk, args.n_actions),
    }
    if threads > 1:  # the default scorer runs chunk threads; also time both sides the other way
        intra_op = CAIScorer(model, space, n_actions=args.n_actions, seed=0, chunk_size=args.chunk_size, n_threads=1)
        workloads["scorer_intra_op"] = lambda: intra_op(obs)
        workloads["matmul_chunk_threads"] = matmul_workload(model, args.n_states, chunk, args.n_actions, threads)
    medians, fault_medians = interleaved_medians(list(workloads.values()), args.repeats)
    seconds = dict(zip(workloads, medians, strict=True))
    faults = dict(zip(workloads, fault_medians, strict=True))
    rates = {name: args.n_states / value for name, value in seconds.items()}
    matmul_rate = max(rates["matmul"], rates.get("matmul_chunk_threads", 0.0))
    score_rate = rates["scorer"]
    gflops = flops_per_state(model, args.n_actions) * matmul_rate / 1e9
    print(
        f"obs_dim {obs_dim:3d}  K {args.n_actions}  chunk {chunk}  threads {threads}  "
        f"scorer {score_rate:9.0f} states/s  matmul {matmul_rate:9.0f} states/s ({gflops:.0f} GFLOP/s)  "
        f"achieved/matmul {score_rate / matmul_rate:6.1%}  "
        f"500k transitions ≈ {500_000 / score_rate:.1f} s (from the rate)"
    )
    n_chunks = -(-args.n_states // chunk)
    print("    minor page faults per chunk: " + ", ".join(f"{name} {count / n_chunks:.0f}" for name, count in faults.items()))
    if threads > 1:
        print(
            f"    chunk threads: scorer {rates['scorer']:.0f}, matmul {rates['matmul_chunk_threads']:.0f} states/s;  "
            f"intra-op threads: scorer {rates['scorer_intra_op']:.0f}, matmul {rates['matmul']:.0f} states/s"
        )
    result = {
        "obs_dim": obs_dim,
        "chunk": chunk,
        "threads": threads,
        "scorer_states_per_s": score_rate,
        "matmul_states_per_s": matmul_rate,
        "matmul_gflops": gflops,
        "ratio": score_rate / matmul_rate,
        "seconds_per_500k": 500_000 / score_rate,
        "minor_page_faults_per_chunk": {name: count / n_chunks for name, count in faults.items()},
    }
    if threads > 1:
        result["scorer_intra_op_states_per_s"] = rates["scorer_intra_op"]
        result["matmul_intra_op_states_per_s"] = rates["matmul"]
        result["matmul_chunk_threads_states_per_s"] = rates["matmul_chunk_threads"]
    if args.time_transitions:
        big = np.random.default_rng(1).normal(size=(args.time_transitions, obs_dim)).astype(np.float32)
        start = time.perf_counter()
        scorer(big)
        elapsed = time.perf_counter() - start
        result["timed_transitions"], result["timed_seconds"] = args.time_transitions, elapsed
        print(f"obs_dim {obs_dim:3d}  scored {args.time_transitions} transitions in {elapsed:.1f} s")
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--obs-dims", type=int, nargs="+", default=[25, 29])
    parser.add_argument("--action-dim", type=int, default=4)
    parser.add_argument("--target-dim", type=int, default=3)
    parser.add_argument("--hidden", type=int, nargs="+", default=[256, 256, 256, 256])
    parser.add_argument("--n-actions", type=int, default=32, help="K, sampled actions per state")
    parser.add_argument("--n-states", type=int, default=20_000, help="states per timed call")
    parser.add_argument("--chunk-size", type=int, default=None, help="states per forward pass (default: scorer's auto)")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=os.cpu_count(), help="torch threads (default: all cores)")
    parser.add_argument("--time-transitions", type=int, default=0, help="also time one call on this many states")
    parser.add_argument("--smoke", action="store_true", help="tiny sizes, runs in a few seconds")
    parser.add_argument("--json", type=str, default=None, help="write the results here")
    args = parser.parse_args()
    if args.smoke:
        args.obs_dims, args.hidden, args.n_states, args.repeats, args.time_transitions = [25], [64, 64], 128, 1, 0
        args.threads = 1  # the test-suite runs it beside other processes
    th.set_num_threads(args.threads)
    print(
        f"torch {th.__version__}, {th.get_num_threads()} threads, {platform.processor() or platform.machine()}, "
        f"float32, hidden {args.hidden}, {args.n_states} states per call, median of {args.repeats}"
    )
    results = [bench_one(obs_dim, args) for obs_dim in args.obs_dims]
    if args.json:
        settings = {key: value for key, value in vars(args).items() if key != "json"}
        with open(args.json, "w") as file:
            output = {"threads": th.get_num_threads(), "torch": th.__version__, "settings": settings, "results": results}
            json.dump(output, file)


if __name__ == "__main__":
    main()
