"""The MDN-RNN of World Models (Ha & Schmidhuber 2018): an LSTM over (latent, action) that
predicts the next VAE latent as a mixture of Gaussians, K per latent dimension.

p(z_{t+1} | z_≤t, a_≤t) = Π_j Σ_k π_jk N(z_{t+1,j}; μ_jk, σ_jk²), where (π, μ, σ) are read
from the LSTM's hidden state h_{t+1} after it consumed [z_t, a_t]. A temperature τ scales
the mixture logits by 1/τ and the variances by τ, as World Models samples its dreams.
Training, as the model is used (from an episode's reset, for hundreds of steps):
truncated backpropagation through whole episodes. Each of `batch_size` streams walks
through one training episode in consecutive windows of `seq_len` steps, the LSTM state
(h, c) carried from one window to the next without gradient and zeros only at the
episode's start; a stream that reaches its episode's end takes a fresh one
(`windows="random"`: windows cut at random offsets, each from a zero state). Latents are
sampled from the VAE's posterior per window (as World Models does; or its means). An
optional head reads the car's speed from h (`speed_weight`), so the state is made to
carry it. Chunks of steps between saved training states, so a killed fit resumes.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, Float, PRNGKeyArray, Scalar

from rqst.errors import ConfigError, NonFiniteError
from rqst.generative.checkpoint import clear_train_state, load_train_state, save_train_state
from rqst.generative.vae import data_fingerprint

Progress = Callable[[int, Mapping[str, float]], None]
LOG_2PI = float(np.log(2 * np.pi))
SPEED_SCALE = 50.0
"""Speeds are divided by this for the speed head's squared error (the competent driver's
cruising speed is about 1.5 of it)."""


@dataclass(frozen=True)
class MdnRnnConfig:
    """Shape and training of the MDN-RNN."""

    latent_dim: int = 32
    """Size of the VAE latent it predicts."""
    action_dim: int = 3
    """Size of an action."""
    hidden: int = 256
    """LSTM units."""
    n_mixtures: int = 5
    """Gaussians per latent dimension."""
    temperature: float = 1.0
    """τ of sampled and λ = ∞ rollouts (logits / τ, variances × τ)."""
    seq_len: int = 32
    """Steps per training window."""
    batch_size: int = 16
    """Windows per Adam step."""
    lr: float = 1e-3
    """Adam learning rate."""
    grad_clip: float = 1.0
    """Global gradient-norm clip."""
    n_steps: int = 2000
    """Adam steps."""
    steps_per_chunk: int = 100
    """Steps between progress reports and saved training states."""
    seed: int = 0
    """Seed of the init and of the windows drawn."""
    residual: bool = False
    """Component means relative to the current latent (μ_jk = z_tj + head output), so an
    untrained or unsure model predicts "no change" rather than the data mean."""
    sample_latents: bool = True
    """Train on latents sampled from the VAE posterior per window (World Models) instead
    of its means."""
    windows: Literal["episodes", "random"] = "episodes"
    """`episodes`: truncated backpropagation through whole episodes (consecutive windows,
    (h, c) carried across them, zeros only at an episode's start), so every LSTM state the
    model meets when used from a reset is one it was trained from; `random`: windows from
    random offsets, each from a zero state."""
    speed_weight: float = 0.0
    """Weight of an auxiliary squared error of the car's speed (÷ `SPEED_SCALE`) read
    linearly from h_{t+1}; 0 leaves the head out. Needs the episodes' speeds."""

    def __post_init__(self) -> None:
        if min(self.latent_dim, self.action_dim, self.hidden, self.n_mixtures) < 1:
            raise ConfigError("MdnRnnConfig sizes must be >= 1.")
        if self.temperature <= 0:
            raise ConfigError(f"MdnRnnConfig.temperature must be > 0, got {self.temperature}.")
        if self.seq_len < 1 or self.batch_size < 1 or self.n_steps < 1:
            raise ConfigError("MdnRnnConfig.seq_len, batch_size and n_steps must be >= 1.")
        if self.windows not in ("episodes", "random"):
            raise ConfigError(
                f"MdnRnnConfig.windows must be 'episodes' or 'random', got {self.windows!r}."
            )
        if not self.speed_weight >= 0:
            raise ConfigError(f"MdnRnnConfig.speed_weight must be >= 0, got {self.speed_weight}.")


class Lstm(eqx.Module):
    """A standard LSTM cell (gates i, f, g, o; forget bias 1 at init) whose input
    projection can be applied to a whole sequence at once, outside the time loop."""

    weight_ih: Float[Array, "4H I"]
    weight_hh: Float[Array, "4H H"]
    bias: Float[Array, " 4H"]

    def __init__(self, in_dim: int, hidden: int, *, key: PRNGKeyArray):
        k1, k2 = jax.random.split(key)
        bound = 1.0 / np.sqrt(hidden)
        self.weight_ih = jax.random.uniform(k1, (4 * hidden, in_dim), minval=-bound, maxval=bound)
        self.weight_hh = jax.random.uniform(k2, (4 * hidden, hidden), minval=-bound, maxval=bound)
        self.bias = jnp.zeros(4 * hidden).at[hidden : 2 * hidden].set(1.0)

    @property
    def hidden(self) -> int:
        return self.weight_hh.shape[1]

    def project(self, x: Float[Array, "... I"]) -> Float[Array, "... 4H"]:
        """W_ih x + b, for any leading axes."""
        return x @ self.weight_ih.T + self.bias

    def step(
        self, projected: Float[Array, " 4H"], state: tuple[Array, Array]
    ) -> tuple[Array, Array]:
        """(h, c) after one input whose projection is `projected`."""
        h, c = state
        i, f, g, o = jnp.split(projected + self.weight_hh @ h, 4)
        c = jax.nn.sigmoid(f) * c + jax.nn.sigmoid(i) * jnp.tanh(g)
        h = jax.nn.sigmoid(o) * jnp.tanh(c)
        return h, c


class Mixture(eqx.Module):
    """Per latent dimension j: mixture logits, means and log standard deviations [d, K]."""

    logits: Float[Array, "d K"]
    mu: Float[Array, "d K"]
    log_sigma: Float[Array, "d K"]

    def tempered(self, temperature: float) -> Mixture:
        """Logits / τ and σ·√τ."""
        return Mixture(
            self.logits / temperature, self.mu, self.log_sigma + 0.5 * jnp.log(temperature)
        )

    def log_prob(self, z: Float[Array, " d"]) -> Scalar:
        """log p(z) = Σ_j logsumexp_k [log π_jk + log N(z_j; μ_jk, σ_jk²)]."""
        log_pi = jax.nn.log_softmax(self.logits, axis=-1)
        zs = (z[:, None] - self.mu) * jnp.exp(-self.log_sigma)
        log_n = -0.5 * (zs**2 + LOG_2PI) - self.log_sigma
        return jnp.sum(jax.nn.logsumexp(log_pi + log_n, axis=-1))

    def mean(self, weights: Float[Array, "d K"] | None = None) -> Float[Array, " d"]:
        """Σ_k w_jk μ_jk, with w the mixture's own weights unless given."""
        w = jax.nn.softmax(self.logits, axis=-1) if weights is None else weights
        return jnp.sum(w * self.mu, axis=-1)

    def mode_mean(self) -> Float[Array, " d"]:
        """μ of each dimension's most probable component (the τ → 0 prediction)."""
        k = jnp.argmax(self.logits, axis=-1)
        return jnp.take_along_axis(self.mu, k[:, None], axis=-1)[:, 0]

    def sample(self, key: PRNGKeyArray) -> Float[Array, " d"]:
        k_comp, k_noise = jax.random.split(key)
        k = jax.random.categorical(k_comp, self.logits, axis=-1)
        mu = jnp.take_along_axis(self.mu, k[:, None], axis=-1)[:, 0]
        sigma = jnp.exp(jnp.take_along_axis(self.log_sigma, k[:, None], axis=-1)[:, 0])
        return mu + sigma * jax.random.normal(k_noise, mu.shape)


class MdnRnn(eqx.Module):
    """LSTM over [z_t, a_t] → (h, c); the mixture of z_{t+1} from h."""

    lstm: Lstm
    head: eqx.nn.Linear
    speed_head: eqx.nn.Linear | None
    latent_dim: int = eqx.field(static=True)
    n_mixtures: int = eqx.field(static=True)
    residual: bool = eqx.field(static=True)

    def __init__(self, config: MdnRnnConfig, *, key: PRNGKeyArray):
        k1, k2, k3 = jax.random.split(key, 3)
        self.lstm = Lstm(config.latent_dim + config.action_dim, config.hidden, key=k1)
        out = 3 * config.latent_dim * config.n_mixtures
        self.head = eqx.nn.Linear(config.hidden, out, key=k2)
        self.speed_head = (
            eqx.nn.Linear(config.hidden, 1, key=k3) if config.speed_weight > 0 else None
        )
        self.latent_dim, self.n_mixtures = config.latent_dim, config.n_mixtures
        self.residual = config.residual

    def initial_state(self) -> tuple[Array, Array]:
        h = jnp.zeros(self.lstm.hidden)
        return h, h

    def mixture(self, h: Float[Array, " H"], z: Float[Array, " d"]) -> Mixture:
        """The mixture of the next latent read from hidden state h after consuming z."""
        out = self.head(h).reshape(3, self.latent_dim, self.n_mixtures)
        mu = out[1] + z[:, None] if self.residual else out[1]
        return Mixture(out[0], mu, jnp.clip(out[2], -7.0, 3.0))

    def step(
        self, state: tuple[Array, Array], z: Float[Array, " d"], a: Float[Array, " a"]
    ) -> tuple[tuple[Array, Array], Mixture]:
        """Consumes (z_t, a_t); returns the new state and the mixture of z_{t+1}."""
        state = self.lstm.step(self.lstm.project(jnp.concatenate([z, a])), state)
        return state, self.mixture(state[0], z)

    def states(
        self, z: Float[Array, "T d"], a: Float[Array, "T a"], state: tuple[Array, Array] | None
    ) -> tuple[Float[Array, "T H"], Float[Array, "T H"]]:
        """(h_{t+1}, c_{t+1}) after each (z_t, a_t), from `state` (zeros if None)."""
        projected = self.lstm.project(jnp.concatenate([z, a], axis=-1))

        def one(s, p):
            s = self.lstm.step(p, s)
            return s, s

        return jax.lax.scan(one, self.initial_state() if state is None else state, projected)[1]

    def hidden_states(
        self, z: Float[Array, "T d"], a: Float[Array, "T a"], state: tuple[Array, Array] | None
    ) -> Float[Array, "T H"]:
        """h_{t+1} after each (z_t, a_t), from `state` (zeros if None)."""
        return self.states(z, a, state)[0]

    def dream(
        self,
        state: tuple[Array, Array],
        z0: Float[Array, " d"],
        actions: Float[Array, "T a"],
        temperature: float = 1.0,
        key: PRNGKeyArray | None = None,
    ) -> Float[Array, "T d"]:
        """The open-loop prediction of z_1..z_T from LSTM state `state` and latent z0 under
        `actions`: each step's tempered mixture mean, or a sample from it if `key` is given."""

        def one(carry, x):
            state, z = carry
            a, t = x
            state, mix = self.step(state, z, a)
            mix = mix.tempered(temperature)
            z = mix.mean() if key is None else mix.sample(jax.random.fold_in(key, t))
            return (state, z), z

        steps = jnp.arange(actions.shape[0])
        return jax.lax.scan(one, (state, z0), (actions, steps))[1]

    def sequence_log_prob(
        self, z: Float[Array, "T1 d"], a: Float[Array, "T a"]
    ) -> Float[Array, " T"]:
        """log p(z_{t+1} | z_≤t, a_≤t) for t = 0..T−1, the LSTM starting from zeros."""
        return self.step_log_probs(self.hidden_states(z[:-1], a, None), z)

    def step_log_probs(
        self, hs: Float[Array, "T H"], z: Float[Array, "T1 d"]
    ) -> Float[Array, " T"]:
        """log p(z_{t+1}) of each step, read from the hidden state h_{t+1} after z_t."""
        return jax.vmap(lambda h, zp, zn: self.mixture(h, zp).log_prob(zn))(hs, z[:-1], z[1:])

    def speed(self, h: Float[Array, " H"]) -> Scalar:
        """The car's speed read from hidden state h (needs the speed head)."""
        if self.speed_head is None:
            raise ValueError("This MDN-RNN has no speed head (MdnRnnConfig.speed_weight = 0).")
        return self.speed_head(h)[0] * SPEED_SCALE


class Data(NamedTuple):
    """Training episodes, on device: VAE posteriors [E, T + 1, d], actions [E, T, a] and
    speeds [E, T + 1] (zeros when not given)."""

    mu: Array
    logvar: Array
    actions: Array
    speeds: Array


class Streams(NamedTuple):
    """Where each of the batch's streams is (`windows="episodes"`): its episode, the step
    its next window starts at, and the LSTM state there."""

    episode: Array
    """[B] int32"""
    offset: Array
    """[B] int32"""
    h: Array
    """[B, H]"""
    c: Array
    """[B, H]"""


class Batch(NamedTuple):
    """One Adam step's windows: latents [B, L + 1, d], actions [B, L, a], speeds after each
    action [B, L], which targets are real steps [B, L], and the LSTM state each starts from."""

    z: Array
    a: Array
    speeds: Array
    mask: Array
    state: tuple[Array, Array]


def _gather(data: Data, ep: Array, start: Array, length: int, key: PRNGKeyArray, sample: bool):
    """Windows of `length` steps from (episode, start) pairs; steps past an episode's end
    are clamped to it and masked out."""
    n_steps = data.actions.shape[1]
    t = start[:, None] + jnp.arange(length + 1)[None]
    valid = t[:, 1:] <= n_steps
    t = jnp.minimum(t, n_steps)
    z_mu, z_lv = data.mu[ep[:, None], t], data.logvar[ep[:, None], t]
    z = z_mu + jnp.exp(0.5 * z_lv) * jax.random.normal(key, z_mu.shape) if sample else z_mu
    a = data.actions[ep[:, None], jnp.minimum(t[:, :-1], n_steps - 1)]
    return z, a, data.speeds[ep[:, None], t[:, 1:]], valid.astype(jnp.float32)


def _window_batch(
    data: Data, key: PRNGKeyArray, batch: int, length: int, sample: bool, hidden: int
) -> Batch:
    """`windows="random"`: windows from random offsets, each from a zero LSTM state."""
    k_ep, k_start, k_eps = jax.random.split(key, 3)
    n_ep, n_steps = data.actions.shape[0], data.actions.shape[1]
    ep = jax.random.randint(k_ep, (batch,), 0, n_ep)
    start = jax.random.randint(k_start, (batch,), 0, n_steps - length + 1)
    z, a, v, mask = _gather(data, ep, start, length, k_eps, sample)
    zeros = jnp.zeros((batch, hidden))
    return Batch(z, a, v, mask, (zeros, zeros))


def init_streams(model: MdnRnn, data: Data, batch: int, length: int, key: PRNGKeyArray) -> Streams:
    """`batch` streams, each on a random episode at a random window boundary, its LSTM
    state unrolled there from the episode's start on the posterior means (so the streams
    do not all reach their episodes' ends together, and no state is ever a zero one
    mid-episode)."""
    k_ep, k_at = jax.random.split(key)
    n_ep, n_steps = data.actions.shape[0], data.actions.shape[1]
    n_windows = -(-n_steps // length)
    ep = jax.random.randint(k_ep, (batch,), 0, n_ep)
    offset = jax.random.randint(k_at, (batch,), 0, n_windows) * length

    def state_at(e: Array, off: Array) -> tuple[Array, Array]:
        hs, cs = model.states(data.mu[e, :-1], data.actions[e], None)
        h0, c0 = model.initial_state()
        hs = jnp.concatenate([h0[None], hs])
        cs = jnp.concatenate([c0[None], cs])
        return hs[off], cs[off]

    h, c = jax.vmap(state_at)(ep, offset)
    return Streams(ep.astype(jnp.int32), offset.astype(jnp.int32), h, c)


def stream_batch(
    streams: Streams, data: Data, key: PRNGKeyArray, length: int, sample: bool
) -> Batch:
    """`windows="episodes"`: each stream's next window, from its carried state."""
    z, a, v, mask = _gather(data, streams.episode, streams.offset, length, key, sample)
    return Batch(z, a, v, mask, (streams.h, streams.c))


def advance_streams(
    streams: Streams,
    last: tuple[Array, Array],
    data: Data,
    length: int,
    key: PRNGKeyArray,
) -> Streams:
    """The streams after a window whose final LSTM states are `last` (taken without
    gradient): one window on, or, past its episode's end, at the start of a random
    episode with zero state."""
    n_ep, n_steps = data.actions.shape[0], data.actions.shape[1]
    offset = streams.offset + length
    done = offset >= n_steps
    fresh = jax.random.randint(key, streams.episode.shape, 0, n_ep).astype(jnp.int32)
    h, c = jax.tree.map(jax.lax.stop_gradient, last)
    keep = (~done)[:, None]
    return Streams(
        episode=jnp.where(done, fresh, streams.episode),
        offset=jnp.where(done, 0, offset).astype(jnp.int32),
        h=jnp.where(keep, h, 0.0),
        c=jnp.where(keep, c, 0.0),
    )


def _optimizer(config: MdnRnnConfig) -> optax.GradientTransformation:
    return optax.chain(optax.clip_by_global_norm(config.grad_clip), optax.adam(config.lr))


def window_loss(model: MdnRnn, batch: Batch, config: MdnRnnConfig):
    """The batch's mean negative log-likelihood per latent dimension over real steps, plus
    `speed_weight` × the speed head's squared error; the NLL and each window's final
    (h, c) as auxiliary outputs."""

    def one(z, a, v, m, h0, c0):
        hs, cs = model.states(z[:-1], a, (h0, c0))
        logp = model.step_log_probs(hs, z)
        sq = (
            jnp.zeros_like(logp)
            if model.speed_head is None
            else (jax.vmap(model.speed)(hs) - v) ** 2 / SPEED_SCALE**2
        )
        return jnp.sum(logp * m), jnp.sum(sq * m), jnp.sum(m), (hs[-1], cs[-1])

    h0, c0 = batch.state
    logp, sq, n, last = jax.vmap(one)(batch.z, batch.a, batch.speeds, batch.mask, h0, c0)
    n_total = jnp.maximum(jnp.sum(n), 1.0)
    nll = -jnp.sum(logp) / n_total / config.latent_dim
    return nll + config.speed_weight * jnp.sum(sq) / n_total, (nll, last)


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
        batch = _window_batch(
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
    speeds: Float[np.ndarray, "E T1"] | None = None,
    progress: Progress | None = None,
    checkpoint: Path | None = None,
) -> tuple[MdnRnn, dict[str, np.ndarray]]:
    """Fits the MDN-RNN on episodes of VAE posteriors (mean, log-variance) and actions.

    Args:
        mu, logvar: the VAE posterior of every frame of E equal-length episodes.
        actions: the actions between them.
        config: shape and training.
        speeds: the car's speed at every frame, for the speed head (`speed_weight` > 0).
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
    if config.speed_weight > 0 and speeds is None:
        raise ConfigError(
            "fit_mdnrnn: MdnRnnConfig.speed_weight > 0 needs the episodes' speeds; pass "
            "speeds=, or set speed_weight to 0."
        )
    used_speeds = speeds if config.speed_weight > 0 else None
    data = Data(
        jnp.asarray(mu, jnp.float32),
        jnp.asarray(logvar, jnp.float32),
        jnp.asarray(actions, jnp.float32),
        jnp.zeros(mu.shape[:2], jnp.float32)
        if used_speeds is None
        else jnp.asarray(used_speeds, jnp.float32),
    )
    key = jax.random.key(config.seed)
    init_key, stream_key, key = jax.random.split(key, 3)
    model = MdnRnn(config, key=init_key)
    streams = init_streams(model, data, config.batch_size, config.seq_len, stream_key)
    params, static = eqx.partition(model, eqx.is_array)
    opt_state = _optimizer(config).init(params)
    done, losses = 0, np.zeros(0, np.float32)
    arrays = (mu, logvar, actions) if used_speeds is None else (mu, logvar, actions, used_speeds)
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
