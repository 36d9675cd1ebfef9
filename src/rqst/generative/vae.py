"""Variational autoencoders of images: the configs, the two architectures and the ELBO's
terms (training: `vae_train`; the cache of fitted models: `vae_cache`; figures:
`vae_figures`).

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
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, PRNGKeyArray, Scalar

from rqst.errors import ConfigError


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
            raise ConfigError(
                f"ConvVaeConfig.image_size must be frame_size² × 3 = {self.frame_size**2 * 3}, "
                f"got {self.image_size}."
            )
        if self.decoder not in ("upsample", "transpose"):
            raise ConfigError(
                f"ConvVaeConfig.decoder must be 'upsample' or 'transpose', got {self.decoder!r}."
            )
        if self.frame_size % 2 ** len(self.channels) or not self.channels:
            raise ConfigError(
                f"ConvVaeConfig.frame_size ({self.frame_size}) must be divisible by "
                f"2^len(channels) = {2 ** len(self.channels)}."
            )
        if self.decoder == "transpose" and (self.frame_size, len(self.channels)) != (64, 4):
            raise ConfigError(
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


def config_dict(config: VaeConfig) -> dict[str, Any]:
    return json.loads(json.dumps(dataclasses.asdict(config)))
