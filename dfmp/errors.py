"""Exception base of the whole project: every package derives its own from :class:`DfmpError`."""


class DfmpError(Exception):
    """Base of every error dfmp raises on purpose (bad input, bad config, refused checkpoint)."""


class ConfigError(DfmpError):
    """A configuration value is invalid; the message names the value and what is allowed."""
