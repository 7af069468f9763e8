"""The error a bad setting raises, below every module that checks one (config.py defines the
settings and re-exports it; data/episodes.py parses the episode-list flags)."""


class ConfigError(ValueError):
    """A setting that does not exist or has the wrong type or value."""
