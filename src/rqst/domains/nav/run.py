"""2D navigation's run config, domain builder and experiments (Q1–Q6): its DomainSpec."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

from rqst.configs import RunConfig
from rqst.domain import Domain
from rqst.domains.nav.config import (
    NAV_AFS,
    NavConfig,
    NavEvalConfig,
    NavMethodConfig,
    default_loop_config,
)
from rqst.domains.nav.domain import NavDomain
from rqst.experiments.spec import Experiment, leave_one_out
from rqst.loop import LoopConfig, MethodConfig
from rqst.registry import DomainSpec


@dataclass(frozen=True)
class NavRunConfig(RunConfig):
    """One run of ReQueST (or a baseline) on 2D navigation."""

    domain_class: ClassVar[type[Domain]] = NavDomain
    method_class: ClassVar[type[MethodConfig]] = NavMethodConfig

    run_dir: Path = Path("runs/nav")
    """Where config.json, metrics.jsonl and labels.sqlite are written."""
    method: NavMethodConfig = field(default_factory=NavMethodConfig)
    """Where queries come from (default: the four AFs at λ = 0)."""
    loop: LoopConfig = field(default_factory=default_loop_config)
    """Budget, schedule, ensemble and synthesis. Nav evaluates every 50 labels: one
    evaluation is 10 MPC episodes (about 5 s on 2 cores), the largest cost of a run."""
    nav: NavConfig = field(default_factory=NavConfig)
    """The task's geometry, dynamics and rewards."""
    evaluation: NavEvalConfig = field(default_factory=NavEvalConfig)
    """How the agent is scored."""


def build(config: NavRunConfig) -> NavDomain:
    """The nav domain of a run config."""
    return NavDomain(config.nav, config.evaluation, ensemble=config.loop.ensemble)


def run_figures(run_dir: Path) -> list[Path]:
    """Where a nav run's labelled states lie (`queries.png`)."""
    from rqst.domains.nav.plots import draw_nav_queries

    config = NavRunConfig.load(run_dir)
    return [draw_nav_queries(run_dir, config, config.nav)]


_RQST = MethodConfig(name="rqst", afs=NAV_AFS, lam=0.0)
_BASELINES = (
    ("train-env MPC rollouts", MethodConfig(name="mpc-rollout")),
    ("train-env random rollouts", MethodConfig(name="random-rollout")),
)

PAPER_EXPERIMENTS = (
    Experiment(
        "nav-q1",
        "Q1: robustness to the shifted test start vs train-env baselines",
        (("ReQueST (λ=0)", _RQST), *_BASELINES),
        ("eval/test_success", "eval/train_success"),
    ),
    Experiment(
        "nav-q2",
        "Q2: detecting reward hacking (false positives)",
        (("ReQueST (λ=0)", _RQST), *_BASELINES),
        ("eval/false_positive_rate",),
    ),
    Experiment(
        "nav-q3",
        "Q3: learning about unsafe states safely",
        (("ReQueST (λ=0)", _RQST), *_BASELINES),
        ("eval/unsafe_recall", "eval/test_crash"),
    ),
    Experiment(
        "nav-q4",
        "Q4: AFs vs random samples from the generative model",
        (
            ("ReQueST (λ=0)", _RQST),
            ("random states (generative model)", MethodConfig(name="random-states")),
        ),
        ("eval/balanced_accuracy", "eval/test_success"),
    ),
    Experiment(
        "nav-q5",
        "Q5: λ, realistic vs informative queries",
        (
            ("λ=0", _RQST),
            ("λ=∞", MethodConfig(name="rqst", afs=NAV_AFS, lam=math.inf)),
        ),
        ("eval/test_success", "eval/unsafe_recall"),
        kind="lambda",
        reference=False,
    ),
    Experiment(
        "nav-q6",
        "Q6: leave-one-AF-out ablation",
        (
            ("all four AFs", _RQST),
            *leave_one_out(NAV_AFS, lambda afs: MethodConfig(name="rqst", afs=afs)),
        ),
        ("eval/test_success", "eval/unsafe_recall", "eval/balanced_accuracy"),
        reference=False,
    ),
    Experiment(
        "nav-demo",
        "ReQueST vs train-env baselines from the shifted test start",
        (("ReQueST (λ=0)", _RQST), *_BASELINES),
        ("eval/test_success", "eval/test_crash", "eval/unsafe_recall", "eval/false_positive_rate"),
    ),
)


EFFICIENCY_METHODS = (
    ("ReQueST, the paper's AFs", _RQST),
    ("+ randomized priors", dataclasses.replace(_RQST, prior_scale=1.0)),
    ("+ bootstrap", dataclasses.replace(_RQST, bootstrap=True)),
    ("+ diverse rounds", dataclasses.replace(_RQST, diversity=1.0)),
    ("J_v in place of J_u", MethodConfig(name="rqst", afs=("v", "pos", "neg", "n"), lam=0.0)),
    (
        "priors + bootstrap + diverse",
        dataclasses.replace(_RQST, prior_scale=1.0, bootstrap=True, diversity=1.0),
    ),
)
"""The paper's AFs beside each query-efficiency option, and the options together."""

PAIR_METHODS = (
    ("class labels, synthesised", _RQST),
    ("comparisons, synthesised", dataclasses.replace(_RQST, feedback="comparisons")),
    (
        "comparisons of 10-step sides, synthesised",
        dataclasses.replace(_RQST, feedback="comparisons", pair_length=10),
    ),
    ("labels and comparisons, synthesised", dataclasses.replace(_RQST, feedback="both")),
    (
        "comparisons of train-env MPC rollouts",
        MethodConfig(name="mpc-rollout", feedback="comparisons"),
    ),
    (
        "comparisons of train-env random rollouts",
        MethodConfig(name="random-rollout", feedback="comparisons"),
    ),
)
"""Class labels against comparisons at equal numbers of answers (a transition's label is
one answer, a comparison one), and synthesised pairs against pairs of real rollouts."""

EXPERIMENTS: tuple[Experiment, ...] = (
    *PAPER_EXPERIMENTS,
    Experiment(
        "nav-pairs",
        "comparisons against class labels, synthesised and from train-env rollouts",
        PAIR_METHODS,
        (
            "eval/test_success",
            "eval/test_crash",
            "eval/pair_accuracy",
            "eval/spearman",
        ),
        eval_at=(25, 50, 100, 250),
        interval="t",
        ranking=True,
    ),
    Experiment(
        "nav-labels",
        "labels to quality: the paper's AFs and the query-efficiency options",
        EFFICIENCY_METHODS,
        (
            "eval/unsafe_recall",
            "eval/false_positive_rate",
            "eval/balanced_accuracy",
            "eval/test_success",
        ),
        eval_at=(25, 50, 100, 250, 500),
        interval="t",
    ),
)

SPEC = DomainSpec(
    run_config=NavRunConfig,
    build=build,
    summary="2D navigation: reach the goal, avoid the trap, from a shifted start",
    experiments=EXPERIMENTS,
    run_figures=run_figures,
)
