"""An operator that fails for good: the graph goes on without it or stops, and the cause is named once."""

from __future__ import annotations

import os
import signal

import psutil
import pytest

from runtime import dataflow, failures, validate
from runtime.dataflow import RestartPolicy
from runtime.problems import DataflowError
from tests.runtime.running import RunningGraph, alive_pid, unique_namespace

# The relay is never restarted; the counter runs long enough for it to be killed mid-stream.
GRAPH = """
name: dies
{on_failure}
operators:
  - id: counter
    uses: runtime.builtins:Counter
    params: {{count: {count}, rate_hz: 100}}
  - id: relay
    uses: runtime.builtins:Relay
    inputs: {{in: counter/out}}
    restart: never
  - id: sink
    uses: runtime.builtins:FileSink
    inputs: {{in: relay/out}}
    params: {{path: "{out}"}}
"""


def write(tmp_path, on_failure: str, count: int):
    p = tmp_path / "flow.yaml"
    line = f"on_failure: {on_failure}" if on_failure else ""
    p.write_text(GRAPH.format(on_failure=line, count=count, out=tmp_path / "v.jsonl"))
    return p


def test_the_cause_line_says_how_it_died_and_what_it_cut_short():
    f = failures.Failure("pfh", 1, 3, RestartPolicy("on-failure", 3), 0.45, ["fusion", "evaluate"])
    assert f.cause("continue") == (
        "`pfh` failed for good (exit code 1, 3 restarts, restart policy on-failure); the run went on "
        "without it, so what `fusion`, `evaluate` made of its output covers only 45 % of the input"
    )
    f = failures.Failure("camera", -9, 0, RestartPolicy("never"), None, [])
    assert (
        f.cause("stop")
        == "`camera` failed for good (killed by SIGKILL, restart policy never); the run was stopped (on_failure: stop)"
    )


def kill_relay(g: RunningGraph) -> list[int]:
    """SIGKILL the relay once values flow through it; the pids of the counter and the sink."""
    relay = g.next_stats("relay", where=lambda s: s.outputs["out"].messages > 0)
    others = [g.next_stats(op).pid for op in ("counter", "sink")]
    os.kill(relay.pid, signal.SIGKILL)
    return others


def test_on_failure_defaults_to_continue_and_is_checked(tmp_path):
    assert dataflow.parse("name: x\noperators: []\n").on_failure == "continue"
    assert dataflow.parse("name: x\non_failure: stop\noperators: []\n").on_failure == "stop"
    path = tmp_path / "flow.yaml"
    path.write_text("name: x\non_failure: stpo\noperators: []\n")
    with pytest.raises(DataflowError) as err:
        validate.resolve(dataflow.load(path))
    assert f"{path}:2:13: unknown on_failure `stpo` (did you mean `stop`?)" in str(err.value)


def test_with_continue_the_rest_finishes_and_the_cause_is_named_once(tmp_path):
    flow = write(tmp_path, "", count=400)  # the default
    with RunningGraph(["run", str(flow)], unique_namespace()) as g:
        kill_relay(g)
        assert g.wait(60) == 1, g.output()
        out = g.output()
    # the sink got the end of the dead relay's stream from the launcher, and finished
    assert (tmp_path / "v.jsonl.done").exists()
    cause = (
        "trailflow: `relay` failed for good (killed by SIGKILL, restart policy never); the run went on "
        "without it, so what `sink` made of its output covers only the input up to its failure"
    )
    assert out.count("failed for good") == 1 and cause in out.splitlines(), out
    assert out.splitlines()[-1] == cause
    assert "[counter] exited (exit code 0)" in out  # the source sent its whole stream


def test_with_stop_the_graph_stops_cleanly_and_leaves_no_process(tmp_path):
    flow = write(tmp_path, "stop", count=-1)  # a source that never ends by itself
    with RunningGraph(["run", str(flow)], unique_namespace()) as g:
        pids = kill_relay(g)
        assert g.wait(60) == 1, g.output()
        out = g.output()
    procs = [psutil.Process(p) for p in pids if alive_pid(p)]
    assert not procs, out
    assert (tmp_path / "v.jsonl.done").exists()  # the sink drained and finished
    cause = (
        "trailflow: `relay` failed for good (killed by SIGKILL, restart policy never); "
        "the run was stopped (on_failure: stop)"
    )
    assert out.count("failed for good") == 1 and out.splitlines()[-1] == cause, out


def test_the_command_line_overrides_the_file(tmp_path):
    flow = write(tmp_path, "continue", count=-1)
    with RunningGraph(["run", str(flow), "--on-failure", "stop"], unique_namespace()) as g:
        kill_relay(g)
        assert g.wait(60) == 1, g.output()
        assert "the run was stopped (on_failure: stop)" in g.output()


# A slow relay restarted on failure, then a file sink: killed, the relay's queued work and the end
# of stream behind it die with it, and only a fresh end lets the sink finish.
SLOW_CONSUMER = """
  - id: slow
    uses: runtime.builtins:Relay
    inputs: {{in: {link}}}
    params: {{delay_s: 0.5}}
    restart: {{policy: on-failure, backoff_s: 0.1}}
  - id: sink
    uses: runtime.builtins:FileSink
    inputs: {{in: slow/out}}
    params: {{path: "{out}"}}
"""


def write_with_slow_consumer(tmp_path, name: str, producers: str, link: str):
    p = tmp_path / "flow.yaml"
    p.write_text(f"name: {name}\noperators:{producers}" + SLOW_CONSUMER.format(link=link, out=tmp_path / "v.jsonl"))
    return p


@pytest.mark.parametrize("link", ["relay/out", "{source: relay/out, recover: true}"])
def test_a_consumer_restarted_after_its_producer_died_gets_the_end_of_stream_too(tmp_path, link):
    # recovered, the restarted consumer asks the dead relay for its history: the launcher answers
    # "nothing logged" at once, where the consumer would otherwise ask until its ready timeout (120 s)
    producers = """
  - id: counter
    uses: runtime.builtins:Counter
    params: {count: 300, rate_hz: 100}
  - id: relay
    uses: runtime.builtins:Relay
    inputs: {in: counter/out}
    restart: never
"""
    flow = write_with_slow_consumer(tmp_path, "dies-then-restarts", producers, link)
    with RunningGraph(["run", str(flow)], unique_namespace()) as g:
        relay = g.next_stats("relay", where=lambda s: s.outputs["out"].messages > 20)
        slow = g.next_stats("slow")
        os.kill(relay.pid, signal.SIGKILL)
        g.wait_line(r"\[\s*relay\] exited \(signal SIGKILL\)")
        os.kill(slow.pid, signal.SIGKILL)  # its queue still holds seconds of work, the end behind it
        assert g.wait(30) == 1, g.output()
        out = g.output()
    assert "restart 1/5" in out  # the slow relay came back after the relay had died for good
    assert (tmp_path / "v.jsonl.done").exists(), out
    assert out.splitlines()[-1].startswith("trailflow: `relay` failed for good (killed by SIGKILL")


def test_a_consumer_restarted_after_its_producer_finished_gets_the_end_of_stream_too(tmp_path):
    # a plain link: the counter's end of stream went out before the restarted relay subscribed, and
    # the counter has exited; the launcher ends the stream again for the relay when it comes up
    producers = """
  - id: counter
    uses: runtime.builtins:Counter
    params: {count: 20, rate_hz: 200}
"""
    flow = write_with_slow_consumer(
        tmp_path, "finishes-then-restarts", producers, "{source: counter/out, queue_size: 64}"
    )
    with RunningGraph(["run", str(flow)], unique_namespace()) as g:
        slow = g.next_stats("slow")
        g.wait_line(r"\[\s*counter\] exited \(exit code 0\)")
        os.kill(slow.pid, signal.SIGKILL)  # its queue still holds seconds of work, the end behind it
        assert g.wait(30) == 0, g.output()
        out = g.output()
    assert "restart 1/" in out, out
    assert (tmp_path / "v.jsonl.done").exists(), out
