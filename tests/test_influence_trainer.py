"""The trainer and the replay-buffer helpers: a known NLL, determinism, modes, and exact buffer bookkeeping."""

import copy
import math
from typing import Any

import numpy as np
import pytest
import torch as th
from stable_baselines3 import HerReplayBuffer
from stable_baselines3.common.envs import BitFlippingEnv
from stable_baselines3.common.vec_env import DummyVecEnv

import sb3_cai
import sb3_cai.influence.trainer as trainer_module
from sb3_cai.influence import (
    CAIModel,
    CAIModelTrainer,
    gather_transitions,
    newest_episode_transition_indices,
    valid_transition_indices,
)

NOISE_STD = 0.5


def synthetic(n: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """delta = 0.8 x0 − 0.5 a + N(0, σ²): the true model's expected NLL is ½ log(2πe σ²) ≈ 0.726 for σ = 0.5."""
    rng = np.random.default_rng(seed)
    obs = rng.uniform(-2, 2, size=(n, 2))
    actions = rng.uniform(-1, 1, size=(n, 1))
    delta = 0.8 * obs[:, :1] - 0.5 * actions + NOISE_STD * rng.normal(size=(n, 1))
    return obs.astype(np.float32), actions.astype(np.float32), delta.astype(np.float32)


def small_model(target_scale: float = 1.0) -> CAIModel:
    th.manual_seed(0)
    return CAIModel(2, 1, 1, hidden_sizes=(32, 32), target_scale=target_scale)


class Recorder:
    def __init__(self) -> None:
        self.values: dict[str, Any] = {}

    def record(self, key: str, value: Any) -> None:
        self.values[key] = value


def test_reaches_the_true_models_nll() -> None:
    assert sb3_cai.CAIModelTrainer is CAIModelTrainer
    model = small_model()
    logger = Recorder()
    trainer = CAIModelTrainer(model, lr=3e-3, batch_size=256, seed=0, logger=logger)
    metrics = trainer.fit(*synthetic(4000, seed=0), n_batches=400)
    assert set(metrics) == {"nll", "mse"} and all(math.isfinite(v) for v in metrics.values())
    obs, actions, delta = synthetic(20_000, seed=1)
    test = trainer.evaluate(obs, actions, delta)
    # NLL of the true model on the same held-out samples (closed form), and its expectation.
    residual = delta[:, 0] - (0.8 * obs[:, 0] - 0.5 * actions[:, 0])
    true_nll = float(np.mean(0.5 * (residual**2 / NOISE_STD**2 + math.log(2 * math.pi * NOISE_STD**2))))
    assert abs(true_nll - 0.5 * math.log(2 * math.pi * math.e * NOISE_STD**2)) < 0.03
    assert true_nll - 0.01 < test["nll"] < true_nll + 0.03, (test, true_nll)
    assert abs(test["mse"] - NOISE_STD**2) < 0.1 * NOISE_STD**2
    assert logger.values["cai_model/nll"] == metrics["nll"] and logger.values["cai_model/n_updates"] == 400


def test_target_scale_is_applied_inside() -> None:
    obs, actions, delta = synthetic(2000, seed=2)
    model = small_model(target_scale=10.0)
    trainer = CAIModelTrainer(model, lr=3e-3, batch_size=256, seed=0)
    trainer.fit(obs, actions, delta, n_batches=300)
    model.eval()
    with th.no_grad():
        mean, _ = model(th.as_tensor(obs), th.as_tensor(actions))
    # The model learnt 10 × the conditional mean: regress its prediction on the noiseless target.
    clean = 0.8 * obs[:, 0] - 0.5 * actions[:, 0]
    slope = float(np.polyfit(clean, mean.numpy()[:, 0], 1)[0])
    assert abs(slope - 10.0) < 1.0, slope


def test_deterministic_under_seed_and_global_rng_untouched() -> None:
    data = synthetic(500, seed=3)
    base = small_model()
    np.random.seed(0)
    th.manual_seed(0)
    np_state, th_state = np.random.get_state()[1].copy(), th.get_rng_state()
    results = []
    for _ in range(2):
        model = copy.deepcopy(base)
        results.append((CAIModelTrainer(model, seed=5, batch_size=64).fit(*data, n_batches=20), model.state_dict()))
    assert results[0][0] == results[1][0]
    assert all(th.equal(results[0][1][k], results[1][1][k]) for k in results[0][1])
    assert np.array_equal(np.random.get_state()[1], np_state) and th.equal(th.get_rng_state(), th_state)
    other = CAIModelTrainer(copy.deepcopy(base), seed=6, batch_size=64).fit(*data, n_batches=20)
    assert other != results[0][0]


@pytest.mark.parametrize("training", [False, True])
def test_mode_restored(training: bool) -> None:
    model = small_model()
    model.train(training)
    trainer = CAIModelTrainer(model, batch_size=32, seed=0)
    trainer.fit(*synthetic(100, seed=0), n_batches=2)
    assert model.training == training
    trainer.evaluate(*synthetic(100, seed=0))
    assert model.training == training


def test_bad_input_raises() -> None:
    trainer = CAIModelTrainer(small_model(), batch_size=8)
    obs, actions, delta = synthetic(20, seed=0)
    with pytest.raises(ValueError, match=r"obs must have shape \(B, 2\)"):
        trainer.fit(obs[:, :1], actions, delta, 1)
    with pytest.raises(ValueError, match="delta_goal must have shape"):
        trainer.fit(obs, actions, delta[:, 0], 1)
    with pytest.raises(ValueError, match="same length"):
        trainer.fit(obs, actions[:10], delta, 1)
    with pytest.raises(ValueError, match="non-finite"):
        trainer.fit(obs, actions, delta * np.nan, 1)
    with pytest.raises(ValueError, match="n_batches"):
        trainer.fit(obs, actions, delta, 0)
    with pytest.raises(ValueError, match="batch_size"):
        CAIModelTrainer(small_model(), batch_size=1)
    with pytest.raises(ValueError, match="recent_fraction"):
        trainer.fit_replay_buffer(object(), 1, recent_fraction=1.5)


def test_fused_adam_is_the_same_update_up_to_rounding() -> None:
    data = synthetic(2000, seed=4)
    base = small_model()
    states = {}
    for fused in (False, True):
        model = copy.deepcopy(base)
        trainer = CAIModelTrainer(model, lr=3e-3, batch_size=128, seed=0, fused=fused)
        assert trainer.fused is fused and trainer.optimizer.param_groups[0]["fused"] is (True if fused else None)
        trainer.fit(*data, n_batches=100)
        states[fused] = model.state_dict()
    for key, value in states[False].items():
        assert th.allclose(value, states[True][key], rtol=1e-4, atol=1e-5), key
    moved = max(float((states[False][k] - base.state_dict()[k]).abs().max()) for k in states[False])
    assert moved > 1e-2  # the weights did move: the comparison is not between two untrained models
    assert CAIModelTrainer(small_model(), fused=None).fused is sb3_cai.influence.supports_fused_adam(th.device("cpu"))


def test_bfloat16_training_reaches_the_true_models_nll() -> None:
    """Autocast changes the arithmetic of the forward pass, not what is learnt: the same closed-form NLL is reached."""
    model = small_model()
    trainer = CAIModelTrainer(model, lr=3e-3, batch_size=256, seed=0, precision="bfloat16", fused=True)
    metrics = trainer.fit(*synthetic(4000, seed=0), n_batches=400)
    assert all(p.dtype == th.float32 for p in model.parameters())
    assert all(s.dtype == th.float32 for state in trainer.optimizer.state.values() for s in state.values() if s.ndim)
    obs, actions, delta = synthetic(20_000, seed=1)
    residual = delta[:, 0] - (0.8 * obs[:, 0] - 0.5 * actions[:, 0])
    true_nll = float(np.mean(0.5 * (residual**2 / NOISE_STD**2 + math.log(2 * math.pi * NOISE_STD**2))))
    test = trainer.evaluate(obs, actions, delta)
    assert true_nll - 0.01 < test["nll"] < true_nll + 0.04, (test, true_nll)
    assert math.isfinite(metrics["nll"])


def test_bfloat16_runs_the_matrix_products_in_bfloat16() -> None:
    """The forward pass of a bfloat16 trainer really is autocast: its first layer's output is bfloat16."""
    model = small_model()
    seen: list[th.dtype] = []
    model.hidden[0].register_forward_hook(lambda _m, _i, out: seen.append(out.dtype))
    CAIModelTrainer(model, batch_size=32, seed=0, precision="bfloat16").fit(*synthetic(100, seed=0), n_batches=1)
    CAIModelTrainer(model, batch_size=32, seed=0).fit(*synthetic(100, seed=0), n_batches=1)
    assert seen == [th.bfloat16, th.float32]


def test_optimizer_state_keeps_the_trainers_fused_choice() -> None:
    data = synthetic(300, seed=0)
    plain = CAIModelTrainer(small_model(), batch_size=32, seed=0)
    plain.fit(*data, n_batches=3)
    fused = CAIModelTrainer(small_model(), batch_size=32, seed=0, fused=True)
    fused.load_optimizer_state(plain.optimizer.state_dict())
    assert fused.optimizer.param_groups[0]["fused"] is True
    assert int(fused.optimizer.state[next(iter(fused.model.parameters()))]["step"]) == 3
    fused.fit(*data, n_batches=2)
    assert int(fused.optimizer.state[next(iter(fused.model.parameters()))]["step"]) == 5


def test_bad_precision_raises() -> None:
    with pytest.raises(ValueError, match="precision must be one of"):
        CAIModelTrainer(small_model(), precision="float16")
    with pytest.raises(ValueError, match="float32 model"):
        CAIModelTrainer(small_model().double(), precision="bfloat16")


@pytest.mark.parametrize("native", [True, False])
def test_auto_precision_takes_bfloat16_only_where_it_is_native(monkeypatch: pytest.MonkeyPatch, native: bool) -> None:
    """ "auto" follows the CPU's bfloat16 capability (AVX-512 BF16 or AMX): emulated bfloat16 is slower than float32."""
    monkeypatch.setattr(th.cpu, "_is_avx512_bf16_supported", lambda: native)
    monkeypatch.setattr(th.cpu, "_is_amx_tile_supported", lambda: False)
    assert trainer_module.has_native_bfloat16("cpu") is native
    expected = "bfloat16" if native else "float32"
    assert trainer_module.resolve_precision("auto", "cpu") == expected
    assert CAIModelTrainer(small_model(), precision="auto").precision == expected
    # Explicit choices are kept; a float64 model never goes to autocast, "auto" or not.
    assert CAIModelTrainer(small_model(), precision="bfloat16").precision == "bfloat16"
    assert CAIModelTrainer(small_model(), precision="float32").precision == "float32"
    assert CAIModelTrainer(small_model().double(), precision="auto").precision == "float32"
    assert trainer_module.has_native_bfloat16("meta") is False


def test_native_bfloat16_matches_torchs_cpu_checks() -> None:
    expected = th.cpu._is_avx512_bf16_supported() or th.cpu._is_amx_tile_supported()
    assert trainer_module.has_native_bfloat16(th.device("cpu")) is bool(expected)


@pytest.mark.skipif(not th.cuda.is_available(), reason="needs CUDA")
def test_cuda() -> None:
    model = small_model()
    trainer = CAIModelTrainer(model, device="cuda", batch_size=64, seed=0)
    assert next(model.parameters()).is_cuda
    assert math.isfinite(trainer.fit(*synthetic(200, seed=0), n_batches=5)["nll"])


# --- replay buffer -------------------------------------------------------------------------------------------------


def fill_buffer(n_envs: int, buffer_size: int, n_steps: int, seed: int = 0) -> tuple[HerReplayBuffer, list[dict[str, Any]]]:
    """Step BitFlipping envs with random actions into a HerReplayBuffer and keep an independent log of every episode."""
    env = DummyVecEnv([lambda: BitFlippingEnv(n_bits=4, continuous=True, max_steps=8) for _ in range(n_envs)])
    env.seed(seed)
    buffer = HerReplayBuffer(buffer_size, env.observation_space, env.action_space, env=env, n_envs=n_envs)  # type: ignore[arg-type]
    rng = np.random.default_rng(seed)
    obs = env.reset()
    # Brute-force bookkeeping: for each env the open episode, and every finished episode with the global step at which
    # each of its transitions was written and the true Δ achieved goal.
    open_eps: list[dict[str, Any]] = [{"steps": [], "deltas": []} for _ in range(n_envs)]
    finished: list[dict[str, Any]] = []
    for step in range(n_steps):
        actions = rng.uniform(-1, 1, size=(n_envs, 4)).astype(np.float32)
        new_obs, rewards, dones, infos = env.step(actions)
        next_obs = {key: value.copy() for key, value in new_obs.items()}
        for i, done in enumerate(dones):
            if done:
                for key in next_obs:
                    next_obs[key][i] = infos[i]["terminal_observation"][key]
        buffer.add(obs, next_obs, actions, rewards, dones, infos)  # type: ignore[arg-type]
        for i in range(n_envs):
            open_eps[i]["steps"].append(step)
            open_eps[i]["deltas"].append(next_obs["achieved_goal"][i].astype(np.float32) - obs["achieved_goal"][i])
            if dones[i]:
                finished.append({"env": i, **open_eps[i]})
                open_eps[i] = {"steps": [], "deltas": []}
        obs = new_obs
    return buffer, finished


def expected_episodes(finished: list[dict[str, Any]], n_steps: int, buffer_size: int) -> list[dict[str, Any]]:
    """Episodes none of whose transitions has been overwritten, newest (by last step, then env) first."""
    intact = [ep for ep in finished if ep["steps"][0] >= n_steps - buffer_size]
    return sorted(intact, key=lambda ep: (-ep["steps"][-1], ep["env"]))


def as_set(rows: np.ndarray, envs: np.ndarray) -> set[tuple[int, int]]:
    return set(zip(rows.tolist(), envs.tolist(), strict=True))


@pytest.mark.parametrize("n_envs", [1, 2])
@pytest.mark.parametrize("n_steps", [37, 230])  # before and after wrap-around (100 rows for 1 env, 50 rows each for 2)
def test_buffer_indices_match_bookkeeping(n_envs: int, n_steps: int) -> None:
    buffer, finished = fill_buffer(n_envs, 100, n_steps)
    buffer_size = buffer.buffer_size  # SB3 splits the capacity over the envs: 100 // n_envs rows
    assert buffer_size == 100 // n_envs and buffer.full == (n_steps >= buffer_size)
    episodes = expected_episodes(finished, n_steps, buffer_size)

    def cells(eps: list[dict[str, Any]]) -> set[tuple[int, int]]:
        return {(s % buffer_size, ep["env"]) for ep in eps for s in ep["steps"]}

    rows, envs = valid_transition_indices(buffer)
    assert as_set(rows, envs) == cells(episodes) and len(rows) == len(cells(episodes))
    for n in (1, 3, 10, 1000):
        rows, envs = newest_episode_transition_indices(buffer, n)
        newest = episodes[:n]
        assert len(rows) == sum(len(ep["steps"]) for ep in newest)
        assert as_set(rows, envs) == cells(newest), n
    # Δ achieved goal read from the buffer equals the one logged at collection time.
    rows, envs = valid_transition_indices(buffer)
    obs, actions, delta = gather_transitions(buffer, rows, envs)
    logged = {(s % buffer_size, ep["env"]): d for ep in episodes for s, d in zip(ep["steps"], ep["deltas"], strict=True)}
    np.testing.assert_array_equal(delta, np.stack([logged[cell] for cell in zip(rows, envs, strict=True)]))
    assert obs.shape == (len(rows), 4) and actions.shape == (len(rows), 4) and delta.dtype == np.float32
    assert set(np.unique(delta)) <= {-1.0, 0.0, 1.0}


@pytest.mark.parametrize("n_envs", [1, 2])
def test_fit_replay_buffer(n_envs: int) -> None:
    buffer, _ = fill_buffer(n_envs, 100, 230)
    model = CAIModel(4, 4, 4, hidden_sizes=(32, 32))
    trainer = CAIModelTrainer(model, batch_size=50, seed=0)
    first = trainer.fit_replay_buffer(buffer, n_batches=5)
    later = trainer.fit_replay_buffer(buffer, n_batches=150, recent_fraction=0.25, recent_episodes=3)
    assert set(first) == {"nll", "mse"} and later["nll"] < first["nll"]


def test_recent_share_of_minibatches() -> None:
    """With recent_fraction f, exactly round(f · batch) samples of every minibatch come from the newest episodes."""
    buffer, _ = fill_buffer(2, 100, 230)
    recent = as_set(*newest_episode_transition_indices(buffer, 4))
    rows, envs = valid_transition_indices(buffer)
    captured: list[np.ndarray] = []

    class Spy(CAIModelTrainer):
        def _fit(self, data: Any, n_batches: int, sample: Any, batch_size: int | None = None) -> dict[str, float]:
            captured.extend(sample(batch_size) for _ in range(n_batches))
            return {}

    spy = Spy(CAIModel(4, 4, 4, hidden_sizes=(8,)), seed=0)
    spy.fit_replay_buffer(buffer, 50, 40, recent_fraction=0.25, recent_episodes=4)
    assert len(captured) == 50
    for positions in captured:
        assert len(positions) == 40
        tail = as_set(rows[positions[-10:]], envs[positions[-10:]])
        assert tail <= recent
    # The uniform part covers the whole buffer, not only the recent episodes.
    uniform = set().union(*(as_set(rows[p[:30]], envs[p[:30]]) for p in captured))
    assert len(uniform - recent) > 0.8 * (len(rows) - len(recent))


def test_empty_buffer_raises() -> None:
    buffer, _ = fill_buffer(1, 100, 3)  # no finished episode yet (episodes last up to 8 steps)
    if len(valid_transition_indices(buffer)[0]) == 0:
        with pytest.raises(ValueError, match="no finished episode"):
            CAIModelTrainer(CAIModel(4, 4, 4, hidden_sizes=(8,))).fit_replay_buffer(buffer, 1)
    with pytest.raises(ValueError, match="n_episodes"):
        newest_episode_transition_indices(buffer, 0)
