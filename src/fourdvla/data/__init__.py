"""The data layer: the episode store, LIBERO demo conversion, and the training dataset."""

from fourdvla.data.store import Episode, EpisodeError, EpisodeReader, EpisodeStore

__all__ = ["Episode", "EpisodeError", "EpisodeReader", "EpisodeStore"]
