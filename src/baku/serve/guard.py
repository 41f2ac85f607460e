"""Limits that keep one client (or an attacker) from exhausting ``baku serve``.

- ``AuthLimiter``: after a wrong token, every hello from that remote address is refused
  (``rate_limited``, fatal) without looking at its token for a back-off that doubles with each
  failure (``base`` s, then 2x, up to ``cap`` s); a correct token resets it. Guessing is then
  bounded to about one try per ``cap`` seconds per address however many connections the
  guesser opens in parallel, and the memory is bounded too: at most ``max_addresses`` addresses
  are remembered (least recently failed forgotten first).
- ``message_limit``: the default largest request for a policy, derived from its inputs (raw
  frames of every camera plus room for the rest), so that the per-connection buffers, which
  bound the server's memory, are no larger than that policy needs.
"""

from __future__ import annotations

import time
from collections import OrderedDict
from typing import Callable


class AuthLimiter:
    """Per-address back-off after wrong tokens. clock: injectable for tests."""

    def __init__(self, base: float = 0.25, cap: float = 10.0, max_addresses: int = 1024,
                 clock: Callable[[], float] = time.monotonic):
        if base < 0 or cap < base or max_addresses < 1:
            raise ValueError("need 0 <= base <= cap and max_addresses >= 1")
        self.base, self.cap, self.max_addresses, self.clock = float(base), float(cap), int(max_addresses), clock
        # address -> [failures, locked until, hellos refused while locked]
        self._state: OrderedDict[str, list] = OrderedDict()

    def __len__(self) -> int:
        return len(self._state)

    def locked(self, addr: str) -> float:
        """Seconds this address must still wait (0 = it may try); counts the refused try."""
        st = self._state.get(addr)
        if st is None:
            return 0.0
        left = st[1] - self.clock()
        if left > 0:
            st[2] += 1
            return left
        return 0.0

    def failed(self, addr: str) -> tuple[int, float, int]:
        """Record a wrong token: (failures so far, lock in seconds, tries refused while locked since the last)."""
        st = self._state.pop(addr, None) or [0, 0.0, 0]
        st[0] += 1
        lock = min(self.cap, self.base * 2 ** (st[0] - 1))
        st[1] = self.clock() + lock
        refused, st[2] = st[2], 0
        self._state[addr] = st
        while len(self._state) > self.max_addresses:
            self._state.popitem(last=False)
        return st[0], lock, refused

    def succeeded(self, addr: str) -> None:
        self._state.pop(addr, None)


def message_limit(describe: dict, max_instruction_chars: int = 1000) -> int:
    """Default max_message_bytes for a policy: twice its raw observation (every camera as raw uint8,
    proprio/state as float64, the longest instruction as 4-byte UTF-8) plus 64 KiB, at least 256 KiB."""
    size = int(describe.get("image_size") or 0)
    raw = len(describe.get("cameras") or []) * size * size * 3
    raw += 8 * (int(describe.get("proprio_dim") or 0) + int(describe.get("state_dim") or 0))
    raw += 4 * int(max_instruction_chars)
    return max(256 << 10, 2 * raw + (64 << 10))
