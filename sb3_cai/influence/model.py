"""The forward model of CAI: a diagonal-Gaussian MLP ``p(Δ achieved goal | observation, action)`` (method spec §2)."""

import importlib
import math
import os
from collections.abc import Callable, Iterator, Sequence
from contextlib import AbstractContextManager, contextmanager
from functools import partial
from typing import Any

import torch as th
from torch import nn
from torch.nn import functional as F
from torch.nn.utils import parametrize
from torch.nn.utils.parametrizations import spectral_norm

_LOG_2PI = math.log(2.0 * math.pi)

ACTIVATIONS: dict[str, type[nn.Module]] = {
    "tanh": nn.Tanh,
    "relu": nn.ReLU,
    "elu": nn.ELU,
    "leaky_relu": nn.LeakyReLU,
    "gelu": nn.GELU,
    "silu": nn.SiLU,
}


def gaussian_nll(mean: th.Tensor, var: th.Tensor, target: th.Tensor) -> th.Tensor:
    """
    Gaussian negative log-likelihood of ``target`` under ``N(mean, diag var)``, summed over dimensions and averaged
    over the batch (paper Eq. 5): ``mean_b Σ_d ½[(y − μ)²/v + log v + log 2π]``.

    Unlike ``torch.nn.GaussianNLLLoss`` this keeps the ``log 2π`` constant and sums over dimensions, so the value is
    the true NLL in nats per sample and can be compared with closed forms.

    :param mean: Predicted means of shape (B, D).
    :param var: Predicted variances of shape (B, D), strictly positive.
    :param target: Targets of shape (B, D).
    :return: Scalar tensor.
    """
    if mean.shape != var.shape or mean.shape != target.shape:
        raise ValueError(
            "mean, var and target must have the same shape, "
            f"got {tuple(mean.shape)}, {tuple(var.shape)}, {tuple(target.shape)}"
        )
    per_dim = (target - mean) ** 2 / var + th.log(var) + _LOG_2PI
    return 0.5 * per_dim.sum(dim=-1).mean()


def resolve_activation(activation: str | type[nn.Module]) -> type[nn.Module]:
    """
    Turn an activation given by name (``"tanh"``, ``"relu"``, ...) or as an ``nn.Module`` class into the class.

    :param activation: A key of :data:`ACTIVATIONS` or a subclass of ``nn.Module`` constructible without arguments.
    :return: The activation class.
    """
    if isinstance(activation, str):
        key = activation.lower()
        if key not in ACTIVATIONS:
            raise ValueError(f"Unknown activation {activation!r}; use one of {sorted(ACTIVATIONS)} or an nn.Module class")
        return ACTIVATIONS[key]
    if isinstance(activation, type) and issubclass(activation, nn.Module):
        return activation
    raise TypeError(f"activation must be a name or an nn.Module subclass, got {activation!r}")


def _activation_to_serializable(activation: str | type[nn.Module]) -> str:
    """Name an activation so that :meth:`CAIModel.load` can rebuild it without unpickling a class."""
    if isinstance(activation, str):
        return activation.lower()
    for name, cls in ACTIVATIONS.items():
        if cls is activation:
            return name
    return f"{activation.__module__}:{activation.__qualname__}"


def _activation_from_serializable(name: str) -> str | type[nn.Module]:
    if ":" not in name:
        return name
    module_name, qualname = name.split(":", 1)
    obj: Any = importlib.import_module(module_name)
    for part in qualname.split("."):
        obj = getattr(obj, part)
    return obj


_INPLACE_ACTIVATIONS: dict[type[nn.Module], Callable[[th.Tensor], th.Tensor]] = {
    nn.Tanh: th.Tensor.tanh_,
    nn.ReLU: th.Tensor.relu_,
}


def _activate(activation: nn.Module, x: th.Tensor) -> th.Tensor:
    """Apply ``activation``, in place where that is known to be equivalent (saves a pass and an allocation per layer);
    only used without autograd."""
    inplace = _INPLACE_ACTIVATIONS.get(type(activation))
    return inplace(x) if inplace is not None else activation(x)


class CAIModel(nn.Module):
    """
    Diagonal-Gaussian forward model ``p(target | observation, action) = N(μ(s, a), diag σ²(s, a))``.

    The target is ``target_scale · (achieved_goal_{t+1} − achieved_goal_t)``; the trainer applies the scale, the model
    only records it. Architecture (the RL setting of the paper, Table S4): input normalisation by a BatchNorm without
    learnable parameters (batch statistics in training, running statistics in eval mode, so scoring does not depend
    on the batch), ``hidden_sizes`` layers with ``activation``, and two linear heads from the last hidden layer for the
    mean and the variance. The variance is ``softplus(head + c) + min_var`` clamped to ``[min_var, max_var]``, with
    ``c`` chosen so that a zero head output gives variance 1: the NLL starts well conditioned. Training a Gaussian
    likelihood can be unstable, so spectral normalisation bounds the variance head (and optionally the hidden
    layers); the mean head is never normalised because that hurts prediction. Weights are orthogonally initialised,
    biases are zero.

    :param obs_dim: Size of the observation vector (``obs["observation"]``, without the goal).
    :param action_dim: Size of the action vector.
    :param target_dim: Size of the target (the achieved goal, e.g. 3 for an object position).
    :param hidden_sizes: Widths of the hidden layers; the RL default is 4 × 256.
    :param activation: Hidden activation, a name (``"tanh"``, ``"relu"``, ...) or an ``nn.Module`` class.
    :param input_norm: Normalise the concatenated input with ``BatchNorm1d(affine=False, momentum=0.1)``.
    :param spectral_norm_hidden: Apply spectral normalisation to every hidden layer (the offline-evaluation setting).
    :param spectral_norm_variance: Apply spectral normalisation to the variance head.
    :param min_var: Smallest variance (also added after the softplus), keeps the NLL finite.
    :param max_var: Largest variance.
    :param target_scale: Factor the trainer applies to Δ achieved goal (50 on Fetch, 1 on 1D-Slide); stored here so
        that a saved model carries the units of its outputs.
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        target_dim: int,
        hidden_sizes: Sequence[int] = (256, 256, 256, 256),
        activation: str | type[nn.Module] = "tanh",
        input_norm: bool = True,
        spectral_norm_hidden: bool = False,
        spectral_norm_variance: bool = True,
        min_var: float = 1e-8,
        max_var: float = 200.0,
        target_scale: float = 1.0,
    ) -> None:
        super().__init__()
        for name, value in (("obs_dim", obs_dim), ("action_dim", action_dim), ("target_dim", target_dim)):
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        hidden_sizes = tuple(int(h) for h in hidden_sizes)
        if len(hidden_sizes) == 0 or min(hidden_sizes) < 1:
            raise ValueError(f"hidden_sizes must be a non-empty sequence of positive integers, got {hidden_sizes!r}")
        if not 0.0 < min_var < 1.0 < max_var:
            raise ValueError(
                f"Need 0 < min_var < 1 < max_var so that the initial variance 1 is reachable, got {min_var}, {max_var}"
            )
        self.obs_dim = obs_dim
        self.action_dim = action_dim
        self.target_dim = target_dim
        self.target_scale = float(target_scale)
        self.min_var = float(min_var)
        self.max_var = float(max_var)
        activation_cls = resolve_activation(activation)
        self._kwargs: dict[str, Any] = dict(
            obs_dim=obs_dim,
            action_dim=action_dim,
            target_dim=target_dim,
            hidden_sizes=hidden_sizes,
            activation=_activation_to_serializable(activation),
            input_norm=bool(input_norm),
            spectral_norm_hidden=bool(spectral_norm_hidden),
            spectral_norm_variance=bool(spectral_norm_variance),
            min_var=self.min_var,
            max_var=self.max_var,
            target_scale=self.target_scale,
        )
        # softplus(c) + min_var = 1  =>  c = log(exp(1 - min_var) - 1)
        self.var_offset = math.log(math.expm1(1.0 - self.min_var))

        in_dim = obs_dim + action_dim
        self.input_norm: nn.BatchNorm1d | None = nn.BatchNorm1d(in_dim, affine=False, momentum=0.1) if input_norm else None
        self.hidden = nn.ModuleList()
        self.activations = nn.ModuleList()
        for width in hidden_sizes:
            self.hidden.append(self._make_linear(in_dim, width, spectral_norm_hidden))
            self.activations.append(activation_cls())
            in_dim = width
        self.mean_head = self._make_linear(in_dim, target_dim, False)
        self.var_head = self._make_linear(in_dim, target_dim, spectral_norm_variance)
        # See weights_cached(): the batched query's derived weights, kept while a caching context is open.
        self._weights_cache_depth = 0
        self._eval_layers_cache: list[tuple[th.Tensor, ...]] | None = None

    @staticmethod
    def _make_linear(in_features: int, out_features: int, use_spectral_norm: bool) -> nn.Linear:
        """Orthogonal weights, zero bias, then (optionally) spectral normalisation of the initialised weight."""
        layer = nn.Linear(in_features, out_features)
        nn.init.orthogonal_(layer.weight)
        nn.init.zeros_(layer.bias)
        if use_spectral_norm:
            spectral_norm(layer)  # registers a parametrization on `layer` in place
        return layer

    @property
    def arch(self) -> dict[str, Any]:
        """The constructor arguments, enough to rebuild this model with :meth:`from_kwargs` (a copy)."""
        return dict(self._kwargs)

    def get_constructor_kwargs(self) -> dict[str, Any]:
        """:return: The constructor arguments (JSON-friendly: the activation is stored by name)."""
        return self.arch

    @classmethod
    def from_kwargs(cls, kwargs: dict[str, Any]) -> "CAIModel":
        """
        Build a fresh model from :meth:`get_constructor_kwargs`.

        :param kwargs: The dictionary returned by :meth:`get_constructor_kwargs`.
        """
        kwargs = dict(kwargs)
        kwargs["activation"] = _activation_from_serializable(kwargs["activation"])
        return cls(**kwargs)

    def save(self, path: str | os.PathLike) -> None:
        """
        Save constructor arguments and weights (incl. BatchNorm statistics and spectral-norm vectors) with ``torch.save``.

        :param path: File to write.
        """
        th.save({"kwargs": self.get_constructor_kwargs(), "state_dict": self.state_dict()}, path)

    @classmethod
    def load(cls, path: str | os.PathLike, device: th.device | str = "cpu") -> "CAIModel":
        """
        Rebuild a model written by :meth:`save`; it is returned in eval mode.

        :param path: File written by :meth:`save`.
        :param device: Device to put the model on.
        """
        data = th.load(path, map_location=device, weights_only=True)
        model = cls.from_kwargs(data["kwargs"])
        model.load_state_dict(data["state_dict"])
        model.to(device)
        model.eval()
        return model

    def _check_inputs(self, obs: th.Tensor, action: th.Tensor) -> None:
        if obs.ndim != 2 or obs.shape[1] != self.obs_dim:
            raise ValueError(f"obs must have shape (B, obs_dim={self.obs_dim}), got {tuple(obs.shape)}")
        if action.ndim != 2 or action.shape[1] != self.action_dim:
            raise ValueError(f"action must have shape (B, action_dim={self.action_dim}), got {tuple(action.shape)}")
        if obs.shape[0] != action.shape[0]:
            raise ValueError(f"obs and action must have the same batch size, got {obs.shape[0]} and {action.shape[0]}")

    def _variance(self, head: th.Tensor) -> th.Tensor:
        return (F.softplus(head + self.var_offset) + self.min_var).clamp(self.min_var, self.max_var)

    def _heads(self, features: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        return self.mean_head(features), self._variance(self.var_head(features))

    def forward(self, obs: th.Tensor, action: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """
        Predict the Gaussian over the (scaled) change of the achieved goal.

        :param obs: Observations of shape (B, obs_dim).
        :param action: Actions of shape (B, action_dim).
        :return: ``(mean, var)``, each of shape (B, target_dim).
        """
        self._check_inputs(obs, action)
        x = th.cat([obs, action], dim=-1)
        if self.input_norm is not None:
            x = self.input_norm(x)
        for layer, activation in zip(self.hidden, self.activations, strict=True):
            x = activation(layer(x))
        return self._heads(x)

    def forward_expanded(
        self, obs: th.Tensor, actions: th.Tensor, workspace: Sequence[th.Tensor] | None = None
    ) -> tuple[th.Tensor, th.Tensor]:
        """
        Predict for ``K`` actions per observation: the scorer's batched query.

        In eval mode this computes the observation's share of the first layer once per observation instead of once per
        (observation, action) pair, and a Tanh network runs in its exact sigmoid form (see :meth:`_eval_layers`); the
        result equals ``forward`` on the repeated observations up to rounding. In training mode it simply calls
        :meth:`forward` (BatchNorm must then see the repeated batch).

        :param obs: Observations of shape (N, obs_dim).
        :param actions: Actions of shape (N, K, action_dim).
        :param workspace: Optional buffers from :meth:`new_workspace` for the hidden activations (eval mode without
            autograd only). Reused across calls, they spare the allocation of several megabytes per call, which on
            Linux can also mean up to thousands of page faults per call (docs/performance.md). The outputs never alias them.
        :return: ``(mean, var)``, each of shape (N, K, target_dim).
        """
        if obs.ndim != 2 or actions.ndim != 3 or obs.shape[0] != actions.shape[0]:
            raise ValueError(
                f"obs must be (N, obs_dim) and actions (N, K, action_dim), got {tuple(obs.shape)} and {tuple(actions.shape)}"
            )
        n_states, n_actions = actions.shape[:2]
        rows = n_states * n_actions
        if self.training:
            flat_obs = obs.unsqueeze(1).expand(-1, n_actions, -1).reshape(rows, -1)
            mean, var = self(flat_obs, actions.reshape(rows, -1))
            return mean.view(n_states, n_actions, -1), var.view(n_states, n_actions, -1)
        self._check_inputs(obs, actions[:, 0])
        buffers = None if workspace is None else self._check_workspace(workspace, rows, obs)
        if self.input_norm is not None:
            obs, actions = self._normalize_split(obs, actions)
        (obs_weight, action_weight, first_bias), *hidden, (head_weight, head_bias) = self._cached_eval_layers()
        # W [s; a] + b = (W_s s + b) + W_a a: the observation part is shared by the K actions.
        obs_part = F.linear(obs, obs_weight, first_bias)  # (N, H)
        flat_actions = actions.reshape(rows, self.action_dim)
        if buffers is None:
            x = flat_actions @ action_weight
        else:
            x = th.mm(flat_actions, action_weight, out=buffers[0][: rows * action_weight.shape[1]].view(rows, -1))
        x.view(n_states, n_actions, -1).add_(obs_part.unsqueeze(1))
        # Each layer's own activation module (a user's activation class may hold per-layer parameters).
        activations: list[Callable[[th.Tensor], th.Tensor]] = (
            [th.Tensor.sigmoid_] * len(self.activations)
            if self._tanh_as_sigmoid
            else [partial(_activate, activation) for activation in self.activations]
        )
        x = activations[0](x)
        for index, ((weight, bias), activate) in enumerate(zip(hidden, activations[1:], strict=True), start=1):
            if buffers is None:
                x = F.linear(x, weight, bias)
            else:
                out = buffers[index % 2][: rows * weight.shape[0]].view(rows, -1)
                x = th.addmm(bias, x, weight.t(), out=out)
            x = activate(x)
        # Both heads in one matrix product: a (rows × 256) @ (256 × 2D) product instead of two skinny ones.
        mean, var_head = F.linear(x, head_weight, head_bias).split(self.target_dim, dim=-1)
        var = self._variance(var_head)
        return mean.reshape(n_states, n_actions, -1), var.reshape(n_states, n_actions, -1)

    def new_workspace(self, rows: int) -> tuple[th.Tensor, th.Tensor]:
        """
        Buffers for :meth:`forward_expanded` on up to ``rows = N · K`` (state, action) pairs: two flat tensors of
        ``rows · max(hidden_sizes)`` elements in the model's dtype on its device.

        :param rows: The largest ``N · K`` they will serve.
        """
        size = self.new_workspace_size(rows)
        weight = self._hidden_linears()[0].weight
        return (
            th.empty(size, dtype=weight.dtype, device=weight.device),
            th.empty(size, dtype=weight.dtype, device=weight.device),
        )

    def new_workspace_size(self, rows: int) -> int:
        """
        Elements of each buffer of :meth:`new_workspace` for ``rows`` (state, action) pairs.

        :param rows: ``N · K``.
        """
        if not isinstance(rows, int) or isinstance(rows, bool) or rows < 1:
            raise ValueError(f"rows must be a positive integer, got {rows!r}")
        return rows * max(layer.out_features for layer in self._hidden_linears())

    def _hidden_linears(self) -> list[nn.Linear]:
        layers = [layer for layer in self.hidden if isinstance(layer, nn.Linear)]
        assert len(layers) == len(self.hidden)
        return layers

    def _check_workspace(self, workspace: Sequence[th.Tensor], rows: int, obs: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        if th.is_grad_enabled():
            raise RuntimeError("forward_expanded(workspace=...) needs torch.no_grad() or torch.inference_mode()")
        needed = self.new_workspace_size(rows)
        if len(workspace) != 2 or any(
            not isinstance(buffer, th.Tensor) or buffer.ndim != 1 or buffer.numel() < needed for buffer in workspace
        ):
            raise ValueError(f"workspace must be two 1-D tensors of at least {needed} elements (see new_workspace)")
        if any(buffer.dtype != obs.dtype or buffer.device != obs.device for buffer in workspace):
            raise TypeError(f"workspace must have the inputs' dtype {obs.dtype} and device {obs.device}")
        return workspace[0], workspace[1]

    @property
    def _tanh_as_sigmoid(self) -> bool:
        """Whether the eval-mode batched query runs the Tanh network in its exact sigmoid form (see
        :meth:`_eval_layers`)."""
        return all(type(activation) is nn.Tanh for activation in self.activations)

    def _cached_eval_layers(self) -> list[tuple[th.Tensor, ...]]:
        """:meth:`_eval_layers`, computed once per :meth:`weights_cached` context when autograd is off."""
        if self._weights_cache_depth == 0 or th.is_grad_enabled():
            return self._eval_layers()
        layers = self._eval_layers_cache
        if layers is None:  # several scoring threads may get here at once: each computes the same weights
            layers = self._eval_layers_cache = self._eval_layers()
        return layers

    def _eval_layers(self) -> list[tuple[th.Tensor, ...]]:
        """
        The weights of the eval-mode batched query: ``(W_s, W_a^T, b)`` of the first layer split into its observation
        and action parts, ``(W, b)`` of every further hidden layer, and the two heads stacked into one ``(W, b)``.

        A Tanh network is rewritten in its sigmoid form, which computes the same function (up to rounding) with a
        cheaper activation: ``tanh(z) = 2 σ(2z) − 1``, so with ``g = σ(2z)`` in place of each hidden output ``h = 2g − 1``
        the first layer takes ``2W, 2b``, every further hidden layer ``4W, 2(b − W 1)`` and the heads ``2W, b − W 1``
        (torch's vectorised ``sigmoid`` was 3.5× faster than its ``tanh`` on an AVX2 AMD EPYC; docs/performance.md).
        """
        first, *rest = self._hidden_linears()
        sigmoid_form = self._tanh_as_sigmoid
        weight: th.Tensor = first.weight
        bias: th.Tensor = first.bias
        if sigmoid_form:
            weight, bias = 2.0 * weight, 2.0 * bias
        # The action part is transposed once here: a strided (A, H) operand is slower.
        layers: list[tuple[th.Tensor, ...]] = [(weight[:, : self.obs_dim], weight[:, self.obs_dim :].t().contiguous(), bias)]
        for layer in rest:
            weight, bias = layer.weight, layer.bias
            if sigmoid_form:
                weight, bias = 4.0 * weight, 2.0 * (bias - weight.sum(dim=1))
            layers.append((weight, bias))
        head_weight = th.cat([self.mean_head.weight, self.var_head.weight])
        head_bias = th.cat([self.mean_head.bias, self.var_head.bias])
        if sigmoid_form:
            head_weight, head_bias = 2.0 * head_weight, head_bias - head_weight.sum(dim=1)
        layers.append((head_weight, head_bias))
        return layers

    def _normalize_split(self, obs: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """Eval-mode input BatchNorm applied to the observation and the action parts separately (it is per-feature)."""
        assert self.input_norm is not None
        norm = self.input_norm
        assert norm.running_mean is not None and norm.running_var is not None
        scale = th.rsqrt(norm.running_var + norm.eps)
        shift = -norm.running_mean * scale
        obs = obs * scale[: self.obs_dim] + shift[: self.obs_dim]
        actions = actions * scale[self.obs_dim :] + shift[self.obs_dim :]
        return obs, actions

    @contextmanager
    def weights_cached(self) -> Iterator[None]:
        """
        Context manager that computes the weights derived from the parameters once instead of at every forward call:
        each spectrally normalised weight (``torch.nn.utils.parametrize.cached``) and, without autograd, the weights of
        the eval-mode batched query of :meth:`forward_expanded` (split first layer, sigmoid form, stacked heads).

        Use it around many forward passes without a parameter update in between (scoring a whole buffer); the
        parameters must not change inside it. Contexts may be nested; the cache is dropped when the outermost exits.
        """
        with parametrize.cached():
            self._weights_cache_depth += 1
            try:
                yield
            finally:
                self._weights_cache_depth -= 1
                if self._weights_cache_depth == 0:
                    self._eval_layers_cache = None

    def spectral_norm_cached(self) -> AbstractContextManager[None]:
        """The same as :meth:`weights_cached` (its earlier name, kept for compatibility)."""
        return self.weights_cached()
