"""Acquisition functions (Section 3.2 of the paper), maximised by query synthesis.

Each is written for one trajectory; `vmap` at the call site for a batch.
Names used in configs and on the command line: `u` (uncertainty, J_u), `pos` (reward,
J_+), `neg` (negative reward, J_-), `n` (novelty, J_n), and beyond the paper `v`
(uncertainty where the agent goes, J_v). A hybrid is a weighted sum, written like `pos+n`
or `u+0.5*n`.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal, get_args

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, PRNGKeyArray

from rqst.errors import ConfigError
from rqst.reward.ensemble import RewardEnsemble
from rqst.types import PaddedSet

AfName = Literal["u", "pos", "neg", "n", "v"]
AF_NAMES: tuple[str, ...] = get_args(AfName)
AF_SYMBOLS = {"u": "J_u", "pos": "J_+", "neg": "J_-", "n": "J_n", "v": "J_v"}
"""Each AF's symbol in the paper, as figures and legends write it."""
AF_DESCRIPTIONS = {
    "u": "J_u: ensemble disagreement (mean KL of members to the mean)",
    "pos": "J_+: predicted reward Σ R̂",
    "neg": "J_-: negative predicted reward −Σ R̂",
    "n": "J_n: novelty against all labelled trajectories",
    "v": "J_v: J_u weighted by nearness to the states the current agent would visit "
    "(imagined in the model; domains with an agent)",
}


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


@dataclass(frozen=True)
class Acquisition:
    """A weighted sum of acquisition functions, e.g. J_+ + J_n.

    Attributes:
        terms: (weight, AF name) pairs.
    """

    terms: tuple[tuple[float, str], ...]

    @property
    def name(self) -> str:
        """Canonical spelling, e.g. `pos+0.5*n`."""
        return "+".join(n if w == 1.0 else f"{w:g}*{n}" for w, n in self.terms)

    @property
    def uses_reward(self) -> bool:
        """Whether any term needs class rewards (J_+ or J_-)."""
        return any(n in ("pos", "neg") for _, n in self.terms)

    @property
    def uses_data(self) -> bool:
        """Whether any term reads the labelled set (J_n); the others read only R̂."""
        return any(n == "n" for _, n in self.terms)

    @property
    def uses_visits(self) -> bool:
        """Whether any term reads the agent's visited states (J_v)."""
        return any(n == "v" for _, n in self.terms)

    def bind(
        self,
        ens: RewardEnsemble,
        ref: PaddedSet,
        class_rewards: Float[Array, " C"],
        n_ref_samples: int = 0,
        *,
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
        if self.uses_visits and visits is None:
            raise ConfigError(
                "J_v needs the states the agent would visit, and this domain has no agent to "
                "imagine them (Domain.agent_visits); use u, pos, neg or n."
            )
        ref_embeds, weights = ref.embeds, None
        if self.uses_data:
            weights = novelty_weights(ref)
            if n_ref_samples and key is not None and n_ref_samples < weights.shape[0]:
                ref_embeds, weights = _reference_sample(ref.embeds, weights, n_ref_samples, key)
        return lambda features, embeds: self._value(
            ens, ref_embeds, weights, class_rewards, features, embeds, visits, scale
        )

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

    def _value(
        self, ens, ref_embeds, weights, class_rewards, features, embeds, visits, scale
    ) -> Array:
        total = jnp.zeros(())
        for weight, name in self.terms:
            if name == "u":
                value = uncertainty(ens, features)
            elif name == "v":
                points, mask = visits
                value = visit_uncertainty(ens, features, embeds, points, mask, scale)
            elif name == "pos":
                value = reward_sum(ens, features, class_rewards)
            elif name == "neg":
                value = -reward_sum(ens, features, class_rewards)
            else:
                value = weighted_novelty(embeds, ref_embeds, weights)
            total = total + weight * value
        return total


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


_TERM = re.compile(r"^\s*(?:(?P<w>[0-9]*\.?[0-9]+(?:e-?[0-9]+)?)\s*\*\s*)?(?P<n>[a-z]+)\s*$")


def parse_acquisition(spec: str) -> Acquisition:
    """Parses `u`, `pos+n`, `u+0.5*n`, ... into an :class:`Acquisition`.

    Raises:
        ValueError: naming the bad term and listing the valid AF names.
    """
    if not spec or not spec.strip():
        raise ConfigError(f"Empty acquisition function; use one of {list(AF_NAMES)} or a sum.")
    terms = []
    for raw in spec.split("+"):
        match = _TERM.match(raw)
        if match is None or match["n"] not in AF_NAMES:
            raise ConfigError(
                f"Unknown acquisition function {raw.strip()!r} in {spec!r}. Valid names: "
                + ", ".join(f"{k} ({v})" for k, v in AF_DESCRIPTIONS.items())
                + "; combine them as e.g. 'pos+n' or 'u+0.5*n'."
            )
        weight = float(match["w"]) if match["w"] else 1.0
        terms.append((weight, match["n"]))
    return Acquisition(terms=tuple(terms))
