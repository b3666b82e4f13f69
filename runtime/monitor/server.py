"""The dashboard's web server: one page, a websocket of state snapshots, panel images on demand.

The page is static HTML + plain JS (no build step). State (graph, operator rows, timeline, panel
versions) goes out on the websocket whenever it changed, at most ``PUSH_HZ`` times a second.
Images are pulled: the page asks for a panel when its version changed and only after the
previous image arrived, and a view renders at most ``RENDER_HZ`` times a second whatever the
number of pages, so a slow link never queues up frames.
"""

from __future__ import annotations

import asyncio
import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

from aiohttp import WSMsgType, web

from runtime.monitor.state import LiveState
from runtime.monitor.views import View

log = logging.getLogger("trailflow.monitor")

STATIC = Path(__file__).with_name("static")
PUSH_HZ = 5.0
RENDER_HZ = 3.0
TIMELINE_SENT = 100  # newest entries per push


@dataclass
class _Rendered:
    version: int = -1
    layers: frozenset | None = None
    at: float = 0.0
    image: bytes | None = None


@dataclass
class Dashboard:
    """Serves ``state`` to any number of pages."""

    state: LiveState
    _renders: dict[str, _Rendered] = field(default_factory=dict)
    _render_locks: dict[str, asyncio.Lock] = field(default_factory=dict)

    def app(self) -> web.Application:
        app = web.Application()
        app.router.add_get("/", self.index)
        app.router.add_get("/api/state", self.api_state)
        app.router.add_get("/panel/{name}", self.panel)
        app.router.add_get("/ws", self.websocket)
        app.router.add_static("/static/", STATIC)
        return app

    def _snapshot(self) -> dict:
        snap = self.state.snapshot()
        snap["timeline"] = snap["timeline"][-TIMELINE_SENT:]
        return snap

    async def index(self, request: web.Request) -> web.StreamResponse:
        return web.FileResponse(STATIC / "index.html")

    async def api_state(self, request: web.Request) -> web.Response:
        return web.json_response(self._snapshot())

    async def panel(self, request: web.Request) -> web.Response:
        name = request.match_info["name"]
        view = next((v for v in self.state.views if v.name == name), None)
        if view is None:
            raise web.HTTPNotFound(text=f"no panel {name!r}")
        raw = request.query.get("layers")
        layers = None if raw is None else frozenset(x for x in raw.split(",") if x)
        image = await self._render(view, layers)
        if image is None:
            raise web.HTTPNoContent()
        return web.Response(body=image, content_type=view.mime, headers={"Cache-Control": "no-store"})

    async def _render(self, view: View, layers: frozenset | None) -> bytes | None:
        """The view's picture, re-rendered only if it changed and not more than RENDER_HZ times a second."""
        lock = self._render_locks.setdefault(view.name, asyncio.Lock())
        async with lock:
            done = self._renders.setdefault(view.name, _Rendered())
            fresh = done.version == view.version and done.layers == layers
            too_soon = time.monotonic() - done.at < 1.0 / RENDER_HZ
            if done.image is not None and (fresh or too_soon):
                return done.image

            def draw() -> tuple[int, bytes | None]:
                with view.lock:
                    try:
                        return view.version, view.render(None if layers is None else set(layers))
                    except Exception:  # a view bug shows as an empty panel, not a dead server
                        log.exception("view %s failed to render", view.name)
                        return view.version, None

            version, image = await asyncio.get_running_loop().run_in_executor(None, draw)
            self._renders[view.name] = _Rendered(version, layers, time.monotonic(), image)
            return image

    async def websocket(self, request: web.Request) -> web.WebSocketResponse:
        ws = web.WebSocketResponse(heartbeat=10.0)
        await ws.prepare(request)
        reader = asyncio.ensure_future(self._drain(ws))
        sent = -1
        try:
            while not ws.closed and not reader.done():
                generation = self.state.generation
                if generation != sent:
                    await ws.send_str(json.dumps(self._snapshot(), default=str))
                    sent = generation
                await asyncio.sleep(1.0 / PUSH_HZ)
        except (ConnectionResetError, RuntimeError):
            pass  # the page went away mid-send
        finally:
            reader.cancel()
        return ws

    async def _drain(self, ws: web.WebSocketResponse) -> None:
        """Read (and ignore) what the page sends, so a closed page is noticed."""
        async for msg in ws:
            if msg.type == WSMsgType.ERROR:
                break


async def serve(state: LiveState, host: str, port: int, ready=lambda url: None) -> None:
    """Run the dashboard until cancelled; ``ready`` gets the URL once the port is bound."""
    runner = web.AppRunner(Dashboard(state).app(), access_log=None)
    await runner.setup()
    site = web.TCPSite(runner, host, port)
    await site.start()
    bound = runner.addresses[0][1] if runner.addresses else port
    ready(f"http://{host}:{bound}/")
    try:
        await asyncio.Event().wait()
    finally:
        await runner.cleanup()
