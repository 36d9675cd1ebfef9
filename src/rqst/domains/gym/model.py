"""The gym domain's generative model: an ensemble of probabilistic MLP dynamics models
fitted on random-policy episodes (PETS: Chua et al., 2018), as a MarkovModel.

Each member predicts a Gaussian over the normalised change of the observation,
N(μ_e(s, a), diag exp(ℓ_e(s, a))), its log-variance ℓ softly bounded to
[min_log_var, max_log_var], and is fitted by the Gaussian negative log-likelihood on its
own minibatches. The model's density of a transition is the ensemble's equal mixture,
log p(s' | s, a) = logsumexp_e log N(s'; m_e, v_e) − log E (ReQueST's log p(τ) sums it
over a query's steps); its mean step is the mean of the members' means.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, Float, PRNGKeyArray

from rqst.domains.gym.config import DynamicsConfig
from rqst.generative.base import MarkovModel

LOG_2PI = float(np.log(2 * np.pi))


def soft_bound(x: Array, low: float, high: float) -> Array:
    """x softly clipped into [low, high] (PETS's log-variance bounds)."""
    x = high - jax.nn.softplus(high - x)
    return low + jax.nn.softplus(x - low)


class Dynamics(eqx.Module):
    """E probabilistic MLPs on the normalised (s, a), predicting normalised Δs."""

    members: eqx.nn.MLP
    """The E members, stacked on a leading axis (`eqx.filter_vmap` over init keys)."""
    in_mean: Float[Array, " i"]
    in_std: Float[Array, " i"]
    out_mean: Float[Array, " o"]
    out_std: Float[Array, " o"]
    min_log_var: float = eqx.field(static=True)
    max_log_var: float = eqx.field(static=True)

    def normalised(
        self, s: Float[Array, " o"], a: Float[Array, " a"]
    ) -> tuple[Float[Array, "E o"], Float[Array, "E o"]]:
        """Each member's mean and log-variance of the normalised Δs."""
        x = (jnp.concatenate([s, a]) - self.in_mean) / self.in_std
        out = eqx.filter_vmap(lambda m: m(x))(self.members)
        mu, raw = jnp.split(out, 2, axis=-1)
        return mu, soft_bound(raw, self.min_log_var, self.max_log_var)

    def predict(
        self, s: Float[Array, " o"], a: Float[Array, " a"]
    ) -> tuple[Float[Array, "E o"], Float[Array, "E o"]]:
        """Each member's mean and variance of s' in observation units."""
        mu, log_var = self.normalised(s, a)
        return s + self.out_mean + mu * self.out_std, jnp.exp(log_var) * self.out_std**2

    def mean_next(self, s: Float[Array, " o"], a: Float[Array, " a"]) -> Float[Array, " o"]:
        """E[s' | s, a]: the mean of the members' means."""
        return jnp.mean(self.predict(s, a)[0], axis=0)

    def log_prob(
        self, s: Float[Array, " o"], a: Float[Array, " a"], s_next: Float[Array, " o"]
    ) -> Float[Array, ""]:
        """log p(s' | s, a) under the equal mixture of the members' Gaussians."""
        mean, var = self.predict(s, a)
        per_member = -0.5 * jnp.sum((s_next - mean) ** 2 / var + jnp.log(var) + LOG_2PI, axis=-1)
        return jax.nn.logsumexp(per_member) - jnp.log(per_member.shape[0])


@eqx.filter_jit
def init_dynamics(
    config: DynamicsConfig, obs_dim: int, action_dim: int, stats: Stats, *, key: PRNGKeyArray
) -> Dynamics:
    """E freshly initialised members (swish MLPs) with the data's normalisation (jitted:
    one compile per shape)."""

    @eqx.filter_vmap
    def make(k: PRNGKeyArray) -> eqx.nn.MLP:
        return eqx.nn.MLP(
            obs_dim + action_dim,
            2 * obs_dim,
            config.hidden[0],
            len(config.hidden),
            activation=jax.nn.swish,
            key=k,
        )

    return Dynamics(
        members=make(jax.random.split(key, config.n_members)),
        in_mean=jnp.asarray(stats.in_mean),
        in_std=jnp.asarray(stats.in_std),
        out_mean=jnp.asarray(stats.out_mean),
        out_std=jnp.asarray(stats.out_std),
        min_log_var=config.min_log_var,
        max_log_var=config.max_log_var,
    )


class Stats(NamedTuple):
    """The normalisation of the dynamics' inputs (s, a) and targets Δs."""

    in_mean: np.ndarray
    in_std: np.ndarray
    out_mean: np.ndarray
    out_std: np.ndarray

    @staticmethod
    def of(obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray) -> Stats:
        """Means and standard deviations (floored at 1e-6) of the data."""
        x = np.concatenate([obs, actions], axis=1)
        d = next_obs - obs
        floor = 1e-6
        return Stats(
            x.mean(0).astype(np.float32),
            np.maximum(x.std(0), floor).astype(np.float32),
            d.mean(0).astype(np.float32),
            np.maximum(d.std(0), floor).astype(np.float32),
        )


def member_nll(
    mu: Float[Array, "B o"], log_var: Float[Array, "B o"], target: Float[Array, "B o"]
) -> Float[Array, ""]:
    """Mean Gaussian NLL per dimension (up to the constant ½ log 2π) of normalised targets."""
    return 0.5 * jnp.mean((target - mu) ** 2 * jnp.exp(-log_var) + log_var)


def fit_dynamics(
    model: Dynamics,
    obs: np.ndarray,
    actions: np.ndarray,
    next_obs: np.ndarray,
    config: DynamicsConfig,
    n_steps: int,
    *,
    key: PRNGKeyArray,
) -> tuple[Dynamics, Array]:
    """Adam(W) on the members' NLL, each on its own minibatches, in one jitted scan.

    Returns:
        The fitted model and the loss per step ([n_steps]).
    """
    data = tuple(jnp.asarray(v, jnp.float32) for v in (obs, actions, next_obs))
    opt = optax.adamw(config.lr, weight_decay=config.weight_decay)
    return _fit(model, data, opt, config.batch_size, n_steps, key)


@eqx.filter_jit
def _fit(model, data, opt, batch_size, n_steps, key):
    obs, actions, next_obs = data
    n = obs.shape[0]
    target = (next_obs - obs - model.out_mean) / model.out_std
    params, static = eqx.partition(model.members, eqx.is_inexact_array)
    opt_state = opt.init(params)
    n_members = jax.tree.leaves(params)[0].shape[0]

    def loss_fn(params, idx):
        def one(member, rows):
            x = (jnp.concatenate([obs[rows], actions[rows]], axis=1) - model.in_mean) / model.in_std
            mu, raw = jnp.split(jax.vmap(member)(x), 2, axis=-1)
            log_var = soft_bound(raw, model.min_log_var, model.max_log_var)
            return member_nll(mu, log_var, target[rows])

        members = eqx.combine(params, static)
        return jnp.sum(eqx.filter_vmap(one)(members, idx))

    def step(carry, k):
        params, opt_state = carry
        idx = jax.random.randint(k, (n_members, batch_size), 0, n)
        loss, grads = jax.value_and_grad(loss_fn)(params, idx)
        updates, opt_state = opt.update(grads, opt_state, params)
        return (optax.apply_updates(params, updates), opt_state), loss / n_members

    (params, _), losses = jax.lax.scan(step, (params, opt_state), jax.random.split(key, n_steps))
    members = eqx.combine(params, static)
    return eqx.tree_at(lambda d: d.members, model, members), losses


@eqx.filter_jit
def held_out_metrics(
    model: Dynamics, obs: Array, actions: Array, next_obs: Array
) -> dict[str, Array]:
    """One-step errors on held-out transitions: the ensemble mean's squared error, that of
    copying s (s' = s) and of the mean change (s' = s + mean Δs), each averaged over rows
    and normalised per dimension by the data's Δs variance; and the mean NLL of s'."""
    mean = jax.vmap(model.mean_next)(obs, actions)
    scale = model.out_std**2

    def mse(pred: Array) -> Array:
        return jnp.mean((next_obs - pred) ** 2 / scale)

    nll = -jnp.mean(jax.vmap(model.log_prob)(obs, actions, next_obs))
    return {
        "mse": mse(mean),
        "mse_copy": mse(obs),
        "mse_mean_change": mse(obs + model.out_mean),
        "nll": nll,
    }


class GymModel(MarkovModel):
    """Observations in a box around the data's, actions in the env's bounds, and the
    learnt dynamics.

    Features are the normalised transition, (s, a, s') minus the data's mean over its
    standard deviation, so a labelling function of (obs, action, next_obs) can be learnt
    from them, and decoded back (:meth:`decode`); the novelty AF embeds the normalised s'.
    """

    dynamics: Dynamics
    starts: Float[Array, "N o"]
    """Real observations a query may start from (the collected data's)."""
    obs_low: Float[Array, " o"]
    obs_high: Float[Array, " o"]
    action_low: Float[Array, " a"]
    action_high: Float[Array, " a"]
    feat_mean: Float[Array, " d"]
    feat_std: Float[Array, " d"]

    @property
    def state_dim(self) -> int:
        return int(self.obs_low.shape[0])

    @property
    def action_dim(self) -> int:
        return int(self.action_low.shape[0])

    def sample_start(self, *, key: PRNGKeyArray) -> Float[Array, " o"]:
        return self.starts[jax.random.randint(key, (), 0, self.starts.shape[0])]

    def init_free_state(self, *, key: PRNGKeyArray) -> Float[Array, " o"]:
        """Uniform over the box, mapped back through the sigmoid."""
        u = jax.random.uniform(key, (self.state_dim,), minval=0.01, maxval=0.99)
        return jax.scipy.special.logit(u)

    def state_from_free(self, u: Float[Array, " o"]) -> Float[Array, " o"]:
        return self.obs_low + (self.obs_high - self.obs_low) * jax.nn.sigmoid(u)

    def action_from_free(self, v: Float[Array, " a"]) -> Float[Array, " a"]:
        mid, half = (
            (self.action_high + self.action_low) / 2,
            (self.action_high - self.action_low) / 2,
        )
        return mid + half * jnp.tanh(v)

    def step_mean(self, z: Float[Array, " o"], a: Float[Array, " a"]) -> Float[Array, " o"]:
        return self.dynamics.mean_next(z, a)

    def step_log_prob(
        self, z: Float[Array, " o"], a: Float[Array, " a"], z_next: Float[Array, " o"]
    ) -> Float[Array, ""]:
        return self.dynamics.log_prob(z, a, z_next)

    def features(
        self, z: Float[Array, " o"], a: Float[Array, " a"], z_next: Float[Array, " o"]
    ) -> Float[Array, " d"]:
        return (jnp.concatenate([z, a, z_next]) - self.feat_mean) / self.feat_std

    def embed(self, z_next: Float[Array, " o"]) -> Float[Array, " o"]:
        o = self.state_dim
        return (z_next - self.feat_mean[-o:]) / self.feat_std[-o:]

    def decode(self, features: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(obs, action, next_obs) of features [N, d], in the env's units."""
        raw = np.asarray(features) * np.asarray(self.feat_std) + np.asarray(self.feat_mean)
        o, a = self.state_dim, self.action_dim
        return raw[:, :o], raw[:, o : o + a], raw[:, o + a :]


def make_model(
    dynamics: Dynamics,
    obs: np.ndarray,
    actions: np.ndarray,
    next_obs: np.ndarray,
    action_low: np.ndarray,
    action_high: np.ndarray,
    margin: float = 0.1,
) -> GymModel:
    """The GymModel of fitted dynamics and their data: the state box is the data's range
    widened by `margin` of it on each side."""
    every = np.concatenate([obs, next_obs])
    lo, hi = every.min(0), every.max(0)
    pad = margin * np.maximum(hi - lo, 1e-3)
    feats = np.concatenate([obs, actions, next_obs], axis=1)
    return GymModel(
        dynamics=dynamics,
        starts=jnp.asarray(obs, jnp.float32),
        obs_low=jnp.asarray(lo - pad, jnp.float32),
        obs_high=jnp.asarray(hi + pad, jnp.float32),
        action_low=jnp.asarray(action_low, jnp.float32),
        action_high=jnp.asarray(action_high, jnp.float32),
        feat_mean=jnp.asarray(feats.mean(0), jnp.float32),
        feat_std=jnp.asarray(np.maximum(feats.std(0), 1e-6), jnp.float32),
    )
