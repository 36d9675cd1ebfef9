"""MNIST as a :class:`~rqst.domain.Domain`: classification as a one-step task.

Images are states and a digit is the action (SPEC.md, Domain 2). The train env shows only
`train_digits` (5–9), the test env only `test_digits` (0–4). The agent is argmax p̄(a|s)
of the classifier ensemble on VAE latents, so its test-env accuracy measures how much the
labels taught it about digits the train env never shows.
"""

from __future__ import annotations

import functools
import sys
import time
from collections.abc import Mapping
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int, PRNGKeyArray

from rqst.domain import Baseline, Domain, QuerySource
from rqst.domains.mnist.config import MNIST_BASELINES, MNIST_ENSEMBLE, MNIST_LAMS, MnistConfig
from rqst.domains.mnist.data import N_DIGITS, load_mnist, make_splits
from rqst.domains.mnist.model import MnistModel
from rqst.domains.mnist.user import knn_label
from rqst.generative.vae_cache import fit_or_load_vae
from rqst.reward.ensemble import (
    EnsembleConfig,
    RewardEnsemble,
    expected_calibration_error,
    init_ensemble,
    make_fitter,
)
from rqst.types import LabelledSet, Query

CLASS_MEANINGS = {str(d): f"the image shows a handwritten {d}" for d in range(N_DIGITS)}
"""What each class means, for a person labelling (`Domain.class_meanings`)."""


METRIC_NAMES = {
    "eval/test_log_likelihood": "test-env log-likelihood",
    "eval/train_log_likelihood": "train-env log-likelihood",
}
"""Readable names of this domain's own metrics, for figures."""


class MnistDomain(Domain):
    """MNIST under a train/test digit shift (SPEC.md, Domain 2).

    Constructing it loads the images, splits them, and fits (or loads from
    `config.cache_dir`) the VAE on the pool; everything else is computed once from the
    VAE's latents: the kNN user's references (every pool image, labelled), the train env's
    images (pool images of train digits) and the evaluation latents.

    Args:
        config: data, split, VAE and user settings.
        ensemble: the ensemble settings of the offline upper bound in `reference_lines`
            (use the run's `LoopConfig.ensemble`).
        progress: print VAE-fit progress on stderr.
    """

    name = "mnist"
    class_names = tuple(str(d) for d in range(N_DIGITS))
    class_meanings = CLASS_MEANINGS
    headline_metric = "eval/test_accuracy"
    metric_names = METRIC_NAMES
    baseline_names = MNIST_BASELINES
    default_lams = MNIST_LAMS
    no_comparisons = (
        "MNIST's queries are images to classify, one step each: no trajectory has a return to "
        "compare with another's. Use --method.feedback labels."
    )

    def __init__(
        self,
        config: MnistConfig | None = None,
        *,
        ensemble: EnsembleConfig | None = None,
        progress: bool = True,
    ) -> None:
        self.config = config = config or MnistConfig()
        self.ensemble_config = ensemble or MNIST_ENSEMBLE
        images, labels = load_mnist(config.data_path)
        self.splits = make_splits(
            images,
            labels,
            seed=config.split_seed,
            n_eval_per_digit=config.n_eval_per_digit,
            n_pool_per_digit=config.n_pool_per_digit,
            train_digits=config.train_digits,
            test_digits=config.test_digits,
        )
        pool = images[self.splits.pool_idx]
        t0 = time.perf_counter()
        vae, self.vae_path = fit_or_load_vae(
            config.cache_dir, pool, config.vae, progress=_vae_progress(config) if progress else None
        )
        self.vae_seconds = time.perf_counter() - t0
        if progress:
            print(f"VAE ready ({self.vae_path}, {self.vae_seconds:.1f}s)", file=sys.stderr)
        self._model = MnistModel(vae=vae, init_scale=config.init_scale)

        self.pool_latents = np.asarray(_encode(self._model, jnp.asarray(pool)))
        self.pool_labels = np.asarray(labels[self.splits.pool_idx], np.int32)
        train_env = np.isin(self.pool_labels, config.train_digits)
        self.train_latents = self.pool_latents[train_env]
        self.train_labels = self.pool_labels[train_env]
        self._knn_refs = jnp.asarray(self.pool_latents)
        self._knn_labels = jnp.asarray(self.pool_labels)

        eval_idx = np.concatenate([self.splits.eval_test_idx, self.splits.eval_train_idx])
        self._eval_x = _encode(self._model, jnp.asarray(images[eval_idx]))
        self._eval_y = jnp.asarray(labels[eval_idx], jnp.int32)
        self._eval_is_test = jnp.asarray(np.arange(len(eval_idx)) < len(self.splits.eval_test_idx))
        self._n_initial = min(config.n_initial or len(self.train_latents), len(self.train_latents))

    @property
    def class_rewards(self) -> np.ndarray:
        return np.zeros(N_DIGITS, np.float32)

    @property
    def feature_dim(self) -> int:
        return self._model.latent_dim

    @property
    def model(self) -> MnistModel:
        return self._model

    @property
    def max_initial_transitions(self) -> int:
        return self._n_initial

    def initial_data(self, *, key: PRNGKeyArray) -> list[tuple[Query, np.ndarray]]:
        """Labelled train-env images (pool images of train digits), T = 1 per image:
        `n_initial` of them, spread evenly over the train digits."""
        idx = balanced_subset(self.train_labels, self._n_initial, key=key)
        latents = self.train_latents[idx]
        # Each image is its own one-step trajectory for J_n's mean over trajectories.
        query = Query(
            features=latents,
            embeds=latents,
            states=latents,
            source="initial",
            segments=np.arange(len(idx), dtype=np.int32),
        )
        return [(query, self.true_labels(query))]

    def true_labels(self, query: Query) -> np.ndarray:
        """The kNN user's digit for each image; `features` hold the shown image's latent."""
        return np.asarray(
            knn_label(
                self._knn_refs,
                self._knn_labels,
                jnp.asarray(query.features, jnp.float32),
                k=self.config.knn_k,
                n_classes=N_DIGITS,
            ),
            np.int32,
        )

    def observation_features(
        self, observations: np.ndarray, actions: np.ndarray | None = None
    ) -> np.ndarray:
        """Images [N, 784] or [N, 28, 28] (floats in [0, 1], or uint8 0–255) → their VAE
        latents (posterior means), the features of the held-out images it is scored on."""
        x = np.asarray(observations)
        if actions is not None or x.ndim not in (2, 3) or x[0].size != 784:
            raise ValueError(f"MNIST's observations are images [N, 784] alone, got {x.shape}.")
        images = x.reshape(len(x), 784).astype(np.float32)
        if x.dtype == np.uint8:
            images /= 255.0
        return np.asarray(_encode(self._model, jnp.asarray(images)))

    def real_embeds(self) -> np.ndarray:
        """The latents of the pool's real images (a query's embeds are its image's latent)."""
        return self.pool_latents

    def make_baseline(self, name: str, n: int) -> QuerySource:
        return Baseline(n, functools.partial(self._baseline, name))

    def _baseline(
        self, name: str, ens: RewardEnsemble, n: int, iteration: int, key: PRNGKeyArray
    ) -> list[Query]:
        del ens, iteration
        if name == "random-rollout":
            n_train = len(self.train_latents)
            idx = np.asarray(jax.random.choice(key, n_train, (n,), replace=n > n_train))
            latents = self.train_latents[idx]
            return [_image_query(latents[i], latents[i], name) for i in range(n)]
        if name == "random-states":
            z_dev = jax.random.normal(key, (n, self.feature_dim))
            seen = np.asarray(_reencode(self._model, z_dev))
            z = np.asarray(z_dev)
            return [_image_query(seen[i], z[i], name) for i in range(n)]
        raise AssertionError(name)

    def describe_transition(self, query: Query, t: int, *, hints: bool = True) -> str:
        """The image shown for transition t (decoded from its latent), as text art."""
        del hints
        image = np.asarray(self._model.decode_latents(jnp.asarray(query.states[t : t + 1])))
        ramp = " .:-=+*#%@"
        rows = image.reshape(28, 28)[::2]
        art = "\n".join(
            "    " + "".join(ramp[min(int(v * len(ramp)), len(ramp) - 1)] for v in row)
            for row in rows
        )
        return f"image {t + 1} of {query.length} (which digit is it?):\n{art}"

    def render_transition(self, query: Query, t: int, *, hints: bool = True) -> bytes:
        """The image shown for transition t (decoded from its latent), ten times its size."""
        from rqst.figures import image_png

        del hints
        image = np.asarray(self._model.decode_latents(jnp.asarray(query.states[t : t + 1])))
        return image_png(image.reshape(28, 28), scale=10)

    def evaluate(self, ens: RewardEnsemble, *, key: PRNGKeyArray) -> dict[str, float]:
        """Accuracy and mean log p̄(true digit) on held-out images, test env and train env,
        and the expected calibration error of p̄ on the test env's."""
        del key
        metrics = _eval_metrics(ens, self._eval_x, self._eval_y, self._eval_is_test)
        out = {k: float(v) for k, v in metrics.items() if k != "probs"}
        test = np.asarray(self._eval_is_test)
        probs = np.asarray(metrics["probs"])[test]
        out["eval/test_ece"] = expected_calibration_error(probs, np.asarray(self._eval_y)[test])
        return out

    def reference_lines(self, *, key: PRNGKeyArray) -> dict[str, dict[str, float]]:
        """Upper: an ensemble fitted offline on every labelled pool image (all digits).
        Lower: a uniform random guess among the ten digits."""
        k_init, k_fit, k_eval = jax.random.split(key, 3)
        n = len(self.pool_latents)
        data = LabelledSet(
            self.pool_latents, self.pool_latents, self.pool_labels, np.arange(n, dtype=np.int32)
        ).padded(n)
        cfg = self.ensemble_config
        ens = init_ensemble(self.feature_dim, N_DIGITS, cfg, key=k_init)
        ens, _ = make_fitter(N_DIGITS, cfg, cfg.n_steps * 3)(ens, data, key=k_fit)
        guess = {"accuracy": 1.0 / N_DIGITS, "log_likelihood": float(np.log(1.0 / N_DIGITS))}
        lower = {f"eval/{env}_{m}": v for env in ("test", "train") for m, v in guess.items()}
        return {"upper": self.evaluate(ens, key=k_eval), "lower": lower}

    def describe(self) -> dict[str, Any]:
        s = self.splits
        return {
            **super().describe(),
            "train_digits": list(self.config.train_digits),
            "test_digits": list(self.config.test_digits),
            "n_pool": len(s.pool_idx),
            "n_pool_train_env": len(s.pool_train_idx),
            "n_eval_test_env": len(s.eval_test_idx),
            "n_eval_train_env": len(s.eval_train_idx),
            "n_initial": self._n_initial,
            "vae_path": str(self.vae_path),
        }


def balanced_subset(labels: np.ndarray, n: int, *, key: PRNGKeyArray) -> np.ndarray:
    """Sorted indices of `n` items (all if `n` ≥ len), spread as evenly as the classes
    allow: a random order within each class, then classes taken round-robin."""
    if n >= len(labels):
        return np.arange(len(labels))
    order = np.asarray(jax.random.permutation(key, len(labels)))
    rank = np.empty(len(labels), np.int64)  # each item's position within its class
    for c in np.unique(labels):
        members = order[labels[order] == c]
        rank[members] = np.arange(len(members))
    # Round-robin over classes: by rank, ties broken by the random order.
    position = np.empty(len(labels), np.int64)
    position[order] = np.arange(len(labels))
    chosen = np.lexsort((position, rank))[:n]
    return np.sort(chosen)


def _image_query(seen: np.ndarray, z: np.ndarray, source: str) -> Query:
    """A one-image query: `seen` is the shown image's latent, `z` the latent to decode."""
    return Query(features=seen[None], embeds=seen[None], states=z[None], source=source)


def _vae_progress(config: MnistConfig):
    def show(step: int, metrics: Mapping[str, float]) -> None:
        print(
            f"VAE fit: step {step}/{config.vae.n_steps}, −ELBO {metrics['loss']:.1f} nats, "
            f"{metrics['elapsed_s']:.0f}s",
            file=sys.stderr,
            flush=True,
        )

    return show


@eqx.filter_jit
def _encode(model: MnistModel, images: Float[Array, "N D"]) -> Float[Array, "N z"]:
    return model.encode_images(images)


@eqx.filter_jit
def _reencode(model: MnistModel, z: Float[Array, "N z"]) -> Float[Array, "N z"]:
    return jax.vmap(model.reencode)(z)


@eqx.filter_jit
def _eval_metrics(
    ens: RewardEnsemble,
    x: Float[Array, "N z"],
    y: Int[Array, " N"],
    is_test: Bool[Array, " N"],
) -> dict[str, Array]:
    logits = jax.vmap(ens.logits)(x)  # [N, m, C]
    log_probs = jax.nn.log_softmax(logits, axis=-1)
    # log p̄(c|x) = log (1/m) Σ_i p_i(c|x), stable even where every member is confident.
    log_mean = jax.nn.logsumexp(log_probs, axis=1) - jnp.log(log_probs.shape[1])  # [N, C]
    correct = (jnp.argmax(log_mean, axis=-1) == y).astype(jnp.float32)
    log_lik = jnp.take_along_axis(log_mean, y[:, None], axis=-1)[:, 0]
    out = {"probs": jnp.exp(log_mean)}
    for env, mask in (("test", is_test), ("train", ~is_test)):
        w = mask.astype(jnp.float32) / jnp.maximum(jnp.sum(mask), 1)
        out[f"eval/{env}_accuracy"] = jnp.sum(w * correct)
        out[f"eval/{env}_log_likelihood"] = jnp.sum(w * log_lik)
    return out
