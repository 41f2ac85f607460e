"""Whole-config checks: ranges, combinations that cannot train, and options an architecture does not support
(declared with the architecture, ``baku.models.arch``).

Each failure is a :class:`ConfigError` naming the key and the value it got.
"""

from __future__ import annotations

from baku.config.schema import Config, ConfigError
from baku.models.arch import get_arch


MIN_IMAGE_SIZE = 16
"""The smallest image side the encoder takes: it downsamples by 8 before its spatial softmax."""


def validate(cfg: Config) -> None:
    arch = get_arch(cfg.model.arch)  # and the options it does not support (baku.models.arch)
    checks = [
        (cfg.data.history >= 1, "data.history must be >= 1"),
        (cfg.data.chunk >= 1, "data.chunk must be >= 1"),
        (cfg.data.goal_k >= 0 and cfg.data.goal_jitter >= 0, "data.goal_k and data.goal_jitter must be >= 0"),
        (0 <= cfg.data.val_fraction < 1, "data.val_fraction must be in [0, 1)"),
        (cfg.data.augment_pad >= 0, f"data.augment_pad={cfg.data.augment_pad} must be >= 0"),
        (cfg.data.augment != "shift" or not cfg.model.image_size or 2 * cfg.data.augment_pad < cfg.model.image_size,
         f"data.augment_pad={cfg.data.augment_pad} is too large for model.image_size={cfg.model.image_size} "
         "(needs 2 * pad < size)"),
        (cfg.train.warmup_steps <= cfg.train.steps, f"train.warmup_steps={cfg.train.warmup_steps} is longer than "
         f"training (train.steps={cfg.train.steps})"),
        (all(e >= 0 for e in cfg.data.val_episodes), f"data.val_episodes: episode indices are >= 0, got "
                                                      f"{[e for e in cfg.data.val_episodes if e < 0][:1]}"),
        (not (cfg.data.val_episodes and cfg.data.val_fraction), "data.val_episodes and data.val_fraction: "
                                                                "hold out episodes by name or by fraction, not both "
                                                                "(with data.val_episodes, set data.val_fraction=0)"),
        (cfg.model.mlp_loss == "mse" or (cfg.model.head == "mlp" and not arch.own_head),
         f"model.mlp_loss={cfg.model.mlp_loss} applies to BAKU's MLP head (model.head=mlp, model.arch=baku); "
         f"this config has model.head={cfg.model.head}, model.arch={cfg.model.arch}"),
        (cfg.train.steps >= 1, "train.steps must be >= 1"),
        (cfg.train.time_limit_min >= 0, f"train.time_limit_min={cfg.train.time_limit_min} must be >= 0 (0 = off)"),
        (cfg.train.batch_size >= 1, "train.batch_size must be >= 1"),
        (cfg.train.lr > 0, "train.lr must be > 0"),
        (0 <= cfg.train.ema < 1, "train.ema must be in [0, 1)"),
        (cfg.train.init_strict or bool(cfg.train.init_from.strip()),
         "train.init_strict=false has no effect without train.init_from=CHECKPOINT"),
        (cfg.model.image_size == 0 or cfg.model.image_size >= MIN_IMAGE_SIZE,
         f"model.image_size={cfg.model.image_size}: use 0 (the dataset's size) or >= {MIN_IMAGE_SIZE} (the encoder "
         "downsamples by 8 before its spatial softmax)"),
        (cfg.model.encoder_width >= 8 and cfg.model.encoder_width % 8 == 0,
         f"model.encoder_width={cfg.model.encoder_width} must be a positive multiple of 8 (GroupNorm's 8 groups)"),
        (cfg.model.hidden_dim % max(cfg.model.n_head, 1) == 0, "model.hidden_dim must be divisible by model.n_head"),
        (cfg.model.n_layer >= 1 and cfg.model.n_head >= 1, "model.n_layer and model.n_head must be >= 1"),
        (0 <= cfg.model.dropout < 1, "model.dropout must be in [0, 1)"),
        (cfg.policy.ensemble_m >= 0, "policy.ensemble_m must be >= 0"),
    ]
    for ok, msg in checks + arch.rules(cfg):
        if not ok:
            raise ConfigError(msg)
