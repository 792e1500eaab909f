"""The fast paths of scoring: the same numbers as the reference in :mod:`~sb3_cai.influence.model` and
:mod:`~sb3_cai.influence.kl`, up to rounding, in fewer and cheaper operations.

Scoring queries the forward model for ``K`` actions per state and takes the KL estimate over every state's ``K × K``
pairs, and the whole replay buffer is rescored after every model round. These are the pieces that
:class:`~sb3_cai.influence.scorer.CAIScorer` runs, without autograd:

- :class:`BatchedForward`: ``CAIModel.forward`` on each observation repeated ``K`` times, computed with the
  observation's share of the first layer once per observation, a Tanh network in its sigmoid form, both heads in one
  product, derived weights computed once per scoring call and reusable activation buffers.
- :func:`kl_to_mixture_no_grad`: the ½(U + L) bounds from sums of exponentials whose largest term is known in closed
  form, so that they need no max-shift and no logarithm per pair and dimension.
- :class:`CompiledActionScores`: an active decision's forward pass and KL estimate in one ``torch.compile`` graph
  (``cai.active_compile``).
- :func:`fill_chunks`: chunks scored side by side on worker threads with one torch thread each, because torch's
  intra-op threading of the small per-chunk operations scales poorly (docs/performance.md).

``tests/test_influence_fast.py`` checks the first two against the reference (float64 to rounding, saturated units,
variances from 1e-8 to 1e3, D = 1 to 65).
"""

import math
import queue
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future
from contextlib import contextmanager
from functools import partial

import numpy as np
import torch as th
from torch import nn
from torch.nn import functional as F
from torch.nn.utils import parametrize

from sb3_cai.influence.kl import KLApproximation, kl_to_mixture
from sb3_cai.influence.model import CAIModel
from sb3_cai.influence.utils import single_torch_thread_pool

_INPLACE_ACTIVATIONS: dict[type[nn.Module], Callable[[th.Tensor], th.Tensor]] = {
    nn.Tanh: th.Tensor.tanh_,
    nn.ReLU: th.Tensor.relu_,
}


def _activate(activation: nn.Module, x: th.Tensor) -> th.Tensor:
    """Apply ``activation``, in place where that is known to be equivalent (saves a pass and an allocation per layer)."""
    inplace = _INPLACE_ACTIVATIONS.get(type(activation))
    return inplace(x) if inplace is not None else activation(x)


class BatchedForward:
    """
    The eval-mode query of a :class:`~sb3_cai.influence.model.CAIModel` for ``K`` actions per observation: equal to
    ``model(obs.repeat_interleave(K, 0), actions.reshape(N * K, -1))`` up to rounding, and faster.

    - ``W [s; a] + b = (W_s s + b) + W_a a``: the observation's share of the first layer is computed once for its
      ``K`` actions; the eval-mode input BatchNorm, an affine map per feature, is folded into ``W`` and ``b``.
    - A Tanh network runs in its sigmoid form: ``tanh(z) = 2 σ(2z) − 1``, so with ``g = σ(2z)`` in place of each hidden
      output ``h = 2g − 1`` the first layer takes ``2W, 2b``, every further hidden layer ``4W, 2(b − W 1)`` and the
      heads ``2W, b − W 1``. The same function with an activation that torch vectorises better (its ``sigmoid`` is
      several times faster than its ``tanh`` on AVX2 CPUs; docs/performance.md).
    - Both heads in one ``(rows × H) @ (H × 2D)`` product instead of two skinny ones.
    - Inside :meth:`weights_cached` (without autograd) these derived weights, and each spectrally normalised weight,
      are computed once instead of at every call; the derived weights are kept for later contexts until a parameter
      or buffer changes (its version counter or storage).
    - The hidden activations can go to reusable buffers (:meth:`new_workspace`, or :meth:`call_pooled`'s pool of
      them): fresh multi-MiB outputs per call can cost up to thousands of page faults each (docs/performance.md).

    The model must be in eval mode (BatchNorm's running statistics, no spectral-norm power iteration) and must not be
    changed inside :meth:`weights_cached`. Pickles and deep copies drop the pool and the cache, which are scratch.

    :param model: The forward model.
    """

    def __init__(self, model: CAIModel) -> None:
        if not isinstance(model, CAIModel):
            raise TypeError(f"BatchedForward needs a CAIModel, got {type(model).__name__}")
        self.model = model
        # The model's structure is fixed once built: its tensors are listed once (walking the modules costs more
        # than a one-state forward pass).
        self._tensors = [*model.parameters(), *model.buffers()]
        self._init_scratch()

    def _init_scratch(self) -> None:
        self._cache_depth = 0
        # The derived weights and the parameter versions they were computed from.
        self._layers: tuple[tuple[tuple[int, int], ...], list[tuple[th.Tensor, ...]]] | None = None
        # One buffer pair per thread at work, reused from call to call.
        self._workspaces: queue.SimpleQueue[tuple[th.Tensor, th.Tensor]] = queue.SimpleQueue()

    def __getstate__(self) -> dict[str, object]:
        return {"model": self.model}

    def __setstate__(self, state: dict[str, object]) -> None:
        self.__dict__.update(state)
        self._tensors = [*self.model.parameters(), *self.model.buffers()]
        self._init_scratch()

    def __call__(
        self, obs: th.Tensor, actions: th.Tensor, workspace: Sequence[th.Tensor] | None = None
    ) -> tuple[th.Tensor, th.Tensor]:
        """
        Predict the Gaussians for ``K`` actions per observation.

        :param obs: Observations of shape (N, obs_dim).
        :param actions: Actions of shape (N, K, action_dim).
        :param workspace: Optional buffers from :meth:`new_workspace` for the hidden activations (without autograd
            only). The outputs never alias them.
        :return: ``(mean, var)``, each of shape (N, K, target_dim).
        """
        self.check_inputs(obs, actions)
        buffers = None if workspace is None else self._check_workspace(workspace, actions.shape[0] * actions.shape[1], obs)
        return self.query(obs, actions, self.derived_layers(), buffers)

    def check_inputs(self, obs: th.Tensor, actions: th.Tensor) -> None:
        """
        The checks of :meth:`__call__`: shapes, and the model in eval mode.

        :param obs: Observations of shape (N, obs_dim).
        :param actions: Actions of shape (N, K, action_dim).
        """
        if obs.ndim != 2 or actions.ndim != 3 or obs.shape[0] != actions.shape[0]:
            raise ValueError(
                f"obs must be (N, obs_dim) and actions (N, K, action_dim), got {tuple(obs.shape)} and {tuple(actions.shape)}"
            )
        if self.model.training:
            raise RuntimeError("BatchedForward needs the model in eval mode (BatchNorm's running statistics)")
        self.model._check_inputs(obs, actions[:, 0])

    def query(
        self,
        obs: th.Tensor,
        actions: th.Tensor,
        layers: Sequence[Sequence[th.Tensor]],
        buffers: tuple[th.Tensor, th.Tensor] | None = None,
    ) -> tuple[th.Tensor, th.Tensor]:
        """
        The arithmetic of :meth:`__call__` on derived weights, without its checks: tensor code only, which
        ``torch.compile`` traces in one graph (:class:`CompiledActionScores`).

        :param obs: Observations of shape (N, obs_dim).
        :param actions: Actions of shape (N, K, action_dim).
        :param layers: The derived weights (:meth:`derived_layers`).
        :param buffers: Checked workspace buffers, or ``None`` for fresh outputs.
        :return: ``(mean, var)``, each of shape (N, K, target_dim).
        """
        model = self.model
        n_states, n_actions = actions.shape[:2]
        rows = n_states * n_actions
        (obs_weight, action_weight, first_bias), *hidden, (head_weight, head_bias) = layers
        obs_part = F.linear(obs, obs_weight, first_bias)  # (N, H)
        flat_actions = actions.reshape(rows, model.action_dim)
        if buffers is None:
            x = flat_actions @ action_weight
        else:
            x = th.mm(flat_actions, action_weight, out=buffers[0][: rows * action_weight.shape[1]].view(rows, -1))
        x.view(n_states, n_actions, -1).add_(obs_part.unsqueeze(1))
        # Each layer's own activation module (a user's activation class may hold per-layer parameters).
        activations: list[Callable[[th.Tensor], th.Tensor]] = (
            [th.Tensor.sigmoid_] * len(model.activations)
            if self.tanh_as_sigmoid
            else [partial(_activate, activation) for activation in model.activations]
        )
        x = activations[0](x)
        for index, ((weight, bias), activate) in enumerate(zip(hidden, activations[1:], strict=True), start=1):
            if buffers is None:
                x = F.linear(x, weight, bias)
            else:
                out = buffers[index % 2][: rows * weight.shape[0]].view(rows, -1)
                x = th.addmm(bias, x, weight.t(), out=out)
            x = activate(x)
        mean, var_head = F.linear(x, head_weight, head_bias).split(model.target_dim, dim=-1)
        var = model._variance(var_head)
        return mean.reshape(n_states, n_actions, -1), var.reshape(n_states, n_actions, -1)

    def call_pooled(self, obs: th.Tensor, actions: th.Tensor, min_rows: int) -> tuple[th.Tensor, th.Tensor]:
        """
        :meth:`__call__` with a workspace taken from (and given back to) this object's pool, safe from several threads.

        :param obs: Observations of shape (N, obs_dim).
        :param actions: Actions of shape (N, K, action_dim).
        :param min_rows: Rows that a new workspace is sized for at least (the caller's largest ``N · K``).
        """
        rows = actions.shape[0] * actions.shape[1]
        try:
            workspace = self._workspaces.get_nowait()
        except queue.Empty:
            workspace = self.new_workspace(max(rows, min_rows))
        if workspace[0].numel() < self.workspace_size(rows) or workspace[0].dtype != obs.dtype:
            workspace = self.new_workspace(rows)  # a larger K of candidates, or another dtype: replace it
        try:
            return self(obs, actions, workspace=workspace)
        finally:
            self._workspaces.put(workspace)

    def new_workspace(self, rows: int) -> tuple[th.Tensor, th.Tensor]:
        """
        Buffers for :meth:`__call__` on up to ``rows = N · K`` (state, action) pairs: two flat tensors of
        ``rows · max(hidden_sizes)`` elements in the model's dtype on its device.

        :param rows: The largest ``N · K`` they will serve.
        """
        size = self.workspace_size(rows)
        weight = self._hidden_linears()[0].weight
        return (
            th.empty(size, dtype=weight.dtype, device=weight.device),
            th.empty(size, dtype=weight.dtype, device=weight.device),
        )

    def workspace_size(self, rows: int) -> int:
        """
        Elements of each buffer of :meth:`new_workspace` for ``rows`` (state, action) pairs.

        :param rows: ``N · K``.
        """
        if not isinstance(rows, int) or isinstance(rows, bool) or rows < 1:
            raise ValueError(f"rows must be a positive integer, got {rows!r}")
        return rows * max(layer.out_features for layer in self._hidden_linears())

    @property
    def tanh_as_sigmoid(self) -> bool:
        """Whether the network runs in its sigmoid form (every hidden activation is ``nn.Tanh``)."""
        return all(type(activation) is nn.Tanh for activation in self.model.activations)

    @contextmanager
    def weights_cached(self) -> Iterator[None]:
        """
        Compute the weights derived from the parameters once instead of at every call: each spectrally normalised
        weight (``torch.nn.utils.parametrize.cached``) and, without autograd, the split, rescaled and stacked weights.
        Contexts may be nested. The derived weights outlive the context until the model's tensors change.
        """
        with parametrize.cached():
            self._cache_depth += 1
            try:
                yield
            finally:
                self._cache_depth -= 1

    def _hidden_linears(self) -> list[nn.Linear]:
        layers = [layer for layer in self.model.hidden if isinstance(layer, nn.Linear)]
        assert len(layers) == len(self.model.hidden)
        return layers

    def _check_workspace(self, workspace: Sequence[th.Tensor], rows: int, obs: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        if th.is_grad_enabled():
            raise RuntimeError("BatchedForward(workspace=...) needs torch.no_grad() or torch.inference_mode()")
        needed = self.workspace_size(rows)
        if len(workspace) != 2 or any(
            not isinstance(buffer, th.Tensor) or buffer.ndim != 1 or buffer.numel() < needed for buffer in workspace
        ):
            raise ValueError(f"workspace must be two 1-D tensors of at least {needed} elements (see new_workspace)")
        if any(buffer.dtype != obs.dtype or buffer.device != obs.device for buffer in workspace):
            raise TypeError(f"workspace must have the inputs' dtype {obs.dtype} and device {obs.device}")
        return workspace[0], workspace[1]

    def _parameter_versions(self) -> tuple[tuple[int, int], ...]:
        """The version counters of the model's parameters and buffers: every in-place change (an optimizer step,
        ``load_state_dict``) raises one, so equal versions mean equal weights."""
        return tuple((tensor.data_ptr(), tensor._version) for tensor in self._tensors)

    def derived_layers(self) -> list[tuple[th.Tensor, ...]]:
        """The weights :meth:`query` takes: :meth:`_layers_now`, computed once per :meth:`weights_cached` context when
        autograd is off, and kept for later contexts until the parameters change (an active action scores one state
        per call: recomputing the derived weights each time would cost more than the forward pass)."""
        if self._cache_depth == 0 or th.is_grad_enabled():
            return self._layers_now()
        versions = self._parameter_versions()
        cached = self._layers
        if cached is not None and cached[0] == versions:
            return cached[1]
        # Several scoring threads may get here at once: each computes the same weights.
        layers = self._layers_now()
        self._layers = (versions, layers)
        return layers

    def _layers_now(self) -> list[tuple[th.Tensor, ...]]:
        """``(W_s, W_a^T, b)`` of the first layer (the input BatchNorm folded in), ``(W, b)`` of every further hidden
        layer and of the stacked heads, in the sigmoid form for a Tanh network (see the class docstring)."""
        model = self.model
        first, *rest = self._hidden_linears()
        sigmoid_form = self.tanh_as_sigmoid
        weight: th.Tensor = first.weight
        bias: th.Tensor = first.bias
        norm = model.input_norm
        if norm is not None:
            # The eval-mode input BatchNorm is the affine map x·scale + shift, per input feature: folded into the first
            # layer, W (x·scale + shift) + b = (W·scale) x + (W shift + b), it costs nothing per call.
            assert norm.running_mean is not None and norm.running_var is not None
            scale = th.rsqrt(norm.running_var + norm.eps)
            weight, bias = weight * scale, bias - weight @ (norm.running_mean * scale)
        if sigmoid_form:
            weight, bias = 2.0 * weight, 2.0 * bias
        # The action part is transposed once here: a strided (A, H) operand is slower.
        layers: list[tuple[th.Tensor, ...]] = [(weight[:, : model.obs_dim], weight[:, model.obs_dim :].t().contiguous(), bias)]
        for layer in rest:
            weight, bias = layer.weight, layer.bias
            if sigmoid_form:
                weight, bias = 4.0 * weight, 2.0 * (bias - weight.sum(dim=1))
            layers.append((weight, bias))
        head_weight = th.cat([model.mean_head.weight, model.var_head.weight])
        head_bias = th.cat([model.mean_head.bias, model.var_head.bias])
        if sigmoid_form:
            head_weight, head_bias = 2.0 * head_weight, head_bias - head_weight.sum(dim=1)
        layers.append((head_weight, head_bias))
        return layers


# Up to this many dimensions the bounds are sums of exponentials without a shift (see mixture_bounds_no_grad).
MAX_DIMS_WITHOUT_LOGS = 64


def mixture_bounds_no_grad(
    mean: th.Tensor, var: th.Tensor, want_upper: bool = True, want_lower: bool = True
) -> tuple[th.Tensor, th.Tensor]:
    """
    ``U_k`` and ``L_k`` of :mod:`~sb3_cai.influence.kl` without autograd and without a logarithm per pair and
    dimension, for ``D <=`` :data:`MAX_DIMS_WITHOUT_LOGS`.

    Both sums of exponentials have a known largest scale, so they need no max-shift:

    - ``U_k = log K − log Σ_m exp(−KL_km)``: ``KL_km >= 0`` with ``KL_kk = 0`` exactly, so every term is ``<= 1`` and
      the sum is ``>= 1``.
    - ``L_k = log K − log Σ_m exp(H_k + log Z_km)`` with ``H_k + log Z_km = D/2 + ½ log Π_d v_kd / (v_kd + v_md) −
      ½ Σ_d (μ_kd − μ_md)² / (v_kd + v_md)``, so each term is ``e^{D/2} sqrt(Π_d r_kmd) e^{−quad/2}`` with every
      ``r ∈ (0, 1)``: no term overflows, the diagonal term is ``e^{D/2} 2^{−D/2}`` (no underflow for ``D <= 64``), and a
      term that underflows is negligible next to it.

    The (N, K, K) sums over the D dimensions are accumulated one dimension at a time with in-place updates: no
    (N, K, K, D) temporaries and no reductions over the short last axis, which are what makes the broadcast form slow.

    :param mean: Means of shape (N, K, D).
    :param var: Variances of shape (N, K, D), strictly positive.
    :param want_upper: Compute ``U``.
    :param want_lower: Compute ``L``.
    :return: ``(upper, lower)``, each (N, K); an unrequested one is an empty tensor.
    """
    if th.is_grad_enabled() and (mean.requires_grad or var.requires_grad):
        raise RuntimeError("mixture_bounds_no_grad has no autograd; use sb3_cai.influence.kl for gradients")
    n_rows, n_comp, n_dims = mean.shape
    if n_dims > MAX_DIMS_WITHOUT_LOGS:
        raise ValueError(f"mixture_bounds_no_grad needs D <= {MAX_DIMS_WITHOUT_LOGS}, got {n_dims}")
    mean_d, var_d = mean.permute(2, 0, 1).contiguous(), var.permute(2, 0, 1).contiguous()  # (D, N, K)
    shape = (n_rows, n_comp, n_comp)
    ratio_sum = mean.new_zeros(shape) if want_upper else mean.new_empty(0)  # Σ_d (v_kd + (μ_kd − μ_md)²) / v_md
    quad = mean.new_zeros(shape) if want_lower else mean.new_empty(0)  # Σ_d (μ_kd − μ_md)² / (v_kd + v_md)
    share = mean.new_ones(shape) if want_lower else mean.new_empty(0)  # Π_d v_kd / (v_kd + v_md), no log
    sq = mean.new_empty(shape)
    var_sum = mean.new_empty(shape) if want_lower else mean.new_empty(0)
    # Component k along dim 2, component m along dim 3 of the (D, N, K, K) views (made once: for one state's K
    # candidates the per-dimension views would cost more than the arithmetic).
    mu_k, mu_m, v_k, v_m = mean_d.unsqueeze(3), mean_d.unsqueeze(2), var_d.unsqueeze(3), var_d.unsqueeze(2)
    for d in range(n_dims):  # D is the (small) target size, never N or K
        th.sub(mu_k[d], mu_m[d], out=sq)
        sq.mul_(sq)
        if want_lower:
            th.add(v_k[d], v_m[d], out=var_sum)
            quad.addcdiv_(sq, var_sum)
            share.mul_(v_k[d]).div_(var_sum)
        if want_upper:
            # (v_k + (μ_k − μ_m)²) / v_m, exactly 1 for identical components
            ratio_sum.addcdiv_(sq.add_(v_k[d]), v_m[d])
    log_k = math.log(n_comp)
    upper = mean.new_empty(0)
    if want_upper:
        log_det = th.log(var).sum(dim=-1)  # (N, K)
        neg_kl = ratio_sum.sub_(n_dims).add_(log_det.unsqueeze(1) - log_det.unsqueeze(2)).mul_(-0.5)
        upper = neg_kl.exp_().sum(dim=-1).log_().neg_().add_(log_k).clamp_min_(0.0)
    lower = mean.new_empty(0)
    if want_lower:
        terms = quad.mul_(-0.5).exp_().mul_(share.sqrt_())
        lower = terms.sum(dim=-1).log_().neg_().add_(log_k - 0.5 * n_dims).clamp_min_(0.0)
    return upper, lower


def kl_to_mixture_no_grad(mean: th.Tensor, var: th.Tensor, approx: KLApproximation = "var_prod") -> th.Tensor:
    """
    :func:`~sb3_cai.influence.kl.kl_to_mixture` without autograd, from :func:`mixture_bounds_no_grad` where it applies
    (the bounds with ``D <=`` :data:`MAX_DIMS_WITHOUT_LOGS`), else from the reference. The inputs are not checked.

    :param mean: Means of shape (N, K, D).
    :param var: Variances of shape (N, K, D), strictly positive.
    :param approx: See :func:`~sb3_cai.influence.kl.kl_to_mixture`.
    :return: Tensor of shape (N, K).
    """
    if approx == "mean" or mean.shape[-1] > MAX_DIMS_WITHOUT_LOGS:
        return kl_to_mixture(mean, var, approx, validate=False)
    upper, lower = mixture_bounds_no_grad(mean, var, want_upper=approx != "lower", want_lower=approx != "upper")
    if approx == "upper":
        return upper
    if approx == "lower":
        return lower
    return upper.add_(lower).mul_(0.5)


class CompiledActionScores:
    """
    Per-candidate contributions ``KL_k`` of a few states' ``K`` candidate actions (an active decision), forward pass and
    KL estimate compiled together by ``torch.compile`` into a few fused kernels: equal to
    ``kl_to_mixture_no_grad(*batched(obs, actions), approx)`` up to rounding, at a fraction of its cost per call.

    An active decision is a tiny batch (``K = 32`` rows for one env): eager PyTorch spends most of it on the overhead
    of ~140 small operations, not on the arithmetic. The compiled graph runs the matrix products and one loop per
    fused elementwise chain. Each input shape is compiled once (the first call of a shape takes seconds); the weights
    are inputs of the graph, so a model round's new weights reuse it. Inductor on the CPU needs a C++ compiler.

    Called under ``torch.inference_mode`` with the model in eval mode, inside :meth:`BatchedForward.weights_cached`
    (as :class:`~sb3_cai.influence.scorer.CAIScorer` does). Pickles and deep copies drop the compiled graph.

    :param batched: The batched query of the model.
    :param approx: The KL estimate (see :func:`~sb3_cai.influence.kl.kl_to_mixture`).
    """

    def __init__(self, batched: BatchedForward, approx: KLApproximation = "var_prod") -> None:
        self.batched = batched
        self.approx: KLApproximation = approx
        self._compiled: Callable[..., tuple[th.Tensor, th.Tensor]] | None = None

    def __getstate__(self) -> dict[str, object]:
        return {"batched": self.batched, "approx": self.approx, "_compiled": None}

    def _scores(
        self, obs: th.Tensor, actions: th.Tensor, layers: Sequence[Sequence[th.Tensor]]
    ) -> tuple[th.Tensor, th.Tensor]:
        mean, var = self.batched.query(obs, actions, layers)
        scores = kl_to_mixture_no_grad(mean, var, self.approx)
        # The scorer's output checks, reduced in the same graph (one host sync for all of them).
        valid = th.isfinite(mean).all() & th.isfinite(var).all() & (var > 0).all() & th.isfinite(scores).all()
        return scores, valid

    def __call__(self, obs: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, bool]:
        """
        :param obs: Observations of shape (N, obs_dim), checked.
        :param actions: Candidate actions of shape (N, K, action_dim), checked.
        :return: ``(scores, valid)``: contributions of shape (N, K) and whether mean, variance and scores were all
            finite and every variance positive.
        """
        layers = self.batched.derived_layers()
        if self._compiled is None:
            self._compiled = th.compile(self._scores, dynamic=False, fullgraph=True)
        try:  # a new number of states compiles at its first call, so any call can fail to compile
            scores, valid = self._compiled(obs, actions, layers)
        except Exception as error:  # inductor's errors have many types; the first line says what failed
            first_line = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
            raise RuntimeError(
                f"torch.compile of the active decision failed ({type(error).__name__}: {first_line}); "
                "set cai.active_compile=false, or install a C++ compiler for inductor on the CPU"
            ) from error
        return scores, bool(valid)


# Chunks in flight per worker thread in fill_chunks (bounds the memory of the inputs made ahead).
_CHUNKS_IN_FLIGHT_PER_WORKER = 2


def fill_chunks(
    out: np.ndarray,
    bounds: Sequence[tuple[int, int]],
    inputs: Callable[[int, int], tuple[th.Tensor, th.Tensor]],
    evaluate: Callable[[th.Tensor, th.Tensor], np.ndarray],
    n_threads: int,
) -> None:
    """
    Write ``evaluate(*inputs(start, stop))`` to ``out[start:stop]`` for every chunk of ``bounds``.

    ``inputs`` always runs in the calling thread, in chunk order (so random draws in it do not depend on the number of
    threads); with ``n_threads > 1`` each ``evaluate`` runs on one of ``n_threads`` worker threads with one torch thread
    each, with a bounded number of chunks in flight. An error in a worker reaches the caller; the chunks not started
    then are cancelled, and the process's torch thread setting is the same afterwards as before.

    :param out: The array to fill.
    :param bounds: ``(start, stop)`` of each chunk.
    :param inputs: Makes a chunk's inputs.
    :param evaluate: Computes a chunk's result (enters ``torch.inference_mode`` itself where wanted: it is per thread).
    :param n_threads: Worker threads; ``1`` evaluates every chunk in the calling thread.
    """
    if n_threads <= 1:
        for start, stop in bounds:
            out[start:stop] = evaluate(*inputs(start, stop))
        return
    pending: deque[tuple[int, int, Future[np.ndarray]]] = deque()
    with single_torch_thread_pool(n_threads) as pool:
        try:
            for start, stop in bounds:
                pending.append((start, stop, pool.submit(evaluate, *inputs(start, stop))))
                if len(pending) >= _CHUNKS_IN_FLIGHT_PER_WORKER * n_threads:
                    first, last, future = pending.popleft()
                    out[first:last] = future.result()
            while pending:
                first, last, future = pending.popleft()
                out[first:last] = future.result()
        except BaseException:
            for _, _, future in pending:
                future.cancel()
            raise
