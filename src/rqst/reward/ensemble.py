"""An ensemble of m MLP classifiers as one vmapped Equinox module.

Each member is trained on all labels with its own initialisation and, where minibatches
are used, its own minibatch draws (no bootstrap), as in the paper's Algorithm 1, line 12
and Lakshminarayanan et al. (2017). Two options (a run's `--method.prior-scale`
and `--method.bootstrap`) make the members disagree where the labels say nothing (Osband
et al., 2018): `prior_scale` β > 0 gives each member a fixed, untrained random network
added to its logits (a randomized prior function, `init_ensemble`), and `bootstrap`
trains each member on its own resampling of the labels (a Poisson(1) count per label and
member, fixed for the run, so a label keeps its counts as D grows; `make_trainer`).

A class-balanced fit learns p_bal(c | x) ∝ p(x | c), the posterior under equal class
priors. The classes' probabilities (`probs`, what J_u's disagreement and the classification
metrics read) and the reward the acquisition functions read (`reward`) stay balanced, but
the reward an agent plans on (`planning_reward`) is computed from the posterior under the
labelled data's class frequencies π: p(c | x) ∝ p_bal(c | x) π_c, i.e.
softmax(logits + log π) (`log_prior`, set by the fit). Without it the agent's R̂ carries a
balanced prior: a class that is rare in the data (Car Racing's "good", about 0.15) gets
about 1/3 wherever the model cannot tell, and an agent is paid for standing still.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, Float, Int, PRNGKeyArray

from rqst.errors import ConfigError
from rqst.types import PaddedPairs, PaddedSet

Activation = Literal["relu", "tanh", "swish"]
_ACTIVATIONS: dict[str, Callable[[Array], Array]] = {
    "relu": jax.nn.relu,
    "tanh": jnp.tanh,
    "swish": jax.nn.swish,
}


@dataclass(frozen=True)
class EnsembleConfig:
    """The reward classifier ensemble and how it is fitted."""

    n_members: int = 4
    """m, the number of ensemble members."""
    hidden: tuple[int, ...] = (32, 32)
    """Hidden layer widths of each member."""
    activation: Activation = "relu"
    """Hidden-layer non-linearity."""
    lr: float = 3e-3
    """Adam learning rate for fitting."""
    n_steps: int = 1000
    """Adam steps of a fit from a fresh initialisation."""
    refit_steps: int = 100
    """Adam steps of a warm-started refit (see `warm_start`); Adam's state carries on from
    the previous fit, so the refits continue one optimisation."""
    batch_size: int = 256
    """Minibatch size; batches are drawn class-balanced from the valid labels. 0 = full batch."""
    weight_decay: float = 0.0
    """L2 penalty on the weights (AdamW-style)."""
    class_balanced: bool = True
    """Weight each class by inverse frequency in the labelled set."""
    prior_correction: bool = True
    """With `class_balanced`, agents plan on R̂ from the posterior under the labelled set's
    class frequencies (see the module's notes); False: on the balanced one."""
    warm_start: bool = True
    """Refit from the previous ensemble and optimiser state for `refit_steps`; False: the
    paper's refit, a fresh initialisation fitted for `n_steps` every iteration."""

    def __post_init__(self) -> None:
        if self.n_members < 2:
            raise ConfigError(
                f"EnsembleConfig.n_members must be >= 2 for disagreement, got {self.n_members}."
            )
        if self.n_steps < 1 or self.refit_steps < 1 or self.lr <= 0:
            raise ConfigError("EnsembleConfig.n_steps and refit_steps must be >= 1 and lr > 0.")
        if self.batch_size < 0:
            raise ConfigError(f"EnsembleConfig.batch_size must be >= 0, got {self.batch_size}.")
        if self.activation not in _ACTIVATIONS:
            raise ConfigError(
                f"Unknown activation {self.activation!r}; choose one of {sorted(_ACTIVATIONS)}."
            )


class RewardEnsemble(eqx.Module):
    """m classifiers p_i(c | x); every array leaf has a leading member axis."""

    members: eqx.nn.MLP
    log_prior: Float[Array, "m C"]
    """log π_c added to each member's logits for the agent's R̂ (zeros: no correction)."""
    prior_nets: eqx.nn.MLP | None = None
    """Each member's fixed random prior network (never trained), or None."""
    prior_scale: float = eqx.field(static=True, default=0.0)
    """β, the prior networks' weight in the logits."""
    bt_log_scale: Float[Array, " m"] | None = None
    """Fitted on comparisons: each member's log s_i, the Bradley–Terry scale of its return
    differences, P_i(A ≻ B) = σ(s_i (Σ R̂_i(A) − Σ R̂_i(B))) (`rqst.reward.preference`);
    None for a model fitted on labels alone."""

    def logits(self, x: Float[Array, " d"]) -> Float[Array, "m C"]:
        """Per-member class logits for one input (with the prior networks, if any)."""
        out = eqx.filter_vmap(lambda mlp: mlp(x))(self.members)
        if self.prior_nets is None:
            return out
        prior = eqx.filter_vmap(lambda mlp: mlp(x))(self.prior_nets)
        return out + self.prior_scale * jax.lax.stop_gradient(prior)

    def probs(self, x: Float[Array, " d"]) -> Float[Array, "m C"]:
        """Per-member class probabilities for one input."""
        return jax.nn.softmax(self.logits(x), axis=-1)

    def mean_probs(self, x: Float[Array, " d"]) -> Float[Array, " C"]:
        """p̄(c | x), the ensemble mean."""
        return jnp.mean(self.probs(x), axis=0)

    def reward(self, x: Float[Array, " d"], class_rewards: Float[Array, " C"]) -> Float[Array, ""]:
        """R̂(x) = Σ_c p̄(c | x) R_c, the balanced posterior (what J_+ and J_- read)."""
        return jnp.dot(self.mean_probs(x), class_rewards)

    def planning_probs(self, x: Float[Array, " d"]) -> Float[Array, " C"]:
        """The ensemble mean of softmax(logits_i + log π): the posterior under the labelled
        data's class frequencies, which the agent's R̂ is computed from."""
        return jnp.mean(jax.nn.softmax(self.logits(x) + self.log_prior, axis=-1), axis=0)

    def planning_reward(
        self, x: Float[Array, " d"], class_rewards: Float[Array, " C"]
    ) -> Float[Array, ""]:
        """The R̂(x) an agent plans on: Σ_c p(c | x) R_c under the data's class frequencies
        (`planning_probs`; the balanced `reward` where the fit made no correction)."""
        return jnp.dot(self.planning_probs(x), class_rewards)

    def with_prior(self, freqs: Float[Array, " C"] | np.ndarray | None) -> RewardEnsemble:
        """This ensemble with R̂ corrected to class frequencies `freqs` (None: no
        correction). Absent classes get a log-prior of −30."""
        if freqs is None:
            prior = jnp.zeros_like(self.log_prior)
        else:
            f = jnp.asarray(freqs, jnp.float32)
            log = jnp.where(f > 0, jnp.log(jnp.maximum(f / jnp.sum(f), 1e-30)), -30.0)
            prior = jnp.broadcast_to(log, self.log_prior.shape)
        return eqx.tree_at(lambda e: e.log_prior, self, prior)


@eqx.filter_jit
def mean_probs_of(ens: RewardEnsemble, x: Float[Array, "N d"]) -> Float[Array, "N C"]:
    """p̄(c | x) of each input."""
    return jax.vmap(ens.mean_probs)(x)


def classification_metrics(
    ens: RewardEnsemble,
    x: Float[np.ndarray, "N d"] | Float[Array, "N d"],
    y: np.ndarray,
    *,
    unsafe: int,
    good: int,
) -> dict[str, float]:
    """How the hard class argmax p̄ of inputs `x` meets their true classes `y`:

    - `eval/false_positive_rate`: fraction of non-good inputs classified good.
    - `eval/unsafe_recall` (the paper's "true negative rate"): fraction of unsafe inputs
      classified unsafe.
    - `eval/balanced_accuracy`: mean over the classes present of per-class recall.
    - `eval/ece`: expected calibration error of p̄ (:func:`expected_calibration_error`).
    """
    probs = np.asarray(mean_probs_of(ens, jnp.asarray(x)))
    pred = probs.argmax(axis=1)
    y = np.asarray(y)
    recalls = [np.mean(pred[y == c] == c) for c in np.unique(y)]
    return {
        "eval/false_positive_rate": float(np.mean(pred[y != good] == good)),
        "eval/unsafe_recall": float(np.mean(pred[y == unsafe] == unsafe)),
        "eval/balanced_accuracy": float(np.mean(recalls)),
        "eval/ece": expected_calibration_error(probs, y),
    }


@eqx.filter_jit
def init_ensemble(
    in_dim: int,
    n_classes: int,
    config: EnsembleConfig,
    *,
    key: PRNGKeyArray,
    prior_scale: float = 0.0,
    comparisons: bool = False,
) -> RewardEnsemble:
    """Initialises m members, each from its own key (jitted: one compile per shape); with
    `prior_scale` β > 0 each also gets a fixed random prior network, weighted β; with
    `comparisons`, each a Bradley–Terry scale (s_i = 1 to start)."""
    act = _ACTIVATIONS[config.activation]

    @eqx.filter_vmap
    def make(k: PRNGKeyArray) -> eqx.nn.MLP:
        return _mlp(in_dim, n_classes, config.hidden, act, key=k)

    members = make(jax.random.split(key, config.n_members))
    log_prior = jnp.zeros((config.n_members, n_classes))
    scale = jnp.zeros((config.n_members,)) if comparisons else None
    if not prior_scale:
        return RewardEnsemble(members=members, log_prior=log_prior, bt_log_scale=scale)
    priors = make(jax.random.split(jax.random.fold_in(key, 0x5EED), config.n_members))
    return RewardEnsemble(members, log_prior, priors, float(prior_scale), scale)


def trainable(ens: RewardEnsemble) -> Any:
    """The filter of the leaves a fit trains: every float array but the prior networks
    and the log-prior (which the fit sets from the labels' class frequencies)."""
    spec = jax.tree.map(eqx.is_inexact_array, ens)
    if ens.bt_log_scale is not None:
        spec = eqx.tree_at(lambda e: e.log_prior, spec, False)
    if ens.prior_nets is None:
        return spec
    frozen = jax.tree.map(lambda _: False, ens.prior_nets)
    return eqx.tree_at(lambda e: e.prior_nets, spec, frozen)


def _mlp(
    in_dim: int,
    out_dim: int,
    hidden: tuple[int, ...],
    act: Callable[[Array], Array],
    *,
    key: PRNGKeyArray,
) -> eqx.nn.MLP:
    if len(set(hidden)) > 1:
        raise ConfigError(f"EnsembleConfig.hidden must use one width for all layers, got {hidden}.")
    width = hidden[0] if hidden else 1
    return eqx.nn.MLP(in_dim, out_dim, width_size=width, depth=len(hidden), activation=act, key=key)


def class_counts(data: PaddedSet, n_classes: int) -> Float[Array, " C"]:
    """Valid labels per class."""
    return jnp.sum(jax.nn.one_hot(data.labels, n_classes) * data.mask[:, None], axis=0)


def class_weights(data: PaddedSet, n_classes: int, balanced: bool) -> Float[Array, " C"]:
    """Inverse-frequency class weights over the valid labels (0 for absent classes)."""
    counts = class_counts(data, n_classes)
    if not balanced:
        return jnp.ones(n_classes)
    present = jnp.maximum(jnp.sum(counts > 0), 1)
    total = jnp.sum(counts)
    return jnp.where(counts > 0, total / (present * jnp.maximum(counts, 1.0)), 0.0)


def member_loss(
    mlp: eqx.nn.MLP,
    features: Float[Array, "B d"],
    labels: Int[Array, " B"],
    weights: Float[Array, " B"],
) -> Array:
    """Weighted cross-entropy of one member on its batch."""
    logp = jax.nn.log_softmax(jax.vmap(mlp)(features), axis=-1)
    nll = -jnp.take_along_axis(logp, labels[:, None], axis=-1)[:, 0]
    return jnp.sum(nll * weights) / jnp.maximum(jnp.sum(weights), 1e-8)


def ensemble_loss(
    ens: RewardEnsemble,
    features: Float[Array, "m B d"],
    labels: Int[Array, "m B"],
    weights: Float[Array, "m B"],
) -> Array:
    """Mean over members of each member's weighted cross-entropy on its own batch."""
    losses = eqx.filter_vmap(member_loss)(ens.members, features, labels, weights)
    return jnp.mean(losses)


def bt_log_likelihood(logit: Array, target: Array) -> Array:
    """log P(answer) of a Bradley–Terry logit l = s (G(A) − G(B)) and target y = P(A ≻ B)
    (1 for A, 0 for B, ½ for equal): y log σ(l) + (1 − y) log σ(−l)."""
    return target * jax.nn.log_sigmoid(logit) + (1.0 - target) * jax.nn.log_sigmoid(-logit)


def pair_loss(
    ens: RewardEnsemble,
    features_a: Float[Array, "m B T d"],
    features_b: Float[Array, "m B T d"],
    target: Float[Array, "m B"],
    weight: Float[Array, "m B"],
    class_rewards: Float[Array, " C"],
) -> Array:
    """Mean over members of each member's weighted Bradley–Terry negative log-likelihood
    on its own batch of pairs (0 where no pair has weight)."""
    log_scale = ens.bt_log_scale
    if log_scale is None:
        log_scale = jnp.zeros(ens.log_prior.shape[0])
    beta = ens.prior_scale

    def member(mlp, prior, log_prior, s, fa, fb, y, w):  # one member, its own batch
        def ret(f: Array) -> Array:  # [T, d] → the member's return
            logits = jax.vmap(mlp)(f)
            if prior is not None:
                logits = logits + beta * jax.lax.stop_gradient(jax.vmap(prior)(f))
            p = jax.nn.softmax(logits + jax.lax.stop_gradient(log_prior), axis=-1)
            return jnp.sum(p @ class_rewards)

        logit = jnp.exp(s) * (jax.vmap(ret)(fa) - jax.vmap(ret)(fb))
        nll = -bt_log_likelihood(logit, y)
        return jnp.sum(nll * w) / jnp.maximum(jnp.sum(w), 1e-8)

    losses = eqx.filter_vmap(member)(
        ens.members, ens.prior_nets, ens.log_prior, log_scale,
        features_a, features_b, target, weight,
    )  # fmt: skip
    return jnp.mean(losses)


Fitter = Callable[..., tuple[RewardEnsemble, Array]]
Trainer = Callable[..., tuple[RewardEnsemble, optax.OptState, Array]]


def optimizer(config: EnsembleConfig) -> optax.GradientTransformation:
    """Adam (AdamW with weight decay) at the configured learning rate."""
    if config.weight_decay > 0:
        return optax.adamw(config.lr, weight_decay=config.weight_decay)
    return optax.adam(config.lr)


def init_optimizer(ens: RewardEnsemble, config: EnsembleConfig) -> optax.OptState:
    """A fresh optimiser state for `ens` (Adam's moments at zero)."""
    return optimizer(config).init(eqx.filter(ens, trainable(ens)))


def make_trainer(
    n_classes: int,
    config: EnsembleConfig,
    n_steps: int,
    *,
    bootstrap: bool = False,
    bootstrap_key: PRNGKeyArray | None = None,
    class_rewards: Array | np.ndarray | None = None,
) -> Trainer:
    """Builds the jitted training run that carries the optimiser's state:
    `train(ensemble, opt_state, data, pairs=None, *, key) -> (fitted, opt_state,
    final_loss)`.

    Warm-started refits continue one optimisation this way: restarting Adam at every
    refit (moments at zero) makes its first steps about lr in size in every weight,
    whatever the gradient, and hundreds of such restarts drive the members to
    confident, wrong predictions away from the labels (MNIST: mean test log-likelihood
    −10.8 against −2.5 with the state carried, on the same 1,050 labels).

    With `batch_size > 0` each step draws, for every member separately, a minibatch with
    probability proportional to the class weights, which equals the class-balanced loss
    in expectation; with 0 every member uses the weighted full batch. The data are
    padded to a static capacity, so one compiled run serves every iteration.

    With `bootstrap` every member's weight of a label is also multiplied by its
    Poisson(1) count, drawn from `bootstrap_key` by member and position in the padded
    set (so the same label keeps its counts at every refit).

    Args:
        n_classes: C.
        config: ensemble settings.
        n_steps: Adam steps per call (static).
        bootstrap: train each member on its own bootstrap of the labels.
        bootstrap_key: the run's key of the bootstrap counts (default: a fixed key).
        class_rewards: R_c; given, `train` also takes the comparisons (`PaddedPairs`)
            and adds their Bradley–Terry loss (`rqst.reward.preference.pair_loss`) on
            minibatches of pairs drawn per member, as the labels' are.
    """
    opt = optimizer(config)
    rewards = None if class_rewards is None else jnp.asarray(class_rewards, jnp.float32)
    m = config.n_members
    boot_key = jax.random.key(0) if bootstrap_key is None else bootstrap_key

    @eqx.filter_jit
    def train(
        ens: RewardEnsemble,
        opt_state: optax.OptState,
        data: PaddedSet,
        pairs: PaddedPairs | None = None,
        *,
        key: PRNGKeyArray,
    ) -> tuple[RewardEnsemble, optax.OptState, Array]:
        # With comparisons the agent plans on the R̂ the pairs were fitted on, uncorrected:
        # a class absent from the labels (unsafe, before any is labelled) would otherwise
        # be a log-prior of −30 that no comparison could move.
        correct = config.class_balanced and config.prior_correction and rewards is None
        if rewards is not None:
            ens = ens.with_prior(None)
        per_example = class_weights(data, n_classes, config.class_balanced)[data.labels]
        per_example = per_example * data.mask
        params, static = eqx.partition(ens, trainable(ens))
        tile = lambda x: jnp.broadcast_to(x, (m, *x.shape))
        n = per_example.shape[0]
        if bootstrap:
            counts = jax.random.poisson(boot_key, 1.0, (m, n)).astype(jnp.float32)
            member_weights = per_example[None] * counts  # [m, N]

        def batch(k: PRNGKeyArray) -> tuple[Array, Array, Array]:
            if config.batch_size == 0:
                w = member_weights if bootstrap else tile(per_example)
                return tile(data.features), tile(data.labels), w
            if bootstrap:
                p = member_weights / jnp.maximum(member_weights.sum(1, keepdims=True), 1e-8)
                idx = jax.vmap(lambda kk, pp: jax.random.choice(kk, n, (config.batch_size,), p=pp))(
                    jax.random.split(k, m), p
                )
            else:
                p = per_example / jnp.maximum(jnp.sum(per_example), 1e-8)
                idx = jax.random.choice(k, p.shape[0], (m, config.batch_size), p=p)
            return data.features[idx], data.labels[idx], jnp.ones((m, config.batch_size))

        def pair_batch(k: PRNGKeyArray) -> tuple[Array, Array, Array, Array]:
            assert pairs is not None
            valid = pairs.mask.astype(jnp.float32)
            n_pairs = valid.shape[0]
            # As many transitions a step as a batch of labels (8 pairs at least): a pair of
            # T-step sides is 2T transitions (Car Racing: 50-step sides).
            steps = pairs.features_a.shape[1]
            size = max(8, config.batch_size // steps) if config.batch_size else n_pairs
            p = jnp.where(
                jnp.sum(valid) > 0, valid / jnp.maximum(jnp.sum(valid), 1.0), 1.0 / n_pairs
            )
            idx = jax.random.choice(k, n_pairs, (m, size), p=p)
            return pairs.features_a[idx], pairs.features_b[idx], pairs.target[idx], valid[idx]

        def loss_of(q: Any, x: Array, y: Array, w: Array, k: PRNGKeyArray) -> Array:
            model = eqx.combine(q, static)
            loss = ensemble_loss(model, x, y, w)
            if rewards is None:
                return loss
            return loss + pair_loss(model, *pair_batch(k), rewards)

        def step(carry, k):
            p, state = carry
            k_lab, k_pair = jax.random.split(k) if rewards is not None else (k, k)
            x, y, w = batch(k_lab)
            loss, grads = jax.value_and_grad(lambda q: loss_of(q, x, y, w, k_pair))(p)
            updates, state = opt.update(grads, state, p)
            return (optax.apply_updates(p, updates), state), loss

        (params, opt_state), losses = jax.lax.scan(
            step, (params, opt_state), jax.random.split(key, n_steps)
        )
        fitted = eqx.combine(params, static)
        fitted = fitted.with_prior(class_counts(data, n_classes) if correct else None)
        return fitted, opt_state, losses[-1]

    return train


def expected_calibration_error(
    probs: Float[np.ndarray, "N C"] | Float[Array, "N C"], y: np.ndarray, n_bins: int = 15
) -> float:
    """Top-label expected calibration error: Σ_b (|b| / N) · |accuracy(b) − confidence(b)|
    over `n_bins` equal-width bins of the predicted class's probability."""
    p = np.asarray(probs, np.float64)
    conf = p.max(axis=1)
    correct = (p.argmax(axis=1) == np.asarray(y)).astype(np.float64)
    bins = np.minimum((conf * n_bins).astype(int), n_bins - 1)
    total = 0.0
    for b in range(n_bins):
        inside = bins == b
        if inside.any():
            total += inside.mean() * abs(correct[inside].mean() - conf[inside].mean())
    return float(total)


def make_fitter(n_classes: int, config: EnsembleConfig, n_steps: int) -> Fitter:
    """Builds the jitted fit from a fresh optimiser state:
    `fit(ensemble, data, *, key) -> (fitted, final_loss)` (see :func:`make_trainer`)."""
    train = make_trainer(n_classes, config, n_steps)

    @eqx.filter_jit
    def fit(
        ens: RewardEnsemble, data: PaddedSet, *, key: PRNGKeyArray
    ) -> tuple[RewardEnsemble, Array]:
        fitted, _, loss = train(ens, init_optimizer(ens, config), data, key=key)
        return fitted, loss

    return fit
