"""Errors every layer raises, kept apart so that the contracts can import them without cycles."""


class ConfigError(ValueError):
    """A configuration value is missing, malformed or out of range; the message names the field."""
