"""HTTP sessions: an episode per server-issued token, so no client can reach another's episode.

``POST /sessions`` opens one and answers its id, a random token (``secrets.token_urlsafe``);
only a client that holds it can step or reset that episode. A request naming an id the server
never issued is refused (404), one whose session was evicted is told so (410) rather than
silently starting a new episode. When the table is full, a new session evicts the least recently
used one only if it has been idle ``idle_s`` seconds; a table of active sessions refuses it
(``Unavailable``), so opening sessions in a loop never evicts a robot that is stepping.
"""

from __future__ import annotations

import asyncio
import secrets
import time
from collections import OrderedDict
from dataclasses import dataclass, field

from fourdvla.policy import FourDVLAPolicy
from fourdvla.serve.batcher import Unavailable

MAX_ID_CHARS = 64
KEEP_EVICTED = 1024  # evicted ids remembered, to say "evicted" rather than "unknown"


class UnknownSession(LookupError):
    """A session id the server never issued (or forgot long ago)."""


class EvictedSession(LookupError):
    """A session the server dropped to make room; the client must open a new one."""


@dataclass
class Session:
    policy: FourDVLAPolicy
    lock: asyncio.Lock = field(default_factory=asyncio.Lock)  # one request at a time
    used: float = field(default_factory=time.monotonic)


class HttpSessions:
    """The HTTP sessions of one server (used from its event loop only)."""

    def __init__(self, model, limit: int, idle_s: float):
        self.model, self.limit, self.idle_s = model, limit, idle_s
        self._sessions: OrderedDict[str, Session] = OrderedDict()  # least recently used first
        self._evicted: OrderedDict[str, None] = OrderedDict()

    def __len__(self) -> int:
        return len(self._sessions)

    def open(self) -> str:
        """A new session's id; Unavailable when every kept session is active."""
        if len(self._sessions) >= self.limit:
            oldest, session = next(iter(self._sessions.items()))
            if time.monotonic() - session.used < self.idle_s:
                raise Unavailable(
                    f"the server holds {self.limit} HTTP sessions, all active in the last "
                    f"{self.idle_s:g} s; retry later"
                )
            del self._sessions[oldest]
            self._evicted[oldest] = None
            while len(self._evicted) > KEEP_EVICTED:
                self._evicted.popitem(last=False)
        session_id = secrets.token_urlsafe(16)
        self._sessions[session_id] = Session(FourDVLAPolicy(self.model))
        return session_id

    def get(self, session_id) -> Session:
        """The session of ``session_id``, now the most recently used; ValueError for an id that
        is not a short string, UnknownSession or EvictedSession."""
        if not isinstance(session_id, str) or not 0 < len(session_id) <= MAX_ID_CHARS:
            raise ValueError(f"session_id: must be a string of 1..{MAX_ID_CHARS} characters")
        session = self._sessions.get(session_id)
        if session is None:
            if session_id in self._evicted:
                raise EvictedSession(
                    f"session {session_id} was evicted (the server keeps {self.limit} sessions "
                    "and it was the least recently used); open a new one: its episode starts over"
                )
            raise UnknownSession(
                "session_id: not a session of this server; open one with POST /sessions"
            )
        self._sessions.move_to_end(session_id)
        session.used = time.monotonic()
        return session
