"""``trailflow up`` and ``trailflow run``: a machine's router plus its supervised operators.

The launcher process is the machine's Zenoh router (opened from Python in router mode). Besides
the endpoints in ``machines:``, it always listens on a private loopback port that its own
operators connect to, so local traffic never depends on the inter-machine links.
"""

from __future__ import annotations

import json
import signal
import sys
import tempfile
import threading
from dataclasses import asdict, dataclass, field
from pathlib import Path

import zenoh
from zenoh import ext

from runtime import codec, dataflow, failures, flatten, keys, validate, zenohcfg
from runtime.messages import LauncherEvent, Stats
from runtime.supervisor import Supervisor

EVENT_HISTORY = 200  # launcher events kept for monitors that join later


@dataclass
class LaunchOptions:
    overrides: dataflow.Overrides = field(default_factory=dataflow.Overrides)
    namespace: str | None = None
    listen: list[str] = field(default_factory=list)  # extra router endpoints (e.g. for a monitor)
    ready_timeout_s: float | None = None
    grace_s: float = 10.0
    progress: bool = True
    on_failure: str | None = None  # overrides the dataflow's `on_failure`


def prepare(path: str, options: LaunchOptions) -> tuple[validate.ResolvedDataflow, dict[str, flatten.OperatorRecord]]:
    """Load, override, validate and flatten a dataflow (raises DataflowError before anything runs)."""
    flow = dataflow.apply_overrides(dataflow.load(path), options.overrides)
    if options.namespace:
        flow.namespace = options.namespace
    if options.on_failure:
        flow.on_failure = options.on_failure
    resolved = validate.resolve(flow)
    return resolved, flatten.build(resolved)


class Launcher:
    def __init__(
        self,
        resolved: validate.ResolvedDataflow,
        records: list[flatten.OperatorRecord],
        listen: list[str],
        connect: list[str],
        router_extra: dict,
        options: LaunchOptions,
        ready_timeout_s: float,
        persistent: bool = False,
        out=sys.stdout,
        machine: str = dataflow.LOCAL_MACHINE,
    ):
        self.resolved = resolved
        self.machine = machine
        self.namespace = resolved.flow.namespace
        self.records = records
        self.listen = ["tcp/127.0.0.1:0", *listen, *options.listen]
        self.connect = connect
        self.router_extra = router_extra
        self.options = options
        self.on_failure = resolved.flow.on_failure
        self.ready_timeout_s = ready_timeout_s
        self.persistent = persistent  # `up`: the router stays until stopped, even with no operators left
        self.out = out
        self.stop_requested = threading.Event()
        self.progress: dict[str, float] = {}
        self.failures: list[failures.Failure] = []

    def say(self, text: str) -> None:
        self.out.write(f"trailflow: {text}\n")
        self.out.flush()

    def _on_stats(self, sample: zenoh.Sample) -> None:
        try:
            stats = codec.decode(sample.payload.to_bytes(), Stats)
        except codec.MessageError:
            return
        if stats.progress is not None:
            self.progress[stats.operator] = stats.progress

    def _print_progress(self) -> None:
        if self.options.progress and self.progress:
            parts = [f"{op} {100 * p:.0f}%" for op, p in sorted(self.progress.items())]
            self.say("progress: " + ", ".join(parts))

    def _record(self, op_id: str) -> flatten.OperatorRecord:
        return next(r for r in self.records if r.id == op_id)

    def _failed(self, event: LauncherEvent, stand_in: failures.StandIn) -> None:
        """An operator failed for good: note what it cuts short, and speak for it from now on."""
        rec = self._record(event.operator)
        self.failures.append(
            failures.Failure(
                rec.id,
                event.exit_code if event.exit_code is not None else 1,
                event.restarts,
                rec.restart,
                min(self.progress.values(), default=None),
                failures.downstream(self.resolved, rec.id),
            )
        )
        stand_in.failed(rec)

    def graph_json(self) -> str:
        """This launcher's operators and their wiring (keys, schemas, restart policy) for monitors."""
        ops = [{k: v for k, v in asdict(r).items() if k not in ("router", "ready_timeout_s")} for r in self.records]
        return json.dumps(
            {
                "dataflow": self.resolved.flow.name,
                "namespace": self.namespace,
                "machine": self.machine,
                "operators": ops,
            }
        )

    def run(self) -> int:
        router = zenoh.open(zenohcfg.router(self.listen, self.connect, self.router_extra))
        with tempfile.TemporaryDirectory(prefix="trailflow-") as tmp:
            try:
                bound = zenohcfg.bound_locators(router)
                local = next((b for b in bound if b.startswith("tcp/127.0.0.1:")), None)
                if local is None:
                    self.say(f"router did not report a loopback endpoint (got {bound})")
                    return 1
                self.say(f"namespace {self.namespace}; router listening on {', '.join(bound)}")
                for rec in self.records:
                    rec.router = local
                    rec.ready_timeout_s = self.ready_timeout_s
                events = ext.declare_advanced_publisher(
                    router, keys.events(self.namespace), cache=ext.CacheConfig(EVENT_HISTORY), publisher_detection=True
                )
                graph, graph_key = self.graph_json(), keys.graph(self.namespace, self.machine)
                graph_q = router.declare_queryable(graph_key, lambda q: q.reply(graph_key, graph))
                stats_sub = router.declare_subscriber(keys.stats(self.namespace), self._on_stats)
                stand_in = failures.StandIn(router, self.namespace)

                def on_event(event: LauncherEvent) -> None:
                    events.put(codec.encode(event))
                    if event.kind == "failed":
                        self._failed(event, stand_in)
                    elif event.kind == "exited" and event.exit_code == 0:
                        stand_in.finished(self._record(event.operator))

                sup = Supervisor(
                    self.records, Path(tmp), fail_fast=self.on_failure == "stop", out=self.out, on_event=on_event
                )

                def on_signal(*_: object) -> None:
                    self.stop_requested.set()
                    sup.wake()

                previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
                try:
                    sup.start()
                    clean = sup.wait(self.stop_requested, idle=self._print_progress)
                    if self.failures and self.on_failure == "stop":
                        self.say("stopping (on_failure: stop): sources first, then the rest")
                    elif self.persistent and not self.stop_requested.is_set():
                        self.say("no operators left running; the router stays up until stopped")
                        while not self.stop_requested.wait(1.0):  # timeout keeps signals prompt
                            pass
                finally:
                    if self.stop_requested.is_set():
                        self.say("stopping (sources first, then the rest)")
                    sup.stop(grace_s=self.options.grace_s)
                    for s, h in previous.items():
                        signal.signal(s, h)
                    stats_sub.undeclare()
                    graph_q.undeclare()
                    stand_in.close()
                if self.failures:
                    for failure in self.failures:
                        self.say(failure.cause(self.on_failure))
                    return 1
                if self.stop_requested.is_set():
                    return 0
                self.say("all operators finished" if clean else "stopped")
                return 0 if clean else 1
            finally:
                router.close()


def run(path: str, options: LaunchOptions | None = None, out=sys.stdout) -> int:
    """Every machine's operators on this machine, one local router; 0 when the graph drains."""
    options = options or LaunchOptions()
    resolved, records = prepare(path, options)
    timeout = options.ready_timeout_s if options.ready_timeout_s is not None else 120.0
    return Launcher(resolved, list(records.values()), [], [], {}, options, timeout, out=out).run()


def up(path: str, machine: str, options: LaunchOptions | None = None, out=sys.stdout) -> int:
    """One machine of a deployment: its router (endpoints from ``machines:``) and its operators."""
    options = options or LaunchOptions()
    resolved, records = prepare(path, options)
    flow = resolved.flow
    if machine not in flow.machines and not (machine == dataflow.LOCAL_MACHINE and not flow.machines):
        known = ", ".join(flow.machines) or "(none declared)"
        out.write(f"trailflow: unknown machine `{machine}`; machines: {known}\n")
        return 2
    m = flow.machines.get(machine, dataflow.Machine(machine))
    router_extra, warnings = zenohcfg.machine_values(flow, machine) if machine in flow.machines else ({}, [])
    for text in warnings:
        out.write(f"trailflow: warning: {text}\n")
    mine = [r for r in records.values() if r.machine == machine]
    timeout = options.ready_timeout_s if options.ready_timeout_s is not None else 10.0
    return Launcher(
        resolved,
        mine,
        m.listen,
        m.connect,
        router_extra,
        options,
        timeout,
        persistent=True,
        out=out,
        machine=machine,
    ).run()
