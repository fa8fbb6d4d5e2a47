"""Episode storage on disk with a RAM cache, and (B, T) sequence sampling."""

from btrl.replay.episodes import (
    KEYS,
    EpisodeReplay,
    load_episode,
    save_episode,
    validate_episode,
)

__all__ = ["KEYS", "EpisodeReplay", "load_episode", "save_episode", "validate_episode"]
