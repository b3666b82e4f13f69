"""Views: the pictures of the dashboard, drawn from messages by schema name.

The runtime does not know what a map or a camera overlay looks like. A package that does
registers views under the entry point group ``trailflow.views``; each entry point is a callable
returning a list of :class:`View` instances. The monitor subscribes to every key whose schema
some view consumes (learned from the launchers' graphs), drops samples above the view's rate in
the Zenoh callback before decoding, and asks the view for an image only when a page wants one.
"""

from __future__ import annotations

import logging
import threading
from importlib.metadata import entry_points
from typing import Any

from runtime.messages import Message

log = logging.getLogger("trailflow.monitor")

GROUP = "trailflow.views"


class View:
    """One image panel of the dashboard, fed by messages of the schemas in ``schemas``.

    Subclasses set ``name``/``title``/``schemas`` and implement :meth:`update` (cheap: keep what
    is needed) and :meth:`render` (the costly drawing, called at most a few times a second).
    ``update`` and ``render`` are called under ``self.lock`` from different threads.
    """

    name: str = ""
    title: str = ""
    schemas: dict[str, float] = {}  # schema name -> most messages per second accepted per key (0: all)
    queries: tuple[str, ...] = ()  # @ctl names asked of every operator when the monitor starts
    mime: str = "image/jpeg"

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.version = 0  # bumped when the picture would change

    def update(self, key: str, msg: Message) -> list[dict[str, Any]]:
        """Take one message; return timeline events (``{"kind", "text"}``) it causes, if any."""
        raise NotImplementedError

    def layers(self) -> list[str]:
        """Names of the parts a page can toggle (empty: nothing to toggle)."""
        return []

    def render(self, layers: set[str] | None) -> bytes | None:
        """The picture (``mime`` bytes) with the given layers (None: all), or None if nothing yet."""
        raise NotImplementedError


def load_views() -> list[View]:
    """Instantiate the views of every installed ``trailflow.views`` entry point."""
    views: list[View] = []
    for ep in sorted(entry_points(group=GROUP), key=lambda e: e.name):
        try:
            views.extend(ep.load()())
        except Exception as exc:  # one broken plugin must not take the monitor down
            log.warning("views %s (%s) failed to load: %s", ep.name, ep.value, exc)
    return views


def by_schema(views: list[View]) -> dict[str, list[View]]:
    """Schema name -> the views that consume it."""
    table: dict[str, list[View]] = {}
    for v in views:
        for schema in v.schemas:
            table.setdefault(schema, []).append(v)
    return table
