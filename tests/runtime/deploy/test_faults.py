"""The faults a robot + base station deployment must survive, on two network namespaces.

Each test runs `trailflow up --machine onboard` and `--machine base` in their namespaces over
mutual TLS (see tests/deploy/flows.py for the graph). The base's `fusion` stands in for the fused
map: its final state is the exact sequence of values the mapper sent, so "the same final map as
a run without the fault" is ``list(range(N))`` — what a fault-free run gives (first test).
Timings (catch-up after a cut, rates under loss) are measured and written to artifacts/deploy/,
not asserted: the machine is shared.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from tests.runtime.deploy.flows import ADDR, PORT, Deployment, Tallied, fault_flow, operator_pid, report, wait_for
from tests.runtime.deploy.probe import MARK

pytestmark = [pytest.mark.netns, pytest.mark.timeout(180)]


def _catch_up_s(snap: Tallied, restored_ns: int) -> float:
    """How long after ``restored_ns`` the base had everything sent before it."""
    before = [r for r, s in zip(snap.received_ns, snap.stamps_ns) if s < restored_ns]
    return max(0.0, (max(before) - restored_ns) / 1e9)


@pytest.mark.slow
def test_data_flows_and_a_10s_link_cut_loses_nothing(testbed, certs, tmp_path):
    n, rate = 280, 20.0
    flow = fault_flow(tmp_path, certs, events=n, rate_hz=rate)
    with Deployment(testbed, flow).start_all() as d:
        fusion, local, viewer = tmp_path / "fusion.json", tmp_path / "local.json", tmp_path / "viewer.json"
        first = wait_for(fusion, "base receives the mapper's output", lambda s: len(s.values) >= 10, 60, d.output)
        wait_for(
            fusion, "the base's map keeps updating", lambda s: len(s.values) >= len(first.values) + 10, 30, d.output
        )
        testbed.cut()
        cut_ns = time.time_ns()
        time.sleep(3)  # the link is now dead for Zenoh (lease 3 s)
        during = Tallied.read(local), Tallied.read(fusion)
        time.sleep(7)
        after = Tallied.read(local), Tallied.read(fusion)
        testbed.restore()
        restored_ns = time.time_ns()
        base = wait_for(fusion, "the base finishes", lambda s: s.done, 90, d.output)
        onboard = wait_for(local, "onboard finishes", lambda s: s.done, 30, d.output)
        frames = Tallied.read(viewer)
    assert len(after[0].values) > len(during[0].values) + 50, "onboard stopped during the cut"
    assert len(after[1].values) == len(during[1].values), "data reached the base through a cut link"
    assert onboard.values == list(range(n))
    assert base.values == list(range(n)), "the base's final state differs from a run without the cut"
    report(
        "link_cut",
        {
            "cut_s": (restored_ns - cut_ns) / 1e9,
            "events_during_cut": sum(cut_ns <= s < restored_ns for s in base.stamps_ns),
            "base_catch_up_s": _catch_up_s(base, restored_ns),
            "frames_during_cut": sum(cut_ns <= r < restored_ns for r in frames.received_ns),
            "frames_rate_after_hz": frames.rate_hz(restored_ns + int(2e9), frames.received_ns[-1]),
        },
    )


@pytest.mark.slow
def test_30_percent_loss_and_100ms_delay_keep_the_pipeline_working(testbed, certs, tmp_path):
    n, rate, fps = 60, 10.0, 5
    proxy_port = PORT + 1
    proxy = testbed.popen(
        "base",
        [
            sys.executable,
            "-m",
            "tests.runtime.deploy.proxy",
            "--listen",
            f"{ADDR['base']}:{proxy_port}",
            "--to",
            f"{ADDR['base']}:{PORT}",
            "--delay-ms",
            "100",
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert "proxy listening" in proxy.stdout.readline()
        flow = fault_flow(
            tmp_path,
            certs,
            events=n,
            rate_hz=rate,
            frames_hz=fps,
            sim_camera=True,
            onboard_connect=f"tls/{ADDR['base']}:{proxy_port}",
        )
        testbed.set_loss(30)
        with Deployment(testbed, flow).start_all() as d:
            started_ns = time.time_ns()
            base = wait_for(
                tmp_path / "fusion.json", "the base finishes under loss and delay", lambda s: s.done, 120, d.output
            )
            frames = wait_for(tmp_path / "viewer.json", "a viewer snapshot", lambda s: True, 10, d.output)
            retransmitted = testbed.tcp_retransmissions("onboard")
    finally:
        testbed.clear_loss()
        proxy.terminate()
        proxy.wait(10)
    assert base.values == list(range(n)), "the recovered stream lost or repeated messages"
    # Raw 640x480 frames (900 kB) are lossy by design: through TCP at 30 % loss few, sometimes none,
    # make it; they are measured, not required (a deployment keeps raw frames on the robot).
    latency = sorted((r - s) / 1e6 for r, s in zip(base.received_ns, base.stamps_ns))
    frame_latency = sorted((r - s) / 1e6 for r, s in zip(frames.received_ns, frames.stamps_ns)) or [None]
    end_ns = base.received_ns[-1]
    report(
        "loss_30_delay_100ms",
        {
            "events_sent_hz": rate,
            "events_received_hz": base.rate_hz(base.received_ns[0], end_ns),
            "events_latency_ms_p50": latency[len(latency) // 2],
            "events_latency_ms_p95": latency[int(len(latency) * 0.95)],
            "frames_fps": fps,
            "frames_received_of_sent": [len(frames.values), max(frames.values, default=-1) + 1],  # values: seqs
            "frames_latency_ms_p50": frame_latency[len(frame_latency) // 2],
            "tcp_retransmitted_segments": retransmitted,
            "run_s": (end_ns - started_ns) / 1e9,
        },
    )


@pytest.mark.slow
def test_operators_sigkilled_on_either_host_then_the_base_router_restarted_leave_the_same_map(testbed, certs, tmp_path):
    """Restarts, one after the other in one run: they must not add up to a loss either."""
    n, rate = 260, 20.0
    flow = fault_flow(tmp_path, certs, events=n, rate_hz=rate)
    with Deployment(testbed, flow).start_all() as d:
        fusion = tmp_path / "fusion.json"
        first = wait_for(fusion, "base receives data", lambda s: len(s.values) >= 20, 60, d.output)
        onboard = d.graphs["onboard"]
        os.kill(operator_pid(onboard, "mapper"), signal.SIGKILL)
        onboard.wait_line(r"\[mapper\] exited \(signal SIGKILL\); restart 1/5", 10)
        time.sleep(1)
        os.kill(operator_pid(d.graphs["base"], "fusion"), signal.SIGKILL)
        wait_for(
            fusion, "fusion restarted and rebuilt", lambda s: s.pid != first.pid and len(s.values) > 40, 30, d.output
        )
        assert "[fusion] exited (signal SIGKILL); restart 1/5" in d.output()
        d.kill("base")  # the base's router, and its operators with it
        killed_ns = time.time_ns()
        fusion.unlink()
        time.sleep(2)
        d.start("base")  # a new router: the robot's reconnects by itself
        restarted_ns = time.time_ns()
        base = wait_for(fusion, "the restarted base finishes", lambda s: s.done, 90, d.output)
        local = wait_for(tmp_path / "local.json", "onboard finishes", lambda s: s.done, 30, d.output)
        assert d.graphs["onboard"] is onboard and onboard.proc.poll() is None, "onboard went down with the base"
    assert local.values == list(range(n))
    assert base.values == list(range(n)), "the final map differs after the restarts"
    report(
        "restarts",
        {
            "base_down_s": (restarted_ns - killed_ns) / 1e9,
            "sent_before_base_restart": sum(s < restarted_ns for s in base.stamps_ns),
            "base_caught_up_s_after_restart": (
                max(r for r, s in zip(base.received_ns, base.stamps_ns) if s < restarted_ns) - restarted_ns
            )
            / 1e9,
        },
    )


def _probe(testbed, machine: str, *args: str) -> subprocess.Popen:
    return testbed.popen(
        machine, [sys.executable, "-m", "tests.runtime.deploy.probe", *args], stdout=subprocess.PIPE, text=True
    )


def _result(proc: subprocess.Popen) -> dict:
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 0, out
    return json.loads(out.strip().splitlines()[-1])


@pytest.mark.slow
def test_tls_refuses_unknown_clients_and_the_acl_keeps_the_laptop_off_data_keys(testbed, certs, tmp_path):
    flow = fault_flow(tmp_path, certs, events=-1, rate_hz=10.0)
    base_tls = f"tls/{ADDR['base']}:{PORT}"
    with Deployment(testbed, flow).start_all() as d:
        wait_for(tmp_path / "fusion.json", "base receives data", lambda s: len(s.values) >= 5, 60, d.output)
        ns = d.namespace
        data_key, ctl_key = f"trailflow/{ns}/mapper/out", f"trailflow/{ns}/@ctl/fusion/note"
        tries = {  # at once: each refusal waits for its connect timeout
            "no client certificate": _probe(testbed, "base", "connect", base_tls, "--tls-dir", str(certs)),
            "another CA's certificate": _probe(
                testbed, "base", "connect", base_tls, "--tls-dir", str(certs / "rogue"), "--name", "laptop"
            ),
            "plain TCP to the TLS port": _probe(testbed, "base", "connect", f"tcp/{ADDR['base']}:{PORT}"),
            "the laptop": _probe(testbed, "base", "connect", base_tls, "--tls-dir", str(certs), "--name", "laptop"),
        }
        listener = _probe(
            testbed,
            "onboard",
            "listen",
            d.graphs["onboard"].endpoint,
            "--seconds",
            "60",
            "--until",
            ctl_key,  # the laptop puts it after the data key: a data put the ACL let through would be here first
            "--key",
            data_key,
            "--key",
            ctl_key,
        )
        assert json.loads(listener.stdout.readline()) == {"listening": True}
        laptop = _result(
            _probe(
                testbed,
                "base",
                "laptop",
                base_tls,
                "--tls-dir",
                str(certs),
                "--name",
                "laptop",
                "--namespace",
                ns,
                "--seconds",
                "1",
                "--put",
                data_key,
                "--put",
                ctl_key,
            )
        )
        heard = _result(listener)
        connected = {why: _result(proc)["connected"] for why, proc in tries.items()}
        fusion = Tallied.read(tmp_path / "fusion.json")
    assert connected == {
        "no client certificate": False,
        "another CA's certificate": False,
        "plain TCP to the TLS port": False,
        "the laptop": True,
    }
    assert laptop["seen"].get(data_key, 0) > 0, "the laptop could not subscribe to data"
    assert heard["marks"] == {ctl_key: 1}, "the ACL let the laptop publish data, or blocked @ctl"
    assert MARK not in fusion.values
