"""Where a scoring chunk's time goes: the pieces that docs/performance.md ("Scoring") discusses, timed one by one.

On one chunk of the RL model (4 × 256 Tanh, K = 32, 64 states = 2,048 rows, float32, one thread by default), the
median time and the median number of minor page faults per call of:

- the two activations on a (rows × 256) tensor: torch's ``tanh_`` and ``sigmoid_`` (the sigmoid form's activation);
- the batched query ``sb3_cai.influence.fast.BatchedForward`` without and with a workspace (``new_workspace``), under
  ``torch.inference_mode`` and ``BatchedForward.weights_cached()`` as the scorer calls it;
- the ½(upper + lower) KL estimate in the log-space form (the reference ``sb3_cai.influence.kl.kl_var_prod``) and in
  the no-log form the scorer takes (``sb3_cai.influence.fast.mixture_bounds_no_grad``);
- whole ``CAIScorer`` calls, per chunk, with the pooled buffers and without them (``ScorerWithoutPool``);
- the plain matmul workload of ``bench_scoring.py`` (``common.matmul_workload``) on the same chunk (the baseline).

Whether fresh layer outputs page-fault depends on the allocator's state, i.e. on what else the process allocates: a
lone ``BatchedForward`` call in this script may show none, the scorer without its pool hundreds per chunk; with the
workspace it is 0.

    python benchmarks/scoring_breakdown.py                 # one thread, 300 calls each
    python benchmarks/scoring_breakdown.py --smoke         # seconds; run by the tests
"""

import argparse
import platform
import statistics
import time
from collections.abc import Callable

import numpy as np
import torch as th
from common import make_model, matmul_workload, minor_page_faults
from gymnasium import spaces

from sb3_cai.influence import CAIScorer
from sb3_cai.influence.fast import BatchedForward, mixture_bounds_no_grad
from sb3_cai.influence.kl import kl_var_prod


def time_call(fn: Callable[[], object], repeats: int) -> tuple[float, float]:
    """Median milliseconds and median minor page faults per call of ``fn`` (after one warm-up call)."""
    fn()
    times, faults = [], []
    for _ in range(repeats):
        first_fault = minor_page_faults()
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
        faults.append(minor_page_faults() - first_fault)
    return 1e3 * statistics.median(times), float(statistics.median(faults))


class ScorerWithoutPool(CAIScorer):
    """The scorer as it was before the pooled buffers: every chunk's forward pass allocates fresh layer outputs."""

    def _forward(self, obs: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        assert self._batched is not None
        return self._batched(obs, actions)


def log_space_var_prod(mean: th.Tensor, var: th.Tensor) -> th.Tensor:
    """½(U + L) from the log-space pairwise terms and ``logsumexp`` (the reference, also used with autograd)."""
    return kl_var_prod(mean, var)


def no_log_var_prod(mean: th.Tensor, var: th.Tensor) -> th.Tensor:
    """½(U + L) from the sums with known scales (the form scoring takes without autograd)."""
    upper, lower = mixture_bounds_no_grad(mean, var)
    return upper.add_(lower).mul_(0.5)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--obs-dim", type=int, default=25)
    parser.add_argument("--hidden", type=int, nargs="+", default=[256, 256, 256, 256])
    parser.add_argument("--n-actions", type=int, default=32, help="K")
    parser.add_argument("--chunk", type=int, default=64, help="states per chunk")
    parser.add_argument("--repeats", type=int, default=300)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--smoke", action="store_true", help="tiny sizes, a few seconds")
    args = parser.parse_args()
    if args.smoke:
        args.hidden, args.chunk, args.repeats = [64, 64], 8, 5
    th.set_num_threads(args.threads)
    model = make_model(args.obs_dim, 4, 3, tuple(args.hidden))
    rows = args.chunk * args.n_actions
    gen = th.Generator().manual_seed(0)
    obs = th.randn(args.chunk, args.obs_dim, generator=gen)
    actions = th.rand(args.chunk, args.n_actions, 4, generator=gen) * 2 - 1
    pre_activation = th.randn(rows, max(args.hidden), generator=gen) * 1.5
    scratch = pre_activation.clone()
    batched = BatchedForward(model)
    workspace = batched.new_workspace(rows)

    def activation(name: str) -> Callable[[], object]:
        return lambda: getattr(scratch.copy_(pre_activation), name)()

    with th.inference_mode(), batched.weights_cached():
        mean, var = batched(obs, actions)
        pieces: dict[str, Callable[[], object]] = {
            "tanh_ (rows × width)": activation("tanh_"),
            "sigmoid_ (rows × width)": activation("sigmoid_"),
            "BatchedForward, fresh outputs": lambda: batched(obs, actions),
            "BatchedForward, workspace": lambda: batched(obs, actions, workspace=workspace),
            "KL ½(U + L), log-space form": lambda: log_space_var_prod(mean, var),
            "KL ½(U + L), no-log form": lambda: no_log_var_prod(mean, var),
        }
        results = {name: time_call(fn, args.repeats) for name, fn in pieces.items()}
    # Whole scorer calls (sampling, checks and the scorer's own allocations included), reported per chunk: whether
    # fresh layer outputs fault depends on what else the process allocates, which is what these calls reproduce.
    n_chunks = 16
    many = np.random.default_rng(0).normal(size=(args.chunk * n_chunks, args.obs_dim)).astype(np.float32)
    space = spaces.Box(-1.0, 1.0, (4,), dtype=np.float32)
    for name, cls in (("CAIScorer, pooled buffers", CAIScorer), ("CAIScorer without the pool", ScorerWithoutPool)):
        scorer = cls(model, space, n_actions=args.n_actions, seed=0, chunk_size=args.chunk, n_threads=1)
        ms, faults = time_call(lambda scorer=scorer: scorer(many), max(1, args.repeats // n_chunks))
        results[f"{name} (per chunk)"] = (ms / n_chunks, faults / n_chunks)
    results["matmul workload (baseline)"] = time_call(
        matmul_workload(model, args.chunk, args.chunk, args.n_actions), args.repeats
    )
    print(
        f"torch {th.__version__}, {th.get_num_threads()} thread(s), {platform.processor() or platform.machine()}, "
        f"hidden {args.hidden}, chunk {args.chunk} states × K {args.n_actions} = {rows} rows, median of {args.repeats}"
    )
    print(f"{'piece':40s} {'ms per call':>12s} {'minor faults per call':>22s}")
    for name, (ms, faults) in results.items():
        print(f"{name:40s} {ms:12.3f} {faults:22.0f}")


if __name__ == "__main__":
    main()
