"""The lossless links' credit reports (runtime/flow.py) under a host's two threads."""

import json
import threading

import zenoh

from runtime.flow import InputValve


def _session() -> zenoh.Session:
    cfg = zenoh.Config()
    for path, value in {
        "mode": "peer",
        "listen/endpoints": ["tcp/127.0.0.1:0"],
        "scouting/multicast/enabled": False,
    }.items():
        cfg.insert_json5(path, json.dumps(value))
    return zenoh.open(cfg)


def test_a_valve_closed_while_the_stats_thread_reports_raises_nothing():
    """The host's stats thread sends each valve's report every second and the host closes the
    valves as it stops: a close in the middle of a report crashed a slam host at shutdown
    (``RuntimeError: Already borrowed``), and a report after the close must be dropped."""
    session = _session()
    try:
        for _ in range(20):
            valve = InputValve(session, "flowtest", "producer", "out", "consumer", window=8)
            errors: list[BaseException] = []
            reporting = threading.Event()
            stop = threading.Event()

            def report_until_stopped(valve=valve, errors=errors, reporting=reporting, stop=stop):
                try:
                    while not stop.is_set():
                        valve.report()
                        reporting.set()
                except BaseException as exc:  # noqa: BLE001 - the test reports it
                    errors.append(exc)
                    reporting.set()

            thread = threading.Thread(target=report_until_stopped)
            thread.start()
            assert reporting.wait(10)
            valve.close()
            valve.handled(100, 64)  # the operator's thread after the close: dropped too
            stop.set()
            thread.join(10)
            assert not errors, errors
    finally:
        session.close()
