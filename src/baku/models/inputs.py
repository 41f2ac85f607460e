"""Which observation inputs a model reads, shared by every architecture (BAKU, RT-1, MT-ACT).

``setup_inputs`` sets the attributes ``Policy`` checks observations against (``use_lang``, ``use_state``,
``cameras``, ``use_proprio``) from the config and the data spec; ``lowdim_and_lang`` reads a batch's
normalized proprio / state and its instruction embedding.
"""

from __future__ import annotations

import torch


def setup_inputs(model, cfg, spec) -> None:
    """Set model.use_lang / use_state / cameras / use_proprio; a config the data cannot feed is an error."""
    d = cfg.data
    model.use_lang = cfg.model.language
    model.use_state = d.obs == "state"
    model.cameras = [] if model.use_state else list(spec.cameras)
    model.use_proprio = (not model.use_state) and d.use_proprio and spec.proprio_dim > 0
    if not model.use_state and not model.cameras:
        raise ValueError("data.obs=pixels but the dataset has no cameras; use data.obs=state")
    if model.use_state and spec.state_dim == 0:
        raise ValueError("data.obs=state but the dataset has no 'state' key")


def lowdim_and_lang(model, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """(normalized state or proprio [B, T, P] or None, instruction embedding [B, 384] or None)."""
    lowdim = None
    if model.use_state:
        lowdim = model.normalizer.normalize("state", batch["state"])
    elif model.use_proprio:
        lowdim = model.normalizer.normalize("proprio", batch["proprio"])
    lang = batch.get("lang")
    if lang is None and model.use_lang:
        lang = model.instr_emb[batch["instruction"]]
    return lowdim, lang
