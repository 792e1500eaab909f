"""benchmarks/combine_success.py: merging success CSVs of several studies, the per-run table, conflicts."""

from pathlib import Path

import pytest
from helpers import load_benchmark

combine = load_benchmark("combine_success")


def write_csv(path: Path, rows: list[tuple[str, int, int, float]]) -> Path:
    path.write_text("preset,seed,episode,success\n" + "".join(f"{p},{s},{e},{v}\n" for p, s, e, v in rows))
    return path


def test_merges_studies_and_reports_each_run(tmp_path: Path) -> None:
    first = write_csv(
        tmp_path / "a.csv", [("her", 0, 100, 0.1), ("her", 0, 200, 0.3), ("cai", 0, 100, 0.2), ("cai", 0, 200, 0.6)]
    )
    second = write_csv(
        tmp_path / "b.csv", [("her", 1, 100, 0.0), ("her", 1, 200, 0.1), ("her", 1, 300, 0.55), ("her", 0, 200, 0.3)]
    )
    out = tmp_path / "out"
    assert (
        combine.main([str(first), str(second), "--name", "Env", "--out", str(out), "--every", "100", "--window", "100", "200"])
        == 0
    )
    rows = (out / "Env_success.csv").read_text().splitlines()
    assert rows[0] == "preset,seed,episode,success" and len(rows) == 1 + 7  # the repeated (her, 0, 200) row once
    table = (out / "Env_runs.md").read_text().splitlines()
    her1 = next(line for line in table if line.startswith("| her | 1 |"))
    # trained to 300; success at 100 / 200 / 300; mean over 100-200 = 0.05; best 0.55; first >= 20 % and >= 50 % at 300
    assert her1 == "| her | 1 | 300 | 0.00 / 0.10 / 0.55 | 0.050 | 0.55 | 300 / 300 |"
    cai0 = next(line for line in table if line.startswith("| cai | 0 |"))
    assert cai0.endswith("| 200 | 0.20 / 0.60 / – | 0.400 | 0.60 | 100 / 200 |")
    assert (out / "Env_success.png").stat().st_size > 10_000


def test_conflicting_rows_and_bad_files_are_errors(tmp_path: Path) -> None:
    first = write_csv(tmp_path / "a.csv", [("her", 0, 100, 0.1)])
    other = write_csv(tmp_path / "b.csv", [("her", 0, 100, 0.2)])
    with pytest.raises(SystemExit, match=r"0\.2 here but 0\.1"):
        combine.read_curves([first, other])
    bad = tmp_path / "c.csv"
    bad.write_text("preset,seed,step\nher,0,1\n")
    with pytest.raises(SystemExit, match="expected the columns"):
        combine.read_curves([bad])
    with pytest.raises(SystemExit, match="not in"):
        combine.read_curves([write_csv(tmp_path / "d.csv", [("her", 0, 100, 1.5)])])


def test_relabel_separates_arms_of_the_same_name(tmp_path: Path) -> None:
    first = write_csv(tmp_path / "a.csv", [("her", 0, 100, 0.1)])
    other = write_csv(tmp_path / "b.csv", [("her", 0, 100, 0.2)])
    curves = combine.read_curves([first, other], {(str(other), "her"): "her-paper"})
    assert curves == {"her": {0: {100: 0.1}}, "her-paper": {0: {100: 0.2}}}
    with pytest.raises(SystemExit, match="not among the inputs"):
        combine.read_curves([first], {(str(other), "her"): "x"})
