"""``trailflow ablate`` end to end: real graph runs in parallel, a failing run, reuse, refusals."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from operators.studies.ablate.cli import main
from operators.studies.ablate.runs import find_targets
from runtime import dataflow
from runtime.problems import DataflowError

REPO = Path(__file__).resolve().parents[4]
DATAFLOW = REPO / "dataflow-oracle.yaml"  # 3 s scenes: no MonoSlam map yet
SHORT = ["--set", "camera.params.duration_s=3", "--set", "evaluate.params.users=10"]


def test_targets_come_from_the_operator_classes():
    t = find_targets(DATAFLOW, dataflow.Overrides())
    assert t.scene == ["camera", "slam"] and t.seeded == ["camera", "slam"]
    assert t.scorer == "evaluate" and set(t.out_dir) == {"fusion", "evaluate"}
    with pytest.raises(DataflowError, match="no param 'nope'"):
        find_targets(DATAFLOW, dataflow.Overrides(set=["pfh.params.nope=1"]))


@pytest.mark.slow
def test_study_runs_in_parallel_reports_a_failure_and_reuses_finished_runs(tmp_path, capsys):
    out = tmp_path / "study"
    # the `broken` variant passes validation but its camera refuses to start: its runs fail, the rest go on
    args = [
        str(DATAFLOW),
        "--scenes",
        "I",
        "--combos",
        "SfM+PfH+HO3,SfM",
        "--jobs",
        "2",
        "--out",
        str(out),
        "--compare-paper",
        "--variant",
        "ok=",
        "--variant",
        "broken=--set camera.params.start_frame=100000",
        *SHORT,
    ]
    assert main(args) == 1  # some runs failed
    text = capsys.readouterr().out
    assert "I s0 SfM+PfH+HO3 [broken]: FAILED" in text and "start_frame 100000 is past the scene" in text
    data = json.loads((out / "table.json").read_text())
    ok = {c["modules"]: c for c in data["cells"] if c["variant"] == "ok"}
    assert ok["SfM+PfH+HO3"]["n"] == 1 and ok["SfM"]["n"] == 1
    assert all(c["n"] == 0 for c in data["cells"] if c["variant"] == "broken")
    runs = {r["run"]: r for r in data["runs"]}
    full = runs["I s0 SfM+PfH+HO3 [ok]"]
    assert full["status"] == "ok" and full["maps"]["fused"] == full["index"] >= 0
    folder = Path(full["folder"])
    assert (folder / "fusion" / "fused.yaml").is_file() and (folder / "evaluate" / "scores.json").is_file()
    assert "camera.params.scene=I" in " ".join(json.loads((folder / "command.json").read_text()))
    assert "rank order" in text and (out / "table.csv").is_file() and (out / "table.png").is_file()
    row = next(line for line in text.splitlines() if line.startswith("SfM+PfH+HO3 [ok]"))
    assert "2.35" in row  # the paper's value beside ours

    # rerun: the finished runs are reused, the failed ones tried again
    assert main(args) == 1
    text = capsys.readouterr().out
    assert text.count("already done") == 2 and "2 run(s) to do" in text
    assert json.loads((out / "table.json").read_text())["cells"] == data["cells"]


def test_refusals(tmp_path, capsys):
    assert main([str(tmp_path / "none.yaml")]) == 2
    assert "no such dataflow file" in capsys.readouterr().err
    assert main([str(DATAFLOW), "--disable", "sfm"]) == 2
    assert "choose mappers with --combos" in capsys.readouterr().err
    assert main([str(DATAFLOW), "--combos", "SfM+radar"]) == 2
    assert "modules are SfM, PfH, HO3" in capsys.readouterr().err
    assert main([str(DATAFLOW), "--set", "pfh.params.person_height=tall"]) == 2
    assert "nothing was started" in capsys.readouterr().err
