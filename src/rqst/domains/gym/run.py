"""The gym domain's run config, domain builder and experiment: its DomainSpec."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

from rqst.configs import RunConfig
from rqst.domain import Domain
from rqst.domains.gym.config import (
    GYM_AFS,
    GymConfig,
    GymEvalConfig,
    GymMethodConfig,
    default_loop_config,
)
from rqst.domains.gym.domain import GymDomain
from rqst.experiments.spec import Experiment
from rqst.loop import LoopConfig, MethodConfig
from rqst.registry import DomainSpec


@dataclass(frozen=True)
class GymRunConfig(RunConfig):
    """One run of ReQueST (or a baseline) on a Gymnasium env with a shifted test start."""

    domain_class: ClassVar[type[Domain]] = GymDomain
    method_class: ClassVar[type[MethodConfig]] = GymMethodConfig

    run_dir: Path = Path("runs/gym")
    """Where config.json, metrics.jsonl and labels.sqlite are written."""
    method: GymMethodConfig = field(default_factory=GymMethodConfig)
    """Where queries come from (default: the four AFs at λ = 0)."""
    loop: LoopConfig = field(default_factory=default_loop_config)
    """Budget, schedule, ensemble and synthesis (200 labels, evaluated every 50)."""
    gym: GymConfig = field(default_factory=GymConfig)
    """The env, its labelling function, its starts, the data and the dynamics model."""
    evaluation: GymEvalConfig = field(default_factory=GymEvalConfig)
    """How the agent is scored (by default the preset's size: 1 × 20 steps for smoke,
    4 × 150 for fast, per env)."""

    @property
    def class_names(self) -> tuple[str, ...]:
        """The run's own classes, `--gym.class-names`."""
        return tuple(self.gym.class_names)

    def __post_init__(self) -> None:
        super().__post_init__()
        # The preset's sizes made explicit, so config.json records what a run used.
        object.__setattr__(self, "evaluation", self.evaluation.sized(self.gym.preset))


def build(config: GymRunConfig) -> GymDomain:
    """The gym domain of a run config (loads, or first collects and fits, the dynamics)."""
    return GymDomain(
        config.gym, config.evaluation, ensemble=config.loop.ensemble, progress=config.progress
    )


_RQST = MethodConfig(name="rqst", afs=GYM_AFS, lam=0.0)

EXPERIMENTS = (
    Experiment(
        "gym-shift",
        "A Gymnasium env from a shifted test start: ReQueST vs train-env baselines",
        (
            ("ReQueST (λ=0)", _RQST),
            ("train-env MPC rollouts", MethodConfig(name="mpc-rollout")),
            ("train-env random rollouts", MethodConfig(name="random-rollout")),
        ),
        ("eval/test_success", "eval/test_crash", "eval/unsafe_recall", "eval/train_success"),
    ),
)

SPEC = DomainSpec(
    run_config=GymRunConfig,
    build=build,
    summary="any Gymnasium env with vector observations and continuous actions, "
    "through a learnt dynamics ensemble",
    experiments=EXPERIMENTS,
)
