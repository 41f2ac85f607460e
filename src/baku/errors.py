"""Errors raised for bad input, importable without torch (the CLI prints them as one line)."""


class CheckpointError(ValueError):
    """A path is not a (complete) baku checkpoint or run directory."""
