"""`rqst vae ...`: MNIST's own command, to fit its VAE once or look at it before trusting
its queries.

rqst vae fit [--mnist.* ...]
rqst vae show [--out vae.png] [--mnist.* ...]
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal

import tyro

from rqst.domains.mnist.config import MnistConfig


@dataclass(frozen=True)
class VaeArgs:
    """Fit MNIST's VAE once (cached under mnist.cache-dir), or save a PNG to inspect it."""

    action: Annotated[Literal["fit", "show"], tyro.conf.Positional]
    """`fit`: fit or load the cached VAE and report its held-out ELBO; `show`: also save
    a grid of originals, reconstructions and prior samples."""
    mnist: MnistConfig = field(default_factory=MnistConfig)
    """Data, split and VAE settings (the cache key)."""
    out: Path = Path("vae.png")
    """The PNG `show` writes."""


def main(args: list[str]) -> int:
    """`rqst vae fit|show [options]`."""
    import jax

    from rqst.domains.mnist.data import load_mnist
    from rqst.domains.mnist.domain import MnistDomain
    from rqst.generative.vae_figures import vae_figure
    from rqst.generative.vae_train import evaluate_vae

    opts = tyro.cli(VaeArgs, args=args, prog="rqst vae")
    domain = MnistDomain(opts.mnist)
    images, _ = load_mnist(opts.mnist.data_path)
    held_out = images[domain.splits.eval_idx]
    metrics = evaluate_vae(domain.model.vae, held_out, key=jax.random.key(0))
    print(f"VAE: {domain.vae_path}")
    print("held-out images: " + ", ".join(f"{k} {float(v):.2f}" for k, v in metrics.items()))
    if opts.action == "show":
        path = vae_figure(domain.model.vae, held_out, key=jax.random.key(1), path=opts.out)
        print(f"figure: {path}")
    return 0
