"""The forward model of CAI: a diagonal-Gaussian MLP ``p(Δ achieved goal | observation, action)`` (method spec §2)."""

import importlib
import math
import os
from collections.abc import Sequence
from typing import Any

import torch as th
from torch import nn
from torch.nn import functional as F
from torch.nn.utils.parametrizations import spectral_norm

from sb3_cai.config import ACTIVATIONS as ACTIVATION_NAMES
from sb3_cai.config import CAISettings, check_layer_sizes, check_setting, check_variance_range

_LOG_2PI = math.log(2.0 * math.pi)

_ACTIVATION_CLASSES: dict[str, type[nn.Module]] = {
    "tanh": nn.Tanh,
    "relu": nn.ReLU,
    "elu": nn.ELU,
    "leaky_relu": nn.LeakyReLU,
    "gelu": nn.GELU,
    "silu": nn.SiLU,
}
#: The activations a model can be built with by name (the names are the schema's, :data:`sb3_cai.config.ACTIVATIONS`).
ACTIVATIONS: dict[str, type[nn.Module]] = {name: _ACTIVATION_CLASSES[name] for name in ACTIVATION_NAMES}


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
        hidden_sizes: Sequence[int] = CAISettings.hidden_sizes,
        activation: str | type[nn.Module] = CAISettings.activation,
        input_norm: bool = CAISettings.input_norm,
        spectral_norm_hidden: bool = CAISettings.spectral_norm_hidden,
        spectral_norm_variance: bool = True,
        min_var: float = CAISettings.min_var,
        max_var: float = CAISettings.max_var,
        target_scale: float = CAISettings.target_scale,
    ) -> None:
        super().__init__()
        for name, value in (("obs_dim", obs_dim), ("action_dim", action_dim), ("target_dim", target_dim)):
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        hidden_sizes = tuple(int(h) for h in hidden_sizes)
        check_layer_sizes("hidden_sizes", hidden_sizes)
        check_variance_range(min_var, max_var)
        check_setting(CAISettings, "target_scale", target_scale)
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

    @staticmethod
    def _make_linear(in_features: int, out_features: int, use_spectral_norm: bool) -> nn.Linear:
        """Orthogonal weights, zero bias, then (optionally) spectral normalisation of the initialised weight."""
        layer = nn.Linear(in_features, out_features)
        nn.init.orthogonal_(layer.weight)
        nn.init.zeros_(layer.bias)
        if use_spectral_norm:
            spectral_norm(layer)  # registers a parametrization on `layer` in place
        return layer

    def get_constructor_kwargs(self) -> dict[str, Any]:
        """
        :return: The constructor arguments, enough to rebuild this model with :meth:`from_kwargs` (a copy,
            JSON-friendly: the activation is stored by name).
        """
        return dict(self._kwargs)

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
        """``σ² = clamp(softplus(head + c) + min_var, min_var, max_var)`` from the variance head's output."""
        return (F.softplus(head + self.var_offset) + self.min_var).clamp(self.min_var, self.max_var)

    def forward(self, obs: th.Tensor, action: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """
        Predict the Gaussian over the (scaled) change of the achieved goal: ``μ`` from the mean head and ``σ²`` from
        the variance head (see :meth:`_variance`) on the last hidden layer of ``[obs; action]``.

        Scoring queries this for many actions per observation through the faster, equivalent
        :class:`~sb3_cai.influence.fast.BatchedForward`.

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
        return self.mean_head(x), self._variance(self.var_head(x))
