"""Recovered links on one machine: restarts in a chain, the journal and the output log.

No namespaces needed: the restart cases of runtime.recovery are about processes, not links.
"""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from types import SimpleNamespace

import pytest

from runtime import dataflow, flatten, validate
from runtime.recovery import GapGuard, Journal, OutputLog, _before_first_hole
from tests.runtime.deploy.flows import Tallied, operator_pid, wait_for
from tests.runtime.running import RunningGraph, unique_namespace

CHAIN = """
name: chain
operators:
  - id: events
    uses: runtime.builtins:Counter
    params: {{count: {n}, rate_hz: 40}}
  - id: mapper
    uses: runtime.builtins:Relay
    inputs: {{in: {{source: events/out, recover: true}}}}
    restart: {{policy: on-failure, backoff_s: 0.1}}
  - id: fusion
    uses: tests.runtime.deploy.ops:Tally
    inputs: {{in: {{source: mapper/out, recover: true}}}}
    params: {{path: {out}/fusion.json}}
    restart: {{policy: on-failure, backoff_s: 0.1}}
  - id: sink
    uses: runtime.builtins:FileSink
    inputs: {{in: {{source: mapper/out, recover: true}}}}
    params: {{path: {out}/sink.jsonl}}
    restart: {{policy: on-failure, backoff_s: 0.1}}
"""


def test_a_chain_of_restarts_loses_and_repeats_nothing(tmp_path):
    """The mapper, then the fusion (in-memory state: replayed) and the file sink (skipped) are killed."""
    n = 240
    flow = tmp_path / "chain.yaml"
    flow.write_text(CHAIN.format(n=n, out=tmp_path))
    with RunningGraph(["run", str(flow)], unique_namespace()) as g:
        fusion = tmp_path / "fusion.json"
        wait_for(fusion, "fusion gets data", lambda s: len(s.values) >= 40, 60, g.output)
        for op in ("mapper", "fusion", "sink"):
            os.kill(operator_pid(g, op), signal.SIGKILL)
            g.wait_line(rf"\[\s*{op}\] exited \(signal SIGKILL\); restart 1/", 10)
            g.wait_line(rf"\[\s*{op}\] INFO trailflow.host: input in: (caught up|replayed)", 20)
        assert g.wait(90) == 0, g.output()
    out = g.output()
    assert "replayed" in out  # the restarted fusion rebuilt its state from what was handled before
    assert Tallied.read(fusion).values == list(range(n))
    sunk = [json.loads(line)["value"] for line in (tmp_path / "sink.jsonl").read_text().splitlines()]
    assert sunk == list(range(n))


@pytest.mark.slow
def test_a_gap_longer_than_the_cache_is_filled_from_the_producers_log(tmp_path):
    """The fusion is frozen (SIGSTOP) while 5-message caches overflow many times over; zenoh-ext
    can re-fetch only the last five, the producer's log has the rest: 200 kB messages, which
    came back with holes when the history query could be dropped (message 75 was once handled
    right after 26).
    """
    n = 300
    flow = tmp_path / "chain.yaml"
    flow.write_text(
        CHAIN.format(n=n, out=tmp_path)
        .replace("rate_hz: 40", "rate_hz: 40, payload_bytes: 200000")  # more than socket buffers hold
        .replace("source: mapper/out, recover: true", "source: mapper/out, recover: {history: 5}")
    )
    with RunningGraph(["run", str(flow)], unique_namespace()) as g:
        fusion = tmp_path / "fusion.json"
        wait_for(fusion, "fusion gets data", lambda s: len(s.values) >= 20, 60, g.output)
        pid = operator_pid(g, "fusion")
        os.kill(pid, signal.SIGSTOP)
        sink = tmp_path / "sink.jsonl"
        try:  # while the others go on, far past fusion's cache of 5
            deadline = time.monotonic() + 60
            while (len(sink.read_text().splitlines()) if sink.exists() else 0) < 200:
                assert time.monotonic() < deadline, "the sink stopped while fusion was frozen:\n" + g.output()
                time.sleep(0.1)
        finally:
            os.kill(pid, signal.SIGCONT)
        g.wait_line(r"\[\s*fusion\] INFO trailflow.host: input in: caught up on [1-9]\d* of \d+ message", 30)
        assert g.wait(90) == 0, g.output()
    assert Tallied.read(fusion).values == list(range(n)), g.output()


def test_recover_links_build_cached_outputs_and_journaled_inputs():
    flow = dataflow.parse(CHAIN.format(n=10, out="/tmp"), "chain.yaml")
    records = flatten.build(validate.resolve(flow))
    out = {o.port: o for o in records["mapper"].outputs}["out"]
    assert out.recover == dataflow.DEFAULT_HISTORY and sorted(out.consumers) == ["fusion", "sink"]
    assert not out.block  # a dead link must not stall the producer: the cache makes drops good
    inp = records["fusion"].inputs[0]
    assert (inp.recover, inp.queue_policy) == (dataflow.DEFAULT_HISTORY, "block")


def test_journal_remembers_per_publisher_and_ignores_a_torn_line(tmp_path):
    path = tmp_path / "recover-in.log"
    j = Journal(path)
    assert j.admit(("a", 0)) and j.admit(("a", 1)) and not j.admit(("a", 1))
    for where in (("a", 0), ("a", 1), ("b", 0)):
        j.handled(where)
    j.close()
    with open(path, "a") as f:
        f.write("b ")  # killed mid-line, before the number
    f2 = Journal(path)
    assert f2.previous == {"a": 1, "b": 0}
    assert f2.handled_before(("a", 1)) and not f2.handled_before(("a", 2)) and not f2.handled_before(("c", 0))
    assert f2.admit(("a", 0))  # a new instance takes everything once, replayed or not


def test_output_log_reads_back_in_order_and_stops_at_a_torn_record(tmp_path):
    path = tmp_path / "history-out.log"
    log = OutputLog(path)
    records = [(("pub/1", i), bytes([i]) * (i + 1)) for i in range(5)]
    for where, payload in records:
        log.append(where, payload)
    log.close()
    assert list(OutputLog(path).records()) == records
    with open(path, "ab") as f:
        f.write(b"\x05\x00")  # a record cut short by a kill
    assert list(OutputLog(path).records()) == records
    restarted = OutputLog(path)  # the producer's next instance cuts the torn tail before appending
    restarted.append(("pub/2", 0), b"after")
    restarted.close()
    assert list(OutputLog(path).records()) == records + [(("pub/2", 0), b"after")]


def test_a_history_with_a_hole_is_cut_before_it():
    """A reply lost in transit must not let the consumer take message 3 after message 1."""
    records = [(("a", 0), b""), (("b", 0), b""), (("a", 1), b""), (("a", 3), b""), (("b", 1), b"")]
    assert _before_first_hole(records) == records[:3]
    assert _before_first_hole(records[:3]) == records[:3]


def test_a_restarted_producers_first_sample_makes_the_consumer_read_its_log():
    """Its predecessor's last puts can die with it in Zenoh's send queue after reaching its log
    (the chain test once lost message 40 so): the log has them, and is read before the new one's."""

    def sample(publisher: str, n: int) -> SimpleNamespace:
        return SimpleNamespace(
            source_info=SimpleNamespace(source_id=SimpleNamespace(zid=publisher, eid=1), source_sn=n)
        )

    handled: dict[str, int] = {}
    order: list[tuple[str, int]] = []
    delivered = threading.Event()

    def take(s: SimpleNamespace) -> None:
        key = f"{s.source_info.source_id.zid}/1"
        handled[key] = int(s.source_info.source_sn) + 1
        order.append((s.source_info.source_id.zid, int(s.source_info.source_sn)))
        if s.source_info.source_id.zid == "new":
            delivered.set()

    refills = []

    def refill() -> None:
        refills.append(len(order))
        if len(refills) == 2:  # the log: the old publisher's last put, which never arrived
            take(sample("old", 2))

    guard = GapGuard(take, refill, lambda pub: handled.get(pub, 0), lambda n: None)
    guard.refill_then_release()  # at start
    guard(sample("old", 0))
    guard(sample("old", 1))
    assert refills == [0]  # the same publisher, in order: no refill
    guard(sample("new", 0))
    assert delivered.wait(10)
    assert refills == [0, 2]
    assert order == [("old", 0), ("old", 1), ("old", 2), ("new", 0)]
