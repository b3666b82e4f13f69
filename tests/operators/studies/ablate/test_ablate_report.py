"""Table I from run results: mean ± std, the lowest marked, ranks beside the paper's, files written."""

from __future__ import annotations

import csv
import json
import math

import pytest

from operators.evaluate.report import table_json
from operators.messages import MapScore, MapScores
from operators.studies.ablate.cli import parse_seeds, parse_variant
from operators.studies.ablate.report import build_table, plot, table_text, write_csv, write_json
from operators.studies.ablate.runs import (
    COMBINATIONS,
    AblationResult,
    Run,
    Variant,
    combo_name,
    parse_combos,
    read_scores,
)
from runtime import dataflow


def result(combo: str, scene: str, seed: int, index: float, status: str = "ok", variant: str = "") -> AblationResult:
    return AblationResult(
        f"{scene} s{seed} {combo}",
        scene,
        seed,
        combo,
        variant,
        status,
        f"/runs/{scene}{seed}{combo}",
        index=index if status == "ok" else math.nan,
        baseline=0.5 + 0.01 * seed,
        error="" if status == "ok" else "exit code 1",
    )


def test_combinations_parse_in_any_case_and_order():
    assert [combo_name(c) for c in parse_combos("all")] == list(
        ["SfM+PfH+HO3", "SfM+PfH", "SfM+HO3", "PfH+HO3", "SfM", "PfH", "HO3"]
    )
    assert parse_combos("ho3+SFM, pfh") == [("sfm", "ho3"), ("pfh",)]
    with pytest.raises(ValueError, match="modules are SfM, PfH, HO3"):
        parse_combos("SfM+lidar")
    assert parse_seeds("3") == [0, 1, 2] and parse_seeds("0,4,7") == [0, 4, 7]
    with pytest.raises(ValueError):
        parse_seeds("many")


def test_variants_parse_the_override_flags():
    v = parse_variant('yolox=--set detect.params.backend=onnx --set "detect.params.model=a b.onnx" --swap x=m:C')
    assert v.label == "yolox"
    assert v.overrides.set == ["detect.params.backend=onnx", "detect.params.model=a b.onnx"]
    assert v.overrides.swap == ["x=m:C"]
    for bad in ("--set a.params.b=1", "x=--frobnicate 3"):
        with pytest.raises(ValueError):
            parse_variant(bad)


def test_run_folders_are_keyed_by_everything_that_changes_the_result():
    plain = dataflow.Overrides()
    a = Run("I", 0, ("sfm", "pfh"))
    assert a.folder(plain) == "I-s0-sfm-pfh"
    folders = {
        a.folder(plain),
        Run("I", 1, ("sfm", "pfh")).folder(plain),
        Run("L", 0, ("sfm", "pfh")).folder(plain),
        Run("I", 0, ("sfm",)).folder(plain),
        a.folder(dataflow.Overrides(set=["pfh.params.fps=25"])),
        Run("I", 0, ("sfm", "pfh"), Variant("hog", dataflow.Overrides(set=["d.params.b=hog"]))).folder(plain),
    }
    assert len(folders) == 6
    assert a.folder(dataflow.Overrides(set=["pfh.params.fps=25"])) == a.folder(
        dataflow.Overrides(set=["pfh.params.fps=25"])
    )


def test_table_mean_std_lowest_and_ranks():
    results = [
        result("SfM+PfH+HO3", "I", 0, 0.10),
        result("SfM+PfH+HO3", "I", 1, 0.20),
        result("SfM", "I", 0, 0.30),
        result("SfM", "I", 1, 0.30),
        result("PfH", "I", 0, 0.30),
        result("PfH", "I", 1, 0.30),
        result("SfM+PfH+HO3", "L", 0, 0.40),
        result("SfM+PfH+HO3", "L", 1, 0.0, status="failed"),
        result("SfM", "L", 0, 0.05),
        result("SfM", "L", 1, 0.07),
        result("PfH", "L", 0, 0.5),
        result("PfH", "L", 1, 0.5),
    ]
    t = build_table(results, ["I", "L"], ["SfM+PfH+HO3", "SfM", "PfH"], [""], [0, 1])
    full = t.cell(("SfM+PfH+HO3", ""), "I")
    assert full.mean == pytest.approx(0.15) and full.std == pytest.approx(0.0707107, rel=1e-5) and full.n == 2
    assert t.cell(("SfM+PfH+HO3", ""), "L").n == 1  # the failed seed is left out, not counted as 0
    assert t.best("I") == [("SfM+PfH+HO3", "")] and t.best("L") == [("SfM", "")]
    assert t.ranks("I", "") == [["SfM+PfH+HO3"], ["SfM", "PfH"]]  # tied means grouped
    assert t.baseline["I"].values == [0.5, 0.51]
    assert len(t.failed) == 1
    text = table_text(t, paper=True)
    row = next(line for line in text.splitlines() if line.startswith("SfM+PfH+HO3"))
    assert "0.150 ± 0.071 *" in row and "2.35" in row and "18.68" in row
    assert "ours : SfM+PfH+HO3 < SfM = PfH" in text
    assert "paper: SfM+PfH+HO3 < SfM < PfH" in text  # 2.35 < 3.62 < 12.03
    assert "paper: PfH < SfM+PfH+HO3 < SfM   tau -1.00" in text  # L: ours is the paper's reversed
    assert "failed: L s1 SfM+PfH+HO3 (exit code 1)" in text


def test_files(tmp_path):
    results = [result(combo_name(c), s, 0, 0.1 * (i + 1)) for i, c in enumerate(COMBINATIONS) for s in "ILT"]
    t = build_table(results, ["I", "L", "T"], [combo_name(c) for c in COMBINATIONS], [""], [0])
    write_csv(t, tmp_path / "t.csv")
    write_json(t, results, tmp_path / "t.json", {"dataflow": "x.yaml"})
    plot(t, tmp_path / "t.png")
    rows = list(csv.DictReader(open(tmp_path / "t.csv", encoding="utf-8")))
    assert len(rows) == 7 * 3 + 3 and rows[0]["modules"] == "SfM+PfH+HO3" and rows[0]["paper"] == "2.35"
    data = json.loads((tmp_path / "t.json").read_text())
    assert data["ranks"]["-"]["I"][0] == ["SfM+PfH+HO3"] and len(data["runs"]) == 21
    assert [c["lowest"] for c in data["cells"] if c["scene"] == "I"] == [True] + [False] * 6
    assert (tmp_path / "t.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_all_tied_has_no_rank_correlation():
    results = [result(c, "I", 0, 0.725) for c in ("SfM", "PfH", "SfM+PfH+HO3")]
    t = build_table(results, ["I"], ["SfM", "PfH", "SfM+PfH+HO3"], [""], [0])
    assert t.best("I") == [("SfM", ""), ("PfH", ""), ("SfM+PfH+HO3", "")]
    text = table_text(t, paper=True)
    assert "ours : SfM = PfH = SfM+PfH+HO3" in text and "tau n/a (ours all tied" in text


def test_a_scorer_that_could_not_score_is_a_failed_run_with_its_reason_and_slams_alignment():
    """The scorer writes NaN numbers as null; reading them failed with ``float(None)`` and took the
    whole table down. A run whose SLAM broke fails with the scorer's reason and the alignment's residual."""
    failed = MapScores(
        truth="I",
        unknown="untraversable",
        penalty="start",
        radius=0.3,
        users=100,
        seed=5,
        error="no two connected free C-space cells",
        alignment="aligned by the trajectory: 40 poses, yaw +1.00 deg, shift (+0.1, +0.2) m, residual 2.900 m",
    )
    scores = json.loads(table_json(failed))
    assert scores["baseline"] is None
    run = result("sfm", "I", 5, math.nan, status="failed")
    read_scores(run, scores)
    assert run.status == "failed" and math.isnan(run.baseline)
    assert "could not score: no two connected" in run.error and "residual 2.900 m" in run.error
    table = build_table([run, result("sfm", "I", 0, 0.3)], ["I"], ["sfm"], [""], [0, 5])
    assert table.failed == [run] and "residual 2.900 m" in table_text(table)


def _scores(**fields) -> dict:
    base = {"truth": "I", "unknown": "untraversable", "penalty": "start", "radius": 0.5, "users": 100, "seed": 5}
    return json.loads(table_json(MapScores(**{**base, **fields})))


def test_a_run_whose_slam_broke_is_listed_as_such_apart_from_the_means_and_never_crashes_the_table():
    """Seeds 5 and 6 of MonoSlam's SfM-only runs crashed the table (``float(None)``); a broken SLAM
    is now its own outcome, with the scorer's reason, scored or not, and counted in its cell."""
    unscored = result("SfM", "I", 5, math.nan, status="failed")
    read_scores(unscored, _scores(slam="too few keyframes: 4 matched a true pose", error="not scored: ..."))
    assert unscored.status == "slam_broke" and unscored.error == "too few keyframes: 4 matched a true pose"
    assert math.isnan(unscored.index) and math.isnan(unscored.baseline)
    scored = result("SfM", "I", 6, math.nan, status="failed")
    fused = MapScore("fused", 1.9, 80, 100, 1.2, 0.4, collisions=7)
    read_scores(scored, _scores(slam="trajectory residual 2.90 m", scores=[fused], baseline=1.8))
    assert scored.status == "slam_broke" and scored.index == 1.9 and scored.collisions == 7
    held = result("SfM", "I", 0, math.nan, status="failed")
    read_scores(held, _scores(scores=[MapScore("fused", 0.3, 10, 100, 1.1, 0.2, collisions=2)], baseline=1.0))
    assert held.status == "ok" and (held.index, held.failures, held.collisions, held.users) == (0.3, 10, 2, 100)

    table = build_table([unscored, scored, held], ["I"], ["SfM"], [""], [0, 5, 6])
    cell = table.cell(("SfM", ""), "I")
    assert cell.values == [0.3] and cell.broken == 2 and table.failed == [] and len(table.broken) == 2
    text = table_text(table)
    assert "0.300 (2 broke) *" in text
    assert "SLAM broke: I s5 SfM (too few keyframes: 4 matched a true pose)" in text
    alone = build_table([unscored], ["I"], ["SfM"], [""], [5])
    assert "SLAM broke" in next(line for line in table_text(alone).splitlines() if line.startswith("SfM"))


def test_collisions_beside_the_index_and_the_ratio_to_the_oracle_reference(tmp_path):
    def run(variant: str, seed: int, index: float, hit: int) -> AblationResult:
        r = result("SfM+PfH+HO3", "I", seed, index, variant=variant)
        r.collisions, r.users = hit, 100
        return r

    results = [run("real", 0, 1.2, 3), run("real", 1, 0.9, 5), run("oracle", 0, 1.0, 0), run("oracle", 1, 1.0, 1)]
    results.append(run("oracle", 2, 0.8, 0))  # a seed the real pipeline lacks does not enter the ratio
    t = build_table(results, ["I"], ["SfM+PfH+HO3"], ["real", "oracle"], [0, 1, 2], reference="oracle")
    assert t.ratios(("SfM+PfH+HO3", "real"), "I") == pytest.approx({0: 1.2, 1: 0.9})
    assert t.ratio(("SfM+PfH+HO3", "real"), "I") == pytest.approx(1.05)
    assert t.cell(("SfM+PfH+HO3", "real"), "I").hit == 4.0
    lines = table_text(t).splitlines()
    assert "of the 100 conservative map users, those who drive into furniture" in lines[1]
    assert lines[3].split() == ["modules", "I", "hit", "x", "oracle"]
    assert lines[4].split() == ["SfM+PfH+HO3", "[real]", "1.050", "±", "0.212", "4.0", "1.05"]
    assert lines[5].split() == ["SfM+PfH+HO3", "[oracle]", "0.933", "±", "0.115", "*", "0.3"]
    write_csv(t, tmp_path / "t.csv")
    write_json(t, results, tmp_path / "t.json", {})
    rows = list(csv.DictReader(open(tmp_path / "t.csv", encoding="utf-8")))
    assert (rows[0]["hit"], rows[0]["ratio"], rows[1]["ratio"]) == ("4.00", "1.0500", "")
    cells = json.loads((tmp_path / "t.json").read_text())["cells"]
    assert cells[0]["collisions"] == [3, 5] and cells[0]["ratios"] == {"0": 1.2, "1": 0.9}


def test_a_variant_may_run_another_graph_file(tmp_path):
    graph = tmp_path / "oracle.yaml"
    graph.write_text("name: x\n")
    v = parse_variant(f"oracle={graph} --set detect.params.backend=oracle --link detect.truth=camera/truth")
    assert v.graph == str(graph) and v.path("dataflow.yaml") == graph
    assert v.overrides.set == ["detect.params.backend=oracle"] and v.overrides.link == ["detect.truth=camera/truth"]
    assert parse_variant("real=").path("dataflow.yaml").name == "dataflow.yaml"
    plain = dataflow.Overrides()
    assert Run("I", 0, ("sfm",), v).folder(plain) != Run("I", 0, ("sfm",), Variant("oracle", v.overrides)).folder(plain)
    with pytest.raises(ValueError, match="no such dataflow file: none.yaml"):
        parse_variant("oracle=none.yaml --set a.params.b=1")
