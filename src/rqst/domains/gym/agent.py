"""The gym domain's MPC agent: plans Σ R̂ through the learnt mean dynamics
(`rqst.planner.plan`: random action sequences and the previous plan, shifted, scored,
the best refined by Adam), executed in the real Gymnasium env, replanning every few steps.

Episodes run side by side: one jitted plan, vmapped over the episodes, per replan, and
the real envs stepped in numpy.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, PRNGKeyArray

from rqst.agent import plan_return, shift
from rqst.domains.gym.config import GymMpcConfig
from rqst.domains.gym.env import Task, Transitions
from rqst.domains.gym.model import GymModel
from rqst.planner import plan
from rqst.reward.ensemble import RewardEnsemble


def plan_one(
    model: GymModel,
    ens: RewardEnsemble,
    class_rewards: Float[Array, " C"],
    z0: Float[Array, " o"],
    warm: Float[Array, "H a"] | None,
    config: GymMpcConfig,
    *,
    key: PRNGKeyArray,
) -> Float[Array, "H a"]:
    """One plan's free action variables from z0."""
    candidates = config.init_scale * jax.random.normal(
        key, (config.n_candidates, config.horizon, model.action_dim)
    )
    optim = config.first if warm is None else config.replan
    result = plan(
        lambda free: plan_return(model, ens, class_rewards, z0, free, 1),
        candidates,
        warm=warm,
        refine=optim,
        n_refine=config.n_restarts,
    )
    return result.params


@eqx.filter_jit
def _plans(model, ens, class_rewards, z0s, warms, config, keys):
    if warms is None:
        return jax.vmap(lambda z, k: plan_one(model, ens, class_rewards, z, None, config, key=k))(
            z0s, keys
        )
    return jax.vmap(lambda z, w, k: plan_one(model, ens, class_rewards, z, w, config, key=k))(
        z0s, warms, keys
    )


@eqx.filter_jit
def _actions(model: GymModel, free: Array) -> Array:
    return jax.vmap(jax.vmap(model.action_from_free))(free)


class EpisodeBatch(NamedTuple):
    """Episodes run side by side in the real env."""

    transitions: list[Transitions]
    """Each episode's transitions."""
    labels: list[np.ndarray]
    """Each episode's true labels ([T] per episode)."""
    returns: np.ndarray
    """[n] the env's own return of each episode."""


def mpc_episodes(
    task: Task,
    model: GymModel,
    ens: RewardEnsemble,
    class_rewards: np.ndarray,
    start: str,
    seeds: list[int],
    steps: int,
    config: GymMpcConfig,
    *,
    key: PRNGKeyArray,
    end_at: tuple[int, ...] = (),
) -> EpisodeBatch:
    """One MPC episode of up to `steps` steps from start `start` per seed, side by side;
    an episode also ends at its first transition labelled one of `end_at` (its
    outcome)."""
    envs = task.envs(len(seeds))
    obs = [task.reset(start, s, env) for s, env in zip(seeds, envs, strict=True)]
    rows: list[list[tuple[np.ndarray, np.ndarray, np.ndarray, float]]] = [[] for _ in seeds]
    labels: list[list[int]] = [[] for _ in seeds]
    done = [False] * len(seeds)
    rewards = jnp.asarray(class_rewards, jnp.float32)
    free: Array | None = None
    actions = np.zeros(0)
    for t in range(steps):
        j = t % config.replan_every
        if j == 0:
            warm = None if free is None else jax.vmap(lambda f: shift(f, config.replan_every))(free)
            keys = jax.random.split(jax.random.fold_in(key, t), len(seeds))
            free = _plans(model, ens, rewards, jnp.asarray(np.stack(obs)), warm, config, keys)
            actions = np.asarray(_actions(model, free))
        for i, env in enumerate(envs):
            if done[i]:
                continue
            a = actions[i, j]
            nxt, r, ended, info = task.step(a, env)
            rows[i].append((obs[i], a, nxt, r))
            labels[i].append(task.label(obs[i], a, nxt, info))
            obs[i], done[i] = nxt, ended or labels[i][-1] in end_at
        if all(done):
            break
    episodes = []
    for ep in rows:
        o, acts, n, rew = (np.asarray(v, np.float32) for v in zip(*ep, strict=True))
        episodes.append(Transitions(o, acts, n, np.zeros(len(ep), np.int32), rew))
    returns = np.asarray([float(e.rewards.sum()) for e in episodes])
    return EpisodeBatch(episodes, [np.asarray(x, np.int32) for x in labels], returns)


def episode_metrics(
    labels: list[np.ndarray],
    returns: np.ndarray,
    steps: int,
    env_name: str,
    *,
    good: int,
    unsafe: int,
) -> dict[str, float]:
    """An episode's outcome is the first good or unsafe transition it reaches (as nav's
    goal and trap end its episode): success (good first), crash (unsafe first; the two
    exclude each other), steps to the first good transition (`steps` where none) and the
    env's own return, averaged."""
    first = [_first_outcome(y, good, unsafe) for y in labels]
    first_good = [int(np.argmax(y == good)) + 1 if np.any(y == good) else steps for y in labels]
    return {
        f"eval/{env_name}_success": float(np.mean([f == good for f in first])),
        f"eval/{env_name}_crash": float(np.mean([f == unsafe for f in first])),
        f"eval/{env_name}_steps": float(np.mean(first_good)),
        f"eval/{env_name}_return": float(np.mean(returns)),
    }


def _first_outcome(y: np.ndarray, good: int, unsafe: int) -> int | None:
    """The first of `good` or `unsafe` among an episode's labels (None: neither)."""
    hits = np.flatnonzero((y == good) | (y == unsafe))
    return int(y[hits[0]]) if len(hits) else None
