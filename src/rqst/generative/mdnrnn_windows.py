"""The MDN-RNN's training windows, drawn as the model is used (from an episode's reset, for
hundreds of steps): truncated backpropagation through whole episodes.

Each of `batch_size` streams walks through one training episode in consecutive windows of
`seq_len` steps, the LSTM state (h, c) carried from one window to the next without
gradient and zeros only at the episode's start; a stream that reaches its episode's end
takes a fresh one (`windows="random"`: windows cut at random offsets, each from a zero
state). Latents are sampled from the VAE's posterior per window (as World Models does; or
its means).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, PRNGKeyArray

from rqst.generative.mdnrnn import MdnRnn


class Data(NamedTuple):
    """Training episodes, on device: VAE posteriors [E, T + 1, d], actions [E, T, a] and
    the auxiliary target at every frame [E, T + 1] (zeros when not given)."""

    mu: Array
    logvar: Array
    actions: Array
    aux: Array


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
    """One Adam step's windows: latents [B, L + 1, d], actions [B, L, a], the auxiliary
    target after each action [B, L], which targets are real steps [B, L], and the LSTM
    state each starts from."""

    z: Array
    a: Array
    aux: Array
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
    return z, a, data.aux[ep[:, None], t[:, 1:]], valid.astype(jnp.float32)


def window_batch(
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
