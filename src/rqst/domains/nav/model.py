"""The nav generative model: identity encoder and the known dynamics N(s + a, σ²)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, PRNGKeyArray

from rqst.acquisition import safe_norm
from rqst.generative.base import MarkovModel


class NavModel(MarkovModel):
    """States are positions in [0, 1]²; actions lie on the disk ‖a‖ ≤ max_speed.

    Queries start from the hard-coded train start s0 (the paper's appendix), so with
    T = 1 and λ = ∞ the query can only reach states within max_speed of s0.
    """

    start: Float[Array, " 2"]
    max_speed: float
    sigma: float

    @property
    def state_dim(self) -> int:
        return 2

    @property
    def action_dim(self) -> int:
        return 2

    def sample_start(self, *, key: PRNGKeyArray) -> Float[Array, " 2"]:
        del key
        return self.start

    def init_free_state(self, *, key: PRNGKeyArray) -> Float[Array, " 2"]:
        """Uniform over the square, mapped back through the sigmoid."""
        return jax.scipy.special.logit(jax.random.uniform(key, (2,), minval=0.01, maxval=0.99))

    def state_from_free(self, u: Float[Array, " 2"]) -> Float[Array, " 2"]:
        return jax.nn.sigmoid(u)

    def action_from_free(self, v: Float[Array, " 2"]) -> Float[Array, " 2"]:
        norm = safe_norm(v)
        return self.max_speed * jnp.tanh(norm) * v / norm

    def step_mean(self, z: Float[Array, " 2"], a: Float[Array, " 2"]) -> Float[Array, " 2"]:
        return jnp.clip(z + a, 0.0, 1.0)

    def step_log_prob(
        self, z: Float[Array, " 2"], a: Float[Array, " 2"], z_next: Float[Array, " 2"]
    ) -> Float[Array, ""]:
        r = (z_next - z - a) / self.sigma
        return -0.5 * jnp.sum(r**2) - 2 * jnp.log(self.sigma * jnp.sqrt(2 * jnp.pi))

    def features(
        self, z: Float[Array, " 2"], a: Float[Array, " 2"], z_next: Float[Array, " 2"]
    ) -> Float[Array, " 2"]:
        del z, a
        return z_next

    def embed(self, z_next: Float[Array, " 2"]) -> Float[Array, " 2"]:
        return z_next

    def rollout_mean(
        self, z0: Float[Array, " 2"], actions: Float[Array, "H 2"]
    ) -> Float[Array, "H 2"]:
        """s_t = clip(s_{t-1} + a_t, 0, 1), exactly as the env steps, by a parallel scan.

        x ↦ clip(x + b, lo, hi) composes into a map of the same form, so the prefix
        compositions of the H steps come from one associative scan (depth log H, where a
        sequential scan has depth H); each coordinate is clipped on its own.
        """

        def compose(f, g):  # f first, then g
            b1, lo1, hi1 = f
            b2, lo2, hi2 = g
            return b1 + b2, jnp.clip(lo1 + b2, lo2, hi2), jnp.clip(hi1 + b2, lo2, hi2)

        lo, hi = jnp.zeros_like(actions), jnp.ones_like(actions)
        b, lo, hi = jax.lax.associative_scan(compose, (actions, lo, hi))
        return jnp.clip(z0 + b, lo, hi)
