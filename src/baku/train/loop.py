"""The training loop: AdamW, bf16 autocast, optional schedule / clipping / EMA / compile, DDP, exact resume.

One command for every scale::

    baku train metaworld data.path=D                          # CPU or one GPU
    torchrun --nproc_per_node 4 -m baku train metaworld data.path=D   # DDP (NCCL on GPU, gloo on CPU)

``train.batch_size`` is the global batch; each rank takes its shard of the step's batch,
so N ranks see exactly the samples of one process.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import time
from dataclasses import replace
from pathlib import Path

import torch
import torch.distributed as dist

from baku.config import Config, ConfigError, dumps, from_dict  # noqa: F401
from baku.models.arch import check_arch
from baku.train import checkpoint as ckpt
from baku.train import init_from, latest, rng
from baku.train.build import build, fingerprint
from baku.train.contention import governor_for, loader_worker_pids
from baku.train.loader import BatchStream
from baku.train.logger import RunLogger
from baku.train.setup import configure_runtime


def device_type(device_pref: str) -> str:
    """``train.device`` as the kind of device training runs on: 'cuda' or 'cpu' ('auto': CUDA where available)."""
    use_cuda = torch.cuda.is_available() if device_pref == "auto" else device_pref.startswith("cuda")
    return "cuda" if use_cuda else "cpu"


def _dist_setup(device_pref: str, batch_size: int) -> tuple[int, int, torch.device]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    if batch_size % world:  # before any collective: every rank stops here with the same message
        raise ConfigError(f"train.batch_size={batch_size} is the global batch and must divide by the world size "
                          f"{world} (each rank takes an equal shard); use a multiple of {world}, e.g. "
                          f"train.batch_size={max(world, batch_size // world * world)}")
    use_cuda = device_type(device_pref) == "cuda"
    if use_cuda and not torch.cuda.is_available():
        raise RuntimeError("train.device=cuda but no CUDA device is available")
    device = torch.device(f"cuda:{local}" if use_cuda else "cpu")
    if use_cuda:
        torch.cuda.set_device(device)
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if use_cuda else "gloo")
    return rank, world, device


def make_optimizer(params, cfg: Config) -> torch.optim.AdamW:
    """AdamW, as the paper. The fused implementation where torch has one for the device: on our CPU
    one step over BAKU's ~9M parameters takes ~10 ms instead of ~43 ms for the per-tensor loop (the
    update rule is the same; the state dict too, so checkpoints resume under either)."""
    params = list(params)
    kw = dict(lr=cfg.train.lr, weight_decay=cfg.train.weight_decay)
    try:
        return torch.optim.AdamW(params, fused=True, **kw)
    except (RuntimeError, TypeError, ValueError):  # older torch or a device without a fused kernel
        return torch.optim.AdamW(params, **kw)


def _lr_lambda(cfg: Config):
    t = cfg.train

    def f(step: int) -> float:
        if t.warmup_steps and step < t.warmup_steps:
            return (step + 1) / t.warmup_steps
        if t.schedule == "cosine":
            p = (step - t.warmup_steps) / max(1, t.steps - t.warmup_steps)
            return 0.5 * (1 + math.cos(math.pi * min(1.0, p)))
        return 1.0
    return f


class EMA:
    """Exponential moving average of every floating tensor in the state dict (fp32)."""

    def __init__(self, model: torch.nn.Module, decay: float):
        self.decay = decay
        self.shadow = {k: v.detach().clone().float() for k, v in model.state_dict().items()}

    @torch.no_grad()
    def update(self, model: torch.nn.Module) -> None:
        for k, v in model.state_dict().items():
            if v.dtype.is_floating_point:
                self.shadow[k].mul_(self.decay).add_(v.detach().float(), alpha=1 - self.decay)
            else:
                self.shadow[k].copy_(v)


def _to_device(batch: dict, device: torch.device) -> dict:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


def _validate(model, sampler, cfg: Config, device, autocast) -> float:
    """Mean loss over ``train.val_batches`` fixed validation batches. Seeded and isolated from the
    training stream (the diffusion head draws noise and timesteps): the value depends on the weights
    only, and a run that validates resumes like one that does not."""
    model.eval()
    losses = []
    with rng.isolated(device, seed=cfg.train.seed + 1), torch.no_grad(), autocast():
        for i in range(cfg.train.val_batches):
            b = sampler.batch(i, min(cfg.train.batch_size, 64))
            losses.append(float(model.loss(_to_device({k: torch.from_numpy(v) for k, v in b.as_dict().items()},
                                                       device))["loss"]))
    model.train()
    return sum(losses) / len(losses)


def train(cfg: Config, resume: str | os.PathLike | None = None, max_steps: int | None = None) -> Path:
    """Train and return the run directory. ``resume``: a run directory to continue (its config is used).
    ``max_steps``: stop after this step (checkpointing) even if ``train.steps`` is larger (for tests/pausing)."""
    rank, world, device = _dist_setup(cfg.train.device, cfg.train.batch_size)
    if resume is not None:  # the caller passes the run's saved config (plus any overrides)
        run_dir = latest.follow(resume)  # runs/latest -> the run it points at
        if not (run_dir / "config.json").exists():
            raise ckpt.CheckpointError(f"{run_dir}: not a run directory (no config.json)")
        if (run_dir / "checkpoints" / "latest").exists():  # before config.json is rewritten
            check_arch(ckpt.read_meta(run_dir)["config"], cfg.model.arch, str(run_dir))
    else:
        name = cfg.train.run_name or f"{cfg.preset}-{time.strftime('%Y%m%d-%H%M%S')}"
        run_dir = Path(cfg.train.out_dir) / name
    runtime = configure_runtime(cfg, device, world)
    # The run's config records the resolved precision (config.json, checkpoints; autocast() reads it); the
    # caller's config keeps what it asked for.
    cfg = replace(cfg, train=replace(cfg.train, precision=runtime.precision.precision))
    t = cfg.train
    # Fewer threads while other processes keep cores busy: a spinning OpenMP team stalls beside them.
    gov = governor_for(t.adapt_threads and device.type == "cpu" and world == 1, runtime.threads,
                       cfg.data.num_workers, lambda: loader_worker_pids(stream))
    if rank == 0:
        print(runtime.precision.log_line(), flush=True)
    rng.seed_all(t.seed)
    built = build(cfg)
    model = built.model.to(device)
    if t.channels_last:
        model = model.to(memory_format=torch.channels_last)
    if rank == 0:
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "config.json").write_text(dumps(cfg))
        latest.update(run_dir)  # OUT_DIR/latest -> this run
    # Pre-train -> fine-tune: after the model and the new data's statistics, before pre-fit and optimizer.
    resuming = resume is not None and (run_dir / "checkpoints" / "latest").exists()
    init_from.apply(model, cfg, built.meta, run_dir, resuming, rank)
    head = model.prefit_stage()
    if head is not None and head.needs_fit():
        from baku.train.prefit import prefit_head

        chunks, masks = _fit_chunks(built, model)
        with rng.isolated(device):  # fitted or restored from the cache: the same stream afterwards
            prefit_head(head, chunks, masks, Path(t.out_dir) / ".cache" / "prefit",
                        fingerprint(built.store, built.train_sampler.episodes.tolist()),
                        log=print if rank == 0 else (lambda *a, **k: None))
    opt = make_optimizer(model.param_groups(), cfg)  # MT-ACT trains its backbone at its own learning rate
    sched = torch.optim.lr_scheduler.LambdaLR(opt, _lr_lambda(cfg))
    start = 0
    ema = EMA(model, t.ema) if t.ema > 0 else None
    if resume is not None and (run_dir / "checkpoints" / "latest").exists():
        start, raw = ckpt.load_train_state(run_dir, opt, device)
        weights = ckpt.load_weights(run_dir)
        model.load_state_dict(raw if raw is not None else weights)
        if ema is not None:
            ema.shadow = {k: v.float().to(device) for k, v in weights.items()}
        sched = torch.optim.lr_scheduler.LambdaLR(opt, _lr_lambda(cfg), last_epoch=start - 1)
    net = model
    if world > 1:
        net = torch.nn.parallel.DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda"
                                                        else None)
    loss_fn = torch.compile(net) if t.compile else net

    def autocast():
        if t.precision == "bf16":
            return torch.autocast(device.type, dtype=torch.bfloat16)
        return contextlib.nullcontext()

    stop = min(t.steps, max_steps if max_steps is not None else t.steps)
    with rng.isolated(device):  # a DataLoader iterator draws its workers' base seed from torch's generator
        stream = BatchStream(built.train_sampler, start, stop, t.batch_size, rank, world, cfg.data.num_workers,
                             cfg.data.prefetch, pin=device.type == "cuda")
    logger = RunLogger(run_dir, enabled=rank == 0)
    # Training wall clock, continued across resumes: learning curves plot success against it.
    clock0, t_clock = (logger.last("train_s", 0.0) if resuming else 0.0), _clock()
    bar = None
    if rank == 0 and t.progress and stop > start:
        bar = _progress_bar(start, stop, t.time_limit_min)
    bg = _background_eval(cfg, run_dir, built.store.info.get("suite", "")) if rank == 0 else None
    model.train()
    acc = {"loss": 0.0, "n": 0, "wait": 0.0, "t0": time.perf_counter(), "gn": 0.0}

    def save(step: int):
        if rank != 0:
            return
        sd = ema.shadow if ema is not None else model.state_dict()
        ckpt.save_checkpoint(run_dir, step, sd, built.meta, opt, raw_sd=model.state_dict() if ema else None,
                             keep=t.keep_checkpoints, device=device)

    out_of_time = _time_limit(t.time_limit_min, clock0, t_clock, world, device)
    if out_of_time(start) and stop > start:
        print(f"train: the run's training clock already reached train.time_limit_min={t.time_limit_min:g} "
              f"at step {start}; nothing to train", flush=True)
        stop = start
    try:
        for step in range(start, stop):
            batch = _to_device(stream.next(), device)
            with autocast():
                out = _loss(loss_fn, batch)
            loss = out["loss"]
            opt.zero_grad(set_to_none=True)
            loss.backward()
            gn = torch.nn.utils.clip_grad_norm_(model.parameters(), t.grad_clip if t.grad_clip > 0 else float("inf"))
            opt.step()
            sched.step()
            if ema is not None:
                ema.update(model)
            acc["loss"] += float(loss.detach())
            acc["gn"] += float(gn)
            acc["n"] += 1
            if gov is not None and (change := gov.step(step + 1)) is not None and rank == 0:
                (bar.write if bar is not None else print)(change.log_line(gov.cores))
            done = step + 1
            if bar is not None:
                bar.update(1)
            if done < stop and out_of_time(done):
                if rank == 0:
                    print(f"\ntrain: train.time_limit_min={t.time_limit_min:g} reached at step {done} of "
                          f"{t.steps}; saving and stopping", flush=True)
                stop = done
            # Validation runs on its own schedule (train.val_every), not only on log steps; its row is logged.
            val_due = built.val_sampler is not None and rank == 0 and (
                (t.val_every and done % t.val_every == 0) or done == stop)
            if done % t.log_every == 0 or done == stop or val_due:
                dt = time.perf_counter() - acc["t0"]
                wait = stream.wait_s - acc["wait"]
                row = {"loss": acc["loss"] / acc["n"], "lr": sched.get_last_lr()[0], "grad_norm": acc["gn"] / acc["n"],
                       "samples_per_s": acc["n"] * t.batch_size / dt, "data_wait_s": wait, "compute_s": dt - wait,
                       "data_wait_frac": wait / dt, "train_s": round(clock0 + _clock() - t_clock, 2)}
                row.update({k: float(v) for k, v in out.items() if k != "loss" and torch.is_tensor(v) and v.numel() == 1})
                if gov is not None:
                    row.update(gov.metrics())
                if val_due:
                    row["val_loss"] = _validate(model, built.val_sampler, cfg, device, autocast)
                logger.log(done, row)
                if bg is not None and (ev := bg.poll()) is not None:
                    _log_eval(logger, ev)
                if bar is not None:
                    post = {"loss": f"{row['loss']:.4f}", "sps": f"{row['samples_per_s']:.0f}"}
                    if t.time_limit_min > 0:  # whichever ends the run first: the clock or train.steps
                        left = min(t.time_limit_min * 60.0 - row["train_s"], (stop - done) * dt / acc["n"])
                        post["left"] = f"{max(left, 0.0) / 60:.1f}min"
                    bar.set_postfix(post)
                acc.update(loss=0.0, n=0, gn=0.0, wait=stream.wait_s, t0=time.perf_counter())
            eval_due = bg is not None and done % t.eval_every == 0
            if (done % t.save_every == 0 or eval_due) and done != stop:
                save(done)
                if eval_due:
                    bg.maybe_start(done, ckpt.resolve(run_dir))
            if done == stop:
                break
        if stop > start:
            save(stop)
        if bg is not None:  # finish the running evaluation; evaluate the last step if it is due
            if (ev := bg.poll(wait=True)) is not None:
                _log_eval(logger, ev)
            if stop > start and stop % t.eval_every == 0 and bg.maybe_start(stop, ckpt.resolve(run_dir)):
                print(f"evaluating step {stop} in the simulator ({run_dir / 'evals'})", flush=True)
                _log_eval(logger, bg.poll(wait=True))
        if rank == 0 and t.eval_every:
            from baku.eval.report import success_curve

            success_curve(run_dir / "log.jsonl", run_dir / "success_vs_minutes.png")
    finally:
        if bg is not None:
            bg.close()
        if gov is not None:  # what runs after training in this process gets the configured threads back
            torch.set_num_threads(gov.max_threads)
        stream.close()
        logger.close()
        if bar is not None:
            bar.close()
    if world > 1:
        dist.barrier()
    return run_dir


_clock = time.perf_counter
"""The training clock (``train_s``, train.time_limit_min); tests replace it with a simulated one."""


def _progress_bar(start: int, stop: int, time_limit_min: float):
    """tqdm over steps. Under a time limit the run usually ends long before ``train.steps`` (``baku demo``
    sets 100,000), so a bar to that total, with its ETA of hours, would mislead: it shows the steps, their
    rate and a ``left=`` estimate (the clock's limit or the steps, whichever comes first) instead."""
    from tqdm import tqdm

    fmt = "{desc}: {n_fmt} steps [{elapsed}, {rate_fmt}{postfix}]" if time_limit_min > 0 else None
    return tqdm(total=stop, initial=start, desc="train", unit="step", dynamic_ncols=True, mininterval=1.0,
                bar_format=fmt)


def _time_limit(minutes: float, clock0: float, t_clock: float, world: int, device):
    """``out_of_time(step) -> bool`` for train.time_limit_min (never true when 0). Under DDP rank 0's clock
    decides, broadcast every step, so that every rank stops at the same step."""
    if minutes <= 0:
        return lambda step: False
    limit_s = minutes * 60.0

    def out_of_time(step: int) -> bool:
        over = clock0 + _clock() - t_clock >= limit_s
        if world > 1:
            flag = torch.tensor([1.0 if over else 0.0], device=device)
            dist.broadcast(flag, src=0)
            over = bool(flag.item())
        return over

    return out_of_time


def _background_eval(cfg: Config, run_dir: Path, data_suite: str):
    """The evaluator for ``train.eval_every`` (None when off); refuses suites it cannot simulate."""
    t = cfg.train
    if t.eval_every <= 0:
        return None
    from baku.eval.background import BackgroundEval
    from baku.suites import is_simulated, run_suite, suite_names

    suite = run_suite(cfg.suite, data_suite)
    if not is_simulated(suite):
        raise ConfigError(f"train.eval_every={t.eval_every}: suite {suite!r} has no simulator here; "
                          f"evaluation during training runs for {', '.join(suite_names())} (set train.eval_every=0)")
    return BackgroundEval(run_dir, t.eval_every, t.eval_tasks, t.eval_episodes, horizon=t.eval_horizon,
                          success=t.eval_success)


def _log_eval(logger: RunLogger, row: dict) -> None:
    if "eval_error" in row:
        print(f"warning: evaluation of step {row['eval_step']} failed: {row['eval_error']}", flush=True)
    logger.log(row["eval_step"], row)


def _loss(net, batch):
    # DDP needs forward() to be the call; the model's loss is reached through it.
    if isinstance(net, torch.nn.parallel.DistributedDataParallel) or hasattr(net, "_orig_mod"):
        return net(batch)
    return net.loss(batch)


def _fit_chunks(built, model, max_windows: int = 200_000):
    """Normalized training chunks [N, q*A] and masks [N, q] for pre-fit head stages (k-means, VQ-VAE)."""
    import numpy as np

    s = built.train_sampler
    n = min(s.num_frames, max_windows)
    eps, anchors = [], []
    for e, L in zip(s.episodes.tolist(), s.lengths.tolist()):
        eps += [e] * L
        anchors += list(range(L))
    idx = np.random.default_rng(0).permutation(len(eps))[:n]
    eps, anchors = np.array(eps)[idx], np.array(anchors)[idx]
    cams, s.cameras = s.cameras, []  # actions only: skip image reads
    try:
        chunks, masks = [], []
        for i in range(0, n, 4096):
            b = s.fetch(eps[i:i + 4096], anchors[i:i + 4096])
            a = torch.from_numpy(b.actions[:, -1])
            chunks.append(model.normalizer.normalize("actions", a.to(model.normalizer.actions_offset.device)).cpu()
                          .reshape(len(a), -1).numpy())
            masks.append(b.action_mask[:, -1])
    finally:
        s.cameras = cams
    return np.concatenate(chunks), np.concatenate(masks)
