"""``baku record``: drive a robot at its policy rate and write the episodes into a dataset.

    baku record data/sim --episodes 20                         # scripted demos on the simulated arm
    baku record data/sim --controller my_teleop:SpaceMouse     # your teleoperation device
    baku record --controller policy --url ws://127.0.0.1:8765  # deploy a served policy (records nothing)
    baku record data/rollouts --controller policy --url ...    # deploy and keep the rollouts

Robots: ``sim`` (the built-in simulated arm) or ``package.module:ClassName`` (a RobotAdapter).
Controllers: ``scripted`` (the robot's demonstrator), ``policy`` (a baku serve server) or
``package.module:Name`` (called with the robot, returns a Controller).
"""

from __future__ import annotations

import argparse
import json
import os

from baku.cli import UserError


def add_parser(sub) -> None:
    p = sub.add_parser("record", help="run a robot with a scripted/teleop/policy controller; record episodes")
    p.add_argument("out", nargs="?", help="dataset folder to write or append to (omit to record nothing)")
    p.add_argument("--robot", default="sim", help="'sim' or package.module:RobotAdapterClass (default sim)")
    p.add_argument("--robot-arg", action="append", default=[], metavar="KEY=VALUE",
                   help="keyword argument for the robot's constructor (repeat; VALUE parsed as JSON if it can be)")
    p.add_argument("--controller", default="scripted", help="scripted | policy | package.module:Factory")
    p.add_argument("--url", default="ws://127.0.0.1:8765", help="policy server (--controller policy)")
    p.add_argument("--token", help="policy server token (default $BAKU_SERVE_TOKEN)")
    p.add_argument("--timeout", type=float, default=1.0, help="seconds to wait for each action before holding")
    p.add_argument("--jpeg-quality", type=int, default=0, help="send camera frames as JPEG of this quality (0 = raw)")
    p.add_argument("--instruction", help="override the instruction sent to the policy")
    p.add_argument("--episodes", type=int, default=10, help="episodes to run")
    p.add_argument("--max-steps", type=int, default=60, help="steps per episode at the policy rate")
    p.add_argument("--task", action="append", help="task name or instruction (repeat; default: random per episode)")
    p.add_argument("--realtime", action=argparse.BooleanOptionalAction, default=None,
                   help="run against the wall clock (default: on for --controller policy, off for scripted sims)")
    p.add_argument("--cameras", help="comma-separated cameras (sim: front,side,top,wrist)")
    p.add_argument("--image-size", type=int, default=0, help="sim camera resolution (default 128)")
    p.add_argument("--only-success", action="store_true", help="keep only successful episodes")
    p.add_argument("--seed", type=int, default=0, help="random seed (scripted controller, task draws, sim)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=run)


def _robot(args, realtime: bool):
    from baku.robots import load_object

    try:
        cls = load_object(args.robot)
    except ValueError as e:
        raise UserError(str(e)) from None
    kw = {}
    for item in args.robot_arg:
        key, sep, value = item.partition("=")
        if not sep or not key.isidentifier():
            raise UserError(f"--robot-arg {item!r} must look like KEY=VALUE")
        try:
            kw[key] = json.loads(value)
        except json.JSONDecodeError:
            kw[key] = value  # a plain string, e.g. an IP address
    if args.robot == "sim":
        kw.update(realtime=realtime, seed=args.seed)
        if args.cameras:
            kw["cameras"] = [c.strip() for c in args.cameras.split(",") if c.strip()]
        if args.image_size:
            kw["image_size"] = args.image_size
    try:
        return cls(**kw)
    except (TypeError, ValueError) as e:
        raise UserError(f"--robot {args.robot}: {e}") from None


def _check_fit(meta: dict, robot) -> None:
    """The served policy must take exactly what this robot gives; say what differs before moving."""
    s = robot.spec
    probs = []
    missing = [c for c in meta.get("cameras", []) if c not in s.cameras]
    if missing:
        probs.append(f"the policy needs cameras {meta['cameras']}, the robot has {s.cameras} (--cameras)")
    if meta.get("cameras") and meta.get("image_size") not in (0, s.image_size):
        probs.append(f"the policy takes {meta['image_size']}px images, the robot gives {s.image_size}px "
                     f"(--image-size {meta['image_size']})")
    if meta.get("proprio_dim") not in (0, s.proprio_dim):
        probs.append(f"the policy takes proprio of {meta['proprio_dim']}, the robot gives {s.proprio_dim}")
    if meta.get("action_dim") != s.action_dim:
        probs.append(f"the policy outputs {meta.get('action_dim')} action values, the robot takes {s.action_dim}")
    if probs:
        raise UserError("policy and robot do not fit: " + "; ".join(probs))


def run(args) -> int:
    if args.episodes < 1 or args.max_steps < 1:
        raise UserError("--episodes and --max-steps must be >= 1")
    policy = args.controller == "policy"
    realtime = policy if args.realtime is None else args.realtime
    robot = _robot(args, realtime)
    try:
        if policy:
            from baku.robots.record import PolicyController  # (first: it makes baku_client importable)
            from baku_client import PolicyClient, PolicyError, PolicyUnavailable

            try:
                client = PolicyClient(args.url, token=args.token or os.environ.get("BAKU_SERVE_TOKEN"),
                                      timeout=args.timeout, connect_timeout=max(2 * args.timeout, 1.0),
                                      jpeg_quality=args.jpeg_quality or None)
            except (PolicyUnavailable, PolicyError) as e:
                raise UserError(f"--url {args.url}: {e}") from None
            _check_fit(client.metadata, robot)
            make = lambda r: PolicyController(client, args.instruction)  # noqa: E731
        elif args.controller == "scripted":
            if not hasattr(robot, "demonstrator"):
                raise UserError(f"--robot {args.robot} has no scripted demonstrator; use --controller "
                                "package.module:Factory (teleoperation) or policy")
            make = lambda r: r.demonstrator(seed=args.seed)  # noqa: E731
        else:
            from baku.robots import load_object

            try:
                factory = load_object(args.controller)
            except ValueError as e:
                raise UserError(f"--controller: {e}") from None
            make = factory
        from baku.robots.record import record

        from baku_client import PolicyError

        try:
            summary = record(robot, make, args.out, args.episodes, tasks=args.task, max_steps=args.max_steps,
                             realtime=realtime, only_success=args.only_success, seed=args.seed,
                             log=(lambda s: None) if args.json else print)
        except PolicyError as e:  # the robot was held; the episodes recorded so far were kept
            raise UserError(f"the policy server refused a request ({e}); the robot was stopped") from None
        except ValueError as e:  # an unknown --task, a robot that cannot tell its instruction
            raise UserError(str(e)) from None
    finally:
        robot.close()
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"{summary['kept']}/{summary['episodes']} episodes saved" + (f" to {args.out}" if args.out else "")
              + f"; success rate {summary['success_rate']:.2f}")
        if summary["loop"]:
            lp = summary["loop"]
            print(f"control loop (last episode): {lp['steps']} steps at {lp['achieved_hz']:.2f} Hz, step latency "
                  f"p50 {lp['latency_p50_ms']:.1f} / p99 {lp['latency_p99_ms']:.1f} ms, jitter p99 "
                  f"{lp['jitter_p99_ms']:.2f} ms, {lp['missed_deadlines']} missed deadlines")
    return 0
