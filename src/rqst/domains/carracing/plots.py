"""Figures of the Car Racing domain: GIFs of frame sequences."""

from __future__ import annotations

from pathlib import Path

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
