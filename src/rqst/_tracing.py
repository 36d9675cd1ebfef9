"""Counts how often each jitted hot path is traced, so tests can assert compile-once."""

from collections import Counter

TRACES: Counter[str] = Counter()


def note_trace(name: str) -> None:
    """Records one trace of `name`; call it inside a jitted function (runs at trace time)."""
    TRACES[name] += 1
