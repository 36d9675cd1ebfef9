"""ReQueST query synthesis: maximise J(τ) + λ·log p(τ) through a generative model (Eq. 5).

Finite λ is collocation (free latent states, dynamics only through λ·log p(τ)); λ = ∞ is
shooting (free actions, states from the dynamics model). Both hand their objective to
the shared core in :mod:`rqst.optimize`, from several random starts.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import equinox as eqx
import jax
import numpy as np
from jaxtyping import Array, Float, PRNGKeyArray

from rqst._tracing import note_trace
from rqst.acquisition import Acquisition, repulsion
from rqst.errors import ConfigError
from rqst.generative.base import GenerativeModel, QueryTrajectory
from rqst.optimize import OptimConfig, maximize_restarts
from rqst.reward.ensemble import RewardEnsemble
from rqst.types import PaddedSet, Query


@dataclass(frozen=True)
class SynthesisConfig:
    """How one query is optimised."""

    length: int = 1
    """T, transitions per query."""
    n_restarts: int = 1
    """Random starts optimised in parallel; the best is kept. One start (the paper's
    single Adam run) keeps queries diverse where an AF is flat, e.g. J_- before any
    unsafe label exists: that randomness is how the trap is first found. More starts
    maximise harder and concentrate queries at the AF's global optimum."""
    novelty_samples: int = 256
    """Reference states J_n compares against per query, drawn afresh from ALL labelled
    data with the right weights (0: use every labelled state)."""
    optim: OptimConfig = field(default_factory=lambda: OptimConfig(lr=1e-2, max_steps=500))
    """Adam settings (lr 1e-2, tolerance stop, best iterate)."""

    def __post_init__(self) -> None:
        if self.length < 1:
            raise ConfigError(f"SynthesisConfig.length must be >= 1, got {self.length}.")
        if self.n_restarts < 1:
            raise ConfigError(f"SynthesisConfig.n_restarts must be >= 1, got {self.n_restarts}.")


def check_lambda(lam: float) -> float:
    """Validates λ (a float ≥ 0 or inf)."""
    if math.isnan(lam) or lam < 0:
        raise ConfigError(
            f"λ must be >= 0 (or inf for shooting), got {lam}. "
            "Use 0 for unconstrained collocation and inf for feasible shooting."
        )
    return float(lam)


SynthFn = Callable[..., tuple[QueryTrajectory, Array, Array, Array]]


def make_synthesiser(
    model: GenerativeModel,
    acquisition: Acquisition,
    lam: float,
    config: SynthesisConfig,
    *,
    diversity: float = 0.0,
    scale: float = 1.0,
) -> SynthFn:
    """Builds one jitted synthesiser for an AF and λ.

    Args:
        diversity: β ≥ 0; with β > 0 the objective subtracts β times the query's
            `repulsion` from the round's earlier queries (`others`), so a round's queries
            are chosen greedily, each given the ones before it.
        scale: ℓ, the length scale in embedding space of the repulsion and of J_v.

    Returns:
        `synth(ensemble, ref, class_rewards, *, others=None, visits=None, key) ->
        (trajectory, J value, steps, nan flag)`; `others` and `visits` are (embeddings
        [K, e], mask [K]) pairs: the round's earlier queries' states, and the states the
        agent would visit (for J_v).
    """
    lam = check_lambda(lam)
    shooting = math.isinf(lam)
    if shooting and not model.supports_shooting:
        raise ConfigError(
            f"{type(model).__name__} has no dynamics to shoot through, so λ = ∞ means "
            "nothing here; use a finite λ (random model samples are the `random-states` "
            "baseline)."
        )

    @eqx.filter_jit
    def synth(
        ens: RewardEnsemble,
        ref: PaddedSet,
        class_rewards: Float[Array, " C"],
        *,
        others: tuple[Array, Array] | None = None,
        visits: tuple[Array, Array] | None = None,
        key: PRNGKeyArray,
    ) -> tuple[QueryTrajectory, Array, Array, Array]:
        note_trace(f"synthesise:{acquisition.name}")
        k_start, k_init, k_ref = jax.random.split(key, 3)
        z0 = model.sample_start(key=k_start)
        af = acquisition.bind(
            ens,
            ref,
            class_rewards,
            n_ref_samples=config.novelty_samples,
            key=k_ref,
            visits=visits,
            scale=scale,
        )

        def objective(params):
            traj = model.query_trajectory(params, z0, shooting)
            value = af(traj.features, traj.embeds)
            if diversity and others is not None:
                value = value - diversity * repulsion(traj.embeds, *others, scale)
            if shooting or lam == 0.0:
                return value
            return value + lam * traj.log_prob

        init = jax.vmap(lambda k: model.init_query(z0, config.length, shooting, key=k))(
            jax.random.split(k_init, config.n_restarts)
        )
        result = maximize_restarts(objective, init, config.optim)
        traj = model.query_trajectory(result.params, z0, shooting)
        value = af(traj.features, traj.embeds)
        return traj, value, result.n_steps, result.nonfinite

    return synth


def to_query(traj: QueryTrajectory, source: str, **info: float) -> Query:
    """Copies a synthesised trajectory to the host as a :class:`Query`."""
    return Query(
        features=np.asarray(traj.features),
        embeds=np.asarray(traj.embeds),
        states=np.asarray(traj.states),
        source=source,
        info=dict(info),
    )
