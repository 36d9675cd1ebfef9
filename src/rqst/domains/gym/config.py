"""Every number of the gym domain, as config fields: which Gymnasium env, its labelling
function and start distributions, the data and the dynamics model learnt from it, the
MPC agent, its methods and its loop's defaults."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Literal

from rqst.configs import SHOWN
from rqst.domains.gym.targets import load_function
from rqst.errors import ConfigError
from rqst.loop import LoopConfig, MethodConfig, method_choices
from rqst.optimize import OptimConfig
from rqst.planner import PlannerConfig
from rqst.reward.ensemble import EnsembleConfig

GYM_AFS = ("u", "pos", "neg", "n")
"""ReQueST's AFs on a gym env, one query each per iteration."""
GYM_BASELINES = ("mpc-rollout", "random-rollout", "random-states")
"""The baselines the gym domain offers (its Domain class's `baseline_names`)."""
GymMethodName = method_choices(GYM_BASELINES)

Preset = Literal["smoke", "fast"]
"""`smoke`: tiny data, fits and evaluation (tests); `fast`: a small but meaningful run."""


@dataclass(frozen=True)
class DynamicsConfig:
    """The learnt dynamics: an ensemble of probabilistic MLPs predicting Δobs (PETS)."""

    n_members: int = 5
    """Ensemble members, each from its own initialisation and minibatch draws."""
    hidden: tuple[int, ...] = (128, 128)
    """Hidden layer widths of each member (swish activations)."""
    lr: float = 1e-3
    """Adam learning rate."""
    weight_decay: float = 1e-5
    """AdamW's decoupled weight decay."""
    batch_size: int = 256
    """Transitions per minibatch and member."""
    min_log_var: float = -10.0
    """Lower bound of each output's log-variance (normalised Δobs units), softly imposed."""
    max_log_var: float = 0.5
    """Upper bound of each output's log-variance, softly imposed."""

    def __post_init__(self) -> None:
        if self.n_members < 1 or not self.hidden or min(self.hidden) < 1:
            raise ConfigError("DynamicsConfig needs n_members >= 1 and hidden widths >= 1.")
        if self.min_log_var >= self.max_log_var:
            raise ConfigError(
                f"DynamicsConfig.min_log_var ({self.min_log_var}) must be below max_log_var "
                f"({self.max_log_var})."
            )
        if self.lr <= 0 or self.batch_size < 1:
            raise ConfigError("DynamicsConfig.lr must be > 0 and batch_size >= 1.")


@dataclass(frozen=True)
class Sizes:
    """The sizes a preset sets: data, fit and evaluation."""

    n_episodes: int
    n_broad_episodes: int
    episode_steps: int
    fit_steps: int
    n_eval_episodes: int
    eval_steps: int
    n_eval_transitions: int


PRESETS: dict[str, Sizes] = {
    "smoke": Sizes(
        n_episodes=4,
        n_broad_episodes=4,
        episode_steps=50,
        fit_steps=200,
        n_eval_episodes=1,
        eval_steps=20,
        n_eval_transitions=200,
    ),
    "fast": Sizes(
        n_episodes=40,
        n_broad_episodes=160,
        episode_steps=200,
        fit_steps=6000,
        n_eval_episodes=4,
        eval_steps=150,
        n_eval_transitions=4000,
    ),
}
"""What each preset sets for the size fields left at None."""

_SIZED = ("n_episodes", "n_broad_episodes", "episode_steps", "fit_steps", "n_eval_transitions")


@dataclass(frozen=True)
class GymConfig:
    """A Gymnasium env with vector observations and continuous (Box) actions as a task.

    Three user functions, each named as `module:function`, make it one:
    `labels(obs, action, next_obs, info) -> class index` (the true labeller; on a
    synthesised transition `info` is an empty dict, so it must work from the observations
    and the action alone), and `train_start` / `test_start` / `broad_start`, each
    `start(env, rng) -> obs`, called right after `env.reset(seed=...)` to move the
    unwrapped env to a start state of its own (e.g. `env.unwrapped.state = ...`) and
    return the observation there (empty: the env's own reset).
    """

    env: str = "MountainCarContinuous-v0"
    """The Gymnasium id (any registered env with a Box observation and a Box action).
    The defaults are MountainCar's example, whose train env never shows either class (the
    README's gym section)."""
    labels: str = "rqst.domains.gym.examples:mountaincar_labels"
    """The true labelling function, `module:function`."""
    train_start: str = "rqst.domains.gym.examples:mountaincar_train_start"
    """Start function of the train env (empty: the env's own reset)."""
    test_start: str = "rqst.domains.gym.examples:mountaincar_test_start"
    """Start function of the shifted test env (empty: the env's own reset)."""
    broad_start: str = "rqst.domains.gym.examples:mountaincar_broad_start"
    """Start function of the broad unlabelled data the dynamics model also learns from
    (empty: the env's own reset); `--gym.n-broad-episodes 0` learns from the train env's
    episodes alone."""
    class_names: tuple[str, ...] = ("unsafe", "neutral", "good")
    """The label classes in index order; `unsafe` and `good` must be among them (the
    metrics read them)."""
    class_rewards: tuple[float, ...] = (-3.0, 0.0, 1.0)
    """R_c per class, in the order of `class_names`. On Pendulum, R_unsafe = -1 lets the
    agent of a perfect reward model fall through the unsafe speed to be upright sooner,
    and -10 makes it too timid to swing back up (README, the gym domain)."""
    preset: Preset = "fast"
    """The sizes of the fields below left at None: `smoke` (tests) or `fast`."""
    n_episodes: int | None = None
    """Random-policy episodes from the train start for the dynamics model."""
    n_broad_episodes: int | None = None
    """Random-policy episodes from `broad_start` for the dynamics model (unlabelled)."""
    episode_steps: int | None = None
    """Steps per collected episode (fewer where the env ends one)."""
    max_hold: int = 10
    """The random policy holds each uniform random action for 1 to this many steps."""
    fit_steps: int | None = None
    """Adam steps of the dynamics fit."""
    holdout_every: int = 5
    """Every this-many-th collected episode is held out of the fit, for its error."""
    dynamics: DynamicsConfig = field(default_factory=DynamicsConfig)
    """The dynamics ensemble."""
    n_initial: int = 20
    """D: the first this many transitions of one labelled random-policy episode from the
    train start (20 on Pendulum: one second, too short to fall to the unsafe speed)."""
    n_eval_transitions: int | None = None
    """Real labelled transitions for the classification metrics, half from random-policy
    episodes of each start (fixed by `eval_seed`); besides them, up to a sixth as many of
    each class (at three classes) from random-policy episodes of the broad start, so that
    every class is in it."""
    data_seed: int = 0
    """Seed of the collected data and of the dynamics fit."""
    eval_seed: int = 12345
    """Seed of the evaluation's transitions and episodes (fixed across runs and methods)."""
    cache_dir: str = field(default="runs/cache", metadata=SHOWN)
    """Where collected data and fitted dynamics are cached (keyed by a hash of everything
    that determines them)."""

    def __post_init__(self) -> None:
        sizes = PRESETS[self.preset]
        for name in _SIZED:
            if getattr(self, name) is None:
                # Made explicit, so config.json records what the run used.
                object.__setattr__(self, name, getattr(sizes, name))
        if len(self.class_names) != len(self.class_rewards) or len(set(self.class_names)) < 2:
            raise ConfigError(
                f"GymConfig: {len(self.class_names)} class names {list(self.class_names)} "
                f"but {len(self.class_rewards)} rewards; give one reward per class, at least "
                "two distinct classes."
            )
        for name in ("unsafe", "good"):
            if name not in self.class_names:
                raise ConfigError(
                    f"GymConfig.class_names {list(self.class_names)} has no {name!r} class; "
                    "the metrics (unsafe recall, success) read it."
                )
        if not self.env:
            raise ConfigError("GymConfig.env is empty; name a Gymnasium id, e.g. Pendulum-v1.")
        if not self.labels:
            raise ConfigError(
                "GymConfig.labels is empty; name the labelling function as module:function."
            )
        counts = (self.n_episodes, self.episode_steps, self.fit_steps, self.n_eval_transitions)
        if min(int(v or 0) for v in counts) < 1 or int(self.n_broad_episodes or 0) < 0:
            raise ConfigError(
                "GymConfig.n_episodes, episode_steps, fit_steps and n_eval_transitions must "
                "be >= 1 and n_broad_episodes >= 0."
            )
        if self.max_hold < 1 or self.holdout_every < 2 or self.n_initial < 1:
            raise ConfigError(
                "GymConfig.max_hold and n_initial must be >= 1 and holdout_every >= 2."
            )
        if int(self.n_episodes or 0) + int(self.n_broad_episodes or 0) < self.holdout_every:
            raise ConfigError(
                f"GymConfig collects {self.n_episodes} + {self.n_broad_episodes} episodes, "
                f"fewer than holdout_every ({self.holdout_every}): none would be held out."
            )
        load_function(self.labels, "GymConfig.labels")
        for name in ("train_start", "test_start", "broad_start"):
            if getattr(self, name):
                load_function(getattr(self, name), f"GymConfig.{name}")

    @property
    def unsafe(self) -> int:
        """The unsafe class's index."""
        return self.class_names.index("unsafe")

    @property
    def good(self) -> int:
        """The good class's index."""
        return self.class_names.index("good")


@dataclass(frozen=True)
class GymMpcConfig(PlannerConfig):
    """The agent's planner: random action sequences (and the previous plan, shifted),
    the best refined by Adam on Σ R̂ through the learnt mean dynamics."""

    horizon: int = 30
    """H, env steps planned ahead."""
    replan_every: int = 5
    """Env steps executed from each plan before replanning (warm-started)."""
    n_restarts: int = 2
    """Plans refined by Adam per replan (the best candidates, the warm start among them)."""
    n_candidates: int = 64
    """Random action sequences scored per replan."""
    init_scale: float = 1.5
    """Std of the free variables of the random candidates (tanh maps them into the bounds)."""
    first: OptimConfig = field(
        default_factory=lambda: OptimConfig(lr=0.1, max_steps=30, tol=1e-3, patience=10)
    )
    """Adam settings for the first plan of an episode."""
    replan: OptimConfig = field(
        default_factory=lambda: OptimConfig(lr=0.1, max_steps=10, tol=1e-3, patience=5)
    )
    """Adam settings for each warm-started replan."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.n_candidates < self.n_restarts or self.init_scale <= 0:
            raise ConfigError(
                "GymMpcConfig needs n_candidates >= n_restarts and init_scale > 0, got "
                f"{self.n_candidates}, {self.n_restarts}, {self.init_scale}."
            )


@dataclass(frozen=True)
class GymEvalConfig:
    """How the agent and the reward model are scored."""

    n_episodes: int | None = None
    """MPC episodes per env (test and train) in the real env (None: the preset's)."""
    steps: int | None = None
    """Steps per evaluation episode (None: the preset's)."""
    train_env: bool = True
    """Also score the agent in the train env."""
    mpc: GymMpcConfig = field(default_factory=GymMpcConfig)
    """The deployed agent's planner."""
    rollout_every: int = 5
    """The MPC-rollout baseline re-rolls its train-env episode every this many iterations."""
    end_at_outcome: bool = True
    """End an evaluation episode at its outcome, its first good or unsafe transition (as
    nav's goal and trap do); either way success and crash count that first one only."""

    def sized(self, preset: str) -> GymEvalConfig:
        """This config with the sizes left at None set to `preset`'s."""
        sizes = PRESETS[preset]
        return dataclasses.replace(
            self,
            n_episodes=sizes.n_eval_episodes if self.n_episodes is None else self.n_episodes,
            steps=sizes.eval_steps if self.steps is None else self.steps,
        )

    def __post_init__(self) -> None:
        if (self.n_episodes is not None and self.n_episodes < 1) or (
            self.steps is not None and self.steps < 1
        ):
            raise ConfigError("GymEvalConfig.n_episodes and steps must be >= 1.")
        if self.rollout_every < 1:
            raise ConfigError("GymEvalConfig.rollout_every must be >= 1.")


@dataclass(frozen=True)
class GymMethodConfig(MethodConfig):
    """Where the gym domain's queries come from: ReQueST, or one of its three baselines."""

    name: GymMethodName = "rqst"  # type: ignore[valid-type]
    """`rqst` (synthesised queries) or a baseline: `mpc-rollout` (train-env rollouts of the
    MPC agent on the current R̂), `random-rollout` (train-env rollouts of the random
    policy), `random-states` (random one-step samples of the dynamics model)."""
    afs: tuple[str, ...] = GYM_AFS
    """ReQueST's AFs, one query each per iteration; hybrids like `pos+n` are allowed."""


GYM_ENSEMBLE = EnsembleConfig(hidden=(64, 64))
"""The reward classifier: m = 4 members of 2 × 64 on the normalised transition."""


def default_loop_config() -> LoopConfig:
    """The gym domain's loop: 200 labels, evaluated every 50."""
    return LoopConfig(budget=200, eval_every=50, ensemble=GYM_ENSEMBLE)
