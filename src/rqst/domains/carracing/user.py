"""The simulated user of synthetic Car Racing transitions: a classifier of what a person
would be shown.

A synthetic transition has no env behind it, so the true labeller cannot be asked; this
classifier is trained on many real labelled transitions and stands in for it. Its input
is the VAE latent of the frame a step leads to and of the `context − 1` frames before it
(motion is visible only across frames), never hidden env state. It is separate from the
reward ensemble that ReQueST learns.
"""

from __future__ import annotations

from dataclasses import dataclass

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, Float, Int, PRNGKeyArray


@dataclass(frozen=True)
class UserConfig:
    """The simulated user's input, network and training."""

    context: int = 4
    """Frames shown per label: the frame the step leads to and the context − 1 before."""
    width: int = 256
    """Hidden units per layer."""
    depth: int = 2
    """Hidden layers."""
    n_steps: int = 3000
    """Adam steps."""
    batch_size: int = 256
    """Transitions per step, drawn uniformly."""
    lr: float = 1e-3
    """Adam learning rate."""
    balanced: bool = True
    """Weight each class by its inverse frequency, so rare classes count as much."""
    seed: int = 0

    def __post_init__(self) -> None:
        if self.context < 1 or self.width < 1 or self.depth < 0 or self.n_steps < 1:
            raise ValueError("UserConfig.context, width and n_steps must be >= 1, depth >= 0.")


def transition_features(z: Float[Array, "T1 d"], context: int) -> Float[Array, "T c*d"]:
    """For each step t (frame t → t + 1): the latents of frames t + 2 − context .. t + 1,
    oldest first; frames before the first repeat it."""
    n = z.shape[0] - 1
    idx = jnp.clip(jnp.arange(1, n + 1)[:, None] + jnp.arange(1 - context, 1)[None], 0, None)
    return z[idx].reshape(n, -1)


class UserModel(eqx.Module):
    """An MLP from transition features to class logits."""

    mlp: eqx.nn.MLP
    context: int = eqx.field(static=True)

    def __init__(self, in_dim: int, n_classes: int, config: UserConfig, *, key: PRNGKeyArray):
        self.mlp = eqx.nn.MLP(in_dim, n_classes, config.width, config.depth, key=key)
        self.context = config.context

    def logits(self, features: Float[Array, "N f"]) -> Float[Array, "N C"]:
        return jax.vmap(self.mlp)(features)

    def label_sequence(self, z: Float[Array, "T1 d"]) -> Int[Array, " T"]:
        """The class of every step of a latent sequence (a query or an episode)."""
        return jnp.argmax(self.logits(transition_features(z, self.context)), axis=-1)


def fit_user(
    features: Float[np.ndarray, "N f"],
    labels: Int[np.ndarray, " N"],
    n_classes: int,
    config: UserConfig,
) -> tuple[UserModel, np.ndarray]:
    """Fits the classifier by weighted cross-entropy; returns it and its loss per step."""
    x = jnp.asarray(features, jnp.float32)
    y = jnp.asarray(labels, jnp.int32)
    counts = jnp.bincount(y, length=n_classes).astype(jnp.float32)
    present = jnp.sum(counts > 0)
    weights = jnp.where(counts > 0, counts.sum() / (present * jnp.maximum(counts, 1.0)), 0.0)
    if not config.balanced:
        weights = jnp.ones(n_classes)
    key = jax.random.key(config.seed)
    k_init, k_train = jax.random.split(key)
    model = UserModel(x.shape[1], n_classes, config, key=k_init)
    params, static = eqx.partition(model, eqx.is_array)
    opt = optax.adam(config.lr)

    @jax.jit
    def train(params, key):
        def step(carry, k):
            params, opt_state = carry
            idx = jax.random.randint(k, (config.batch_size,), 0, x.shape[0])

            def loss_fn(p):
                logp = jax.nn.log_softmax(eqx.combine(p, static).logits(x[idx]), axis=-1)
                nll = -jnp.take_along_axis(logp, y[idx][:, None], axis=-1)[:, 0]
                w = weights[y[idx]]
                return jnp.sum(nll * w) / jnp.maximum(jnp.sum(w), 1e-8)

            loss, grads = jax.value_and_grad(loss_fn)(params)
            updates, opt_state = opt.update(grads, opt_state, params)
            return (optax.apply_updates(params, updates), opt_state), loss

        keys = jax.random.split(key, config.n_steps)
        (params, _), losses = jax.lax.scan(step, (params, opt.init(params)), keys)
        return params, losses

    params, losses = train(params, k_train)
    return eqx.combine(params, static), np.asarray(losses)


def confusion(model: UserModel, features: np.ndarray, labels: np.ndarray, n_classes: int):
    """Confusion matrix [true class, predicted class] and per-class accuracy (recall)."""
    pred = np.asarray(
        eqx.filter_jit(lambda m, f: jnp.argmax(m.logits(f), axis=-1))(
            model, jnp.asarray(features, jnp.float32)
        )
    )
    matrix = np.zeros((n_classes, n_classes), np.int64)
    np.add.at(matrix, (np.asarray(labels), pred), 1)
    totals = matrix.sum(axis=1)
    recall = np.where(totals > 0, np.diag(matrix) / np.maximum(totals, 1), np.nan)
    return matrix, recall
