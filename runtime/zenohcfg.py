"""Zenoh configurations for the three kinds of session trailflow opens.

Topology, as rmw_zenoh does it: one router per machine (the launcher), operator sessions in peer
mode that connect only to their local router and listen on loopback; the router's gossip lets local
peers link directly to each other, while traffic between machines goes router to router over the
endpoints declared in ``machines:``. Multicast scouting is off everywhere. Tools and the laptop
monitor are clients of any router.
"""

from __future__ import annotations

import json
from typing import Any

import zenoh


def _config(values: dict[str, Any]) -> zenoh.Config:
    cfg = zenoh.Config()
    for path, value in values.items():
        cfg.insert_json5(path, json.dumps(value))
    return cfg


def _common(extra: dict[str, Any] | None) -> dict[str, Any]:
    base = {
        "scouting/multicast/enabled": False,
        "scouting/gossip/enabled": True,
        "scouting/gossip/multihop": False,
    }
    base.update(extra or {})
    return base


def router(listen: list[str], connect: list[str], extra: dict[str, Any] | None = None) -> zenoh.Config:
    """The machine's router. The admin space is readable so the launcher can learn bound ports."""
    values = {
        "mode": "router",
        "listen/endpoints": listen,
        "connect/endpoints": connect,
        "adminspace/enabled": True,
        "adminspace/permissions": {"read": True, "write": False},
        "timestamping/enabled": {"router": True, "peer": True, "client": True},
    }
    return _config({**values, **_common(extra)})


def operator_session(router_endpoint: str) -> zenoh.Config:
    """An operator host: a peer linked to its local router, reachable by local peers only."""
    return _config({
        "mode": "peer",
        "connect/endpoints": [router_endpoint],
        "listen/endpoints": ["tcp/127.0.0.1:0"],
        **_common(None),
    })


def client(endpoints: list[str]) -> zenoh.Config:
    """A tool or the monitor: a client of one of the routers."""
    return _config({"mode": "client", "connect/endpoints": endpoints, **_common(None)})


def bound_locators(session: zenoh.Session) -> list[str]:
    """The endpoints a router session actually listens on (resolves ``:0`` ports)."""
    for reply in session.get(f"@/{session.zid()}/router", timeout=5.0):
        if reply.ok is not None:
            return list(json.loads(reply.ok.payload.to_string()).get("locators", []))
    return []
