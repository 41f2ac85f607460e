"""Random-weight checkpoints of the real BAKU architecture, for serving tests and latency benchmarks.

Latency depends on the architecture and input sizes, not on the weights, so a checkpoint
that was never trained measures the same forward pass. It is built the way training
builds one (a small dataset with the right cameras, image size and dimensions, then
``baku.train.build``) but skips MiniLM: instruction embeddings are random unit vectors,
so creating one takes a second and needs no text encoder.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from baku.config import apply_overrides, preset
from baku.data.store import DatasetWriter, Episode

DEFAULT_INSTRUCTIONS = ("reach the red cube", "reach the blue cube")


def write_dummy_dataset(path, cameras: list[str], image_size: int, proprio_dim: int, action_dim: int,
                        instructions=DEFAULT_INSTRUCTIONS, length: int = 24, fps: float = 10.0, seed: int = 0) -> str:
    """Two short random episodes per instruction, with the given observation/action layout."""
    rng = np.random.default_rng(seed)
    with DatasetWriter(path, meta={"suite": "custom", "fps": fps, "source": "baku.serve.random_checkpoint"}) as w:
        for instr in instructions:
            for _ in range(2):
                w.add(Episode(
                    actions=rng.uniform(-1, 1, (length, action_dim)).astype(np.float32), instruction=instr,
                    images={c: rng.integers(0, 255, (length, image_size, image_size, 3), dtype=np.uint8)
                            for c in cameras},
                    proprio=rng.normal(size=(length, proprio_dim)).astype(np.float32) if proprio_dim else None,
                    task=instr))
    return str(path)


def random_checkpoint(out_dir, preset_name: str = "tiny", cameras: list[str] | None = None, image_size: int = 32,
                      proprio_dim: int = 2, action_dim: int = 2, overrides: list[str] | None = None,
                      instructions=DEFAULT_INSTRUCTIONS, seed: int = 0, data: str | None = None) -> Path:
    """Write ``out_dir/{data,run}`` and return the checkpoint folder of a random-weight model.

    preset_name: a config preset ("tiny", "metaworld", "xarm", ...); overrides: extra ``key=value``.
    data: an existing dataset to take the layout from (cameras, image size, dims, instructions)
    instead of writing a dummy one; the size arguments are then ignored.
    """
    import torch

    from baku.train.build import build
    from baku.train.checkpoint import save_checkpoint

    out = Path(out_dir)
    cameras = list(cameras or ["front"])
    if data is None:
        data = write_dummy_dataset(out / "data", cameras, image_size, proprio_dim, action_dim, instructions, seed=seed)
    else:
        from baku.data.store import EpisodeStore

        store = EpisodeStore(data)
        image_size = store.keys[f"images.{store.cameras[0]}"]["shape"][0]
    cfg = apply_overrides(preset(preset_name), [f"data.path={data}", f"model.image_size={image_size}",
                                                "data.val_fraction=0", f"train.seed={seed}", *(overrides or [])])
    torch.manual_seed(seed)
    built = build(cfg, embed_text=False)
    model = built.model
    if cfg.model.language:
        emb = torch.randn(model.instr_emb.shape, generator=torch.Generator().manual_seed(seed))
        model.instr_emb.copy_(emb / emb.norm(dim=1, keepdim=True))
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    return save_checkpoint(out / "run", 0, model.state_dict(), built.meta, opt)
