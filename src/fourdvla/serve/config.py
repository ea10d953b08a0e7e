"""``ServeConfig``: every limit and timeout of the policy server, with defaults for a robot cell.

Nothing the server holds grows without a bound set here: message bytes, instruction tokens,
queued steps, connections, HTTP sessions, and how long a request, a header, a silent websocket
or a shutdown may take.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

LOCAL_HOSTS = {"127.0.0.1", "localhost", "::1"}
API_KEY_ENV = "FOURDVLA_API_KEY"


@dataclass(frozen=True)
class ServeConfig:
    """Server settings, times in seconds. ``api_key`` is required unless ``host`` is a loopback
    address; it never shows in the repr.

    Attributes:
        host: the address to bind; any but a loopback one needs an API key.
        port: the TCP port, websocket and HTTP both.
        api_key: the key clients send (never from the command line: ``read_api_key``).
        max_batch: steps of different robots run in one forward pass at most.
        max_wait_ms: how long the first step of a batch waits for others, milliseconds.
        max_message_bytes: a websocket message or HTTP body at most, enforced while reading.
        max_image_side: an image's height and width at most, pixels.
        max_instruction_tokens: longer instructions are refused (the forward's cost grows with
            the square of the prompt, and one long prompt delays every robot batched after it).
        max_queue: steps waiting for the model; past it a request is refused (HTTP 503,
            websocket close 1013) instead of waiting behind a queue that only grows. Steps
            without a session may fill only half of it, and wait behind the sessions' steps.
        max_connections: open TCP connections (HTTP and websocket); past it a connection is
            answered 503 and closed.
        max_http_sessions: HTTP sessions kept; a new one evicts the least recently used only if
            that one has been idle session_idle_s, else it is refused (503).
        session_idle_s: how long an HTTP session must have been idle to be evicted.
        request_timeout_s: a step not answered in this time is abandoned (HTTP 504, websocket
            close 1011), leaving no trace in its session.
        header_timeout_s: a connection that has not sent a complete request head in this time
            is closed (slow headers).
        body_timeout_s: the time to read an HTTP body.
        ws_idle_s: a websocket that sends nothing for this long is closed (1001).
        shutdown_grace_s: on SIGTERM, requests in flight get this long to be answered; new ones
            are refused meanwhile.
        ready_timeout_s: /readyz is 503 unless the model thread answers within this time.
        allowed_origins: browser origins (scheme://host[:port]) allowed to connect; any other
            request with an Origin header is refused (403), so a web page on the robot's
            computer cannot drive the robot. Robots send no Origin.
        tls_certfile: serve https / wss with this certificate (PEM; with tls_keyfile).
        tls_keyfile: the certificate's private key (PEM).
        transport_nice: how much lower than the model's the scheduling priority of the network
            side runs (the event loop and the threads it starts: receiving, decoding and
            refusing requests), as nice counts it (0-19). When requests arrive faster than they
            can be refused, the CPU still goes to the model first, so a flood of bad input slows
            other robots' steps less.
    """

    host: str = "127.0.0.1"
    port: int = 8000
    api_key: str | None = field(default=None, repr=False)
    max_batch: int = 8
    max_wait_ms: float = 5.0
    max_message_bytes: int = 32 << 20
    max_image_side: int = 2048
    max_instruction_tokens: int = 256
    max_queue: int = 64
    max_connections: int = 128
    max_http_sessions: int = 64
    session_idle_s: float = 120.0
    request_timeout_s: float = 30.0
    header_timeout_s: float = 10.0
    body_timeout_s: float = 30.0
    ws_idle_s: float = 300.0
    shutdown_grace_s: float = 10.0
    ready_timeout_s: float = 2.0
    allowed_origins: tuple[str, ...] = ()
    tls_certfile: str | None = None
    tls_keyfile: str | None = None
    transport_nice: int = 10

    def __post_init__(self):
        if self.host not in LOCAL_HOSTS and not self.api_key:
            raise ValueError(
                f"host: binding {self.host!r} exposes the robot to the network; give an API key "
                f"(--api-key-file or {API_KEY_ENV})"
            )
        if self.max_batch < 1 or self.max_wait_ms < 0:
            raise ValueError("max_batch must be >= 1 and max_wait_ms >= 0")
        counts = ("max_instruction_tokens", "max_queue", "max_connections", "max_http_sessions")
        times = (
            "request_timeout_s",
            "header_timeout_s",
            "body_timeout_s",
            "ws_idle_s",
            "ready_timeout_s",
        )
        for name in counts + times:
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: must be > 0, got {getattr(self, name)}")
        if self.session_idle_s < 0 or self.shutdown_grace_s < 0:
            raise ValueError("session_idle_s and shutdown_grace_s must be >= 0")
        if not 0 <= self.transport_nice <= 19:
            raise ValueError(f"transport_nice: must be in 0..19, got {self.transport_nice}")
        if (self.tls_certfile is None) != (self.tls_keyfile is None):
            raise ValueError("tls_certfile and tls_keyfile: give both or neither")

    @property
    def loopback(self) -> bool:
        return self.host in LOCAL_HOSTS


def read_api_key(path: str | None) -> str | None:
    """The API key from ``path`` (its first line), else from $FOURDVLA_API_KEY, else None: never
    from the command line, where ``ps`` shows it to every user of the machine."""
    if path is not None:
        key = Path(path).read_text().strip()
        if not key:
            raise ValueError(f"--api-key-file: {path} is empty")
        return key
    return os.environ.get(API_KEY_ENV) or None
