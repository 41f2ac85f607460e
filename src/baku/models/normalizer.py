"""Normalizer that lives inside the model, so a checkpoint's weights carry its statistics."""

from __future__ import annotations

import torch
import torch.nn as nn

EPS = 1e-6


class Normalizer(nn.Module):
    """x_norm = (x - offset) / scale per key; ``mode`` minmax maps [min, max] to [-1, 1].

    stats: ``{key: {"min", "max", "mean", "std": [D]}}`` as written by ``compute_stats``.
    Dimensions that never vary get scale 1, so they normalize to 0 instead of dividing by 0.
    """

    def __init__(self, stats: dict, modes: dict[str, str]):
        super().__init__()
        self.keys = sorted(k for k in modes if k in stats)
        for key in self.keys:
            s, mode = stats[key], modes[key]
            lo, hi = torch.tensor(s["min"]), torch.tensor(s["max"])
            if mode == "minmax":
                offset, scale = (hi + lo) / 2, (hi - lo) / 2
            elif mode == "meanstd":
                offset, scale = torch.tensor(s["mean"]), torch.tensor(s["std"])
            elif mode == "identity":
                offset, scale = torch.zeros_like(lo), torch.ones_like(lo)
            else:
                raise ValueError(f"unknown normalization {mode!r} for {key}")
            scale = torch.where(scale < EPS, torch.ones_like(scale), scale)
            self.register_buffer(f"{key}_offset", offset.float())
            self.register_buffer(f"{key}_scale", scale.float())

    def normalize(self, key: str, x: torch.Tensor) -> torch.Tensor:
        return (x - getattr(self, f"{key}_offset")) / getattr(self, f"{key}_scale")

    def unnormalize(self, key: str, x: torch.Tensor) -> torch.Tensor:
        return x * getattr(self, f"{key}_scale") + getattr(self, f"{key}_offset")
