"""The policy server: asyncio websockets, one Session per connection, inference off the event loop.

Design choices (and why):
- **One inference thread, micro-batched.** Torch already parallelizes one forward pass over
  the cores; two concurrent forwards would only fight for them. Requests of all sessions
  queue for that thread (``queue_ms`` in the reply says how long) and whatever is queued when
  it becomes free runs as one batched forward (``BatchedPolicy``), while the event loop keeps
  reading, writing and answering pings/errors for every client.
- **Decoding in a separate small pool**, so JPEG decompression of one client overlaps
  another client's forward pass (Pillow and msgpack release the GIL for the heavy part).
- **New instructions on their own worker** (``InstructionTable``): bounded LRU, bounded
  queue (``busy`` when full), so one client's new strings never delay another robot.
- **Errors are replies, not disconnects.** Every malformed message gets
  ``{"type": "error", "code", "message"}`` naming the problem (offending values cut to 200
  characters) and the connection stays open; fatal codes (``protocol.FATAL_CODES``) close it.
- **Everything is bounded.** Sessions (``max_clients``), connections still waiting for their
  hello (``max_pending``, each with ``handshake_timeout``), frames buffered per connection
  (``max_queue=1``; one request in flight per connection), frame size (2x
  ``max_message_bytes``, above which the websocket layer closes the connection with 1009),
  idle sessions (``idle_timeout``; and, when the server is full, a new client takes the slot of
  a session idle for ``evict_idle_after`` seconds), wrong-token tries (``AuthLimiter``).
  Memory is then at most about (max_clients + max_pending) x 3 frames, plus the LRU.
- **Binds 127.0.0.1 by default**: exposing a robot policy is opt-in (``host``); a shared-secret
  token (compared in constant time) can be required in the hello, and ``ssl_context`` (TLS,
  ``wss://``) keeps it from crossing a network in clear.
"""

from __future__ import annotations

import asyncio
import hmac
import ssl
import sys
import time
import traceback
from concurrent.futures import ThreadPoolExecutor
from typing import Callable

import numpy as np
from websockets.asyncio.server import ServerConnection, serve
from websockets.exceptions import ConnectionClosed

from baku.policy import Policy
from baku.serve import protocol as P
from baku.serve.batcher import BatchedPolicy
from baku.serve.guard import AuthLimiter, message_limit
from baku.serve.instructions import InstructionTable, embed_uncached
from baku.serve.session import Session

SERVER_NAME = "baku-serve/0.2"
MAX_LOG_LINE = 4000


class PolicyServer:
    """policy: the loaded Policy (every session gets a slot of it; nobody else should use it).

    token: shared secret every hello must carry (None = no authentication).
    max_message_bytes: largest request accepted (error reply above it); None = derived from the
    policy's inputs (``guard.message_limit``).
    max_clients: concurrent sessions; max_pending: connections that have not said hello yet.
    handshake_timeout / idle_timeout: seconds a connection may stay silent before / after its hello.
    evict_idle_after: when full, a new client takes the slot of the longest-idle session if it has
    been silent this long (0 = never evict; the new client gets ``server_full``).
    instruction_cache / max_instruction_chars / embed_queue: see ``InstructionTable``;
    embed_fn: the text encoder (default MiniLM when the policy accepts new instructions).
    auth_backoff: seconds an address is locked out after its first wrong token (doubles per failure).
    ssl_context: serve TLS (``wss://``) with this server-side context.
    inline: a request that finds the policy idle is computed on its decode worker (``BatchedPolicy.run_or_submit``);
    off by default: on a quiet 2-core host it cut a lone robot's p99 by 1-2 ms but raised its median by ~5 ms
    with ONNX Runtime and did not help torch (docs/deploy.md#latency).
    """

    def __init__(self, policy: Policy, token: str | None = None, max_message_bytes: int | None = None,
                 max_clients: int = 64, handshake_timeout: float = 10.0, log: Callable[[str], None] | None = None,
                 decode_threads: int = 2, precision: str = "fp32", max_batch: int = 32, max_pending: int = 16,
                 idle_timeout: float = 300.0, evict_idle_after: float = 30.0, instruction_cache: int = 32,
                 max_instruction_chars: int = 1000, embed_queue: int = 2,
                 embed_fn: Callable[[list[str]], np.ndarray] | None = None, auth_backoff: float = 0.25,
                 ssl_context: ssl.SSLContext | None = None, inline: bool = False):
        if max_message_bytes is None:
            max_message_bytes = message_limit(policy.describe(), max_instruction_chars)
        if max_message_bytes < 1024:
            raise ValueError(f"max_message_bytes={max_message_bytes} is too small for any observation")
        if min(handshake_timeout, idle_timeout) <= 0 or evict_idle_after < 0 or max_pending < 1:
            raise ValueError("handshake_timeout and idle_timeout must be > 0, evict_idle_after >= 0, "
                             "max_pending >= 1")
        self.policy, self.token = policy, token or None
        self.max_message_bytes, self.max_clients = int(max_message_bytes), int(max_clients)
        self.max_pending = int(max_pending)
        self.handshake_timeout, self.idle_timeout = float(handshake_timeout), float(idle_timeout)
        self.evict_idle_after = float(evict_idle_after)
        self.precision, self.ssl_context = precision, ssl_context
        self._log = log or (lambda s: print(s, file=sys.stderr, flush=True))
        self.sessions: dict[str, Session] = {}
        self.pending = 0  # connections that have not said hello yet
        self.batcher = BatchedPolicy(policy, max_sessions=max_clients, max_batch=max_batch, precision=precision,
                                     inline=bool(inline))
        self._decode_pool = ThreadPoolExecutor(max(1, decode_threads), thread_name_prefix="baku-decode")
        model = policy.model
        known = {s: model.instr_emb[i].detach().cpu().numpy() for i, s in enumerate(policy.spec.instructions)} \
            if model.use_lang else {}
        if embed_fn is None and policy.allow_new_instructions and model.use_lang:
            embed_fn = embed_uncached
        self.instructions = InstructionTable(known, embed_fn if policy.allow_new_instructions else None,
                                             instruction_cache, max_instruction_chars, embed_queue)
        self.auth = AuthLimiter(base=auth_backoff, cap=max(10.0, auth_backoff))
        self.metadata = dict(policy.describe())
        self.metadata.update(server=SERVER_NAME, protocol=P.PROTOCOL_VERSION, image_encodings=self._encodings(),
                             precision=precision)
        self.limits = {"max_message_bytes": self.max_message_bytes, "max_instruction_chars": int(max_instruction_chars),
                       "idle_timeout_s": self.idle_timeout, "handshake_timeout_s": self.handshake_timeout,
                       "max_clients": self.max_clients}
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

    def log(self, line: str) -> None:
        """Log one event; a line is never longer than MAX_LOG_LINE (client values are cut before that)."""
        self._log(line if len(line) <= MAX_LOG_LINE else line[:MAX_LOG_LINE] + f"... ({len(line)} chars)")

    # --- running ---------------------------------------------------------------------------
    async def serve(self, host: str = "127.0.0.1", port: int = 8765, ready: Callable[[int], None] | None = None,
                    stop: asyncio.Event | None = None) -> None:
        """Serve until ``stop`` is set (or forever). ready(port) is called once listening (port 0 = any free)."""
        async with serve(self._handler, host, port, max_size=2 * self.max_message_bytes, max_queue=1,
                         compression=None, ping_interval=20, ping_timeout=20, close_timeout=2,
                         open_timeout=self.handshake_timeout, ssl=self.ssl_context) as server:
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
        self.instructions.close()
        self._decode_pool.shutdown(wait=False, cancel_futures=True)

    # --- one connection ----------------------------------------------------------------------
    async def _send(self, ws: ServerConnection, msg: dict) -> None:
        await ws.send(P.pack(msg))

    async def _error(self, ws: ServerConnection, e: P.ProtocolError, rid: int | None) -> None:
        self.errors += 1
        await self._send(ws, P.error(e.code, e.message, rid, e.fatal))

    @staticmethod
    def _peer(ws: ServerConnection) -> tuple[str, str]:
        addr = ws.remote_address
        return (str(addr[0]), "%s:%s" % tuple(addr[:2])) if addr else ("?", "?")

    def _check_token(self, msg: dict, ip: str) -> None:
        """Constant-time token check with a per-address lock-out after wrong tokens."""
        if self.token is None:
            return
        wait = self.auth.locked(ip)
        if wait > 0:
            raise P.ProtocolError("rate_limited", f"too many wrong tokens from {ip}; try again in {wait:.1f} s")
        if not hmac.compare_digest((msg.get("token") or "").encode(), self.token.encode()):
            n, lock, refused = self.auth.failed(ip)
            self.log(f"wrong token from {ip} (failure {n}; {refused} tries refused while locked; locked for "
                     f"{lock:.2f} s)")
            raise P.ProtocolError("unauthorized", "missing or wrong token")
        self.auth.succeeded(ip)

    def _evict_idle(self) -> int | None:
        """When full: free the slot of the longest-idle session silent for >= evict_idle_after s, if any."""
        if self.evict_idle_after <= 0:
            return None
        now = time.monotonic()
        idle = [s for s in self.sessions.values() if not s.busy and now - s.last_active >= self.evict_idle_after]
        if not idle:
            return None
        victim = min(idle, key=lambda s: s.last_active)
        victim.evicted = True
        self.sessions.pop(victim.id, None)
        self.batcher.close(victim.slot)
        self.log(f"session {victim.id} from {victim.peer} evicted after {now - victim.last_active:.1f} s idle "
                 "(server full)")
        if victim.ws is not None:
            asyncio.get_running_loop().create_task(self._close(victim.ws, P.ProtocolError(
                "evicted", f"this session was idle for {now - victim.last_active:.0f} s and the server was full; "
                           "its slot went to a new client (reconnect for a new session)")))
        return self.batcher.open()

    async def _close(self, ws: ServerConnection, e: P.ProtocolError, rid: int | None = None) -> None:
        """Send a fatal error, then close with its code as the close reason."""
        try:
            await self._error(ws, e, rid)
            await ws.close(1008 if e.code in ("unauthorized", "rate_limited") else 1000, e.code)
        except ConnectionClosed:
            pass

    async def _handshake(self, ws: ServerConnection) -> Session | None:
        """Wait for a valid hello (other messages get ``not_ready`` errors); None if the client is refused."""
        deadline = time.monotonic() + self.handshake_timeout
        ip, peer = self._peer(ws)
        while True:
            try:
                raw = await asyncio.wait_for(ws.recv(), max(0.0, deadline - time.monotonic()))
            except asyncio.TimeoutError:
                await self._close(ws, P.ProtocolError("not_ready", f"no hello within {self.handshake_timeout:g} s",
                                                      fatal=True))
                return None
            rid = None
            try:
                msg = P.unpack(raw, self.max_message_bytes)
                rid = P.request_id(msg)
                kind = P.check_request(msg)
                if kind != "hello":
                    raise P.ProtocolError("not_ready", f"send a 'hello' (protocol version {P.PROTOCOL_VERSION}) "
                                                       f"before {kind!r}")
                self._check_token(msg, ip)
                slot = self.batcher.open()
                if slot is None:
                    slot = self._evict_idle()
                if slot is None:
                    raise P.ProtocolError("server_full", f"the server already serves {self.max_clients} clients, "
                                                         "none of them idle")
            except P.ProtocolError as e:
                if e.fatal:  # the close frame carries the code too (a client may lose the reply in the close)
                    await self._close(ws, e, rid)
                    return None
                await self._error(ws, e, rid)
                continue
            session = Session(self.metadata, slot, peer)
            session.ws = ws
            self.sessions[session.id] = session
            try:
                await self._send(ws, {"type": "hello", "version": P.PROTOCOL_VERSION, "session": session.id,
                                      "metadata": self.metadata, "max_message_bytes": self.max_message_bytes,
                                      "limits": self.limits})
            except BaseException:  # the client left during the handshake: give the slot back
                self._release(session)
                raise
            self.log(f"session {session.id} opened from {peer} (client {P.short(msg.get('client'), 80)}); "
                     f"{len(self.sessions)} active")
            return session

    def _release(self, session: Session) -> None:
        if not session.evicted and self.sessions.pop(session.id, None) is not None:
            self.batcher.close(session.slot)

    async def _handler(self, ws: ServerConnection) -> None:
        if self.pending >= self.max_pending:  # counted before anything is read from it
            self.errors += 1
            await self._close(ws, P.ProtocolError("server_full", f"{self.max_pending} connections are already "
                                                                 "waiting for their hello; try again"))
            return
        self.pending += 1
        session = None
        try:
            try:
                session = await self._handshake(ws)
            finally:
                self.pending -= 1
            if session is None:  # refused (and closed) by the handshake
                return
            while not session.evicted:
                try:
                    raw = await asyncio.wait_for(ws.recv(), self.idle_timeout)
                except asyncio.TimeoutError:
                    self.log(f"session {session.id} closed: idle for {self.idle_timeout:g} s")
                    await self._close(ws, P.ProtocolError("idle_timeout", f"no message for {self.idle_timeout:g} s "
                                                                          "(reconnect for a new session)"))
                    return
                if session.evicted:  # the slot went to someone else while this message was arriving
                    return
                session.busy, session.last_active = True, time.monotonic()
                try:
                    reply = await self._respond(session, raw)
                finally:
                    session.busy, session.last_active = False, time.monotonic()
                await self._send(ws, reply)
        except ConnectionClosed:
            pass
        finally:
            if session is not None:
                self._release(session)
                self.log(f"session {session.id} closed after {session.requests} requests; "
                         f"{len(self.sessions)} active")

    def _checked_instruction(self, obs: dict) -> str | None:
        """A language policy's instruction, validated and stripped (also in ``obs``); None without language."""
        if not self.policy.model.use_lang:
            return None
        if "instruction" not in obs:
            raise P.ProtocolError("bad_observation", "key 'instruction' is missing (this policy is conditioned on "
                                                     "language)")
        obs["instruction"] = self.instructions.check(obs["instruction"])
        return obs["instruction"]

    async def _instruction(self, obs: dict) -> np.ndarray | None:
        """The embedding of a language policy's instruction: from the table at once, or awaited from the
        embedding worker without holding any shared thread."""
        text = self._checked_instruction(obs)
        if text is None:
            return None
        emb = self.instructions.get(text)
        if emb is None:
            emb = await asyncio.wrap_future(self.instructions.request(text))
        return emb

    def _decode_and_act(self, session: Session, msg: dict) -> tuple:
        """On a decode worker: (obs, decode end time, future of the action). When the instruction's embedding
        is at hand the request goes to the batcher from here, which computes it on this thread if the policy
        is idle; a new instruction returns no future (the loop awaits its embedding, then submits)."""
        obs = session.decode(msg["obs"])
        text = self._checked_instruction(obs)
        emb = None if text is None else self.instructions.get(text)
        if text is not None and emb is None:
            return obs, None, None
        t_dec = time.perf_counter()
        return obs, t_dec, self.batcher.run_or_submit(session.slot, obs, msg.get("return_chunk", False), embedding=emb)

    async def _respond(self, session: Session, raw) -> dict:
        """One request -> its reply (an error reply for anything malformed; never raises)."""
        t_recv = time.perf_counter()
        loop = asyncio.get_running_loop()
        rid = None
        session.requests += 1
        self.requests += 1
        try:
            try:
                msg = P.unpack(raw, self.max_message_bytes) if isinstance(raw, str) or len(raw) < 65536 else \
                    await loop.run_in_executor(self._decode_pool, P.unpack, raw, self.max_message_bytes)
            except P.ProtocolError as e:
                if e.code == "bad_encoding":  # e.g. a corrupt array in a readable envelope: say which request
                    rid = P.peek_id(raw)
                raise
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
            obs, t_dec, fut = await loop.run_in_executor(self._decode_pool, self._decode_and_act, session, msg)
            if fut is None:  # an instruction not embedded yet
                emb = await self._instruction(obs)
                t_dec = time.perf_counter()
                fut = self.batcher.submit(session.slot, obs, msg.get("return_chunk", False), embedding=emb)
            action, chunk, t_start, batch, inline = fut.result() if fut.done() else await asyncio.wrap_future(fut)
            t_done = time.perf_counter()
            session.step += 1
            reply = {"type": "action", "id": rid, "action": action, "step": session.step,
                     "timing": {"decode_ms": (t_dec - t_recv) * 1e3, "queue_ms": (t_start - t_dec) * 1e3,
                                "infer_ms": (t_done - t_start) * 1e3, "server_ms": (t_done - t_recv) * 1e3,
                                "batch": batch, "inline": inline}}
            if chunk is not None:
                reply["chunk"] = chunk
            return reply
        except P.ProtocolError as e:
            self.errors += 1
            return P.error(e.code, e.message, rid, fatal=False)
        except Exception as e:  # a bug, not the client's fault: report it, keep serving
            self.errors += 1
            self.log(f"session {session.id}: internal error\n{traceback.format_exc()}")
            return P.error("internal", f"{type(e).__name__}: {P.short(str(e))}", rid, fatal=False)
