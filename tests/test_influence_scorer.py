"""The scorer: exact values on models with known mutual information, determinism, chunking, modes and bad input."""

import copy
import itertools
import math
import pickle
import re

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from helpers import run_benchmark_smoke
from scipy.stats import norm
from torch import nn

import sb3_cai
from sb3_cai.influence import CAIModel, CAIScorer
from sb3_cai.influence.fast import BatchedForward

BOX1 = spaces.Box(-1.0, 1.0, (1,), dtype=np.float32)


class ActionFree(nn.Module):
    """Mean and variance depend on the state only: no action influence anywhere."""

    obs_dim, action_dim = 3, 2

    def __init__(self) -> None:
        super().__init__()
        self.net = nn.Linear(3, 4)

    def forward(self, obs: th.Tensor, action: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        out = self.net(obs)
        return out[:, :2], nn.functional.softplus(out[:, 2:]) + 0.05


class LinearGaussian(nn.Module):
    """s' = b·a + ε with ε ~ N(0, σ²): a 1-D channel whose mutual information I(S'; A) has a closed-form density."""

    obs_dim, action_dim = 1, 1

    def __init__(self, gain: float, noise_std: float) -> None:
        super().__init__()
        self.gain, self.noise_std = gain, noise_std

    def forward(self, obs: th.Tensor, action: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        return self.gain * action + 0 * obs, th.full_like(action, self.noise_std**2)


def true_mutual_information(gain: float, noise_std: float) -> float:
    """I(S'; A) = h(S') − h(S' | A) for a ~ U[-1, 1], by integrating the exact density of S' on a fine grid."""
    x = np.linspace(-gain - 12 * noise_std, gain + 12 * noise_std, 400_001)
    density = (norm.cdf((x + gain) / noise_std) - norm.cdf((x - gain) / noise_std)) / (2 * gain)
    integrand = np.where(density > 0, density * np.log(np.maximum(density, 1e-300)), 0.0)
    entropy = -np.sum(integrand) * (x[1] - x[0])
    return float(entropy - 0.5 * math.log(2 * math.pi * math.e * noise_std**2))


def trained_like_model(obs_dim: int = 25, seed: int = 0) -> CAIModel:
    th.manual_seed(seed)
    model = CAIModel(obs_dim, 4, 3, hidden_sizes=(32, 32))
    model.train()
    with th.no_grad():
        model(th.randn(512, obs_dim) * 2, th.rand(512, 4) * 2 - 1)
    return model


def test_public_names_and_output_types() -> None:
    assert sb3_cai.CAIScorer is CAIScorer
    model = trained_like_model()
    scorer = CAIScorer(model, spaces.Box(-1, 1, (4,)), n_actions=8, seed=0)
    assert scorer.model is model and scorer.n_actions == 8 and scorer.action_space.shape == (4,)
    obs = np.random.default_rng(0).normal(size=(13, 25))
    scores = scorer(obs)
    assert scores.shape == (13,) and scores.dtype == np.float64 and np.all(scores >= 0)
    candidates = scorer.sample_actions(13)
    assert candidates.shape == (13, 8, 4) and candidates.dtype == np.float32
    contributions = scorer.action_scores(obs, candidates)
    assert contributions.shape == (13, 8) and contributions.dtype == np.float64
    entropy = scorer.entropy(obs)
    assert entropy.shape == (13,) and entropy.dtype == np.float64
    assert scorer(obs[:0]).shape == (0,) and scorer.action_scores(obs[:0], candidates[:0]).shape == (0, 8)


def test_action_free_model_scores_zero() -> None:
    scorer = CAIScorer(ActionFree(), spaces.Box(-1, 1, (2,)), n_actions=32, seed=0)
    obs = np.random.default_rng(1).normal(size=(500, 3)) * 5
    assert np.max(np.abs(scorer(obs))) <= 1e-6
    assert np.max(np.abs(scorer.action_scores(obs, scorer.sample_actions(500)))) <= 1e-6


@pytest.mark.parametrize("gain", [0.25, 0.5, 1.0, 2.0])
def test_linear_gaussian_matches_true_mutual_information(gain: float) -> None:
    noise_std = 0.5
    truth = true_mutual_information(gain, noise_std)
    model = LinearGaussian(gain, noise_std)
    obs = np.zeros((2000, 1))
    estimate = CAIScorer(model, BOX1, n_actions=32, seed=0)(obs).mean()
    # ½(U + L) is an approximation of the KL: on this channel it is within 20 % of the truth (it is closer for weak
    # influence), and the lower bound stays below the truth on average.
    assert abs(estimate - truth) <= 0.2 * truth, (estimate, truth)
    lower = CAIScorer(model, BOX1, n_actions=32, seed=0, approx="lower")(obs)
    assert lower.mean() <= truth + 3 * lower.std() / math.sqrt(len(lower))


def test_scores_grow_with_influence() -> None:
    obs = np.zeros((500, 1))
    scores = [CAIScorer(LinearGaussian(g, 0.5), BOX1, seed=0)(obs).mean() for g in (0.1, 0.3, 1.0, 3.0, 10.0)]
    assert all(a < b for a, b in itertools.pairwise(scores)), scores
    assert scores[-1] <= math.log(32) + 0.5 * (math.log(2) - 1) / 2 + 1e-6


def test_entropy_is_gaussian_entropy() -> None:
    scorer = CAIScorer(LinearGaussian(1.0, 0.5), BOX1, seed=0)
    np.testing.assert_allclose(scorer.entropy(np.zeros((4, 1))), 0.5 * math.log(2 * math.pi * math.e * 0.25), rtol=1e-6)


def test_sample_actions_uniform_within_bounds_and_own_rng() -> None:
    space = spaces.Box(np.array([-1.0, 0.0, 2.0]), np.array([1.0, 0.5, 6.0]), dtype=np.float64)

    class Model(ActionFree):
        action_dim = 3

    scorer = CAIScorer(Model(), space, n_actions=64, seed=3)
    np.random.seed(0)
    state = np.random.get_state()
    actions = scorer.sample_actions(2000).reshape(-1, 3)
    scorer(np.zeros((10, 3)))
    assert np.all(np.random.get_state()[1] == state[1])  # the global NumPy RNG is never used
    assert np.all(actions >= space.low) and np.all(actions <= space.high)
    width = space.high - space.low
    assert np.all(np.abs(actions.mean(0) - (space.low + space.high) / 2) <= 0.02 * width)
    np.testing.assert_allclose(actions.std(0), (space.high - space.low) / math.sqrt(12), rtol=0.02)


def test_determinism_and_chunking() -> None:
    model = trained_like_model()
    obs = np.random.default_rng(2).normal(size=(300, 25))
    space = spaces.Box(-1, 1, (4,))
    reference = CAIScorer(model, space, seed=7, chunk_size=1000)(obs)
    np.testing.assert_array_equal(CAIScorer(model, space, seed=7)(obs), reference)
    np.testing.assert_allclose(CAIScorer(model, space, seed=7, chunk_size=7)(obs), reference, rtol=1e-5, atol=1e-7)
    assert not np.allclose(CAIScorer(model, space, seed=8)(obs), reference)
    # Contributions for the scorer's own candidates average to the score (same stream of actions).
    scorer = CAIScorer(model, space, seed=7)
    np.testing.assert_allclose(scorer.action_scores(obs, scorer.sample_actions(300)).mean(1), reference, rtol=1e-5)


@pytest.mark.parametrize("n_threads", [2, 3])
def test_chunk_threads_match_one_thread(n_threads: int) -> None:
    # 50 states in chunks of 4: 13 chunks, more than the chunks in flight, and a short last one.
    model = trained_like_model()
    obs = np.random.default_rng(3).normal(size=(50, 25))
    space = spaces.Box(-1, 1, (4,))
    process_threads = th.get_num_threads()

    def scorer(threads: int) -> CAIScorer:
        return CAIScorer(model, space, seed=11, chunk_size=4, n_threads=threads)

    # Same stream of actions and the same per-chunk computation: identical up to rounding (bitwise on this CPU).
    np.testing.assert_allclose(scorer(n_threads)(obs), scorer(1)(obs), rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(scorer(n_threads).entropy(obs), scorer(1).entropy(obs), rtol=1e-6, atol=1e-9)
    candidates = scorer(1).sample_actions(50)
    threaded = scorer(n_threads).action_scores(obs, candidates)
    assert threaded.shape == (50, 32)
    np.testing.assert_allclose(threaded, scorer(1).action_scores(obs, candidates), rtol=1e-6, atol=1e-9)
    assert scorer(n_threads)(obs[:0]).shape == (0,)
    assert th.get_num_threads() == process_threads  # the workers' set_num_threads(1) does not leak


def test_activation_buffers_are_pooled_and_reused() -> None:
    model = trained_like_model()
    # Chunks of 40 × 32 rows: above the size up to which fresh buffers are used (an active action's batch).
    obs = np.random.default_rng(4).normal(size=(120, 25))
    space = spaces.Box(-1, 1, (4,))
    scorer = CAIScorer(model, space, seed=5, chunk_size=40, n_threads=2)
    workspace_size = BatchedForward(model).workspace_size

    def pooled(scorer: CAIScorer = scorer) -> list[tuple[th.Tensor, th.Tensor]]:
        assert scorer._batched is not None
        pool, items = scorer._batched._workspaces, []
        while not pool.empty():
            items.append(pool.get_nowait())
        for item in items:
            pool.put(item)
        return items

    candidates = scorer.sample_actions(120)
    first = scorer.action_scores(obs, candidates)
    buffers = pooled()
    assert 1 <= len(buffers) <= 2  # at most one per thread at work, each sized for a full chunk of 40 × 32 rows
    assert all(b.numel() == workspace_size(40 * 32) for pair in buffers for b in pair)
    pointers = {pair[0].data_ptr() for pair in buffers}
    np.testing.assert_array_equal(scorer.action_scores(obs, candidates), first)  # used buffers: same results
    # The second call reused them (a second pair appears only if both workers ran at once where the first call's had not).
    after = {pair[0].data_ptr() for pair in pooled()}
    assert pointers <= after and len(after) <= 2
    serial = CAIScorer(model, space, seed=5, chunk_size=40, n_threads=1)  # one thread at work: exactly one pair, reused
    serial(obs)
    (pair,) = pooled(serial)
    serial(obs)
    assert [other[0].data_ptr() for other in pooled(serial)] == [pair[0].data_ptr()]
    np.testing.assert_allclose(
        CAIScorer(model, space, n_threads=1).action_scores(obs, candidates), first, rtol=1e-5, atol=1e-7
    )
    # Deep copies (and pickles, where the model pickles: torch does not pickle spectral-norm parametrizations) drop
    # the pool, which is scratch space, and keep the generator's position.
    clone = copy.deepcopy(scorer)
    assert not pooled(clone) and clone.model is not model and clone._batched.model is clone.model  # type: ignore[union-attr]
    np.testing.assert_array_equal(clone.action_scores(obs, candidates), first)
    np.testing.assert_array_equal(clone.sample_actions(3), copy.deepcopy(scorer).sample_actions(3))
    picklable = CAIModel(25, 4, 3, hidden_sizes=(8,), spectral_norm_variance=False).eval()
    pickled = CAIScorer(picklable, space, seed=2, chunk_size=40)
    reference = pickled(obs)
    assert pooled(pickled)
    unpickled = pickle.loads(pickle.dumps(pickled))
    assert not pooled(unpickled) and unpickled._batched.model is unpickled.model
    np.testing.assert_array_equal(unpickled(obs), pickled(obs))
    fresh = pickle.loads(pickle.dumps(CAIScorer(picklable, space, seed=2, chunk_size=40)))
    np.testing.assert_array_equal(fresh(obs), reference)
    plain = CAIScorer(LinearGaussian(1.0, 0.5), BOX1, seed=2)
    np.testing.assert_array_equal(pickle.loads(pickle.dumps(plain))(np.zeros((5, 1))), plain(np.zeros((5, 1))))
    # More candidates per state than the buffers were sized for: they are replaced by larger ones.
    contributions = scorer.action_scores(obs[:40], np.random.default_rng(0).uniform(-1, 1, (40, 40, 4)))
    assert contributions.shape == (40, 40)
    assert max(pair[0].numel() for pair in pooled()) == workspace_size(40 * 40)


def test_chunk_threads_auto_choice_and_errors() -> None:
    space = spaces.Box(-1, 1, (4,))
    assert CAIScorer(trained_like_model(), space).n_threads == th.get_num_threads()  # CAIModel on the CPU
    assert CAIScorer(LinearGaussian(1.0, 0.5), BOX1).n_threads == 1  # other modules: the calling thread only
    assert CAIScorer(LinearGaussian(1.0, 0.5), BOX1, n_threads=3).n_threads == 3
    for bad in (0, -1, 1.5, True, "2"):
        with pytest.raises(ValueError, match="n_threads"):
            CAIScorer(LinearGaussian(1.0, 0.5), BOX1, n_threads=bad)  # type: ignore[arg-type]
    # An error in a worker thread reaches the caller, and the torch thread setting survives it.
    process_threads = th.get_num_threads()
    with pytest.raises(ValueError, match="non-finite mean"):
        CAIScorer(NaNModel(1.0, 0.5), BOX1, chunk_size=2, n_threads=2)(np.zeros((20, 1)))
    assert th.get_num_threads() == process_threads


def test_generic_module_path_matches_batched_forward() -> None:
    model = trained_like_model().eval()

    class Plain(nn.Module):
        obs_dim, action_dim = 25, 4

        def __init__(self) -> None:
            super().__init__()
            self.inner = model

        def forward(self, obs: th.Tensor, action: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
            return self.inner(obs, action)

    obs = np.random.default_rng(3).normal(size=(50, 25))
    space = spaces.Box(-1, 1, (4,))
    np.testing.assert_allclose(CAIScorer(Plain(), space, seed=1)(obs), CAIScorer(model, space, seed=1)(obs), rtol=1e-4)


@pytest.mark.parametrize("training", [True, False])
def test_mode_restored_and_running_stats_untouched(training: bool) -> None:
    model = trained_like_model()
    model.train(training)
    model.hidden[1].eval()  # a mixed state must come back exactly
    stats = model.input_norm.running_mean.clone()  # type: ignore[union-attr]
    CAIScorer(model, spaces.Box(-1, 1, (4,)), seed=0)(np.ones((20, 25)))
    assert model.training == training and not model.hidden[1].training
    assert model.hidden[0].training == training
    assert th.equal(model.input_norm.running_mean, stats)  # type: ignore[union-attr]


def test_float64_model() -> None:
    model = trained_like_model().double()
    scorer = CAIScorer(model, spaces.Box(-1, 1, (4,)), seed=0)
    assert scorer.dtype == th.float64
    assert np.all(np.isfinite(scorer(np.zeros((5, 25)))))


@pytest.mark.skipif(not th.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu() -> None:
    model = trained_like_model().eval()
    obs = np.random.default_rng(4).normal(size=(100, 25))
    space = spaces.Box(-1, 1, (4,))
    cpu = CAIScorer(model, space, seed=0)(obs)
    gpu = CAIScorer(model.cuda(), space, seed=0)(obs)
    np.testing.assert_allclose(gpu, cpu, rtol=1e-3, atol=1e-5)


class NaNModel(LinearGaussian):
    def forward(self, obs: th.Tensor, action: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        mean, var = super().forward(obs, action)
        return mean * float("nan"), var


class NegativeVarModel(LinearGaussian):
    def forward(self, obs: th.Tensor, action: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        mean, var = super().forward(obs, action)
        return mean, -var


class WrongShapeModel(LinearGaussian):
    def forward(self, obs: th.Tensor, action: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        mean, var = super().forward(obs, action)
        return mean[:-1], var[:-1]


def test_bad_input_raises() -> None:
    model = LinearGaussian(1.0, 0.5)
    scorer = CAIScorer(model, BOX1, n_actions=4, seed=0)
    with pytest.raises(ValueError, match=r"obs must have shape \(N, obs_dim=1\)"):
        scorer(np.zeros(5))
    with pytest.raises(ValueError, match="obs must have shape"):
        scorer(np.zeros((5, 2)))
    with pytest.raises(ValueError, match="obs contains non-finite"):
        scorer(np.array([[0.0], [np.nan]]))
    with pytest.raises(ValueError, match="obs contains non-finite"):
        scorer.entropy(np.array([[np.inf]]))
    with pytest.raises(TypeError, match="numeric"):
        scorer(np.array([["a"]]))
    with pytest.raises(ValueError, match="K >= 2"):
        scorer.action_scores(np.zeros((3, 1)), np.zeros((3, 1, 1)))
    with pytest.raises(ValueError, match="candidates must have shape"):
        scorer.action_scores(np.zeros((3, 1)), np.zeros((2, 4, 1)))
    with pytest.raises(ValueError, match="candidates contain non-finite"):
        scorer.action_scores(np.zeros((1, 1)), np.array([[[0.0], [np.nan]]]))
    with pytest.raises(ValueError, match="n_actions"):
        CAIScorer(model, BOX1, n_actions=1)
    with pytest.raises(TypeError, match="Box"):
        CAIScorer(model, spaces.Discrete(3))
    with pytest.raises(ValueError, match="bounded"):
        CAIScorer(model, spaces.Box(-np.inf, np.inf, (1,)))
    with pytest.raises(ValueError, match="one-dimensional"):
        CAIScorer(model, spaces.Box(-1, 1, (1, 1)))
    with pytest.raises(ValueError, match="action_dim"):
        CAIScorer(model, spaces.Box(-1, 1, (2,)))
    with pytest.raises(ValueError, match="approx"):
        CAIScorer(model, BOX1, approx="exact")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="chunk_size"):
        CAIScorer(model, BOX1, chunk_size=0)
    with pytest.raises(TypeError, match="obs_dim"):
        CAIScorer(nn.Linear(2, 2), BOX1)
    with pytest.raises(TypeError, match=r"nn\.Module"):
        CAIScorer(object(), BOX1)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="non-finite mean"):
        CAIScorer(NaNModel(1.0, 0.5), BOX1)(np.zeros((2, 1)))
    with pytest.raises(ValueError, match="non-positive variance"):
        CAIScorer(NegativeVarModel(1.0, 0.5), BOX1)(np.zeros((2, 1)))
    with pytest.raises(ValueError, match="shape"):
        CAIScorer(WrongShapeModel(1.0, 0.5), BOX1)(np.zeros((2, 1)))


def test_benchmark_smoke() -> None:
    result = run_benchmark_smoke("bench_scoring.py")
    assert "states/s" in result.stdout and "matmul" in result.stdout
    assert re.search(r"minor page faults per chunk: scorer \d+, matmul \d+", result.stdout)
    breakdown = run_benchmark_smoke("scoring_breakdown.py")
    for piece in ("tanh_", "sigmoid_", "BatchedForward, workspace", "no-log form", "without the pool", "matmul workload"):
        assert re.search(rf"{re.escape(piece)}.*\s\d+\.\d{{3}}\s+\d+\n", breakdown.stdout), piece
