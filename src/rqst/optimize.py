"""The shared trajectory-optimisation core.

Query synthesis (collocation and shooting) and MPC planning both maximise an objective
over a pytree of free variables. They hand that objective to :func:`maximize`, which runs
Adam inside one `lax.while_loop`, keeps the best iterate, and stops once the objective has
not improved by more than `tol` for `patience` consecutive steps.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax
from jaxtyping import Array, Float, Int, PyTree

from rqst.errors import ConfigError


@dataclass(frozen=True)
class OptimConfig:
    """Adam settings for one trajectory optimisation."""

    lr: float = 1e-2
    """Adam learning rate."""
    max_steps: int = 1000
    """Hard cap on Adam steps."""
    tol: float = 1e-4
    """An improvement of the best objective larger than this resets the patience count."""
    patience: int = 100
    """Stop after this many consecutive steps without such an improvement."""

    def __post_init__(self) -> None:
        if self.lr <= 0:
            raise ConfigError(f"OptimConfig.lr must be > 0, got {self.lr}.")
        if self.max_steps < 1:
            raise ConfigError(f"OptimConfig.max_steps must be >= 1, got {self.max_steps}.")
        if self.patience < 1:
            raise ConfigError(f"OptimConfig.patience must be >= 1, got {self.patience}.")


class OptimResult(NamedTuple):
    """What :func:`maximize` returns."""

    params: PyTree
    """The best iterate seen."""
    value: Float[Array, ""]
    """The objective at `params`."""
    n_steps: Int[Array, ""]
    """Adam steps taken before the stop."""
    nonfinite: Float[Array, ""]
    """1.0 if the objective or its gradient ever became NaN/inf (those steps are skipped)."""


class _Carry(NamedTuple):
    params: PyTree
    opt_state: optax.OptState
    best_params: PyTree
    best_value: Float[Array, ""]
    since_best: Int[Array, ""]
    step: Int[Array, ""]
    nonfinite: Float[Array, ""]


def maximize(
    objective: Callable[[PyTree], Float[Array, ""]],
    init_params: PyTree,
    config: OptimConfig,
) -> OptimResult:
    """Maximises `objective` with Adam, keeping the best iterate.

    Non-finite objective values or gradients never replace the best iterate and their
    gradient is zeroed (Adam's momentum still carries the iterate on, which lets it cross
    a region where the objective is undefined), so one bad step cannot poison the result;
    `nonfinite` reports it.

    Args:
        objective: scalar function of the free variables; closes over everything else.
        init_params: initial free variables (any pytree of float arrays).
        config: learning rate, step cap and tolerance stop.

    Returns:
        The best iterate, its objective value, the number of steps taken and a NaN flag.
    """
    optimizer = optax.adam(config.lr)
    value_and_grad = jax.value_and_grad(lambda p: -objective(p))

    def cond(c: _Carry) -> Array:
        return (c.step < config.max_steps) & (c.since_best < config.patience)

    def body(c: _Carry) -> _Carry:
        neg_value, grads = value_and_grad(c.params)
        value = -neg_value
        finite = jnp.isfinite(value) & jnp.all(
            jnp.stack([jnp.all(jnp.isfinite(g)) for g in jax.tree.leaves(grads)])
        )
        improved = finite & (value > c.best_value + config.tol)
        better = finite & (value > c.best_value)
        best_params = jax.tree.map(
            lambda new, old: jnp.where(better, new, old), c.params, c.best_params
        )
        best_value = jnp.where(better, value, c.best_value)
        grads = jax.tree.map(lambda g: jnp.where(finite, g, 0.0), grads)
        updates, opt_state = optimizer.update(grads, c.opt_state, c.params)
        params = optax.apply_updates(c.params, updates)
        return _Carry(
            params=params,
            opt_state=opt_state,
            best_params=best_params,
            best_value=best_value,
            since_best=jnp.where(improved, 0, c.since_best + 1),
            step=c.step + 1,
            nonfinite=jnp.maximum(c.nonfinite, 1.0 - finite.astype(jnp.float32)),
        )

    dtype = jax.eval_shape(objective, init_params).dtype
    init = _Carry(
        params=init_params,
        opt_state=optimizer.init(init_params),
        best_params=init_params,
        best_value=jnp.full((), -jnp.inf, dtype),
        since_best=jnp.asarray(0, jnp.int32),
        step=jnp.asarray(0, jnp.int32),
        nonfinite=jnp.asarray(0.0, jnp.float32),
    )
    out = jax.lax.while_loop(cond, body, init)
    # The last update was never scored; score it so the final iterate can win too.
    last = objective(out.params)
    take_last = jnp.isfinite(last) & (last > out.best_value)
    params = jax.tree.map(
        lambda new, old: jnp.where(take_last, new, old), out.params, out.best_params
    )
    return OptimResult(
        params=params,
        value=jnp.where(take_last, last, out.best_value),
        n_steps=out.step,
        nonfinite=out.nonfinite,
    )


def maximize_restarts(
    objective: Callable[[PyTree], Float[Array, ""]],
    init_params: PyTree,
    config: OptimConfig,
) -> OptimResult:
    """Runs :func:`maximize` from each of a batch of starts (leading axis) and keeps the best.

    Args:
        objective: as for :func:`maximize`, for one start.
        init_params: free variables with a leading restart axis R on every leaf.
        config: as for :func:`maximize`.

    Returns:
        The best result over the R starts (`n_steps` is the largest taken).
    """
    results = jax.vmap(lambda p: maximize(objective, p, config))(init_params)
    values = jnp.where(jnp.isfinite(results.value), results.value, -jnp.inf)
    best = jnp.argmax(values)
    return OptimResult(
        params=jax.tree.map(lambda x: x[best], results.params),
        value=results.value[best],
        n_steps=jnp.max(results.n_steps),
        nonfinite=jnp.max(results.nonfinite),
    )


def refine_best(
    objective: Callable[[PyTree], Float[Array, ""]],
    candidates: PyTree,
    n_starts: int,
    warm: PyTree | None,
    config: OptimConfig,
) -> OptimResult:
    """Scores every candidate (leading axis), then runs :func:`maximize_restarts` from the
    best `n_starts` of them; a warm start, if given, always takes the last of those places.
    """
    scores = jax.vmap(objective)(candidates)
    scores = jnp.where(jnp.isfinite(scores), scores, -jnp.inf)
    best = jax.lax.top_k(scores, n_starts)[1]
    starts = jax.tree.map(lambda c: c[best], candidates)
    if warm is not None:
        starts = jax.tree.map(lambda w, s: jnp.concatenate([w[None], s[:-1]], axis=0), warm, starts)
    return maximize_restarts(objective, starts, config)
