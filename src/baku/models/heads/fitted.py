"""Base class for heads with a pre-training stage on the action chunks (BeT k-means, VQ-BeT VQ-VAE).

The fitted state lives in registered buffers / frozen parameters whose shapes are fixed at
construction, so ``load_state_dict`` of a checkpoint restores it with nothing else. The
pre-fit stage (``baku.train.prefit``) caches exactly those tensors (``fit_state``) under a
key built from ``fit_config`` and the data, so a second run or a resume skips the fit.
"""

from __future__ import annotations

import numpy as np
import torch

from baku.models.heads.base import ActionHead


class FittedHead(ActionHead):
    """Subclasses set ``fit_prefixes`` (state-dict key prefixes that hold fitted state) and
    implement ``_fit`` and ``fit_config``."""

    fit_prefixes: tuple[str, ...] = ()

    def __init__(self, in_dim: int, action_dim: int, chunk: int, cfg):
        super().__init__(in_dim, action_dim, chunk, cfg)
        # uint8, not float: a whole-model weight EMA copies integer buffers instead of averaging them.
        self.register_buffer("fitted", torch.zeros(1, dtype=torch.uint8))

    # --- interface used by the trainer / prefit stage ---------------------------------------
    def needs_fit(self) -> bool:
        """True until the stage has run (or its state was restored from a cache or a checkpoint)."""
        return not bool(self.fitted.item())

    def is_fitted(self) -> bool:
        return bool(self.fitted.item())

    def fit(self, chunks: np.ndarray, masks: np.ndarray, log=print) -> None:
        """Run the stage on normalized chunks [N, q*A] and masks [N, q]."""
        chunks = np.asarray(chunks, dtype=np.float32).reshape(len(chunks), -1)
        masks = np.asarray(masks, dtype=bool).reshape(len(masks), -1)
        if chunks.shape[1] != self.out_dim or masks.shape[1] != self.chunk or len(chunks) != len(masks):
            raise ValueError(f"{self.name} fit: expected chunks [N, {self.out_dim}] and masks [N, {self.chunk}], got "
                             f"{list(chunks.shape)} and {list(masks.shape)}")
        if len(chunks) == 0:
            raise ValueError(f"{self.name} fit: no training chunks")
        self._fit(chunks, masks, log)
        self.fitted.fill_(1)

    def _fit(self, chunks: np.ndarray, masks: np.ndarray, log) -> None:
        raise NotImplementedError

    def fit_config(self) -> dict:
        """Everything the fitted state depends on besides the data (part of the cache key)."""
        return {"head": self.name, "action_dim": self.action_dim, "chunk": self.chunk}

    def fit_state(self) -> dict[str, torch.Tensor]:
        """The fitted tensors (a subset of ``state_dict``), CPU copies."""
        sd = self.state_dict()
        return {k: v.detach().cpu().clone() for k, v in sd.items()
                if k == "fitted" or k.startswith(self.fit_prefixes)}

    def load_fit_state(self, state: dict[str, torch.Tensor]) -> None:
        """Restore tensors written by ``fit_state``; shapes must match this head's config."""
        own = self.state_dict()
        want = set(self.fit_state())
        if set(state) != want:
            raise KeyError(f"{self.name}: fitted state has keys {sorted(state)}, expected {sorted(want)}")
        for k, v in state.items():
            if own[k].shape != v.shape:
                raise ValueError(f"{self.name}: fitted tensor {k} has shape {list(v.shape)}, expected "
                                 f"{list(own[k].shape)}")
        self.load_state_dict(state, strict=False)
