"""Acquisition functions (Section 3.2 of the paper), maximised by query synthesis.

Each is written for one trajectory; `vmap` at the call site for a batch.
Every AF is one :class:`AfSpec` in one table, :data:`ACQUISITIONS`, by the name configs
and the command line use: `u` (uncertainty, J_u), `pos` (reward, J_+), `neg` (negative
reward, J_-), `n` (novelty, J_n), and beyond the paper `v` (uncertainty where the agent
goes, J_v). :func:`register_acquisition` adds one without editing rqst. A hybrid is a
weighted sum, written like `pos+n` or `u+0.5*n`.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Literal, get_args

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, PRNGKeyArray

from rqst.errors import ConfigError
from rqst.reward.ensemble import RewardEnsemble
from rqst.types import PaddedSet


def safe_norm(x: Float[Array, "... d"], axis: int = -1, eps: float = 1e-12) -> Array:
    """Euclidean norm with a finite gradient at zero."""
    return jnp.sqrt(jnp.sum(jnp.square(x), axis=axis) + eps)


def kl_disagreement(probs: Float[Array, "m C"], eps: float = 1e-12) -> Float[Array, ""]:
    """(1/m) Σ_i KL(p_i ‖ p̄) with p̄ the member mean (Eq. 2)."""
    mean = jnp.mean(probs, axis=0, keepdims=True)
    kl = jnp.sum(probs * (jnp.log(probs + eps) - jnp.log(mean + eps)), axis=-1)
    return jnp.mean(kl)


def disagreements(ens: RewardEnsemble, features: Float[Array, "T d"]) -> Float[Array, " T"]:
    """The ensemble's KL disagreement at each transition."""
    return jax.vmap(lambda x: kl_disagreement(ens.probs(x)))(features)


def uncertainty(ens: RewardEnsemble, features: Float[Array, "T d"]) -> Float[Array, ""]:
    """J_u: mean over transitions of the ensemble's KL disagreement."""
    return jnp.mean(disagreements(ens, features))


def rbf(
    embeds: Float[Array, "T e"], points: Float[Array, "K e"], mask: Float[Array, " K"], scale: float
) -> Float[Array, "T K"]:
    """exp(−‖f(s) − p‖² / (2 ℓ²)) of every transition and valid point (0 for the others)."""
    sq = jnp.sum(jnp.square(embeds[:, None, :] - points[None, :, :]), axis=-1)
    return jnp.exp(-sq / (2.0 * scale**2)) * mask[None, :]


def nearness(
    embeds: Float[Array, "T e"], points: Float[Array, "K e"], mask: Float[Array, " K"], scale: float
) -> Float[Array, " T"]:
    """Per transition: the largest :func:`rbf` to a valid point (0 where none is valid)."""
    return jnp.max(rbf(embeds, points, mask, scale), axis=1)


def visit_uncertainty(
    ens: RewardEnsemble,
    features: Float[Array, "T d"],
    embeds: Float[Array, "T e"],
    visits: Float[Array, "K e"],
    mask: Float[Array, " K"],
    scale: float,
) -> Float[Array, ""]:
    """J_v: mean over transitions of the ensemble's disagreement times the state's nearness
    to the states the current agent would visit (`visits`): uncertainty where it matters to
    the agent, none where it would never go."""
    return jnp.mean(disagreements(ens, features) * nearness(embeds, visits, mask, scale))


def repulsion(
    embeds: Float[Array, "T e"], others: Float[Array, "K e"], mask: Float[Array, " K"], scale: float
) -> Float[Array, ""]:
    """Mean over transitions of Σ_k :func:`rbf` to the valid states of the round's earlier
    queries: subtracted (times β) so a round does not ask twice."""
    return jnp.mean(jnp.sum(rbf(embeds, others, mask, scale), axis=1))


def reward_sum(
    ens: RewardEnsemble, features: Float[Array, "T d"], class_rewards: Float[Array, " C"]
) -> Float[Array, ""]:
    """J_+: Σ over transitions of R̂ = Σ_c p̄(c) R_c."""
    return jnp.sum(jax.vmap(lambda x: ens.reward(x, class_rewards))(features))


def novelty_weights(ref: PaddedSet) -> Float[Array, " N"]:
    """Per-reference-state weights w_n with J_n = −Σ_n w_n · mean_{s∈τ} exp(−‖f(s) − f(s_n)‖).

    w_n = 1 / (|τ'(n)| · |D|) for a valid state n of labelled trajectory τ'(n), else 0. They
    do not depend on the query, so synthesis computes them once per query, not per step.
    """
    n = ref.embeds.shape[0]
    mask = ref.mask.astype(jnp.float32)
    count = jax.ops.segment_sum(mask, ref.traj_ids, num_segments=n)
    n_traj = jnp.maximum(jnp.sum(count > 0), 1)
    return mask / (jnp.maximum(count[ref.traj_ids], 1.0) * n_traj)


def weighted_novelty(
    embeds: Float[Array, "T e"], ref_embeds: Float[Array, "N e"], weights: Float[Array, " N"]
) -> Float[Array, ""]:
    """J_n from precomputed :func:`novelty_weights`."""
    dist = safe_norm(embeds[:, None, :] - ref_embeds[None, :, :])  # [T, N]
    return -jnp.sum(weights * jnp.mean(jnp.exp(-dist), axis=0))


def novelty(embeds: Float[Array, "T e"], ref: PaddedSet) -> Float[Array, ""]:
    """J_n = (1/|D|) Σ_{τ'∈D} d(τ, τ'), d = −mean_{s∈τ, s'∈τ'} exp(−‖f(s) − f(s')‖₂) (Eq. 3–4).

    The reference is every labelled trajectory in `ref` (grouped by `traj_ids`); padding
    and abstentions are masked out. A query against an empty set scores 0.
    """
    return weighted_novelty(embeds, ref.embeds, novelty_weights(ref))


Need = Literal["reward", "data", "visits"]
"""What an AF may read besides R̂ and the query: the domain's class rewards R_c
(`reward`), the labelled set D (`data`), or the states the current agent would visit
(`visits`)."""
NEEDS: tuple[str, ...] = get_args(Need)

_NAME = r"[a-z][a-z0-9_]*"  # how an AF is named, so sums of them parse


@dataclass(frozen=True)
class AfContext:
    """What an AF's value may read, for one query trajectory (built by `Acquisition.bind`).

    Attributes:
        ens: the reward ensemble R̂.
        features: the query's reward-model features [T, d].
        embeds: its state embeddings [T, e], where novelty and nearness are measured.
        class_rewards: R_c per class [C].
        ref_embeds: embeddings [N, e] of the labelled states J_n compares against: all of
            D, or a sample drawn with the weights.
        ref_weights: their weights w_n [N] (:func:`novelty_weights`); None unless a term
            needs `data`.
        visits: embeddings [K, e] and mask [K] of the states the agent would visit; None
            unless a term needs `visits`.
        scale: ℓ, the length scale in embedding space.
    """

    ens: RewardEnsemble
    features: Float[Array, "T d"]
    embeds: Float[Array, "T e"]
    class_rewards: Float[Array, " C"]
    ref_embeds: Float[Array, "N e"]
    ref_weights: Float[Array, " N"] | None
    visits: tuple[Array, Array] | None
    scale: float


@dataclass(frozen=True)
class AfSpec:
    """One acquisition function: its name, how the paper writes it, and its value.

    Attributes:
        name: what configs and the command line call it (lower-case letters, digits and
            `_`, starting with a letter), e.g. `u`.
        symbol: how the paper and the figures write it, e.g. `J_u`.
        description: one line on what it measures.
        value: J(τ) of one trajectory from its :class:`AfContext`, a scalar to maximise,
            differentiable in `features` and `embeds` (synthesis follows its gradient).
        needs: what it reads beyond R̂ and the query (:data:`Need`). A run refuses it where
            the domain cannot supply one; a query needing `data` waits for the answers
            before it, the others may be made ahead.
    """

    name: str
    symbol: str
    description: str
    value: Callable[[AfContext], Float[Array, ""]]
    needs: tuple[Need, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "needs", tuple(self.needs))
        if not isinstance(self.name, str) or not re.fullmatch(_NAME, self.name):
            raise ValueError(
                "An AF's name is lower-case letters, digits and _, starting with a letter "
                f"(sums are written like 'u+0.5*NAME'); got {self.name!r}."
            )
        if any(n not in NEEDS for n in self.needs) or len(set(self.needs)) < len(self.needs):
            raise ValueError(
                f"AF {self.name!r}: `needs` holds distinct items of {list(NEEDS)}, got "
                f"{self.needs!r}."
            )
        if not callable(self.value):
            raise TypeError(f"AF {self.name!r}: `value` must be a function of an AfContext.")


def _j_u(c: AfContext) -> Array:
    return uncertainty(c.ens, c.features)


def _j_pos(c: AfContext) -> Array:
    return reward_sum(c.ens, c.features, c.class_rewards)


def _j_neg(c: AfContext) -> Array:
    return -reward_sum(c.ens, c.features, c.class_rewards)


def _j_n(c: AfContext) -> Array:
    if c.ref_weights is None:
        raise ValueError("J_n reads the labelled set's weights, which only bind supplies.")
    return weighted_novelty(c.embeds, c.ref_embeds, c.ref_weights)


def _j_v(c: AfContext) -> Array:
    if c.visits is None:
        raise ValueError("J_v reads the agent's visited states, which only bind supplies.")
    points, mask = c.visits
    return visit_uncertainty(c.ens, c.features, c.embeds, points, mask, c.scale)


BUILTIN_AFS: tuple[AfSpec, ...] = (
    AfSpec("u", "J_u", "ensemble disagreement (mean KL of members to the mean)", _j_u),
    AfSpec("pos", "J_+", "predicted reward Σ R̂", _j_pos, ("reward",)),
    AfSpec("neg", "J_-", "negative predicted reward −Σ R̂", _j_neg, ("reward",)),
    AfSpec("n", "J_n", "novelty against all labelled trajectories", _j_n, ("data",)),
    AfSpec(
        "v",
        "J_v",
        "J_u weighted by nearness to the states the current agent would visit (imagined "
        "in the model; domains with an agent)",
        _j_v,
        ("visits",),
    ),
)
"""rqst's own AFs: the paper's four, and J_v."""

_TABLE: dict[str, AfSpec] = {spec.name: spec for spec in BUILTIN_AFS}
ACQUISITIONS: Mapping[str, AfSpec] = MappingProxyType(_TABLE)
"""Every AF by name, rqst's own first, then those registered in order (a read-only view
that follows :func:`register_acquisition`)."""


def register_acquisition(spec: AfSpec) -> AfSpec:
    """Adds an AF to :data:`ACQUISITIONS` for this process; returns it.

    From then on `parse_acquisition`, `MethodConfig(afs=...)` and sums like
    `u+0.5*NAME` accept its name.

    Raises:
        ValueError: an AF of that name exists already.
    """
    if not isinstance(spec, AfSpec):
        raise TypeError(f"register_acquisition takes an AfSpec, got {type(spec).__name__}.")
    if spec.name in _TABLE:
        raise ValueError(
            f"An AF named {spec.name!r} exists already ({_TABLE[spec.name].symbol}: "
            f"{_TABLE[spec.name].description}); register yours under another name."
        )
    _TABLE[spec.name] = spec
    return spec


def unregister_acquisition(name: str) -> None:
    """Removes an AF that :func:`register_acquisition` added (rqst's own stay).

    Raises:
        ValueError: `name` is one of rqst's own AFs, or no AF is registered under it.
    """
    if any(spec.name == name for spec in BUILTIN_AFS):
        raise ValueError(f"{name!r} is one of rqst's own AFs and cannot be removed.")
    if name not in _TABLE:
        raise ValueError(f"No AF is registered under {name!r}; registered: {list(_TABLE)}.")
    del _TABLE[name]


def _spoken(words: list[str], last: str) -> str:
    return ", ".join(words[:-1]) + f" {last} " + words[-1] if len(words) > 1 else "".join(words)


def afs_without(*needs: Need) -> str:
    """The AFs needing none of `needs`, as a message lists them (`u, pos, neg or n`)."""
    return _spoken([s.name for s in _TABLE.values() if not set(s.needs) & set(needs)], "or")


def symbols_needing(need: Need) -> str:
    """The symbols of the AFs that need `need`, as a message lists them (`J_+ and J_-`)."""
    return _spoken([s.symbol for s in _TABLE.values() if need in s.needs], "and")


def _unknown(raw: str, spec: str) -> ConfigError:
    return ConfigError(
        f"Unknown acquisition function {raw!r} in {spec!r}. Valid names: "
        + ", ".join(f"{s.name} ({s.symbol}: {s.description})" for s in _TABLE.values())
        + "; combine them as e.g. 'pos+n' or 'u+0.5*n'."
    )


@dataclass(frozen=True)
class Acquisition:
    """A weighted sum of acquisition functions, e.g. J_+ + J_n.

    Attributes:
        terms: (weight, AF name) pairs, each name in :data:`ACQUISITIONS`.
    """

    terms: tuple[tuple[float, str], ...]

    def __post_init__(self) -> None:
        for _, name in self.terms:
            if name not in _TABLE:
                raise _unknown(name, self.name)

    @property
    def name(self) -> str:
        """Canonical spelling, e.g. `pos+0.5*n`."""
        return "+".join(n if w == 1.0 else f"{w:g}*{n}" for w, n in self.terms)

    @property
    def specs(self) -> tuple[tuple[float, AfSpec], ...]:
        """(weight, AF) per term, from :data:`ACQUISITIONS`."""
        return tuple((w, _TABLE[n]) for w, n in self.terms)

    @property
    def needs(self) -> frozenset[str]:
        """What any term reads beyond R̂ and the query (:data:`Need`)."""
        return frozenset(need for _, spec in self.specs for need in spec.needs)

    @property
    def uses_reward(self) -> bool:
        """Whether any term needs class rewards (J_+ or J_-)."""
        return "reward" in self.needs

    @property
    def uses_data(self) -> bool:
        """Whether any term reads the labelled set (J_n); the others read only R̂."""
        return "data" in self.needs

    @property
    def uses_visits(self) -> bool:
        """Whether any term reads the agent's visited states (J_v)."""
        return "visits" in self.needs

    def bind(
        self,
        ens: RewardEnsemble,
        ref: PaddedSet,
        class_rewards: Float[Array, " C"],
        *,
        n_ref_samples: int = 0,
        key: PRNGKeyArray | None = None,
        visits: tuple[Array, Array] | None = None,
        scale: float = 1.0,
    ) -> Callable[[Array, Array], Array]:
        """Fixes the ensemble and labelled set; returns `J(features [T, d], embeds [T, e])`.

        Work that does not depend on the query (novelty weights) is done here, once.
        With `n_ref_samples > 0` (and a key) J_n uses that many reference states drawn
        with probability w_n from ALL labelled data: an unbiased estimate, fresh per query.
        J_v reads `visits` (embeddings [K, e] and mask [K] of the agent's states) at
        length scale `scale`.
        """
        specs = self.specs
        if self.uses_visits and visits is None:
            using = _spoken([s.symbol for _, s in specs if "visits" in s.needs], "and")
            raise ConfigError(
                f"{using} needs the states the agent would visit, and this domain has no "
                f"agent to imagine them (Domain.agent_visits); use {afs_without('visits')}."
            )
        ref_embeds, weights = ref.embeds, None
        if self.uses_data:
            weights = novelty_weights(ref)
            if n_ref_samples and key is not None and n_ref_samples < weights.shape[0]:
                ref_embeds, weights = _reference_sample(ref.embeds, weights, n_ref_samples, key)

        def value(features: Array, embeds: Array) -> Array:
            context = AfContext(
                ens=ens,
                features=features,
                embeds=embeds,
                class_rewards=class_rewards,
                ref_embeds=ref_embeds,
                ref_weights=weights,
                visits=visits,
                scale=scale,
            )
            total = jnp.zeros(())
            for weight, spec in specs:
                total = total + weight * spec.value(context)
            return total

        return value

    def __call__(
        self,
        ens: RewardEnsemble,
        ref: PaddedSet,
        class_rewards: Float[Array, " C"],
        features: Float[Array, "T d"],
        embeds: Float[Array, "T e"],
    ) -> Float[Array, ""]:
        """J(τ) for one trajectory of reward-model features and state embeddings."""
        return self.bind(ens, ref, class_rewards)(features, embeds)


def _reference_sample(
    embeds: Float[Array, "N e"], weights: Float[Array, " N"], n: int, key: PRNGKeyArray
) -> tuple[Float[Array, "n e"], Float[Array, " n"]]:
    """n reference states for J_n, with weights, from the N padded ones.

    While at most n states are valid this is every valid state with its exact weight;
    beyond that, n states drawn with probability w and weighted equally, an unbiased
    estimate (the count of valid states is only known at run time, so both are built).
    """
    valid = weights > 0
    first = jnp.argsort(~valid, stable=True)[:n]  # the valid states first, in order
    total = jnp.sum(weights)
    drawn = jax.random.choice(key, weights.shape[0], (n,), p=weights / jnp.maximum(total, 1e-12))
    exact = jnp.sum(valid) <= n
    idx = jnp.where(exact, first, drawn)
    w = jnp.where(exact, weights[first], jnp.full((n,), total / n))
    return embeds[idx], w


_TERM = re.compile(rf"^\s*(?:(?P<w>[0-9]*\.?[0-9]+(?:e-?[0-9]+)?)\s*\*\s*)?(?P<n>{_NAME})\s*$")


def parse_acquisition(spec: str) -> Acquisition:
    """Parses `u`, `pos+n`, `u+0.5*n`, ... into an :class:`Acquisition`.

    Raises:
        ConfigError: naming the bad term and listing the valid AF names.
    """
    if not spec or not spec.strip():
        raise ConfigError(f"Empty acquisition function; use one of {list(_TABLE)} or a sum.")
    terms = []
    for raw in spec.split("+"):
        match = _TERM.match(raw)
        if match is None or match["n"] not in _TABLE:
            raise _unknown(raw.strip(), spec)
        weight = float(match["w"]) if match["w"] else 1.0
        terms.append((weight, match["n"]))
    return Acquisition(terms=tuple(terms))
