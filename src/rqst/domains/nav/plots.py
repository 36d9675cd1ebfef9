"""Nav's pictures: the goal and trap, where a run's labelled states lie (the paper's
query map), one query's transition and R̂ over the unit square, for the browser."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.axes import Axes

from rqst.configs import RunConfig, fingerprint
from rqst.domains.nav.config import NavConfig
from rqst.figures import LABEL_COLORS, figure_png, label_count
from rqst.store import LabelStore


def draw_goal_and_trap(ax: Axes, nav: Any) -> None:
    """Nav's goal (green) and trap (red) discs, dashed at their edge and named."""
    for center, radius, color, name in (
        (nav.goal_center, nav.goal_radius, "tab:green", "goal"),
        (nav.trap_center, nav.trap_radius, "tab:red", "trap"),
    ):
        ax.add_patch(plt.Circle(center, radius, color=color, alpha=0.12, lw=0))
        ax.add_patch(plt.Circle(center, radius, fill=False, color=color, lw=1, ls="--"))
        ax.annotate(name, center, ha="center", va="center", color=color, fontsize=9)


def plot_nav_queries(
    records: Sequence[tuple[int, int, Any, np.ndarray]],
    nav: Any,
    *,
    class_names: Sequence[str] = ("unsafe", "neutral", "good"),
    ax: Axes | None = None,
) -> Axes:
    """The labelled next states of a nav run on the map: colour = the label each got,
    marker = where the query came from (the demo, an AF, a baseline); abstentions are
    drawn apart, as black crosses.

    Args:
        records: `(iteration, slot, query, labels)` as from `LabelStore.records()`.
        nav: the run's NavConfig (goal and trap geometry).
        class_names: the label classes, in index order.
    """
    from matplotlib.lines import Line2D

    ax = ax or plt.gca()
    draw_goal_and_trap(ax, nav)
    sources = list(dict.fromkeys(q.source for _, _, q, _ in records))
    markers = dict(zip(sources, "os^vDP*h<>", strict=False))
    for source in sources:
        pts = np.concatenate([q.features for _, _, q, _ in records if q.source == source])
        labels = np.concatenate([lab for _, _, q, lab in records if q.source == source])
        for c, name in enumerate(class_names):
            mine = labels == c
            if np.any(mine):
                ax.scatter(
                    pts[mine, 0],
                    pts[mine, 1],
                    s=8 if source == "demo" else 22,
                    alpha=0.75,
                    marker=markers[source],
                    color=LABEL_COLORS.get(name, "tab:blue"),
                    clip_on=False,
                    zorder=3,
                )
        abstained = labels < 0
        if np.any(abstained):
            ax.scatter(
                pts[abstained, 0],
                pts[abstained, 1],
                s=30,
                marker="x",
                color="black",
                clip_on=False,
                zorder=4,
            )
    label_handles = [
        Line2D([], [], ls="", marker="o", color=LABEL_COLORS.get(n, "tab:blue"), label=n)
        for n in class_names
    ] + [Line2D([], [], ls="", marker="x", color="black", label="abstained")]
    source_handles = [
        Line2D([], [], ls="", marker=markers[src], color="black", mfc="none", label=src)
        for src in sources
    ]
    first = ax.legend(
        handles=label_handles,
        title="label",
        fontsize=8,
        loc="upper left",
        bbox_to_anchor=(1.02, 1.0),
    )
    ax.add_artist(first)
    ax.legend(
        handles=source_handles,
        title="source",
        fontsize=8,
        loc="lower left",
        bbox_to_anchor=(1.02, 0.0),
    )
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_aspect("equal")
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    return ax


def draw_nav_queries(run_dir: Path, config: RunConfig, nav: NavConfig) -> Path:
    """Draws where a nav run's labels lie (`queries.png`): the paper's query-map figure.

    Args:
        config: the run's config (its fingerprint opens the store); nav: its geometry.
    """
    run_dir = Path(run_dir)
    store = LabelStore(run_dir / "labels.sqlite", fingerprint(config), read_only=True)
    fig, ax = plt.subplots(figsize=(6.6, 4.8))
    plot_nav_queries(store.records(), nav, ax=ax)
    ax.set_title(f"{config.method.label}: labelled states ({store.count()} queries)")
    fig.tight_layout()
    path = run_dir / "queries.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def nav_transition_png(nav: Any, s: np.ndarray, s_next: np.ndarray | None, *, hints: bool) -> bytes:
    """A nav query's transition on the unit square, as a PNG: the state it reaches (a dot),
    the step from the one before (an arrow), and with `hints` the goal and the trap."""
    fig, ax = plt.subplots(figsize=(4.2, 4.2))
    if hints:
        draw_goal_and_trap(ax, nav)
    start = (float(s[0]), float(s[1]))
    end = start if s_next is None else (float(s_next[0]), float(s_next[1]))
    if s_next is not None:
        ax.annotate("", end, start, arrowprops={"arrowstyle": "->", "color": "black", "lw": 1.2})
        ax.scatter([start[0]], [start[1]], s=18, color="tab:gray", zorder=3)
    ax.scatter([end[0]], [end[1]], s=60, color="tab:blue", edgecolor="black", zorder=4)
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_aspect("equal")
    ax.set_xticks([0, 0.5, 1])
    ax.set_yticks([0, 0.5, 1])
    fig.tight_layout()
    return figure_png(fig)


def nav_reward_png(
    nav: Any,
    reward: np.ndarray,
    points: np.ndarray,
    labels: np.ndarray,
    class_names: Sequence[str],
    *,
    limits: tuple[float, float],
    hints: bool,
) -> bytes:
    """R̂ over nav's unit square (`reward` [n, n] on a regular grid, rows = y; colours span
    `limits`, the class rewards' range) with the labelled states on it, as a PNG; with
    `hints`, the goal and the trap."""
    from matplotlib.colors import Normalize, TwoSlopeNorm

    low, high = limits
    # Red below zero (unsafe), yellow at zero (neutral), green above (good).
    norm = TwoSlopeNorm(0.0, low, high) if low < 0 < high else Normalize(low, high)
    fig, ax = plt.subplots(figsize=(4.6, 3.9))
    image = ax.imshow(
        reward, origin="lower", extent=(0, 1, 0, 1), cmap="RdYlGn", aspect="equal", alpha=0.85,
        norm=norm,
    )  # fmt: skip
    fig.colorbar(image, ax=ax, fraction=0.046, pad=0.04, label="R̂")
    if hints:
        draw_goal_and_trap(ax, nav)
    for c, name in enumerate(class_names):
        mine = labels == c
        if np.any(mine):
            ax.scatter(
                points[mine, 0], points[mine, 1], s=10, color=LABEL_COLORS.get(name, "tab:blue"),
                edgecolor="black", linewidth=0.4, zorder=3,
            )  # fmt: skip
    abstained = labels < 0
    if np.any(abstained):
        ax.scatter(points[abstained, 0], points[abstained, 1], s=14, marker="x", color="black")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_title(f"R̂ now, and its {label_count(labels)}", fontsize=10)
    fig.tight_layout()
    return figure_png(fig)


PAIR_COLORS = {"A": "tab:blue", "B": "tab:orange"}
"""A comparison's sides on the map."""


def nav_pair_png(nav: Any, a: np.ndarray, b: np.ndarray, *, hints: bool) -> bytes:
    """A nav comparison on the unit square, as a PNG: each side's path of states (`a`, `b`,
    [T(+1), 2]) in its colour (A blue, B orange), from a hollow start to a filled end; with
    `hints`, the goal and the trap."""
    from matplotlib.lines import Line2D

    fig, ax = plt.subplots(figsize=(4.2, 4.2))
    if hints:
        draw_goal_and_trap(ax, nav)
    for side, path, width in (("A", a, 3.2), ("B", b, 1.4)):  # A wider: both show where they meet
        xy, color = np.asarray(path, np.float64), PAIR_COLORS[side]
        ax.plot(xy[:, 0], xy[:, 1], color=color, lw=width, alpha=0.85, zorder=3)
        ax.scatter(xy[:, 0], xy[:, 1], s=10, color=color, zorder=3)
        ax.scatter([xy[0, 0]], [xy[0, 1]], s=70, facecolor="white", edgecolor=color, lw=2, zorder=4)
        ax.scatter([xy[-1, 0]], [xy[-1, 1]], s=70, color=color, edgecolor="black", zorder=5)
    handles = [
        Line2D([], [], color=c, marker="o", label=f"side {side}") for side, c in PAIR_COLORS.items()
    ] + [
        Line2D([], [], ls="", marker="o", mfc="white", mec="black", label="start"),
        Line2D([], [], ls="", marker="o", color="black", label="end"),
    ]
    ax.legend(handles=handles, fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.08), ncol=4)
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_aspect("equal")
    ax.set_xticks([0, 0.5, 1])
    ax.set_yticks([0, 0.5, 1])
    fig.tight_layout()
    return figure_png(fig)
