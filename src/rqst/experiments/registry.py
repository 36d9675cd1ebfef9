"""Named experiments found by name, from whichever domain defines them."""

from __future__ import annotations

from rqst.errors import ConfigError
from rqst.experiments.spec import Experiment
from rqst.registry import all_experiments


def experiment_names() -> list[str]:
    """Every experiment of every loadable domain, sorted."""
    return sorted(all_experiments()[0])


def get_experiment(name: str) -> Experiment:
    """The named experiment, from whichever domain defines it.

    Raises:
        ValueError: listing the known names (and any domain that failed to load).
    """
    found, broken = all_experiments()
    if name not in found:
        extra = "".join(f"\n  (not searched: {err})" for err in broken.values())
        raise ConfigError(f"Unknown experiment {name!r}; choose one of {sorted(found)}.{extra}")
    return found[name]
