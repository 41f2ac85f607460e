"""The policy server: asyncio websockets, one Session per connection, inference off the event loop.

Design choices (and why):
- **One inference thread, micro-batched.** Torch already parallelizes one forward pass over
  the cores; two concurrent forwards would only fight for them. Requests of all sessions
  queue for that thread (``queue_ms`` in the reply says how long) and whatever is queued when
  it becomes free runs as one batched forward (``BatchedPolicy``), while the event loop keeps
  reading, writing and answering pings/errors for every client.
- **Decoding in a separate small pool**, so JPEG decompression of one client overlaps
  another client's forward pass (Pillow and msgpack release the GIL for the heavy part).
- **Errors are replies, not disconnects.** Every malformed message gets
  ``{"type": "error", "code", "message"}`` naming the problem and the connection stays
  open; only a bad token, a wrong protocol version or a full server are fatal.
- **Two size limits.** ``max_message_bytes`` is enforced here with an error reply; the
  websocket layer's own limit is 4x that, above which the frame is not even buffered and
  the connection is closed with code 1009 (the only way to bound memory).
- **Binds 127.0.0.1 by default**: exposing a robot policy is opt-in (``host``), and a
  shared-secret token (compared in constant time) can be required in the hello.
"""

from __future__ import annotations

import asyncio
import hmac
import sys
import time
import traceback
from concurrent.futures import ThreadPoolExecutor
from typing import Callable

from websockets.asyncio.server import ServerConnection, serve
from websockets.exceptions import ConnectionClosed

from baku.policy import ObservationError, Policy
from baku.serve import protocol as P
from baku.serve.batcher import BatchedPolicy
from baku.serve.session import Session

SERVER_NAME = "baku-serve/0.1"


class PolicyServer:
    """policy: the loaded Policy (every session gets a slot of it; nobody else should use it).

    token: shared secret every hello must carry (None = no authentication).
    max_message_bytes: largest request accepted (error reply above it).
    max_clients: concurrent sessions; more are refused with a fatal ``server_full`` error.
    handshake_timeout: seconds a new connection has to send its hello.
    """

    def __init__(self, policy: Policy, token: str | None = None, max_message_bytes: int = 16 << 20,
                 max_clients: int = 64, handshake_timeout: float = 10.0, log: Callable[[str], None] | None = None,
                 decode_threads: int = 2, precision: str = "fp32", max_batch: int = 32):
        if max_message_bytes < 1024:
            raise ValueError(f"max_message_bytes={max_message_bytes} is too small for any observation")
        self.policy, self.token = policy, token or None
        self.max_message_bytes, self.max_clients = int(max_message_bytes), int(max_clients)
        self.handshake_timeout = float(handshake_timeout)
        self.precision = precision
        self.log = log or (lambda s: print(s, file=sys.stderr, flush=True))
        self.sessions: dict[str, Session] = {}
        self.batcher = BatchedPolicy(policy, max_sessions=max_clients, max_batch=max_batch, precision=precision)
        self._decode_pool = ThreadPoolExecutor(max(1, decode_threads), thread_name_prefix="baku-decode")
        self.metadata = dict(policy.describe())
        self.metadata.update(server=SERVER_NAME, protocol=P.PROTOCOL_VERSION, image_encodings=self._encodings(),
                             precision=precision)
        self.port: int | None = None
        self.requests = 0
        self.errors = 0

    @staticmethod
    def _encodings() -> list[str]:
        try:
            import PIL  # noqa: F401
            return ["raw", "jpeg"]
        except ImportError:
            return ["raw"]

    # --- running ---------------------------------------------------------------------------
    async def serve(self, host: str = "127.0.0.1", port: int = 8765, ready: Callable[[int], None] | None = None,
                    stop: asyncio.Event | None = None) -> None:
        """Serve until ``stop`` is set (or forever). ready(port) is called once listening (port 0 = any free)."""
        async with serve(self._handler, host, port, max_size=4 * self.max_message_bytes, compression=None,
                         ping_interval=20, ping_timeout=20, close_timeout=2) as server:
            self.port = server.sockets[0].getsockname()[1]
            if ready is not None:
                ready(self.port)
            if stop is None:
                await server.serve_forever()
            else:
                await stop.wait()

    def run(self, host: str = "127.0.0.1", port: int = 8765, ready: Callable[[int], None] | None = None) -> None:
        try:
            asyncio.run(self.serve(host, port, ready))
        finally:
            self.close()

    def close(self) -> None:
        self.batcher.shutdown()
        self._decode_pool.shutdown(wait=False, cancel_futures=True)

    # --- one connection ----------------------------------------------------------------------
    async def _send(self, ws: ServerConnection, msg: dict) -> None:
        await ws.send(P.pack(msg))

    async def _error(self, ws: ServerConnection, e: P.ProtocolError, rid: int | None) -> None:
        self.errors += 1
        await self._send(ws, P.error(e.code, e.message, rid, e.fatal))

    async def _handshake(self, ws: ServerConnection) -> Session | None:
        """Wait for a valid hello (other messages get ``not_ready`` errors); None if the client is refused."""
        deadline = time.monotonic() + self.handshake_timeout
        while True:
            try:
                raw = await asyncio.wait_for(ws.recv(), max(0.0, deadline - time.monotonic()))
            except asyncio.TimeoutError:
                await self._error(ws, P.ProtocolError("not_ready", f"no hello within {self.handshake_timeout:g} s",
                                                      fatal=True), None)
                return None
            rid = None
            try:
                msg = P.unpack(raw, self.max_message_bytes)
                rid = P.request_id(msg)
                kind = P.check_request(msg)
                if kind != "hello":
                    raise P.ProtocolError("not_ready", f"send a 'hello' (protocol version {P.PROTOCOL_VERSION}) "
                                                       f"before {kind!r}")
                if self.token is not None and not hmac.compare_digest(
                        (msg.get("token") or "").encode(), self.token.encode()):
                    raise P.ProtocolError("unauthorized", "missing or wrong token")
                slot = self.batcher.open()
                if slot is None:
                    raise P.ProtocolError("server_full", f"the server already serves {self.max_clients} clients")
            except P.ProtocolError as e:
                await self._error(ws, e, rid)
                if e.fatal:
                    return None
                continue
            peer = "%s:%s" % ws.remote_address[:2] if ws.remote_address else "?"
            session = Session(self.metadata, slot, peer)
            self.sessions[session.id] = session
            try:
                await self._send(ws, {"type": "hello", "version": P.PROTOCOL_VERSION, "session": session.id,
                                      "metadata": self.metadata, "max_message_bytes": self.max_message_bytes})
            except BaseException:  # the client left during the handshake: give the slot back
                self.sessions.pop(session.id, None)
                self.batcher.close(slot)
                raise
            self.log(f"session {session.id} opened from {peer} (client {msg.get('client')!r}); "
                     f"{len(self.sessions)} active")
            return session

    async def _handler(self, ws: ServerConnection) -> None:
        session = None
        try:
            session = await self._handshake(ws)
            if session is None:
                await ws.close(1008, "refused")
                return
            async for raw in ws:
                await self._send(ws, await self._respond(session, raw))
        except ConnectionClosed:
            pass
        finally:
            if session is not None:
                self.sessions.pop(session.id, None)
                self.batcher.close(session.slot)
                self.log(f"session {session.id} closed after {session.requests} requests; "
                         f"{len(self.sessions)} active")

    def _decode(self, session: Session, wire_obs: dict) -> dict:
        """Decode one observation (decode pool). A new instruction is embedded here, so loading the
        text encoder the first time never stalls the inference thread that every robot shares."""
        obs = session.decode(wire_obs)
        text = obs.get("instruction")
        if isinstance(text, str) and text.strip() and self.policy.model.use_lang:
            try:
                self.policy.embed_instructions([text.strip()])
            except ObservationError as e:
                raise P.ProtocolError("bad_observation", str(e)) from None
        return obs

    async def _respond(self, session: Session, raw) -> dict:
        """One request -> its reply (an error reply for anything malformed; never raises)."""
        t_recv = time.perf_counter()
        loop = asyncio.get_running_loop()
        rid = None
        session.requests += 1
        self.requests += 1
        try:
            msg = P.unpack(raw, self.max_message_bytes) if isinstance(raw, str) or len(raw) < 65536 else \
                await loop.run_in_executor(self._decode_pool, P.unpack, raw, self.max_message_bytes)
            rid = P.request_id(msg)
            kind = P.check_request(msg)
            if kind == "hello":
                raise P.ProtocolError("bad_request", "this connection already said hello")
            if kind == "ping":
                return {"type": "pong", "id": rid}
            if kind == "reset":
                await loop.run_in_executor(self._decode_pool, self.batcher.reset, session.slot)
                session.step = 0
                return {"type": "reset", "id": rid}
            obs = await loop.run_in_executor(self._decode_pool, self._decode, session, msg["obs"])
            t_dec = time.perf_counter()
            action, chunk, t_start, batch = await asyncio.wrap_future(
                self.batcher.submit(session.slot, obs, msg.get("return_chunk", False)))
            t_done = time.perf_counter()
            session.step += 1
            reply = {"type": "action", "id": rid, "action": action, "step": session.step,
                     "timing": {"decode_ms": (t_dec - t_recv) * 1e3, "queue_ms": (t_start - t_dec) * 1e3,
                                "infer_ms": (t_done - t_start) * 1e3, "server_ms": (t_done - t_recv) * 1e3,
                                "batch": batch}}
            if chunk is not None:
                reply["chunk"] = chunk
            return reply
        except P.ProtocolError as e:
            self.errors += 1
            return P.error(e.code, e.message, rid, fatal=False)
        except Exception as e:  # a bug, not the client's fault: report it, keep serving
            self.errors += 1
            self.log(f"session {session.id}: internal error\n{traceback.format_exc()}")
            return P.error("internal", f"{type(e).__name__}: {e}", rid, fatal=False)
