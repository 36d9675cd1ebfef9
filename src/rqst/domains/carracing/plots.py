"""Figures of the Car Racing domain: GIFs of frame sequences."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image


def write_gif(frames: np.ndarray, path: Path, *, scale: int = 4, every: int = 2) -> Path:
    """Writes frames [T, S, S, 3] (uint8) as a GIF, each enlarged `scale`× (nearest
    neighbour) and every `every`-th frame kept, at the env's 50 frames/s."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    kept = np.asarray(frames, np.uint8)[::every]
    big = kept.repeat(scale, axis=1).repeat(scale, axis=2)
    images = [Image.fromarray(f) for f in big]
    images[0].save(path, save_all=True, append_images=images[1:], duration=20 * every, loop=0)
    return path


def dream(
    rnn: Any,
    z: np.ndarray,
    actions: np.ndarray,
    start: int,
    length: int,
    *,
    temperature: float,
    key: Any,
    sample: bool = False,
) -> np.ndarray:
    """The MDN-RNN's open-loop prediction of latents start+1 .. start+length from the real
    latents up to `start` (which set the LSTM state) and the real actions after it: the
    mixture mean at `temperature` (or a sample from it). Returns [length, d]."""
    import equinox as eqx
    import jax.numpy as jnp

    zs, acts = jnp.asarray(z, jnp.float32), jnp.asarray(actions, jnp.float32)
    state = rnn.initial_state()
    if start > 0:
        hs, cs = rnn.states(zs[:start], acts[:start], None)
        state = (hs[-1], cs[-1])
    dreamed = eqx.filter_jit(rnn.dream)(
        state, zs[start], acts[start : start + length], temperature, key if sample else None
    )
    return np.asarray(dreamed)


def _strip(ax: Any, frames: np.ndarray, title: str) -> None:
    ax.imshow(np.concatenate(list(frames), axis=1), interpolation="nearest")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title(title, fontsize=9, loc="left")


def world_model_figure(
    vae: Any,
    rnn: Any,
    episodes: list[Any],
    latents_mu: np.ndarray,
    path: Path,
    *,
    start: int = 10,
    length: int = 50,
    every: int = 5,
    temperature: float = 1.0,
) -> Path:
    """One PNG to judge the world model by eye: held-out frames over their VAE
    reconstructions; a held-out rollout over its reconstruction and the MDN-RNN's 50-step
    open-loop dream from the same start and actions; frames of each label class."""
    import jax
    import jax.numpy as jnp
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from rqst.domains.carracing.env import CLASS_NAMES

    size = episodes[0].frames.shape[1]

    def decode(z: np.ndarray) -> np.ndarray:
        x = np.asarray(jax.vmap(vae.decode)(jnp.asarray(z)))
        return (np.clip(x, 0, 1) * 255).astype(np.uint8).reshape(len(z), size, size, 3)

    rng = np.random.default_rng(0)
    picks = [
        (e, int(rng.integers(0, len(episodes[e].frames))))
        for e in rng.integers(0, len(episodes), 8)
    ]
    real = np.stack([episodes[e].frames[t] for e, t in picks])
    recon = decode(np.stack([latents_mu[e][t] for e, t in picks]))
    ep = episodes[0]
    length = min(length, len(ep.actions) - start)
    idx = np.arange(start + every, start + length + 1, every)
    dreamed = dream(
        rnn,
        latents_mu[0],
        ep.actions,
        start,
        length,
        temperature=temperature,
        key=jax.random.key(0),
    )
    rows = [
        (real, "held-out frames"),
        (recon, "their VAE reconstructions"),
        (ep.frames[idx], f"a held-out rollout, every {every}th step after step {start}"),
        (decode(latents_mu[0][idx]), "its VAE reconstruction"),
        (
            decode(dreamed[idx - start - 1]),
            f"the MDN-RNN's open-loop dream (τ = {temperature:g}, "
            "mixture mean), same start and actions",
        ),
    ]
    for c, name in enumerate(CLASS_NAMES):
        frames = [e.frames[t + 1] for e in episodes for t in np.flatnonzero(e.labels == c)]
        if frames:
            chosen = rng.choice(len(frames), size=min(8, len(frames)), replace=False)
            rows.append((np.stack([frames[i] for i in chosen]), f"labelled {name}"))
    fig = Figure(figsize=(12, 1.5 * len(rows)), layout="constrained")
    FigureCanvasAgg(fig)
    for ax, (frames, title) in zip(fig.subplots(len(rows), 1), rows, strict=True):
        _strip(ax, frames, title)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    return path


def dream_gif(
    vae: Any,
    rnn: Any,
    episode: Any,
    mu: np.ndarray,
    path: Path,
    *,
    start: int = 10,
    length: int = 50,
    temperature: float = 1.0,
) -> Path:
    """A GIF of a real rollout (left) beside the MDN-RNN's open-loop dream of it (right)."""
    import jax
    import jax.numpy as jnp

    length = min(length, len(episode.actions) - start)
    dreamed = dream(
        rnn, mu, episode.actions, start, length, temperature=temperature, key=jax.random.key(0)
    )
    size = episode.frames.shape[1]
    x = np.asarray(jax.vmap(vae.decode)(jnp.asarray(dreamed)))
    dreamed_frames = (np.clip(x, 0, 1) * 255).astype(np.uint8).reshape(length, size, size, 3)
    real = episode.frames[start + 1 : start + length + 1]
    gap = np.full((length, size, 2, 3), 255, np.uint8)
    return write_gif(np.concatenate([real, gap, dreamed_frames], axis=2), path, every=1)
