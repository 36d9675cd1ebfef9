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

PREFER_A, PREFER_B, EQUAL = 0, 1, 2
"""A comparison's answers: the first side is better, the second is, or they are equal
(trained on as half-half); "can't tell" is ABSTAIN (stored, never trained on)."""
COMPARISON_ANSWERS: dict[int, str] = {
    PREFER_A: "A",
    PREFER_B: "B",
    EQUAL: "equal",
    ABSTAIN: "can't tell",
}
"""Every answer to a comparison, by code, as a person reads it."""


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
class Pair:
    """A comparison query: two trajectories of equal length, shown together; the person
    says which is better (`PREFER_A`, `PREFER_B`), `EQUAL`, or can't tell (`ABSTAIN`).

    Attributes:
        a, b: the two sides, each a :class:`Query` of T transitions.
        source: what made it (a pair AF's name such as `u`, or a baseline's).
        info: anything else worth logging (the AF value reached, the sides' distance).
    """

    a: Query
    b: Query
    source: str
    info: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.a.features.shape != self.b.features.shape:
            raise ValueError(
                f"A pair's sides must have the same shape, got {self.a.features.shape} and "
                f"{self.b.features.shape}."
            )

    @property
    def length(self) -> int:
        """Answers a pair costs from the budget: one."""
        return 1

    @property
    def steps(self) -> int:
        """T, the transitions of each side."""
        return self.a.length


def comparison_target(answers: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """P(A ≻ B) targets of answers (1, 0, ½) and the mask of those trained on (not
    "can't tell")."""
    answers = np.asarray(answers)
    target = np.where(answers == PREFER_A, 1.0, np.where(answers == PREFER_B, 0.0, 0.5))
    return target.astype(np.float32), answers != ABSTAIN


@dataclass(frozen=True)
class ComparisonSet:
    """Every comparison so far (a jax pytree of static shape via `padded`).

    Attributes:
        features_a, features_b: [P, T, d] reward-model inputs of each side.
        embeds_a, embeds_b: [P, T, e] their state embeddings.
        answers: [P] PREFER_A, PREFER_B, EQUAL or ABSTAIN.
    """

    features_a: np.ndarray
    features_b: np.ndarray
    embeds_a: np.ndarray
    embeds_b: np.ndarray
    answers: np.ndarray

    @property
    def size(self) -> int:
        """Comparisons stored ("can't tell" included)."""
        return int(self.answers.shape[0])

    @classmethod
    def empty(cls, steps: int, feature_dim: int, embed_dim: int) -> ComparisonSet:
        """No comparisons, of sides of `steps` transitions."""
        f = np.zeros((0, steps, feature_dim), np.float32)
        e = np.zeros((0, steps, embed_dim), np.float32)
        return cls(f, f, e, e, np.zeros((0,), np.int32))

    def append(self, pair: Pair, answer: int) -> ComparisonSet:
        """A new set with the pair and its answer added."""

        def add(x: np.ndarray, y: np.ndarray) -> np.ndarray:
            return np.concatenate([x, np.asarray(y, np.float32)[None]])

        return ComparisonSet(
            add(self.features_a, pair.a.features),
            add(self.features_b, pair.b.features),
            add(self.embeds_a, pair.a.embeds),
            add(self.embeds_b, pair.b.embeds),
            np.concatenate([self.answers, np.asarray([answer], np.int32)]),
        )

    def padded(self, capacity: int) -> PaddedPairs:
        """Copies into static-shape arrays with a mask of the pairs trained on.

        Raises:
            ConfigError: the set holds more pairs than `capacity`.
        """
        n = self.size
        if n > capacity:
            raise ConfigError(
                f"The comparison set has {n} pairs but the compiled capacity is {capacity}; "
                "raise the budget it is derived from."
            )
        pad = capacity - n

        def grow(x: np.ndarray) -> Array:
            return jnp.asarray(np.pad(x, [(0, pad)] + [(0, 0)] * (x.ndim - 1)))

        target, mask = comparison_target(self.answers)
        return PaddedPairs(
            features_a=grow(self.features_a.astype(np.float32)),
            features_b=grow(self.features_b.astype(np.float32)),
            embeds_a=grow(self.embeds_a.astype(np.float32)),
            embeds_b=grow(self.embeds_b.astype(np.float32)),
            target=grow(target),
            mask=grow(mask),
        )


@dataclass(frozen=True)
class PaddedPairs:
    """A ComparisonSet in static-shape jax arrays; `mask` marks the pairs trained on and
    `target` is each one's P(A ≻ B)."""

    features_a: Float[Array, "P T d"]
    features_b: Float[Array, "P T d"]
    embeds_a: Float[Array, "P T e"]
    embeds_b: Float[Array, "P T e"]
    target: Float[Array, " P"]
    mask: Bool[Array, " P"]


jax.tree_util.register_pytree_node(
    PaddedPairs,
    lambda p: ((p.features_a, p.features_b, p.embeds_a, p.embeds_b, p.target, p.mask), None),
    lambda _, children: PaddedPairs(*children),
)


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
