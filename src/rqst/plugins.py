"""How rqst loads what another package plugs in through an entry point (a domain, a kind
of user, a command): one loader, so each says the same when a package fails to load."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeVar

T = TypeVar("T")


def entry_point_origin(ep: Any) -> str:
    """Where an entry point comes from, for messages: `entry point 'x' = 'pkg:X' of
    package 'pkg'`."""
    package = getattr(getattr(ep, "dist", None), "name", None)
    return f"entry point {ep.name!r} = {ep.value!r}" + (
        f" of package {package!r}" if package else ""
    )


def load_plugin(
    loader: Callable[[], Any],
    expected: type[T],
    *,
    what: str,
    origin: str,
    public: str,
    error: type[Exception],
) -> T:
    """What `loader` gives, an `expected` instance (a function of no arguments that
    returns one is called).

    Args:
        what: how a message names it, e.g. `Domain 'line'`.
        origin: where it comes from (:func:`entry_point_origin`).
        public: the expected class as its users import it, e.g. `rqst.registry.DomainSpec`.
        error: the error to raise.

    Raises:
        error: the loader (or the function it gives) fails, or gives no `expected`.
    """
    try:
        obj = loader()
        if not isinstance(obj, expected) and callable(obj):
            obj = obj()
    except Exception as err:
        raise error(f"{what} ({origin}) failed to load: {type(err).__name__}: {err}") from err
    if not isinstance(obj, expected):
        raise error(f"{what} ({origin}) gave a {type(obj).__name__}, not a {public}.")
    return obj
