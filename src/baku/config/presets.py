"""Named presets: the paper's hyperparameter table per suite, the baselines as the authors ran them, model sizes.

``preset("metaworld")`` returns a fresh :class:`Config`; ``baku train metaworld key=value ...`` starts there.
A simulated suite's preset is the one it declares (``Suite.preset``), so a new suite brings its own; this module
holds only the presets of no simulated suite (a real robot's, ``tiny``) and the baselines' overrides.
"""

from __future__ import annotations

import collections.abc
import functools
import typing

from baku.config.overrides import apply_overrides
from baku.config.schema import Config, ConfigError


def _preset(**kw) -> Config:
    cfg = Config()
    apply_overrides(cfg, [f"{k.replace('__', '.')}={v}" for k, v in kw.items()])
    return cfg


# Presets of no simulated suite; each simulated suite declares its own (``Suite.preset``, read below).
OWN_PRESETS: dict[str, typing.Callable[[], Config]] = {
    "xarm": lambda: _preset(preset="xarm", suite="xarm", demos_per_task=15, model__image_size=128, data__chunk=20,
                            data__goal_jitter=9, train__steps=200_000, train__batch_size=64),
    # Small and fast: the synthetic toy task used by tests and the offline demo, or a first try on any data:
    # the image size and the suite (for baku eval) are the dataset's.
    # Its encoder is a quarter as wide as ResNet-18's (1/16 of the convolution FLOPs) and it trains 150 steps at lr
    # 1e-3: on the toy that matched 300 steps of the full-width encoder at lr 1e-4 in held-out loss and action
    # error (3 seeds) at a quarter of the training time (docs/performance.md, "The Quickstart's first run").
    "tiny": lambda: _preset(preset="tiny", suite="custom", model__image_size=0, model__n_layer=2,
                            model__hidden_dim=64, model__repr_dim=64, model__head_hidden=64, model__dropout=0.0,
                            model__encoder_width=16, data__chunk=4, train__steps=150, train__lr=1e-3,
                            train__batch_size=32, train__log_every=25, train__save_every=50, data__val_fraction=0.1),
}


# The baselines' settings as the authors ran them (paper appendix; reference section 5): one override set,
# used by the presets rt1-<suite> / mtact-<suite> and by ``baku compare``.
ARCH_OVERRIDES: dict[str, list[str]] = {
    "baku": [],
    "rt1": ["model.arch=rt1", "data.chunk=1", "data.history=6", "model.hidden_dim=512"],
    "mtact": ["model.arch=mtact", "data.history=1", "model.hidden_dim=512", "model.n_layer=4", "model.n_head=8",
              "train.lr=1e-5"],
}
BASELINE_SUITES = ("xarm",)
"""Presets of ``OWN_PRESETS`` that also get their baselines' presets (as every suite preset does)."""


def _suite_preset(name: str) -> Config:
    from baku.suites import suite_type

    own = suite_type(name).preset
    return apply_overrides(Config(), [f"preset={name}", f"suite={name}", *(f"{k}={v}" for k, v in own.items())])


def _arch_preset(base: str, arch: str) -> Config:
    cfg = apply_overrides(PRESETS[base](), ARCH_OVERRIDES[arch])
    cfg.preset = f"{arch}-{base}"
    return cfg


class _Presets(collections.abc.Mapping):
    """Preset name -> a function returning a fresh Config. Read from the suite registry on every access, so a
    suite registered after import (a plugin's, a test's) has its presets too."""

    def _table(self) -> dict[str, typing.Callable[[], Config]]:
        from baku.suites import suite_names, suite_type

        table: dict[str, typing.Callable[[], Config]] = {}
        bases = [n for n in suite_names() if suite_type(n).preset is not None]
        for name in bases:
            table[name] = functools.partial(_suite_preset, name)
        table.update(OWN_PRESETS)
        for base in (*bases, *BASELINE_SUITES):
            for arch in ("rt1", "mtact"):
                table[f"{arch}-{base}"] = functools.partial(_arch_preset, base, arch)
        return table

    def __getitem__(self, name: str) -> typing.Callable[[], Config]:
        return self._table()[name]

    def __iter__(self):
        return iter(self._table())

    def __len__(self) -> int:
        return len(self._table())


PRESETS: typing.Mapping[str, typing.Callable[[], Config]] = _Presets()


# The paper's model-size rows (4.4M / 10M / 31M / 114M) come from the trunk width, which the authors'
# code also uses as the head's hidden width. Built counts are in README (tests/test_model.py).
MODEL_SIZES = {"4.4M": 128, "10M": 256, "31M": 512, "114M": 1024}


def model_size_overrides(name: str) -> list[str]:
    if name not in MODEL_SIZES:
        raise ConfigError(f"unknown model size {name!r}; choose one of {list(MODEL_SIZES)}")
    w = MODEL_SIZES[name]
    return [f"model.hidden_dim={w}", f"model.head_hidden={w}"]


def preset(name: str) -> Config:
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}")
    return PRESETS[name]()
