"""Flattened, self-contained records: everything one operator host needs, as JSON.

The launcher resolves the dataflow once and hands each host its record, so a host never
re-parses the YAML or imports other operators' classes.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from typing import Any

from runtime import keys
from runtime.dataflow import DEFAULT_LINGER_S, RestartPolicy
from runtime.operator import input_port
from runtime.validate import ResolvedDataflow


@dataclass
class InputRecord:
    port: str
    key: str
    schema: str
    source: str  # producing operator id
    queue_size: int
    queue_policy: str
    recover: int = 0  # history to re-fetch after a cut or restart (0: a plain, lossy-on-cut link)
    feedback: bool = False  # closes a loop: its end of stream is not waited for

    @property
    def source_port(self) -> str:
        """The producer's output port this input reads (the last part of its key)."""
        return self.key.rsplit("/", 1)[-1]


@dataclass
class OutputRecord:
    port: str
    key: str
    schema: str
    block: bool  # some consumer asked for a lossless (blocking) queue without recovery
    recover: int = 0  # messages cached for recovering consumers (0: plain publisher)
    consumers: list[str] = field(default_factory=list)  # who acknowledges the end of stream (feedback aside)
    plain_consumers: list[str] = field(default_factory=list)  # those of them that do not recover
    linger_s: float = 0.0  # how long a finished producer waits for those acknowledgements (runtime.end_acks)
    credit: dict[str, int] = field(default_factory=dict)  # lossless consumer -> its queue_size (runtime.flow)


@dataclass
class OperatorRecord:
    id: str
    uses: str
    machine: str
    namespace: str
    params: dict[str, Any]
    inputs: list[InputRecord]
    outputs: list[OutputRecord]
    restart: RestartPolicy
    consumers: list[str] = field(default_factory=list)  # operators fed directly by this one
    router: str = ""  # endpoint of the local router, filled in by the launcher
    ready_timeout_s: float = 30.0  # how long a source waits for its downstream to come up

    def to_json(self) -> str:
        return json.dumps(asdict(self))

    @classmethod
    def from_json(cls, text: str) -> OperatorRecord:
        d = json.loads(text)
        d["inputs"] = [InputRecord(**i) for i in d["inputs"]]
        d["outputs"] = [OutputRecord(**o) for o in d["outputs"]]
        d["restart"] = RestartPolicy(**d["restart"])
        return cls(**d)


def build(resolved: ResolvedDataflow) -> dict[str, OperatorRecord]:
    """One record per enabled operator, in dependency order (producers first)."""
    ns = resolved.flow.namespace
    recovering: dict[tuple[str, str], list] = {}
    credit: dict[tuple[str, str], dict[str, int]] = {}  # lossless consumers (a recovered link is one too)
    plain: dict[tuple[str, str], list[str]] = {}  # consumers neither recovering nor feedback
    for rop in resolved.operators.values():
        for link in rop.spec.inputs.values():
            if link.recover is None and not link.feedback:
                plain.setdefault((link.source, link.source_port), []).append(rop.id)
            if link.recover is not None:
                recovering.setdefault((link.source, link.source_port), []).append((rop.id, link.recover))
            if link.queue_policy == "block":
                credit.setdefault((link.source, link.source_port), {})[rop.id] = link.queue_size

    records: dict[str, OperatorRecord] = {}
    for op_id in resolved.order():
        rop = resolved.operators[op_id]
        inputs = []
        for port, link in rop.spec.inputs.items():
            schema = input_port(rop.cls.INPUTS[port]).type.SCHEMA
            inputs.append(
                InputRecord(
                    port,
                    keys.data(ns, link.source, link.source_port),
                    schema,
                    link.source,
                    link.queue_size,
                    link.queue_policy,
                    link.recover.history if link.recover else 0,
                    link.feedback,
                )
            )
        outputs = []
        for port in rop.outputs():
            rec = recovering.get((op_id, port), [])
            others = plain.get((op_id, port), [])
            lossless = credit.get((op_id, port), {})
            block = bool(lossless.keys() - {c for c, _ in rec})  # a lossless consumer that does not recover
            lingers = [r.linger_s for _, r in rec] + ([DEFAULT_LINGER_S] if others else [])
            outputs.append(
                OutputRecord(
                    port,
                    keys.data(ns, op_id, port),
                    rop.cls.OUTPUTS[port].SCHEMA,
                    block,
                    max((r.history for _, r in rec), default=0),
                    [c for c, _ in rec] + others,
                    others,
                    max(lingers, default=0.0),
                    lossless,
                )
            )
        records[op_id] = OperatorRecord(
            op_id,
            rop.spec.uses,
            rop.spec.machine,
            ns,
            rop.params,
            inputs,
            outputs,
            rop.spec.restart,
            resolved.consumers(op_id),
        )
    return records
