"""Checkpoints: the fusion writes its latest maps while running, so a killed run leaves them on disk."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import numpy as np
import psutil
import pytest

from operators.mapping.fusion import TraversabilityFusion
from operators.mapping.gridmap import MapFormatError, load_map_server
from operators.messages import OCCUPIED, UNKNOWN, MapPoints, ObstaclePoints
from tests.runtime.deploy.flows import operator_pid
from tests.runtime.running import RunningGraph, alive_pid, unique_namespace

REPO = Path(__file__).resolve().parents[3]
OPERATORS = ("camera", "slam", "detect", "track", "sfm", "pfh", "ho3", "fusion", "evaluate")


def fusion_with_a_table(out_dir: Path, **params) -> TraversabilityFusion:
    """A fusion that has published the fused and SfM maps of a few obstacle points."""
    fusion = TraversabilityFusion({"out_dir": str(out_dir), **params})
    fusion.setup()
    table = np.array([[x, y, 0.5] for x in (1.05, 1.15, 1.25) for y in (2.05, 2.15)])
    fusion.on_input("map_points", MapPoints(1, np.arange(len(table)), table, np.full(len(table), 3)))
    fusion.on_input("sfm", ObstaclePoints(1, np.arange(len(table)), 0.05, 0.8))
    fusion.tick()
    return fusion


def on_disk_is_latest(fusion: TraversabilityFusion, out_dir: Path) -> bool:
    return all(
        np.array_equal(load_map_server(out_dir / f"{name}.yaml").cells, grid.cells)
        for name, grid in fusion.latest.items()
    )


def test_the_maps_that_changed_are_written_at_each_checkpoint(tmp_path):
    fusion = fusion_with_a_table(tmp_path, checkpoint_s=1)
    assert (1.0, fusion.checkpoint) in fusion.context.timers
    fusion.checkpoint()
    assert sorted(p.name for p in tmp_path.glob("*.yaml")) == ["fused.yaml", "sfm.yaml"]
    assert on_disk_is_latest(fusion, tmp_path) and (fusion.latest["fused"].cells == OCCUPIED).any()
    inode = (tmp_path / "fused.yaml").stat().st_ino
    fusion.checkpoint()  # nothing new since: nothing written
    assert (tmp_path / "fused.yaml").stat().st_ino == inode
    fusion.on_input("map_points", MapPoints(2, np.array([0]), np.array([[3.05, 2.05, 0.5]]), np.array([3])))
    fusion.tick()
    fusion.checkpoint()
    assert (tmp_path / "fused.yaml").stat().st_ino != inode and on_disk_is_latest(fusion, tmp_path)


def test_checkpoints_need_an_out_dir_and_a_period(tmp_path):
    for params in ({"out_dir": str(tmp_path), "checkpoint_s": 0}, {"out_dir": None}):
        fusion = TraversabilityFusion(params)
        fusion.setup()
        assert [t for t in fusion.context.timers if t[1] == fusion.checkpoint] == []


def known_cells(yaml_path: Path) -> int:
    """Known cells of the map at ``yaml_path``, 0 while there is none (the first checkpoint is due)."""
    try:
        return int((load_map_server(yaml_path).cells != UNKNOWN).sum())
    except MapFormatError:
        return 0


@pytest.mark.slow
def test_a_sigkilled_run_leaves_its_latest_checkpoint(tmp_path):
    maps = tmp_path / "maps"
    args = [
        "run",
        str(REPO / "dataflow.yaml"),
        "--set",
        "camera.params.duration_s=60",  # the demo's render (cached), longer than the test: it is killed first
        "--set",
        "fusion.params.checkpoint_s=1",
        "--set",
        f"fusion.params.out_dir={maps}",
        "--set",
        f"slam.params.out_dir={tmp_path / 'slam'}",
        "--set",
        f"evaluate.params.out_dir={tmp_path / 'scores'}",
    ]
    with RunningGraph(args, unique_namespace("ckpt")) as g:
        deadline = time.monotonic() + 60
        while known_cells(maps / "fused.yaml") < 100:
            assert time.monotonic() < deadline and g.proc.poll() is None, "no checkpoint:\n" + g.output()
            time.sleep(0.2)
        pids = [operator_pid(g, op) for op in OPERATORS]
        time.sleep(1.5)  # the kill may land in the middle of the next checkpoint
        os.killpg(g.proc.pid, signal.SIGKILL)  # the launcher and its router; the kernel kills the operators
        g.wait(10)
        psutil.wait_procs([psutil.Process(p) for p in pids if alive_pid(p)], timeout=5)
        assert not any(alive_pid(p) for p in pids)
        assert "wrote fused map" not in g.output()  # what is on disk is a checkpoint, not the final map
    assert known_cells(maps / "fused.yaml") > 0
    for path in maps.glob("*.yaml"):  # the modules' maps too (HO3's may not have come yet)
        load_map_server(path)  # whole, the image the YAML names beside it
