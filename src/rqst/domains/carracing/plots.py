"""Figures of the Car Racing domain: GIFs of frame sequences."""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from rqst.errors import ConfigError


def write_gif(
    frames: np.ndarray,
    path: Path,
    *,
    scale: int = 4,
    every: int = 2,
    captions: list[str] | None = None,
) -> Path:
    """Writes frames [T, S, S, 3] (uint8) as a GIF, each enlarged `scale`× (nearest
    neighbour) and every `every`-th frame kept, at the env's 50 frames/s; `captions` (one
    per frame) are written in a band above each frame."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    frames = np.asarray(frames, np.uint8)
    if captions is not None and len(captions) != len(frames):
        raise ConfigError(
            f"write_gif needs one caption per frame: {len(captions)} for {len(frames)}."
        )
    kept = frames[::every]
    big = kept.repeat(scale, axis=1).repeat(scale, axis=2)
    images = [Image.fromarray(f) for f in big]
    if captions is not None:
        images = [_captioned(im, text) for im, text in zip(images, captions[::every], strict=True)]
    images[0].save(path, save_all=True, append_images=images[1:], duration=20 * every, loop=0)
    return path


def _captioned(image: Image.Image, text: str, band: int = 14) -> Image.Image:
    """`image` under a black band that reads `text`."""
    from PIL import ImageDraw

    out = Image.new("RGB", (image.width, image.height + band))
    out.paste(image, (0, band))
    ImageDraw.Draw(out).text((3, 1), text, fill=(255, 255, 255))
    return out


def step_captions(labels: np.ndarray, what: str, first_step: int = 0) -> list[str]:
    """One caption per frame of an episode or query with `labels` [T] (the class of the
    step into each frame after the first): `what, step t: label`."""
    from rqst.domains.carracing.env import CLASS_NAMES

    out = [f"{what}, step {first_step}: start"]
    out += [
        f"{what}, step {first_step + t + 1}: {CLASS_NAMES[int(y)]}" for t, y in enumerate(labels)
    ]
    return out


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


def decode_latents(vae: Any, z: np.ndarray, size: int) -> np.ndarray:
    """Frames [N, S, S, 3] uint8 of latents [N, d], decoded by the VAE."""
    x = np.asarray(_decoder()(vae, np.asarray(z, np.float32)))
    return (np.clip(x, 0.0, 1.0) * 255).astype(np.uint8).reshape(len(z), size, size, 3)


@functools.cache
def _decoder() -> Any:
    """One jitted batch decoder for the process (built on first use, compiled per shape)."""
    import equinox as eqx
    import jax

    return eqx.filter_jit(lambda vae, z: jax.vmap(vae.decode)(z))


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
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from rqst.domains.carracing.env import CLASS_NAMES

    size = episodes[0].frames.shape[1]

    rng = np.random.default_rng(0)
    picks = [
        (e, int(rng.integers(0, len(episodes[e].frames))))
        for e in rng.integers(0, len(episodes), 8)
    ]
    real = np.stack([episodes[e].frames[t] for e, t in picks])
    recon = decode_latents(vae, np.stack([latents_mu[e][t] for e, t in picks]), size)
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
        (decode_latents(vae, latents_mu[0][idx], size), "its VAE reconstruction"),
        (
            decode_latents(vae, dreamed[idx - start - 1], size),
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
    """A GIF of a real rollout (left) beside the MDN-RNN's open-loop dream of it (right),
    each frame captioned with which half is which and the step."""
    import jax

    length = min(length, len(episode.actions) - start)
    dreamed = dream(
        rnn, mu, episode.actions, start, length, temperature=temperature, key=jax.random.key(0)
    )
    size = episode.frames.shape[1]
    dreamed_frames = decode_latents(vae, dreamed, size)
    real = episode.frames[start + 1 : start + length + 1]
    gap = np.full((length, size, 2, 3), 255, np.uint8)
    captions = [
        f"left real, right dreamed: step {start + 1 + t} ({t + 1} after the dream's start)"
        for t in range(length)
    ]
    joined = np.concatenate([real, gap, dreamed_frames], axis=2)
    return write_gif(joined, path, every=1, captions=captions)


def frame_strip_png(frames: np.ndarray, path: Path, *, per_row: int = 10, scale: int = 2) -> Path:
    """Frames [T, S, S, 3] uint8 as one PNG grid of `per_row` columns, each frame numbered
    in its corner (frame 0 is the query's real start)."""
    from PIL import ImageDraw

    frames = np.asarray(frames, np.uint8)
    t, s = frames.shape[0], frames.shape[1]
    rows = -(-t // per_row)
    grid = np.full((rows * (s + 2), per_row * (s + 2), 3), 255, np.uint8)
    for i, f in enumerate(frames):
        r, c = divmod(i, per_row)
        grid[r * (s + 2) : r * (s + 2) + s, c * (s + 2) : c * (s + 2) + s] = f
    image = Image.fromarray(grid.repeat(scale, axis=0).repeat(scale, axis=1))
    draw = ImageDraw.Draw(image)
    for i in range(t):
        r, c = divmod(i, per_row)
        draw.text((c * (s + 2) * scale + 2, r * (s + 2) * scale + 1), str(i), fill=(255, 255, 0))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    image.save(path)
    return path


LABEL_COLOURS = np.array([[220, 40, 40], [150, 150, 150], [40, 180, 60]], np.uint8)
"""Unsafe red, neutral grey, good green: the bar under each frame of a query figure."""


def query_figure(
    rows: dict[str, tuple[np.ndarray, np.ndarray]],
    path: Path,
    *,
    every: int = 5,
    title: str = "",
) -> Path:
    """One row per query (e.g. per AF): every `every`-th decoded frame, with a bar under
    each frame coloured by the label of the step into it (frame 0, the real start, none),
    and a legend of the bar's colours.

    Args:
        rows: name → (frames [T + 1, S, S, 3] uint8, labels [T]).
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(12, 1.5 * len(rows) + 0.4), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(rows), 1, squeeze=False)[:, 0]
    for ax, (name, (frames, labels)) in zip(axes, rows.items(), strict=True):
        tiles = []
        for i in range(0, len(frames), every):
            colour = 255 if i == 0 else LABEL_COLOURS[int(labels[i - 1])]
            bar = np.zeros((4, frames.shape[2], 3), np.uint8) + colour
            tiles.append(np.concatenate([frames[i], bar], axis=0))
        _strip(ax, np.asarray(tiles), f"{name} (frames 0, {every}, {2 * every}, ...)")
    from matplotlib.patches import Patch

    from rqst.domains.carracing.env import CLASS_NAMES

    handles = [
        Patch(color=LABEL_COLOURS[c] / 255, label=name) for c, name in enumerate(CLASS_NAMES)
    ]
    handles.append(Patch(facecolor="white", edgecolor="0.6", label="the real start (no label)"))
    fig.legend(
        handles=handles,
        loc="outside lower center",
        ncols=len(handles),
        fontsize=8,
        frameon=False,
        title="bar under each frame: the label given to the step into it",
        title_fontsize=8,
    )
    if title:
        fig.suptitle(title, fontsize=10)
    path = Path(path)
    fig.savefig(path, dpi=110)
    return path
