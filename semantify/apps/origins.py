"""Which browser pages may drive the sliders: the Origin check of the websocket handshake.

viser serves the page and its websocket on one port and accepts any page's websocket; whoever
holds it moves every slider and presses *save*. :class:`OriginPolicy` decides, and
:func:`origin_checked` puts it in front of viser's handshake (see ``docs/security.md``).
"""

from __future__ import annotations

import contextlib
import logging
import socket
from collections.abc import Sequence
from typing import Any

from semantify.errors import InputError

#: where the server reports a client's message it cannot read: one line each, it keeps serving
LOG = logging.getLogger("semantify.sliders")


def one_line(exc: BaseException) -> str:
    """``TypeName: message`` on one line, at most 300 characters (a client chose the message)."""
    text = " ".join(f"{type(exc).__name__}: {exc}".split())
    return text if len(text) <= 300 else text[:297] + "..."


def _log_task_error(_loop, context: dict) -> None:
    """The event loop's handler for a failed task (viser dispatches each client message as one):
    one line in the log instead of asyncio's traceback."""
    exc = context.get("exception")
    LOG.warning("sliders: a client's message was not applied (%s)",
                one_line(exc) if exc is not None else " ".join(str(context.get("message", "")).split())[:300])


def guarded(handler):
    """viser's connection handler, for which a client's unreadable message (not msgpack, not a
    known message, values of the wrong type) ends that client's connection with one log line,
    never a traceback on the server's terminal; other clients are served on."""

    async def handle(connection):
        import asyncio

        loop = asyncio.get_running_loop()
        if loop.get_exception_handler() is not _log_task_error:
            loop.set_exception_handler(_log_task_error)
        try:
            await handler(connection)
        except Exception as exc:  # noqa: BLE001 - a client's message, reported in one line
            LOG.warning("sliders: closed a client's connection: its message could not be read (%s)", one_line(exc))

    return handle


class OriginPolicy:
    """Which browser pages may open the sliders' websocket (see ``docs/security.md``).

    A page of another site must not drive the sliders or the save button: a websocket handshake
    is accepted only when its ``Origin`` is the server itself (same host name and port as the
    ``Host`` it asked for) or one the user allowed (``allow``; ``"*"`` allows any). The ``Host``
    must be an IP address, ``localhost`` or this machine's name (or an allowed origin's host),
    so a DNS-rebinding name that points at this machine is refused too. A client without an
    ``Origin`` (a script, not a browser page) is accepted.
    """

    def __init__(self, port: int, allow: Sequence[str] = ()):
        self.port = int(port)
        self.any = "*" in allow
        self.allow = {self._normal(o) for o in allow if o != "*"}
        names = {"localhost", socket.gethostname().lower(), socket.getfqdn().lower()}
        self.hosts = names | {self._split(o)[1] for o in self.allow}

    @staticmethod
    def _split(origin: str) -> tuple[str, str, int | None]:
        from urllib.parse import urlsplit

        try:
            parts = urlsplit(origin)
            return parts.scheme.lower(), (parts.hostname or "").lower(), parts.port
        except ValueError:
            return "", "", None

    def _normal(self, origin: str) -> str:
        scheme, host, port = self._split(origin.strip())
        if scheme not in ("http", "https") or not host:
            raise InputError(f"--allow-origin {origin!r}: write a page's origin, e.g. http://lab-machine:8080, or *")
        return f"{scheme}://{host}:{port or (443 if scheme == 'https' else 80)}"

    def _host_ok(self, host: str) -> bool:
        import ipaddress

        try:
            ipaddress.ip_address(host.strip("[]"))
            return True
        except ValueError:
            return host in self.hosts

    def refuse(self, headers: Any) -> str | None:
        """Why a websocket handshake with these headers is refused, or None to accept it."""
        if self.any:
            return None
        origin = headers.get("Origin")
        _s, host, host_port = self._split(f"http://{headers.get('Host', '')}")
        if not self._host_ok(host):
            return f"Host {headers.get('Host')!r} is not this machine's address"
        if origin is None:
            return None
        scheme, o_host, o_port = self._split(origin)
        o_port = o_port or (443 if scheme == "https" else 80)
        if scheme in ("http", "https") and f"{scheme}://{o_host}:{o_port}" in self.allow:
            return None
        if scheme in ("http", "https") and o_host == host and o_port == (host_port or 80):
            return None
        return (f"pages from {origin} may not use these sliders (only this server's own page); "
                "start the app with --allow-origin to let them")


@contextlib.contextmanager
def origin_checked(policy: OriginPolicy):
    """While viser starts its server, its websocket handshakes go through ``policy`` first.

    viser has no hook for this, so the ``serve`` call it makes in this block is wrapped; the
    block yields the websockets servers it wrapped (the last one is the one that serves; none:
    the check was not installed, and the app refuses to run without it). The app ends that
    server's connections itself when it stops (``SlidersApp.stop``).
    """
    import http

    import websockets.asyncio.server as ws_server

    real = ws_server.serve
    servers: list[Any] = []

    def serve(handler, *args, process_request=None, **kwargs):
        def checked(connection, request):
            if request.headers.get("Upgrade", "").lower() == "websocket":
                problem = policy.refuse(request.headers)
                if problem is not None:
                    return connection.respond(http.HTTPStatus.FORBIDDEN, problem + "\n")
            return process_request(connection, request) if process_request is not None else None

        wrapped = real(guarded(handler), *args, process_request=checked, **kwargs)
        servers.append(wrapped.server)  # viser tries the next port with a new one if it is taken
        return wrapped

    ws_server.serve = serve
    try:
        yield servers
    finally:
        ws_server.serve = real
