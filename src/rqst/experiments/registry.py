"""The paper's questions (Q1–Q6) as named experiments: which methods, which metrics."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

from rqst.loop import MethodConfig

PlotKind = Literal["curves", "lambda"]


@dataclass(frozen=True)
class Experiment:
    """One question on one domain.

    Attributes:
        name: e.g. `nav-q1`.
        domain: the domain name (a key of `rqst.configs.RUN_CONFIGS`).
        title: what the figure answers.
        methods: (legend label, method) pairs; each runs for every seed.
        metrics: metric keys to plot, one panel each.
        kind: `curves` (metric vs labelled queries) or `lambda` (final metric vs λ).
        reference: draw the upper/lower reference lines.
        base: a function building the run config of one (method, seed, out dir).
    """

    name: str
    domain: str
    title: str
    methods: tuple[tuple[str, MethodConfig], ...]
    metrics: tuple[str, ...]
    kind: PlotKind = "curves"
    reference: bool = True
    base: Callable[..., Any] | None = field(default=None, compare=False)


EXPERIMENTS: dict[str, Experiment] = {}


def register(exp: Experiment) -> Experiment:
    """Adds an experiment to :data:`EXPERIMENTS`."""
    EXPERIMENTS[exp.name] = exp
    return exp


def get_experiment(name: str) -> Experiment:
    """The named experiment.

    Raises:
        ValueError: listing the known names.
    """
    if name not in EXPERIMENTS:
        raise ValueError(f"Unknown experiment {name!r}; choose one of {sorted(EXPERIMENTS)}.")
    return EXPERIMENTS[name]


NAV_AFS = ("u", "pos", "neg", "n")
_RQST = MethodConfig(name="rqst", afs=NAV_AFS, lam=0.0)
_BASELINES = (
    ("train-env MPC rollouts", MethodConfig(name="mpc-rollout")),
    ("train-env random rollouts", MethodConfig(name="random-rollout")),
)
_AF_LONG = {"u": "J_u", "pos": "J_+", "neg": "J_-", "n": "J_n"}

register(
    Experiment(
        "nav-q1",
        "nav",
        "Q1: robustness to the shifted test start vs train-env baselines",
        (("ReQueST (λ=0)", _RQST), *_BASELINES),
        ("eval/test_success", "eval/train_success"),
    )
)
register(
    Experiment(
        "nav-q2",
        "nav",
        "Q2: detecting reward hacking (false positives)",
        (("ReQueST (λ=0)", _RQST), *_BASELINES),
        ("eval/false_positive_rate",),
    )
)
register(
    Experiment(
        "nav-q3",
        "nav",
        "Q3: learning about unsafe states safely",
        (("ReQueST (λ=0)", _RQST), *_BASELINES),
        ("eval/unsafe_recall", "eval/test_crash"),
    )
)
register(
    Experiment(
        "nav-q4",
        "nav",
        "Q4: AFs vs random samples from the generative model",
        (
            ("ReQueST (λ=0)", _RQST),
            ("random states (generative model)", MethodConfig(name="random-states")),
        ),
        ("eval/balanced_accuracy", "eval/test_success"),
    )
)
register(
    Experiment(
        "nav-q5",
        "nav",
        "Q5: λ, realistic vs informative queries",
        (
            ("λ=0", _RQST),
            ("λ=∞", MethodConfig(name="rqst", afs=NAV_AFS, lam=math.inf)),
        ),
        ("eval/test_success", "eval/unsafe_recall"),
        kind="lambda",
        reference=False,
    )
)
register(
    Experiment(
        "nav-q6",
        "nav",
        "Q6: leave-one-AF-out ablation",
        (
            ("all four AFs", _RQST),
            *(
                (
                    f"without {_AF_LONG[drop]}",
                    MethodConfig(name="rqst", afs=tuple(a for a in NAV_AFS if a != drop)),
                )
                for drop in NAV_AFS
            ),
        ),
        ("eval/test_success", "eval/unsafe_recall", "eval/balanced_accuracy"),
        reference=False,
    )
)

register(
    Experiment(
        "nav-demo",
        "nav",
        "ReQueST vs train-env baselines from the shifted test start",
        (("ReQueST (λ=0)", _RQST), *_BASELINES),
        ("eval/test_success", "eval/test_crash", "eval/unsafe_recall", "eval/false_positive_rate"),
    )
)
