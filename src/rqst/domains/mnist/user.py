"""A distance-weighted k-nearest-neighbours classifier: the simulated MNIST user, which
`MnistDomain.true_labels` answers with (and so `--user simulated`).

The user labels a (decoded and re-encoded) image by the labels of its k nearest labelled
images in the VAE's latent space, each neighbour weighted by 1 / (distance + eps).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int


@functools.partial(jax.jit, static_argnames=("k", "n_classes"))
def knn_predict_proba(
    ref_latents: Float[Array, "N d"],
    ref_labels: Int[Array, " N"],
    query_latents: Float[Array, "Q d"],
    *,
    k: int = 4,
    n_classes: int = 10,
    eps: float = 1e-8,
) -> Float[Array, "Q n_classes"]:
    """Class probabilities of distance-weighted kNN: p(c|q) ∝ Σ_{j ∈ kNN(q), y_j = c} w_j.

    Neighbours are the `k` references nearest in Euclidean distance (ties broken by lower
    index), with weights w_j = 1 / (‖q − r_j‖₂ + eps); a query equal to a reference is thus
    labelled (almost) by that reference alone.

    Args:
        ref_latents: labelled reference points, `[N, d]`.
        ref_labels: their classes in `0..n_classes-1`, `[N]`.
        query_latents: points to classify, `[Q, d]`.
        k: neighbours per query (static, at most N).
        n_classes: number of classes (static).
        eps: added to distances so that weights stay finite.

    Returns:
        `[Q, n_classes]` probabilities, rows summing to one.
    """
    n_ref = ref_latents.shape[0]
    if not 1 <= k <= n_ref:
        raise ValueError(f"knn_predict_proba: k must be in 1..{n_ref} (the references), got {k}.")
    # ‖q‖² + ‖r‖² − 2 q·r picks the neighbours in O(QN) memory; their distances are then
    # recomputed exactly from differences, so a query on a reference gets distance 0.
    sq = (
        jnp.sum(query_latents**2, axis=1, keepdims=True)
        + jnp.sum(ref_latents**2, axis=1)[None, :]
        - 2.0 * query_latents @ ref_latents.T
    )
    _, idx = jax.lax.top_k(-sq, k)
    diff = ref_latents[idx] - query_latents[:, None, :]
    dist = jnp.sqrt(jnp.sum(diff**2, axis=-1))
    weights = 1.0 / (dist + eps)
    votes = jnp.sum(weights[..., None] * jax.nn.one_hot(ref_labels[idx], n_classes), axis=1)
    return votes / jnp.sum(weights, axis=1, keepdims=True)


def knn_label(
    ref_latents: Float[Array, "N d"],
    ref_labels: Int[Array, " N"],
    query_latents: Float[Array, "Q d"],
    *,
    k: int = 4,
    n_classes: int = 10,
    eps: float = 1e-8,
) -> Int[Array, " Q"]:
    """The most probable class of each query under `knn_predict_proba`, `[Q]` int32."""
    proba = knn_predict_proba(
        ref_latents, ref_labels, query_latents, k=k, n_classes=n_classes, eps=eps
    )
    return jnp.argmax(proba, axis=1).astype(jnp.int32)
