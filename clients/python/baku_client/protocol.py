"""The baku policy-serving wire protocol, version 2: msgpack maps over binary websocket frames.

This file is the single source of truth for the schema: the server (``baku.serve``)
imports it, and ``docs/deploy.md`` describes it for people writing clients in other
languages. Nothing here ever uses pickle; every value is a msgpack primitive.

Arrays travel as explicit maps (C order, little-endian; ``dtype`` spelled as in ``DTYPES``)::

    {"__ndarray__": 1, "dtype": "float32", "shape": [8], "data": <bytes>}

JPEG camera frames (optional, smaller on the wire) travel as::

    {"__jpeg__": 1, "data": <JPEG bytes>}

Every message, both ways, is a map with a string ``type``. Client -> server (any other key is
an error, so a typo such as ``retrun_chunk`` is caught)::

    {"type": "hello", "version": 2, "token": str | None, "client": str}     first, once
    {"type": "infer", "id": int, "obs": OBS, "return_chunk": bool}
    {"type": "reset", "id": int}                                          new episode
    {"type": "ping",  "id": int}

    OBS = {"images": {camera: uint8[H, W, 3] array | jpeg}, "proprio": float32[P],
           "state": float32[S], "instruction": str, "timestamp": any}  (one robot, no batch dim)

Replies (server -> client)::

    {"type": "hello", "version": 2, "session": str, "metadata": {...}, "max_message_bytes": int,
     "limits": {...}}
    {"type": "action", "id": int, "action": float32[A], "chunk": float32[q, A] (if asked),
     "step": int (1 for the first action after a reset), "timing": {...}}
    {"type": "reset", "id": int}
    {"type": "pong", "id": int}
    {"type": "error", "id": int | None, "code": str, "message": str, "fatal": bool}

After a non-fatal error the connection stays usable and the session's state is as before
the request; after a fatal one the server closes it.

Version history: 1 accepted unknown envelope keys, batched ``[1, ...]`` observations and
returned non-finite actions; 2 rejects all three and adds the codes ``busy``,
``non_finite_output``, ``idle_timeout``, ``evicted`` and ``rate_limited``.
"""

from __future__ import annotations

import io
import reprlib
from typing import Any

import msgpack
import numpy as np

PROTOCOL_VERSION = 2
ARRAY_TAG, JPEG_TAG = "__ndarray__", "__jpeg__"
REQUEST_TYPES = ("hello", "infer", "reset", "ping")
# Error codes a server may send; clients can branch on them.
ERROR_CODES = ("bad_encoding", "bad_request", "bad_observation", "too_large", "not_ready", "unauthorized",
               "version", "server_full", "internal", "busy", "non_finite_output", "idle_timeout", "evicted",
               "rate_limited")
FATAL_CODES = ("unauthorized", "version", "server_full", "idle_timeout", "evicted", "rate_limited")
# The keys each request may carry; anything else is refused (typos must not be ignored silently).
REQUEST_KEYS = {"hello": ("type", "version", "token", "client"), "infer": ("type", "id", "obs", "return_chunk"),
                "reset": ("type", "id"), "ping": ("type", "id")}
MAX_ECHO = 200           # offending values are echoed at most this long (a 5 MB 'type' gets a short reply)
MAX_ERROR_MESSAGE = 600
_REPR = reprlib.Repr()
_REPR.maxstring = _REPR.maxother = MAX_ECHO
_REPR.maxlist = _REPR.maxdict = _REPR.maxtuple = 8
_REPR.maxlevel = 3
# Only plain numeric dtypes cross the wire; object or structured dtypes could smuggle anything.
DTYPES = ("bool", "uint8", "int8", "uint16", "int16", "uint32", "int32", "uint64", "int64", "float16", "float32",
          "float64")
MAX_NDIM = 8


def short(value: Any, limit: int = MAX_ECHO) -> str:
    """A repr of ``value`` at most about ``limit`` characters long, for error replies and log lines:
    long strings, bytes and containers are cut (reprlib), and the cut is said."""
    r = _REPR.repr(bytes(value[:limit]) if isinstance(value, (bytes, bytearray, memoryview)) else value)
    if isinstance(value, (str, bytes, bytearray)) and len(value) > limit:
        r += f" ({len(value)} {'chars' if isinstance(value, str) else 'bytes'})"
    return r if len(r) <= 2 * limit else r[:limit] + "..."


class ProtocolError(ValueError):
    """A message does not follow the schema. ``code`` is one of ERROR_CODES; str(e) names the problem."""

    def __init__(self, code: str, message: str, fatal: bool | None = None):
        message = message if len(message) <= MAX_ERROR_MESSAGE else message[:MAX_ERROR_MESSAGE] + "... (cut)"
        super().__init__(message)
        self.code, self.message = code, message
        self.fatal = code in FATAL_CODES if fatal is None else fatal


class JpegImage:
    """A JPEG-compressed camera frame as received; ``decode()`` gives uint8[H, W, 3]."""

    __slots__ = ("data",)

    def __init__(self, data: bytes):
        self.data = data

    def decode(self, expect_hw: tuple[int, int] | None = None, where: str = "image") -> np.ndarray:
        return decode_jpeg(self.data, expect_hw, where)


# --- arrays -------------------------------------------------------------------------------------
def encode_array(a: np.ndarray) -> dict:
    a = np.asarray(a)
    if a.dtype.name not in DTYPES:
        raise ProtocolError("bad_encoding", f"arrays of dtype {a.dtype} cannot be sent; use one of {DTYPES}")
    a = np.ascontiguousarray(a, dtype=a.dtype.newbyteorder("<"))
    return {ARRAY_TAG: 1, "dtype": a.dtype.name, "shape": list(a.shape), "data": a.tobytes()}


def decode_array(d: dict) -> np.ndarray:
    """The array an ``encode_array`` map describes (a fresh writable copy); ProtocolError if malformed."""
    dtype, shape, data = d.get("dtype"), d.get("shape"), d.get("data")
    if not isinstance(dtype, str) or dtype not in DTYPES:
        raise ProtocolError("bad_encoding", f"array dtype {short(dtype)} is not one of {DTYPES} (numpy names; "
                                            "'<f4' or 'f4' are not accepted)")
    if (not isinstance(shape, (list, tuple)) or len(shape) > MAX_NDIM
            or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape)):
        raise ProtocolError("bad_encoding", f"array shape {short(shape)} must be a list of at most {MAX_NDIM} "
                                            "non-negative integers")
    if not isinstance(data, (bytes, bytearray)):
        raise ProtocolError("bad_encoding", f"array data must be bytes, got {type(data).__name__}")
    dt = np.dtype(dtype).newbyteorder("<")
    n = 1
    for s in shape:
        n *= s
    if n * dt.itemsize != len(data):
        raise ProtocolError("bad_encoding", f"array of dtype {dtype} and shape {list(shape)} needs "
                                            f"{n * dt.itemsize} bytes, got {len(data)}")
    return np.frombuffer(bytearray(data), dtype=dt).reshape(shape).astype(dtype, copy=False)


# --- JPEG (Pillow is optional: only needed by whoever encodes or decodes JPEG) --------------------
def _pil():
    try:
        from PIL import Image
    except ImportError:
        raise ProtocolError("bad_encoding", "JPEG images need Pillow on this machine (pip install pillow); "
                                            "or send raw uint8 arrays") from None
    return Image


def encode_jpeg(img: np.ndarray, quality: int = 90) -> dict:
    """uint8[H, W, 3] -> a JPEG map (quality 1-95)."""
    img = np.asarray(img)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[-1] != 3:
        raise ValueError(f"JPEG frames must be uint8 [H, W, 3], got {img.dtype}{list(img.shape)}")
    buf = io.BytesIO()
    _pil().fromarray(img).save(buf, format="JPEG", quality=int(quality))
    return {JPEG_TAG: 1, "data": buf.getvalue()}


def decode_jpeg(data: bytes, expect_hw: tuple[int, int] | None = None, where: str = "image") -> np.ndarray:
    """JPEG bytes -> uint8[H, W, 3]. The size is checked from the header *before* decoding, so a small
    message cannot expand into a huge image (decompression bomb)."""
    Image = _pil()
    try:
        im = Image.open(io.BytesIO(data), formats=["JPEG"])
        w, h = im.size
        if expect_hw is not None and (h, w) != tuple(expect_hw):
            raise ProtocolError("bad_observation", f"key '{where}' is a {h}x{w} JPEG, expected "
                                                   f"{expect_hw[0]}x{expect_hw[1]}")
        if w * h > 4096 * 4096:
            raise ProtocolError("too_large", f"key '{where}' is a {h}x{w} JPEG, larger than any policy input")
        arr = np.asarray(im.convert("RGB"), dtype=np.uint8)
    except ProtocolError:
        raise
    except Exception as e:  # Pillow raises many types for corrupt data
        raise ProtocolError("bad_encoding",
                            f"key '{where}' is not a decodable JPEG ({type(e).__name__}: {e})") from None
    return arr


# --- messages -----------------------------------------------------------------------------------
def _default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return encode_array(obj)
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, JpegImage):
        return {JPEG_TAG: 1, "data": obj.data}
    if isinstance(obj, tuple):
        return list(obj)
    raise TypeError(f"cannot send a {type(obj).__name__} (only numbers, strings, bytes, lists, dicts, arrays)")


def pack(msg: dict) -> bytes:
    """A message dict (numpy arrays allowed anywhere) -> msgpack bytes."""
    return msgpack.packb(msg, default=_default, use_bin_type=True)


def _hook(d: dict) -> Any:
    if ARRAY_TAG in d:
        return decode_array(d)
    if JPEG_TAG in d:
        data = d.get("data")
        if not isinstance(data, (bytes, bytearray)):
            raise ProtocolError("bad_encoding", f"JPEG data must be bytes, got {type(data).__name__}")
        return JpegImage(bytes(data))
    return d


def unpack(data: Any, max_bytes: int | None = None) -> dict:
    """msgpack bytes -> a message dict with arrays decoded; ProtocolError naming the problem otherwise."""
    if isinstance(data, str):
        raise ProtocolError("bad_encoding", "got a text frame; messages are binary msgpack frames")
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise ProtocolError("bad_encoding", f"expected bytes, got {type(data).__name__}")
    if max_bytes is not None and len(data) > max_bytes:
        raise ProtocolError("too_large", f"message of {len(data)} bytes exceeds the limit of {max_bytes} bytes")
    try:
        msg = msgpack.unpackb(data, raw=False, object_hook=_hook, strict_map_key=True, use_list=True)
    except ProtocolError:
        raise
    except Exception as e:  # ExtraData, FormatError, StackError, UnicodeDecodeError, ValueError, ...
        raise ProtocolError("bad_encoding", f"not a msgpack message ({type(e).__name__}: {e})") from None
    if not isinstance(msg, dict):
        raise ProtocolError("bad_request", f"a message must be a msgpack map, got {type(msg).__name__}")
    return msg


def request_id(msg: dict) -> int | None:
    rid = msg.get("id")
    return rid if isinstance(rid, int) and not isinstance(rid, bool) else None


def check_request(msg: dict) -> str:
    """Validate the envelope of a client message; returns its type."""
    kind = msg.get("type")
    if kind not in REQUEST_TYPES:
        raise ProtocolError("bad_request", f"key 'type' is {short(kind)}; every message is a map whose 'type' is "
                                           f"one of {list(REQUEST_TYPES)}")
    if kind != "hello" and request_id(msg) is None:
        raise ProtocolError("bad_request", f"a {kind!r} message needs an integer key 'id'")
    unknown = sorted((k for k in msg if k not in REQUEST_KEYS[kind]), key=str)
    if unknown:
        raise ProtocolError("bad_request", f"key {short(unknown[0])} is not part of a {kind!r} message (keys: "
                                           f"{list(REQUEST_KEYS[kind])})")
    if kind == "hello":
        if msg.get("version") != PROTOCOL_VERSION:
            raise ProtocolError("version", f"protocol version {short(msg.get('version'))} is not supported; this "
                                           f"server speaks version {PROTOCOL_VERSION}")
        for key in ("token", "client"):
            if msg.get(key) is not None and not isinstance(msg.get(key), str):
                raise ProtocolError("bad_request", f"key {key!r} must be a string or nil")
    if kind == "infer":
        if not isinstance(msg.get("obs"), dict):
            raise ProtocolError("bad_request", "an 'infer' message needs a map 'obs' (images, proprio, instruction)")
        if not isinstance(msg.get("return_chunk", False), bool):
            raise ProtocolError("bad_request", "key 'return_chunk' must be a boolean")
    return kind


def peek_id(data: Any) -> int | None:
    """The request id of a message that failed to decode (a corrupt array, say), when its envelope can
    still be read; None otherwise. Only called on the error path, on frames already within the size limit."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        return None
    try:
        msg = msgpack.unpackb(data, raw=False, strict_map_key=False, use_list=True)
    except Exception:
        return None
    return request_id(msg) if isinstance(msg, dict) else None


# --- builders (both sides use them, so the field names live only here) --------------------------
def hello(token: str | None, client: str = "baku-client") -> dict:
    return {"type": "hello", "version": PROTOCOL_VERSION, "token": token, "client": client}


def encode_obs(obs: dict, jpeg_quality: int | None = None) -> dict:
    """An observation with numpy values -> the wire OBS map (images JPEG-compressed if a quality is given)."""
    out = {k: v for k, v in obs.items() if k != "images"}
    if "images" in obs:
        imgs = obs["images"]
        if not isinstance(imgs, dict):
            raise ValueError("obs['images'] must map camera names to uint8 [H, W, 3] arrays")
        out["images"] = {cam: encode_jpeg(im, jpeg_quality) if jpeg_quality else np.asarray(im)
                         for cam, im in imgs.items()}
    for key in ("proprio", "state"):
        if key in out:
            out[key] = np.asarray(out[key], np.float32)
    return out


def infer(rid: int, obs: dict, return_chunk: bool = False) -> dict:
    return {"type": "infer", "id": rid, "obs": obs, "return_chunk": bool(return_chunk)}


def reset(rid: int) -> dict:
    return {"type": "reset", "id": rid}


def ping(rid: int) -> dict:
    return {"type": "ping", "id": rid}


def error(code: str, message: str, rid: int | None = None, fatal: bool | None = None) -> dict:
    fatal = code in FATAL_CODES if fatal is None else fatal
    if len(message) > MAX_ERROR_MESSAGE:
        message = message[:MAX_ERROR_MESSAGE] + "... (cut)"
    return {"type": "error", "id": rid, "code": code, "message": message, "fatal": bool(fatal)}
