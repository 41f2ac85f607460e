"""The model contract: what every architecture (BAKU, and the paper's baselines RT-1 and MT-ACT) offers the
trainer, ``Policy``, evaluation, serving, export and ``baku info``, and the data spec it is built from.

An architecture is a subclass of :class:`PolicyModel` built as ``cls(cfg, spec, stats)`` and registered in
``baku.models.arch`` (its name, label and the config options it accepts). Code outside ``baku.models``
uses only what is declared here:

- attributes ``cfg``, ``spec``, ``history`` (h), ``chunk`` (q), ``cameras``, ``use_proprio``,
  ``use_state``, ``use_lang``, ``goal`` (what ``Policy`` checks observations against), a ``normalizer``
  and the ``instr_emb`` buffer [n_instructions, 384] (both saved in the checkpoint);
- ``loss(batch) -> {"loss": scalar, ...}`` on a training batch: images uint8 [B, T, V, H, W, 3],
  proprio / state [B, T, P], instruction [B] (or lang [B, 384]), actions [B, T, q, A] raw,
  action_mask bool [B, T, q]; every other scalar entry is logged;
- ``predict(batch) -> [B, q, A]`` unnormalized action chunks for the last history step;
- ``param_groups()``: the optimizer's parameter groups (one, unless the architecture trains parts at
  their own learning rates);
- ``prefit_stage()``: the module with a pre-training stage the trainer runs before the first step and
  caches (``needs_fit`` / ``fit`` / ``fit_config`` / ``fit_state`` / ``load_fit_state``), or None;
- ``param_counts()``: parameters per part and ``total``, as ``baku info`` prints them.
"""

from __future__ import annotations

import abc
from dataclasses import asdict, dataclass, field

import torch
import torch.nn as nn


@dataclass
class ModelSpec:
    """What the data looks like; derived from the dataset, stored in every checkpoint."""

    cameras: list[str]
    action_dim: int
    proprio_dim: int = 0
    state_dim: int = 0
    image_size: int = 0
    instructions: list[str] = field(default_factory=list)
    action_meaning: list[str] = field(default_factory=list)
    fps: float = 0.0

    def to_dict(self) -> dict:
        return asdict(self)


class PolicyModel(nn.Module, metaclass=abc.ABCMeta):
    """Base of every architecture; subclasses set the attributes above and implement ``loss`` and ``predict``."""

    arch = "base"
    """The architecture's ``model.arch`` name (``baku.models.arch``)."""

    cfg: object
    spec: ModelSpec
    history: int
    chunk: int
    cameras: list[str]
    use_proprio: bool
    use_state: bool
    use_lang: bool
    goal: bool

    def forward(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        return self.loss(batch)  # DDP and torch.compile wrap forward()

    @abc.abstractmethod
    def loss(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Training batch (module docstring) -> {"loss": scalar, other scalars to log}."""

    @abc.abstractmethod
    def predict(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """Observation batch -> unnormalized action chunks [B, q, A] for the last history step."""

    def param_groups(self) -> list[dict]:
        """Optimizer groups: every parameter at ``train.lr`` unless an architecture says otherwise."""
        return [{"params": list(self.parameters())}]

    def prefit_stage(self) -> nn.Module | None:
        """The part with a pre-training stage on the action chunks (k-means bins, a VQ-VAE, RT-1's bins),
        or None when the architecture has none; the trainer runs the stage while its ``needs_fit()``."""
        return None

    def param_counts(self) -> dict[str, int]:
        """Parameters per top-level module (and 'total')."""
        counts = {name: sum(p.numel() for p in mod.parameters()) for name, mod in self.named_children()}
        counts.update({name: p.numel() for name, p in self.named_parameters(recurse=False)})
        counts = {k: v for k, v in counts.items() if v}
        counts["total"] = sum(p.numel() for p in self.parameters())
        return counts
