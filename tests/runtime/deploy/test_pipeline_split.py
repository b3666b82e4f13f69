"""The real graph split over the testbed's link: robot and base station. dataflow-oracle.yaml: the
default graph's operators and links with the sim's perception, which costs 2 cores far less than
MonoSlam and a detector.

The harness takes any dataflow: :func:`split_variant` moves the file's machines onto the
namespaces (mutual TLS) and makes every stream that crosses the link a recovered one. The sim run
is short; the link is cut while it streams. Every message an onboard operator published on a
crossing stream must have reached its consumer on the base (their own Stats say so), and the base
must write its fused map.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from tests.runtime.deploy.flows import Deployment, crossing_links, report, split_variant

REPO = Path(__file__).resolve().parents[3]
DATAFLOW = REPO / "dataflow-oracle.yaml"

pytestmark = [
    pytest.mark.netns,
    pytest.mark.timeout(300),
    pytest.mark.skipif(not DATAFLOW.exists(), reason="no dataflow-oracle.yaml"),
]


class StatsLog:
    """Every Stats report of one machine's operators, from a probe inside its namespace."""

    def __init__(self, testbed, machine: str, endpoint: str, namespace: str):
        self.proc = testbed.popen(
            machine,
            [sys.executable, "-m", "tests.runtime.deploy.probe", "stats", endpoint, "--namespace", namespace],
            stdout=subprocess.PIPE,
            text=True,
        )
        assert json.loads(self.proc.stdout.readline()) == {"listening": True}
        self.last: dict[str, dict] = {}
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            row = json.loads(line)
            if "op" in row:
                self.last[row["op"]] = row

    def close(self) -> None:
        self.proc.send_signal(signal.SIGTERM)
        self.proc.wait(10)


@pytest.mark.slow
def test_the_default_pipeline_split_over_the_link_loses_nothing_in_a_cut(testbed, certs, tmp_path):
    flow = split_variant(DATAFLOW, tmp_path / "split.yaml", certs)
    links = crossing_links(flow)
    assert {(c, p) for c, p, *_ in links} >= {("fusion", "keyframes"), ("pfh", "tracks")}
    maps = tmp_path / "maps"
    args = [
        "--set",
        "camera.params.duration_s=8",
        "--set",
        f"fusion.params.out_dir={maps}",
        "--set",
        f"evaluate.params.out_dir={tmp_path / 'scores'}",
        "--set",
        "evaluate.params.users=30",
    ]
    with Deployment(testbed, flow, args=args).start_all() as d:
        logs = {m: StatsLog(testbed, m, g.endpoint, d.namespace) for m, g in d.graphs.items()}
        try:
            deadline = time.monotonic() + 180
            while logs["base"].last.get("fusion", {}).get("inputs", {}).get("keyframes", 0) < 3:
                assert time.monotonic() < deadline, f"no keyframes at the base\n{d.output()}"
                time.sleep(0.2)
            testbed.cut()
            time.sleep(4)
            testbed.restore()
            d.graphs["base"].wait_line(r"\[evaluate\] exited \(exit code 0\)", 180)
            d.graphs["onboard"].wait_line(r"\[camera\] exited \(exit code 0\)", 30)
            time.sleep(1.5)  # the last Stats of every operator
        finally:
            for log in logs.values():
                log.close()
        out = d.output()
    sent = {op: row["outputs"] for op, row in logs["onboard"].last.items()}
    got = {op: row["inputs"] for op, row in logs["base"].last.items()}
    counts = {f"{src}/{sport} -> {c}.{p}": (sent[src][sport], got[c][p]) for c, p, src, sport in links}
    report("pipeline_split_cut", {"cut_s": 4, "sent_vs_received": counts})
    assert all(s == r for s, r in counts.values()), counts
    assert counts["slam/keyframes -> fusion.keyframes"][0] > 3 and counts["track/tracks -> pfh.tracks"][0] > 0
    assert (maps / "fused.yaml").is_file() and (maps / "fused.pgm").is_file(), out
    assert "malformed" not in out, out
