"""Dataset + config -> model, samplers and the metadata every checkpoint carries."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from baku.config import Config, to_dict
from baku.data.checks import check_store
from baku.data.sampler import WindowSampler, split_episodes
from baku.data.store import DatasetError, EpisodeStore
from baku.models.arch import make_model
from baku.models.contract import ModelSpec, PolicyModel


@dataclass
class Built:
    store: EpisodeStore
    model: PolicyModel
    train_sampler: WindowSampler
    val_sampler: WindowSampler | None
    meta: dict  # config / spec / stats, stored in every checkpoint


def _limit_per_task(store: EpisodeStore, ids: list[int], k: int) -> list[int]:
    if k <= 0:
        return ids
    seen: dict[str, int] = {}
    out = []
    for i in ids:
        t = store.episodes[i]["task"]
        if seen.get(t, 0) < k:
            out.append(i)
            seen[t] = seen.get(t, 0) + 1
    return out


def split_train_val(store: EpisodeStore, cfg: Config) -> tuple[list[int], list[int]]:
    """Training and validation episode indices. By default every episode trains (the authors' code has no
    validation split). ``data.val_episodes`` names held-out episodes, ``data.val_fraction`` draws a fraction
    of each task's (seeded by ``train.seed``); either way held-out episodes are chosen first and are never
    trained on, and ``data.max_episodes_per_task`` caps the training episodes that remain."""
    d = cfg.data
    if d.val_episodes:
        missing = [e for e in d.val_episodes if not 0 <= e < len(store)]
        if missing:
            raise DatasetError(f"data.val_episodes: episode {missing[0]} is not in {store.root} (it has "
                               f"{len(store)} episodes, 0-{len(store) - 1})")
        val = sorted(set(d.val_episodes))
        held = set(val)
        train = [i for i in range(len(store)) if i not in held]
    else:
        train, val = split_episodes(store, d.val_fraction, cfg.train.seed)
    train = _limit_per_task(store, train, d.max_episodes_per_task)
    if not train:
        raise DatasetError(f"data.val_episodes: holds out all {len(store)} episodes of {store.root}; "
                           f"nothing is left to train on")
    return train, val


def _image_size(store: EpisodeStore, cams: list[str], cfg: Config) -> None:
    """Check the cameras' image size against model.image_size; 0 takes the dataset's (written into ``cfg``,
    so config.json and every checkpoint record the size the model was trained on)."""
    sizes = {c: store.keys[f"images.{c}"]["shape"][:2] for c in cams}
    (h, w), want = sizes[cams[0]], cfg.model.image_size
    for c, s in sizes.items():
        if s != [h, w]:
            raise DatasetError(f"{store.root}: camera {c!r} has {s[0]}x{s[1]} images, {cams[0]!r} {h}x{w}; the cameras "
                               f"share one image size: re-import with --image-size N (or pick data.cameras)")
    if h != w:
        raise DatasetError(f"{store.root}: images are {h}x{w}; the model takes square images: re-import with "
                           f"--image-size N to resize them")
    if want == 0:
        if h < 16:
            raise DatasetError(f"{store.root}: images are {h}x{w}; model.image_size=0 takes the dataset's size, which "
                               f"must be >= 16 (the encoder downsamples by 8): re-import with --image-size 16 or more")
        cfg.model.image_size = h
    elif h != want:
        raise DatasetError(f"{store.root}: images are {h}x{w} but model.image_size={want}; set model.image_size={h} "
                           f"(or 0: the dataset's size), or re-import with --image-size {want}")


def build(cfg: Config, embed_text: bool = True) -> Built:
    d = cfg.data
    if not d.path:
        raise DatasetError("data.path is not set: pass data.path=/path/to/dataset")
    store = EpisodeStore(d.path)
    cams = list(d.cameras) or store.cameras
    unknown = [c for c in cams if c not in store.cameras]
    if unknown:
        raise DatasetError(f"{store.root}: camera {unknown[0]!r} is not in the dataset (cameras: {store.cameras})")
    need = ["actions"] + ([f"images.{c}" for c in cams] if d.obs == "pixels" else ["state"])
    check_store(store, need)
    if store.stats is None:
        raise DatasetError(f"{store.root}: stats.json is missing (the dataset was not closed by DatasetWriter)")
    if d.obs == "pixels":
        _image_size(store, cams, cfg)
    train_ids, val_ids = split_train_val(store, cfg)
    info = store.info
    spec = ModelSpec(cameras=cams if d.obs == "pixels" else [], action_dim=store.dim("actions"),
                     proprio_dim=store.dim("proprio"), state_dim=store.dim("state"),
                     image_size=cfg.model.image_size if d.obs == "pixels" else 0,
                     instructions=store.instructions, action_meaning=list(info.get("action_meaning", [])),
                     fps=float(info.get("fps", 0) or 0))
    model = make_model(cfg, spec, store.stats)  # the architecture model.arch names (baku.models.arch)
    if embed_text and cfg.model.language:
        import torch

        from baku.models.text import embed

        model.instr_emb.copy_(torch.from_numpy(embed(store.instructions)))
    kw = dict(history=d.history, chunk=d.chunk, balance=d.balance, cameras=spec.cameras, goal=cfg.model.prompt,
              goal_k=d.goal_k, goal_jitter=d.goal_jitter)
    # augmentation in the training sampler only: validation, evaluation and serving see images as they are
    train_s = WindowSampler(store, train_ids, seed=cfg.train.seed, augment=d.augment, augment_pad=d.augment_pad, **kw)
    val_s = WindowSampler(store, val_ids, seed=cfg.train.seed + 1, **kw) if val_ids else None
    meta = {"config": to_dict(cfg), "spec": spec.to_dict(), "stats": store.stats,
            "dataset": {"path": str(store.root), "episodes": len(store), "train_episodes": len(train_ids),
                        "val_episodes": len(val_ids), "train_episode_ids": train_ids, "val_episode_ids": val_ids,
                        "info": info}}
    return Built(store, model, train_s, val_s, meta)


def fingerprint(store: EpisodeStore, episodes: list[int]) -> str:
    """Identifies the training data (for caches of pre-fitted head stages)."""
    import hashlib

    h = hashlib.sha256(str(store.root.resolve()).encode())
    h.update(np.asarray(episodes, np.int64).tobytes())
    h.update(store.lengths[episodes].tobytes())
    h.update(repr(store.stats).encode())
    return h.hexdigest()[:16]
