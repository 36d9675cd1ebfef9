"""Field metadata that config dataclasses in every layer can declare."""

from __future__ import annotations

import dataclasses
import types
from typing import Any

LATER = types.MappingProxyType({"fingerprint": "unless-default"})
"""The metadata of an option added after run directories were written
(`field(default=..., metadata=LATER)`): at its default it is left out of the run's
fingerprint, so a run written before the option existed still resumes; set, it counts."""


def at_later_default(f: dataclasses.Field, value: Any) -> bool:
    """Whether field `f` is declared LATER and `value` is its default."""
    if f.metadata.get("fingerprint") != "unless-default":
        return False
    if f.default is not dataclasses.MISSING:
        return bool(value == f.default)
    if f.default_factory is not dataclasses.MISSING:
        return bool(value == f.default_factory())
    return False
