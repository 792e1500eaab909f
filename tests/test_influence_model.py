"""The forward model: architecture of spec §2, initialisation, variance range, save/load and the NLL (its fast batched
query is checked against it in test_influence_fast.py)."""

import math
from pathlib import Path

import numpy as np
import pytest
import torch as th
from torch import nn
from torch.distributions import Independent, Normal
from torch.nn.utils import parametrize

import sb3_cai
from sb3_cai.influence import CAIModel, gaussian_nll


def make_inputs(batch: int, obs_dim: int = 25, action_dim: int = 4, seed: int = 0) -> tuple[th.Tensor, th.Tensor]:
    gen = th.Generator().manual_seed(seed)
    obs = th.randn(batch, obs_dim, generator=gen) * 3 + 1
    action = th.rand(batch, action_dim, generator=gen) * 2 - 1
    return obs, action


class Swish(nn.Module):
    def forward(self, x: th.Tensor) -> th.Tensor:
        return x * th.sigmoid(x)


def linears(model: CAIModel) -> list[nn.Linear]:
    return [m for m in model.modules() if isinstance(m, nn.Linear)]


def test_public_name_and_defaults() -> None:
    assert sb3_cai.CAIModel is CAIModel
    model = CAIModel(25, 4, 3)
    assert (model.obs_dim, model.action_dim, model.target_dim, model.target_scale) == (25, 4, 3, 1.0)
    assert [layer.out_features for layer in model.hidden] == [256, 256, 256, 256]  # type: ignore[union-attr]
    assert all(isinstance(act, nn.Tanh) for act in model.activations)
    assert model.hidden[0].in_features == 29  # type: ignore[union-attr]
    assert model.mean_head.out_features == 3 and model.var_head.out_features == 3


def test_forward_shapes_and_dtype() -> None:
    model = CAIModel(25, 4, 3, hidden_sizes=(32, 32))
    mean, var = model(*make_inputs(7))
    assert mean.shape == var.shape == (7, 3) and mean.dtype == th.float32
    mean64, _ = model.double()(*(x.double() for x in make_inputs(7)))
    assert mean64.dtype == th.float64


def test_input_norm_has_no_learnable_parameters() -> None:
    model = CAIModel(25, 4, 3)
    norm = model.input_norm
    assert isinstance(norm, nn.BatchNorm1d)
    assert not norm.affine and norm.momentum == 0.1 and norm.weight is None and norm.bias is None
    assert len(list(norm.parameters())) == 0
    assert CAIModel(25, 4, 3, input_norm=False).input_norm is None
    # Batch statistics in training: the first layer sees standardised inputs whatever their scale.
    obs, action = make_inputs(4096)
    model.train()
    model(obs, action)
    np.testing.assert_allclose(norm.running_mean[:25].numpy(), 0.1 * obs.mean(0).numpy(), rtol=1e-4, atol=1e-5)  # type: ignore[index]


def test_orthogonal_init_and_zero_biases() -> None:
    model = CAIModel(25, 4, 3, spectral_norm_hidden=True)
    for layer in linears(model):
        weight = layer.parametrizations.weight.original if parametrize.is_parametrized(layer) else layer.weight
        weight = weight.detach()
        rows, cols = weight.shape
        gram = weight @ weight.T if rows <= cols else weight.T @ weight
        th.testing.assert_close(gram, th.eye(min(rows, cols)), atol=1e-5, rtol=0)
        assert th.equal(layer.bias.detach(), th.zeros_like(layer.bias))
    # The spectral norm of an orthogonal matrix is 1, so normalisation leaves the initial weights unchanged.
    head = model.var_head
    th.testing.assert_close(head.weight, head.parametrizations.weight.original, atol=1e-5, rtol=0)


@pytest.mark.parametrize("hidden_sn", [False, True])
def test_spectral_norm_where_configured(hidden_sn: bool) -> None:
    th.manual_seed(0)  # the power iteration's convergence depends on the initial weights: keep them fixed
    model = CAIModel(25, 4, 3, spectral_norm_hidden=hidden_sn)
    assert parametrize.is_parametrized(model.var_head, "weight")
    assert not parametrize.is_parametrized(model.mean_head)
    assert all(parametrize.is_parametrized(layer, "weight") == hidden_sn for layer in model.hidden)
    assert not parametrize.is_parametrized(CAIModel(25, 4, 3, spectral_norm_variance=False).var_head)
    # Training with a big learning rate cannot push the variance head's spectral norm above 1.
    opt = th.optim.SGD(model.parameters(), lr=10.0)
    obs, action = make_inputs(256)
    for _ in range(5):
        opt.zero_grad()
        model(obs, action)[1].sum().backward()
        opt.step()
    with th.no_grad():
        for _ in range(200):  # spectral norm is a power-iteration estimate, one iteration per training forward pass
            model(obs, action)
        model.eval()
        assert float(th.linalg.matrix_norm(model.var_head.weight, ord=2)) <= 1.0 + 1e-3


def test_initial_variance_is_about_one() -> None:
    model = CAIModel(25, 4, 3)
    th.testing.assert_close(model._variance(th.zeros(5, 3)), th.ones(5, 3))
    with th.no_grad():
        _, var = model(*make_inputs(2048))
    mean_log_var = float(th.log(var).mean())
    assert abs(mean_log_var) < 0.3, mean_log_var
    assert float(var.min()) > 0.4 and float(var.max()) < 2.5


def test_variance_is_clamped_to_range() -> None:
    model = CAIModel(5, 2, 3, min_var=1e-6, max_var=5.0, hidden_sizes=(8,))
    with th.no_grad():
        model.var_head.bias.copy_(th.tensor([-1e4, 1e4, 0.0]))
    _, var = model(*make_inputs(10, 5, 2))
    assert th.all(var[:, 0] == 1e-6) and th.all(var[:, 1] == 5.0)
    assert th.all((var[:, 2] > 1e-6) & (var[:, 2] < 5.0))


@pytest.mark.parametrize("activation", ["relu", nn.ReLU, Swish])
def test_activation_by_name_or_class(activation: str | type[nn.Module]) -> None:
    model = CAIModel(5, 2, 1, hidden_sizes=(16, 16), activation=activation)
    expected = Swish if activation is Swish else nn.ReLU
    assert all(type(act) is expected for act in model.activations)


def test_save_and_load_round_trip(tmp_path: Path) -> None:
    model = CAIModel(6, 2, 3, hidden_sizes=(16, 8), activation=Swish, spectral_norm_hidden=True, target_scale=50.0)
    obs, action = make_inputs(300, 6, 2)
    model.train()
    model(obs, action)  # moves the BatchNorm statistics and the spectral-norm vectors away from their initial values
    model.eval()
    path = tmp_path / "model.pt"
    model.save(path)
    loaded = CAIModel.load(path, device="cpu")
    assert not loaded.training
    kwargs = model.get_constructor_kwargs()
    assert loaded.get_constructor_kwargs() == kwargs
    assert loaded.target_scale == 50.0
    for a, b in zip(model(obs, action), loaded(obs, action), strict=True):
        assert th.equal(a, b)
    rebuilt = CAIModel.from_kwargs(kwargs)
    assert type(rebuilt.activations[0]) is Swish
    kwargs["target_scale"] = 0.0  # a copy: editing it leaves the model's record alone
    assert model.get_constructor_kwargs()["target_scale"] == 50.0


def test_gaussian_nll_closed_form() -> None:
    gen = th.Generator().manual_seed(0)
    mean, target = th.randn(20, 3, generator=gen, dtype=th.float64), th.randn(20, 3, generator=gen, dtype=th.float64)
    var = th.rand(20, 3, generator=gen, dtype=th.float64) + 0.1
    expected = -Independent(Normal(mean, var.sqrt()), 1).log_prob(target).mean()
    th.testing.assert_close(gaussian_nll(mean, var, target), expected)
    # At the truth with unit variance the expected NLL per dimension is ½ log(2πe).
    big = th.randn(200_000, 1, generator=gen, dtype=th.float64)
    nll = float(gaussian_nll(th.zeros_like(big), th.ones_like(big), big))
    assert abs(nll - 0.5 * math.log(2 * math.pi * math.e)) < 0.01
    with pytest.raises(ValueError, match="same shape"):
        gaussian_nll(mean, var[:, :2], target)


def test_bad_arguments_raise() -> None:
    with pytest.raises(ValueError, match="obs_dim"):
        CAIModel(0, 4, 3)
    with pytest.raises(ValueError, match="hidden_sizes"):
        CAIModel(5, 4, 3, hidden_sizes=())
    with pytest.raises(ValueError, match="min_var"):
        CAIModel(5, 4, 3, min_var=2.0)
    with pytest.raises(ValueError, match="Unknown activation"):
        CAIModel(5, 4, 3, activation="sigmoidal")
    with pytest.raises(TypeError, match="activation"):
        CAIModel(5, 4, 3, activation=3)  # type: ignore[arg-type]
    model = CAIModel(5, 4, 3, hidden_sizes=(8,))
    obs, action = make_inputs(4, 5, 4)
    with pytest.raises(ValueError, match="obs must have shape"):
        model(obs[:, :4], action)
    with pytest.raises(ValueError, match="action must have shape"):
        model(obs, action[:, :3])
    with pytest.raises(ValueError, match="batch size"):
        model(obs, action[:3])
