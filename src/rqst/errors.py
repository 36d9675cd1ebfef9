"""The errors a user can cause with bad input, shared by every layer."""

from __future__ import annotations


class ConfigError(ValueError):
    """A config file or mapping that does not describe a valid run."""
