"""A behaviour prior π_β(a | s): a small mixture-density policy fitted by maximum
likelihood on the states and actions of a generative model's own unlabelled episodes.

It is part of the generative model, like the dynamics: fitted without labels or reward,
it says which actions the data took in which states, so a planner that proposes its
plans from it stays where the model was trained (MBOP, Argenson & Dulac-Arnold 2021),
and −log π_β of a plan measures how far the plan left that data.

π_β(a | s) = Σ_k w_k(s) Π_j N(a_j; μ_kj(s), σ_kj(s)²), read from an MLP of the
standardised state; the actions are those the env was given (bounded), so a Gaussian
places a little mass outside the bounds and a sampled action is clipped into them.
Fitting runs in chunks of Adam steps with the training state saved between them, so a
killed fit resumes and ends with the same model.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, Float, PRNGKeyArray

from rqst.errors import ConfigError, NonFiniteError
from rqst.generative.checkpoint import clear_train_state, load_train_state, save_train_state
from rqst.generative.vae import data_fingerprint

Progress = Callable[[int, Mapping[str, float]], None]
LOG_2PI = float(np.log(2 * np.pi))


@dataclass(frozen=True)
class PolicyConfig:
    """Shape and training of the behaviour prior."""

    width: int = 128
    """Units of each of the MLP's hidden layers."""
    depth: int = 2
    """Hidden layers of the MLP."""
    n_components: int = 3
    """Gaussians in the mixture (1: a Gaussian policy). On `fast`'s collection, held-out
    −log π_β per transition: 0.92 with one Gaussian at 3,000 steps (−1.24 at 1,000, over
    fitted beyond), −3.76 with three at 1,000, −3.92 with five."""
    min_std: float = 0.02
    """Floor of every component's standard deviation, in action units (an action held at
    a bound, such as no brake, would otherwise shrink its σ without end)."""
    lr: float = 1e-3
    """Adam learning rate."""
    batch_size: int = 256
    """Transitions per Adam step."""
    n_steps: int = 1000
    """Adam steps (the collection's episodes are few and their steps alike: longer fits
    over-fit, the held-out likelihood falling while the training one rises)."""
    steps_per_chunk: int = 250
    """Steps between progress reports and saved training states."""
    seed: int = 0
    """Seed of the init and of the batches drawn."""

    def __post_init__(self) -> None:
        if self.width < 1 or self.depth < 1:
            raise ConfigError(
                f"PolicyConfig.width and depth must be >= 1, got {self.width} and {self.depth}."
            )
        if self.n_components < 1:
            raise ConfigError(f"PolicyConfig.n_components must be >= 1, got {self.n_components}.")
        if not self.min_std > 0 or not self.lr > 0:
            raise ConfigError(
                f"PolicyConfig.min_std and lr must be > 0, got {self.min_std} and {self.lr}."
            )
        if self.batch_size < 1 or self.n_steps < 1 or self.steps_per_chunk < 1:
            raise ConfigError(
                "PolicyConfig.batch_size, n_steps and steps_per_chunk must be >= 1, got "
                f"{self.batch_size}, {self.n_steps} and {self.steps_per_chunk}."
            )


class PolicyDist(eqx.Module):
    """π_β(· | s) at one state: mixture log-weights [K], means and log-deviations [K, a]."""

    log_weights: Float[Array, " K"]
    mean: Float[Array, "K a"]
    log_std: Float[Array, "K a"]

    def log_prob(self, a: Float[Array, " a"]) -> Float[Array, ""]:
        """log π_β(a | s)."""
        z = (a - self.mean) * jnp.exp(-self.log_std)
        per = -0.5 * jnp.sum(z**2 + LOG_2PI, axis=-1) - jnp.sum(self.log_std, axis=-1)
        return jax.nn.logsumexp(self.log_weights + per)

    def expected(self) -> Float[Array, " a"]:
        """The mixture's mean action Σ_k w_k μ_k."""
        return jnp.exp(self.log_weights) @ self.mean

    def action(
        self, u: Float[Array, ""], noise: Float[Array, " a"], scale: Float[Array, ""] | float
    ) -> Float[Array, " a"]:
        """μ_k + scale · σ_k · noise for the component k that `u` ∈ [0, 1) picks by the
        weights' cumulative sum (the same u keeps a plan in one mode while the weights
        hold)."""
        cum = jnp.cumsum(jnp.exp(self.log_weights))
        k = jnp.minimum(jnp.sum(cum < u * cum[-1]), self.mean.shape[0] - 1)
        return self.mean[k] + scale * jnp.exp(self.log_std[k]) * noise


class BehaviourPrior(eqx.Module):
    """π_β(a | s) as a mixture-density MLP of the standardised state.

    Attributes:
        mlp: state → K (weight logit, a means, a log-deviations).
        x_mean, x_std: the training states' mean and deviation (fixed by the fit).
        low, high: the actions' bounds, which sampled actions are clipped into.
    """

    mlp: eqx.nn.MLP
    x_mean: Float[Array, " s"]
    x_std: Float[Array, " s"]
    low: Float[Array, " a"]
    high: Float[Array, " a"]
    n_components: int = eqx.field(static=True)
    min_log_std: float = eqx.field(static=True)

    def __init__(
        self,
        state_dim: int,
        low: Float[np.ndarray, " a"],
        high: Float[np.ndarray, " a"],
        config: PolicyConfig,
        *,
        key: PRNGKeyArray,
        x_mean: Float[np.ndarray, " s"] | None = None,
        x_std: Float[np.ndarray, " s"] | None = None,
    ) -> None:
        a = len(low)
        k = config.n_components
        self.mlp = eqx.nn.MLP(
            state_dim,
            k * (1 + 2 * a),
            width_size=config.width,
            depth=config.depth,
            activation=jax.nn.relu,
            key=key,
        )
        self.x_mean = jnp.zeros(state_dim) if x_mean is None else jnp.asarray(x_mean)
        self.x_std = jnp.ones(state_dim) if x_std is None else jnp.asarray(x_std)
        self.low = jnp.asarray(low, jnp.float32)
        self.high = jnp.asarray(high, jnp.float32)
        self.n_components = k
        self.min_log_std = float(np.log(config.min_std))

    @property
    def action_dim(self) -> int:
        return int(self.low.shape[0])

    def __call__(self, s: Float[Array, " s"]) -> PolicyDist:
        """π_β(· | s)."""
        x = (s - jax.lax.stop_gradient(self.x_mean)) / jax.lax.stop_gradient(self.x_std)
        out = self.mlp(x).reshape(self.n_components, 1 + 2 * self.action_dim)
        a = self.action_dim
        log_std = self.min_log_std + jax.nn.softplus(out[:, 1 + a :])
        return PolicyDist(jax.nn.log_softmax(out[:, 0]), out[:, 1 : 1 + a], log_std)

    def log_prob(self, s: Float[Array, " s"], a: Float[Array, " a"]) -> Float[Array, ""]:
        """log π_β(a | s)."""
        return self(s).log_prob(a)

    def clip(self, a: Float[Array, "... a"]) -> Float[Array, "... a"]:
        """Actions clipped into their bounds."""
        return jnp.clip(a, self.low, self.high)


def _loss(params, static, x, a):
    prior = eqx.combine(params, static)
    return -jnp.mean(jax.vmap(prior.log_prob)(x, a))


@eqx.filter_jit
def _train_chunk(params, static, opt_state, key, x, a, batch_size, n, lr):
    optimizer = optax.adam(lr)

    def step(carry, k):
        params, opt_state = carry
        idx = jax.random.randint(k, (batch_size,), 0, x.shape[0])
        loss, grads = jax.value_and_grad(_loss)(params, static, x[idx], a[idx])
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return (optax.apply_updates(params, updates), opt_state), loss

    key, sub = jax.random.split(key)
    (params, opt_state), losses = jax.lax.scan(step, (params, opt_state), jax.random.split(sub, n))
    return params, opt_state, key, losses


def fit_policy(
    states: Float[np.ndarray, "N s"],
    actions: Float[np.ndarray, "N a"],
    low: Float[np.ndarray, " a"],
    high: Float[np.ndarray, " a"],
    config: PolicyConfig,
    *,
    progress: Progress | None = None,
    checkpoint: Path | None = None,
) -> tuple[BehaviourPrior, dict[str, np.ndarray]]:
    """Fits π_β by maximum likelihood on (state, action) pairs.

    Args:
        states, actions: the transitions' states (what the action was taken in) and actions.
        low, high: the actions' bounds.
        config: shape and training.
        progress: called after every chunk as `progress(step, {"nll", "elapsed_s"})`.
        checkpoint: where the training state is saved after every chunk and resumed from.

    Returns:
        The prior and the per-step training loss (`nll`, mean −log π_β per transition).
    """
    if len(states) != len(actions) or len(states) == 0:
        raise ConfigError(
            f"fit_policy needs as many states as actions, at least one; got {len(states)} "
            f"and {len(actions)}."
        )
    if actions.shape[-1] != len(low) or len(low) != len(high):
        raise ConfigError(
            f"fit_policy: actions of size {actions.shape[-1]} against bounds of size "
            f"{len(low)} and {len(high)}."
        )
    x = jnp.asarray(states, jnp.float32)
    a = jnp.asarray(actions, jnp.float32)
    mean = np.asarray(states, np.float64).mean(axis=0)
    std = np.asarray(states, np.float64).std(axis=0) + 1e-6
    key = jax.random.key(config.seed)
    init_key, key = jax.random.split(key)
    prior = BehaviourPrior(x.shape[1], low, high, config, key=init_key, x_mean=mean, x_std=std)
    params, static = eqx.partition(prior, eqx.is_array)
    opt_state = optax.adam(config.lr).init(params)
    meta = {
        "config": json.loads(json.dumps(dataclasses.asdict(config))),
        "data": [data_fingerprint(np.asarray(v)) for v in (states, actions, low, high)],
    }
    done, history = 0, [np.zeros(0, np.float32)]
    if checkpoint is not None and Path(checkpoint).exists():
        (params, opt_state), key, done, saved = load_train_state(
            Path(checkpoint), (params, opt_state), meta
        )
        history = [saved["nll"]]
    start = time.perf_counter()
    while done < config.n_steps:
        n = min(config.steps_per_chunk, config.n_steps - done)
        params, opt_state, key, losses = _train_chunk(
            params, static, opt_state, key, x, a, config.batch_size, n, config.lr
        )
        history.append(np.asarray(losses))
        done += n
        if not np.all(np.isfinite(history[-1])):
            raise NonFiniteError(
                f"fit_policy: the loss became non-finite by step {done}; lower "
                f"PolicyConfig.lr (now {config.lr}) or raise min_std (now {config.min_std})."
            )
        if checkpoint is not None and done < config.n_steps:
            flat = {"nll": np.concatenate(history)}
            save_train_state(Path(checkpoint), (params, opt_state), key, done, flat, meta)
        if progress is not None:
            progress(
                done, {"nll": float(np.mean(history[-1])), "elapsed_s": time.perf_counter() - start}
            )
    if checkpoint is not None:
        clear_train_state(Path(checkpoint))
    return eqx.combine(params, static), {"nll": np.concatenate(history)}


@eqx.filter_jit
def _scores(prior: BehaviourPrior, x: Array, a: Array) -> tuple[Array, Array]:
    dists = jax.vmap(prior)(x)
    nll = -jax.vmap(lambda d, ai: d.log_prob(ai))(dists, a)
    err = jnp.abs(jax.vmap(lambda d: d.expected())(dists) - a)
    return nll, err


def evaluate_policy(
    prior: BehaviourPrior, states: Float[np.ndarray, "N s"], actions: Float[np.ndarray, "N a"]
) -> dict[str, float | list[float]]:
    """Held-out figures: the mean −log π_β per transition (`nll`), and the mean absolute
    error of the mixture's mean action per action dimension (`action_mae`) and overall."""
    nll, abs_err = _scores(
        prior, jnp.asarray(states, jnp.float32), jnp.asarray(actions, jnp.float32)
    )
    err = np.asarray(abs_err)
    return {
        "nll": float(np.mean(np.asarray(nll))),
        "action_mae": [float(v) for v in err.mean(axis=0)],
        "action_mae_mean": float(err.mean()),
        "transitions": len(states),
    }
