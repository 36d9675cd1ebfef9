"""The generative-model interface that query synthesis and planning see.

A model owns the *parametrisation* of a query trajectory: which variables are free and
how they map to states, actions and log p(τ). That keeps the synthesiser generic:
it maximises J(τ) + λ·log p(τ) over whatever `init_query` returns. Markov models with an
explicit dynamics step (nav, MNIST as a zero-step case) share :class:`MarkovModel`;
a recurrent world model (Car Racing's MDN-RNN) overrides the two query methods.
"""

from __future__ import annotations

import abc
from typing import ClassVar, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, PRNGKeyArray, PyTree


class QueryTrajectory(NamedTuple):
    """A decoded query: T transitions as the reward model and a user see them."""

    features: Float[Array, "T d"]
    """Reward-model inputs, one per transition."""
    embeds: Float[Array, "T e"]
    """State embeddings f(s) for the novelty AF."""
    states: Float[Array, "T1 s"]
    """The latent states z_0..z_T, for display and logging."""
    log_prob: Float[Array, ""]
    """log p(τ) under the model (0 for shooting, whose states are feasible by construction)."""


class GenerativeModel(eqx.Module):
    """A generative model of trajectories: what ReQueST optimises queries through."""

    supports_shooting: ClassVar[bool] = True
    """Whether λ = ∞ (shooting through dynamics) means anything for this model."""

    @abc.abstractmethod
    def init_query(
        self, z0: Float[Array, " z"], length: int, shooting: bool, *, key: PRNGKeyArray
    ) -> PyTree:
        """Random initial free variables for one query of `length` transitions."""

    @abc.abstractmethod
    def query_trajectory(
        self, params: PyTree, z0: Float[Array, " z"], shooting: bool
    ) -> QueryTrajectory:
        """Maps free variables to the query trajectory and its log-likelihood."""

    @abc.abstractmethod
    def sample_start(self, *, key: PRNGKeyArray) -> Float[Array, " z"]:
        """A real start state z_0 for a query."""


class MarkovModel(GenerativeModel):
    """Latent states in a box, bounded actions and a one-step dynamics model.

    Collocation (finite λ) frees z_1..z_T and a_0..a_{T-1}; log p(τ) is the SUM of
    per-step log-densities log p(z_{t+1} | z_t, a_t) (log p(z_0) is constant because z_0
    is a real start state). Shooting (λ = ∞) frees only the actions and rolls the mean
    dynamics forward.
    """

    @abc.abstractmethod
    def state_from_free(self, u: Float[Array, " z"]) -> Float[Array, " z"]:
        """Maps an unconstrained vector into the state space (e.g. a sigmoid into a box)."""

    @abc.abstractmethod
    def action_from_free(self, v: Float[Array, " a"]) -> Float[Array, " a"]:
        """Maps an unconstrained vector to a feasible action."""

    @abc.abstractmethod
    def step_mean(self, z: Float[Array, " z"], a: Float[Array, " a"]) -> Float[Array, " z"]:
        """E[z_{t+1} | z_t, a_t]."""

    @abc.abstractmethod
    def step_log_prob(
        self, z: Float[Array, " z"], a: Float[Array, " a"], z_next: Float[Array, " z"]
    ) -> Float[Array, ""]:
        """log p(z_{t+1} | z_t, a_t)."""

    @abc.abstractmethod
    def features(
        self, z: Float[Array, " z"], a: Float[Array, " a"], z_next: Float[Array, " z"]
    ) -> Float[Array, " d"]:
        """The reward model's input for the transition (z, a, z')."""

    @abc.abstractmethod
    def embed(self, z_next: Float[Array, " z"]) -> Float[Array, " e"]:
        """f(s') for the novelty AF."""

    @property
    @abc.abstractmethod
    def state_dim(self) -> int:
        """Size of z."""

    @property
    @abc.abstractmethod
    def action_dim(self) -> int:
        """Size of a."""

    def rollout_mean(
        self, z0: Float[Array, " z"], actions: Float[Array, "H a"]
    ) -> Float[Array, "H z"]:
        """z_1..z_H under the mean dynamics; models with a closed form override this."""

        def step(z, a):
            z_next = self.step_mean(z, a)
            return z_next, z_next

        return jax.lax.scan(step, z0, actions)[1]

    def init_free_state(self, *, key: PRNGKeyArray) -> Float[Array, " z"]:
        """A random starting point for a free state variable (default: standard normal)."""
        return jax.random.normal(key, (self.state_dim,))

    def init_query(
        self, z0: Float[Array, " z"], length: int, shooting: bool, *, key: PRNGKeyArray
    ) -> PyTree:
        k_a, k_z = jax.random.split(key)
        actions = jax.random.normal(k_a, (length, self.action_dim))
        if shooting:
            return {"actions": actions}
        states = jax.vmap(lambda k: self.init_free_state(key=k))(jax.random.split(k_z, length))
        return {"actions": actions, "states": states}

    def query_trajectory(
        self, params: PyTree, z0: Float[Array, " z"], shooting: bool
    ) -> QueryTrajectory:
        actions = jax.vmap(self.action_from_free)(params["actions"])
        if shooting:
            nexts = self.rollout_mean(z0, actions)
            log_prob = jnp.zeros(())
        else:
            nexts = jax.vmap(self.state_from_free)(params["states"])
        prevs = jnp.concatenate([z0[None], nexts[:-1]], axis=0)
        if not shooting:
            log_prob = jnp.sum(jax.vmap(self.step_log_prob)(prevs, actions, nexts))
        return QueryTrajectory(
            features=jax.vmap(self.features)(prevs, actions, nexts),
            embeds=jax.vmap(self.embed)(nexts),
            states=jnp.concatenate([z0[None], nexts], axis=0),
            log_prob=log_prob,
        )
