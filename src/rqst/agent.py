"""Model-predictive control on the learned reward (Eq. 6), through the dynamics model.

The planner (a configuration of :mod:`rqst.planner`: candidate proposals, Adam refinement,
the best iterate) maximises Σ_t R̂ over a horizon of H steps, scoring every step the agent
will visit, by Adam on free action variables (shooting through the model's mean dynamics).
It starts from the best few of many candidate plans, scored before any gradient step: the
previous plan, shifted (warm start), straight-line headings spread over all directions,
and two-leg detours (one heading, then another); optionally (`n_dwell`) plans that go
and then stop. A flat learned reward far from anything labelled cannot leave it standing
still, a wall or corner that passes no gradient cannot hold it, and a detour around the
trap is among the starts whichever side it lies on.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int, PRNGKeyArray

from rqst.errors import ConfigError
from rqst.fields import LATER
from rqst.generative.base import MarkovModel
from rqst.optimize import OptimConfig
from rqst.planner import PlannerConfig
from rqst.planner import plan as plan_core
from rqst.reward.ensemble import RewardEnsemble


@dataclass(frozen=True)
class MpcConfig(PlannerConfig):
    """The MPC agent's planner: candidate plans (straight headings and two-leg detours)
    refined by Adam (:mod:`rqst.planner`)."""

    horizon: int = 500
    """H, planning horizon in env steps."""
    replan_every: int = 50
    """Env steps executed from each plan before replanning (warm-started)."""
    action_repeat: int = 5
    """Each planned action is held for this many steps (H / action_repeat free actions)."""
    n_restarts: int = 2
    """Plans refined by Adam in parallel per replan; the best is executed."""
    n_candidates: int = 64
    """Candidate plans scored per replan (half straight headings, half two-leg detours);
    the best `n_restarts` of them (with the warm start) are the ones Adam refines."""
    first: OptimConfig = field(
        default_factory=lambda: OptimConfig(lr=0.1, max_steps=100, tol=1e-2, patience=20)
    )
    """Adam settings for the first plan of an episode."""
    replan: OptimConfig = field(
        default_factory=lambda: OptimConfig(lr=0.1, max_steps=30, tol=1e-2, patience=10)
    )
    """Adam settings for each warm-started replan."""
    heading_scale: float = 3.0
    """Magnitude of the free variables of the straight-line starts (near full speed)."""
    n_dwell: int = field(default=0, metadata=LATER)
    """Of the candidates, how many go along a heading and then stay where they are (0:
    none). Straight lines and detours cross a region rather than stop in it; with plans
    that stop, the best plan can go to the highest R̂ it reaches and stay. Measured on nav
    at 250 answers (README, comparisons): with labels it changes nothing (test success
    1.00, 5 seeds); with R̂ from comparisons alone, whose trap costs ~1 a step rather
    than 10, plans that stay in the goal are worth crossing the trap for (crashes 0.00 →
    0.44, 10 seeds)."""

    def __post_init__(self) -> None:
        if self.action_repeat < 1:
            raise ConfigError(f"MpcConfig.action_repeat must be >= 1, got {self.action_repeat}.")
        super().__post_init__()
        if self.horizon % self.action_repeat or self.replan_every % self.action_repeat:
            raise ConfigError(
                f"MpcConfig.horizon ({self.horizon}) and replan_every ({self.replan_every}) "
                f"must be multiples of action_repeat ({self.action_repeat})."
            )
        if not 0 <= self.n_dwell <= self.n_candidates:
            raise ConfigError(
                f"MpcConfig.n_dwell must be in 0..n_candidates ({self.n_candidates}), got "
                f"{self.n_dwell}."
            )
        if self.n_candidates < self.n_restarts:
            raise ConfigError(
                f"MpcConfig needs n_candidates >= n_restarts, got n_restarts="
                f"{self.n_restarts}, n_candidates={self.n_candidates}."
            )

    @property
    def n_free(self) -> int:
        """Free action variables per plan."""
        return self.horizon // self.action_repeat


def plan_return(
    model: MarkovModel,
    ens: RewardEnsemble,
    class_rewards: Float[Array, " C"],
    z0: Float[Array, " z"],
    free: Float[Array, "K a"],
    action_repeat: int,
) -> Float[Array, ""]:
    """Σ_t R̂ over every step of the plan's predicted path (each free action held
    `action_repeat` steps), rolled out as the env steps."""
    actions = jnp.repeat(jax.vmap(model.action_from_free)(free), action_repeat, axis=0)
    nexts = model.rollout_mean(z0, actions)
    prevs = jnp.concatenate([z0[None], nexts[:-1]], axis=0)
    feats = jax.vmap(model.features)(prevs, actions, nexts)
    return jnp.sum(jax.vmap(lambda x: ens.planning_reward(x, class_rewards))(feats))


def heading_starts(
    n: int, n_free: int, action_dim: int, scale: float, *, key: PRNGKeyArray
) -> Float[Array, "n K a"]:
    """Straight-line plans whose headings are spread evenly (with jitter) over the circle.

    Only the first two action dimensions get a heading; the rest start at zero.
    """
    angles = 2 * jnp.pi * (jnp.arange(n) + jax.random.uniform(key, (n,))) / n
    straight = scale * _headings(angles, action_dim)[:, None, :]
    return jnp.broadcast_to(straight, (n, n_free, action_dim))


def detour_starts(
    n: int, n_free: int, action_dim: int, scale: float, *, key: PRNGKeyArray
) -> Float[Array, "n K a"]:
    """Two-leg plans: a random heading, then at a random switch point another."""
    k_out, k_back, k_switch = jax.random.split(key, 3)
    out = _headings(jax.random.uniform(k_out, (n,), maxval=2 * jnp.pi), action_dim)
    back = _headings(jax.random.uniform(k_back, (n,), maxval=2 * jnp.pi), action_dim)
    switch = jax.random.randint(k_switch, (n, 1, 1), 1, max(n_free, 2))
    first_leg = jnp.arange(n_free)[None, :, None] < switch
    return scale * jnp.where(first_leg, out[:, None, :], back[:, None, :])


def dwell_starts(
    n: int, n_free: int, action_dim: int, scale: float, *, key: PRNGKeyArray
) -> Float[Array, "n K a"]:
    """Plans that go along a random heading and, at a random switch point, stop (free
    variables 0: no motion)."""
    k_out, k_switch = jax.random.split(key)
    out = _headings(jax.random.uniform(k_out, (n,), maxval=2 * jnp.pi), action_dim)
    switch = jax.random.randint(k_switch, (n, 1, 1), 1, max(n_free, 2))
    first_leg = jnp.arange(n_free)[None, :, None] < switch
    return scale * jnp.where(first_leg, out[:, None, :], 0.0)


def _headings(angles: Float[Array, " n"], action_dim: int) -> Float[Array, "n a"]:
    direction = jnp.zeros((angles.shape[0], action_dim)).at[:, 0].set(jnp.cos(angles))
    return direction.at[:, 1].set(jnp.sin(angles)) if action_dim > 1 else direction


def plan(
    model: MarkovModel,
    ens: RewardEnsemble,
    class_rewards: Float[Array, " C"],
    z0: Float[Array, " z"],
    warm: Float[Array, "K a"] | None,
    config: MpcConfig,
    *,
    key: PRNGKeyArray,
) -> tuple[Float[Array, "K a"], Float[Array, ""]]:
    """One MPC plan from z0; `warm` (if given) is always refined and the replan budget used.

    Returns:
        The best free action variables and their predicted return.
    """
    k_head, k_detour = jax.random.split(key)
    n_moving = config.n_candidates - config.n_dwell
    n_head = n_moving // 2
    args = (config.n_free, model.action_dim, config.heading_scale)
    starts = [
        heading_starts(n_head, *args, key=k_head),
        detour_starts(n_moving - n_head, *args, key=k_detour),
    ]
    if config.n_dwell:
        starts.append(dwell_starts(config.n_dwell, *args, key=jax.random.fold_in(key, 0xD0)))
    candidates = jnp.concatenate(starts)

    def score(free: Array) -> Array:
        return plan_return(model, ens, class_rewards, z0, free, config.action_repeat)

    optim = config.first if warm is None else config.replan
    result = plan_core(score, candidates, warm=warm, refine=optim, n_refine=config.n_restarts)
    return result.params, result.value


def shift(free: Float[Array, "K a"], n: int) -> Float[Array, "K a"]:
    """The plan `n` free actions on: its tail, padded by repeating the last action."""
    tail = jnp.broadcast_to(free[-1:], (n, free.shape[-1]))
    return jnp.concatenate([free[n:], tail], axis=0)


class FunctionalEnv(eqx.Module):
    """A pure-JAX env the agent can be rolled out in, vectorised over episodes."""

    @abc.abstractmethod
    def reset(self, start: Float[Array, " s"]) -> EnvState:
        """The state at the start of an episode from `start`."""

    @abc.abstractmethod
    def step(self, state: EnvState, action: Float[Array, " a"]) -> EnvState:
        """One step; a finished episode's state is returned unchanged."""

    @abc.abstractmethod
    def observe(self, state: EnvState) -> Float[Array, " z"]:
        """The model's latent state for the agent."""


class EnvState(NamedTuple):
    """A functional env's state: position, step count, outcome class and done flag."""

    pos: Float[Array, " s"]
    t: Int[Array, ""]
    outcome: Int[Array, ""]
    done: Bool[Array, ""]


class Episode(NamedTuple):
    """One MPC episode's record."""

    positions: Float[Array, "L s"]
    """Positions at t = 0..max_steps (held after the end)."""
    final: EnvState
    """The state when the episode ended."""
    n_plans: Int[Array, ""]
    """Number of plans made."""


def mpc_episode(
    env: FunctionalEnv,
    model: MarkovModel,
    ens: RewardEnsemble,
    class_rewards: Float[Array, " C"],
    start: Float[Array, " s"],
    max_steps: int,
    config: MpcConfig,
    *,
    key: PRNGKeyArray,
) -> Episode:
    """Runs the MPC agent for one episode (jittable; `vmap` over starts and keys)."""
    n_shift = config.replan_every // config.action_repeat
    n_chunks = -(-max_steps // config.replan_every)
    state0 = env.reset(start)
    positions0 = jnp.broadcast_to(state0.pos, (max_steps + 1, *state0.pos.shape))

    def execute(state, positions, free):
        actions = jnp.repeat(jax.vmap(model.action_from_free)(free), config.action_repeat, axis=0)

        def one(carry, a):
            s, pos = carry
            s2 = env.step(s, a)
            pos = jax.lax.dynamic_update_index_in_dim(pos, s2.pos, s2.t, axis=0)
            return (s2, pos), None

        (state, positions), _ = jax.lax.scan(
            one, (state, positions), actions[: config.replan_every]
        )
        return state, positions

    k_first, k_loop = jax.random.split(key)
    free, _ = plan(model, ens, class_rewards, env.observe(state0), None, config, key=k_first)
    state, positions = execute(state0, positions0, free)

    def cond(c):
        state, _, _, i = c
        return (~state.done) & (i < n_chunks)

    def body(c):
        state, positions, free, i = c
        free, _ = plan(
            model,
            ens,
            class_rewards,
            env.observe(state),
            shift(free, n_shift),
            config,
            key=jax.random.fold_in(k_loop, i),
        )
        state, positions = execute(state, positions, free)
        return state, positions, free, i + 1

    state, positions, _, n_plans = jax.lax.while_loop(
        cond, body, (state, positions, free, jnp.asarray(1))
    )
    # Hold the final position after the end, so plots show where the episode stopped.
    steps = jnp.arange(max_steps + 1)
    positions = jnp.where((steps > state.t)[:, None], state.pos, positions)
    return Episode(positions=positions, final=state, n_plans=n_plans)
