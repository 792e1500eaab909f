"""KL of a Gaussian to a Gaussian mixture: closed forms, brute force, Monte Carlo and the bounds of the spec (§1), for
the reference (sb3_cai.influence.kl) and for the no-autograd form that scoring takes (sb3_cai.influence.fast)."""

import math
from collections.abc import Callable

import numpy as np
import pytest
import torch as th
from torch.distributions import Independent, Normal, kl_divergence

from sb3_cai.influence import KL_APPROXIMATIONS, cai_from_gaussians, gaussian_entropy, kl_to_mixture
from sb3_cai.influence.fast import kl_to_mixture_no_grad
from sb3_cai.influence.kl import pairwise_kl, pairwise_log_overlap

LOG_2PI = math.log(2 * math.pi)

KLFunction = Callable[..., th.Tensor]


def fast_kl(mean: th.Tensor, var: th.Tensor, approx: str = "var_prod") -> th.Tensor:
    with th.inference_mode():
        return kl_to_mixture_no_grad(mean, var, approx)  # type: ignore[arg-type]


# Every property below holds for both forms of the estimate.
both_forms = pytest.mark.parametrize("kl", [kl_to_mixture, fast_kl], ids=["reference", "fast"])


def random_gaussians(n: int, k: int, d: int, seed: int = 0, dtype: th.dtype = th.float64) -> tuple[th.Tensor, th.Tensor]:
    gen = th.Generator().manual_seed(seed)
    mean = th.randn(n, k, d, generator=gen, dtype=dtype) * 2
    var = th.exp(th.randn(n, k, d, generator=gen, dtype=dtype))
    return mean, var


def brute_force(mean: np.ndarray, var: np.ndarray) -> dict[str, np.ndarray]:
    """Every estimate with explicit loops, straight from the formulas of the spec."""
    n_rows, k_comp, d = mean.shape
    out = {name: np.zeros((n_rows, k_comp)) for name in KL_APPROXIMATIONS}
    for n in range(n_rows):
        for k in range(k_comp):
            kls, log_z = [], []
            for m in range(k_comp):
                kl = 0.0
                lz = 0.0
                for j in range(d):
                    vk, vm, dm = var[n, k, j], var[n, m, j], mean[n, m, j] - mean[n, k, j]
                    kl += 0.5 * ((vk + dm**2) / vm + math.log(vm) - math.log(vk) - 1)
                    lz += -0.5 * (LOG_2PI + math.log(vk + vm) + dm**2 / (vk + vm))
                kls.append(kl)
                log_z.append(lz)
            entropy = sum(0.5 * (1 + LOG_2PI + math.log(var[n, k, j])) for j in range(d))
            upper = math.log(k_comp) - math.log(sum(math.exp(-x) for x in kls))
            lower = max(0.0, math.log(k_comp) - entropy - math.log(sum(math.exp(x) for x in log_z)))
            mu_bar, v_bar = mean[n].mean(0), var[n].mean(0)
            mean_kl = sum(
                0.5 * ((var[n, k, j] + (mean[n, k, j] - mu_bar[j]) ** 2) / v_bar[j] + math.log(v_bar[j] / var[n, k, j]) - 1)
                for j in range(d)
            )
            out["upper"][n, k], out["lower"][n, k], out["mean"][n, k] = upper, lower, mean_kl
            out["var_prod"][n, k] = 0.5 * (upper + lower)
    return out


@both_forms
@pytest.mark.parametrize("approx", KL_APPROXIMATIONS)
def test_matches_brute_force(kl: KLFunction, approx: str) -> None:
    mean, var = random_gaussians(4, 5, 3, seed=1)
    expected = brute_force(mean.numpy(), var.numpy())[approx]
    np.testing.assert_allclose(kl(mean, var, approx).numpy(), expected, rtol=1e-10, atol=1e-12)


@both_forms
@pytest.mark.parametrize("approx", KL_APPROXIMATIONS)
def test_one_component_and_identical_components_are_zero(kl: KLFunction, approx: str) -> None:
    mean, var = random_gaussians(6, 1, 3)
    assert th.equal(kl(mean, var, approx), th.zeros(6, 1, dtype=mean.dtype))
    for dtype in (th.float32, th.float64):
        same_mean = mean.to(dtype).expand(-1, 16, -1).contiguous()
        same_var = var.to(dtype).expand(-1, 16, -1).contiguous()
        values = kl(same_mean, same_var, approx)
        assert values.shape == (6, 16)
        assert float(values.abs().max()) <= 1e-6


@both_forms
def test_well_separated_components_closed_form(kl: KLFunction) -> None:
    # Far apart: the mixture density at N_1's mass is ½ N_1, so KL = log 2 exactly;
    # U -> log 2 and L -> log 2 + (D/2)(log 2 - 1).
    d = 3
    mean = th.zeros(1, 2, d, dtype=th.float64)
    mean[0, 1] = 1e3
    var = th.ones(1, 2, d, dtype=th.float64)
    np.testing.assert_allclose(kl(mean, var, "upper").numpy(), math.log(2), rtol=1e-12)
    np.testing.assert_allclose(kl(mean, var, "lower").numpy(), math.log(2) + d / 2 * (math.log(2) - 1), rtol=1e-12)
    np.testing.assert_allclose(kl(mean, var).mean(1).numpy(), math.log(2) + d / 4 * (math.log(2) - 1), rtol=1e-12)
    np.testing.assert_allclose(cai_from_gaussians(mean, var).numpy(), math.log(2) + d / 4 * (math.log(2) - 1), rtol=1e-12)


def test_mean_variant_closed_form() -> None:
    # Equal variances v: KL(N_k || N(mu_bar, v)) = sum_d (mu_k - mu_bar)^2 / (2 v).
    mean = th.tensor([[[0.0, 1.0], [2.0, -1.0], [4.0, 3.0]]], dtype=th.float64)
    var = th.full_like(mean, 0.5)
    expected = ((mean - mean.mean(1, keepdim=True)) ** 2).sum(-1) / (2 * 0.5)
    th.testing.assert_close(kl_to_mixture(mean, var, "mean"), expected)


def test_pairwise_kl_against_torch_distributions() -> None:
    mean, var = random_gaussians(3, 4, 2, seed=2)
    dists = Independent(Normal(mean, var.sqrt()), 1)
    expected = th.stack(
        [
            kl_divergence(
                Independent(Normal(mean[:, k : k + 1], var[:, k : k + 1].sqrt()), 1),
                dists,
            )
            for k in range(4)
        ],
        dim=1,
    )
    th.testing.assert_close(pairwise_kl(mean, var), expected)
    assert th.equal(th.diagonal(pairwise_kl(mean, var), dim1=1, dim2=2), th.zeros(3, 4, dtype=th.float64))


def test_log_overlap_against_numerical_integration() -> None:
    mean = th.tensor([[[0.3], [-1.2]]], dtype=th.float64)
    var = th.tensor([[[0.4], [2.5]]], dtype=th.float64)
    x = th.linspace(-30, 30, 600_001, dtype=th.float64)
    dens = [Normal(mean[0, i, 0], var[0, i, 0].sqrt()).log_prob(x).exp() for i in range(2)]
    numeric = th.trapezoid(dens[0] * dens[1], x).log()
    th.testing.assert_close(pairwise_log_overlap(mean, var)[0, 0, 1], numeric, rtol=1e-8, atol=1e-10)


@pytest.mark.parametrize(
    "params",
    [
        ([0.0, 0.0], [1.0, 0.3], [1.0, 2.0], [0.5, 1.0]),  # overlapping, different scales
        ([0.0, 0.0], [3.0, -1.0], [0.2, 0.2], [0.2, 0.2]),  # well separated
        ([0.0, 0.5], [0.5, 0.0], [1.0, 1.0], [1.0, 1.0]),  # close
    ],
)
@both_forms
def test_bounds_contain_monte_carlo_kl(kl: KLFunction, params: tuple[list[float], ...]) -> None:
    """Two components: L_k <= KL(N_k || ½ N_1 + ½ N_2) <= U_k, the true KL estimated by 200k samples."""
    mu1, mu2, v1, v2 = (th.tensor(p, dtype=th.float64) for p in params)
    mean, var = th.stack([mu1, mu2])[None], th.stack([v1, v2])[None]
    gen = th.Generator().manual_seed(0)
    comps = [Independent(Normal(m, v.sqrt()), 1) for m, v in ((mu1, v1), (mu2, v2))]
    lower, upper = kl(mean, var, "lower")[0], kl(mean, var, "upper")[0]
    for k in range(2):
        x = mu1.new_empty(200_000, 2).normal_(generator=gen) * var[0, k].sqrt() + mean[0, k]
        log_mix = th.logsumexp(th.stack([c.log_prob(x) for c in comps]), dim=0) - math.log(2)
        samples = comps[k].log_prob(x) - log_mix
        mc, err = float(samples.mean()), float(samples.std()) / math.sqrt(len(samples))
        assert float(lower[k]) - 4 * err <= mc <= float(upper[k]) + 4 * err, (float(lower[k]), mc, float(upper[k]))


@both_forms
def test_bound_facts_on_random_inputs(kl: KLFunction) -> None:
    k, d = 32, 3
    mean, var = random_gaussians(200, k, d, seed=3)
    upper, lower = kl(mean, var, "upper"), kl(mean, var, "lower")
    estimate = kl(mean, var)
    assert (lower >= 0).all() and (estimate >= 0).all() and (kl(mean, var, "mean") >= 0).all()
    assert (upper <= math.log(k) + 1e-12).all()
    assert (lower <= math.log(k) + d / 2 * (math.log(2) - 1) + 1e-12).all()
    assert (lower <= upper + 1e-12).all()
    th.testing.assert_close(estimate, 0.5 * (upper + lower))
    assert float(estimate.mean(1).max()) <= 3.24
    assert float(cai_from_gaussians(mean, var).max()) <= 3.24


@both_forms
def test_float32_matches_float64(kl: KLFunction) -> None:
    mean, var = random_gaussians(64, 32, 3, seed=4)
    for approx in KL_APPROXIMATIONS:
        double = kl(mean, var, approx)
        single = kl(mean.float(), var.float(), approx)
        assert single.dtype == th.float32 and double.dtype == th.float64
        th.testing.assert_close(single.double(), double, rtol=1e-4, atol=1e-5)


@both_forms
@pytest.mark.parametrize("dtype", [th.float32, th.float64])
def test_extreme_variances_stay_finite_and_bounded(kl: KLFunction, dtype: th.dtype) -> None:
    gen = th.Generator().manual_seed(5)
    mean = (th.randn(50, 32, 3, generator=gen) * 1e3).to(dtype)
    var = th.where(th.rand(50, 32, 3, generator=gen) < 0.5, 1e-8, 200.0).to(dtype)
    for approx in KL_APPROXIMATIONS:
        values = kl(mean, var, approx)
        assert th.isfinite(values).all() and (values >= 0).all()
    # ½(U + L) <= log K + (D/4)(log 2 - 1) (≈ 3.24 for K = 32, D = 3), reached by these well-separated components.
    bound = math.log(32) + 3 / 4 * (math.log(2) - 1)
    assert (kl(mean, var) <= bound + 1e-4).all()
    assert float(kl(mean, var).max()) > bound - 1e-3


def test_cai_is_mean_over_components_and_differentiable() -> None:
    mean, var = random_gaussians(5, 8, 2, seed=6)
    mean.requires_grad_(True)
    cai = cai_from_gaussians(mean, var)
    assert cai.shape == (5,)
    th.testing.assert_close(cai, kl_to_mixture(mean, var).mean(1))
    cai.sum().backward()
    assert mean.grad is not None and th.isfinite(mean.grad).all()


def test_entropy_closed_form() -> None:
    var = th.tensor([[0.5, 2.0, 1.0]], dtype=th.float64)
    expected = Independent(Normal(th.zeros(1, 3, dtype=th.float64), var.sqrt()), 1).entropy()
    th.testing.assert_close(gaussian_entropy(var), expected)


@pytest.mark.skipif(not th.cuda.is_available(), reason="needs CUDA")
@both_forms
def test_cuda_matches_cpu(kl: KLFunction) -> None:
    mean, var = random_gaussians(16, 32, 3, seed=7, dtype=th.float32)
    th.testing.assert_close(kl(mean.cuda(), var.cuda()).cpu(), kl(mean, var), rtol=1e-4, atol=1e-5)


def test_bad_inputs_raise() -> None:
    mean, var = random_gaussians(2, 3, 2)
    with pytest.raises(ValueError, match="shape"):
        kl_to_mixture(mean[0], var[0])
    with pytest.raises(ValueError, match="same shape"):
        kl_to_mixture(mean, var[:, :2])
    with pytest.raises(ValueError, match="approx"):
        kl_to_mixture(mean, var, "sandwich")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="positive"):
        kl_to_mixture(mean, -var)
    with pytest.raises(ValueError, match="non-finite"):
        kl_to_mixture(mean.clone().fill_(float("nan")), var)
    with pytest.raises(ValueError, match="non-finite"):
        cai_from_gaussians(mean, var.clone().fill_(float("inf")))
    with pytest.raises(TypeError, match="floating"):
        kl_to_mixture(mean.long(), var)
    with pytest.raises(TypeError, match=r"torch\.Tensor"):
        kl_to_mixture(mean.numpy(), var)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="K >= 1"):
        kl_to_mixture(mean[:, :0], var[:, :0])
