"""The data layer: the episode store, LIBERO demo conversion, and the training dataset."""

from fourdvla.data.episode import Episode, EpisodeError, EpisodeReader
from fourdvla.data.store import EpisodeStore

__all__ = ["Episode", "EpisodeError", "EpisodeReader", "EpisodeStore"]
