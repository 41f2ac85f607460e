"""baku: multi-task robot policies with the BAKU architecture (Haldar, Peng, Pinto, NeurIPS 2024).

Installed as the distribution ``baku-policy`` (``pip install baku-policy``, or ``pip install -e .`` in a
source checkout); ``baku.install_hint(extra)`` says the command that adds an extra to this installation.
"""

__version__ = "0.1.0"


def __getattr__(name):  # imported on first use: ``import baku`` stays free of importlib.metadata
    if name == "install_hint":
        from baku.install import install_hint

        return install_hint
    raise AttributeError(f"module 'baku' has no attribute {name!r}")
