"""baku: multi-task robot policies with the BAKU architecture (Haldar, Peng, Pinto, NeurIPS 2024)."""

__version__ = "0.1.0"
