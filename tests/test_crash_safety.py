"""Checkpoints survive a kill at any instant: a set is complete or not there, a resume verifies it and refuses a
partial, mixed or corrupt one naming the part, and a part the run's configuration needs is never replaced by a default.

The fault-injection test kills ``python -m sb3_cai train`` (SIGKILL) during checkpoint writes through the test hook
of :mod:`sb3_cai.checkpoints` and compares each resume with the uninterrupted run (``benchmarks/kill_resume.py``, which
runs the same at every step and at random times).
"""

import hashlib
import json
import shutil
from pathlib import Path
from typing import Any

import cai_envs  # noqa: F401  (registers OneDSlide-v0)
import pytest
import yaml
from helpers import TINY_RUN_OVERRIDES, load_benchmark, rewrite_part

from sb3_cai import checkpoints, training
from sb3_cai.checkpoints import (
    CAI_MODEL_FILE,
    MANIFEST_FILE,
    MODEL_FILE,
    NEXT_SUFFIX,
    PREV_SUFFIX,
    RANDOM_STATE_FILE,
    REPLAY_BUFFER_FILE,
    STATE_FILE,
    VEC_NORMALIZE_FILE,
)
from sb3_cai.config import RunError, parse_overrides
from sb3_cai.presets import make_config

PARTS = [MODEL_FILE, VEC_NORMALIZE_FILE, CAI_MODEL_FILE, REPLAY_BUFFER_FILE, RANDOM_STATE_FILE, STATE_FILE]


def _config(episodes: int) -> dict[str, Any]:
    overrides = [*TINY_RUN_OVERRIDES, "torch_threads=1", "checkpoint.every_episodes=5"]
    config = make_config("cai-all", "OneDSlide-v0", parse_overrides(overrides))
    config["episodes"], config["progress_bar"] = episodes, False
    return config


@pytest.fixture(scope="module")
def two_checkpoints(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A tiny cai-all run trained to 5 episodes and resumed to 10: the run (its checkpoint is of episode 10) and a copy
    of its checkpoint of episode 5."""
    log_dir = tmp_path_factory.mktemp("runs")
    run_dir = training.train(_config(5), log_dir=log_dir, verbose=0)
    earlier = log_dir / "checkpoint_of_episode_5"
    shutil.copytree(run_dir / "checkpoint", earlier)
    training.resume(run_dir, episodes=10, progress_bar=False, verbose=0)
    return run_dir, earlier


@pytest.fixture()
def run_dir(two_checkpoints: tuple[Path, Path], tmp_path: Path) -> Path:
    """A private copy of the run (tests damage it)."""
    target = tmp_path / "run"
    shutil.copytree(two_checkpoints[0], target)
    return target


def _resume(run_dir: Path) -> None:
    training.resume(run_dir, episodes=15, progress_bar=False, verbose=0)


def test_the_manifest_names_every_part_with_its_size_checksum_and_episode(two_checkpoints: tuple[Path, Path]) -> None:
    run_dir, earlier = two_checkpoints
    folder = run_dir / "checkpoint"
    manifest = json.loads((folder / MANIFEST_FILE).read_text())
    assert manifest["format"] == checkpoints.MANIFEST_FORMAT and manifest["episode"] == 10
    assert json.loads((folder / STATE_FILE).read_text())["episodes_done"] == 10
    assert set(manifest["parts"]) == set(PARTS) == {path.name for path in folder.iterdir()} - {MANIFEST_FILE}
    for name, entry in manifest["parts"].items():
        content = (folder / name).read_bytes()
        assert entry == {"bytes": len(content), "sha256": hashlib.sha256(content).hexdigest()}, name
    assert json.loads((earlier / MANIFEST_FILE).read_text())["episode"] == 5
    # The previous checkpoint is gone once the new one is in place; no folder of an unfinished save is left.
    assert sorted(path.name for path in run_dir.iterdir() if path.name.startswith("checkpoint")) == ["checkpoint"]


@pytest.mark.parametrize("name", PARTS)
def test_a_part_of_the_previous_checkpoint_is_refused(name: str, run_dir: Path, two_checkpoints: tuple[Path, Path]) -> None:
    """The issue's kill: the buffer (or any part) of episode 5 with the rest of episode 10 must not resume."""
    shutil.copyfile(two_checkpoints[1] / name, run_dir / "checkpoint" / name)
    with pytest.raises(RunError, match=rf"{name}' (has \d+ bytes|does not match its checksum)"):
        _resume(run_dir)


@pytest.mark.parametrize("name", PARTS)
def test_a_missing_or_half_written_part_is_refused(name: str, run_dir: Path) -> None:
    path = run_dir / "checkpoint" / name
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(RunError, match=rf"{name}' has \d+ bytes, manifest\.json says \d+"):
        _resume(run_dir)
    path.unlink()
    with pytest.raises(RunError, match=rf"{name}' is missing"):
        _resume(run_dir)


@pytest.mark.parametrize(
    ("name", "reason"),
    [
        (REPLAY_BUFFER_FILE, "checkpoint.save_buffer: true"),
        (VEC_NORMALIZE_FILE, "agent.norm_obs: true"),
        (CAI_MODEL_FILE, "the run's CAI model"),
        (RANDOM_STATE_FILE, "every checkpoint"),
        (MODEL_FILE, "every checkpoint"),
        (STATE_FILE, "every checkpoint"),
    ],
)
def test_a_part_the_configuration_needs_is_never_replaced_by_a_default(name: str, reason: str, run_dir: Path) -> None:
    """Even in a consistent set (the part and its manifest entry gone), a part the run needs is an error."""
    rewrite_part(run_dir / "checkpoint", name, None)
    with pytest.raises(RunError, match=rf"has no {name}, which {reason}.* requires"):
        _resume(run_dir)


def test_without_save_buffer_the_buffer_is_not_needed(run_dir: Path) -> None:
    rewrite_part(run_dir / "checkpoint", REPLAY_BUFFER_FILE, None)
    config = yaml.safe_load((run_dir / "config.yaml").read_text())
    config["checkpoint"]["save_buffer"] = False  # a setting a resume may change
    (run_dir / "config.yaml").write_text(yaml.safe_dump(config))
    _resume(run_dir)
    manifest = json.loads((run_dir / "checkpoint" / MANIFEST_FILE).read_text())
    assert manifest["episode"] == 15 and REPLAY_BUFFER_FILE not in manifest["parts"]


def test_an_incomplete_or_corrupt_manifest_is_refused(run_dir: Path) -> None:
    manifest = run_dir / "checkpoint" / MANIFEST_FILE
    manifest.write_text('{"format": 1, "episode": 10, "parts": {"model.zip": {"bytes": 3}}}')
    with pytest.raises(RunError, match=r"Corrupt checkpoint manifest .*bad entry for part 'model\.zip'"):
        _resume(run_dir)
    manifest.write_text('{"format": 1, "episode": 10, "par')  # half written
    with pytest.raises(RunError, match=r"Corrupt checkpoint manifest"):
        _resume(run_dir)
    manifest.unlink()
    with pytest.raises(RunError, match=r"is incomplete .* no manifest\.json"):
        _resume(run_dir)


def test_a_state_of_another_episode_or_that_does_not_parse_is_refused(run_dir: Path) -> None:
    folder = run_dir / "checkpoint"
    state = json.loads((folder / STATE_FILE).read_text())
    rewrite_part(folder, STATE_FILE, json.dumps({**state, "episodes_done": 5}).encode())
    with pytest.raises(RunError, match=r"state\.json' is of episode 5, its manifest\.json of episode 10"):
        _resume(run_dir)
    rewrite_part(folder, STATE_FILE, b'{"num_timesteps": 3}')
    with pytest.raises(RunError, match=r"Corrupt checkpoint state .*state\.json"):
        _resume(run_dir)


def test_a_save_killed_between_its_renames_is_finished(run_dir: Path, two_checkpoints: tuple[Path, Path]) -> None:
    """Killed after ``checkpoint/`` was moved aside: the complete new set in ``checkpoint.next/`` becomes current."""
    current = run_dir / "checkpoint"
    current.rename(run_dir / f"checkpoint{NEXT_SUFFIX}")  # the new set (episode 10), complete
    shutil.copytree(two_checkpoints[1], run_dir / f"checkpoint{PREV_SUFFIX}")  # the old one (episode 5), moved aside
    opened = checkpoints.open_checkpoint(current, checkpoints.required_parts(_config(15)))
    assert opened.episode == 10 and opened.folder == current
    assert sorted(path.name for path in run_dir.iterdir() if path.name.startswith("checkpoint")) == ["checkpoint"]


def test_an_unfinished_save_is_dropped(run_dir: Path, two_checkpoints: tuple[Path, Path]) -> None:
    """Killed before its manifest: the new set is incomplete, the current checkpoint stays current."""
    fresh = run_dir / f"checkpoint{NEXT_SUFFIX}"
    shutil.copytree(two_checkpoints[1], fresh)
    (fresh / MANIFEST_FILE).unlink()
    opened = checkpoints.open_checkpoint(run_dir / "checkpoint", checkpoints.required_parts(_config(15)))
    assert opened.episode == 10 and not fresh.exists()
    # A first save killed so: no checkpoint at all.
    shutil.rmtree(run_dir / "checkpoint")
    shutil.copytree(two_checkpoints[1], fresh)
    (fresh / MANIFEST_FILE).unlink()
    with pytest.raises(RunError, match="has no checkpoint to resume from"):
        _resume(run_dir)


def test_kills_during_checkpoint_writes_resume_exactly_or_refuse_clearly(tmp_path: Path) -> None:
    """SIGKILL a 10-episode run (checkpoints at 5 and 10) while its last checkpoint's replay buffer is half written
    (the issue's case: the buffer of one checkpoint with the weights of the next; the resume must start from episode 5),
    between that checkpoint's two renames (it is complete: nothing left to train), and during the first checkpoint
    (nothing to resume: refused). Every resume equals the uninterrupted run bit for bit."""
    bench = load_benchmark("kill_resume")
    reference = bench.reference_run(tmp_path, episodes=10, in_process=True)
    names = reference["steps"]
    assert names.count(f"{MANIFEST_FILE} written") == 2 and names.count("current checkpoint moved aside") == 1
    kills = {
        bench._nth(names, f"{REPLAY_BUFFER_FILE} half written", 2): ("exact", "resumed"),
        bench._nth(names, "current checkpoint moved aside", 1): ("exact", "complete before the kill"),
        bench._nth(names, f"{CAI_MODEL_FILE} half written", 1): ("refused", "has no checkpoint to resume from"),
    }
    for step, (outcome, detail) in kills.items():
        result = bench.trial(tmp_path / f"kill_{step}", reference, step=step, in_process_resume=True)
        assert result["outcome"] == outcome and detail in result["detail"], result


def test_same_compares_bit_for_bit() -> None:
    """The benchmark's comparison sees a difference in the last bit, a dtype and NaN positions."""
    import numpy as np
    import torch as th

    bench = load_benchmark("kill_resume")
    a = {"x": th.tensor([1.0, 2.0]), "y": np.array([np.nan, 1.0], dtype=np.float32), "z": [1, {"w": 0.5}]}
    assert bench.same(a, {"x": th.tensor([1.0, 2.0]), "y": np.array([np.nan, 1.0], dtype=np.float32), "z": [1, {"w": 0.5}]})
    assert not bench.same(a, {**a, "x": th.tensor([1.0, float(np.nextafter(np.float32(2.0), np.float32(3.0)))])})
    assert not bench.same(a, {**a, "y": np.array([np.nan, 1.0], dtype=np.float64)})
    assert not bench.same(a, {**a, "y": np.array([1.0, np.nan], dtype=np.float32)})
    assert not bench.same(a, {**a, "z": [1, {"w": 0.5000001}]})
