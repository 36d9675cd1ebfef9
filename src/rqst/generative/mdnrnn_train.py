"""Fitting the MDN-RNN: Adam on the negative log-likelihood of its training windows
(:mod:`rqst.generative.mdnrnn_windows`), plus the auxiliary target's squared error where
the config weighs one, in scanned chunks of steps between saved training states, so a
killed fit resumes and ends with the same model."""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable, Mapping
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, Float, PRNGKeyArray, Scalar

from rqst.errors import ConfigError, NonFiniteError
from rqst.generative.checkpoint import clear_train_state, load_train_state, save_train_state
from rqst.generative.mdnrnn import MdnRnn, MdnRnnConfig
from rqst.generative.mdnrnn_windows import (
    Batch,
    Data,
    Streams,
    advance_streams,
    init_streams,
    stream_batch,
    window_batch,
)
from rqst.generative.vae import data_fingerprint

Progress = Callable[[int, Mapping[str, float]], None]


def _optimizer(config: MdnRnnConfig) -> optax.GradientTransformation:
    return optax.chain(optax.clip_by_global_norm(config.grad_clip), optax.adam(config.lr))


def window_loss(model: MdnRnn, batch: Batch, config: MdnRnnConfig):
    """The batch's mean negative log-likelihood per latent dimension over real steps, plus
    `aux_weight` × the auxiliary head's squared error (÷ `aux_scale`²); the NLL and each
    window's final (h, c) returned beside it."""

    scale = config.aux_scale

    def one(z, a, v, m, h0, c0):
        hs, cs = model.states(z[:-1], a, (h0, c0))
        logp = model.step_log_probs(hs, z)
        sq = (
            jnp.zeros_like(logp)
            if model.aux_head is None
            else (jax.vmap(lambda h: model.aux(h) * scale)(hs) - v) ** 2 / scale**2
        )
        return jnp.sum(logp * m), jnp.sum(sq * m), jnp.sum(m), (hs[-1], cs[-1])

    h0, c0 = batch.state
    logp, sq, n, last = jax.vmap(one)(batch.z, batch.a, batch.aux, batch.mask, h0, c0)
    n_total = jnp.maximum(jnp.sum(n), 1.0)
    nll = -jnp.sum(logp) / n_total / config.latent_dim
    return nll + config.aux_weight * jnp.sum(sq) / n_total, (nll, last)


def _train_step(
    params: MdnRnn,
    opt_state: optax.OptState,
    streams: Streams,
    key: PRNGKeyArray,
    data: Data,
    config: MdnRnnConfig,
    *,
    static: MdnRnn,
) -> tuple[MdnRnn, optax.OptState, Streams, PRNGKeyArray, Scalar]:
    """One Adam step on a batch of windows (traced inside `_train_chunk`)."""
    key, k_batch, k_next = jax.random.split(key, 3)
    by_episode = config.windows == "episodes"
    if by_episode:
        batch = stream_batch(streams, data, k_batch, config.seq_len, config.sample_latents)
    else:
        batch = window_batch(
            data, k_batch, config.batch_size, config.seq_len, config.sample_latents, config.hidden
        )

    def loss_fn(p: MdnRnn):
        return window_loss(eqx.combine(p, static), batch, config)

    (_, (nll, last)), grads = eqx.filter_value_and_grad(loss_fn, has_aux=True)(params)
    updates, opt_state = _optimizer(config).update(grads, opt_state, params)
    if by_episode:
        streams = advance_streams(streams, last, data, config.seq_len, k_next)
    return eqx.apply_updates(params, updates), opt_state, streams, key, nll


@eqx.filter_jit
def _train_chunk(
    params: MdnRnn,
    static: MdnRnn,
    opt_state: optax.OptState,
    streams: Streams,
    key: PRNGKeyArray,
    data: Data,
    config: MdnRnnConfig,
    n: int,
) -> tuple[MdnRnn, optax.OptState, Streams, PRNGKeyArray, Float[Array, " n"]]:
    """`n` training steps in one scan (as fast per step as one jitted step at a time,
    measured on 2 CPU cores, with one dispatch a chunk)."""

    def body(carry, _):
        params, opt_state, streams, key = carry
        *carry, loss = _train_step(params, opt_state, streams, key, data, config, static=static)
        return tuple(carry), loss

    carry, losses = jax.lax.scan(body, (params, opt_state, streams, key), None, n)
    return *carry, losses


def fit_mdnrnn(
    mu: Float[np.ndarray, "E T1 d"],
    logvar: Float[np.ndarray, "E T1 d"],
    actions: Float[np.ndarray, "E T a"],
    config: MdnRnnConfig,
    *,
    aux_target: Float[np.ndarray, "E T1"] | None = None,
    progress: Progress | None = None,
    checkpoint: Path | None = None,
) -> tuple[MdnRnn, dict[str, np.ndarray]]:
    """Fits the MDN-RNN on episodes of VAE posteriors (mean, log-variance) and actions.

    Args:
        mu, logvar: the VAE posterior of every frame of E equal-length episodes.
        actions: the actions between them.
        config: shape and training.
        aux_target: the auxiliary target at every frame, for the auxiliary head (where
            the config's `aux_weight` > 0; ignored otherwise).
        progress: called after every chunk as `progress(step, {"nll", "elapsed_s"})` with
            the chunk's mean negative log-likelihood per latent dimension (nats).
        checkpoint: where the training state is saved after every chunk and resumed from.

    Returns:
        The model and the per-step training loss (`nll`).
    """
    if actions.shape[1] < config.seq_len:
        raise ConfigError(
            f"fit_mdnrnn: episodes have {actions.shape[1]} steps, fewer than seq_len = "
            f"{config.seq_len}; collect longer episodes or lower seq_len."
        )
    if mu.shape[-1] != config.latent_dim or actions.shape[-1] != config.action_dim:
        raise ConfigError(
            f"fit_mdnrnn: latents of size {mu.shape[-1]} and actions of size "
            f"{actions.shape[-1]} do not match the config ({config.latent_dim}, "
            f"{config.action_dim})."
        )
    if config.aux_weight > 0 and aux_target is None:
        raise ConfigError(
            f"fit_mdnrnn: {type(config).__name__} weighs an auxiliary target "
            f"(aux_weight = {config.aux_weight}); pass the episodes' aux_target=."
        )
    used_aux = aux_target if config.aux_weight > 0 else None
    data = Data(
        jnp.asarray(mu, jnp.float32),
        jnp.asarray(logvar, jnp.float32),
        jnp.asarray(actions, jnp.float32),
        jnp.zeros(mu.shape[:2], jnp.float32)
        if used_aux is None
        else jnp.asarray(used_aux, jnp.float32),
    )
    key = jax.random.key(config.seed)
    init_key, stream_key, key = jax.random.split(key, 3)
    model = MdnRnn(config, key=init_key)
    streams = init_streams(model, data, config.batch_size, config.seq_len, stream_key)
    params, static = eqx.partition(model, eqx.is_array)
    opt_state = _optimizer(config).init(params)
    done, losses = 0, np.zeros(0, np.float32)
    arrays = (mu, logvar, actions) if used_aux is None else (mu, logvar, actions, used_aux)
    meta = {
        "config": json.loads(json.dumps(dataclasses.asdict(config))),
        "data": [data_fingerprint(a) for a in arrays],
    }
    if checkpoint is not None and Path(checkpoint).exists():
        (params, opt_state, streams), key, done, saved = load_train_state(
            Path(checkpoint), (params, opt_state, streams), meta
        )
        losses = saved["nll"]
    start = time.perf_counter()
    history = [losses]
    while done < config.n_steps:
        n = min(config.steps_per_chunk, config.n_steps - done)
        params, opt_state, streams, key, chunk = _train_chunk(
            params, static, opt_state, streams, key, data, config, n
        )
        history.append(np.asarray(chunk))
        done += n
        if not np.all(np.isfinite(history[-1])):
            raise NonFiniteError(
                f"fit_mdnrnn: the loss became non-finite by step {done}; lower "
                f"MdnRnnConfig.lr (now {config.lr}) or grad_clip (now {config.grad_clip})."
            )
        if checkpoint is not None and done < config.n_steps:
            flat = {"nll": np.concatenate(history)}
            save_train_state(Path(checkpoint), (params, opt_state, streams), key, done, flat, meta)
        if progress is not None:
            progress(
                done, {"nll": float(np.mean(history[-1])), "elapsed_s": time.perf_counter() - start}
            )
    if checkpoint is not None:
        clear_train_state(Path(checkpoint))
    return eqx.combine(params, static), {"nll": np.concatenate(history)}
