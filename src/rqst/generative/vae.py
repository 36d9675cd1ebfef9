"""An MLP variational autoencoder for 28×28 images, its training, caching and figure.

The VAE gives MNIST images the small latent space (8-d by default) in which ReQueST
synthesises queries; the reward model and the simulated kNN user both read latents.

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

_FORMAT = "rqst-vae-v1"
_WEIGHTS = "vae.eqx"

Progress = Callable[[int, Mapping[str, float]], None]


class CheckpointError(ValueError):
    """A saved VAE that does not match the request or cannot be read: the message says why."""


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

    encoder: _Mlp
    decoder: _Mlp
    latent_dim: int = eqx.field(static=True)

    def __init__(self, config: VaeConfig, *, key: PRNGKeyArray):
        enc_key, dec_key = jax.random.split(key)
        self.latent_dim = config.latent_dim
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
    optimiser = optax.adam(lr)

    def step(carry, _):
        params, opt_state, key = carry
        key, batch_key, elbo_key = jax.random.split(key, 3)
        idx = jax.random.randint(batch_key, (batch_size,), 0, images.shape[0])

        def loss_fn(p):
            return _batch_loss(eqx.combine(p, static), images[idx], elbo_key)

        (_, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
        updates, opt_state = optimiser.update(grads, opt_state, params)
        params = eqx.apply_updates(params, updates)
        return (params, opt_state, key), metrics

    (params, opt_state, key), metrics = jax.lax.scan(
        step, (params, opt_state, key), None, length=n_steps
    )
    return params, opt_state, key, metrics


def fit_vae(
    images: Float[np.ndarray | Array, "N D"],
    config: VaeConfig,
    *,
    key: PRNGKeyArray | None = None,
    progress: Progress | None = None,
) -> tuple[Vae, dict[str, np.ndarray]]:
    """Fits a VAE by maximising the ELBO with Adam on uniformly drawn minibatches.

    Steps run in compiled chunks of `config.steps_per_chunk` (a `lax.scan` of one fused
    loss-grad-update step); the chunking does not change the result.

    Args:
        images: training images, `[N, D]` in [0, 1].
        config: architecture and training settings.
        key: key of the init and of every minibatch and sample; `None` uses
            `jax.random.key(config.seed)`.
        progress: called after every chunk as `progress(step, metrics)` with the chunk's mean
            `loss` (−ELBO per image, nats), `recon`, `kl` and `elapsed_s`.

    Returns:
        vae: the fitted model.
        history: per-step arrays `loss`, `recon`, `kl` of shape `[n_steps]` (minibatch values).
    """
    if key is None:
        key = jax.random.key(config.seed)
    images = jnp.asarray(images, jnp.float32)
    if images.ndim != 2 or images.shape[1] != config.image_size:
        raise ValueError(
            f"fit_vae: expected images of shape [N, {config.image_size}], found "
            f"{list(images.shape)}; flatten the images or set VaeConfig.image_size."
        )
    init_key, key = jax.random.split(key)
    params, static, opt_state = _init_train_state(config, init_key)
    history: dict[str, list[np.ndarray]] = {"loss": [], "recon": [], "kl": []}
    start, done = time.perf_counter(), 0
    while done < config.n_steps:
        n = min(config.steps_per_chunk, config.n_steps - done)
        params, opt_state, key, metrics = _train_chunk(
            params, static, opt_state, key, images, config.lr, n, config.batch_size
        )
        done += n
        for name in history:
            history[name].append(np.asarray(metrics[name]))
        if progress is not None:
            summary = {name: float(np.mean(history[name][-1])) for name in history}
            progress(done, {**summary, "elapsed_s": time.perf_counter() - start})
    return eqx.combine(params, static), {k: np.concatenate(v) for k, v in history.items()}


@eqx.filter_jit
def _mean_elbo_terms(vae: Vae, images: Float[Array, "N D"], key: PRNGKeyArray):
    keys = jax.random.split(key, images.shape[0])
    log_lik, kl = jax.vmap(lambda x, k: vae.elbo_terms(x, key=k))(images, keys)
    return -jnp.mean(log_lik), jnp.mean(kl)


def evaluate_vae(
    vae: Vae, images: Float[np.ndarray | Array, "N D"], *, key: PRNGKeyArray
) -> dict[str, float]:
    """Returns the mean `loss` (−ELBO), `recon` (−E_q log p(x|z)) and `kl` per image, in nats.

    Args:
        vae: the model.
        images: `[N, D]` in [0, 1].
        key: key of the one reparameterised sample per image.
    """
    recon, kl = _mean_elbo_terms(vae, jnp.asarray(images, jnp.float32), key)
    return {"loss": float(recon + kl), "recon": float(recon), "kl": float(kl)}


def data_fingerprint(images: np.ndarray | Array) -> str:
    """Returns a short sha256 of the images' float32 bytes and shape, to key caches."""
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
