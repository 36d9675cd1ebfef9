"""Held-out figures of a fitted MDN-RNN on whole episodes: one step ahead against copying
the last latent, and open loop (dreamt under the real actions, as a query is made) against
holding the start latent."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from rqst.generative.mdnrnn import LOG_2PI, MdnRnn


@eqx.filter_jit
def _episode_scores(model: MdnRnn, z: Array, a: Array) -> dict[str, Array]:
    """Per episode: mean NLL per dimension, and squared errors of three predictors."""

    def one(z, a):
        hs = model.hidden_states(z[:-1], a, None)
        mix = jax.vmap(model.mixture)(hs, z[:-1])
        nll = -jax.vmap(lambda m, zn: m.log_prob(zn))(mix, z[1:])
        target = z[1:]
        return {
            "nll": jnp.mean(nll) / z.shape[-1],
            "mse_mean": jnp.mean((jax.vmap(lambda m: m.mean())(mix) - target) ** 2),
            "mse_mode": jnp.mean((jax.vmap(lambda m: m.mode_mean())(mix) - target) ** 2),
            "mse_copy": jnp.mean((z[:-1] - target) ** 2),
        }

    return jax.vmap(one)(z, a)


def dream_starts(n_steps: int, horizon: int) -> tuple[np.ndarray, int]:
    """Start steps of the open-loop evaluation in an episode of `n_steps` actions: every
    `horizon` steps from `horizon` (the LSTM warms up on the real latents before each),
    at least one; and the horizon, shortened if the episode is too short for one."""
    horizon = max(1, min(horizon, n_steps - 1))
    first = max(1, min(horizon, n_steps - horizon))
    return np.arange(first, n_steps - horizon + 1, horizon), horizon


@eqx.filter_jit
def _dream_errors(model: MdnRnn, z: Array, a: Array, starts: Array, horizon: int) -> Array:
    """[episodes, starts, 2, horizon]: per-step squared error (mean over dims) of the
    open-loop mixture-mean dream and of holding the start latent, against the real one."""

    def one(z, a):
        hs, cs = model.states(z[:-1], a, None)

        def from_start(s):
            pred = model.dream(
                (hs[s - 1], cs[s - 1]), z[s], jax.lax.dynamic_slice_in_dim(a, s, horizon)
            )
            real = jax.lax.dynamic_slice_in_dim(z, s + 1, horizon)
            return jnp.stack(
                [jnp.mean((pred - real) ** 2, axis=-1), jnp.mean((z[s] - real) ** 2, axis=-1)]
            )

        return jax.vmap(from_start)(starts)

    return jax.vmap(one)(z, a)


def evaluate_mdnrnn(
    model: MdnRnn,
    mu: np.ndarray,
    actions: np.ndarray,
    train_mu: np.ndarray,
    *,
    horizon: int = 50,
) -> dict[str, float]:
    """Held-out next-latent figures on whole episodes of VAE posterior means.

    One step ahead, the LSTM fed the real latents from zeros at the episode's start:
    `nll`, the MDN's negative log-likelihood per latent dimension (nats), against a "copy
    the last latent" Gaussian z_{t+1} ~ N(z_t, s²) with s² per dimension fitted on the
    training episodes (`nll_copy`); squared errors of the mixture mean (`mse_mean`), of
    τ → 0, each dimension's most probable component's mean (`mse_mode`), and of copying the
    last latent (`mse_copy`). Open loop, as a query is made: from real starts every
    `horizon` steps, the mixture-mean dream under the real actions (`dream_mse_10`,
    `dream_mse_H`: squared error 10 and `horizon` steps ahead) against holding the start
    latent (`hold_mse_10`, `hold_mse_H`).
    """
    z = jnp.asarray(mu, jnp.float32)
    a = jnp.asarray(actions, jnp.float32)
    scores = {k: float(np.mean(v)) for k, v in _episode_scores(model, z, a).items()}
    step_var = np.var(np.diff(train_mu, axis=1).reshape(-1, train_mu.shape[-1]), axis=0) + 1e-6
    diff = np.diff(mu, axis=1)
    nll_copy = 0.5 * (diff**2 / step_var + np.log(step_var) + LOG_2PI)
    scores["nll_copy"] = float(np.mean(nll_copy))
    starts, horizon = dream_starts(actions.shape[1], horizon)
    errors = np.asarray(_dream_errors(model, z, a, jnp.asarray(starts), horizon))
    per_step = errors.mean(axis=(0, 1))  # [2, horizon]
    at = min(10, horizon)
    scores["horizon"] = horizon
    scores.update(
        {
            f"dream_mse_{at}": float(per_step[0, at - 1]),
            f"hold_mse_{at}": float(per_step[1, at - 1]),
            f"dream_mse_{horizon}": float(per_step[0, -1]),
            f"hold_mse_{horizon}": float(per_step[1, -1]),
        }
    )
    return scores
