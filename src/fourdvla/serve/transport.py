"""Who may connect, and for how long: the connection cap, the header timeout, Origin, Host and the
API key, before any request reaches the application.

- ``guarded_http``: uvicorn's h11 protocol with a cap on open connections (HTTP and websocket
  together; past it a connection is answered 503 and closed) and a deadline for the request
  head (slow-header connections and silent sockets are closed; uvicorn's own keep-alive timeout
  covers the time between requests); it counts each request in progress from its first byte,
  for the drain (``fourdvla.serve.drain``).
- ``Guard``: an ASGI middleware refusing (403 / websocket close 1008) a foreign ``Origin`` (a web
  page in a browser on the robot's computer), a ``Host`` other than loopback on a loopback
  server (DNS rebinding), and a missing or wrong API key (401). ``/healthz`` and ``/readyz`` need
  no key: they tell nothing but whether the server is up. A refused HTTP request's connection is
  closed with the answer, so its body is never read.
- ``uvicorn_config``: the uvicorn settings of a ``ServeConfig`` (TLS included).
"""

from __future__ import annotations

import hmac
import json

import uvicorn
from uvicorn.protocols.http.h11_impl import H11Protocol

from fourdvla.serve.config import LOCAL_HOSTS, ServeConfig
from fourdvla.serve.drain import Requests

OPEN_PATHS = {"/healthz", "/readyz"}


def _raw_response(status: str, text: str) -> bytes:
    body = text.encode()
    head = (
        f"HTTP/1.1 {status}\r\ncontent-type: text/plain; charset=utf-8\r\n"
        f"content-length: {len(body)}\r\nconnection: close\r\n\r\n"
    )
    return head.encode() + body


def guarded_http(
    max_connections: int, header_timeout_s: float, requests: Requests | None = None
) -> type[H11Protocol]:
    """uvicorn's h11 protocol, capping open connections and the time to send a request head;
    ``requests`` counts each request from its first byte until its response is complete (or
    its connection closes, or becomes a websocket's)."""

    class GuardedH11Protocol(H11Protocol):
        def connection_made(self, transport) -> None:
            self._counted = False
            super().connection_made(transport)
            self._head_timer = None
            # ``connections`` is the server's set of open HTTP and websocket connections,
            # this one included.
            if len(self.connections) > max_connections:
                transport.write(_raw_response("503 Service Unavailable", "too many connections"))
                transport.close()
                return
            self._head_timer = self.loop.call_later(header_timeout_s, self._head_timeout)

        def _head_timeout(self) -> None:
            # No request head yet (cycle is set once one is parsed), and not upgraded to a
            # websocket (whose protocol then owns the transport).
            if (
                self.cycle is None
                and self.transport.get_protocol() is self
                and not self.transport.is_closing()
            ):
                self.transport.write(_raw_response("408 Request Timeout", "request head too slow"))
                self.transport.close()

        def data_received(self, data: bytes) -> None:
            self._count()
            super().data_received(data)

        def _count(self) -> None:
            if requests is not None and not self._counted:
                self._counted = True
                requests.begin()

        def _uncount(self) -> None:
            if self._counted:
                self._counted = False
                requests.end()

        def on_response_complete(self) -> None:
            self._uncount()
            super().on_response_complete()  # may start a pipelined request received already
            if self.cycle is not None and not self.cycle.response_complete:
                self._count()

        def handle_websocket_upgrade(self, event) -> None:
            self._uncount()  # the websocket endpoint counts the connection from here on
            super().handle_websocket_upgrade(event)

        def connection_lost(self, exc) -> None:
            if self._head_timer is not None:
                self._head_timer.cancel()
            self._uncount()
            super().connection_lost(exc)

    return GuardedH11Protocol


def _host_name(host: str) -> str:
    """``host[:port]`` or ``[v6]:port`` -> the bare host name."""
    if host.startswith("["):
        return host[1 : host.find("]")] if "]" in host else host
    return host.rsplit(":", 1)[0] if host.count(":") == 1 else host


class Guard:
    """ASGI middleware: Origin, Host and API key checks in front of ``app``."""

    def __init__(self, app, config: ServeConfig):
        self.app, self.config = app, config
        self.expected_key = f"Api-Key {config.api_key}".encode() if config.api_key else None

    def refusal(self, scope) -> str | None:
        headers = dict(scope.get("headers") or [])
        origin = headers.get(b"origin")
        if origin is not None and origin.decode("latin-1") not in self.config.allowed_origins:
            return "this Origin may not use the policy server (see --allowed-origins)"
        host = headers.get(b"host", b"").decode("latin-1")
        if self.config.loopback and _host_name(host) not in LOCAL_HOSTS:
            return "Host must be a loopback name on a loopback server"
        if self.expected_key is not None and scope.get("path") not in OPEN_PATHS:
            given = headers.get(b"authorization", b"")
            if not hmac.compare_digest(given, self.expected_key):
                return "missing or wrong API key"
        return None

    async def __call__(self, scope, receive, send):
        if scope["type"] not in ("http", "websocket"):
            return await self.app(scope, receive, send)
        reason = self.refusal(scope)
        if reason is None:
            return await self.app(scope, receive, send)
        if scope["type"] == "websocket":
            # Closing before accepting answers the handshake with 403.
            return await send({"type": "websocket.close", "code": 1008, "reason": reason})
        status = 401 if "API key" in reason else 403
        body = json.dumps({"error": reason}).encode()
        # Closed with the refusal: kept open, the server would read and discard a body of any
        # length the refused client chose to send.
        headers = [(b"content-type", b"application/json"), (b"connection", b"close")]
        await send({"type": "http.response.start", "status": status, "headers": headers})
        await send({"type": "http.response.body", "body": body})


def uvicorn_config(
    app, config: ServeConfig, requests: Requests | None = None, **overrides
) -> uvicorn.Config:
    """The uvicorn settings that enforce ``config``'s connection limits, timeouts and TLS;
    ``requests`` (the application's, ``create_app``) counts the HTTP requests in progress."""
    options = dict(
        host=config.host,
        port=config.port,
        http=guarded_http(config.max_connections, config.header_timeout_s, requests),
        ws_max_size=config.max_message_bytes,
        ws_max_queue=4,  # frames buffered per connection: the protocol is request-reply
        timeout_keep_alive=5,
        ssl_certfile=config.tls_certfile,
        ssl_keyfile=config.tls_keyfile,
        server_header=False,
        log_level="info",
    )
    return uvicorn.Config(Guard(app, config), **{**options, **overrides})
