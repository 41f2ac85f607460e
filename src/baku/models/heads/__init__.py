"""Action heads behind one interface; ``HEADS`` maps a config name to its class."""

from baku.models.heads.base import HEADS, ActionHead, register_head
from baku.models.heads import mlp  # noqa: F401  (registers "mlp")
from baku.models.heads import bet, diffusion, gmm, vqbet  # noqa: F401  (register "bet", "diffusion", "gmm", "vqbet")

__all__ = ["HEADS", "ActionHead", "register_head"]
