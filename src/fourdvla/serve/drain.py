"""Stopping without dropping a request: what is in progress, counted from its first byte, and the
drain that answers or refuses all of it before the server exits.

``Requests`` counts the HTTP requests in progress, from the first byte of the request head to
the end of the response (``transport.guarded_http`` counts them, so a request whose head or body
is still arriving counts too), and the open websocket connections, from the handshake to their
close. ``drain`` (on SIGTERM) sets the batcher closing, so new steps and observes are refused
(HTTP 503, websocket close 1013), tells every websocket connection to close with 1013 once its
request in flight is answered, and waits, at most the grace period, until nothing is counted.
Only then may uvicorn stop: it would close the websockets still open with 1012 and no reply, and
cut the HTTP requests still running after its own two seconds with a bare 500.
"""

from __future__ import annotations

import asyncio
import logging

log = logging.getLogger(__name__)
POLL_S = 0.02


class Requests:
    """The requests and websocket connections in progress on one server (event loop only)."""

    def __init__(self):
        self.count = 0
        self.closing = asyncio.Event()  # set by ``drain``: websockets close when idle

    def begin(self) -> None:
        self.count += 1

    def end(self) -> None:
        self.count -= 1

    async def idle(self) -> None:
        """Return once nothing is counted."""
        while self.count > 0:
            await asyncio.sleep(POLL_S)


async def drain(batcher, requests: Requests, grace_s: float) -> None:
    """Refuse new work, answer what is in progress, and return when all of it is answered or
    ``grace_s`` seconds have passed (logged)."""
    batcher.closing = True
    requests.closing.set()
    try:
        async with asyncio.timeout(grace_s):
            await requests.idle()
            await batcher.idle()
    except TimeoutError:
        log.warning(
            "%d requests or connections still open, %d steps in flight, after the grace period",
            requests.count,
            batcher.in_flight,
        )
