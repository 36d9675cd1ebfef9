"""Variational autoencoders of images, their training, caching and figure.

Two architectures share everything but their encoder and decoder: an MLP (MNIST's 28×28
digits, 8-d latents by default, :class:`VaeConfig`) and a convolutional one (Car Racing's
64×64 RGB frames, 32-d latents as in World Models, :class:`ConvVaeConfig`). ReQueST
synthesises queries in the latent space; reward models and simulated users read latents.
Images are flattened (an RGB frame in height, width, channel order); they may be given as
float in [0, 1] or as uint8 (divided by 255 per minibatch, so a large set of frames stays
a quarter of the memory).

Decoder likelihood: independent Bernoulli per pixel, p(x|z) = Π_i σ(l_i)^x_i (1−σ(l_i))^(1−x_i)
with l the decoder's logits. Pixel intensities lie in [0, 1], so the Bernoulli log-likelihood
is the (negative) binary cross-entropy between the image and σ(l), which is the standard
likelihood for MNIST VAEs (Kingma & Welling 2014). For grey values strictly inside (0, 1) it
is not a normalised density, which only shifts the ELBO by a data-dependent constant and
leaves the gradients and the latent space sound.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import math
import os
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

from rqst.generative.checkpoint import (
    CheckpointError,
    clear_train_state,
    load_train_state,
    save_train_state,
)

_FORMAT = "rqst-vae-v1"
_WEIGHTS = "vae.eqx"

Progress = Callable[[int, Mapping[str, float]], None]


@dataclasses.dataclass(frozen=True)
class VaeConfig:
    """Architecture and training of the MNIST VAE."""

    latent_dim: int = 8
    """Size of the latent space z."""
    encoder_hidden: tuple[int, ...] = (512, 256)
    """Hidden layer widths of the encoder, input side first."""
    decoder_hidden: tuple[int, ...] = (256, 512)
    """Hidden layer widths of the decoder, latent side first."""
    image_size: int = 784
    """Number of pixels of a flattened image."""
    lr: float = 1e-3
    """Adam learning rate."""
    batch_size: int = 128
    """Images per minibatch, drawn uniformly with replacement at every step."""
    n_steps: int = 3000
    """Adam steps."""
    steps_per_chunk: int = 500
    """Steps fused into one compiled `lax.scan`; progress is reported between chunks."""
    seed: int = 0
    """Seed of the init and minibatch key when `fit_vae` is given no key."""


@dataclasses.dataclass(frozen=True)
class ConvVaeConfig(VaeConfig):
    """A convolutional VAE of square RGB frames (World Models' encoder).

    Encoder: stride-2 4×4 convolutions with `channels` (no padding; 64 → 31 → 14 → 6 → 2
    for four of them), then a linear map to the mean and log-variance. Decoder: a linear
    map to a `channels[-1]`×s×s block (s = frame / 2^len(channels)), then per channel
    width in reverse a ×2 nearest-neighbour upsampling and a 3×3 convolution
    (`decoder="upsample"`), or World Models' stride-2 transposed convolutions from a 1×1
    block (`decoder="transpose"`, 5, 5, 6, 6 kernels for 64×64; several times slower to
    train on a CPU).
    """

    latent_dim: int = 32
    image_size: int = 64 * 64 * 3
    frame_size: int = 64
    """Side of the square RGB frames."""
    channels: tuple[int, ...] = (32, 64, 128, 256)
    """Encoder convolution widths, input side first (the decoder mirrors them)."""
    decoder: str = "upsample"
    """`upsample` (nearest ×2 + 3×3 convolution) or `transpose` (World Models)."""
    encoder_hidden: tuple[int, ...] = ()
    decoder_hidden: tuple[int, ...] = ()
    batch_size: int = 32
    lr: float = 1e-3

    def __post_init__(self) -> None:
        if self.image_size != self.frame_size**2 * 3:
            raise ValueError(
                f"ConvVaeConfig.image_size must be frame_size² × 3 = {self.frame_size**2 * 3}, "
                f"got {self.image_size}."
            )
        if self.decoder not in ("upsample", "transpose"):
            raise ValueError(
                f"ConvVaeConfig.decoder must be 'upsample' or 'transpose', got {self.decoder!r}."
            )
        if self.frame_size % 2 ** len(self.channels) or not self.channels:
            raise ValueError(
                f"ConvVaeConfig.frame_size ({self.frame_size}) must be divisible by "
                f"2^len(channels) = {2 ** len(self.channels)}."
            )
        if self.decoder == "transpose" and (self.frame_size, len(self.channels)) != (64, 4):
            raise ValueError(
                "ConvVaeConfig.decoder='transpose' is World Models' 64×64, 4-layer one."
            )


class _ConvEncoder(eqx.Module):
    convs: tuple[eqx.nn.Conv2d, ...]
    head: eqx.nn.Linear
    frame_size: int = eqx.field(static=True)

    def __init__(self, config: ConvVaeConfig, *, key: PRNGKeyArray):
        keys = jax.random.split(key, len(config.channels) + 1)
        widths = (3, *config.channels)
        self.convs = tuple(
            eqx.nn.Conv2d(a, b, 4, stride=2, key=k)
            for a, b, k in zip(widths[:-1], widths[1:], keys[:-1], strict=True)
        )
        side = config.frame_size
        for _ in config.channels:
            side = (side - 4) // 2 + 1
        self.head = eqx.nn.Linear(
            config.channels[-1] * side * side, 2 * config.latent_dim, key=keys[-1]
        )
        self.frame_size = config.frame_size

    def __call__(self, x: Float[Array, " D"]) -> Float[Array, " h"]:
        h = x.reshape(self.frame_size, self.frame_size, 3).transpose(2, 0, 1)
        for conv in self.convs:
            h = jax.nn.relu(conv(h))
        return self.head(h.reshape(-1))


class _ConvDecoder(eqx.Module):
    head: eqx.nn.Linear
    layers: tuple[eqx.nn.Conv2d | eqx.nn.ConvTranspose2d, ...]
    start: tuple[int, int] = eqx.field(static=True)
    upsample: bool = eqx.field(static=True)

    def __init__(self, config: ConvVaeConfig, *, key: PRNGKeyArray):
        keys = jax.random.split(key, len(config.channels) + 1)
        self.upsample = config.decoder == "upsample"
        if self.upsample:
            side = config.frame_size // 2 ** len(config.channels)
            self.start = (config.channels[-1], side)
            widths = (*reversed(config.channels), 3)
            self.layers = tuple(
                eqx.nn.Conv2d(a, b, 3, padding="SAME", key=k)
                for a, b, k in zip(widths[:-1], widths[1:], keys[:-1], strict=True)
            )
        else:  # World Models: 1×1×1024 → 5 → 13 → 30 → 64
            self.start = (1024, 1)
            widths = (1024, 128, 64, 32, 3)
            self.layers = tuple(
                eqx.nn.ConvTranspose2d(a, b, k_size, stride=2, key=k)
                for a, b, k_size, k in zip(
                    widths[:-1], widths[1:], (5, 5, 6, 6), keys[:-1], strict=True
                )
            )
        channels, side = self.start
        self.head = eqx.nn.Linear(config.latent_dim, channels * side * side, key=keys[-1])

    def __call__(self, z: Float[Array, " d"]) -> Float[Array, " D"]:
        channels, side = self.start
        h = self.head(z).reshape(channels, side, side)
        if self.upsample:
            h = jax.nn.relu(h)
        for i, layer in enumerate(self.layers):
            if self.upsample:
                h = h.repeat(2, axis=1).repeat(2, axis=2)
            h = layer(h)
            if i < len(self.layers) - 1:
                h = jax.nn.relu(h)
        return h.transpose(1, 2, 0).reshape(-1)


class _Mlp(eqx.Module):
    weights: tuple[Float[Array, "d_out d_in"], ...]
    biases: tuple[Float[Array, " d_out"], ...]

    def __init__(self, sizes: tuple[int, ...], *, key: PRNGKeyArray):
        # Same law as eqx.nn.Linear, U(±1/sqrt(fan_in)), from one draw: fewer ops to compile.
        n_params = sum((n_in + 1) * n_out for n_in, n_out in itertools.pairwise(sizes))
        flat = jax.random.uniform(key, (n_params,), minval=-1.0, maxval=1.0)
        weights, biases, offset = [], [], 0
        for n_in, n_out in itertools.pairwise(sizes):
            block = flat[offset : offset + (n_in + 1) * n_out].reshape(n_out, n_in + 1)
            offset += (n_in + 1) * n_out
            block = block / np.sqrt(n_in).astype(np.float32)
            weights.append(block[:, :n_in])
            biases.append(block[:, n_in])
        self.weights, self.biases = tuple(weights), tuple(biases)

    def __call__(self, x: Float[Array, " d_in"]) -> Float[Array, " d_out"]:
        for w, b in zip(self.weights[:-1], self.biases[:-1], strict=True):
            x = jax.nn.relu(w @ x + b)
        return self.weights[-1] @ x + self.biases[-1]


class Vae(eqx.Module):
    """Gaussian encoder q(z|x) = N(mu(x), diag(exp(logvar(x)))) and Bernoulli decoder p(x|z).

    Every method takes one example; `jax.vmap` it at the call site.
    """

    encoder: _Mlp | _ConvEncoder
    decoder: _Mlp | _ConvDecoder
    latent_dim: int = eqx.field(static=True)

    def __init__(self, config: VaeConfig, *, key: PRNGKeyArray):
        enc_key, dec_key = jax.random.split(key)
        self.latent_dim = config.latent_dim
        if isinstance(config, ConvVaeConfig):
            self.encoder = _ConvEncoder(config, key=enc_key)
            self.decoder = _ConvDecoder(config, key=dec_key)
            return
        self.encoder = _Mlp(
            (config.image_size, *config.encoder_hidden, 2 * config.latent_dim), key=enc_key
        )
        self.decoder = _Mlp(
            (config.latent_dim, *config.decoder_hidden, config.image_size), key=dec_key
        )

    def encode_dist(self, x: Float[Array, " D"]) -> tuple[Float[Array, " d"], Float[Array, " d"]]:
        """Returns the mean and log-variance of q(z|x) for an image `x` in [0, 1]."""
        h = self.encoder(x)
        return h[: self.latent_dim], h[self.latent_dim :]

    def encode(self, x: Float[Array, " D"]) -> Float[Array, " d"]:
        """Returns the mean latent of an image `x` in [0, 1]."""
        return self.encode_dist(x)[0]

    def decode_logits(self, z: Float[Array, " d"]) -> Float[Array, " D"]:
        """Returns the Bernoulli logits of every pixel given a latent `z`."""
        return self.decoder(z)

    def decode(self, z: Float[Array, " d"]) -> Float[Array, " D"]:
        """Returns the pixel probabilities (the mean image) given a latent `z`."""
        return jax.nn.sigmoid(self.decoder(z))

    def elbo_terms(self, x: Float[Array, " D"], *, key: PRNGKeyArray) -> tuple[Scalar, Scalar]:
        """Returns a one-sample estimate of E_q[log p(x|z)] and the closed-form KL(q ‖ p(z)).

        Args:
            x: image, `[D]` in [0, 1].
            key: key of the reparameterised sample z = mu + exp(logvar / 2)·ε.
        """
        mu, logvar = self.encode_dist(x)
        z = mu + jnp.exp(0.5 * logvar) * jax.random.normal(key, mu.shape)
        return bernoulli_log_likelihood(x, self.decode_logits(z)), gaussian_kl(mu, logvar)

    def elbo(self, x: Float[Array, " D"], *, key: PRNGKeyArray) -> Scalar:
        """Returns a one-sample estimate of the ELBO, E_q[log p(x|z)] − KL(q(z|x) ‖ N(0, I))."""
        log_lik, kl = self.elbo_terms(x, key=key)
        return log_lik - kl


def gaussian_kl(mu: Float[Array, " d"], logvar: Float[Array, " d"]) -> Scalar:
    """KL(N(mu, diag(exp(logvar))) ‖ N(0, I)) in closed form.

    KL = ½ Σ_j (exp(logvar_j) + mu_j² − 1 − logvar_j)  (Kingma & Welling 2014, App. B).

    Args:
        mu: mean, `[d]`.
        logvar: log-variance, `[d]`.

    Returns:
        The KL divergence in nats.
    """
    return 0.5 * jnp.sum(jnp.exp(logvar) + jnp.square(mu) - 1.0 - logvar)


def bernoulli_log_likelihood(x: Float[Array, " D"], logits: Float[Array, " D"]) -> Scalar:
    """Σ_i x_i log σ(l_i) + (1 − x_i) log(1 − σ(l_i)), computed stably as x·l − softplus(l).

    Args:
        x: targets in [0, 1], `[D]`.
        logits: Bernoulli logits l, `[D]`.

    Returns:
        The log-likelihood in nats (minus the binary cross-entropy).
    """
    return jnp.sum(x * logits - jax.nn.softplus(logits))


def as_unit(images: Array) -> Float[Array, "..."]:
    """Images as float32 in [0, 1]: uint8 ones divided by 255, float ones as they are."""
    if images.dtype == jnp.uint8:
        return images.astype(jnp.float32) / 255.0
    return images.astype(jnp.float32)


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
        raise ValueError(
            f"fit_vae: expected images of shape [N, {config.image_size}], found "
            f"{list(images.shape)}; flatten the images or set VaeConfig.image_size."
        )
    meta: dict[str, Any] = {}
    if checkpoint is not None:
        meta = {
            "config": _config_dict(config),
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


def data_fingerprint(images: np.ndarray | Array) -> str:
    """Returns a short sha256 of the images' float32 bytes and shape (uint8 images: of
    their own bytes, shape and dtype), to key caches."""
    arr = np.asarray(images)
    if arr.dtype == np.uint8:
        digest = hashlib.sha256(f"uint8{arr.shape}".encode())
        digest.update(np.ascontiguousarray(arr).tobytes())
        return digest.hexdigest()[:16]
    arr = np.ascontiguousarray(np.asarray(images, np.float32))
    digest = hashlib.sha256(str(arr.shape).encode())
    digest.update(arr.tobytes())
    return digest.hexdigest()[:16]


def _config_dict(config: VaeConfig) -> dict[str, Any]:
    return json.loads(json.dumps(dataclasses.asdict(config)))


def _sidecar(path: str | os.PathLike[str]) -> Path:
    return Path(f"{os.fspath(path)}.json")


def save_vae(
    path: str | os.PathLike[str], vae: Vae, config: VaeConfig, data_fingerprint: str
) -> None:
    """Saves the weights to `path` and the config and data fingerprint to `path + '.json'`.

    Both files are written to temporary names first and renamed, so an interrupted save
    leaves no half-written checkpoint under the final name.

    Args:
        path: weights file (equinox leaf serialisation).
        vae: the model.
        config: the config it was built and trained with.
        data_fingerprint: `data_fingerprint(images)` of its training images.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    eqx.tree_serialise_leaves(tmp, vae)
    payload = tmp.read_bytes()
    meta = {
        "format": _FORMAT,
        "config": _config_dict(config),
        "data_fingerprint": data_fingerprint,
        "weights_bytes": len(payload),
        "weights_sha256": hashlib.sha256(payload).hexdigest(),
    }
    sidecar, sidecar_tmp = _sidecar(path), _sidecar(tmp)
    sidecar_tmp.write_text(json.dumps(meta, indent=2, sort_keys=True))
    os.replace(tmp, path)
    os.replace(sidecar_tmp, sidecar)


def load_vae(path: str | os.PathLike[str], config: VaeConfig, data_fingerprint: str) -> Vae:
    """Loads a VAE saved by `save_vae`, after checking that it is the one requested.

    Args:
        path: weights file given to `save_vae`.
        config: the config the caller expects the model to have.
        data_fingerprint: fingerprint of the images the caller expects it trained on.

    Returns:
        The model.

    Raises:
        CheckpointError: a file is missing, truncated or corrupt, or the stored config or
            fingerprint differs from the one requested.
    """
    path, sidecar = Path(path), _sidecar(path)
    fix = f"Delete {path} and {sidecar} (or its cache directory) and refit the VAE."
    for file in (path, sidecar):
        if not file.is_file():
            raise CheckpointError(f"{file}: checkpoint file missing. {fix}")
    try:
        meta = json.loads(sidecar.read_text())
        stored_format = meta["format"]
        stored_config, stored_fp = meta["config"], meta["data_fingerprint"]
        n_bytes, sha = meta["weights_bytes"], meta["weights_sha256"]
    except (ValueError, KeyError, TypeError) as e:
        raise CheckpointError(f"{sidecar}: unreadable checkpoint metadata ({e!r}). {fix}") from e
    if stored_format != _FORMAT:
        raise CheckpointError(f"{sidecar}: format {stored_format!r}, expected {_FORMAT!r}. {fix}")
    wanted = _config_dict(config)
    diff = {
        k: (stored_config.get(k), wanted.get(k))
        for k in sorted(set(stored_config) | set(wanted))
        if stored_config.get(k) != wanted.get(k)
    }
    if diff:
        detail = ", ".join(f"{k}: saved {a!r}, requested {b!r}" for k, (a, b) in diff.items())
        raise CheckpointError(
            f"{path}: saved with a different VaeConfig ({detail}). Use the saved config, or "
            f"save to another path. {fix}"
        )
    if stored_fp != data_fingerprint:
        raise CheckpointError(
            f"{path}: trained on other data (fingerprint saved {stored_fp!r}, requested "
            f"{data_fingerprint!r}). Load the same images, or {fix[0].lower()}{fix[1:]}"
        )
    payload = path.read_bytes()
    if len(payload) != n_bytes or hashlib.sha256(payload).hexdigest() != sha:
        state = "truncated" if len(payload) < n_bytes else "corrupt"
        raise CheckpointError(
            f"{path}: weights file {state}: expected {n_bytes} bytes with sha256 {sha[:16]}…, "
            f"found {len(payload)} bytes. {fix}"
        )
    like = eqx.filter_eval_shape(Vae, config, key=jax.random.key(0))
    try:
        return eqx.tree_deserialise_leaves(path, like)
    except Exception as e:
        raise CheckpointError(f"{path}: cannot deserialise the weights ({e!r}). {fix}") from e


def fit_or_load_vae(
    cache_dir: str | os.PathLike[str],
    images: Float[np.ndarray | Array, "N D"],
    config: VaeConfig,
    *,
    key: PRNGKeyArray | None = None,
    progress: Progress | None = None,
) -> tuple[Vae, Path]:
    """Loads the VAE cached for these images, config and key, or fits and caches it.

    The cache lives in `cache_dir/vae-<hash>/` where the hash covers the config, the data
    fingerprint and the key, so any change refits instead of reusing a stale model. The
    fingerprint stored in its sidecar is `<data_fingerprint(images)>-key<hash of the key>`.
    A corrupt cache entry is not silently replaced: the error says which directory to delete.

    Args:
        cache_dir: directory of cached models (created when absent).
        images: training images, `[N, D]` in [0, 1].
        config: architecture and training settings.
        key: training key, as for `fit_vae`; `None` uses `jax.random.key(config.seed)`.
        progress: passed to `fit_vae` when fitting.

    Returns:
        vae: the model.
        path: its weights file.

    Raises:
        CheckpointError: a cached model exists but is corrupt; the message names it.
    """
    if key is None:
        key = jax.random.key(config.seed)
    fingerprint = data_fingerprint(images)
    key_data = np.asarray(jax.random.key_data(key)).tolist()
    spec = json.dumps(
        {"config": _config_dict(config), "data": fingerprint, "key": key_data}, sort_keys=True
    )
    entry = hashlib.sha256(spec.encode()).hexdigest()[:16]
    path = Path(cache_dir) / f"vae-{entry}" / _WEIGHTS
    cache_fp = f"{fingerprint}-key{hashlib.sha256(str(key_data).encode()).hexdigest()[:8]}"
    if path.exists() or _sidecar(path).exists():
        return load_vae(path, config, cache_fp), path
    vae, _ = fit_vae(images, config, key=key, progress=progress)
    save_vae(path, vae, config, cache_fp)
    return vae, path


def plot_digits(
    images: Float[np.ndarray | Array, "n D"],
    *,
    n_cols: int,
    ax: Any = None,
    title: str | None = None,
) -> Any:
    """Draws square grey images as one mosaic, `n_cols` per row.

    Args:
        images: `[n, side²]` in [0, 1].
        n_cols: images per row.
        ax: matplotlib axes, a new figure's when `None`.
        title: axes title.

    Returns:
        The axes.
    """
    if ax is None:
        from matplotlib.figure import Figure

        ax = Figure().subplots()
    images = np.asarray(images, np.float32)
    n, side = len(images), math.isqrt(images.shape[1])
    n_rows = -(-n // n_cols)
    mosaic = np.full((n_rows * (side + 1) + 1, n_cols * (side + 1) + 1), 0.25, np.float32)
    for i, image in enumerate(images.reshape(n, side, side)):
        r, c = divmod(i, n_cols)
        mosaic[1 + r * (side + 1) : (r + 1) * (side + 1), 1 + c * (side + 1) :][:, :side] = image
    ax.imshow(mosaic, cmap="gray_r", vmin=0.0, vmax=1.0, interpolation="nearest")
    ax.set_xticks([])
    ax.set_yticks([])
    if title is not None:
        ax.set_title(title)
    return ax


def vae_figure(
    vae: Vae,
    images: Float[np.ndarray | Array, "n D"],
    *,
    key: PRNGKeyArray,
    path: str | os.PathLike[str],
    n_cols: int = 10,
    n_rows: int = 2,
) -> Path:
    """Writes a PNG: images above their reconstructions (decoded mean latents), then samples.

    Args:
        vae: the model.
        images: at least `n_cols * n_rows` images, `[n, D]` in [0, 1]; the first are shown.
        key: key of the prior samples z ~ N(0, I).
        path: PNG file to write.
        n_cols: images per row.
        n_rows: rows of originals, of reconstructions, and of samples.

    Returns:
        The path written.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    n = n_cols * n_rows
    originals = jnp.asarray(np.asarray(images, np.float32)[:n])
    recons = jax.vmap(lambda x: vae.decode(vae.encode(x)))(originals)
    z = jax.random.normal(key, (n, vae.latent_dim))
    samples = jax.vmap(vae.decode)(z)
    fig = Figure(figsize=(n_cols * 0.6, 3 * n_rows * 0.6 + 1.2), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(3, 1)
    plot_digits(originals, n_cols=n_cols, ax=axes[0], title="images")
    plot_digits(recons, n_cols=n_cols, ax=axes[1], title="reconstructions")
    plot_digits(samples, n_cols=n_cols, ax=axes[2], title="prior samples")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    return path
