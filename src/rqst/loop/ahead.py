"""Work sent ahead on a thread while a person answers: take a job's result or do it here,
settle a compile. The loop never waits behind a queue."""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import Future
from typing import Any


def take(future: Future, fn: Callable[..., Any], *args: Any) -> Any:
    """A job sent ahead: its result, or `fn(*args)` done here and now if the thread has
    not started it (it then never will), so the loop never waits behind a queue."""
    return fn(*args) if future.cancel() else future.result()


def settle(future: Future | None) -> None:
    """A compile sent ahead: dropped if not started (the caller compiles), else waited for
    (its program is then cached; compiling it twice at once would be slower)."""
    if future is not None and not future.cancel():
        future.result()
