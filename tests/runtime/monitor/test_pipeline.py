"""The real pipeline (dataflow-oracle.yaml, the default graph on the sim's perception, which
2 cores run at ease, on a short sim run), watched, recorded and replayed.

The live run is deployed as two machines on loopback: the onboard machine (camera, SLAM,
detector, tracker) and the base station (mappers, fusion, evaluation), with the dashboard
open in Chromium and ``trailflow record`` on the keys the base station consumes. The recording
is then replayed into a fresh base station only (the mappers and fusion): the final fused map
must be the live run's (within 1 % of its cells: docs/monitor.md says why not exactly).
"""

from __future__ import annotations

import contextlib
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import pytest
import yaml

from tests.runtime.monitor.monitoring import ARTIFACTS, CHROMIUM, Monitor, browser
from tests.runtime.running import REPO, RunningGraph, free_port, unique_namespace

if TYPE_CHECKING:
    from playwright.sync_api import Page

DATAFLOW = REPO / "dataflow-oracle.yaml"
DURATION_S = 6.0


def base_inputs(flow: dict) -> list[str]:
    """``operator/port`` of every output the base station consumes from the onboard machine."""
    machine = {op["id"]: op.get("machine") for op in flow["operators"]}
    sources = set()
    for op in flow["operators"]:
        if op.get("machine") == "base" and op.get("enabled", True):
            for link in (op.get("inputs") or {}).values():
                source = link["source"] if isinstance(link, dict) else link
                if machine[source.split("/")[0]] != "base":
                    sources.add(source)
    return sorted(sources)


def short_flow(tmp_path: Path) -> Path:
    """The graph on free loopback ports, a short scene, outputs under tmp_path."""
    flow = yaml.safe_load(DATAFLOW.read_text())
    port = free_port()
    flow["machines"] = {
        "onboard": {"connect": [f"tcp/127.0.0.1:{port}"]},
        "base": {"listen": [f"tcp/127.0.0.1:{port}"]},
    }
    ops = {op["id"]: op for op in flow["operators"]}
    ops["camera"].setdefault("params", {})["duration_s"] = DURATION_S
    path = tmp_path / "flow.yaml"
    path.write_text(yaml.safe_dump(flow, sort_keys=False))
    return path


def base_station(flow: Path, namespace: str, out: Path, *extra: str) -> RunningGraph:
    return RunningGraph(
        [
            "up",
            str(flow),
            "--machine",
            "base",
            *extra,
            "--set",
            f"fusion.params.out_dir={out}/maps",
            "--set",
            f"evaluate.params.out_dir={out}/scores",
        ],
        namespace,
    )


@pytest.mark.skipif(not DATAFLOW.exists(), reason="needs dataflow-oracle.yaml")
@pytest.mark.slow
def test_record_a_watched_sim_run_and_replay_it_into_the_mappers_and_fusion(tmp_path):
    pytest.importorskip("operators.mapping.fusion", reason="needs the mappers and fusion")
    from operators.mapping.gridmap import load_map_server

    flow = short_flow(tmp_path)
    consumed = base_inputs(yaml.safe_load(flow.read_text()))
    assert "slam/keyframes" in consumed and "track/tracks" in consumed, consumed
    run = tmp_path / "run.mcap"
    ns = unique_namespace("pipe")
    with base_station(flow, ns, tmp_path / "live") as base:
        recorder = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "runtime.cli",
                "record",
                *consumed,
                "-o",
                str(run),
                "--until-end",
                "--namespace",
                ns,
                "--connect",
                base.endpoint,
            ],
            cwd=REPO,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        try:
            assert "Ctrl-C to stop" in recorder.stdout.readline()
            # the page is open before the onboard machine starts: a 6 s run must not end before it shows
            with (
                dashboard(base.endpoint, ns) as page,
                RunningGraph(["up", str(flow), "--machine", "onboard"], ns) as onboard,
            ):
                if page is not None:
                    check_dashboard(page)
                base.wait_line(r"\[ *fusion\] exited", timeout=120)
                onboard.wait_line(r"\[ *camera\] exited", timeout=30)
            out, _ = recorder.communicate(timeout=30)
        finally:
            if recorder.poll() is None:
                recorder.kill()
                recorder.wait()
        assert recorder.returncode == 0, out
    live = load_map_server(tmp_path / "live" / "maps" / "fused.yaml")
    assert (live.cells >= 0).sum() > 100, "the live run mapped too little to compare"

    ns2 = unique_namespace("replay")
    # the onboard machine is not up: its ros2 bridge, fusion's one consumer there, is left out of the
    # graph, or fusion would wait its ready timeout for it
    with base_station(flow, ns2, tmp_path / "replay", "--disable", "ros2") as base:
        r = subprocess.run(
            [sys.executable, "-m", "runtime.cli", "replay", str(run), "--namespace", ns2, "--connect", base.endpoint],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert r.returncode == 0, r.stdout + r.stderr
        base.wait_line(r"\[ *fusion\] exited", timeout=60)
    replayed = load_map_server(tmp_path / "replay" / "maps" / "fused.yaml")
    assert (replayed.origin_x, replayed.origin_y, replayed.resolution) == (
        live.origin_x,
        live.origin_y,
        live.resolution,
    )
    # each mapper pairs a frame with SLAM's map as it was then, whatever the order of the tracker's
    # and SLAM's links; SLAM's own links can still overtake one another by a message (Zenoh orders
    # samples per key, not across keys), which moved 0-3 cells of HO3's ~640 in 9 runs
    differ = int((replayed.cells != live.cells).sum())
    assert differ <= 0.01 * (live.cells >= 0).sum(), f"{differ} of {(live.cells >= 0).sum()} known cells differ"


@contextlib.contextmanager
def dashboard(endpoint: str, namespace: str) -> Iterator[Page | None]:
    """The dashboard open in Chromium on the base station's router (None without Chromium)."""
    if not CHROMIUM.exists():
        yield None
        return
    from playwright.sync_api import sync_playwright

    ARTIFACTS.mkdir(exist_ok=True)
    with Monitor(endpoint, namespace) as monitor, sync_playwright() as pw:
        ctx = browser(pw)
        try:
            page = ctx.new_page()
            page.goto(monitor.url)
            yield page
        finally:
            ctx.close()


def check_dashboard(page: Page) -> None:
    """Every operator listed, the camera and the map drawn."""
    for op in ("camera", "slam", "detect", "track", "sfm", "pfh", "ho3", "fusion", "evaluate"):
        page.wait_for_selector(f'#operators tr[data-op="{op}"]', timeout=20_000)
    for panel in ("camera", "map"):
        page.wait_for_function(f"document.querySelector('#panel-{panel} img')?.naturalWidth > 0", timeout=30_000)
    page.wait_for_selector('#panel-map input[data-layer="fused"]', timeout=30_000)
    page.wait_for_timeout(1500)
    page.screenshot(path=str(ARTIFACTS / "monitor-pipeline.png"), full_page=True)
