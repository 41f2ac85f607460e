"""How precisely baku's image encoder can read a Meta-World goal off one frame, per rendering.

    flock /tmp/baku-heavy.lock .venv/bin/python benchmarks/goal_readout.py --tasks reach-v3,push-v3

Why: from pixels the precise tasks (reach, push, pick-place, peg-insert-side) stay low in
``make demo`` while the others are solved. Their goal is a sphere of 2 cm radius, 1-2 pixels at
84x84. If the encoder cannot locate it to within the task's success radius, no amount of
policy training helps; if it can, the bottleneck is learning the behaviour, not seeing.

For each task, ``--frames`` resets at seeds 0..N-1 (random starts, the arm at its home pose, as at
the start of every episode) are rendered under each variant; the goal's xyz (``_target_pos``) is
the label. A FiLM-free ``FiLMResNet`` (the demo's width, spatial softmax, 512 -> 3) is trained from
the same initialization on the same frames for each variant (first 80%), and evaluated on the rest.
With ``--episodes N`` the training set is instead what N demonstrations show (N goals,
``--frames-per-episode`` scripted-expert frames each, the arm and objects moving), and the test set
the first frames of ``--test-frames`` new goals.
Variants: ``SETTING@SIZE`` with an optional ``+msaa`` (the setting, then MuJoCo's 4x multisampling
switched back on before the first render). Reports per variant the held-out error per axis (cm),
the share of frames with the goal placed within 2 and 5 cm (reach's success radius is 5 cm), and the
spread of the goal itself (the error of always guessing the mean). Not a timing: load is recorded
for completeness. Writes benchmarks/results/goal_readout.json.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import load_info, machine_info, quiet_label, write_result  # noqa: E402

# this folder's metaworld.py would shadow the metaworld package
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]


TEST_SEED0 = 1_000_000  # --episodes: test goals from seeds no training episode has


def parse_variant(v: str) -> tuple[str, int, bool]:
    msaa = v.endswith("+msaa")
    base = v[: -len("+msaa")] if msaa else v
    setting, _, size = base.partition("@")
    return setting, int(size or 84), msaa


def render_frames(suite, task: str, variant: str, seeds, per_episode: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """uint8[n, S, S, 3] frames and float32[n, 3] goals (m): per seed, the first frame and the frames of the
    scripted expert's next ``per_episode - 1`` steps (the goal stays, the arm and objects move)."""
    from baku.suites.render import CameraRenderer

    setting, size, msaa = parse_variant(variant)
    env = suite.make_env(task, image_size=size, render=setting)
    if msaa:
        env._renderer.close()
        env._env.model.vis.quality.offsamples = 4
        env._renderer = CameraRenderer(env._env.model, size)
    frames, goals = [], []
    for seed in seeds:
        obs = env.reset(seed)
        goal = np.asarray(env._env._target_pos, dtype=np.float32).copy()
        for k in range(per_episode):
            if k:
                obs = env.step(env.expert_action())[0]
            frames.append(obs["images"]["pixels"])
            goals.append(goal)
    env.close()
    return np.stack(frames), np.stack(goals)


def train_probe(frames: np.ndarray, goals: np.ndarray, n_train: int, steps: int, width: int, seed: int) -> dict:
    """Trains on the first ``n_train`` frames, tests on the rest."""
    import torch
    from torch import nn

    from baku.models.resnet_film import FiLMResNet

    x = torch.from_numpy(frames).permute(0, 3, 1, 2).contiguous()  # uint8 [N, 3, S, S]
    mu, sd = goals[:n_train].mean(0), goals[:n_train].std(0) + 1e-6
    y = torch.from_numpy((goals - mu) / sd)
    torch.manual_seed(seed)
    enc = FiLMResNet(film=False, width=width)
    head = nn.Linear(512, 3)
    opt = torch.optim.AdamW(list(enc.parameters()) + list(head.parameters()), lr=3e-4, weight_decay=1e-4)
    g = torch.Generator().manual_seed(seed)
    enc.train()
    t0 = time.perf_counter()
    for _ in range(steps):
        idx = torch.randint(0, n_train, (64,), generator=g)
        pred = head(enc(x[idx].float() / 255.0))
        loss = ((pred - y[idx]) ** 2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    train_s = time.perf_counter() - t0
    enc.eval()
    with torch.no_grad():
        pred = torch.cat([head(enc(x[i:i + 128].float() / 255.0)) for i in range(n_train, len(x), 128)])
    pred = pred.numpy() * sd + mu
    err = pred - goals[n_train:]
    dist = np.linalg.norm(err, axis=1)
    return {"rmse_cm": [round(float(e), 2) for e in 100 * np.sqrt((err ** 2).mean(0))],
            "dist_p50_cm": round(float(100 * np.median(dist)), 2),
            "within_2cm": round(float((dist < 0.02).mean()), 3), "within_5cm": round(float((dist < 0.05).mean()), 3),
            "final_train_loss": round(float(loss.detach()), 4), "train_s": round(train_s, 1), "test_frames": len(dist)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", default="reach-v3,push-v3")
    ap.add_argument("--variants", default="lowpoly@84,lowpoly@84+msaa,lowpoly@128")
    ap.add_argument("--frames", type=int, default=3000, help="first frames of seeds 0..N-1, 80%% to train")
    ap.add_argument("--episodes", type=int, default=0,
                    help="instead: train on N episodes (N goals) of --frames-per-episode expert frames each, and "
                         "test on the first frames of --test-frames other seeds")
    ap.add_argument("--frames-per-episode", type=int, default=50)
    ap.add_argument("--test-frames", type=int, default=600)
    ap.add_argument("--steps", type=int, default=800)
    ap.add_argument("--width", type=int, default=32, help="encoder width (make demo's in fp32: 32)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="benchmarks/results/goal_readout.json")
    args = ap.parse_args()
    import torch

    from baku.suites.metaworld import MetaWorldSuite

    torch.set_num_threads(args.threads)
    suite = MetaWorldSuite()
    variants = [v for v in args.variants.split(",") if v]
    before = load_info()
    results: dict[str, dict] = {}
    for task in [t for t in args.tasks.split(",") if t]:
        results[task] = {}
        for v in variants:
            if args.episodes:  # as demonstrations give it: few goals, many frames each; tested on new goals
                train_f, train_g = render_frames(suite, task, v, range(args.episodes), args.frames_per_episode)
                test_f, test_g = render_frames(suite, task, v, range(TEST_SEED0, TEST_SEED0 + args.test_frames))
                frames, goals, n_train = np.concatenate([train_f, test_f]), np.concatenate([train_g, test_g]), len(train_f)
            else:
                frames, goals = render_frames(suite, task, v, range(args.frames))
                n_train = int(0.8 * len(goals))
            spread = 100 * goals[n_train:].std(0)
            r = train_probe(frames, goals, n_train, args.steps, args.width, args.seed)
            r["train_frames"], r["train_goals"] = n_train, args.episodes or n_train
            r["goal_std_cm"] = [round(float(e), 2) for e in spread]
            results[task][v] = r
            print(f"{task:22s} {v:20s} rmse x/y/z {r['rmse_cm']} cm (goal spread {r['goal_std_cm']}), "
                  f"median {r['dist_p50_cm']} cm, <2 cm {r['within_2cm']:.2f}, <5 cm {r['within_5cm']:.2f}, "
                  f"train {r['train_s']} s", flush=True)
    after = load_info()
    print()
    print("| task | variant | training goals / frames | held-out error x / y / z (cm) | goal spread x / y / z (cm) "
          "| median (cm) | < 2 cm | < 5 cm |")
    print("|---|---|---|---|---|---|---|---|")
    for task, rows in results.items():
        for v, r in rows.items():
            print(f"| {task} | {v} | {r['train_goals']} / {r['train_frames']} | {' / '.join(map(str, r['rmse_cm']))} | {' / '.join(map(str, r['goal_std_cm']))} "
                  f"| {r['dist_p50_cm']} | {r['within_2cm']:.2f} | {r['within_5cm']:.2f} |")
    write_result(args.out, {"command": " ".join(sys.argv), "args": vars(args), "machine": machine_info(),
                            "load": quiet_label(before, after, own_threads=args.threads), "results": results})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
