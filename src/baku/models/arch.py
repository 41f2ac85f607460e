"""``model.arch`` -> the network: BAKU, or the paper's baselines RT-1 and MT-ACT (docs/baselines.md).

Each architecture registers here: its name, the label reports use, the class implementing the model
contract (``baku.models.contract.PolicyModel``, imported only when a model is built, so this module and
the config checks need no torch), whether it has its own action head (``model.head`` then does not apply)
and the config options it refuses. The trainer, ``Policy``, evaluation, serving and checkpoints build
models through :func:`make_model` and use nothing but the contract.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable

from baku.errors import CheckpointError

if TYPE_CHECKING:
    from baku.config import Config
    from baku.models.contract import ModelSpec, PolicyModel

Rule = tuple[bool, str]
"""(the check passed, the message naming the option when it did not)."""


@dataclass(frozen=True)
class Architecture:
    name: str
    """The ``model.arch`` value."""
    label: str
    """As reports and the paper's tables name it ('RT-1')."""
    model: str
    """'module:Class' of the PolicyModel subclass."""
    own_head: bool = False
    """It has its own action head: ``model.head`` (and the head options) apply to the other architectures."""
    rules: Callable[["Config"], list[Rule]] = lambda cfg: []
    """Config checks of options this architecture does not support (``baku.config.validate``)."""

    def build(self, cfg: "Config", spec: "ModelSpec", stats: dict) -> "PolicyModel":
        module, cls = self.model.split(":")
        return getattr(importlib.import_module(module), cls)(cfg, spec, stats)


ARCHITECTURES: dict[str, Architecture] = {}


def register_arch(arch: Architecture) -> Architecture:
    ARCHITECTURES[arch.name] = arch
    return arch


def _baseline_rules(cfg: "Config") -> list[Rule]:
    """What RT-1 and MT-ACT both refuse (docs/baselines.md), and the ranges of their own options."""
    m, own = cfg.model, f"model.arch={cfg.model.arch}"
    return [
        (m.prompt == "text", f"model.prompt={m.prompt}: goal-image prompts are not implemented for {own}; "
                             f"use model.prompt=text"),
        (m.head == "mlp", f"model.head={m.head}: {own} has its own action head (RT-1: binned actions, MT-ACT: "
                          f"the CVAE decoder); model.head applies to model.arch=baku"),
        (m.trunk == "gpt" and m.tokens == "separate" and not m.separate_encoders,
         f"model.trunk / model.tokens / model.separate_encoders are BAKU options; {own} takes the defaults "
         f"(gpt, separate, false)"),
        (m.rt1_bins >= 2 and m.rt1_tokens >= 1, "model.rt1_bins must be >= 2 and model.rt1_tokens >= 1"),
        (m.mtact_latent >= 1 and m.mtact_ffn >= 1 and m.mtact_dec_layers >= 1,
         "model.mtact_latent, model.mtact_ffn and model.mtact_dec_layers must be >= 1"),
        (m.mtact_kl_weight >= 0 and m.mtact_backbone_lr > 0, "model.mtact_kl_weight must be >= 0 and "
                                                            "model.mtact_backbone_lr > 0"),
    ]


def _rt1_rules(cfg: "Config") -> list[Rule]:
    d = cfg.data
    return [(d.chunk == 1, f"data.chunk={d.chunk}: model.arch=rt1 predicts one action per step (no action "
                           f"chunking); set data.chunk=1 (the rt1-<suite> presets do)")] + _baseline_rules(cfg)


def _mtact_rules(cfg: "Config") -> list[Rule]:
    d = cfg.data
    return [(d.history == 1, f"data.history={d.history}: model.arch=mtact has no observation history; set "
                             f"data.history=1 (the mtact-<suite> presets do)")] + _baseline_rules(cfg)


register_arch(Architecture("baku", "BAKU", "baku.models.baku:BakuModel"))
register_arch(Architecture("rt1", "RT-1", "baku.models.rt1:RT1Model", own_head=True, rules=_rt1_rules))
register_arch(Architecture("mtact", "MT-ACT", "baku.models.mtact:MTACTModel", own_head=True, rules=_mtact_rules))

ARCHS = tuple(ARCHITECTURES)
NAMES = {a.name: a.label for a in ARCHITECTURES.values()}


def get_arch(name: str) -> Architecture:
    if name not in ARCHITECTURES:
        from baku.config.schema import ConfigError

        raise ConfigError(f"unknown model.arch {name!r}; choose one of {', '.join(ARCHITECTURES)}")
    return ARCHITECTURES[name]


def make_model(cfg: "Config", spec: "ModelSpec", stats: dict) -> "PolicyModel":
    """The model ``cfg.model.arch`` names, built for data of ``spec`` normalized with ``stats``."""
    return get_arch(cfg.model.arch).build(cfg, spec, stats)


def param_counts(model: "PolicyModel") -> dict[str, int]:
    """Parameters per part and 'total' (BAKU: its own breakdown; the baselines: per top-level module)."""
    return model.param_counts()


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
