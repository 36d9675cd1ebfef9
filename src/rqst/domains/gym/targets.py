"""The user's functions a gym task is made of, named as `module:function`."""

from __future__ import annotations

import hashlib
import importlib
import inspect
from collections.abc import Callable
from typing import Any

from rqst.errors import ConfigError


def load_function(target: str, what: str) -> Callable[..., Any]:
    """The function `target` (`module:function`, e.g.
    `rqst.domains.gym.examples:pendulum_labels`) names.

    Args:
        what: how a message names the option, e.g. `GymConfig.labels`.

    Raises:
        ConfigError: the target is malformed, its module fails to import, it has no such
            attribute, or that is not callable.
    """
    module, sep, attr = target.partition(":")
    if not sep or not module or not attr:
        raise ConfigError(
            f"{what} {target!r} is not of the form module:function "
            "(e.g. rqst.domains.gym.examples:pendulum_labels)."
        )
    try:
        mod = importlib.import_module(module)
    except Exception as err:
        raise ConfigError(
            f"{what} {target!r}: module {module!r} failed to import: {type(err).__name__}: {err}"
        ) from err
    fn = getattr(mod, attr, None)
    if fn is None:
        raise ConfigError(f"{what} {target!r}: module {module!r} has no {attr!r}.")
    if not callable(fn):
        raise ConfigError(f"{what} {target!r} is a {type(fn).__name__}, not a function.")
    return fn


def source_fingerprint(target: str) -> str:
    """A hash of the source of the function `target` names (empty target: empty), so a
    cache keyed by it notices an edited function, not only a renamed one. Where the
    source cannot be read (a builtin), the target's name alone."""
    if not target:
        return ""
    fn = load_function(target, "a start function")
    try:
        source = inspect.getsource(fn)
    except (OSError, TypeError):
        source = target
    return hashlib.sha256(f"{target}\n{source}".encode()).hexdigest()
