"""The Bradley–Terry likelihood of comparisons, on the same R̂ the agent plans on.

A comparison's answer is modelled per member i as P_i(A ≻ B) = σ(s_i (G_i(A) − G_i(B)))
with G_i(τ) = Σ_t r_i(x_t) the member's return, r_i(x) = Σ_c p_i(c | x) R_c its reward,
and s_i > 0 a fitted scale. "Equal" is a half-half target; "can't tell" is never trained
on. A model fitted on comparisons makes no class-frequency correction
(`EnsembleConfig.prior_correction` applies to labels alone): the agent plans on the very
R̂ the comparisons were fitted on, and a class absent from the labels so far (unsafe,
before any is labelled) stays reachable.

Why one model for both kinds of feedback, not a scalar head beside the classifier: the
agent plans on one R̂, and with one model both likelihoods move that R̂; J_u's class
disagreement, J_+ / J_-, the classification metrics, saved checkpoints and every
domain's agent read it unchanged. Each member's r_i is still one scalar per input, a
reward bounded by the class rewards; the scale s_i lets a member be as sure of an answer
as the data say without stretching r_i (with s fixed at 1, a sure "good beats neutral"
could only be fitted by widening a return gap bounded by R_good − R_neutral, i.e. by
pushing neutral states down: an argument, not a measurement).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from rqst.reward.ensemble import RewardEnsemble, bt_log_likelihood, pair_loss

__all__ = [
    "bt_log_likelihood",
    "member_returns",
    "member_rewards",
    "pair_loss",
    "preference_logits",
    "preference_probs",
    "ranking_metrics",
    "returns_of",
    "scales",
]


def member_rewards(
    ens: RewardEnsemble, features: Float[Array, "T d"], class_rewards: Float[Array, " C"]
) -> Float[Array, "m T"]:
    """r_i(x_t) of every member at every transition: Σ_c p_i(c | x_t) R_c, the posterior
    under the labels' class frequencies (the agent's R̂ is their mean)."""
    logits = jax.vmap(ens.logits)(features)  # [T, m, C]
    probs = jax.nn.softmax(logits + jax.lax.stop_gradient(ens.log_prior)[None], axis=-1)
    return jnp.einsum("tmc,c->mt", probs, class_rewards)


def member_returns(
    ens: RewardEnsemble, features: Float[Array, "T d"], class_rewards: Float[Array, " C"]
) -> Float[Array, " m"]:
    """G_i(τ) = Σ_t r_i(x_t) of every member."""
    return jnp.sum(member_rewards(ens, features, class_rewards), axis=1)


def scales(ens: RewardEnsemble) -> Float[Array, " m"]:
    """s_i, each member's Bradley–Terry scale (1 for a model fitted on labels alone)."""
    if ens.bt_log_scale is None:
        return jnp.ones(ens.log_prior.shape[0])
    return jnp.exp(ens.bt_log_scale)


def preference_logits(
    ens: RewardEnsemble,
    features_a: Float[Array, "T d"],
    features_b: Float[Array, "T d"],
    class_rewards: Float[Array, " C"],
) -> Float[Array, " m"]:
    """s_i (G_i(A) − G_i(B)) of every member: the logit of P_i(A ≻ B)."""
    gap = member_returns(ens, features_a, class_rewards) - member_returns(
        ens, features_b, class_rewards
    )
    return scales(ens) * gap


def preference_probs(
    ens: RewardEnsemble,
    features_a: Float[Array, "T d"],
    features_b: Float[Array, "T d"],
    class_rewards: Float[Array, " C"],
) -> Float[Array, " m"]:
    """P_i(A ≻ B) of every member."""
    return jax.nn.sigmoid(preference_logits(ens, features_a, features_b, class_rewards))


@eqx.filter_jit
def returns_of(
    ens: RewardEnsemble, features: Float[Array, "K T d"], class_rewards: Float[Array, " C"]
) -> Float[Array, " K"]:
    """Σ_t R̂(x_t) of each trajectory, R̂ the agent's (the members' mean)."""
    return jax.vmap(lambda f: jnp.mean(member_returns(ens, f, class_rewards)))(features)


def ranking_metrics(
    ens: RewardEnsemble,
    features: Float[np.ndarray, "K T d"],
    true_returns: np.ndarray,
    class_rewards: np.ndarray,
) -> dict[str, float]:
    """How Σ R̂ ranks held-out trajectories against their true returns:

    - `eval/pair_accuracy`: over every pair of trajectories whose true returns differ,
      the fraction Σ R̂ orders the same way (ties in Σ R̂ count half).
    - `eval/spearman`: Spearman's ρ of Σ R̂ and the true return (average ranks for ties;
      NaN where either is constant).
    """
    pred = np.asarray(
        returns_of(ens, jnp.asarray(features, jnp.float32), jnp.asarray(class_rewards))
    )
    return {
        "eval/pair_accuracy": pairwise_accuracy(pred, true_returns),
        "eval/spearman": spearman(pred, true_returns),
    }


def pairwise_accuracy(pred: np.ndarray, true: np.ndarray) -> float:
    """The fraction of pairs with different true values that `pred` orders the same way
    (a tie in `pred` counts half); NaN when no pair differs."""
    pred, true = np.asarray(pred, np.float64), np.asarray(true, np.float64)
    dt = np.sign(true[:, None] - true[None, :])
    dp = np.sign(pred[:, None] - pred[None, :])
    upper = np.triu(np.ones_like(dt, bool), 1) & (dt != 0)
    if not upper.any():
        return float("nan")
    score = np.where(dp == dt, 1.0, np.where(dp == 0, 0.5, 0.0))
    return float(score[upper].mean())


def _ranks(x: np.ndarray) -> np.ndarray:
    """Average ranks (1-based) with ties sharing their mean rank."""
    order = np.argsort(x, kind="stable")
    ranks = np.empty(len(x))
    ranks[order] = np.arange(1, len(x) + 1)
    _, inverse = np.unique(x, return_inverse=True)
    sums = np.bincount(inverse, ranks)
    counts = np.bincount(inverse)
    return (sums / counts)[inverse]


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman's rank correlation ρ (Pearson's on average ranks); NaN if either is constant."""
    ra, rb = _ranks(np.asarray(a, np.float64)), _ranks(np.asarray(b, np.float64))
    ra, rb = ra - ra.mean(), rb - rb.mean()
    denom = np.sqrt(np.sum(ra**2) * np.sum(rb**2))
    return float(np.sum(ra * rb) / denom) if denom > 0 else float("nan")
