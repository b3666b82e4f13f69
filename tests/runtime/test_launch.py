"""Real graphs: operator processes over Zenoh on loopback, the launcher, restarts, shutdown."""

from __future__ import annotations

import json
import os
import queue
import re
import signal
import threading
import time

import numpy as np
import psutil
import zenoh

from runtime import codec, keys, speakers
from runtime.flow import MAX_AHEAD
from runtime.messages import Count, EndOfStream
from tests.runtime.running import RunningGraph, alive_pid, free_port, unique_namespace

FOREVER = """
name: forever
operators:
  - id: counter
    uses: runtime.builtins:Counter
    params: {{count: -1, rate_hz: 50}}
  - id: relay
    uses: runtime.builtins:Relay
    inputs: {{in: counter/out}}
    restart: {{policy: on-failure, max_restarts: 3, backoff_s: 0.1}}
  - id: sink
    uses: runtime.builtins:FileSink
    inputs: {{in: relay/out}}
    params: {{path: "{out}"}}
"""


def write(tmp_path, text: str, name: str = "flow.yaml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_three_operator_graph_runs_to_completion(tmp_path):
    out = tmp_path / "values.jsonl"
    flow = write(
        tmp_path,
        f"""
name: finite
operators:
  - id: counter
    uses: runtime.builtins:Counter
    params: {{count: 200, rate_hz: 0}}
  - id: relay
    uses: runtime.builtins:Relay
    inputs: {{in: {{source: counter/out, queue_policy: block}}}}
    params: {{factor: 3}}
  - id: sink
    uses: runtime.builtins:FileSink
    inputs: {{in: {{source: relay/out, queue_policy: block, queue_size: 4}}}}
    params: {{path: "{out}"}}
""",
    )
    with RunningGraph(["run", str(flow)], unique_namespace()) as g:
        assert g.wait(60) == 0, g.output()
        assert "all operators finished" in g.output()
    values = [json.loads(line)["value"] for line in out.read_text().splitlines()]
    assert values == [3 * i for i in range(200)]  # lossless and in order with blocking queues
    assert (tmp_path / "values.jsonl.done").exists()  # finish() ran at end of stream


def test_a_lossy_link_behind_a_slow_consumer_still_delivers_the_end_of_stream(tmp_path):
    """A counter flat out into a consumer that takes 0.2 ms a message (handled in Zenoh's callback,
    so the socket fills): the producer finishes with its end-of-stream marker still in its session's
    transmit queue, and closing the session there lost it (the relay waited forever). It must wait
    for the relay's acknowledgement."""
    flow = write(
        tmp_path,
        """
name: lossy_end
operators:
  - id: counter
    uses: runtime.builtins:Counter
    params: {count: 8000, rate_hz: 0}
  - id: relay
    uses: runtime.builtins:Relay
    inputs: {in: {source: counter/out, queue_policy: drop_oldest, queue_size: 4}}
    params: {delay_s: 0.0002}
""",
    )
    with RunningGraph(["run", str(flow)], unique_namespace()) as g:
        assert g.wait(60) == 0, g.output()
        assert "all operators finished" in g.output()
        assert "no end-of-stream acknowledgement" not in g.output()


def test_a_consumer_that_is_not_running_is_not_waited_for_at_the_end(tmp_path):
    """Only the base machine is up: the counter's plain consumer on the robot never comes. The
    counter waits its ready timeout (10 s under `up`) for it at the start, as before, but not its
    30 s linger at the end for an acknowledgement that cannot come."""
    port = free_port()
    flow = write(
        tmp_path,
        f"""
name: half_up
machines:
  robot: {{connect: ["tcp/127.0.0.1:{port}"]}}
  base: {{listen: ["tcp/127.0.0.1:{port}"]}}
operators:
  - id: counter
    uses: runtime.builtins:Counter
    machine: base
    params: {{count: 5, rate_hz: 100}}
  - id: sink
    uses: runtime.builtins:FileSink
    machine: base
    inputs: {{in: counter/out}}
    params: {{path: "{tmp_path / "v.jsonl"}"}}
  - id: viewer
    uses: runtime.builtins:Relay
    machine: robot
    inputs: {{in: counter/out}}
""",
    )
    started = time.monotonic()
    with RunningGraph(["up", str(flow), "--machine", "base"], unique_namespace()) as g:
        g.wait_line(r"\[ *counter\] exited \(exit code 0\)", 60)  # `up` keeps its router until stopped
        ended = time.monotonic() - started
        assert "no end-of-stream acknowledgement" not in g.output()
        assert ended < 25, g.output()
        g.wait_line(r"\[ *sink\] exited \(exit code 0\)", 10)
    assert (tmp_path / "v.jsonl.done").exists()


def test_failing_operator_is_named_and_run_exits_nonzero(tmp_path):
    flow = write(
        tmp_path,
        """
name: failing
operators:
  - id: counter
    uses: runtime.builtins:Counter
    params: {count: 5}
  - id: sink
    uses: runtime.builtins:FileSink
    inputs: {in: counter/out}
    params: {path: /proc/forbidden/values.jsonl}
""",
    )
    with RunningGraph(["run", str(flow)], unique_namespace()) as g:
        assert g.wait(60) == 1
        assert "`sink` failed for good (exit code 1, restart policy never)" in g.output()


def test_sigkilled_operator_restarts_and_its_token_comes_back(tmp_path):
    flow = write(tmp_path, FOREVER.format(out=tmp_path / "v.jsonl"))
    with RunningGraph(["run", str(flow)], unique_namespace()) as g:
        first = g.next_stats("relay", where=lambda s: s.outputs["out"].messages > 0)
        events: list[tuple[str, float]] = []
        subscribed = threading.Event()

        def on_token(sample: zenoh.Sample) -> None:
            events.append(("PUT" if sample.kind == zenoh.SampleKind.PUT else "DELETE", time.monotonic()))
            subscribed.set()

        sub = g.session.liveliness().declare_subscriber(keys.alive(g.namespace, "*", "relay"), on_token, history=True)
        assert subscribed.wait(5)  # the current token, replayed: the subscription is in place
        killed_at, killed_ns = time.monotonic(), time.time_ns()
        os.kill(first.pid, signal.SIGKILL)
        again = g.next_stats("relay", timeout=10, where=lambda s: s.pid != first.pid and s.outputs["out"].messages > 0)
        sub.undeclare()
        assert again.restarts == 1
        kinds = [k for k, _ in events]
        assert kinds[:3] == ["PUT", "DELETE", "PUT"], kinds
        assert events[2][1] - killed_at < 2.0  # token back within 2 s
        assert "restart 1/3" in g.output()
    # The restarted relay numbers its output from 0 again: the first such value reaching the sink
    # carries the counter's send stamp, i.e. when processing resumed.
    rows = [json.loads(line) for line in (tmp_path / "v.jsonl").read_text().splitlines()]
    resumed = next(r for prev, r in zip(rows, rows[1:]) if r["seq"] < prev["seq"])
    assert (resumed["stamp_ns"] - killed_ns) / 1e9 < 2.0


def test_sigterm_to_launcher_leaves_no_process(tmp_path):
    flow = write(tmp_path, FOREVER.format(out=tmp_path / "v.jsonl"))
    with RunningGraph(["run", str(flow)], unique_namespace()) as g:
        pids = [g.next_stats(op).pid for op in ("counter", "relay", "sink")]
        assert all(alive_pid(p) for p in pids)
        g.signal(signal.SIGTERM)
        assert g.wait(30) == 0, g.output()
        assert not any(alive_pid(p) for p in pids)
        assert (tmp_path / "v.jsonl.done").exists()  # the sink drained and finished


def test_sigkilled_launcher_takes_its_children_along(tmp_path):
    flow = write(tmp_path, FOREVER.format(out=tmp_path / "v.jsonl"))
    with RunningGraph(["run", str(flow)], unique_namespace()) as g:
        pids = [g.next_stats(op).pid for op in ("counter", "relay", "sink")]
        g.signal(signal.SIGKILL)
        g.wait(10)
        procs = [psutil.Process(p) for p in pids if alive_pid(p)]
        psutil.wait_procs(procs, timeout=5)  # the kernel delivers PDEATHSIG asynchronously
        assert not any(alive_pid(p) for p in pids)


def test_garbage_on_an_input_is_counted_and_the_operator_keeps_working(tmp_path):
    flow = write(tmp_path, FOREVER.format(out=tmp_path / "v.jsonl").replace("rate_hz: 50", "rate_hz: 20"))
    with RunningGraph(["run", str(flow)], unique_namespace()) as g:
        before = g.next_stats("relay", where=lambda s: s.outputs["out"].messages > 0)
        rng = np.random.default_rng(7)
        key = keys.data(g.namespace, "counter", "out")
        pub = g.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
        speakers.Voice(g.session, g.namespace, "counter")  # a buggy producer, not a stranger
        for i in range(10_000):
            pub.put(rng.bytes(int(rng.integers(0, 200))), source_info=zenoh.SourceInfo(pub.id, i))
        # batches (runtime.batching): one cut short, one with garbage beside a good message
        good = codec.encode(Count(value=123457))
        pub.put(codec.encode_batch([good, good])[:-9], source_info=zenoh.SourceInfo(pub.id, 10_000))
        pub.put(codec.encode_batch([b"TF\x01garbage", good]), source_info=zenoh.SourceInfo(pub.id, 10_001))
        pub.put(codec.encode(Count(value=123456)), source_info=zenoh.SourceInfo(pub.id, 10_002))
        after = g.next_stats(
            "relay",
            timeout=20,
            where=lambda s: (
                s.inputs["in"].decode_errors >= 10_002
                and s.outputs["out"].messages > before.outputs["out"].messages + 5
            ),
        )
        assert after.inputs["in"].decode_errors == 10_002  # each malformed message counted once
        assert after.pid == before.pid and after.restarts == 0
        # the burst is logged as its first message, then as a count of the rest
        g.wait_line(r"\[\s*relay\] .*input in: \.\.\. and \d+ more malformed message\(s\) in the last \d+ s")
        lines = g.output().splitlines()
        assert sum("input in: dropped a malformed message" in line for line in lines) == 1
        more = [re.search(r"and (\d+) more malformed", line) for line in lines]
        assert sum(int(m.group(1)) for m in more if m) == 10_001
    values = [json.loads(line)["value"] for line in (tmp_path / "v.jsonl").read_text().splitlines()]
    assert 123456 in values  # the valid message after the garbage went through
    assert values.count(123457) == 1  # and the good one of the half-bad batch


def test_a_flat_out_lossless_stream_goes_in_batches_and_loses_nothing(tmp_path):
    """runtime.batching end to end: a counter flat out into a lossless relay puts its messages
    several to a sample, numbered by their first; the sink gets every value once and in order."""
    out = tmp_path / "v.jsonl"
    flow = write(
        tmp_path,
        f"""
name: batches
operators:
  - id: counter
    uses: runtime.builtins:Counter
    params: {{count: -1, rate_hz: 0}}
  - id: relay
    uses: runtime.builtins:Relay
    inputs: {{in: {{source: counter/out, queue_policy: block}}}}
  - id: sink
    uses: runtime.builtins:FileSink
    inputs: {{in: {{source: relay/out, queue_policy: block}}}}
    params: {{path: "{out}"}}
""",
    )
    with RunningGraph(["run", str(flow)], unique_namespace()) as g:
        g.next_stats("sink", where=lambda s: s.inputs["in"].messages > 0)
        samples: queue.Queue[zenoh.Sample] = queue.Queue()
        sub = g.session.declare_subscriber(keys.data(g.namespace, "counter", "out"), samples.put)
        got = [samples.get(timeout=10) for _ in range(200)]
        sub.undeclare()
        g.signal(signal.SIGTERM)
        assert g.wait(30) == 0, g.output()
    payloads = [s.payload.to_bytes() for s in got]
    # how many depends on the machine's load (a counter starved for 0.5 ms sends its next alone)
    assert sum(codec.is_batch(p) for p in payloads) >= 20, [len(codec.messages(p)) for p in payloads]
    seqs = [[codec.decode(m).header.seq for m in codec.messages(p)] for p in payloads]
    assert [s.source_info.source_sn for s in got] == [s[0] for s in seqs]  # a put is numbered by its first
    flat = [n for s in seqs for n in s]
    assert flat == list(range(flat[0], flat[0] + len(flat)))  # consecutive: nothing between them lost
    values = [json.loads(line)["value"] for line in out.read_text().splitlines()]
    assert len(values) > flat[-1] and values == list(range(len(values)))


def test_a_stranger_cannot_speak_for_an_operator(tmp_path):
    """Data and an end of stream forged on counter's key by a session without counter's token are
    dropped and counted as foreign; the relay goes on with the real counter. Real samples carry
    their speaker's id and their schema as Zenoh encoding."""
    flow = write(tmp_path, FOREVER.format(out=tmp_path / "v.jsonl").replace("rate_hz: 50", "rate_hz: 20"))
    with RunningGraph(["run", str(flow)], unique_namespace()) as g:
        before = g.next_stats("relay", where=lambda s: s.outputs["out"].messages > 0)
        key = keys.data(g.namespace, "counter", "out")
        real: queue.Queue[zenoh.Sample] = queue.Queue()
        sub = g.session.declare_subscriber(key, real.put)
        sample = real.get(timeout=10)
        sub.undeclare()
        assert str(sample.encoding) == "application/x-trailflow+msgpack;trailflow.Count/1"
        assert sample.source_info is not None and sample.source_info.source_id.zid is not None
        g.session.put(key, codec.encode(Count(value=999_999)))  # no source info at all
        pub = g.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
        pub.put(codec.encode(Count(value=999_998)), source_info=zenoh.SourceInfo(pub.id, 0))  # not a speaker
        pub.put(codec.encode(EndOfStream(operator="counter")), source_info=zenoh.SourceInfo(pub.id, 1))
        after = g.next_stats(
            "relay",
            timeout=20,
            where=lambda s: (
                s.inputs["in"].foreign >= 3 and s.outputs["out"].messages > before.outputs["out"].messages + 5
            ),
        )
        assert after.inputs["in"].foreign == 3
        assert after.inputs["in"].decode_errors == 0
        assert after.pid == before.pid and after.state == "running"
        g.wait_line(r"\[\s*relay\] .*dropped 2 message\(s\) for counter from session [0-9a-f]+, which does not speak")
    values = [json.loads(line)["value"] for line in (tmp_path / "v.jsonl").read_text().splitlines()]
    assert not {999_999, 999_998} & set(values)


def test_a_slow_lossless_consumer_pauses_its_producer_and_loses_nothing(tmp_path):
    """`block` back-pressure: the consumer's queue stays near queue_size, the source waits in send()."""
    out = tmp_path / "values.jsonl"
    flow = write(
        tmp_path,
        f"""
name: backpressure
operators:
  - id: counter
    uses: runtime.builtins:Counter
    params: {{count: 300, rate_hz: 0, payload_bytes: 100000}}
  - id: relay
    uses: runtime.builtins:Relay
    inputs: {{in: {{source: counter/out, queue_policy: block, queue_size: 4}}}}
    params: {{delay_s: 0.01}}
  - id: sink
    uses: runtime.builtins:FileSink
    inputs: {{in: {{source: relay/out, queue_policy: block}}}}
    params: {{path: "{out}"}}
""",
    )
    with RunningGraph(["run", str(flow)], unique_namespace()) as g:
        # unpaced, the counter would put all 300 messages (30 MB) in the relay's queue in well under a second
        seen = [g.next_stats("relay", timeout=30).inputs["in"].queue_depth for _ in range(2)]
        final = g.next_stats("counter", timeout=30, where=lambda s: s.outputs["out"].messages == 300)
        assert g.wait(60) == 0, g.output()
    assert max(seen) <= 4, seen  # never more than queue_size: the producer sends on credit
    assert final.outputs["out"].waited_s > 0.5  # the source was held back for most of the relay's 3 s
    values = [json.loads(line)["value"] for line in out.read_text().splitlines()]
    assert values == list(range(300))


def test_small_messages_run_ahead_of_a_slow_lossless_consumer_by_a_bounded_window(tmp_path):
    """Small messages are credited by bytes (runtime.flow): the producer may be more than queue_size
    ahead, so round trips do not pace it, but never more than MAX_AHEAD: a consumer at 2.5 ms a
    message still holds a flat-out counter back, and its queue stays bounded."""
    flow = write(
        tmp_path,
        """
name: smallcredit
operators:
  - id: counter
    uses: runtime.builtins:Counter
    params: {count: -1, rate_hz: 0}
  - id: relay
    uses: runtime.builtins:Relay
    inputs: {in: {source: counter/out, queue_policy: block, queue_size: 4}}
    params: {delay_s: 0.0025}
""",
    )
    with RunningGraph(["run", str(flow)], unique_namespace()) as g:
        depths, ahead = [], []
        for _ in range(2):
            sent = g.next_stats("counter", timeout=30)
            received = g.next_stats("relay", timeout=30).inputs["in"]
            depths.append(received.queue_depth)
            ahead.append(sent.outputs["out"].messages - received.messages)
    assert max(depths) > 4, depths  # beyond queue_size: the byte window is open
    assert max(depths) <= MAX_AHEAD and max(ahead) <= MAX_AHEAD, (depths, ahead)
    assert sent.outputs["out"].waited_s > 1.0  # held back, not buffering without bound
