"""The MDN-RNN of World Models (Ha & Schmidhuber 2018): an LSTM over (latent, action) that
predicts the next VAE latent as a mixture of Gaussians, K per latent dimension: the config,
the LSTM cell, the mixture and the model (training windows: `mdnrnn_windows`; fitting:
`mdnrnn_train`; held-out figures: `mdnrnn_eval`).

p(z_{t+1} | z_≤t, a_≤t) = Π_j Σ_k π_jk N(z_{t+1,j}; μ_jk, σ_jk²), where (π, μ, σ) are read
from the LSTM's hidden state h_{t+1} after it consumed [z_t, a_t]. A temperature τ scales
the mixture logits by 1/τ and the variances by τ, as World Models samples its dreams.
A domain whose episodes carry a scalar the frames do not show may add a head that reads it
linearly from h while the model trains (`MdnRnnConfig.aux_weight`, set by the domain's
config), so the state is made to carry it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, PRNGKeyArray, Scalar

from rqst.errors import ConfigError

LOG_2PI = float(np.log(2 * np.pi))


@dataclass(frozen=True)
class MdnRnnConfig:
    """Shape and training of the MDN-RNN.

    A domain with an auxiliary target subclasses it with the target's own option and
    overrides `aux_weight` and `aux_scale`.
    """

    latent_dim: int = 32
    """Size of the VAE latent it predicts."""
    action_dim: int = 3
    """Size of an action."""
    hidden: int = 256
    """LSTM units."""
    n_mixtures: int = 5
    """Gaussians per latent dimension."""
    temperature: float = 1.0
    """τ of sampled and λ = ∞ rollouts (logits / τ, variances × τ)."""
    seq_len: int = 32
    """Steps per training window."""
    batch_size: int = 16
    """Windows per Adam step."""
    lr: float = 1e-3
    """Adam learning rate."""
    grad_clip: float = 1.0
    """Global gradient-norm clip."""
    n_steps: int = 2000
    """Adam steps."""
    steps_per_chunk: int = 100
    """Steps between progress reports and saved training states."""
    seed: int = 0
    """Seed of the init and of the windows drawn."""
    residual: bool = False
    """Component means relative to the current latent (μ_jk = z_tj + head output), so an
    untrained or unsure model predicts "no change" rather than the data mean."""
    sample_latents: bool = True
    """Train on latents sampled from the VAE posterior per window (World Models) instead
    of its means."""
    windows: Literal["episodes", "random"] = "episodes"
    """`episodes`: truncated backpropagation through whole episodes (consecutive windows,
    (h, c) carried across them, zeros only at an episode's start), so every LSTM state the
    model meets when used from a reset is one it was trained from; `random`: windows from
    random offsets, each from a zero state."""

    def __post_init__(self) -> None:
        if min(self.latent_dim, self.action_dim, self.hidden, self.n_mixtures) < 1:
            raise ConfigError("MdnRnnConfig sizes must be >= 1.")
        if self.temperature <= 0:
            raise ConfigError(f"MdnRnnConfig.temperature must be > 0, got {self.temperature}.")
        if self.seq_len < 1 or self.batch_size < 1 or self.n_steps < 1:
            raise ConfigError("MdnRnnConfig.seq_len, batch_size and n_steps must be >= 1.")
        if self.windows not in ("episodes", "random"):
            raise ConfigError(
                f"MdnRnnConfig.windows must be 'episodes' or 'random', got {self.windows!r}."
            )

    @property
    def aux_weight(self) -> float:
        """Weight of the auxiliary target's squared error (÷ `aux_scale`²) in the training
        loss, the target read linearly from h_{t+1}; 0, the default, leaves the head out."""
        return 0.0

    @property
    def aux_scale(self) -> float:
        """The auxiliary target's unit: the head reads the target ÷ this."""
        return 1.0


class Lstm(eqx.Module):
    """A standard LSTM cell (gates i, f, g, o; forget bias 1 at init) whose input
    projection can be applied to a whole sequence at once, outside the time loop."""

    weight_ih: Float[Array, "4H I"]
    weight_hh: Float[Array, "4H H"]
    bias: Float[Array, " 4H"]

    def __init__(self, in_dim: int, hidden: int, *, key: PRNGKeyArray):
        k1, k2 = jax.random.split(key)
        bound = 1.0 / np.sqrt(hidden)
        self.weight_ih = jax.random.uniform(k1, (4 * hidden, in_dim), minval=-bound, maxval=bound)
        self.weight_hh = jax.random.uniform(k2, (4 * hidden, hidden), minval=-bound, maxval=bound)
        self.bias = jnp.zeros(4 * hidden).at[hidden : 2 * hidden].set(1.0)

    @property
    def hidden(self) -> int:
        return self.weight_hh.shape[1]

    def project(self, x: Float[Array, "... I"]) -> Float[Array, "... 4H"]:
        """W_ih x + b, for any leading axes."""
        return x @ self.weight_ih.T + self.bias

    def step(
        self, projected: Float[Array, " 4H"], state: tuple[Array, Array]
    ) -> tuple[Array, Array]:
        """(h, c) after one input whose projection is `projected`."""
        h, c = state
        i, f, g, o = jnp.split(projected + self.weight_hh @ h, 4)
        c = jax.nn.sigmoid(f) * c + jax.nn.sigmoid(i) * jnp.tanh(g)
        h = jax.nn.sigmoid(o) * jnp.tanh(c)
        return h, c


class Mixture(eqx.Module):
    """Per latent dimension j: mixture logits, means and log standard deviations [d, K]."""

    logits: Float[Array, "d K"]
    mu: Float[Array, "d K"]
    log_sigma: Float[Array, "d K"]

    def tempered(self, temperature: float) -> Mixture:
        """Logits / τ and σ·√τ."""
        return Mixture(
            self.logits / temperature, self.mu, self.log_sigma + 0.5 * jnp.log(temperature)
        )

    def log_prob(self, z: Float[Array, " d"]) -> Scalar:
        """log p(z) = Σ_j logsumexp_k [log π_jk + log N(z_j; μ_jk, σ_jk²)]."""
        log_pi = jax.nn.log_softmax(self.logits, axis=-1)
        zs = (z[:, None] - self.mu) * jnp.exp(-self.log_sigma)
        log_n = -0.5 * (zs**2 + LOG_2PI) - self.log_sigma
        return jnp.sum(jax.nn.logsumexp(log_pi + log_n, axis=-1))

    def mean(self, weights: Float[Array, "d K"] | None = None) -> Float[Array, " d"]:
        """Σ_k w_jk μ_jk, with w the mixture's own weights unless given."""
        w = jax.nn.softmax(self.logits, axis=-1) if weights is None else weights
        return jnp.sum(w * self.mu, axis=-1)

    def mode_mean(self) -> Float[Array, " d"]:
        """μ of each dimension's most probable component (the τ → 0 prediction)."""
        k = jnp.argmax(self.logits, axis=-1)
        return jnp.take_along_axis(self.mu, k[:, None], axis=-1)[:, 0]

    def sample(self, key: PRNGKeyArray) -> Float[Array, " d"]:
        k_comp, k_noise = jax.random.split(key)
        k = jax.random.categorical(k_comp, self.logits, axis=-1)
        mu = jnp.take_along_axis(self.mu, k[:, None], axis=-1)[:, 0]
        sigma = jnp.exp(jnp.take_along_axis(self.log_sigma, k[:, None], axis=-1)[:, 0])
        return mu + sigma * jax.random.normal(k_noise, mu.shape)


class MdnRnn(eqx.Module):
    """LSTM over [z_t, a_t] → (h, c); the mixture of z_{t+1} from h, and the auxiliary
    target from h where the config weighs one."""

    lstm: Lstm
    head: eqx.nn.Linear
    aux_head: eqx.nn.Linear | None
    latent_dim: int = eqx.field(static=True)
    n_mixtures: int = eqx.field(static=True)
    residual: bool = eqx.field(static=True)

    def __init__(self, config: MdnRnnConfig, *, key: PRNGKeyArray):
        k1, k2, k3 = jax.random.split(key, 3)
        self.lstm = Lstm(config.latent_dim + config.action_dim, config.hidden, key=k1)
        out = 3 * config.latent_dim * config.n_mixtures
        self.head = eqx.nn.Linear(config.hidden, out, key=k2)
        self.aux_head = eqx.nn.Linear(config.hidden, 1, key=k3) if config.aux_weight > 0 else None
        self.latent_dim, self.n_mixtures = config.latent_dim, config.n_mixtures
        self.residual = config.residual

    def initial_state(self) -> tuple[Array, Array]:
        h = jnp.zeros(self.lstm.hidden)
        return h, h

    def mixture(self, h: Float[Array, " H"], z: Float[Array, " d"]) -> Mixture:
        """The mixture of the next latent read from hidden state h after consuming z."""
        out = self.head(h).reshape(3, self.latent_dim, self.n_mixtures)
        mu = out[1] + z[:, None] if self.residual else out[1]
        return Mixture(out[0], mu, jnp.clip(out[2], -7.0, 3.0))

    def step(
        self, state: tuple[Array, Array], z: Float[Array, " d"], a: Float[Array, " a"]
    ) -> tuple[tuple[Array, Array], Mixture]:
        """Consumes (z_t, a_t); returns the new state and the mixture of z_{t+1}."""
        state = self.lstm.step(self.lstm.project(jnp.concatenate([z, a])), state)
        return state, self.mixture(state[0], z)

    def states(
        self, z: Float[Array, "T d"], a: Float[Array, "T a"], state: tuple[Array, Array] | None
    ) -> tuple[Float[Array, "T H"], Float[Array, "T H"]]:
        """(h_{t+1}, c_{t+1}) after each (z_t, a_t), from `state` (zeros if None)."""
        projected = self.lstm.project(jnp.concatenate([z, a], axis=-1))

        def one(s, p):
            s = self.lstm.step(p, s)
            return s, s

        return jax.lax.scan(one, self.initial_state() if state is None else state, projected)[1]

    def hidden_states(
        self, z: Float[Array, "T d"], a: Float[Array, "T a"], state: tuple[Array, Array] | None
    ) -> Float[Array, "T H"]:
        """h_{t+1} after each (z_t, a_t), from `state` (zeros if None)."""
        return self.states(z, a, state)[0]

    def dream(
        self,
        state: tuple[Array, Array],
        z0: Float[Array, " d"],
        actions: Float[Array, "T a"],
        temperature: float = 1.0,
        key: PRNGKeyArray | None = None,
    ) -> Float[Array, "T d"]:
        """The open-loop prediction of z_1..z_T from LSTM state `state` and latent z0 under
        `actions`: each step's tempered mixture mean, or a sample from it if `key` is given."""

        def one(carry, x):
            state, z = carry
            a, t = x
            state, mix = self.step(state, z, a)
            mix = mix.tempered(temperature)
            z = mix.mean() if key is None else mix.sample(jax.random.fold_in(key, t))
            return (state, z), z

        steps = jnp.arange(actions.shape[0])
        return jax.lax.scan(one, (state, z0), (actions, steps))[1]

    def sequence_log_prob(
        self, z: Float[Array, "T1 d"], a: Float[Array, "T a"]
    ) -> Float[Array, " T"]:
        """log p(z_{t+1} | z_≤t, a_≤t) for t = 0..T−1, the LSTM starting from zeros."""
        return self.step_log_probs(self.hidden_states(z[:-1], a, None), z)

    def step_log_probs(
        self, hs: Float[Array, "T H"], z: Float[Array, "T1 d"]
    ) -> Float[Array, " T"]:
        """log p(z_{t+1}) of each step, read from the hidden state h_{t+1} after z_t."""
        return jax.vmap(lambda h, zp, zn: self.mixture(h, zp).log_prob(zn))(hs, z[:-1], z[1:])

    def aux(self, h: Float[Array, " H"]) -> Scalar:
        """The auxiliary target ÷ `MdnRnnConfig.aux_scale` read from hidden state h (needs
        the auxiliary head)."""
        if self.aux_head is None:
            raise ValueError("This MDN-RNN has no auxiliary head (its config's aux_weight = 0).")
        return self.aux_head(h)[0]
