"""The Car Racing MPC driver: plans through the MDN-RNN on the learned reward, drives the
real env, and is scored by the env's true reward.

The planner is a configuration of :mod:`rqst.planner`. `proposals="candidates"` (the
default) is Adam from the best of constant and random candidate plans (the cross-entropy
method first with `search="cem"`, dreams sampled from the mixture with `dreams`); free
search over actions finds plans the dream and R̂ over-rate (alternating full-lock
steering). With `proposals="prior"` every `replan_every` steps it rolls the behaviour
prior π_β(a | z, h, c) out in the dream from the current state, K times under temporally
correlated noise at a few multiples of the prior's own deviation, scores each rollout by
Σ_t R̂([z_{t+1}, c_{t+1}, h_{t+1}]) along it (optionally pessimistic over the ensemble's
members, or plus β' Σ log π_β), and executes the best (or an MPPI-weighted mean; or, as
the prior-alone control, one drawn at random without reading R̂), the previous plan
shifted among the proposals; optionally Adam refines the best under a penalty −β Σ_t log
π_β(a_t | s_t) that keeps the plan where the data was (`prior_refine`). Proposals from the
data's own behaviour are meant to keep plans where the world model knows the way; on
`fast` the dream still over-rates some of them (README, part 4).
Between plans it encodes each real frame with the VAE and advances the LSTM state on the
real latent and the action taken, as World Models' controller does.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, PRNGKeyArray

from rqst.agent import shift
from rqst.domains.carracing.model import (
    ACTION_HIGH,
    ACTION_LOW,
    WorldModel,
    action_from_free,
    features,
    free_from_action,
)
from rqst.errors import ConfigError
from rqst.generative.policy import BehaviourPrior
from rqst.optimize import OptimConfig
from rqst.planner import Pick, PlannerConfig
from rqst.planner import plan as plan_core
from rqst.reward.ensemble import RewardEnsemble

FREE_EPS = 0.05
"""Candidate actions are pulled this far inside their bounds before they are mapped to
free variables, so Adam starts where the squashing functions still have slope (at the
bounds' 1e-2 a logit is ±4.6 and a dozen Adam steps barely move it)."""


@dataclass(frozen=True)
class DriverConfig(PlannerConfig):
    """The MPC driver's planner."""

    horizon: int = 50
    """H, actions planned ahead."""
    replan_every: int = 4
    """Env steps executed from each plan before replanning."""
    proposals: Literal["prior", "candidates"] = "candidates"
    """Where plans come from: `candidates`, constant and random candidate plans refined
    by Adam (which finds plans the dream over-rates); `prior`, rollouts of the behaviour
    prior in the dream under correlated noise (picked by `pick`, refined only with
    `prior_refine`). Neither drives on `fast` yet (README, Car Racing part 4), so the
    default stays the planner the published Car Racing results were measured with."""
    n_proposals: int = 96
    """Prior rollouts per plan (the previous plan shifted joins them)."""
    noise_scales: tuple[float, ...] = (0.5, 1.0, 2.0)
    """Multiples of the prior's deviation σ(s) its rollouts' noise is drawn at, in turn
    over the proposals (0 gives the prior's mean behaviour)."""
    noise_correlation: float = 0.9
    """ρ of the AR(1) noise over a rollout's steps (ε_t = ρ ε_{t−1} + √(1 − ρ²) ξ_t), so a
    proposal holds a deviation for a while, as a driver does, rather than jittering."""
    pick: Pick = "best"
    """How a prior plan is chosen: `best` by Σ R̂, `mppi` (the proposals' mean weighted by
    exp(Σ R̂ / mppi_temperature)), or `random` (the prior-alone control: R̂ never read)."""
    mppi_temperature: float = 10.0
    """The MPPI weights' temperature, in units of Σ R̂ over the horizon."""
    prior_refine: bool = False
    """Refine the best `n_restarts` prior proposals (the warm start among them) by Adam on
    Σ R̂ + prior_weight · Σ_t log π_β(a_t | s_t), the states s_t along the dream."""
    prior_weight: float = 1.0
    """β of the refinement's penalty (0: free Adam from the proposals)."""
    pessimism: float = 0.0
    """κ: prior proposals are scored by the ensemble members' mean Σ R̂ minus κ times
    their standard deviation (0: the mean alone), so a plan the members disagree on,
    where the reward model extrapolates, scores lower (MOPO's uncertainty penalty)."""
    pick_prior_weight: float = 0.0
    """β' of a pick's likelihood term: prior proposals are scored by Σ R̂ + β' Σ_t log
    π_β(a_t | s_t) along their dream (0: Σ R̂ alone)."""
    disagreement: float = 0.0
    """κ_w of the world models' disagreement (MOPO's penalty on the dynamics, not on R̂):
    with further MDN-RNNs fitted at other seeds (`MpcDriver.others`), a prior proposal
    scores Σ R̂ − κ_w Σ_t u_t, u_t the models' standard deviation of the dreamt latent
    z_{t+1} under its actions (the root mean over the latent's dimensions), so a plan the
    world models dream apart, where they extrapolate, scores lower (0: one world model)."""
    steer_levels: tuple[float, ...] = (-1.0, -0.5, -0.2, 0.0, 0.2, 0.5, 1.0)
    """Steering of the constant candidate plans, each with every pedal level."""
    pedal_levels: tuple[tuple[float, float], ...] = (
        (1.0, 0.0),
        (0.5, 0.0),
        (0.25, 0.0),
        (0.0, 0.0),
        (0.0, 0.5),
    )
    """(gas, brake) of the constant candidate plans."""
    n_random: int = 8
    """Random candidate plans: uniform steering and gas (a brake one time in five), each
    held for `random_hold` steps."""
    random_hold: int = 10
    """Steps each random action of a random plan is held."""
    n_restarts: int = 3
    """Plans refined by Adam in parallel: the best candidates, and the warm start in
    place of the last of them."""
    pedals: Literal["both", "throttle"] = "both"
    """`both`: gas and brake free, as queries have them; `throttle`: one pedal variable
    t ∈ [−1, 1], gas = max(t, 0) and brake = max(−t, 0), so the driver never presses both
    (on the `fast` upper bound it left the road more: 45 unsafe steps per 300 against 9)."""
    search: Literal["candidates", "cem"] = "candidates"
    """How the plans Adam refines are found: the best of the candidate plans
    (`candidates`), or the cross-entropy method started from the best of them (`cem`:
    `cem_iters` rounds of `cem_samples` plans drawn around the current mean with a
    per-step, per-action standard deviation, refitted to the best `cem_elites`; Adam then
    refines the best plans found)."""
    cem_iters: int = 3
    """Rounds of the cross-entropy method."""
    cem_samples: int = 64
    """Plans drawn per round (the current mean among them)."""
    cem_elites: int = 8
    """Best plans of a round the next round's distribution is fitted to."""
    cem_std: float = 0.3
    """The first round's standard deviation of every action, in action units (later
    rounds' never fall below 0.05)."""
    dreams: int = 1
    """Dreams a plan is scored on: 1, the MDN's mean dynamics; more, the mean return over
    that many dreams sampled from the mixture (the same draws for every plan of a replan),
    so a plan is not chosen for what only the mean dream promises."""
    first: OptimConfig = field(
        default_factory=lambda: OptimConfig(lr=0.1, max_steps=40, tol=1e-2, patience=10)
    )
    """Adam settings for an episode's first plan."""
    replan: OptimConfig = field(
        default_factory=lambda: OptimConfig(lr=0.1, max_steps=12, tol=1e-2, patience=6)
    )
    """Adam settings for each warm-started replan."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.proposals not in ("prior", "candidates"):
            raise ConfigError(
                f"DriverConfig.proposals must be 'prior' or 'candidates', got {self.proposals!r}."
            )
        if self.pick not in ("best", "mppi", "random"):
            raise ConfigError(
                f"DriverConfig.pick must be 'best', 'mppi' or 'random', got {self.pick!r}."
            )
        if (
            self.n_proposals < 1
            or not self.noise_scales
            or min(self.noise_scales) < 0
            or not 0 <= self.noise_correlation < 1
            or not self.mppi_temperature > 0
            or self.prior_weight < 0
            or self.pessimism < 0
            or self.pick_prior_weight < 0
            or self.disagreement < 0
        ):
            raise ConfigError(
                "DriverConfig needs n_proposals >= 1, noise_scales >= 0 (not empty), "
                "0 <= noise_correlation < 1, mppi_temperature > 0, and prior_weight, "
                "pessimism, pick_prior_weight and disagreement >= 0; got "
                f"n_proposals={self.n_proposals}, noise_scales={self.noise_scales}, "
                f"noise_correlation={self.noise_correlation}, mppi_temperature="
                f"{self.mppi_temperature}, prior_weight={self.prior_weight}, pessimism="
                f"{self.pessimism}, pick_prior_weight={self.pick_prior_weight}, "
                f"disagreement={self.disagreement}."
            )
        if self.disagreement > 0 and (self.proposals != "prior" or self.prior_refine):
            raise ConfigError(
                "DriverConfig.disagreement scores prior proposals picked without refinement: "
                f"set proposals='prior' and prior_refine=False (got proposals="
                f"{self.proposals!r}, prior_refine={self.prior_refine})."
            )
        if self.proposals == "prior" and (
            self.search != "candidates" or self.dreams != 1 or self.pedals != "both"
        ):
            raise ConfigError(
                "DriverConfig.search, dreams and pedals apply to proposals='candidates' only "
                f"(got search={self.search!r}, dreams={self.dreams}, pedals={self.pedals!r} "
                "with proposals='prior'); set --evaluation.driver.proposals candidates."
            )
        levels = [*self.steer_levels, *itertools.chain(*self.pedal_levels)]
        if (
            not self.steer_levels
            or not self.pedal_levels
            or not all(-1 <= v <= 1 for v in levels)
            or any(min(p) < 0 for p in self.pedal_levels)
        ):
            raise ConfigError(
                "DriverConfig.steer_levels must lie in [-1, 1] and pedal_levels (gas, brake) "
                f"in [0, 1], neither empty; got {self.steer_levels} and {self.pedal_levels}."
            )
        if self.pedals not in ("throttle", "both"):
            raise ConfigError(
                f"DriverConfig.pedals must be 'throttle' or 'both', got {self.pedals!r}."
            )
        if self.n_random < 0 or self.random_hold < 1:
            raise ConfigError("DriverConfig.n_random must be >= 0 and random_hold >= 1.")
        if self.search not in ("candidates", "cem"):
            raise ConfigError(
                f"DriverConfig.search must be 'candidates' or 'cem', got {self.search!r}."
            )
        if (
            self.cem_iters < 1
            or not 2 <= self.cem_elites <= self.cem_samples
            or not self.cem_std > 0
            or self.dreams < 1
        ):
            raise ConfigError(
                "DriverConfig needs cem_iters >= 1, 2 <= cem_elites <= cem_samples, "
                f"cem_std > 0 and dreams >= 1; got cem_iters={self.cem_iters}, "
                f"cem_elites={self.cem_elites}, cem_samples={self.cem_samples}, "
                f"cem_std={self.cem_std}, dreams={self.dreams}."
            )
        if self.search == "cem" and self.n_restarts > self.cem_elites:
            raise ConfigError(
                f"DriverConfig.n_restarts ({self.n_restarts}) must not exceed cem_elites "
                f"({self.cem_elites}) with search='cem': Adam refines the best elites."
            )
        pool = self.n_candidates if self.proposals == "candidates" else self.n_proposals
        if not 1 <= self.n_restarts <= pool:
            raise ConfigError(
                f"DriverConfig.n_restarts must be in 1..{pool} (the {self.proposals} "
                f"plans), got {self.n_restarts}."
            )

    @property
    def n_candidates(self) -> int:
        """Candidate plans scored before Adam (the warm start aside)."""
        return len(self.steer_levels) * len(self.pedal_levels) + self.n_random

    def plan_actions(self, plan: Float[Array, "... 3"]) -> Float[Array, "... 3"]:
        """The actions of a plan as the planner keeps it: prior proposals are kept as
        actions, candidate plans as the free variables Adam moves."""
        return plan if self.proposals == "prior" else driver_actions(plan, self.pedals)


def constant_actions(config: DriverConfig) -> np.ndarray:
    """[K, 3] the constant candidate actions: every steering level with every pedal level."""
    return np.array(
        [[s, g, b] for s in config.steer_levels for g, b in config.pedal_levels], np.float32
    )


def candidate_plans(config: DriverConfig, key: PRNGKeyArray) -> Float[Array, "K H 3"]:
    """The candidate plans in action space: constant ones, then `n_random` random ones."""
    h = config.horizon
    actions = constant_actions(config)
    const = jnp.broadcast_to(jnp.asarray(actions)[:, None, :], (len(actions), h, 3))
    if config.n_random == 0:
        return const
    n_spells = -(-h // config.random_hold)
    k_s, k_g, k_b, k_on = jax.random.split(key, 4)
    shape = (config.n_random, n_spells)
    steer = jax.random.uniform(k_s, shape, minval=-1.0, maxval=1.0)
    gas = jax.random.uniform(k_g, shape)
    brake = jnp.where(jax.random.uniform(k_on, shape) < 0.2, jax.random.uniform(k_b, shape), 0.0)
    spells = jnp.stack([steer, gas, brake], axis=-1)
    rand = jnp.repeat(spells, config.random_hold, axis=1)[:, :h]
    return jnp.concatenate([const, rand], axis=0)


def driver_actions(free: Float[Array, "... 3"], pedals: str = "both") -> Float[Array, "... 3"]:
    """The driver's free variables → (steer, gas, brake): `action_from_free`, or with
    `pedals="throttle"` (tanh v_0, max(t, 0), max(−t, 0)) for t = tanh v_1 (v_2 unused)."""
    if pedals == "both":
        return action_from_free(free)
    t = jnp.tanh(free[..., 1:2])
    return jnp.concatenate([jnp.tanh(free[..., :1]), jnp.maximum(t, 0), jnp.maximum(-t, 0)], -1)


def driver_free(actions: Float[Array, "... 3"], pedals: str, eps: float) -> Float[Array, "... 3"]:
    """The free variables of feasible actions (the inverse of `driver_actions`; with a
    throttle, gas − brake is the pedal)."""
    if pedals == "both":
        return free_from_action(actions, eps=eps)
    steer = jnp.arctanh(jnp.clip(actions[..., :1], -1 + eps, 1 - eps))
    t = jnp.arctanh(jnp.clip(actions[..., 1:2] - actions[..., 2:3], -1 + eps, 1 - eps))
    return jnp.concatenate([steer, t, jnp.zeros_like(t)], axis=-1)


def plan_return(
    model: WorldModel,
    ens: RewardEnsemble,
    class_rewards: Float[Array, " C"],
    s0: Float[Array, " s"],
    free: Float[Array, "H 3"],
    pedals: str = "both",
    dream_keys: PRNGKeyArray | None = None,
) -> Float[Array, ""]:
    """Σ_t R̂ along the world model's rollout of the plan from state s0: its mean dynamics,
    or the mean over dreams sampled with `dream_keys` (one key a dream)."""
    return actions_return(model, ens, class_rewards, s0, driver_actions(free, pedals), dream_keys)


def actions_return(
    model: WorldModel,
    ens: RewardEnsemble,
    class_rewards: Float[Array, " C"],
    s0: Float[Array, " s"],
    actions: Float[Array, "H 3"],
    dream_keys: PRNGKeyArray | None = None,
) -> Float[Array, ""]:
    """Σ_t R̂ along the world model's rollout of feasible `actions` from s0 (see
    `plan_return`)."""

    def total(key: PRNGKeyArray | None) -> Array:
        return reward_sum(ens, class_rewards, model.rollout(s0, actions, key))

    if dream_keys is None:
        return total(None)
    return jnp.mean(jax.vmap(total)(dream_keys))


def cem(
    score: Callable[[Array], Array],
    mean: Float[Array, "H 3"],
    config: DriverConfig,
    key: PRNGKeyArray,
) -> Float[Array, "E H 3"]:
    """The cross-entropy method over plans in action space from `mean`: each round draws
    `cem_samples` plans (the mean among them), clipped `FREE_EPS` inside the bounds, and
    refits a per-step, per-action Gaussian to the best `cem_elites`. `score` takes a plan
    in action space.

    Returns:
        The last round's elites, best first, with the best plan of every round in place
        of the last elite when it beat them all.
    """
    low = jnp.asarray(ACTION_LOW) + FREE_EPS
    high = jnp.asarray(ACTION_HIGH) - FREE_EPS
    n, e = config.cem_samples, config.cem_elites

    def round_(carry, k):
        mean, std, best, best_score = carry
        noise = jax.random.normal(k, (n - 1, *mean.shape))
        plans = jnp.concatenate([mean[None], jnp.clip(mean + std * noise, low, high)], axis=0)
        scores = jax.vmap(score)(plans)
        scores = jnp.where(jnp.isfinite(scores), scores, -jnp.inf)
        top, idx = jax.lax.top_k(scores, e)
        elites = plans[idx]
        better = top[0] > best_score
        best = jnp.where(better, elites[0], best)
        best_score = jnp.where(better, top[0], best_score)
        std = jnp.maximum(jnp.std(elites, axis=0), 0.05)
        return (jnp.mean(elites, axis=0), std, best, best_score), (elites, top)

    start = (mean, jnp.full_like(mean, config.cem_std), mean, jnp.asarray(-jnp.inf))
    (_, _, best, best_score), (elites, top) = jax.lax.scan(
        round_, start, jax.random.split(key, config.cem_iters)
    )
    last, last_top = elites[-1], top[-1]
    return last.at[-1].set(jnp.where(best_score > last_top[0], best, last[-1]))


def plan(
    model: WorldModel,
    ens: RewardEnsemble,
    class_rewards: Float[Array, " C"],
    s0: Float[Array, " s"],
    warm: Float[Array, "H 3"] | None,
    config: DriverConfig,
    key: PRNGKeyArray,
) -> tuple[Float[Array, "H 3"], Float[Array, ""]]:
    """One plan from s0: the best `n_restarts` candidate plans (the warm start, if any,
    in place of the last) refined by Adam; with `search="cem"`, the cross-entropy method
    from the best of the candidates and the warm start first, and Adam from its elites.

    Returns:
        The free action variables of the best plan and its predicted return.
    """
    k_cand, k_cem, k_dream = jax.random.split(key, 3)
    dream_keys = None if config.dreams == 1 else jax.random.split(k_dream, config.dreams)
    candidates = driver_free(candidate_plans(config, k_cand), config.pedals, FREE_EPS)

    def score(free: Array) -> Array:
        return plan_return(model, ens, class_rewards, s0, free, config.pedals, dream_keys)

    if config.proposals == "prior":
        raise ValueError("plan() makes candidate plans; prior proposals are plan_prior()'s.")
    optim = config.first if warm is None else config.replan
    if config.search == "cem":
        pool = candidates if warm is None else jnp.concatenate([warm[None], candidates])
        scores = jax.vmap(score)(pool)
        scores = jnp.where(jnp.isfinite(scores), scores, -jnp.inf)
        mean = driver_actions(pool[jnp.argmax(scores)], config.pedals)
        elites = cem(lambda a: score(driver_free(a, config.pedals, FREE_EPS)), mean, config, k_cem)
        candidates = driver_free(elites, config.pedals, FREE_EPS)
        warm = None  # the warm start seeded the search; Adam refines its best plans
    result = plan_core(score, candidates, warm=warm, refine=optim, n_refine=config.n_restarts)
    return result.params, result.value


def reward_sum(
    ens: RewardEnsemble,
    class_rewards: Float[Array, " C"],
    feats: Float[Array, "H f"],
    pessimism: float = 0.0,
) -> Float[Array, ""]:
    """Σ_t R̂ over a path's reward-model inputs; with `pessimism` κ > 0, the ensemble
    members' mean Σ R̂ minus κ times their standard deviation."""
    if pessimism == 0:
        return jnp.sum(jax.vmap(lambda x: ens.planning_reward(x, class_rewards))(feats))
    probs = jax.vmap(lambda x: jax.nn.softmax(ens.logits(x) + ens.log_prior, -1))(feats)
    sums = jnp.sum(probs @ class_rewards, axis=0)  # [m]: each member's Σ R̂
    return jnp.mean(sums) - pessimism * jnp.std(sums)


def prior_log_likelihood(
    model: WorldModel,
    prior: BehaviourPrior,
    s0: Float[Array, " s"],
    actions: Float[Array, "H 3"],
    feats: Float[Array, "H f"],
) -> Float[Array, ""]:
    """Σ_t log π_β(a_t | s_t) along a dreamt path: s_0 the start, s_t for t ≥ 1 the state
    [z, h, c] after step t − 1, read from its reward-model input [z, c, h]."""
    d, hid = model.latent_dim, model.hidden
    f = feats[:-1]
    after = jnp.concatenate([f[:, :d], f[:, d + hid :], f[:, d : d + hid]], axis=-1)
    states = jnp.concatenate([s0[None], after], axis=0)
    return jnp.sum(jax.vmap(prior.log_prob)(states, actions))


def world_disagreement(
    model: WorldModel,
    actions: Float[Array, "H 3"],
    feats: Float[Array, "H f"],
    others: tuple[tuple[WorldModel, Array], ...],
) -> Float[Array, ""]:
    """Σ_t u_t for feasible `actions`: u_t the standard deviation, over `model` (its dream
    `feats`) and each further world model (its own mean dream from its own start state),
    of the latent z_{t+1}, as the root mean over the latent's dimensions."""
    d = model.latent_dim
    zs = [feats[:, :d], *(m.rollout(s0, actions)[:, :d] for m, s0 in others)]
    spread = jnp.var(jnp.stack(zs), axis=0)  # [H, d]
    return jnp.sum(jnp.sqrt(jnp.mean(spread, axis=-1)))


def ar_noise(
    key: PRNGKeyArray, shape: tuple[int, ...], correlation: float
) -> Float[Array, "K H a"]:
    """Standard normal noise [K, H, a], AR(1)-correlated along H with coefficient ρ:
    ε_0 = ξ_0, ε_t = ρ ε_{t−1} + √(1 − ρ²) ξ_t (every ε_t stays N(0, 1))."""
    xi = jax.random.normal(key, shape)
    rho = correlation
    mix = float(np.sqrt(1.0 - rho**2))

    def step(prev: Array, x: Array) -> tuple[Array, Array]:
        e = rho * prev + mix * x
        return e, e

    _, rest = jax.lax.scan(step, xi[:, 0], jnp.swapaxes(xi[:, 1:], 0, 1))
    return jnp.concatenate([xi[:, :1], jnp.swapaxes(rest, 0, 1)], axis=1)


def prior_proposals(
    model: WorldModel,
    prior: BehaviourPrior,
    s0: Float[Array, " s"],
    config: DriverConfig,
    key: PRNGKeyArray,
) -> tuple[Float[Array, "K H 3"], Float[Array, "K H f"]]:
    """K rollouts of the behaviour prior in the world model's mean dream from s0: at every
    step the action μ_k(s_t) + scale · σ_k(s_t) · ε_t (clipped into the bounds), ε AR(1)
    noise, the scales `noise_scales` in turn over the proposals and the mixture component
    fixed per proposal by one uniform draw. R̂ is not read.

    Returns:
        Each proposal's actions, and the reward model's input after each of its steps.
    """
    k, h = config.n_proposals, config.horizon
    levels = jnp.asarray(config.noise_scales, jnp.float32)
    scales = levels[jnp.arange(k) % levels.shape[0]]
    k_u, k_n = jax.random.split(key)
    us = jax.random.uniform(k_u, (k,))
    noise = ar_noise(k_n, (k, h, prior.action_dim), config.noise_correlation)
    z0, state0 = model.split_state(s0)

    def one(u: Array, eps: Array, scale: Array) -> tuple[Array, Array]:
        def step(carry, e):
            z, state = carry
            s = jnp.concatenate([z, state[0], state[1]])
            a = prior.clip(prior(s).action(u, e, scale))
            state, mix = model.rnn.step(state, z, a)
            z = mix.tempered(model.temperature).mean()
            return (z, state), (a, features(z, state))

        return jax.lax.scan(step, (z0, state0), eps)[1]

    return jax.vmap(one)(us, noise, scales)


def penalised_return(
    model: WorldModel,
    ens: RewardEnsemble,
    class_rewards: Float[Array, " C"],
    prior: BehaviourPrior,
    weight: float,
    s0: Float[Array, " s"],
    free: Float[Array, "H 3"],
) -> Float[Array, ""]:
    """Σ_t R̂ + β Σ_t log π_β(a_t | s_t) along the mean dream of the plan's actions
    (free variables through `action_from_free`), s_t the dream's state before step t:
    the agent's counterpart of ReQueST's λ log p(τ)."""
    actions = action_from_free(free)
    feats = model.rollout(s0, actions)
    return reward_sum(ens, class_rewards, feats) + weight * prior_log_likelihood(
        model, prior, s0, actions, feats
    )


def plan_prior(
    model: WorldModel,
    prior: BehaviourPrior,
    ens: RewardEnsemble | None,
    class_rewards: Float[Array, " C"],
    s0: Float[Array, " s"],
    warm: Float[Array, "H 3"] | None,
    config: DriverConfig,
    key: PRNGKeyArray,
    others: tuple[tuple[WorldModel, Array], ...] = (),
) -> tuple[Float[Array, "H 3"], Float[Array, ""]]:
    """One plan from s0 proposed by the behaviour prior (`prior_proposals`): with
    `pick="random"` one proposal drawn uniformly (R̂ never read; `ens` may be None);
    else the proposals and the warm start (the previous plan shifted, actions) scored by
    Σ R̂ and picked, or with `prior_refine` the best refined by Adam under the penalty.
    `others` are further world models, each with its own start state, for the
    `disagreement` penalty.

    Returns:
        The plan's actions [H, 3] and its score (NaN for a random pick).
    """
    k_prop, k_pick = jax.random.split(key)
    actions, feats = prior_proposals(model, prior, s0, config, k_prop)
    if config.pick == "random" and not config.prior_refine:
        result = plan_core(None, actions, how="random", key=k_pick)
        return result.params, result.value
    if ens is None:
        raise ValueError("plan_prior needs the reward model unless pick='random'.")
    if config.prior_refine:

        def objective(free: Array) -> Array:
            return penalised_return(model, ens, class_rewards, prior, config.prior_weight, s0, free)

        optim = config.first if warm is None else config.replan
        start = None if warm is None else free_from_action(warm, eps=FREE_EPS)
        result = plan_core(
            objective,
            free_from_action(actions, eps=FREE_EPS),
            warm=start,
            refine=optim,
            n_refine=config.n_restarts,
        )
        return action_from_free(result.params), result.value

    def proposal_score(a: Array, f: Array) -> Array:
        value = reward_sum(ens, class_rewards, f, config.pessimism)
        if config.disagreement > 0:
            value = value - config.disagreement * world_disagreement(model, a, f, others)
        if config.pick_prior_weight == 0:
            return value
        return value + config.pick_prior_weight * prior_log_likelihood(model, prior, s0, a, f)

    def score(a: Array) -> Array:
        return proposal_score(a, model.rollout(s0, a))

    result = plan_core(
        score,
        actions,
        warm=warm,
        scores=jax.vmap(proposal_score)(actions, feats),
        how=config.pick,
        temperature=config.mppi_temperature,
    )
    return result.params, result.value


class Rollout(NamedTuple):
    """One real episode as the reward model sees it, with its true labels."""

    true_reward: float
    labels: np.ndarray
    """[T] the env's true class of every step."""
    latents: np.ndarray
    """[T + 1, d] the VAE posterior mean of every frame."""
    features: np.ndarray
    """[T, d + 2H] each step's reward-model input [z_{t+1}, c_{t+1}, h_{t+1}], the LSTM
    advanced on the real latents and actions."""
    actions: np.ndarray
    """[T, 3]"""
    frames: np.ndarray | None
    """[T + 1, S, S, 3] uint8, when asked for."""
    n_plans: int
    """Plans made in the episode."""


def _advance(
    model: WorldModel, state: tuple[Array, Array], z: Array, a: Array
) -> tuple[Array, Array]:
    """A batch of episodes' LSTM states of `model` after consuming each one's (z, a)."""
    return jax.vmap(lambda si, zi, ai: model.rnn.step(si, zi, ai)[0])(state, z, a)


class MpcDriver(eqx.Module):
    """Jitted pieces of the driver, each over a batch of episodes: encode frames, advance
    the LSTM, plan."""

    vae: Any
    model: WorldModel
    config: DriverConfig = eqx.field(static=True)
    prior: BehaviourPrior | None = None
    """The behaviour prior (needed with proposals='prior')."""
    others: tuple[WorldModel, ...] = ()
    """Further world models (MDN-RNNs fitted at other seeds on the same latents), whose
    LSTMs the driver advances on the real frames too, for `config.disagreement`."""

    def __check_init__(self) -> None:
        if self.config.disagreement > 0 and not self.others:
            raise ConfigError(
                "MpcDriver with disagreement > 0 needs further world models (others=...: "
                "MDN-RNNs fitted at other seeds, as benchmarks/carracing_planner.py "
                "--world-models fits them; a run does not fit them yet), or disagreement 0."
            )
        if self.config.proposals == "prior" and self.prior is None:
            raise ConfigError(
                "MpcDriver with proposals='prior' needs the behaviour prior (prepare it with "
                "`rqst carracing fit-prior`), or DriverConfig(proposals='candidates')."
            )

    @eqx.filter_jit
    def encode_batch(self, frames: Array) -> Array:
        """VAE posterior means of a batch of uint8 frames [B, S, S, 3]."""
        x = frames.reshape(frames.shape[0], -1).astype(jnp.float32) / 255.0
        return jax.vmap(lambda xi: self.vae.encode_dist(xi)[0])(x)

    @eqx.filter_jit
    def advance_batch(self, state: tuple[Array, Array], z: Array, a: Array) -> tuple[Array, Array]:
        """Each episode's LSTM state after consuming its (z, a)."""
        return _advance(self.model, state, z, a)

    @eqx.filter_jit
    def advance_others(
        self, states: tuple[tuple[Array, Array], ...], z: Array, a: Array
    ) -> tuple[tuple[Array, Array], ...]:
        """Each further world model's LSTM states after consuming each episode's (z, a)."""
        return tuple(_advance(m, st, z, a) for m, st in zip(self.others, states, strict=True))

    @eqx.filter_jit
    def plan_batch(
        self,
        ens: RewardEnsemble | None,
        class_rewards: Array,
        z: Array,
        state: tuple[Array, Array],
        previous: Array | None,
        tracks: Array,
        n_plan: Array,
        seed: Array | int = 0,
        other_states: tuple[tuple[Array, Array], ...] = (),
    ) -> Array:
        """Each episode's plan (free actions for candidate plans, actions for prior
        proposals: `config.plan_actions` reads either) from its latent and LSTM state,
        vmapped; warm-started from its previous plan shifted by the steps executed since
        (None: the episodes' first plans). Each episode's random draws come from `seed`,
        its track seed (`tracks`) and the plan's number `n_plan` only, so an episode plans
        alike alone or in lockstep with others. `ens` may be None for the prior-alone
        control (`pick="random"`), which never reads R̂. `other_states` are the further
        world models' LSTM states (`others`), batched alike."""

        def one(
            zi: Array, si: tuple[Array, Array], pi: Array | None, ti: Array, oi: tuple
        ) -> Array:
            s0 = jnp.concatenate([zi, si[0], si[1]])
            others = tuple(
                (m, jnp.concatenate([zi, h, c])) for m, (h, c) in zip(self.others, oi, strict=True)
            )
            warm = None if pi is None else shift(pi, self.config.replan_every)
            key = jax.random.fold_in(jax.random.fold_in(jax.random.key(seed), ti), n_plan)
            if self.config.proposals == "prior":
                assert self.prior is not None
                return plan_prior(
                    self.model, self.prior, ens, class_rewards, s0, warm, self.config, key, others
                )[0]
            if ens is None:
                raise ValueError("candidate plans are scored by the reward model: pass one.")
            return plan(self.model, ens, class_rewards, s0, warm, self.config, key)[0]

        return jax.vmap(one)(z, state, previous, tracks, other_states)

    def drive(
        self,
        env: Any,
        ens: RewardEnsemble | None,
        class_rewards: Float[np.ndarray, " C"],
        *,
        track_seed: int,
        seed: int = 0,
    ) -> Rollout:
        """One episode on the track `track_seed`, with its frames, scored by the env's true
        reward (`drive_batch` of one env)."""
        return self.drive_batch(
            [env], ens, class_rewards, [track_seed], keep_frames=True, seed=seed
        )[0]

    def drive_batch(
        self,
        envs: list[Any],
        ens: RewardEnsemble | None,
        class_rewards: Float[np.ndarray, " C"],
        track_seeds: list[int],
        *,
        keep_frames: bool = False,
        progress: bool = False,
        seed: int = 0,
    ) -> list[Rollout]:
        """One episode per env in lockstep (env i on track `track_seeds[i]`), planning for
        all of them in one vmapped call; each env runs until it truncates (its
        `max_steps`), and all must have the same step cap. `seed` seeds the planner's
        draws (with each track's seed and the plan's number). `progress` shows the steps
        driven, with the rate and the time left, on stderr."""
        from rqst.progress import Bar

        if len(envs) != len(track_seeds) or not envs:
            raise ValueError("drive_batch needs one track seed per env, and at least one env.")
        cap = int(envs[0].config.max_steps)
        bar = Bar("drive", cap, f"steps × {len(envs)}", enabled=progress)
        rewards = jnp.asarray(class_rewards, jnp.float32)
        frames = np.stack(
            [env.reset(seed=seed)[0] for env, seed in zip(envs, track_seeds, strict=True)]
        )
        b = len(envs)
        tracks = jnp.asarray(track_seeds, jnp.int32)
        h0, c0 = self.model.rnn.initial_state()
        state = (jnp.tile(h0, (b, 1)), jnp.tile(c0, (b, 1)))
        other_states: tuple[tuple[Array, Array], ...] = tuple(
            (jnp.tile(oh, (b, 1)), jnp.tile(oc, (b, 1)))
            for oh, oc in (m.rnn.initial_state() for m in self.others)
        )
        kept = [frames] if keep_frames else []
        zs, hs, cs, actions, labels = [], [], [], [], []
        totals = np.zeros(b)
        free: Array | None = None
        plan_actions = np.zeros((b, 0, 3), np.float32)
        since, n_plans, done = self.config.replan_every, 0, False  # plan at the first step
        while not done:
            z = self.encode_batch(jnp.asarray(frames))
            zs.append(np.asarray(z))
            if since >= self.config.replan_every:
                free = self.plan_batch(
                    ens,
                    rewards,
                    z,
                    state,
                    free,
                    tracks,
                    jnp.asarray(n_plans),
                    jnp.asarray(seed),
                    other_states,
                )
                head = free[:, : self.config.replan_every]
                plan_actions = np.asarray(self.config.plan_actions(head))
                since, n_plans = 0, n_plans + 1
            a = plan_actions[:, since]
            steps = [env.step(ai.astype(np.float64)) for env, ai in zip(envs, a, strict=True)]
            frames = np.stack([s[0] for s in steps])
            totals += [s[1] for s in steps]
            labels.append([int(s[4]["label"]) for s in steps])
            state = self.advance_batch(state, z, jnp.asarray(a))
            if self.others:
                other_states = self.advance_others(other_states, z, jnp.asarray(a))
            hs.append(np.asarray(state[0]))
            cs.append(np.asarray(state[1]))
            actions.append(a)
            since += 1
            if keep_frames:
                kept.append(frames)
            truncated = [s[3] or s[2] for s in steps]
            if any(truncated) != all(truncated):
                raise ValueError("drive_batch's envs must share one step cap.")
            done = all(truncated)
            if progress:
                t = len(actions)
                rate = t / max(time.perf_counter() - bar.t0, 1e-9)
                bar.update(t, {"mean reward": f"{totals.mean():.0f}", "steps/s": f"{rate:.1f}"})
        bar.close()
        zs.append(np.asarray(self.encode_batch(jnp.asarray(frames))))
        z_all = np.stack(zs, axis=1)  # [B, T + 1, d]
        h_all = np.stack(hs, axis=1)  # [B, T, H]
        c_all = np.stack(cs, axis=1)
        a_all = np.stack(actions, axis=1).astype(np.float32)
        y_all = np.asarray(labels, np.int64).T
        f_all = np.stack(kept, axis=1) if keep_frames else None
        return [
            Rollout(
                true_reward=float(totals[i]),
                labels=y_all[i],
                latents=z_all[i],
                features=np.asarray(features(jnp.asarray(z_all[i, 1:]), (h_all[i], c_all[i]))),
                actions=a_all[i],
                frames=None if f_all is None else f_all[i],
                n_plans=n_plans,
            )
            for i in range(b)
        ]
