"""From raw observations to CAI scores: sample actions, query the forward model in one batched pass, estimate the KL."""

from collections.abc import Callable
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from torch import nn
from torch.nn.utils import parametrize

from sb3_cai.config import CAISettings, check_setting
from sb3_cai.influence.fast import BatchedForward, CompiledActionScores, fill_chunks, kl_to_mixture_no_grad
from sb3_cai.influence.kl import KL_APPROXIMATIONS, KLApproximation, gaussian_entropy
from sb3_cai.influence.model import CAIModel
from sb3_cai.influence.utils import module_mode

# Rows (state, action pairs) per forward pass when chunk_size is None. On a CPU, ~2,048 rows keep each layer's
# activations (2,048 × 256 floats = 2 MiB) and the (chunk, K, K) KL terms in cache, which measured faster than larger
# chunks (docs/performance.md); a GPU wants large batches. Either way the memory stays bounded (tens of MiB).
AUTO_CHUNK_ROWS = {"cpu": 2_048, "cuda": 262_144}
_DEFAULT_CHUNK_ROWS = 2_048
# Up to this many rows (an active action's K candidates for a few envs) fresh layer outputs are small enough to
# allocate per call; the buffer pool only pays off for multi-MiB chunks.
_FRESH_BUFFER_ROWS = 1_024


def _check_box(action_space: spaces.Space) -> spaces.Box:
    if not isinstance(action_space, spaces.Box):
        raise TypeError(f"action_space must be a gymnasium.spaces.Box, got {type(action_space).__name__}")
    if len(action_space.shape) != 1:
        raise ValueError(f"action_space must be one-dimensional, got shape {action_space.shape}")
    finite = np.all(np.isfinite(action_space.low)) and np.all(np.isfinite(action_space.high))
    if not (action_space.is_bounded("both") and finite):
        raise ValueError("action_space must be bounded on both sides (finite low and high) to draw uniform actions")
    return action_space


def _model_dim(model: nn.Module, name: str) -> int:
    value = getattr(model, name, None)
    if not isinstance(value, (int, np.integer)) or value < 1:
        raise TypeError(f"model must have a positive integer attribute {name!r} (like CAIModel), got {value!r}")
    return int(value)


def _model_device_dtype(model: nn.Module) -> tuple[th.device, th.dtype]:
    for tensor in [*model.parameters(), *model.buffers()]:
        if tensor.is_floating_point():
            return tensor.device, tensor.dtype
    return th.device("cpu"), th.get_default_dtype()


class CAIScorer:
    """
    Causal Action Influence scores of states under a learned forward model (paper Eq. 4).

    For every state ``s`` the scorer draws ``K = n_actions`` actions uniformly within the action space's bounds (not
    from the policy: CAI measures what *any* action could change), predicts the Gaussian ``N_k`` of the target for
    each, and returns ``CAI(s) = mean_k KL(N_k || (1/K) Σ_m N_m)``. States are processed in chunks of bounded memory
    with one batched forward pass per chunk, under ``torch.inference_mode`` and with the model in eval mode (input
    BatchNorm uses its running statistics, so a state's score does not depend on the other states in the batch); the
    previous train/eval mode of every submodule is restored afterwards. The KL estimate is
    :func:`~sb3_cai.influence.fast.kl_to_mixture_no_grad`, the fast form of
    :func:`~sb3_cai.influence.kl.kl_to_mixture`.

    The model can be a :class:`~sb3_cai.influence.model.CAIModel`, queried through the equivalent and faster
    :class:`~sb3_cai.influence.fast.BatchedForward`, or any ``nn.Module`` with integer attributes ``obs_dim`` and
    ``action_dim`` and ``forward(obs (B, obs_dim), action (B, action_dim)) -> (mean, var)`` of shape (B, D) each,
    called on the states repeated K times.

    Scores are returned as ``float64`` NumPy arrays (computed in the model's dtype, usually float32), so that sums over
    episodes and rankings downstream do not lose precision.

    :param model: The forward model.
    :param action_space: A bounded one-dimensional ``gymnasium.spaces.Box``; its bounds define the uniform actions.
    :param n_actions: ``K``, the number of sampled actions per state (the paper uses 32; CAI is robust for 8 to 64).
    :param seed: Seed of the scorer's own ``numpy.random.Generator``; the global NumPy RNG is never used, so scoring
        does not disturb (and is not disturbed by) the RL algorithm's random state.
    :param approx: KL estimate, see :func:`~sb3_cai.influence.kl.kl_to_mixture`; ``"var_prod"`` = ½(upper + lower).
    :param chunk_size: States per forward pass; ``None`` picks one for the device from :data:`AUTO_CHUNK_ROWS`.
    :param device: Device for the computation; ``None`` uses the model's device. The model is not moved.
    :param n_threads: CPU threads that score chunks side by side, each chunk on one thread (torch's intra-op
        threading of the small per-chunk operations scales poorly, see docs/performance.md). ``None`` (auto) uses
        ``torch.get_num_threads()`` threads when the model is a :class:`~sb3_cai.influence.model.CAIModel` on the CPU,
        and one (the calling thread, with torch's own threading) otherwise; ``1`` always scores in the calling thread.
        The sampled actions, and so the scores up to floating-point rounding, do not depend on it; the process's torch
        thread setting is the same after a call as before.
    :param compile_actions: Run :meth:`action_scores` (an active decision) for a :class:`~sb3_cai.influence.model.CAIModel`
        through :class:`~sb3_cai.influence.fast.CompiledActionScores`: the forward pass and the KL estimate fused by
        ``torch.compile`` (the same values up to rounding; each new number of states compiles once, for seconds;
        inductor on the CPU needs a C++ compiler). Batches larger than one chunk, and other models, run eagerly.
    """

    def __init__(
        self,
        model: nn.Module,
        action_space: spaces.Space,
        n_actions: int = CAISettings.n_actions,
        seed: int | None = None,
        approx: KLApproximation = "var_prod",
        chunk_size: int | None = None,
        device: th.device | str | None = None,
        n_threads: int | None = None,
        compile_actions: bool = CAISettings.active_compile,
    ) -> None:
        if not isinstance(model, nn.Module):
            raise TypeError(f"model must be a torch.nn.Module, got {type(model).__name__}")
        self._model = model
        self.action_space = _check_box(action_space)
        self.obs_dim = _model_dim(model, "obs_dim")
        self.action_dim = _model_dim(model, "action_dim")
        if self.action_space.shape[0] != self.action_dim:
            raise ValueError(
                f"action_space has {self.action_space.shape[0]} dimensions but model.action_dim is {self.action_dim}"
            )
        if not isinstance(n_actions, (int, np.integer)):
            raise ValueError(f"n_actions (K) must be an integer, got {n_actions!r}")
        check_setting(CAISettings, "n_actions", n_actions)  # the mixture needs several actions
        self.n_actions = int(n_actions)
        if approx not in KL_APPROXIMATIONS:
            raise ValueError(f"approx must be one of {KL_APPROXIMATIONS}, got {approx!r}")
        self.approx: KLApproximation = approx
        if chunk_size is not None and (not isinstance(chunk_size, (int, np.integer)) or chunk_size < 1):
            raise ValueError(f"chunk_size must be a positive integer or None, got {chunk_size!r}")
        self._chunk_size = None if chunk_size is None else int(chunk_size)
        if n_threads is not None and (
            not isinstance(n_threads, (int, np.integer)) or isinstance(n_threads, bool) or n_threads < 1
        ):
            raise ValueError(f"n_threads must be a positive integer or None, got {n_threads!r}")
        self._n_threads = None if n_threads is None else int(n_threads)
        model_device, self.dtype = _model_device_dtype(model)
        self.device = th.device(device) if device is not None else model_device
        self._rng = np.random.default_rng(seed)
        self._low = self.action_space.low.astype(np.float64)
        self._range = self.action_space.high.astype(np.float64) - self._low
        # The fast query of a CAIModel; it also keeps the activation buffers that the chunks reuse on the CPU.
        self._batched = BatchedForward(model) if isinstance(model, CAIModel) else None
        if not isinstance(compile_actions, (bool, np.bool_)):
            raise TypeError(f"compile_actions must be a bool, got {compile_actions!r}")
        self._compiled = CompiledActionScores(self._batched, approx) if compile_actions and self._batched is not None else None
        self._submodules = list(model.modules())  # the model's structure is fixed: walked once

    @property
    def model(self) -> nn.Module:
        """The forward model (fixed at construction)."""
        return self._model

    @property
    def rng(self) -> np.random.Generator:
        """The scorer's own generator of candidate actions (checkpoints save its state)."""
        return self._rng

    @property
    def chunk_size(self) -> int:
        """States per batched forward pass (bounded memory; see :data:`AUTO_CHUNK_ROWS`)."""
        if self._chunk_size is not None:
            return self._chunk_size
        rows = AUTO_CHUNK_ROWS.get(self.device.type, _DEFAULT_CHUNK_ROWS)
        return max(1, rows // self.n_actions)

    @property
    def n_threads(self) -> int:
        """CPU threads that score chunks side by side (see the ``n_threads`` parameter); 1 on a GPU."""
        if self.device.type != "cpu":
            return 1
        if self._n_threads is not None:
            return self._n_threads
        return th.get_num_threads() if isinstance(self.model, CAIModel) else 1

    def replica_kwargs(self) -> dict[str, Any]:
        """The arguments that build an equal scorer over a copy of the model (a pipelined round's worker does), without
        the seed and the threads: ``action_space``, ``n_actions``, ``approx``, the resolved ``chunk_size`` and ``device``."""
        return {
            "action_space": self.action_space,
            "n_actions": self.n_actions,
            "approx": self.approx,
            "chunk_size": self.chunk_size,
            "device": str(self.device),
        }

    def sample_actions(self, n_states: int) -> np.ndarray:
        """
        Draw ``n_actions`` actions per state, uniformly within the action space's bounds, from the scorer's generator.

        :param n_states: Number of states.
        :return: Array of shape (n_states, n_actions, action_dim) in the action space's dtype.
        """
        if not isinstance(n_states, (int, np.integer)) or n_states < 0:
            raise ValueError(f"n_states must be a non-negative integer, got {n_states!r}")
        uniform = self._rng.random((int(n_states), self.n_actions, self.action_dim))
        return (self._low + self._range * uniform).astype(self.action_space.dtype)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """
        CAI score of every state.

        :param obs: Raw observations (``obs["observation"]``, no goal) of shape (N, obs_dim).
        :return: Scores of shape (N,), float64, each ``>= 0``.
        """
        obs = self._check_obs(obs)
        return self._map_chunks(obs, lambda o, a: kl_to_mixture_no_grad(*self._predict(o, a), self.approx).mean(1))

    def action_scores(self, obs: np.ndarray, candidates: np.ndarray) -> np.ndarray:
        """
        Per-candidate contributions ``KL_k`` (the terms whose mean over ``k`` is CAI), for active exploration: the
        candidate with the largest contribution is the action with the most influence.

        :param obs: Observations of shape (N, obs_dim).
        :param candidates: Candidate actions of shape (N, K, action_dim), K >= 2; they form each state's mixture.
        :return: Contributions of shape (N, K), float64.
        """
        obs = self._check_obs(obs)
        candidates = np.asarray(candidates)
        expected = f"(N={obs.shape[0]}, K>=2, action_dim={self.action_dim})"
        if candidates.ndim != 3 or candidates.shape[0] != obs.shape[0] or candidates.shape[2] != self.action_dim:
            raise ValueError(f"candidates must have shape {expected}, got {candidates.shape}")
        if candidates.shape[1] < 2:
            raise ValueError(f"candidates need K >= 2 actions per state to form a mixture, got shape {candidates.shape}")
        if not np.issubdtype(candidates.dtype, np.number) or not np.all(np.isfinite(candidates)):
            raise ValueError("candidates contain non-finite or non-numeric values")
        if self._compiled is not None and obs.shape[0] <= self.chunk_size:
            scores = self._compiled_action_scores(obs, candidates)
            if scores is not None:
                return scores
        return self._map_chunks(
            obs, lambda o, a: kl_to_mixture_no_grad(*self._predict(o, a), self.approx), candidates=candidates
        )

    def _as_tensors(self, obs: np.ndarray, actions: np.ndarray) -> tuple[th.Tensor, th.Tensor]:
        """Observations and actions as tensors in the scorer's dtype on its device."""
        return (
            th.as_tensor(obs, device=self.device).to(self.dtype),
            th.as_tensor(actions, device=self.device).to(self.dtype),
        )

    def _compiled_action_scores(self, obs: np.ndarray, candidates: np.ndarray) -> np.ndarray | None:
        """:meth:`action_scores` of one chunk through the compiled graph; ``None`` where an output check failed (the
        eager path then raises the error that names it)."""
        assert self._compiled is not None and self._batched is not None
        obs_t, actions_t = self._as_tensors(obs, candidates)
        with module_mode(self.model, False, self._submodules), self._batched.weights_cached(), th.inference_mode():
            self._batched.check_inputs(obs_t, actions_t)
            scores, valid = self._compiled(obs_t, actions_t)
            if not valid:
                return None
            return scores.cpu().numpy().astype(np.float64)

    def entropy(self, obs: np.ndarray) -> np.ndarray:
        """
        Predictive-entropy baseline: mean over ``n_actions`` uniform actions of the entropy of the predicted Gaussian.
        It measures uncertainty, not influence (the influence-detection evaluation compares the two).

        :param obs: Observations of shape (N, obs_dim).
        :return: Entropies in nats, shape (N,), float64.
        """
        obs = self._check_obs(obs)
        return self._map_chunks(obs, lambda o, a: gaussian_entropy(self._predict(o, a)[1]).mean(1))

    def _check_obs(self, obs: np.ndarray) -> np.ndarray:
        if isinstance(obs, th.Tensor):
            obs = obs.detach().cpu().numpy()
        obs = np.asarray(obs)
        if obs.ndim != 2 or obs.shape[1] != self.obs_dim:
            raise ValueError(f"obs must have shape (N, obs_dim={self.obs_dim}), got {obs.shape}")
        if not np.issubdtype(obs.dtype, np.number):
            raise TypeError(f"obs must be numeric, got dtype {obs.dtype}")
        if not np.all(np.isfinite(obs)):
            raise ValueError("obs contains non-finite values (NaN or inf)")
        return obs

    def _map_chunks(
        self,
        obs: np.ndarray,
        fn: Callable[[th.Tensor, th.Tensor], th.Tensor],
        candidates: np.ndarray | None = None,
    ) -> np.ndarray:
        """Apply ``fn(obs, actions)`` chunk by chunk (fresh uniform actions unless candidates are given)."""
        n_states = obs.shape[0]
        chunk = self.chunk_size
        bounds = [(start, min(start + chunk, n_states)) for start in range(0, n_states, chunk)]
        out = np.empty((n_states,) if candidates is None else (n_states, candidates.shape[1]), dtype=np.float64)

        def inputs(start: int, stop: int) -> tuple[th.Tensor, th.Tensor]:
            # Drawn here, in chunk order, so that the actions do not depend on the number of threads.
            actions = self.sample_actions(stop - start) if candidates is None else candidates[start:stop]
            return self._as_tensors(obs[start:stop], actions)

        def evaluate(obs_t: th.Tensor, actions_t: th.Tensor) -> np.ndarray:
            with th.inference_mode():  # thread-local: entered by whichever thread computes the chunk
                result = fn(obs_t, actions_t)
                if not bool(th.isfinite(result).all()):
                    raise ValueError("CAI computation produced non-finite values; check the model and the observations")
                return result.cpu().numpy()

        weights_cached = self._batched.weights_cached() if self._batched is not None else parametrize.cached()
        with module_mode(self.model, False, self._submodules), weights_cached:
            if len(bounds) == 1:  # one chunk (an active action): no thread hand-off
                out[:] = evaluate(*inputs(0, n_states))
            else:
                fill_chunks(out, bounds, inputs, evaluate, n_threads=min(self.n_threads, len(bounds)))
        return out

    def _forward(self, obs: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """The model's ``(mean, var)`` for K actions per state, each of shape (N, K, D)."""
        n_states, n_actions = actions.shape[:2]
        if self._batched is None:
            flat_obs = obs.unsqueeze(1).expand(-1, n_actions, -1).reshape(n_states * n_actions, -1)
            mean, var = self.model(flat_obs, actions.reshape(n_states * n_actions, -1))
            if mean.ndim != 2 or mean.shape != var.shape or mean.shape[0] != n_states * n_actions:
                raise ValueError(
                    f"model must return mean and var of shape (B={n_states * n_actions}, D) each, "
                    f"got {tuple(mean.shape)} and {tuple(var.shape)}"
                )
            return mean.reshape(n_states, n_actions, -1), var.reshape(n_states, n_actions, -1)
        if self.device.type != "cpu" or n_states * n_actions <= _FRESH_BUFFER_ROWS:
            return self._batched(obs, actions)
        # On the CPU fresh multi-MiB layer outputs per chunk can cost thousands of page faults: reuse buffers.
        return self._batched.call_pooled(obs, actions, min_rows=self.chunk_size * self.n_actions)

    def _predict(self, obs: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """One batched forward pass for K actions per state; returns checked (mean, var) of shape (N, K, D)."""
        n_states, n_actions = actions.shape[:2]
        mean, var = self._forward(obs, actions)
        if mean.shape != var.shape or mean.ndim != 3 or mean.shape[:2] != (n_states, n_actions):
            raise ValueError(
                f"model must return mean and var of shape (N={n_states}, K={n_actions}, D) each, "
                f"got {tuple(mean.shape)} and {tuple(var.shape)}"
            )
        # One reduction and one host sync for the three checks (they cost more than the forward of one state's K
        # actions otherwise); the message then says which failed.
        if not bool(th.isfinite(mean).all() & th.isfinite(var).all() & (var > 0).all()):
            if not bool(th.isfinite(mean).all()):
                raise ValueError("model returned a non-finite mean (NaN or inf)")
            raise ValueError("model returned a non-finite or non-positive variance")
        return mean, var
