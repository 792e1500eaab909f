"""KL divergence of a diagonal Gaussian to an equal-weight mixture of diagonal Gaussians, and the CAI estimate.

Every function here is pure and batched: the input ``mean`` and ``var`` have shape ``(N, K, D)``, where row ``n``
holds ``K`` Gaussians ``N_k = N(mean[n, k], diag(var[n, k]))`` over ``D`` dimensions and these same ``K``
Gaussians, with weight ``1/K`` each, form the mixture of that row (method spec §1, supplementary A.4). The code has
no Python loop over ``N`` or ``K``, works in any floating dtype on any device, and no sum of exponentials can
overflow or vanish for very small or very large variances: with autograd (and for D > 64) every such sum is a
``logsumexp``; the no-autograd path, which scoring takes, sums terms whose largest scale is known in closed form
(:func:`_bounds_no_grad`), which needs no max-shift and no logarithm per pair and dimension.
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


def _squared_differences(mean: th.Tensor) -> th.Tensor:
    """``(μ_kd − μ_md)²`` for all pairs, shape (N, K, K, D), summed elementwise later: expanding the square would
    cancel catastrophically for nearly equal means with small variances."""
    diff = mean.unsqueeze(2) - mean.unsqueeze(1)
    return diff * diff


def _pairwise_kl(var: th.Tensor, sq_diff: th.Tensor) -> th.Tensor:
    """Pairwise KL from the variances and the squared mean differences (see :func:`pairwise_kl`)."""
    log_var_sum = th.log(var).sum(dim=-1)  # (N, K)
    # (v_k + (μ_m − μ_k)²) / v_m; for identical components this is exactly 1, so the KL is exactly 0.
    ratio = ((var.unsqueeze(2) + sq_diff) / var.unsqueeze(1)).sum(dim=-1)
    # Grouped so that identical components give exactly (D - D) + (S - S) = 0.
    return 0.5 * ((ratio - var.shape[-1]) + (log_var_sum.unsqueeze(1) - log_var_sum.unsqueeze(2)))


def _pairwise_log_overlap(var: th.Tensor, sq_diff: th.Tensor) -> th.Tensor:
    """Pairwise log normalisers from the variances and the squared mean differences (see :func:`pairwise_log_overlap`)."""
    var_sum = var.unsqueeze(2) + var.unsqueeze(1)  # (N, K, K, D)
    quad = (sq_diff / var_sum).sum(dim=-1)
    return -0.5 * (var.shape[-1] * _LOG_2PI + th.log(var_sum).sum(dim=-1) + quad)


def pairwise_kl(mean: th.Tensor, var: th.Tensor) -> th.Tensor:
    """
    KL divergences ``KL(N_k || N_m)`` between all pairs of components of each row.

    :param mean: Means of shape (N, K, D).
    :param var: Variances of shape (N, K, D).
    :return: Tensor of shape (N, K, K) whose entry ``[n, k, m]`` is ``KL(N_k || N_m)``; the diagonal is exactly 0.
    """
    if _needs_grad(mean, var):
        return _pairwise_kl(var, _squared_differences(mean))
    return _pairwise_sums_no_grad(mean, var, want_kl=True, want_overlap=False)[0]


def pairwise_log_overlap(mean: th.Tensor, var: th.Tensor) -> th.Tensor:
    """
    Log normalisers of the products of pairs of components, ``log Z_km = log ∫ N_k(x) N_m(x) dx``.

    :param mean: Means of shape (N, K, D).
    :param var: Variances of shape (N, K, D).
    :return: Tensor of shape (N, K, K), symmetric in ``k`` and ``m``.
    """
    if _needs_grad(mean, var):
        return _pairwise_log_overlap(var, _squared_differences(mean))
    return _pairwise_sums_no_grad(mean, var, want_kl=False, want_overlap=True)[1]


def _upper_from_kl(kl: th.Tensor) -> th.Tensor:
    # Rounding can leave -1 ulp where the true value is 0; the bound itself is never negative.
    return (math.log(kl.shape[-1]) - th.logsumexp(-kl, dim=-1)).clamp_min(0.0)


def _lower_from_log_overlap(var: th.Tensor, log_overlap: th.Tensor) -> th.Tensor:
    lower = math.log(log_overlap.shape[-1]) - gaussian_entropy(var) - th.logsumexp(log_overlap, dim=-1)
    return lower.clamp_min(0.0)


def kl_upper_bound(mean: th.Tensor, var: th.Tensor) -> th.Tensor:
    """
    Variational ("upper") estimate ``U_k = log K − logsumexp_m(−KL(N_k || N_m))``, an upper bound on the KL.

    :param mean: Means of shape (N, K, D).
    :param var: Variances of shape (N, K, D).
    :return: Tensor of shape (N, K), in ``[0, log K]``.
    """
    if not _bounds_without_logs(mean, var):
        return _upper_from_kl(pairwise_kl(mean, var))
    return _bounds_no_grad(mean, var, want_upper=True, want_lower=False)[0]


def kl_lower_bound(mean: th.Tensor, var: th.Tensor) -> th.Tensor:
    """
    Product ("lower") estimate ``L_k = max(0, log K − H(N_k) − logsumexp_m(log Z_km))``, a lower bound on the KL.

    :param mean: Means of shape (N, K, D).
    :param var: Variances of shape (N, K, D).
    :return: Tensor of shape (N, K), in ``[0, log K + (D/2)(log 2 − 1)]``.
    """
    if not _bounds_without_logs(mean, var):
        return _lower_from_log_overlap(var, pairwise_log_overlap(mean, var))
    return _bounds_no_grad(mean, var, want_upper=False, want_lower=True)[1]


def _needs_grad(*tensors: th.Tensor) -> bool:
    return th.is_grad_enabled() and any(t.requires_grad for t in tensors)


def _accumulate_pairwise(
    mean: th.Tensor, var: th.Tensor, want_ratio: bool, want_overlap: bool, variance_share: bool
) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
    """
    The (N, K, K) pairwise sums over the D dimensions without autograd, one dimension at a time with in-place updates:
    no (N, K, K, D) temporaries and no reductions over the short last axis, which are what makes the broadcast form slow.

    :param want_ratio: Accumulate ``Σ_d (v_kd + (μ_kd − μ_md)²) / v_md``.
    :param want_overlap: Accumulate ``quad = Σ_d (μ_kd − μ_md)² / (v_kd + v_md)`` and a variance term.
    :param variance_share: The variance term is ``Π_d v_kd / (v_kd + v_md)`` (each factor in (0, 1), no log) instead
        of ``Σ_d log(v_kd + v_md)``.
    :return: ``(ratio_sum, quad, variance_term)``; unrequested ones are empty tensors.
    """
    n_rows, n_comp, n_dims = mean.shape
    mean_d, var_d = mean.permute(2, 0, 1).contiguous(), var.permute(2, 0, 1).contiguous()  # (D, N, K)
    shape = (n_rows, n_comp, n_comp)
    ratio_sum = mean.new_zeros(shape) if want_ratio else mean.new_empty(0)
    quad = mean.new_zeros(shape) if want_overlap else mean.new_empty(0)
    variance_term = mean.new_empty(0)
    if want_overlap:
        variance_term = mean.new_ones(shape) if variance_share else mean.new_zeros(shape)
    sq = mean.new_empty(shape)
    var_sum = mean.new_empty(shape) if want_overlap else mean.new_empty(0)
    for d in range(n_dims):  # D is the (small) target size, never N or K
        mu, v = mean_d[d], var_d[d]
        th.sub(mu.unsqueeze(2), mu.unsqueeze(1), out=sq)
        sq.mul_(sq)
        if want_overlap:
            th.add(v.unsqueeze(2), v.unsqueeze(1), out=var_sum)
            quad.addcdiv_(sq, var_sum)
            if variance_share:
                variance_term.mul_(v.unsqueeze(2)).div_(var_sum)
            else:
                variance_term.add_(var_sum.log_())
        if want_ratio:
            # (v_k + (μ_k − μ_m)²) / v_m, exactly 1 for identical components
            ratio_sum.addcdiv_(sq.add_(v.unsqueeze(2)), v.unsqueeze(1))
    return ratio_sum, quad, variance_term


def _pairwise_sums_no_grad(mean: th.Tensor, var: th.Tensor, want_kl: bool, want_overlap: bool) -> tuple[th.Tensor, th.Tensor]:
    """
    The (N, K, K) pairwise KL and log overlaps without autograd (see :func:`_accumulate_pairwise`).

    :return: ``(kl, log_overlap)``; an unrequested one is an empty tensor.
    """
    n_dims = mean.shape[-1]
    ratio_sum, quad, log_var_sums = _accumulate_pairwise(mean, var, want_kl, want_overlap, variance_share=False)
    kl = mean.new_empty(0)
    if want_kl:
        log_var = th.log(var).sum(dim=-1)
        kl = ratio_sum.sub_(n_dims).add_(log_var.unsqueeze(1) - log_var.unsqueeze(2)).mul_(0.5)
    log_overlap = mean.new_empty(0)
    if want_overlap:
        log_overlap = quad.add_(log_var_sums).add_(n_dims * _LOG_2PI).mul_(-0.5)
    return kl, log_overlap


# Up to this many dimensions the bounds are computed from sums of exponentials without a shift (see _bounds_no_grad).
_MAX_DIMS_WITHOUT_LOGS = 64


def _bounds_without_logs(mean: th.Tensor, var: th.Tensor) -> bool:
    """Whether the bounds take :func:`_bounds_no_grad` (no autograd and ``D <= 64``) rather than the log-space form."""
    return not _needs_grad(mean, var) and mean.shape[-1] <= _MAX_DIMS_WITHOUT_LOGS


def _bounds_no_grad(mean: th.Tensor, var: th.Tensor, want_upper: bool, want_lower: bool) -> tuple[th.Tensor, th.Tensor]:
    """
    ``U_k`` and ``L_k`` without autograd and without a logarithm per pair and dimension, for ``D <= 64``.

    Both sums of exponentials have a known largest scale, so they need no max-shift:

    - ``U_k = log K − log Σ_m exp(−KL_km)``: ``KL_km >= 0`` with ``KL_kk = 0`` exactly, so every term is ``<= 1`` and
      the sum is ``>= 1``.
    - ``L_k = log K − log Σ_m exp(H_k + log Z_km)`` with ``H_k + log Z_km = D/2 + ½ log Π_d v_kd / (v_kd + v_md) −
      ½ Σ_d (μ_kd − μ_md)² / (v_kd + v_md)``, so each term is ``e^{D/2} sqrt(Π_d r_kmd) e^{−quad/2}`` with every
      ``r ∈ (0, 1)``: no term overflows, the diagonal term is ``e^{D/2} 2^{−D/2}`` (no underflow for ``D <= 64``), and a
      term that underflows is negligible next to it.

    :return: ``(upper, lower)``, each (N, K); an unrequested one is an empty tensor.
    """
    n_comp, n_dims = mean.shape[1:]
    ratio_sum, quad, share = _accumulate_pairwise(mean, var, want_upper, want_lower, variance_share=True)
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


def kl_var_prod(mean: th.Tensor, var: th.Tensor) -> th.Tensor:
    """
    The default estimate ``½(U_k + L_k)``; computes the squared mean differences once for both bounds.

    :param mean: Means of shape (N, K, D).
    :param var: Variances of shape (N, K, D).
    :return: Tensor of shape (N, K).
    """
    if _bounds_without_logs(mean, var):
        upper, lower = _bounds_no_grad(mean, var, want_upper=True, want_lower=True)
        return upper.add_(lower).mul_(0.5)
    if _needs_grad(mean, var):
        sq_diff = _squared_differences(mean)
        kl, log_overlap = _pairwise_kl(var, sq_diff), _pairwise_log_overlap(var, sq_diff)
    else:
        kl, log_overlap = _pairwise_sums_no_grad(mean, var, want_kl=True, want_overlap=True)
    return 0.5 * (_upper_from_kl(kl) + _lower_from_log_overlap(var, log_overlap))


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
