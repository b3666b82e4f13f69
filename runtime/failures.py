"""When an operator fails for good: its consumers are told its streams ended, and the cause is named.

An operator fails for good when it exits with an error (or a signal) and its restart policy will not
start it again (``never``, or its restarts are used up). The dataflow's ``on_failure`` says what the
run does then: ``continue`` (the rest of the graph finishes and writes what it has) or ``stop`` (the
launcher stops the graph as on SIGTERM). Either way the dead operator will send nothing more, so the
launcher sends the end-of-stream marker on its outputs in its place (its consumers would wait for it
forever), again whenever one of its consumers comes up later (a restarted consumer subscribes anew).
For its producers, it holds a liveliness token under ``@gone``: a producer that starts later does
not wait for it to come alive, and a finished one does not wait for it to acknowledge the end of
stream (:mod:`runtime.end_acks`). It answers history queries on its recovered outputs with "nothing
logged" (its log died with it; a consumer would ask until its ready timeout). The run's exit code
is non-zero, and its last line names the cause and what it cut short.

An operator that finished (ended its streams, exited 0) needs the same on its plain outputs only: a
consumer restarted after it left would wait for an end that was sent before it subscribed. (On a
recovered output the producer waits for its consumers' acknowledgements before it exits.)
"""

from __future__ import annotations

import signal
import threading
from dataclasses import dataclass

import zenoh

from runtime import codec, keys, recovery, speakers
from runtime.dataflow import RestartPolicy
from runtime.flatten import OperatorRecord, OutputRecord
from runtime.messages import EndOfStream
from runtime.validate import ResolvedDataflow


@dataclass
class Failure:
    """One operator that failed for good, and what the run's results therefore lack."""

    operator: str
    exit_code: int
    restarts: int
    restart: RestartPolicy
    progress: float | None  # share of the input the sources had sent when it failed, if they report it
    downstream: list[str]  # operators that read, directly or not, what it made

    def cause(self, on_failure: str) -> str:
        """The one line that names the cause, for the end of the run."""
        code = self.exit_code
        how = f"exit code {code}"
        if code < 0:
            try:
                how = f"killed by {signal.Signals(-code).name}"
            except ValueError:
                how = f"killed by signal {-code}"
        policy = f"restart policy {self.restart.policy}"
        if self.restarts:
            policy = f"{self.restarts} restarts, {policy}"
        head = f"`{self.operator}` failed for good ({how}, {policy})"
        share = f"{100 * self.progress:.0f} %" if self.progress is not None else None
        if on_failure == "stop":
            return f"{head}; the run was stopped (on_failure: stop)" + (f" at {share} of the input" if share else "")
        if not self.downstream:
            return f"{head}; the run went on without it"
        names = ", ".join(f"`{d}`" for d in self.downstream)
        upto = f"only {share} of the input" if share else "only the input up to its failure"
        return f"{head}; the run went on without it, so what {names} made of its output covers {upto}"


def downstream(resolved: ResolvedDataflow, op_id: str) -> list[str]:
    """Every operator fed, directly or through others, by ``op_id``, in dependency order."""
    reached: set[str] = set()
    todo = [op_id]
    while todo:
        for c in resolved.consumers(todo.pop()):
            if c not in reached and c != op_id:
                reached.add(c)
                todo.append(c)
    return [o for o in resolved.order() if o in reached]


class StandIn:
    """Speaks for the launcher's operators that failed for good (ends their streams, marks them gone)
    and for those that finished (ends their plain streams again for consumers that come up later)."""

    def __init__(self, session: zenoh.Session, namespace: str):
        self._session = session
        self._namespace = namespace
        self._ended: dict[str, tuple[list[OutputRecord], list[str]]] = {}  # by operator: outputs, consumers
        self._gone: list[zenoh.LivelinessToken] = []  # producers waiting for their consumers skip these
        self._voices: list[speakers.Voice] = []  # consumers take the end of stream from this session
        self._histories: list[zenoh.Queryable] = []  # "present, nothing logged" for its recovered outputs
        self._publishers: dict[str, zenoh.Publisher] = {}  # by key
        self._sn = 0  # numbers the puts' source info: Zenoh may drop a repeated number as a duplicate
        self._lock = threading.Lock()
        self._tokens = session.liveliness().declare_subscriber(keys.alive(namespace), self._on_token)

    def failed(self, rec: OperatorRecord) -> None:
        """``rec``'s operator will not run again: end its outputs; its ``@gone`` token releases its producers."""
        self._gone.append(self._session.liveliness().declare_token(keys.gone(self._namespace, rec.machine, rec.id)))
        for o in rec.outputs:
            if o.recover:  # its log died with it: a consumer asking for it must not wait its ready timeout
                self._histories.append(recovery.stand_in_history(self._session, self._namespace, rec.id, o.port))
        self._speak_for(rec, rec.outputs)
        self._end(rec.id)

    def finished(self, rec: OperatorRecord) -> None:
        """``rec``'s operator ended its streams and exited: end its plain outputs for consumers that come
        up later. Not now: its own end went out already, and a second one would reach every recorder
        and monitor (a consumer that came up between that end and the exit is not covered)."""
        plain = [o for o in rec.outputs if not o.recover]
        if plain:
            self._speak_for(rec, plain)

    def _speak_for(self, rec: OperatorRecord, outputs: list[OutputRecord]) -> None:
        with self._lock:
            self._ended[rec.id] = (outputs, rec.consumers)
        self._voices.append(speakers.Voice(self._session, self._namespace, rec.id))
        for o in outputs:
            self._publishers[o.key] = self._session.declare_publisher(
                o.key, congestion_control=zenoh.CongestionControl.BLOCK
            )

    def _end(self, op_id: str) -> None:
        eos = codec.encode(EndOfStream(operator=op_id))
        with self._lock:
            outputs = self._ended[op_id][0]
        for o in outputs:
            pub = self._publishers[o.key]
            with self._lock:
                self._sn += 1
                info = zenoh.SourceInfo(pub.id, self._sn)
            pub.put(eos, source_info=info)

    def _on_token(self, sample: zenoh.Sample) -> None:
        """A consumer of a dead or finished operator that comes up (restarted) gets its end of stream too."""
        if sample.kind != zenoh.SampleKind.PUT:
            return
        operator = keys.split_alive(str(sample.key_expr))[1]
        with self._lock:
            feeding = [op_id for op_id, (_, consumers) in self._ended.items() if operator in consumers]
        for op_id in feeding:
            self._end(op_id)

    def close(self) -> None:
        self._tokens.undeclare()
        for token in self._gone:
            token.undeclare()
        for pub in self._publishers.values():
            pub.undeclare()
        for history in self._histories:
            history.undeclare()
        for voice in self._voices:
            voice.close()
