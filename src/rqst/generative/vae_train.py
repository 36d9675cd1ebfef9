"""Fitting a VAE (Adam on the ELBO, in scanned chunks, resumable) and scoring it on
held-out images."""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, Float, PRNGKeyArray, Scalar

from rqst.errors import ConfigError
from rqst.generative.checkpoint import (
    clear_train_state,
    load_train_state,
    save_train_state,
)
from rqst.generative.vae import (
    ConvVaeConfig,
    Vae,
    VaeConfig,
    as_unit,
    config_dict,
    data_fingerprint,
)

Progress = Callable[[int, Mapping[str, float]], None]


def _batch_loss(
    vae: Vae, x: Float[Array, "B D"], key: PRNGKeyArray
) -> tuple[Scalar, dict[str, Scalar]]:
    keys = jax.random.split(key, x.shape[0])
    log_lik, kl = jax.vmap(lambda xi, ki: vae.elbo_terms(xi, key=ki))(x, keys)
    recon, kl = -jnp.mean(log_lik), jnp.mean(kl)
    loss = recon + kl
    return loss, {"loss": loss, "recon": recon, "kl": kl}


@eqx.filter_jit
def _init_train_state(config: VaeConfig, key: PRNGKeyArray) -> tuple[Vae, Vae, optax.OptState]:
    params, static = eqx.partition(Vae(config, key=key), eqx.is_array)
    return params, static, optax.adam(config.lr).init(params)


def _train_step(
    params: Vae,
    static: Vae,
    opt_state: optax.OptState,
    key: PRNGKeyArray,
    images: Float[Array, "N D"],
    lr: float,
    batch_size: int,
) -> tuple[Vae, optax.OptState, PRNGKeyArray, dict[str, Scalar]]:
    """One Adam step on a minibatch drawn uniformly with replacement."""
    key, batch_key, elbo_key = jax.random.split(key, 3)
    idx = jax.random.randint(batch_key, (batch_size,), 0, images.shape[0])

    def loss_fn(p):
        return _batch_loss(eqx.combine(p, static), as_unit(images[idx]), elbo_key)

    (_, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
    updates, opt_state = optax.adam(lr).update(grads, opt_state, params)
    return eqx.apply_updates(params, updates), opt_state, key, metrics


_jit_train_step = eqx.filter_jit(_train_step)


@eqx.filter_jit
def _train_chunk(
    params: Vae,
    static: Vae,
    opt_state: optax.OptState,
    key: PRNGKeyArray,
    images: Float[Array, "N D"],
    lr: float,
    n_steps: int,
    batch_size: int,
) -> tuple[Vae, optax.OptState, PRNGKeyArray, dict[str, Float[Array, " n"]]]:
    def step(carry, _):
        params, opt_state, key = carry
        params, opt_state, key, metrics = _train_step(
            params, static, opt_state, key, images, lr, batch_size
        )
        return (params, opt_state, key), metrics

    (params, opt_state, key), metrics = jax.lax.scan(
        step, (params, opt_state, key), None, length=n_steps
    )
    return params, opt_state, key, metrics


def _run_chunk(
    params: Vae,
    static: Vae,
    opt_state: optax.OptState,
    key: PRNGKeyArray,
    images: Float[Array, "N D"],
    config: VaeConfig,
    n_steps: int,
) -> tuple[Vae, optax.OptState, PRNGKeyArray, dict[str, Float[Array, " n"]]]:
    """`n_steps` training steps: fused into one `lax.scan` for the MLP; one compiled step
    at a time for the convolutional VAE, whose convolutions XLA's CPU backend runs about
    nine times slower inside a loop (3.6 s against 0.4 s per step of 32 frames) than as a
    program of their own. Same steps either way."""
    if not isinstance(config, ConvVaeConfig):
        return _train_chunk(
            params, static, opt_state, key, images, config.lr, n_steps, config.batch_size
        )
    history: list[dict[str, Scalar]] = []
    for _ in range(n_steps):
        params, opt_state, key, metrics = _jit_train_step(
            params, static, opt_state, key, images, config.lr, config.batch_size
        )
        history.append(metrics)
    stacked = {k: jnp.stack([m[k] for m in history]) for k in history[0]}
    return params, opt_state, key, stacked


def fit_vae(
    images: Float[np.ndarray | Array, "N D"],
    config: VaeConfig,
    *,
    key: PRNGKeyArray | None = None,
    progress: Progress | None = None,
    checkpoint: Path | None = None,
) -> tuple[Vae, dict[str, np.ndarray]]:
    """Fits a VAE by maximising the ELBO with Adam on uniformly drawn minibatches.

    Steps run in compiled chunks of `config.steps_per_chunk` (a `lax.scan` of one fused
    loss-grad-update step); the chunking does not change the result.

    Args:
        images: training images, `[N, D]` float in [0, 1] or uint8.
        config: architecture and training settings.
        key: key of the init and of every minibatch and sample; `None` uses
            `jax.random.key(config.seed)`.
        progress: called after every chunk as `progress(step, metrics)` with the chunk's mean
            `loss` (−ELBO per image, nats), `recon`, `kl` and `elapsed_s`.
        checkpoint: if given, the training state is saved there after every chunk, and a
            state found there (of this config and these images) is resumed: a killed fit
            continues from its last chunk and ends with the same model. Removed at the end.

    Returns:
        vae: the fitted model.
        history: per-step arrays `loss`, `recon`, `kl` of shape `[n_steps]` (minibatch values).
    """
    if key is None:
        key = jax.random.key(config.seed)
    images = jnp.asarray(images)
    if images.dtype != jnp.uint8:
        images = images.astype(jnp.float32)
    if images.ndim != 2 or images.shape[1] != config.image_size:
        raise ConfigError(
            f"fit_vae: expected images of shape [N, {config.image_size}], found "
            f"{list(images.shape)}; flatten the images or set VaeConfig.image_size."
        )
    meta: dict[str, Any] = {}
    if checkpoint is not None:
        meta = {
            "config": config_dict(config),
            "data": data_fingerprint(images),
            "key": np.asarray(jax.random.key_data(key)).tolist(),
        }
    init_key, key = jax.random.split(key)
    params, static, opt_state = _init_train_state(config, init_key)
    history: dict[str, list[np.ndarray]] = {"loss": [], "recon": [], "kl": []}
    start, done = time.perf_counter(), 0
    if checkpoint is not None and Path(checkpoint).exists():
        (params, opt_state), key, done, saved = load_train_state(
            Path(checkpoint), (params, opt_state), meta
        )
        history = {k: [saved[k]] for k in history}
    while done < config.n_steps:
        n = min(config.steps_per_chunk, config.n_steps - done)
        params, opt_state, key, metrics = _run_chunk(
            params, static, opt_state, key, images, config, n
        )
        done += n
        for name in history:
            history[name].append(np.asarray(metrics[name]))
        if checkpoint is not None and done < config.n_steps:
            flat = {k: np.concatenate(v) for k, v in history.items()}
            save_train_state(Path(checkpoint), (params, opt_state), key, done, flat, meta)
        if progress is not None:
            summary = {name: float(np.mean(history[name][-1])) for name in history}
            progress(done, {**summary, "elapsed_s": time.perf_counter() - start})
    if checkpoint is not None:
        clear_train_state(Path(checkpoint))
    return eqx.combine(params, static), {k: np.concatenate(v) for k, v in history.items()}


def evaluate_vae(
    vae: Vae,
    images: Float[np.ndarray | Array, "N D"],
    *,
    key: PRNGKeyArray,
    batch_size: int | None = None,
) -> dict[str, float]:
    """Returns the mean `loss` (−ELBO), `recon` (−E_q log p(x|z)) and `kl` per image, in nats.

    Args:
        vae: the model.
        images: `[N, D]` float in [0, 1] or uint8.
        key: key of the one reparameterised sample per image.
        batch_size: images per compiled batch (all at once when None); batches of frames
            keep a convolutional VAE's activations small.
    """
    images = np.asarray(images)
    if batch_size is None or batch_size >= len(images):
        batch_size = len(images)
    one = batch_size == len(images)  # all at once, from `key` itself
    terms = map_batches(
        lambda batch, i: _per_image_elbo_terms(
            vae, batch, key if one else jax.random.fold_in(key, i)
        ),
        images,
        batch_size,
    )
    recon, kl = np.mean(terms, axis=0)
    return {"loss": float(recon + kl), "recon": float(recon), "kl": float(kl)}


def map_batches(fn: Callable[[Array, int], Any], x: np.ndarray, batch_size: int) -> Any:
    """`fn(batch, i)` over consecutive batches of `x`, outputs concatenated on their
    leading axis. The last batch is padded to `batch_size` by repeating its last row (so
    one compiled shape serves every batch) and its padding is cut from the output."""
    outs = []
    for i, start in enumerate(range(0, len(x), batch_size)):
        batch = x[start : start + batch_size]
        n = len(batch)
        if n < batch_size:
            batch = np.concatenate([batch, np.repeat(batch[-1:], batch_size - n, axis=0)])
        outs.append(jax.tree.map(lambda a, n=n: np.asarray(a)[:n], fn(jnp.asarray(batch), i)))
    return jax.tree.map(lambda *parts: np.concatenate(parts), *outs)


@eqx.filter_jit
def _per_image_elbo_terms(vae: Vae, images: Array, key: PRNGKeyArray) -> Array:
    keys = jax.random.split(key, images.shape[0])
    log_lik, kl = jax.vmap(lambda x, k: vae.elbo_terms(x, key=k))(as_unit(images), keys)
    return jnp.stack([-log_lik, kl], axis=1)
