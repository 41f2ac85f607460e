"""``PolicyClient``: a blocking client for ``baku serve`` that never waits forever.

Every call has a deadline (``timeout``). When the server does not answer in time, or the
connection drops, the client closes the socket and raises ``PolicyTimeout`` /
``PolicyUnavailable``; the next call reconnects (with ``connect_timeout`` and a short
back-off), so a robot loop can hold the arm, skip the step and carry on. A reconnect
opens a fresh server session, i.e. a fresh episode: ``reconnects`` counts them and the
result's ``session`` changes, so the caller can tell.

Typical use::

    client = PolicyClient("ws://127.0.0.1:8765", token="secret")
    client.metadata                            # what the policy expects (handshake)
    client.reset()                             # start of an episode
    out = client.infer({"images": {"front": uint8[H, W, 3]}, "proprio": float32[P],
                        "instruction": "pick up the cup"}, return_chunk=True)
    out["action"]   # float32[A]       out["chunk"]  # float32[q, A]
    out["timing"]   # server-side ms   out["rtt_ms"] # round trip measured here
"""

from __future__ import annotations

import inspect
import os
import ssl
import time
from typing import Any

import numpy as np
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidURI
from websockets.sync.client import ClientConnection, connect

from baku_client import protocol as P

# websockets >= 16 warns unless connect() is told it is used without a context manager; >= 15 would
# route through an HTTP proxy from the environment by default, which a robot's LAN link must not do.
_PARAMS = inspect.signature(connect).parameters
_CONNECT_KW = {k: v for k, v in (("legacy", True), ("proxy", None)) if k in _PARAMS}
_SSL_KW = "ssl" if "ssl" in _PARAMS else "ssl_context"  # websockets 13 spells it ssl_context


def _closed_with_code(e: Exception) -> dict | None:
    """The server closes with the fatal error's code as the close reason; an error reply made from it when
    the reply itself was lost in the close (websockets < 14 drops messages buffered before a close)."""
    reason = getattr(getattr(e, "rcvd", None), "reason", "")
    if reason in P.FATAL_CODES or reason == "not_ready":
        return P.error(reason, f"the server closed the connection ({reason})", fatal=True)
    return None


class PolicyError(RuntimeError):
    """The server answered with an error reply; ``code`` is one of ``protocol.ERROR_CODES``."""

    def __init__(self, code: str, message: str, fatal: bool = False):
        super().__init__(f"{code}: {message}")
        self.code, self.message, self.fatal = code, message, fatal


class PolicyUnavailable(ConnectionError):
    """No connection to the server (refused, dropped, or the handshake failed)."""


class PolicyTimeout(TimeoutError):
    """The server did not answer within the deadline; the connection was closed."""


class PolicyClient:
    """A connection to one policy server; one robot (one episode stream) per client.

    Not thread-safe: use one client per control loop (several robots = several clients).

    url: ``ws://host:port``, or ``wss://host:port`` for a server run with ``--tls-cert`` (use it
    whenever a token crosses a network); token: the server's shared secret (``--token``) or None.
    ca_file: PEM file of the CA (or the self-signed certificate) to trust for ``wss://`` (default:
    $BAKU_SERVE_CA if set); ssl_context: a client ``ssl.SSLContext`` instead (default: the system's CAs).
    timeout: seconds to wait for each reply; connect_timeout: seconds to open a connection.
    jpeg_quality: compress camera frames as JPEG (needs Pillow) or None to send raw uint8.
    """

    def __init__(self, url: str, token: str | None = None, timeout: float = 2.0, connect_timeout: float = 5.0,
                 jpeg_quality: int | None = None, max_message_bytes: int = 64 << 20, connect_now: bool = True,
                 ca_file: str | None = None, ssl_context: ssl.SSLContext | None = None):
        if not isinstance(url, str) or not url.startswith(("ws://", "wss://")):
            raise ValueError(f"url must look like ws://host:port or wss://host:port, got {url!r}")
        if (ca_file or ssl_context) and not url.startswith("wss://"):
            raise ValueError(f"ca_file/ssl_context need a wss:// url, got {url!r}")
        if ca_file and ssl_context:
            raise ValueError("give ca_file or ssl_context, not both")
        if url.startswith("wss://") and not (ca_file or ssl_context):
            ca_file = os.environ.get("BAKU_SERVE_CA") or None  # e.g. for `baku record --url wss://...`
        self.ssl_context = ssl.create_default_context(cafile=str(ca_file)) if ca_file else ssl_context
        self.url, self.token = url, token
        self.timeout, self.connect_timeout = float(timeout), float(connect_timeout)
        self.jpeg_quality = jpeg_quality
        self.max_message_bytes = int(max_message_bytes)
        self._ws: ClientConnection | None = None
        self._next_id = 0
        self._hello: dict | None = None
        self._last_failure = 0.0
        self.reconnects = -1  # becomes 0 on the first connection
        if connect_now:
            self.connect()

    # --- connection -----------------------------------------------------------------------
    @property
    def connected(self) -> bool:
        return self._ws is not None

    @property
    def metadata(self) -> dict:
        """The policy's description from the handshake (cameras, image_size, proprio_dim, action_dim,
        action_meaning, chunk, control_hz, instructions, ...)."""
        if self._hello is None:
            self.connect()
        return self._hello["metadata"]

    @property
    def session(self) -> str | None:
        return None if self._hello is None else self._hello.get("session")

    def connect(self) -> dict:
        """Open the connection and do the handshake; returns the server's hello. Idempotent."""
        if self._ws is not None:
            return self._hello
        # Back off a little after a failure so a dead server is not hammered at loop rate.
        wait = 0.2 - (time.monotonic() - self._last_failure)
        if wait > 0:
            time.sleep(wait)
        try:
            tls = {_SSL_KW: self.ssl_context} if self.ssl_context is not None else {}
            ws = connect(self.url, open_timeout=self.connect_timeout, close_timeout=1.0,
                         max_size=self.max_message_bytes, compression=None, **_CONNECT_KW, **tls)
        except (OSError, TimeoutError, InvalidHandshake, InvalidURI) as e:  # ssl.SSLError is an OSError
            self._last_failure = time.monotonic()
            raise PolicyUnavailable(f"cannot connect to {self.url}: {type(e).__name__}: {e}") from None
        self._ws = ws
        try:
            reply = self._roundtrip(P.hello(self.token, client="baku-client/0.2"), expect="hello")
        except BaseException:
            self.close()
            raise
        self._hello = reply
        self.reconnects += 1
        return reply

    def close(self) -> None:
        ws, self._ws = self._ws, None
        if ws is not None:
            try:
                ws.close()
            except Exception:  # already dead: nothing to tell the server
                pass

    def __enter__(self) -> "PolicyClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- requests -------------------------------------------------------------------------
    def infer(self, obs: dict, return_chunk: bool = False) -> dict[str, Any]:
        """One step: obs = {"images": {cam: uint8[H, W, 3]}, "proprio": float32[P], "instruction": str}.

        Returns {"action": float32[A], "chunk": float32[q, A] (if asked), "step": int,
        "timing": server ms, "rtt_ms": float, "session": str}.
        """
        wire = P.encode_obs(obs, self.jpeg_quality)
        t0 = time.perf_counter()
        reply = self._request(lambda rid: P.infer(rid, wire, return_chunk), expect="action")
        reply["rtt_ms"] = (time.perf_counter() - t0) * 1e3
        reply["session"] = self.session
        reply["action"] = np.asarray(reply["action"], np.float32)
        return reply

    def reset(self) -> None:
        """Start a new episode (clears this session's temporal-ensembling state on the server)."""
        self._request(P.reset, expect="reset")

    def ping(self) -> float:
        """Round-trip time in milliseconds."""
        t0 = time.perf_counter()
        self._request(P.ping, expect="pong")
        return (time.perf_counter() - t0) * 1e3

    def send_raw(self, data: bytes | str, timeout: float | None = None) -> dict:
        """Send one frame as-is and return the decoded reply (for tests and protocol debugging)."""
        self.connect()
        try:
            self._ws.send(data)
            return P.unpack(self._ws.recv(timeout=self.timeout if timeout is None else timeout))
        except TimeoutError:
            self.close()
            raise PolicyTimeout(f"no reply from {self.url} within {self.timeout:.2f} s") from None
        except ConnectionClosed as e:
            self.close()
            raise PolicyUnavailable(f"connection to {self.url} closed: {e}") from None

    # --- internals ------------------------------------------------------------------------
    def _request(self, build, expect: str) -> dict:
        self.connect()
        self._next_id += 1
        return self._roundtrip(build(self._next_id), expect=expect, rid=self._next_id)

    def _last_words(self) -> dict | None:
        """The error the server sent just before it closed the connection (server_full, idle_timeout,
        evicted, ...), if it is still in the receive buffer: it says why, the close alone does not."""
        try:
            reply = P.unpack(self._ws.recv(timeout=0))
        except Exception:  # nothing buffered, or not a message: the caller reports the lost connection
            return None
        return reply if reply.get("type") == "error" else None

    def _roundtrip(self, msg: dict, expect: str, rid: int | None = None) -> dict:
        deadline = time.monotonic() + self.timeout
        try:
            self._ws.send(P.pack(msg))
            while True:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError
                reply = P.unpack(self._ws.recv(timeout=left))
                # A reply to an older request (one we gave up on) is skipped, never mistaken for this one.
                if rid is not None and reply.get("id") not in (rid, None):
                    continue
                break
        except TimeoutError:
            self.close()
            self._last_failure = time.monotonic()
            raise PolicyTimeout(f"no {expect!r} reply from {self.url} within {self.timeout:.2f} s") from None
        except (ConnectionClosed, OSError) as e:
            reply = self._last_words() or _closed_with_code(e)
            self.close()
            self._last_failure = time.monotonic()
            if reply is None:
                raise PolicyUnavailable(f"connection to {self.url} lost: {type(e).__name__}: {e}") from None
        if reply.get("type") == "error":
            if reply.get("fatal"):
                self.close()
            raise PolicyError(str(reply.get("code")), str(reply.get("message")), bool(reply.get("fatal")))
        if reply.get("type") != expect:
            raise PolicyError("bad_request", f"expected a {expect!r} reply, got {reply.get('type')!r}")
        return reply
