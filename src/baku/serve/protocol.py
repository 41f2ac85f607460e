"""The serving protocol, re-exported from the client package (its single source of truth).

``baku_client/protocol.py`` (``clients/python``) defines the versioned message schema so
that a robot machine can speak it without baku or torch. The server imports it from here.
When the client package is not installed (a bare checkout), it is loaded from the
repository's ``clients/python`` folder. The baku distribution (``baku-policy``) depends on the
client's (``baku-policy-client``), so an installed baku always has it.
"""

from __future__ import annotations

import sys
from pathlib import Path

try:
    import baku_client.protocol as _p
except ImportError:  # a source checkout without the client installed
    _repo_client = Path(__file__).resolve().parents[3] / "clients" / "python"
    if not (_repo_client / "baku_client" / "protocol.py").exists():
        from baku.install import client_hint

        raise ImportError(f"baku needs the client package (baku_client) for its protocol: {client_hint()}") from None
    sys.path.insert(0, str(_repo_client))
    import baku_client.protocol as _p

from baku_client.protocol import (  # noqa: E402  (re-exported names)
    ERROR_CODES, FATAL_CODES, PROTOCOL_VERSION, JpegImage, ProtocolError, check_request, decode_array, decode_jpeg,
    encode_array, encode_jpeg, encode_obs, error, hello, infer, pack, peek_id, ping, request_id, reset, short, unpack,
)

__all__ = ["ERROR_CODES", "FATAL_CODES", "PROTOCOL_VERSION", "JpegImage", "ProtocolError", "check_request",
           "decode_array", "decode_jpeg", "encode_array", "encode_jpeg", "encode_obs", "error", "hello", "infer",
           "pack", "peek_id", "ping", "request_id", "reset", "short", "unpack"]
module = _p
