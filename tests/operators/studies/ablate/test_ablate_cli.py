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
def test_study_runs_in_parallel_beside_an_oracle_reports_broken_slam_and_failures_and_reuses_runs(tmp_path, capsys):
    out = tmp_path / "study"
    # `oracle` runs a graph file (here the study's own again) with overrides; `mono` runs the default
    # graph (MonoSlam) for 1 s, too short for 10 keyframes: its SLAM broke; `broken` passes validation but its camera
    # refuses to start: it fails, the rest go on
    args = [
        str(DATAFLOW),
        "--scenes",
        "I",
        "--combos",
        "SfM+PfH+HO3",
        "--jobs",
        "2",
        "--out",
        str(out),
        "--compare-paper",
        "--variant",
        "real=",
        "--variant",
        f"oracle={DATAFLOW} --set detect.params.backend=oracle --link detect.truth=camera/truth",
        "--variant",
        f"mono={REPO / 'dataflow.yaml'} --set camera.params.duration_s=1",
        "--variant",
        "broken=--set camera.params.start_frame=100000",
        *SHORT,
    ]
    assert main(args) == 1  # a run failed
    text = capsys.readouterr().out
    assert "I s0 SfM+PfH+HO3 [broken]: FAILED" in text and "start_frame 100000 is past the scene" in text
    assert "I s0 SfM+PfH+HO3 [mono]: SLAM broke, too few keyframes" in text
    data = json.loads((out / "table.json").read_text())
    cells = {c["variant"]: c for c in data["cells"]}
    assert cells["real"]["n"] == cells["oracle"]["n"] == 1 and cells["broken"]["n"] == 0
    assert cells["mono"]["n"] == 0 and cells["mono"]["slam_broke"] == 1
    assert data["reference"] == "oracle" and cells["real"]["ratio"] == pytest.approx(
        cells["real"]["mean"] / cells["oracle"]["mean"]
    )
    runs = {r["run"]: r for r in data["runs"]}
    full = runs["I s0 SfM+PfH+HO3 [real]"]
    assert full["status"] == "ok" and full["maps"]["fused"] == full["index"] >= 0 and full["users"] == 10
    folder = Path(full["folder"])
    assert (folder / "fusion" / "fused.yaml").is_file() and (folder / "evaluate" / "scores.json").is_file()
    assert "camera.params.scene=I" in " ".join(json.loads((folder / "command.json").read_text()))
    oracle = " ".join(json.loads((Path(runs["I s0 SfM+PfH+HO3 [oracle]"]["folder"]) / "command.json").read_text()))
    assert "detect.params.backend=oracle" in oracle and "--link detect.truth=camera/truth" in oracle
    mono = " ".join(json.loads((Path(runs["I s0 SfM+PfH+HO3 [mono]"]["folder"]) / "command.json").read_text()))
    assert str(REPO / "dataflow.yaml") in mono
    lines = text.splitlines()
    assert next(line for line in lines if line.startswith("modules")).split()[:5] == [
        "modules",
        "I",
        "hit",
        "x",
        "oracle",
    ]
    row = next(line for line in lines if line.startswith("SfM+PfH+HO3 [real]"))
    assert f"{cells['real']['ratio']:.2f}" in row and "2.35" in row  # the ratio to the oracle, the paper's value
    assert "SLAM broke" in next(line for line in lines if line.startswith("SfM+PfH+HO3 [mono]"))
    assert "rank order" in text and (out / "table.csv").is_file() and (out / "table.png").is_file()

    # rerun without the failing variant: every run is reused (a broken SLAM is a finished run), none runs
    assert main(args[: args.index("broken=--set camera.params.start_frame=100000") - 1] + SHORT) == 0
    text = capsys.readouterr().out
    assert text.count("already done") == 2 and "run(s) to do" not in text and "[mono]: SLAM broke" in text
    again = json.loads((out / "table.json").read_text())["cells"]
    assert again == [c for c in data["cells"] if c["variant"] != "broken"]


def test_refusals(tmp_path, capsys):
    assert main([str(tmp_path / "none.yaml")]) == 2
    assert "no such dataflow file" in capsys.readouterr().err
    assert main([str(DATAFLOW), "--disable", "sfm"]) == 2
    assert "choose mappers with --combos" in capsys.readouterr().err
    assert main([str(DATAFLOW), "--combos", "SfM+radar"]) == 2
    assert "modules are SfM, PfH, HO3" in capsys.readouterr().err
    assert main([str(DATAFLOW), "--set", "pfh.params.person_height=tall"]) == 2
    assert "nothing was started" in capsys.readouterr().err
    assert main([str(DATAFLOW), "--variant", "real=", "--reference", "oracle"]) == 2
    assert "--reference oracle: no variant of that label (real)" in capsys.readouterr().err
