"""baku_client (the distribution ``baku-policy-client``): talk to a ``baku serve`` policy server without PyTorch.

numpy + websockets + msgpack only (Pillow optional for JPEG frames).
"""

from baku_client.client import PolicyClient, PolicyError, PolicyTimeout, PolicyUnavailable
from baku_client.control import FixedRateLoop, LoopStats
from baku_client.protocol import PROTOCOL_VERSION, ProtocolError

__version__ = "0.2.0"
__all__ = ["PolicyClient", "PolicyError", "PolicyTimeout", "PolicyUnavailable", "FixedRateLoop", "LoopStats",
           "PROTOCOL_VERSION", "ProtocolError"]
