"""The planner core every MPC agent uses: proposals → score → optional refinement → pick.

A domain's agent supplies the *proposals* (where candidate plans come from: fixed
candidates, a behaviour prior rolled out in the model, the previous plan shifted) and the
*score* (Σ R̂ along the plan's predicted path, the same reward model the acquisition
functions read). The core either refines the best proposals with Adam on an objective
(the score, or the score plus a penalty that keeps a plan near the data) and keeps the
best iterate (:func:`rqst.optimize.refine_best`), or picks among the scored proposals
without a gradient step: the best, an MPPI-weighted mean, or one at random (a control
that never reads the score).

Where a learned model is planned through offline, plans far from the data's own actions
are where the model is wrong, and a free search finds them; proposals from a behaviour
prior, picked or refined under a penalty, keep the plans' actions near the data's (which
does not by itself make the model right about them: see the README's Car Racing part 4).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, PRNGKeyArray, PyTree

from rqst.errors import ConfigError
from rqst.optimize import OptimConfig, OptimResult, refine_best

Pick = Literal["best", "mppi", "random"]
"""How a plan is chosen among scored proposals without refinement: `best` (highest
score), `mppi` (the mean of the proposals weighted by exp(score / temperature), as MPPI
does) or `random` (one proposal drawn uniformly, the score never read)."""


@dataclass(frozen=True)
class PlannerConfig:
    """What every MPC planner has: a horizon, how often it replans, how many plans Adam
    refines in parallel, and Adam's settings for an episode's first plan and for each
    warm-started replan. A domain's planner config extends it with its proposals."""

    horizon: int = 50
    """H, env steps planned ahead."""
    replan_every: int = 4
    """Env steps executed from each plan before replanning (warm-started)."""
    n_restarts: int = 3
    """Plans refined by Adam in parallel per replan (the best proposals, with the warm
    start among them); the best is executed."""
    first: OptimConfig = field(default_factory=OptimConfig)
    """Adam settings for the first plan of an episode."""
    replan: OptimConfig = field(default_factory=OptimConfig)
    """Adam settings for each warm-started replan."""

    def __post_init__(self) -> None:
        name = type(self).__name__
        if self.horizon < 1 or not 1 <= self.replan_every <= self.horizon:
            raise ConfigError(
                f"{name} needs horizon >= 1 and 1 <= replan_every <= horizon, got "
                f"horizon={self.horizon}, replan_every={self.replan_every}."
            )
        if self.n_restarts < 1:
            raise ConfigError(f"{name}.n_restarts must be >= 1, got {self.n_restarts}.")


def pick(
    plans: Float[Array, "K ..."],
    scores: Float[Array, " K"] | None,
    how: Pick,
    *,
    temperature: float = 1.0,
    key: PRNGKeyArray | None = None,
) -> tuple[Float[Array, "..."], Float[Array, ""]]:
    """One plan of `plans` (a leading proposal axis) and its score.

    `best`: the highest finite score. `mppi`: Σ_k w_k plan_k with w = softmax(score /
    temperature) over the finite scores, and Σ_k w_k score_k (the weighted mean of plans
    need not score that: it was never rolled out). `random`: a uniform draw with `key`;
    `scores` may be None and is never read (its score is returned as NaN).
    """
    if how == "random":
        if key is None:
            raise ValueError("pick(how='random') needs a key.")
        k = jax.random.randint(key, (), 0, plans.shape[0])
        return plans[k], jnp.full((), jnp.nan)
    if scores is None:
        raise ValueError(f"pick(how={how!r}) needs the proposals' scores.")
    finite = jnp.isfinite(scores)
    safe = jnp.where(finite, scores, -jnp.inf)
    if how == "best":
        k = jnp.argmax(safe)
        return plans[k], scores[k]
    if how == "mppi":
        if not temperature > 0:
            raise ValueError(f"pick(how='mppi') needs temperature > 0, got {temperature}.")
        w = jax.nn.softmax(safe / temperature)
        mean = jnp.tensordot(w, plans, axes=1)
        return mean, jnp.sum(w * jnp.where(finite, scores, 0.0))
    raise ValueError(f"pick: unknown how={how!r}; choose 'best', 'mppi' or 'random'.")


def plan(
    objective: Callable[[PyTree], Float[Array, ""]] | None,
    proposals: PyTree,
    *,
    warm: PyTree | None = None,
    refine: OptimConfig | None = None,
    n_refine: int = 1,
    scores: Float[Array, " K"] | None = None,
    how: Pick = "best",
    temperature: float = 1.0,
    key: PRNGKeyArray | None = None,
) -> OptimResult:
    """One plan from proposals (a leading proposal axis on every leaf; an array when they
    are picked rather than refined).

    With `refine`: every proposal is scored by `objective`, and Adam refines the best
    `n_refine` of them (the warm start, if given, in place of the last) and returns the
    best iterate (:func:`rqst.optimize.refine_best`). Without: the warm start (if given)
    joins the proposals, all are scored by `objective` (or `scores` given for the
    proposals, the warm start's then computed), and :func:`pick` chooses; `how="random"`
    draws among the proposals alone and never calls `objective` (it may be None).

    Returns:
        The plan, its score (NaN for a random pick), and 0 Adam steps when not refined.
    """
    if refine is not None:
        if objective is None:
            raise ValueError("plan(refine=...) needs an objective.")
        return refine_best(objective, proposals, n_refine, warm, refine)
    zero = jnp.asarray(0, jnp.int32)
    if how == "random":
        chosen, value = pick(proposals, None, "random", key=key)
        return OptimResult(chosen, value, zero, jnp.asarray(0.0))
    if objective is None:
        raise ValueError(f"plan(how={how!r}) needs an objective to score plans with.")
    if scores is None:
        scores = jax.vmap(objective)(proposals)
    if warm is not None:
        proposals = jnp.concatenate([warm[None], proposals])
        scores = jnp.concatenate([objective(warm)[None], scores])
    nonfinite = 1.0 - jnp.all(jnp.isfinite(scores)).astype(jnp.float32)
    chosen, value = pick(proposals, scores, how, temperature=temperature)
    return OptimResult(chosen, value, zero, nonfinite)
