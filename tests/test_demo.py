"""The default graph, really run (launcher, one process per operator, Zenoh), on a shortened scene:
MonoSlam and the learned detector, the maps scored in the truth's frame after aligning SLAM's
keyframes to the camera's true poses.

While it runs, a plain ROS 2 client (zenoh-python and rosbags, no trailflow import) finds the
fused map on its rmw_zenoh key, as Nav2 would.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from operators.evaluate import MapQuality
from operators.mapping.gridmap import load_map_server
from operators.slam import MonoSlam
from runtime import dataflow, launcher
from tests.runtime.running import RunningGraph, unique_namespace

REPO = Path(__file__).resolve().parents[1]
ROS2_CLIENT = REPO / "tests" / "operators" / "ros2" / "ros2_client.py"


def test_the_default_graph_has_no_oracle():
    """The real pipeline: MonoSlam from the frames, the learned detector; the sim's truth reaches
    only the camera's outputs that the evaluator scores with."""
    resolved, records = launcher.prepare(str(REPO / "dataflow.yaml"), launcher.LaunchOptions(dataflow.Overrides()))
    ops = resolved.operators
    assert ops["slam"].cls is MonoSlam and ops["detect"].params["backend"] == "onnx"
    for rec in records.values():
        assert "Oracle" not in ops[rec.id].cls.__name__ and rec.params.get("backend") != "oracle", rec.id
        truth_fed = [i.port for i in rec.inputs if i.source == "camera" and "truth" in i.key.rpartition("/")[2]]
        assert not truth_fed or ops[rec.id].cls is MapQuality, (rec.id, truth_fed)


@pytest.mark.slow
@pytest.mark.parametrize("graph", ["dataflow.yaml", "dataflow-oracle.yaml"])
def test_whole_state_streams_keep_a_short_recovery_cache(graph):
    """A producer's recovery cache is history x message size in its memory: the streams whose every
    message is the whole state (growing with the map) keep 16, SLAM's keyframes and map points (up
    to ~60 KB each) 64, the small incremental ones 1000."""
    _, records = launcher.prepare(str(REPO / graph), launcher.LaunchOptions(dataflow.Overrides()))
    caches = {f"{r.id}/{o.port}": o.recover for r in records.values() for o in r.outputs if o.recover}
    assert {k: caches[k] for k in ("sfm/evidence", "fusion/maps", "slam/pose_graph")} == dict.fromkeys(
        ("sfm/evidence", "fusion/maps", "slam/pose_graph"), 16
    )
    assert caches["slam/keyframes"] == caches["slam/map_points"] == 64
    assert caches["pfh/evidence"] == caches["track/tracks"] == dataflow.DEFAULT_HISTORY


def test_default_dataflow_runs_end_to_end_and_scores_every_map(tmp_path):
    args = [
        "run",
        str(REPO / "dataflow.yaml"),
        "--quiet",
        "--set",
        "camera.params.duration_s=12",  # MonoSlam makes 1.4 keyframes a second: enough to align by
        "--set",
        f"slam.params.out_dir={tmp_path / 'slam'}",
        "--set",
        f"fusion.params.out_dir={tmp_path / 'maps'}",
        "--set",
        f"evaluate.params.out_dir={tmp_path / 'scores'}",
        "--set",
        "evaluate.params.users=30",
        # 12 s of driving survey too little floor for the default, conservative map user, and too
        # narrow a strip to draw users in
        "--set",
        "evaluate.params.unknown=traversable",
        "--set",
        "evaluate.params.users_in=everywhere",
    ]
    with RunningGraph(args, unique_namespace("demo")) as g:
        ros = subprocess.Popen(
            [sys.executable, str(ROS2_CLIENT), g.endpoint, "nav_msgs::msg::dds_::OccupancyGrid_", "120"],
            stdout=subprocess.PIPE,
            text=True,
        )
        code = g.wait(240)
        ros_out, _ = ros.communicate(timeout=60)
    out = g.output()
    assert code == 0, out
    # the fused map on rmw_zenoh's key, its CDR a grid ROS 2 reads, in the map frame
    grid = json.loads(ros_out)
    assert grid["key"].startswith("0/map/nav_msgs::msg::dds_::OccupancyGrid_/RIHS01_"), grid
    assert grid["key"].endswith(grid["hash_expected"]) and grid["trailflow_imported"] == [], grid
    assert grid["len_data"] == grid["width"] * grid["height"] > 0 and grid["frame_id"] == "map", grid
    assert set(grid["values"]) <= {-1, 0, 100} and 0 in grid["values"], grid
    assert grid["attachment"]["size"] == 33 and grid["attachment"]["gid_len"] == 16, grid
    scores = {m.group(1): float(m.group(2)) for m in re.finditer(r"\[evaluate\]\s+\d+\s+(\w+)\s+([\d.]+)", out)}
    # PfH and HO3 need people placed on a metric floor: in 12 s there may be none yet
    assert {"fused", "sfm"} <= set(scores) <= {"fused", "sfm", "pfh", "ho3"}, out
    baseline = float(re.search(r"every user failing scores ([\d.]+)", out).group(1))
    assert scores["fused"] < baseline, out  # the fused map is better than every user failing
    for name in scores:
        grid = load_map_server(tmp_path / "maps" / f"{name}.yaml")
        assert grid.cells.size and (tmp_path / "maps" / f"{name}.png").stat().st_size > 0
    # SLAM's keyframes matched to the true poses of their frames (the residual is SLAM's own error:
    # in the first 12 s, before it sees the floor, its scale is the provisional one, 0.4-0.7 m)
    result = json.loads((tmp_path / "scores" / "scores.json").read_text())
    assert not result["error"], out
    aligned = re.search(r"aligned by the trajectory: (\d+) poses", result["alignment"])
    assert aligned and int(aligned.group(1)) >= 10, result["alignment"]
    assert (tmp_path / "slam" / "trajectory.tum").stat().st_size > 0
    assert "malformed" not in out, out
    if (REPO / ".." / "shared" / "data" / "models" / "yolox_nano.onnx").is_file():
        assert "detecting with the hog backend" not in out, out  # the learned detector is the default
    # the files score as the graph did: the maps carry the surveyed area users are drawn in
    scored = tmp_path / "scores"
    rescore = subprocess.run(
        [
            sys.executable,
            "-m",
            "runtime.cli",
            "eval",
            "--truth",
            str(scored / "truth.yaml"),
            *(str(scored / f"{name}.yaml") for name in sorted(scores)),
            "--users",
            "30",
            "--unknown",
            "traversable",
            "--users-in",
            "everywhere",
            "--format",
            "json",
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert rescore.returncode == 0, rescore.stderr
    from_files = {m["source"]: m["index"] for m in json.loads(rescore.stdout)["maps"]}
    assert from_files == pytest.approx(scores, abs=1e-3), (from_files, scores)
