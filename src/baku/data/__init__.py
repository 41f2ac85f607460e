"""Episodic dataset store, training-window sampler and normalization statistics (numpy only)."""

from baku.data.store import DatasetError, DatasetWriter, Episode, EpisodeStore

__all__ = ["DatasetError", "DatasetWriter", "Episode", "EpisodeStore"]
