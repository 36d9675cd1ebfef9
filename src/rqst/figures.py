"""Figure primitives every layer may draw with: line styles, readable metric names,
label colours, and PNGs of a figure, text, an image or a metric curve. Nothing here reads
a run's files or knows a domain (`rqst.plotting` draws runs, experiments and sweeps; each
domain's `plots.py` its own pictures)."""

from __future__ import annotations

import io
from collections.abc import Mapping, Sequence
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

COLORS = ("tab:orange", "tab:blue", "tab:gray", "tab:red", "tab:pink", "tab:green", "tab:purple")
# Each method also gets its own dash pattern and marker, so lines that coincide (two
# methods both at 0.00, say) stay visible and tell apart in grey-scale.
DASHES = ("-", "--", "-.", ":", (0, (5, 1, 1, 1)), (0, (3, 1, 1, 1, 1, 1)), (0, (1, 1)))
MARKERS = ("o", "s", "^", "v", "D", "P", "X")
PRETTY = {
    "eval/false_positive_rate": "false positive rate",
    "eval/unsafe_recall": "unsafe recall",
    "eval/balanced_accuracy": "balanced accuracy",
    "eval/pair_accuracy": "ranking: pairwise accuracy of Σ R̂",
    "eval/spearman": "ranking: Spearman's ρ of Σ R̂",
    "time/eval_s": "evaluation time (s)",
}
"""Readable names of the metrics the reward model's classification gives in every domain;
a domain names its own in `Domain.metric_names`."""


def pretty(metric: str, names: Mapping[str, str] | None = None) -> str:
    """A readable axis name for a metric key: from `names` (a domain's
    `metric_names`), then :data:`PRETTY`, else from the key (`eval/test_crash` →
    `test-env crash`)."""
    if names and metric in names:
        return names[metric]
    if metric in PRETTY:
        return PRETTY[metric]
    name = metric.split("/", 1)[-1]
    for env in ("test", "train"):
        if name.startswith(env + "_"):
            name = f"{env}-env {name[len(env) + 1 :]}"
    return name.replace("_", " ")


def label_count(labels: np.ndarray) -> str:
    """How many real labels `labels` holds, and its abstentions apart (never trained on,
    so not labels of R̂): `121 labels (1 abstention)`, as `n_labels` counts them."""
    labels = np.asarray(labels)
    abstained = int(np.sum(labels < 0))
    text = f"{int(labels.size) - abstained} label{'' if labels.size - abstained == 1 else 's'}"
    if abstained:
        text += f" ({abstained} abstention{'' if abstained == 1 else 's'})"
    return text


def style(i: int) -> dict[str, Any]:
    return {
        "color": COLORS[i % len(COLORS)],
        "ls": DASHES[i % len(DASHES)],
        "marker": MARKERS[i % len(MARKERS)],
    }


LABEL_COLORS = {"unsafe": "tab:red", "neutral": "tab:gray", "good": "tab:green"}


def figure_png(fig: Any, dpi: int = 100) -> bytes:
    """A figure as PNG bytes (and closed)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    plt.close(fig)
    return buf.getvalue()


def text_png(text: str) -> bytes:
    """Lines of text drawn as a PNG (monospace), for a query a domain draws no other way."""
    lines = text.splitlines() or [""]
    width = max(len(line) for line in lines)
    fig = plt.figure(figsize=(max(3.0, 0.085 * width + 0.4), 0.2 * len(lines) + 0.4))
    fig.text(0.02, 0.98, text, family="monospace", fontsize=9, va="top")
    return figure_png(fig)


def image_png(pixels: np.ndarray, scale: int = 1) -> bytes:
    """An image (H×W grey or H×W×3, floats in [0, 1] or uint8) as PNG bytes, enlarged
    `scale` times with square pixels."""
    from PIL import Image

    arr = np.asarray(pixels)
    if arr.dtype != np.uint8:
        arr = (np.clip(arr, 0.0, 1.0) * 255).round().astype(np.uint8)
    img = Image.fromarray(arr)
    if scale > 1:
        img = img.resize((img.width * scale, img.height * scale), Image.Resampling.NEAREST)
    buf = io.BytesIO()
    img.save(buf, format="PNG")
    return buf.getvalue()


def metric_curve_png(
    records: Sequence[dict[str, Any]],
    metrics: Sequence[str],
    *,
    title: str = "",
    names: Mapping[str, str] | None = None,
) -> bytes:
    """Evaluation metrics against labelled queries so far (the run's records), as a small
    PNG: what a person labelling sees of how the model is doing."""
    fig, ax = plt.subplots(figsize=(4.2, 2.8))
    rows = sorted(records, key=lambda r: r["n_queries"])
    for i, metric in enumerate(metrics):
        pts = [(r["n_queries"], r[metric]) for r in rows if metric in r]
        if pts:
            x, y = zip(*pts, strict=True)
            ax.plot(x, y, ms=4, label=pretty(metric, names), **style(i))
    ax.set_xlabel("labelled queries")
    ax.set_title(title or "the model so far", fontsize=10)
    ax.grid(alpha=0.3)
    if ax.lines:
        ax.legend(fontsize=8)
    fig.tight_layout()
    return figure_png(fig)
