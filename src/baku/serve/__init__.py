"""Serving a trained policy to robots: ``baku serve CHECKPOINT`` (websocket + msgpack, never pickle).

- ``protocol``: the versioned message schema (owned by the torch-free ``baku_client`` package);
- ``session``: one connection's episode state (its own Policy, hence its own temporal ensembling);
- ``server``: the asyncio websocket server (handshake, limits, error replies, inference executor).
"""
