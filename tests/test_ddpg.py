"""RegularizedDDPG: identical to SB3's DDPG when off; the action L2 penalty and the Q-target clip do what they say."""

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch as th
from helpers import TINY_RUN_OVERRIDES, bit_env
from helpers import make_bit_flipping_agent as make_agent
from stable_baselines3 import DDPG
from stable_baselines3.common.save_util import load_from_zip_file

import sb3_cai
from sb3_cai import cli, training
from sb3_cai.components import q_target_clip_bounds, uses_regularized_ddpg
from sb3_cai.config import ConfigError, parse_overrides
from sb3_cai.ddpg import RegularizedDDPG, sparse_return_bounds
from sb3_cai.presets import make_config


def parameters(agent: DDPG) -> dict[str, th.Tensor]:
    return {key: value.detach().clone() for key, value in agent.policy.state_dict().items()}


def test_public_name() -> None:
    assert sb3_cai.RegularizedDDPG is RegularizedDDPG


def test_without_regularisers_it_trains_exactly_like_sb3_ddpg() -> None:
    # One after the other: SB3 seeds the global RNGs when a model is built, and learn() draws from them.
    plain = make_agent(DDPG)
    plain.learn(160)
    ours = make_agent(RegularizedDDPG)
    ours.learn(160)
    assert ours._n_updates == plain._n_updates > 0
    expected, actual = parameters(plain), parameters(ours)
    assert set(expected) == set(actual)
    for key in expected:
        assert th.equal(expected[key], actual[key]), key
    # ... and with either regulariser on, training takes another path.
    for kwargs in ({"action_l2_penalty": 1.0}, {"q_target_clip": (-1.0, 0.0)}):
        other = make_agent(RegularizedDDPG, **kwargs)
        other.learn(160)
        assert any(not th.equal(expected[key], value) for key, value in parameters(other).items()), kwargs


def test_td_target_is_clamped_to_the_bounds() -> None:
    agent = make_agent(RegularizedDDPG, q_target_clip=(-5.0, 0.0))
    rewards = th.tensor([[-1.0], [-1.0], [0.0], [-1.0]])
    dones = th.tensor([[0.0], [0.0], [0.0], [1.0]])
    next_q = th.tensor([[-100.0], [-2.0], [3.0], [-100.0]])
    target = agent.td_target(rewards, dones, 0.9, next_q)
    # r + 0.9 (1 - d) Q': -91 -> -5 (clipped), -2.8, 2.7 -> 0 (clipped), -1 (done: no bootstrap)
    np.testing.assert_allclose(target.numpy().ravel(), [-5.0, -2.8, 0.0, -1.0], rtol=1e-6)
    agent.q_target_clip = None
    np.testing.assert_allclose(
        agent.td_target(rewards, dones, 0.9, next_q).numpy().ravel(), [-91.0, -2.8, 2.7, -1.0], rtol=1e-6
    )


def test_every_target_used_in_training_respects_the_clip(monkeypatch: pytest.MonkeyPatch) -> None:
    agent = make_agent(RegularizedDDPG, q_target_clip=(-1.5, -0.5))
    seen: list[th.Tensor] = []
    original = agent.td_target

    def spy(*args: Any) -> th.Tensor:
        target = original(*args)
        seen.append(target)
        return target

    monkeypatch.setattr(agent, "td_target", spy)
    agent.learn(160)
    assert len(seen) == agent._n_updates > 0
    values = th.cat(seen)
    assert float(values.min()) >= -1.5 and float(values.max()) <= -0.5
    assert float((values == -0.5).float().mean()) > 0  # the clip was active (rewards of 0 give targets above -0.5)


def test_actor_loss_adds_the_action_l2_penalty() -> None:
    agent = make_agent(RegularizedDDPG, action_l2_penalty=2.5)
    agent.learn(80)
    batch = agent.replay_buffer.sample(16, env=None)  # type: ignore[union-attr]
    loss, penalty = (t.detach() for t in agent.actor_loss(batch.observations))
    with th.no_grad():
        actions = agent.actor(batch.observations)
        q = agent.critic.q1_forward(batch.observations, actions).mean()
    assert float(penalty) == pytest.approx(2.5 * float((actions**2).mean()), rel=1e-6)
    assert float(loss) == pytest.approx(-float(q) + float(penalty), rel=1e-5, abs=1e-6)


def test_a_strong_penalty_shrinks_the_actions() -> None:
    def mean_square_action(penalty: float) -> float:
        agent = make_agent(RegularizedDDPG, action_l2_penalty=penalty, seed=3)
        agent.learn(400)
        batch = agent.replay_buffer.sample(256, env=None)  # type: ignore[union-attr]
        with th.no_grad():
            return float((agent.actor(batch.observations) ** 2).mean())

    assert mean_square_action(50.0) < 0.5 * mean_square_action(0.0)


def test_settings_survive_save_and_load(tmp_path: Path) -> None:
    agent = make_agent(RegularizedDDPG, action_l2_penalty=1.0, q_target_clip=(-10.0, 0.0))
    agent.learn(60)
    agent.save(tmp_path / "model.zip")
    loaded = RegularizedDDPG.load(tmp_path / "model.zip", env=bit_env())
    assert loaded.action_l2_penalty == 1.0 and loaded.q_target_clip == (-10.0, 0.0)
    for key, value in parameters(agent).items():
        assert th.equal(value, parameters(loaded)[key])


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"action_l2_penalty": -1.0}, "action_l2_penalty"),
        ({"action_l2_penalty": float("nan")}, "action_l2_penalty"),
        ({"action_l2_penalty": True}, "action_l2_penalty"),
        ({"q_target_clip": (0.0, -1.0)}, "low < high"),
        ({"q_target_clip": (-1.0,)}, "two finite numbers"),
        ({"q_target_clip": (-float("inf"), 0.0)}, "two finite numbers"),
    ],
)
def test_bad_settings_raise(kwargs: dict[str, Any], match: str) -> None:
    with pytest.raises((ValueError, TypeError), match=match):
        make_agent(RegularizedDDPG, **kwargs)


def test_sparse_return_bounds() -> None:
    assert sparse_return_bounds(0.98) == pytest.approx((-50.0, 0.0))
    with pytest.raises(ValueError, match="gamma"):
        sparse_return_bounds(1.0)


def test_config_switches_to_regularized_ddpg() -> None:
    plain = make_config("her", "FetchPush-v4", parse_overrides(["agent.action_l2_penalty=0", "agent.q_target_clip=null"]))
    assert not uses_regularized_ddpg(plain) and training.agent_class(plain) is DDPG
    paper = make_config("her", "FetchPush-v4", parse_overrides(["agent.action_l2_penalty=1.0", "agent.q_target_clip=sparse"]))
    assert uses_regularized_ddpg(paper) and training.agent_class(paper) is RegularizedDDPG
    assert q_target_clip_bounds(paper) == pytest.approx((-50.0, 0.0))
    # The Fetch settings' "sparse" does not fix the key's type: a list or null still overrides it.
    explicit = make_config("her", "FetchPush-v4", parse_overrides(["agent.q_target_clip=[-20, 0]"]))
    assert q_target_clip_bounds(explicit) == (-20.0, 0.0)
    assert q_target_clip_bounds(make_config("her", "FetchPush-v4", parse_overrides(["agent.q_target_clip=null"]))) is None
    for bad in (["agent.q_target_clip=[0, -1]"], ["agent.q_target_clip=wide"], ["agent.action_l2_penalty=-1"]):
        with pytest.raises(ConfigError, match="agent"):
            make_config("her", "FetchPush-v4", parse_overrides(bad))
    with pytest.raises(ConfigError, match="algo='sac'"):
        make_config("her", "FetchPush-v4", parse_overrides(["algo=sac", "agent.action_l2_penalty=1.0"]))


def test_cli_run_trains_and_resumes_regularized_ddpg(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    args = ["train", "--preset", "her", "--env", "OneDSlide-v0", "--episodes", "10", "--log-dir", str(tmp_path)]
    args += ["--run-name", "paper", "--no-progress-bar"]
    for item in [*TINY_RUN_OVERRIDES, "agent.action_l2_penalty=1.0", "agent.q_target_clip=sparse"]:
        args += ["--set", item]
    assert cli.main(args) == 0, capsys.readouterr().err
    run_dir = tmp_path / "paper"
    data, _, _ = load_from_zip_file(run_dir / "checkpoint" / "model.zip", device="cpu")
    assert data["action_l2_penalty"] == 1.0 and tuple(data["q_target_clip"]) == pytest.approx((-50.0, 0.0))
    assert cli.main(["train", "--resume", str(run_dir), "--episodes", "20", "--no-progress-bar"]) == 0
    resumed, _, _ = load_from_zip_file(run_dir / "checkpoint" / "model.zip", device="cpu")
    assert resumed["_n_updates"] > data["_n_updates"] and resumed["action_l2_penalty"] == 1.0


@pytest.mark.parametrize("preset", ["her", "cai-prio", "cai-all"])
def test_fetch_presets_are_the_papers_ddpg(preset: str) -> None:
    # Table S3: action L2 penalty 1 and Q targets clipped to [-1/(1-γ), 0] on every Fetch env, at that env's γ.
    for env_id, gamma in (("FetchPush-v4", 0.98), ("FetchPickAndPlace-v4", 0.98), ("cai_envs:FetchRotTable-v0", 0.95)):
        config = make_config(preset, env_id)
        assert config["agent"]["gamma"] == gamma and training.agent_class(config) is RegularizedDDPG
        assert config["agent"]["action_l2_penalty"] == 1.0
        assert q_target_clip_bounds(config) == pytest.approx((-1.0 / (1.0 - gamma), 0.0))
    # 1D-Slide has no RL runs in the paper: plain SB3 DDPG.
    slide = make_config(preset, "OneDSlide-v0")
    assert not uses_regularized_ddpg(slide) and training.agent_class(slide) is DDPG


@pytest.mark.parametrize("algo", ["td3", "sac", "tqc"])
def test_other_algorithms_drop_the_ddpg_regularisers_of_the_env_settings(algo: str) -> None:
    config = make_config("cai-prio", "FetchPush-v4", parse_overrides([f"algo={algo}"]))
    assert config["agent"]["action_l2_penalty"] == 0.0 and config["agent"]["q_target_clip"] is None
    assert not uses_regularized_ddpg(config)
    # Asked for explicitly, they are an error that names the algorithm.
    for explicit in ("agent.action_l2_penalty=1.0", "agent.q_target_clip=sparse"):
        with pytest.raises(ConfigError, match=f"algo='{algo}'"):
            make_config("cai-prio", "FetchPush-v4", parse_overrides([f"algo={algo}", explicit]))


def test_zoo_refuses_the_regularisers_and_its_presets_are_plain_sb3_ddpg() -> None:
    from sb3_cai.zoo import ZOO_OVERRIDES, zoo_env_hyperparams, zoo_hyperparams

    config = make_config("her", "FetchPush-v4", parse_overrides(["agent.action_l2_penalty=1.0"]))
    with pytest.raises(ConfigError, match="RegularizedDDPG"):
        zoo_env_hyperparams(config, 50)
    assert zoo_env_hyperparams(make_config("her", "FetchPush-v4", ZOO_OVERRIDES), 50)["gamma"] == 0.98
    # The zoo dicts of the Fetch envs exist (SB3's DDPG, which the zoo can load) and keep the env's other settings.
    params = zoo_hyperparams("cai-prio")
    assert params["FetchRotTable-v0"]["gamma"] == 0.95 and params["FetchPush-v4"]["learning_rate"] == 1e-3
