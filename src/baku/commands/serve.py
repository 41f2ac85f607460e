"""``baku serve CHECKPOINT``: serve a trained policy to robots over websockets (msgpack, never pickle).

    baku serve runs/xarm/checkpoints/latest                     # 127.0.0.1:8765, no token
    baku serve RUN --host 0.0.0.0 --port 9000 --token-file ~/.baku-token --tls-cert cert.pem --tls-key key.pem

Prints ``listening on ws://HOST:PORT`` (``wss://`` with TLS) once ready (``--port 0`` picks a
free port). The token may also come from the environment variable BAKU_SERVE_TOKEN (so it is
not visible in ``ps``).
"""

from __future__ import annotations

import argparse
import ipaddress
import os
import sys
from pathlib import Path

from baku.cli import UserError


def add_parser(sub) -> None:
    p = sub.add_parser("serve", help="serve a checkpoint to robots (websocket + msgpack)")
    p.add_argument("checkpoint", help="run folder, checkpoint folder or model.safetensors")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to bind (default 127.0.0.1: this machine only; 0.0.0.0 opens it to the network)")
    p.add_argument("--port", type=int, default=8765, help="TCP port (0 = any free port)")
    p.add_argument("--token", help="shared secret clients must send (default: $BAKU_SERVE_TOKEN, else none)")
    p.add_argument("--token-file", help="read the shared secret from this file")
    p.add_argument("--tls-cert", help="serve TLS (wss://) with this PEM certificate (chain); needs --tls-key")
    p.add_argument("--tls-key", help="the PEM private key of --tls-cert")
    p.add_argument("--max-message-mb", type=float, default=0.0,
                   help="largest request accepted (default 0 = derived from the policy: twice its raw observation "
                        "plus 64 KiB, at least 0.25 MiB)")
    p.add_argument("--max-clients", type=int, default=64, help="concurrent sessions (default 64)")
    p.add_argument("--max-pending", type=int, default=16,
                   help="connections that have not said hello yet (default 16; more are refused)")
    p.add_argument("--idle-timeout", type=float, default=300.0,
                   help="close a session silent for this many seconds (default 300)")
    p.add_argument("--evict-idle-after", type=float, default=30.0,
                   help="when full, a new client takes the slot of a session silent this long (default 30 s; "
                        "0 = never, refuse the new client)")
    p.add_argument("--instruction-cache", type=int, default=32,
                   help="new (untrained) instructions whose embeddings are kept, least recently used dropped "
                        "(default 32)")
    p.add_argument("--max-instruction-chars", type=int, default=1000,
                   help="longest instruction accepted (default 1000 characters)")
    p.add_argument("--device", default="cpu", help="torch device for inference (cpu, cuda)")
    p.add_argument("--threads", type=int, default=0,
                   help="compute threads, torch's or ONNX Runtime's (0 = the runtime's default)")
    p.add_argument("--solo-threads", type=int, default=0, metavar="N",
                   help="--runtime onnx: run a lone robot's request (a batch of one) on a second ONNX Runtime "
                        "session with N threads, batches of several on --threads (default 0 = off; on 2 cores 1 "
                        "cut a small model's 1-robot p99 and raised a large one's, docs/deploy.md#latency)")
    p.add_argument("--inline", action=argparse.BooleanOptionalAction, default=False,
                   help="compute a request that finds the policy idle on the thread that decoded it, skipping "
                        "the hand-over to the inference thread (default off: with --runtime onnx it cut a lone "
                        "robot's p99 by 1-2 ms but raised its median by ~5 ms; docs/deploy.md#latency)")
    p.add_argument("--max-batch", type=int, default=32,
                   help="requests of different robots run together in one forward pass (1 = no batching)")
    p.add_argument("--precision", choices=["fp32", "bf16"], default="fp32",
                   help="inference precision (bf16 autocast: ~30%% faster on CPUs with bf16 support)")
    p.add_argument("--ensemble", choices=["exp", "open_loop", "first"],
                   help="override the checkpoint's action execution (temporal ensembling by default)")
    p.add_argument("--no-new-instructions", action="store_true",
                   help="refuse instructions the policy was not trained on (no text encoder at serve time)")
    p.add_argument("--quiet", action="store_true", help="do not log sessions")
    from baku.export.runtime import add_runtime_args
    add_runtime_args(p)
    p.set_defaults(func=run)


def _token(args) -> str | None:
    if args.token and args.token_file:
        raise UserError("give --token or --token-file, not both")
    if args.token_file:
        try:
            tok = Path(args.token_file).expanduser().read_text().strip()
        except OSError as e:
            raise UserError(f"--token-file {args.token_file}: {e.strerror}") from None
        if not tok:
            raise UserError(f"--token-file {args.token_file} is empty")
        return tok
    return args.token or os.environ.get("BAKU_SERVE_TOKEN") or None


def _tls(args):
    """The server-side SSLContext of --tls-cert/--tls-key, or None."""
    if not args.tls_cert and not args.tls_key:
        return None
    if not (args.tls_cert and args.tls_key):
        raise UserError("give both --tls-cert and --tls-key")
    import ssl

    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    ctx.minimum_version = ssl.TLSVersion.TLSv1_2
    try:
        ctx.load_cert_chain(Path(args.tls_cert).expanduser(), Path(args.tls_key).expanduser())
    except (OSError, ssl.SSLError) as e:
        raise UserError(f"--tls-cert {args.tls_cert} / --tls-key {args.tls_key}: {e}") from None
    return ctx


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def solo_threads(args) -> int:
    """The ONNX Runtime threads of batches of one row (0 = the --threads session runs them too)."""
    if args.solo_threads < 0:
        raise UserError(f"--solo-threads {args.solo_threads} must be >= 0 (0 = off)")
    return args.solo_threads


def _runtime(args) -> str:
    """The runtime to load with: --runtime (default auto); auto with --precision bf16 is torch (says so)."""
    from baku.export.runtime import RuntimeUnavailable, check_runtime

    try:
        runtime = check_runtime(args.runtime)
    except (RuntimeUnavailable, ValueError) as e:
        raise UserError(str(e)) from None
    if runtime == "onnx" and (args.precision != "fp32" or args.device != "cpu"):
        raise UserError("--precision bf16 and --device apply to --runtime torch; ONNX Runtime runs fp32 on CPU")
    if runtime == "torch" and args.solo_threads:
        raise UserError("--solo-threads applies to --runtime onnx (torch runs every batch on --threads)")
    if runtime == "auto" and args.precision != "fp32":
        print(f"runtime torch: --precision {args.precision} runs on PyTorch", file=sys.stderr, flush=True)
        runtime = "torch"
    return runtime


def run(args) -> int:
    if not 0 <= args.port <= 65535:
        raise UserError(f"--port {args.port} is not a TCP port (0-65535)")
    if args.max_message_mb < 0 or args.max_clients < 1 or args.max_batch < 1 or args.max_pending < 1:
        raise UserError("--max-message-mb must be >= 0, --max-clients, --max-pending and --max-batch >= 1")
    if args.idle_timeout <= 0 or args.evict_idle_after < 0 or args.instruction_cache < 0 \
            or args.max_instruction_chars < 1:
        raise UserError("--idle-timeout must be > 0, --evict-idle-after and --instruction-cache >= 0, "
                        "--max-instruction-chars >= 1")
    token = _token(args)
    tls = _tls(args)
    import torch

    from baku.serve.server import PolicyServer

    if args.threads > 0:
        torch.set_num_threads(args.threads)
    kw = {"allow_new_instructions": not args.no_new_instructions}
    if args.ensemble:
        kw["ensemble"] = args.ensemble
    runtime = _runtime(args)
    if runtime == "onnx":
        kw["allow_new_instructions"] = False  # the graph bakes in the trained instructions only
    from baku.export.runtime import policy_from_args

    policy = policy_from_args(args, threads=args.threads, runtime=runtime, device=args.device,
                              solo_threads=solo_threads(args), **kw)
    d = policy.describe()
    log = (lambda s: None) if args.quiet else (lambda s: print(s, file=sys.stderr, flush=True))
    server = PolicyServer(policy, token=token, max_message_bytes=int(args.max_message_mb * (1 << 20)) or None,
                          max_clients=args.max_clients, log=log, precision=args.precision,
                          max_batch=args.max_batch, max_pending=args.max_pending, idle_timeout=args.idle_timeout,
                          evict_idle_after=args.evict_idle_after, instruction_cache=args.instruction_cache,
                          max_instruction_chars=args.max_instruction_chars, ssl_context=tls,
                          inline=args.inline)
    if not _is_loopback(args.host) and token is None:
        print(f"baku serve: warning: listening on {args.host} without a token; anyone who can reach this port "
              "can drive your robot's policy (use --token-file)", file=sys.stderr)
    elif not _is_loopback(args.host) and tls is None:
        print(f"baku serve: warning: listening on {args.host} without TLS; the token crosses the network in "
              "clear (use --tls-cert/--tls-key, or a tunnel)", file=sys.stderr)

    def ready(port: int) -> None:
        print(f"policy {policy.meta.get('path')} (step {d['step']}): cameras {d['cameras']} "
              f"{d['image_size']}px, proprio {d['proprio_dim']}, action {d['action_dim']}, chunk {d['chunk']}, "
              f"{d['control_hz'] or '?'} Hz, {len(d['instructions'])} instructions; runtime {d['runtime']}", flush=True)
        scheme = "wss" if tls else "ws"
        print(f"listening on {scheme}://{args.host}:{port}" + (" (token required)" if token else "")
              + f"; max message {server.max_message_bytes / (1 << 20):.2f} MiB", flush=True)

    try:
        server.run(args.host, args.port, ready=ready)
    except OSError as e:
        raise UserError(f"cannot listen on {args.host}:{args.port}: {e.strerror or e}") from None
    return 0
