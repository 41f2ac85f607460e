"""What the golden tests pin, computed from fixed seeds: shared by ``tests/test_golden.py`` (which compares)
and ``tests/golden/make.py`` (which writes the stored values).

Every value is either a tensor (stored in ``outputs.safetensors``, compared with ``torch.equal``) or a
JSON value (stored in ``golden.json``, compared with ``==``); a tensor too large to store (weights) is
pinned by the sha256 of its bytes. All runs are one-threaded fp32 CPU, so the numbers are bit-for-bit
reproducible on one machine; a change of torch, of the CPU or of the code can change them.

The cases:

- ``model/<case>``: each architecture (BAKU with each head, BAKU on state, RT-1, MT-ACT) built at tiny
  widths from a fixed seed: initial weights, ``loss(batch)`` outputs, ``predict(batch)`` [B, q, A], and one
  AdamW step (its loss, gradient norm and updated weights);
- ``train/<case>``: a tiny ``baku train`` on a toy dataset (the CLI for BAKU; ``train()`` for the rest):
  the loss curve in log.jsonl, the resolved config.json, the checkpoint's weights, metadata and train
  state, and a ``Policy`` loaded from it acting on fixed observations;
- ``presets``: the resolved config of every preset;
- ``eval_plan/<suite>``: the evaluation plan of a Meta-World, LIBERO and DMC checkpoint (no env started);
- ``cli_errors``: what ``baku`` prints (stderr) and returns for a few bad inputs.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch

# Log fields that measure time or the machine's load rather than what was computed.
TIMING_KEYS = {"samples_per_s", "data_wait_s", "compute_s", "data_wait_frac", "train_s", "threads", "time",
               "busy_cores", "load", "wall_s", "thread_changes", "thread_trials", "others_cores"}

MODEL_BASE = ["model.hidden_dim=32", "model.repr_dim=32", "model.head_hidden=32", "model.n_layer=1",
              "model.n_head=2", "model.encoder_width=8", "model.dropout=0.1", "data.chunk=3",
              "train.precision=fp32", "train.fused_kernels=false"]
MODEL_CASES: dict[str, list[str]] = {
    "baku-mlp": ["data.history=2"],
    "baku-mlp-l1-concat": ["model.mlp_loss=l1", "model.tokens=concat", "model.trunk=mlp"],
    "baku-state": ["data.obs=state", "data.history=2"],
    "baku-gmm": ["model.head=gmm", "model.gmm_modes=3"],
    "baku-bet": ["model.head=bet", "model.bet_bins=4", "model.bet_kmeans_iters=5"],
    "baku-vqbet": ["model.head=vqbet", "model.vqbet_codes=4", "model.vqbet_latent=8", "model.vqbet_vqvae_hidden=8",
                   "model.vqbet_vqvae_steps=5", "model.vqbet_vqvae_batch=16"],
    "baku-diffusion": ["model.head=diffusion", "model.diffusion_train_steps=10", "model.diffusion_inference_steps=3"],
    "rt1": ["model.arch=rt1", "data.chunk=1", "data.history=2", "model.rt1_bins=8", "model.rt1_tokens=2"],
    "mtact": ["model.arch=mtact", "data.history=1", "model.mtact_ffn=16", "model.mtact_latent=4",
              "model.mtact_backbone_lr=1e-3"],
}

RUN_BASE = ["train.progress=false", "train.log_every=2", "train.save_every=4", "train.batch_size=4",
            "train.threads=1", "train.steps=6"]
TRAIN_CASES: dict[str, list[str]] = {
    # The defaults for precision and kernels: whatever this CPU resolves them to, as config.json records it.
    "baku-cli": ["data.val_fraction=0.2", "train.val_every=3", "train.ema=0.9"],
    "baku-bet": ["model.head=bet", "model.bet_bins=4", "model.bet_kmeans_iters=5", "train.precision=fp32",
                 "train.fused_kernels=false", "train.schedule=cosine", "train.warmup_steps=2", "train.grad_clip=1.0"],
    "rt1": ["model.arch=rt1", "data.chunk=1", "data.history=2", "model.hidden_dim=32", "model.repr_dim=32",
            "model.n_layer=1", "model.n_head=2", "model.rt1_bins=8", "model.rt1_tokens=2", "train.precision=fp32",
            "train.fused_kernels=false"],
    "mtact": ["model.arch=mtact", "data.history=1", "model.hidden_dim=32", "model.n_layer=1", "model.n_head=2",
              "model.mtact_ffn=16", "model.mtact_latent=4", "train.precision=fp32", "train.fused_kernels=false"],
}


def sha(t: torch.Tensor) -> str:
    t = t.detach().cpu().contiguous()
    h = hashlib.sha256(f"{t.dtype}{list(t.shape)}".encode())
    h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()[:20]


def hashes(sd: dict[str, torch.Tensor]) -> dict[str, str]:
    return {k: sha(v) for k, v in sorted(sd.items())}


# --------------------------------------------------------------------------------------------------
# Models, one step
# --------------------------------------------------------------------------------------------------
def model_cfg(case: str):
    from baku.config import apply_overrides, preset

    return apply_overrides(preset("tiny"), MODEL_BASE + MODEL_CASES[case])


def spec_and_stats(cfg):
    """Two 32 px cameras + proprio (pixels) or a state vector; 3 action dimensions; fixed statistics."""
    from baku.config import to_dict  # noqa: F401  (the config package first: models import it)
    try:
        from baku.models.contract import ModelSpec
    except ImportError:  # before the model contract existed
        from baku.models.baku import ModelSpec

    state = cfg.data.obs == "state"
    spec = ModelSpec(cameras=[] if state else ["front", "wrist"], action_dim=3, proprio_dim=0 if state else 4,
                     state_dim=5 if state else 0, image_size=0 if state else 32,
                     instructions=["push left", "push right"])
    stats = {"actions": {"min": [-1.0, -0.5, 0.0], "max": [1.0, 0.5, 2.0], "mean": [0.0, 0.1, 1.0],
                         "std": [0.5, 0.2, 0.7]}}
    for key, dim in (("proprio", spec.proprio_dim), ("state", spec.state_dim)):
        if dim:
            stats[key] = {"min": [-1.0] * dim, "max": [1.0] * dim, "mean": [0.1] * dim, "std": [0.9] * dim}
    return spec, stats


def batch_for(model, B: int = 3, seed: int = 0) -> dict[str, torch.Tensor]:
    """A training batch: images uint8 [B, T, V, 32, 32, 3], proprio [B, T, 4] | state [B, T, 5],
    actions [B, T, q, 3] raw, action_mask [B, T, q] (the last chunk step of row 0 padded)."""
    # Kept apart from the other tests' batch helpers on purpose: a change there must not move the goldens.
    g = torch.Generator().manual_seed(seed)
    s, T, q = model.spec, model.history, model.chunk
    mask = torch.ones(B, T, q, dtype=torch.bool)
    mask[0, :, -1] = q == 1  # row 0's last chunk step is padding
    b = {"instruction": torch.arange(B) % 2, "actions": torch.rand(B, T, q, s.action_dim, generator=g) * 2 - 1,
         "action_mask": mask}
    views = len(model.cameras)
    if views:
        size = (B, T, views, s.image_size, s.image_size, 3)
        b["images"] = torch.randint(0, 255, size, generator=g, dtype=torch.uint8)
    for key, on, dim in (("proprio", model.use_proprio, s.proprio_dim), ("state", model.use_state, s.state_dim)):
        if on:
            b[key] = torch.randn(B, T, dim, generator=g)
    return b


def _param_groups(model):
    groups = getattr(model, "param_groups", None)
    return groups() if groups is not None else model.parameters()


def model_case(case: str) -> tuple[dict[str, torch.Tensor], dict]:
    """(tensors, JSON values) of one architecture x head at tiny widths."""
    from baku.models.arch import make_model
    from baku.train.loop import make_optimizer

    cfg = model_cfg(case)
    spec, stats = spec_and_stats(cfg)
    torch.manual_seed(0)
    model = make_model(cfg, spec, stats)
    with torch.no_grad():
        model.instr_emb.copy_(torch.randn(model.instr_emb.shape, generator=torch.Generator().manual_seed(7)))
    head = getattr(model, "head", None)
    if head is not None and head.needs_fit():
        rng = np.random.default_rng(0)
        chunks = rng.uniform(-1, 1, (64, model.chunk * spec.action_dim)).astype(np.float32)
        masks = rng.uniform(0, 1, (64, model.chunk)) > 0.2
        torch.manual_seed(1)
        head.fit(chunks, masks, log=lambda *a, **k: None)
    init = hashes(model.state_dict())
    batch = batch_for(model)
    tensors: dict[str, torch.Tensor] = {}
    model.train()
    torch.manual_seed(2)
    for k, v in model.loss(batch).items():
        tensors[f"loss.{k}"] = v.detach().float().reshape(-1)
    model.eval()
    torch.manual_seed(3)
    tensors["predict"] = model.predict(batch)
    model.train()
    opt = make_optimizer(_param_groups(model), cfg)
    torch.manual_seed(4)
    loss = model.loss(batch)["loss"]
    opt.zero_grad(set_to_none=True)
    loss.backward()
    gn = torch.nn.utils.clip_grad_norm_(model.parameters(), float("inf"))
    opt.step()
    tensors["step.loss"] = loss.detach().reshape(-1)
    tensors["step.grad_norm"] = gn.detach().reshape(-1)
    values = {"init": init, "after_step": hashes(model.state_dict()), "param_groups": [
        {k: v for k, v in g.items() if k != "params"} | {"n": len(g["params"])} for g in opt.param_groups]}
    return tensors, values


# --------------------------------------------------------------------------------------------------
# Tiny training runs through the trainer
# --------------------------------------------------------------------------------------------------
def toy_dataset(root: Path) -> Path:
    from baku.data.synthetic import make_toy_dataset

    return Path(make_toy_dataset(root / "toy", episodes_per_task=3, image_size=32, length=(10, 14)))


def _normalize(text: str, root: Path) -> str:
    return text.replace(str(root.resolve()), "<ROOT>").replace(str(root), "<ROOT>")


def _observations(n: int = 2) -> dict:
    from baku.data.synthetic import INSTRUCTIONS, render_block

    x = np.array([0.4, 0.6])[:n]
    return {"images": {"front": render_block(x, 32)}, "proprio": np.stack([x, 1 - x], -1).astype(np.float32),
            "instruction": [INSTRUCTIONS["left"], INSTRUCTIONS["right"]][:n]}


def train_case(case: str, data: Path, root: Path) -> tuple[dict[str, torch.Tensor], dict]:
    """(tensors, JSON values) of a tiny run: losses, config.json, checkpoint contents, Policy actions."""
    from safetensors import safe_open

    from baku.config import apply_overrides, preset
    from baku.train import checkpoint as ckpt

    out = root / "runs"
    args = [f"data.path={data}", f"train.out_dir={out}", f"train.run_name={case}", *RUN_BASE, *TRAIN_CASES[case]]
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        if case == "baku-cli":
            from baku.cli import main

            rc = main(["train", "tiny", *args])
            if rc != 0:
                raise RuntimeError(f"baku train exited {rc}")
            run = out / case
        else:
            from baku.train.loop import train

            run = train(apply_overrides(preset("tiny"), args))
    rows = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    log = [{k: v for k, v in r.items() if k not in TIMING_KEYS} for r in rows]
    ck = ckpt.resolve(run)
    meta = ckpt.read_meta(run)
    meta.pop("path")
    with safe_open(str(ck / ckpt.STATE_FILE), "pt") as f:
        state = {k: f.get_tensor(k) for k in f.keys()}
        state_md = f.metadata()
    from baku.policy import Policy

    pol = Policy.from_checkpoint(run)
    pol.reset(num_envs=2)
    torch.manual_seed(5)
    acts = torch.from_numpy(np.stack([pol.act(_observations()) for _ in range(3)]))
    values = {"log": log, "config_json": _normalize((run / "config.json").read_text(), root),
              "meta": json.loads(_normalize(json.dumps(meta, sort_keys=True), root)),
              "checkpoints": sorted(p.name for p in (run / "checkpoints").iterdir()),
              "files": sorted(p.name for p in ck.iterdir()),
              "weights": hashes(ckpt.load_weights(run)), "train_state": hashes(state),
              "train_state_meta": state_md}
    return {"policy_actions": acts}, values


# --------------------------------------------------------------------------------------------------
# Presets, evaluation plans, CLI errors
# --------------------------------------------------------------------------------------------------
def presets() -> dict:
    from baku.config import PRESETS, preset, to_dict

    return {name: to_dict(preset(name)) for name in sorted(PRESETS)}


EVAL_SUITES = {"metaworld": ["reach-v3", "push-v3"], "dmc": ["cheetah_run", "walker_walk"],
               "libero": ["libero_goal:0", "libero_goal:1"]}


def eval_plans() -> dict:
    """The plan of a checkpoint of each simulated suite (a stand-in policy: what ``plan`` reads of one)."""
    from baku.eval.plan import EvalConfig, env_slots, plan
    from baku.suites import get_suite

    out = {}
    for name, tasks in EVAL_SUITES.items():
        suite = get_suite(name)
        tasks = suite.resolve_tasks(tasks)
        state = name == "dmc"
        cams = [] if state else list(suite.cameras_for(tasks[0]))
        info = {"suite": name, "image_size": 0 if state else 64,
                "tasks_info": {t: {"name": t, "instruction": suite.task(t).instruction} for t in tasks}}
        policy = SimpleNamespace(
            cfg=SimpleNamespace(suite=name, model=SimpleNamespace(prompt="text")),
            meta={"path": f"/ckpt/{name}", "dataset": {"info": info}},
            spec=SimpleNamespace(instructions=[suite.task(t).instruction for t in tasks],
                                 image_size=0 if state else 64, fps=10.0),
            model=SimpleNamespace(cameras=cams))
        for label, cfg in (("default", EvalConfig()), ("set", EvalConfig(tasks=tasks[:1], episodes=3, horizon=20,
                                                                          success="last", workers=2, envs=2))):
            planned = plan(policy, cfg)
            p = planned.record()
            p["slots"] = list(env_slots(planned.suite_def, cfg, len(planned.tasks) * planned.episodes))
            out[f"{name}/{label}"] = json.loads(json.dumps(p, default=str))
    return out


def cli_errors(root: Path) -> dict:
    """stderr and exit status of ``baku`` for bad inputs (each should print one line, no traceback)."""
    from baku.cli import main

    cases = {
        "unknown-preset": ["train", "nosuch"],
        "bad-override": ["train", "tiny", "model.nosuch=1"],
        "bad-value": ["train", "tiny", "train.steps=-1", f"data.path={root}"],
        "no-data-path": ["train", "tiny"],
        "missing-dataset": ["train", "tiny", f"data.path={root}/missing"],
        "info-missing": ["info", f"{root}/missing"],
        "resume-missing": ["train", "--resume", f"{root}/missing"],
    }
    out = {}
    for name, argv in cases.items():
        err = io.StringIO()
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
            try:
                rc = main(argv)
            except SystemExit as e:
                rc = e.code
        out[name] = {"rc": rc, "stderr": _normalize(err.getvalue(), root)}
    return out


def compute_all(root: Path) -> tuple[dict[str, torch.Tensor], dict]:
    """Every golden value, computed under ``root`` (a scratch folder)."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    torch.set_num_threads(1)
    tensors: dict[str, torch.Tensor] = {}
    values: dict = {}
    for case in MODEL_CASES:
        t, v = model_case(case)
        tensors.update({f"model/{case}/{k}": x for k, x in t.items()})
        values[f"model/{case}"] = v
    data = toy_dataset(root)
    for case in TRAIN_CASES:
        t, v = train_case(case, data, root)
        tensors.update({f"train/{case}/{k}": x for k, x in t.items()})
        values[f"train/{case}"] = v
    values["presets"] = presets()
    values["eval_plan"] = eval_plans()
    values["cli_errors"] = cli_errors(root)
    return tensors, values
