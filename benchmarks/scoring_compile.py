"""Does ``torch.compile`` make CAI scoring faster? Eager vs compiled against the same matmul workload.

Scores one chunk of states (K = 32 uniform actions, the RL model 4 × 256 Tanh on 25-dim observations) with the eager
path (``CAIModel.forward_expanded`` + ``kl_to_mixture``) and with the same function compiled by ``torch.compile``
(inductor's C++ backend; needs a C++ compiler), and times, interleaved in the same process, the bare ``addmm`` calls
of the same layer shapes (as ``bench_scoring.py`` does). Prints the achieved / matmul throughput of both.

    python benchmarks/scoring_compile.py                       # mode "default", one thread
    python benchmarks/scoring_compile.py --mode max-autotune   # C++ GEMM templates with fused epilogues
"""

import argparse
import statistics
import time
from collections.abc import Callable

import torch as th

from sb3_cai.influence import CAIModel
from sb3_cai.influence.kl import kl_to_mixture


def median_seconds(fn: Callable[[], object], calls: int = 20, repeats: int = 5) -> float:
    """Median over ``repeats`` of the mean seconds per call of ``fn``."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(calls):
            fn()
        times.append((time.perf_counter() - start) / calls)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--mode", default="default", help="torch.compile mode")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--chunk", type=int, default=128, help="states per call")
    args = parser.parse_args()
    th.set_num_threads(args.threads)
    th.manual_seed(0)
    model = CAIModel(25, 4, 3, hidden_sizes=(256,) * 4)
    model.train()
    with th.no_grad():  # realistic (non-initial) BatchNorm statistics
        model(th.randn(4096, 25) * 2 + 1, th.rand(4096, 4) * 2 - 1)
    model.eval()
    n_actions = 32
    obs, actions = th.randn(args.chunk, 25), th.rand(args.chunk, n_actions, 4) * 2 - 1

    def score(o: th.Tensor, a: th.Tensor) -> th.Tensor:
        return kl_to_mixture(*model.forward_expanded(o, a), validate=False).mean(1)

    shapes = [(29, 256), (256, 256), (256, 256), (256, 256), (256, 6)]
    weights = [(th.randn(n_in, n_out) / n_in**0.5, th.zeros(n_out)) for n_in, n_out in shapes]
    x0 = th.randn(args.chunk * n_actions, 29)

    def matmul() -> th.Tensor:
        x = x0
        for weight, bias in weights:
            x = th.addmm(bias, x, weight)
        return x

    with th.inference_mode():
        reference = score(obs, actions)
        start = time.perf_counter()
        compiled = th.compile(score, mode=args.mode, dynamic=False)
        difference = (compiled(obs, actions) - reference).abs().max().item()
        print(f"compile ({args.mode}): {time.perf_counter() - start:.1f} s, max |compiled - eager| = {difference:.2e}")
        ratios = []
        for _ in range(3):
            eager_s = median_seconds(lambda: score(obs, actions))
            compiled_s = median_seconds(lambda: compiled(obs, actions))
            matmul_s = median_seconds(matmul)
            ratios.append((matmul_s / eager_s, matmul_s / compiled_s))
    eager = statistics.median(r[0] for r in ratios)
    comp = statistics.median(r[1] for r in ratios)
    setting = f"{args.threads} thread(s), chunk {args.chunk}"
    print(f"achieved / matmul throughput: eager {eager:.3f}, compiled {comp:.3f} ({setting})")


if __name__ == "__main__":
    main()
