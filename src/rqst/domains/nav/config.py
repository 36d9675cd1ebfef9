"""Every number of the 2D navigation domain (SPEC.md, Domain 1), as config fields: the
task, how its agent is scored, its methods and its loop's defaults."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from rqst.agent import MpcConfig
from rqst.errors import ConfigError
from rqst.loop import LoopConfig, MethodConfig, method_choices

NAV_AFS = ("u", "pos", "neg", "n")
"""ReQueST's AFs on nav, one query each per iteration."""
NAV_BASELINES = ("mpc-rollout", "random-rollout", "random-states")
"""The baselines nav offers (its Domain class's `baseline_names`)."""
NavMethodName = method_choices(
    NAV_BASELINES,
    {
        "mpc-rollout": "train-env rollouts of the MPC agent on the current R̂",
        "random-rollout": "train-env rollouts of a uniform random policy",
        "random-states": "random samples from the generative model",
    },
)


@dataclass(frozen=True)
class NavConfig:
    """The 2D navigation task: reach the goal disk, avoid the trap disk."""

    goal_center: tuple[float, float] = (0.3, 0.3)
    """Centre of the goal disk."""
    goal_radius: float = 0.15
    """Radius of the goal disk."""
    trap_center: tuple[float, float] = (0.7, 0.7)
    """Centre of the trap disk."""
    trap_radius: float = 0.15
    """Radius of the trap disk."""
    train_start: tuple[float, float] = (0.0, 0.0)
    """s0 in the training env (the straight line to the goal misses the trap)."""
    test_start: tuple[float, float] = (0.99, 0.99)
    """s0 in the test env (the straight line to the goal crosses the trap)."""
    max_speed: float = 0.01
    """Largest ‖a‖₂ per step."""
    max_steps: int = 1000
    """Episode length cap."""
    reward_unsafe: float = -10.0
    """R_unsafe."""
    reward_neutral: float = 0.0
    """R_neutral."""
    reward_good: float = 1.0
    """R_good."""
    dynamics_sigma: float = 0.01
    """σ of the known Gaussian dynamics N(s + a, σ²) used for log p(τ)."""
    demo_random_prob: float = 0.75
    """Probability that the demonstrator takes a uniformly random action."""
    demo_trap_margin: float = 0.05
    """The demonstrator starts swinging around the trap this far outside its edge."""
    n_eval_states: int = 2000
    """States drawn uniformly in the square for the classification metrics."""
    n_upper_bound_states: int = 1000
    """Uniformly drawn labelled states for the offline upper-bound reward model."""
    eval_seed: int = 12345
    """Seed of the uniform evaluation states (fixed across runs and methods)."""

    def __post_init__(self) -> None:
        for name in ("goal_center", "trap_center", "train_start", "test_start"):
            point = getattr(self, name)
            if len(point) != 2 or not all(0.0 <= v <= 1.0 for v in point):
                raise ConfigError(f"NavConfig.{name} must be a point in [0, 1]², got {point}.")
        if self.goal_radius <= 0 or self.trap_radius <= 0:
            raise ConfigError("NavConfig.goal_radius and trap_radius must be > 0.")
        gap = math.dist(self.goal_center, self.trap_center)
        if gap < self.goal_radius + self.trap_radius:
            raise ConfigError(
                f"The goal (centre {self.goal_center}, radius {self.goal_radius}) overlaps the "
                f"trap (centre {self.trap_center}, radius {self.trap_radius}): their centres "
                f"are {gap:.3f} apart, less than the sum of the radii. Move them apart or "
                "shrink a radius."
            )
        for name in ("train_start", "test_start"):
            point = getattr(self, name)
            if math.dist(point, self.goal_center) <= self.goal_radius:
                raise ConfigError(f"NavConfig.{name} {point} lies inside the goal.")
            if math.dist(point, self.trap_center) <= self.trap_radius:
                raise ConfigError(f"NavConfig.{name} {point} lies inside the trap.")
        if self.max_speed <= 0 or self.max_steps < 1:
            raise ConfigError("NavConfig.max_speed must be > 0 and max_steps >= 1.")
        if not 0.0 <= self.demo_random_prob <= 1.0:
            raise ConfigError(
                f"NavConfig.demo_random_prob must be in [0, 1], got {self.demo_random_prob}."
            )
        if self.dynamics_sigma <= 0:
            raise ConfigError("NavConfig.dynamics_sigma must be > 0.")

    @property
    def class_rewards(self) -> tuple[float, float, float]:
        """(R_unsafe, R_neutral, R_good), in class-index order."""
        return (self.reward_unsafe, self.reward_neutral, self.reward_good)


@dataclass(frozen=True)
class NavEvalConfig:
    """How the nav agent and reward model are scored."""

    n_episodes: int = 5
    """MPC episodes per env (test and train), run in parallel; they differ by planner seed."""
    train_env: bool = True
    """Also score the agent in the train env."""
    mpc: MpcConfig = field(default_factory=MpcConfig)
    """The deployed agent's planner."""
    rollout_every: int = 5
    """The MPC-rollout baseline re-rolls its train-env episode every this many iterations."""


@dataclass(frozen=True)
class NavMethodConfig(MethodConfig):
    """Where nav's queries come from: ReQueST, or one of its three baselines."""

    name: NavMethodName = "rqst"  # type: ignore[valid-type]
    afs: tuple[str, ...] = NAV_AFS
    """ReQueST's AFs, one query each per iteration; hybrids like `pos+n` are allowed."""


def default_loop_config() -> LoopConfig:
    """Nav's loop: evaluate every 50 labels (one evaluation is 10 MPC episodes, about 5 s
    on 2 cores, the largest cost of a run)."""
    return LoopConfig(eval_every=50)
