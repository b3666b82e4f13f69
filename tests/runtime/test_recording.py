"""Record and replay: MCAP layout, and a recorded run replayed into a subgraph gives the same output."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time

import numpy as np
import zenoh
from mcap.reader import make_reader

from runtime import codec, keys
from runtime.messages import Count, EndOfStream
from runtime.tools.record_replay import (
    MESSAGE_ENCODING,
    RAW_ENCODING,
    SCHEMA_ENCODING,
    Recorder,
    format_info,
    info,
    rename_namespace,
    replay,
    schema_document,
)
from tests.runtime.running import REPO, RunningGraph, free_port, unique_namespace

TWO_MACHINES = """
name: recorded
machines:
  robot: {{connect: ["tcp/127.0.0.1:{port}"]}}
  base: {{listen: ["tcp/127.0.0.1:{port}"]}}
operators:
  - id: counter
    uses: runtime.builtins:Counter
    machine: robot
    params: {{count: 80, rate_hz: 200}}
  - id: relay
    uses: runtime.builtins:Relay
    machine: base
    inputs: {{in: {{source: counter/out, queue_policy: block}}}}
    params: {{factor: 3}}
  - id: sink
    uses: runtime.builtins:FileSink
    machine: base
    inputs: {{in: {{source: relay/out, queue_policy: block}}}}
    params: {{path: "{out}"}}
"""


def local_session() -> zenoh.Session:
    """A lone peer: its own puts reach its own subscribers, no router needed."""
    cfg = zenoh.Config()
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("listen/endpoints", "[]")
    return zenoh.open(cfg)


def wait_for(condition, timeout_s: float = 5.0) -> None:
    """The last puts may still be on their way to the subscriber when replay returns."""
    deadline = time.monotonic() + timeout_s
    while not condition() and time.monotonic() < deadline:
        time.sleep(0.01)


def cli(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "runtime.cli", *args], cwd=REPO, capture_output=True, text=True, timeout=timeout
    )


def test_schema_record_lists_fields_and_nested_types():
    from operators.messages import Tracks  # registers the domain schemas

    doc = schema_document(Tracks.SCHEMA, Tracks.VERSION)
    assert doc["schema"] == "trailflow.Tracks" and doc["version"] == 1
    assert {"name": "tracks", "type": "list[Track]"} in doc["fields"]
    assert {"name": "box", "type": "ndarray"} in doc["types"]["Track"]
    assert "PackedMask" in doc["types"]  # reached through Track.mask
    unknown = schema_document("nobody.Knows", 3)
    assert unknown["fields"] is None and unknown["version"] == 3


def test_rename_namespace_touches_only_trailflow_keys():
    assert rename_namespace("trailflow/a/cam/frames", "b") == "trailflow/b/cam/frames"
    assert rename_namespace("trailflow/a/cam/frames", None) == "trailflow/a/cam/frames"
    assert rename_namespace("other/a/x", "b") == "other/a/x"


def test_recorder_writes_channels_per_key_and_schema_and_replay_gives_the_same_bytes(tmp_path):
    path = tmp_path / "run.mcap"
    ns = unique_namespace()
    key = keys.data(ns, "counter", "out")
    counts = [Count(value=i, payload=bytes(i)) for i in range(50)]
    for i, c in enumerate(counts):
        c.header.seq = i
    sent = [codec.encode(c) for c in counts]
    sent += [b"\x00garbage", codec.encode(EndOfStream(operator="counter"))]
    with local_session() as session:
        recorder = Recorder(session, [f"trailflow/{ns}/**"], path, until_end=True, quiet_s=0.3)
        ready = threading.Event()
        done: list = []
        t = threading.Thread(target=lambda: done.append(recorder.run(threading.Event(), 30, ready.set)))
        t.start()
        assert ready.wait(10)
        pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
        for data in sent:
            pub.put(data)
        t.join(30)
        assert done, "the recorder did not stop by itself after the end of stream"
        summary = done[0]
        assert summary.messages == len(sent) and summary.dropped == 0

        with open(path, "rb") as f:
            reader = make_reader(f)
            got = [
                (ch.topic, ch.message_encoding, sch.name if sch else "", m.data, m.sequence)
                for sch, ch, m in reader.iter_messages(log_time_order=True)
            ]
            schemas = {s.name: s for s in reader.get_summary().schemas.values()}
        assert [g[3] for g in got] == sent  # verbatim and in order
        assert {g[0] for g in got} == {key}
        assert [g[4] for g in got[:50]] == list(range(50))  # header seq kept
        assert {(g[1], g[2]) for g in got} == {
            (MESSAGE_ENCODING, "trailflow.Count"),
            (RAW_ENCODING, ""),
            (MESSAGE_ENCODING, "trailflow.EndOfStream"),
        }
        assert schemas["trailflow.Count"].encoding == SCHEMA_ENCODING
        fields = json.loads(schemas["trailflow.Count"].data)["fields"]
        assert [f["name"] for f in fields] == ["value", "payload"]

        fi = info(path)
        assert fi.messages == len(sent) and len(fi.channels) == 3
        counts = {(c.topic, c.schema): c.messages for c in fi.channels}
        assert counts[(key, "trailflow.Count")] == 50 and counts[(key, "")] == 1
        assert "trailflow.Count v1" in format_info(fi)

        other = unique_namespace()
        received: list[bytes] = []
        sub = session.declare_subscriber(f"trailflow/{other}/**", lambda s: received.append(s.payload.to_bytes()))
        result = replay(session, path, rate=0, namespace=other)
        wait_for(lambda: len(received) >= len(sent))
        sub.undeclare()
    assert result.messages == len(sent)
    assert received == sent


def test_replay_keeps_the_recorded_spacing_scaled_by_the_rate(tmp_path):
    path = tmp_path / "paced.mcap"
    ns = unique_namespace()
    key = keys.data(ns, "counter", "out")
    with local_session() as session:
        recorder = Recorder(session, [key], path, until_end=True, quiet_s=0.2)
        ready = threading.Event()
        t = threading.Thread(target=recorder.run, args=(threading.Event(), 30, ready.set))
        t.start()
        assert ready.wait(10)
        for i in range(10):
            session.put(key, codec.encode(Count(value=i)))
            time.sleep(0.03)
        session.put(key, codec.encode(EndOfStream(operator="counter")))
        t.join(30)
        with open(path, "rb") as f:
            logged = [m.log_time for _, _, m in make_reader(f).iter_messages(log_time_order=True)]
        recorded = (np.array(logged) - logged[0]) / 1e9
        assert recorded[-1] >= 0.27
        for rate in (1.0, 3.0):
            arrivals: list[float] = []
            sub = session.declare_subscriber(key, lambda s, arrivals=arrivals: arrivals.append(time.monotonic()))
            started = time.monotonic()
            replay(session, path, rate=rate)
            wait_for(lambda arrivals=arrivals: len(arrivals) >= len(recorded))
            sub.undeclare()
            offsets = np.array(arrivals) - started
            # never early: each message waits for its recorded offset / rate (lateness depends on load)
            assert len(offsets) == len(recorded)
            assert np.all(offsets >= recorded / rate), (rate, offsets, recorded)


def test_interrupted_recording_is_refused_by_info(tmp_path):
    bad = tmp_path / "cut.mcap"
    bad.write_bytes(b"\x89MCAP0\r\n" + bytes(100))
    r = cli("record", "--info", str(bad))
    assert r.returncode == 1 and "cannot read" in r.stderr


def test_record_a_two_machine_run_and_replay_it_into_the_base_subgraph(tmp_path):
    port = free_port()
    flow = tmp_path / "flow.yaml"
    flow.write_text(TWO_MACHINES.format(port=port, out=tmp_path / "live.jsonl"))
    mcap_path = tmp_path / "run.mcap"
    ns = unique_namespace()
    with RunningGraph(["up", str(flow), "--machine", "base"], ns) as base:
        recorder = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "runtime.cli",
                "record",
                "-o",
                str(mcap_path),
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
            with RunningGraph(["up", str(flow), "--machine", "robot"], ns):
                base.wait_line(r"\[ *sink\] exited", timeout=60)
                out, _ = recorder.communicate(timeout=30)
        finally:
            if recorder.poll() is None:
                recorder.kill()
                recorder.wait()
    assert recorder.returncode == 0, out
    live = [json.loads(line)["value"] for line in (tmp_path / "live.jsonl").read_text().splitlines()]
    assert live == [3 * i for i in range(80)]

    r = cli("record", "--info", str(mcap_path))
    assert r.returncode == 0, r.stderr
    counts = {(c.topic, c.schema): c.messages for c in info(mcap_path).channels}
    assert counts[(keys.data(ns, "counter", "out"), "trailflow.Count")] == 80
    assert counts[(keys.data(ns, "relay", "out"), "trailflow.EndOfStream")] == 1

    ns2 = unique_namespace()
    replayed = tmp_path / "replayed.jsonl"
    with RunningGraph(["up", str(flow), "--machine", "base", "--set", f"sink.params.path={replayed}"], ns2) as base:
        r = cli("replay", str(mcap_path), "--namespace", ns2, "--rate", "4", "--connect", base.endpoint)
        assert r.returncode == 0, r.stdout + r.stderr
        assert "skipping" in r.stdout and "relay/out" in r.stdout  # the live relay produces that key itself
        assert f"waiting for {ns2}/relay" in r.stdout
        base.wait_line(r"\[ *sink\] exited", timeout=60)
    values = [json.loads(line)["value"] for line in replayed.read_text().splitlines()]
    assert values == live
    assert np.all(np.diff(values) == 3)
