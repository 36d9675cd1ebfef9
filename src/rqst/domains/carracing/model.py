"""Car Racing's generative model for ReQueST: the MDN-RNN world model as a query space.

A query is T steps from a real start state s_0 = [z_0, h_0, c_0] (a VAE latent and the
LSTM state the real episode had there). Its free variables are the actions a_t (mapped
exactly into steer ∈ [−1, 1], gas ∈ [0, 1], brake ∈ [0, 1]) and, for finite λ, mixture
logits m_t [d, K]: the next latent is Σ_k softmax(m_t)_jk μ_jk(z_t, a_t, h_t) per
dimension j, and log p(τ) = −Σ_t CE(softmax(m_t), ψ_t), ψ_t the MDN's own
(temperature-scaled) mixture weights. λ = ∞ uses ψ_t itself, so only actions are free.
A transition's reward-model input is [z_{t+1}, c_{t+1}, h_{t+1}] (the latent and the LSTM's
cell and hidden state after the step, as the reference implementation's): a frame alone
does not show how fast the car goes, the LSTM's state can. Its novelty embedding is z_{t+1}.
The MDN-RNN may be fitted with a head that reads the car's speed from h
(:class:`CarRnnConfig`), so the state is made to carry it.
"""

from __future__ import annotations

from dataclasses import dataclass

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, PRNGKeyArray, PyTree, Scalar

from rqst.errors import ConfigError
from rqst.generative.base import GenerativeModel, QueryTrajectory
from rqst.generative.mdnrnn import MdnRnn, MdnRnnConfig

ACTION_DIM = 3
ACTION_LOW = np.array([-1.0, 0.0, 0.0], np.float32)
ACTION_HIGH = np.array([1.0, 1.0, 1.0], np.float32)
"""The actions' bounds: steer ∈ [−1, 1], gas ∈ [0, 1], brake ∈ [0, 1]."""
SPEED_SCALE = 50.0
"""Speeds are divided by this for the speed head's squared error (the competent driver's
cruising speed is about 1.5 of it)."""


@dataclass(frozen=True)
class CarRnnConfig(MdnRnnConfig):
    """The MDN-RNN of Car Racing: the generic one, with the car's speed as its auxiliary
    target (a head reads it linearly from h_{t+1} while the model trains)."""

    speed_weight: float = 0.0
    """Weight of an auxiliary squared error of the car's speed (÷ `SPEED_SCALE`) read
    linearly from h_{t+1}; 0 leaves the head out. Needs the episodes' speeds."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.speed_weight >= 0:
            raise ConfigError(f"CarRnnConfig.speed_weight must be >= 0, got {self.speed_weight}.")

    @property
    def aux_weight(self) -> float:
        return self.speed_weight

    @property
    def aux_scale(self) -> float:
        return SPEED_SCALE


def speed_of(rnn: MdnRnn, h: Float[Array, " H"]) -> Scalar:
    """The car's speed read from hidden state h (needs the speed head: `speed_weight` > 0)."""
    if rnn.aux_head is None:
        raise ValueError("This MDN-RNN has no speed head (CarRnnConfig.speed_weight = 0).")
    return rnn.aux(h) * SPEED_SCALE


def action_from_free(v: Float[Array, "... 3"]) -> Float[Array, "... 3"]:
    """Unconstrained → (steer, gas, brake) = (tanh v_0, sigmoid v_1, sigmoid v_2)."""
    return jnp.concatenate([jnp.tanh(v[..., :1]), jax.nn.sigmoid(v[..., 1:])], axis=-1)


def free_from_action(a: Float[Array, "... 3"], eps: float = 1e-4) -> Float[Array, "... 3"]:
    """The inverse of `action_from_free` (actions clipped just inside their bounds)."""
    steer = jnp.arctanh(jnp.clip(a[..., :1], -1 + eps, 1 - eps))
    rest = jax.scipy.special.logit(jnp.clip(a[..., 1:], eps, 1 - eps))
    return jnp.concatenate([steer, rest], axis=-1)


class WorldModel(GenerativeModel):
    """Queries through a fitted MDN-RNN from real start states.

    Attributes:
        rnn: the fitted MDN-RNN.
        starts: real start states [N, d + 2H] ([z, h, c]) queries are drawn from.
        temperature: τ of the MDN's mixture weights (λ = ∞ and the CE term).
    """

    rnn: MdnRnn
    starts: Float[Array, "N s"]
    temperature: float = eqx.field(static=True, default=1.0)

    @property
    def latent_dim(self) -> int:
        return self.rnn.latent_dim

    @property
    def hidden(self) -> int:
        return self.rnn.lstm.hidden

    @property
    def feature_dim(self) -> int:
        """Size of [z, c, h]."""
        return self.latent_dim + 2 * self.hidden

    def split_state(self, s: Float[Array, " s"]) -> tuple[Array, tuple[Array, Array]]:
        """[z, h, c] → (z, (h, c))."""
        d, hid = self.latent_dim, self.hidden
        return s[:d], (s[d : d + hid], s[d + hid :])

    def sample_start(self, *, key: PRNGKeyArray) -> Float[Array, " s"]:
        return self.starts[jax.random.randint(key, (), 0, self.starts.shape[0])]

    def init_query(
        self, z0: Float[Array, " s"], length: int, shooting: bool, *, key: PRNGKeyArray
    ) -> PyTree:
        del z0
        k_a, k_m = jax.random.split(key)
        params = {"actions": jax.random.normal(k_a, (length, ACTION_DIM))}
        if not shooting:
            shape = (length, self.latent_dim, self.rnn.n_mixtures)
            params["logits"] = 0.1 * jax.random.normal(k_m, shape)
        return params

    def query_trajectory(
        self, params: PyTree, z0: Float[Array, " s"], shooting: bool
    ) -> QueryTrajectory:
        actions = action_from_free(params["actions"])
        z_start, state = self.split_state(z0)
        logits = params.get("logits")

        def step(carry, x):
            state, z = carry
            a, m = x
            state, mix = self.rnn.step(state, z, a)
            mix = mix.tempered(self.temperature)
            log_psi = jax.nn.log_softmax(mix.logits, axis=-1)
            if m is None:
                weights, log_p = jnp.exp(log_psi), jnp.zeros(())
            else:
                weights = jax.nn.softmax(m, axis=-1)
                log_p = jnp.sum(weights * log_psi)  # −CE(softmax(m), ψ), summed over dims
            z_next = mix.mean(weights)
            return (state, z_next), (z_next, state, log_p)

        xs = (actions, None if shooting else logits)
        _, (zs, (hs, cs), log_ps) = jax.lax.scan(step, (state, z_start), xs)
        return QueryTrajectory(
            features=features(zs, (hs, cs)),
            embeds=zs,
            states=jnp.concatenate([z_start[None], zs], axis=0),
            log_prob=jnp.zeros(()) if shooting else jnp.sum(log_ps),
        )

    def rollout(
        self,
        s0: Float[Array, " s"],
        actions: Float[Array, "H 3"],
        key: PRNGKeyArray | None = None,
    ) -> Float[Array, "H f"]:
        """Reward-model inputs [z_{t+1}, c_{t+1}, h_{t+1}] along the MDN's own mean dynamics
        under feasible `actions` (what the MPC driver plans through); with a `key`, along
        a dream sampled from the mixture instead (each step's component and noise drawn
        from the key, so the same key gives the same draws for every plan, and the
        return stays differentiable in the actions through μ and σ)."""
        z, state = self.split_state(s0)
        keys = None if key is None else jax.random.split(key, actions.shape[0])

        def step(carry, x):
            state, z = carry
            a, k = x
            state, mix = self.rnn.step(state, z, a)
            mix = mix.tempered(self.temperature)
            z = mix.mean() if k is None else mix.sample(k)
            return (state, z), features(z, state)

        return jax.lax.scan(step, (state, z), (actions, keys))[1]


def features(z: Float[Array, "... d"], state: tuple[Array, Array]) -> Float[Array, "... f"]:
    """The reward model's input [z, c, h] of latents and the LSTM's (h, c) after them."""
    h, c = state
    return jnp.concatenate([z, c, h], axis=-1)


def real_states(
    rnn: MdnRnn, z: Float[Array, "T1 d"], actions: Float[Array, "T 3"]
) -> tuple[Float[Array, "T f"], Float[Array, "T1 s"]]:
    """For a real episode's latents and actions: each transition's reward-model input
    [z_{t+1}, c_{t+1}, h_{t+1}], and the start state [z_t, h_t, c_t] at every step
    (h_0 = c_0 = 0)."""
    hs, cs = rnn.states(z[:-1], actions, None)
    h0, c0 = rnn.initial_state()
    h_all = jnp.concatenate([h0[None], hs], axis=0)
    c_all = jnp.concatenate([c0[None], cs], axis=0)
    return features(z[1:], (hs, cs)), jnp.concatenate([z, h_all, c_all], axis=-1)
