"""Example MNIST queries: collect them from a short ReQueST run and draw them per AF.

The paper's appendix shows the images each acquisition function asks about: uncertainty
queries look like ambiguous but coherent digits, novelty queries unlike anything labelled.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from rqst.domains.mnist.config import default_loop_config, default_method
from rqst.domains.mnist.domain import MnistDomain
from rqst.errors import ConfigError
from rqst.generative.vae_figures import plot_digits
from rqst.loop import LoopConfig, MethodConfig, run_loop
from rqst.store import LabelStore
from rqst.types import Query


def example_queries(
    domain: MnistDomain,
    workdir: str | os.PathLike[str],
    *,
    method: MethodConfig | None = None,
    loop: LoopConfig | None = None,
    n_per_source: int = 20,
) -> dict[str, list[Query]]:
    """Runs a short loop and returns queries from across it, grouped by source (AF).

    Args:
        domain: the MNIST domain.
        workdir: where the run's label store is written (reused if present and compatible).
        method: the query source (default: ReQueST with J_u and J_n, λ = 0.1, 0.01).
        loop: the loop (default: the MNIST loop with a budget of 200, one evaluation).
        n_per_source: queries kept per source, evenly spaced over the run.

    Returns:
        Source name (`u`, `n`, ...) → queries in the order they were asked.
    """
    method = (method or default_method()).resolve(domain.default_lams)
    loop = loop or default_loop_config(budget=200, eval_every=200)
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    store = LabelStore(workdir / "labels.sqlite", fingerprint=f"examples:{method.label}")
    run_loop(domain, method, loop, store=store, progress=False)
    return queries_by_source(store, n_per_source)


def queries_by_source(store: LabelStore, n_per_source: int) -> dict[str, list[Query]]:
    """Up to `n_per_source` stored queries per source, evenly spaced over the run (D excluded)."""
    by_source: dict[str, list[Query]] = {}
    for iteration, _, query, _ in store.records():
        if iteration >= 0:
            by_source.setdefault(query.source, []).append(query)
    out = {}
    for source, queries in by_source.items():
        keep = np.unique(np.linspace(0, len(queries) - 1, min(n_per_source, len(queries))))
        out[source] = [queries[int(i)] for i in keep]
    return out


def mnist_query_figure(
    domain: MnistDomain,
    queries_by_af: Mapping[str, Sequence[Query]],
    path: str | os.PathLike[str],
    *,
    n_cols: int = 10,
) -> Path:
    """Writes a PNG grid of query images (decoded latents), one block per AF.

    Each block's title lists the simulated user's digit for each image, in order.

    Args:
        domain: gives the VAE decoder and the kNN user.
        queries_by_af: AF (or baseline) name → queries; each query's `states` hold the
            latents to decode.
        path: PNG file to write.
        n_cols: images per row.

    Returns:
        The path written.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    blocks = [(name, list(qs)) for name, qs in queries_by_af.items() if len(qs)]
    if not blocks:
        raise ConfigError("mnist_query_figure: no queries to draw.")
    rows = [-(-sum(q.length for q in qs) // n_cols) for _, qs in blocks]
    fig = Figure(figsize=(n_cols * 0.6, sum(rows) * 0.65 + 0.6 * len(blocks)), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(blocks), 1, squeeze=False, height_ratios=[r + 0.6 for r in rows])[:, 0]
    for ax, (name, queries) in zip(axes, blocks, strict=True):
        latents = np.concatenate([np.asarray(q.states, np.float32) for q in queries])
        images = np.asarray(domain.model.decode_latents(jnp.asarray(latents)))
        labels = np.concatenate([domain.true_labels(q) for q in queries])
        title = f"{name} queries (user's labels: {' '.join(map(str, labels.tolist()))})"
        plot_digits(images, n_cols=n_cols, ax=ax, title=title)
        ax.title.set_fontsize(7)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    return path
