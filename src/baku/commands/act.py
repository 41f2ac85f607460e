"""``baku act CHECKPOINT --dataset D``: run the policy closed over a recorded episode's observations.

An offline check that needs no simulator: it feeds an episode's observations step by step
(with the policy's temporal ensembling) and compares the actions with the recorded ones.
"""

from __future__ import annotations

import json

import numpy as np

from baku.cli import UserError


def add_parser(sub) -> None:
    p = sub.add_parser("act", help="run a checkpoint on a recorded episode and compare with its actions")
    p.add_argument("checkpoint", help="run folder (runs/latest: the newest run), checkpoint folder or "
                                      "model.safetensors, or an export folder (ONNX Runtime)")
    p.add_argument("--dataset", required=True, help="baku dataset holding the episode")
    p.add_argument("--episode", type=int, default=0, help="index of the episode in the dataset")
    p.add_argument("--instruction", help="override the episode's instruction")
    p.add_argument("--steps", type=int, default=0, help="only the first N steps (0 = all)")
    p.add_argument("--json", action="store_true", help="print the result as one line of JSON")
    from baku.export.runtime import add_runtime_args
    add_runtime_args(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from baku.data.store import EpisodeStore
    from baku.export.runtime import policy_from_args

    store = EpisodeStore(args.dataset)
    if not 0 <= args.episode < len(store):
        raise UserError(f"--episode {args.episode} is out of range (the dataset has {len(store)} episodes)")
    pol = policy_from_args(args)
    ep = store.episode(args.episode)
    T = len(ep.actions) if args.steps <= 0 else min(args.steps, len(ep.actions))
    instr = args.instruction or ep.instruction
    pol.reset(num_envs=1)
    pred = []
    for t in range(T):
        obs = {"instruction": [instr]}
        if ep.images:
            obs["images"] = {c: ep.images[c][t:t + 1] for c in pol.model.cameras}
        if ep.proprio is not None:
            obs["proprio"] = ep.proprio[t:t + 1]
        if ep.state is not None:
            obs["state"] = ep.state[t:t + 1]
        pred.append(pol.act(obs)[0])
    pred = np.stack(pred)
    mse = float(((pred - ep.actions[:T]) ** 2).mean())
    out = {"episode": args.episode, "instruction": instr, "steps": T, "mse": mse,
           "first_actions": pred[:3].round(4).tolist(), "recorded_first_actions": ep.actions[:3].round(4).tolist()}
    if args.json:
        print(json.dumps(out))
    else:
        print(f"episode {args.episode} ({instr!r}), {T} steps: action MSE vs recorded {mse:.5f}")
        for t in range(min(3, T)):
            print(f"  step {t}: policy {np.round(pred[t], 3).tolist()}  recorded {np.round(ep.actions[t], 3).tolist()}")
    return 0
