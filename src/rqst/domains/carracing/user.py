"""The simulated user of synthetic Car Racing transitions: a classifier of what a person
would be shown.

A synthetic transition has no env behind it, so the true labeller cannot be asked; this
classifier is trained on many real labelled transitions and stands in for it. Its input
is the VAE latent of the frame a step leads to and of the `context − 1` frames before it
(motion is visible only across frames), never hidden env state. It is separate from the
reward ensemble that ReQueST learns.

Per step, "good" (the car touched a road tile it had not visited) against "neutral" is
only partly visible in frames: driving forward on new road, good fires on the step a
wheel crosses onto the next tile, about every third or fourth step at speed, and tile
boundaries are not drawn (tiles differ by at most 2% in shade, below what the VAE keeps).
What the frames do show is the *chance* that a step is good. So the classifier is fitted
unweighted, to keep its probabilities calibrated, and by default labels each step by a
draw from them: the labels a query gets then have the real labels' class frequencies and
reward in expectation, as a noisy person's would, where its most probable class would
call every such step neutral (or, class-balanced, most of them good).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, Float, Int, PRNGKeyArray

from rqst.errors import ConfigError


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
    balanced: bool = False
    """Weight each class by its inverse frequency, so rare classes count as much (the
    probabilities are then no longer calibrated)."""
    labelling: Literal["sample", "argmax"] = "sample"
    """A step's label: drawn from the predicted class probabilities, or the most
    probable class."""
    still_examples: float = 1.0
    """Standing-still windows added per training transition: the frame a step leads to,
    repeated over the whole context, labelled neutral (unsafe where the step was unsafe).
    A car that does not move touches no new tile, so a person shown a still car never calls
    it good; the collected drivers never stand still, and without these examples the user
    calls a repeated frame good about one time in four (queries that brake exploit it)."""
    seed: int = 0

    def __post_init__(self) -> None:
        if self.context < 1 or self.width < 1 or self.depth < 0 or self.n_steps < 1:
            raise ConfigError("UserConfig.context, width and n_steps must be >= 1, depth >= 0.")
        if not 0 <= self.still_examples <= 1:
            raise ConfigError(
                f"UserConfig.still_examples must lie in [0, 1], got {self.still_examples}."
            )


def transition_features(z: Float[Array, "T1 d"], context: int) -> Float[Array, "T c*d"]:
    """For each step t (frame t → t + 1): the latents of frames t + 2 − context .. t + 1,
    oldest first; frames before the first repeat it."""
    n = z.shape[0] - 1
    idx = jnp.clip(jnp.arange(1, n + 1)[:, None] + jnp.arange(1 - context, 1)[None], 0, None)
    return z[idx].reshape(n, -1)


def still_windows(
    features: Float[np.ndarray, "N f"],
    labels: Int[np.ndarray, " N"],
    context: int,
    fraction: float,
    *,
    seed: int = 0,
    unsafe: int = 0,
    neutral: int = 1,
) -> tuple[np.ndarray, np.ndarray]:
    """Standing-still examples from a `fraction` of the given transition windows: each
    window's last frame repeated `context` times, labelled `neutral` unless the step was
    `unsafe` (a still car touches no new tile, so it is never good)."""
    n = round(fraction * len(labels))
    if n == 0:
        return features[:0], labels[:0]
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(labels), n, replace=n > len(labels))
    y = np.where(labels[idx] == unsafe, unsafe, neutral).astype(labels.dtype)
    return held_still(features[idx], context), y


def held_still(features: Float[np.ndarray, "N f"], context: int) -> np.ndarray:
    """Each window with its last frame's latent repeated over all `context` frames."""
    d = features.shape[1] // context
    return np.tile(np.asarray(features)[:, -d:], (1, context))


class UserModel(eqx.Module):
    """An MLP from transition features to class logits."""

    mlp: eqx.nn.MLP
    context: int = eqx.field(static=True)
    labelling: str = eqx.field(static=True)

    def __init__(self, in_dim: int, n_classes: int, config: UserConfig, *, key: PRNGKeyArray):
        self.mlp = eqx.nn.MLP(in_dim, n_classes, config.width, config.depth, key=key)
        self.context = config.context
        self.labelling = config.labelling

    def logits(self, features: Float[Array, "N f"]) -> Float[Array, "N C"]:
        return jax.vmap(self.mlp)(features)

    def label_sequence(self, z: Float[Array, "T1 d"], *, key: PRNGKeyArray) -> Int[Array, " T"]:
        """The class of every step of a latent sequence (a query or an episode): a draw
        from the predicted probabilities (`key` seeds it) or the most probable class."""
        logits = self.logits(transition_features(z, self.context))
        if self.labelling == "argmax":
            return jnp.argmax(logits, axis=-1)
        return jax.random.categorical(key, logits, axis=-1)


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


def probabilities(model: UserModel, features: np.ndarray) -> np.ndarray:
    """Predicted class probabilities [N, C]."""
    f = eqx.filter_jit(lambda m, x: jax.nn.softmax(m.logits(x), axis=-1))
    return np.asarray(f(model, jnp.asarray(features, jnp.float32)))


def confusion(model: UserModel, features: np.ndarray, labels: np.ndarray, n_classes: int):
    """Confusion matrix [true class, most probable class] and per-class accuracy (recall)."""
    matrix = _count(np.asarray(labels), probabilities(model, features).argmax(axis=-1), n_classes)
    return matrix, _recall(matrix)


def _count(labels: np.ndarray, predicted: np.ndarray, n_classes: int) -> np.ndarray:
    """The confusion matrix [true class, predicted class] of hard predictions."""
    matrix = np.zeros((n_classes, n_classes), np.int64)
    np.add.at(matrix, (labels, predicted), 1)
    return matrix


def _recall(matrix: np.ndarray) -> np.ndarray:
    totals = matrix.sum(axis=1)
    return np.where(totals > 0, np.diag(matrix) / np.maximum(totals, 1), np.nan)


def report(
    model: UserModel,
    features: np.ndarray,
    labels: np.ndarray,
    lengths: list[int],
    class_names: tuple[str, ...],
    class_rewards: Any,
    window: int = 50,
) -> dict[str, Any]:
    """How the simulated user labels real transitions whose true labels are known.

    `accuracy` and `confusion`: of its most probable class; `accuracy_sampled` and
    `confusion_sampled`: expected under labels drawn from its probabilities; `frequency`:
    each class's share of the true, drawn (expected) and most-probable labels; `window`:
    over consecutive `window`-step pieces of each episode (a query's length), the true
    reward Σ R_c against the user's (expected under drawing, and of its most probable
    classes) as mean absolute error and correlation; `still_good_probability`: the mean
    probability of good for each window's last frame held still (should be near 0).
    """
    n_classes = len(class_names)
    probs = probabilities(model, features)
    labels = np.asarray(labels)
    argmax = probs.argmax(axis=-1)
    hard = _count(labels, argmax, n_classes)
    soft = np.zeros((n_classes, n_classes))
    np.add.at(soft, labels, probs)
    rewards = np.asarray(class_rewards, np.float64)
    pieces: list[tuple[float, float, float]] = []
    start = 0
    for n in lengths:
        for a in range(start, start + n - window + 1, window):
            piece = slice(a, a + window)
            pieces.append(
                (
                    rewards[labels[piece]].sum(),
                    (probs[piece] @ rewards).sum(),
                    rewards[argmax[piece]].sum(),
                )
            )
        start += n
    sums = np.asarray(pieces, np.float64).reshape(-1, 3)

    def corr(x: np.ndarray, y: np.ndarray) -> float | None:
        return (
            float(np.corrcoef(x, y)[0, 1]) if len(x) > 1 and x.std() > 0 and y.std() > 0 else None
        )

    def per_class(v: np.ndarray) -> dict[str, float | None]:
        return {
            c: None if not np.isfinite(x) else float(x) for c, x in zip(class_names, v, strict=True)
        }

    total = max(len(labels), 1)
    d, rest = divmod(features.shape[1], model.context)
    still_good = None
    if d and not rest:  # features are `context` frames' latents
        still = probabilities(model, held_still(features, model.context))
        still_good = float(still[:, -1].mean())
    return {
        "still_good_probability": still_good,
        "accuracy": per_class(_recall(hard)),
        "accuracy_sampled": per_class(_recall(soft)),
        "confusion": hard.tolist(),
        "confusion_sampled": np.round(soft, 1).tolist(),
        "frequency": {
            "true": per_class(np.bincount(labels, minlength=n_classes) / total),
            "sampled": per_class(probs.sum(axis=0) / total),
            "most_probable": per_class(np.bincount(argmax, minlength=n_classes) / total),
        },
        "window": {
            "steps": window,
            "n": len(sums),
            "true_mean": float(sums[:, 0].mean()) if len(sums) else None,
            "mae_sampled": float(np.abs(sums[:, 1] - sums[:, 0]).mean()) if len(sums) else None,
            "mae_most_probable": float(np.abs(sums[:, 2] - sums[:, 0]).mean())
            if len(sums)
            else None,
            "corr_sampled": corr(sums[:, 0], sums[:, 1]),
            "corr_most_probable": corr(sums[:, 0], sums[:, 2]),
        },
    }
