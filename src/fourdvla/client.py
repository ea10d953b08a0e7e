"""A light client for ``fourdvla serve`` (numpy, msgpack, websockets; no torch).

    from fourdvla.client import PolicyClient
    client = PolicyClient("robot-gpu.local", 8000, api_key="...")
    action = client.infer(observation)["actions"]     # the contract's observation dict
    client.reset()                                     # a new episode

It speaks the openpi protocol, so it also works with openpi servers, and ``infer`` returns the
server's reply dict (``actions``, ``server_timing``).
"""

from __future__ import annotations

import contextlib
import os
import ssl
import time

from fourdvla.serve import wire

MAX_REPLY_BYTES = 16 << 20  # a reply is a few actions and timings; the metadata a few KB


class PolicyClient:
    """A websocket connection to a policy server, one episode state on the server.

    Args:
        host / port: the server (``host`` may also be a ws:// or wss:// URI).
        api_key: sent as ``Authorization: Api-Key <key>``; defaults to $FOURDVLA_API_KEY.
        retries / retry_wait: connection attempts and seconds between them (a server that is
            still loading its model refuses connections for a while).
        timeout: seconds to wait for each reply (None: forever), so that a robot never waits
            on a stuck server. On a timeout the connection is closed (a late reply would be read
            as the next request's) and ``TimeoutError`` raised; a new client starts a new
            episode. Raise it for a server whose first step compiles for long.
        ca_file: PEM certificate(s) to trust for a wss:// server (say, its self-signed
            certificate); None trusts the system's authorities.
        max_reply_bytes: a larger reply closes the connection (error 1009) rather than being
            buffered: the client trusts no server with its memory.
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int | None = 8000,
        api_key: str | None = None,
        retries: int = 30,
        retry_wait: float = 1.0,
        timeout: float | None = 60.0,
        ca_file: str | None = None,
        max_reply_bytes: int = MAX_REPLY_BYTES,
    ):
        self.uri = host if host.startswith(("ws://", "wss://")) else f"ws://{host}"
        if port is not None and not host.startswith(("ws://", "wss://")):
            self.uri += f":{port}"
        self.api_key = api_key if api_key is not None else os.environ.get("FOURDVLA_API_KEY")
        self.timeout = timeout
        self.max_reply_bytes = max_reply_bytes
        self._ssl = ssl.create_default_context(cafile=ca_file) if ca_file else None
        self._connection = contextlib.ExitStack()
        self._connect(retries, retry_wait)

    def _connect(self, retries: int, retry_wait: float) -> None:
        from websockets.exceptions import InvalidHandshake  # the client extra
        from websockets.sync.client import connect

        headers = {"Authorization": f"Api-Key {self.api_key}"} if self.api_key else None
        last = None
        for _ in range(max(1, retries)):
            try:
                # Entered as a context manager, the one use of connect() that websockets >= 17.1
                # does not deprecate; closed through the ExitStack.
                self._ws = self._connection.enter_context(
                    connect(
                        self.uri,
                        compression=None,
                        max_size=self.max_reply_bytes,
                        additional_headers=headers,
                        ssl=self._ssl,
                    )
                )
                self.metadata = self._receive()
                return
            except InvalidHandshake as exc:  # refused (a wrong key; TLS expected): final
                raise ConnectionRefusedError(f"{self.uri}: {exc}") from None
            except OSError as exc:
                last = exc
                time.sleep(retry_wait)
        raise ConnectionError(f"{self.uri}: no server after {retries} attempts ({last})")

    def infer(self, observation: dict) -> dict:
        """Send one observation; return the server's reply (``actions``, ``server_timing``)."""
        self._ws.send(wire.pack(observation))
        return self._receive()

    def _receive(self) -> dict:
        try:
            reply = self._ws.recv(timeout=self.timeout)
        except TimeoutError:
            self.close()
            raise TimeoutError(
                f"{self.uri}: no reply within {self.timeout} s; the connection is closed"
            ) from None
        if isinstance(reply, str):
            raise RuntimeError(f"policy server error: {reply}")
        return wire.unpack(reply)

    def observe(self, observation: dict) -> dict:
        """Send a frame for the history without asking for actions: the steps in which the robot
        executes the rest of a predicted chunk. Returns the reply (``observed``, timing)."""
        return self.infer({**observation, "observe": True})

    def reset(self) -> None:
        """Start a new episode: the server forgets this connection's history (it answers
        ``{"reset": True}``). openpi-client's ``reset`` sends nothing; see docs/serving.md."""
        if self.infer({"reset": True}).get("reset") is not True:
            raise RuntimeError(f"{self.uri}: the server did not confirm the reset")

    def close(self) -> None:
        self._connection.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
