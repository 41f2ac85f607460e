"""Serving a trained policy to robots: ``baku serve CHECKPOINT`` (websocket + msgpack, never pickle).

- ``protocol``: the versioned message schema (owned by the torch-free ``baku_client`` package);
- ``session``: one connection's episode state (its own Policy, hence its own temporal ensembling);
- ``server``: the asyncio websocket server (handshake, limits, error replies, inference executor);
- ``batcher``: micro-batched inference, a session's state untouched by a non-finite result;
- ``instructions``: new-instruction embeddings in a bounded LRU, computed on their own worker;
- ``guard``: wrong-token lock-out per address, the default message limit of a policy;
- ``process``: a server in a child process or a thread (tests, benchmarks).
"""
