"""Car Racing's settings: which prepared world model a run uses and how its queries start
(`CarRacingConfig`), how its agent is scored (`CarEvalConfig`), the figures each preset
comes with, its methods (`CarMethodConfig`) and its loop's defaults."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import tyro

from rqst.domains.carracing.agent import DriverConfig
from rqst.domains.carracing.collect import (
    EVAL_TRACK_SEEDS,
    TRACK_SEED_BASE,
)
from rqst.domains.carracing.prepare import (
    PresetName,
)
from rqst.errors import ConfigError
from rqst.loop import LoopConfig, MethodConfig, method_choices
from rqst.optimize import OptimConfig
from rqst.reward.ensemble import (
    EnsembleConfig,
)
from rqst.synthesis import SynthesisConfig

CAR_BASELINES = ("mpc-rollout", "random-rollout", "random-states")
"""The baselines Car Racing offers (its Domain class's `baseline_names`)."""
CAR_PAIR_BASELINES = ("mpc-rollout", "random-rollout")
"""The baselines that have a comparison form (`CarRacingDomain.pair_baseline_source`): the
real-env ones, whose pairs are two segments of one real episode."""
CarMethodName = method_choices(
    CAR_BASELINES,
    {
        "mpc-rollout": "50-step segments of real MPC episodes on the current R̂",
        "random-rollout": "of real random-policy episodes",
        "random-states": "world-model dreams of random actions",
    },
    rqst="queries dreamt by the world model",
)

CAR_LAMS = {"u": math.inf, "pos": math.inf, "neg": math.inf, "n": math.inf}
"""λ per AF here: ∞ for every AF (only actions free), the paper's best on Car Racing."""

CAR_ENSEMBLE = EnsembleConfig(hidden=(256, 256))
"""The SPEC's reward ensemble on [z, c, h] (as the reference implementation's): m = 4
members, 2 × 256."""

EVAL_SIZES: dict[str, tuple[int, int]] = {"smoke": (2, 100), "fast": (5, 500), "paper": (10, 1000)}
"""Each preset's default evaluation: (tracks, steps per track). `paper` drives the
paper's 10 × 1,000; `smoke` only checks the plumbing."""

PREPARE_TIMES = {
    "smoke": "1–2 minutes",
    "fast": "about 20 minutes",
    "paper": "75–90 minutes (estimated)",
}
"""How long preparing each preset takes from nothing on a 2-core laptop-class CPU."""

SMOKE_NOTE = (
    "the smoke world model is for testing the plumbing only: its tiny models learn next to "
    "nothing (flat reconstructions, a user that answers one class); use --preset fast for "
    "results."
)

BASELINE_TRACK_BASE = 5_000_000
"""Tracks of the real-env baselines' episodes and of the demonstration lie from here up:
neither the evaluation tracks (below 1,000,000) nor any collection's."""


@dataclass(frozen=True)
class CarRacingConfig:
    """Which prepared world model a run uses, and how its queries start."""

    prepared: Annotated[Path, tyro.conf.arg(aliases=("--prepared",))] = Path("carracing")
    """The directory `rqst carracing prepare --out DIR` writes (also `--prepared DIR`)."""
    preset: Annotated[PresetName | None, tyro.conf.arg(aliases=("--preset",))] = None
    """Which world model of that directory (also `--preset`): `smoke`, `fast` or `paper`;
    by default the one the directory holds (`fast` for a directory that holds none)."""
    prepare_missing: bool = True
    """Prepare the preset's world model first when the directory has none of it yet (a
    directory that holds only another preset's is refused either way)."""
    n_starts: int = 1024
    """Real start states (latent and LSTM state of a training episode's step) that queries
    are drawn from: `reset_fraction` of them the episodes' first states (the car standing
    where the env's reset puts it, as every evaluation episode begins), the rest spread
    evenly over the training episodes."""
    reset_fraction: float = 0.5
    """The share of query starts that are episodes' first states."""
    temperature: float = 1.0
    """τ of the MDN's mixture weights, for λ = ∞ and the cross-entropy term."""
    label_seed: int = 0
    """Seeds the simulated user's draws (each query's draw also depends on its content)."""

    def __post_init__(self) -> None:
        if self.n_starts < 1:
            raise ConfigError(f"CarRacingConfig.n_starts must be >= 1, got {self.n_starts}.")
        if not 0 <= self.reset_fraction <= 1:
            raise ConfigError(
                f"CarRacingConfig.reset_fraction must lie in [0, 1], got {self.reset_fraction}."
            )
        if not self.temperature > 0:
            raise ConfigError(f"CarRacingConfig.temperature must be > 0, got {self.temperature}.")


@dataclass(frozen=True)
class CarEvalConfig:
    """How the Car Racing agent and reward model are scored."""

    n_tracks: int | None = None
    """Evaluation tracks driven: track seeds `first_track`, `first_track` + 1, … (default:
    the preset's, `EVAL_SIZES`: 2 for smoke, 5 for fast, 10 for paper)."""
    first_track: int = EVAL_TRACK_SEEDS[0]
    """The first evaluation track's seed (100: the fixed evaluation tracks; e.g. 200 for
    tracks no test, collection or baseline uses: all of those lie at 100–109 or from
    1,000,000 up)."""
    steps: int | None = None
    """Steps per evaluation episode, over which the env's true reward sums (default: the
    preset's: 100 for smoke, 500 for fast, 1,000 for paper)."""
    driver: DriverConfig = field(default_factory=DriverConfig)
    """The deployed MPC driver's planner."""

    def __post_init__(self) -> None:
        if self.n_tracks is not None and self.n_tracks < 1:
            raise ConfigError(f"CarEvalConfig.n_tracks must be >= 1, got {self.n_tracks}.")
        n_tracks = self.n_tracks or 0
        if self.first_track < 0 or self.first_track + n_tracks > TRACK_SEED_BASE:
            raise ConfigError(
                f"CarEvalConfig.first_track must be >= 0 with first_track + n_tracks <= "
                f"{TRACK_SEED_BASE} (collected tracks lie from there up), got first_track="
                f"{self.first_track}, n_tracks={self.n_tracks}."
            )
        if self.steps is not None and self.steps < 1:
            raise ConfigError(f"CarEvalConfig.steps must be >= 1, got {self.steps}.")

    def sized(self, preset: str) -> CarEvalConfig:
        """This config with the preset's evaluation size wherever it gives none."""
        n_tracks, steps = EVAL_SIZES[preset]
        return dataclasses.replace(
            self,
            n_tracks=n_tracks if self.n_tracks is None else self.n_tracks,
            steps=steps if self.steps is None else self.steps,
        )

    @property
    def tracks(self) -> list[int]:
        """The evaluation tracks' seeds."""
        return list(range(self.first_track, self.first_track + _set(self.n_tracks, "n_tracks")))

    @property
    def n_steps(self) -> int:
        """Steps per evaluation episode."""
        return _set(self.steps, "steps")


def _set(value: int | None, name: str) -> int:
    """A size field of CarEvalConfig, which must be set by now."""
    if value is None:
        raise ConfigError(
            f"CarEvalConfig.{name} is not set: give it, or take a preset's with .sized(preset)."
        )
    return value


CAR_AFS = ("u", "pos", "neg", "n")
"""ReQueST's AFs on Car Racing, one query each per iteration."""

CAR_SYNTHESIS = SynthesisConfig(
    length=50, n_restarts=1, optim=OptimConfig(lr=0.05, max_steps=300, tol=1e-3, patience=30)
)
"""T = 50 steps per query from one random start of the free variables, by Adam until the
tolerance stop (no gain above 1e-3 for 30 steps) or 300 steps."""


def default_loop_config() -> LoopConfig:
    """Budget 1,000 labels (5 iterations of four 50-step queries), evaluated every 500."""
    return LoopConfig(budget=1000, eval_every=500, ensemble=CAR_ENSEMBLE, synthesis=CAR_SYNTHESIS)


@dataclass(frozen=True)
class CarMethodConfig(MethodConfig):
    """Where Car Racing's queries come from: ReQueST (default λ = ∞), or a baseline."""

    name: CarMethodName = "rqst"  # type: ignore[valid-type]
    lam: float | None = None
    """λ for every AF (inf = only actions free); None: each AF's default, ∞ here."""
