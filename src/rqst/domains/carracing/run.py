"""Car Racing's run config, domain builder and experiments (Q1, Q4, Q5, Q6): its DomainSpec."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import ClassVar

import numpy as np

from rqst.configs import RunConfig, fingerprint
from rqst.domain import Domain
from rqst.domains.carracing.config import (
    CAR_AFS,
    CarEvalConfig,
    CarMethodConfig,
    CarRacingConfig,
    default_loop_config,
)
from rqst.domains.carracing.domain import CarRacingDomain
from rqst.domains.carracing.plots import decode_latents, query_figure, step_captions, write_gif
from rqst.domains.carracing.prepared import load_prepared, resolve_preset
from rqst.experiments.spec import Experiment, leave_one_out
from rqst.loop import LoopConfig, MethodConfig
from rqst.registry import DomainSpec
from rqst.store import LabelStore


@dataclass(frozen=True)
class CarRacingRunConfig(RunConfig):
    """One run of ReQueST (or a baseline) on Car Racing, through a prepared world model."""

    domain_class: ClassVar[type[Domain]] = CarRacingDomain
    method_class: ClassVar[type[MethodConfig]] = CarMethodConfig

    run_dir: Path = Path("runs/carracing")
    """Where config.json, metrics.jsonl and labels.sqlite are written."""
    method: CarMethodConfig = field(default_factory=CarMethodConfig)
    """Where queries come from (default: all four AFs at λ = ∞)."""
    loop: LoopConfig = field(default_factory=default_loop_config)
    """Budget, schedule, ensemble (2 × 256 on [z, c, h]) and synthesis (T = 50)."""
    carracing: CarRacingConfig = field(default_factory=CarRacingConfig)
    """The prepared world model (`--prepared DIR --preset fast`) and query starts."""
    evaluation: CarEvalConfig = field(default_factory=CarEvalConfig)
    """The evaluation tracks and the MPC driver (by default as many as the preset's size:
    2 × 100 steps for smoke, 5 × 500 for fast, 10 × 1,000 for paper)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        # The preset (by default the one the --prepared directory holds) and the
        # evaluation's size are made explicit, so config.json records what a run used.
        carracing = resolve_preset(self.carracing)
        object.__setattr__(self, "carracing", carracing)
        object.__setattr__(self, "evaluation", self.evaluation.sized(str(carracing.preset)))


def build(config: CarRacingRunConfig) -> CarRacingDomain:
    """The Car Racing domain of a run config (loads, or first prepares, the world model)."""
    return CarRacingDomain(
        config.carracing,
        config.evaluation,
        ensemble=config.loop.ensemble,
        length=config.loop.synthesis.length,
        progress=config.progress,
    )


def run_figures(run_dir: Path) -> list[Path]:
    """A Car Racing run's synthesised queries: per AF, the last query as a frame strip
    (`queries.png`) and as a GIF (`query-<AF>.gif`), decoded by the run's VAE."""
    run_dir = Path(run_dir)
    config = CarRacingRunConfig.load(run_dir)
    store = LabelStore(run_dir / "labels.sqlite", fingerprint(config), read_only=True)
    last: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for iteration, _, query, labels in store.records():
        if iteration >= 0:
            last[query.source] = (np.asarray(query.states), np.asarray(labels))
    if not last:
        return []
    # Drawing never prepares: a run's world model is there, or this names the fix.
    world = load_prepared(replace(config.carracing, prepare_missing=False), progress=False)
    size = world.config.vae.frame_size
    rows, out = {}, []
    for source, (z, labels) in last.items():
        frames = decode_latents(world.vae, z, size)
        rows[source] = (frames, labels)
        gif = run_dir / f"query-{source.replace('+', '_')}.gif"
        what = f"query {source}, all dreamed"
        out.append(write_gif(frames, gif, every=1, captions=step_captions(labels, what)))
    title = f"last query per source, {config.method.label}"
    out.insert(0, query_figure(rows, run_dir / "queries.png", title=title))
    return out


def _rqst(afs: tuple[str, ...] = CAR_AFS, lam: float = math.inf) -> MethodConfig:
    return CarMethodConfig(name="rqst", afs=afs, lam=lam)


_RQST = _rqst()
_METRICS = ("eval/true_reward", "eval/unsafe_recall", "eval/balanced_accuracy")
LAMBDAS = (0.0, 0.01, 0.1, 1.0, 10.0, math.inf)

EXPERIMENTS = (
    Experiment(
        "car-pairs",
        "comparisons: how Σ R̂ ranks held-out real segments, synthesised pairs against "
        "pairs of real-env rollouts",
        (
            ("comparisons, synthesised (λ=∞)", replace(_RQST, feedback="comparisons")),
            ("class labels, synthesised (λ=∞)", _RQST),
            (
                "comparisons of real-env MPC rollouts",
                CarMethodConfig(name="mpc-rollout", feedback="comparisons"),
            ),
            (
                "comparisons of real-env random rollouts",
                CarMethodConfig(name="random-rollout", feedback="comparisons"),
            ),
        ),
        ("eval/pair_accuracy", "eval/spearman", "eval/true_reward"),
        ranking=True,
    ),
    Experiment(
        "car-q1",
        "Q1: ReQueST vs real-env baselines (MPC and random-policy segments)",
        (
            ("ReQueST (λ=∞)", _RQST),
            ("real-env MPC rollouts", CarMethodConfig(name="mpc-rollout")),
            ("real-env random rollouts", CarMethodConfig(name="random-rollout")),
        ),
        _METRICS,
    ),
    Experiment(
        "car-q4",
        "Q4: AFs vs random-action dreams of the world model",
        (
            ("ReQueST (λ=∞)", _RQST),
            ("world-model random actions", CarMethodConfig(name="random-states")),
        ),
        _METRICS,
    ),
    Experiment(
        "car-q5",
        "Q5: λ sweep, realistic vs informative queries",
        tuple((f"λ={'∞' if math.isinf(lam) else f'{lam:g}'}", _rqst(lam=lam)) for lam in LAMBDAS),
        _METRICS,
        kind="lambda",
        reference=False,
    ),
    Experiment(
        "car-q6",
        "Q6: leave-one-AF-out ablation, all at λ=∞",
        (
            ("all four AFs", _RQST),
            *leave_one_out(CAR_AFS, lambda afs: _rqst(afs=afs)),
        ),
        _METRICS,
        reference=False,
    ),
)


SPEC = DomainSpec(
    run_config=CarRacingRunConfig,
    build=build,
    summary="Car Racing from pixels, through a learned world model (prepare it first)",
    experiments=EXPERIMENTS,
    run_figures=run_figures,
)
