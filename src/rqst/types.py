"""The data that travels between the loop's parts.

Arrays inside jitted code are padded to a static capacity and carry a mask, so the
compiled programs are reused as the labelled set grows.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from rqst.errors import ConfigError

ABSTAIN = -1
"""The label a user gives a transition they decline to judge; it is stored, never trained on."""


@dataclass(frozen=True)
class Query:
    """One query trajectory of T labelled-per-transition steps, as shown to a user.

    Attributes:
        features: reward-model inputs, one per transition, [T, d].
        embeds: state embeddings f(s) used by the novelty AF, [T, e].
        states: what a user looks at: raw states (nav), latents to decode (images), [T, ...].
        source: the QuerySource that made it (an AF name such as `u` or a baseline name).
        info: anything else worth logging (the AF value reached, optimiser steps, ...).
        segments: optional [T] sub-trajectory index of each transition, for a query that
            bundles independent trajectories (e.g. 2,000 labelled images, each its own
            one-step trajectory for the novelty AF). None: one trajectory.
    """

    features: np.ndarray
    embeds: np.ndarray
    states: np.ndarray
    source: str
    info: dict[str, Any] = field(default_factory=dict)
    segments: np.ndarray | None = None

    @property
    def length(self) -> int:
        """T, the number of transitions to label."""
        return int(self.features.shape[0])


@dataclass(frozen=True)
class LabelledSet:
    """All labels so far, padded to a fixed capacity (a jax pytree via `as_arrays`).

    Attributes:
        features: [N, d] reward-model inputs.
        embeds: [N, e] state embeddings for novelty.
        labels: [N] class indices (ABSTAIN for abstentions).
        traj_ids: [N] which labelled trajectory each transition belongs to.
    """

    features: np.ndarray
    embeds: np.ndarray
    labels: np.ndarray
    traj_ids: np.ndarray

    @property
    def size(self) -> int:
        """Number of stored transitions (abstentions included)."""
        return int(self.labels.shape[0])

    @property
    def n_labelled(self) -> int:
        """Number of transitions with a real label."""
        return int(np.sum(self.labels != ABSTAIN))

    @classmethod
    def empty(cls, feature_dim: int, embed_dim: int) -> LabelledSet:
        """A set with no transitions."""
        return cls(
            features=np.zeros((0, feature_dim), np.float32),
            embeds=np.zeros((0, embed_dim), np.float32),
            labels=np.zeros((0,), np.int32),
            traj_ids=np.zeros((0,), np.int32),
        )

    def append(self, query: Query, labels: np.ndarray) -> LabelledSet:
        """A new set with the query's transitions added as new trajectory id(s)."""
        first = int(self.traj_ids.max()) + 1 if self.size else 0
        segments = np.zeros(query.length, np.int32) if query.segments is None else query.segments
        return LabelledSet(
            features=np.concatenate([self.features, query.features.astype(np.float32)]),
            embeds=np.concatenate([self.embeds, query.embeds.astype(np.float32)]),
            labels=np.concatenate([self.labels, np.asarray(labels, np.int32)]),
            traj_ids=np.concatenate([self.traj_ids, first + segments.astype(np.int32)]),
        )

    def padded(self, capacity: int) -> PaddedSet:
        """Copies into static-shape arrays with a validity mask.

        Raises:
            ValueError: if the set holds more transitions than `capacity`.
        """
        n = self.size
        if n > capacity:
            raise ConfigError(
                f"The labelled set has {n} transitions but the compiled capacity is "
                f"{capacity}; raise `capacity` (or the budget it is derived from)."
            )
        pad = capacity - n

        def grow(x: np.ndarray, fill: float | int) -> np.ndarray:
            widths = [(0, pad)] + [(0, 0)] * (x.ndim - 1)
            return np.pad(x, widths, constant_values=fill)

        labels = grow(self.labels.astype(np.int32), ABSTAIN)
        return PaddedSet(
            features=jnp.asarray(grow(self.features.astype(np.float32), 0.0)),
            embeds=jnp.asarray(grow(self.embeds.astype(np.float32), 0.0)),
            labels=jnp.asarray(np.maximum(labels, 0)),
            traj_ids=jnp.asarray(grow(self.traj_ids.astype(np.int32), 0)),
            mask=jnp.asarray(labels != ABSTAIN),
        )


@dataclass(frozen=True)
class PaddedSet:
    """A LabelledSet in static-shape jax arrays; `mask` marks real labels."""

    features: Float[Array, "N d"]
    embeds: Float[Array, "N e"]
    labels: Int[Array, " N"]
    traj_ids: Int[Array, " N"]
    mask: Bool[Array, " N"]


def _flatten(p: PaddedSet) -> tuple[tuple[Array, ...], None]:
    return (p.features, p.embeds, p.labels, p.traj_ids, p.mask), None


def _unflatten(_: None, children: tuple[Array, ...]) -> PaddedSet:
    return PaddedSet(*children)


jax.tree_util.register_pytree_node(PaddedSet, _flatten, _unflatten)
