"""What a named experiment is (the paper's Q1–Q6): which methods, which metrics.

Each domain lists its own in its `DomainSpec.experiments`; `rqst.experiments.registry`
finds them by name.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

from rqst.acquisition import ACQUISITIONS
from rqst.loop import MethodConfig

PlotKind = Literal["curves", "lambda"]


@dataclass(frozen=True)
class Experiment:
    """One question on one domain.

    Attributes:
        name: e.g. `nav-q1`.
        title: what the figure answers.
        methods: (legend label, method) pairs; each runs for every seed.
        metrics: metric keys to plot, one panel each.
        kind: `curves` (metric vs labelled queries) or `lambda` (final metric vs λ).
        reference: draw the upper/lower reference lines.
        eval_at: label counts to evaluate at (empty: every `eval_every`), unless the
            command line sets its own.
        interval: the band over seeds, `stderr` (mean ± s.e.) or `t` (the mean's 95%
            t-interval, `rqst.results.mean_ci`); with `t` the summary also tables each
            method's mean and interval at every evaluated count, and its wall time.
        ranking: also score, at every evaluation, Σ R̂'s ranking of the domain's
            held-out trajectories (`LoopConfig.ranking`).
        domain: the domain's name, filled in by the `DomainSpec` that lists it.
    """

    name: str
    title: str
    methods: tuple[tuple[str, MethodConfig], ...]
    metrics: tuple[str, ...]
    kind: PlotKind = "curves"
    reference: bool = True
    eval_at: tuple[int, ...] = ()
    interval: Literal["stderr", "t"] = "stderr"
    ranking: bool = False
    domain: str = ""


def leave_one_out(
    afs: tuple[str, ...], method: Callable[[tuple[str, ...]], MethodConfig]
) -> tuple[tuple[str, MethodConfig], ...]:
    """Q6's ablations: ("without J_x", `method(afs without x)`) for each AF x of `afs`."""
    return tuple(
        (f"without {ACQUISITIONS[drop].symbol}", method(tuple(a for a in afs if a != drop)))
        for drop in afs
    )
