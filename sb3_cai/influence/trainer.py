"""Fit the CAI forward model by Gaussian maximum likelihood, on arrays or on a replay buffer's transitions, and run
the model rounds of an RL run (:meth:`CAIModelTrainer.train_round`: the schedule's minibatch mix, optional early
stopping on held-out episodes and restoring the best weights)."""

import copy
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch as th
from torch import nn

from sb3_cai.config import PRECISIONS, CAISettings, check_setting
from sb3_cai.episodes import episode_cells
from sb3_cai.influence.buffer_data import gather_transitions, newest_episode_transition_indices, valid_transition_indices
from sb3_cai.influence.model import gaussian_nll
from sb3_cai.influence.utils import module_mode

# Evaluation batch: large for speed, bounded for memory.
_EVAL_BATCH = 16_384

IndexSampler = Callable[[int], np.ndarray]

__all__ = ["PRECISIONS", "CAIModelTrainer", "RoundSettings", "has_native_bfloat16", "resolve_precision", "supports_fused_adam"]


@dataclass(frozen=True)
class RoundSettings:
    """
    How :meth:`CAIModelTrainer.train_round` runs a round beyond the schedule's minibatch count and mix.

    :param early_stopping: stop a round early when the validation NLL (on ``validation_size`` transitions of
        held-out episodes, evaluated every ``validation_every`` minibatches) has not improved by ``min_delta`` for
        ``patience`` checks. Off by default (the paper trains the full round)
    :param validation_every: minibatches between validation checks
    :param validate_first: also evaluate the validation NLL before the round's first minibatch and count the first
        check against it, so that a round whose (warm-started) model is already as good as it gets stops after
        ``patience`` checks instead of ``patience + 1``
    :param restore_best: end a round with the weights (and BatchNorm statistics) of its best validation check
        instead of the last ones. With ``validate_first`` the best can be the model before the round: the round then
        leaves the model unchanged (its ``model_unchanged`` metric is 1)
    :param validation_size: transitions in the validation slice
    :param patience: checks without improvement before stopping
    :param min_delta: improvement of the validation NLL that counts
    :param holdout_every: every ``holdout_every``-th finished episode is held out of training for good (so that the
        validation NLL measures generalization); 20 keeps 5 % of the data aside
    """

    early_stopping: bool = CAISettings.early_stopping
    validation_every: int = CAISettings.validation_every
    validate_first: bool = CAISettings.validate_first
    restore_best: bool = CAISettings.restore_best
    validation_size: int = CAISettings.validation_size
    patience: int = CAISettings.patience
    min_delta: float = CAISettings.min_delta
    holdout_every: int = 20

    def __post_init__(self) -> None:
        for name in ("validation_every", "validation_size", "patience", "min_delta"):
            check_setting(CAISettings, name, getattr(self, name))
        if self.holdout_every < 2:
            raise ValueError(f"holdout_every must be >= 2, got {self.holdout_every}")


def has_native_bfloat16(device: th.device | str) -> bool:
    """
    Whether ``device`` runs bfloat16 matrix products in hardware. Where it does not, autocast still works but emulates
    them and is several times *slower* than float32 (an AMD EPYC without AVX-512: 12-13x slower for a 4 x 256 minibatch of
    500, see docs/performance.md).

    :param device: CPU: AVX-512 BF16 or AMX (torch's CPU capability checks); CUDA: ``torch.cuda.is_bf16_supported``
        without emulation; any other device: ``False``.
    """
    device = th.device(device)
    if device.type == "cuda":
        return bool(th.cuda.is_available() and th.cuda.is_bf16_supported(including_emulation=False))
    if device.type == "cpu":
        checks = ("_is_avx512_bf16_supported", "_is_amx_tile_supported")
        return any(bool(getattr(th.cpu, name, lambda: False)()) for name in checks)
    return False


def _check_precision(precision: str) -> None:
    check_setting(CAISettings, "model_precision", precision)


def resolve_precision(precision: str, device: th.device | str) -> str:
    """
    The arithmetic a trainer will use: ``precision`` itself, or for ``"auto"`` ``"bfloat16"`` where
    :func:`has_native_bfloat16` and ``"float32"`` elsewhere.

    :param precision: One of :data:`PRECISIONS`.
    :param device: Device of the model's parameters.
    :return: ``"float32"`` or ``"bfloat16"``.
    """
    _check_precision(precision)
    if precision == "auto":
        return "bfloat16" if has_native_bfloat16(device) else "float32"
    return precision


def supports_fused_adam(device: th.device) -> bool:
    """
    Whether ``torch.optim.Adam(fused=True)`` runs on ``device`` (CPU and CUDA in the torch versions sb3-cai supports).

    :param device: Device of the parameters.
    """
    return device.type in ("cpu", "cuda")


def _as_2d(name: str, array: np.ndarray, width: int | None) -> np.ndarray:
    array = np.asarray(array)
    if array.ndim != 2 or (width is not None and array.shape[1] != width):
        expected = f"(B, {width})" if width is not None else "(B, D)"
        raise ValueError(f"{name} must have shape {expected}, got {array.shape}")
    if not np.issubdtype(array.dtype, np.number):
        raise TypeError(f"{name} must be numeric, got dtype {array.dtype}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} contains non-finite values (NaN or inf)")
    return array


class CAIModelTrainer:
    """
    Adam on the Gaussian NLL of ``target_scale · Δ achieved goal`` (paper Eq. 5), with the RL settings of Table S4.

    Minibatches are drawn with replacement by the trainer's own seeded ``numpy.random.Generator`` (the global RNGs
    are untouched, so training the model does not change the RL run's random stream). The model is in training mode
    during a round (the input BatchNorm updates its running statistics) and is returned to its previous mode after.

    :param model: A :class:`~sb3_cai.influence.model.CAIModel` (or any module with ``forward(obs, action)`` returning
        ``(mean, var)``, attributes ``obs_dim``, ``action_dim``, and optionally ``target_scale``).
    :param lr: Adam learning rate (8e-4 in the RL experiments, 3e-4 for offline 1D-Slide).
    :param betas: Adam betas; ``β2 = 0.9`` (not the usual 0.999) follows the reference RL settings.
    :param batch_size: Minibatch size (500 in RL); at least 2, because BatchNorm needs batch statistics.
    :param device: Device to train on; ``None`` keeps the model where it is, otherwise the model is moved there.
    :param seed: Seed of the minibatch sampler.
    :param logger: Optional object with ``record(key, value)`` (e.g. an SB3 ``Logger``); each round records
        ``cai_model/nll``, ``cai_model/mse`` and ``cai_model/n_updates``.
    :param precision: ``"float32"`` (default, the paper) or ``"bfloat16"``: the training forward and backward pass run
        under ``torch.autocast`` with bfloat16 matrix products (on CPUs with AMX or AVX-512 BF16, and on recent GPUs,
        much faster; elsewhere emulated and much *slower*) while weights, Adam state, the Gaussian NLL and
        :meth:`evaluate` stay float32. Scoring is not affected (the scorer always runs the float32 weights). Needs a
        float32 model. ``"auto"`` picks bfloat16 where the device has it natively (:func:`resolve_precision`);
        :attr:`precision` holds the choice.
    :param fused: Use Adam's fused implementation: the same update in one kernel per step instead of several per
        parameter (on CPU about 10 % of a 4 × 256 minibatch of 500), equal to the default implementation up to float32
        rounding, not bit for bit. Off by default so that earlier runs repeat exactly; ``None`` picks it where
        supported (:func:`supports_fused_adam`).
    """

    def __init__(
        self,
        model: nn.Module,
        lr: float = CAISettings.model_lr,
        betas: tuple[float, float] = (0.9, 0.9),
        batch_size: int = CAISettings.model_batch_size,
        device: th.device | str | None = None,
        seed: int | None = None,
        logger: Any | None = None,
        precision: str = CAISettings.model_precision,
        fused: bool | None = CAISettings.model_fused_adam,
    ) -> None:
        _check_precision(precision)  # before anything is built
        if not isinstance(batch_size, (int, np.integer)):
            raise ValueError(f"batch_size must be an integer, got {batch_size!r}")
        check_setting(CAISettings, "model_batch_size", batch_size)  # BatchNorm needs batch statistics
        check_setting(CAISettings, "model_lr", lr)
        if device is not None:
            model.to(device)
        self.model = model
        params = list(model.parameters())
        if not params:
            raise ValueError("model has no parameters to train")
        self.device = params[0].device
        self.dtype = params[0].dtype
        if precision == "bfloat16" and self.dtype != th.float32:
            raise ValueError(f"precision='bfloat16' trains a float32 model under autocast, but the model is {self.dtype}")
        # "auto" keeps a float64 model in float64: bfloat16 autocast is for float32 models only.
        self.precision = resolve_precision(precision, self.device) if self.dtype == th.float32 else "float32"
        self.fused = supports_fused_adam(self.device) if fused is None else bool(fused)
        self.batch_size = int(batch_size)
        self.optimizer = th.optim.Adam(params, lr=lr, betas=betas, fused=self.fused or None)
        self.logger = logger
        self.n_updates = 0
        self._rng = np.random.default_rng(seed)
        # Early-stopped rounds draw each chunk's pool of transitions from a generator of their own, so that the
        # minibatch stream of a round without early stopping is the same whatever the round settings.
        self._pool_rng = np.random.default_rng(seed)
        self.obs_dim: int = int(model.obs_dim)  # type: ignore[arg-type]
        self.action_dim: int = int(model.action_dim)  # type: ignore[arg-type]
        self.target_scale = float(getattr(model, "target_scale", 1.0))

    @property
    def rng(self) -> np.random.Generator:
        """The trainer's own generator of minibatch indices (checkpoints save its state)."""
        return self._rng

    @property
    def pool_rng(self) -> np.random.Generator:
        """The generator of an early-stopped round's chunk pools (checkpoints save its state)."""
        return self._pool_rng

    def replica_kwargs(self) -> dict[str, Any]:
        """The arguments that build an equal trainer over a copy of the model (a pipelined round's worker does), without
        the device and the seed: ``lr``, ``betas``, ``batch_size``, the resolved ``precision`` and ``fused``."""
        group = self.optimizer.param_groups[0]
        return {
            "lr": float(group["lr"]),
            "betas": tuple(float(beta) for beta in group["betas"]),
            "batch_size": self.batch_size,
            "precision": self.precision,
            "fused": self.fused,
        }

    def load_optimizer_state(self, state: dict[str, Any]) -> None:
        """
        Restore Adam's state (e.g. from a checkpoint) and keep this trainer's choice of the fused implementation: a
        state dict carries the flag of the optimizer that wrote it.

        :param state: ``optimizer.state_dict()`` of an Adam over the same parameters.
        """
        self.optimizer.load_state_dict(state)
        for group in self.optimizer.param_groups:
            group["fused"] = self.fused or None
            if self.fused:
                group["foreach"] = None

    def _forward(self, obs: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """The model's ``(mean, var)`` in float32, computed under autocast when training in bfloat16."""
        if self.precision == "float32":
            return self.model(obs, actions)
        with th.autocast(device_type=self.device.type, dtype=th.bfloat16):
            mean, var = self.model(obs, actions)
        return mean.float(), var.float()

    def _tensors(self, obs: np.ndarray, actions: np.ndarray, delta_goal: np.ndarray) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        obs = _as_2d("obs", obs, self.obs_dim)
        actions = _as_2d("actions", actions, self.action_dim)
        delta_goal = _as_2d("delta_goal", delta_goal, getattr(self.model, "target_dim", None))
        if not len(obs) == len(actions) == len(delta_goal):
            raise ValueError(
                f"obs, actions and delta_goal need the same length, got {len(obs)}, {len(actions)}, {len(delta_goal)}"
            )
        if len(obs) == 0:
            raise ValueError("no training data (0 transitions)")

        def to_tensor(array: np.ndarray) -> th.Tensor:
            return th.as_tensor(array, device=self.device).to(self.dtype)

        return to_tensor(obs), to_tensor(actions), to_tensor(delta_goal) * self.target_scale

    def fit(self, obs: np.ndarray, actions: np.ndarray, delta_goal: np.ndarray, n_batches: int) -> dict[str, float]:
        """
        Run ``n_batches`` Adam steps on minibatches drawn uniformly (with replacement) from the given transitions.

        :param obs: Observations ``obs["observation"]`` of shape (B, obs_dim).
        :param actions: Actions of shape (B, action_dim).
        :param delta_goal: ``achieved_goal_{t+1} − achieved_goal_t``, unscaled, shape (B, target_dim); the target is
            ``model.target_scale * delta_goal``.
        :param n_batches: Number of minibatches (gradient steps).
        :return: ``{"nll": ..., "mse": ...}``, means over the round's minibatches (before each step), in the units of
            the scaled target; MSE is averaged over target dimensions.
        """
        data = self._tensors(obs, actions, delta_goal)
        n = len(data[0])
        return self._fit(data, n_batches, lambda size: self._rng.integers(0, n, size=size))

    def fit_replay_buffer(
        self,
        buffer: Any,
        n_batches: int,
        batch_size: int | None = None,
        recent_fraction: float = 0.0,
        recent_episodes: int = CAISettings.recent_episodes,
    ) -> dict[str, float]:
        """
        Train on the valid transitions of an SB3 ``HerReplayBuffer`` (real transitions, no goal relabelling: the goal
        is not a model input).

        :param buffer: The replay buffer (see :mod:`sb3_cai.influence.buffer_data` for what is read).
        :param n_batches: Number of minibatches.
        :param batch_size: Minibatch size for this round; ``None`` uses the trainer's.
        :param recent_fraction: Share of every minibatch drawn from the newest ``recent_episodes`` finished episodes
            (0.25 in the reference schedule from episode 1200 on), the rest uniformly from all valid transitions.
        :param recent_episodes: How many of the newest finished episodes, counted across envs, form the recent pool.
        :return: ``{"nll": ..., "mse": ...}`` as in :meth:`fit`.
        """
        if not 0.0 <= recent_fraction <= 1.0:
            raise ValueError(f"recent_fraction must be in [0, 1], got {recent_fraction}")
        rows, envs = valid_transition_indices(buffer)
        if len(rows) == 0:
            raise ValueError("the replay buffer holds no finished episode yet: nothing to train on")
        data = self._tensors(*gather_transitions(buffer, rows, envs))
        batch_size = self.batch_size if batch_size is None else int(batch_size)
        n_valid = len(rows)
        n_recent = round(recent_fraction * batch_size)
        if n_recent == 0:
            return self._fit(data, n_batches, lambda size: self._rng.integers(0, n_valid, size=size), batch_size)

        recent_rows, recent_envs = newest_episode_transition_indices(buffer, recent_episodes)
        n_envs = np.asarray(buffer.ep_length).shape[1]
        # np.nonzero lists valid transitions in flat order, so a recent transition's position in `data` is a search.
        recent_positions = np.searchsorted(rows * n_envs + envs, recent_rows * n_envs + recent_envs)

        def sample(size: int) -> np.ndarray:
            uniform = self._rng.integers(0, n_valid, size=size - n_recent)
            recent = recent_positions[self._rng.integers(0, len(recent_positions), size=n_recent)]
            return np.concatenate([uniform, recent])

        return self._fit(data, n_batches, sample, batch_size)

    def train_round(
        self,
        buffer: Any,
        n_batches: int,
        recent_fraction: float = 0.0,
        recent_episodes: int = CAISettings.recent_episodes,
        settings: RoundSettings | None = None,
    ) -> dict[str, float]:
        """
        One model round of an RL run on a CAI replay buffer: ``n_batches`` minibatches with the schedule's mix, or with
        early stopping (``settings``) fewer.

        :param buffer: A :class:`~sb3_cai.buffers.CAIHerReplayBuffer` (its table of finished episodes is read).
        :param n_batches: Minibatches of the round (the schedule's).
        :param recent_fraction: Share of every minibatch from the newest ``recent_episodes`` episodes.
        :param recent_episodes: Size of the recent pool.
        :param settings: Early stopping and what it keeps; ``None``: :class:`RoundSettings` defaults (the full round).
        :return: ``model_nll``, ``model_mse``, ``n_batches`` and, with early stopping, ``val_nll``/``val_mse`` (with
            ``restore_best`` also ``last_val_nll``, ``kept_batches``, ``model_unchanged``).
        """
        settings = settings if settings is not None else RoundSettings()
        if not settings.early_stopping:
            result = self.fit_replay_buffer(
                buffer, n_batches, recent_fraction=recent_fraction, recent_episodes=recent_episodes
            )
            return {"model_nll": result["nll"], "model_mse": result["mse"], "n_batches": float(n_batches)}
        return self._train_round_early_stopping(buffer, n_batches, recent_fraction, recent_episodes, settings)

    def _train_round_early_stopping(
        self, buffer: Any, n_batches: int, recent_fraction: float, recent_episodes: int, settings: RoundSettings
    ) -> dict[str, float]:
        """
        Train in chunks of ``validation_every`` minibatches and stop once the NLL on held-out episodes stops improving.

        Held-out episodes are those whose finishing number is a multiple of ``holdout_every`` (stable across rounds, so
        they are never trained on); the newest ``validation_size`` of their transitions form the validation slice.
        Minibatches keep the schedule's mixture (``recent_fraction`` from the newest ``recent_episodes`` episodes):
        each chunk's ``validation_every × batch_size`` indices are drawn from it and :meth:`fit` resamples minibatches
        uniformly from that draw, so every sample still follows the mixture.
        """
        table = buffer.episode_scores()  # oldest first
        held_out = table.episode_ids % settings.holdout_every == 0
        if held_out.all() or not held_out.any():
            held_out = np.zeros_like(held_out)
            held_out[-1] = len(held_out) > 1  # fall back to the newest episode when the rule selects none / all
        rows, envs = episode_cells(table.start_rows, table.env_indices, table.lengths, buffer.buffer_size)
        episode_of = np.repeat(np.arange(len(table.lengths)), table.lengths)
        obs, actions, delta = gather_transitions(buffer, rows, envs)
        val_mask = held_out[episode_of]
        val_positions = np.flatnonzero(val_mask)[-settings.validation_size :]
        train_positions = np.flatnonzero(~val_mask)
        # The recent pool: training transitions of the newest `recent_episodes` episodes (the table is oldest first).
        recent_cut = max(len(table.lengths) - recent_episodes, 0)
        recent_positions = train_positions[episode_of[train_positions] >= recent_cut]
        val = (obs[val_positions], actions[val_positions], delta[val_positions])

        n_recent = round(recent_fraction * self.batch_size) if len(recent_positions) > 0 else 0
        best, bad_checks, done = np.inf, 0, 0
        result: dict[str, float] = {}
        val_result: dict[str, float] = {}
        best_val: dict[str, float] = {}
        best_state: dict[str, th.Tensor] | None = None
        best_done = -1  # minibatches behind the best check (0: the model before the round); -1: no check yet
        if settings.validate_first:
            val_result = best_val = self.evaluate(*val)
            best, best_done = val_result["nll"], 0
            if settings.restore_best:
                best_state = copy.deepcopy(self.model.state_dict())
        while done < n_batches:
            chunk = min(settings.validation_every, n_batches - done)
            size = chunk * self.batch_size
            picks = [train_positions[self._pool_rng.integers(0, len(train_positions), size=size - chunk * n_recent)]]
            if n_recent > 0:
                picks.append(recent_positions[self._pool_rng.integers(0, len(recent_positions), size=chunk * n_recent)])
            index = np.concatenate(picks)
            result = self.fit(obs[index], actions[index], delta[index], chunk)
            done += chunk
            val_result = self.evaluate(*val)
            if val_result["nll"] < best - settings.min_delta:
                best, bad_checks, best_val, best_done = val_result["nll"], 0, val_result, done
                if settings.restore_best:
                    best_state = copy.deepcopy(self.model.state_dict())
            else:
                bad_checks += 1
                if bad_checks >= settings.patience:
                    break
        metrics = {
            "model_nll": result["nll"],
            "model_mse": result["mse"],
            "val_nll": val_result["nll"],
            "val_mse": val_result["mse"],
            "n_batches": float(done),
        }
        if settings.restore_best and best_state is not None:
            if best_done != done:
                self.model.load_state_dict(best_state)
            metrics.update(
                val_nll=best_val["nll"],
                val_mse=best_val["mse"],
                last_val_nll=val_result["nll"],
                kept_batches=float(best_done),
                model_unchanged=float(best_done == 0),
            )
        return metrics

    def _fit(
        self,
        data: tuple[th.Tensor, th.Tensor, th.Tensor],
        n_batches: int,
        sample: IndexSampler,
        batch_size: int | None = None,
    ) -> dict[str, float]:
        if not isinstance(n_batches, (int, np.integer)) or n_batches < 1:
            raise ValueError(f"n_batches must be a positive integer, got {n_batches!r}")
        batch_size = self.batch_size if batch_size is None else batch_size
        check_setting(CAISettings, "model_batch_size", batch_size)
        obs, actions, target = data
        nll_sum = th.zeros((), device=self.device, dtype=th.float64)
        mse_sum = th.zeros((), device=self.device, dtype=th.float64)
        with module_mode(self.model, True):
            for _ in range(int(n_batches)):
                index = th.as_tensor(sample(batch_size), device=self.device)
                mean, var = self._forward(obs[index], actions[index])
                loss = gaussian_nll(mean, var, target[index])
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                self.optimizer.step()
                nll_sum += loss.detach()
                mse_sum += ((mean.detach() - target[index]) ** 2).mean()
        self.n_updates += int(n_batches)
        metrics = {"nll": float(nll_sum) / n_batches, "mse": float(mse_sum) / n_batches}
        if not all(np.isfinite(list(metrics.values()))):
            raise RuntimeError(f"model training diverged (non-finite loss {metrics}); lower lr or check the data")
        self._log(metrics)
        return metrics

    @th.no_grad()
    def evaluate(self, obs: np.ndarray, actions: np.ndarray, delta_goal: np.ndarray) -> dict[str, float]:
        """
        NLL and MSE of the model on the given transitions, in eval mode (running BatchNorm statistics).

        :param obs: Observations of shape (B, obs_dim).
        :param actions: Actions of shape (B, action_dim).
        :param delta_goal: Unscaled change of the achieved goal, shape (B, target_dim).
        :return: ``{"nll": ..., "mse": ...}``, means over all transitions, in the units of the scaled target.
        """
        obs_t, actions_t, target = self._tensors(obs, actions, delta_goal)
        nll_sum, mse_sum = 0.0, 0.0
        with module_mode(self.model, False):
            for start in range(0, len(obs_t), _EVAL_BATCH):
                part = slice(start, start + _EVAL_BATCH)
                mean, var = self.model(obs_t[part], actions_t[part])
                count = len(mean)
                nll_sum += float(gaussian_nll(mean, var, target[part])) * count
                mse_sum += float(((mean - target[part]) ** 2).mean()) * count
        return {"nll": nll_sum / len(obs_t), "mse": mse_sum / len(obs_t)}

    def _log(self, metrics: dict[str, float]) -> None:
        if self.logger is None:
            return
        for key, value in metrics.items():
            self.logger.record(f"cai_model/{key}", value)
        self.logger.record("cai_model/n_updates", self.n_updates)
