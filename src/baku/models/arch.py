"""``model.arch`` -> the network: BAKU, or the paper's baselines RT-1 and MT-ACT (docs/baselines.md).

Every architecture takes (config, data spec, statistics) and offers the interface described in
``baku.models.baseline``; the trainer, ``Policy``, evaluation, serving and checkpoints use nothing else.
"""

from __future__ import annotations

from baku.config import Config
from baku.errors import CheckpointError

ARCHS = ("baku", "rt1", "mtact")
NAMES = {"baku": "BAKU", "rt1": "RT-1", "mtact": "MT-ACT"}


def make_model(cfg: Config, spec, stats: dict):
    arch = cfg.model.arch
    if arch == "rt1":
        from baku.models.rt1 import RT1Model
        return RT1Model(cfg, spec, stats)
    if arch == "mtact":
        from baku.models.mtact import MTACTModel
        return MTACTModel(cfg, spec, stats)
    from baku.models.baku import BakuModel
    return BakuModel(cfg, spec, stats)


def param_counts(model) -> dict[str, int]:
    """Parameters per module and 'total' (BAKU: its own breakdown; the baselines: per top-level module)."""
    if hasattr(model, "param_counts"):
        return model.param_counts()
    from baku.models.baku import param_counts as baku_counts
    return baku_counts(model)


def arch_of(config: dict) -> str:
    """The architecture a saved config (checkpoint metadata) describes; checkpoints from before model.arch
    existed are BAKU."""
    return (config.get("model") or {}).get("arch", "baku")


def check_arch(saved_config: dict, arch: str, where: str) -> None:
    """A checkpoint of one architecture loaded as another: an error that says so."""
    was = arch_of(saved_config)
    if was != arch:
        raise CheckpointError(f"{where} holds a model.arch={was} ({NAMES.get(was, was)}) model; it cannot be loaded "
                              f"as model.arch={arch} ({NAMES.get(arch, arch)}): set model.arch={was} or use a "
                              f"{NAMES.get(arch, arch)} checkpoint")
