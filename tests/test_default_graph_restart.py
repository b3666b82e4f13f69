"""The graph survives a crash of its fusion: restarted by policy, the map is rebuilt, nothing lost.

On dataflow-oracle.yaml, the default graph with the sim's perception: its world frame stays put,
so the map before the crash and the rebuilt one compare cell by cell (MonoSlam's moves when it
first fits the floor and at loop closures, and the rebuilt map follows it, as it should).
"""

from __future__ import annotations

import os
import re
import signal
import threading
from pathlib import Path

import numpy as np
import pytest

from operators.mapping.gridmap import cell_to_world, load_map_server, world_to_cell
from operators.messages import UNKNOWN, GridMap
from runtime import codec, keys
from tests.runtime.deploy.flows import operator_pid
from tests.runtime.running import RunningGraph, unique_namespace

REPO = Path(__file__).resolve().parents[1]


def known_at(grid: GridMap, xy: np.ndarray) -> np.ndarray:
    """Whether the map knows (free or occupied) the cell under each world point."""
    rc = world_to_cell(grid, xy)
    inside = (rc >= 0).all(1) & (rc < grid.cells.shape).all(1)
    out = np.zeros(len(xy), bool)
    out[inside] = grid.cells[rc[inside, 0], rc[inside, 1]] != UNKNOWN
    return out


@pytest.mark.slow
def test_sigkilled_fusion_is_restarted_and_its_map_survives(tmp_path):
    ns = unique_namespace("crash")
    args = [
        "run",
        str(REPO / "dataflow-oracle.yaml"),
        "--set",
        "camera.params.duration_s=14",
        "--set",
        f"fusion.params.out_dir={tmp_path / 'maps'}",
        "--set",
        f"evaluate.params.out_dir={tmp_path / 'scores'}",
        "--set",
        "evaluate.params.users=20",
    ]
    with RunningGraph(args, ns) as g:
        latest: list[GridMap] = []
        grown = threading.Event()

        def on_map(sample) -> None:
            msg = codec.decode(sample.payload.to_bytes())
            if isinstance(msg, GridMap) and msg.source == "fused":
                latest[:] = [msg]
                if (msg.cells != UNKNOWN).sum() > 200:
                    grown.set()

        sub = g.session.declare_subscriber(keys.data(ns, "fusion", "maps"), on_map)
        assert grown.wait(60), "the fused map never grew:\n" + g.output()
        sub.undeclare()
        before = latest[0]
        os.kill(operator_pid(g, "fusion"), signal.SIGKILL)
        g.wait_line(r"\[\s*fusion\] exited \(signal SIGKILL\); restart 1/3", 10)
        assert g.wait(180) == 0, g.output()
        out = g.output()
        assert "all operators finished" in out
    # the restarted fusion re-fetched SLAM's whole history from the producer, not only what came after
    caught_up = re.search(r"\[\s*fusion\] .*input keyframes: caught up on (\d+) of \d+ message", out)
    assert caught_up and int(caught_up.group(1)) > 0, out
    final = load_map_server(tmp_path / "maps" / "fused.yaml")
    # what the map knew before the crash, the rebuilt map knows too (later evidence may undecide a few cells)
    kept = known_at(final, cell_to_world(before, np.argwhere(before.cells != UNKNOWN)))
    assert kept.mean() > 0.9, f"{kept.mean():.2%} of the {kept.size} cells known before the crash"
