"""Prioritized experience replay for HER (sb3_cai.per): the sum tree against brute force, sampling frequencies against
the priorities (chi-square), the IS weights' closed form, β's schedule, priorities written to the transitions a batch
came from (relabeled ones too), validity across wrap-around with two envs, pickling, save/load and an exact resume,
and the algorithm seam (a weighted critic loss; without weights the PER algorithms train exactly like SB3's)."""

import pickle
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch as th
from helpers import TINY_RUN_OVERRIDES, bit_env, load_benchmark, run_benchmark_smoke
from helpers import make_bit_flipping_agent as make_agent
from scipy import stats
from stable_baselines3 import DDPG, SAC, TD3
from test_buffers import Filler, make_buffer

import envs  # noqa: F401  (registers OneDSlide-v0)
from sb3_cai import training
from sb3_cai.config import ConfigError, parse_overrides
from sb3_cai.ddpg import HookedTD3, RegularizedDDPG
from sb3_cai.per import (
    PrioritizedDDPG,
    PrioritizedHerReplayBuffer,
    PrioritizedReplayBufferSamples,
    PrioritizedSAC,
    PrioritizedTD3,
    SegmentTree,
    beta_schedule,
)
from sb3_cai.presets import make_config


def per_buffer(buffer_size: int = 200, n_envs: int = 1, **kwargs: Any) -> PrioritizedHerReplayBuffer:
    buffer = make_buffer(buffer_size, n_envs, cls=PrioritizedHerReplayBuffer, **kwargs)
    assert isinstance(buffer, PrioritizedHerReplayBuffer)
    return buffer


def stored_ids(buffer: PrioritizedHerReplayBuffer, cells: np.ndarray) -> np.ndarray:
    """The stored observation [episode_id, t, env] of flat cells."""
    rows, envs_ = np.divmod(cells, buffer.n_envs)
    return buffer.observations["observation"][rows, envs_]


def p_value(counts: np.ndarray, probabilities: np.ndarray) -> float:
    return float(stats.chisquare(counts, probabilities * counts.sum()).pvalue)


# --------------------------------------------------------------------------------------------- the tree


@pytest.mark.parametrize("capacity", [1, 7, 64, 1000])
def test_segment_trees_match_brute_force(capacity: int) -> None:
    rng = np.random.default_rng(capacity)
    sums, mins = SegmentTree(capacity, "sum"), SegmentTree(capacity, "min")
    values = np.zeros(capacity)
    low = np.full(capacity, np.inf)
    for _ in range(30):
        idx = rng.integers(0, capacity, size=rng.integers(1, 20))  # with repeats: the last value wins
        new = rng.random(idx.size) * (rng.random(idx.size) > 0.2)
        sums.update(idx, new)
        mins.update(idx, np.where(new > 0, new, np.inf))
        for i, v in zip(idx, new, strict=True):
            values[i], low[i] = v, (v if v > 0 else np.inf)
        np.testing.assert_array_equal(sums.leaves, values)
        assert sums.root == pytest.approx(values.sum(), rel=1e-12, abs=1e-12)
        assert mins.root == low.min()
        # Every inner node is its children's sum (recomputed, not accumulated).
        inner = np.arange(1, sums.size)
        np.testing.assert_array_equal(sums.tree[inner], sums.tree[2 * inner] + sums.tree[2 * inner + 1])
        if values.sum() > 0:
            mass = rng.random(200) * sums.root
            expected = np.searchsorted(np.cumsum(values), mass, side="right")
            found = sums.find_prefix(mass)
            assert (values[found] > 0).all()
            # Round-off may move a draw that falls on a boundary to the neighbouring positive leaf, nothing more.
            assert np.mean(found == np.minimum(expected, capacity - 1)) > 0.99


def test_find_prefix_never_returns_an_empty_leaf() -> None:
    tree = SegmentTree(16, "sum")
    tree.update(np.array([3, 9]), np.array([0.1, 0.2]))
    mass = np.array([0.0, 0.0999999, 0.1, 0.3 - 1e-12, np.nextafter(0.3, 0)])
    found = tree.find_prefix(mass)
    assert set(found.tolist()) <= {3, 9}
    assert found[0] == 3 and found[2] == 9


# --------------------------------------------------------------------------------------------- the buffer


def test_new_transitions_get_the_max_priority_and_unfinished_ones_are_never_drawn() -> None:
    np.random.seed(0)
    buffer = per_buffer(alpha=0.6)
    filler = Filler(buffer, lambda k: 5)
    filler.step(12)  # episodes 0, 1 finished, episode 2 at t = 2
    probabilities = buffer.sampling_probabilities()
    assert buffer.n_sampleable == 10
    np.testing.assert_array_equal(probabilities[:10, 0], np.full(10, 0.1))
    assert (probabilities[10:] == 0).all()
    ids = np.concatenate([buffer.sample(64).observations["observation"][:, 0].numpy() for _ in range(20)])
    assert set(ids.astype(int).tolist()) == {0, 1}
    buffer.update_priorities(np.arange(5), np.full(5, 3.0))  # episode 0: priority (3 + eps)^0.6 > 1
    assert buffer.max_priority == pytest.approx((3.0 + 1e-6) ** 0.6)
    filler.step(3)  # episode 2 finishes at the new maximum
    assert buffer.priorities[10:15, 0] == pytest.approx(np.r_[np.ones(2), np.full(3, (3.0 + 1e-6) ** 0.6)])
    np.testing.assert_array_equal(buffer.sampling_probabilities()[10:15, 0] > 0, True)


def test_sample_before_the_first_episode_raises() -> None:
    buffer = per_buffer()
    Filler(buffer, lambda k: 5).step(3)
    with pytest.raises(RuntimeError, match="before the end of the first episode"):
        buffer.sample(4)


@pytest.mark.parametrize("n_envs", [1, 2])
def test_sampling_frequencies_match_the_priorities(n_envs: int) -> None:
    np.random.seed(1)
    buffer = per_buffer(buffer_size=20 * n_envs, n_envs=n_envs, alpha=0.6)  # 20 rows
    Filler(buffer, lambda k: 4).step(20)  # 20 * n_envs cells, all finished
    cells = np.arange(20 * n_envs)
    td = np.random.default_rng(2).exponential(size=cells.size)
    buffer.update_priorities(cells, td)
    expected = (np.abs(td) + 1e-6) ** 0.6
    expected /= expected.sum()
    np.testing.assert_allclose(buffer.sampling_probabilities().reshape(-1), expected, rtol=1e-12)
    batches = [buffer.sample(512) for _ in range(120)]
    drawn = np.concatenate([b.cells for b in batches])
    counts = np.bincount(drawn, minlength=cells.size)
    assert p_value(counts, expected) > 1e-3
    assert p_value(counts, np.full(cells.size, 1 / cells.size)) < 1e-12  # the test has power
    # The cells are where the batch's samples come from (observation [episode, t, env] stored there).
    for batch in batches[:5]:
        np.testing.assert_array_equal(batch.observations["observation"].numpy(), stored_ids(buffer, batch.cells))


def test_importance_weights_have_the_closed_form() -> None:
    np.random.seed(3)
    buffer = per_buffer(alpha=0.7, beta=0.5, beta_episodes=1000)
    Filler(buffer, lambda k: 5).step(43)  # 8 episodes finished (40 cells), one under way
    buffer.update_priorities(np.arange(40), np.random.default_rng(4).normal(size=40))
    batch = buffer.sample(256)
    p = buffer.priorities.reshape(-1)[:40]
    n = 40
    probabilities = p / p.sum()
    beta = 0.5 + 0.5 * 8 / 1000
    assert buffer.beta == pytest.approx(beta)
    all_weights = (n * probabilities) ** (-beta)
    expected = (n * probabilities[batch.cells]) ** (-beta) / all_weights.max()
    np.testing.assert_allclose(batch.weights.numpy().reshape(-1), expected, rtol=1e-6)
    assert batch.weights.shape == (256, 1) and float(batch.weights.max()) <= 1.0


def test_beta_grows_linearly_per_finished_episode_to_one() -> None:
    assert [beta_schedule(n, 0.4, 20_000) for n in (0, 5_000, 10_000, 20_000, 40_000)] == pytest.approx(
        [0.4, 0.55, 0.7, 1.0, 1.0]
    )
    buffer = per_buffer(n_envs=2, beta=0.4, beta_episodes=10)
    filler = Filler(buffer, lambda k: 3)
    betas = []
    for _ in range(8):
        filler.step(3)  # two episodes finish (one per env)
        betas.append(buffer.beta)
    assert buffer.n_finished_episodes == 16
    assert betas == pytest.approx([min(1.0, 0.4 + 0.6 * 2 * (i + 1) / 10) for i in range(8)])


def test_a_relabeled_samples_td_error_goes_to_its_stored_transition() -> None:
    np.random.seed(5)
    buffer = per_buffer(n_sampled_goal=4, alpha=1.0, eps=0.0 + 1e-6)
    Filler(buffer, lambda k: 10).step(50)
    batch = buffer.sample(100)
    n_real = 100 - int(buffer.her_ratio * 100)
    obs = batch.observations["observation"].numpy()
    goals = batch.observations["desired_goal"].numpy()
    np.testing.assert_array_equal(obs, stored_ids(buffer, batch.cells))
    # The relabeled half (after the real one): goals are future achieved goals of the sample's own episode.
    relabeled = slice(n_real, None)
    assert (goals[relabeled, 0] == obs[relabeled, 0]).all() and (goals[relabeled, 1] > obs[relabeled, 1]).all()
    td = np.arange(100, dtype=np.float64) + 1.0
    unique_last = {int(c): float(e) for c, e in zip(batch.cells, td, strict=True)}  # the last error of a cell wins
    buffer.update_priorities(batch.cells, td)
    for cell, error in unique_last.items():
        assert buffer.priorities.reshape(-1)[cell] == pytest.approx(error + 1e-6)
    # Relabeled samples whose cell no other sample drew: their own error is now their transition's priority.
    counts = np.bincount(batch.cells, minlength=50)
    alone = [i for i in range(n_real, 100) if counts[batch.cells[i]] == 1]
    assert len(alone) > 5
    for i in alone:
        assert buffer.priorities.reshape(-1)[batch.cells[i]] == pytest.approx(td[i] + 1e-6)
    leaves = buffer.sampling_probabilities().reshape(-1) * float(buffer.priorities.reshape(-1)[:50].sum())
    np.testing.assert_allclose(leaves[:50], buffer.priorities.reshape(-1)[:50], rtol=1e-10)


def test_wrap_around_with_two_envs_keeps_the_trees_equal_to_the_storage() -> None:
    np.random.seed(6)
    buffer = per_buffer(buffer_size=23, n_envs=2)
    filler = Filler(buffer, lambda k: 3 + k % 4)
    rng = np.random.default_rng(7)
    for _ in range(40):
        filler.step(int(rng.integers(1, 5)))
        valid = buffer.ep_length > 0
        probabilities = buffer.sampling_probabilities()
        np.testing.assert_array_equal(probabilities > 0, valid)
        assert buffer.n_sampleable == int(valid.sum())
        if valid.any():
            batch = buffer.sample(32)
            assert valid.reshape(-1)[batch.cells].all()
            buffer.update_priorities(batch.cells, rng.normal(size=32))
            # The tree holds the stored priorities of the valid cells.
            leaves = buffer.sampling_probabilities().reshape(-1)
            total = buffer.priorities.reshape(-1)[valid.reshape(-1)].sum()
            np.testing.assert_allclose(leaves[valid.reshape(-1)] * total, buffer.priorities.reshape(-1)[valid.reshape(-1)])
    assert buffer.full


def test_pickle_keeps_the_priorities() -> None:
    np.random.seed(8)
    buffer = per_buffer(n_envs=2)
    Filler(buffer, lambda k: 4).step(30)
    buffer.update_priorities(np.arange(40), np.linspace(0, 5, 40))
    copy = pickle.loads(pickle.dumps(buffer))
    np.testing.assert_array_equal(copy.priorities, buffer.priorities)
    np.testing.assert_array_equal(copy.sampling_probabilities(), buffer.sampling_probabilities())
    assert (copy.max_priority, copy.n_finished_episodes, copy.beta) == (buffer.max_priority, 14, buffer.beta)
    copy.set_env(buffer.env)
    np.random.seed(9)
    a = buffer.sample(64)
    np.random.seed(9)
    b = copy.sample(64)
    np.testing.assert_array_equal(a.cells, b.cells)
    assert th.equal(a.weights, b.weights)


# --------------------------------------------------------------------------------------------- the algorithms


@pytest.mark.parametrize(("per_cls", "sb3_cls"), [(PrioritizedDDPG, DDPG), (PrioritizedTD3, TD3), (PrioritizedSAC, SAC)])
def test_without_weights_the_per_algorithms_train_exactly_like_sb3(per_cls: type, sb3_cls: type) -> None:
    weights = []
    for cls in (per_cls, sb3_cls):
        agent = make_agent(cls)
        agent.learn(120)
        weights.append({k: v.detach().clone() for k, v in agent.policy.state_dict().items()})
    assert weights[0].keys() == weights[1].keys()
    for key in weights[0]:
        assert th.equal(weights[0][key], weights[1][key]), key
    assert issubclass(PrioritizedTD3, HookedTD3) and issubclass(PrioritizedDDPG, RegularizedDDPG)


class RecordingBuffer:
    def __init__(self) -> None:
        self.calls: list[tuple[np.ndarray, np.ndarray]] = []

    def update_priorities(self, cells: np.ndarray, td_errors: np.ndarray) -> None:
        self.calls.append((cells, td_errors))


def test_the_weighted_critic_loss_and_the_td_errors_it_hands_back() -> None:
    agent = make_agent(PrioritizedTD3, PrioritizedHerReplayBuffer)
    agent.replay_buffer = RecordingBuffer()
    rng = th.Generator().manual_seed(0)
    q1, q2, target = (th.randn(6, 1, generator=rng) for _ in range(3))
    w = th.rand(6, 1, generator=rng)
    cells = np.arange(10, 16)
    data = PrioritizedReplayBufferSamples({}, th.zeros(6, 1), {}, th.zeros(6, 1), th.zeros(6, 1), None, w, cells)
    loss = agent.critic_loss((q1, q2), target, data)
    expected = (w * (q1 - target) ** 2).mean() + (w * (q2 - target) ** 2).mean()
    assert float(loss) == pytest.approx(float(expected), rel=1e-6)
    ((got_cells, td),) = agent.replay_buffer.calls
    np.testing.assert_array_equal(got_cells, cells)
    np.testing.assert_allclose(td, (((q1 - target).abs() + (q2 - target).abs()) / 2).reshape(-1).numpy(), rtol=1e-6)
    # Unit weights: the plain loss.
    ones = data._replace(weights=th.ones(6, 1))
    plain = th.nn.functional.mse_loss(q1, target) + th.nn.functional.mse_loss(q2, target)
    assert float(agent.critic_loss((q1, q2), target, ones)) == pytest.approx(float(plain), rel=1e-6)


@pytest.mark.parametrize("cls", [PrioritizedDDPG, PrioritizedTD3, PrioritizedSAC])
def test_training_writes_priorities_and_save_load_keeps_them(cls: type, tmp_path: Path) -> None:
    agent = cls(
        "MultiInputPolicy",
        bit_env(),
        replay_buffer_class=PrioritizedHerReplayBuffer,
        replay_buffer_kwargs={"n_sampled_goal": 4, "alpha": 0.6, "beta": 0.4, "beta_episodes": 100},
        learning_starts=40,
        batch_size=32,
        gradient_steps=4,
        train_freq=(1, "episode"),
        policy_kwargs={"net_arch": [16, 16]},
        seed=0,
        device="cpu",
    )
    agent.learn(160)
    buffer = agent.replay_buffer
    valid = (buffer.ep_length > 0).reshape(-1)
    priorities = buffer.priorities.reshape(-1)[valid]
    assert np.unique(priorities).size > 10  # TD errors were written back
    n_episodes = int(buffer.dones[: buffer.pos].sum())  # BitFlipping episodes end early on success
    assert n_episodes > 40 and buffer.n_finished_episodes == n_episodes
    assert buffer.beta == pytest.approx(0.4 + 0.6 * n_episodes / 100)
    agent.save_replay_buffer(tmp_path / "buffer.pkl")
    other = cls("MultiInputPolicy", bit_env(), replay_buffer_class=PrioritizedHerReplayBuffer, device="cpu")
    other.load_replay_buffer(tmp_path / "buffer.pkl")
    np.testing.assert_array_equal(other.replay_buffer.priorities, buffer.priorities)
    np.testing.assert_array_equal(other.replay_buffer.sampling_probabilities(), buffer.sampling_probabilities())
    assert other.replay_buffer.max_priority == buffer.max_priority


# --------------------------------------------------------------------------------------------- config and runs


def _config(episodes: int, *extra: str) -> dict[str, Any]:
    config = make_config("her-per", "OneDSlide-v0", parse_overrides([*TINY_RUN_OVERRIDES, "torch_threads=1", *extra]))
    config["episodes"], config["progress_bar"] = episodes, False
    return config


def test_a_resumed_per_run_has_the_priorities_of_the_uninterrupted_one(tmp_path: Path) -> None:
    straight = training.train(_config(20), log_dir=tmp_path / "straight", verbose=0)
    resumed = training.train(_config(10), log_dir=tmp_path / "resumed", verbose=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)  # no truncated trajectory, no reset that could not be replayed
        training.resume(resumed, episodes=20, progress_bar=False, verbose=0)
    buffers = []
    for run in (straight, resumed):
        with open(run / "checkpoint" / "replay_buffer.pkl", "rb") as file:
            buffers.append(pickle.load(file))
    a, b = buffers
    assert isinstance(a, PrioritizedHerReplayBuffer)
    assert np.unique(a.priorities[a.ep_length > 0]).size > 10
    np.testing.assert_array_equal(a.priorities, b.priorities)
    np.testing.assert_array_equal(a.sampling_probabilities(), b.sampling_probabilities())
    assert (a.max_priority, a.n_finished_episodes) == (b.max_priority, b.n_finished_episodes) == (a.max_priority, 20)


def test_config_builds_the_per_components_and_refuses_what_cannot_work() -> None:
    config = make_config("her-per", "FetchPush-v4")
    assert config["replay"] == {**config["replay"], "prioritization": "per", "per_alpha": 0.6, "per_beta": 0.4}
    assert config["replay"]["per_beta_episodes"] == 20_000
    assert training.agent_class(config) is PrioritizedDDPG
    assert training.agent_class(make_config("her-per", "FetchPush-v4", {"algo": "td3"})) is PrioritizedTD3
    assert training.agent_class(make_config("her-per", "FetchPush-v4", {"algo": "sac"})) is PrioritizedSAC
    with pytest.raises(ConfigError, match="needs algo=ddpg, td3 or sac"):
        make_config("her-per", "FetchPush-v4", {"algo": "tqc"})
    with pytest.raises(ConfigError, match="replaces the CAI components"):
        make_config("cai-prio", "FetchPush-v4", {"replay": {"prioritization": "per"}})
    with pytest.raises(ConfigError, match=r"replay\.per_beta=1\.5 is out of range"):
        make_config("her-per", "FetchPush-v4", {"replay": {"per_beta": 1.5}})
    with pytest.raises(ValueError, match="per_alpha must be > 0"):
        per_buffer(alpha=0.0)


def test_sampling_benchmark_smoke(tmp_path: Path) -> None:
    result = run_benchmark_smoke("bench_per_sampling.py")
    assert "PrioritizedHerReplayBuffer sample + update" in result.stdout
    bench = load_benchmark("bench_per_sampling")
    figures = bench.run(episodes=20, episode_length=5, batch_size=16, repeats=3, rounds=3)
    assert figures["transitions"] == 100
    assert all(seconds > 0 for seconds in figures["median_seconds"].values())
    for name, rounds in figures["rounds_seconds"].items():  # the figure is the median of its rounds
        assert len(rounds) == 3 and figures["median_seconds"][name] == sorted(rounds)[1]
    bench.main(["--smoke", "--json", str(tmp_path / "out.json")])
    assert (tmp_path / "out.json").is_file()


def test_signature_defaults_come_from_the_schema() -> None:
    import inspect

    from sb3_cai.config import DEFAULTS
    from sb3_cai.ebp import EnergyHerReplayBuffer

    replay = DEFAULTS["replay"]
    per = inspect.signature(PrioritizedHerReplayBuffer).parameters
    ebp = inspect.signature(EnergyHerReplayBuffer).parameters
    pairs = [(per, "alpha", "per_alpha"), (per, "beta", "per_beta"), (per, "beta_episodes", "per_beta_episodes")]
    pairs += [(per, "eps", "per_eps"), (ebp, "clip_energy", "ebp_clip"), (ebp, "delta_t", "ebp_delta_t")]
    pairs += [(ebp, "g", "ebp_g"), (ebp, "mass", "ebp_mass")]
    for parameters, name, key in pairs:
        assert parameters[name].default == replay[key], name
    assert (replay["per_alpha"], replay["per_beta"], replay["per_beta_episodes"]) == (0.6, 0.4, 20_000)  # Table S5


def test_learning_with_two_envs() -> None:
    """SB3's learn loop with two envs (DummyVecEnv: a SubprocVecEnv run takes minutes on a loaded CPU)."""
    from stable_baselines3.common.vec_env import DummyVecEnv

    agent = PrioritizedDDPG(
        "MultiInputPolicy",
        DummyVecEnv([bit_env, bit_env]),
        replay_buffer_class=PrioritizedHerReplayBuffer,
        replay_buffer_kwargs={"n_sampled_goal": 4},
        learning_starts=40,
        batch_size=32,
        gradient_steps=4,
        train_freq=(4, "step"),
        policy_kwargs={"net_arch": [16, 16]},
        seed=0,
        device="cpu",
    )
    agent.learn(200)
    buffer = agent.replay_buffer
    assert buffer.n_envs == 2
    valid = buffer.ep_length > 0
    assert valid[:, 0].any() and valid[:, 1].any()
    assert buffer.n_finished_episodes == int(buffer.dones[: buffer.pos].sum())
    np.testing.assert_array_equal(buffer.sampling_probabilities() > 0, valid)
    assert np.unique(buffer.priorities[valid]).size > 10  # TD errors of both envs' cells were written back
    for env_idx in (0, 1):
        assert np.unique(buffer.priorities[valid[:, env_idx], env_idx]).size > 5
