"""One connection's state: its slot in the server's BatchedPolicy and its observation decoding.

Each session owns a slot of the shared ``BatchedPolicy``, i.e. its own temporal-ensembling
buffer and observation history, exactly as if it had a Policy of its own. A session serves
one robot: observations arrive unbatched (``images: {cam: uint8[H, W, 3]}``,
``proprio: float32[P]``; a ``[1, ...]`` batch dimension is refused) and get a leading batch
dimension of 1 here. Non-finite numbers (or values beyond float32) are refused here, before
the policy or the session's ensembling state sees them. ``decode`` turns a
wire OBS map into what ``Policy.act`` takes, raising ``ProtocolError("bad_observation")``
with a message naming the key for anything that does not fit.
"""

from __future__ import annotations

import itertools
import time
import uuid

import numpy as np

from baku.serve.protocol import JpegImage, ProtocolError, short

OBS_KEYS = ("images", "proprio", "state", "instruction", "timestamp")
_counter = itertools.count(1)


def _bad(msg: str) -> ProtocolError:
    return ProtocolError("bad_observation", msg)


def _vector(key: str, v) -> np.ndarray:
    """proprio/state: one robot's vector [D] as a numeric array (any int or float dtype) or a list of
    numbers -> float32[1, D]. A batch dimension ([1, D]) is refused: one robot per connection."""
    if isinstance(v, np.ndarray):
        if v.dtype.kind not in "fiu":
            raise _bad(f"key '{key}' must be a float32 array [D], got dtype {v.dtype}")
        with np.errstate(over="ignore"):
            x = v.astype(np.float32)
    elif isinstance(v, list) and all(isinstance(e, (int, float)) and not isinstance(e, bool) for e in v):
        try:
            with np.errstate(over="ignore"):
                x = np.asarray([float(e) for e in v], np.float64).astype(np.float32)
        except OverflowError:  # an int beyond float64
            raise _bad(f"key '{key}' holds a number too large for float32") from None
    else:
        raise _bad(f"key '{key}' must be a float32 array [D] or a list of numbers, got {type(v).__name__}")
    if x.ndim != 1:
        raise _bad(f"key '{key}' must be one robot's vector [D] (no batch dimension), got shape {list(x.shape)}")
    if not np.isfinite(x).all():
        i = int(np.flatnonzero(~np.isfinite(x))[0])
        raise _bad(f"key '{key}' holds NaN or inf (or a value beyond float32) at index {i}")
    return x[None]


class Session:
    """A client's episode state. describe: the policy's metadata; slot: its BatchedPolicy slot."""

    def __init__(self, describe: dict, slot: int, peer: str = ""):
        self.id = f"s{next(_counter)}-{uuid.uuid4().hex[:6]}"
        self.peer, self.slot = peer, slot
        self.cameras: list[str] = list(describe["cameras"])
        self.image_size: int = int(describe["image_size"] or 0)
        self.step = 0            # actions since the last reset; the first one is step 1
        self.requests = 0
        self.started = time.time()
        self.last_active = time.monotonic()  # the last message received (idle timeout, eviction)
        self.busy = False        # a request is being answered: never evicted then
        self.evicted = False
        self.ws = None           # the connection (set by the server; used to close an evicted session)
    # --- decoding (any thread) -----------------------------------------------------------
    def decode(self, obs: dict) -> dict:
        """Wire OBS map -> Policy.act observation with batch dimension 1."""
        unknown = sorted(set(obs) - set(OBS_KEYS), key=str)
        if unknown:
            raise _bad(f"key {short(unknown[0])} is not an observation key; expected some of {list(OBS_KEYS)}")
        out: dict = {}
        if self.cameras:
            imgs = obs.get("images")
            if not isinstance(imgs, dict):
                raise _bad(f"key 'images' must map the cameras {self.cameras} to uint8 [H, W, 3] images")
            extra = sorted(set(imgs) - set(self.cameras), key=str)
            if extra:
                raise _bad(f"key 'images.{short(extra[0])[1:-1]}' is not a camera of this policy (cameras: "
                           f"{self.cameras})")
            out["images"] = {}
            for cam in self.cameras:
                if cam not in imgs:
                    raise _bad(f"key 'images.{cam}' is missing (cameras: {self.cameras})")
                im = imgs[cam]
                hw = (self.image_size, self.image_size) if self.image_size else None
                if isinstance(im, JpegImage):
                    im = im.decode(hw, where=f"images.{cam}")
                elif not isinstance(im, np.ndarray):
                    raise _bad(f"key 'images.{cam}' must be a uint8 [H, W, 3] array or a JPEG, got "
                               f"{type(im).__name__}")
                if im.ndim == 4 and im.shape[0] == 1:
                    raise _bad(f"key 'images.{cam}' must be one frame uint8 [H, W, 3] (no batch dimension), got "
                               f"{list(im.shape)}")
                if im.dtype != np.uint8 or im.ndim != 3 or im.shape[-1] != 3:
                    raise _bad(f"key 'images.{cam}' must be uint8 [H, W, 3], got {im.dtype}{list(im.shape)}")
                if hw and im.shape[:2] != hw:
                    raise _bad(f"key 'images.{cam}' is {im.shape[0]}x{im.shape[1]}, the policy was trained on "
                               f"{hw[0]}x{hw[1]} (resize on the robot side)")
                out["images"][cam] = im[None]
        for key in ("proprio", "state"):
            if key in obs:
                out[key] = _vector(key, obs[key])
        if "instruction" in obs:
            if not isinstance(obs["instruction"], str):
                raise _bad(f"key 'instruction' must be a string, got {type(obs['instruction']).__name__}")
            out["instruction"] = obs["instruction"]  # checked and embedded by the server's InstructionTable
        return out
