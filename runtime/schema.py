"""The message schema, language-neutral: every registered message's fields, and how to decode the bytes.

Message modules register through the ``trailflow.messages`` entry point group (each value a
module that defines messages with :func:`runtime.messages.message`), so that tools decode any
installed package's messages without the runtime importing it by name. ``trailflow schema``
prints :func:`schema` as text or JSON; docs/messages.md is :func:`markdown`.
"""

from __future__ import annotations

import dataclasses
import importlib
import inspect
import json
import logging
import re
import types
import typing
from importlib.metadata import entry_points
from typing import Any

import numpy as np

from runtime.messages import Array, Header, message_type, registered_schemas

GROUP = "trailflow.messages"
log = logging.getLogger("trailflow.schema")

RECIPE = [
    "Each sample is: b'TF' | u8 format (1) | u8 reserved | u32 little-endian envelope length n | envelope "
    "(n bytes) | zero padding to a multiple of 8 bytes | array buffers.",
    "The envelope is msgpack: [schema (str), version (int), seq (int), stamp_ns (int), body (map)]; body maps "
    "field names to values, nested structs are maps, tuples are msgpack arrays.",
    "An ndarray is msgpack ext type 1 whose data is msgpack [dtype (numpy dtype string, e.g. '<f8'), shape "
    "(list), offset, nbytes]: its C-ordered bytes are at (start of the array buffers) + offset.",
    "The array buffers start at 8 + n rounded up to a multiple of 8. stamp_ns is the capture time (ns since "
    "the Unix epoch) of the frame the message derives from.",
    "A sample may instead be a batch of messages from a fast producer: b'TF' | u8 format (2) | u8 reserved | "
    "u32 count k | k u32 lengths | zero padding to a multiple of 8 bytes | k messages, each as above and "
    "followed by zero padding to a multiple of 8 bytes.",
]
_ENCODING = "application/x-trailflow+msgpack"


def load_message_modules() -> list[str]:
    """Import every module registered under ``trailflow.messages`` (a broken one is logged and
    skipped); the modules whose messages the schema describes, the runtime's first."""
    loaded = ["runtime.messages"]
    for ep in sorted(entry_points(group=GROUP), key=lambda e: e.name):
        try:
            importlib.import_module(ep.value)
            loaded.append(ep.value)
        except Exception as exc:
            log.warning("message module %s (%s) not loaded: %s", ep.name, ep.value, exc)
    return loaded


def encoding(schema: str, version: int) -> str:
    """The Zenoh encoding of a message's samples, e.g. ``application/x-trailflow+msgpack;trailflow.GridMap/1``."""
    return f"{_ENCODING};{schema}/{version}"


def port_encoding(schema: str) -> str:
    """The encoding of an output port's samples (a generic port, of no one schema: the bare format)."""
    cls = message_type(schema) if schema else None
    return encoding(cls.SCHEMA, cls.VERSION) if cls is not None else _ENCODING


def _type_name(hint: Any, structs: dict[str, type]) -> str:
    """A language-neutral name for a field's type; nested dataclasses are collected into ``structs``."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is typing.Annotated:
        return _type_name(args[0], structs)
    if origin in (typing.Union, types.UnionType):
        inner = [_type_name(a, structs) for a in args if a is not type(None)]
        return " | ".join(inner) + (" | null" if type(None) in args else "")
    if origin is list:
        return f"list[{_type_name(args[0], structs) if args else 'any'}]"
    if origin is tuple:
        return f"array[{', '.join(_type_name(a, structs) for a in args)}]"
    if origin is dict:
        return f"map[{_type_name(args[0], structs)}, {_type_name(args[1], structs)}]"
    if isinstance(hint, type) and dataclasses.is_dataclass(hint):
        structs.setdefault(hint.__name__, hint)
        return hint.__name__
    names = {int: "int", float: "float", str: "str", bool: "bool", bytes: "bytes", np.ndarray: "ndarray"}
    return names.get(hint, "any")


def _comments(cls: type) -> dict[str, str]:
    """The trailing ``# comment`` of each field line in the class's source, which documents it."""
    try:
        source = inspect.getsource(cls)
    except (OSError, TypeError):
        return {}
    found: dict[str, str] = {}
    for m in re.finditer(r"^\s+(\w+)\s*:[^#\n]*#\s*(.+)$", source, re.MULTILINE):
        found.setdefault(m.group(1), m.group(2).strip())
    return found


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default if isinstance(f.default, (int, float, str, bool, type(None))) else repr(f.default)
    if f.default_factory is not dataclasses.MISSING:
        value = f.default_factory()
        if isinstance(value, np.ndarray):
            return f"empty {value.dtype} {list(value.shape)}"
        return value if isinstance(value, (list, dict)) and not value else repr(value)
    return None


def _fields(cls: type, structs: dict[str, type]) -> list[dict[str, Any]]:
    hints = typing.get_type_hints(cls, include_extras=True)
    docs = _comments(cls)
    out = []
    for f in dataclasses.fields(cls):
        if f.name == "header":
            continue
        hint = hints.get(f.name, Any)
        entry: dict[str, Any] = {"name": f.name, "type": _type_name(hint, structs)}
        meta = [m for m in getattr(hint, "__metadata__", ()) if isinstance(m, Array)]
        if meta:
            entry |= {
                "dtype": meta[0].dtype,
                "shape": list(meta[0].shape),
                "unit": meta[0].unit,
                "frame": meta[0].frame,
            }
        entry["required"] = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        if not entry["required"]:
            entry["default"] = _default(f)
        entry["doc"] = docs.get(f.name, "")
        out.append(entry)
    return out


def _doc(cls: type) -> str:
    own = cls.__dict__.get("__doc__") or ""
    return inspect.cleandoc(own)


def schema() -> dict[str, Any]:
    """Every message of the runtime and of the registered message modules, and the structs they nest."""
    modules = set(load_message_modules())
    structs: dict[str, type] = {}
    messages = []
    for name, cls in sorted(registered_schemas().items()):
        if cls.__module__ not in modules:  # defined elsewhere (a test, a script): not part of the schema
            continue
        messages.append(
            {
                "schema": name,
                "version": cls.VERSION,
                "module": cls.__module__,
                "encoding": encoding(name, cls.VERSION),
                "doc": _doc(cls),
                "fields": _fields(cls, structs),
            }
        )
    described: dict[str, Any] = {}
    while len(described) < len(structs):  # nested structs may nest others
        for name, cls in sorted(structs.items()):
            if name not in described and cls is not Header:
                described[name] = {"module": cls.__module__, "doc": _doc(cls), "fields": _fields(cls, structs)}
    return {"format": RECIPE, "messages": messages, "structs": described}


def _row(f: dict[str, Any]) -> str:
    shape = f"`({', '.join(map(str, f['shape']))})` {f['dtype']}" if "shape" in f else ""
    default = "" if f["required"] else f"`{json.dumps(f['default'])}`"
    cells = [f"`{f['name']}`", f"`{f['type']}`", shape, f.get("unit", ""), f.get("frame", ""), default, f["doc"]]
    return "| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |"


def markdown(s: dict[str, Any]) -> str:
    """The schema as the Markdown of docs/messages.md."""
    head = "| field | type | shape, dtype | unit | frame | default | meaning |\n|---|---|---|---|---|---|---|"
    lines = [
        "# Messages",
        "",
        "Generated by `trailflow schema --markdown` from the message dataclasses; do not edit by hand",
        "(`tests/runtime/test_schema.py` checks it is up to date). `trailflow schema --json` prints the",
        "same for programs.",
        "",
        "## Decoding without trailflow",
        "",
        *(f"{i}. {step}" for i, step in enumerate(s["format"], 1)),
        "",
        "A field absent from a body takes its default. Each put's Zenoh encoding names the schema and",
        f"version, e.g. `{encoding('trailflow.GridMap', 1)}`.",
        "",
        "## Messages",
        "",
    ]
    for m in s["messages"]:
        lines += [f"### {m['schema']} (version {m['version']})", "", f"`{m['module']}`. {m['doc']}".strip(), ""]
        lines += [head, *(_row(f) for f in m["fields"]), ""]
    lines += ["## Structs", "", "Nested in the messages above, encoded as msgpack maps.", ""]
    for name, st in s["structs"].items():
        lines += [f"### {name}", "", f"`{st['module']}`. {st['doc']}".strip(), ""]
        lines += [head, *(_row(f) for f in st["fields"]), ""]
    return "\n".join(lines).rstrip() + "\n"


def text(s: dict[str, Any]) -> str:
    """A terminal listing: one block per message, one line per field."""
    out = []
    for m in s["messages"]:
        out.append(f"{m['schema']} v{m['version']}  ({m['module']})")
        for f in m["fields"]:
            shape = f" ({', '.join(map(str, f['shape']))}) {f['dtype']}" if "shape" in f else ""
            extra = ", ".join(x for x in (f.get("unit", ""), f.get("frame", "")) if x)
            note = "  " + "; ".join(x for x in (extra, f["doc"]) if x) if (extra or f["doc"]) else ""
            default = "" if f["required"] else f" = {json.dumps(f['default'])}"
            out.append(f"  {f['name']}: {f['type']}{shape}{default}{note}")
    out += ["", "structs: " + ", ".join(s["structs"]), "", "wire format:", *(f"  {x}" for x in s["format"])]
    return "\n".join(out)
