"""The errors rqst raises for what a user can cause or mend (bad input, a run directory or
stored file in a bad state, an optimisation gone non-finite), shared by every layer.

Each derives from :class:`RqstError`, and from the built-in error it is a kind of (so
`except ValueError` still catches a bad option). The command line prints a `RqstError`'s
message alone; any other exception is a defect, and keeps its traceback.
"""

from __future__ import annotations


class RqstError(Exception):
    """The base of every error rqst raises on purpose, with a message naming the fix."""


class ConfigError(RqstError, ValueError):
    """A config file, option or mapping that does not describe a valid run."""


class NonFiniteError(RqstError, FloatingPointError):
    """An optimisation that went NaN or infinite (the message names what to change)."""
