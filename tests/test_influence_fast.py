"""The fast paths of scoring against the reference: BatchedForward against CAIModel.forward, kl_to_mixture_no_grad
against kl.kl_to_mixture (float64 to rounding, float32, saturated units, variances 1e-8 to 1e3, D = 1 to 65)."""

import copy
import pickle

import pytest
import torch as th
from torch import nn
from torch.nn.utils import parametrize

from sb3_cai.influence import CAIModel
from sb3_cai.influence.fast import (
    MAX_DIMS_WITHOUT_LOGS,
    BatchedForward,
    kl_to_mixture_no_grad,
    mixture_bounds_no_grad,
)
from sb3_cai.influence.kl import KL_APPROXIMATIONS, kl_to_mixture


def make_inputs(batch: int, obs_dim: int = 25, action_dim: int = 4, seed: int = 0) -> tuple[th.Tensor, th.Tensor]:
    gen = th.Generator().manual_seed(seed)
    obs = th.randn(batch, obs_dim, generator=gen) * 3 + 1
    action = th.rand(batch, action_dim, generator=gen) * 2 - 1
    return obs, action


def reference_forward(model: CAIModel, obs: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
    """CAIModel.forward on every observation repeated K times, reshaped to (N, K, D)."""
    n_states, n_actions = actions.shape[:2]
    mean, var = model(obs.repeat_interleave(n_actions, dim=0), actions.reshape(n_states * n_actions, -1))
    return mean.view(n_states, n_actions, -1), var.view(n_states, n_actions, -1)


def trained_like(model: CAIModel) -> CAIModel:
    model.train()
    model(*(t.to(next(model.parameters()).dtype) for t in make_inputs(512, model.obs_dim, model.action_dim)))
    return model.eval()


def big_pre_activation_model(activation: str = "tanh", dtype: th.dtype = th.float32) -> CAIModel:
    """A model with biases and large weights, so that every Tanh is driven into saturation somewhere."""
    th.manual_seed(1)
    model = CAIModel(25, 4, 3, hidden_sizes=(64, 48, 64), activation=activation, spectral_norm_hidden=True).to(dtype)
    with th.no_grad():
        for layer in model.hidden:
            layer.bias.normal_(0.0, 1.0)  # type: ignore[operator]
        model.mean_head.bias.normal_(0.0, 1.0)
        model.var_head.bias.normal_(0.0, 1.0)
        model.hidden[0].parametrizations.weight.original.mul_(4.0)  # type: ignore[union-attr, operator]
    return trained_like(model)


def test_batched_forward_matches_forward() -> None:
    model = trained_like(CAIModel(25, 4, 3, hidden_sizes=(64, 64)))
    obs, _ = make_inputs(9)
    actions = th.rand(9, 5, 4)
    mean, var = BatchedForward(model)(obs, actions)
    flat_mean, flat_var = reference_forward(model, obs, actions)
    assert mean.shape == var.shape == (9, 5, 3)
    th.testing.assert_close(mean, flat_mean, rtol=1e-5, atol=1e-5)
    th.testing.assert_close(var, flat_var, rtol=1e-5, atol=1e-5)
    model.train()  # BatchNorm would need the batch statistics of the repeated batch: not this path
    with pytest.raises(RuntimeError, match="eval mode"):
        BatchedForward(model)(obs, actions)


@pytest.mark.parametrize("activation", ["tanh", "relu"])
@pytest.mark.parametrize("dtype", [th.float64, th.float32])
def test_sigmoid_form_and_split_first_layer_match_forward_with_saturated_units(activation: str, dtype: th.dtype) -> None:
    # tanh(z) = 2σ(2z) − 1 with the affine maps folded into the weights is the same function: in float64 the batched
    # query and the plain forward agree to rounding, also where the units saturate.
    model = big_pre_activation_model(activation, dtype)
    batched = BatchedForward(model)
    assert batched.tanh_as_sigmoid == (activation == "tanh")
    obs, _ = make_inputs(16)
    obs, actions = obs.to(dtype), (th.rand(16, 7, 4, dtype=th.float64) * 2 - 1).to(dtype)
    with th.no_grad(), parametrize.cached():
        mean, var = batched(obs, actions)
        flat_mean, flat_var = reference_forward(model, obs, actions)
        assert model.input_norm is not None
        first = model.hidden[0](model.input_norm(th.cat([obs.repeat_interleave(7, 0), actions.reshape(-1, 4)], 1)))
    assert float(first.abs().max()) > 5.0  # saturated units are part of the check
    tolerance = 1e-12 if dtype == th.float64 else 1e-5
    th.testing.assert_close(mean, flat_mean, rtol=tolerance, atol=tolerance)
    th.testing.assert_close(var, flat_var, rtol=tolerance, atol=tolerance)


@pytest.mark.parametrize("activation", ["tanh", "relu"])
def test_workspace_gives_the_same_outputs_and_is_reused(activation: str) -> None:
    model = big_pre_activation_model(activation)
    batched = BatchedForward(model)
    obs, _ = make_inputs(10)
    actions = th.rand(10, 6, 4) * 2 - 1
    workspace = batched.new_workspace(100)
    assert [buffer.shape for buffer in workspace] == [(100 * 64,), (100 * 64,)]
    assert batched.workspace_size(60) == 60 * 64
    with th.inference_mode():
        expected = batched(obs, actions)
        for _ in range(2):  # a second call on the used buffers must not see the first call's values
            got = batched(obs, actions, workspace=workspace)
            for a, b in zip(got, expected, strict=True):
                th.testing.assert_close(a, b, rtol=1e-6, atol=1e-6)
                assert a.untyped_storage().data_ptr() not in {w.untyped_storage().data_ptr() for w in workspace}
    flat_mean, _ = reference_forward(model, obs, actions)
    th.testing.assert_close(got[0], flat_mean.detach(), rtol=1e-5, atol=1e-5)


def test_pooled_workspaces_are_reused_and_resized() -> None:
    model = big_pre_activation_model()
    batched = BatchedForward(model)
    obs, _ = make_inputs(10)
    actions = th.rand(10, 6, 4) * 2 - 1
    with th.inference_mode():
        expected = batched(obs, actions)
        first = batched.call_pooled(obs, actions, min_rows=100)
        (pair,) = [batched._workspaces.get_nowait()]
        assert batched._workspaces.empty() and pair[0].numel() == batched.workspace_size(100)
        batched._workspaces.put(pair)
        second = batched.call_pooled(obs, actions, min_rows=100)  # the same buffers again: the same values
        assert batched._workspaces.get_nowait() is pair
        for a, b, c in zip(first, second, expected, strict=True):
            assert th.equal(a, b) and th.equal(a, c)
        batched._workspaces.put(pair)
        more = th.rand(10, 12, 4) * 2 - 1  # more rows than the pooled pair holds: replaced by a larger one
        batched.call_pooled(obs, more, min_rows=100)
        assert batched._workspaces.get_nowait()[0].numel() == batched.workspace_size(120)


def test_weights_cached_computes_the_batched_query_weights_once() -> None:
    model = big_pre_activation_model()
    batched = BatchedForward(model)
    obs, _ = make_inputs(5)
    actions = th.rand(5, 4, 4) * 2 - 1
    with th.no_grad():
        expected = batched(obs, actions)
        with batched.weights_cached():
            assert batched._layers is None
            first = batched(obs, actions)
            layers = batched._layers
            assert layers is not None
            with batched.weights_cached():  # nested: the same cache
                batched(obs, actions)
            assert batched._layers is layers
            second = batched(obs, actions)
            assert batched._layers is layers
        assert batched._layers is layers  # kept for the next context while the weights are the same
        with batched.weights_cached():
            third = batched(obs, actions)
            assert batched._layers is layers
        # Any in-place change of a parameter (an optimizer step, load_state_dict) makes it compute them again.
        state = {key: value.clone() for key, value in model.state_dict().items()}
        next(model.parameters()).mul_(1.5)
        with batched.weights_cached():
            changed = batched(obs, actions)
            assert batched._layers is not layers
        model.load_state_dict(state)
        with batched.weights_cached():
            restored = batched(obs, actions)
    assert not th.equal(changed[0], expected[0])
    for got in (first, second, third, restored):
        for a, b in zip(got, expected, strict=True):
            assert th.equal(a, b)
    batched._layers = None
    with batched.weights_cached():  # with autograd on, nothing is cached (the graph must reach the parameters)
        mean, _ = batched(obs, actions)
        assert batched._layers is None
        mean.sum().backward()
    assert model.mean_head.weight.grad is not None and float(model.mean_head.weight.grad.abs().sum()) > 0


def test_batched_query_uses_each_layers_own_activation() -> None:
    # An activation class with parameters (PReLU) gets one instance per layer; the batched query must apply each
    # layer's own, as forward does.
    model = CAIModel(25, 4, 3, hidden_sizes=(16, 16, 16), activation=nn.PReLU)
    with th.no_grad():
        for slope, activation in zip((0.05, 0.5, -0.7), model.activations, strict=True):
            activation.weight.fill_(slope)  # type: ignore[operator]
    model = trained_like(model)
    batched = BatchedForward(model)
    obs, _ = make_inputs(6)
    actions = th.rand(6, 5, 4) * 2 - 1
    with th.no_grad():
        mean, var = batched(obs, actions, workspace=batched.new_workspace(30))
        flat_mean, flat_var = reference_forward(model, obs, actions)
    th.testing.assert_close(mean, flat_mean, rtol=1e-5, atol=1e-6)
    th.testing.assert_close(var, flat_var, rtol=1e-5, atol=1e-6)


def test_pickle_and_deepcopy_drop_the_scratch() -> None:
    model = trained_like(CAIModel(25, 4, 3, hidden_sizes=(16,), spectral_norm_variance=False))  # torch pickles it
    batched = BatchedForward(model)
    obs, _ = make_inputs(3)
    actions = th.rand(3, 4, 4) * 2 - 1
    with th.inference_mode():
        expected = batched.call_pooled(obs, actions, min_rows=12)
    assert not batched._workspaces.empty()
    for clone in (pickle.loads(pickle.dumps(batched)), copy.deepcopy(batched)):
        assert clone._workspaces.empty() and clone._layers is None and clone.model is not model
        with th.inference_mode():
            for a, b in zip(clone(obs, actions), expected, strict=True):
                assert th.equal(a, b)


def test_batched_forward_errors() -> None:
    model = CAIModel(25, 4, 3, hidden_sizes=(32,)).eval()
    batched = BatchedForward(model)
    obs, action = make_inputs(4)
    actions = th.rand(4, 3, 4)
    with pytest.raises(TypeError, match="CAIModel"):
        BatchedForward(nn.Linear(2, 2))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="actions"):
        batched(obs, action)
    with pytest.raises(ValueError, match="obs must have shape"):
        batched(obs[:, :3], actions)
    with pytest.raises(RuntimeError, match="no_grad"):
        batched(obs, actions, workspace=batched.new_workspace(12))
    with th.no_grad():
        with pytest.raises(ValueError, match="at least 384 elements"):
            batched(obs, actions, workspace=batched.new_workspace(11))
        with pytest.raises(ValueError, match="two 1-D tensors"):
            batched(obs, actions, workspace=batched.new_workspace(12)[:1])
        with pytest.raises(TypeError, match="dtype"):
            batched(obs, actions, workspace=tuple(b.double() for b in batched.new_workspace(12)))
    with pytest.raises(ValueError, match="rows"):
        batched.new_workspace(0)


@pytest.mark.parametrize("d", [1, 2, 3, 10, 33, 64, 65])
@pytest.mark.parametrize("dtype", [th.float32, th.float64])
def test_no_grad_bounds_match_the_log_space_reference(d: int, dtype: th.dtype) -> None:
    # Without autograd the bounds come from unshifted sums of exponentials and a product of variance ratios instead of
    # one log per pair and dimension (up to D = 64; D = 65 takes the reference). Both must agree, also for variances
    # from 1e-8 to 1e3 and means from near-identical to far apart.
    gen = th.Generator().manual_seed(d)
    mean = th.randn(40, 16, d, generator=gen, dtype=th.float64) * th.logspace(-4, 3, 40, dtype=th.float64)[:, None, None]
    var = 10.0 ** (th.rand(40, 16, d, generator=gen, dtype=th.float64) * 11 - 8)
    mean, var = mean.to(dtype), var.to(dtype)
    tolerance = {"rtol": 1e-12, "atol": 1e-12} if dtype == th.float64 else {"rtol": 1e-5, "atol": 2e-5}
    for approx in KL_APPROXIMATIONS:
        with th.inference_mode():
            fast = kl_to_mixture_no_grad(mean, var, approx)  # type: ignore[arg-type]
        reference = kl_to_mixture(mean, var, approx)  # type: ignore[arg-type]
        assert fast.shape == (40, 16) and fast.dtype == dtype
        assert th.isfinite(fast).all() and (fast >= 0).all()
        th.testing.assert_close(fast, reference, **tolerance)  # type: ignore[arg-type]
    assert float(kl_to_mixture(mean, var).max()) > 1.0  # the rows span near-identical to well-separated mixtures


def test_no_grad_bounds_on_identical_and_separated_components() -> None:
    # Identical components: exactly 0 up to float32 rounding; far apart: U = log K, L = log K + (D/2)(log 2 − 1).
    gen = th.Generator().manual_seed(0)
    for dtype in (th.float32, th.float64):
        mean = th.randn(6, 1, 3, generator=gen, dtype=th.float64).to(dtype).expand(-1, 16, -1).contiguous()
        var = th.rand(6, 1, 3, generator=gen, dtype=th.float64).add(0.1).to(dtype).expand(-1, 16, -1).contiguous()
        upper, lower = mixture_bounds_no_grad(mean, var)
        assert float(upper.abs().max()) <= 1e-6 and float(lower.abs().max()) <= 1e-6
    mean = th.arange(32, dtype=th.float64).mul(1e3).view(1, 32, 1).expand(-1, -1, 3).contiguous()
    upper, lower = mixture_bounds_no_grad(mean, th.ones_like(mean))
    log_k = th.log(th.tensor(32.0, dtype=th.float64))
    th.testing.assert_close(upper, log_k.expand(1, 32), rtol=1e-12, atol=1e-12)
    th.testing.assert_close(lower, (log_k + 1.5 * (th.log(th.tensor(2.0)) - 1)).expand(1, 32).double(), rtol=1e-7, atol=0)


def test_no_grad_bounds_refuse_gradients_and_high_dimensions() -> None:
    mean, var = th.zeros(2, 3, 4, requires_grad=True), th.ones(2, 3, 4)
    with pytest.raises(RuntimeError, match="autograd"):
        mixture_bounds_no_grad(mean, var)
    with pytest.raises(ValueError, match=f"D <= {MAX_DIMS_WITHOUT_LOGS}"):
        mixture_bounds_no_grad(th.zeros(2, 3, MAX_DIMS_WITHOUT_LOGS + 1), th.ones(2, 3, MAX_DIMS_WITHOUT_LOGS + 1))
    upper, lower = mixture_bounds_no_grad(mean.detach(), var, want_upper=True, want_lower=False)
    assert upper.shape == (2, 3) and lower.numel() == 0
