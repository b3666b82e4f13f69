"""Zenoh key expressions of a trailflow namespace (one place, so tools and hosts agree)."""

from __future__ import annotations

ROOT = "trailflow"


def data(namespace: str, operator: str, port: str) -> str:
    return f"{ROOT}/{namespace}/{operator}/{port}"


def alive(namespace: str, machine: str = "*", operator: str = "*") -> str:
    return f"{ROOT}/{namespace}/@alive/{machine}/{operator}"


def gone(namespace: str, machine: str = "*", operator: str = "*") -> str:
    """Liveliness tokens the launcher holds for its operators that failed for good (runtime.failures)."""
    return f"{ROOT}/{namespace}/@gone/{machine}/{operator}"


def speaker(namespace: str, operator: str = "*", zid: str = "*") -> str:
    """Liveliness token of a session that may publish on ``operator``'s data keys (runtime.speakers)."""
    return f"{ROOT}/{namespace}/@speaker/{operator}/{zid}"


def stats(namespace: str, operator: str = "*") -> str:
    return f"{ROOT}/{namespace}/@stats/{operator}"


def ctl(namespace: str, operator: str, name: str) -> str:
    return f"{ROOT}/{namespace}/@ctl/{operator}/{name}"


def events(namespace: str) -> str:
    """Launcher events (starts, exits, restarts) for the monitor's timeline."""
    return f"{ROOT}/{namespace}/@events"


def graph(namespace: str, machine: str = "*") -> str:
    """Queryable of a launcher: the resolved graph of its machine as JSON, for monitors and tools."""
    return f"{ROOT}/{namespace}/@graph/{machine}"


def ack(namespace: str, producer: str, port: str, consumer: str = "*") -> str:
    """A consumer's acknowledgement that a producer's stream on ``port`` has ended there (runtime.end_acks)."""
    return f"{ROOT}/{namespace}/@ack/{producer}/{port}/{consumer}"


def history(namespace: str, producer: str, port: str) -> str:
    """Queryable of a producer: every message it published on a recovered output in this run."""
    return f"{ROOT}/{namespace}/@history/{producer}/{port}"


def split_data(key: str) -> tuple[str, str, str] | None:
    """``(namespace, operator, port)`` of a data key, None for any other key."""
    parts = key.split("/")
    if len(parts) != 4 or parts[0] != ROOT or any(p.startswith("@") for p in parts[1:]):
        return None
    return parts[1], parts[2], parts[3]


def split_alive(key: str) -> tuple[str, str]:
    """``(machine, operator)`` of a liveliness key."""
    parts = key.split("/")
    return parts[-2], parts[-1]


def flow(namespace: str, producer: str, port: str, consumer: str = "*") -> str:
    """A lossless consumer's credit reports to the producer of one of its inputs (back-pressure)."""
    return f"{ROOT}/{namespace}/@flow/{producer}/{port}/{consumer}"
