"""Typed configuration: dataclasses, named presets from the paper's hyperparameter table, dotted overrides.

``baku train metaworld data.path=/data/mw train.steps=2000 model.head=gmm``: the first word
is a preset, every ``key=value`` after it overrides one field. Unknown keys and values of
the wrong type are rejected with a message naming them. Every run writes the resolved
config (``config.json``) and every checkpoint carries it.

- :mod:`baku.config.schema`: the sections and their fields;
- :mod:`baku.config.overrides`: dotted overrides, ``to_dict`` / ``from_dict`` / ``dumps``;
- :mod:`baku.config.validate`: whole-config checks;
- :mod:`baku.config.presets`: the named presets.
"""

from baku.config.overrides import apply_overrides, dumps, from_dict, set_value, to_dict
from baku.config.presets import ARCH_OVERRIDES, MODEL_SIZES, PRESETS, model_size_overrides, preset
from baku.config.schema import Config, ConfigError, DataConfig, ModelConfig, PolicyConfig, TrainConfig
from baku.config.validate import MIN_IMAGE_SIZE, validate

__all__ = ["ARCH_OVERRIDES", "MIN_IMAGE_SIZE", "MODEL_SIZES", "PRESETS", "Config", "ConfigError", "DataConfig",
           "ModelConfig", "PolicyConfig", "TrainConfig", "apply_overrides", "dumps", "from_dict", "model_size_overrides",
           "preset", "set_value", "to_dict", "validate"]
