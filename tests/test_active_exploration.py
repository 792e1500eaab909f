"""Tests of ActiveExplorationCallback: executed and stored actions, shares, random ε, predict, and clean save()."""

import json
import zipfile
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from scipy import stats
from stable_baselines3 import DDPG
from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback
from stable_baselines3.common.envs import BitFlippingEnv
from stable_baselines3.common.noise import NormalActionNoise
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

from sb3_cai.buffers import CAIHerReplayBuffer
from sb3_cai.callbacks import ActiveExplorationCallback, CAIModelTrainingCallback
from sb3_cai.exploration import patched_attribute_names
from sb3_cai.influence.model import CAIModel
from sb3_cai.influence.scorer import CAIScorer
from sb3_cai.schedule import CAITrainingSchedule

N_BITS = 4
MAX_STEPS = 8
WARMUP = 2 * MAX_STEPS


class FloatBoxObs(gym.ObservationWrapper):
    """BitFlippingEnv's MultiBinary entries as float Boxes, which VecNormalize can normalize."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.observation_space = gym.spaces.Dict(
            {key: gym.spaces.Box(0.0, 1.0, (N_BITS,), np.float32) for key in env.observation_space.spaces}  # type: ignore[attr-defined]
        )

    def observation(self, observation: dict[str, Any]) -> dict[str, Any]:
        return {key: np.asarray(value, dtype=np.float32) for key, value in observation.items()}


def make_env(n_envs: int = 1, vec_normalize: bool = False) -> DummyVecEnv | VecNormalize:
    def make() -> gym.Env:
        env: gym.Env = BitFlippingEnv(n_bits=N_BITS, continuous=True, max_steps=MAX_STEPS)
        return FloatBoxObs(env) if vec_normalize else env

    vec_env = DummyVecEnv([make] * n_envs)
    return VecNormalize(vec_env, norm_obs=True, norm_reward=False) if vec_normalize else vec_env


def make_ddpg(env: Any, seed: int = 0, noise: bool = True, **kwargs: Any) -> DDPG:
    defaults: dict[str, Any] = dict(
        replay_buffer_class=CAIHerReplayBuffer,
        learning_starts=WARMUP * env.num_envs,
        batch_size=16,
        gradient_steps=1,
        train_freq=1,
        policy_kwargs=dict(net_arch=[16]),
        seed=seed,
        action_noise=NormalActionNoise(np.zeros(N_BITS), 0.2 * np.ones(N_BITS)) if noise else None,
    )
    defaults.update(kwargs)
    return DDPG("MultiInputPolicy", env, **defaults)


def post_warmup_actions(model: DDPG) -> np.ndarray:
    """Buffer actions of the steps after warm-up, shape (steps, n_envs, action_dim)."""
    buffer = model.replay_buffer
    assert buffer is not None
    start = model.learning_starts // model.n_envs
    return buffer.actions[start : buffer.pos]


class RecordingScorer:
    """Delegates to a CAIScorer and records each active decision (storage row, states, candidates, contributions)."""

    def __init__(self, model: DDPG) -> None:
        net = CAIModel(N_BITS, N_BITS, N_BITS, hidden_sizes=(16,))
        self.inner = CAIScorer(net, gym.spaces.Box(-1, 1, (N_BITS,), np.float32), n_actions=8, seed=0)
        self.algo = model
        self.records: list[dict[str, Any]] = []

    def sample_actions(self, n_states: int) -> np.ndarray:
        return self.inner.sample_actions(n_states)

    def action_scores(self, obs: np.ndarray, candidates: np.ndarray) -> np.ndarray:
        scores = self.inner.action_scores(obs, candidates)
        self.records.append(dict(row=self.algo.replay_buffer.pos, obs=obs.copy(), candidates=candidates, scores=scores))  # type: ignore[union-attr]
        return scores

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        return self.inner(obs)


class MarkerScorer:
    """Candidates whose argmax is a recognizable marker action, so that active actions can be found in the buffer."""

    marker = np.full(N_BITS, 0.123456, dtype=np.float32)

    def sample_actions(self, n_states: int) -> np.ndarray:
        candidates = np.full((n_states, 4, N_BITS), -0.5, dtype=np.float32)
        candidates[:, 2] = self.marker
        return candidates

    def action_scores(self, obs: np.ndarray, candidates: np.ndarray) -> np.ndarray:
        return (candidates[..., 0] == self.marker[0]).astype(np.float64)


@pytest.mark.parametrize("vec_normalize", [False, True])
@pytest.mark.parametrize("n_envs", [1, 2])
def test_eps_one_executes_argmax_candidate(n_envs: int, vec_normalize: bool) -> None:
    model = make_ddpg(make_env(n_envs, vec_normalize))
    scorer = RecordingScorer(model)
    active = ActiveExplorationCallback(eps=1.0, scorer=scorer, seed=0)  # type: ignore[arg-type]
    model.learn(WARMUP * n_envs + 10 * n_envs, callback=active)

    buffer = model.replay_buffer
    assert buffer is not None
    assert len(scorer.records) == 10 and active.n_active == 10 * n_envs and active.active_share == 1.0
    for record in scorer.records:
        chosen = record["candidates"][np.arange(n_envs), np.argmax(record["scores"], axis=1)]
        # The stored (and executed) action is exactly the argmax candidate, for every env.
        np.testing.assert_array_equal(buffer.actions[record["row"]], chosen)
        # Scored on the raw observation the buffer stores (VecNormalize's original obs), never the normalized one.
        np.testing.assert_allclose(record["obs"], buffer.observations["observation"][record["row"]].reshape(n_envs, -1))


@pytest.mark.parametrize("n_envs", [1, 2])
def test_eps_zero_equals_plain_policy(n_envs: int) -> None:
    plain = make_ddpg(make_env(n_envs))
    plain.learn(WARMUP * n_envs + 12 * n_envs)
    with_cb = make_ddpg(make_env(n_envs))
    active = ActiveExplorationCallback(eps=0.0, random_eps=0.0, scorer=MarkerScorer(), seed=0)  # type: ignore[arg-type]
    with_cb.learn(WARMUP * n_envs + 12 * n_envs, callback=active)
    # Policy + noise, bit for bit: the callback never touches the global or SB3's RNGs.
    np.testing.assert_array_equal(post_warmup_actions(plain), post_warmup_actions(with_cb))
    assert active.n_decisions == 12 * n_envs and active.n_active == 0


@pytest.mark.parametrize("eps", [0.3, 0.7])
def test_active_share_per_env_matches_eps(eps: float) -> None:
    n_envs, n_steps = 2, 300
    model = make_ddpg(make_env(n_envs), gradient_steps=0)
    active = ActiveExplorationCallback(eps=eps, scorer=MarkerScorer(), seed=1)  # type: ignore[arg-type]
    model.learn(WARMUP * n_envs + n_steps * n_envs, callback=active)
    actions = post_warmup_actions(model)
    assert actions.shape[:2] == (n_steps, n_envs)
    is_marker = np.all(actions == MarkerScorer.marker, axis=-1)
    for env_idx in range(n_envs):
        k = int(is_marker[:, env_idx].sum())
        assert stats.binomtest(k, n_steps, eps).pvalue > 1e-3, (env_idx, k)
    # The two envs draw independently (not one coin per step).
    assert not np.array_equal(is_marker[:, 0], is_marker[:, 1])
    assert active.n_active == int(is_marker.sum())


def test_random_eps_uniform_within_bounds() -> None:
    n_steps = 400
    model = make_ddpg(make_env(), gradient_steps=0)
    active = ActiveExplorationCallback(eps=0.0, random_eps=1.0, seed=2)
    model.learn(WARMUP + n_steps, callback=active)
    actions = post_warmup_actions(model).reshape(-1)
    assert np.all(actions >= -1.0) and np.all(actions <= 1.0)
    assert stats.kstest(actions, stats.uniform(loc=-1, scale=2).cdf).pvalue > 1e-3
    assert active.random_share == 1.0 and active.active_share == 0.0


def test_random_and_active_shares_combine() -> None:
    n_steps = 400
    model = make_ddpg(make_env(), gradient_steps=0)
    active = ActiveExplorationCallback(eps=0.3, random_eps=0.3, scorer=MarkerScorer(), seed=3)  # type: ignore[arg-type]
    model.learn(WARMUP + n_steps, callback=active)
    assert stats.binomtest(active.n_active, n_steps, 0.3).pvalue > 1e-3
    assert stats.binomtest(active.n_random, n_steps, 0.3).pvalue > 1e-3


@pytest.mark.parametrize(
    "eps, random_eps, message",
    [(-0.1, 0.0, "active_eps must be in"), (0.6, 0.6, "exceeds 1"), (0.0, 1.1, "random_eps must be in")],
)
def test_invalid_eps(eps: float, random_eps: float, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        ActiveExplorationCallback(eps=eps, random_eps=random_eps)


@pytest.mark.parametrize("n_candidates", [0, 1])
def test_fewer_than_two_candidates_is_an_error_at_construction(n_candidates: int) -> None:
    """One candidate is no choice: refused when the callback is made, not at the first active action."""
    with pytest.raises(ValueError, match="n_candidates must be >= 2"):
        ActiveExplorationCallback(eps=0.3, n_candidates=n_candidates)


class PredictProbe(BaseCallback):
    """Checks, during learn(), that predict(deterministic=True) is the class's own and gives the policy's action."""

    def __init__(self) -> None:
        super().__init__()
        self.checked = 0
        self.saw_hook = False

    def _on_step(self) -> bool:
        model = self.model
        self.saw_hook |= all(name in model.__dict__ for name in patched_attribute_names())
        assert "predict" not in model.__dict__
        obs = model._last_obs
        action, _ = model.predict(obs, deterministic=True)  # type: ignore[arg-type]
        expected, _ = model.policy.predict(obs, deterministic=True)  # type: ignore[arg-type]
        np.testing.assert_array_equal(action, expected)
        self.checked += 1
        return True


def test_deterministic_predict_untouched_and_hook_removed() -> None:
    model = make_ddpg(make_env())
    probe = PredictProbe()
    model.learn(WARMUP + 10, callback=[ActiveExplorationCallback(eps=1.0, scorer=MarkerScorer(), seed=0), probe])  # type: ignore[arg-type]
    assert probe.checked > 0 and probe.saw_hook
    for name in patched_attribute_names():
        assert name not in model.__dict__
    assert model._sample_action.__func__ is DDPG._sample_action  # type: ignore[attr-defined]


def zip_data(path: Path) -> dict[str, Any]:
    with zipfile.ZipFile(path) as archive:
        return json.loads(archive.read("data"))


@pytest.mark.parametrize("with_training_callback", [False, True])
def test_checkpoint_during_training_is_a_clean_zip(tmp_path: Path, with_training_callback: bool) -> None:
    plain = make_ddpg(make_env())
    plain.learn(WARMUP + 16)
    plain.save(tmp_path / "plain.zip")

    model = make_ddpg(make_env())
    callbacks: list[BaseCallback] = []
    if with_training_callback:
        schedule = CAITrainingSchedule(phases=[(0, 10, 0.0)], first_round=2, train_every=2, end=None, batch_size=32)
        callbacks.append(
            CAIModelTrainingCallback(schedule=schedule, model_kwargs=dict(hidden_sizes=(16,)), scorer_kwargs=dict(n_actions=4))
        )
        callbacks.append(ActiveExplorationCallback(eps=1.0, seed=0))  # finds the scorer on the buffer
    else:
        callbacks.append(ActiveExplorationCallback(eps=1.0, scorer=MarkerScorer(), seed=0))  # type: ignore[arg-type]
    callbacks.append(CheckpointCallback(save_freq=WARMUP + 8, save_path=str(tmp_path / "ckpt"), name_prefix="m"))
    model.learn(WARMUP + 16, callback=callbacks)
    active = callbacks[-2]
    assert isinstance(active, ActiveExplorationCallback) and active.n_active > 0

    checkpoints = sorted((tmp_path / "ckpt").glob("m_*.zip"))
    assert checkpoints, "CheckpointCallback wrote nothing"
    checkpoint = checkpoints[-1]
    data, plain_data = zip_data(checkpoint), zip_data(tmp_path / "plain.zip")
    assert set(data) == set(plain_data)
    text = json.dumps(data)
    for needle in (*patched_attribute_names(), "ActiveExploration", "CAIModelTraining", "SampleActionHook", "<locals>"):
        assert needle not in text
    # Same size as a plain model's zip (within a few percent; values differ, structure does not).
    assert checkpoint.stat().st_size == pytest.approx((tmp_path / "plain.zip").stat().st_size, rel=0.05)

    loaded = DDPG.load(checkpoint, env=make_env())
    for name in patched_attribute_names():
        assert name not in loaded.__dict__
    assert loaded._sample_action.__func__ is DDPG._sample_action  # type: ignore[attr-defined]
    loaded.learn(WARMUP + 8)  # a plain SB3 model: trains without any sb3-cai callback
    obs = make_env().reset()
    loaded.predict(obs, deterministic=True)  # type: ignore[arg-type]


def test_inactive_until_training_callback_attaches_scorer() -> None:
    schedule = CAITrainingSchedule(phases=[(0, 10, 0.0)], first_round=6, train_every=6, end=None, batch_size=32)
    training = CAIModelTrainingCallback(
        schedule=schedule, model_kwargs=dict(hidden_sizes=(16,)), scorer_kwargs=dict(n_actions=4), seed=0
    )
    active = ActiveExplorationCallback(eps=1.0, seed=0)
    log: list[tuple[int, int]] = []

    class Probe(BaseCallback):
        def _on_step(self) -> bool:
            log.append((training.n_rounds, active.n_active))
            return True

    model = make_ddpg(make_env(), learning_starts=WARMUP)
    model.learn(10 * MAX_STEPS, callback=[training, active, Probe()])
    assert training.n_rounds >= 1
    assert all(n_active == 0 for n_rounds, n_active in log if n_rounds == 0)
    assert active.n_active > 0 and active.active_scorer is training.scorer


def test_own_candidates_with_n_candidates() -> None:
    model = make_ddpg(make_env())
    scorer = RecordingScorer(model)
    active = ActiveExplorationCallback(eps=1.0, scorer=scorer, n_candidates=5, seed=0)  # type: ignore[arg-type]
    model.learn(WARMUP + 4, callback=active)
    assert all(r["candidates"].shape == (1, 5, N_BITS) for r in scorer.records)
    assert all(np.all(np.abs(r["candidates"]) <= 1.0) for r in scorer.records)


def test_shares_are_logged(tmp_path: Path) -> None:
    from stable_baselines3.common.logger import configure

    model = make_ddpg(make_env())
    model.set_logger(configure(str(tmp_path), ["json"]))
    active = ActiveExplorationCallback(eps=0.5, random_eps=0.25, scorer=MarkerScorer())  # type: ignore[arg-type]
    model.learn(WARMUP + 4 * MAX_STEPS, callback=active, log_interval=1)
    rows = [json.loads(line) for line in (tmp_path / "progress.json").read_text().splitlines()]
    rows = [row for row in rows if "cai/active_action_share" in row]
    assert rows and all(0.0 <= row["cai/active_action_share"] <= 1.0 for row in rows)
    assert all(0.0 <= row["cai/random_action_share"] <= 1.0 for row in rows)
