"""Comparison queries: the pair analogue of every acquisition function, and the pair
synthesiser, through the same generative model, optimiser and λ as label queries.

A pair AF scores two trajectories A and B together:

- `u` (J_u of a pair): the mutual information between the person's answer and which
  member is right, I(y; i) = H(p̄) − (1/m) Σ_i H(p_i), p_i = P_i(A ≻ B) (BALD; Houlsby et
  al., 2011): high where the members disagree about which side is better, and 0 where
  the sides are the same, whatever the members say of each.
- `uvar`: the variance over members of p_i, the plainer form of that disagreement.
- every label AF (`pos`, `neg`, `n`, `v`, a registered one): its value on each side,
  summed (J_+ of a pair asks for two trajectories the model rates highly, so the person
  says which of its favourites is better; J_n asks for two novel ones).

A pair whose sides are nearly the same wastes a person's time; no AF but `u` avoids
that by itself (two copies of J_+'s best trajectory score twice its J_+), so the pair
objective subtracts a hinge on the sides' mean distance in embedding space, d(A, B) =
mean_t ‖f(a_t) − f(b_t)‖: κ · max(0, 1 − d / (g ℓ)) with g the method's `pair_gap`, ℓ
the domain's length scale and κ larger than any gain two sides can make by meeting (the
AFs are bounded: κ = 2 T max|R_c| + 4). The sides also start from different random
initialisations.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, PRNGKeyArray

from rqst._tracing import note_trace
from rqst.acquisition import (
    _TERM,
    ACQUISITIONS,
    AfContext,
    _reference_sample,
    novelty_weights,
)
from rqst.errors import ConfigError
from rqst.generative.base import GenerativeModel, QueryTrajectory
from rqst.optimize import maximize_restarts
from rqst.reward.ensemble import RewardEnsemble
from rqst.reward.preference import preference_probs
from rqst.synthesis import SynthesisConfig, check_lambda
from rqst.types import PaddedPairs, PaddedSet, Pair, Query


def _entropy(p: Array, eps: float = 1e-7) -> Array:
    p = jnp.clip(p, eps, 1.0 - eps)
    return -(p * jnp.log(p) + (1.0 - p) * jnp.log(1.0 - p))


def pair_information(
    ens: RewardEnsemble, fa: Float[Array, "T d"], fb: Float[Array, "T d"], rewards: Array
) -> Float[Array, ""]:
    """I(y; i) = H(p̄) − mean_i H(p_i) of the members' P_i(A ≻ B)."""
    p = preference_probs(ens, fa, fb, rewards)
    return _entropy(jnp.mean(p)) - jnp.mean(_entropy(p))


def pair_variance(
    ens: RewardEnsemble, fa: Float[Array, "T d"], fb: Float[Array, "T d"], rewards: Array
) -> Float[Array, ""]:
    """Var_i P_i(A ≻ B) over the members."""
    return jnp.var(preference_probs(ens, fa, fb, rewards))


@dataclass(frozen=True)
class PairAf:
    """An AF of pairs of its own (not a label AF summed over the sides)."""

    name: str
    symbol: str
    description: str
    value: Callable[[RewardEnsemble, Array, Array, Array], Array]


PAIR_AFS: dict[str, PairAf] = {
    "u": PairAf(
        "u",
        "J_u",
        "mutual information between the answer and the member (pairs)",
        pair_information,
    ),
    "uvar": PairAf("uvar", "J_uvar", "variance over members of P(A better than B)", pair_variance),
}
"""AFs of pairs of their own; every other name is a label AF summed over the sides."""


@dataclass(frozen=True)
class PairAcquisition:
    """A weighted sum of pair AFs (see the module's notes), e.g. `u` or `pos+0.5*n`."""

    terms: tuple[tuple[float, str], ...]

    @property
    def name(self) -> str:
        return "+".join(n if w == 1.0 else f"{w:g}*{n}" for w, n in self.terms)

    @property
    def needs(self) -> frozenset[str]:
        return frozenset(
            need for _, n in self.terms if n not in PAIR_AFS for need in ACQUISITIONS[n].needs
        )

    def bind(
        self,
        ens: RewardEnsemble,
        ref_embeds: Array,
        ref_weights: Array | None,
        class_rewards: Array,
        *,
        visits: tuple[Array, Array] | None = None,
        scale: float = 1.0,
    ) -> Callable[[Array, Array, Array, Array], Array]:
        """Fixes R̂ and the reference states; returns J(fa, ea, fb, eb)."""
        if "visits" in self.needs and visits is None:
            raise ConfigError(
                "A pair AF reads the states the agent would visit, and this domain has no "
                "agent to imagine them; use u, uvar, pos, neg or n."
            )

        def side(f: Array, e: Array) -> AfContext:
            return AfContext(ens, f, e, class_rewards, ref_embeds, ref_weights, visits, scale)

        def value(fa: Array, ea: Array, fb: Array, eb: Array) -> Array:
            total = jnp.zeros(())
            for w, n in self.terms:
                if n in PAIR_AFS:
                    v = PAIR_AFS[n].value(ens, fa, fb, class_rewards)
                else:
                    spec = ACQUISITIONS[n]
                    v = spec.value(side(fa, ea)) + spec.value(side(fb, eb))
                total = total + w * v
            return total

        return value


def parse_pair_acquisition(spec: str) -> PairAcquisition:
    """Parses a pair AF: `u`, `uvar`, `pos+n`, `u+0.5*n`, ...

    Raises:
        ConfigError: naming the bad term and the valid names.
    """
    valid = sorted(set(PAIR_AFS) | set(ACQUISITIONS))
    terms = []
    for raw in (spec or "").split("+"):
        match = _TERM.match(raw)
        if match is None or (match["n"] not in PAIR_AFS and match["n"] not in ACQUISITIONS):
            raise ConfigError(
                f"Unknown pair acquisition function {raw.strip()!r} in {spec!r}; valid names: "
                f"{', '.join(valid)} (u: the answer's mutual information with the member; "
                "uvar: its variance; any other: the label AF summed over the two sides)."
            )
        terms.append((float(match["w"]) if match["w"] else 1.0, match["n"]))
    return PairAcquisition(tuple(terms))


def pair_distance(ea: Float[Array, "T e"], eb: Float[Array, "T e"]) -> Float[Array, ""]:
    """d(A, B) = mean_t ‖f(a_t) − f(b_t)‖ (with a finite gradient at 0)."""
    return jnp.mean(jnp.sqrt(jnp.sum(jnp.square(ea - eb), axis=-1) + 1e-12))


def gap_penalty(d: Array, gap: float, weight: float) -> Array:
    """κ · max(0, 1 − d / gap) (0 with no gap)."""
    if gap <= 0:
        return jnp.zeros(())
    return weight * jax.nn.relu(1.0 - d / gap)


def seen_reference(ref: PaddedSet, pairs: PaddedPairs | None) -> tuple[Array, Array]:
    """The states J_n compares against, with weights: every labelled trajectory and
    every side of every comparison, each a trajectory of weight 1 / (its length × their
    number)."""
    w = novelty_weights(ref)
    if pairs is None:
        return ref.embeds, w
    count = jax.ops.segment_sum(ref.mask.astype(jnp.float32), ref.traj_ids, ref.embeds.shape[0])
    n_traj_labels = jnp.sum(count > 0)
    valid = pairs.mask.astype(jnp.float32)
    n_traj = jnp.maximum(n_traj_labels + 2 * jnp.sum(valid), 1.0)
    label_w = w * jnp.maximum(n_traj_labels, 1) / n_traj
    t = pairs.embeds_a.shape[1]
    side_w = jnp.repeat(valid, t) / (t * n_traj)
    e = pairs.embeds_a.shape[-1]
    embeds = jnp.concatenate(
        [ref.embeds, pairs.embeds_a.reshape(-1, e), pairs.embeds_b.reshape(-1, e)]
    )
    return embeds, jnp.concatenate([label_w, side_w, side_w])


PairSynthFn = Callable[..., tuple[QueryTrajectory, QueryTrajectory, Array, Array, Array, Array]]


def make_pair_synthesiser(
    model: GenerativeModel,
    acquisition: PairAcquisition,
    lam: float,
    config: SynthesisConfig,
    *,
    gap: float,
    scale: float,
    max_reward: float,
) -> PairSynthFn:
    """Builds one jitted pair synthesiser: maximise J(A, B) − κ·hinge(d(A, B)) +
    λ (log p(A) + log p(B)) over both sides at once (shooting at λ = ∞).

    Args:
        gap: the sides' least mean distance, in units of `scale` (0: no guard).
        scale: ℓ, the domain's length scale in embedding space.
        max_reward: max |R_c|, which bounds what two sides can gain by meeting.

    Returns:
        `synth(ensemble, ref, pairs, class_rewards, *, visits=None, key) -> (side A, side
        B, J value, d(A, B), steps, nan flag)`.
    """
    lam = check_lambda(lam)
    shooting = math.isinf(lam)
    if shooting and not model.supports_shooting:
        raise ConfigError(
            f"{type(model).__name__} has no dynamics to shoot through; use a finite λ."
        )
    kappa = 2.0 * config.length * max_reward + 4.0
    min_gap = gap * scale

    @eqx.filter_jit
    def synth(
        ens: RewardEnsemble,
        ref: PaddedSet,
        pairs: PaddedPairs | None,
        class_rewards: Array,
        *,
        visits: tuple[Array, Array] | None = None,
        key: PRNGKeyArray,
    ):
        note_trace(f"synthesise-pair:{acquisition.name}")
        k_a, k_b, k_init, k_ref = jax.random.split(key, 4)
        z_a, z_b = model.sample_start(key=k_a), model.sample_start(key=k_b)
        ref_embeds, weights = seen_reference(ref, pairs)
        if config.novelty_samples and config.novelty_samples < weights.shape[0]:
            ref_embeds, weights = _reference_sample(
                ref_embeds, weights, config.novelty_samples, k_ref
            )
        af = acquisition.bind(ens, ref_embeds, weights, class_rewards, visits=visits, scale=scale)

        def sides(params):
            pa, pb = params
            return (
                model.query_trajectory(pa, z_a, shooting),
                model.query_trajectory(pb, z_b, shooting),
            )

        def objective(params):
            a, b = sides(params)
            value = af(a.features, a.embeds, b.features, b.embeds)
            value = value - gap_penalty(pair_distance(a.embeds, b.embeds), min_gap, kappa)
            if shooting or lam == 0.0:
                return value
            return value + lam * (a.log_prob + b.log_prob)

        def init(k: PRNGKeyArray):
            ka, kb = jax.random.split(k)
            return (
                model.init_query(z_a, config.length, shooting, key=ka),
                model.init_query(z_b, config.length, shooting, key=kb),
            )

        starts = jax.vmap(init)(jax.random.split(k_init, config.n_restarts))
        result = maximize_restarts(objective, starts, config.optim)
        a, b = sides(result.params)
        value = af(a.features, a.embeds, b.features, b.embeds)
        return a, b, value, pair_distance(a.embeds, b.embeds), result.n_steps, result.nonfinite

    return synth


def to_pair(a: QueryTrajectory, b: QueryTrajectory, source: str, **info: float) -> Pair:
    """Copies a synthesised pair to the host as a :class:`~rqst.types.Pair`."""

    def side(t: QueryTrajectory) -> Query:
        return Query(np.asarray(t.features), np.asarray(t.embeds), np.asarray(t.states), source)

    return Pair(side(a), side(b), source, dict(info))
