"""The web monitor's HTTP server: a page, its script, map tiles and the fleet as JSON.

Standard library only (asyncio streams; HTTP/1.1 GET/HEAD with keep-alive). Routes:

* ``/`` ``/app.js`` ``/style.css``: the page (plain JS + canvas, no CDN);
* ``/api/map``: the map's bounds and zoom range (``{"bounds": null}`` without ``--map``);
* ``/api/fleet?since=N``: every vehicle's summary and the track points newer than version N
  (the page polls it once a second);
* ``/tiles/Z/X/Y.png`` (or ``.jpg``): Web Mercator tiles warped from the GeoTIFF map.

It binds 127.0.0.1 by default: it has no authentication, so exposing it is a deliberate choice.
A request is answered only when its Host header names the server by an IP literal, a loopback
name (``localhost``) or a name given with ``--allow-host``; any other name gets 421, so a page
elsewhere cannot reach this one through a name re-bound to 127.0.0.1 (DNS rebinding).
"""

from __future__ import annotations

import asyncio
import ipaddress
import json
import logging
import re
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from http import HTTPStatus
from importlib import resources
from urllib.parse import parse_qs, urlsplit

from companion.monitor.fleet import FleetModel
from companion.monitor.tiles import MapTiles

log = logging.getLogger(__name__)

_STATIC = {
    "/": ("index.html", "text/html; charset=utf-8"),
    "/index.html": ("index.html", "text/html; charset=utf-8"),
    "/app.js": ("app.js", "text/javascript; charset=utf-8"),
    "/style.css": ("style.css", "text/css; charset=utf-8"),
}
_TILE_RE = re.compile(r"^/tiles/(\d{1,2})/(\d{1,8})/(\d{1,8})\.(png|jpg)$")
_MAX_HEADER_BYTES = 16 * 1024
_IDLE_S = 30.0
_LOOPBACK_NAMES = ("localhost", "localhost.localdomain")


def host_allowed(host_header: str, allowed: frozenset[str] = frozenset()) -> bool:
    """Whether a request's Host header (``name[:port]``, ``[v6]:port``) names this server as a
    browser on a re-bound name could not: an IP literal, a loopback name, or one of ``allowed``
    (lower case)."""
    host = host_header.strip().lower()
    if host.startswith("["):  # [v6] or [v6]:port
        name, bracket, _ = host[1:].partition("]")
        if not bracket:
            return False
    else:
        name = host.rsplit(":", 1)[0] if host.count(":") == 1 else host
    name = name.rstrip(".")
    if not name:
        return False
    try:
        ipaddress.ip_address(name)
        return True
    except ValueError:
        pass
    return name in _LOOPBACK_NAMES or name.endswith(".localhost") or name in allowed


class WebMonitor:
    """Serves ``model`` (kept up to date by a FleetSubscriber) and ``tiles`` over HTTP."""

    def __init__(
        self,
        model: FleetModel,
        tiles: MapTiles | None,
        *,
        clock: Callable[[], float] = time.monotonic,
        allowed_hosts: frozenset[str] = frozenset(),
    ) -> None:
        self.model = model
        self.allowed_hosts = frozenset(h.lower().rstrip(".") for h in allowed_hosts)
        self.refused_hosts = 0
        self.tiles = tiles
        self._clock = clock
        self._server: asyncio.Server | None = None
        self._tile_worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix="tiles")
        self.requests = 0

    async def start(self, host: str = "127.0.0.1", port: int = 8080) -> int:
        """Listen on host:port (0 = any free port); returns the bound port."""
        self._server = await asyncio.start_server(self._serve, host, port,
                                                  limit=_MAX_HEADER_BYTES)
        return self._server.sockets[0].getsockname()[1]

    async def close(self) -> None:
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()
        self._tile_worker.shutdown(wait=False, cancel_futures=True)

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            while True:
                try:
                    head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), _IDLE_S)
                except (asyncio.IncompleteReadError, asyncio.LimitOverrunError, TimeoutError):
                    return
                keep_alive = await self._respond(head, writer)
                await writer.drain()
                if not keep_alive:
                    return
        except (ConnectionError, OSError):
            return
        finally:
            writer.close()

    async def _respond(self, head: bytes, writer: asyncio.StreamWriter) -> bool:
        self.requests += 1
        lines = head.decode("latin-1").split("\r\n")
        parts = lines[0].split(" ")
        headers = {k.strip().lower(): v.strip() for k, _, v in
                   (line.partition(":") for line in lines[1:] if line)}
        if len(parts) != 3 or not parts[2].startswith("HTTP/1."):
            self._send(writer, HTTPStatus.BAD_REQUEST, b"bad request\n", "text/plain", False)
            return False
        method, target, version = parts
        keep_alive = headers.get("connection", "").lower() != "close" and version == "HTTP/1.1"
        if method not in ("GET", "HEAD"):
            self._send(writer, HTTPStatus.METHOD_NOT_ALLOWED, b"GET only\n", "text/plain",
                       keep_alive, extra={"Allow": "GET, HEAD"})
            return keep_alive
        if not host_allowed(headers.get("host", ""), self.allowed_hosts):
            self.refused_hosts += 1
            self._send(writer, HTTPStatus.MISDIRECTED_REQUEST,
                       b"unknown Host: use an IP address, localhost or --allow-host NAME\n",
                       "text/plain", False)
            return False
        status, body, ctype, cache = await self._route(urlsplit(target))
        self._send(writer, status, body, ctype, keep_alive, cache=cache, head_only=method == "HEAD")
        return keep_alive

    async def _route(self, url) -> tuple[HTTPStatus, bytes, str, str]:
        path = url.path
        if path in _STATIC:
            name, ctype = _STATIC[path]
            data = resources.files("companion.monitor").joinpath("static", name).read_bytes()
            return HTTPStatus.OK, data, ctype, "no-cache"
        if path == "/api/fleet":
            try:
                since = int(parse_qs(url.query).get("since", ["0"])[0])
            except ValueError:
                return HTTPStatus.BAD_REQUEST, b"since must be an integer\n", "text/plain", ""
            snapshot = self.model.snapshot(since, self._clock())
            return HTTPStatus.OK, _json(snapshot), "application/json", "no-store"
        if path == "/api/map":
            info = self.tiles.info() if self.tiles is not None else {"bounds": None}
            return HTTPStatus.OK, _json(info), "application/json", "no-cache"
        match = _TILE_RE.match(path)
        if match and self.tiles is not None:
            z, x, y, fmt = int(match[1]), int(match[2]), int(match[3]), match[4]
            loop = asyncio.get_running_loop()
            data = await loop.run_in_executor(self._tile_worker, self.tiles.render, z, x, y, fmt)
            if data is not None:
                ctype = "image/png" if fmt == "png" else "image/jpeg"
                return HTTPStatus.OK, data, ctype, "max-age=3600"
        return HTTPStatus.NOT_FOUND, b"not found\n", "text/plain", ""

    @staticmethod
    def _send(
        writer: asyncio.StreamWriter,
        status: HTTPStatus,
        body: bytes,
        ctype: str,
        keep_alive: bool,
        *,
        cache: str = "",
        head_only: bool = False,
        extra: dict[str, str] | None = None,
    ) -> None:
        headers = {
            "Content-Type": ctype,
            "Content-Length": str(len(body)),
            "Connection": "keep-alive" if keep_alive else "close",
            "X-Content-Type-Options": "nosniff",
            **({"Cache-Control": cache} if cache else {}),
            **(extra or {}),
        }
        head = f"HTTP/1.1 {status.value} {status.phrase}\r\n" + "".join(
            f"{k}: {v}\r\n" for k, v in headers.items()) + "\r\n"
        writer.write(head.encode("latin-1") + (b"" if head_only else body))


def _json(value: object) -> bytes:
    return json.dumps(value, separators=(",", ":"), allow_nan=False).encode()
