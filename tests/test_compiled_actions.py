"""The compiled active decision (``cai.active_compile``): the same contributions as the eager scorer up to rounding,
new weights without a new graph, the eager errors where an output is invalid, a clear error where compiling fails."""

import copy
from pathlib import Path

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from helpers import TINY_RUN_OVERRIDES, needs_cxx
from torch._dynamo.utils import counters

from sb3_cai import training
from sb3_cai.components import training_callback_kwargs
from sb3_cai.config import parse_overrides
from sb3_cai.influence import CAIModel, CAIScorer
from sb3_cai.influence import fast as fast_module
from sb3_cai.presets import make_config

BOX = spaces.Box(-1.0, 1.0, (4,), dtype=np.float32)


def small_model(activation: str = "tanh", seed: int = 0) -> CAIModel:
    """A small model whose input BatchNorm has running statistics far from (0, 1), at rest in eval mode."""
    th.manual_seed(seed)
    model = CAIModel(7, 4, 3, hidden_sizes=(32, 32), activation=activation, target_scale=50.0)
    model.train()
    model(th.randn(256, 7) * 3 + 1, th.rand(256, 4) * 2 - 1)
    return model.eval()


def scorer_pair(model: CAIModel) -> tuple[CAIScorer, CAIScorer]:
    return CAIScorer(model, BOX, seed=0, compile_actions=True), CAIScorer(model, BOX, seed=0, n_threads=1)


def states_and_candidates(n_states: int, seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    obs = (rng.normal(size=(n_states, 7)) * 3 + 1).astype(np.float32)
    return obs, rng.uniform(-1, 1, size=(n_states, 32, 4)).astype(np.float32)


@needs_cxx
@pytest.mark.parametrize(("activation", "n_states"), [("tanh", 1), ("tanh", 3), ("relu", 2)])
def test_compiled_contributions_equal_the_eager_ones(activation: str, n_states: int) -> None:
    compiled, eager = scorer_pair(small_model(activation))
    obs, candidates = states_and_candidates(n_states)
    got = compiled.action_scores(obs, candidates)
    want = eager.action_scores(obs, candidates)
    assert compiled._compiled is not None and compiled._compiled._compiled is not None  # the graph ran
    assert got.dtype == np.float64 and got.shape == (n_states, 32)
    assert np.ptp(want) > 1e-2  # contributions that differ between candidates, so the comparison means something
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-6)
    assert np.array_equal(got.argmax(1), want.argmax(1))


@needs_cxx
def test_new_weights_are_inputs_of_the_graph_not_constants() -> None:
    # A model round changes the weights in place and the input BatchNorm's running statistics: the compiled
    # decision follows both without compiling again.
    model = small_model()
    compiled, eager = scorer_pair(model)
    obs, candidates = states_and_candidates(1)
    before = compiled.action_scores(obs, candidates)
    counters.clear()
    with th.no_grad():
        for parameter in model.parameters():
            parameter.mul_(1.5)
    model.train()
    model(th.randn(256, 7) * 5 - 2, th.rand(256, 4) * 2 - 1)  # new running statistics
    model.eval()
    after = compiled.action_scores(obs, candidates)
    assert counters["stats"]["unique_graphs"] == 0  # nothing was compiled again
    assert np.abs(after - before).max() > 1e-2
    np.testing.assert_allclose(after, eager.action_scores(obs, candidates), rtol=1e-4, atol=1e-6)


def test_larger_batches_than_a_chunk_run_eagerly() -> None:
    model = small_model()
    compiled = CAIScorer(model, BOX, seed=0, compile_actions=True, chunk_size=2)
    obs, candidates = states_and_candidates(3)
    got = compiled.action_scores(obs, candidates)
    assert compiled._compiled is not None and compiled._compiled._compiled is None  # never compiled
    np.testing.assert_allclose(got, scorer_pair(model)[1].action_scores(obs, candidates), rtol=1e-6, atol=1e-7)


@needs_cxx
def test_an_invalid_output_raises_the_eager_error() -> None:
    model = small_model()
    compiled, _ = scorer_pair(model)
    obs, candidates = states_and_candidates(1)
    compiled.action_scores(obs, candidates)
    with th.no_grad():
        model.mean_head.bias.fill_(float("nan"))
    with pytest.raises(ValueError, match="model returned a non-finite mean"):
        compiled.action_scores(obs, candidates)


def test_a_failing_compile_names_the_setting(monkeypatch: pytest.MonkeyPatch) -> None:
    def broken(*args: object, **kwargs: object) -> object:
        def run(*args: object, **kwargs: object) -> object:
            raise OSError("no C++ compiler found\nmore detail")

        return run

    monkeypatch.setattr(fast_module.th, "compile", broken)
    compiled, _ = scorer_pair(small_model())
    with pytest.raises(RuntimeError, match=r"OSError: no C\+\+ compiler found\); set cai.active_compile=false"):
        compiled.action_scores(*states_and_candidates(1))


@needs_cxx
def test_copies_drop_the_graph_and_compile_again_to_the_same_bits() -> None:
    # (A scorer's model, with its spectral norm, pickles only through state_dict; the compiled graph is never kept.)
    compiled, eager = scorer_pair(small_model())
    obs, candidates = states_and_candidates(1)
    compiled.action_scores(obs, candidates)
    assert compiled._compiled is not None
    assert compiled._compiled.__getstate__()["_compiled"] is None
    copied = copy.deepcopy(compiled)
    assert copied._compiled is not None and copied._compiled._compiled is None
    assert copied._compiled.batched is copied._batched  # the copy's graph will read the copy's weights
    again = copied.action_scores(obs, candidates)
    np.testing.assert_allclose(again, eager.action_scores(obs, candidates), rtol=1e-4, atol=1e-6)
    # Compiled anew (as after a resume), the graph gives the same bits: a run with the setting repeats itself.
    assert np.array_equal(again, compiled.action_scores(obs, candidates))


def test_the_setting_reaches_the_scorer_and_refuses_non_bools() -> None:
    config = make_config("cai-all", "OneDSlide-v0", {"cai": {"active_compile": True}})
    assert training_callback_kwargs(config)["scorer_kwargs"]["compile_actions"] is True
    assert training_callback_kwargs(make_config("cai-all", "OneDSlide-v0"))["scorer_kwargs"]["compile_actions"] is False
    with pytest.raises(TypeError, match="compile_actions must be a bool"):
        CAIScorer(small_model(), BOX, compile_actions="yes")  # type: ignore[arg-type]


@needs_cxx
def test_a_run_with_active_compile_takes_its_active_actions_from_the_graph(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    calls = []
    original = fast_module.CompiledActionScores.__call__

    def counted(self: fast_module.CompiledActionScores, obs: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, bool]:
        calls.append(obs.shape[0])
        return original(self, obs, actions)

    monkeypatch.setattr(fast_module.CompiledActionScores, "__call__", counted)
    overrides = parse_overrides([*TINY_RUN_OVERRIDES, "cai.active_compile=true", "episodes=30"])
    config = make_config("cai-all", "OneDSlide-v0", overrides)
    run_dir = training.train(config, log_dir=tmp_path / "first", verbose=0)
    # Active decisions from the first round (episode 10) on: ε = 0.3 of the remaining 20 episodes' steps.
    assert len(calls) > 50 and set(calls) == {1}
    # The same run again (its graph compiled anew) gives the same evaluations: the setting keeps runs repeatable.
    again = training.train(config, log_dir=tmp_path / "again", verbose=0)
    first_rows, again_rows = (
        np.loadtxt(d / "results.csv", delimiter=",", skiprows=1, ndmin=2)[:, :4] for d in (run_dir, again)
    )
    assert first_rows[:, 0].tolist() == [10, 20, 30] and np.array_equal(first_rows, again_rows)


@pytest.mark.skipif(not th.cuda.is_available(), reason="needs CUDA")
def test_compiled_contributions_on_cuda_equal_the_eager_ones() -> None:
    # On a GPU the decision is a handful of kernel launches instead of ~140: the same values up to rounding.
    model = small_model().cuda()
    compiled = CAIScorer(model, BOX, seed=0, compile_actions=True)
    eager = CAIScorer(model, BOX, seed=0)
    obs, candidates = states_and_candidates(2)
    got = compiled.action_scores(obs, candidates)
    assert compiled.device.type == "cuda" and compiled._compiled is not None and compiled._compiled._compiled is not None
    np.testing.assert_allclose(got, eager.action_scores(obs, candidates), rtol=1e-4, atol=1e-6)
