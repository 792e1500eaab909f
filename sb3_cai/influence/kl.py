"""KL divergence of a diagonal Gaussian to an equal-weight mixture of diagonal Gaussians, and the CAI estimate: the
reference formulas of supplementary A.4 (method spec §1), in log space.

Every function here is pure and batched: the input ``mean`` and ``var`` have shape ``(N, K, D)``, where row ``n``
holds ``K`` Gaussians ``N_k = N(mean[n, k], diag(var[n, k]))`` over ``D`` dimensions and these same ``K``
Gaussians, with weight ``1/K`` each, form the mixture of that row. With ``M = K`` components:

- ``KL(N_k || N_m) = ½ Σ_d [(v_kd + (μ_md − μ_kd)²)/v_md + log v_md − log v_kd − 1]``
- ``log Z_km = log ∫ N_k N_m = −½ Σ_d [log 2π + log(v_kd + v_md) + (μ_kd − μ_md)²/(v_kd + v_md)]``
- ``H(N_k) = ½ Σ_d (1 + log 2π + log v_kd)``
- upper ("variational") bound ``U_k = log M − logsumexp_m(−KL(N_k || N_m))``
- lower ("product") bound ``L_k = max(0, log M − H(N_k) − logsumexp_m(log Z_km))``
- the estimate of every CAI experiment ``KL_k ≈ ½(U_k + L_k)``, and ``CAI = mean_k KL_k``.

The code has no Python loop over ``N`` or ``K``, works in any floating dtype on any device and with autograd, and
every sum of exponentials is a ``logsumexp``, so none overflows or vanishes for very small or very large variances.
Scoring, which needs no gradients, computes the same bounds faster with
:func:`sb3_cai.influence.fast.kl_to_mixture_no_grad`.
"""

import math
from typing import Literal, get_args

import torch as th

KLApproximation = Literal["var_prod", "upper", "lower", "mean"]
KL_APPROXIMATIONS: tuple[str, ...] = get_args(KLApproximation)

_LOG_2PI = math.log(2.0 * math.pi)


def check_gaussians(mean: th.Tensor, var: th.Tensor, check_values: bool = True) -> None:
    """
    Check that ``mean`` and ``var`` describe ``N`` rows of ``K`` diagonal Gaussians.

    :param mean: Means of shape (N, K, D).
    :param var: Variances of the same shape; every entry must be positive.
    :param check_values: Also check that every value is finite and every variance positive. This reads the
        tensors back to the host (a device synchronisation), so callers that already checked can skip it.
    :raises TypeError: if an input is not a floating-point tensor.
    :raises ValueError: if the shapes differ, are not 3-D, have an empty axis, or a value is invalid.
    """
    for name, tensor in (("mean", mean), ("var", var)):
        if not isinstance(tensor, th.Tensor):
            raise TypeError(f"{name} must be a torch.Tensor, got {type(tensor).__name__}")
        if not tensor.is_floating_point():
            raise TypeError(f"{name} must be a floating-point tensor, got dtype {tensor.dtype}")
    if mean.ndim != 3:
        raise ValueError(f"mean must have shape (N, K, D) (3 dimensions), got shape {tuple(mean.shape)}")
    if mean.shape != var.shape:
        raise ValueError(f"mean and var must have the same shape, got {tuple(mean.shape)} and {tuple(var.shape)}")
    if mean.dtype != var.dtype or mean.device != var.device:
        raise TypeError(
            f"mean and var must share dtype and device, got {mean.dtype}/{mean.device} and {var.dtype}/{var.device}"
        )
    if mean.shape[1] < 1 or mean.shape[2] < 1:
        raise ValueError(f"mean and var need K >= 1 components and D >= 1 dimensions, got shape {tuple(mean.shape)}")
    if check_values:
        if not bool(th.isfinite(mean).all()):
            raise ValueError("mean contains non-finite values (NaN or inf)")
        if not bool(th.isfinite(var).all()):
            raise ValueError("var contains non-finite values (NaN or inf)")
        if not bool((var > 0).all()):
            raise ValueError("var must be strictly positive everywhere")


def gaussian_entropy(var: th.Tensor) -> th.Tensor:
    """
    Differential entropy of diagonal Gaussians, ``H = ½ Σ_d (1 + log 2π + log v_d)``.

    :param var: Variances of shape (..., D).
    :return: Entropies of shape (...), in nats.
    """
    return 0.5 * (var.shape[-1] * (1.0 + _LOG_2PI) + th.log(var).sum(dim=-1))


def _squared_mean_differences(mean: th.Tensor) -> th.Tensor:
    """``(μ_kd − μ_md)²`` for all pairs, shape (N, K, K, D): the difference is squared as it is, because expanding the
    square would cancel catastrophically for nearly equal means with small variances."""
    diff = mean.unsqueeze(2) - mean.unsqueeze(1)
    return diff * diff


def pairwise_kl(mean: th.Tensor, var: th.Tensor) -> th.Tensor:
    """
    KL divergences ``KL(N_k || N_m)`` between all pairs of components of each row.

    :param mean: Means of shape (N, K, D).
    :param var: Variances of shape (N, K, D).
    :return: Tensor of shape (N, K, K) whose entry ``[n, k, m]`` is ``KL(N_k || N_m)``; the diagonal is exactly 0.
    """
    log_var_sum = th.log(var).sum(dim=-1)  # (N, K)
    # Σ_d (v_k + (μ_m − μ_k)²) / v_m; for identical components each term is exactly 1.
    ratio = ((var.unsqueeze(2) + _squared_mean_differences(mean)) / var.unsqueeze(1)).sum(dim=-1)
    # Grouped so that identical components give exactly (D - D) + (S - S) = 0.
    return 0.5 * ((ratio - var.shape[-1]) + (log_var_sum.unsqueeze(1) - log_var_sum.unsqueeze(2)))


def pairwise_log_overlap(mean: th.Tensor, var: th.Tensor) -> th.Tensor:
    """
    Log normalisers of the products of pairs of components, ``log Z_km = log ∫ N_k(x) N_m(x) dx``.

    :param mean: Means of shape (N, K, D).
    :param var: Variances of shape (N, K, D).
    :return: Tensor of shape (N, K, K), symmetric in ``k`` and ``m``.
    """
    var_sum = var.unsqueeze(2) + var.unsqueeze(1)  # (N, K, K, D)
    quad = (_squared_mean_differences(mean) / var_sum).sum(dim=-1)
    return -0.5 * (var.shape[-1] * _LOG_2PI + th.log(var_sum).sum(dim=-1) + quad)


def kl_upper_bound(mean: th.Tensor, var: th.Tensor) -> th.Tensor:
    """
    Variational ("upper") estimate ``U_k = log K − logsumexp_m(−KL(N_k || N_m))``, an upper bound on the KL.

    :param mean: Means of shape (N, K, D).
    :param var: Variances of shape (N, K, D).
    :return: Tensor of shape (N, K), in ``[0, log K]``.
    """
    kl = pairwise_kl(mean, var)
    # Rounding can leave -1 ulp where the true value is 0; the bound itself is never negative.
    return (math.log(kl.shape[-1]) - th.logsumexp(-kl, dim=-1)).clamp_min(0.0)


def kl_lower_bound(mean: th.Tensor, var: th.Tensor) -> th.Tensor:
    """
    Product ("lower") estimate ``L_k = max(0, log K − H(N_k) − logsumexp_m(log Z_km))``, a lower bound on the KL.

    :param mean: Means of shape (N, K, D).
    :param var: Variances of shape (N, K, D).
    :return: Tensor of shape (N, K), in ``[0, log K + (D/2)(log 2 − 1)]``.
    """
    log_overlap = pairwise_log_overlap(mean, var)
    lower = math.log(log_overlap.shape[-1]) - gaussian_entropy(var) - th.logsumexp(log_overlap, dim=-1)
    return lower.clamp_min(0.0)


def kl_var_prod(mean: th.Tensor, var: th.Tensor) -> th.Tensor:
    """
    The default estimate ``½(U_k + L_k)``, closer to the true KL than either bound alone.

    :param mean: Means of shape (N, K, D).
    :param var: Variances of shape (N, K, D).
    :return: Tensor of shape (N, K).
    """
    return 0.5 * (kl_upper_bound(mean, var) + kl_lower_bound(mean, var))


def kl_to_averaged_gaussian(mean: th.Tensor, var: th.Tensor) -> th.Tensor:
    """
    The "mean" variant: ``KL(N_k || N(mean_m μ_m, mean_m v_m))``, the KL to one Gaussian with the averaged means and
    averaged variances (not moment matching: the spread of the means is not added to the variance).

    :param mean: Means of shape (N, K, D).
    :param var: Variances of shape (N, K, D).
    :return: Tensor of shape (N, K), non-negative.
    """
    mean_bar = mean.mean(dim=1, keepdim=True)
    var_bar = var.mean(dim=1, keepdim=True)
    diff = mean - mean_bar
    kl = 0.5 * (((var + diff * diff) / var_bar - 1.0) + (th.log(var_bar) - th.log(var))).sum(dim=-1)
    return kl.clamp_min(0.0)


def kl_to_mixture(
    mean: th.Tensor,
    var: th.Tensor,
    approx: KLApproximation = "var_prod",
    validate: bool = True,
) -> th.Tensor:
    """
    Estimate ``KL(N_k || (1/K) Σ_m N_m)`` for every component ``k`` of every row.

    The KL of a Gaussian to a Gaussian mixture has no closed form. The default ``"var_prod"`` is the estimate used in
    every CAI experiment: the average ``½(U_k + L_k)`` of the variational upper bound and the product lower bound
    (Durrieu et al.), which is closer to the truth than either bound alone.

    :param mean: Means of shape (N, K, D).
    :param var: Variances of shape (N, K, D), strictly positive.
    :param approx: ``"var_prod"`` for ½(U + L), ``"upper"`` for U, ``"lower"`` for L, ``"mean"`` for the KL to the
        Gaussian with averaged means and variances.
    :param validate: Check shapes *and* values (finite, positive variances). Shapes are always checked; set this to
        ``False`` only when the caller has checked the values already, to avoid a device synchronisation.
    :return: Tensor of shape (N, K) in the dtype and on the device of the inputs; every entry is ``>= 0``.
    """
    if approx not in KL_APPROXIMATIONS:
        raise ValueError(f"approx must be one of {KL_APPROXIMATIONS}, got {approx!r}")
    check_gaussians(mean, var, check_values=validate)
    if approx == "upper":
        return kl_upper_bound(mean, var)
    if approx == "lower":
        return kl_lower_bound(mean, var)
    if approx == "mean":
        return kl_to_averaged_gaussian(mean, var)
    return kl_var_prod(mean, var)


def cai_from_gaussians(
    mean: th.Tensor,
    var: th.Tensor,
    approx: KLApproximation = "var_prod",
    validate: bool = True,
) -> th.Tensor:
    """
    The CAI estimate of each row: the mean over ``k`` of :func:`kl_to_mixture` (paper Eq. 4).

    With ``N_k`` the model's prediction for the ``k``-th sampled action, this estimates the mutual information
    between action and next state in that state, i.e. how much the agent's action influences the target.

    :param mean: Means of shape (N, K, D).
    :param var: Variances of shape (N, K, D), strictly positive.
    :param approx: See :func:`kl_to_mixture`.
    :param validate: See :func:`kl_to_mixture`.
    :return: Tensor of shape (N,).
    """
    return kl_to_mixture(mean, var, approx=approx, validate=validate).mean(dim=1)
