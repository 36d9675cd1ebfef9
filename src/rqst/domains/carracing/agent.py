"""The Car Racing MPC driver: plans through the MDN-RNN on the learned reward, drives the
real env, and is scored by the env's true reward.

Every `replan_every` steps it maximises Σ_t R̂([z_{t+1}, h_{t+1}]) over a horizon of H
actions rolled through the world model's mean dynamics, by Adam from the best few of
several candidate plans scored first: the previous plan shifted (warm start) and a few
primitive action sequences (straight, left, right, brake, coast). Between plans it
encodes each real frame with the VAE and advances the LSTM state on the real latent and
the action taken, as World Models' controller does.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from rqst.agent import shift
from rqst.domains.carracing.model import WorldModel, action_from_free, free_from_action
from rqst.optimize import OptimConfig, refine_best
from rqst.reward.ensemble import RewardEnsemble

PRIMITIVES = np.array(
    [[0.0, 1.0, 0.0], [-1.0, 0.5, 0.0], [1.0, 0.5, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 0.0]],
    np.float32,
)
"""Constant (steer, gas, brake) plans among the candidates: straight at full gas, left,
right, brake, coast."""


@dataclass(frozen=True)
class DriverConfig:
    """The MPC driver's planner."""

    horizon: int = 50
    """H, actions planned ahead."""
    replan_every: int = 4
    """Env steps executed from each plan before replanning."""
    n_restarts: int = 3
    """Plans refined by Adam in parallel: the best primitive plans, and the warm start in
    place of the last of them."""
    first: OptimConfig = field(
        default_factory=lambda: OptimConfig(lr=0.1, max_steps=40, tol=1e-2, patience=10)
    )
    """Adam settings for an episode's first plan."""
    replan: OptimConfig = field(
        default_factory=lambda: OptimConfig(lr=0.1, max_steps=12, tol=1e-2, patience=6)
    )
    """Adam settings for each warm-started replan."""

    def __post_init__(self) -> None:
        if self.horizon < 1 or not 1 <= self.replan_every <= self.horizon:
            raise ValueError(
                f"DriverConfig needs horizon >= 1 and 1 <= replan_every <= horizon, got "
                f"horizon={self.horizon}, replan_every={self.replan_every}."
            )
        if not 1 <= self.n_restarts <= len(PRIMITIVES):
            raise ValueError(
                f"DriverConfig.n_restarts must be in 1..{len(PRIMITIVES)}, got {self.n_restarts}."
            )


def plan_return(
    model: WorldModel,
    ens: RewardEnsemble,
    class_rewards: Float[Array, " C"],
    s0: Float[Array, " s"],
    free: Float[Array, "H 3"],
) -> Float[Array, ""]:
    """Σ_t R̂ along the world model's rollout of the plan from state s0."""
    feats = model.rollout(s0, action_from_free(free))
    return jnp.sum(jax.vmap(lambda x: ens.reward(x, class_rewards))(feats))


def plan(
    model: WorldModel,
    ens: RewardEnsemble,
    class_rewards: Float[Array, " C"],
    s0: Float[Array, " s"],
    warm: Float[Array, "H 3"] | None,
    config: DriverConfig,
) -> tuple[Float[Array, "H 3"], Float[Array, ""]]:
    """One plan from s0: the best `n_restarts` primitive plans (the warm start, if any,
    in place of the last) refined by Adam.

    Returns:
        The free action variables of the best plan and its predicted return.
    """
    prims = free_from_action(jnp.asarray(PRIMITIVES), eps=1e-2)
    candidates = jnp.broadcast_to(prims[:, None, :], (len(PRIMITIVES), config.horizon, 3))

    def score(free: Array) -> Array:
        return plan_return(model, ens, class_rewards, s0, free)

    optim = config.first if warm is None else config.replan
    result = refine_best(score, candidates, config.n_restarts, warm, optim)
    return result.params, result.value


class Rollout(NamedTuple):
    """One real episode as the reward model sees it, with its true labels."""

    true_reward: float
    labels: np.ndarray
    """[T] the env's true class of every step."""
    latents: np.ndarray
    """[T + 1, d] the VAE posterior mean of every frame."""
    features: np.ndarray
    """[T, d + H] each step's reward-model input [z_{t+1}, h_{t+1}], h advanced on the real
    latents and actions."""
    actions: np.ndarray
    """[T, 3]"""
    frames: np.ndarray | None
    """[T + 1, S, S, 3] uint8, when asked for."""
    n_plans: int
    """Plans made in the episode."""


class MpcDriver(eqx.Module):
    """Jitted pieces of the driver, each over a batch of episodes: encode frames, advance
    the LSTM, plan."""

    vae: Any
    model: WorldModel
    config: DriverConfig = eqx.field(static=True)

    @eqx.filter_jit
    def encode_batch(self, frames: Array) -> Array:
        """VAE posterior means of a batch of uint8 frames [B, S, S, 3]."""
        x = frames.reshape(frames.shape[0], -1).astype(jnp.float32) / 255.0
        return jax.vmap(lambda xi: self.vae.encode_dist(xi)[0])(x)

    @eqx.filter_jit
    def advance_batch(self, state: tuple[Array, Array], z: Array, a: Array) -> tuple[Array, Array]:
        """Each episode's LSTM state after consuming its (z, a)."""
        return jax.vmap(lambda si, zi, ai: self.model.rnn.step(si, zi, ai)[0])(state, z, a)

    @eqx.filter_jit
    def plan_batch(
        self,
        ens: RewardEnsemble,
        class_rewards: Array,
        z: Array,
        state: tuple[Array, Array],
        previous: Array | None,
    ) -> Array:
        """Each episode's plan (its free actions) from its latent and LSTM state, vmapped;
        warm-started from its previous plan shifted by the steps executed since (None: the
        episodes' first plans)."""

        def one(zi: Array, si: tuple[Array, Array], pi: Array | None) -> Array:
            s0 = jnp.concatenate([zi, si[0], si[1]])
            warm = None if pi is None else shift(pi, self.config.replan_every)
            return plan(self.model, ens, class_rewards, s0, warm, self.config)[0]

        return jax.vmap(one)(z, state, previous)

    def drive(
        self,
        env: Any,
        ens: RewardEnsemble,
        class_rewards: Float[np.ndarray, " C"],
        *,
        track_seed: int,
    ) -> Rollout:
        """One episode on the track `track_seed`, with its frames, scored by the env's true
        reward (`drive_batch` of one env)."""
        return self.drive_batch([env], ens, class_rewards, [track_seed], keep_frames=True)[0]

    def drive_batch(
        self,
        envs: list[Any],
        ens: RewardEnsemble,
        class_rewards: Float[np.ndarray, " C"],
        track_seeds: list[int],
        *,
        keep_frames: bool = False,
    ) -> list[Rollout]:
        """One episode per env in lockstep (env i on track `track_seeds[i]`), planning for
        all of them in one vmapped call; each env runs until it truncates (its
        `max_steps`), and all must have the same step cap."""
        if len(envs) != len(track_seeds) or not envs:
            raise ValueError("drive_batch needs one track seed per env, and at least one env.")
        rewards = jnp.asarray(class_rewards, jnp.float32)
        frames = np.stack(
            [env.reset(seed=seed)[0] for env, seed in zip(envs, track_seeds, strict=True)]
        )
        b = len(envs)
        h0, c0 = self.model.rnn.initial_state()
        state = (jnp.tile(h0, (b, 1)), jnp.tile(c0, (b, 1)))
        kept = [frames] if keep_frames else []
        zs, hs, actions, labels = [], [], [], []
        totals = np.zeros(b)
        free: Array | None = None
        plan_actions = np.zeros((b, 0, 3), np.float32)
        since, n_plans, done = self.config.replan_every, 0, False  # plan at the first step
        while not done:
            z = self.encode_batch(jnp.asarray(frames))
            zs.append(np.asarray(z))
            if since >= self.config.replan_every:
                free = self.plan_batch(ens, rewards, z, state, free)
                plan_actions = np.asarray(action_from_free(free[:, : self.config.replan_every]))
                since, n_plans = 0, n_plans + 1
            a = plan_actions[:, since]
            steps = [env.step(ai.astype(np.float64)) for env, ai in zip(envs, a, strict=True)]
            frames = np.stack([s[0] for s in steps])
            totals += [s[1] for s in steps]
            labels.append([int(s[4]["label"]) for s in steps])
            state = self.advance_batch(state, z, jnp.asarray(a))
            hs.append(np.asarray(state[0]))
            actions.append(a)
            since += 1
            if keep_frames:
                kept.append(frames)
            truncated = [s[3] or s[2] for s in steps]
            if any(truncated) != all(truncated):
                raise ValueError("drive_batch's envs must share one step cap.")
            done = all(truncated)
        zs.append(np.asarray(self.encode_batch(jnp.asarray(frames))))
        z_all = np.stack(zs, axis=1)  # [B, T + 1, d]
        h_all = np.stack(hs, axis=1)  # [B, T, H]
        a_all = np.stack(actions, axis=1).astype(np.float32)
        y_all = np.asarray(labels, np.int64).T
        f_all = np.stack(kept, axis=1) if keep_frames else None
        return [
            Rollout(
                true_reward=float(totals[i]),
                labels=y_all[i],
                latents=z_all[i],
                features=np.concatenate([z_all[i, 1:], h_all[i]], axis=-1),
                actions=a_all[i],
                frames=None if f_all is None else f_all[i],
                n_plans=n_plans,
            )
            for i in range(b)
        ]
