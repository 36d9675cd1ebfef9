"""A VAE as a person checks it: digits in a mosaic, and originals over reconstructions
over prior samples."""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, PRNGKeyArray

from rqst.generative.vae import (
    Vae,
)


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
